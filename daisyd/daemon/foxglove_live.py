"""The Foxglove WebSocket server beside the API (``daisyd serve --foxglove-port PORT``).

The Foxglove SDK's server (foxglove-sdk, its own threads in Rust) serves the recorder's topics
(:mod:`daisyd.recording`) from the recording process, on a loopback port the system picks
(:meth:`daisyd.recording.Recorder.add_live`). The SDK's server
has no authentication, so what listens on ``PORT`` is a gate: it reads each connection's HTTP upgrade
request, checks it with the rules of ``/ws`` (``Authorization: Bearer TOKEN``, or ``?ticket=`` from ``POST
/api/ws/ticket``; wrong tokens count towards the same per-client limit) and answers a refused one ``403``;
an accepted one is relayed byte for byte to the SDK's server. Foxglove connects to
``ws://HOST:PORT/?ticket=TICKET``. The gate runs an asyncio loop on a thread of its own: nothing of it is
on the control loop's thread or in the API's event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qs, urlsplit

#: ``check(client address, Authorization header, ticket)`` -> why it is refused, or None.
Check = Callable[[str, str | None, str | None], str | None]
#: The longest upgrade request the gate reads (bytes), and how long it waits for it (s).
MAX_HEAD = 16384
HEAD_TIMEOUT_S = 10.0


class FoxgloveLive:
    """The gate on ``host:port`` in front of the SDK's server on loopback port ``inner_port`` (see the module
    docstring)."""

    def __init__(self, host: str, port: int, check: Check, inner_port: int):
        self.check = check
        self.inner_port = inner_port
        self.refused = 0
        self.relayed = 0
        self._loop = asyncio.new_event_loop()
        started: list[Any] = []
        ready = threading.Event()

        def run() -> None:
            asyncio.set_event_loop(self._loop)
            try:
                started.append(self._loop.run_until_complete(
                    asyncio.start_server(self._handle, host, port, limit=MAX_HEAD)))
            except OSError as e:
                started.append(e)
            ready.set()
            if isinstance(started[0], OSError):
                return
            self._loop.run_forever()

        self._thread = threading.Thread(target=run, name="daisyd-foxglove-gate", daemon=True)
        self._thread.start()
        ready.wait(10.0)
        if not started or isinstance(started[0], OSError):
            why = started[0].strerror if started else "the gate did not start"
            raise ValueError(f"cannot serve Foxglove on {host}:{port}: {why}")
        self._gate: asyncio.Server = started[0]
        self.port = int(self._gate.sockets[0].getsockname()[1])

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        client = str(peer[0]) if peer else "unknown"
        try:
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT_S)
            except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError, ConnectionError):
                return
            lines = head.decode("latin-1").split("\r\n")
            parts = lines[0].split(" ")
            headers: dict[str, str] = {}
            for line in lines[1:]:
                key, sep, value = line.partition(":")
                if sep:
                    headers[key.strip().lower()] = value.strip()
            ticket: str | None = None
            if len(parts) == 3:
                tickets = parse_qs(urlsplit(parts[1]).query).get("ticket")
                ticket = tickets[0] if tickets else None
            why = "not a WebSocket upgrade" if len(parts) != 3 or headers.get("upgrade", "").lower() != "websocket" \
                else self.check(client, headers.get("authorization"), ticket)
            if why is not None:
                self.refused += 1
                body = why.encode()
                writer.write(b"HTTP/1.1 403 Forbidden\r\nContent-Type: text/plain\r\nConnection: close\r\n"
                             b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body)
                with contextlib.suppress(ConnectionError):
                    await writer.drain()
                return
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.inner_port)
            self.relayed += 1
            up_writer.write(head)
            await asyncio.gather(_pipe(reader, up_writer), _pipe(up_reader, writer))
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    def close(self) -> None:
        async def stop() -> None:
            self._gate.close()
            for task in asyncio.all_tasks():
                if task is not asyncio.current_task():
                    task.cancel()

        if self._loop.is_running():
            with contextlib.suppress(Exception):
                asyncio.run_coroutine_threadsafe(stop(), self._loop).result(5.0)
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(5.0)


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while True:
            data = await reader.read(65536)
            if not data:
                break
            writer.write(data)
            await writer.drain()
    except (ConnectionError, asyncio.CancelledError):
        pass
    finally:
        with contextlib.suppress(Exception):
            writer.close()
