"""Recovery from a dead joint: re-fit the coarse models on the damaged robot, re-train the primitives that
no longer carry it, and make the result the current library (:mod:`daisyd.daemon.jobs.recover`)."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, HTTPException
from pydantic import Field

from daisyd import robot
from daisyd.daemon.deps import AUTH, DaemonDep, ReadDep, TokenDep
from daisyd.daemon.jobs.recover import RecoverJob
from daisyd.daemon.loop import Conflict
from daisyd.daemon.responses import COMMAND, CONFLICT, INVALID, NOT_FOUND, RecoverRunStatus, RecoverRunSummary
from daisyd.daemon.routers import latest_run
from daisyd.daemon.schemas import Int, Seed, Strict
from daisyd.planner.recovery import RecoveryConfig

router = APIRouter(prefix="/api", tags=["recovery"])

_DEFAULT = RecoveryConfig()


class RecoverRequest(Strict):
    """Which joint is dead and how, and how recovery may spend its samples (the defaults of
    :class:`daisyd.planner.recovery.RecoveryConfig`)."""

    joint: str = Field(min_length=1, max_length=100, description="a joint of the robot, LEG_KIND",
                       examples=["front_left_shoulder", "middle_right_base", "back_right_elbow"])
    mode: Literal["limp", "locked"] = Field("limp", description="limp: no torque; locked: seized where it stopped")
    max_samples: Int = Field(_DEFAULT.max_samples, ge=100, le=100_000,
                             description="the most samples recovery plays on the damaged robot, all steps together")
    fit_cycles: Int = Field(_DEFAULT.fit_cycles, ge=1, le=50,
                            description="fitted cycles of each primitive per re-fit, after a settling cycle from a "
                                        "stand that is played and counted, not fitted")
    max_iterations: Int = Field(_DEFAULT.max_iterations, ge=1, le=50,
                                description="training iterations per re-trained primitive, at most")
    cycles_per_iteration: Int = Field(_DEFAULT.cycles_per_iteration, ge=1, le=100)
    validation_cycles: Int = Field(_DEFAULT.validation_cycles, ge=1, le=20)
    validation_warmup_cycles: Int = Field(_DEFAULT.validation_warmup_cycles, ge=0, le=5)
    seed: Seed = 0


@router.post("/recover", dependencies=[TokenDep], status_code=201,
             responses={**AUTH, **COMMAND, **INVALID, **CONFLICT},
             summary="Recover from a dead joint: re-fit the coarse models on the simulated robot with that joint dead, "
                     "re-train the primitives that no longer carry it from the current ones, and save the result as a "
                     "new library version that becomes the current one (422 for a joint the robot lacks; 409 while "
                     "another run is active, with the robot disabled, on a backend other than the simulator or with a "
                     "library without coarse models)")
def start_recovery(daemon: DaemonDep, body: RecoverRequest) -> RecoverRunSummary:
    if body.joint not in robot.JOINT_NAMES:
        raise HTTPException(422, f"the robot has no joint {body.joint!r}; joints are named LEG_KIND with LEG one of "
                                 f"{', '.join(robot.LEGS)} and KIND one of {', '.join(robot.JOINT_KINDS)}")
    if daemon.config.backend != "sim":
        # What recovery learns on the simulated damaged robot is not what the hardware does on five legs.
        raise Conflict(f"recovery plays on the simulated robot; the {daemon.config.backend} backend is not one")
    params = {"dead_joint": f"{body.joint}:{body.mode}", **body.model_dump(exclude={"joint", "mode"}),
              "friction": daemon.config.sim.friction}
    try:
        job = RecoverJob(daemon.jobs.ctx, params)
    except ValueError as e:
        raise HTTPException(422, str(e)) from None
    return RecoverRunSummary.model_validate(daemon.jobs.start(job).summary())


@router.get("/recover", dependencies=[ReadDep], responses={**AUTH, **NOT_FOUND},
            summary="The recovery in progress (or the last one): its steps, and once done the samples it took, what "
                    "it re-trained and the library version saved")
def recovery(daemon: DaemonDep) -> RecoverRunStatus:
    return RecoverRunStatus.model_validate(latest_run(daemon, RecoverJob, "recover", "no recovery yet"))
