"""The hardware configuration: which motor drives each joint on which bus, how to talk to it, the
tracker, the limits and the watchdog timings.

It is a ``[hardware]`` TOML table (see ``daisyd/drivers/configs/daisy.toml`` for the robot and
``emulated.toml`` for the emulator); :func:`load_config` reads a file, :meth:`HardwareConfig.from_dict`
takes the table as a dict. Every value is checked on load, so a bad file fails with a message that
names the key, before anything is opened or moved.

The setting tables ([hardware.tracker], [.watchdog], [.limits], [.emulator], each bus and joint) are
pydantic dataclasses (:mod:`daisyd.tables`: strict types, finite floats, each field's range written
once with it); what spans tables (joints on configured buses and models, ids unique per bus, the stop's
gains within every model's ranges, the reply timeout within a tick) is checked in
:meth:`HardwareConfig.from_dict`.

Joint -> motor mapping: the motor's position is ``p``, the joint's ``q = sign * p + offset_rad``;
velocities and torques take the sign alone.

``[hardware.stop]`` is how every stop lays the robot down (:class:`daisyd.safety.StopSettings`: the
hold's ``kp`` / ``kd``, ``rest_speed_rad_s``, ``rest_s``, ``max_s``, ``stand_down_speed_rad_s``,
``stand_down_max_s``, ``exit_motor_mode``); see :mod:`daisyd.drivers.hardware`.

``[hardware.motor_care]`` is when a training run rests the motors (:class:`daisyd.motorcare.MotorCareSettings`:
``pause_above_c``, ``resume_below_c``, deg C of the motors' own temperature reports).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import pydantic
from pydantic import Field, field_validator

from daisyd import robot
from daisyd import safety as core_safety
from daisyd.defaults import HARDWARE_RATE_HZ
from daisyd.drivers.protocol import PROTOCOLS, MotorRanges
from daisyd.drivers.tracker import Mount, Tracker, make_tracker
from daisyd.motorcare import MotorCareSettings
from daisyd.safety import StopSettings
from daisyd.tables import STRICT, construct, refuse_unknown

CONFIG_DIR = Path(__file__).parent / "configs"


def _finite(name: str, v: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"hardware config: {name} must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise ValueError(f"hardware config: {name} must be > 0, got {v}")
    if nonneg and v < 0:
        raise ValueError(f"hardware config: {name} must be >= 0, got {v}")
    return float(v)


def _bool(name: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"hardware config: {name} must be true or false, got {v!r}")
    return v


def _only(name: str, table: dict[str, Any], allowed: set[str]) -> None:
    refuse_unknown(table, allowed, f"hardware config: unknown key(s) in {name}")


def _table(value: Any, name: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ValueError(f"hardware config: {name} must be a table, got {value!r}")
    return value


def _settings(cls: Any, table: Any, name: str, fixed: dict[str, Any] | None = None,
              renamed: dict[str, str] | None = None) -> Any:
    """``cls`` from the TOML table ``name``: unknown keys refused, errors saying ``name.key``. ``fixed``:
    fields the caller sets, not the file; ``renamed``: field -> the file's key where they differ."""
    table = _table(table, name)
    fixed, renamed = fixed or {}, renamed or {}
    keys = {renamed.get(f.name, f.name): f.name for f in dataclasses.fields(cls) if f.name not in fixed}
    _only(name, table, set(keys))
    back = {v: k for k, v in keys.items()}
    return construct(cls, {**{keys[k]: v for k, v in table.items()}, **fixed},
                     lambda key: f"hardware config: {name}.{back.get(key, key)}".rstrip("."))


Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]


@dataclass(frozen=True, kw_only=True)
class ActuatorPhysics:
    """What the emulators model of an actuator (the CAN motors' :class:`MotorModel` and the HEBI modules'
    :class:`daisyd.drivers.hebi.HebiModel`).

    ``backdrive_friction_nm`` (Coulomb, N m) and ``backdrive_damping_nms`` (viscous, N m s / rad): what
    resists the joint when the motor gives no torque (out of motor mode, timed out, unpowered). The host
    never uses them; the emulator does, so that a stop that lets go of the robot shows as a fall.

    ``heating_c_per_nm2_s`` (deg C / s per N m squared) and ``cooling_time_constant_s`` (s): the emulator's
    first-order thermal model of the motor, ``dT/dt = heating tau^2 - (T - ambient) / time_constant``
    (winding losses go with the square of the current, so of the torque). 0 heating: the motor stays at
    ambient. The host does not use them either; it reads what the motors report.
    """

    backdrive_friction_nm: float = 0.0
    backdrive_damping_nms: float = 0.0
    heating_c_per_nm2_s: float = 0.0
    cooling_time_constant_s: float = 120.0


@dataclass(frozen=True)
class MotorModel(ActuatorPhysics):
    """A motor model: its MIT scaling ranges and the damping gain of its velocity loop (N m s/rad), and
    what the emulator models of it (:class:`ActuatorPhysics`, keywords)."""

    name: str
    ranges: MotorRanges
    velocity_kd: float


@pydantic.dataclasses.dataclass(frozen=True, config=STRICT)
class BusConfig:
    """One CAN bus as python-can opens it: ``can.Bus(**bus.can_kwargs())``.

    ``port``: the UDP port of a ``udp_multicast`` bus (0: python-can's default, 43113). Give each bus
    of a configuration its own: a socket bound to a port receives every group joined on that port
    in its network namespace, so buses sharing one would each carry the others' frames too.
    """

    name: str
    interface: str
    channel: str
    bitrate: Annotated[int, Field(gt=0)] = 1_000_000
    port: Annotated[int, Field(ge=0, le=65535)] = 0

    def can_kwargs(self) -> dict[str, object]:
        """The keyword arguments of ``can.Bus`` for this bus."""
        kwargs: dict[str, object] = {"interface": self.interface, "channel": self.channel}
        if self.interface == "virtual":
            kwargs["receive_own_messages"] = False
        elif self.interface == "udp_multicast":
            if self.port:
                kwargs["port"] = self.port
        else:
            kwargs["bitrate"] = self.bitrate
        return kwargs


@pydantic.dataclasses.dataclass(frozen=True, config=STRICT)
class JointMotor:
    """The motor of one joint: bus name, CAN id, model name, sign and offset (rad) to joint angles."""

    joint: str
    bus: str
    motor_id: int
    model: str
    sign: float = 1.0
    offset_rad: float = 0.0


@pydantic.dataclasses.dataclass(frozen=True, config=STRICT)
class TrackerSettings:
    """The body-pose tracker.

    ``kind``: "udp" (a pose stream from a separate tracker process), "openvr" (a Vive tracker through
    SteamVR, needs the ``vive`` extra) or "none". ``host``/``port``: where the UDP stream is received.
    ``stale_s``: a pose older than this counts as lost. ``serial``: the OpenVR tracker's serial
    (empty = the first generic tracker). ``hold_when_lost``: while tracking is lost, command zero
    velocity (the paper stands still until tracking comes back). ``mount_xyz`` (m) / ``mount_rpy`` (rad):
    where the tracker sits on the body (:class:`daisyd.drivers.tracker.Mount`; ``daisyd tracker calibrate``
    measures it).
    """

    kind: Literal["udp", "openvr", "none"] = "udp"
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)] = 19740
    stale_s: Positive = 0.1
    serial: str = ""
    hold_when_lost: bool = True
    mount_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mount_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @field_validator("mount_xyz", "mount_rpy", mode="before")
    @classmethod
    def _triple(cls, v: Any) -> Any:
        # TOML has arrays, not tuples; what is in them is checked as the field's type.
        return tuple(v) if isinstance(v, list) else v

    @property
    def mount(self) -> Mount:
        return Mount(self.mount_xyz, self.mount_rpy)

    def make(self) -> Tracker:
        """The tracker these settings describe, behind its mount."""
        return make_tracker(self.kind, self.host, self.port, self.stale_s, self.serial, self.mount)


@pydantic.dataclasses.dataclass(frozen=True, config=STRICT)
class WatchdogSettings:
    """Timings (s).

    ``command_timeout_s``: no ``write`` for this long while enabled -> joints held (first line).
    ``motor_timeout_s``: the motors' own command timeout set in their firmware (second line: a motor
    that times out gives no torque, so the robot falls; the emulator models it). ``reply_timeout_s``: how long one exchange waits for all replies.
    ``max_missed_replies``: consecutive late or missing replies after which a motor is faulted.
    ``enable_timeout_s``: how long each motor has to answer while enabling.
    """

    command_timeout_s: Positive = 0.05
    motor_timeout_s: Positive = 0.1
    reply_timeout_s: Positive = 0.003
    max_missed_replies: Annotated[int, Field(ge=1)] = 3
    enable_timeout_s: Positive = 0.05


@pydantic.dataclasses.dataclass(frozen=True, config=STRICT)
class LimitSettings:
    """Limits beyond the robot description's.

    ``velocity_scale``: fraction of each motor's top speed that may be commanded.
    ``position_margin_rad``: a measured angle this far outside the joint range is a limit event.
    ``overspeed_factor``/``overtorque_factor``: a measured speed / torque above this multiple of the
    motor's rating for ``persist_ticks`` ticks in a row trips the backend (the robot is stopped). One
    tick is not enough: a foot striking the ground back-drives a joint for a moment.
    """

    velocity_scale: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0
    position_margin_rad: Positive = 0.1
    overspeed_factor: Positive = core_safety.OVERSPEED_FACTOR
    overtorque_factor: Positive = 1.2
    persist_ticks: Annotated[int, Field(ge=1)] = core_safety.PERSIST_TICKS


@pydantic.dataclasses.dataclass(frozen=True, config=STRICT)
class EmulatedWorld:
    """What both emulators (CAN and HEBI) simulate: physics rate and seed, the tracker stream (Hz) and its
    noise (m, rad), and ``ambient_c``, the room, where the actuators' temperatures start and cool to (deg C)."""

    seed: int = 0
    physics_hz: Positive = 400.0
    tracker_rate_hz: Positive = 100.0
    tracker_noise_m: NonNegative = 0.0
    tracker_noise_rad: NonNegative = 0.0
    ambient_c: float = 25.0


@pydantic.dataclasses.dataclass(frozen=True, config=STRICT)
class EmulatorSettings(EmulatedWorld):
    """An emulated Daisy that :func:`daisyd.drivers.hardware.make_hardware_backend` starts in the same
    process (only with ``virtual`` buses). ``reply_length``: 6 or 8 byte replies (the 8-byte one carries
    the temperature)."""

    in_process: bool = False
    reply_length: Literal[6, 8] = 8


@dataclass(frozen=True)
class HardwareConfig:
    """The whole ``[hardware]`` table. ``joints`` is in :data:`daisyd.robot.JOINT_NAMES` order."""

    buses: tuple[BusConfig, ...]
    joints: tuple[JointMotor, ...]
    models: dict[str, MotorModel]
    protocol: str = "mit"
    reply_id: int = 0
    rate_hz: float = HARDWARE_RATE_HZ
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    watchdog: WatchdogSettings = field(default_factory=WatchdogSettings)
    limits: LimitSettings = field(default_factory=LimitSettings)
    emulator: EmulatorSettings | None = None
    stop: StopSettings = field(default_factory=StopSettings)
    motor_care: MotorCareSettings = field(default_factory=MotorCareSettings)

    def bus(self, name: str) -> BusConfig:
        for b in self.buses:
            if b.name == name:
                return b
        raise KeyError(name)

    def model_of(self, joint: JointMotor) -> MotorModel:
        return self.models[joint.model]

    @staticmethod
    def from_dict(d: dict[str, Any]) -> HardwareConfig:
        """Build and check a configuration from a ``[hardware]`` table (or a dict holding one)."""
        if "hardware" in d and isinstance(d["hardware"], dict):
            d = d["hardware"]
        _only("[hardware]", d, {"protocol", "reply_id", "rate_hz", "buses", "joints", "models", "tracker",
                                "watchdog", "limits", "emulator", "stop", "motor_care"})
        protocol = str(d.get("protocol", "mit"))
        if protocol not in PROTOCOLS:
            raise ValueError(f"hardware config: unknown protocol {protocol!r}; known: {sorted(PROTOCOLS)}")
        rate = _finite("rate_hz", d.get("rate_hz", HARDWARE_RATE_HZ), positive=True)
        reply_id = int(d.get("reply_id", 0))

        models: dict[str, MotorModel] = {}
        for name, m in dict(d.get("models", {})).items():
            extra = ("velocity_kd", "backdrive_friction_nm", "backdrive_damping_nms", "heating_c_per_nm2_s",
                     "cooling_time_constant_s")
            _only(f"models.{name}", m, {f"{k}_{e}" for k in ("p", "v", "kp", "kd", "t") for e in ("min", "max")}
                  | set(extra))
            rng = {k: _finite(f"models.{name}.{k}", v) for k, v in m.items() if k not in extra}
            kd = _finite(f"models.{name}.velocity_kd", m.get("velocity_kd", 1.0), positive=True)
            ranges = MotorRanges(**rng)
            if not ranges.kd_min <= kd <= ranges.kd_max:
                raise ValueError(f"hardware config: models.{name}.velocity_kd {kd} is outside [kd_min, kd_max]")
            models[name] = MotorModel(
                name=name, ranges=ranges, velocity_kd=kd,
                backdrive_friction_nm=_finite(f"models.{name}.backdrive_friction_nm",
                                              m.get("backdrive_friction_nm", 0.0), nonneg=True),
                backdrive_damping_nms=_finite(f"models.{name}.backdrive_damping_nms",
                                              m.get("backdrive_damping_nms", 0.0), nonneg=True),
                heating_c_per_nm2_s=_finite(f"models.{name}.heating_c_per_nm2_s", m.get("heating_c_per_nm2_s", 0.0),
                                            nonneg=True),
                cooling_time_constant_s=_finite(f"models.{name}.cooling_time_constant_s",
                                                m.get("cooling_time_constant_s", 120.0), positive=True))
        if not models:
            raise ValueError("hardware config: at least one [hardware.models.NAME] table is needed")

        buses: list[BusConfig] = []
        for i, b in enumerate(d.get("buses", [])):
            bus = _settings(BusConfig, b, f"buses[{i}]")
            if any(o.name == bus.name for o in buses):
                raise ValueError(f"hardware config: bus name {bus.name!r} is used twice")
            buses.append(bus)
        if not 1 <= len(buses) <= 8:
            raise ValueError(f"hardware config: between 1 and 8 buses are needed, got {len(buses)}")

        table = dict(d.get("joints", {}))
        missing = [j for j in robot.JOINT_NAMES if j not in table]
        unknown = [j for j in table if j not in robot.JOINT_NAMES]
        if missing or unknown:
            raise ValueError(f"hardware config: [hardware.joints] must list the 18 joints; missing {missing}, "
                             f"unknown {unknown}")
        joints: list[JointMotor] = []
        seen: set[tuple[str, int]] = set()
        for name in robot.JOINT_NAMES:
            jm = _settings(JointMotor, table[name], f"joints.{name}", fixed={"joint": name}, renamed={"motor_id": "id"})
            if jm.bus not in {b.name for b in buses}:
                raise ValueError(f"hardware config: joints.{name}.bus {jm.bus!r} is not a configured bus")
            if jm.model not in models:
                raise ValueError(f"hardware config: joints.{name}.model {jm.model!r} is not a configured model")
            if jm.sign not in (1.0, -1.0):
                raise ValueError(f"hardware config: joints.{name}.sign must be 1 or -1, got {jm.sign}")
            if not 1 <= jm.motor_id <= 0x7FF or jm.motor_id == reply_id:
                raise ValueError(f"hardware config: joints.{name}.id must be in 1..2047 and differ from "
                                 f"reply_id, got {jm.motor_id}")
            if protocol == "cansimple" and jm.motor_id > 0x3F:
                raise ValueError(f"hardware config: joints.{name}.id is a CANSimple node id, 1..63, got {jm.motor_id}")
            if protocol == "mit" and jm.motor_id > 0xFF:
                raise ValueError(f"hardware config: joints.{name}.id must fit a byte in MIT mode, got {jm.motor_id}")
            if (jm.bus, jm.motor_id) in seen:
                raise ValueError(f"hardware config: motor id {jm.motor_id} is used twice on bus {jm.bus!r}")
            seen.add((jm.bus, jm.motor_id))
            joints.append(jm)

        tracker = parse_tracker(d.get("tracker", {}))

        watchdog = _settings(WatchdogSettings, d.get("watchdog", {}), "watchdog")
        if watchdog.reply_timeout_s >= 1.0 / rate:
            raise ValueError(f"hardware config: watchdog.reply_timeout_s ({watchdog.reply_timeout_s}) must be "
                             f"shorter than one tick ({1.0 / rate:.4f} s)")

        limits = parse_limits(d.get("limits", {}))

        stop = parse_stop(d.get("stop", {}))
        for m in models.values():
            r = m.ranges
            if not (r.kp_min <= stop.kp <= r.kp_max and r.kd_min <= stop.kd <= r.kd_max):
                raise ValueError(f"hardware config: stop.kp {stop.kp} / stop.kd {stop.kd} outside model {m.name}'s "
                                 f"ranges [{r.kp_min}, {r.kp_max}] / [{r.kd_min}, {r.kd_max}]")

        emulator = None
        if "emulator" in d:
            emulator = _settings(EmulatorSettings, d["emulator"], "emulator")
            if emulator.in_process and any(b.interface != "virtual" for b in buses):
                raise ValueError("hardware config: emulator.in_process needs every bus on the 'virtual' interface")
        motor_care = parse_motor_care(d.get("motor_care", {}))
        return HardwareConfig(tuple(buses), tuple(joints), models, protocol, reply_id, rate, tracker, watchdog,
                              limits, emulator, stop, motor_care)


def parse_tracker(table: Any) -> TrackerSettings:
    """``[.tracker]``, checked (shared by the CAN and HEBI configurations)."""
    tracker: TrackerSettings = _settings(TrackerSettings, table, "tracker")
    return tracker


def parse_limits(table: Any) -> LimitSettings:
    """``[.limits]``, checked."""
    limits: LimitSettings = _settings(LimitSettings, table, "limits")
    return limits


def parse_stop(table: Any) -> StopSettings:
    """``[.stop]``, checked (:class:`daisyd.safety.StopSettings`)."""
    st = dict(table)
    _only("stop", st, set(StopSettings.__dataclass_fields__))
    values: dict[str, Any] = {k: (_bool(f"stop.{k}", v) if k == "exit_motor_mode" else _finite(f"stop.{k}", v, nonneg=True))
                              for k, v in st.items()}
    try:
        return StopSettings(**values)
    except ValueError as e:
        raise ValueError(f"hardware config: {e}") from None


def parse_motor_care(table: Any) -> MotorCareSettings:
    """``[.motor_care]``, checked."""
    mc = dict(table)
    _only("motor_care", mc, set(MotorCareSettings.__dataclass_fields__))
    try:
        return MotorCareSettings(**{k: _finite(f"motor_care.{k}", v) for k, v in mc.items()})
    except ValueError as e:
        raise ValueError(f"hardware config: {e}") from None


def read_toml(path: str | Path, what: str) -> tuple[Path, dict[str, Any]]:
    """A TOML file's path and contents; ``what`` ("hardware config") names it in the errors. Raises
    FileNotFoundError / ValueError."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what} {p} does not exist")
    try:
        return p, tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{what} {p}: {e}") from None


def load_config(path: str | Path) -> HardwareConfig:
    """Read a TOML file holding a ``[hardware]`` table. Raises ValueError / FileNotFoundError."""
    return HardwareConfig.from_dict(read_toml(path, "hardware config")[1])


def with_channels(config: HardwareConfig, suffix: str) -> HardwareConfig:
    """The same configuration with every bus channel renamed ``channel + suffix`` (isolates in-process
    virtual buses from each other, e.g. one set per test)."""
    from dataclasses import replace

    return replace(config, buses=tuple(replace(b, channel=b.channel + suffix) for b in config.buses))
