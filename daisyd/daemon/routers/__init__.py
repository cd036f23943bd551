"""Thin HTTP and WebSocket routes, one module per topic; the work happens in :mod:`daisyd.daemon`."""

from __future__ import annotations

from typing import Any

from fastapi import HTTPException

from daisyd.daemon.jobs import Job
from daisyd.daemon.service import Daemon


def latest_run(daemon: Daemon, job_class: type[Job], kind: str, none: str) -> dict[str, Any]:
    """The run of ``kind`` in progress, or the last one, as a status body (its summary and ``active``):
    the job's own while this daemon has it, else the runs table's newest (from an earlier start of the
    daemon, in the same shape). 404 with ``none`` when there is none."""
    job = daemon.jobs.active or daemon.jobs.last
    if isinstance(job, job_class):
        return {**job.summary(), "active": daemon.jobs.is_active(job)}
    runs = daemon.db.list_runs(kind, limit=1)
    if not runs:
        raise HTTPException(404, none)
    r = runs[0]
    return {"run_id": r["id"], "kind": kind, "params": r["params"], "progress": r["progress"], "error": r["error"],
            "active": False}
