"""WebSocket fan-out: every client gets its own bounded queue and its own sender task.

A frame is serialised once and offered to every client without waiting (``put_nowait``). A client whose
queue is full (it stopped reading, or reads slower than frames come) is dropped at once: its sender is
cancelled and its socket closed, so it can neither hold frames back from the other clients nor slow the
producer, which runs on the asyncio thread, never on the control loop's.

Wire format: JSON text messages with a ``type``: ``telemetry`` (see :func:`telemetry_frame`) at the
configured rate, ``event`` for each event as it is stored, ``hello`` once on connect.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from typing import Any

import numpy as np
from starlette.websockets import WebSocket

from daisyd.control import Telemetry
from daisyd.robot import JOINT_NAMES

#: WebSocket close code sent to a client dropped for not keeping up (1013: try again later).
CLOSE_TOO_SLOW = 1013


class Client:
    """One WebSocket subscriber: a bounded frame queue drained by its own task."""

    def __init__(self, websocket: WebSocket, maxsize: int):
        self.websocket = websocket
        self.queue: asyncio.Queue[str] = asyncio.Queue(maxsize=maxsize)
        self.sent = 0
        self.dropped = False
        self.task: asyncio.Task[None] | None = None

    async def pump(self) -> None:
        while True:
            text = await self.queue.get()
            await self.websocket.send_text(text)
            self.sent += 1


class Broadcaster:
    """The set of connected clients. Call everything from the asyncio thread."""

    def __init__(self, maxsize: int = 32):
        if maxsize < 1:
            raise ValueError("client queue size must be >= 1")
        self.maxsize = maxsize
        self.clients: set[Client] = set()
        self.frames = 0
        self.dropped_clients = 0
        self.connected_total = 0

    def add(self, websocket: WebSocket) -> Client:
        client = Client(websocket, self.maxsize)
        client.task = asyncio.create_task(client.pump())
        self.clients.add(client)
        self.connected_total += 1
        return client

    async def remove(self, client: Client) -> None:
        self.clients.discard(client)
        if client.task is not None:
            client.task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await client.task

    def publish(self, text: str) -> None:
        """Offer one message to every client; drop those that are full."""
        self.frames += 1
        for client in list(self.clients):
            try:
                client.queue.put_nowait(text)
            except asyncio.QueueFull:
                self._drop(client)

    def _drop(self, client: Client) -> None:
        client.dropped = True
        self.clients.discard(client)
        self.dropped_clients += 1
        if client.task is not None:
            client.task.cancel()
        asyncio.create_task(self._close(client))

    @staticmethod
    async def _close(client: Client) -> None:
        # A stuck peer may never take the close frame: give up after a second, the server aborts it later.
        with contextlib.suppress(Exception):
            await asyncio.wait_for(client.websocket.close(code=CLOSE_TOO_SLOW, reason="too slow"), 1.0)

    def stats(self) -> dict[str, int]:
        return {"clients": len(self.clients), "frames": self.frames, "dropped_clients": self.dropped_clients,
                "connected_total": self.connected_total}


def _floats(a: np.ndarray, digits: int = 4) -> list[float]:
    return [round(float(v), digits) if np.isfinite(v) else 0.0 for v in a]


def telemetry_frame(tel: Telemetry | None, extra: dict[str, Any]) -> dict[str, Any]:
    """A ``telemetry`` message: the latest tick plus ``extra`` (loop stats, job, plan...).

    ``pose``: world frame (m, rad); ``q`` / ``qd`` / ``command``: 18 joints in ``daisyd.robot`` order
    (rad, rad/s, rad/s). ``ts``: the server's wall clock (UTC epoch s) when the frame was made.
    """
    frame: dict[str, Any] = {"type": "telemetry", "ts": time.time()}
    if tel is not None:
        s = tel.state
        p = s.pose
        frame.update({
            "tick": tel.tick, "t": round(s.t, 4),
            "pose": {k: round(float(v), 4) for k, v in zip(("x", "y", "z", "roll", "pitch", "yaw"), p.as_array(),
                                                            strict=True)},
            "pose_valid": s.pose_valid, "q": _floats(s.q), "qd": _floats(s.qd), "command": _floats(tel.command),
            "primitive": tel.primitive, "phase": round(tel.phase, 4), "enabled": tel.enabled,
            "faults": list(s.faults),
        })
    frame.update(extra)
    return frame


def hello_message(extra: dict[str, Any]) -> str:
    return json.dumps({"type": "hello", "joints": list(JOINT_NAMES), **extra})
