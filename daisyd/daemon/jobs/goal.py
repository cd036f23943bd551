"""Goals (daisyd.planner.goals.GoalRunner on the daemon's loop)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from daisyd.control import CycleRecord, CycleRequest
from daisyd.daemon import db as dbm
from daisyd.daemon.jobs.base import PROGRESS_EVERY_S, Job, JobContext, append_jsonl, cycle_summary
from daisyd.daemon.loop import Conflict
from daisyd.planner.coarse import planning_period_of
from daisyd.planner.damage import DamageEvent, DeadJointDetector
from daisyd.types import RobotState


class GoalJob(Job):
    """Walk to a goal or through waypoints with the MPC planner over the library's coarse models.

    Refused (:class:`Conflict`, HTTP 409) when the library has no coarse models or its models were not
    fitted on its primitives as they are now (a primitive trained after the fit). The run ends ``done``
    whatever the runner's final state (arrived, gave_up, stuck, diverging); the state and its reason
    are in the run's progress and in a ``goal_<state>`` event (a warning for anything but arrival).

    With ``params["adapt"]`` (the default) every cycle walked updates its primitive's coarse model
    (:mod:`daisyd.planner.adapt`); the plan shows the drift, and :meth:`save_adapted` saves the adapted
    models as a new library version.

    Every tick goes through a :class:`daisyd.planner.damage.DeadJointDetector` (a window of one cycle).
    A joint found dead (faulted, limp or locked) ends the walk at once: the cycle playing is cut, the
    robot stands, the run ends ``failed`` in state ``damaged`` with the joint and its cause in its
    progress, and a ``joint_dead`` event says how to go on (``POST /api/recover``). The models and the
    plan were made for six legs: walking on would follow them blind."""

    kind = "goal"

    def __init__(self, ctx: JobContext, params: dict[str, Any], read_state: Callable[[], RobotState | None]):
        from daisyd.daemon.obstacles import zones_from_json
        from daisyd.obstacles import DEFAULT_MARGIN_M, KeepOut
        from daisyd.planner.adapt import AdaptConfig
        from daisyd.planner.coarse import CoarseModels
        from daisyd.planner.goals import GOAL_TAG, GoalRunner

        super().__init__(ctx, params)
        library = ctx.library.current()
        self.library = library
        try:
            models = CoarseModels.from_library(library)
        except ValueError as e:
            raise Conflict(f"{e} (POST /api/fit)") from None
        self.goal_tag = GOAL_TAG
        self.waypoints = [(float(x), float(y)) for x, y in params["waypoints"]]
        zones = zones_from_json(params.get("obstacles", []))
        self.obstacles = params.get("obstacles", [])
        keep = KeepOut(zones, float(params.get("obstacle_margin_m", DEFAULT_MARGIN_M))) if zones else None
        state = read_state()
        if keep is not None and state is not None and state.pose_valid and state.pose.is_finite():
            # The first waypoint must be reachable from where the robot stands (the runner checks the rest).
            keep.check_goal(self.waypoints[0], (state.pose.x, state.pose.y))
        self.runner = GoalRunner(library, models, self.waypoints, horizon=int(params["horizon"]),
                                 tolerance_m=float(params["tolerance_m"]),
                                 orientation_weight=float(params["orientation_weight"]),
                                 max_cycles=int(params["max_cycles"]), read_state=read_state,  # type: ignore[arg-type]
                                 planning_thread=True, obstacles=keep,
                                 adapt=AdaptConfig() if params.get("adapt", True) else None)
        self.goal_id: int | None = None
        #: The first dead joint the detector found (set on the loop's thread), and when; with the
        #: other joints found at the same tick (motors that fault together: a bus or power failure).
        self.damage: DamageEvent | None = None
        self._damage_same_tick: list[DamageEvent] = []
        self._damage_cycles = 0
        #: Whether the detector's reports still count (cleared once the walk's end has begun).
        self._watching = True

    def _found_dead(self, event: DamageEvent) -> None:
        """The detector's report (on the loop's thread: quick): the worker ends the walk."""
        if not self._watching:
            return
        if self.damage is None:
            self._damage_cycles = self.runner.status().cycles
            self.damage = event
            self.stop_event.set()
        if event.tick == self.damage.tick:
            self._damage_same_tick.append(event)

    def owns(self, record: CycleRecord) -> bool:
        return record.tag == self.goal_tag

    def next_cycle(self, last: CycleRecord | None) -> CycleRequest | None:
        request = self.runner(last if last is not None and self.owns(last) else None)
        if request is not None and self.ctx.recorder is not None:
            # One decision per cycle played, into the run's recording (the recording process builds it).
            self.ctx.recorder.plan(self.runner.status(), request.name)
        return request

    def work(self) -> None:
        self.goal_id = self.ctx.db.create_goal(self.run_id, [list(w) for w in self.waypoints],
                                               float(self.params["tolerance_m"]))
        path = self.run_dir() / "cycles.jsonl"
        last_progress = 0.0
        loop = self.ctx.runner
        detector = DeadJointDetector(max(2, int(round(planning_period_of(self.library) * loop.rate_hz))),
                                     on_event=self._found_dead)
        loop.add_listeners(tick=detector.on_tick)
        try:
            while not self.stop_event.is_set() and not self.runner.done:
                append_jsonl(path, [cycle_summary(r) for r in self.take_records()])
                if time.monotonic() - last_progress > PROGRESS_EVERY_S:
                    self.ctx.db.update_progress(self.run_id, self.progress())
                    last_progress = time.monotonic()
        finally:
            self._watching = False  # a report arriving while the listener is taken off does not count
            loop.remove_listeners(tick=detector.on_tick)
            damage = self.damage  # read once: what the walk's end acts on and reports
            try:
                if damage is not None:
                    loop.abort_cycle()  # not another tick on the dead joint than it takes to stand
            finally:
                self.runner.close()
        self.damage = damage
        append_jsonl(path, [cycle_summary(r) for r in self.take_records(timeout=0.0)])
        s = self.runner.status()
        if self.ctx.recorder is not None:
            self.ctx.recorder.outcome(s)
        if damage is not None:
            self._report_damage(damage)
        status = dbm.DONE if s.done else self.final_status
        self.completed = s.done and damage is None
        distance = s.distance_m if math.isfinite(s.distance_m) else None
        self.ctx.db.finish_goal(self.goal_id, status, s.reached if s.done else None, distance, s.cycles,
                                [list(p) for p in s.path])
        if s.done:
            self.ctx.events.post("goal_" + s.state, f"goal run {self.run_id} {s.state.replace('_', ' ')} "
                                 f"after {s.cycles} cycles, {distance if distance is not None else float('nan'):.2f} m "
                                 "from the waypoint" + (f": {s.reason}" if s.reason else ""),
                                 level="info" if s.reached else "warning", run_id=self.run_id, reached=s.reached,
                                 state=s.state, reason=s.reason)

    def _report_damage(self, event: DamageEvent) -> None:
        mode = "locked" if event.cause == "locked" else "limp"  # a faulted motor gives no torque: limp
        self.final_status = dbm.FAILED
        together = [e.joint for e in self._damage_same_tick if e.cause == "fault"]
        if len(together) > 1:
            # Several motors at one tick is the bus, the power or the group, not a leg: no recovery for five legs.
            self.error = (f"motors {', '.join(together)} faulted at the same tick (a bus, power or network "
                          "failure, not a dead joint); the walk is stopped and the robot stands. Check the "
                          "robot's bus and power before going on")
        else:
            self.error = (f"{event.message}; the walk is stopped and the robot stands. To go on with five legs: "
                          f"POST /api/recover {{\"joint\": \"{event.joint}\", \"mode\": \"{mode}\"}}")
        self.ctx.events.post("joint_dead", f"goal run {self.run_id}: {self.error}", level="error",
                             run_id=self.run_id, joint=event.joint, cause=event.cause, mode=mode,
                             after_cycles=self._damage_cycles)

    def plan(self) -> dict[str, Any]:
        s = self.runner.status()
        out = {"state": s.state, "waypoints": [list(w) for w in s.waypoints], "index": s.index,
               "distance_m": round(s.distance_m, 4) if math.isfinite(s.distance_m) else None, "cycles": s.cycles,
               "sequence": list(s.plan), "predicted": [[round(v, 4) for v in p] for p in s.predicted],
               "path": [[round(x, 4), round(y, 4)] for x, y in s.path[-200:]], "reason": s.reason,
               "obstacles": self.obstacles, "adapted": self.runner.adaptation()}
        if self.damage is not None:  # no plan: the walk ended on the dead joint
            out.update(state="damaged", reason=self.damage.message, sequence=[], predicted=[],
                       damage={**self.damage.to_json(), "after_cycles": self._damage_cycles})
        return out

    def save_adapted(self) -> tuple[int, dict[str, Any]]:
        """Save the adapted models as a new version of the library this run walked with: (the version,
        the drift saved). Raises :class:`Conflict` when the run does not adapt, has seen no cycle yet, or
        the library has had another version saved since the run began (its primitives may differ)."""
        from daisyd.library import PrimitiveLibrary
        from daisyd.planner.coarse import SECTION

        adapter = self.runner.adapter
        if adapter is None:
            raise Conflict(f"goal run {self.run_id} does not adapt its coarse models (started with adapt: false)")
        summary = self.runner.adaptation() or {}
        if not summary.get("updates"):
            raise Conflict(f"goal run {self.run_id} has not walked a tracked cycle yet: nothing is adapted")
        current = self.ctx.library.current()
        if current.version != self.library.version:
            raise Conflict(f"library version {current.version} was saved after goal run {self.run_id} began on "
                           f"version {self.library.version}: its adapted models are not saved over it")
        models = self.runner.models
        library = PrimitiveLibrary.from_json(self.library.to_json())
        library.sections[SECTION] = models.to_section()
        library.provenance = {**library.provenance,
                              "coarse_models": {"adapted_from_version": self.library.version, "run_id": self.run_id,
                                                "cycles": summary["updates"]}}
        return self.ctx.library.save(library), summary

    def progress(self) -> dict[str, Any]:
        return {"state": self.state, **self.plan()}
