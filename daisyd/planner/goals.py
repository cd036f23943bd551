"""Walking to goals and through waypoints: the planner as a control-loop scheduler.

:class:`GoalRunner` is a ``daisyd.control.ControlLoop`` scheduler. Each time a cycle ends it reads
the tracker's pose, moves on to the next waypoint if the current one is within ``tolerance_m``,
plans with :class:`daisyd.planner.mpc.CoarsePlanner` and asks for one cycle of the plan's first
primitive (receding horizon). While the tracker's pose is invalid it asks for a cycle of stand
still and plans again once the pose is back (the paper's rule for tracking loss). It stops (returns
None) when the last waypoint is reached or after ``max_cycles`` cycles, stand-still ones included.

When no sequence of the horizon gets closer than standing (the best plan starts with stand still and
predicts no progress: a goal behind a slow turn, say), it searches once more at twice the horizon (or
the longest horizon :data:`daisyd.planner.mpc.MAX_PLAN_SEQUENCES` affords, if shorter; a horizon
that cannot be afforded at all is refused when the runner is made); after ``stuck_cycles`` such
stands in a row it gives up ("stuck") rather than stand until the cap.

**Planning ahead** (``plan_ahead``, the default): the decision at the end of cycle N is planned while
cycle N plays, from the pose the coarse model of cycle N's primitive predicts for its end, so the
loop never waits for the search; at the boundary the runner only checks the tracked pose (arrival,
divergence, tracking) and hands out the plan made ahead. This is the usual compensation of a
controller's computation delay, and one cycle's model error is corrected at the next decision.
With ``planning_thread`` the search runs on a thread of its own (the daemon: nothing but the checks
on the control loop's thread); without it, at the boundary, with the same decisions (lockstep runs,
tests and benchmarks). Where no plan made ahead fits (the first decision, tracking just regained, a
waypoint reached sooner than predicted, or a tracked pose further than ``replan_m`` / ``replan_rad``
from the prediction: a coarse model that is off) the runner plans from the tracked pose and, on the
thread, holds the joints for the ticks the search takes (the scheduler returns None until it is
done; a millisecond at the paper's horizon, 21 ms at the largest search allowed). The thresholds
(0.1 m, 0.1 rad) sit above the tracker's noise and below what changes a decision: with a neural
library whose left turn turns a third of what its model says, planning from predictions alone
missed the waypoint square that re-planning reaches.

When the coarse models are wrong (a primitive does not do what its model says) the plans keep
predicting progress while the robot walks away. The runner stops then ("diverging"): when, over its
last ``diverge_cycles`` moving cycles towards the same waypoint, the tracked distance to it grew by
more than ``diverge_margin_m``, and by more than that beyond what the chosen first steps predicted
(so that detours the plans chose, such as a turn that drifts, do not count), while every chosen plan
predicted getting closer by the end of its horizon. Cycles the plan stood for, and the stand-stills
while tracking is lost, are not moving cycles and do not count; a new waypoint starts a new window.

:meth:`GoalRunner.status` gives a snapshot for the dashboard: the current waypoint, the plan and its
predicted poses, distance, cycles, and the path of tracked positions so far.
"""

from __future__ import annotations

import concurrent.futures
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from daisyd import defaults
from daisyd.control import CycleRecord, CycleRequest
from daisyd.library import STAND, PrimitiveLibrary
from daisyd.obstacles import KeepOut
from daisyd.planner.adapt import AdaptConfig, ModelAdapter
from daisyd.planner.coarse import CoarseModels, planning_period_of
from daisyd.planner.mpc import (
    DEFAULT_PROGRESS_WEIGHT,
    DEFAULT_SWITCH_COST_M,
    CoarsePlanner,
    Plan,
    check_search_size,
    max_affordable_horizon,
    rollout,
)
from daisyd.primitives import StandStill
from daisyd.types import RobotState, body_frame_delta, wrap_angle

#: Tag on the cycles the runner asks for.
GOAL_TAG = "goal"
#: How close (m) the tracked body must come to a waypoint to count as there.
DEFAULT_TOLERANCE_M = 0.3
#: A plan that predicts less progress than this (m) counts as none.
_NO_PROGRESS_M = 0.01
#: Moving cycles over which the divergence stop compares distances, and the growth (m) it needs.
DEFAULT_DIVERGE_CYCLES = 6
DEFAULT_DIVERGE_MARGIN_M = 0.5
#: A plan made ahead is used when the tracked pose at the boundary is within this of the pose it was
#: planned from (m, rad); else the runner plans again from the tracked pose.
DEFAULT_REPLAN_M = 0.1
DEFAULT_REPLAN_RAD = 0.1
_DONE = ("arrived", "gave_up", "stuck", "diverging")


def parse_waypoints(text: str) -> list[tuple[float, float]]:
    """``"x,y;x,y;..."`` (metres) -> [(x, y), ...]. Raises ValueError on anything else."""
    points: list[tuple[float, float]] = []
    for chunk in text.split(";"):
        chunk = chunk.strip()
        if not chunk:
            continue
        parts = chunk.split(",")
        if len(parts) != 2:
            raise ValueError(f"waypoint {chunk!r} is not of the form x,y")
        try:
            x, y = float(parts[0]), float(parts[1])
        except ValueError:
            raise ValueError(f"waypoint {chunk!r} is not two numbers") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"waypoint {chunk!r} is not finite")
        points.append((x, y))
    if not points:
        raise ValueError(f"no waypoints in {text!r}")
    return points


@dataclass(frozen=True)
class GoalStatus:
    """A snapshot of a :class:`GoalRunner`.

    ``state``: "running", "waiting_for_tracker", "arrived", "gave_up" (cycle cap), "stuck" (no
    primitive sequence makes progress) or "diverging" (the robot walks away from the waypoint while
    the plans predict progress: the coarse models are wrong). ``reason``: why a run that did not arrive
    stopped, in words ("" otherwise). ``index``: the waypoint
    being walked to (== len(waypoints) once all are reached). ``distance_m``: tracked distance to it
    at the last decision. ``plan``/``predicted``: the last plan's names and (H + 1, 3) poses.
    ``path``: tracked (x, y) at each decision. ``cycles``: cycles played so far.
    """

    state: str
    waypoints: tuple[tuple[float, float], ...]
    index: int
    distance_m: float
    cycles: int
    plan: tuple[str, ...]
    predicted: tuple[tuple[float, float, float], ...]
    path: tuple[tuple[float, float], ...]
    reason: str = ""

    @property
    def done(self) -> bool:
        return self.state in _DONE

    @property
    def reached(self) -> bool:
        return self.state == "arrived"

    def to_json(self) -> dict[str, object]:
        """Plain JSON types, for the dashboard (an infinite distance, before the first decision, is null)."""
        return {"state": self.state, "waypoints": [list(w) for w in self.waypoints], "index": self.index,
                "distance_m": self.distance_m if math.isfinite(self.distance_m) else None, "cycles": self.cycles,
                "plan": list(self.plan), "predicted": [list(p) for p in self.predicted],
                "path": [list(p) for p in self.path], "reached": self.reached, "done": self.done,
                "reason": self.reason}


@dataclass(frozen=True)
class _Decision:
    """A plan made from a (predicted) start pose, and what it was made for."""

    plan: Plan
    #: The planar pose (x, y, yaw) it starts from: tracked, or predicted for the boundary it is for.
    start: np.ndarray
    #: The waypoint it heads for and the primitive played before its first step.
    index: int
    prev: str | None
    #: Distance (m) from its start pose to that waypoint.
    start_distance_m: float


class GoalRunner:
    """Scheduler that walks through ``waypoints`` (world x, y in m) with MPC over the library's primitives.

    ``read_state`` (e.g. ``backend.read``) gives the pose for the first decision; without it the
    runner stands for one cycle to get a record with a pose first.

    ``stuck_cycles``: decisions in a row with no progress possible before "stuck".
    ``diverge_cycles`` (moving cycles, >= 2) and ``diverge_margin_m`` (m, > 0): the divergence stop's
    window and the growth of the distance it needs (see the module docstring). The defaults, 6 cycles
    and 0.5 m, sit far above tracker noise of 0.03 m (0.04 m on a difference of two fixes) and the
    0.3 m the shipped turns drift over 6 cycles, and below the 2 m a 0.36 m/cycle forward walks the
    wrong way in 6 cycles. In the shipped libraries' paper goal runs (tracker noise 0.03 m) the smaller
    of the two growths stayed below 0.1 m over every window of 6 moving cycles.

    ``obstacles``: keep-out zones the plans keep the body clear of (see
    :class:`daisyd.planner.mpc.CoarsePlanner`). A waypoint within the clearance of a zone, or one that no
    path from the waypoint before it reaches, is refused (ValueError) when the runner is made; the
    distances the stuck and divergence stops compare are then the path lengths around the zones; a
    tracked pose from which no path keeps clear, or a decision whose every sequence (standing included:
    a fitted stand drifts) would take the body closer to a zone than it may go, ends the run as "stuck".

    ``adapt``: follow the floor walked on (:class:`daisyd.planner.adapt.ModelAdapter`; an
    :class:`~daisyd.planner.adapt.AdaptConfig` makes one over ``models``): every tracked whole cycle the
    runner played updates its primitive's model, and the plans from then on, the one planned ahead
    included, use the adapted models (:attr:`models`). None: the models stay as given.
    :attr:`prediction_errors_m` holds, for every tracked whole cycle, how far (m) it ended from where
    the model in force when it began predicted, adapted or not.
    """

    def __init__(self, library: PrimitiveLibrary, models: CoarseModels,
                 waypoints: Sequence[tuple[float, float]], *, horizon: int = defaults.PLANNER_HORIZON,
                 tolerance_m: float = DEFAULT_TOLERANCE_M, orientation_weight: float = 0.0,
                 progress_weight: float = DEFAULT_PROGRESS_WEIGHT, context: bool = False, max_cycles: int = 200,
                 period_s: float | None = None, stuck_cycles: int = 10, switch_cost_m: float = DEFAULT_SWITCH_COST_M,
                 diverge_cycles: int = DEFAULT_DIVERGE_CYCLES, diverge_margin_m: float = DEFAULT_DIVERGE_MARGIN_M,
                 read_state: Callable[[], RobotState] | None = None, plan_ahead: bool = True,
                 planning_thread: bool = False, replan_m: float = DEFAULT_REPLAN_M,
                 replan_rad: float = DEFAULT_REPLAN_RAD, obstacles: KeepOut | None = None,
                 adapt: AdaptConfig | ModelAdapter | None = None):
        if not waypoints:
            raise ValueError("give at least one waypoint")
        pts = np.asarray(waypoints, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
            raise ValueError("waypoints must be finite (x, y) pairs")
        if not math.isfinite(tolerance_m) or tolerance_m <= 0:
            raise ValueError(f"tolerance must be > 0 m, got {tolerance_m}")
        if max_cycles < 1:
            raise ValueError(f"max_cycles must be >= 1, got {max_cycles}")
        if diverge_cycles < 2:
            raise ValueError(f"diverge_cycles must be >= 2 moving cycles, got {diverge_cycles}")
        if not math.isfinite(diverge_margin_m) or diverge_margin_m <= 0:
            raise ValueError(f"diverge_margin_m must be > 0 m, got {diverge_margin_m}")
        missing = [n for n in models.names if n not in library]
        if missing:
            raise ValueError(f"coarse models name primitives the library lacks: {missing}")
        check_search_size(len(models.names), horizon)
        #: Keep-out zones the plans stay clear of (None: none).
        self.obstacles = obstacles if obstacles else None
        if self.obstacles is not None:
            for i, point in enumerate(pts):
                self.obstacles.check_goal(point, None if i == 0 else pts[i - 1])
        self.library = library
        self.models = models
        if isinstance(adapt, AdaptConfig):
            adapt = ModelAdapter(models, adapt)
        if adapt is not None and adapt.names != models.names:
            raise ValueError(f"the adapter's models are of {adapt.names}, not {models.names}")
        #: The estimator the cycles walked update (None: the models stay as given).
        self.adapter = adapt
        if adapt is not None:
            self.models = models = adapt.models()
        #: Per tracked whole cycle played: distance (m) between where it ended and where the model predicted.
        self.prediction_errors_m: list[float] = []
        self.planner = CoarsePlanner(models, horizon, orientation_weight, progress_weight, context, switch_cost_m,
                                     self.obstacles)
        #: Horizon of the second search when the first finds no progress (0: none longer is affordable).
        deep = min(2 * horizon, max_affordable_horizon(len(models.names)))
        self.deep_horizon = deep if deep > horizon else 0
        self._deep: CoarsePlanner | None = None
        self.plan_ahead = plan_ahead
        if not (math.isfinite(replan_m) and replan_m >= 0 and math.isfinite(replan_rad) and replan_rad >= 0):
            raise ValueError(f"replan thresholds must be finite and >= 0, got {replan_m} m, {replan_rad} rad")
        self.replan_m, self.replan_rad = float(replan_m), float(replan_rad)
        self._executor = (concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="daisyd-plan")
                          if planning_thread else None)
        #: The decision being made (ahead, or from the tracked pose) and the boundary it is for.
        self._pending: concurrent.futures.Future[_Decision] | None = None
        self._pending_from_tracked = False
        #: The tracked planar pose at the boundary being decided.
        self._tracked_start = np.zeros(3)
        self.stuck_cycles = stuck_cycles
        self._stuck = 0
        self.diverge_cycles = diverge_cycles
        self.diverge_margin_m = float(diverge_margin_m)
        #: Moving decisions towards the current waypoint: (distance there (m), progress the plan's first
        #: step predicted (m), progress the whole plan predicted (m)).
        self._moving: list[tuple[float, float, float]] = []
        self._reason = ""
        self.waypoints = [(float(x), float(y)) for x, y in pts]
        self.tolerance_m = float(tolerance_m)
        self.max_cycles = max_cycles
        self.period_s = planning_period_of(library) if period_s is None else float(period_s)
        self.read_state = read_state
        self.stand = library[STAND] if STAND in library else StandStill()
        self._lock = threading.Lock()
        self._index = 0
        self._cycles = 0
        self._state = "running"
        self._distance = math.inf
        #: The cost-to-go (m) from the tracked pose to the current waypoint: the distance, or the path
        #: length around the keep-out zones.
        self._to_go = math.inf
        self._plan: Plan | None = None
        self._path: list[tuple[float, float]] = []
        self.plans: list[Plan] = []

    def _request(self, name: str) -> CycleRequest:
        primitive = self.stand if name == STAND else self.library[name]
        return CycleRequest(name, primitive, self.period_s, defaults.SAMPLES_PER_CYCLE, tag=GOAL_TAG)

    def __call__(self, last: CycleRecord | None) -> CycleRequest | None:
        with self._lock:
            if self._state in _DONE:
                return None
            if last is not None and last.tag == GOAL_TAG:
                self._cycles += 1
                self._learn(last)
            elif last is None and self._pending_from_tracked and self._pending is not None:
                # Asked again while the search from the tracked pose runs: its checks are done.
                if not self._pending.done():
                    return None
                return self._act(self._take_pending())
            state: RobotState | None
            if last is not None and last.end is not None:
                state = last.end
            else:
                state = self.read_state() if self.read_state is not None else None
            if state is None:
                self._state = "waiting_for_tracker"
                return self._request(STAND)
            pose = state.pose
            if not (state.pose_valid and pose.is_finite()):
                self._pending = None  # what was planned ahead was for a cycle that is not played
                if self._cycles >= self.max_cycles:
                    self._state = "gave_up"
                    self._reason = f"the cap of {self.max_cycles} cycles came while tracking was lost"
                    return None
                self._state = "waiting_for_tracker"
                return self._request(STAND)
            xy = np.array([pose.x, pose.y])
            self._path.append((pose.x, pose.y))
            while self._index < len(self.waypoints):
                self._distance = float(np.hypot(*(np.asarray(self.waypoints[self._index]) - xy)))
                if self._distance > self.tolerance_m:
                    break
                self._index += 1
                self._moving.clear()  # distances to another waypoint do not compare
            if self._index >= len(self.waypoints):
                self._state = "arrived"
                return None
            self._to_go = float(self.planner.to_go(xy, np.asarray(self.waypoints[self._index]))[0])
            if not math.isfinite(self._to_go):
                self._state = "stuck"
                self._reason = (f"no path from ({pose.x:.2f}, {pose.y:.2f}) to waypoint {self._index + 1} keeps the "
                                f"body {self.planner.obstacles.clearance_m if self.planner.obstacles else 0:.2f} m "
                                "clear of the keep-out zones")
                return None
            reason = self._divergence()
            if reason:
                self._state, self._reason = "diverging", reason
                return None
            if self._cycles >= self.max_cycles:
                self._state = "gave_up"
                self._reason = (f"waypoint {self._index + 1} not reached within the cap of {self.max_cycles} cycles "
                                f"({self._distance:.2f} m from it)")
                return None
            self._state = "running"
            prev = last.name if last is not None and last.tag == GOAL_TAG else None
            self._tracked_start = np.array([pose.x, pose.y, pose.yaw])
            decision = self._decision(self._tracked_start, prev)
            if decision is None:
                return None  # the search from the tracked pose is still running: hold the joints a tick
            return self._act(decision)

    def _act(self, decision: _Decision) -> CycleRequest | None:
        """Play ``decision``'s first primitive (and plan the next boundary ahead), or stop as stuck
        (with the lock held, after the boundary's checks)."""
        plan = decision.plan
        if not math.isfinite(plan.cost) and self.obstacles is not None:
            # Every sequence, standing included (a fitted stand drifts), would take the body closer to a
            # zone than it may go: hold here rather than creep in.
            self._state = "stuck"
            self._reason = (f"every sequence of {self.planner.horizon} primitives from ({decision.start[0]:.2f}, "
                            f"{decision.start[1]:.2f}) takes the body within {self.obstacles.clearance_m:.2f} m of "
                            "a keep-out zone")
            return None
        stuck = plan.first == STAND and plan.cost > decision.start_distance_m - _NO_PROGRESS_M
        self._stuck = self._stuck + 1 if stuck else 0
        if self._stuck > self.stuck_cycles:
            self._state = "stuck"
            longer = f" or {self.deep_horizon}" if self.deep_horizon else ""
            self._reason = (f"no sequence of {self.planner.horizon}{longer} primitives gets "
                            f"closer to waypoint {self._index + 1} ({self._distance:.2f} m away) than standing, "
                            f"for {self._stuck} decisions in a row")
            return None
        self._plan = plan
        self.plans.append(plan)
        if plan.first != STAND:
            goal = np.asarray(self.waypoints[self._index])
            ahead = self.planner.to_go(plan.predicted[:, :2], goal)
            d0 = decision.start_distance_m
            self._moving.append((self._to_go, d0 - float(ahead[1]), d0 - float(ahead[-1])))
        if self.plan_ahead:
            self._plan_next(self._tracked_start, plan.first, decision.prev)
        return self._request(plan.first)

    def _learn(self, record: CycleRecord) -> None:
        """Score the model of ``record``'s primitive against the cycle and, when adapting, update it
        and the planners over it (with the lock held)."""
        if not (record.complete and record.tracked) or record.name not in self.models.names:
            return
        if self.adapter is None:
            seen = body_frame_delta(record.start_pose, record.end_pose)
            error = seen - self.models.delta(record.name)
            if np.all(np.isfinite(error)):
                self.prediction_errors_m.append(float(math.hypot(error[0], error[1])))
            return
        innovation = self.adapter.update_record(record)
        if innovation is None:
            return
        self.prediction_errors_m.append(innovation.position_error_m)
        self.models = self.adapter.models()
        # A search in progress on the planning thread keeps the planner it started with.
        self.planner = self.planner.with_models(self.models)
        if self._deep is not None:
            self._deep = self._deep.with_models(self.models)

    # -- planning ------------------------------------------------------------------------------------
    def _decide(self, start: np.ndarray, index: int, prev: str | None) -> _Decision:
        """Search from ``start`` towards waypoint ``index`` (any thread: reads only what never changes)."""
        goal = np.asarray(self.waypoints[index])
        planner = self.planner  # one set of models for the whole search, even if a cycle adapts them meanwhile
        distance = float(planner.to_go(start[:2], goal)[0])
        plan = planner.plan(start, goal, prev)
        if plan.first == STAND and plan.cost > distance - _NO_PROGRESS_M and self.deep_horizon:
            if self._deep is None:
                self._deep = CoarsePlanner(self.models, self.deep_horizon, self.planner.orientation_weight,
                                           self.planner.progress_weight, self.planner.context,
                                           self.planner.switch_cost_m, self.obstacles)
            plan = self._deep.plan(start, goal, prev)
        return _Decision(plan, start, index, prev, distance)

    def _submit(self, start: np.ndarray, index: int, prev: str | None) -> concurrent.futures.Future[_Decision]:
        if self._executor is not None:
            return self._executor.submit(self._decide, start, index, prev)
        future: concurrent.futures.Future[_Decision] = concurrent.futures.Future()
        future.set_result(self._decide(start, index, prev))
        return future

    def _decision(self, start: np.ndarray, prev: str | None) -> _Decision | None:
        """The decision for this boundary: the one planned ahead if it was made for this waypoint after
        this primitive, else one from the tracked ``start`` (None while its search runs on the thread)."""
        ahead = self._pending if not self._pending_from_tracked else None
        if ahead is not None:
            # Used if it was made for this waypoint after this primitive, from about where the robot is;
            # else (or not finished within a whole cycle) the search starts again from the tracked pose.
            self._pending = None
            made = ahead.result() if ahead.done() else None
            if made is not None and made.index == self._index and made.prev == prev:
                miss = start - made.start
                if math.hypot(miss[0], miss[1]) <= self.replan_m and abs(float(wrap_angle(miss[2]))) <= self.replan_rad:
                    return made
        if self._pending is None:
            self._pending = self._submit(start, self._index, prev)
            self._pending_from_tracked = True
        if not self._pending.done():
            return None
        return self._take_pending()

    def _take_pending(self) -> _Decision:
        assert self._pending is not None
        made = self._pending.result()
        self._pending, self._pending_from_tracked = None, False
        return made

    def _plan_next(self, start: np.ndarray, first: str, prev: str | None) -> None:
        """Start the next boundary's search from the pose the model of ``first`` predicts for the end
        of the cycle now starting, towards the waypoint the runner will then be walking to."""
        names = self.models.names
        if first not in names:
            return
        last = names.index(prev) if prev in names else None
        end = rollout(self.models, start, np.array([[names.index(first)]]), last, self.planner.context)[0, -1]
        index = self._index
        while index < len(self.waypoints) - 1 and math.hypot(*(np.asarray(self.waypoints[index]) - end[:2])) \
                <= self.tolerance_m:
            index += 1
        self._pending = self._submit(end, index, first)
        self._pending_from_tracked = False

    def planned(self, timeout: float | None = None) -> bool:
        """Wait up to ``timeout`` s for the search in progress (if any); True when none is running."""
        pending = self._pending
        if pending is None:
            return True
        concurrent.futures.wait([pending], timeout)
        return pending.done()

    def close(self) -> None:
        """Stop the planning thread (a search in progress is finished, its result dropped)."""
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)

    def _divergence(self) -> str:
        """Why the run diverges (see the module docstring), or "" (call with the lock held, after the
        distance to the current waypoint has been measured)."""
        n = self.diverge_cycles
        if len(self._moving) < n:
            return ""
        window = self._moving[-n:]
        then = window[0][0]
        grown = self._to_go - then
        predicted = sum(first for _, first, _ in window)  # progress, m: > 0 means the plans expected to get closer
        if not (grown > self.diverge_margin_m and grown + predicted > self.diverge_margin_m
                and all(whole > _NO_PROGRESS_M for _, _, whole in window)):
            return ""
        expected = (f"predicted {predicted:.1f} m of progress" if predicted >= 0
                    else f"predicted it would grow by only {-predicted:.1f} m")
        return (f"distance to waypoint {self._index + 1} grew from {then:.1f} m to {self._to_go:.1f} m over the "
                f"last {n} moving cycles while the plans {expected}: the coarse models do not match the robot; "
                "refit them (daisyd fit)")

    def status(self) -> GoalStatus:
        with self._lock:
            plan = self._plan
            return GoalStatus(
                state=self._state, waypoints=tuple(self.waypoints), index=self._index,
                distance_m=self._distance, cycles=self._cycles,
                plan=plan.sequence if plan else (),
                predicted=tuple(tuple(float(v) for v in p) for p in plan.predicted) if plan else (),  # type: ignore[misc]
                path=tuple(self._path), reason=self._reason,
            )

    def adaptation(self) -> dict[str, object] | None:
        """The adapted models' drift from the fitted ones (:meth:`ModelAdapter.summary`), None when not
        adapting."""
        with self._lock:
            return self.adapter.summary() if self.adapter is not None else None

    @property
    def done(self) -> bool:
        with self._lock:
            return self._state in _DONE
