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

import time
from pathlib import Path

import numpy as np

from daisyd import robot
from daisyd.backend import BackendError
from daisyd.drivers.actuated import ActuatedBackend
from daisyd.drivers.config import HardwareConfig, load_config
from daisyd.drivers.motors import ArrayReading, MotorArray, MotorError
from daisyd.drivers.safety import EventHub, check_limits
from daisyd.drivers.tracker import Tracker, UdpPoseTracker
from daisyd.types import RobotState


class HardwareBackend(ActuatedBackend):
    """Daisy on CAN motors and a tracker. ``motors`` / ``tracker`` may be handed in (else built from
    ``config``); ``owned`` are extra resources closed with the backend (an in-process emulator). The state,
    stops, watchdog and close are :class:`~daisyd.drivers.actuated.ActuatedBackend`'s."""

    NAME = "hardware"
    UNITS = "motors"
    MOTORS_OFF = "the motors left motor mode: zero torque"
    config: HardwareConfig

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
        self._init_safety(config.watchdog.command_timeout_s)
        self._reading: ArrayReading = self.motors.query()
        self._start_keeper("daisyd-hw-keeper")

    # -- the bus -----------------------------------------------------------------------------------
    def _feedback(self, now: float) -> ArrayReading:
        return self._reading

    def _fresh(self, r: ArrayReading) -> np.ndarray:
        return r.fresh

    def _last_exchange_t(self) -> float:
        return self._reading.t

    def _in_motor_mode(self) -> bool:
        return self.motors.enabled

    def _measured_q(self) -> np.ndarray:
        return self._reading.q

    def _send_hold(self, q: np.ndarray, kp: float, kd: float) -> None:
        self._after(self.motors.stop(q, kp, kd))

    def _exit_motor_mode(self) -> None:
        self._after(self.motors.exit_motor_mode())

    def _command(self, safe: np.ndarray, r: ArrayReading) -> None:
        self._after(self.motors.command(safe))

    def _release(self) -> None:
        self.motors.close()  # exits motor mode if the stop did not get to it in time

    def _after(self, reading: ArrayReading) -> None:
        """Bookkeeping after any exchange: faults and limit checks."""
        self._reading = reading
        self.last_sent = reading.sent
        if reading.new_faults:
            self._trip(f"motor fault: {', '.join(reading.new_faults)}")
        self._count_limits(reading.q, reading.qd, reading.tau, reading.fresh & np.isfinite(reading.q))

    def read(self) -> RobotState:
        with self._lock:
            self._refuse_if_closed()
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
                              temperature=r.temperature.copy(), sent=np.nan_to_num(self.last_sent))

    # -- lifecycle ---------------------------------------------------------------------------------
    def enable(self) -> None:
        with self._lock:
            self._refuse_if_closed()
            self._refuse_if_latched()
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
            self._enabled_now()
            self.events.publish("enabled", "motors enabled")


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
        backend = HardwareBackend(cfg, owned=owned)
    except BaseException:
        for thing in owned:
            thing.close()  # type: ignore[attr-defined]
        raise
    if owned:
        # The emulator is this process's own: its motors answer once its threads run, so the backend is
        # handed over with every joint's first reading in (a motor not heard from yet reads as 0 rad).
        _await_first_readings(backend, 2.0, pose=False)
    return backend


def _await_first_readings(backend: HardwareBackend, timeout_s: float, pose: bool) -> None:
    """Polls ``backend`` until every motor has answered (and, with ``pose``, the tracker has a valid
    pose), or ``timeout_s`` has passed."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        valid = backend.read().pose_valid
        if np.isfinite(backend._reading.q).all() and (valid or not pose):
            return
        time.sleep(0.01)


def emulated_backend(cfg: HardwareConfig, wait_for_pose_s: float = 2.0) -> HardwareBackend:
    """A backend over an :class:`~daisyd.drivers.emulator.EmulatedDaisy` started on ``cfg``'s virtual buses in
    this process, its tracker on an ephemeral loopback port that the emulator streams to (so that several can run
    at once). Returns once the first pose and every motor's first reply have arrived, or after
    ``wait_for_pose_s``."""
    from daisyd.drivers.emulator import EmulatedDaisy

    tracker = UdpPoseTracker("127.0.0.1", 0, cfg.tracker.stale_s)
    emu = EmulatedDaisy(cfg, tracker_port=tracker.address[1])
    backend = HardwareBackend(cfg, tracker=tracker, owned=(emu,))
    _await_first_readings(backend, wait_for_pose_s, pose=True)
    return backend
