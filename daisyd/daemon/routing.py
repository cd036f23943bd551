"""What the router leaves to the dashboard's static mount, answered as the API's spec says.

The dashboard is mounted at ``/``, so a request whose path is an API route's but whose method is not
(``PUT /api/state``, ``OPTIONS /api/goals``) would reach the static files and get their bare 405. This
ASGI middleware answers it first: ``OPTIONS`` with 204 and an ``Allow`` header listing the route's
methods, any other method with 405 and the same header (RFC 9110). It also refuses, before any route,
what no route can take: a query parameter given more than once (422, in the shape of the daemon's
validation errors) and a request body over :data:`MAX_BODY_BYTES` (413).
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping, Sequence
from typing import Any
from urllib.parse import parse_qsl

from starlette.routing import BaseRoute, Match, Mount

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: The largest request body taken (bytes): every request of the API is a few hundred bytes.
MAX_BODY_BYTES = 1 << 20


async def send_json(send: Send, status: int, body: Any, headers: Sequence[tuple[bytes, bytes]] = ()) -> None:
    data = json.dumps(body).encode() if body is not None else b""
    head = [(b"content-length", str(len(data)).encode()), *headers]
    if body is not None:
        head.append((b"content-type", b"application/json"))
    await send({"type": "http.response.start", "status": status, "headers": head})
    await send({"type": "http.response.body", "body": data})


class MethodGuard:
    """ASGI middleware: ``Allow`` for the API's paths, repeated query parameters and oversized bodies."""

    def __init__(self, app: ASGIApp, routes: Sequence[BaseRoute] = (), max_body_bytes: int = MAX_BODY_BYTES):
        self.app = app
        self.routes = routes  # the API's routes, as their routers declare them (paths with their prefix)
        self.max_body_bytes = max_body_bytes

    def allowed_methods(self, scope: Scope) -> tuple[bool, set[str]]:
        """(some route takes this method at this path, the methods of the routes at this path)."""
        by_path: dict[str, set[str]] = {}
        taken: set[str] = set()
        for route in self.routes:
            if isinstance(route, Mount):
                continue
            match, _ = route.matches(scope)
            path = getattr(route, "path", "")
            if match == Match.FULL:
                taken.add(path)
            elif match == Match.PARTIAL:
                by_path.setdefault(path, set()).update(getattr(route, "methods", None) or ())
        # A path written out (``/api/runs/stop``) is a resource of its own, not an instance of a template
        # it also matches (``/api/runs/{run_id}``): only its own methods are allowed there.
        here = scope.get("path", "")
        if here in taken:
            return True, set()
        if here in by_path:
            return False, by_path[here]
        if taken:
            return True, set()
        return False, set().union(*by_path.values())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        method = scope.get("method", "GET").upper()
        full, methods = self.allowed_methods(scope)
        if not full and methods:
            allow = ", ".join(sorted(methods | {"OPTIONS"}))
            if method == "OPTIONS":
                await send_json(send, 204, None, [(b"allow", allow.encode())])
            else:
                await send_json(send, 405, {"detail": f"{method} is not allowed here; allowed: {allow}"},
                                [(b"allow", allow.encode())])
            return
        if not full:
            await self.app(scope, receive, send)
            return
        query = scope.get("query_string", b"").decode("latin-1")
        names = [k for k, _ in parse_qsl(query, keep_blank_values=True)]
        repeated = sorted({k for k in names if names.count(k) > 1})
        if repeated:
            await send_json(send, 422, {"detail": [{"loc": ["query", k], "msg": "given more than once",
                                                    "type": "repeated_parameter"} for k in repeated]})
            return
        headers = dict(scope.get("headers", []))
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_body_bytes):
            await send_json(send, 413, {"detail": f"request bodies are at most {self.max_body_bytes} bytes"})
            return
        if length is None and method not in ("GET", "HEAD", "OPTIONS"):
            # A body without a length (chunked): read here, up to the limit, then handed on as one message.
            body = bytearray()
            while True:
                message = await receive()
                if message["type"] != "http.request":
                    return
                body += message.get("body", b"")
                if len(body) > self.max_body_bytes:
                    await send_json(send, 413, {"detail": f"request bodies are at most {self.max_body_bytes} bytes"})
                    return
                if not message.get("more_body", False):
                    break
            done = False

            async def replay() -> Message:
                nonlocal done
                if done:
                    return await receive()
                done = True
                return {"type": "http.request", "body": bytes(body), "more_body": False}

            await self.app(scope, replay, send)
            return
        await self.app(scope, receive, send)
