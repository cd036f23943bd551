"""Wire types of the HTTP API's requests (pydantic), apart from the core's dataclasses.

The schemas state every rule the server enforces on its own: every number that reaches the robot is
finite (NaN and infinity are refused with 422) and bounded, unknown fields are refused, a goal is either
a point or a list of waypoints. What is checked against the daemon's state (the configured area, the
library's primitive names, what the planner can afford) the route checks, answering 422 or 409 with a
sentence saying what is wrong. The answers' types are in :mod:`daisyd.daemon.responses`.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from fastapi import Path
from pydantic import AllowInfNan, BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag
from pydantic import Strict as StrictType


def _a_number(value: Any) -> Any:
    # JSON's true and "3" are not numbers, though pydantic would read them as 1 and 3 (200.0 is an integer).
    if isinstance(value, bool | str):
        raise ValueError("must be a number")
    return value


#: A finite number (NaN and infinities refused; an integer is one, true and "1.5" are not).
FiniteFloat = Annotated[float, StrictType(), AllowInfNan(False)]
#: An integer as JSON Schema has it (200 or 200.0; not true, not "200").
Int = Annotated[int, BeforeValidator(_a_number)]

#: The largest integer the database stores (SQLite's signed 64 bits): ids and cursors are bounded by it.
MAX_ID = 2 ** 63 - 1
#: A run id, event id or library version in a path: a positive integer the database can hold.
Id = Annotated[int, Path(ge=1, le=MAX_ID, description="an id (1 or more)")]
#: Coordinates (m, world frame): finite, and within a kilometre (the configured area, checked by the route,
#: is smaller).
Metres = Annotated[FiniteFloat, Field(ge=-1000.0, le=1000.0, description="metres, world frame")]
Point = Annotated[list[Metres], Field(min_length=2, max_length=2, description="[x, y] in metres, world frame")]
#: A reward weight: finite and bounded, so that no product of them overflows.
Weight = Annotated[FiniteFloat, Field(ge=-1e6, le=1e6)]
Seed = Annotated[int, Field(ge=0, le=2 ** 32 - 1, description="random seed"), BeforeValidator(_a_number)]


class Strict(BaseModel):
    """Unknown fields are mistakes."""

    model_config = ConfigDict(extra="forbid")


class PlayRequest(Strict):
    """Play one primitive of the library for a number of cycles."""

    primitive: str = Field(min_length=1, max_length=100, description="a primitive name of the current library",
                           examples=["forward", "turn_left", "turn_right", "stand"])
    cycles: Int = Field(1, ge=1, le=1000)
    period_s: FiniteFloat | None = Field(None, gt=0.2, le=10.0,
                                         description="cycle period (s); default: the library's test period")


class GoalOptions(Strict):
    """How a goal run walks: what either kind of goal may add."""

    tolerance_m: FiniteFloat = Field(0.3, gt=0.0, le=5.0, description="arrival tolerance (m)")
    max_cycles: Int = Field(200, ge=1, le=5000, description="give up after this many cycles")
    horizon: Int = Field(3, ge=1, le=8, description="planner horizon (primitives); a search the planner cannot afford "
                                                  "over the library's primitives (more than 4**8 sequences) is a 422")
    orientation_weight: FiniteFloat = Field(0.0, ge=0.0, le=100.0,
                                            description="the paper's hardware orientation term (0 = off)")
    adapt: Annotated[bool, StrictType()] = Field(
        True, description="update each primitive's coarse model from every cycle walked (daisyd.planner.adapt); "
                          "false: the models stay as fitted")


class PointGoal(GoalOptions):
    """Walk to one point."""

    x: Metres
    y: Metres

    def points(self) -> list[tuple[float, float]]:
        return [(float(self.x), float(self.y))]


class WaypointGoal(GoalOptions):
    """Walk through waypoints, in order."""

    waypoints: list[Point] = Field(min_length=1, max_length=100)

    def points(self) -> list[tuple[float, float]]:
        return [(float(p[0]), float(p[1])) for p in self.waypoints]


def _goal_kind(value: Any) -> str:
    if isinstance(value, dict):
        return "waypoints" if "waypoints" in value else "point"
    return "waypoints" if isinstance(value, WaypointGoal) else "point"


#: A goal: ``{"x", "y"}`` or ``{"waypoints": [[x, y], ...]}`` (one of the two, never both), plus options.
GoalRequest = Annotated[Annotated[PointGoal, Tag("point")] | Annotated[WaypointGoal, Tag("waypoints")],
                        Discriminator(_goal_kind)]


class FitRequest(Strict):
    """Fit the coarse models from cycles of randomly chosen primitives (the paper: 50)."""

    cycles: Int = Field(50, ge=1, le=1000)
    seed: Seed = 0


class RewardWeights(Strict):
    """Reward weights of the primitive being trained, in daisyd's body frame: ``w1`` (forward, lateral,
    vertical), ``w2`` (roll, pitch, yaw), ``w3`` (joint speed, one value). Default: the paper's Table I
    preset for the backend (sim or hardware)."""

    w1: list[Weight] = Field(min_length=3, max_length=3)
    w2: list[Weight] = Field(min_length=3, max_length=3)
    w3: list[Weight] = Field(min_length=1, max_length=1)


class TrainRequest(Strict):
    """Train a primitive on the daemon's robot."""

    primitive: Literal["forward", "turn"]
    controller: Literal["sinusoid", "nn"] = "sinusoid"
    iterations: Int = Field(1, ge=1, le=500)
    seed: Seed = 0
    reward_weights: RewardWeights | None = None
    kl_weight: FiniteFloat | None = Field(None, ge=0.0, le=1e6, description="KL penalty to the previous policy (0 = off)")
    cycles_per_iteration: Annotated[int, Field(ge=1, le=100), BeforeValidator(_a_number)] | None = Field(
        None, description="default: the paper's, 10 (1,000 samples) in the simulator and 5 (500) on the hardware")
    updates_per_iteration: Annotated[int, Field(ge=0, le=20000), BeforeValidator(_a_number)] | None = Field(
        None, description="SAC gradient steps per iteration (default: the primitive's per sample collected, 3 for "
                          "forward and for turn)")
    episode_cycles: Int = Field(5, ge=1, le=1000, description="cycles between simulator resets")
    init_candidates: Annotated[int, Field(ge=1, le=20), BeforeValidator(_a_number)] | None = Field(
        None, description="initial policies drawn and validated before learning, the best kept (default: the "
                          "primitive's, 5; each costs a warm-up and the validation cycles)")
    symmetry: Literal["none", "mirror", "half_turn"] | None = Field(
        None, description="gait symmetry of the primitive (default for the sinusoid: mirror for forward, half_turn for "
                    "turn; none for the network)")


class SimResetRequest(Strict):
    """Put the simulated robot back, standing, at (x, y) facing ``yaw`` (rad)."""

    x: Metres = 0.0
    y: Metres = 0.0
    yaw: FiniteFloat = Field(0.0, ge=-2 * math.pi, le=2 * math.pi, description="heading (rad)")


class CircleObstacle(Strict):
    """A round keep-out zone: centre and radius (m, world frame)."""

    kind: Literal["circle"]
    x: Metres
    y: Metres
    radius: FiniteFloat = Field(gt=0.0, le=100.0, description="m")


class PolygonObstacle(Strict):
    """A polygonal keep-out zone: its vertices in order (either way round), simple (no edge crosses
    another; checked by the route, 422)."""

    kind: Literal["polygon"]
    vertices: list[Point] = Field(min_length=3, max_length=64)


#: A keep-out zone to add: ``{"kind": "circle", ...}`` or ``{"kind": "polygon", ...}``.
ObstacleRequest = Annotated[CircleObstacle | PolygonObstacle, Field(discriminator="kind")]
