"""What the CAN backend (:mod:`daisyd.drivers.hardware`) and the HEBI backend (:mod:`daisyd.drivers.hebi`)
share: the state (``enabled``, ``tripped``, ``stop_phase``), the tracker's lost / restored events, the
e-stop latch, trips, the damped stop (:class:`daisyd.safety.StopSequence`) stepped by a keeper thread, the
host's watchdog hold, the limit counts, the command path of ``write`` and ``close``.

A backend adds only what its bus does, through the hooks below: how it reads (``_feedback``), holds the
joints (``_send_hold``), leaves motor mode (``_exit_motor_mode``), commands velocities (``_command``), and
what it releases on close (``_release``). The stops and their events are described in
:mod:`daisyd.drivers.hardware`.
"""

from __future__ import annotations

import threading
import time
from abc import abstractmethod
from typing import Any, Protocol

import numpy as np

from daisyd import robot
from daisyd.backend import Backend, BackendError, BackendInactive, check_command
from daisyd.drivers.config import LimitSettings, TrackerSettings
from daisyd.drivers.safety import CommandWatchdog, EStopLatch, EventHub, check_limits, safe_velocities
from daisyd.drivers.tracker import Tracker
from daisyd.safety import StopSequence, StopSettings, StopStep
from daisyd.types import Pose


class ActuatedConfig(Protocol):
    """The parts of a backend's configuration that the shared logic reads."""

    @property
    def tracker(self) -> TrackerSettings: ...

    @property
    def limits(self) -> LimitSettings: ...

    @property
    def stop(self) -> StopSettings: ...


class Feedback(Protocol):
    """The parts of a backend's latest reading that the shared logic reads: joint angles (rad) and speeds
    (rad/s), (18,), and the faulted joints (names; anything ``in`` answers)."""

    @property
    def q(self) -> np.ndarray: ...

    @property
    def qd(self) -> np.ndarray: ...

    @property
    def faulted(self) -> Any: ...


class ActuatedBackend(Backend):
    """The shared half of a backend on real (or emulated) actuators; see the module docstring.

    ``NAME`` names the backend in its errors ("the NAME backend is closed"), ``UNITS`` what it enables
    ("motors enabled"), ``MOTORS_OFF`` the message of the ``motors_off`` event."""

    NAME = ""
    UNITS = ""
    MOTORS_OFF = ""

    config: ActuatedConfig
    events: EventHub
    tracker: Tracker
    _owned: tuple[object, ...]

    def _init_safety(self, command_timeout_s: float) -> None:
        """The shared state; the keeper thread starts with :meth:`_start_keeper`."""
        self.watchdog = CommandWatchdog(command_timeout_s)
        self.estop_latch = EStopLatch()
        self._lock = threading.RLock()
        self._active = False
        self._tripped = False
        self._watchdog_firing = False
        #: The angles the watchdog holds while it fires (rad, (18,)).
        self._watchdog_hold: np.ndarray | None = None
        #: The joint angles held while tracking is lost (None while it is not).
        self._lost_hold: np.ndarray | None = None
        self._tracking = False
        #: The stop under way (actuators still told the stop each tick), else None.
        self._stop: StopSequence | None = None
        self._violations: dict[tuple[str, str], int] = {}
        self._closed = False
        self._t0 = time.monotonic()
        self.last_sent = np.zeros(robot.N_JOINTS)

    def _start_keeper(self, name: str) -> None:
        self._stop_keeper = threading.Event()
        self._keeper = threading.Thread(target=self._keep, name=name, daemon=True)
        self._keeper.start()

    # -- what each bus does ----------------------------------------------------------------------------
    @abstractmethod
    def _feedback(self, now: float) -> Feedback:
        """The latest reading, checked (a check may trip)."""

    @abstractmethod
    def _fresh(self, r: Any) -> np.ndarray:
        """The joints whose reading in ``r`` is new and meaningful, (18,) bool."""

    @abstractmethod
    def _last_exchange_t(self) -> float:
        """When the bus last carried a command (``time.monotonic()``): the keeper waits a tick after it."""

    @abstractmethod
    def _in_motor_mode(self) -> bool:
        """True while the actuators act on the host's commands (a stop can hold them)."""

    @abstractmethod
    def _measured_q(self) -> np.ndarray:
        """The joint angles last measured (rad, (18,)): what a stop holds."""

    @abstractmethod
    def _send_hold(self, q: np.ndarray, kp: float, kd: float) -> None:
        """One exchange that holds every joint at ``q`` with the gains ``kp`` / ``kd``."""

    @abstractmethod
    def _exit_motor_mode(self) -> None:
        """The exchange that ends a stop: the actuators give no torque after it."""

    @abstractmethod
    def _command(self, safe: np.ndarray, r: Any) -> None:
        """One exchange commanding the (already clamped) joint velocities ``safe``."""

    def _clamp(self, safe: np.ndarray) -> np.ndarray:
        """Any further clamp of a command by the bus's own limits."""
        return safe

    def _commands_resumed(self, r: Any) -> None:
        """A ``write`` after the watchdog fired, before ``watchdog_cleared`` is published."""

    def _tracking_resumed(self, r: Any) -> None:
        """The first ``write`` with tracking back after it held the joints."""

    def _power_off_at_close(self) -> None:
        """At close, after the keeper thread ended: anything that leaves the actuators off."""

    def _release(self) -> None:
        """At close: the bus's resources (the tracker and ``owned`` are closed after it)."""

    # -- state -------------------------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self._active and not self._tripped

    @property
    def tripped(self) -> bool:
        """True after a fault tripped the backend (the robot stopped until ``disable``/``enable``)."""
        return self._tripped

    @property
    def stop_phase(self) -> str:
        """The phase of the stop under way (:data:`daisyd.safety.STOP_PHASES`), or "" when none is."""
        with self._lock:
            return "" if self._stop is None else self._stop.phase

    def _pose(self) -> tuple[Pose, bool]:
        pose, valid = self.tracker.latest()
        if valid != self._tracking:
            self._tracking = valid
            if valid:
                self.events.publish("tracking_restored", "tracking is back")
            else:
                self.events.publish("tracking_lost", "the tracker pose is invalid or stale")
        return pose, valid

    def _refuse_if_closed(self) -> None:
        if self._closed:
            raise BackendError(f"the {self.NAME} backend is closed")

    def _refuse_if_latched(self) -> None:
        if self.estop_latch.tripped:
            raise BackendError(f"the e-stop is latched ({self.estop_latch.reason}): reset it first")

    def _count_limits(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray | None, valid: np.ndarray) -> None:
        """Limit checks of one reading: a position excursion is reported once, as it starts; a speed or torque
        one once it has lasted ``persist_ticks`` readings (an impact back-drives a joint for a tick), and then
        it trips the backend."""
        lim = self.config.limits
        counts: dict[tuple[str, str], int] = {}
        for v in check_limits(q, qd, tau, lim.position_margin_rad, lim.overspeed_factor, lim.overtorque_factor,
                              valid):
            key = (v.kind, v.joint)
            counts[key] = n = self._violations.get(key, 0) + 1
            if v.kind == "limit" and n == 1:
                self.events.publish(v.kind, f"{v.joint}: measured {v.value:.3f}, limit {v.limit:.3f}", joint=v.joint)
            elif v.kind != "limit" and n == lim.persist_ticks:
                self.events.publish(v.kind, f"{v.joint}: measured {v.value:.3f}, limit {v.limit:.3f} for {n} ticks",
                                    joint=v.joint)
                self._trip(f"{v.kind} on {v.joint}")
        self._violations = counts

    # -- trips and stops ---------------------------------------------------------------------------------
    def _trip(self, reason: str) -> None:
        """Stop the robot: the stop's hold goes out at once (the detecting exchange is followed straight
        away by a stop exchange), then the stop goes on from the keeper thread."""
        if self._active and not self._tripped:
            self._tripped = True
            self.events.publish("tripped", f"robot stopped: {reason}")
            self._begin_stop(reason)

    def _begin_stop(self, reason: str) -> None:
        """Start the stop (unless one is under way or the actuators are off): every joint holds the angle
        last measured, from this very exchange on."""
        if self._stop is not None or not self._in_motor_mode():
            return
        st = self.config.stop
        self._stop = StopSequence(st, self._measured_q(), time.monotonic())
        self._watchdog_hold = None
        self.events.publish("stop", f"{reason}: joints held (kp {st.kp:g} N m/rad, kd {st.kd:g} N m s/rad)")
        self._send_stop(self._stop.step())

    def _send_stop(self, step: StopStep) -> None:
        """One exchange of the stop under way: its hold, or the exit from motor mode that ends it."""
        if step.off:
            self._stop = None
            self._exit_motor_mode()
            self.events.publish("motors_off", self.MOTORS_OFF)
        else:
            self._send_hold(step.q, step.kp, step.kd)

    def estop(self, reason: str = "e-stop") -> None:
        """Latch the e-stop: every joint holds its angle at once and the stop goes on; nothing else moves
        the robot until ``reset_estop()`` then ``enable()``."""
        with self._lock:
            if self.estop_latch.trip(reason):
                self.events.publish("estop", f"e-stop latched: {reason}")
            self._trip(reason)

    def reset_estop(self) -> None:
        """Clear the e-stop latch (explicitly; it never clears itself). The robot stays stopped."""
        with self._lock:
            if self.estop_latch.tripped:
                self.estop_latch.reset()
                self.events.publish("estop_reset", "e-stop latch reset")

    # -- lifecycle ---------------------------------------------------------------------------------------
    def _enabled_now(self) -> None:
        """The end of a successful ``enable``."""
        self.watchdog.clear()
        self._active, self._tripped, self._watchdog_firing = True, False, False
        self._watchdog_hold = None

    def disable(self) -> None:
        """Go inactive at once (``write`` refused) and stop the robot: the stop's hold goes out now and the
        stop goes on from the keeper thread (a stop already under way goes on unchanged)."""
        with self._lock:
            was = self._active
            self._active, self._tripped = False, False
            self.watchdog.clear()
            self._watchdog_hold = None
            if self._closed:
                return
            try:
                self._begin_stop("disable")
            finally:
                if was:
                    self.events.publish("disabled", f"{self.UNITS} disabled: the robot is being stopped")

    def write(self, qd_des: np.ndarray) -> None:
        cmd = check_command(qd_des)
        with self._lock:
            if not self._active:
                raise BackendInactive(f"the {self.NAME} backend is not enabled")
            now = time.monotonic()
            r = self._feedback(now)
            if self._tripped:
                raise BackendInactive(f"the {self.NAME} backend tripped on a fault: the robot is stopped; "
                                      "disable() or enable() again")
            self.watchdog.feed(now)
            if self._watchdog_firing:
                self._watchdog_firing, self._watchdog_hold = False, None
                self._commands_resumed(r)
                self.events.publish("watchdog_cleared", "fresh commands again")
            blocked = np.array([j in r.faulted for j in robot.JOINT_NAMES])
            safe = self._clamp(safe_velocities(cmd, r.q, self.config.limits.velocity_scale, blocked))
            if self.config.tracker.hold_when_lost and self.config.tracker.kind != "none" and not self._pose()[1]:
                # Hold the angles the joints had when tracking went: zero velocity alone is damping
                # without stiffness, and the body would sink under its weight.
                if self._lost_hold is None:
                    self._lost_hold = r.q.copy()
                st = self.config.stop
                self._send_hold(self._lost_hold, st.kp, st.kd)
                return
            if self._lost_hold is not None:
                self._lost_hold = None
                self._tracking_resumed(r)
            self._command(safe, r)

    # -- keeper thread: stops and the host's watchdog ----------------------------------------------------
    def _keep(self) -> None:
        period = self.dt
        while not self._stop_keeper.wait(period / 2):
            with self._lock:
                now = time.monotonic()
                if self._closed or now - self._last_exchange_t() < period:
                    continue
                r = self._feedback(now)
                if self._stop is not None:
                    before = self._stop.phase
                    step = self._stop.update(now, r.q, r.qd, self._fresh(r))
                    if step.phase == "stand_down" and before != "stand_down":
                        self.events.publish("stand_down", "the robot rests: the hold gives way at "
                                                          f"{self.config.stop.stand_down_speed_rad_s:g} rad/s")
                    self._send_stop(step)
                elif self._active and not self._tripped and self.watchdog.expired(now):
                    if not self._watchdog_firing:
                        self._watchdog_firing = True
                        self._watchdog_hold = r.q.copy()
                        self.events.publish("watchdog", f"no command for {self.watchdog.timeout_s * 1e3:.0f} ms: "
                                                        "joints held")
                    st = self.config.stop
                    assert self._watchdog_hold is not None
                    self._send_hold(self._watchdog_hold, st.kp, st.kd)

    def close(self) -> None:
        """Stop the robot and wait for the stop to end with the actuators off (at most the stop's longest,
        see :class:`daisyd.safety.StopSettings`), even where ``stop.exit_motor_mode`` is false: left on
        without a host, they would stop on their own timeout and let the robot fall."""
        if self._closed:
            return
        with self._lock:
            if self._active:
                self.disable()
            if self._stop is not None:
                self._stop.release()
        deadline = time.monotonic() + self.config.stop.longest_s + 1.0
        while self._stop is not None and self._keeper.is_alive() and time.monotonic() < deadline:
            time.sleep(self.dt)
        self._stop_keeper.set()
        self._keeper.join(timeout=1.0)
        with self._lock:
            self._power_off_at_close()
            self._stop = None
            self._closed = True
            try:
                self._release()
                self.tracker.close()
            finally:
                for thing in self._owned:
                    close = getattr(thing, "close", None)
                    if close is not None:
                        close()
