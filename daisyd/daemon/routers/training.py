"""Training runs of the move-forward and turn primitives on the daemon's robot."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException

from daisyd.daemon.app import DaemonDep, TokenDep
from daisyd.daemon.jobs import Job
from daisyd.daemon.schemas import TrainRequest
from daisyd.daemon.service import Daemon

router = APIRouter(prefix="/api", tags=["training"])


def make_train_job(daemon: Daemon, params: dict[str, Any], resumed_from: int | None = None,
                   run_dir: str | None = None) -> Job:
    try:
        from daisyd.daemon.jobs import TrainJob  # type: ignore[attr-defined]
    except ImportError:
        raise HTTPException(501, "training runs need daisyd.learning's training session, which this install "
                                 "lacks") from None
    job: Job = TrainJob(daemon.jobs.ctx, params, resumed_from=resumed_from, run_dir=run_dir)
    return job


@router.post("/train", dependencies=[TokenDep], status_code=201,
             summary="Start a training run (409 while another run is active)")
def train(daemon: DaemonDep, body: TrainRequest) -> dict[str, Any]:
    job = make_train_job(daemon, body.model_dump())
    return daemon.jobs.start(job).summary()
