"""The WebSocket telemetry stream (``/ws``), its tickets, and the camera view."""

from __future__ import annotations

import asyncio
import contextlib

from fastapi import APIRouter, HTTPException, WebSocket, WebSocketDisconnect
from fastapi.responses import Response

from daisyd.daemon.auth import handshake_refusal
from daisyd.daemon.deps import AUTH, DaemonDep, ReadDep, TokenDep
from daisyd.daemon.responses import COMMAND, WsTicket, binary, problem
from daisyd.daemon.service import Daemon
from daisyd.daemon.telemetry import hello_message

router = APIRouter(tags=["telemetry"])


def _refusal(daemon: Daemon, websocket: WebSocket) -> str | None:
    client = websocket.client.host if websocket.client is not None else "unknown"
    return handshake_refusal(daemon.token, daemon.auth, daemon.tickets, client,
                             websocket.headers.get("authorization"), websocket.query_params.get("ticket"))


@router.websocket("/ws")
async def telemetry(websocket: WebSocket) -> None:
    """Telemetry frames at the configured rate and events as they happen. Authenticated at the handshake
    (see :func:`_refusal`); a refused one is closed before the upgrade (HTTP 403)."""
    daemon: Daemon = websocket.app.state.daemon
    why = _refusal(daemon, websocket)
    if why is not None:
        await websocket.close(code=1008, reason=why)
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


@router.post("/api/ws/ticket", dependencies=[TokenDep], responses={**AUTH, **COMMAND},
             summary="A one-use ticket for the WebSocket: connect to /ws?ticket=TICKET within expires_in_s")
def ws_ticket(daemon: DaemonDep) -> WsTicket:
    return WsTicket(ticket=daemon.tickets.issue(), expires_in_s=daemon.tickets.ttl_s)


@router.get("/api/camera.jpg", dependencies=[ReadDep], summary="The latest camera view of the robot (JPEG)",
            response_class=Response,
            responses={200: binary("image/jpeg", "a JPEG frame"), **AUTH,
                       404: problem("the camera view is off ([daemon] camera_hz = 0)"),
                       503: problem("no frame yet (the view is starting): try again in a second")})
def camera(daemon: DaemonDep) -> Response:
    if daemon.camera is None:
        raise HTTPException(404, "the camera view is off")
    frame = daemon.camera.frame
    if frame is None:
        raise HTTPException(503, "no camera frame yet", headers={"Retry-After": "1"})
    return Response(content=frame, media_type="image/jpeg", headers={"Cache-Control": "no-store"})
