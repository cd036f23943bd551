"""The control loop: plays primitives on any backend, one tick at a time.

Each tick reads the backend, evaluates the active primitive at the current phase, turns the desired
angles into joint velocities with the paper's command law and writes them. A cycle lasts
``period_s`` seconds (``round(period_s * rate_hz)`` ticks) whatever the number of learning samples
per cycle; the samples (the paper: 100 per cycle) fall on evenly spread ticks.

A cycle may carry *exploration*: a table of offsets, one per sample (the learner's stochastic
policy drawn ahead for the whole cycle: its state is the phase, so every action of the cycle is known
before it starts). At sample ``k`` the action is ``a_k = mu(t_k) + noise[k]``, clipped into the joint
range; the offset ``a_k - mu(t_k)`` is then held until the next sample while the primitive's target
keeps moving, so exploration does not disturb the feed-forward velocity. A request is plain data
(primitive parameters and arrays, no callbacks), so it can be handed to a control loop anywhere.
The tick that takes a sample reports it in its :class:`Telemetry`.

Between cycles the loop asks its *scheduler* for the next cycle. With none to play, an enabled
robot holds the joint angles it has (stand still); an inactive one is only read.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from daisyd import robot, safety
from daisyd.backend import Backend
from daisyd.primitives import Primitive
from daisyd.types import Pose, RobotState


@dataclass(frozen=True)
class CycleRequest:
    """One cycle to play: a primitive, its name, the cycle period (s), and optional exploration:
    ``noise`` (samples_per_cycle, 18), the offsets (rad) added to the primitive's target at each sample."""

    name: str
    primitive: Primitive
    period_s: float
    samples_per_cycle: int = 100
    noise: np.ndarray | None = None
    tag: str = ""

    def __post_init__(self) -> None:
        if not np.isfinite(self.period_s) or self.period_s <= 0:
            raise ValueError(f"cycle period must be > 0 s, got {self.period_s}")
        if self.samples_per_cycle < 1:
            raise ValueError("samples_per_cycle must be >= 1")
        if self.noise is not None:
            noise = np.asarray(self.noise, dtype=float)
            if noise.shape != (self.samples_per_cycle, robot.N_JOINTS) or not np.all(np.isfinite(noise)):
                raise ValueError(f"exploration noise must be finite, of shape ({self.samples_per_cycle}, "
                                 f"{robot.N_JOINTS}); got {noise.shape}")
            object.__setattr__(self, "noise", noise)


@dataclass(frozen=True)
class Sample:
    """The robot at one learning sample, and the action taken there (desired angles, rad, (18,))."""

    index: int
    phase: float
    state: RobotState
    action: np.ndarray
    target: np.ndarray


@dataclass
class CycleRecord:
    """What happened over one cycle: the learner's and the coarse models' raw material.

    ``start``/``end``: robot states at the cycle's first tick and after its last. ``complete`` is
    False when the cycle was cut short (a stop, a fault); its samples are kept all the same.
    ``peak_speed_ratio``: the largest joint speed over its rating (:func:`daisyd.robot.speed_ratio`)
    that the loop measured at any of the cycle's ticks, where the samples see one tick in two or
    three: a foot striking the ground back-drives a joint past twice its rating for a few ticks, and
    the hardware's safety layer stops the robot at that. ``held_speed_ratio``: the largest a joint held
    through :data:`daisyd.safety.OVERSPEED_PERSIST_S` of readings (:class:`daisyd.safety.OverspeedWatch`),
    what the hardware's trip sees: past :data:`daisyd.safety.OVERSPEED_FACTOR` the robot would have been
    stopped in this cycle. The joints the loop's ``speed_scale`` leaves out (a joint known dead) are not
    counted in either.
    """

    name: str
    period_s: float
    start: RobotState
    samples: list[Sample] = field(default_factory=list)
    end: RobotState | None = None
    complete: bool = False
    tag: str = ""
    peak_speed_ratio: float = 0.0
    held_speed_ratio: float = 0.0

    @property
    def start_pose(self) -> Pose:
        return self.start.pose

    @property
    def end_pose(self) -> Pose:
        assert self.end is not None
        return self.end.pose

    @property
    def tracked(self) -> bool:
        """True if the tracker saw the body at both ends of the cycle."""
        return bool(self.start.pose_valid and self.end is not None and self.end.pose_valid)


@dataclass(frozen=True)
class Telemetry:
    """One tick, as the dashboard and logs see it."""

    tick: int
    state: RobotState
    command: np.ndarray
    primitive: str
    phase: float
    enabled: bool
    #: The learning sample this tick took (None on the others), and the tag of the cycle it belongs to.
    sample: Sample | None = None
    cycle_tag: str = ""
    #: The joint angles (rad, (18,)) the command law steered towards this tick: the primitive's target
    #: plus its exploration offset, or the angles held; None while disabled (nothing was commanded).
    target: np.ndarray | None = None


Scheduler = Callable[[CycleRecord | None], CycleRequest | None]


@dataclass(frozen=True)
class AheadScheduler:
    """A scheduler whose next cycle does not depend on the record of the cycle playing (playback; a
    training session's cycles inside an episode, ``now`` saying when).

    A loop that cannot ask between two ticks (the control core's client, in another process) asks it
    for cycle k+1 as soon as cycle k has started, handing it the record of cycle k-1, so that k+1 is
    queued before k ends and no boundary waits for the asking. Records still reach ``fn`` once each, in
    order, one cycle later than a plain scheduler gets them. The in-process loop asks it as any other.
    """

    fn: Scheduler
    #: Asked ahead only while this says so (None: always); otherwise asked at the boundary, as a plain
    #: scheduler, with the record of the cycle that ended.
    now: Callable[[], bool] | None = None
    #: A request handed out ahead and dropped unplayed (a stand, a stop) is offered again only while this
    #: holds for it (None: always); otherwise ``fn`` is asked afresh.
    keep: Callable[[CycleRequest], bool] | None = None

    def __call__(self, last: CycleRecord | None) -> CycleRequest | None:
        return self.fn(last)

    def asks_ahead(self) -> bool:
        return self.now is None or self.now()

    def keeps(self, request: CycleRequest) -> bool:
        return self.keep is None or self.keep(request)


class _ActiveCycle:
    def __init__(self, request: CycleRequest, state: RobotState, rate_hz: float):
        self.request = request
        self.n_ticks = max(1, int(round(request.period_s * rate_hz)))
        n = min(request.samples_per_cycle, self.n_ticks)
        # Sample k falls on the first tick at or after phase k / n.
        self.sample_ticks = {int(np.ceil(k * self.n_ticks / n)): k for k in range(n)}
        phases = np.arange(self.n_ticks) / self.n_ticks
        self.q_table, dq = request.primitive.evaluate(phases, state.q)
        self.qd_ff_table = dq / request.period_s
        self.offset = np.zeros(robot.N_JOINTS)
        self.tick = 0
        self.record = CycleRecord(request.name, request.period_s, state, tag=request.tag)


class ControlLoop:
    """Drives ``backend`` one tick per :meth:`tick` call (pacing belongs to the caller).

    ``scheduler`` is asked for the next cycle whenever none is active (with the record of the one
    that just ended, or None). Listeners get every tick's :class:`Telemetry` and every finished
    :class:`CycleRecord`; they run on the loop's thread and must be quick. ``speed_scale``
    (:func:`daisyd.robot.speed_scale`) is how each cycle's ``peak_speed_ratio`` weighs the joints:
    all of them, unless a joint known dead is left out.
    """

    def __init__(self, backend: Backend, gains: safety.Gains | None = None, scheduler: Scheduler | None = None):
        self.backend = backend
        self.gains = gains or safety.Gains()
        self.scheduler = scheduler
        self.tick_listeners: list[Callable[[Telemetry], None]] = []
        self.cycle_listeners: list[Callable[[CycleRecord], None]] = []
        self.ticks = 0
        self._active: _ActiveCycle | None = None
        self._hold: np.ndarray | None = None
        self._lock = threading.RLock()
        self._last_record: CycleRecord | None = None
        self.speed_scale = robot.speed_scale()
        #: What the hardware's overspeed trip would see of the readings so far (every tick's).
        self.overspeed = safety.OverspeedWatch(backend.rate_hz)

    @property
    def playing(self) -> CycleRequest | None:
        """The cycle in progress (None while holding or idle)."""
        active = self._active
        return active.request if active is not None else None

    @property
    def active_name(self) -> str:
        return self._active.request.name if self._active else ("hold" if self._hold is not None else "idle")

    def start(self, request: CycleRequest) -> None:
        """Begin ``request`` at the next tick, cutting short any cycle in progress."""
        with self._lock:
            state = self.backend.read()
            if self._active is not None:
                self._finish(state, complete=False)
            self._active = _ActiveCycle(request, state, self.backend.rate_hz)

    def hold_here(self) -> None:
        """From the next tick, hold the joints where they are then (after the backend was reset under
        the loop: a simulator's episode reset puts the joints somewhere else than the last cycle left
        them)."""
        with self._lock:
            self._hold = None

    def abort(self) -> CycleRecord | None:
        """Cut the active cycle short (its samples are kept and reported) and hold the joints."""
        with self._lock:
            if self._active is None:
                return None
            return self._finish(self.backend.read(), complete=False)

    def _finish(self, state: RobotState, complete: bool) -> CycleRecord:
        assert self._active is not None
        record = self._active.record
        record.end = state
        record.complete = complete
        self._active = None
        self._hold = state.q.copy()
        self._last_record = record
        for listener in self.cycle_listeners:
            listener(record)
        return record

    def tick(self) -> Telemetry:
        """One control tick: read, compute, write (only while enabled)."""
        with self._lock:
            state = self.backend.read()
            if self._active is None and self.scheduler is not None and self.backend.enabled:
                request = self.scheduler(self._last_record)
                self._last_record = None
                if request is not None:
                    self._active = _ActiveCycle(request, state, self.backend.rate_hz)
            cycle = self._active
            phase = 0.0
            sample: Sample | None = None
            held = self.overspeed.update(state.qd, self.speed_scale)
            if cycle is not None:
                i = cycle.tick
                phase = i / cycle.n_ticks
                ratio = float(self.overspeed.latest.max())  # robot.speed_ratio of this reading, as weighed
                if ratio > cycle.record.peak_speed_ratio:
                    cycle.record.peak_speed_ratio = ratio
                if held > cycle.record.held_speed_ratio:
                    cycle.record.held_speed_ratio = held
                target = cycle.q_table[i]
                k = cycle.sample_ticks.get(i)
                if k is not None:
                    action = target
                    noise = cycle.request.noise
                    if noise is not None:
                        action = np.clip(target + noise[k], robot.JOINT_LOWER, robot.JOINT_UPPER)
                        cycle.offset = action - target
                    sample = Sample(k, phase, state, action.copy(), target.copy())
                    cycle.record.samples.append(sample)
                steer = target + cycle.offset
                command = safety.command_law(steer, state.q, state.qd, cycle.qd_ff_table[i], self.gains)
            else:
                if self._hold is None:
                    self._hold = state.q.copy()
                steer = self._hold
                command = safety.command_law(steer, state.q, state.qd, None, self.gains)
            enabled = self.backend.enabled
            if enabled:
                self.backend.write(command)
            else:
                command = np.zeros(robot.N_JOINTS)
                self._hold = None
            telemetry = Telemetry(self.ticks, state, command, self.active_name, phase, enabled, sample,
                                  cycle.request.tag if cycle is not None else "", steer if enabled else None)
            self.ticks += 1
            if cycle is not None:
                cycle.tick += 1
                if cycle.tick >= cycle.n_ticks:
                    self._finish(self.backend.read(), complete=True)
            for listener in self.tick_listeners:
                listener(telemetry)
            return telemetry

    def play(self, request: CycleRequest) -> CycleRecord:
        """Play one whole cycle now (lockstep use: learning, fitting, tests). The backend must be enabled."""
        if not self.backend.enabled:
            raise RuntimeError("enable the backend before playing a primitive")
        self.start(request)
        assert self._active is not None
        active = self._active
        while self._active is active:
            self.tick()
        return active.record
