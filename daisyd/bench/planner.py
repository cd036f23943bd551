"""``daisyd bench planner``: wall time of one MPC decision (exhaustive search over all |L|^H primitive
sequences of the coarse models) at horizon 3 and 6, with the paper's library of 4 primitives."""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from daisyd.planner.coarse import CoarseModels
from daisyd.planner.mpc import CoarsePlanner

#: Deltas of the size the simulated primitives make (m, m, rad per cycle); the timing does not depend on them.
_DELTAS = np.array([[0.35, 0.0, 0.05], [0.02, 0.0, -0.9], [0.02, 0.0, 0.9], [0.0, 0.0, 0.0]])


def time_decisions(horizon: int, decisions: int, orientation_weight: float = 0.0, seed: int = 0) -> dict[str, float]:
    """Median, 99th percentile and max wall time (ms) of ``decisions`` planning calls from random poses."""
    models = CoarseModels(("forward", "turn_right", "turn_left", "stand"), _DELTAS, np.zeros((4, 3)),
                          np.ones(4, dtype=int), 1.0)
    planner = CoarsePlanner(models, horizon, orientation_weight)
    rng = np.random.default_rng(seed)
    starts = rng.uniform([-5, -5, -np.pi], [5, 5, np.pi], (decisions, 3))
    goals = rng.uniform(-12, 12, (decisions, 2))
    planner.plan(starts[0], goals[0])  # warm caches
    times = np.empty(decisions)
    for i in range(decisions):
        t0 = time.perf_counter()
        planner.plan(starts[i], goals[i])
        times[i] = time.perf_counter() - t0
    ms = times * 1e3
    return {"sequences": int(len(planner.search.sequences)), "median_ms": round(float(np.median(ms)), 4),
            "p99_ms": round(float(np.percentile(ms, 99)), 4), "max_ms": round(float(ms.max()), 4)}


def run(decisions: int = 2000) -> dict[str, dict[str, float]]:
    return {"H3": time_decisions(3, decisions), "H6": time_decisions(6, max(50, decisions // 10)),
            "H3_orientation": time_decisions(3, decisions, orientation_weight=0.5)}


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("planner", help="MPC decision time at horizon 3 and 6")
    parser.add_argument("--decisions", type=int, default=2000, help="decisions timed at H=3 (H=6: a tenth)")
    parser.add_argument("--json", action="store_true", help="print only the JSON figures")
    parser.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    if args.decisions < 1:
        raise ValueError("--decisions must be >= 1")
    figures = run(args.decisions)
    if args.json:
        print(json.dumps(figures))
    else:
        for key, f in figures.items():
            print(f"{key}: {f['sequences']} sequences, median {f['median_ms']:.3f} ms, "
                  f"p99 {f['p99_ms']:.3f} ms, max {f['max_ms']:.3f} ms per decision")
    return 0
