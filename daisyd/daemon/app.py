"""Builds the FastAPI app around a :class:`~daisyd.daemon.service.Daemon`.

The lifespan starts the control loop (and the telemetry and camera tasks) and, on the way out, hands
over to :meth:`Daemon.shutdown` (motors first, then state). Routes live in :mod:`daisyd.daemon.routers`,
one module per topic; OpenAPI is at ``/docs``; the dashboard (``web/``) is served at ``/``.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from daisyd import __version__
from daisyd.daemon.config import DaemonConfig
from daisyd.daemon.loop import Conflict
from daisyd.daemon.origin import OriginGuard
from daisyd.daemon.responses import EVERY_ROUTE
from daisyd.daemon.routing import MethodGuard
from daisyd.daemon.service import Daemon
from daisyd.library import LibraryError


def create_app(daemon: Daemon) -> FastAPI:
    """The app serving ``daemon``: its lifespan starts the loop and, on the way out, saves."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        daemon.attach(asyncio.get_running_loop())
        daemon.start()
        daemon.start_background_tasks()
        try:
            yield
        finally:
            daemon.stop_motors("server stopping")
            await daemon.supervisor.stop()
            await asyncio.to_thread(daemon.shutdown, "server stopped")

    app = build_app(daemon.config, lifespan)
    app.state.daemon = daemon
    return app


def build_app(config: DaemonConfig, lifespan: Any = None) -> FastAPI:
    """Routes, middleware and error handlers, without a daemon behind them (what :func:`openapi_spec`
    describes); :func:`create_app` adds the daemon and its lifespan."""
    from daisyd.daemon.routers import (
        goals,
        health,
        library,
        obstacles,
        recovery,
        robot,
        runs,
        telemetry,
        training,
    )

    app = FastAPI(title="daisyd", version=__version__, lifespan=lifespan, responses=EVERY_ROUTE,
                  description="Hierarchical locomotion daemon for a Daisy-class hexapod. Commands that move the "
                              "robot or change its library need `Authorization: Bearer TOKEN`, and so do reads "
                              "where `[daemon] read_requires_token` is on (the default when the daemon listens "
                              "beyond loopback); the e-stop never does. The telemetry WebSocket is `/ws`: the "
                              "same header, or `?ticket=` from `POST /api/ws/ticket`.")
    modules = (health, robot, runs, training, recovery, goals, obstacles, library, telemetry)
    # The last added runs first: the Host and Origin checks, then the methods and bodies no route takes.
    app.add_middleware(MethodGuard, routes=[r for m in modules for r in m.router.routes])
    app.add_middleware(OriginGuard, allowed_hosts=config.allowed_hosts, estop_origins=config.estop_origins)

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, exc: Conflict) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(exc)})

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # Without the offending input echoed back: a NaN in it could not even be written as JSON.
        detail = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
                  for e in exc.errors()]
        return JSONResponse(status_code=422, content={"detail": detail})

    @app.exception_handler(LibraryError)
    async def _library(request: Request, exc: LibraryError) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": str(exc)})

    for module in modules:
        app.include_router(module.router)
    static = config.static_dir
    if static.is_dir():
        app.mount("/", StaticFiles(directory=static, html=True), name="dashboard")
    return app


def openapi_spec() -> dict[str, Any]:
    """The API's OpenAPI document (what ``/openapi.json`` serves), built without starting anything."""
    return build_app(DaemonConfig()).openapi()
