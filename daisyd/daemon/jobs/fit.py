"""Coarse-model fitting (daisyd.planner.coarse.CoarseFitter on the daemon's loop)."""

from __future__ import annotations

from typing import Any

import numpy as np

from daisyd.control import CycleRecord, CycleRequest
from daisyd.daemon.jobs.base import Job, JobContext, append_jsonl, cycle_summary
from daisyd.library import PrimitiveLibrary
from daisyd.types import Pose, RobotState


def _state_of(pose: list[float], valid: bool) -> RobotState:
    z = np.zeros(18)
    return RobotState(t=0.0, q=z, qd=z, pose=Pose.from_array(np.asarray(pose, dtype=float)), pose_valid=valid)


def record_of_summary(row: dict[str, Any], tag: str) -> CycleRecord:
    """A cycle record rebuilt from :func:`cycle_summary` (poses and flags; no per-sample states)."""
    end = _state_of(row["end"], row["end_valid"]) if row.get("end") is not None else None
    return CycleRecord(row["name"], row["period_s"], _state_of(row["start"], row["start_valid"]), end=end,
                       complete=row["complete"], tag=tag)


class FitJob(Job):
    """Fit the coarse models on the daemon's robot, then save them as a new library version.

    Every finished cycle is written to ``RUN_DIR/cycles.jsonl`` as it arrives; a fit resumed after an
    interruption starts from those cycles and plays only what is still missing.
    """

    kind = "fit"
    #: The next cycle is drawn whatever the last did: queued while one plays, no pause at the boundary.
    ahead = True

    def __init__(self, ctx: JobContext, params: dict[str, Any], resumed_from: int | None = None,
                 previous_rows: list[dict[str, Any]] | None = None):
        from daisyd.planner.coarse import FIT_TAG, CoarseFitter

        super().__init__(ctx, params, resumed_from)
        self.library = ctx.library.current()
        self.fitter = CoarseFitter(self.library, cycles=int(params["cycles"]), seed=int(params.get("seed", 0)))
        self.fit_tag = FIT_TAG
        self.previous_rows = previous_rows or []
        for row in self.previous_rows:
            if row["name"] in self.fitter.names:
                self.fitter.records.append(record_of_summary(row, FIT_TAG))
        self.version: int | None = None
        self.models: dict[str, Any] | None = None

    def owns(self, record: CycleRecord) -> bool:
        return record.tag == self.fit_tag

    def next_cycle(self, last: CycleRecord | None) -> CycleRequest | None:
        return self.fitter(last if last is not None and self.owns(last) else None)

    def work(self) -> None:
        from daisyd.planner.coarse import SECTION

        path = self.run_dir() / "cycles.jsonl"
        append_jsonl(path, self.previous_rows)
        # Asked ahead, the fitter is done once the last cycles' records reached it (at the boundaries after them).
        while not self.stop_event.is_set() and not self.fitter.done:
            append_jsonl(path, [cycle_summary(r) for r in self.take_records()])
        append_jsonl(path, [cycle_summary(r) for r in self.take_records(timeout=0.0)])
        if self.stop_event.is_set() and not self.fitter.done:
            return
        models = self.fitter.result({"backend": self.ctx.backend_kind, "run_id": self.run_id})
        library = PrimitiveLibrary.from_json(self.library.to_json())
        library.sections[SECTION] = models.to_section()
        library.provenance = {**library.provenance, "coarse_models": {"run_id": self.run_id,
                                                                      "cycles": len(self.fitter.records)}}
        self.version = self.ctx.library.save(library)
        self.models = models.to_section()
        self.completed = True

    def progress(self) -> dict[str, Any]:
        p = self.fitter.progress()
        return {"state": self.state, "played": p.played, "tracked": p.tracked, "of": p.target, "done": p.done,
                "library_version": self.version}
