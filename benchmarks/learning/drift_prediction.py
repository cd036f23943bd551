"""How well two validation cycles predict the sideways drift of the ten test cycles, over stored
forward runs: the motion one cycle repeats, composed (``expected_drift_ratio``), against the sum
of the measured drift and the turn's share without the sides (how figures stored without their
sideways motion are still read).

For every validated iteration of every forward run given whose test evaluation walked over
``--min-speed``, the validation cycles' figures are measured again from the stored tracked poses
(``validation_figures``) and both predictions compared with the test's drift; then how often the
drift limit the selection applies (``DRIFT_LIMIT``) agrees with the drift target (0.10). With
``--reselect``, also which iteration each run keeps when its validations are scored again with
the composed drift, against the one it kept, and their test figures.

    .venv/bin/python benchmarks/learning/drift_prediction.py RUN_DIR_OR_SAMPLES_DB ... [--reselect] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sqlite3
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from daisyd.control import CycleRecord, Sample
from daisyd.learning.evaluate import EvalResult
from daisyd.learning.storage import blob_to_state
from daisyd.learning.validation import (
    DRIFT_LIMIT,
    expected_drift_ratio,
    select_iteration,
    validation_figures,
    validation_score,
)
from daisyd.planner.pipeline import TARGETS


def _records(db: sqlite3.Connection, iteration: int) -> list[CycleRecord]:
    """The last validation of ``iteration`` (warm-up and measured cycles) as the session saw it."""
    cycles = db.execute("SELECT id, primitive, period_s, start, end_state FROM cycles WHERE iteration = ? "
                        "AND purpose = 'validate' AND complete = 1 ORDER BY id", (iteration,)).fetchall()
    out = []
    for cid, primitive, period, start, end in cycles:
        samples = [Sample(k, phase, blob_to_state(state), np.zeros(18), np.zeros(18)) for k, phase, state in
                   db.execute("SELECT k, phase, state FROM samples WHERE cycle = ? ORDER BY k", (cid,))]
        out.append(CycleRecord(primitive, period, blob_to_state(start), samples,
                               blob_to_state(end) if end is not None else None, complete=True))
    return out


def _forward_run(path: Path) -> tuple[sqlite3.Connection, int, int] | None:
    """A forward run's samples, read only, with its validation's warm-up and measured cycles; None
    (and nothing left open) for another primitive or a run without validation."""
    db_path = path / "samples.sqlite" if path.is_dir() else path
    db = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    config = json.loads(db.execute("SELECT value FROM meta WHERE key = 'config'").fetchone()[0])
    if config.get("primitive") != "forward" or not config.get("validation_cycles"):
        db.close()
        return None
    return db, int(config.get("validation_warmup_cycles", 1)), int(config["validation_cycles"])


def _validated_again(db: sqlite3.Connection, iteration: int, warmup: int, measured: int) -> EvalResult | None:
    """``iteration``'s validation figures measured again from its stored cycles (None: incomplete)."""
    records = _records(db, iteration)[-(warmup + measured):]
    return validation_figures(records, warmup) if len(records) == warmup + measured else None


def rows_of(path: Path, min_speed: float) -> list[dict[str, Any]]:
    run = _forward_run(path)
    if run is None:
        return []
    db, warmup, measured = run
    try:
        out = []
        for (data,) in db.execute("SELECT data FROM iterations ORDER BY iteration"):
            row = json.loads(data)
            test = row.get("eval")
            if not test or not row.get("validation") or test["speed_m_s"] <= min_speed:
                continue
            figures = _validated_again(db, row["iteration"], warmup, measured)
            if figures is None or figures.falls:
                continue
            out.append({"run": str(path), "iteration": row["iteration"], "test_drift": test["lateral_drift_ratio"],
                        "composed": expected_drift_ratio(figures),
                        "summed": expected_drift_ratio(replace(figures, lateral_m_per_cycle=math.nan))})
        return out
    finally:
        db.close()


#: The forward targets (:data:`daisyd.planner.pipeline.TARGETS`), by the test figure each holds.
FORWARD_TARGETS = {t.figure.removeprefix("forward_"): t for t in TARGETS if t.name.startswith("forward_")}
DRIFT_TARGET = FORWARD_TARGETS["lateral_drift_ratio"].threshold


def meets_target(e: dict[str, Any]) -> bool:
    """Test figures ``e`` at every forward target: speed, drift, tilt, no falls."""
    return all(t.met(float(e[figure])) for figure, t in FORWARD_TARGETS.items())


def reselect(path: Path) -> dict[str, Any] | None:
    """The iteration a forward run kept, and the one it keeps with its validations measured and
    scored again (the sideways motion included), each with its test figures."""
    run = _forward_run(path)
    if run is None:
        return None
    db, warmup, measured = run
    try:
        rows = [json.loads(d) for (d,) in db.execute("SELECT data FROM iterations ORDER BY iteration")]
        if not rows or any(not r.get("eval") for r in rows):
            return None
        again = []
        for row in rows:
            row = dict(row)
            figures = _validated_again(db, row["iteration"], warmup, measured)
            if figures is not None:
                score = validation_score("forward", figures)
                row["validation"] = {**figures.to_json(), "score": score if math.isfinite(score) else None}
            again.append(row)
        kept, _ = select_iteration(rows, len(rows), "forward")
        now, _ = select_iteration(again, len(again), "forward")
        at_target = [r["eval"]["speed_m_s"] for r in rows if meets_target(r["eval"])]
        best = max(at_target) if at_target else None
        return {"run": str(path), "iterations": len(rows), "kept": kept, "kept_eval": rows[kept - 1]["eval"],
                "now": now, "now_eval": rows[now - 1]["eval"], "best_at_target_m_s": best}
    finally:
        db.close()


def summary(rows: list[dict[str, Any]], key: str) -> dict[str, Any]:
    p = np.array([r[key] for r in rows])
    test = np.array([r["test_drift"] for r in rows])
    ok = np.isfinite(p) & np.isfinite(test)
    p, test = p[ok], test[ok]
    err = np.abs(p - test)
    return {"iterations": int(ok.sum()), "median_abs_error": round(float(np.median(err)), 4),
            "mean_abs_error": round(float(np.mean(err)), 4),
            "correlation": round(float(np.corrcoef(p, test)[0, 1]), 3),
            "limit_agrees_with_target": round(float(np.mean((p <= DRIFT_LIMIT) == (test <= DRIFT_TARGET))), 3),
            "outside_limit_but_at_target": int(np.sum((p > DRIFT_LIMIT) & (test <= DRIFT_TARGET))),
            "inside_limit_but_past_target": int(np.sum((p <= DRIFT_LIMIT) & (test > DRIFT_TARGET)))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", type=Path, nargs="+", help="forward run directories (or their samples.sqlite)")
    ap.add_argument("--min-speed", type=float, default=0.1, help="only iterations whose test walked faster (m/s)")
    ap.add_argument("--reselect", action="store_true", help="also the iteration each run keeps scored again")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = [r for path in args.runs for r in rows_of(path, args.min_speed)]
    if not rows:
        raise SystemExit("no validated forward iteration with a test evaluation in the runs given")
    result = {"runs": len({r["run"] for r in rows}), "composed": summary(rows, "composed"),
              "summed": summary(rows, "summed"), "drift_limit": DRIFT_LIMIT, "drift_target": DRIFT_TARGET}
    if args.reselect:
        runs = [r for r in (reselect(path) for path in args.runs) if r is not None]
        result["reselect"] = {
            "runs": len(runs), "kept_at_target": sum(meets_target(r["kept_eval"]) for r in runs),
            "now_at_target": sum(meets_target(r["now_eval"]) for r in runs),
            "changed": sum(r["kept"] != r["now"] for r in runs),
            "median_kept_m_s": round(float(np.median([r["kept_eval"]["speed_m_s"] for r in runs])), 4),
            "median_now_m_s": round(float(np.median([r["now_eval"]["speed_m_s"] for r in runs])), 4),
            "worst_kept_m_s": min(r["kept_eval"]["speed_m_s"] for r in runs),
            "worst_now_m_s": min(r["now_eval"]["speed_m_s"] for r in runs), "per_run": runs}
    if args.json:
        print(json.dumps(result))
        return
    print(f"{len(rows)} validated iterations of {result['runs']} forward runs, test speed > {args.min_speed} m/s")
    for key in ("composed", "summed"):
        print(key, result[key])
    if args.reselect:
        for r in result["reselect"]["per_run"]:
            k, n = r["kept_eval"], r["now_eval"]
            print(f"{r['run']}: kept {r['kept']} ({k['speed_m_s']:.3f} m/s, drift {k['lateral_drift_ratio']:.3f}, "
                  f"tilt {k['max_tilt_rad']:.3f}) -> {r['now']} ({n['speed_m_s']:.3f} m/s, drift "
                  f"{n['lateral_drift_ratio']:.3f}, tilt {n['max_tilt_rad']:.3f}); best at target {r['best_at_target_m_s']}")
        print({k: v for k, v in result["reselect"].items() if k != "per_run"})


if __name__ == "__main__":
    main()
