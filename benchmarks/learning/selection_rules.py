"""Which iteration each stored run keeps under the selection rule in force and under the one before
it, read from the learning curves the training benchmarks committed (``results/**/*.json`` written by
``train_primitives.py``: every iteration's validation figures beside its test figures).

Both rules see the same validations, scored with today's :func:`validation_score`:

- ``within_limits`` (before): the best score among the iterations validated within every margin
  (tilt, forward's expected drift or the turn's body motion), or the best score of all when none is;
- ``most_limits`` (now, :func:`select_iteration`): the best score among the iterations that met the
  most of the three limits, the primitive's speed or rate among them.

For each rule: the runs whose kept iteration's *test* figures meet the primitive's target, and the
median kept headline (m/s or clockwise rad per cycle). The test figures are read only to report.

    .venv/bin/python benchmarks/learning/selection_rules.py [FILE.json ...] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from train_primitives import headline, meets_target  # a sibling script: run this file as a script

from daisyd.learning.evaluate import EvalResult
from daisyd.learning.validation import figures_of, select_iteration, validation_score, within_limits

RESULTS = Path(__file__).resolve().parent / "results"


def previous_rule(rows: Sequence[dict[str, Any]], last: int, primitive: str) -> int:
    """The iteration the rule before the present one kept (see the module docstring)."""
    scored = [(float(r["validation"]["score"]), int(r["iteration"]), figures_of(r["validation"])) for r in rows
              if isinstance(r.get("validation"), dict) and r["validation"].get("score") is not None
              and math.isfinite(r["validation"]["score"])]
    if not scored:
        return last
    inside = [(s, i) for s, i, e in scored if e is not None and within_limits(primitive, e)]
    return max(inside or [(s, i) for s, i, _ in scored])[1]


def _rows(primitive: str, curve: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """A stored curve as the selection reads it: each iteration's validation entry, scored again."""
    rows = []
    for k, point in enumerate(curve, start=1):
        validation = {key.removeprefix("validation_"): v for key, v in point.items()
                      if key.startswith("validation_") and key not in ("validation_score", "validation_samples")}
        figures = figures_of(validation)
        if figures is not None:
            score = validation_score(primitive, figures)
            validation["score"] = score if math.isfinite(score) else None
        rows.append({"iteration": k, "validation": validation if figures is not None else None})
    return rows


def _test(point: dict[str, Any]) -> dict[str, Any] | None:
    names = {f for f in EvalResult.__dataclass_fields__}
    e = {k: v for k, v in point.items() if k in names}
    return e if {"speed_m_s", "heading_change_rad_per_cycle", "falls"} <= e.keys() else None


def runs_in(path: Path) -> list[dict[str, Any]]:
    """Each run of one results file: its primitive, seed and what either rule keeps."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return []
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list):
        return []
    primitive = (data.get("summary") or {}).get("primitive")
    if primitive not in ("forward", "turn"):
        return []
    out = []
    for run in data["runs"]:
        curve = run.get("curve") or []
        tests = [_test(p) for p in curve]
        if not curve or any(t is None for t in tests):
            continue
        rows = _rows(primitive, curve)
        if not any(r["validation"] for r in rows):
            continue
        before = previous_rule(rows, len(rows), primitive)
        now, _ = select_iteration(rows, len(rows), primitive)
        kept = {}
        for rule, iteration in (("within_limits", before), ("most_limits", now)):
            e = tests[iteration - 1]
            assert e is not None
            kept[rule] = {"iteration": iteration, "headline": round(headline(primitive, e), 4),
                          "at_target": meets_target(primitive, e), "test": e}
        out.append({"file": str(path.relative_to(RESULTS) if path.is_relative_to(RESULTS) else path),
                    "primitive": primitive, "controller": (data.get("summary") or {}).get("controller"),
                    "seed": run.get("seed"), "iterations": len(rows), **kept})
    return out


def summary(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for primitive in ("forward", "turn"):
        mine = [r for r in runs if r["primitive"] == primitive]
        if not mine:
            continue
        changed = [r for r in mine if r["within_limits"]["iteration"] != r["most_limits"]["iteration"]]
        out[primitive] = {
            "runs": len(mine), "kept_another_iteration": len(changed),
            **{f"at_target_{rule}": sum(r[rule]["at_target"] for r in mine) for rule in ("within_limits", "most_limits")},
            **{f"median_headline_{rule}": round(float(np.median([r[rule]["headline"] for r in mine])), 4)
               for rule in ("within_limits", "most_limits")},
            "gained_target": sum(r["most_limits"]["at_target"] and not r["within_limits"]["at_target"] for r in mine),
            "lost_target": sum(r["within_limits"]["at_target"] and not r["most_limits"]["at_target"] for r in mine),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("files", type=Path, nargs="*", help="results files (default: every one under results/)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    files = args.files or sorted(RESULTS.rglob("*.json"))
    runs = [r for f in files for r in runs_in(f)]
    result = {"summary": summary(runs), "runs": runs}
    if args.json:
        print(json.dumps(result, indent=1))
        return
    for r in runs:
        a, b = r["within_limits"], r["most_limits"]
        if a["iteration"] != b["iteration"]:
            print(f"{r['file']} seed {r['seed']} ({r['primitive']}): iteration {a['iteration']} "
                  f"{a['headline']:.3f}{' *' if a['at_target'] else ''} -> {b['iteration']} "
                  f"{b['headline']:.3f}{' *' if b['at_target'] else ''}")
    for primitive, s in result["summary"].items():
        print(primitive, s)


if __name__ == "__main__":
    main()
