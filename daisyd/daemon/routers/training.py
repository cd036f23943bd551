"""Training runs of the move-forward and turn primitives on the daemon's robot."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException

from daisyd.daemon.deps import AUTH, DaemonDep, ReadDep, TokenDep
from daisyd.daemon.jobs import Job, TrainJob
from daisyd.daemon.responses import (
    COMMAND,
    CONFLICT,
    INVALID,
    NOT_FOUND,
    Responses,
    TrainRunStatus,
    TrainRunSummary,
    links,
)
from daisyd.daemon.routers import latest_run
from daisyd.daemon.schemas import TrainRequest
from daisyd.daemon.service import Daemon

router = APIRouter(prefix="/api", tags=["training"])

COMMANDS: Responses = {**AUTH, **COMMAND, **CONFLICT}


def make_train_job(daemon: Daemon, params: dict[str, Any], resumed_from: int | None = None,
                   run_dir: str | None = None) -> Job:
    try:
        job: Job = TrainJob(daemon.jobs.ctx, params, resumed_from=resumed_from, run_dir=run_dir)
    except ValueError as e:
        raise HTTPException(422, str(e)) from None
    return job


@router.post("/train", dependencies=[TokenDep], status_code=201,
             responses={**COMMANDS, **INVALID, **links(201, run="/run_id")},
             summary="Start a training run (409 while another run is active or with the robot disabled)")
def train(daemon: DaemonDep, body: TrainRequest) -> TrainRunSummary:
    job = make_train_job(daemon, body.model_dump())
    return TrainRunSummary.model_validate(daemon.jobs.start(job).summary())


@router.get("/train", dependencies=[ReadDep], responses={**AUTH, **NOT_FOUND, **links(200, run="/run_id")},
            summary="The training run in progress (or the last one): progress and learning curve")
def training(daemon: DaemonDep) -> TrainRunStatus:
    return TrainRunStatus.model_validate(latest_run(daemon, TrainJob, "train", "no training run yet"))


@router.post("/train/continue", dependencies=[TokenDep], responses={**COMMANDS, **links(200, run="/run_id")},
             summary="The operator put the robot back at the start: the waiting training run goes on (409 if none "
                     "waits)")
def continue_training(daemon: DaemonDep) -> TrainRunSummary:
    job = daemon.jobs.active
    if not isinstance(job, TrainJob):
        raise HTTPException(409, "no training run is in progress")
    job.continue_after_operator()
    return TrainRunSummary.model_validate(job.summary())


@router.post("/train/stop", dependencies=[TokenDep], responses={**COMMANDS, **links(200, run="/run_id")},
             summary="Stop the training run in progress (every sample collected is kept; it can be resumed)")
def stop_training(daemon: DaemonDep) -> TrainRunSummary:
    job = daemon.jobs.stop("training stopped through the API", kind=TrainJob)
    if job is None:
        raise HTTPException(409, "no training run is in progress")
    return TrainRunSummary.model_validate(job.summary())
