"""Health and status."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter
from fastapi.responses import JSONResponse

from daisyd.daemon.deps import AUTH, DaemonDep, ReadDep
from daisyd.daemon.responses import Health, LoopHistogram, Status

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health", response_model=Health, responses={503: {"model": Health, "description": "unhealthy"}},
            summary="Are the control loop and every background task running as they should? 200 if so, 503 if "
                    "not (no token needed: for liveness probes)")
def health(daemon: DaemonDep) -> JSONResponse:
    healthy, reason = daemon.health()
    body = Health.model_validate({"healthy": healthy, "reason": reason, "ticks": daemon.runner.control.ticks,
                                  "enabled": daemon.runner.enabled, "estop": daemon.runner.estopped,
                                  "tasks": daemon.supervisor.status()})
    return JSONResponse(status_code=200 if healthy else 503, content=body.model_dump())


@router.get("/status", dependencies=[ReadDep], responses=AUTH,
            summary="Everything at a glance: loop, robot, active run, plan, clients")
def status(daemon: DaemonDep) -> Status:
    return Status.model_validate(daemon.status())


@router.get("/loop", dependencies=[ReadDep], responses=AUTH,
            summary="Period-error histogram of the control loop since the daemon started")
def loop_histogram(daemon: DaemonDep) -> LoopHistogram:
    from daisyd.daemon.loop import HIST_BIN_MS

    counts = daemon.runner.error_histogram.copy()
    used = int(np.flatnonzero(counts).max()) + 1 if counts.any() else 0
    return LoopHistogram.model_validate({
        "bin_ms": HIST_BIN_MS, "counts": counts[:used].tolist(), "last_bin_is_overflow": used == counts.size,
        "ticks": daemon.runner.control.ticks, "rate_hz": daemon.runner.rate_hz,
        "max_period_error_ms": round(daemon.runner.max_error_ms, 3), "stalls": list(daemon.runner.stalls),
        **daemon.loop_status()})
