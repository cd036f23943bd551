"""The hardware backend: the motor array and the tracker behind :class:`daisyd.backend.Backend`.

Lifecycle: inactive (``read`` polls the motors without asking torque of them) -> ``enable()``
(motors enabled one by one, see :mod:`daisyd.drivers.motors`) -> active (each ``write`` is one
exchange) -> ``disable()`` (inactive at once; the robot is stopped as below).

Safety, in the order a command meets it: NaN / shape checks (``check_command``), the core clamps
(:func:`daisyd.drivers.safety.safe_velocities`: speed, joint limits), zero on faulted motors, and
while tracking is lost (``tracker.hold_when_lost``) the joints held at the angles they had then. After every exchange the readings are checked
(:func:`daisyd.drivers.safety.check_limits`).

*Stops*. These are MIT-mode motors on backdrivable gearboxes: out of motor mode a motor gives no
torque (no brake), so a standing robot whose motors leave motor mode falls onto its belly in about
0.2 s. Zero velocity is no better: on these motors it is damping alone (``kp = 0, kd``; the Mini
Cheetah's damping mode), and at the ``kd`` the firmware allows the 16 kg body still reaches the floor
within half a second. So every stop is one sequence, :class:`daisyd.safety.StopSequence` with the
``[hardware.stop]`` settings, run by a keeper thread one exchange per tick:

1. *hold*: at once (the exchange that detected the cause is followed straight away by a stop exchange),
   every motor holds the angle last measured, ``kp (q_stop - q) - kd qd`` on the motor; until the
   robot rests (every joint slower than ``rest_speed_rad_s`` for ``rest_s``) or ``max_s`` passed;
2. *stand-down* (with ``exit_motor_mode``): each target follows its joint at at most
   ``stand_down_speed_rad_s``, so the joints give way slowly to the robot's weight and it settles onto
   its belly (the motors only yield: none drives a joint), until it rests there (at most
   ``stand_down_max_s``);
3. *off*: the motors leave motor mode (event ``motors_off``). Without ``exit_motor_mode`` the hold is
   kept (phase ``held``) until ``enable()``.

Who stops: :meth:`HardwareBackend.estop` (latched: ``enable()`` is refused until
:meth:`HardwareBackend.reset_estop`; nothing but the stop itself moves the robot until then), a *trip*
(a motor fault, a bus-off, an overspeed / overtorque lasting ``limits.persist_ticks``: ``write``
raises ``BackendInactive`` until ``disable()`` or a new ``enable()``, which re-tests every motor), and
``disable()``. A stop under way is never restarted or cut short by another (the daemon's e-stop calls
``estop()`` then ``disable()``); ``enable()`` ends it (the motors go back to velocity control), and
:meth:`HardwareBackend.close` waits for it to end with the motors off, ``exit_motor_mode`` or not.
``stop_phase`` says where a stop is.

Watchdog: while active, a keeper thread makes every motor hold the angle it had when no ``write``
had come for ``watchdog.command_timeout_s`` (the stop's ``kp`` / ``kd``, event ``watchdog``), each
tick, in motor mode; the next ``write`` takes over again (``watchdog_cleared``). If this process stops
altogether, the motors' own timeout (``watchdog.motor_timeout_s``, their firmware's) is the second
line: a motor that hears nothing for that long latches a timeout fault and gives no torque, so the
robot falls; it guards against a runaway, not against a fall.

Temperatures reach :attr:`RobotState.temperature` as the motors last reported them (deg C; NaN for a
motor whose replies carry none, e.g. 6-byte MIT replies).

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
from daisyd.drivers.tracker import Tracker, UdpPoseTracker
from daisyd.safety import StopSequence, StopStep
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
            self.tracker = tracker or tr.make()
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
        #: The joint angles held while tracking is lost (None while it is not).
        self._lost_hold: np.ndarray | None = None
        self._t0 = time.monotonic()
        self._violations: dict[tuple[str, str], int] = {}
        self._closed = False
        #: The stop under way (motors still in motor mode, told the stop each tick), else None.
        self._stop: StopSequence | None = None
        #: The angles the watchdog holds while it fires (rad, (18,)).
        self._watchdog_hold: np.ndarray | None = None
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

    def read(self) -> RobotState:
        with self._lock:
            if self._closed:
                raise BackendError("the hardware backend is closed")
            # Only a robot that nothing commands is polled: a query asks no torque of a motor, so it would let
            # go of a stop's hold for a tick.
            if not self.enabled and self._stop is None and time.monotonic() - self._reading.t > self.dt:
                self._after(self.motors.query())
            r = self._reading
            pose, valid = self._pose()
            faults = r.faulted + (("estop",) if self.estop_latch.tripped else ())
            return RobotState(t=r.t - self._t0, q=np.where(np.isfinite(r.q), r.q, 0.0),
                              qd=np.where(np.isfinite(r.qd), r.qd, 0.0), pose=pose, pose_valid=valid,
                              tau=np.where(np.isfinite(r.tau), r.tau, 0.0), faults=faults,
                              temperature=r.temperature.copy())

    # -- trips -------------------------------------------------------------------------------------
    def _trip(self, reason: str) -> None:
        """Stop the robot: the stop's hold goes out at once (the detecting exchange is followed straight
        away by a stop exchange), then the stop goes on from the keeper thread."""
        if self._active and not self._tripped:
            self._tripped = True
            self.events.publish("tripped", f"robot stopped: {reason}")
            self._begin_stop(reason)

    def _begin_stop(self, reason: str) -> None:
        """Start the stop (unless one is under way or the motors are out of motor mode): every motor holds
        the angle last measured, from this very exchange on."""
        if self._stop is not None or not self.motors.enabled:
            return
        st = self.config.stop
        self._stop = StopSequence(st, self._reading.q, time.monotonic())
        self._watchdog_hold = None
        self.events.publish("stop", f"{reason}: joints held (kp {st.kp:g} N m/rad, kd {st.kd:g} N m s/rad)")
        self._send_stop(self._stop.step())

    def _send_stop(self, step: StopStep) -> None:
        """One exchange of the stop under way: its hold, or the exit from motor mode that ends it."""
        if step.off:
            self._stop = None
            self._after(self.motors.exit_motor_mode())
            self.events.publish("motors_off", "the motors left motor mode: zero torque")
        else:
            self._after(self.motors.stop(step.q, step.kp, step.kd))

    def estop(self, reason: str = "e-stop") -> None:
        """Latch the e-stop: every motor holds its angle at once and the stop goes on (see the module
        docstring); nothing else moves the robot until ``reset_estop()`` then ``enable()``."""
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
            # Enabling ends a stop under way: the motors are still in motor mode and go over to velocity control.
            was_stopping, self._stop = self._stop is not None, None
            try:
                reading = self.motors.enable()
            except MotorError as e:
                self._active, self._tripped = False, False
                self.events.publish("enable_failed", str(e))
                raise BackendError(str(e)) from e
            off = check_limits(reading.q, np.zeros(robot.N_JOINTS), None, self.config.limits.position_margin_rad,
                               np.inf, np.inf)
            if off:
                if was_stopping:
                    self._reading = reading
                    self._begin_stop("enable refused")  # the robot was held up: lay it down again
                else:
                    self.motors.disable()  # they were out of motor mode a moment ago: back to that
                raise BackendError("refusing to enable: joints outside their range (check calibration): "
                                   + ", ".join(f"{v.joint}={v.value:.2f}" for v in off))
            self._reading = reading
            self.watchdog.clear()
            self._active, self._tripped, self._watchdog_firing = True, False, False
            self._watchdog_hold = None
            self.events.publish("enabled", "motors enabled")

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
                    self.events.publish("disabled", "motors disabled: the robot is being stopped")

    def write(self, qd_des: np.ndarray) -> None:
        cmd = check_command(qd_des)
        with self._lock:
            if not self._active:
                raise BackendInactive("the hardware backend is not enabled")
            if self._tripped:
                raise BackendInactive("the hardware backend tripped on a fault: the robot is stopped; "
                                      "disable() or enable() again")
            now = time.monotonic()
            self.watchdog.feed(now)
            if self._watchdog_firing:
                self._watchdog_firing, self._watchdog_hold = False, None
                self.events.publish("watchdog_cleared", "fresh commands again")
            r = self._reading
            blocked = np.array([j in r.faulted for j in robot.JOINT_NAMES])
            safe = safe_velocities(cmd, r.q, self.config.limits.velocity_scale, blocked)
            if self.config.tracker.hold_when_lost and self.config.tracker.kind != "none" and not self._pose()[1]:
                # Hold the angles the joints had when tracking went: zero velocity alone is damping
                # without stiffness on these motors, and the body would sink under its weight.
                if self._lost_hold is None:
                    self._lost_hold = r.q.copy()
                st = self.config.stop
                self._after(self.motors.stop(self._lost_hold, st.kp, st.kd))
                return
            self._lost_hold = None
            self._after(self.motors.command(safe))

    # -- keeper thread: watchdog and trips ---------------------------------------------------------
    def _keep(self) -> None:
        period = self.dt
        while not self._stop_keeper.wait(period / 2):
            with self._lock:
                now = time.monotonic()
                if self._closed or now - self._reading.t < period:
                    continue
                if self._stop is not None:
                    r = self._reading
                    before = self._stop.phase
                    step = self._stop.update(now, r.q, r.qd, r.fresh)
                    if step.phase == "stand_down" and before != "stand_down":
                        self.events.publish("stand_down", "the robot rests: the hold gives way at "
                                                          f"{self.config.stop.stand_down_speed_rad_s:g} rad/s")
                    self._send_stop(step)
                elif self._active and not self._tripped and self.watchdog.expired(now):
                    if not self._watchdog_firing:
                        self._watchdog_firing = True
                        self._watchdog_hold = self._reading.q.copy()
                        self.events.publish("watchdog", f"no command for {self.watchdog.timeout_s * 1e3:.0f} ms: "
                                                        "joints held")
                    st = self.config.stop
                    self._after(self.motors.stop(self._watchdog_hold, st.kp, st.kd))

    def close(self) -> None:
        """Stop the robot and wait for the stop to end with the motors out of motor mode (at most the stop's
        longest, see :class:`daisyd.safety.StopSettings`), even where ``stop.exit_motor_mode`` is false: left
        in motor mode without a host, the motors would stop on their own timeout and let the robot fall."""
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
            self._stop = None
            self._closed = True
            try:
                self.motors.close()  # exits motor mode if the stop did not get to it in time
                self.tracker.close()
            finally:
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
    at once). Returns once the first pose and every motor's first reply have arrived, or after
    ``wait_for_pose_s``."""
    from daisyd.drivers.emulator import EmulatedDaisy

    tracker = UdpPoseTracker("127.0.0.1", 0, cfg.tracker.stale_s)
    emu = EmulatedDaisy(cfg, tracker_port=tracker.address[1])
    backend = HardwareBackend(cfg, tracker=tracker, owned=(emu,))
    deadline = time.monotonic() + wait_for_pose_s
    while not (backend.read().pose_valid and np.isfinite(backend._reading.q).all()) and time.monotonic() < deadline:
        time.sleep(0.01)
    return backend
