"""The WebSocket telemetry stream (``/ws``) and the camera view."""

from __future__ import annotations

import asyncio
import contextlib

from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect
from fastapi.responses import Response

from daisyd.daemon.auth import bearer_of, token_matches
from daisyd.daemon.deps import DaemonDep
from daisyd.daemon.telemetry import hello_message

router = APIRouter(tags=["telemetry"])


@router.websocket("/ws")
async def telemetry(websocket: WebSocket) -> None:
    """Telemetry frames at the configured rate and events as they happen. The token is checked at the
    handshake (``Authorization: Bearer`` or ``?token=``); a wrong one is refused before the upgrade."""
    daemon = websocket.app.state.daemon
    presented = bearer_of(websocket.headers.get("authorization")) or websocket.query_params.get("token")
    if not token_matches(daemon.token, presented):
        await websocket.close(code=1008, reason="bearer token required")
        return
    await websocket.accept()
    await websocket.send_text(hello_message({"rate_hz": daemon.config.telemetry_hz,
                                             "backend": daemon.config.backend}))
    client = daemon.broadcaster.add(websocket)
    try:
        # Clients send nothing that matters; reading only notices when they go away.
        while not client.dropped:
            with contextlib.suppress(asyncio.TimeoutError):
                message = await asyncio.wait_for(websocket.receive(), timeout=1.0)
                if message["type"] == "websocket.disconnect":
                    break
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        await daemon.broadcaster.remove(client)


@router.get("/api/camera.jpg", tags=["telemetry"], summary="The latest camera view of the robot (JPEG)",
            response_class=Response)
def camera(daemon: DaemonDep) -> Response:
    frame = daemon.camera.frame if daemon.camera is not None else None
    if frame is None:
        raise HTTPException(503, "no camera frame yet" if daemon.camera is not None else "the camera view is off")
    return Response(content=frame, media_type="image/jpeg", headers={"Cache-Control": "no-store"})
