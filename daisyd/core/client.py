"""The daemon's side of the control core: :class:`CoreClient`, the loop runner the daemon sees.

It offers what :class:`daisyd.daemon.loop.LoopRunner` does (:class:`daisyd.daemon.loop.Runner`): commands
are sent to the core and answered; ``latest``, the loop's statistics and health are the core's, as it
last published them; tick and cycle listeners run on the client's receiver thread, in the order the
core's loop produced them (a cycle's record before its last tick's telemetry, as in the loop itself).

The scheduler (a job's) is asked on the receiver thread: when a cycle's record arrives (the core's loop
then stands until the answer, queued in its one slot, is there: within a tick when the daemon keeps up),
and at each tick while the robot stands, as the in-process loop asks. An
:class:`~daisyd.control.AheadScheduler` (playback, training) is asked as soon as the cycle queued before starts
playing, so the next one waits in the core's slot before the boundary and no boundary waits on the
daemon. ``call_on_loop(fn)`` runs ``fn``
here, one call at a time; the backend it reaches (:class:`CoreBackend`) forwards each call to the core,
which makes it between two ticks.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import dataclasses
import itertools
import math
import os
import pickle
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Client, Connection
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from daisyd.backend import Backend, BackendError
from daisyd.control import AheadScheduler, CycleRecord, CycleRequest, Scheduler, Telemetry
from daisyd.core.wire import HEARTBEAT_S, HeldReport, address, backend_settings
from daisyd.daemon.loop import (
    HIST_BINS,
    STALLS_KEPT,
    SWITCH_INTERVAL_S,
    EventSink,
    LoopHealth,
    set_thread_scheduling,
)
from daisyd.types import RobotState

T = TypeVar("T")

#: How long (s) a command waits for the core's answer.
CALL_TIMEOUT_S = 10.0
#: How long (s) a freshly started core may take to build its backend and listen.
START_TIMEOUT_S = 60.0
#: SCHED_FIFO priority of the heartbeat thread, where the daemon asks for real time (``realtime_priority``
#: > 0): the lowest. The heartbeat says the daemon lives (a daemon silent for ``core_timeout_ms`` makes the
#: core stand the robot); it takes 1 % of a CPU. Everything else of the daemon runs at normal priority, the
#: receiver of the core's ticks included, which runs the jobs', the recorder's and the telemetry's
#: listeners: at SCHED_FIFO 1, as it was, it took 9 % of a CPU at real-time priority while training.
#: Measured under a load of 2-19 (benchmarks/core/README.md): the feed silent for over 100 ms in 2 runs
#: of 10 with the heartbeat alone at 1 (104-242 ms), in none of 5 with both at 1, in 3 of 7 with neither
#: (100-251 ms); no stand in any (core_timeout_ms 500).
HEARTBEAT_PRIORITY = 1


class CoreGone(BackendError):
    """The control core cannot be reached."""


class _Hub:
    """The hardware's safety events, as the core forwards them (what :class:`daisyd.drivers.safety.EventHub`
    offers the daemon: ``subscribe``)."""

    def __init__(self) -> None:
        self._subscribers: list[Callable[[Any], None]] = []

    def subscribe(self, callback: Callable[[Any], None]) -> None:
        self._subscribers.append(callback)

    def publish(self, event: Any) -> None:
        for callback in list(self._subscribers):
            callback(event)


class CoreBackend(Backend):
    """The core's backend, seen from the daemon: its state from the core's telemetry; ``reset``,
    ``operator_place`` and ``set_friction`` (the simulator's) made by the core between two ticks;
    ``write`` refused (only the core's loop writes). ``close()`` stops the core."""

    def __init__(self, client: CoreClient, info: dict[str, Any]):
        self._client = client
        self.rate_hz = float(info["rate_hz"])
        self.kind = str(info["type"])
        self.teleport = bool(info["teleport"]) if info["teleport"] is not None else False
        #: The hardware's configuration (its motor care limits, ...), None on the simulator.
        self.config = info["hardware_config"]
        if info["has_events"]:
            self.events = _Hub()

    @property
    def enabled(self) -> bool:
        return self._client.enabled

    def enable(self) -> None:
        self._client.enable()

    def disable(self) -> None:
        self._client.disable()

    def estop(self, reason: str = "e-stop") -> None:
        self._client.estop(reason)

    def reset_estop(self) -> None:
        self._client.reset_estop()

    def read(self) -> RobotState:
        state = self._client.latest_state()
        if state is None:
            raise CoreGone("the control core has not ticked yet")
        return state

    def write(self, qd_des: np.ndarray) -> None:
        raise BackendError("the control core's loop writes to the robot; the daemon sends it cycles")

    def reset(self, *args: Any, **kwargs: Any) -> RobotState:
        return self._client._call("backend", ("reset", args, kwargs), timeout=60.0)

    def operator_place(self, *args: Any, **kwargs: Any) -> RobotState:
        return self._client._call("backend", ("operator_place", args, kwargs),
                                  timeout=60.0)

    def set_friction(self, friction: float) -> None:
        self._client._call("backend", ("set_friction", (friction,), {}))

    def close(self) -> None:
        self._client.close()


def _register_as_simulator() -> None:
    # The API's simulator routes ask for a PyBulletBackend; the core's is one, behind this proxy.
    from daisyd.sim.backend import PyBulletBackend

    PyBulletBackend.register(SimCoreBackend)


class SimCoreBackend(CoreBackend):
    """:class:`CoreBackend` for a simulated robot (counts as a ``PyBulletBackend`` for ``isinstance``):
    the keep-out zones' solids (:class:`daisyd.daemon.obstacles.ObstacleStore`) are built in the core's
    simulator, between two ticks."""

    def add_obstacle(self, zone: Any) -> None:
        self._client._call("backend", ("add_obstacle", (zone,), {}))

    def remove_obstacle(self, zone: Any) -> bool:
        return bool(self._client._call("backend", ("remove_obstacle", (zone,), {})))

    def clear_obstacles(self) -> None:
        self._client._call("backend", ("clear_obstacles", (), {}))


class _Control:
    """The core's ControlLoop, seen from the daemon (:class:`daisyd.daemon.loop.LoopControl`)."""

    def __init__(self, client: CoreClient):
        self._client = client

    @property
    def ticks(self) -> int:
        tel = self._client.latest
        return tel.tick + 1 if tel is not None else 0

    @property
    def active_name(self) -> str:
        tel = self._client.latest
        return tel.primitive if tel is not None else "idle"

    def hold_here(self) -> None:
        self._client._call("hold_here", ())


class CoreClient:
    """Attaches to the control core at ``config.data_dir`` (starting it if none runs there) and drives it.

    ``authkey``: the connection's key (the daemon's token). ``events``: where the core's events go.
    """

    def __init__(self, config: Any, events: EventSink | None, authkey: bytes):
        self.config = config
        self.events = events
        self.address = address(config.data_dir)
        self.realtime_priority = int(config.realtime_priority)
        self.fault_listeners: list[Callable[[str], None]] = []
        self.cycle_listeners: list[Callable[[CycleRecord], None]] = []
        self.tick_listeners: list[Callable[[Telemetry], None]] = []
        self.latest: Telemetry | None = None
        self.stats: dict[str, float] = {"ticks": 0, "mean_period_ms": 0.0, "p50_error_ms": 0.0,
                                        "p99_error_ms": 0.0, "max_error_ms": 0.0}
        self.estopped = False
        self.scheduling = "not started"
        self.error_histogram = np.zeros(HIST_BINS + 1, dtype=np.int64)
        self.max_error_ms = 0.0
        self.stalls: collections.deque[dict[str, Any]] = collections.deque(maxlen=STALLS_KEPT)
        self.control = _Control(self)
        #: Stands the core made on its own, as it reported them.
        self.held_reports: list[HeldReport] = []
        self.consecutive_failures = 0
        self.last_error: str | None = None
        self._scheduler: Scheduler | None = None
        self._generation = 0
        self._pump_lock = threading.Lock()
        self._seq = itertools.count(1)
        self._queued: int | None = None
        #: The AheadScheduler's request queued (its generation, itself), and one the core dropped, to offer again.
        self._queued_request: tuple[int, CycleRequest] | None = None
        self._retry: tuple[int, CycleRequest] | None = None
        self._core_active = False
        self._pending_last: CycleRecord | None = None
        self._records: collections.OrderedDict[int, CycleRecord] = collections.OrderedDict()
        self._enabled = False
        self._calls: dict[int, concurrent.futures.Future[Any]] = {}
        self._call_ids = itertools.count(1)
        self._send_lock = threading.Lock()
        self._stopped = threading.Event()
        self._closed = False
        self._gone: str | None = None
        self._first_tick = threading.Event()
        self._last_tick = 0.0
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="daisyd-core-calls")
        self.process: subprocess.Popen[bytes] | None = None
        try:
            self._conn, info = self._attach(authkey)
        except BaseException:
            if self.process is not None:  # a core started for this daemon, which could not attach to it
                self.process.terminate()
                self.process.wait(30.0)
            raise
        self.core_pid = int(info["pid"])
        self.rate_hz = float(info["rate_hz"])
        self.scheduling = f"core process {self.core_pid}: {info['scheduling']}"
        self._enabled = bool(info["enabled"])
        self.estopped = bool(info["estopped"])
        self._take_stats(info["stats"])
        backend_info = info["backend"]
        if backend_info["type"] == "PyBulletBackend":
            _register_as_simulator()
            self.backend: Backend = SimCoreBackend(self, backend_info)
        else:
            self.backend = CoreBackend(self, backend_info)
        self._receiver = threading.Thread(target=self._receive, name="daisyd-core-receiver", daemon=True)
        self._receiver.start()
        self._heart = threading.Thread(target=self._heartbeat, name="daisyd-core-heartbeat", daemon=True)
        self._heart.start()

    # -- attaching ------------------------------------------------------------------------------------
    def _attach(self, authkey: bytes) -> tuple[Connection, dict[str, Any]]:
        try:
            conn = Client(self.address, family="AF_UNIX", authkey=authkey)
        except (FileNotFoundError, ConnectionRefusedError):
            conn = self._start_core(authkey)
        conn.send(("hello", backend_settings(self.config), self.config))
        if not conn.poll(START_TIMEOUT_S):
            conn.close()
            raise RuntimeError(f"the control core at {self.address} did not answer within {START_TIMEOUT_S:g} s")
        answer = conn.recv()
        if answer[0] != "welcome":
            conn.close()
            raise RuntimeError(f"the control core refused this daemon: {answer[1]}")
        return conn, answer[1]

    def _start_core(self, authkey: bytes) -> Connection:
        log = open(Path(self.config.data_dir) / "core.log", "ab")  # noqa: SIM115 - the child keeps it
        try:
            # A session of its own: a Ctrl-C meant for the daemon, or its process group's end, is not the core's.
            self.process = subprocess.Popen(
                [sys.executable, "-m", "daisyd.core", self.address, str(self.realtime_priority)],
                stdin=subprocess.PIPE, stdout=log, stderr=log, start_new_session=True, close_fds=True)
        finally:
            log.close()
        assert self.process.stdin is not None
        self.process.stdin.write(authkey)
        self.process.stdin.close()
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                return Client(self.address, family="AF_UNIX", authkey=authkey)
            except (FileNotFoundError, ConnectionRefusedError):
                if self.process.poll() is not None:
                    raise RuntimeError(f"the control core exited ({self.process.returncode}) before listening: see "
                                       f"{Path(self.config.data_dir) / 'core.log'}") from None
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the control core did not listen within {START_TIMEOUT_S:g} s") from None
                time.sleep(0.05)

    # -- sending --------------------------------------------------------------------------------------
    def _send(self, message: tuple[Any, ...]) -> None:
        if self._gone is not None:
            raise CoreGone(self._gone)
        try:
            with self._send_lock:
                self._conn.send(message)
        except (OSError, ValueError) as e:
            raise CoreGone(f"the control core cannot be reached: {e}") from e

    def _call(self, name: str, args: tuple[Any, ...], timeout: float = CALL_TIMEOUT_S) -> Any:
        if threading.current_thread() is self._receiver:
            raise RuntimeError(f"{name} from a loop listener would wait for itself")
        call_id = next(self._call_ids)
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        self._calls[call_id] = future
        try:
            self._send(("call", call_id, name, args))
            return future.result(timeout=timeout)
        except concurrent.futures.TimeoutError:
            raise CoreGone(f"the control core did not answer {name} within {timeout:g} s") from None
        finally:
            self._calls.pop(call_id, None)

    def _heartbeat(self) -> None:
        if self.realtime_priority > 0:
            set_thread_scheduling(HEARTBEAT_PRIORITY)
        while not self._closed and self._gone is None:
            with contextlib.suppress(CoreGone):
                self._send(("hb",))
            time.sleep(HEARTBEAT_S)

    # -- receiving ------------------------------------------------------------------------------------
    def _receive(self) -> None:
        while True:
            try:
                message = self._conn.recv()
            except (EOFError, OSError) as e:
                self._lost(f"the control core's connection closed ({type(e).__name__})")
                return
            except Exception as e:  # noqa: BLE001 - a message that cannot be read ends the connection
                self._lost(f"a message from the control core could not be read ({type(e).__name__}: {e})")
                return
            try:
                self._dispatch(message)
            except Exception as e:  # noqa: BLE001 - a failing listener stops the motors, as on the loop
                self._listener_failed(e)

    def _dispatch(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "tick":
            _, tel, seq, blob = message
            if blob is not None:
                tel = dataclasses.replace(tel, sample=pickle.loads(blob))  # the learning sample it took
            self.latest = tel
            self._enabled = tel.enabled
            self._last_tick = time.perf_counter()
            self._first_tick.set()
            self._core_active = seq is not None
            if seq is not None and seq == self._queued:
                self._queued = None
                self._queued_request = None
            for listener in list(self.tick_listeners):
                listener(tel)
            if not self._core_active or self._queued is None:
                # Standing: the scheduler is asked each tick, as on the in-process loop. Playing the cycle
                # last queued: an AheadScheduler is asked for the next one now.
                self._pump()
        elif kind == "cycle":
            _, record_id, shell, blobs = message
            record = dataclasses.replace(shell, samples=[pickle.loads(b) for b in blobs])
            self._records[record_id] = record
            while len(self._records) > 8:
                self._records.popitem(last=False)
            self._core_active = False
            for cycle_listener in list(self.cycle_listeners):
                cycle_listener(record)
            self._pending_last = record
            self._pump()
        elif kind == "reply":
            _, call_id, ok, value, state = message
            if state:
                self._enabled = bool(state["enabled"])
                self.estopped = bool(state["estopped"])
            future = self._calls.get(call_id)
            if future is not None and not future.done():
                if ok:
                    future.set_result(value)
                else:
                    future.set_exception(value)
        elif kind == "dropped":
            with self._pump_lock:
                if message[1] == self._queued:
                    self._queued = None
                    # An AheadScheduler's cycle queued ahead and dropped by the core (a stand, a stop) was
                    # handed out all the same: it is offered again at the next ask, under the same scheduler.
                    if self._queued_request is not None and self._queued_request[0] == self._generation:
                        self._retry = self._queued_request
                    self._queued_request = None
        elif kind == "stats":
            self._take_stats(message[1])
        elif kind == "event":
            _, event_kind, text, level, data = message
            if self.events is not None:
                self.events.post(event_kind, text, level=level, **data)
        elif kind == "fault":
            # The core's loop stopped the motors (a failed tick, or the robot disabled itself).
            for fault_listener in list(self.fault_listeners):
                fault_listener(message[1])
        elif kind == "hw_event":
            hub = getattr(self.backend, "events", None)
            if isinstance(hub, _Hub):
                from daisyd.drivers.safety import SafetyEvent

                hub.publish(SafetyEvent(time.time(), *message[1:]))
        elif kind == "held":
            report: HeldReport = message[1]
            self.held_reports.append(report)
            if self.events is not None:
                self.events.post("core_held", report.message(), level="warning", reason=report.reason,
                                 at=report.at, held_at=report.held_at, z_at_stop=_finite(report.z_at_stop),
                                 z_min=_finite(report.z_min), silent_s=report.silent_s)

    def _take_stats(self, s: dict[str, Any]) -> None:
        self.stats = s["stats"]
        self.error_histogram = s["histogram"]
        self.max_error_ms = float(s["max_error_ms"])
        self.stalls = collections.deque(s["stalls"], maxlen=STALLS_KEPT)
        self.estopped = bool(s["estopped"])
        # The core's own view of its ticks' success (its tick age is seen here, from the telemetry).
        self.consecutive_failures = int(s["consecutive_failures"])
        self.last_error = s["last_error"]
        self.scheduling = f"core process {getattr(self, 'core_pid', '?')}: {s['scheduling']}"

    def _pump(self) -> None:
        """Ask the scheduler for the next cycle and queue it in the core (receiver thread): between cycles,
        or, for an :class:`~daisyd.control.AheadScheduler`, while the cycle queued before it plays."""
        with self._pump_lock:
            scheduler = self._scheduler
            if self._queued is not None or not self._enabled or self._gone is not None or scheduler is None:
                return
            ahead = scheduler if isinstance(scheduler, AheadScheduler) else None
            if self._core_active and not (ahead is not None and ahead.asks_ahead()):
                return
            retry, self._retry = self._retry, None
            if retry is not None and retry[0] == self._generation and ahead is not None and ahead.keeps(retry[1]):
                request: CycleRequest | None = retry[1]
            else:
                last, self._pending_last = self._pending_last, None
                request = scheduler(last)
            if request is None:
                return
            seq = next(self._seq)
            self._queued = seq
            if ahead is not None:
                self._queued_request = (self._generation, request)
            with contextlib.suppress(CoreGone):
                self._send(("queue", self._generation, seq, request))

    def _listener_failed(self, error: BaseException) -> None:
        # As the loop does when a tick fails: the motors are stopped and the fault listeners told.
        self.last_error = f"{type(error).__name__}: {error}"
        with contextlib.suppress(CoreGone):
            self._send(("fault", f"the daemon's side of the loop failed: {self.last_error}"))
        if self.events is not None:
            self.events.post("loop_fault", f"control tick failed, motors stopped: {self.last_error}", level="error")
        for listener in list(self.fault_listeners):
            listener(self.last_error)

    def _lost(self, reason: str) -> None:
        if self._gone is None:
            self._gone = reason
        for future in list(self._calls.values()):
            if not future.done():
                future.set_exception(CoreGone(reason))
        if not self._closed:
            if self.events is not None:
                self.events.post("loop_fault", f"{reason}: the robot is not controlled by this daemon", level="error")
            for listener in list(self.fault_listeners):
                listener(reason)

    # -- the scheduler --------------------------------------------------------------------------------
    @property
    def scheduler(self) -> Scheduler | None:
        return self._scheduler

    @scheduler.setter
    def scheduler(self, scheduler: Scheduler | None) -> None:
        with self._pump_lock:
            if scheduler is self._scheduler:
                return
            self._scheduler = scheduler
            # A cycle the old scheduler queued is not played, and the record of one it played is not
            # handed to the new one (as on the in-process loop, which hands it to no one).
            self._generation += 1
            self._pending_last = None
            with contextlib.suppress(CoreGone):
                self._send(("generation", self._generation))

    # -- lifecycle ------------------------------------------------------------------------------------
    def start(self, timeout_s: float = 5.0) -> None:
        """Wait for the core's first tick."""
        # The receiver thread answers a cycle's end: it must get the interpreter lock back quickly.
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        if not self._first_tick.wait(timeout_s):
            raise RuntimeError(f"the control core did not tick within {timeout_s} s")

    def stop_motors(self, reason: str) -> None:
        """Cut the active cycle short and disable the backend (in the core). Safe from any thread."""
        try:
            self._call("stop_motors", (reason,), timeout=2.0)
        except CoreGone as e:
            print(f"daisyd: motors not stopped through the core ({reason}): {e}", file=sys.stderr, flush=True)

    def stop(self) -> None:
        """Stop the motors; the core keeps running until :meth:`close` (``backend.close()``)."""
        self.stop_motors("loop stopping")
        self._stopped.set()

    def close(self) -> None:
        """Stop the core (motors, loop, backend) and wait for its process to end."""
        if self._closed:
            return
        with contextlib.suppress(CoreGone):
            self._call("shutdown", (), timeout=30.0)
        self._closed = True
        with contextlib.suppress(OSError):
            self._conn.close()
        self._executor.shutdown(wait=False)
        if self.process is not None:
            try:
                self.process.wait(30.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
        else:
            deadline = time.monotonic() + 30.0
            while _alive(self.core_pid) and time.monotonic() < deadline:
                time.sleep(0.05)

    # -- commands (any thread but the receiver) ------------------------------------------------------
    def enable(self) -> None:
        self._call("enable", ())

    def disable(self) -> None:
        self.stop_motors("disable requested")

    def estop(self, source: str = "api") -> None:
        """Latch the e-stop and stop the motors (in the core). Always succeeds; idempotent."""
        self.estopped = True
        try:
            self._call("estop", (source,), timeout=2.0)
        except CoreGone as e:
            print(f"daisyd: e-stop not delivered to the core: {e}", file=sys.stderr, flush=True)

    def reset_estop(self) -> None:
        self._call("reset_estop", ())

    def start_cycle(self, request: CycleRequest) -> None:
        self._call("start_cycle", (request, next(self._seq)))

    def abort_cycle(self) -> CycleRecord | None:
        record_id = self._call("abort_cycle", ())
        return self._records.get(record_id) if record_id is not None else None

    def add_listeners(self, tick: Callable[[Telemetry], None] | None = None,
                      cycle: Callable[[CycleRecord], None] | None = None) -> None:
        """Add listeners (run on the receiver thread, in the loop's order; they must be quick)."""
        if tick is not None:
            self.tick_listeners.append(tick)
        if cycle is not None:
            self.cycle_listeners.append(cycle)

    def remove_listeners(self, tick: Callable[[Telemetry], None] | None = None,
                         cycle: Callable[[CycleRecord], None] | None = None) -> None:
        if tick is not None and tick in self.tick_listeners:
            self.tick_listeners.remove(tick)
        if cycle is not None and cycle in self.cycle_listeners:
            self.cycle_listeners.remove(cycle)

    def call_on_loop(self, fn: Callable[[], T]) -> concurrent.futures.Future[T]:
        """Run ``fn`` on the daemon's side, one call at a time; what it asks of :attr:`backend` the core
        does between two ticks."""
        return self._executor.submit(fn)

    # -- state ---------------------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def running(self) -> bool:
        return self._gone is None and not self._closed and not self._stopped.is_set()

    def health(self) -> LoopHealth:
        down = self._gone if self._gone is not None else "" if self.running else "the loop is stopped"
        return LoopHealth.judge(self.control.ticks, self._last_tick, self.rate_hz, down,
                                self.consecutive_failures, self.last_error, silent="no tick from the control core")

    def latest_state(self) -> RobotState | None:
        tel = self.latest
        return tel.state if tel is not None else None


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


__all__ = ["CoreBackend", "CoreClient", "CoreGone", "SimCoreBackend"]
