"""Requests only from the hosts and pages the daemon serves.

The API listens on the robot's own address; a web page the operator opens elsewhere must not be
able to drive it. Two checks, before any route (HTTP and WebSocket alike):

* ``Host``: the name the client used must be ``localhost``, an IP address, this machine's own name
  (and ``NAME.local``) or one listed in ``[daemon] allowed_hosts``; anything else is answered 421.
  A DNS-rebinding page reaches the daemon under its own domain name, so it is refused here, and
  cannot read the robot's state.
* ``Origin``: a browser names the page that sends a request; a command (any method but GET, HEAD
  and OPTIONS) or a WebSocket from a page of another origin than the daemon's own is answered 403,
  so no other site can post to ``/api/estop``, the one command that needs no token. Clients that
  are not browsers send no ``Origin`` and are not affected. A separate e-stop page (a lab's wall
  panel served from elsewhere) is allowed by naming its origin in ``[daemon] estop_origins``: pages
  of those origins may send ``POST /api/estop`` and nothing else.
"""

from __future__ import annotations

import ipaddress
import json
import socket
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import urlsplit

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
#: The one command a page of an ``estop_origins`` origin may send.
ESTOP = ("POST", "/api/estop")


def host_name(host: str) -> str:
    """``"name:port"``, ``"[::1]:8080"`` -> the lower-case name or address without the port."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1:host.find("]")] if "]" in host else host
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


class OriginGuard:
    """ASGI middleware: the ``Host`` and ``Origin`` checks of the module docstring."""

    def __init__(self, app: ASGIApp, allowed_hosts: tuple[str, ...] = (), estop_origins: tuple[str, ...] = ()):
        self.app = app
        self.estop_origins = {o.lower().rstrip("/") for o in estop_origins}
        own = socket.gethostname().lower()
        self.allowed = {"localhost", own, f"{own}.local", *(h.lower() for h in allowed_hosts)}

    def host_allowed(self, host: str) -> bool:
        name = host_name(host)
        return bool(name) and (name in self.allowed or is_ip(name) or name.endswith(".localhost"))

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host", "")
        if not self.host_allowed(host):
            await self._refuse(scope, receive, send, 421, f"this daemon does not answer to the host name {host!r}; "
                               "add it to [daemon] allowed_hosts if it is the robot's")
            return
        origin = headers.get("origin")
        command = scope["type"] == "websocket" or scope.get("method", "GET").upper() not in SAFE_METHODS
        if origin is not None and command and not self._same_origin(origin, host) and not self._estop_from(
                origin, scope):
            await self._refuse(scope, receive, send, 403, f"a page from {origin!r} may not send commands to this robot")
            return
        await self.app(scope, receive, send)

    def _estop_from(self, origin: str, scope: Scope) -> bool:
        """An e-stop from a page of one of the ``estop_origins``."""
        request = (scope.get("method", "").upper(), scope.get("path", "")) if scope["type"] == "http" else None
        return request == ESTOP and origin.lower().rstrip("/") in self.estop_origins

    def _same_origin(self, origin: str, host: str) -> bool:
        if origin == "null":
            return False
        parts = urlsplit(origin)
        return parts.scheme in ("http", "https") and parts.netloc.lower() == host.strip().lower()

    @staticmethod
    async def _refuse(scope: Scope, receive: Receive, send: Send, status: int, detail: str) -> None:
        if scope["type"] == "websocket":
            await receive()  # the connect message
            await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})
            return
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})
