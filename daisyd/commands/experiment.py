"""``daisyd experiment paper``: the paper's simulation goal experiments for the hierarchy and PETS.
``daisyd experiment pipeline``: the whole method from scratch per seed (train forward, train turn,
fit the coarse models, walk the goal tasks), seeds side by side on local processes or on Ray.
``daisyd experiment adaptation``: the goal tasks on floors of lower friction and a slope, with and without
online coarse-model adaptation."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from dataclasses import replace
from pathlib import Path

from daisyd.cliargs import non_negative_float, non_negative_int, positive_int
from daisyd.learning.rewards import FORWARD_FORMS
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
    _register_pipeline(inner)
    _register_adaptation(inner)


def _register_adaptation(inner: argparse._SubParsersAction) -> None:
    from daisyd.planner.adaptation_experiment import SCENARIOS

    p = inner.add_parser("adaptation", help="goal tasks on other floors, around obstacles and with a dead joint, "
                                            "with and without adaptation and recovery",
                         description="Each scenario's goal tasks, per seed: floors of friction 0.3 beyond x = 2 m or "
                                     "beyond the 4 m x 4 m square around the start (a 1 deg slope rising towards +x), "
                                     "two obstacles on the line to each paper goal, one dead joint of each kind, and "
                                     "all three together; with the coarse models adapting to every cycle walked (and "
                                     "the library recovered first from a dead joint) and with the healthy models as "
                                     "fitted. Writes OUT/results.json, OUT/results.md and OUT/paths.png; recovered "
                                     "libraries in OUT/recovered are reused by the same command again.")
    p.add_argument("--seeds", type=non_negative_int, nargs="+", default=[0, 1, 2], help="seeds (default 0 1 2)")
    p.add_argument("--out", required=True, help="directory for results.json, results.md and paths.png")
    p.add_argument("--library", help="library with coarse models (default: the shipped sinusoid library)")
    p.add_argument("--scenarios", type=_names,
                   help=f"comma-separated subset of {', '.join(SCENARIOS)} (default: all)")
    p.add_argument("--tasks", type=_names, help="comma-separated subset of the paper's goal tasks (default: each "
                                                "scenario's own: all 7 on the floors, the 5 goals otherwise)")
    p.add_argument("--tracking-noise", type=non_negative_float, default=0.03, metavar="METRES",
                   help="tracker noise std, m (and rad for heading); default 0.03")
    p.add_argument("--max-cycles", type=positive_int, default=200, help="cycle cap per run (default 200)")
    p.add_argument("--recovery-samples", type=positive_int, default=None,
                   help="sample budget of each recovery from a dead joint (default: the recovery's, 5000)")
    p.add_argument("--recovery-iterations", type=positive_int, default=None,
                   help="most training iterations per re-trained primitive of a recovery (default: the recovery's, 3)")
    p.add_argument("--tuck", action="store_true",
                   help="recover with the tucked start too (forward with the damaged leg held up; off by default)")
    p.add_argument("--no-tuck-turns", dest="tuck_turns", action="store_false",
                   help="recover without the turns' tucked start (on by default)")
    p.add_argument("--workers", type=positive_int, default=1, help="local processes (default 1)")
    p.add_argument("--json", action="store_true", help="print the summary and every run (without paths) as JSON")
    p.set_defaults(func=_adaptation)


def _adaptation(args: argparse.Namespace) -> int:
    from daisyd.planner.adaptation_experiment import SCENARIOS, AdaptationConfig, Run, run_adaptation
    from daisyd.planner.experiment import TASKS

    cfg = AdaptationConfig(seeds=tuple(args.seeds), tasks=args.tasks or tuple(TASKS),
                           scenarios=args.scenarios or tuple(SCENARIOS), tracking_noise_m=args.tracking_noise,
                           max_cycles=args.max_cycles, recovery_tuck=args.tuck, recovery_tuck_turns=args.tuck_turns,
                           **({} if args.recovery_samples is None else {"recovery_samples": args.recovery_samples}),
                           **({} if args.recovery_iterations is None else
                              {"recovery_iterations": args.recovery_iterations}))
    library_dir = load_library(args.library, "sinusoid" if args.library is None else None)[1]
    command = "daisyd " + " ".join(shlex.quote(a) for a in sys.argv[1:])

    def progress(run: Run) -> None:
        print(f"{run.scenario} {run.task} seed {run.seed} {run.method}: {'reached' if run.success else run.state} "
              f"{run.final_distance_m:.2f} m, {run.cycles} cycles", file=sys.stderr, flush=True)

    results = run_adaptation(cfg, Path(args.out), library_dir, workers=args.workers, command=command,
                             progress=progress, log=lambda m: print(m, file=sys.stderr, flush=True))
    if args.json:
        runs = [{k: v for k, v in r.items() if k != "path"} for r in results["runs"]]
        print(json.dumps({"summary": results["summary"], "by_scenario": results["by_scenario"],
                          "recoveries": results["recoveries"], "runs": runs, "config": results["config"],
                          "wall_s": results["wall_s"]}))
    else:
        print((Path(args.out) / "results.md").read_text())
    return 0


def _register_pipeline(inner: argparse._SubParsersAction) -> None:
    p = inner.add_parser("pipeline", help="from scratch per seed: train forward and turn, fit, walk the goal tasks",
                         description="Per seed, from nothing: train forward, train turn on the forward run's data, "
                                     "fit the coarse models, run the paper's goal tasks; each seed in OUT/seed<S> "
                                     "(durable: the same command again resumes). Writes OUT/results.json and "
                                     "OUT/results.md.")
    p.add_argument("--seeds", type=non_negative_int, nargs="+", required=True, help="seeds to run, e.g. 0 1 2 3 4")
    p.add_argument("--controller", choices=["sinusoid", "nn"], default="sinusoid")
    p.add_argument("--out", required=True, help="directory for the seeds' libraries and runs, results.json, results.md")
    p.add_argument("--forward-iterations", type=positive_int, default=14,
                   help="forward iterations of 1,000 training and 300 validation samples (default 14: 19,700 samples "
                        "with its 5 validated initial draws)")
    p.add_argument("--turn-iterations", type=positive_int, default=10,
                   help="turn iterations (default 10: 14,500 samples with its 5 validated initial draws)")
    p.add_argument("--cycles-per-iteration", type=positive_int, default=None,
                   help="training cycles of 100 samples per iteration (default: the training default, 10)")
    p.add_argument("--eval-cycles", type=positive_int, default=10,
                   help="test cycles per evaluation of a primitive (default 10)")
    p.add_argument("--coarse-cycles", type=positive_int, default=50,
                   help="cycles to fit the coarse models from (default 50)")
    p.add_argument("--tasks", type=_names, help="comma-separated subset of the goal tasks (default: all 7)")
    p.add_argument("--max-cycles", type=positive_int, default=120, help="cycle cap per goal task (default 120)")
    p.add_argument("--tracking-noise", type=non_negative_float, default=0.03, metavar="METRES",
                   help="tracker noise std while fitting and walking to goals, m (and rad); default 0.03")
    p.add_argument("--no-adapt", action="store_true",
                   help="walk the goal tasks on the coarse models as fitted (default: adapting them to every "
                        "cycle walked, as daisyd goto and the daemon do)")
    p.add_argument("--forward-form", choices=list(FORWARD_FORMS), default=None,
                   help="forward's reward form (daisyd.learning.rewards.RewardConfig.forward_form; default: the "
                        "controller's own, daisyd.learning.train.FORWARD_FORM: mixed for the sinusoid, drift for "
                        "the network)")
    p.add_argument("--turn-from-forward", action="store_true",
                   help="the turn's initial candidates include one made from the seed's forward gait "
                        "(daisyd.learning.train.turn_from_forward; sinusoid only)")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="local processes, one seed each (default: the number of cores)")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run each seed as a Ray task on the cluster at ADDRESS (auto, local, HOST:PORT, ray://HOST:PORT)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=_pipeline)


def _pipeline(args: argparse.Namespace) -> int:
    from daisyd.planner.experiment import TASKS
    from daisyd.planner.pipeline import PipelineConfig, check_ray_address, run_pipeline

    if args.ray is not None:
        check_ray_address(args.ray)
    if args.ray is not None and args.workers is not None:
        raise ValueError("--workers is for local processes; on Ray each seed is a task of one CPU")
    command = "daisyd " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    cfg = PipelineConfig(seeds=tuple(args.seeds), controller=args.controller,
                         forward_iterations=args.forward_iterations, turn_iterations=args.turn_iterations,
                         coarse_cycles=args.coarse_cycles, tasks=args.tasks or tuple(TASKS),
                         max_cycles=args.max_cycles, tracking_noise_m=args.tracking_noise,
                         eval_cycles=args.eval_cycles, cycles_per_iteration=args.cycles_per_iteration,
                         adapt=not args.no_adapt, forward_form=args.forward_form,
                         turn_from_forward=args.turn_from_forward, command=command)
    results = run_pipeline(cfg, Path(args.out), workers=args.workers, ray_address=args.ray)
    if args.json:
        print(json.dumps({"seeds": results["seeds"], "summary": results["summary"], "config": results["config"],
                          "wall_s": results["wall_s"]}))
    else:
        print((Path(args.out) / "results.md").read_text())
    return 0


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
