"""``daisyd eval forward|turn``: play a library's primitive in the simulator for 10 cycles at the test
cycle period, after a warm-up cycle, and print what the body did."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from daisyd import defaults
from daisyd.library import SHIPPED_LIBRARY

DEFAULT_LIBRARY = SHIPPED_LIBRARY


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="measure a primitive in the simulator (speed, drift, turn, tilt, falls)",
                       description=__doc__)
    p.add_argument("primitive", choices=["forward", "turn"], help="forward, or turn (turn right)")
    p.add_argument("--library", default=str(DEFAULT_LIBRARY), help="library directory (default: the shipped one)")
    p.add_argument("--version", type=int, default=None, help="library version (default: the current one)")
    p.add_argument("--cycles", type=int, default=defaults.TEST_CYCLES,
                   help=f"measured cycles (default {defaults.TEST_CYCLES})")
    p.add_argument("--period", type=float, default=None,
                   help="cycle period, s (default: the library's test period, else "
                        f"{defaults.TEST_PERIOD_S})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print only the JSON figures")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from daisyd.learning.evaluate import evaluate_primitive
    from daisyd.library import FORWARD, TURN_RIGHT, PrimitiveLibrary

    if args.cycles < 1:
        raise ValueError(f"--cycles must be >= 1, got {args.cycles}")
    if not Path(args.library).is_dir():
        raise FileNotFoundError(f"no library directory {args.library}")
    lib = PrimitiveLibrary.load(args.library, args.version)
    name = FORWARD if args.primitive == "forward" else TURN_RIGHT
    if name not in lib:
        raise ValueError(f"library {args.library} has no {name!r} primitive (it has {lib.names})")
    period = args.period if args.period is not None else float(
        lib.sections.get("timing", {}).get("test_period_s", defaults.TEST_PERIOD_S))
    if not math.isfinite(period) or period <= 0:
        raise ValueError(f"cycle period must be > 0 s, got {period}")
    result = evaluate_primitive(lib[name], period, cycles=args.cycles, name=name, seed=args.seed)
    figures = {k: v for k, v in result.to_json().items() if k not in ("cycles", "period_s")}
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"{name} from {args.library} (version {lib.version}) at {period} s per cycle over {args.cycles} cycles:")
        for k, v in figures.items():
            print(f"  {k}: {v}")
    return 0
