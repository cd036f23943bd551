"""The hardware safety layer: command watchdog, e-stop latch, limit checks and the fault events.

The clamps on commands are :mod:`daisyd.safety`'s (reused here, never copied); this module adds what
only hardware needs. Pure functions where possible: :func:`safe_velocities` and
:func:`check_limits` take arrays and return arrays / events; :class:`CommandWatchdog` and
:class:`EStopLatch` hold one timestamp or one flag and take the time as an argument.

Events: every fault or recovery is a :class:`SafetyEvent` published on an :class:`EventHub`.
The daemon subscribes with ``backend.events.subscribe(callback)`` (called from the thread that
detected the event: keep it short, e.g. put the event on a queue) or drains the hub's own bounded
queue with ``backend.events.drain()``. Event kinds:

``motor_fault`` (a motor stopped answering, or reported an error; ``joint`` set), ``reply_missed``
(a late or missing reply, counted before a fault), ``bus_error``, ``bus_off`` (``bus`` set),
``watchdog`` (no fresh command: joints held), ``watchdog_cleared``, ``estop`` (latched; needs
``reset_estop()``), ``estop_reset``, ``limit`` (a measured angle past a joint limit), ``overspeed``,
``overtorque``, ``tripped`` (the backend stopped the robot; ``write`` refused until ``disable`` or a
new ``enable``), ``stop`` (a stop began: joints held), ``stand_down`` (the hold gives way),
``motors_off`` (the stop ended with the motors out of motor mode), ``enable_failed``,
``tracking_lost``, ``tracking_restored``, ``enabled``, ``disabled``.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from daisyd import robot
from daisyd import safety as core_safety


@dataclass(frozen=True)
class SafetyEvent:
    """One fault or state change. ``t``: ``time.time()`` (s, wall clock, for the daemon's event table).
    ``kind``: see the module docstring. ``joint`` / ``bus``: what it concerns, when it concerns one."""

    t: float
    kind: str
    message: str
    joint: str = ""
    bus: str = ""


EventCallback = Callable[[SafetyEvent], None]


class EventHub:
    """Fan-out of safety events to subscribers, plus a bounded queue of the latest ``maxsize``."""

    def __init__(self, maxsize: int = 10_000):
        self._subscribers: list[EventCallback] = []
        self._queue: queue.Queue[SafetyEvent] = queue.Queue(maxsize)
        self._lock = threading.Lock()
        self.history: list[SafetyEvent] = []
        self.dropped = 0

    def subscribe(self, callback: EventCallback) -> None:
        with self._lock:
            self._subscribers.append(callback)

    def unsubscribe(self, callback: EventCallback) -> None:
        with self._lock:
            self._subscribers.remove(callback)

    def publish(self, kind: str, message: str, joint: str = "", bus: str = "") -> SafetyEvent:
        event = SafetyEvent(time.time(), kind, message, joint, bus)
        with self._lock:
            subscribers = list(self._subscribers)
            self.history.append(event)
            if len(self.history) > 10_000:
                del self.history[:5_000]
        try:
            self._queue.put_nowait(event)
        except queue.Full:
            self.dropped += 1
        for cb in subscribers:
            cb(event)
        return event

    def drain(self) -> list[SafetyEvent]:
        """Every event published since the last drain (oldest first)."""
        out: list[SafetyEvent] = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def kinds(self) -> list[str]:
        with self._lock:
            return [e.kind for e in self.history]


class CommandWatchdog:
    """Expires when no command has been fed for ``timeout_s``. Times are monotonic seconds."""

    def __init__(self, timeout_s: float):
        if not timeout_s > 0:
            raise ValueError(f"watchdog timeout must be > 0, got {timeout_s}")
        self.timeout_s = timeout_s
        self._last: float | None = None

    def feed(self, now: float) -> None:
        self._last = now

    def clear(self) -> None:
        """Forget the last command (after disable: the next enable starts fresh)."""
        self._last = None

    def expired(self, now: float) -> bool:
        """True when commands were being fed and the last is older than the timeout."""
        return self._last is not None and now - self._last > self.timeout_s


class EStopLatch:
    """Once tripped stays tripped until :meth:`reset`; the reason of the first trip is kept."""

    def __init__(self) -> None:
        self.reason = ""
        self._tripped = False

    @property
    def tripped(self) -> bool:
        return self._tripped

    def trip(self, reason: str) -> bool:
        """Latch; returns True if this call tripped it (False if it already was)."""
        if self._tripped:
            return False
        self._tripped, self.reason = True, reason
        return True

    def reset(self) -> None:
        self._tripped, self.reason = False, ""


def safe_velocities(qd_des: np.ndarray, q: np.ndarray, velocity_scale: float = 1.0,
                    blocked: np.ndarray | None = None) -> np.ndarray:
    """The command that may reach the motors (rad/s, (18,)): NaN -> 0, clipped to ``velocity_scale``
    times each motor's top speed, no motion further past a joint limit, and zero on ``blocked``
    joints (a bool mask (18,), e.g. faulted motors)."""
    out = core_safety.sanitize(np.asarray(qd_des, dtype=float))
    out = core_safety.clamp_velocities(out, robot.MAX_SPEED * velocity_scale)
    out = core_safety.stop_at_limits(out, np.where(np.isfinite(q), q, 0.0))
    if blocked is not None:
        out = np.where(blocked, 0.0, out)
    return out


@dataclass(frozen=True)
class Violation:
    """A measured value outside its limit: kind ``limit``, ``overspeed`` or ``overtorque``."""

    kind: str
    joint: str
    value: float
    limit: float


def check_limits(q: np.ndarray, qd: np.ndarray, tau: np.ndarray | None, position_margin_rad: float,
                 overspeed_factor: float, overtorque_factor: float,
                 valid: np.ndarray | None = None) -> list[Violation]:
    """Measured joint angles (rad), speeds (rad/s) and torques (N m), each (18,), against the robot's
    limits. ``valid`` masks joints whose reading is meaningful (faulted motors are skipped)."""
    ok = np.ones(robot.N_JOINTS, bool) if valid is None else np.asarray(valid, bool)
    out: list[Violation] = []
    lower = robot.JOINT_LOWER - position_margin_rad
    upper = robot.JOINT_UPPER + position_margin_rad
    for i in np.flatnonzero(ok & ((q < lower) | (q > upper))):
        out.append(Violation("limit", robot.JOINT_NAMES[i], float(q[i]),
                             float(lower[i] if q[i] < lower[i] else upper[i])))
    speed_limit = robot.MAX_SPEED * overspeed_factor
    for i in np.flatnonzero(ok & (np.abs(qd) > speed_limit)):
        out.append(Violation("overspeed", robot.JOINT_NAMES[i], float(qd[i]), float(speed_limit[i])))
    if tau is not None:
        torque_limit = robot.MAX_TORQUE * overtorque_factor
        for i in np.flatnonzero(ok & (np.abs(tau) > torque_limit)):
            out.append(Violation("overtorque", robot.JOINT_NAMES[i], float(tau[i]), float(torque_limit[i])))
    return out
