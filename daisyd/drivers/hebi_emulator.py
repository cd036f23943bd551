"""An emulated Daisy behind hebi-py's ``Group`` interface: 18 X-series modules with PyBullet physics behind
them, and the tracker as a UDP pose stream (the role :mod:`daisyd.drivers.emulator` plays behind the CAN bus).

:class:`EmulatedGroup` is a ``hebi.Group`` (a subclass with no C group under it): it takes real
``hebi.GroupCommand`` objects, reading their ``position``, ``velocity``, ``effort`` and gains
(``position_kp``, ``position_kd``, ``velocity_kp``; a gain once set stays, as a module keeps its gains),
and answers with :class:`EmulatedFeedback`, which carries the ``GroupFeedback`` fields the backend reads
under the same names (a ``GroupFeedback`` cannot be filled from Python).

A module, joint side (``q = sign * p + offset_rad`` as in the configuration):

* velocity alone: the module's velocity loop, taken as ideal (it runs at kHz inside the module), force
  capped at the model's peak torque;
* a position (with or without velocity and effort): control strategy 4, every physics step,
  ``position_kp (p - q) + (position_kd + velocity_kp) (v - qd) + effort`` (``v`` = 0 where not set; only
  ``position_kd`` when no velocity is set), capped at the peak torque; effort alone is a torque;
* nothing set, or its last command older than the group's ``command_lifetime`` (wall clock): no torque,
  the gearbox's back-drive friction only (``[hebi.models]``).

Time runs in lockstep with the commands: each ``send_command`` advances the world one control tick (``1 /
rate_hz``), before the group's feedback of that tick goes to the feedback handlers (on the sender's
thread). With no command for more than a tick and a half (the host stopped sending) the group's own thread
advances it at the same rate, so a robot whose host went away goes on living (and falls once its modules'
commands expire). Before the first command the world does not move (the robot set down standing).
Feedback also goes out from that thread at ``feedback_frequency``. Temperatures follow the first-order
model of :func:`daisyd.drivers.emulator.thermal_step` from ``ambient_c``; ``temperature_state`` reports
*Critical* past 80 deg C and *ExceedMaxMotor* past 100 (and the module then gives no torque).

Faults for tests: :meth:`EmulatedGroup.silence` (no feedback at all: a module or the network gone),
:meth:`EmulatedGroup.press_mstop`, :meth:`EmulatedGroup.heat` (set a winding's temperature).
"""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from daisyd import robot
from daisyd.drivers.emulator import Drive, PyBulletWorld, thermal_step
from daisyd.drivers.hebi import HebiConfig, import_hebi
from daisyd.drivers.tracker import PosePacket, encode_pose_packet
from daisyd.types import Pose

_Group: Any = import_hebi().Group

CRITICAL_C = 80.0
EXCEED_MAX_C = 100.0


@dataclass(frozen=True)
class EmulatedFeedback:
    """One group feedback, module side, (18,) arrays under ``hebi.GroupFeedback``'s names: ``position`` (rad),
    ``velocity`` (rad/s), ``effort`` (N m), ``motor_winding_temperature`` (deg C), ``temperature_state``,
    ``mstop_state``, ``command_lifetime_state`` (hebi-py's raw enum values), and what is commanded."""

    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    motor_winding_temperature: np.ndarray
    temperature_state: np.ndarray
    mstop_state: np.ndarray
    command_lifetime_state: np.ndarray
    position_command: np.ndarray
    velocity_command: np.ndarray
    effort_command: np.ndarray

    @property
    def size(self) -> int:
        return int(self.position.shape[0])


def _nan() -> np.ndarray:
    return np.full(robot.N_JOINTS, np.nan)


class EmulatedGroup(_Group):
    """The emulated Daisy as an 18-module ``hebi.Group``. ``pose_to``: where the tracker's pose packets go
    (None: no stream). Starts its thread on construction; :meth:`close` stops it."""

    def __init__(self, config: HebiConfig, pose_to: tuple[str, int] | None = None):
        # No super().__init__(): there is no C group behind this one.
        s = config.emulator
        self.config = config
        self.dt = 1.0 / config.rate_hz
        self.world = PyBulletWorld(config.rate_hz, s.physics_hz, s.seed, s.tracker_noise_m, s.tracker_noise_rad)
        self.rng = np.random.default_rng(s.seed)
        n = robot.N_JOINTS
        self._sign = np.array([j.sign for j in config.joints])
        self._offset = np.array([j.offset_rad for j in config.joints])
        self._peak = config.per_joint("max_torque")
        self._friction = config.per_joint("backdrive_friction_nm")
        self._damping = config.per_joint("backdrive_damping_nms")
        self._heating = config.per_joint("heating_c_per_nm2_s")
        self._cooling_s = config.per_joint("cooling_time_constant_s")
        self.temperature = np.full(n, float(s.ambient_c))
        # Module side, as the modules hold them.
        self.position_kp = np.full(n, s.position_kp)
        self.position_kd = np.full(n, s.position_kd)
        self.velocity_kp = np.full(n, s.velocity_kp)
        self._p_cmd, self._v_cmd, self._e_cmd = _nan(), _nan(), _nan()
        self._cmd_at = np.full(n, -math.inf)
        self._lifetime_ms = 0
        self._feedback_hz = 100.0
        self._handlers: list[Callable[[Any], None]] = []
        self._lock = threading.RLock()
        self._new = threading.Condition(self._lock)
        self._latest: EmulatedFeedback | None = None
        self._fresh = False
        self._silent = False
        self._mstop = False
        self.started = False
        self.steps = 0
        self.commands = 0
        self._last_command = -math.inf
        self._idle_stepped_at = -math.inf
        self._sock: socket.socket | None = None
        self._pose_to = pose_to
        if pose_to is not None:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._pose_seq = 0
        self._pose_sent_at = -math.inf
        self._running = True
        with self._lock:
            self._publish()
        self._thread = threading.Thread(target=self._run, name="hebi-emulated-group", daemon=True)
        self._thread.start()

    def __repr__(self) -> str:
        return f"EmulatedGroup(size={robot.N_JOINTS}, feedback_frequency={self._feedback_hz})"

    __str__ = __repr__

    # -- hebi.Group's interface ------------------------------------------------------------------------
    @property
    def size(self) -> int:
        return robot.N_JOINTS

    @property
    def feedback_frequency(self) -> float:
        return self._feedback_hz

    @feedback_frequency.setter
    def feedback_frequency(self, value: float) -> None:
        if not value >= 0:
            raise ValueError("feedback_frequency must be >= 0")
        self._feedback_hz = float(value)

    @property
    def command_lifetime(self) -> int:
        return self._lifetime_ms

    @command_lifetime.setter
    def command_lifetime(self, value: int) -> None:
        if value < 0:
            raise ValueError("command_lifetime must be >= 0 (ms)")
        self._lifetime_ms = int(value)

    def send_command(self, group_command: Any) -> bool:
        """Take a ``hebi.GroupCommand`` of 18 modules; the world advances one tick; feedback follows."""
        if group_command.size != robot.N_JOINTS:
            raise ValueError(f"the command is for {group_command.size} modules, the group has {robot.N_JOINTS}")
        p = np.asarray(group_command.position, dtype=float)
        v = np.asarray(group_command.velocity, dtype=float)
        e = np.asarray(group_command.effort, dtype=float)
        gains = [np.asarray(getattr(group_command, k), dtype=float) for k in ("position_kp", "position_kd",
                                                                              "velocity_kp")]
        now = time.monotonic()
        with self._lock:
            self.commands += 1
            for held, new in zip((self.position_kp, self.position_kd, self.velocity_kp), gains, strict=True):
                np.copyto(held, new, where=np.isfinite(new))
            # A fresh GroupCommand reads position 0 where none was set: what counts is what the sender set,
            # which hebi-py marks with NaN when cleared; a command with no setpoint at all is a gains message.
            if np.isfinite(v).any() or np.isfinite(e).any() or np.isfinite(p).any():
                if not (np.isfinite(v).any() or np.isfinite(e).any()) and not np.any(p):
                    return True  # only gains (read_gains leaves position at 0 and nothing else set)
                self._p_cmd, self._v_cmd, self._e_cmd = p, v, e
                self._cmd_at[:] = now
            elif not any(np.isfinite(g).any() for g in gains):
                # Nothing set at all: the modules are told to do nothing.
                self._p_cmd, self._v_cmd, self._e_cmd = _nan(), _nan(), _nan()
                self._cmd_at[:] = now
            self._last_command = now
            if np.isfinite(self._v_cmd).any() or np.isfinite(self._p_cmd).any():
                self.started = True
            self._step(now)
            fbk = self._publish()
        self._deliver(fbk)
        return True

    def send_command_with_acknowledgement(self, group_command: Any, timeout_ms: int | None = None) -> bool:
        return self.send_command(group_command) and not self._silent

    def send_feedback_request(self) -> bool:
        with self._lock:
            fbk = self._publish()
        self._deliver(fbk)
        return True

    def get_next_feedback(self, timeout_ms: float | None = None, reuse_fbk: Any = None) -> EmulatedFeedback | None:
        """The newest feedback not yet taken, else the next within ``timeout_ms`` (500 by default)."""
        deadline = time.monotonic() + (500.0 if timeout_ms is None else timeout_ms) / 1000.0
        with self._new:
            while not self._fresh or self._silent:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._new.wait(left)
            self._fresh = False
            return self._latest

    def add_feedback_handler(self, handler: Callable[[Any], None]) -> None:
        with self._lock:
            self._handlers.append(handler)

    def clear_feedback_handlers(self) -> None:
        with self._lock:
            self._handlers = []

    def request_info(self, timeout_ms: float | None = None, reuse_info: Any = None) -> None:
        return None

    # -- faults ------------------------------------------------------------------------------------
    def silence(self, silent: bool = True) -> None:
        """Stop (or resume) all feedback and acknowledgements, as a lost module or network does."""
        with self._lock:
            self._silent = silent

    def press_mstop(self, pressed: bool = True) -> None:
        """The M-stop button: while pressed the modules give no torque, and report it."""
        with self._lock:
            self._mstop = pressed

    def heat(self, joint: str, temperature_c: float) -> None:
        with self._lock:
            self.temperature[robot.JOINT_NAMES.index(joint)] = temperature_c

    # -- physics -----------------------------------------------------------------------------------
    def _drive(self, now: float) -> Drive:
        """What each module does over the next tick, joint side (see the module docstring)."""
        sign, off = self._sign, self._offset
        live = np.isfinite(self._cmd_at) & (self.temperature < EXCEED_MAX_C)
        if self._lifetime_ms > 0:
            live &= now - self._cmd_at <= self._lifetime_ms / 1000.0
        if self._mstop:
            live[:] = False
        p, v, e = self._p_cmd, self._v_cmd, self._e_cmd
        has_p, has_v, has_e = np.isfinite(p) & live, np.isfinite(v) & live, np.isfinite(e) & live
        servo = has_v & ~has_p & ~has_e
        kp = np.where(has_p, self.position_kp, 0.0)
        kd = np.where(has_p, self.position_kd, 0.0) + np.where(has_v & ~servo, self.velocity_kp, 0.0)
        q_target = np.where(has_p, sign * np.nan_to_num(p) + off, 0.0)
        qd_target = np.where(has_v, sign * np.nan_to_num(v), 0.0)
        torque = np.where(has_e, sign * np.nan_to_num(e), 0.0)
        return Drive(servo, np.where(servo, qd_target, 0.0), self._peak.copy(), kp, kd, q_target,
                     np.where(servo, 0.0, qd_target), torque, self._friction, self._damping)

    def _step(self, now: float) -> None:
        if not self.started:
            return
        self.world.step(self._drive(now))
        self.temperature = thermal_step(self.temperature, self.world.motor_torque, self.dt, self._heating,
                                        self._cooling_s, self.config.emulator.ambient_c)
        self.steps += 1
        self._send_pose(now, force=True)

    def _publish(self) -> EmulatedFeedback | None:
        """The feedback of the world as it is now (None while silent); kept for ``get_next_feedback``."""
        if self._silent:
            return None
        q, qd, _ = self.world.joint_state()
        sign, off = self._sign, self._offset
        now = time.monotonic()
        live = np.isfinite(self._cmd_at) & ((self._lifetime_ms == 0) | (now - self._cmd_at <= self._lifetime_ms / 1e3))
        t = self.temperature
        state = np.where(t >= EXCEED_MAX_C, 2, np.where(t >= CRITICAL_C, 1, 0))
        fbk = EmulatedFeedback(sign * (q - off), sign * qd, sign * self.world.motor_torque, t.copy(), state,
                               np.full(robot.N_JOINTS, 0 if self._mstop else 1),
                               np.where(live, 2, 0), self._p_cmd.copy(), self._v_cmd.copy(), self._e_cmd.copy())
        self._latest, self._fresh = fbk, True
        self._new.notify_all()
        return fbk

    def _deliver(self, fbk: EmulatedFeedback | None) -> None:
        if fbk is None:
            return
        with self._lock:
            handlers = list(self._handlers)
        for h in handlers:
            h(fbk)

    # -- tracker stream ----------------------------------------------------------------------------
    def true_pose(self) -> Pose:
        return self.world.true_pose()

    def _send_pose(self, now: float, force: bool = False) -> None:
        if self._sock is None or self._pose_to is None:
            return
        if not force and now - self._pose_sent_at < 1.0 / self.config.emulator.tracker_rate_hz:
            return
        pose, valid = self.world.observe()
        self._pose_seq += 1
        with contextlib.suppress(OSError):
            self._sock.sendto(encode_pose_packet(PosePacket(self._pose_seq, self.world.t, pose, valid)), self._pose_to)
            self._pose_sent_at = now

    # -- the group's own thread ------------------------------------------------------------------------
    def _run(self) -> None:
        next_feedback = time.monotonic()
        while self._running:
            time.sleep(min(self.dt, 0.002))
            now = time.monotonic()
            fbk = None
            with self._lock:
                idle = now - max(self._last_command, self._idle_stepped_at)
                if self.started and now - self._last_command > 1.5 * self.dt and idle >= self.dt:
                    self._step(now)
                    self._idle_stepped_at = now
                if self._feedback_hz > 0 and now >= next_feedback:
                    next_feedback = max(next_feedback + 1.0 / self._feedback_hz, now - 1.0 / self._feedback_hz)
                    fbk = self._publish()
                self._send_pose(now)
            self._deliver(fbk)

    def close(self) -> None:
        self._running = False
        self._thread.join(timeout=1.0)
        if self._sock is not None:
            self._sock.close()
        with self._lock:
            self.world.close()

    def __enter__(self) -> EmulatedGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
