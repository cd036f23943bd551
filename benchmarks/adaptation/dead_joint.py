"""Samples to recover from a dead joint, and the paper's goals reached after.

For one dead joint: the shipped library's first walk finds it (``stop_on_damage``), recovery
(:func:`daisyd.planner.recovery.recover`) re-fits and re-trains within the budget, then every task
is walked on the damaged robot with the recovered library (adapting, as ``daisyd goto`` does), and,
with ``--baseline``, with the library as shipped (its healthy models, adapting: no recovery). The
result (JSON) is rewritten after every walk, so that a run cut short keeps what it did.

    nice -n 15 .venv/bin/python benchmarks/adaptation/dead_joint.py front_left_shoulder:limp \\
        --out benchmarks/adaptation/dead_joint --baseline
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from daisyd.library import SHIPPED_LIBRARY, PrimitiveLibrary
from daisyd.planner.adapt import AdaptConfig
from daisyd.planner.coarse import CoarseModels
from daisyd.planner.experiment import TASKS
from daisyd.planner.recovery import RecoveryConfig, recover
from daisyd.planner.runner import run_goal_episode
from daisyd.sim.damage import DeadJoint, parse_dead_joint

PAPER_GOALS = ("goal_5_0", "goal_5_5", "goal_0_5", "goal_-5_5", "goal_-5_0")
SUCCESS_M = 0.5


def _walk(library: PrimitiveLibrary, models: CoarseModels, task: str, dead: DeadJoint, args: argparse.Namespace,
          ) -> dict[str, Any]:
    t0 = time.perf_counter()
    r = run_goal_episode(library, models, TASKS[task], tracking_noise_m=args.tracking_noise, seed=args.seed,
                         max_cycles=args.max_cycles, adapt=AdaptConfig(), dead_joint=dead)
    return {"task": task, "reached": bool(r.final_distance_m <= SUCCESS_M), "runner_state": r.state,
            "final_distance_m": round(r.final_distance_m, 3), "cycles": r.cycles,
            "wall_s": round(time.perf_counter() - t0, 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("dead_joint", type=parse_dead_joint, metavar="NAME[:limp|locked]")
    parser.add_argument("--library", default=str(SHIPPED_LIBRARY))
    parser.add_argument("--budget", type=int, default=RecoveryConfig().max_samples)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="+", default=list(PAPER_GOALS), choices=sorted(TASKS))
    parser.add_argument("--max-cycles", type=int, default=200)
    parser.add_argument("--tracking-noise", type=float, default=0.03)
    parser.add_argument("--baseline", action="store_true", help="also walk with the library as shipped")
    parser.add_argument("--out", required=True, help="directory for <joint>.json")
    args = parser.parse_args()
    import torch

    # One thread: two of torch's beside the simulator, on a shared machine, wait on each other (the pipeline's rule).
    torch.set_num_threads(1)
    dead: DeadJoint = args.dead_joint
    library = PrimitiveLibrary.load(args.library)
    healthy = CoarseModels.from_library(library)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{dead.name}_{dead.mode}.json"
    lib_name = Path(args.library).resolve()
    with contextlib.suppress(ValueError):  # the shipped library: named relative to the repository
        lib_name = lib_name.relative_to(Path(__file__).resolve().parents[2])
    result: dict[str, Any] = {"dead_joint": dead.to_text(), "library": str(lib_name), "library_version": library.version,
                              "budget": args.budget, "seed": args.seed, "command": "benchmarks/adaptation/dead_joint.py "
                              + " ".join(sys.argv[1:])}

    def save() -> None:
        path.write_text(json.dumps(result, indent=1) + "\n")

    t0 = time.perf_counter()
    first = run_goal_episode(library, healthy, TASKS[args.tasks[0]], tracking_noise_m=args.tracking_noise,
                             seed=args.seed, max_cycles=args.max_cycles, adapt=AdaptConfig(), dead_joint=dead,
                             stop_on_damage=True)
    result["detection"] = {"events": first.damage, "cycles_before": first.cycles}
    with tempfile.TemporaryDirectory(prefix="dead-joint-") as work:
        rec = recover(library, dead, Path(work) / "library", Path(work) / "runs",
                      RecoveryConfig(max_samples=args.budget, seed=args.seed),
                      log=lambda m: print(m, file=sys.stderr, flush=True))
    result["recovery"] = {**rec.summary(), "wall_s": round(time.perf_counter() - t0, 1)}
    result["after"] = []
    save()
    for task in args.tasks:
        result["after"].append(_walk(rec.library, rec.models, task, dead, args))
        save()
    if args.baseline:
        result["baseline"] = []
        for task in args.tasks:
            result["baseline"].append(_walk(library, healthy, task, dead, args))
            save()
    reached = sum(w["reached"] for w in result["after"])
    print(f"{dead.to_text()}: recovered in {rec.samples} samples; after: {reached}/{len(args.tasks)} reached"
          + ("" if not args.baseline else
             f"; shipped library: {sum(w['reached'] for w in result['baseline'])}/{len(args.tasks)}"))
    return 0 if math.isfinite(rec.samples) else 1


if __name__ == "__main__":
    raise SystemExit(main())
