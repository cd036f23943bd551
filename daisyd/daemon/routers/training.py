"""Training runs of the move-forward and turn primitives on the daemon's robot."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException

from daisyd.daemon.deps import DaemonDep, TokenDep
from daisyd.daemon.jobs import Job, TrainJob
from daisyd.daemon.schemas import TrainRequest
from daisyd.daemon.service import Daemon

router = APIRouter(prefix="/api", tags=["training"])


def make_train_job(daemon: Daemon, params: dict[str, Any], resumed_from: int | None = None,
                   run_dir: str | None = None) -> Job:
    try:
        job: Job = TrainJob(daemon.jobs.ctx, params, resumed_from=resumed_from, run_dir=run_dir)
    except ValueError as e:
        raise HTTPException(422, str(e)) from None
    return job


@router.post("/train", dependencies=[TokenDep], status_code=201,
             summary="Start a training run (409 while another run is active)")
def train(daemon: DaemonDep, body: TrainRequest) -> dict[str, Any]:
    job = make_train_job(daemon, body.model_dump())
    return daemon.jobs.start(job).summary()


@router.get("/train", summary="The training run in progress (or the last one): progress and learning curve")
def training(daemon: DaemonDep) -> dict[str, Any]:
    job = daemon.jobs.active or daemon.jobs.last
    if not isinstance(job, TrainJob):
        runs = daemon.db.list_runs("train", limit=1)
        if not runs:
            raise HTTPException(404, "no training run yet")
        return runs[0]
    return {**job.summary(), "active": job is daemon.jobs.active}


@router.post("/train/continue", dependencies=[TokenDep],
             summary="The operator put the robot back at the start: the waiting training run goes on (409 if none "
                     "waits)")
def continue_training(daemon: DaemonDep) -> dict[str, Any]:
    job = daemon.jobs.active
    if not isinstance(job, TrainJob):
        raise HTTPException(409, "no training run is in progress")
    job.continue_after_operator()
    return job.summary()


@router.post("/train/stop", dependencies=[TokenDep],
             summary="Stop the training run in progress (every sample collected is kept; it can be resumed)")
def stop_training(daemon: DaemonDep) -> dict[str, Any]:
    job = daemon.jobs.stop("training stopped through the API", kind=TrainJob)
    if job is None:
        raise HTTPException(409, "no training run is in progress")
    return job.summary()
