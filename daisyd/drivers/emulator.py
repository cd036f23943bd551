"""An emulated Daisy on the CAN bus: 18 MIT-mode motors with PyBullet physics behind them, and the
tracker as a UDP pose stream, with fault injection.

It speaks the protocol from the motors' side on the configuration's buses (python-can ``virtual``
in the same process, ``udp_multicast`` between processes), so the hardware backend cannot tell it
from the robot except by what it is told here.

Motors: each answers every frame at once with its latest state (6- or 8-byte reply; the 8-byte
form carries temperature and an error code). A motor starts in rest mode; ``FF..FC`` enters motor
mode, ``FF..FD`` leaves it, ``FF..FE`` sets its zero (refused in motor mode). In motor mode the host's
velocity command (``kp = 0`` and ``kd`` = the model's ``velocity_kd``, to one count) drives the joint
as a velocity servo (target ``v``, force capped at the actuator's peak torque): the motor's velocity
loop, taken as ideal, stiffer than ``kd`` alone would be. Any other command, a stop's hold or damping
included, is the MIT torque law ``kp (p - q) + kd (v - qd) + t``, capped at the peak torque and
evaluated every physics step, as the motor evaluates it far faster than the bus carries commands.

A motor out of motor mode gives no torque, as these motors do: no brake, only its gearbox's
back-drive friction, Coulomb (``backdrive_friction_nm``, N m) plus viscous (``backdrive_damping_nms``,
N m s / rad) per motor model in the configuration. The same friction is there in motor mode under the
torque law. So a robot let go of standing folds onto its belly in a fraction of a second, and a stop
that lets go shows as a fall. Before any motor has first entered motor mode the world does not move
(the robot is taken to be set down standing and steadied until it is first enabled); from then on time
passes whenever the host exchanges frames, enabled or not.
Temperature: each motor's winding warms with its losses and cools towards the room, a first-order
model (:func:`thermal_step`) with the motor model's ``heating_c_per_nm2_s`` and ``cooling_time_constant_s``
(see :class:`daisyd.drivers.config.MotorModel`) from ``ambient_c``, stepped with the physics (emulated
time). The losses go with the square of the torque the motor gives (its current), so a motor out of
motor mode, or dead, only cools (the gearbox's friction that then holds its joint heats no winding). The
8-byte reply reports it in whole degrees, as the protocol's byte does.
A motor in motor mode that hears nothing for ``watchdog.motor_timeout_s`` latches a timeout
(error code 1, zero torque like rest mode) until it is told to enter motor mode again: the motors' own
watchdog, as moteus latches a timeout fault and an ODrive disarms.

Physics runs in lockstep with the commands: once every motor has been commanded since the last
step the world advances one control tick, ``1 / rate_hz``. A partial batch (a motor or a bus that
the host no longer reaches) is stepped when the next exchange begins (a second command for a motor
already in the batch). Time is never advanced by the wall clock, so a loaded machine changes how
fast the emulated robot runs, not what it does. So the emulated robot moves exactly as fast as it is driven, in real time
under a paced loop and faster than real time in tests; with nobody commanding it the world waits.
Replies carry the state before the tick they start, as a real motor's would.

Faults (:class:`Fault`, also from text with :func:`parse_fault`): ``drop`` (replies dropped with
probability ``value``, default 1), ``late`` (replies delayed by ``value`` s), ``dead`` (no replies
and no torque: back-drive friction only), ``bus_off`` (the bus reports bus-off and carries nothing either way, so its motors
keep their last command until their own timeout), ``tracking_loss`` (pose
packets say invalid), ``noise`` (Gaussian noise of std ``value`` on reported angles, rad, and
velocities, rad/s), ``pose_noise`` (std ``value`` m / rad on the tracked pose). Each starts at
emulated time ``at_s`` and lasts ``duration_s``.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import math
import select
import socket
import threading
import time
from dataclasses import dataclass, replace

import can
import numpy as np

from daisyd import robot
from daisyd.drivers.config import EmulatorSettings, HardwareConfig, JointMotor, MotorModel
from daisyd.drivers.motors import CAN_ERR_BUSOFF
from daisyd.drivers.protocol import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    SET_ZERO_POSITION,
    MitCommand,
    MotorFeedback,
    decode_command,
    encode_reply,
)
from daisyd.drivers.tracker import PosePacket, encode_pose_packet
from daisyd.types import Pose

FAULT_KINDS = ("drop", "late", "dead", "bus_off", "tracking_loss", "noise", "pose_noise")
#: Error code an emulated motor reports after its own command timeout.
ERROR_TIMEOUT = 1


@dataclass(frozen=True)
class Fault:
    """An injected fault. ``target``: a joint name (drop, late, dead, noise), a bus name (bus_off), or
    "" for all. ``value``: probability (drop), delay in s (late), std (noise, pose_noise).
    ``at_s``/``duration_s``: when, in emulated seconds."""

    kind: str
    target: str = ""
    value: float = math.nan
    at_s: float = 0.0
    duration_s: float = math.inf

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; known: {', '.join(FAULT_KINDS)}")
        if not (math.isfinite(self.at_s) and self.at_s >= 0) or not self.duration_s > 0:
            raise ValueError("a fault needs at_s >= 0 and duration_s > 0")
        if self.kind in ("late", "noise", "pose_noise") and not (math.isfinite(self.value) and self.value > 0):
            raise ValueError(f"a {self.kind} fault needs a value > 0")
        if self.kind == "drop" and not math.isnan(self.value) and not 0 < self.value <= 1:
            raise ValueError("a drop fault's value is a probability in (0, 1]")
        if self.target and self.kind in ("drop", "late", "dead", "noise") and self.target not in robot.JOINT_NAMES:
            raise ValueError(f"fault target {self.target!r} is not a joint name")

    def active(self, t: float) -> bool:
        return self.at_s <= t < self.at_s + self.duration_s

    def hits(self, joint: str) -> bool:
        return not self.target or self.target == joint


def _fileno(bus: can.BusABC) -> int | None:
    try:
        fd = bus.fileno()
    except NotImplementedError:
        return None
    return fd if fd >= 0 else None


def parse_fault(text: str) -> Fault:
    """``KIND[:TARGET][=VALUE][@AT_S][+DURATION_S]``, e.g. ``dead:front_left_elbow@2``,
    ``late=0.01``, ``bus_off:front@1.5``, ``tracking_loss@3+2``, ``noise=0.002``."""
    rest = text.strip()
    duration = math.inf
    at = 0.0
    value = math.nan
    try:
        if "+" in rest:
            rest, d = rest.rsplit("+", 1)
            duration = float(d)
        if "@" in rest:
            rest, a = rest.rsplit("@", 1)
            at = float(a)
        if "=" in rest:
            rest, v = rest.rsplit("=", 1)
            value = float(v)
    except ValueError:
        raise ValueError(f"bad fault {text!r}: expected KIND[:TARGET][=VALUE][@AT_S][+DURATION_S]") from None
    kind, _, target = rest.partition(":")
    return Fault(kind, target, value, at, duration)


@dataclass
class _EmuMotor:
    index: int
    joint: JointMotor
    model: MotorModel
    bus: str
    mode: str = "rest"  # rest | motor | timeout
    command: MitCommand = MitCommand()
    last_frame: float = -math.inf
    zero_offset: float = 0.0  # motor-side position zero (rad, motor frame)


@dataclass(frozen=True)
class Drive:
    """What the motors do over the next control tick, joint side, (18,) arrays.

    ``servo`` joints track ``velocity`` (rad/s) with at most ``force`` (N m). The others follow the MIT
    law ``clip(kp (q_target - q) + kd (qd_target - qd) + torque, +-peak)`` (N m / rad, N m s / rad, rad,
    rad/s, N m), evaluated every physics step, against back-drive ``friction`` (Coulomb, N m) and
    ``damping`` (viscous, N m s / rad). A motor that gives no torque has all its gains zero."""

    servo: np.ndarray
    velocity: np.ndarray
    force: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    q_target: np.ndarray
    qd_target: np.ndarray
    torque: np.ndarray
    friction: np.ndarray
    damping: np.ndarray

    def law(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """The torque-law joints' motor torque minus the viscous friction (N m), at state ``q``, ``qd``."""
        return self.law_motor_torque(q, qd) - np.where(self.servo, 0.0, self.damping * qd)

    def law_motor_torque(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """What the torque-law joints' motors give at ``q``, ``qd`` (N m; the friction is the gearbox's)."""
        tau = self.kp * (self.q_target - q) + self.kd * (self.qd_target - qd) + self.torque
        return np.where(self.servo, 0.0, np.clip(tau, -robot.MAX_TORQUE, robot.MAX_TORQUE))


def thermal_step(temperature: np.ndarray, torque: np.ndarray, dt: float, heating: np.ndarray,
                 time_constant: np.ndarray, ambient: float) -> np.ndarray:
    """Motor temperatures (deg C, (n,)) after ``dt`` s at ``torque`` (N m, (n,)), held over the step.

    First order, ``dT/dt = heating tau^2 - (T - ambient) / time_constant`` (deg C / s per N m squared,
    s), solved exactly over the step: the temperature relaxes towards its steady state
    ``ambient + heating time_constant tau^2`` with the time constant, so any step length is stable.
    """
    steady = ambient + heating * time_constant * np.square(torque)
    return steady + (temperature - steady) * np.exp(-dt / time_constant)


class KinematicWorld:
    """Motors without a robot: each joint follows its velocity command exactly (for protocol
    benchmarks, where physics would only measure PyBullet)."""

    def __init__(self, dt: float):
        self.dt = dt
        self.q = robot.STAND_POSE.copy()
        self.qd = np.zeros(robot.N_JOINTS)
        self.t = 0.0
        #: What each motor gave over the last tick (N m): none here, nothing carries a load.
        self.motor_torque = np.zeros(robot.N_JOINTS)

    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.q, self.qd, np.zeros(robot.N_JOINTS)

    def step(self, drive: Drive) -> None:
        self.qd = np.where(drive.servo, drive.velocity, 0.0)
        self.q = self.q + self.qd * self.dt
        self.t += self.dt

    def observe(self) -> tuple[Pose, bool]:
        return Pose(0.0, 0.0, robot.stand_height()), True

    def close(self) -> None:
        pass


class PyBulletWorld:
    """The simulated Daisy of :mod:`daisyd.sim.backend`, driven joint by joint."""

    def __init__(self, rate_hz: float, physics_hz: float, seed: int, noise_m: float, noise_rad: float):
        from daisyd.sim.backend import PyBulletBackend, TrackerConfig
        from daisyd.sim.pybullet_import import pybullet

        self.p = pybullet
        self.sim = PyBulletBackend(rate_hz=rate_hz, physics_hz=physics_hz, seed=seed,
                                   tracker=TrackerConfig(noise_m=noise_m, noise_rad=noise_rad))
        self.dt = 1.0 / rate_hz
        self.t = 0.0
        self._state = self._read()
        #: What each motor gave at the end of the last tick (N m): the velocity servo's force, or the torque
        #: law's (without the gearbox's friction, which heats no winding).
        self.motor_torque = np.zeros(robot.N_JOINTS)

    def _read(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        states = self.p.getJointStates(self.sim.body, self.sim.joint_ids, physicsClientId=self.sim.client)
        return (np.array([s[0] for s in states]), np.array([s[1] for s in states]),
                np.array([s[3] for s in states]))

    def joint_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._state

    def step(self, drive: Drive) -> None:
        """One control tick of ``drive``: the torque law is evaluated again at every physics step."""
        p, body, c = self.p, self.sim.body, self.sim.client
        ids = self.sim.joint_ids
        # A velocity motor held at zero with at most the Coulomb friction is PyBullet's friction joint: it
        # sticks under a smaller load and slips at the friction torque under a larger one.
        p.setJointMotorControlArray(body, ids, p.VELOCITY_CONTROL,
                                    targetVelocities=np.where(drive.servo, drive.velocity, 0.0).tolist(),
                                    forces=np.where(drive.servo, drive.force, drive.friction).tolist(),
                                    physicsClientId=c)
        law = not np.all(drive.servo)
        q, qd, _ = self._state
        for k in range(self.sim.substeps):
            if law:
                if k:
                    q, qd, _ = self._read()
                p.setJointMotorControlArray(body, ids, p.TORQUE_CONTROL, forces=drive.law(q, qd).tolist(),
                                            physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
        self.t += self.dt
        self._state = self._read()
        # PyBullet reports a velocity motor's force; under TORQUE_CONTROL the torque is what was set.
        servo_torque = np.where(drive.servo, self._state[2], 0.0)
        self.motor_torque = servo_torque + (drive.law_motor_torque(q, qd) if law else 0.0)

    def observe(self) -> tuple[Pose, bool]:
        return self.sim.tracker.observe(self.sim.true_pose(), self.t, self.dt)

    def true_pose(self) -> Pose:
        return self.sim.true_pose()

    def close(self) -> None:
        self.sim.close()


class EmulatedDaisy:
    """The emulated robot. Starts serving on construction; :meth:`close` stops it.

    ``physics``: False for :class:`KinematicWorld` (no PyBullet). ``buses``: already-open python-can
    buses by name (else opened from the configuration). ``tracker_port``: where pose packets go
    (default: the configuration's tracker port on its host; None: no stream).
    """

    def __init__(self, config: HardwareConfig, settings: EmulatorSettings | None = None, *,
                 faults: tuple[Fault, ...] = (), physics: bool = True,
                 buses: dict[str, can.BusABC] | None = None, tracker_port: int | None | str = "config"):
        self.config = config
        self.settings = settings or config.emulator or EmulatorSettings()
        s = self.settings
        self.rng = np.random.default_rng(s.seed)
        self.dt = 1.0 / config.rate_hz
        self.world: KinematicWorld | PyBulletWorld = (
            PyBulletWorld(config.rate_hz, s.physics_hz, s.seed, s.tracker_noise_m, s.tracker_noise_rad)
            if physics else KinematicWorld(self.dt))
        self.motors = [_EmuMotor(i, jm, config.model_of(jm), jm.bus) for i, jm in enumerate(config.joints)]
        self._friction = np.array([m.model.backdrive_friction_nm for m in self.motors])
        self._damping = np.array([m.model.backdrive_damping_nms for m in self.motors])
        self._heating = np.array([m.model.heating_c_per_nm2_s for m in self.motors])
        self._cooling_s = np.array([m.model.cooling_time_constant_s for m in self.motors])
        #: Each motor's winding temperature (deg C), in joint order; the motors start at room temperature.
        self.temperature = np.full(len(self.motors), float(s.ambient_c))
        #: False until a motor first enters motor mode: till then the world does not move.
        self.started = False
        self._by_id = {(m.bus, m.joint.motor_id): m for m in self.motors}
        self.faults: list[Fault] = list(faults)
        self._lock = threading.RLock()
        self._batch: set[int] = set()
        self._late: list[tuple[float, int, str, bytes]] = []
        self._late_seq = itertools.count()
        self._bus_off_sent: set[int] = set()
        self.frames_received = 0
        self.replies_sent = 0
        self.replies_dropped = 0
        self.steps = 0
        self._running = True
        self._buses: dict[str, can.BusABC] = {}
        self._owned: list[str] = []
        for b in config.buses:
            if buses and b.name in buses:
                self._buses[b.name] = buses[b.name]
            else:
                # A motor hears the frames sent to its own id: the host's commands, not the others' replies.
                ids = [{"can_id": m.joint.motor_id, "can_mask": 0x7FF, "extended": False}
                       for m in self.motors if m.bus == b.name]
                self._buses[b.name] = can.Bus(**b.can_kwargs(), can_filters=ids)  # type: ignore[arg-type]
                self._owned.append(b.name)
        self._sock: socket.socket | None = None
        self._pose_to: tuple[str, int] | None = None
        if tracker_port is not None:
            port = config.tracker.port if tracker_port == "config" else int(tracker_port)
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._pose_to = (config.tracker.host, port)
        self._pose_seq = 0
        self._pose_packet: bytes | None = None
        self._pose_sent_at = -math.inf
        self._observe()
        # Buses with a file descriptor (udp_multicast, socketcan) are served by one thread that waits on all
        # of them (no hand-over of the interpreter's lock between bus threads for each frame); the others
        # (virtual) by a thread each.
        polled = [n for n, h in self._buses.items() if _fileno(h) is not None]
        self._threads = [threading.Thread(target=self._serve, args=(name,), name=f"emu-{name}", daemon=True)
                         for name in self._buses if name not in polled]
        if polled:
            self._threads.append(threading.Thread(target=self._serve_polled, args=(polled,), name="emu-buses",
                                                  daemon=True))
        self._threads.append(threading.Thread(target=self._housekeeping, name="emu-housekeeping", daemon=True))
        for th in self._threads:
            th.start()

    # -- faults ------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Emulated time (s): control ticks stepped so far times the tick."""
        return self.world.t

    def inject(self, fault: Fault) -> Fault:
        """Add a fault; ``at_s`` counts from now (emulated time) when the fault's own is 0."""
        with self._lock:
            if fault.at_s == 0.0:
                fault = replace(fault, at_s=self.t)
            self.faults.append(fault)
            return fault

    def clear_faults(self) -> None:
        with self._lock:
            self.faults.clear()
            self._bus_off_sent.clear()

    def _active(self, kind: str) -> list[Fault]:
        return [f for f in self.faults if f.kind == kind and f.active(self.t)]

    # -- motors ------------------------------------------------------------------------------------
    def _reply(self, m: _EmuMotor, now: float) -> None:
        """Send ``m``'s reply now, later, or never, as the active faults say."""
        if not self.faults:
            self._send(m.bus, self._encode(m, *self.world.joint_state()))
            return
        if any(f.target in ("", m.bus) for f in self._active("bus_off")):
            return
        if any(f.hits(m.joint.joint) for f in self._active("dead")):
            return
        for f in self._active("drop"):
            if f.hits(m.joint.joint) and self.rng.random() < (1.0 if math.isnan(f.value) else f.value):
                self.replies_dropped += 1
                return
        q, qd, tau = self.world.joint_state()
        noisy = [f for f in self._active("noise") if f.hits(m.joint.joint)]
        if noisy:
            q, qd = q.copy(), qd.copy()
            for f in noisy:
                q[m.index] += float(self.rng.normal(0.0, f.value))
                qd[m.index] += float(self.rng.normal(0.0, f.value))
        data = self._encode(m, q, qd, tau)
        delay = max((f.value for f in self._active("late") if f.hits(m.joint.joint)), default=0.0)
        if delay > 0:
            heapq.heappush(self._late, (now + delay, next(self._late_seq), m.bus, data))
            return
        self._send(m.bus, data)

    def _encode(self, m: _EmuMotor, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> bytes:
        i, sign, off = m.index, m.joint.sign, m.joint.offset_rad
        fb = MotorFeedback(m.joint.motor_id, sign * (float(q[i]) - off) - m.zero_offset, sign * float(qd[i]),
                           sign * float(tau[i]), float(self.temperature[i]), ERROR_TIMEOUT if m.mode == "timeout" else 0)
        return encode_reply(fb, m.model.ranges, self.settings.reply_length)

    def _send(self, bus: str, data: bytes) -> None:
        try:
            self._buses[bus].send(can.Message(arbitration_id=self.config.reply_id, data=data, is_extended_id=False))
            self.replies_sent += 1
        except can.CanError:
            pass

    def _on_frame(self, bus: str, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            return
        m = self._by_id.get((bus, msg.arbitration_id))
        if m is None or len(msg.data) != 8:
            return
        data = bytes(msg.data)
        now = time.monotonic()
        with self._lock:
            if self.faults and any(f.target in ("", bus) for f in self._active("bus_off")):
                return  # the host's controller is off this bus: nothing it sends arrives
            self.frames_received += 1
            m.last_frame = now
            if data == ENTER_MOTOR_MODE:
                m.mode, m.command = "motor", MitCommand()
                self.started = True
            elif data == EXIT_MOTOR_MODE:
                m.mode, m.command = "rest", MitCommand()
            elif data == SET_ZERO_POSITION:
                if m.mode == "rest":
                    q = self.world.joint_state()[0][m.index]
                    m.zero_offset = m.joint.sign * (float(q) - m.joint.offset_rad)
            else:
                if m.index in self._batch:
                    self._step()  # a second command to the same motor: the last exchange was partial
                if m.mode == "motor":
                    m.command = decode_command(data, m.model.ranges)
                self._batch.add(m.index)
            self._reply(m, now)
            if len(self._batch) == len(self.motors):
                self._step()

    def _drive(self) -> Drive:
        """Per-joint drive for the next tick, from each motor's mode and latest command."""
        n = robot.N_JOINTS
        servo = np.zeros(n, bool)
        velocity, kp, kd, q_target, qd_target, torque = (np.zeros(n) for _ in range(6))
        dead = {m.index for m in self.motors for f in self._active("dead") if f.hits(m.joint.joint)}
        for m in self.motors:
            i, c, sign = m.index, m.command, m.joint.sign
            if i in dead or m.mode != "motor":
                continue  # no torque: back-drive friction only
            if c.kp == 0.0 and abs(c.kd - m.model.velocity_kd) <= m.model.ranges.quantum("kd"):
                servo[i], velocity[i] = True, sign * c.v
            else:
                # The motor's law, joint side: p_motor = sign (q - offset) - zero, torque_joint = sign torque_motor.
                kp[i], kd[i] = c.kp, c.kd
                q_target[i] = sign * (c.p + m.zero_offset) + m.joint.offset_rad
                qd_target[i], torque[i] = sign * c.v, sign * c.t
        return Drive(servo, velocity, robot.MAX_TORQUE, kp, kd, q_target, qd_target, torque, self._friction,
                     self._damping)

    def _step(self) -> None:
        if not self.started:
            self._batch.clear()  # set down standing and steadied: nothing moves before the first enable
            return
        self.world.step(self._drive())
        self.temperature = thermal_step(self.temperature, self.world.motor_torque, self.dt, self._heating,
                                        self._cooling_s, self.settings.ambient_c)
        self.steps += 1
        self._batch.clear()
        self._observe()
        self._send_pose(time.monotonic())

    # -- tracker stream ----------------------------------------------------------------------------
    def _observe(self) -> None:
        pose, valid = self.world.observe()
        for f in self._active("pose_noise"):
            a = pose.as_array()
            a += self.rng.normal(0.0, f.value, 6)
            pose = Pose.from_array(a)
        if self._active("tracking_loss"):
            valid = False
        self._pose_seq += 1
        self._pose_packet = encode_pose_packet(PosePacket(self._pose_seq, self.t, pose, valid))

    def _send_pose(self, now: float) -> None:
        if self._sock is None or self._pose_to is None or self._pose_packet is None:
            return
        try:
            self._sock.sendto(self._pose_packet, self._pose_to)
            self._pose_sent_at = now
        except OSError:
            pass

    # -- threads -----------------------------------------------------------------------------------
    def _serve(self, bus: str) -> None:
        handle = self._buses[bus]
        while self._running:
            try:
                msg = handle.recv(timeout=0.05)
            except (can.CanError, OSError, ValueError):
                if not self._running:
                    return
                continue
            if msg is not None:
                self._on_frame(bus, msg)

    def _serve_polled(self, names: list[str]) -> None:
        by_fd: dict[int, str] = {}
        for n in names:
            fd = _fileno(self._buses[n])
            if fd is not None:
                by_fd[fd] = n
        fds = list(by_fd)
        while self._running:
            try:
                ready, _, _ = select.select(fds, [], [], 0.05)
            except (OSError, ValueError):
                if not self._running:
                    return
                continue
            for fd in ready:
                name = by_fd[fd]
                try:
                    # Without waiting: a frame the filters drop ends the call, and select sees what is left.
                    msg = self._buses[name].recv(timeout=0.0)
                except (can.CanError, OSError, ValueError):
                    continue
                if msg is not None:
                    self._on_frame(name, msg)

    def _housekeeping(self) -> None:
        pose_period = 1.0 / self.settings.tracker_rate_hz
        timeout = self.config.watchdog.motor_timeout_s
        while self._running:
            # 1 ms is fine enough for late replies and motor timeouts, and costs little CPU.
            time.sleep(0.001)
            now = time.monotonic()
            with self._lock:
                while self._late and self._late[0][0] <= now:
                    _, _, bus, data = heapq.heappop(self._late)
                    self._send(bus, data)
                for m in self.motors:
                    if m.mode == "motor" and now - m.last_frame > timeout:
                        m.mode, m.command = "timeout", MitCommand()
                for k, f in enumerate(self.faults):
                    if f.kind == "bus_off" and f.active(self.t) and k not in self._bus_off_sent:
                        self._bus_off_sent.add(k)
                        for name in self._buses if not f.target else [f.target]:
                            err = can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True,
                                              is_extended_id=True, data=bytes(8))
                            with contextlib.suppress(can.CanError, KeyError):
                                self._buses[name].send(err)
                if now - self._pose_sent_at >= pose_period:
                    if self.t == 0.0 or self._active("tracking_loss"):
                        self._observe()
                    self._send_pose(now)

    # -- inspection --------------------------------------------------------------------------------
    def true_pose(self) -> Pose:
        """Ground truth (PyBullet world only)."""
        if isinstance(self.world, PyBulletWorld):
            return self.world.true_pose()
        return self.world.observe()[0]

    def motor_modes(self) -> dict[str, str]:
        with self._lock:
            return {m.joint.joint: m.mode for m in self.motors}

    def temperatures(self) -> dict[str, float]:
        """Each motor's winding temperature (deg C), unrounded."""
        with self._lock:
            return {m.joint.joint: float(self.temperature[m.index]) for m in self.motors}

    def close(self) -> None:
        self._running = False
        for th in self._threads:
            th.join(timeout=1.0)
        for name in self._owned:
            with contextlib.suppress(can.CanError, OSError):
                self._buses[name].shutdown()
        if self._sock is not None:
            self._sock.close()
        with self._lock:
            self.world.close()

    def __enter__(self) -> EmulatedDaisy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
