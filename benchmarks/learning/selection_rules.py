"""Which iteration each stored run keeps under the selection rule in force and under the ones before
it, read from the learning curves the training benchmarks committed (``results/**/*.json`` written by
``train_primitives.py``: every iteration's validation figures beside its test figures), and from run
directories (``samples.sqlite``, as a pipeline leaves them) given on the command line.

Every rule sees the same validations, scored with today's :func:`validation_score`:

- ``within_limits`` (the first): the best score among the iterations validated within every margin
  (tilt, forward's expected drift or the turn's body motion), or the best score of all when none is;
- ``most_limits`` (the second): the best score among the iterations that met the most of the three
  limits, the primitive's speed or rate among them;
- ``most_limits_then_purpose`` (now, :func:`select_iteration`): as the second, and among those that met
  as many, the ones that met the speed or rate first.

For each rule: the runs whose kept iteration's *test* figures meet the primitive's target, and the
median kept headline (m/s or clockwise rad per cycle). The test figures are read only to report. Beside
them, ``at_target_any_iteration``: the runs with at least one iteration whose test meets the target, the
most that any choice from validations could keep (a judge that saw the test itself); the runs short of
it are the ones a better judge could have given the target, the rest are the learning's to win.

    .venv/bin/python benchmarks/learning/selection_rules.py [FILE.json | RUN_DIR ...] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from train_primitives import headline, meets_target  # a sibling script: run this file as a script

from daisyd.learning.evaluate import EvalResult
from daisyd.learning.storage import read_run
from daisyd.learning.validation import (
    figures_of,
    limits_met,
    select_iteration,
    validated,
    validation_score,
    within_limits,
)

RESULTS = Path(__file__).resolve().parent / "results"
Rule = Callable[[Sequence[dict[str, Any]], int, str], int]


def within_limits_rule(rows: Sequence[dict[str, Any]], last: int, primitive: str) -> int:
    """The iteration the first rule kept (see the module docstring)."""
    scored = validated(rows)
    if not scored:
        return last
    inside = [(s, i) for s, i, e in scored if e is not None and within_limits(primitive, e)]
    return max(inside or [(s, i) for s, i, _ in scored])[1]


def most_limits_rule(rows: Sequence[dict[str, Any]], last: int, primitive: str) -> int:
    """The iteration the second rule kept: the most limits met, then the best score."""
    scored = validated(rows)
    if not scored:
        return last
    return max((0 if e is None else limits_met(primitive, e), s, i) for s, i, e in scored)[2]


RULES: dict[str, Rule] = {"within_limits": within_limits_rule, "most_limits": most_limits_rule,
                          "most_limits_then_purpose": lambda rows, last, p: select_iteration(rows, last, p)[0]}
NOW = "most_limits_then_purpose"


def _rows(primitive: str, curve: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """A stored curve as the selection reads it: each iteration's validation entry, scored again."""
    rows = []
    for k, point in enumerate(curve, start=1):
        validation = {key.removeprefix("validation_"): v for key, v in point.items()
                      if key.startswith("validation_") and key not in ("validation_score", "validation_samples")}
        rows.append({"iteration": k, "validation": _rescored(primitive, validation)})
    return rows


def _rescored(primitive: str, validation: dict[str, Any] | None) -> dict[str, Any] | None:
    figures = figures_of(validation) if isinstance(validation, dict) else None
    if figures is None or validation is None:
        return None
    score = validation_score(primitive, figures)
    return {**validation, "score": score if math.isfinite(score) else None}


def _test(point: dict[str, Any] | None) -> dict[str, Any] | None:
    names = {f for f in EvalResult.__dataclass_fields__}
    e = {k: v for k, v in (point or {}).items() if k in names}
    return e if {"speed_m_s", "heading_change_rad_per_cycle", "falls"} <= e.keys() else None


def _run(label: str, primitive: str, controller: Any, seed: Any, rows: list[dict[str, Any]],
         tests: list[dict[str, Any] | None]) -> dict[str, Any] | None:
    """What every rule keeps of one run's ``rows`` (validations) and ``tests`` (test figures)."""
    if not rows or any(t is None for t in tests) or not any(r["validation"] for r in rows):
        return None
    kept = {}
    for rule, choose in RULES.items():
        iteration = choose(rows, len(rows), primitive)
        e = tests[iteration - 1]
        assert e is not None
        kept[rule] = {"iteration": iteration, "headline": round(headline(primitive, e), 4),
                      "at_target": meets_target(primitive, e), "test": e}
    return {"file": label, "primitive": primitive, "controller": controller, "seed": seed, "iterations": len(rows),
            **kept, "any_iteration_at_target": any(meets_target(primitive, t) for t in tests if t is not None)}


def runs_in(path: Path) -> list[dict[str, Any]]:
    """Each run of one results file, or the run directory ``path``: its primitive, seed and what each
    rule keeps."""
    if (path / "samples.sqlite").is_file():
        return _runs_in_dir(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return []
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list):
        return []
    primitive = (data.get("summary") or {}).get("primitive")
    if primitive not in ("forward", "turn"):
        return []
    label = str(path.relative_to(RESULTS) if path.is_relative_to(RESULTS) else path)
    out = []
    for run in data["runs"]:
        curve = run.get("curve") or []
        found = _run(label, primitive, (data.get("summary") or {}).get("controller"), run.get("seed"),
                     _rows(primitive, curve), [_test(p) for p in curve])
        out += [found] if found else []
    return out


def _runs_in_dir(path: Path) -> list[dict[str, Any]]:
    config, stored = read_run(path)
    primitive = config["primitive"]
    rows = [{"iteration": int(d["iteration"]), "validation": _rescored(primitive, d.get("validation"))} for d in stored]
    found = _run(str(path), primitive, config.get("controller"), config.get("seed"), rows,
                 [_test(d.get("eval")) for d in stored])
    return [found] if found else []


def summary(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for primitive in ("forward", "turn"):
        mine = [r for r in runs if r["primitive"] == primitive]
        if not mine:
            continue
        out[primitive] = {
            "runs": len(mine),
            **{f"at_target_{rule}": sum(r[rule]["at_target"] for r in mine) for rule in RULES},
            "at_target_any_iteration": sum(r["any_iteration_at_target"] for r in mine),
            **{f"median_headline_{rule}": round(float(np.median([r[rule]["headline"] for r in mine])), 4)
               for rule in RULES},
        }
        for rule in RULES:
            if rule == NOW:
                continue
            out[primitive][f"against_{rule}"] = {
                "kept_another_iteration": sum(r[rule]["iteration"] != r[NOW]["iteration"] for r in mine),
                "gained_target": sum(r[NOW]["at_target"] and not r[rule]["at_target"] for r in mine),
                "lost_target": sum(r[rule]["at_target"] and not r[NOW]["at_target"] for r in mine)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", type=Path, nargs="*",
                    help="results files or run directories (default: every results file under results/)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    paths = args.paths or sorted(RESULTS.rglob("*.json"))
    runs = [r for f in paths for r in runs_in(f)]
    result = {"summary": summary(runs), "runs": runs}
    if args.json:
        print(json.dumps(result, indent=1))
        return
    for r in runs:
        kept = [r[rule] for rule in RULES]
        if len({k["iteration"] for k in kept}) > 1:
            print(f"{r['file']} seed {r['seed']} ({r['primitive']}): " + " -> ".join(
                f"{k['iteration']} {k['headline']:.3f}{' *' if k['at_target'] else ''}" for k in kept))
    for primitive, s in result["summary"].items():
        print(primitive, s)


if __name__ == "__main__":
    main()
