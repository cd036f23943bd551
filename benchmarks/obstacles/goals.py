"""The paper's five goals with two obstacles on the straight line from the start, in the simulator.

    .venv/bin/python benchmarks/obstacles/goals.py [--seeds 0 1 2] [--radius 0.3] [--tracking-noise 0.03]
        [--margin M] [--max-cycles 200] [--workers 2] [--straight] [--json]

For each goal of the paper's simulation experiment ((5, 0), (5, 5), (0, 5), (-5, 5), (-5, 0) from the
origin), two round obstacles of ``--radius`` stand with their centres on the straight line from the start
to the goal, at a third and two thirds of the way. The shipped library (``daisyd/default_library``) walks
there with the planner keeping the body clear of them (``daisyd goto --obstacle``'s path); per goal and
seed: reached (within the runner's 0.3 m), cycles, collisions (contacts begun between the robot and the
obstacles' solids, PyBullet's contact points) and the closest the body centre came to an obstacle's edge.
Prints a Markdown table (or JSON) with the totals. ``--straight``: the baseline, the same hard clearance
with the straight distance to the goal as the cost (``KeepOut(detour=False)``).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import os
from typing import Any

import numpy as np

GOALS = [(5.0, 0.0), (5.0, 5.0), (0.0, 5.0), (-5.0, 5.0), (-5.0, 0.0)]


def run_one(goal: tuple[float, float], seed: int, radius: float, noise: float, margin: float | None,
            max_cycles: int, detour: bool) -> dict[str, Any]:
    import torch

    torch.set_num_threads(1)
    from daisyd.obstacles import DEFAULT_MARGIN_M
    from daisyd.planner.adaptation_experiment import obstacles_for
    from daisyd.planner.runner import coarse_models_for, load_library, run_goal_episode

    library, _ = load_library(None, "sinusoid")
    models = coarse_models_for(library)
    zones = obstacles_for(goal, radius)
    result = run_goal_episode(library, models, [goal], tracking_noise_m=noise, max_cycles=max_cycles, seed=seed,
                              obstacles=zones, obstacle_margin_m=DEFAULT_MARGIN_M if margin is None else margin,
                              obstacle_detour=detour)
    fine = np.asarray(result.fine_path)
    edge = min(float(np.min(np.hypot(fine[:, 0] - z.x, fine[:, 1] - z.y))) - z.radius for z in zones)
    return {"goal": list(goal), "seed": seed, "reached": result.reached, "state": result.state,
            "cycles": result.cycles, "collisions": result.collisions,
            "final_distance_m": round(result.final_distance_m, 3), "closest_edge_m": round(edge, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--radius", type=float, default=0.3, help="obstacle radius (m)")
    ap.add_argument("--tracking-noise", type=float, default=0.03)
    ap.add_argument("--margin", type=float, default=None, help="planner margin beyond the body radius (m)")
    ap.add_argument("--max-cycles", type=int, default=200)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--straight", action="store_true", help="score the straight distance (the baseline)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    from daisyd.planner.adaptation_experiment import obstacles_for

    jobs = [(g, s) for g in GOALS for s in args.seeds]
    with concurrent.futures.ProcessPoolExecutor(args.workers) as pool:
        futures = [pool.submit(run_one, g, s, args.radius, args.tracking_noise, args.margin, args.max_cycles,
                               not args.straight)
                   for g, s in jobs]
        rows = [f.result() for f in futures]
    total = {"runs": len(rows), "reached": sum(r["reached"] for r in rows),
             "collisions": sum(r["collisions"] for r in rows),
             "cycles_median": float(np.median([r["cycles"] for r in rows])),
             "closest_edge_m": min(r["closest_edge_m"] for r in rows)}
    if args.json:
        print(json.dumps({"rows": rows, "total": total}))
        return
    print("| goal | obstacles (x, y, r) | seed | reached | cycles | collisions | final distance (m) | closest edge (m) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        obs = "; ".join(f"({c.x:.2f}, {c.y:.2f}, {c.radius:g})" for c in obstacles_for(r["goal"], args.radius))
        print(f"| ({r['goal'][0]:g}, {r['goal'][1]:g}) | {obs} | {r['seed']} | {'yes' if r['reached'] else r['state']} "
              f"| {r['cycles']} | {r['collisions']} | {r['final_distance_m']:.3f} | {r['closest_edge_m']:.3f} |")
    print(f"\nreached {total['reached']}/{total['runs']}, collisions {total['collisions']}, median cycles "
          f"{total['cycles_median']:g}, closest approach of the body centre to an obstacle's edge "
          f"{total['closest_edge_m']:.3f} m (body radius {body():.3f} m)")
    if not math.isfinite(total["closest_edge_m"]):
        raise SystemExit(1)


def body() -> float:
    from daisyd.obstacles import body_radius

    return body_radius()


if __name__ == "__main__":
    main()
