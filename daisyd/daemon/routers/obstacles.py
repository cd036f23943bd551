"""Keep-out zones: the obstacles goals plan around (and, on the simulator, solids in its world)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from daisyd.daemon.deps import AUTH, DaemonDep, ReadDep, TokenDep
from daisyd.daemon.jobs import GoalJob
from daisyd.daemon.responses import (
    COMMAND,
    CONFLICT,
    INVALID,
    NOT_FOUND,
    ObstacleList,
    ObstacleOut,
    ObstaclesCleared,
    links,
)
from daisyd.daemon.schemas import CircleObstacle, Id, ObstacleRequest
from daisyd.daemon.service import Daemon
from daisyd.obstacles import Circle, KeepOut, Polygon, Zone, body_radius

router = APIRouter(prefix="/api", tags=["obstacles"])


def _no_goal_running(daemon: Daemon) -> None:
    if isinstance(daemon.jobs.active, GoalJob):
        raise HTTPException(409, "a goal is running with the obstacles it was given: cancel it first "
                                 "(POST /api/goals/cancel)")


@router.get("/obstacles", dependencies=[ReadDep], responses={**AUTH, **links(200, obstacle="/obstacles/0/id")},
            summary="The keep-out zones goals plan around, and the clearance the body keeps from them")
def list_obstacles(daemon: DaemonDep) -> ObstacleList:
    store = daemon.obstacles
    return ObstacleList(obstacles=[ObstacleOut.model_validate(o) for o in store.to_json()],
                        body_radius_m=round(body_radius(), 4), margin_m=store.margin_m,
                        clearance_m=round(store.clearance_m(), 4))


@router.post("/obstacles", dependencies=[TokenDep], status_code=201,
             responses={**AUTH, **COMMAND, **INVALID, **CONFLICT, **links(201, obstacle="/id")},
             summary="Add a keep-out zone, a circle or a simple polygon (422 for a polygon whose edges cross or "
                     "a zone the robot stands in; 409 while a goal runs); on the simulator it is built as a solid")
def add_obstacle(daemon: DaemonDep, body: ObstacleRequest) -> ObstacleOut:
    _no_goal_running(daemon)
    zone: Zone
    try:
        if isinstance(body, CircleObstacle):
            zone = Circle(float(body.x), float(body.y), float(body.radius))
        else:
            zone = Polygon(tuple((float(p[0]), float(p[1])) for p in body.vertices))
    except ValueError as e:
        raise HTTPException(422, str(e)) from None
    state = daemon.latest_state()
    # A zone over the robot would be a solid dropped through it (simulator) or a plan with no way out.
    if (state is not None and state.pose_valid and state.pose.is_finite()
            and KeepOut([zone], clearance_m=body_radius()).blocked((state.pose.x, state.pose.y))):
        raise HTTPException(422, f"the robot stands within {body_radius():.2f} m of that zone (at "
                                 f"({state.pose.x:.2f}, {state.pose.y:.2f})): move it first")
    zid = daemon.obstacles.add(zone)
    daemon.events.post("obstacle_added", f"keep-out zone {zid} added", obstacle={"id": zid, **zone.to_json()})
    return ObstacleOut.model_validate({"id": zid, **zone.to_json()})


@router.delete("/obstacles/{obstacle_id}", dependencies=[TokenDep], responses={**AUTH, **COMMAND, **NOT_FOUND,
                                                                               **CONFLICT},
               summary="Remove one keep-out zone (404 if there is none of that id; 409 while a goal runs)")
def remove_obstacle(daemon: DaemonDep, obstacle_id: Id) -> ObstaclesCleared:
    _no_goal_running(daemon)
    if not daemon.obstacles.remove(obstacle_id):
        raise HTTPException(404, f"no keep-out zone {obstacle_id}")
    daemon.events.post("obstacle_removed", f"keep-out zone {obstacle_id} removed")
    return ObstaclesCleared(removed=1)


@router.delete("/obstacles", dependencies=[TokenDep], responses={**AUTH, **COMMAND, **CONFLICT},
               summary="Remove every keep-out zone (409 while a goal runs)")
def clear_obstacles(daemon: DaemonDep) -> ObstaclesCleared:
    _no_goal_running(daemon)
    n = daemon.obstacles.clear()
    if n:
        daemon.events.post("obstacles_cleared", f"{n} keep-out zone(s) removed")
    return ObstaclesCleared(removed=n)
