"""``daisyd experiment paper``: the paper's simulation goal experiments for the hierarchy and PETS."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

from daisyd.cliargs import non_negative_float, positive_int
from daisyd.planner.runner import DEFAULT_LIBRARY_DIRS, load_library


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise argparse.ArgumentTypeError("give at least one name")
    return names


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("experiment", help="reproduce the paper's experiments", description=__doc__)
    inner = parser.add_subparsers(dest="experiment", required=True, metavar="EXPERIMENT")
    p = inner.add_parser("paper", help="goals, waypoint square and a 12 m goal: hierarchies and PETS")
    p.add_argument("--library", help="sinusoid library (default: the shipped one)")
    p.add_argument("--nn-library", help="neural-primitive library (default: the shipped one, if there is one)")
    p.add_argument("--out", required=True, help="directory for results.json, results.md and the plots")
    p.add_argument("--seeds", type=positive_int, default=3, help="seeds per method and task (default 3)")
    p.add_argument("--tasks", type=_names, help="comma-separated subset of the tasks (default: all)")
    p.add_argument("--methods", type=_names, help="comma-separated subset of the methods (default: all)")
    p.add_argument("--tracking-noise", type=non_negative_float, default=0.03, metavar="METRES",
                   help="tracker noise std, m (and rad for heading); default 0.03")
    p.add_argument("--horizon", type=positive_int, default=3, help="hierarchy planner horizon (default 3)")
    p.add_argument("--orientation-weight", type=non_negative_float, default=0.0, metavar="M_PER_RAD",
                   help="heading-to-goal term of the hierarchy's cost (the paper's hardware setting; default 0)")
    p.add_argument("--progress-weight", type=non_negative_float, default=0.1,
                   help="running distance term of the hierarchy's cost (default 0.1; 0 = the paper's cost alone)")
    p.add_argument("--coarse-context", action="store_true",
                   help="hierarchy predicts each cycle from the deltas after the previous primitive")
    p.add_argument("--coarse-cycles", type=positive_int, default=50,
                   help="cycles to fit coarse models from when the library has none (default 50)")
    p.add_argument("--max-cycles", type=positive_int, default=120, help="hierarchy cycle cap per task (default 120)")
    p.add_argument("--pets-budget", type=positive_int, default=None,
                   help="PETS own-loop transitions (default: as much robot time as the sinusoid hierarchy learned in)")
    p.add_argument("--pets-trial-steps", type=positive_int, default=100, help="steps per PETS trial (default 100)")
    p.add_argument("--pets-random-steps", type=positive_int, default=50,
                   help="random-action steps before the first PETS trial (default 50)")
    p.add_argument("--pets-max-steps", type=positive_int, default=150, help="PETS step cap per task (default 150)")
    p.add_argument("--pets-stall-steps", type=positive_int, default=40,
                   help="end a PETS task after this many steps without 0.25 m of progress (default 40)")
    p.add_argument("--pets-population", type=positive_int, default=50, help="CEM population (default 50)")
    p.add_argument("--pets-horizon", type=positive_int, default=5, help="CEM horizon in steps (default 5)")
    p.add_argument("--pets-train-steps", type=positive_int, default=300,
                   help="ensemble gradient steps per (re)training (default 300)")
    p.add_argument("--sac-runs", nargs="+", help="SAC run directories for pets_sac (default: LIBRARY/runs/*)")
    p.add_argument("--merge", action="store_true",
                   help="keep the other methods of an earlier results.json in --out (same seeds, tasks, noise)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from daisyd.planner.experiment import METHODS, TASKS, ExperimentConfig, find_sac_runs, run_paper
    from daisyd.planner.pets import PETSConfig

    cfg = ExperimentConfig(seeds=tuple(range(args.seeds)), tasks=args.tasks or tuple(TASKS),
                           methods=args.methods or METHODS, tracking_noise_m=args.tracking_noise,
                           horizon=args.horizon, orientation_weight=args.orientation_weight,
                           progress_weight=args.progress_weight, coarse_context=args.coarse_context,
                           coarse_cycles=args.coarse_cycles,
                           max_cycles=args.max_cycles, pets_budget=args.pets_budget,
                           pets_trial_steps=args.pets_trial_steps,
                           pets_random_steps=args.pets_random_steps, pets_max_steps=args.pets_max_steps,
                           pets_stall_steps=args.pets_stall_steps)
    pets = replace(PETSConfig(), population=args.pets_population, horizon=args.pets_horizon,
                   train_steps=args.pets_train_steps, elites=min(PETSConfig().elites, args.pets_population))
    libraries: dict[str, Path | None] = {"sinusoid": None, "nn": None}
    if any(m == "hierarchy_sinusoid" for m in cfg.methods) or args.library:
        libraries["sinusoid"] = load_library(args.library, "sinusoid")[1]
    nn_dir = args.nn_library or (DEFAULT_LIBRARY_DIRS["nn"] if DEFAULT_LIBRARY_DIRS["nn"].exists() else None)
    if nn_dir is not None and "hierarchy_nn" in cfg.methods:
        libraries["nn"] = load_library(nn_dir, "nn")[1]
    sac_runs = [Path(r) for r in args.sac_runs] if args.sac_runs else \
        find_sac_runs([d for d in libraries.values() if d is not None])
    bar = tqdm(total=0, file=sys.stderr, unit="episode", dynamic_ncols=True)

    def total(n: int) -> None:
        bar.total = n
        bar.refresh()

    def step(message: str) -> None:
        bar.set_postfix_str(message, refresh=False)
        bar.update(1)

    try:
        results = run_paper(cfg, Path(args.out), libraries, sac_runs=sac_runs, pets_config=pets, merge=args.merge,
                            progress=step, total=total)
    finally:
        bar.close()
    if args.json:
        print(json.dumps({"summary": results["summary"], "wall_s": results["runs"][-1]["wall_s"]}))
    else:
        print((Path(args.out) / "results.md").read_text())
    return 0
