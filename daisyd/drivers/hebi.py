"""Daisy itself: HEBI X-series actuators (X8-9, X8-16) over HEBI's own protocol (Ethernet), through ``hebi-py``.

The paper's robot. ``pip install 'daisyd[hebi]'``; nothing here imports ``hebi`` until a backend is built.

*The group.* :func:`find_group` looks the 18 modules up by family and names (``hebi.Lookup()``,
``lookup.get_group_from_names([family], names)``), in :data:`daisyd.robot.JOINT_NAMES` order; ``group =
"imitation"`` takes ``hebi.util.create_imitation_group(18)`` (no hardware: commands echoed, nothing
integrated) and ``group = "emulated"`` an :class:`~daisyd.drivers.hebi_emulator.EmulatedGroup` (the PyBullet
Daisy behind hebi-py's ``Group`` interface, as :mod:`daisyd.drivers.emulator` is behind the CAN bus).

*Feedback* arrives on the group's own thread at ``feedback_hz`` (default: the loop's rate) through a feedback
handler, which only keeps the latest as a snapshot: :meth:`HebiBackend.read` never waits for the network.
A joint's angle is ``q = sign * p + offset_rad`` (``p`` the module's position), velocities and efforts take
the sign alone. Position, velocity, effort (N m) and the winding temperature (deg C) reach
:class:`~daisyd.types.RobotState`. The modules' states are faults: ``temperature_state`` past *Critical*
(the module has turned its output off), ``command_lifetime_state`` *LockedByOther* (another program
commands it), and, with ``watch_mstop``, ``mstop_state`` *Triggered* (the M-stop button: an e-stop). A
group sends feedback only once every module has answered, so no feedback for ``feedback_timeout_s`` faults
every joint. While enabled, a fault or a limit past ``limits.persist_ticks`` trips the backend, as the CAN
backend's do (:mod:`daisyd.drivers.hardware`).

*Commands.* ``command_mode = "velocity"``: each joint's velocity (the modules' velocity loops), position
and effort not set (NaN). ``"position_velocity"``: also a position reference, integrated from the angle at
enable by the commanded velocity and kept within ``position_lead_rad`` of the measured angle (the modules'
position loops then hold the joints against load between commands). Commands pass the same clamps as on
CAN (:func:`daisyd.drivers.safety.safe_velocities`) and the modules' own speeds from ``[hebi.models]``.

*Watchdogs.* The host's: no ``write`` for ``watchdog.command_timeout_s`` while enabled makes every joint
hold the angle it had (the stop's hold, below), each tick, until the next ``write``. The modules' own:
``command_lifetime_s`` is the group's command lifetime, so a module that hears nothing newer stops acting
on its last command; it guards against a runaway host, not against a fall.

*Stops* are :class:`daisyd.safety.StopSequence` with ``[hebi.stop]``, run one command a tick by a keeper
thread, as on CAN: the *hold* is a position command at the angles measured when the stop began with
velocity 0 and the stop's ``kp`` / ``kd`` sent as the modules' ``position_kp`` / ``position_kd``
(control strategy 4: N m / rad and N m s / rad, so the same numbers as the CAN motors' law); the
*stand-down* moves those targets as the robot's weight pushes the joints, at most
``stand_down_speed_rad_s``; *off* sends a command with nothing set, after which the modules act on
nothing. ``enable`` sends the gains file again (the stop changed the position gains).

*Gains* come from a HEBI XML gains file (``gains_file``; ``hebi.GroupCommand.read_gains``), sent with
acknowledgement when the backend starts and at every ``enable``.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pydantic

from daisyd import robot
from daisyd.backend import BackendError
from daisyd.defaults import HARDWARE_RATE_HZ
from daisyd.drivers.actuated import ActuatedBackend
from daisyd.drivers.config import (
    CONFIG_DIR,
    ActuatorPhysics,
    EmulatedWorld,
    LimitSettings,
    TrackerSettings,
    _bool,
    _finite,
    _only,
    _settings,
    parse_limits,
    parse_motor_care,
    parse_stop,
    parse_tracker,
    read_toml,
)
from daisyd.drivers.safety import EventHub, check_limits
from daisyd.drivers.tracker import Tracker
from daisyd.motorcare import MotorCareSettings
from daisyd.safety import StopSettings
from daisyd.tables import STRICT
from daisyd.types import RobotState

GROUP_KINDS = ("lookup", "imitation", "emulated")
COMMAND_MODES = ("velocity", "position_velocity")
#: hebi-py's enum values (``GroupFeedback`` docstrings).
TEMPERATURE_EXCEEDS_MAX = 2  # ExceedMaxMotor; 3 = ExceedMaxBoard: the module's output is off
MSTOP_TRIGGERED = 0
LOCKED_BY_OTHER = 1
#: Failed sends in a row after which the group counts as gone.
SEND_FAILURES_TO_TRIP = 3


def import_hebi() -> Any:
    """The ``hebi`` module, or a BackendError that says how to install it."""
    try:
        import hebi
    except ImportError:
        raise BackendError("the HEBI backend needs hebi-py: pip install 'daisyd[hebi]'") from None
    return hebi


@dataclass(frozen=True)
class HebiModel(ActuatorPhysics):
    """An X-series actuator model: top speed (rad/s) and peak torque (N m) at the output; the emulator's
    back-drive friction (Coulomb N m, viscous N m s / rad) and first-order thermal model
    (:class:`daisyd.drivers.config.ActuatorPhysics`, keywords)."""

    name: str
    max_speed: float
    max_torque: float


@dataclass(frozen=True)
class HebiJoint:
    """The module of one joint: its HEBI name (in the family), model, and ``q = sign * p + offset_rad``."""

    joint: str
    name: str
    model: str
    sign: float = 1.0
    offset_rad: float = 0.0


@pydantic.dataclasses.dataclass(frozen=True, config=STRICT)
class HebiEmulatorSettings(EmulatedWorld):
    """The emulated group (``group = "emulated"``): physics rate, seed, the tracker stream and its noise, the
    room temperature (:class:`daisyd.drivers.config.EmulatedWorld`), and the modules' gains until a command
    sets them (strategy 4 units)."""

    position_kp: float = 200.0
    position_kd: float = 3.0
    velocity_kp: float = 5.0


@dataclass(frozen=True)
class HebiConfig:
    """The whole ``[hebi]`` table; ``joints`` in :data:`daisyd.robot.JOINT_NAMES` order. Times in s."""

    family: str
    joints: tuple[HebiJoint, ...]
    models: dict[str, HebiModel]
    group: str = "lookup"
    rate_hz: float = HARDWARE_RATE_HZ
    feedback_hz: float = 0.0
    command_lifetime_s: float = 0.1
    command_timeout_s: float = 0.05
    feedback_timeout_s: float = 0.05
    lookup_timeout_s: float = 5.0
    gains_file: Path | None = None
    command_mode: str = "velocity"
    position_lead_rad: float = 0.05
    watch_mstop: bool = True
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    limits: LimitSettings = field(default_factory=LimitSettings)
    stop: StopSettings = field(default_factory=StopSettings)
    motor_care: MotorCareSettings = field(default_factory=MotorCareSettings)
    emulator: HebiEmulatorSettings = field(default_factory=HebiEmulatorSettings)

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def feedback_rate_hz(self) -> float:
        return self.feedback_hz if self.feedback_hz > 0 else self.rate_hz

    def per_joint(self, attribute: str) -> np.ndarray:
        """A model attribute for every joint, (18,)."""
        return np.array([getattr(self.models[j.model], attribute) for j in self.joints], dtype=float)

    @staticmethod
    def from_dict(d: dict[str, Any], base_dir: Path | None = None) -> HebiConfig:
        """Build and check a configuration from a ``[hebi]`` table (or a dict holding one); a relative
        ``gains_file`` is taken from ``base_dir`` (default: the shipped configurations' folder)."""
        if "hebi" in d and isinstance(d["hebi"], dict):
            d = d["hebi"]
        _only("[hebi]", d, {"group", "family", "rate_hz", "feedback_hz", "command_lifetime_s", "command_timeout_s",
                            "feedback_timeout_s", "lookup_timeout_s", "gains_file", "command_mode",
                            "position_lead_rad", "watch_mstop", "joints", "models", "tracker", "limits", "stop",
                            "motor_care", "emulator"})
        where = "hebi config"
        group = str(d.get("group", "lookup"))
        if group not in GROUP_KINDS:
            raise ValueError(f"{where}: group must be one of {GROUP_KINDS}, got {group!r}")
        family = d.get("family", "")
        if not isinstance(family, str) or not family:
            raise ValueError(f"{where}: family must be a non-empty string")
        rate = _finite("rate_hz", d.get("rate_hz", HARDWARE_RATE_HZ), positive=True)
        mode = str(d.get("command_mode", "velocity"))
        if mode not in COMMAND_MODES:
            raise ValueError(f"{where}: command_mode must be one of {COMMAND_MODES}, got {mode!r}")
        times = {k: _finite(k, d.get(k, default), positive=True) for k, default in (
            ("command_lifetime_s", 0.1), ("command_timeout_s", 0.05), ("feedback_timeout_s", 0.05),
            ("lookup_timeout_s", 5.0), ("position_lead_rad", 0.05))}
        feedback_hz = _finite("feedback_hz", d.get("feedback_hz", 0.0), nonneg=True)
        if times["command_lifetime_s"] < 2.0 / rate:
            raise ValueError(f"{where}: command_lifetime_s ({times['command_lifetime_s']}) must cover two ticks "
                             f"({2.0 / rate:.4f} s): the modules would drop commands between ticks")

        models: dict[str, HebiModel] = {}
        keys = ("max_speed", "max_torque", "backdrive_friction_nm", "backdrive_damping_nms", "heating_c_per_nm2_s",
                "cooling_time_constant_s")
        for name, m in dict(d.get("models", {})).items():
            _only(f"models.{name}", m, set(keys))
            for k in ("max_speed", "max_torque"):
                if k not in m:
                    raise ValueError(f"{where}: models.{name} needs {k!r}")
            v = {k: _finite(f"models.{name}.{k}", m[k], nonneg=True) for k in keys if k in m}
            for k in ("max_speed", "max_torque", "cooling_time_constant_s"):
                if k in v and v[k] <= 0:
                    raise ValueError(f"{where}: models.{name}.{k} must be > 0")
            models[name] = HebiModel(name=name, **v)
        if not models:
            raise ValueError(f"{where}: at least one [hebi.models.NAME] table is needed")

        table = dict(d.get("joints", {}))
        missing = [j for j in robot.JOINT_NAMES if j not in table]
        unknown = [j for j in table if j not in robot.JOINT_NAMES]
        if missing or unknown:
            raise ValueError(f"{where}: [hebi.joints] must list the 18 joints; missing {missing}, unknown {unknown}")
        joints: list[HebiJoint] = []
        for name in robot.JOINT_NAMES:
            j = table[name]
            _only(f"joints.{name}", j, {"name", "model", "sign", "offset_rad"})
            try:
                hj = HebiJoint(name, str(j["name"]), str(j["model"]), _finite(f"joints.{name}.sign", j.get("sign", 1.0)),
                               _finite(f"joints.{name}.offset_rad", j.get("offset_rad", 0.0)))
            except KeyError as e:
                raise ValueError(f"{where}: joints.{name} needs {e.args[0]!r}") from None
            if hj.model not in models:
                raise ValueError(f"{where}: joints.{name}.model {hj.model!r} is not a configured model")
            if hj.sign not in (1.0, -1.0):
                raise ValueError(f"{where}: joints.{name}.sign must be 1 or -1, got {hj.sign}")
            if not hj.name:
                raise ValueError(f"{where}: joints.{name}.name is empty")
            joints.append(hj)
        if len({j.name for j in joints}) != len(joints):
            raise ValueError(f"{where}: a module name is used twice in [hebi.joints]")

        gains = d.get("gains_file", "")
        if not isinstance(gains, str):
            raise ValueError(f"{where}: gains_file must be a path string")
        gains_file = None
        if gains:
            p = Path(gains).expanduser()
            gains_file = p if p.is_absolute() else (base_dir or CONFIG_DIR) / p
            if not gains_file.is_file():
                raise ValueError(f"{where}: gains_file {gains_file} does not exist")

        emulator = _settings(HebiEmulatorSettings, d.get("emulator", {}), "emulator")
        stop = parse_stop(d.get("stop", {}))
        return HebiConfig(family, tuple(joints), models, group, rate, feedback_hz, times["command_lifetime_s"],
                          times["command_timeout_s"], times["feedback_timeout_s"], times["lookup_timeout_s"],
                          gains_file, mode, times["position_lead_rad"],
                          _bool("watch_mstop", d.get("watch_mstop", True)), parse_tracker(d.get("tracker", {})),
                          parse_limits(d.get("limits", {})), stop, parse_motor_care(d.get("motor_care", {})),
                          emulator)


def load_hebi_config(path: str | Path) -> HebiConfig:
    """Read a TOML file holding a ``[hebi]`` table (a relative ``gains_file`` is beside the file)."""
    p, data = read_toml(path, "hebi config")
    if "hebi" not in data:
        raise ValueError(f"hebi config {p} has no [hebi] table")
    return HebiConfig.from_dict(data, base_dir=p.resolve().parent)


def find_group(config: HebiConfig, lookup: Any = None) -> Any:
    """The configuration's 18 modules as one ``hebi`` group, in joint order (``lookup``: a ``hebi.Lookup``,
    else one is made). Raises BackendError, naming family and modules, when they are not all on the network."""
    hebi = import_hebi()
    if lookup is None:
        lookup = hebi.Lookup()
        time.sleep(min(2.0, config.lookup_timeout_s))  # the lookup needs a moment to hear the modules' broadcasts
    group = lookup.get_group_from_names([config.family], config.names,
                                        timeout_ms=int(config.lookup_timeout_s * 1000))
    if group is None:
        raise BackendError(f"no HEBI group of family {config.family!r} with modules {', '.join(config.names)} "
                           f"answered within {config.lookup_timeout_s:g} s (network, power, names?)")
    return group


def read_gains(config: HebiConfig) -> Any:
    """A ``hebi.GroupCommand`` holding the gains file's gains, or None without a file."""
    if config.gains_file is None:
        return None
    hebi = import_hebi()
    cmd = hebi.GroupCommand(robot.N_JOINTS)
    try:
        cmd.read_gains(str(config.gains_file))
    except Exception as e:  # hebi-py raises its own and OSError / ValueError types for a bad file
        raise BackendError(f"cannot read the HEBI gains file {config.gains_file}: {e}") from None
    return cmd


@dataclass(frozen=True)
class HebiReading:
    """The latest group feedback, joint side, (18,) arrays in joint order. ``t``: ``time.monotonic()`` when it
    came (-inf before any). ``q`` (rad), ``qd`` (rad/s), ``tau`` (N m): the latest finite value each module
    reported (NaN before one). ``temperature``: winding, deg C. ``faulted``: joint name -> why. ``mstop``: the
    M-stop is pressed. ``seq``: counts feedbacks."""

    t: float
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    temperature: np.ndarray
    faulted: dict[str, str]
    mstop: bool
    seq: int


def _nan18() -> np.ndarray:
    return np.full(robot.N_JOINTS, np.nan)


class HebiBackend(ActuatedBackend):
    """Daisy on HEBI modules. ``group``: a hebi-py ``Group`` (or one with its interface: an imitation or
    emulated group), else found from ``config``; ``owned``: closed with the backend. The state, stops,
    watchdog and close are :class:`~daisyd.drivers.actuated.ActuatedBackend`'s."""

    NAME = "HEBI"
    UNITS = "modules"
    MOTORS_OFF = "the modules were told nothing more: zero torque"
    config: HebiConfig

    def __init__(self, config: HebiConfig, group: Any = None, tracker: Tracker | None = None,
                 events: EventHub | None = None, owned: tuple[object, ...] = ()):
        hebi = import_hebi()
        self.config = config
        self.rate_hz = config.rate_hz
        self.events = events or EventHub()
        self.group = group if group is not None else find_group(config)
        self._owned = owned
        if self.group.size != robot.N_JOINTS:
            raise BackendError(f"the HEBI group has {self.group.size} modules, Daisy needs {robot.N_JOINTS}")
        self._sign = np.array([j.sign for j in config.joints])
        self._offset = np.array([j.offset_rad for j in config.joints])
        self._max_speed = np.minimum(config.per_joint("max_speed"), robot.MAX_SPEED)
        self._fb_lock = threading.Lock()
        self._t0_start = time.monotonic()
        self._reading = HebiReading(-math.inf, _nan18(), _nan18(), _nan18(), _nan18(), {}, False, 0)
        self._checked_seq = 0
        self._cmd = hebi.GroupCommand(robot.N_JOINTS)
        self._gains = read_gains(config)
        self.group.feedback_frequency = config.feedback_rate_hz
        self.group.command_lifetime = int(round(config.command_lifetime_s * 1000))
        self.group.add_feedback_handler(self._on_feedback)
        try:
            self._send_gains()
            deadline = time.monotonic() + max(1.0, 5 * config.feedback_timeout_s)
            while self._latest().seq == 0:
                if time.monotonic() > deadline:
                    raise BackendError(f"the HEBI group sent no feedback within {deadline - self._t0_start:.1f} s")
                time.sleep(0.005)
            tr = config.tracker
            self.tracker = tracker or tr.make()
        except BaseException:
            self.group.clear_feedback_handlers()
            raise
        self._init_safety(config.command_timeout_s)
        self._powered = False  # the modules act on our commands (between enable and a stop's end)
        self._q_ref: np.ndarray | None = None
        self._send_failures = 0
        self._sent_at = -math.inf
        #: Group commands sent so far.
        self.sent = 0
        self._faulted: dict[str, str] = {}
        self._start_keeper("daisyd-hebi-keeper")

    # -- feedback (the group's thread) ---------------------------------------------------------------
    def _on_feedback(self, fbk: Any) -> None:
        """Keep the newest feedback as a snapshot; nothing else happens on the group's thread."""
        now = time.monotonic()
        p = np.asarray(fbk.position, dtype=float)
        v = np.asarray(fbk.velocity, dtype=float)
        e = np.asarray(fbk.effort, dtype=float)
        temp = np.asarray(fbk.motor_winding_temperature, dtype=float)
        faults: dict[str, str] = {}
        for i in np.flatnonzero(np.asarray(fbk.temperature_state) >= TEMPERATURE_EXCEEDS_MAX):
            faults[robot.JOINT_NAMES[i]] = "too hot: the module turned its output off"
        for i in np.flatnonzero(np.asarray(fbk.command_lifetime_state) == LOCKED_BY_OTHER):
            faults[robot.JOINT_NAMES[i]] = "another program commands it (command lifetime locked by other)"
        mstop = self.config.watch_mstop and bool(np.any(np.asarray(fbk.mstop_state) == MSTOP_TRIGGERED))
        with self._fb_lock:
            r = self._reading
            q = np.where(np.isfinite(p), self._sign * p + self._offset, r.q)
            self._reading = HebiReading(now, q, np.where(np.isfinite(v), self._sign * v, r.qd),
                                        np.where(np.isfinite(e), self._sign * e, r.tau), temp, faults, mstop,
                                        r.seq + 1)

    def _latest(self) -> HebiReading:
        with self._fb_lock:
            return self._reading

    def _check(self, now: float) -> HebiReading:
        """Faults, the M-stop, feedback age and limits of the newest feedback (once each); trips while active.
        Returns the reading with the joints faulted by a silent group added."""
        r = self._latest()
        silent = now - r.t > self.config.feedback_timeout_s
        if silent:
            why = "no feedback" if r.seq == 0 else f"no feedback for {(now - r.t) * 1e3:.0f} ms"
            r = HebiReading(r.t, r.q, r.qd, r.tau, r.temperature, dict.fromkeys(robot.JOINT_NAMES, why), r.mstop,
                            r.seq)
        if r.seq == self._checked_seq and not silent:
            return r
        new = [j for j in r.faulted if j not in self._faulted]
        self._faulted = dict(r.faulted)
        for j in new:
            self.events.publish("motor_fault", f"module {j} faulted: {r.faulted[j]}", joint=j)
        if new:
            self._trip(f"module fault: {', '.join(new)}")
        if r.mstop and self.estop_latch.trip("the M-stop is pressed"):
            self.events.publish("estop", "e-stop latched: the M-stop is pressed")
            self._trip("the M-stop is pressed")
        if r.seq != self._checked_seq:
            self._checked_seq = r.seq
            self._limits(r)
        return r

    def _limits(self, r: HebiReading) -> None:
        self._count_limits(np.nan_to_num(r.q), np.nan_to_num(r.qd), np.nan_to_num(r.tau), self._fresh(r))

    def _fresh(self, r: HebiReading) -> np.ndarray:
        return np.isfinite(r.q) & np.array([j not in r.faulted for j in robot.JOINT_NAMES])

    # -- commands ------------------------------------------------------------------------------------
    def _send(self, position: np.ndarray | None, velocity: np.ndarray | None, kp: float | None = None,
              kd: float | None = None) -> None:
        """One group command, joint-side values (NaN or None = not set); ``kp`` / ``kd``: the position gains
        to set with it (a stop's hold)."""
        cmd = self._cmd
        cmd.clear()
        n = robot.N_JOINTS
        cmd.position = np.full(n, np.nan) if position is None else self._sign * (position - self._offset)
        cmd.velocity = np.full(n, np.nan) if velocity is None else self._sign * velocity
        cmd.effort = np.full(n, np.nan)
        if kp is not None and kd is not None:
            cmd.position_kp = np.full(n, kp)
            cmd.position_kd = np.full(n, kd)
        ok = bool(self.group.send_command(cmd))
        self._sent_at = time.monotonic()
        self.sent += 1
        self.last_sent = np.zeros(n) if velocity is None else np.nan_to_num(velocity)
        if ok:
            self._send_failures = 0
            return
        self._send_failures += 1
        if self._send_failures == SEND_FAILURES_TO_TRIP:
            self.events.publish("bus_error", f"{SEND_FAILURES_TO_TRIP} group commands in a row were not sent")
            self._trip("group commands are not sent")

    def _send_gains(self) -> None:
        if self._gains is not None and not self.group.send_command_with_acknowledgement(self._gains):
            raise BackendError(f"the HEBI modules did not acknowledge the gains of {self.config.gains_file}")

    def _send_hold(self, q: np.ndarray, kp: float, kd: float) -> None:
        # A joint never read (NaN) gets no position: its velocity is set to zero instead.
        known = np.isfinite(q)
        self._send(np.where(known, q, np.nan), np.zeros(robot.N_JOINTS), kp, kd)

    # -- the shared logic's hooks -------------------------------------------------------------------
    def _feedback(self, now: float) -> HebiReading:
        return self._check(now)

    def _last_exchange_t(self) -> float:
        return self._sent_at

    def _in_motor_mode(self) -> bool:
        return self._powered

    def _measured_q(self) -> np.ndarray:
        return self._latest().q

    def _exit_motor_mode(self) -> None:
        self._powered = False
        self._send(None, None)

    def _clamp(self, safe: np.ndarray) -> np.ndarray:
        return np.clip(safe, -self._max_speed, self._max_speed)

    def _commands_resumed(self, r: HebiReading) -> None:
        self._q_ref = r.q.copy()

    def _tracking_resumed(self, r: HebiReading) -> None:
        self._q_ref = r.q.copy()
        self._send_gains()

    def _command(self, safe: np.ndarray, r: HebiReading) -> None:
        if self.config.command_mode == "position_velocity":
            ref = self._q_ref if self._q_ref is not None else r.q
            lead = self.config.position_lead_rad
            self._q_ref = np.clip(ref + safe * self.dt, r.q - lead, r.q + lead)
            self._send(self._q_ref, safe)
        else:
            self._send(None, safe)

    def _power_off_at_close(self) -> None:
        if self._powered:
            self._send(None, None)
            self._powered = False

    def _release(self) -> None:
        self.group.clear_feedback_handlers()

    def read(self) -> RobotState:
        with self._lock:
            self._refuse_if_closed()
            r = self._check(time.monotonic())
            pose, valid = self._pose()
            faults = tuple(j for j in robot.JOINT_NAMES if j in r.faulted)
            faults += ("estop",) if self.estop_latch.tripped else ()
            t = (r.t if math.isfinite(r.t) else time.monotonic()) - self._t0
            return RobotState(t=t, q=np.nan_to_num(r.q), qd=np.nan_to_num(r.qd), pose=pose, pose_valid=valid,
                              tau=np.nan_to_num(r.tau), faults=faults, temperature=r.temperature.copy(),
                              sent=np.nan_to_num(self.last_sent))

    # -- lifecycle -----------------------------------------------------------------------------------
    def enable(self) -> None:
        with self._lock:
            self._refuse_if_closed()
            self._refuse_if_latched()
            if self.enabled:
                return
            r = self._check(time.monotonic())
            self._refuse_if_latched()
            why = None
            if r.faulted:
                why = "modules faulted: " + ", ".join(f"{j} ({w})" for j, w in r.faulted.items())
            elif not np.all(np.isfinite(r.q)):
                why = "no position feedback from " + ", ".join(
                    j for j, q in zip(robot.JOINT_NAMES, r.q, strict=True) if not np.isfinite(q))
            else:
                off = check_limits(r.q, np.zeros(robot.N_JOINTS), None, self.config.limits.position_margin_rad,
                                   np.inf, np.inf)
                if off:
                    why = ("joints outside their range (check calibration): "
                           + ", ".join(f"{v.joint}={v.value:.2f}" for v in off))
            if why is None:
                try:
                    self._send_gains()
                except BackendError as e:
                    why = str(e)
            if why is not None:
                self.events.publish("enable_failed", why)
                raise BackendError(f"refusing to enable: {why}")
            # Enabling ends a stop under way: the modules go over to the commands.
            self._stop = None
            self._powered = True
            self._send_hold(r.q, self.config.stop.kp, self.config.stop.kd)
            self._send_gains()  # the hold set the stop's position gains: back to the file's
            self._q_ref = r.q.copy()
            self._enabled_now()
            self._lost_hold = None
            self._violations = {}
            self.events.publish("enabled", "modules enabled")


def stand_imitation(group: Any, config: HebiConfig) -> None:
    """Tell an imitation group the stand pose once, so that it reports the robot standing (an imitation
    group echoes the commanded position and integrates nothing)."""
    hebi = import_hebi()
    cmd = hebi.GroupCommand(robot.N_JOINTS)
    sign = np.array([j.sign for j in config.joints])
    offset = np.array([j.offset_rad for j in config.joints])
    cmd.position = sign * (robot.STAND_POSE - offset)
    group.send_command(cmd)


def make_hebi_backend(config: HebiConfig | str | Path, tracker: Tracker | None = None) -> HebiBackend:
    """The backend a configuration (or a TOML file) describes: the modules found on the network, an imitation
    group (standing), or the emulated Daisy (with its tracker stream to the configured port)."""
    cfg = config if isinstance(config, HebiConfig) else load_hebi_config(config)
    hebi = import_hebi()
    owned: tuple[object, ...] = ()
    if cfg.group == "imitation":
        group = hebi.util.create_imitation_group(robot.N_JOINTS)
    elif cfg.group == "emulated":
        from daisyd.drivers.hebi_emulator import EmulatedGroup

        group = EmulatedGroup(cfg, pose_to=(cfg.tracker.host, cfg.tracker.port) if tracker is None else None)
        owned = (group,)
    else:
        group = find_group(cfg)
    try:
        backend = HebiBackend(cfg, group=group, tracker=tracker, owned=owned)
    except BaseException:
        for thing in owned:
            thing.close()  # type: ignore[attr-defined]
        raise
    if cfg.group == "imitation":
        stand_imitation(group, cfg)
        deadline = time.monotonic() + 1.0
        while not np.all(np.isfinite(backend._latest().q)) and time.monotonic() < deadline:
            time.sleep(0.005)
    return backend


def emulated_hebi_backend(cfg: HebiConfig, wait_for_pose_s: float = 2.0) -> HebiBackend:
    """A backend over an emulated group in this process, its tracker on an ephemeral loopback port that the
    emulated group streams to (several can run at once). Returns once the first pose came, or after
    ``wait_for_pose_s``."""
    from daisyd.drivers.hebi_emulator import EmulatedGroup
    from daisyd.drivers.tracker import UdpPoseTracker

    tracker = UdpPoseTracker("127.0.0.1", 0, cfg.tracker.stale_s)
    group = EmulatedGroup(cfg, pose_to=("127.0.0.1", tracker.address[1]))
    try:
        backend = HebiBackend(cfg, group=group, tracker=tracker, owned=(group,))
    except BaseException:
        group.close()
        tracker.close()
        raise
    deadline = time.monotonic() + wait_for_pose_s
    while not backend.read().pose_valid and time.monotonic() < deadline:
        time.sleep(0.01)
    return backend
