"""The daemon's configuration: a TOML file (``--config FILE``) plus command-line overrides.

Every table and key is optional; unknown keys are an error (a typo must not silently fall back to a
default on a robot). Example::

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

    [hardware]                 # passed as is to daisyd.drivers.hardware.make_hardware_backend

    [hebi]                     # backend = "hebi": daisyd.drivers.hebi.HebiConfig (gains_file beside the file)
"""

from __future__ import annotations

import dataclasses
import ipaddress
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from daisyd import defaults
from daisyd.obstacles import DEFAULT_MARGIN_M
from daisyd.workspace import Area

BACKENDS = ("sim", "hardware", "hebi")


@dataclass(frozen=True)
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


@dataclass(frozen=True)
class DaemonConfig:
    """Everything ``daisyd serve`` needs. Paths are absolute once loaded."""

    backend: str = "sim"
    host: str = "127.0.0.1"
    port: int = 8080
    data_dir: Path = Path("./data")
    token_file: Path | None = None
    rate_hz: float = 0.0
    telemetry_hz: float = 30.0
    client_queue: int = 32
    camera_hz: float = 5.0
    realtime_priority: int = 10
    web_dir: Path | None = None
    #: Host names the API answers to besides ``localhost``, IP addresses and this machine's own name
    #: (what a browser sends in ``Host``: a page on another name, as a DNS-rebinding one, is refused).
    allowed_hosts: tuple[str, ...] = ()
    estop_origins: tuple[str, ...] = ()
    #: Reads (GET, the camera, telemetry) need the token too. None: only when the API listens beyond
    #: the loopback interface (:attr:`reads_need_token`).
    read_requires_token: bool | None = None
    #: Wrong tokens one client may present within a minute; past it, its attempts are answered 429.
    auth_failures_per_minute: int = 10
    #: The control loop and the backend in a process of their own (:mod:`daisyd.core`), at real-time
    #: priority; the daemon's own threads then stay at normal priority. False: the loop on a thread of the
    #: daemon's own process (one process to debug or profile, the backend's objects within reach of tests).
    control_process: bool = True
    #: The control core holds the robot when the daemon is silent this long (ms; a closed connection at once).
    core_timeout_ms: float = 500.0
    #: Every run's MCAP recording (``runs/NNNNN/recording.mcap``; the ``record`` extra, see daisyd.recording).
    record_runs: bool = True
    #: The whole session (every tick, cycle, plan and event, runs or not) in rotating MCAP files in
    #: :attr:`session_dir`, bounded by ``session_max_mb`` and ``session_max_s`` each and ``session_keep`` in all.
    record_session: bool = False
    session_max_mb: float = 256.0
    session_max_s: float = 3600.0
    session_keep: int = 8
    #: The port of the Foxglove WebSocket server beside the API (on ``host``; 0 = none).
    foxglove_port: int = 0
    #: What the planner keeps from the keep-out zones (``/api/obstacles``) beyond the body radius (m).
    obstacle_margin_m: float = DEFAULT_MARGIN_M
    area: Area = field(default_factory=Area)
    sim: SimConfig = field(default_factory=SimConfig)
    hardware: Mapping[str, Any] = field(default_factory=dict)
    #: The ``[hebi]`` table (``daisyd.drivers.hebi.HebiConfig``), a relative ``gains_file`` made absolute.
    hebi: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if not 0 < self.port < 65536:
            raise ValueError(f"port must be in 1..65535, got {self.port}")
        if not math.isfinite(self.rate_hz) or self.rate_hz < 0:
            raise ValueError(f"rate_hz must be >= 0 (0 = the backend's default), got {self.rate_hz}")
        if not math.isfinite(self.telemetry_hz) or not 1.0 <= self.telemetry_hz <= 240.0:
            raise ValueError(f"telemetry_hz must be in [1, 240], got {self.telemetry_hz}")
        if self.client_queue < 1:
            raise ValueError(f"client_queue must be >= 1, got {self.client_queue}")
        if not math.isfinite(self.camera_hz) or not 0.0 <= self.camera_hz <= 30.0:
            raise ValueError(f"camera_hz must be in [0, 30], got {self.camera_hz}")
        if not 0 <= self.realtime_priority <= 99:
            raise ValueError(f"realtime_priority must be in 0..99, got {self.realtime_priority}")
        if not math.isfinite(self.obstacle_margin_m) or not 0.0 <= self.obstacle_margin_m <= 5.0:
            raise ValueError(f"obstacle_margin_m must be in [0, 5] m, got {self.obstacle_margin_m}")
        if not math.isfinite(self.core_timeout_ms) or not 10.0 <= self.core_timeout_ms <= 10000.0:
            raise ValueError(f"core_timeout_ms must be in [10, 10000], got {self.core_timeout_ms}")
        if self.auth_failures_per_minute < 1:
            raise ValueError(f"auth_failures_per_minute must be >= 1, got {self.auth_failures_per_minute}")
        if not math.isfinite(self.session_max_mb) or not 0.01 <= self.session_max_mb <= 1e6:
            raise ValueError(f"session_max_mb must be in [0.01, 1e6] MB, got {self.session_max_mb}")
        if not math.isfinite(self.session_max_s) or not 1.0 <= self.session_max_s <= 7 * 86400.0:
            raise ValueError(f"session_max_s must be in [1, 604800] s, got {self.session_max_s}")
        if not 1 <= self.session_keep <= 10000:
            raise ValueError(f"session_keep must be in 1..10000, got {self.session_keep}")
        if not 0 <= self.foxglove_port < 65536 or (self.foxglove_port and self.foxglove_port == self.port):
            raise ValueError(f"foxglove_port must be in 1..65535 and not the API's port (0 = off), "
                             f"got {self.foxglove_port}")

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


def _take(cls: type, table: Mapping[str, Any], where: str) -> Any:
    """Build dataclass ``cls`` from a TOML table, refusing unknown keys and wrong types."""
    if not isinstance(table, Mapping):
        raise ValueError(f"[{where}] must be a table")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(known))
    if unknown:
        raise ValueError(f"unknown key(s) in [{where}]: {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    out: dict[str, Any] = {}
    for key, value in table.items():
        default = known[key].default
        if isinstance(default, bool) or isinstance(value, bool):
            if not isinstance(value, bool) or not isinstance(default, bool):
                raise ValueError(f"[{where}] {key} has the wrong type: {value!r}")
        elif isinstance(default, float) and isinstance(value, int | float):
            value = float(value)
        elif isinstance(default, int) and not isinstance(value, int):
            raise ValueError(f"[{where}] {key} must be an integer, got {value!r}")
        elif isinstance(default, str) and not isinstance(value, str):
            raise ValueError(f"[{where}] {key} must be a string, got {value!r}")
        out[key] = value
    return cls(**out)


_DAEMON_KEYS = ("backend", "host", "port", "data_dir", "token_file", "rate_hz", "telemetry_hz", "client_queue",
                "camera_hz", "web_dir", "realtime_priority", "allowed_hosts", "read_requires_token",
                "auth_failures_per_minute", "control_process", "core_timeout_ms", "estop_origins", "record_runs",
                "foxglove_port", "obstacle_margin_m", "record_session", "session_max_mb", "session_max_s",
                "session_keep")


def load_config(path: str | Path | None = None, **overrides: Any) -> DaemonConfig:
    """Read ``path`` (TOML; optional) and apply ``overrides`` (None values are ignored)."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ValueError(f"config file {p} does not exist") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"config file {p} is not valid TOML: {e}") from None
    unknown = sorted(set(data) - {"daemon", "area", "sim", "hardware", "hebi"})
    if unknown:
        raise ValueError(f"unknown table(s) in config: {', '.join(unknown)}; known: area, daemon, hardware, hebi, sim")
    daemon = dict(data.get("daemon", {}))
    bad = sorted(set(daemon) - set(_DAEMON_KEYS))
    if bad:
        raise ValueError(f"unknown key(s) in [daemon]: {', '.join(bad)}; known: {', '.join(sorted(_DAEMON_KEYS))}")
    daemon.update({k: v for k, v in overrides.items() if v is not None})
    kwargs: dict[str, Any] = {}
    for key in ("backend", "host"):
        if key in daemon:
            kwargs[key] = str(daemon[key])
    if daemon.get("control_process") is not None:
        if not isinstance(daemon["control_process"], bool):
            raise ValueError(f"control_process must be true or false, got {daemon['control_process']!r}")
        kwargs["control_process"] = daemon["control_process"]
    for key in ("record_runs", "record_session"):
        if daemon.get(key) is not None:
            if not isinstance(daemon[key], bool):
                raise ValueError(f"{key} must be true or false, got {daemon[key]!r}")
            kwargs[key] = daemon[key]
    if daemon.get("read_requires_token") is not None:
        if not isinstance(daemon["read_requires_token"], bool):
            raise ValueError(f"read_requires_token must be true or false, got {daemon['read_requires_token']!r}")
        kwargs["read_requires_token"] = daemon["read_requires_token"]
    for key in ("port", "client_queue", "realtime_priority", "auth_failures_per_minute", "foxglove_port",
                "session_keep"):
        if key in daemon:
            if isinstance(daemon[key], bool) or not isinstance(daemon[key], int):
                raise ValueError(f"{key} must be an integer, got {daemon[key]!r}")
            kwargs[key] = daemon[key]
    for key in ("rate_hz", "telemetry_hz", "camera_hz", "core_timeout_ms", "obstacle_margin_m", "session_max_mb",
                "session_max_s"):
        if key in daemon:
            if isinstance(daemon[key], bool) or not isinstance(daemon[key], int | float):
                raise ValueError(f"{key} must be a number, got {daemon[key]!r}")
            kwargs[key] = float(daemon[key])
    base = Path(path).resolve().parent if path is not None else Path.cwd()
    for key in ("data_dir", "token_file", "web_dir"):
        value = daemon.get(key)
        if value not in (None, ""):
            p = Path(str(value)).expanduser()
            kwargs[key] = (p if p.is_absolute() else (Path.cwd() if key in overrides else base) / p).resolve()
    kwargs.setdefault("data_dir", (Path.cwd() / "data").resolve())
    if "allowed_hosts" in daemon:
        hosts = daemon["allowed_hosts"]
        if isinstance(hosts, str) or not all(isinstance(h, str) and h for h in hosts):
            raise ValueError(f"allowed_hosts must be a list of host names, got {hosts!r}")
        kwargs["allowed_hosts"] = tuple(h.lower() for h in hosts)
    if "estop_origins" in daemon:
        origins = daemon["estop_origins"]
        if isinstance(origins, str) or not all(isinstance(o, str) and urlsplit(o).scheme in ("http", "https")
                                               and urlsplit(o).netloc for o in origins):
            raise ValueError(f"estop_origins must be a list of origins such as \"https://panel.lab:8443\", got {origins!r}")
        kwargs["estop_origins"] = tuple(o.lower().rstrip("/") for o in origins)
    hardware = data.get("hardware", {})
    if not isinstance(hardware, Mapping):
        raise ValueError("[hardware] must be a table")
    hebi = data.get("hebi", {})
    if not isinstance(hebi, Mapping):
        raise ValueError("[hebi] must be a table")
    hebi = dict(hebi)
    if isinstance(hebi.get("gains_file"), str) and hebi["gains_file"]:
        hebi["gains_file"] = str(base / Path(hebi["gains_file"]).expanduser())  # an absolute one stays as it is
    return DaemonConfig(area=_take(Area, data.get("area", {}), "area"), sim=_take(SimConfig, data.get("sim", {}), "sim"),
                        hardware=dict(hardware), hebi=hebi, **kwargs)
