"""Health and status."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from daisyd.daemon.app import DaemonDep

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health", summary="Is the control loop running as it should? 200 if so, 503 if not")
def health(daemon: DaemonDep) -> JSONResponse:
    h = daemon.runner.health()
    body = {"healthy": h.healthy, "reason": h.reason, "ticks": h.ticks, "enabled": daemon.runner.enabled,
            "estop": daemon.runner.estopped}
    return JSONResponse(status_code=200 if h.healthy else 503, content=body)


@router.get("/status", summary="Everything at a glance: loop, robot, active run, plan, clients")
def status(daemon: DaemonDep) -> dict[str, Any]:
    return daemon.status()
