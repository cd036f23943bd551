"""The daemon's configuration: a TOML file (``--config FILE``) plus command-line overrides.

Every table and key is optional; unknown keys are an error (a typo must not silently fall back to a
default on a robot), and so is a value of the wrong type or out of its range. :class:`DaemonConfig` and
:class:`SimConfig` are pydantic dataclasses (strict: no strings taken for numbers, no numbers for
booleans; finite floats only): the checks are written once, as their fields' constraints, and hold for
a file, a command-line override and a configuration built in code alike. Example::

    [daemon]
    backend = "sim"            # or "hardware" (CAN motors), "hebi" (HEBI X-series modules)
    host = "127.0.0.1"         # bind address; anything else exposes the API on the network
    port = 8080
    data_dir = "/var/lib/daisyd"
    token_file = ""            # default DATA_DIR/token
    rate_hz = 0                # control ticks per second; 0 = the backend's default (sim 240, hardware 200)
    telemetry_hz = 30          # WebSocket telemetry frames per second
    client_queue = 32          # frames queued per WebSocket client before it is dropped
    camera_hz = 5              # camera view frames per second (0 = off)
    realtime_priority = 10     # SCHED_FIFO priority of the loop's thread (0 = normal scheduling)
    control_process = true     # the loop and the backend in a control-core process (daisyd.core); false: a thread of the daemon's
    core_timeout_ms = 500      # the core stands the robot when no message came from the daemon for this long
    allowed_hosts = []         # more names the API answers to (besides localhost, IP addresses, its own name)
    estop_origins = []         # origins of separate e-stop pages, e.g. "https://panel.lab:8443": POST /api/estop only
    read_requires_token = true # reads (GET) need the token too; default: true unless host is a loopback address
    auth_failures_per_minute = 10  # wrong tokens a client may send per minute before it is refused (429)
    record_runs = true         # every run's MCAP recording in its run directory (GET /api/runs/{id}/recording)
    record_session = false     # the whole session in rotating MCAP files, DATA_DIR/session/session-*.mcap
    session_max_mb = 256       # a session file is finished and the next one begun at this size on disk (MB) ...
    session_max_s = 3600       # ... or once it spans this long
    session_keep = 8           # the newest session files kept (the oldest removed), this session's and earlier ones'
    foxglove_port = 0          # a Foxglove WebSocket server on this port, the same token rules as /ws (0 = off)
    obstacle_margin_m = 0.15   # clearance goals keep from keep-out zones beyond the body radius (0.74 m)

    [area]                     # goals and waypoints must lie inside (world frame, m)
    x_min = -10.0
    x_max = 10.0
    y_min = -10.0
    y_max = 10.0

    [sim]
    friction = 0.85
    seed = 0
    tracker_noise_m = 0.0
    tracker_noise_rad = 0.0
    tracker_drift_m_per_sqrt_s = 0.0
    tracker_dropout_rate_hz = 0.0
    tracker_dropout_duration_s = 1.0
    dead_joint = ""            # a joint failed from the start: "NAME[:limp|locked]", e.g. "front_left_shoulder:limp"

    [hardware]                 # passed as is to daisyd.drivers.hardware.make_hardware_backend

    [hebi]                     # backend = "hebi": daisyd.drivers.hebi.HebiConfig (gains_file beside the file)
"""

from __future__ import annotations

import dataclasses
import ipaddress
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import field
from pathlib import Path
from typing import Annotated, Any, Literal
from urllib.parse import urlsplit

from pydantic import Field, field_validator, model_validator
from pydantic.dataclasses import dataclass

from daisyd import defaults
from daisyd.obstacles import DEFAULT_MARGIN_M
from daisyd.tables import STRICT, construct, refuse_unknown, validated
from daisyd.workspace import Area

BACKENDS = ("sim", "hardware", "hebi")
#: The tables of a configuration file besides [daemon]'s own keys.
_TABLES = ("area", "sim", "hardware", "hebi")


@dataclass(frozen=True, config=STRICT)
class SimConfig:
    """The simulated robot: foot friction, seed and the simulated tracker's imperfections."""

    friction: float = 0.85
    seed: int = 0
    tracker_noise_m: float = 0.0
    tracker_noise_rad: float = 0.0
    tracker_drift_m_per_sqrt_s: float = 0.0
    tracker_dropout_rate_hz: float = 0.0
    tracker_dropout_duration_s: float = 1.0
    #: False: the simulated robot behaves as hardware (no resets from nowhere; the tracker sees it
    #: inside the configured [area] only), and training walks it back between episodes.
    teleport: bool = True
    #: A joint failed from the start, ``NAME[:limp|locked]`` (:func:`daisyd.sim.damage.parse_dead_joint`);
    #: empty: none.
    dead_joint: str = ""

    @field_validator("dead_joint")
    @classmethod
    def _dead_joint(cls, text: str) -> str:
        from daisyd.sim.damage import parse_dead_joint

        return parse_dead_joint(text).to_text() if text.strip() else ""


Port = Annotated[int, Field(ge=1, le=65535)]


@dataclass(frozen=True, config=STRICT)
class DaemonConfig:
    """Everything ``daisyd serve`` needs. Paths are absolute once loaded. Invalid values raise
    ``ValueError`` (pydantic's ValidationError; :func:`load_config` words it per key)."""

    backend: Literal["sim", "hardware", "hebi"] = "sim"
    host: str = "127.0.0.1"
    port: Port = 8080
    data_dir: Path = Path("./data")
    token_file: Path | None = None
    #: Control ticks per second; 0 = the backend's default (:attr:`loop_rate_hz`).
    rate_hz: Annotated[float, Field(ge=0.0)] = 0.0
    telemetry_hz: Annotated[float, Field(ge=1.0, le=240.0)] = 30.0
    client_queue: Annotated[int, Field(ge=1)] = 32
    camera_hz: Annotated[float, Field(ge=0.0, le=30.0)] = 5.0
    realtime_priority: Annotated[int, Field(ge=0, le=99)] = 10
    web_dir: Path | None = None
    #: Host names the API answers to besides ``localhost``, IP addresses and this machine's own name
    #: (what a browser sends in ``Host``: a page on another name, as a DNS-rebinding one, is refused).
    #: Lower-cased.
    allowed_hosts: tuple[str, ...] = ()
    #: Origins (``https://panel.lab:8443``) of separate e-stop pages; lower-cased, no trailing slash.
    estop_origins: tuple[str, ...] = ()
    #: Reads (GET, the camera, telemetry) need the token too. None: only when the API listens beyond
    #: the loopback interface (:attr:`reads_need_token`).
    read_requires_token: bool | None = None
    #: Wrong tokens one client may present within a minute; past it, its attempts are answered 429.
    auth_failures_per_minute: Annotated[int, Field(ge=1)] = 10
    #: The control loop and the backend in a process of their own (:mod:`daisyd.core`), at real-time
    #: priority; the daemon's own threads then stay at normal priority. False: the loop on a thread of the
    #: daemon's own process (one process to debug or profile, the backend's objects within reach of tests).
    control_process: bool = True
    #: The control core holds the robot when the daemon is silent this long (ms; a closed connection at once).
    core_timeout_ms: Annotated[float, Field(ge=10.0, le=10000.0)] = 500.0
    #: Every run's MCAP recording (``runs/NNNNN/recording.mcap``; the ``record`` extra, see daisyd.recording).
    record_runs: bool = True
    #: The whole session (every tick, cycle, plan and event, runs or not) in rotating MCAP files in
    #: :attr:`session_dir`, bounded by ``session_max_mb`` (MB) and ``session_max_s`` each and ``session_keep`` in all.
    record_session: bool = False
    session_max_mb: Annotated[float, Field(ge=0.01, le=1e6)] = 256.0
    session_max_s: Annotated[float, Field(ge=1.0, le=7 * 86400.0)] = 3600.0
    session_keep: Annotated[int, Field(ge=1, le=10000)] = 8
    #: The port of the Foxglove WebSocket server beside the API (on ``host``; 0 = none; not ``port``).
    foxglove_port: Annotated[int, Field(ge=0, le=65535)] = 0
    #: What the planner keeps from the keep-out zones (``/api/obstacles``) beyond the body radius (m).
    obstacle_margin_m: Annotated[float, Field(ge=0.0, le=5.0)] = DEFAULT_MARGIN_M
    area: Area = field(default_factory=Area)
    sim: SimConfig = field(default_factory=SimConfig)
    hardware: Mapping[str, Any] = field(default_factory=dict)
    #: The ``[hebi]`` table (``daisyd.drivers.hebi.HebiConfig``), a relative ``gains_file`` made absolute.
    hebi: Mapping[str, Any] = field(default_factory=dict)

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _host_names(cls, hosts: Any) -> tuple[str, ...]:
        if isinstance(hosts, str) or not isinstance(hosts, list | tuple) or \
                not all(isinstance(h, str) and h for h in hosts):
            raise ValueError(f"must be a list of host names, got {hosts!r}")
        return tuple(h.lower() for h in hosts)

    @field_validator("estop_origins", mode="before")
    @classmethod
    def _origins(cls, origins: Any) -> tuple[str, ...]:
        if isinstance(origins, str) or not isinstance(origins, list | tuple) or \
                not all(isinstance(o, str) and urlsplit(o).scheme in ("http", "https") and urlsplit(o).netloc
                        for o in origins):
            raise ValueError(f"must be a list of origins such as \"https://panel.lab:8443\", got {origins!r}")
        return tuple(o.lower().rstrip("/") for o in origins)

    @model_validator(mode="after")
    def _ports_apart(self) -> DaemonConfig:
        if self.foxglove_port and self.foxglove_port == self.port:
            raise ValueError(f"foxglove_port must not be the API's port ({self.port})")
        return self

    @property
    def reads_need_token(self) -> bool:
        """``read_requires_token``, or where unset: whether the API listens beyond the loopback interface."""
        if self.read_requires_token is not None:
            return self.read_requires_token
        return not is_loopback(self.host)

    @property
    def loop_rate_hz(self) -> float:
        """The control rate actually used (Hz)."""
        if self.rate_hz > 0:
            return self.rate_hz
        return defaults.SIM_RATE_HZ if self.backend == "sim" else defaults.HARDWARE_RATE_HZ

    @property
    def token_path(self) -> Path:
        return self.token_file if self.token_file is not None else self.data_dir / "token"

    @property
    def db_path(self) -> Path:
        return self.data_dir / "daisyd.sqlite"

    @property
    def library_dir(self) -> Path:
        return self.data_dir / "library"

    @property
    def runs_dir(self) -> Path:
        return self.data_dir / "runs"

    @property
    def session_dir(self) -> Path:
        """Where the session's rotating recordings go (``record_session``)."""
        return self.data_dir / "session"

    @property
    def static_dir(self) -> Path:
        """The dashboard's files: ``web/`` at the top of the source tree unless configured."""
        return self.web_dir if self.web_dir is not None else Path(__file__).resolve().parents[2] / "web"


def is_loopback(host: str) -> bool:
    """``127.0.0.1``, ``::1``, ``localhost``: an address only this machine reaches."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _daemon_key(key: str) -> str:
    return f"[daemon] {key}".strip()


def _area(table: Mapping[str, Any]) -> Area:
    """``[area]``: each value checked as its field's type (a finite number), then :class:`Area` (not empty)."""
    hints = typing.get_type_hints(Area)
    refuse_unknown(table, hints, "unknown key(s) in [area]")
    return Area(**{key: validated(hints[key], value, f"[area] {key}") for key, value in table.items()})


def _sim(table: Mapping[str, Any]) -> SimConfig:
    refuse_unknown(table, [f.name for f in dataclasses.fields(SimConfig)], "unknown key(s) in [sim]")
    return construct(SimConfig, table, lambda key: f"[sim] {key}".strip())


def _table(data: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    table = data.get(name, {})
    if not isinstance(table, Mapping):
        raise ValueError(f"[{name}] must be a table")
    return table


def load_config(path: str | Path | None = None, **overrides: Any) -> DaemonConfig:
    """Read ``path`` (TOML; optional) and apply ``overrides`` (None values are ignored). Raises ValueError
    naming the table and key of whatever is wrong."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ValueError(f"config file {p} does not exist") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"config file {p} is not valid TOML: {e}") from None
    unknown = sorted(set(data) - {"daemon", *_TABLES})
    if unknown:
        raise ValueError(f"unknown table(s) in config: {', '.join(unknown)}; known: area, daemon, hardware, hebi, sim")
    daemon = dict(_table(data, "daemon"))
    refuse_unknown(daemon, [f.name for f in dataclasses.fields(DaemonConfig) if f.name not in _TABLES],
                   "unknown key(s) in [daemon]")
    daemon.update({k: v for k, v in overrides.items() if v is not None})
    # Paths: relative ones in the file are taken from the file's directory, those given on the command
    # line from the working directory.
    base = Path(path).resolve().parent if path is not None else Path.cwd()
    for key in ("data_dir", "token_file", "web_dir"):
        value = daemon.pop(key, None)
        if value in (None, ""):
            continue
        if not isinstance(value, str | Path):
            raise ValueError(f"[daemon] {key} must be a path, got {value!r}")
        p = Path(value).expanduser()
        daemon[key] = (p if p.is_absolute() else (Path.cwd() if key in overrides else base) / p).resolve()
    daemon.setdefault("data_dir", (Path.cwd() / "data").resolve())
    hebi = dict(_table(data, "hebi"))
    if isinstance(hebi.get("gains_file"), str) and hebi["gains_file"]:
        hebi["gains_file"] = str(base / Path(hebi["gains_file"]).expanduser())  # an absolute one stays as it is
    return construct(DaemonConfig, {**daemon, "area": _area(_table(data, "area")), "sim": _sim(_table(data, "sim")),
                                    "hardware": dict(_table(data, "hardware")), "hebi": hebi}, _daemon_key)
