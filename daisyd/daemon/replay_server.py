"""The dashboard on a recording (``daisyd replay FILE.mcap --serve``): ``web/`` served as the daemon serves
it, its ``/ws`` fed from the file (:func:`daisyd.playback.messages`) at the recorded speed (or ``speed``
times it) instead of from a robot.

Each WebSocket connection plays the recording from its start (again and again with ``loop``); the page
reads ``GET /api/status`` (the map's area from the recording's extent). Nothing here moves anything or
holds anything but the file: the server takes no token, answers every command with 409, and keeps the
daemon's ``Host`` and ``Origin`` checks (:class:`daisyd.daemon.origin.OriginGuard`) so that no other site's
page reads the recording through the operator's browser.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import secrets
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fastapi import FastAPI, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from daisyd import __version__
from daisyd.daemon.origin import OriginGuard
from daisyd.daemon.telemetry import hello_message
from daisyd.playback import DEFAULT_RATE_HZ, extent, messages

#: Where the dashboard lives (the daemon's default static_dir).
WEB_DIR = Path(__file__).resolve().parents[2] / "web"


def build_app(path: Path, speed: float = 1.0, rate_hz: float = DEFAULT_RATE_HZ, loop: bool = False,
              allowed_hosts: tuple[str, ...] = (), static_dir: Path = WEB_DIR) -> FastAPI:
    """The replay server's app for the recording at ``path`` (see the module docstring). Raises
    ValueError for a file that is not a readable recording, or a speed or rate that is not > 0."""
    if not speed > 0:
        raise ValueError("the replay speed must be > 0")
    next(messages(path, rate_hz), None)  # a file that cannot be read is refused here, not per connection
    area = extent(path)
    app = FastAPI(title=f"daisyd replay of {path.name}", version=__version__, docs_url=None, redoc_url=None)
    app.add_middleware(OriginGuard, allowed_hosts=allowed_hosts)

    @app.get("/api/status")
    def status() -> dict[str, Any]:
        return {"version": __version__, "backend": "replay", "replay": {"file": path.name, "speed": speed},
                "camera": False, "area": area}

    @app.post("/api/ws/ticket")
    def ticket() -> dict[str, Any]:
        # The dashboard asks for one before it connects; the replay has no token to guard, so /ws takes any.
        return {"ticket": secrets.token_urlsafe(16), "expires_in_s": 30}

    @app.api_route("/api/{rest:path}", methods=["POST", "PUT", "PATCH", "DELETE"])
    def command(rest: str) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": f"this is a replay of {path.name}: there is no "
                                                                "robot to command"})

    @app.websocket("/ws")
    async def ws(websocket: WebSocket) -> None:
        await websocket.accept()
        await websocket.send_text(hello_message({"rate_hz": rate_hz, "backend": "replay",
                                                 "replay": {"file": path.name, "speed": speed}}))
        sender = asyncio.create_task(_play(websocket, path, speed, rate_hz, loop))
        try:
            # Reading only notices when the client goes away; after the end the page keeps the last frame
            # (a closed socket would make it connect again, and play the recording again).
            while (await websocket.receive())["type"] != "websocket.disconnect":
                pass
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender

    if static_dir.is_dir():
        app.mount("/", StaticFiles(directory=static_dir, html=True), name="dashboard")
    return app


async def _play(websocket: WebSocket, path: Path, speed: float, rate_hz: float, loop: bool) -> None:
    """Send the recording's messages, each when its offset (over ``speed``) has passed since the start.
    The file is read on a worker thread, a message at a time, so a large one never holds the server up."""
    while True:
        items: Iterator[tuple[float, dict[str, Any]]] = messages(path, rate_hz)
        began = time.monotonic()
        while True:
            item: tuple[float, dict[str, Any]] | None = await asyncio.to_thread(next, items, None)
            if item is None:
                break
            offset, message = item
            delay = began + offset / speed - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            await websocket.send_text(json.dumps(message))
        if not loop:
            return


def serve(path: Path, host: str, port: int, speed: float = 1.0, rate_hz: float = DEFAULT_RATE_HZ,
          loop: bool = False) -> None:
    """Run the replay server until interrupted."""
    import uvicorn

    app = build_app(path, speed, rate_hz, loop)
    uvicorn.run(app, host=host, port=port, log_level="warning", ws="websockets-sansio")
