"""The control loop's own thread: :class:`daisyd.control.ControlLoop` ticked at a fixed rate.

:class:`LoopRunner` owns the backend. Only its thread ticks the loop; commands from the API (enable,
disable, e-stop) and work that must touch the backend (a simulator reset) take the runner's lock, which
the thread holds for one tick at a time, so a command waits at most one tick and never races a tick.
Everything the loop thread does per tick is quick: the scheduler (a job's, see :mod:`.jobs`) hands out
ready-made cycle requests, listeners only store references or enqueue, events go to a queue.

The interpreter's thread switch interval is lowered (see :meth:`LoopRunner.start`) so that the loop's
thread gets the GIL back within half a millisecond of its deadline, whatever the API thread is doing,
and the loop's thread asks for ``SCHED_FIFO`` real-time scheduling (``realtime_priority``; needs root,
CAP_SYS_NICE or an RTPRIO limit, as the systemd unit grants): on a loaded machine it is what keeps the
period error under a millisecond. Without the permission the loop runs at normal priority and says so.
Real-time priority for the loop's thread alone is not enough: a thread holding the GIL and preempted by
another process would hold the loop up all the same. So ``daisyd serve`` puts the API's threads under
``SCHED_FIFO`` too, a few levels lower (:data:`API_PRIORITY_BELOW`), and the heavy job workers (SAC
updates, fits) at the lowest real-time priority (:func:`set_thread_scheduling`). Measured with
``daisyd bench ws`` and a training run on this 2-core machine under a load average of ~10: workers at
normal priority gave a p99 period error of 5.5 ms during training, at priority 1 0.85 ms. The price: a SAC
update keeps one core busy (the kernel's real-time throttling leaves others 5 % of it).
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import gc
import math
import os
import queue
import re
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from daisyd.backend import Backend, BackendInactive
from daisyd.clock import Pacer
from daisyd.control import ControlLoop, CycleRecord, CycleRequest, Scheduler, Telemetry
from daisyd.safety import Gains
from daisyd.types import RobotState

T = TypeVar("T")

#: GIL switch interval (s) while the daemon runs; Python's default is 5 ms, longer than a 200 Hz period.
SWITCH_INTERVAL_S = 0.0005
#: Statistics are recomputed every this many seconds, on the loop thread (cheap, keeps them consistent).
STATS_EVERY_S = 0.25
#: The API's threads run this many real-time priority levels below the loop's thread.
API_PRIORITY_BELOW = 5
#: Lifetime histogram of period errors: bin width (ms) and number of bins (the last one holds the rest).
HIST_BIN_MS = 0.05
HIST_BINS = 1000
#: The loop counts as stalled when no tick completed for this long (s), or 20 periods if longer.
STALL_S = 0.1
#: Ticks whose period error exceeds this (ms) are kept in :attr:`LoopRunner.stalls` (the last STALLS_KEPT):
#: when, by how much, what was playing, and how long the tick before took inside the loop's own work
#: (a long one there means something the tick called waited, and calls_before_ms how much of it went
#: to work handed to the loop by call_on_loop; a short one, that the thread was not running: the GIL,
#: or the CPU), and cpu_wait_ms, how long of the late period the thread was ready but waiting for a
#: CPU (the kernel's schedstat: other work at the loop's priority or above; null where unknown); the
#: rest of a late period with neither it waited for the interpreter lock, a page, or a stolen CPU.
STALL_RECORD_MS = 2.0
STALLS_KEPT = 100


def freeze_heap() -> None:
    """Collect the garbage, then move every object alive now out of the cyclic collector's reach
    (:func:`gc.freeze`), once a process has imported and built what it runs with.

    A full collection traverses every tracked object, holding the interpreter lock: measured here
    (Python 3.11), 125 ms in the control core's process (170,000 objects: the simulator, numpy, torch) and
    190-215 ms in the daemon's (360,000: FastAPI, torch, the learning stack). The collector starts one by
    itself when enough objects have survived; in the core that was a late tick of the same length, in the
    daemon a silence of its feed and of its API. Frozen, they are no longer traversed (the same
    collection: 0.003 ms); what the process allocates afterwards is collected as before. The cost: a
    frozen object that later becomes cyclic garbage is not freed until :func:`gc.unfreeze`.
    """
    gc.collect()
    gc.freeze()


def _schedstat_fd() -> int | None:
    """The calling thread's ``/proc`` schedstat (CPU time, time spent runnable waiting for a CPU), or None."""
    try:
        return os.open(f"/proc/self/task/{threading.get_native_id()}/schedstat", os.O_RDONLY | os.O_CLOEXEC)
    except (OSError, AttributeError):
        return None


def _cpu_wait_s(fd: int | None) -> float:
    """The thread's time (s) spent runnable waiting for a CPU since it started (0 where unknown)."""
    if fd is None:
        return 0.0
    try:
        return int(os.pread(fd, 100, 0).split()[1]) / 1e9
    except (OSError, ValueError, IndexError):
        return 0.0


def kernel_preemption() -> str:
    """The running kernel's preemption model, as far as it says: ``full``, ``rt``, ``voluntary``,
    ``none``, ``lazy``, or ``unknown``.

    A real-time thread takes a CPU from a normal one at once only where the kernel preempts ("full",
    "rt", "lazy"): with "none" or "voluntary" it waits until the other's system call, page fault or
    kernel work reaches a preemption point. This machine's kernel is booted ``preempt=none`` (its
    ``/proc/cmdline``): the control core's loop thread, at SCHED_FIFO above everything else of daisyd,
    still waited 3-7 ms for a CPU at times under load (the stalls' ``cpu_wait_ms``)."""
    try:
        active = re.search(r"\((\w+)\)", Path("/sys/kernel/debug/sched/preempt").read_text())
        if active:
            return active.group(1)
    except OSError:
        pass
    version = os.uname().version
    if "PREEMPT_RT" in version:
        return "rt"
    if "PREEMPT_DYNAMIC" in version:
        try:
            chosen = re.search(r"(?:^|\s)preempt=(\w+)", Path("/proc/cmdline").read_text())
        except OSError:
            chosen = None
        return chosen.group(1) if chosen else "unknown"
    return "full" if "PREEMPT" in version.split() else "unknown"


def set_thread_scheduling(priority: int) -> str:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (1-99), or back to normal scheduling (0).

    Threads a thread starts inherit its policy. Returns a description; raises nothing (without the
    permission the thread stays as it was and the description says why).
    """
    try:
        if priority > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            return f"fifo {priority}"
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return "normal"
    except (PermissionError, OSError, AttributeError) as e:
        return f"unchanged (scheduling refused: {e})"


class Conflict(RuntimeError):
    """A command conflicts with the robot's state or with a command in progress (HTTP 409)."""


class EventSink(Protocol):
    """Where the loop posts its events (the daemon's :class:`daisyd.daemon.db.EventLog`, or the control
    core's forwarder to the daemon)."""

    def post(self, kind: str, message: str, level: str = "info", **data: Any) -> None: ...


@dataclass(frozen=True)
class LoopHealth:
    """Whether the control loop is running as it should, and why not."""

    healthy: bool
    reason: str
    ticks: int
    last_tick_age_s: float

    @classmethod
    def judge(cls, ticks: int, last_tick: float, rate_hz: float, down: str, failures: int, last_error: str | None,
              silent: str = "no tick") -> LoopHealth:
        """Health from the loop's last tick (``time.perf_counter`` then, 0 before the first): ``down``,
        why it is not running ("" if it is); stalled when ``silent`` for longer than STALL_S or 20
        periods; unhealthy while ticks fail (``failures`` in a row, the last ``last_error``)."""
        age = time.perf_counter() - last_tick if last_tick else math.inf
        if down:
            return cls(False, down, ticks, age)
        if age > max(STALL_S, 20.0 / rate_hz):
            return cls(False, f"{silent} for {age:.3f} s", ticks, age)
        if failures:
            return cls(False, f"ticks failing: {last_error}", ticks, age)
        return cls(True, "ok", ticks, age)


class LoopRunner:
    """Ticks ``backend`` through a :class:`ControlLoop` at ``rate_hz`` on a dedicated thread.

    ``scheduler`` (set by the job manager) is asked for the next cycle whenever the loop is enabled and
    between cycles; None means hold the joints (stand). ``fault_listeners`` are called (on the loop
    thread) with a message when a tick fails; the backend is disabled first.
    """

    def __init__(self, backend: Backend, rate_hz: float, events: EventSink | None = None,
                 gains: Gains | None = None, realtime_priority: int = 0):
        if not math.isfinite(rate_hz) or rate_hz <= 0:
            raise ValueError(f"loop rate must be > 0 Hz, got {rate_hz}")
        self.backend = backend
        self.rate_hz = float(rate_hz)
        self.events = events
        self.realtime_priority = int(realtime_priority)
        #: "fifo N, kernel preemption M" once the loop's thread runs real-time, else why not.
        self.scheduling = "not started"
        self.control = ControlLoop(backend, gains, scheduler=self._schedule)
        self.pacer = Pacer(rate_hz)
        self.scheduler: Scheduler | None = None
        self.fault_listeners: list[Callable[[str], None]] = []
        self.cycle_listeners = self.control.cycle_listeners
        self.latest: Telemetry | None = None
        self.stats: dict[str, float] = self.pacer.stats()
        self.estopped = False
        #: True from an enable until a stop was asked for: an enabled-looking loop whose backend
        #: disabled itself (a hardware trip) is a fault, noticed after the tick.
        self._want_enabled = False
        self.consecutive_failures = 0
        self.last_error: str | None = None
        self._lock = threading.Lock()
        self._calls: queue.SimpleQueue[tuple[Callable[[], Any], concurrent.futures.Future[Any]]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._first_tick = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_tick = 0.0
        self._stats_every = max(1, int(round(STATS_EVERY_S * rate_hz)))
        #: Counts of |period - 1/rate| since the start, in HIST_BIN_MS bins (the last bin: that or more).
        self.error_histogram = np.zeros(HIST_BINS + 1, dtype=np.int64)
        #: The largest period error since the start (ms): the histogram's last bin only says "50 or more".
        self.max_error_ms = 0.0
        #: Recent ticks late by more than STALL_RECORD_MS: dicts of tick, wall time, error_ms,
        #: playing (the cycle's name) and work_before_ms (the tick before, inside the loop's work).
        self.stalls: collections.deque[dict[str, Any]] = collections.deque(maxlen=STALLS_KEPT)
        self._work_ms = 0.0
        self._calls_ms = 0.0
        self.control.tick_listeners.append(self._on_tick)

    # -- lifecycle -----------------------------------------------------------------------------------
    def start(self, timeout_s: float = 5.0) -> None:
        """Start the loop's thread and wait for its first tick."""
        if self._thread is not None:
            raise RuntimeError("the loop is already running")
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        self._thread = threading.Thread(target=self._run, name="daisyd-loop", daemon=True)
        self._thread.start()
        if not self._first_tick.wait(timeout_s):
            raise RuntimeError(f"the control loop did not tick within {timeout_s} s")

    def stop_motors(self, reason: str) -> None:
        """Cut the active cycle short and disable the backend (its stop: held, then let down; see
        :class:`daisyd.safety.StopSettings`). Safe from any thread."""
        self._want_enabled = False
        got = self._lock.acquire(timeout=0.5)
        try:
            if got:
                self.control.abort()
            # Without the lock (a tick stuck in the backend) the motors are still told to stop.
            self.backend.disable()
        finally:
            if got:
                self._lock.release()
        if self.events is not None:
            self.events.post("motors_stopped", f"motors stopped: {reason}", reason=reason)

    def stop(self) -> None:
        """Stop the motors, then the thread. The backend is left disabled, not closed."""
        self.stop_motors("loop stopping")
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    # -- commands (any thread) -----------------------------------------------------------------------
    def enable(self) -> None:
        with self._lock:
            if self.estopped:
                raise Conflict("the e-stop is latched: reset it before enabling")
            if self.backend.enabled:
                return
            self.backend.enable()
            self._want_enabled = self.backend.enabled
        if self.events is not None:
            self.events.post("enabled", "robot enabled")

    def disable(self) -> None:
        self.stop_motors("disable requested")

    def estop(self, source: str = "api") -> None:
        """Latch the e-stop and stop the motors. Always succeeds; idempotent."""
        self.estopped = True
        # Before the latch: a tick between the latch's stop and stop_motors would otherwise take the
        # disabled backend for a trip (a loop_fault) where the stop was asked for.
        self._want_enabled = False
        latch = getattr(self.backend, "estop", None)
        if callable(latch):
            # The hardware backend has its own latch: its keeper thread starts the stop at once.
            latch(f"e-stop ({source})")
        self.stop_motors(f"e-stop ({source})")
        if self.events is not None:
            self.events.post("estop", f"e-stop latched ({source})", level="warning", source=source)

    def reset_estop(self) -> None:
        """Release the e-stop latch. The robot stays disabled until enabled again."""
        with self._lock:
            was = self.estopped
            self.estopped = False
            release = getattr(self.backend, "reset_estop", None)
            if callable(release):
                release()
        if was and self.events is not None:
            self.events.post("estop_reset", "e-stop reset; the robot stays disabled until enabled")

    def start_cycle(self, request: CycleRequest) -> None:
        """Begin ``request`` at the next tick (the robot must be enabled)."""
        with self._lock:
            if not self.backend.enabled:
                raise Conflict("the robot is disabled: enable it first")
            self.control.start(request)

    def abort_cycle(self) -> CycleRecord | None:
        with self._lock:
            return self.control.abort()

    def add_listeners(self, tick: Callable[[Telemetry], None] | None = None,
                      cycle: Callable[[CycleRecord], None] | None = None) -> None:
        """Add loop listeners between two ticks (they run on the loop's thread and must be quick)."""
        with self._lock:
            if tick is not None:
                self.control.tick_listeners.append(tick)
            if cycle is not None:
                self.control.cycle_listeners.append(cycle)

    def remove_listeners(self, tick: Callable[[Telemetry], None] | None = None,
                         cycle: Callable[[CycleRecord], None] | None = None) -> None:
        with self._lock:
            if tick is not None and tick in self.control.tick_listeners:
                self.control.tick_listeners.remove(tick)
            if cycle is not None and cycle in self.control.cycle_listeners:
                self.control.cycle_listeners.remove(cycle)

    def call_on_loop(self, fn: Callable[[], T]) -> concurrent.futures.Future[T]:
        """Run ``fn`` on the loop's thread between two ticks (for work that touches the backend)."""
        future: concurrent.futures.Future[T] = concurrent.futures.Future()
        self._calls.put((fn, future))
        return future

    # -- state ---------------------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self.backend.enabled

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and not self._stop.is_set()

    def health(self) -> LoopHealth:
        return LoopHealth.judge(self.control.ticks, self._last_tick, self.rate_hz,
                                "" if self.running else "the loop thread is not running",
                                self.consecutive_failures, self.last_error)

    # -- the thread ----------------------------------------------------------------------------------
    def _schedule(self, last: CycleRecord | None) -> CycleRequest | None:
        scheduler = self.scheduler
        return scheduler(last) if scheduler is not None else None

    def latest_state(self) -> RobotState | None:
        """The robot's state at the last tick (None before the first)."""
        tel = self.latest
        return tel.state if tel is not None else None

    def _on_tick(self, telemetry: Telemetry) -> None:
        self.latest = telemetry

    def _run_calls(self) -> None:
        while True:
            try:
                fn, future = self._calls.get_nowait()
            except queue.Empty:
                return
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(fn())
            except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
                future.set_exception(e)

    def _fail(self, error: BaseException) -> None:
        self.consecutive_failures += 1
        self.last_error = f"{type(error).__name__}: {error}"
        self._want_enabled = False
        # The backend may be what failed: each step is tried on its own, disabling matters most.
        with contextlib.suppress(Exception):
            self.control.abort()
        with contextlib.suppress(Exception):
            self.backend.disable()
        if self.consecutive_failures == 1:
            if self.events is not None:
                self.events.post("loop_fault", f"control tick failed, motors stopped: {self.last_error}",
                                 level="error")
            for listener in list(self.fault_listeners):
                listener(self.last_error)

    def _raise_priority(self) -> None:
        if self.realtime_priority <= 0:
            self.scheduling = "normal (real-time priority off)"
            return
        # pid 0 is the calling thread only: the loop's.
        self.scheduling = set_thread_scheduling(self.realtime_priority)
        if self.scheduling.startswith("fifo"):
            self.scheduling += f", kernel preemption {kernel_preemption()}"
        elif self.events is not None:
            self.events.post("loop_priority", f"control loop at normal priority: {self.scheduling}", level="warning")

    def _backend_dropped_out(self) -> None:
        """The backend disabled itself (a hardware trip: a motor fault, a bus-off, a limit)."""
        self._want_enabled = False
        tel = self.latest
        faults = list(tel.state.faults) if tel is not None else []
        with contextlib.suppress(Exception):
            self.control.abort()
        message = "the robot disabled itself" + (f" (faults: {', '.join(faults)})" if faults else "")
        if self.events is not None:
            self.events.post("loop_fault", f"{message}; motors stopped, enable to go on", level="error",
                             faults=faults)
        for listener in list(self.fault_listeners):
            listener(message)

    def _run(self) -> None:
        self._raise_priority()
        n = 0
        schedstat = _schedstat_fd()
        cpu_wait = _cpu_wait_s(schedstat)
        try:
            while not self._stop.is_set():
                woke = self.pacer.wait()
                waited, cpu_wait = cpu_wait, _cpu_wait_s(schedstat)
                n += 1
                self._tick_once(woke, (cpu_wait - waited) * 1e3 if schedstat is not None else None, n)
        finally:
            if schedstat is not None:
                os.close(schedstat)

    def _tick_once(self, woke: float, cpu_wait_ms: float | None, n: int) -> None:
        """One tick: its timing recorded, the calls handed to the loop, the loop's tick, the statistics."""
        if self.pacer.periods:
            err_ms = abs(self.pacer.periods[-1] - self.pacer.period) * 1e3
            self.error_histogram[min(int(err_ms / HIST_BIN_MS), HIST_BINS)] += 1
            self.max_error_ms = max(self.max_error_ms, err_ms)
            if err_ms > STALL_RECORD_MS:
                self.stalls.append({"tick": self.control.ticks, "time": time.time(), "error_ms": round(err_ms, 3),
                                    "playing": self.control.active_name,
                                    "work_before_ms": round(self._work_ms, 3),
                                    "calls_before_ms": round(self._calls_ms, 3),
                                    "cpu_wait_ms": round(cpu_wait_ms, 3) if cpu_wait_ms is not None else None})
        with self._lock:
            self._run_calls()
            calls_done = time.perf_counter()
            try:
                self.control.tick()
            except BackendInactive:
                # An e-stop latched by another thread between this tick's enabled check and its write
                # is no fault: the motors are being stopped as asked.
                if not self.estopped:
                    self._fail(sys.exc_info()[1])  # type: ignore[arg-type]
            except Exception as e:  # noqa: BLE001 - any failure stops the motors, the loop carries on
                self._fail(e)
            else:
                if self.consecutive_failures and self.events is not None:
                    self.events.post("loop_recovered", "control ticks succeed again")
                self.consecutive_failures = 0
                self._last_tick = time.perf_counter()
            if self._want_enabled and not self.backend.enabled:
                self._backend_dropped_out()
        self._work_ms = (time.perf_counter() - woke) * 1e3
        self._calls_ms = (calls_done - woke) * 1e3
        if n % self._stats_every == 0:
            self.stats = self.pacer.stats()
        self._first_tick.set()


class LoopControl(Protocol):
    """The parts of :class:`daisyd.control.ControlLoop` the daemon reads or asks for."""

    @property
    def ticks(self) -> int: ...

    @property
    def active_name(self) -> str: ...

    def hold_here(self) -> None: ...


class Runner(Protocol):
    """What the daemon (its jobs, API and telemetry) sees of the control loop: :class:`LoopRunner` on a
    thread of the daemon's process, or :class:`daisyd.core.CoreClient` for the control core in a process
    of its own (``[daemon] control_process``)."""

    backend: Backend
    rate_hz: float
    scheduler: Scheduler | None
    fault_listeners: list[Callable[[str], None]]
    latest: Telemetry | None
    stats: dict[str, float]
    estopped: bool
    scheduling: str
    error_histogram: np.ndarray
    max_error_ms: float
    stalls: collections.deque[dict[str, Any]]

    @property
    def control(self) -> LoopControl: ...

    @property
    def enabled(self) -> bool: ...

    @property
    def running(self) -> bool: ...

    def start(self, timeout_s: float = 5.0) -> None: ...

    def stop_motors(self, reason: str) -> None: ...

    def stop(self) -> None: ...

    def enable(self) -> None: ...

    def disable(self) -> None: ...

    def estop(self, source: str = "api") -> None: ...

    def reset_estop(self) -> None: ...

    def start_cycle(self, request: CycleRequest) -> None: ...

    def abort_cycle(self) -> CycleRecord | None: ...

    def add_listeners(self, tick: Callable[[Telemetry], None] | None = None,
                      cycle: Callable[[CycleRecord], None] | None = None) -> None: ...

    def remove_listeners(self, tick: Callable[[Telemetry], None] | None = None,
                         cycle: Callable[[CycleRecord], None] | None = None) -> None: ...

    def call_on_loop(self, fn: Callable[[], T]) -> concurrent.futures.Future[T]: ...

    def health(self) -> LoopHealth: ...

    def latest_state(self) -> RobotState | None: ...
