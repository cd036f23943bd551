"""Runs (every job the daemon ran), their events, primitive playback, and stopping the active run."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse

from daisyd.daemon import db as dbm
from daisyd.daemon.deps import AUTH, DaemonDep, ReadDep, TokenDep
from daisyd.daemon.jobs import FitJob, Job, PlayJob, read_jsonl
from daisyd.daemon.loop import Conflict
from daisyd.daemon.responses import (
    COMMAND,
    CONFLICT,
    INVALID,
    JOB_STATUS,
    NOT_FOUND,
    RUN_RECORD,
    RUN_SUMMARY,
    EventOut,
    JobStatus,
    PlayRunSummary,
    Responses,
    RunKind,
    RunRecord,
    RunSummary,
    binary,
    links,
    problem,
)
from daisyd.daemon.schemas import MAX_ID, Id, PlayRequest
from daisyd.library import STAND
from daisyd.planner.coarse import planning_period_of
from daisyd.recording import RECORDING_NAME

#: The media type of MCAP files (as Foxglove registers it).
MCAP_MEDIA_TYPE = "application/x-mcap"
#: How long a recording asked for just after its run ended may take to be closed (s): the run's last
#: events are flushed into it first (up to 1 s).
RECORDING_CLOSE_WAIT_S = 5.0

router = APIRouter(prefix="/api", tags=["runs"])

STARTS: Responses = {**AUTH, **COMMAND, **INVALID, **CONFLICT}


@router.get("/runs", dependencies=[ReadDep], responses={**AUTH, **links(200, run="/0/id")},
            summary="Runs, newest first")
def list_runs(daemon: DaemonDep, kind: RunKind | None = None,
              limit: int = Query(100, ge=1, le=1000)) -> list[RunRecord]:
    return [RUN_RECORD.validate_python(r) for r in daemon.db.list_runs(kind, limit)]


@router.get("/runs/active", dependencies=[ReadDep], responses={**AUTH, **NOT_FOUND, **links(200, run="/run_id")},
            summary="The run in progress (or the last one) with its live progress")
def active_run(daemon: DaemonDep) -> JobStatus:
    status = daemon.jobs.status()
    if status is None:
        raise HTTPException(404, "no run since the daemon started")
    return JOB_STATUS.validate_python(status)


@router.get("/runs/{run_id}", dependencies=[ReadDep], responses={**AUTH, **NOT_FOUND, **links(200, run="/id")},
            summary="One run")
def get_run(daemon: DaemonDep, run_id: Id) -> RunRecord:
    run = daemon.db.get_run(run_id)
    if run is None:
        raise HTTPException(404, f"no run {run_id}")
    return RUN_RECORD.validate_python(run)


@router.get("/runs/{run_id}/recording", dependencies=[ReadDep], response_class=FileResponse,
            summary="The run's MCAP recording (state every tick, cycles, plans, events, learning curve; "
                    "see daisyd.recording): open it in Foxglove, or daisyd replay",
            responses={200: binary(MCAP_MEDIA_TYPE, "the MCAP file"), **AUTH,
                       404: problem("no such run, or it has no recording (recordings off, or the run is in "
                                    "progress: its file is finished when it ends)")})
def run_recording(daemon: DaemonDep, run_id: Id) -> FileResponse:
    run = daemon.db.get_run(run_id)
    if run is None:
        raise HTTPException(404, f"no run {run_id}")
    job = daemon.jobs.active
    path = daemon.config.runs_dir / f"{run_id:05d}" / RECORDING_NAME
    # A run the table says has ended is closing its recording (its last events go in first): wait for
    # that rather than tell a client that saw it end that it is still in progress.
    if job is not None and job.run_id == run_id and not job.finished and (
            run["status"] == dbm.ACTIVE or not job.wait(RECORDING_CLOSE_WAIT_S)):
        raise HTTPException(404, f"run {run_id} is in progress: its recording is finished when it ends")
    if not path.is_file():
        raise HTTPException(404, f"run {run_id} has no recording")
    return FileResponse(path, media_type=MCAP_MEDIA_TYPE, filename=f"daisyd-run-{run_id:05d}.mcap")


@router.post("/runs/stop", dependencies=[TokenDep],
             responses={**AUTH, **COMMAND, **CONFLICT, **links(200, run="/run_id")},
             summary="Stop the run in progress (its samples are kept; 409 if none runs)")
def stop_run(daemon: DaemonDep) -> RunSummary:
    job = daemon.jobs.stop("stopped through the API")
    if job is None:
        raise HTTPException(409, "no run is in progress")
    return RUN_SUMMARY.validate_python(job.summary())


@router.post("/runs/{run_id}/resume", dependencies=[TokenDep], status_code=201,
             responses={**STARTS, **NOT_FOUND, **links(201, run="/run_id")},
             summary="Resume an interrupted or stopped training or fitting run, keeping every sample it collected")
def resume_run(daemon: DaemonDep, run_id: Id) -> RunSummary:
    run = daemon.db.get_run(run_id)
    if run is None:
        raise HTTPException(404, f"no run {run_id}")
    if run["status"] not in (dbm.INTERRUPTED, dbm.STOPPED):
        raise Conflict(f"run {run_id} is {run['status']}; only interrupted or stopped runs resume")
    job: Job
    if run["kind"] == "fit":
        rows = read_jsonl(daemon.config.runs_dir / f"{run_id:05d}" / "cycles.jsonl")
        job = FitJob(daemon.jobs.ctx, run["params"], resumed_from=run_id, previous_rows=rows)
    elif run["kind"] == "train":
        from daisyd.daemon.routers.training import make_train_job

        job = make_train_job(daemon, run["params"], resumed_from=run_id, run_dir=run["run_dir"])
    else:
        raise Conflict(f"{run['kind']} runs do not resume; start a new one")
    return RUN_SUMMARY.validate_python(daemon.jobs.start(job).summary())


@router.get("/events", dependencies=[ReadDep], responses=AUTH,
            summary="Events, newest first (``after_id``: only those after that id)")
def events(daemon: DaemonDep, limit: int = Query(100, ge=1, le=1000),
           after_id: int = Query(0, ge=0, le=MAX_ID)) -> list[EventOut]:
    return [EventOut.model_validate(e) for e in daemon.db.list_events(limit, after_id)]


@router.post("/play", dependencies=[TokenDep], status_code=201, responses={**STARTS, **links(201, run="/run_id")},
             summary="Play one primitive of the library for some cycles (422 for a primitive the library lacks)")
def play(daemon: DaemonDep, body: PlayRequest) -> PlayRunSummary:
    library = daemon.library.current()
    if body.primitive not in library and body.primitive != STAND:
        raise HTTPException(422, f"unknown primitive {body.primitive!r}; the library has {library.names}")
    period = body.period_s if body.period_s is not None else planning_period_of(library)
    job = PlayJob(daemon.jobs.ctx, {"primitive": body.primitive, "cycles": body.cycles, "period_s": period})
    return PlayRunSummary.model_validate(daemon.jobs.start(job).summary())
