"""``daisyd fit``: fit the coarse model of every primitive in a library and save them into it as a new version."""

from __future__ import annotations

import argparse
import json
import sys

from daisyd.cliargs import non_negative_float, positive_float, positive_int
from daisyd.planner.coarse import fit_in_sim, save_models
from daisyd.planner.runner import load_library
from daisyd.recording import recording_to


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("fit", help="fit the coarse models of a library's primitives in the simulator",
                            description=__doc__)
    parser.add_argument("--library", help="library directory (default: the shipped sinusoid library)")
    parser.add_argument("--cycles", type=positive_int, default=50,
                        help="cycles of randomly chosen primitives to fit from, all primitives together (default 50)")
    parser.add_argument("--seed", type=int, default=0, help="random seed for the primitive order (default 0)")
    parser.add_argument("--friction", type=positive_float, default=0.85, help="foot friction in the simulator (default 0.85)")
    parser.add_argument("--tracking-noise", type=non_negative_float, default=0.0, metavar="METRES",
                        help="tracker position noise, standard deviation (default 0)")
    parser.add_argument("--json", action="store_true", help="print only the fitted models as JSON")
    parser.add_argument("--record", metavar="FILE.mcap",
                        help="record the fit (state every tick, each cycle) into an MCAP file (needs the record extra)")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    library, path = load_library(args.library, None)
    with recording_to(args.record, {"kind": "fit", "command": "daisyd " + " ".join(sys.argv[1:]),
                                    "library": str(path)}) as recorder:
        models = fit_in_sim(library, cycles=args.cycles, seed=args.seed, friction=args.friction,
                            tracking_noise_m=args.tracking_noise, recorder=recorder)
    version = save_models(library, models, str(path))
    if args.json:
        print(json.dumps({"library": str(path), "version": version, **models.to_section()}))
        return 0
    print(f"coarse models from {int(models.counts.sum())} tracked cycles, saved as version {version} of {path}")
    for i, name in enumerate(models.names):
        m, s = models.mean[i], models.std[i]
        print(f"  {name:<11} dx {m[0]:+.3f}±{s[0]:.3f} m  dy {m[1]:+.3f}±{s[1]:.3f} m  "
              f"dyaw {m[2]:+.3f}±{s[2]:.3f} rad  ({models.counts[i]} cycles)")
    return 0
