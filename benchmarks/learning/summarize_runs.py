"""Summarise training runs from their run directories: learning curves over seeds, the fewest samples
at which the target holds, wall time per 1,000 samples. Reads each run's ``samples.sqlite``
(every iteration's row holds the test-period evaluation made after it).

    .venv/bin/python benchmarks/learning/summarize_runs.py forward RUN_DIR [RUN_DIR ...] \
        --out benchmarks/learning/results/forward_sinusoid
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
from train_primitives import meets_target, plot  # a sibling script: run this file as a script

from daisyd.learning.storage import SampleStore


def summarize(primitive: str, run_dirs: list[Path]) -> dict[str, Any]:
    runs = []
    for d in run_dirs:
        store = SampleStore(d / "samples.sqlite")
        config = store.get_meta("config")
        rows = store.iterations()
        samples = store.count_samples()
        store.close()
        if not rows:
            continue
        first = next((r["samples"] for r in rows if meets_target(primitive, r["eval"])), None)
        best = max(rows, key=lambda r: (r["eval"]["speed_m_s"] if primitive == "forward"
                                        else -r["eval"]["heading_change_rad_per_cycle"]))
        runs.append({
            "run_dir": str(d), "seed": config["seed"], "controller": config["controller"],
            "iterations": len(rows), "samples": samples, "wall_s": rows[-1]["wall_s"],
            "wall_s_per_1000_samples": round(1000 * rows[-1]["wall_s"] / rows[-1]["samples"], 1),
            "first_samples_at_target": first, "final_eval": rows[-1]["eval"],
            "best": {"samples": best["samples"], **best["eval"]},
            "curve": [{"samples": r["samples"], "return": r["return"], **r["eval"]} for r in rows],
        })
    firsts = [r["first_samples_at_target"] for r in runs]
    return {"summary": {
        "primitive": primitive, "runs": len(runs), "runs_at_target": sum(f is not None for f in firsts),
        "fewest_samples_at_target": min((f for f in firsts if f is not None), default=None),
        "median_wall_s_per_1000_samples": float(np.median([r["wall_s_per_1000_samples"] for r in runs])),
        "final": [{"seed": r["seed"], "samples": r["samples"], **{k: r["final_eval"][k] for k in (
            "speed_m_s", "lateral_drift_ratio", "heading_change_rad_per_cycle", "displacement_m_per_cycle",
            "max_tilt_rad", "falls")}} for r in runs],
    }, "runs": runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("primitive", choices=["forward", "turn"])
    ap.add_argument("run_dirs", type=Path, nargs="+")
    ap.add_argument("--out", type=Path, required=True, help="output stem: writes STEM.json and STEM.png")
    args = ap.parse_args()
    result = summarize(args.primitive, args.run_dirs)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    plot(result["runs"], args.primitive, args.out.with_suffix(".png"))
    print(json.dumps(result["summary"], indent=1))


if __name__ == "__main__":
    main()
