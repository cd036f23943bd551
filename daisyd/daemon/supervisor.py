"""Background tasks of the asyncio side, supervised: none dies unnoticed.

The telemetry broadcast and the camera view run as asyncio tasks beside the API. A task that ends
(by an exception, or by returning: these tasks are meant to run until the server stops) is
reported as an event (``task_failed``, with the error) and started again after ``restart_delay_s``;
while it is down, and for good once it has failed ``max_restarts`` times within ``window_s``, the
daemon's health is 503 with the task and its error as the reason (``/api/health``), so a watchdog
or an operator sees that the dashboard's picture has stopped even though the control loop runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

from daisyd.daemon.db import EventLog

#: Restarts of one task allowed within WINDOW_S before it is left down (health stays 503).
MAX_RESTARTS = 3
WINDOW_S = 60.0
RESTART_DELAY_S = 1.0


@dataclass
class TaskState:
    """One supervised task: whether it runs, how often it failed, and the last error."""

    name: str
    factory: Callable[[], Awaitable[None]]
    task: asyncio.Task[None] | None = None
    running: bool = False
    given_up: bool = False
    failures: list[float] = field(default_factory=list)
    last_error: str = ""


class TaskSupervisor:
    """Starts named coroutine factories as tasks and restarts each one that ends."""

    def __init__(self, events: EventLog | None = None, *, max_restarts: int = MAX_RESTARTS,
                 window_s: float = WINDOW_S, restart_delay_s: float = RESTART_DELAY_S):
        self.events = events
        self.max_restarts = max_restarts
        self.window_s = window_s
        self.restart_delay_s = restart_delay_s
        self.tasks: dict[str, TaskState] = {}
        self._stopping = False

    def start(self, name: str, factory: Callable[[], Awaitable[None]]) -> None:
        """Run ``factory()`` as task ``name`` (call from the event loop)."""
        if name in self.tasks:
            raise ValueError(f"a task named {name!r} is already supervised")
        state = TaskState(name, factory)
        self.tasks[name] = state
        self._launch(state)

    def _launch(self, state: TaskState) -> None:
        state.task = asyncio.get_running_loop().create_task(self._run(state), name=f"supervised-{state.name}")
        state.running = True

    async def _run(self, state: TaskState) -> None:
        try:
            await state.factory()
            error = "ended on its own"
        except asyncio.CancelledError:
            raise
        except Exception as e:  # noqa: BLE001 - reported, and the task is started again
            error = f"{type(e).__name__}: {e}"
        state.running = False
        if self._stopping:
            return
        now = time.monotonic()
        state.failures = [t for t in state.failures if now - t < self.window_s] + [now]
        state.last_error = error
        state.given_up = len(state.failures) > self.max_restarts
        if self.events is not None:
            then = (f"left down after {len(state.failures)} failures in {self.window_s:.0f} s" if state.given_up
                    else f"restarting in {self.restart_delay_s:.0f} s")
            self.events.post("task_failed", f"background task {state.name} failed ({error}); {then}",
                             level="error", task=state.name, error=error, given_up=state.given_up)
        if state.given_up:
            return
        await asyncio.sleep(self.restart_delay_s)
        if not self._stopping:
            self._launch(state)

    def health(self) -> tuple[bool, str]:
        """(True, "ok") while every task runs, else (False, which one is down and why)."""
        down = [s for s in self.tasks.values() if not s.running]
        if not down:
            return True, "ok"
        return False, "; ".join(f"background task {s.name} " + ("failed for good" if s.given_up else "is down")
                                + f": {s.last_error}" for s in down)

    def status(self) -> list[dict[str, object]]:
        return [{"name": s.name, "running": s.running, "given_up": s.given_up, "failures": len(s.failures),
                 "last_error": s.last_error or None} for s in self.tasks.values()]

    async def stop(self) -> None:
        """Cancel every task and wait for them."""
        self._stopping = True
        tasks = [s.task for s in self.tasks.values() if s.task is not None]
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
