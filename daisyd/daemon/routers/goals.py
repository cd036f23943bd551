"""Goals and waypoint lists for the MPC planner over the primitives; the plan for the map."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query

from daisyd.daemon.deps import AUTH, DaemonDep, ReadDep, TokenDep
from daisyd.daemon.jobs import GoalJob
from daisyd.daemon.responses import (
    COMMAND,
    CONFLICT,
    INVALID,
    NOT_FOUND,
    GoalPlan,
    GoalRecord,
    GoalRunSummary,
    GoalStarted,
    links,
)
from daisyd.daemon.schemas import GoalRequest

router = APIRouter(prefix="/api", tags=["goals"])


@router.post("/goals", dependencies=[TokenDep], status_code=201,
             responses={**AUTH, **COMMAND, **INVALID, **CONFLICT, **links(201, run="/run_id")},
             summary="Walk to a goal, or through waypoints, with the planner, around the keep-out zones of "
                     "/api/obstacles (422 outside the configured area, inside a keep-out zone inflated by the body's "
                     "clearance or past what the planner can afford; 409 while another run is active, with the robot disabled "
                     "or on coarse models fitted on other primitives)")
def dispatch(daemon: DaemonDep, body: GoalRequest) -> GoalStarted:
    area = daemon.config.area
    points = body.points()
    outside = [p for p in points if not area.contains(*p)]
    if outside:
        raise HTTPException(422, f"waypoint(s) {outside} outside the configured area x [{area.x_min}, {area.x_max}]"
                                 f", y [{area.y_min}, {area.y_max}] m")
    params = {"waypoints": [list(p) for p in points], "tolerance_m": body.tolerance_m,
              "max_cycles": body.max_cycles, "horizon": body.horizon,
              "orientation_weight": body.orientation_weight, "adapt": body.adapt,
              "obstacles": daemon.obstacles.to_json(),
              "obstacle_margin_m": daemon.obstacles.margin_m}
    try:
        job = GoalJob(daemon.jobs.ctx, params, read_state=daemon.latest_state)
    except ValueError as e:
        raise HTTPException(422, str(e)) from None
    daemon.jobs.start(job)
    return GoalStarted.model_validate({**job.summary(), "plan": job.plan()})


@router.post("/goals/cancel", dependencies=[TokenDep],
             responses={**AUTH, **COMMAND, **CONFLICT, **links(200, run="/run_id")},
             summary="Cancel the goal in progress; the robot stands (409 if no goal runs)")
def cancel(daemon: DaemonDep) -> GoalRunSummary:
    job = daemon.jobs.stop("goal cancelled", kind=GoalJob)
    if job is None:
        raise HTTPException(409, "no goal is in progress")
    return GoalRunSummary.model_validate(job.summary())


@router.get("/goals", dependencies=[ReadDep], responses=AUTH,
            summary="Goals dispatched, newest first, with their outcome and path")
def list_goals(daemon: DaemonDep, limit: int = Query(100, ge=1, le=1000)) -> list[GoalRecord]:
    return [GoalRecord.model_validate(g) for g in daemon.db.list_goals(limit)]


@router.get("/plan", dependencies=[ReadDep], responses={**AUTH, **NOT_FOUND, **links(200, run="/run_id")},
            summary="The current (or last) goal's plan: waypoints, chosen sequence, predicted poses, path")
def plan(daemon: DaemonDep) -> GoalPlan:
    job = daemon.goal_job()
    if job is None:
        raise HTTPException(404, "no goal since the daemon started")
    return GoalPlan.model_validate({"run_id": job.run_id, "active": daemon.jobs.is_active(job), **job.plan()})
