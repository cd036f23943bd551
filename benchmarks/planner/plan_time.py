"""Time of one planning decision against the horizon, over the shipped library's coarse models.

    .venv/bin/python benchmarks/planner/plan_time.py [--repeats 5] [--json]

Prints, per horizon 1-9, the sequences searched and the median wall time of one
``CoarsePlanner.plan`` (ms), and whether :data:`daisyd.planner.mpc.MAX_PLAN_SEQUENCES` allows it.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import daisyd
from daisyd.library import PrimitiveLibrary
from daisyd.planner.coarse import CoarseModels
from daisyd.planner.mpc import MAX_PLAN_SEQUENCES, CoarsePlanner


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    library = PrimitiveLibrary.load(Path(daisyd.__file__).parent / "default_library")
    models = CoarseModels.from_library(library)
    k = len(models.names)
    rows = []
    for h in range(1, 10):
        n = k ** h
        allowed = n <= MAX_PLAN_SEQUENCES
        planner = CoarsePlanner(models, h, switch_cost_m=0.1) if allowed else None
        times = []
        if planner is not None:
            for _ in range(args.repeats):
                t = time.perf_counter()
                planner.plan(np.array([0.0, 0.0, 0.3]), np.array([5.0, 2.0]), "forward")
                times.append((time.perf_counter() - t) * 1e3)
        rows.append({"horizon": h, "sequences": n, "allowed": allowed,
                     "plan_ms_median": round(float(np.median(times)), 3) if times else None})
    if args.json:
        print(json.dumps({"primitives": k, "max_plan_sequences": MAX_PLAN_SEQUENCES, "rows": rows}))
        return
    print(f"{k} primitives; at most {MAX_PLAN_SEQUENCES:,} sequences per search")
    for r in rows:
        t = f"{r['plan_ms_median']:.2f} ms" if r["plan_ms_median"] is not None else "refused"
        print(f"horizon {r['horizon']}: {r['sequences']:>9,} sequences  {t}")


if __name__ == "__main__":
    main()
