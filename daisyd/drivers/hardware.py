"""The hardware backend: the motor array and the tracker behind :class:`daisyd.backend.Backend`.

Lifecycle: inactive (``read`` polls the motors without asking torque of them) -> ``enable()``
(motors enabled one by one, see :mod:`daisyd.drivers.motors`) -> active (each ``write`` is one
exchange) -> ``disable()`` (zero velocity, motors out of closed loop).

Safety, in the order a command meets it: NaN / shape checks (``check_command``), the core clamps
(:func:`daisyd.drivers.safety.safe_velocities`: speed, joint limits), zero on faulted motors, zero
while tracking is lost (``tracker.hold_when_lost``). After every exchange the readings are checked
(:func:`daisyd.drivers.safety.check_limits`).

*Trips*: a motor fault, a bus-off, an overspeed / overtorque lasting ``limits.persist_ticks``, or :meth:`HardwareBackend.estop`
trip the backend: a zero-velocity exchange follows the one that detected it at once; from then on
``enabled`` is False, ``write`` raises ``BackendInactive``, and a keeper thread commands zero
velocity to every motor each tick until ``disable()``. ``enable()`` starts again (it re-tests every motor); after an e-stop it
first needs :meth:`HardwareBackend.reset_estop`.

Watchdog: while active, a keeper thread commands zero velocity each tick whenever no ``write`` came
for ``watchdog.command_timeout_s`` (event ``watchdog``); the next ``write`` takes over again
(``watchdog_cleared``). If this process stops altogether, the motors' own timeout is the second line.

Faults reach :attr:`RobotState.faults` (joint names of faulted motors, plus ``"estop"`` while the
latch is set) and :attr:`HardwareBackend.events` (:class:`daisyd.drivers.safety.EventHub`; the
daemon subscribes with ``backend.events.subscribe(callback)`` or drains ``backend.events.drain()``).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from daisyd import robot
from daisyd.backend import Backend, BackendError, BackendInactive, check_command
from daisyd.drivers.config import HardwareConfig, load_config
from daisyd.drivers.motors import ArrayReading, MotorArray, MotorError
from daisyd.drivers.safety import CommandWatchdog, EStopLatch, EventHub, check_limits, safe_velocities
from daisyd.drivers.tracker import Tracker, UdpPoseTracker, make_tracker
from daisyd.types import Pose, RobotState


class HardwareBackend(Backend):
    """Daisy on CAN motors and a tracker. ``motors`` / ``tracker`` may be handed in (else built from
    ``config``); ``owned`` are extra resources closed with the backend (an in-process emulator)."""

    def __init__(self, config: HardwareConfig, motors: MotorArray | None = None, tracker: Tracker | None = None,
                 events: EventHub | None = None, owned: tuple[object, ...] = ()):
        self.config = config
        self.rate_hz = config.rate_hz
        self.events = events or (motors.events if motors is not None else EventHub())
        self.motors = motors or MotorArray(config, self.events)
        self.motors.events = self.events
        try:
            tr = config.tracker
            self.tracker = tracker or make_tracker(tr.kind, tr.host, tr.port, tr.stale_s, tr.serial)
        except BaseException:
            self.motors.close()
            raise
        self._owned = owned
        self.watchdog = CommandWatchdog(config.watchdog.command_timeout_s)
        self.estop_latch = EStopLatch()
        self._lock = threading.RLock()
        self._active = False
        self._tripped = False
        self._watchdog_firing = False
        self._tracking = False
        self._t0 = time.monotonic()
        self._violations: dict[tuple[str, str], int] = {}
        self._closed = False
        self.last_sent = np.zeros(robot.N_JOINTS)
        self._reading: ArrayReading = self.motors.query()
        self._stop_keeper = threading.Event()
        self._keeper = threading.Thread(target=self._keep, name="daisyd-hw-keeper", daemon=True)
        self._keeper.start()

    # -- state -------------------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self._active and not self._tripped

    @property
    def tripped(self) -> bool:
        """True after a fault tripped the backend (zero velocity held until ``disable``/``enable``)."""
        return self._tripped

    def _pose(self) -> tuple[Pose, bool]:
        pose, valid = self.tracker.latest()
        if valid != self._tracking:
            self._tracking = valid
            if valid:
                self.events.publish("tracking_restored", "tracking is back")
            else:
                self.events.publish("tracking_lost", "the tracker pose is invalid or stale")
        return pose, valid

    def read(self) -> RobotState:
        with self._lock:
            if self._closed:
                raise BackendError("the hardware backend is closed")
            if not self._active and time.monotonic() - self._reading.t > self.dt:
                self._after(self.motors.query())
            r = self._reading
            pose, valid = self._pose()
            faults = r.faulted + (("estop",) if self.estop_latch.tripped else ())
            return RobotState(t=r.t - self._t0, q=np.where(np.isfinite(r.q), r.q, 0.0),
                              qd=np.where(np.isfinite(r.qd), r.qd, 0.0), pose=pose, pose_valid=valid,
                              tau=np.where(np.isfinite(r.tau), r.tau, 0.0), faults=faults)

    # -- trips -------------------------------------------------------------------------------------
    def _trip(self, reason: str) -> None:
        """Stop the robot: zero velocity goes out at once (the detecting exchange is followed straight
        away by a stop exchange), then on every tick from the keeper thread."""
        if self._active and not self._tripped:
            self._tripped = True
            self.events.publish("tripped", f"zero velocity held: {reason}")
            self._after(self.motors.stop())

    def estop(self, reason: str = "e-stop") -> None:
        """Latch the e-stop: zero velocity at once; ``reset_estop()`` then ``enable()`` to go on."""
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

    def _after(self, reading: ArrayReading) -> None:
        """Bookkeeping after any exchange: faults and limit checks."""
        self._reading = reading
        self.last_sent = reading.sent
        if reading.new_faults:
            self._trip(f"motor fault: {', '.join(reading.new_faults)}")
        valid = reading.fresh & np.isfinite(reading.q)
        lim = self.config.limits
        counts: dict[tuple[str, str], int] = {}
        for v in check_limits(reading.q, reading.qd, reading.tau, lim.position_margin_rad, lim.overspeed_factor,
                              lim.overtorque_factor, valid):
            key = (v.kind, v.joint)
            counts[key] = n = self._violations.get(key, 0) + 1
            # A position excursion is reported once, as it starts; a speed or torque one once it has lasted
            # persist_ticks readings (an impact back-drives a joint for a tick), and then it stops the robot.
            if v.kind == "limit" and n == 1:
                self.events.publish(v.kind, f"{v.joint}: measured {v.value:.3f}, limit {v.limit:.3f}", joint=v.joint)
            elif v.kind != "limit" and n == lim.persist_ticks:
                self.events.publish(v.kind, f"{v.joint}: measured {v.value:.3f}, limit {v.limit:.3f} for {n} ticks",
                                    joint=v.joint)
                self._trip(f"{v.kind} on {v.joint}")
        self._violations = counts

    # -- lifecycle ---------------------------------------------------------------------------------
    def enable(self) -> None:
        with self._lock:
            if self._closed:
                raise BackendError("the hardware backend is closed")
            if self.estop_latch.tripped:
                raise BackendError(f"the e-stop is latched ({self.estop_latch.reason}): reset it first")
            if self.enabled:
                return
            try:
                reading = self.motors.enable()
            except MotorError as e:
                self._active, self._tripped = False, False
                self.events.publish("enable_failed", str(e))
                raise BackendError(str(e)) from e
            off = check_limits(reading.q, np.zeros(robot.N_JOINTS), None, self.config.limits.position_margin_rad,
                               np.inf, np.inf)
            if off:
                self.motors.disable()
                raise BackendError("refusing to enable: joints outside their range (check calibration): "
                                   + ", ".join(f"{v.joint}={v.value:.2f}" for v in off))
            self._reading = reading
            self.watchdog.clear()
            self._active, self._tripped, self._watchdog_firing = True, False, False
            self.events.publish("enabled", "motors enabled")

    def disable(self) -> None:
        with self._lock:
            was = self._active
            self._active, self._tripped = False, False
            self.watchdog.clear()
            if self._closed:
                return
            try:
                self._reading = self.motors.disable()
                self.last_sent = np.zeros(robot.N_JOINTS)
            finally:
                if was:
                    self.events.publish("disabled", "motors disabled")

    def write(self, qd_des: np.ndarray) -> None:
        cmd = check_command(qd_des)
        with self._lock:
            if not self._active:
                raise BackendInactive("the hardware backend is not enabled")
            if self._tripped:
                raise BackendInactive("the hardware backend tripped on a fault: zero velocity held; "
                                      "disable() or enable() again")
            now = time.monotonic()
            self.watchdog.feed(now)
            if self._watchdog_firing:
                self._watchdog_firing = False
                self.events.publish("watchdog_cleared", "fresh commands again")
            r = self._reading
            blocked = np.array([j in r.faulted for j in robot.JOINT_NAMES])
            safe = safe_velocities(cmd, r.q, self.config.limits.velocity_scale, blocked)
            if self.config.tracker.hold_when_lost and self.config.tracker.kind != "none" and not self._pose()[1]:
                safe = np.zeros(robot.N_JOINTS)
            self._after(self.motors.command(safe))

    # -- keeper thread: watchdog and trips ---------------------------------------------------------
    def _keep(self) -> None:
        period = self.dt
        while not self._stop_keeper.wait(period / 2):
            with self._lock:
                if not self._active or self._closed:
                    continue
                now = time.monotonic()
                if self._tripped:
                    if now - self._reading.t >= period:
                        self._after(self.motors.stop())
                elif self.watchdog.expired(now) and now - self._reading.t >= period:
                    if not self._watchdog_firing:
                        self._watchdog_firing = True
                        self.events.publish("watchdog", f"no command for {self.watchdog.timeout_s * 1e3:.0f} ms: "
                                                        "zero velocity")
                    self._after(self.motors.stop())

    def close(self) -> None:
        if self._closed:
            return
        self._stop_keeper.set()
        self._keeper.join(timeout=1.0)
        with self._lock:
            try:
                if self._active:
                    self.disable()
            finally:
                self._closed = True
                self.motors.close()
                self.tracker.close()
                for thing in self._owned:
                    close = getattr(thing, "close", None)
                    if close is not None:
                        close()


def make_hardware_backend(config: HardwareConfig | str | Path) -> HardwareBackend:
    """The backend a configuration (or a TOML file) describes. With ``[hardware.emulator]
    in_process = true`` an :class:`~daisyd.drivers.emulator.EmulatedDaisy` is started on the same
    virtual buses first, and closed with the backend."""
    cfg = config if isinstance(config, HardwareConfig) else load_config(config)
    owned: tuple[object, ...] = ()
    if cfg.emulator is not None and cfg.emulator.in_process:
        from daisyd.drivers.emulator import EmulatedDaisy

        owned = (EmulatedDaisy(cfg),)
    try:
        return HardwareBackend(cfg, owned=owned)
    except BaseException:
        for thing in owned:
            thing.close()  # type: ignore[attr-defined]
        raise


def emulated_backend(cfg: HardwareConfig, wait_for_pose_s: float = 2.0) -> HardwareBackend:
    """A backend over an :class:`~daisyd.drivers.emulator.EmulatedDaisy` started on ``cfg``'s virtual buses in
    this process, its tracker on an ephemeral loopback port that the emulator streams to (so that several can run
    at once). Returns once the first pose has arrived, or after ``wait_for_pose_s``."""
    from daisyd.drivers.emulator import EmulatedDaisy

    tracker = UdpPoseTracker("127.0.0.1", 0, cfg.tracker.stale_s)
    emu = EmulatedDaisy(cfg, tracker_port=tracker.address[1])
    backend = HardwareBackend(cfg, tracker=tracker, owned=(emu,))
    deadline = time.monotonic() + wait_for_pose_s
    while not backend.read().pose_valid and time.monotonic() < deadline:
        time.sleep(0.01)
    return backend
