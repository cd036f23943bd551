"""The robot itself: its state, enable / disable, the e-stop, and (simulator) reset."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException

from daisyd import robot as description
from daisyd.daemon.deps import AUTH, DaemonDep, ReadDep, TokenDep
from daisyd.daemon.loop import Conflict
from daisyd.daemon.responses import (
    COMMAND,
    CONFLICT,
    INVALID,
    Enabled,
    Estop,
    Placed,
    Responses,
    RobotStateOut,
    problem,
)
from daisyd.daemon.schemas import SimResetRequest
from daisyd.daemon.service import Daemon
from daisyd.types import Pose

router = APIRouter(prefix="/api", tags=["robot"])


#: A command that moves the robot or changes its state: token, origin, body size.
MOVES: Responses = {**AUTH, **COMMAND}
SIM: Responses = {**MOVES, **INVALID, **CONFLICT, 404: problem("the daemon does not run the simulator")}


@router.get("/state", dependencies=[ReadDep], responses={**AUTH, 503: problem("the loop has not ticked yet")},
            summary="The latest robot state: pose (world frame), joints (rad, rad/s), command")
def state(daemon: DaemonDep) -> RobotStateOut:
    tel = daemon.runner.latest
    if tel is None:
        raise HTTPException(503, "the control loop has not ticked yet")
    s = tel.state
    return RobotStateOut.model_validate({"tick": tel.tick, "t": s.t, "enabled": tel.enabled, "estop": daemon.runner.estopped,
            "pose": dict(zip(("x", "y", "z", "roll", "pitch", "yaw"), s.pose.as_array().tolist(), strict=True)),
            "pose_valid": s.pose_valid, "joints": list(description.JOINT_NAMES), "q": s.q.tolist(),
            "qd": s.qd.tolist(), "command": tel.command.tolist(), "primitive": tel.primitive, "phase": tel.phase,
            "faults": list(s.faults)})


@router.post("/enable", dependencies=[TokenDep], responses={**MOVES, **CONFLICT},
             summary="Let the robot move (it holds its joints until told more; 409 while the e-stop is latched)")
def enable(daemon: DaemonDep) -> Enabled:
    daemon.runner.enable()
    return Enabled(enabled=daemon.runner.enabled)


@router.post("/disable", dependencies=[TokenDep], responses=MOVES, summary="Stop the active run and the motors")
def disable(daemon: DaemonDep) -> Enabled:
    daemon.runner.disable()  # the motors first; the run is then closed (its samples kept)
    daemon.jobs.stop("robot disabled")
    return Enabled(enabled=daemon.runner.enabled)


@router.post("/estop", responses=COMMAND,
             summary="Emergency stop: always accepted, with or without the token; latches (refused only to pages "
                     "of another origin)")
def estop(daemon: DaemonDep) -> Estop:
    daemon.runner.estop("api")
    daemon.jobs.stop_async("e-stop")
    return Estop(estop=True, enabled=daemon.runner.enabled)


@router.post("/estop/reset", dependencies=[TokenDep], responses=MOVES,
             summary="Release the e-stop latch (the robot stays disabled)")
def estop_reset(daemon: DaemonDep) -> Estop:
    daemon.runner.reset_estop()
    return Estop(estop=daemon.runner.estopped, enabled=daemon.runner.enabled)


def _sim_pose(daemon: Daemon, body: SimResetRequest | None) -> tuple[Any, SimResetRequest, Pose]:
    """The simulated backend and the standing pose a simulator route asks for (404 off the simulator,
    422 outside the configured area)."""
    from daisyd.sim.backend import PyBulletBackend

    body = body or SimResetRequest.model_validate({})
    backend = daemon.backend
    if daemon.config.backend != "sim" or not isinstance(backend, PyBulletBackend):
        raise HTTPException(404, "only the simulated robot can be put down or reset through the API")
    if not daemon.config.area.contains(body.x, body.y):
        raise HTTPException(422, f"({body.x}, {body.y}) is outside the configured area")
    return backend, body, Pose(body.x, body.y, description.stand_height(), yaw=body.yaw)


@router.post("/sim/place", dependencies=[TokenDep], responses=SIM,
             summary="Simulator only: a person puts the robot down standing at a pose (what an operator does when a "
                     "training run waits for them; allowed then, or with no run active)")
def sim_place(daemon: DaemonDep, body: SimResetRequest | None = None) -> Placed:
    from daisyd.daemon.jobs import TrainJob

    backend, body, pose = _sim_pose(daemon, body)
    active = daemon.jobs.active
    if active is not None and not (isinstance(active, TrainJob) and active.waiting_for.startswith("operator")):
        raise Conflict(f"a {active.kind} run (id {active.run_id}) is in progress and does not wait for the operator")

    def place() -> None:
        backend.operator_place(pose)
        daemon.runner.control.hold_here()

    daemon.runner.call_on_loop(place).result(timeout=10.0)
    daemon.events.post("sim_placed", f"simulated robot put down at ({body.x:.2f}, {body.y:.2f}, yaw {body.yaw:.2f})")
    return Placed.model_validate({"enabled": daemon.runner.enabled, "pose": {"x": body.x, "y": body.y, "yaw": body.yaw}})


@router.post("/sim/reset", dependencies=[TokenDep], responses=SIM, summary="Simulator only: stand the robot at a pose, disabled")
def sim_reset(daemon: DaemonDep, body: SimResetRequest | None = None) -> Placed:
    backend, body, pose = _sim_pose(daemon, body)
    if daemon.jobs.active is not None:
        a = daemon.jobs.active
        raise Conflict(f"a {a.kind} run (id {a.run_id}) is in progress: stop it first")
    daemon.runner.stop_motors("simulator reset")
    place = backend.reset if backend.teleport else backend.operator_place
    daemon.runner.call_on_loop(lambda: place(pose)).result(timeout=10.0)
    daemon.events.post("sim_reset", f"simulated robot reset to ({body.x:.2f}, {body.y:.2f}, yaw {body.yaw:.2f})")
    return Placed.model_validate({"enabled": daemon.runner.enabled, "pose": {"x": body.x, "y": body.y, "yaw": body.yaw}})
