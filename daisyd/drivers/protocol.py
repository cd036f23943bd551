"""Motor protocols on CAN: pure frame encoders and decoders, and the interface the motor array uses.

The array (:mod:`daisyd.drivers.motors`) never builds bytes itself: it asks a :class:`MotorProtocol`
for the frames that enable, disable, query or command a motor and hands it every received frame to
parse. MIT mode is implemented here, and ODrive CANSimple as the proof that another protocol is one more
subclass and a ``protocol = "..."`` line in the configuration, with the loop untouched.

MIT mode (Mini Cheetah / CubeMars AK family and clones), classic CAN, standard 11-bit ids:

* command (id = motor id), 8 bytes, big-endian bit fields
  ``[p15..8] [p7..0] [v11..4] [v3..0|kp11..8] [kp7..0] [kd11..4] [kd3..0|t11..8] [t7..0]``;
* reply (id = the host id, usually 0), 6 or 8 bytes: ``[id] [p15..8] [p7..0] [v11..4] [v3..0|t11..8]
  [t7..0]`` and, on models that send them, ``[temperature + 40 (deg C)] [error code]``;
* special frames ``FF FF FF FF FF FF FF FC`` enter motor mode, ``...FD`` exit, ``...FE`` set zero.

Scaling is linear over a per-model range: ``uint = trunc((x - min) (2^bits - 1) / (max - min))``
after clamping into the range (truncation, as the reference firmware does), and
``x = uint (max - min) / (2^bits - 1) + min`` back. Because of the truncation a commanded zero
velocity arrives as ``-(max - min) / (2 (2^12 - 1))`` at worst (-0.0024 rad/s for +-10 rad/s).
"""

from __future__ import annotations

import math
import struct
from abc import ABC, abstractmethod
from dataclasses import dataclass

ENTER_MOTOR_MODE = bytes([0xFF] * 7 + [0xFC])
EXIT_MOTOR_MODE = bytes([0xFF] * 7 + [0xFD])
SET_ZERO_POSITION = bytes([0xFF] * 7 + [0xFE])
SPECIAL_FRAMES = (ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, SET_ZERO_POSITION)

#: Offset of the temperature byte in 8-byte replies (deg C + 40, so that -40..215 deg C fit a byte).
TEMPERATURE_OFFSET_C = 40


@dataclass(frozen=True)
class MotorRanges:
    """The scaling ranges of one motor model's MIT-mode firmware.

    Position (rad), velocity (rad/s), kp (N m / rad), kd (N m s / rad), torque (N m). These differ
    between models and firmware versions, so they come from the configuration, never from code.
    """

    p_min: float = -12.5
    p_max: float = 12.5
    v_min: float = -65.0
    v_max: float = 65.0
    kp_min: float = 0.0
    kp_max: float = 500.0
    kd_min: float = 0.0
    kd_max: float = 5.0
    t_min: float = -18.0
    t_max: float = 18.0

    def __post_init__(self) -> None:
        for name in ("p", "v", "kp", "kd", "t"):
            lo, hi = getattr(self, f"{name}_min"), getattr(self, f"{name}_max")
            if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
                raise ValueError(f"motor range {name} must be finite with min < max, got [{lo}, {hi}]")

    def quantum(self, name: str) -> float:
        """One count of field ``name`` ("p", "v", "kp", "kd", "t") in its unit."""
        bits = 16 if name == "p" else 12
        return (getattr(self, f"{name}_max") - getattr(self, f"{name}_min")) / ((1 << bits) - 1)


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """Scale ``x`` from [lo, hi] to an unsigned ``bits``-bit integer, clamping first. NaN is refused."""
    if math.isnan(x):
        raise ValueError("cannot encode NaN into a motor frame")
    x = min(max(x, lo), hi)
    top = (1 << bits) - 1
    return min(top, int((x - lo) * top / (hi - lo)))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    """Inverse of :func:`float_to_uint` (to within one count)."""
    return u * (hi - lo) / ((1 << bits) - 1) + lo


@dataclass(frozen=True)
class MitCommand:
    """One MIT-mode command: torque = kp (p - q) + kd (v - qd) + t, computed on the motor."""

    p: float = 0.0
    v: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    t: float = 0.0


@dataclass(frozen=True)
class MotorFeedback:
    """A decoded reply: the motor's id, position (rad), velocity (rad/s), torque (N m), and, when the
    model sends them, temperature (deg C) and error code (0 = no error)."""

    motor_id: int
    position: float
    velocity: float
    torque: float
    temperature: float | None = None
    error: int = 0


def encode_command(cmd: MitCommand, r: MotorRanges) -> bytes:
    """The 8 data bytes of an MIT-mode command. Values outside the ranges are clamped; NaN raises."""
    p = float_to_uint(cmd.p, r.p_min, r.p_max, 16)
    v = float_to_uint(cmd.v, r.v_min, r.v_max, 12)
    kp = float_to_uint(cmd.kp, r.kp_min, r.kp_max, 12)
    kd = float_to_uint(cmd.kd, r.kd_min, r.kd_max, 12)
    t = float_to_uint(cmd.t, r.t_min, r.t_max, 12)
    data = bytes([p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8), kp & 0xFF,
                  kd >> 4, ((kd & 0xF) << 4) | (t >> 8), t & 0xFF])
    if data[:7] == b"\xff" * 7 and data[7] >= 0xFC:
        # All fields at their maximum would read as a special frame: back the torque off one count.
        data = data[:7] + bytes([0xFB])
    return data


def decode_command(data: bytes, r: MotorRanges) -> MitCommand:
    """Inverse of :func:`encode_command` (the motor's side; used by the emulator)."""
    if len(data) != 8:
        raise ValueError(f"an MIT command has 8 bytes, got {len(data)}")
    p = (data[0] << 8) | data[1]
    v = (data[2] << 4) | (data[3] >> 4)
    kp = ((data[3] & 0xF) << 8) | data[4]
    kd = (data[5] << 4) | (data[6] >> 4)
    t = ((data[6] & 0xF) << 8) | data[7]
    return MitCommand(uint_to_float(p, r.p_min, r.p_max, 16), uint_to_float(v, r.v_min, r.v_max, 12),
                      uint_to_float(kp, r.kp_min, r.kp_max, 12), uint_to_float(kd, r.kd_min, r.kd_max, 12),
                      uint_to_float(t, r.t_min, r.t_max, 12))


def encode_reply(fb: MotorFeedback, r: MotorRanges, length: int = 6) -> bytes:
    """The data bytes of a reply (the motor's side; used by the emulator). ``length`` is 6 or 8."""
    if length not in (6, 8):
        raise ValueError(f"an MIT reply has 6 or 8 bytes, got {length}")
    if not 0 <= fb.motor_id <= 0xFF:
        raise ValueError(f"motor id must fit a byte, got {fb.motor_id}")
    p = float_to_uint(fb.position, r.p_min, r.p_max, 16)
    v = float_to_uint(fb.velocity, r.v_min, r.v_max, 12)
    t = float_to_uint(fb.torque, r.t_min, r.t_max, 12)
    data = bytes([fb.motor_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF])
    if length == 8:
        temp = 0 if fb.temperature is None else int(round(fb.temperature)) + TEMPERATURE_OFFSET_C
        data += bytes([min(max(temp, 0), 0xFF), fb.error & 0xFF])
    return data


def decode_reply(data: bytes, r: MotorRanges) -> MotorFeedback:
    """Decode a 6- or 8-byte MIT reply."""
    if len(data) not in (6, 8):
        raise ValueError(f"an MIT reply has 6 or 8 bytes, got {len(data)}")
    p = (data[1] << 8) | data[2]
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    temperature = float(data[6] - TEMPERATURE_OFFSET_C) if len(data) == 8 else None
    error = data[7] if len(data) == 8 else 0
    return MotorFeedback(data[0], uint_to_float(p, r.p_min, r.p_max, 16), uint_to_float(v, r.v_min, r.v_max, 12),
                         uint_to_float(t, r.t_min, r.t_max, 12), temperature, error)


# -- the interface the motor array talks to ---------------------------------------------------------


@dataclass(frozen=True)
class Frame:
    """A classic CAN frame: 11-bit (or 29-bit when ``extended``) id and up to 8 data bytes; ``remote``
    marks a remote (request) frame, which carries no data."""

    arbitration_id: int
    data: bytes
    extended: bool = False
    remote: bool = False


@dataclass(frozen=True)
class ReplyFilter:
    """An acceptance filter: a received frame passes when ``id & can_mask == can_id & can_mask`` and its
    id kind (11- or 29-bit) is ``extended``'s (None: either). The motor array sets them on each bus
    (python-can's ``can_filters``; in the kernel on SocketCAN), so that a bus delivers the replies of its
    own motors and nothing else."""

    can_id: int
    can_mask: int = 0x7FF
    extended: bool | None = False

    def as_python_can(self) -> dict[str, int | bool]:
        """The filter as an entry of python-can's ``can_filters``."""
        d: dict[str, int | bool] = {"can_id": self.can_id, "can_mask": self.can_mask}
        if self.extended is not None:
            d["extended"] = self.extended
        return d


@dataclass(frozen=True)
class MotorSpec:
    """What a protocol needs to know about one motor: its bus id, scaling ranges, and the damping
    gain (N m s / rad) its velocity loop runs with."""

    motor_id: int
    ranges: MotorRanges
    velocity_kd: float


class MotorProtocol(ABC):
    """Builds and parses the frames of one CAN motor protocol. Stateless; one per bus is fine.

    Every method that returns frames expects exactly one reply per frame from the motor
    (:meth:`parse` turns it into :class:`MotorFeedback`); a protocol whose motors answer in another
    pattern reports that through ``replies_per_command``.
    """

    name: str = ""
    replies_per_command: int = 1

    @abstractmethod
    def enable_frames(self, motor: MotorSpec) -> list[Frame]:
        """Frames that put the motor in closed-loop control (it then holds what it is told)."""

    @abstractmethod
    def disable_frames(self, motor: MotorSpec) -> list[Frame]:
        """Frames that take the motor out of closed-loop control (it goes limp / idle)."""

    @abstractmethod
    def velocity_frames(self, motor: MotorSpec, velocity: float) -> list[Frame]:
        """Frames that command a joint velocity (rad/s, motor side)."""

    @abstractmethod
    def hold_frames(self, motor: MotorSpec, position: float, kp: float, kd: float) -> list[Frame]:
        """Frames that make the motor hold ``position`` (rad, motor side) with stiffness ``kp`` (N m / rad)
        and damping ``kd`` (N m s / rad): the command of a stop."""

    @abstractmethod
    def query_frames(self, motor: MotorSpec) -> list[Frame]:
        """Frames that make the motor report its state without making it produce torque."""

    @abstractmethod
    def parse(self, frame: Frame, motors: dict[int, MotorSpec]) -> MotorFeedback | None:
        """Decode a received frame into feedback for one of ``motors`` (by id); None if not ours."""

    @abstractmethod
    def reply_filters(self, motors: list[MotorSpec]) -> list[ReplyFilter]:
        """The filters that let through the replies of ``motors`` (one bus's) and as little else as the
        ids allow; :meth:`parse` still decides which motor a frame is from."""


class MitProtocol(MotorProtocol):
    """MIT mode. Velocity control is ``kp = 0, kd = velocity_kd, v = velocity, t = 0``; a hold is
    ``p = position, kp, kd, v = 0, t = 0``; a query is the all-zero-gain command (the motor replies and,
    in motor mode, produces no torque)."""

    name = "mit"

    def __init__(self, reply_id: int = 0):
        #: The CAN id the motors answer on (the host id).
        self.reply_id = reply_id
        self._fixed: dict[MotorSpec, bytes] = {}

    def enable_frames(self, motor: MotorSpec) -> list[Frame]:
        return [Frame(motor.motor_id, ENTER_MOTOR_MODE)]

    def disable_frames(self, motor: MotorSpec) -> list[Frame]:
        return [Frame(motor.motor_id, EXIT_MOTOR_MODE)]

    def velocity_frames(self, motor: MotorSpec, velocity: float) -> list[Frame]:
        # Only v changes from tick to tick: the other fields' bytes are encoded once per motor.
        fixed = self._fixed.get(motor)
        if fixed is None:
            fixed = self._fixed[motor] = encode_command(MitCommand(kd=motor.velocity_kd), motor.ranges)
        r = motor.ranges
        v = float_to_uint(velocity, r.v_min, r.v_max, 12)
        data = bytes((fixed[0], fixed[1], v >> 4, ((v & 0xF) << 4) | (fixed[3] & 0xF))) + fixed[4:]
        return [Frame(motor.motor_id, data)]

    def hold_frames(self, motor: MotorSpec, position: float, kp: float, kd: float) -> list[Frame]:
        # The MIT law with v = 0, t = 0: kp (position - p) - kd p_dot on the motor, at its own rate.
        return [Frame(motor.motor_id, encode_command(MitCommand(p=position, kp=kp, kd=kd), motor.ranges))]

    def query_frames(self, motor: MotorSpec) -> list[Frame]:
        return [Frame(motor.motor_id, encode_command(MitCommand(), motor.ranges))]

    def parse(self, frame: Frame, motors: dict[int, MotorSpec]) -> MotorFeedback | None:
        if frame.extended or frame.arbitration_id != self.reply_id or len(frame.data) not in (6, 8):
            return None
        spec = motors.get(frame.data[0])
        return None if spec is None else decode_reply(frame.data, spec.ranges)

    def reply_filters(self, motors: list[MotorSpec]) -> list[ReplyFilter]:
        # Every motor answers on the host id (its own id is in the first data byte, which no filter sees).
        return [ReplyFilter(self.reply_id)]


# -- ODrive CANSimple --------------------------------------------------------------------------------

#: CANSimple command ids (ODrive firmware 0.5): arbitration id = node id << 5 | command.
CANSIMPLE_SET_AXIS_STATE = 0x007
CANSIMPLE_GET_ENCODER_ESTIMATES = 0x009
CANSIMPLE_SET_CONTROLLER_MODE = 0x00B
CANSIMPLE_SET_INPUT_VEL = 0x00D
AXIS_STATE_IDLE = 1
AXIS_STATE_CLOSED_LOOP = 8
CONTROL_MODE_VELOCITY = 2
INPUT_MODE_PASSTHROUGH = 1
TURN = 2.0 * math.pi


class CanSimpleProtocol(MotorProtocol):
    """ODrive CANSimple, little-endian floats in turns and turns/s. The ODrive does not answer commands,
    so every batch ends with a remote request for the encoder estimates (``0x009``), whose answer is
    the one reply per motor the array waits for. It reports no torque (NaN). The ranges of the motor
    model are not used: CANSimple sends floats."""

    name = "cansimple"

    @staticmethod
    def _id(motor: MotorSpec, cmd: int) -> int:
        return (motor.motor_id << 5) | cmd

    def _request(self, motor: MotorSpec) -> Frame:
        return Frame(self._id(motor, CANSIMPLE_GET_ENCODER_ESTIMATES), b"", remote=True)

    def enable_frames(self, motor: MotorSpec) -> list[Frame]:
        return [Frame(self._id(motor, CANSIMPLE_SET_INPUT_VEL), struct.pack("<ff", 0.0, 0.0)),
                Frame(self._id(motor, CANSIMPLE_SET_CONTROLLER_MODE),
                      struct.pack("<II", CONTROL_MODE_VELOCITY, INPUT_MODE_PASSTHROUGH)),
                Frame(self._id(motor, CANSIMPLE_SET_AXIS_STATE), struct.pack("<I", AXIS_STATE_CLOSED_LOOP)),
                self._request(motor)]

    def disable_frames(self, motor: MotorSpec) -> list[Frame]:
        return [Frame(self._id(motor, CANSIMPLE_SET_AXIS_STATE), struct.pack("<I", AXIS_STATE_IDLE)),
                self._request(motor)]

    def velocity_frames(self, motor: MotorSpec, velocity: float) -> list[Frame]:
        if math.isnan(velocity):
            raise ValueError("cannot encode NaN into a motor frame")
        return [Frame(self._id(motor, CANSIMPLE_SET_INPUT_VEL), struct.pack("<ff", velocity / TURN, 0.0)),
                self._request(motor)]

    def hold_frames(self, motor: MotorSpec, position: float, kp: float, kd: float) -> list[Frame]:
        # The ODrive's velocity loop has an integrator (its own gains), so zero velocity holds under load;
        # CANSimple has no per-command gains to send.
        return self.velocity_frames(motor, 0.0)

    def query_frames(self, motor: MotorSpec) -> list[Frame]:
        return [self._request(motor)]

    def parse(self, frame: Frame, motors: dict[int, MotorSpec]) -> MotorFeedback | None:
        if frame.extended or frame.remote or len(frame.data) != 8:
            return None
        if frame.arbitration_id & 0x1F != CANSIMPLE_GET_ENCODER_ESTIMATES:
            return None
        node = frame.arbitration_id >> 5
        if node not in motors:
            return None
        pos, vel = struct.unpack("<ff", frame.data)
        return MotorFeedback(node, pos * TURN, vel * TURN, math.nan)

    def reply_filters(self, motors: list[MotorSpec]) -> list[ReplyFilter]:
        # The encoder estimates of each node: one id per motor.
        return [ReplyFilter(self._id(m, CANSIMPLE_GET_ENCODER_ESTIMATES)) for m in motors]


PROTOCOLS: dict[str, type[MotorProtocol]] = {"mit": MitProtocol, "cansimple": CanSimpleProtocol}


def make_protocol(name: str, reply_id: int = 0) -> MotorProtocol:
    """The protocol named in the configuration (``reply_id``: MIT mode's host id)."""
    if name == "mit":
        return MitProtocol(reply_id)
    if name == "cansimple":
        return CanSimpleProtocol()
    raise ValueError(f"unknown motor protocol {name!r}; known: {sorted(PROTOCOLS)}")
