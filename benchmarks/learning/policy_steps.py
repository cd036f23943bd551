"""How far each SAC update moved a run's policy, iteration by iteration: the gait's change (the joint
targets of the policy's mean over one cycle, before and after the update) and the KL divergence it
is from the old policy at the run's spread, beside what the new mean validated. Reads a run's
``samples.sqlite`` (every update keeps its primitive and its row).

    .venv/bin/python benchmarks/learning/policy_steps.py RUN_DIR [RUN_DIR ...] [--json]

The KL is the per-sample one the penalty sees, ``sum_j (dq_j)^2 / (2 std^2)`` averaged over the
cycle's phases, with the iteration's mean spread ``std`` (the spread's own change is left out).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from daisyd import robot
from daisyd.learning.storage import SampleStore
from daisyd.library import FORMAT, PrimitiveLibrary

#: Phases at which the gaits are compared.
PHASES = np.arange(100) / 100


def gait(entry: dict[str, Any]) -> np.ndarray:
    """A stored primitive (``{"kind", "config"}``) -> its joint targets (len(PHASES), 18), rad."""
    prim = PrimitiveLibrary.from_json({"format": FORMAT, "primitives": {"p": entry}}).primitives["p"]
    return prim.evaluate(PHASES, robot.STAND_POSE)[0]


def steps(run_dir: Path) -> dict[str, Any]:
    store = SampleStore(run_dir / "samples.sqlite")
    try:
        config = store.get_meta("config") or {}
        rows = {r["iteration"]: r for r in store.iterations()}
        gaits = {i: gait(e) for i in rows if (e := store.get_meta(f"primitive:{i}")) is not None}
    finally:
        store.close()
    out = []
    for i in sorted(gaits):
        if i - 1 not in gaits:
            continue
        dq = gaits[i] - gaits[i - 1]
        std = float(rows[i].get("std_mean_rad") or float("nan"))
        val = rows[i].get("validation") or {}
        out.append({"iteration": i, "rms_step_rad": round(float(np.sqrt((dq ** 2).mean())), 4),
                    "max_step_rad": round(float(np.abs(dq).max()), 4), "std_rad": round(std, 4),
                    "kl": round(float((dq ** 2).sum(axis=1).mean() / (2 * std ** 2)), 3),
                    "validated_speed_m_s": val.get("speed_m_s"),
                    "validated_turn_rad_per_cycle": val.get("heading_change_rad_per_cycle"),
                    "validated_tilt_rad": val.get("max_tilt_rad")})
    return {"run_dir": str(run_dir), "primitive": config.get("primitive"), "seed": config.get("seed"),
            "steps": out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+", type=Path)
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args()
    runs = [steps(d) for d in args.run_dirs]
    if args.json:
        print(json.dumps(runs, indent=1))
        return
    for run in runs:
        print(f"{run['run_dir']} ({run['primitive']}, seed {run['seed']})")
        print("  it  rms step rad  max step rad  KL     std rad  validated m/s  rad/cycle  tilt rad")
        for s in run["steps"]:
            fig = [s[k] if s[k] is not None else float("nan") for k in
                   ("validated_speed_m_s", "validated_turn_rad_per_cycle", "validated_tilt_rad")]
            print(f"  {s['iteration']:2d}  {s['rms_step_rad']:12.4f}  {s['max_step_rad']:12.3f}  {s['kl']:5.2f}"
                  f"  {s['std_rad']:7.3f}  {fig[0]:13.3f}  {fig[1]:9.3f}  {fig[2]:8.3f}")


if __name__ == "__main__":
    main()
