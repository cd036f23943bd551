"""The daemon's parts put together: backend, loop, database, jobs, telemetry, camera.

:class:`Daemon` is built from a :class:`~daisyd.daemon.config.DaemonConfig`; :meth:`Daemon.start`
starts the loop; the asyncio side (:meth:`telemetry_task`, :meth:`camera_task`) runs inside the web
server's event loop; :meth:`Daemon.shutdown` stops the motors first, then saves (jobs end as
``interrupted``, resumable), then releases everything.
"""

from __future__ import annotations

import asyncio
import gc
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

from daisyd import __version__
from daisyd.backend import Backend
from daisyd.daemon import db as dbm
from daisyd.daemon.auth import FailureLimiter, TicketBook, ensure_token, handshake_refusal
from daisyd.daemon.camera import CameraView
from daisyd.daemon.config import DaemonConfig
from daisyd.daemon.jobs import GoalJob, JobContext, JobManager, LibraryStore
from daisyd.daemon.loop import LoopRunner, Runner, freeze_heap
from daisyd.daemon.obstacles import ObstacleStore
from daisyd.daemon.supervisor import TaskSupervisor
from daisyd.daemon.telemetry import Broadcaster, telemetry_frame
from daisyd.library import SHIPPED_LIBRARY, STAND, LibraryError, PrimitiveLibrary, list_versions
from daisyd.motorcare import MotorCareSettings
from daisyd.primitives import StandStill
from daisyd.types import RobotState

#: SCHED_FIFO priority of the job workers when the daemon runs real-time: the lowest, below the API's.
WORKER_PRIORITY = 1
#: The API's event loop notes that it runs this often (s) ...
API_BEAT_S = 0.25
#: ... and counts as hung, for systemd's watchdog, when it has not for this long (s).
API_STALE_S = 1.0
#: The library a first start copies into the data directory.
DEFAULT_LIBRARY = SHIPPED_LIBRARY


def preload_heavy_modules() -> None:
    """Import what the jobs import lazily (torch, the learning stack, matplotlib for the learning
    curve) before the control loop starts. A C extension's first import runs its initialisation
    holding the interpreter lock: the first training run's ``import torch`` stopped the loop's
    thread for 276 ms (``daisyd bench ws --train``: ``loop_worst_stalls``), and its first optimiser
    (``torch.optim.Adam``: the first one imports and initialises torch's compiler machinery, 2.2 s
    with the lock held for up to 301 ms at a time) another 48 ms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401
    import torch

    weight = torch.zeros(1, requires_grad=True)
    optimizer = torch.optim.Adam([weight], lr=1e-3)
    (2.0 * weight).sum().backward()
    optimizer.step()

    import daisyd.learning.train  # noqa: F401
    import daisyd.planner.coarse  # noqa: F401
    import daisyd.planner.goals  # noqa: F401

    # What was imported and built so far stays for the daemon's life: out of the cyclic collector's
    # reach, so that no full collection (190-215 ms holding the interpreter lock) silences the core's
    # feed or, in process, stops the loop (daisyd.daemon.loop.freeze_heap). Again at each call: the
    # collection then traverses only what was made since.
    freeze_heap()


def make_backend(config: DaemonConfig) -> Backend:
    """The robot the daemon owns: the simulated Daisy, CAN motors (``[hardware]``) or HEBI modules (``[hebi]``)."""
    if config.backend == "sim":
        from daisyd.sim.backend import PyBulletBackend, TrackerConfig
        from daisyd.sim.damage import parse_dead_joint

        s = config.sim
        rate = config.loop_rate_hz
        # Physics at 240 Hz or more, a whole number of steps per tick.
        substeps = max(1, int(np.ceil(240.0 / rate - 1e-9)))
        tracker = TrackerConfig(noise_m=s.tracker_noise_m, noise_rad=s.tracker_noise_rad,
                                drift_m_per_sqrt_s=s.tracker_drift_m_per_sqrt_s,
                                dropout_rate_hz=s.tracker_dropout_rate_hz,
                                dropout_duration_s=s.tracker_dropout_duration_s)
        # Not paced by the backend: the daemon's loop paces every tick with daisyd.clock.Pacer.
        return PyBulletBackend(rate_hz=rate, physics_hz=rate * substeps, friction=s.friction, tracker=tracker,
                               seed=s.seed, paced=False, teleport=s.teleport,
                               tracked_area=None if s.teleport else config.area,
                               dead_joint=parse_dead_joint(s.dead_joint) if s.dead_joint else None)
    if config.backend == "hebi":
        if not config.hebi:
            raise ValueError("--backend hebi needs a [hebi] table in the --config file "
                             "(daisyd/drivers/configs/hebi_*.toml)")
        from daisyd.drivers.hebi import HebiConfig, make_hebi_backend

        return make_hebi_backend(HebiConfig.from_dict(dict(config.hebi)))
    if not config.hardware:
        raise ValueError("--backend hardware needs a [hardware] table in the --config file "
                         "(examples: daisyd/drivers/configs/)")
    from daisyd.drivers.config import HardwareConfig
    from daisyd.drivers.hardware import make_hardware_backend

    return make_hardware_backend(HardwareConfig.from_dict(dict(config.hardware)))


def ensure_library(directory: Path) -> str:
    """Give the daemon a library on first start: a copy of the shipped one, or stand-only if none is shipped."""
    if list_versions(directory):
        return "existing"
    if list_versions(DEFAULT_LIBRARY):
        directory.parent.mkdir(parents=True, exist_ok=True)
        if directory.exists():
            shutil.rmtree(directory)
        shutil.copytree(DEFAULT_LIBRARY, directory)
        return "default"
    PrimitiveLibrary({STAND: StandStill()}, provenance={"note": "no library was shipped; train primitives"}).save(
        directory)
    return "stand-only"


def fit_first_models(config: DaemonConfig, cycles: int = 50) -> str:
    """Simulator only, on first start: give a fresh library its coarse models, fitted in a private simulator.

    The daemon's own robot does not move for it (nothing moves without an enable and a command); the
    private simulator has the configured friction. On the hardware, fit on the robot (``POST /api/fit``).
    """
    from daisyd.planner.coarse import SECTION, fit_in_sim

    library = PrimitiveLibrary.load(config.library_dir)
    if SECTION in library.sections or not [n for n, p in library.primitives.items() if p.kind != "stand"]:
        return ""
    models = fit_in_sim(library, cycles=cycles, seed=config.sim.seed, friction=config.sim.friction)
    library.sections[SECTION] = models.to_section()
    library.provenance = {**library.provenance, "coarse_models": {
        "how": f"fitted on first start from {cycles} cycles in a private simulator (daisyd serve --backend sim)",
        "friction": config.sim.friction}}
    library.save(config.library_dir)
    return f", coarse models fitted from {cycles} simulated cycles"


class Daemon:
    """One robot, its loop and everything served about it."""

    def __init__(self, config: DaemonConfig):
        self.config = config
        config.data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.token = ensure_token(config.token_path)
        self.db = dbm.Database(config.db_path)
        self.events = dbm.EventLog(self.db)
        #: Wrong tokens per client, rate-limited and recorded as events; one-use WebSocket tickets.
        self.auth = FailureLimiter(config.auth_failures_per_minute, 60.0, report=self.events.post)
        self.tickets = TicketBook()
        self.interrupted_runs = self.db.mark_interrupted()
        self.library_origin = ensure_library(config.library_dir)
        if config.backend == "sim" and self.library_origin != "existing":
            self.library_origin += fit_first_models(config)
        self.library = LibraryStore(config.library_dir)
        self.runner: Runner
        if config.control_process:
            from daisyd.core import CoreClient

            # Imports that hold the interpreter lock for a quarter of a second come first: once attached,
            # the daemon's heartbeat must reach the core every core_timeout_ms.
            preload_heavy_modules()
            # The backend and its loop live in the control core's process; this is its proxy.
            self.runner = CoreClient(config, self.events, self.token.encode())
            self.backend = self.runner.backend
        else:
            self.backend = make_backend(config)
        hub = getattr(self.backend, "events", None)
        if hub is not None and hasattr(hub, "subscribe"):
            # The hardware's faults and state changes (daisyd.drivers.safety.EventHub) join the events table.
            hub.subscribe(self._hardware_event)
        self.rate_hz = config.rate_hz if config.rate_hz > 0 else float(self.backend.rate_hz)
        if not config.control_process:
            self.runner = LoopRunner(self.backend, self.rate_hz, self.events,
                                     realtime_priority=config.realtime_priority)
        # The hardware's [hardware.motor_care] limits (the simulator reports no temperatures: the defaults).
        motor_care = getattr(getattr(self.backend, "config", None), "motor_care", None) or MotorCareSettings()
        self.recorder, self.foxglove, self.recording_note = self._recording(config)
        self.jobs = JobManager(JobContext(self.runner, self.db, self.events, self.library, config.runs_dir,
                                          config.backend, worker_priority=WORKER_PRIORITY if
                                          config.realtime_priority > 0 and not config.control_process else 0, area=config.area,
                                          motor_care=motor_care,
                                          recorder=self.recorder, record_runs=config.record_runs))
        #: Keep-out zones goals plan around (built as solids on the in-process simulator).
        self.obstacles = ObstacleStore(self.backend, config.obstacle_margin_m)
        self.broadcaster = Broadcaster(config.client_queue)
        self.camera: CameraView | None = None
        #: The asyncio side's background tasks (telemetry, camera), supervised once the server runs.
        self.supervisor = TaskSupervisor(self.events)
        self.started_at = time.time()
        self._shut = False
        self._aio: asyncio.AbstractEventLoop | None = None
        #: When the API's event loop last ran its beat (time.monotonic; None before it started).
        self._api_beat: float | None = None

    def _recording(self, config: DaemonConfig) -> tuple[Any, Any, str]:
        """The recorder (runs' MCAP files, the session's, the Foxglove live view) and the Foxglove server,
        or None where none is asked for. Without the record extra a Foxglove port or a session recording
        is an error; run recordings, on by default, are then off, and the daemon says so (an event at start)."""
        if not config.record_runs and not config.foxglove_port and not config.record_session:
            return None, None, ""
        from daisyd import recording

        if not recording.available():
            if config.foxglove_port or config.record_session:
                recording.require()  # raises, saying how to install the extra
            return None, None, "run recordings off: the record extra (mcap, foxglove-sdk) is not installed"
        recorder = recording.Recorder()
        if config.record_session:
            recorder.open_session(config.session_dir, int(config.session_max_mb * 1e6), config.session_max_s,
                                  config.session_keep, {"kind": "session", "backend": config.backend,
                                                        "version": __version__})
        live = None
        if config.foxglove_port:
            from daisyd.daemon.foxglove_live import FoxgloveLive

            try:
                live = FoxgloveLive(config.host, config.foxglove_port,
                                    lambda client, authorization, ticket: handshake_refusal(
                                        self.token, self.auth, self.tickets, client, authorization, ticket,
                                        "foxglove"), recorder.add_live("daisyd"))
            except ValueError:
                recorder.close()
                raise
        self.events.listeners.append(lambda e: recorder.event(e.kind, e.message, e.level))
        return recorder, live, ""

    def _hardware_event(self, event: Any) -> None:
        self.events.post(f"hardware_{event.kind}", event.message, level="warning", joint=event.joint, bus=event.bus)

    # -- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> None:
        preload_heavy_modules()
        self.runner.start()
        if self.recorder is not None:
            self.runner.add_listeners(tick=self.recorder.on_tick, cycle=self.recorder.on_cycle)
        if self.recording_note:
            self.events.post("recording_off", self.recording_note, level="warning")
        if self.config.record_session and self.recorder is not None:
            c = self.config
            self.events.post("session_recording", f"the session is recorded into {c.session_dir} (files of "
                             f"{c.session_max_mb:g} MB or {c.session_max_s:g} s at most, the newest "
                             f"{c.session_keep} kept)", directory=str(c.session_dir))
        if self.foxglove is not None:
            self.events.post("foxglove_started", f"Foxglove WebSocket server on {self.config.host}:"
                             f"{self.foxglove.port} (ws://HOST:{self.foxglove.port}/?ticket=TICKET from "
                             "POST /api/ws/ticket)", port=self.foxglove.port)
        if self.config.camera_hz > 0:
            self.camera = CameraView()
        self.events.post("started", f"daisyd {__version__} started: {self.config.backend} backend at "
                         f"{self.rate_hz:g} Hz, library {self.library_origin}",
                         backend=self.config.backend, rate_hz=self.rate_hz)
        for run_id in self.interrupted_runs:
            self.events.post("run_interrupted", f"run {run_id} was interrupted by the last shutdown; it can be "
                             "resumed", level="warning", run_id=run_id)

    def attach(self, aio: asyncio.AbstractEventLoop) -> None:
        """Route stored events to the WebSocket clients through ``aio`` (the server's event loop)."""
        self._aio = aio

        def forward(event: dbm.Event) -> None:
            text = json.dumps({"type": "event", **event.to_json()})
            aio.call_soon_threadsafe(self.broadcaster.publish, text)

        self.events.listeners.append(forward)

    def stop_motors(self, reason: str) -> None:
        self.runner.stop_motors(reason)

    def shutdown(self, reason: str = "shutdown") -> None:
        """Motors first, then state, then resources. Idempotent."""
        if self._shut:
            return
        self._shut = True
        self.runner.stop_motors(reason)
        job = self.jobs.stop(reason, status=dbm.INTERRUPTED)
        self.events.post("state_saved", "state saved" + (f" ({job.kind} run {job.run_id} interrupted, resumable)"
                                                         if job is not None else ""))
        self.runner.stop()
        if self.camera is not None:
            self.camera.close()
        if self.foxglove is not None:
            self.foxglove.close()
        self.backend.close()
        self.events.post("stopped", f"daisyd stopped ({reason})")
        self.events.flush()
        if self.recorder is not None:
            self.recorder.close()
        self.events.close()
        self.db.close()
        # What was frozen at the start may be garbage now (a process that makes another daemon, the tests).
        gc.unfreeze()

    # -- views ---------------------------------------------------------------------------------------
    def latest_state(self) -> RobotState | None:
        return self.runner.latest_state()

    def goal_job(self) -> GoalJob | None:
        job = self.jobs.active or self.jobs.last
        return job if isinstance(job, GoalJob) else None

    def library_version(self) -> int | None:
        try:
            return self.library.current().version
        except LibraryError:
            return None

    def loop_status(self) -> dict[str, Any]:
        h = self.runner.health()
        # The pacer's statistics cover its window (the last 2,000 periods): "window" is how many.
        stats = {("window" if k == "ticks" else k): round(v, 4) for k, v in self.runner.stats.items()}
        return {**stats, "healthy": h.healthy, "reason": h.reason, "ticks": h.ticks, "rate_hz": self.runner.rate_hz,
                "scheduling": self.runner.scheduling,
                "last_tick_age_ms": round(h.last_tick_age_s * 1e3, 3) if np.isfinite(h.last_tick_age_s) else None}

    def extra(self) -> dict[str, Any]:
        """What the telemetry carries besides the tick itself."""
        goal = self.goal_job()
        return {"loop": self.loop_status(), "estop": self.runner.estopped, "job": self.jobs.status(),
                "plan": goal.plan() if goal is not None else None, "clients": self.broadcaster.stats(),
                "library_version": self.library_version()}

    def status(self) -> dict[str, Any]:
        return {"version": __version__, "backend": self.config.backend, "enabled": self.runner.enabled,
                "uptime_s": round(time.time() - self.started_at, 3), "camera": self.camera is not None,
                "area": {"x_min": self.config.area.x_min, "x_max": self.config.area.x_max,
                         "y_min": self.config.area.y_min, "y_max": self.config.area.y_max},
                **self.extra()}

    # -- asyncio side --------------------------------------------------------------------------------
    async def telemetry_task(self) -> None:
        period = 1.0 / self.config.telemetry_hz
        next_t = time.perf_counter()
        while True:
            frame = telemetry_frame(self.runner.latest, self.extra())
            self.broadcaster.publish(json.dumps(frame))
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < -period:
                next_t = time.perf_counter()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    async def api_beat_task(self) -> None:
        while True:
            self._api_beat = time.monotonic()
            await asyncio.sleep(API_BEAT_S)

    def watchdog_health(self) -> tuple[bool, str]:
        """What systemd's watchdog is told (``WATCHDOG=1`` only while True): the control loop ticks (with
        the control core: its ticks reach the daemon, so the core and the daemon's feed of it are alive),
        and the API's event loop runs. (healthy, reason)."""
        h = self.runner.health()
        if not h.healthy:
            return False, h.reason
        beat = self._api_beat
        if beat is not None and time.monotonic() - beat > API_STALE_S:
            return False, f"the API's event loop has not run for {time.monotonic() - beat:.1f} s"
        return True, "ok"

    def start_background_tasks(self) -> None:
        """Start the telemetry broadcast (and the camera view, if on) and the API's beat under the
        supervisor (on the server's event loop)."""
        self.supervisor.start("api_beat", self.api_beat_task)
        self.supervisor.start("telemetry", self.telemetry_task)
        if self.camera is not None:
            self.supervisor.start("camera", self.camera_task)

    def health(self) -> tuple[bool, str]:
        """The control loop's health, then the background tasks': (healthy, reason)."""
        h = self.runner.health()
        if not h.healthy:
            return False, h.reason
        return self.supervisor.health()

    async def camera_task(self) -> None:
        camera = self.camera
        if camera is None:
            raise RuntimeError("the camera view is off")
        period = 1.0 / self.config.camera_hz
        while True:
            started = time.perf_counter()
            state = self.latest_state()
            if not camera.alive:
                # The renderer's process died: a new one for the next run of this task.
                self.camera = CameraView()
                raise RuntimeError("the camera's render process is not running")
            if state is not None:
                try:
                    await asyncio.to_thread(camera.render, state.pose.as_array(), state.q)
                except (TimeoutError, OSError, EOFError) as e:
                    camera.close()
                    self.camera = CameraView()
                    raise RuntimeError(f"camera view stopped: {e}") from e
            await asyncio.sleep(max(0.0, period - (time.perf_counter() - started)))
