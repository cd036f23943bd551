"""Primitive playback: one primitive of the library for a number of cycles."""

from __future__ import annotations

from typing import Any

from daisyd import defaults
from daisyd.control import CycleRecord, CycleRequest
from daisyd.daemon.jobs.base import Job, JobContext, append_jsonl, cycle_summary
from daisyd.library import STAND
from daisyd.primitives import StandStill
from daisyd.types import Pose, body_frame_delta


class PlayJob(Job):
    """Play one named primitive for ``cycles`` cycles of ``period_s`` seconds (manual driving)."""

    kind = "play"
    ahead = True  # the same primitive every cycle, whatever the last one did

    def __init__(self, ctx: JobContext, params: dict[str, Any]):
        super().__init__(ctx, params)
        library = ctx.library.current()
        name = params["primitive"]
        self.primitive = StandStill() if name == STAND and STAND not in library else library[name]
        self.name = name
        self.cycles = int(params["cycles"])
        self.period_s = float(params["period_s"])
        self._asked = 0
        self._start_pose: Pose | None = None
        self._last_pose: Pose | None = None

    def next_cycle(self, last: CycleRecord | None) -> CycleRequest | None:
        if self._asked >= self.cycles:
            return None
        self._asked += 1
        return CycleRequest(self.name, self.primitive, self.period_s, defaults.SAMPLES_PER_CYCLE, tag=self.tag)

    def work(self) -> None:
        path = self.run_dir() / "cycles.jsonl"
        while not self.stop_event.is_set() and self.cycles_done < self.cycles:
            records = self.take_records()
            for r in records:
                if self._start_pose is None:
                    self._start_pose = r.start.pose
                if r.end is not None:
                    self._last_pose = r.end.pose
            append_jsonl(path, [cycle_summary(r) for r in records])
        for r in self.take_records(timeout=0.0):
            append_jsonl(path, [cycle_summary(r)])
        self.completed = self.cycles_done >= self.cycles

    def progress(self) -> dict[str, Any]:
        out: dict[str, Any] = {"state": self.state, "cycles": self.cycles_done, "of": self.cycles,
                               "primitive": self.name}
        if self._start_pose is not None and self._last_pose is not None:
            d = body_frame_delta(self._start_pose, self._last_pose)
            out["displacement"] = {"dx_m": round(float(d[0]), 4), "dy_m": round(float(d[1]), 4),
                                   "dyaw_rad": round(float(d[2]), 4)}
        return out
