"""Goal episodes of the hierarchy in the simulator, and the library look-up the commands share.

:func:`run_goal_episode` drives a :class:`daisyd.planner.goals.GoalRunner` in lockstep on a private
:class:`daisyd.sim.backend.PyBulletBackend` and reports the true (simulator) path and final distance,
so that tracker noise affects the decisions but not the scoring of the result. It refuses models
that were not fitted on the library's primitives as they are now
(:func:`daisyd.planner.coarse.check_fitted_on`).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from daisyd import defaults, robot
from daisyd.library import SHIPPED_LIBRARY, SHIPPED_NN_LIBRARY, PrimitiveLibrary
from daisyd.obstacles import DEFAULT_MARGIN_M, KeepOut, Zone
from daisyd.planner.adapt import AdaptConfig
from daisyd.planner.coarse import SECTION, CoarseModels, check_fitted_on, fit_in_sim
from daisyd.planner.goals import (
    DEFAULT_DIVERGE_CYCLES,
    DEFAULT_DIVERGE_MARGIN_M,
    DEFAULT_TOLERANCE_M,
    GoalRunner,
    GoalStatus,
)
from daisyd.planner.mpc import DEFAULT_PROGRESS_WEIGHT
from daisyd.safety import OVERSPEED_FACTOR
from daisyd.sim.damage import DeadJoint
from daisyd.sim.floor import Floor

if TYPE_CHECKING:
    from daisyd.recording import Recorder

CONTROLLERS = ("sinusoid", "nn")
#: Where each controller's shipped library lives when no ``--library`` is given.
DEFAULT_LIBRARY_DIRS = {"sinusoid": SHIPPED_LIBRARY, "nn": SHIPPED_NN_LIBRARY}
#: Primitive kinds that count as each controller.
_KINDS = {"sinusoid": "sinusoid", "nn": "nn"}


def controller_of(library: PrimitiveLibrary) -> str | None:
    """"sinusoid" or "nn" from the kind of the library's learned (non-mirror, non-stand) primitives."""
    kinds = {p.kind for p in library.primitives.values() if p.kind in _KINDS.values()}
    return next(iter(kinds)) if len(kinds) == 1 else None


def load_library(directory: str | Path | None, controller: str | None) -> tuple[PrimitiveLibrary, Path]:
    """Load the library at ``directory``, or the shipped one for ``controller`` (default sinusoid).

    Raises ValueError for an unknown controller, an empty library, or one whose primitives are of
    another controller than the one asked for.
    """
    if controller is not None and controller not in CONTROLLERS:
        raise ValueError(f"unknown controller {controller!r}; choose from {', '.join(CONTROLLERS)}")
    path = Path(directory) if directory is not None else DEFAULT_LIBRARY_DIRS[controller or "sinusoid"]
    library = PrimitiveLibrary.load(path)
    moving = [n for n, p in library.primitives.items() if p.kind != "stand"]
    if not moving:
        raise ValueError(f"the library at {path} holds no primitive that moves the robot")
    found = controller_of(library)
    if controller is not None and found is not None and found != controller:
        raise ValueError(f"the library at {path} holds {found} primitives, not {controller}")
    return library, path


def coarse_models_for(library: PrimitiveLibrary, cycles: int = 50, seed: int = 0, friction: float = 0.85,
                      log: Callable[[str], None] | None = None) -> CoarseModels:
    """The library's saved coarse models, or (when it has none) models fitted now in the simulator.

    Saved models that were not fitted on the library's primitives as they are now are refused
    (:class:`daisyd.planner.coarse.StaleModelsError`), never refitted behind the caller's back."""
    if SECTION in library.sections:
        return CoarseModels.from_library(library)
    if log is not None:
        log(f"library has no coarse models; fitting them from {cycles} simulated cycles first")
    return fit_in_sim(library, cycles=cycles, seed=seed, friction=friction)


@dataclass(frozen=True)
class EpisodeResult:
    """A goal episode as scored in the simulator.

    ``reached``: the runner arrived at the last waypoint (by its tracker) within its cycle budget.
    ``state``: the runner's final state ("arrived", "gave_up", "stuck" or "diverging") and ``reason``
    why it stopped when it did not arrive (``GoalStatus.reason``).
    ``final_distance_m``: true distance from the body to the last waypoint at the end.
    ``path``: true (x, y) at the start and after every cycle. ``samples``: learning samples the
    episode's cycles would have produced (100 per cycle), for comparison with PETS.
    ``collisions``: contacts begun between the robot and the obstacles' solids.
    ``adapted``: the adapted models' drift (:meth:`daisyd.planner.adapt.ModelAdapter.summary`), None
    when the models stayed as fitted. ``prediction_errors_m``: per tracked whole cycle, how far (m) it
    ended from where the model in force predicted.
    """

    reached: bool
    final_distance_m: float
    cycles: int
    path: list[tuple[float, float]]
    waypoints: list[tuple[float, float]]
    waypoint_distances_m: list[float] = field(default_factory=list)
    primitives: list[str] = field(default_factory=list)
    tracked_path: list[tuple[float, float]] = field(default_factory=list)
    #: True (x, y) every 0.1 s, for plots.
    fine_path: list[tuple[float, float]] = field(default_factory=list)
    state: str = ""
    reason: str = ""
    #: Contacts begun between the robot and the obstacles' solids (``PyBulletBackend.collisions``).
    collisions: int = 0
    adapted: dict[str, Any] | None = None
    prediction_errors_m: list[float] = field(default_factory=list)
    #: The adapted models at the end (None when not adapting), to save as a library version.
    adapted_models: CoarseModels | None = None
    #: Dead joints found while walking (:class:`daisyd.planner.damage.DamageEvent` as JSON), in order.
    damage: list[dict[str, Any]] = field(default_factory=list)
    #: True (x m, y m, yaw rad) at the end, where a walk that goes on (``run_goal_episode(start_pose=)``) begins.
    end_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Waypoints passed (the index of the one walked to when the episode ended).
    waypoint_index: int = 0
    #: Cycles in which a joint (the dead joint's own swing left out) held a speed past the hardware's
    #: overspeed trip (:data:`~daisyd.safety.OVERSPEED_FACTOR` times its rating through
    #: :data:`~daisyd.safety.OVERSPEED_PERSIST_S`: ``CycleRecord.held_speed_ratio``), and the first of
    #: them (1-based; None for none): the simulator walks on, the robot's safety layer would have
    #: stopped it there.
    trip_cycles: int = 0
    first_trip_cycle: int | None = None

    def summary(self) -> dict[str, Any]:
        return {"reached": self.reached, "state": self.state, "reason": self.reason,
                "final_distance_m": round(self.final_distance_m, 4), "cycles": self.cycles,
                "path": [[round(x, 4), round(y, 4)] for x, y in self.path], "collisions": self.collisions,
                "adapted": self.adapted, "trip_cycles": self.trip_cycles, "first_trip_cycle": self.first_trip_cycle}


def tracker_config(noise_m: float, dropout: float) -> Any:
    """The simulated tracker for ``--tracking-noise`` (position std, m; heading std the same number in
    rad) and ``--tracking-dropout`` (chance per second that tracking is lost, each loss lasting 1 s)."""
    from daisyd.sim.backend import TrackerConfig

    if not math.isfinite(noise_m) or noise_m < 0:
        raise ValueError(f"tracking noise must be finite and >= 0 m, got {noise_m}")
    if not math.isfinite(dropout) or not 0 <= dropout <= 1:
        raise ValueError(f"tracking dropout must be a probability in [0, 1], got {dropout}")
    return TrackerConfig(noise_m=noise_m, noise_rad=noise_m, dropout_rate_hz=dropout, dropout_duration_s=1.0)


def run_goal_episode(library: PrimitiveLibrary, models: CoarseModels, waypoints: Sequence[tuple[float, float]],
                     *, friction: float = 0.85, tracking_noise_m: float = 0.0, tracking_dropout: float = 0.0,
                     max_cycles: int = 200, seed: int = 0, horizon: int = defaults.PLANNER_HORIZON,
                     tolerance_m: float = DEFAULT_TOLERANCE_M, orientation_weight: float = 0.0,
                     progress_weight: float = DEFAULT_PROGRESS_WEIGHT, context: bool = False,
                     diverge_cycles: int = DEFAULT_DIVERGE_CYCLES, diverge_margin_m: float = DEFAULT_DIVERGE_MARGIN_M,
                     on_cycle: Callable[[GoalStatus], None] | None = None,
                     recorder: Recorder | None = None, obstacles: Sequence[Zone] = (),
                     obstacle_margin_m: float = DEFAULT_MARGIN_M, obstacle_detour: bool = True,
                     floor: Floor | None = None, adapt: AdaptConfig | None = None,
                     dead_joint: DeadJoint | None = None, stop_on_damage: bool = False,
                     start_pose: tuple[float, float, float] | None = None) -> EpisodeResult:
    """Walk from the origin (facing +x), or from ``start_pose`` (x m, y m, yaw rad: the robot put down
    standing there), through ``waypoints`` on a fresh simulated Daisy.

    ``floor``: friction zones and a slope (:class:`daisyd.sim.floor.Floor`; ``friction`` holds outside
    the zones). ``adapt``: update the coarse models from every cycle walked
    (:class:`daisyd.planner.adapt.AdaptConfig`); None keeps them as given.

    ``dead_joint``: the simulated robot walks with that joint limp or locked
    (:class:`daisyd.sim.damage.DeadJoint`). An episode with one, or with ``stop_on_damage``, watches
    for dead joints (:class:`daisyd.planner.damage.DeadJointDetector`, a window of one cycle) and
    reports them in ``damage``; with ``stop_on_damage`` the episode ends at the tick one is found (state "damaged",
    the cycle under way cut short), for the caller to recover (:mod:`daisyd.planner.recovery`).

    ``obstacles``: keep-out zones, built as solids in the simulator and kept clear of by the planner
    with the body radius plus ``obstacle_margin_m`` (``obstacle_detour``: see
    :class:`daisyd.obstacles.KeepOut`); a waypoint inside one (inflated), or one no path
    keeps clear to, is a ValueError, raised before anything is simulated.

    With ``recorder`` (:class:`daisyd.recording.Recorder`) every tick, cycle and decision goes to its
    outputs, and the outcome at the end.

    Raises :class:`daisyd.planner.coarse.StaleModelsError` when ``models`` were not fitted on
    ``library``'s primitives as they are now, before anything is simulated."""
    from daisyd.control import ControlLoop
    from daisyd.planner.coarse import planning_period_of
    from daisyd.planner.damage import DeadJointDetector
    from daisyd.sim.backend import PyBulletBackend

    check_fitted_on(library, models)
    tracker = tracker_config(tracking_noise_m, tracking_dropout)
    keep = KeepOut(obstacles, obstacle_margin_m, detour=obstacle_detour) if obstacles else None
    if start_pose is not None and not all(math.isfinite(v) for v in start_pose):
        raise ValueError(f"the start pose must be finite, got {start_pose}")
    origin = (0.0, 0.0) if start_pose is None else (float(start_pose[0]), float(start_pose[1]))
    if keep is not None:
        for i, point in enumerate(waypoints):
            keep.check_goal(point, origin if i == 0 else waypoints[i - 1])
    backend = PyBulletBackend(friction=friction, tracker=tracker, seed=seed, obstacles=tuple(obstacles), floor=floor,
                              dead_joint=dead_joint)
    try:
        if start_pose is not None:
            from daisyd.types import Pose

            backend.reset(Pose(origin[0], origin[1], 0.0, yaw=float(start_pose[2])))
        runner = GoalRunner(library, models, waypoints, horizon=horizon, tolerance_m=tolerance_m,
                            orientation_weight=orientation_weight, progress_weight=progress_weight, context=context,
                            max_cycles=max_cycles, diverge_cycles=diverge_cycles, diverge_margin_m=diverge_margin_m,
                            read_state=backend.read, obstacles=keep, adapt=adapt)
        scheduler: Callable[[Any], Any] = runner
        if recorder is not None:
            def scheduler(last: Any) -> Any:
                # One decision per cycle played: the one that chose it, as it starts.
                request = runner(last)
                if request is not None:
                    recorder.plan(runner.status(), request.name)
                return request

        loop = ControlLoop(backend, scheduler=scheduler)
        if dead_joint is not None:
            loop.speed_scale = robot.speed_scale([dead_joint.index])
        if recorder is not None:
            recorder.attach(loop)
        start = backend.true_pose()
        path = [(start.x, start.y)]
        names: list[str] = []
        trips: list[int] = []

        def cycle_end(record: Any) -> None:
            pose = backend.true_pose()
            path.append((pose.x, pose.y))
            names.append(record.name)
            if record.held_speed_ratio > OVERSPEED_FACTOR:
                trips.append(len(names))
            if on_cycle is not None:
                on_cycle(runner.status())

        fine = [(start.x, start.y)]
        every = max(1, int(round(0.1 * backend.rate_hz)))

        def tick_end(telemetry: Any) -> None:
            if telemetry.tick % every == every - 1:
                pose = backend.true_pose()
                fine.append((pose.x, pose.y))

        loop.cycle_listeners.append(cycle_end)
        loop.tick_listeners.append(tick_end)
        detector = DeadJointDetector(max(2, int(round(planning_period_of(library) * backend.rate_hz))))
        if dead_joint is not None or stop_on_damage:
            loop.tick_listeners.append(detector.on_tick)
        if recorder is not None:
            detector.on_event = lambda e: recorder.event("dead_joint", e.message, "error")
        backend.enable()
        while not runner.done:
            if not backend.enabled:
                raise RuntimeError("the backend disabled itself during the goal episode")
            if stop_on_damage and detector.events:
                loop.abort()
                break
            loop.tick()
        backend.disable()
        status = runner.status()
        damaged = bool(stop_on_damage and detector.events)
        if damaged:
            first = detector.events[0]
            status = replace(status, state="damaged", reason=first.message)
        collisions = backend.collisions
        end = backend.true_pose()
        if recorder is not None:
            recorder.outcome(status)
            recorder.event(f"goal_{status.state}", f"goal {status.state.replace('_', ' ')} after {status.cycles} "
                           "cycles" + (f": {status.reason}" if status.reason else ""),
                           "info" if status.reached else "warning")
    finally:
        backend.close()
    wps = [(float(x), float(y)) for x, y in waypoints]
    # Closest true approach to each waypoint over the whole path.
    p = np.asarray(path)
    wp_d = [float(np.min(np.hypot(p[:, 0] - x, p[:, 1] - y))) for x, y in wps]
    (gx, gy), (fx, fy) = wps[-1], path[-1]
    return EpisodeResult(reached=status.reached, final_distance_m=float(math.hypot(fx - gx, fy - gy)),
                         cycles=status.cycles, path=path, waypoints=wps, waypoint_distances_m=wp_d,
                         primitives=names, tracked_path=list(status.path), fine_path=fine, state=status.state,
                         reason=status.reason, collisions=collisions, adapted=runner.adaptation(),
                         prediction_errors_m=list(runner.prediction_errors_m),
                         adapted_models=runner.models if runner.adapter is not None else None,
                         damage=[e.to_json() for e in detector.events], end_pose=(end.x, end.y, end.yaw),
                         waypoint_index=status.index, trip_cycles=len(trips), first_trip_cycle=trips[0] if trips else None)


def log_stderr(message: str) -> None:
    print(f"daisyd: {message}", file=sys.stderr)
