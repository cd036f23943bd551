"""Wire types of the HTTP API's answers (pydantic), so that the OpenAPI spec says what every route returns.

Each route names its model (``response_model``) and every status it can answer in ``responses``, each with
its body: :class:`Problem` (``{"detail": "why"}``) for 401, 403, 404, 409, 421, 429 and 503;
:class:`InvalidRequest` for 422, whose ``detail`` is either the list of fields that failed validation or,
where the route checked the request against the daemon's state (the configured area, the library's
primitive names), the sentence saying what is wrong.

A run's ``params`` and ``progress`` differ by kind of run (training, fitting, goal, playback): each kind
has its own models, and a run's answer is the union of the four told apart by ``kind``. Their keys are
optional, as a row saved before the run's first progress holds ``{}`` and one saved by an earlier version
lacks the keys added since; keys not listed here come through as they are (``additionalProperties``), so
that a new progress figure reaches the dashboard before it is described here. They answer exactly the keys
the run wrote: a missing key is left out, not written as null.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    TypeAdapter,
    model_serializer,
)

RunKind = Literal["train", "fit", "goal", "play", "recover"]
#: A route's ``responses``: per status, its body model and description.
Responses = dict[int | str, dict[str, Any]]


class Problem(BaseModel):
    """Why a request was refused."""

    detail: str


class ValidationIssue(BaseModel):
    """One field that failed validation (the offending input is not echoed back)."""

    loc: list[str | int] = Field(description="where: 'body', 'query', 'path', then the field's names or indexes")
    msg: str
    type: str


class InvalidRequest(BaseModel):
    """422: the fields that failed validation, or the reason a valid request cannot be done here."""

    detail: list[ValidationIssue] | str


def problem(description: str) -> dict[str, Any]:
    """An entry of a route's ``responses``: a status answered with :class:`Problem`."""
    return {"model": Problem, "description": description}


def binary(media_type: str, description: str) -> dict[str, Any]:
    """An entry of a route's ``responses``: a 200 whose body is a file of ``media_type`` (a JPEG, an MCAP
    recording), declared as OpenAPI's binary string so that clients generated from the spec read bytes."""
    return {"content": {media_type: {"schema": {"type": "string", "format": "binary"}}}, "description": description}


def _link(operation_id: str, description: str, **parameters: str) -> dict[str, Any]:
    return {"operationId": operation_id, "description": description, "parameters": parameters}


def links(status: int, *, run: str | None = None, version: str | None = None,
          obstacle: str | None = None) -> Responses:
    """An entry of a route's ``responses``: where its ``status`` answer leads (OpenAPI links, which a client
    may follow, schemathesis's stateful phase among them). Each argument is a JSON pointer into the body: a
    run id (to the run, its recording, its resumption), a library version, a keep-out zone's id."""
    out: dict[str, Any] = {}
    if run is not None:
        ref = f"$response.body#{run}"
        out |= {"GetRun": _link("get_run_api_runs__run_id__get", "the run", run_id=ref),
                "GetRunRecording": _link("run_recording_api_runs__run_id__recording_get", "its recording",
                                         run_id=ref),
                "ResumeRun": _link("resume_run_api_runs__run_id__resume_post",
                                   "resume it (training and fitting runs)", run_id=ref)}
    if version is not None:
        out["GetLibraryVersion"] = _link("version_api_library__version__get", "that library version",
                                         version=f"$response.body#{version}")
    if obstacle is not None:
        out["DeleteObstacle"] = _link("remove_obstacle_api_obstacles__obstacle_id__delete", "remove it",
                                      obstacle_id=f"$response.body#{obstacle}")
    return {status: {"links": out}}


#: 422 as the daemon's handler writes it (``daisyd.daemon.app``), replacing FastAPI's default schema.
INVALID: Responses = {422: {"model": InvalidRequest, "description": "invalid request"}}
NOT_FOUND: Responses = {404: problem("no such item")}
CONFLICT: Responses = {409: problem("conflicts with the robot's state or the run in progress")}


# -- health and status -------------------------------------------------------------------------------
class TaskStatus(BaseModel):
    name: str
    running: bool
    given_up: bool
    failures: int
    last_error: str | None


class Health(BaseModel):
    """Answered with 200 when healthy, 503 (same body) when not."""

    healthy: bool
    reason: str
    ticks: int
    enabled: bool
    estop: bool
    tasks: list[TaskStatus]


class AreaOut(BaseModel):
    """The configured area goals must lie in (world frame, m)."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float


class LoopStatus(BaseModel):
    """The control loop's timing over the pacer's window (the last 2,000 periods), in ms."""

    window: float = Field(description="periods in the window")
    mean_period_ms: float
    p50_error_ms: float
    p99_error_ms: float
    max_error_ms: float
    overruns: float | None = Field(None, description="ticks that ran past their period (null before the first)")
    healthy: bool
    reason: str
    ticks: int
    rate_hz: float
    scheduling: str
    last_tick_age_ms: float | None


class Stall(BaseModel):
    """A tick whose period error passed the stall threshold."""

    tick: int
    time: float = Field(description="UTC epoch s")
    error_ms: float
    playing: str | None
    work_before_ms: float
    calls_before_ms: float
    cpu_wait_ms: float | None = Field(None, description="how long of the late period the loop's thread was ready "
                                      "but waiting for a CPU (the kernel's schedstat); null where unknown")


class LoopHistogram(LoopStatus):
    bin_ms: float
    counts: list[int] = Field(description="ticks per bin of period error, up to the last bin used")
    last_bin_is_overflow: bool
    max_period_error_ms: float
    stalls: list[Stall]


class ClientStats(BaseModel):
    clients: int
    frames: int
    dropped_clients: int
    connected_total: int


class Plan(BaseModel):
    """A goal run's plan: its waypoints, the primitive sequence chosen and the poses it predicts."""

    state: str = Field(description="running, arrived, gave_up, stuck, diverging, damaged, stopped...")
    waypoints: list[list[float]] = Field(description="[x, y] (m, world frame)")
    index: int = Field(description="the waypoint walked to")
    distance_m: float | None
    cycles: int
    sequence: list[str] = Field(description="primitive names, first played next")
    predicted: list[list[float]] = Field(description="[x, y, yaw] (m, rad) now and after each primitive")
    path: list[list[float]] = Field(description="the last 200 tracked [x, y] (m)")
    reason: str = Field(description="why a run that did not arrive ended (empty otherwise)")
    obstacles: list[dict[str, Any]] = Field(default_factory=list,
                                            description="the keep-out zones the run plans around "
                                                        "(as GET /api/obstacles lists them)")
    adapted: dict[str, Any] | None = Field(
        None, description="the coarse models adapted by the cycles walked: updates, and per primitive the cycles, "
                          "fitted and adapted mean, drift, spread and standard error ([dx m, dy m, dyaw rad]); null "
                          "when the run does not adapt")
    damage: dict[str, Any] | None = Field(
        None, description="state damaged: the dead joint that ended the walk (joint, cause fault/limp/locked, t, "
                          "tick, message, after_cycles)")


class AsWritten(BaseModel):
    """An object of a run as the daemon wrote it: every key optional, the keys it lacks left out of the
    answer (not written as null), keys not declared kept."""

    model_config = ConfigDict(extra="allow")

    # No return annotation: pydantic then keeps each model's own schema for its answers (an annotation
    # would replace it in the spec).
    @model_serializer(mode="wrap")
    def _as_written(self, handler: SerializerFunctionWrapHandler):
        data = handler(self)
        given = self.model_fields_set | set(self.model_extra or {})
        return {k: v for k, v in data.items() if k in given}


# -- what each kind of run was started with ----------------------------------------------------------
class TrainParams(AsWritten):
    """A training run's request (``POST /api/train``), with ``cycles_per_iteration`` filled in."""

    primitive: Literal["forward", "turn"] | None = None
    controller: Literal["sinusoid", "nn"] | None = None
    iterations: int | None = None
    seed: int | None = None
    reward_weights: dict[str, list[float]] | None = Field(None, description="w1, w2, w3 (null: the preset)")
    kl_weight: float | None = None
    cycles_per_iteration: int | None = None
    updates_per_iteration: int | None = None
    episode_cycles: int | None = None
    init_candidates: int | None = None
    symmetry: Literal["none", "mirror", "half_turn"] | None = None


class FitParams(AsWritten):
    cycles: int | None = None
    seed: int | None = None


class GoalParams(AsWritten):
    """A goal run's request, with the keep-out zones it plans around."""

    waypoints: list[list[float]] | None = Field(None, description="[x, y] (m, world frame)")
    tolerance_m: float | None = None
    max_cycles: int | None = None
    horizon: int | None = None
    orientation_weight: float | None = None
    adapt: bool | None = None
    obstacles: list[dict[str, Any]] | None = Field(None, description="as GET /api/obstacles lists them")
    obstacle_margin_m: float | None = None


class PlayParams(AsWritten):
    primitive: str | None = None
    cycles: int | None = None
    period_s: float | None = Field(None, description="cycle period (s)")


class RecoverParams(AsWritten):
    """A recovery's request (``POST /api/recover``), with the simulator's friction and the library version
    it started from."""

    dead_joint: str | None = Field(None, description="NAME:limp or NAME:locked")
    max_samples: int | None = None
    fit_cycles: int | None = None
    max_iterations: int | None = None
    cycles_per_iteration: int | None = None
    validation_cycles: int | None = None
    validation_warmup_cycles: int | None = None
    seed: int | None = None
    friction: float | None = None
    from_version: int | None = None


# -- each kind of run's progress ---------------------------------------------------------------------
class RecoverProgress(AsWritten):
    """A recovery's progress: its steps, the re-training in progress, and once done the samples it played on
    the damaged robot, what it re-trained and the library version it saved."""

    state: str | None = Field(None, description="starting, running, then done, stopped or failed")
    message: str | None = Field(None, description="the step in progress, as a sentence")
    log: list[str] | None = Field(None, description="every step so far")
    samples: int | None = Field(None, description="samples played on the damaged robot in all (once done)")
    max_samples: int | None = None
    training: dict[str, Any] | None = Field(None, description="the primitive being re-trained: its iteration, "
                                                              "iterations and samples")
    carried: dict[str, bool] | None = Field(None, description="per primitive, whether it carried the damaged "
                                                              "robot before re-training")
    retrained: list[str] | None = None
    kept: dict[str, str] | None = Field(None, description="per re-trained primitive: retrained or start")
    samples_by_step: dict[str, int] | None = None
    healthy: dict[str, list[float]] | None = Field(None, description="mean [dx m, dy m, dyaw rad] per cycle")
    damaged: dict[str, list[float]] | None = None
    recovered: dict[str, list[float]] | None = None
    library_version: int | None = Field(None, description="the version the recovered library was saved as")


class MotorCareOut(BaseModel):
    """Per motor (lists in ``joints`` order) over a training run: the latest and peak temperature (deg C,
    null where not reported), the work (J) and the heating integral (N^2 m^2 s)."""

    model_config = ConfigDict(extra="allow")

    pause_above_c: float
    resume_below_c: float
    joints: list[str]
    temperature_c: list[float | None]
    peak_c: list[float | None]
    work_j: list[float]
    heat_nm2s: list[float]
    seconds: float


class Cooling(BaseModel):
    """The rests a training run took to cool its motors: how many, and how long in all (s)."""

    model_config = ConfigDict(extra="allow")

    pauses: int
    seconds: float


class TrainProgress(AsWritten):
    """A training run's progress; ``event`` and the figures after it from the first cycle on."""

    state: str | None = Field(None, description="starting, running, then done, stopped or failed")
    primitive: str | None = None
    event: Literal["cycle", "update", "validation"] | None = Field(None, description="what the figures are after")
    samples: int | None = None
    iteration: int | None = None
    iterations: int | None = None
    cycles_in_iteration: int | None = None
    last_return: float | None = Field(None, description="mean per-sample reward of the iteration so far")
    speed: float | None = Field(None, description="forward speed (m/s) or clockwise turn (rad/cycle)")
    curve: list[tuple[int, float]] | None = Field(None, description="[samples, return] after each update "
                                                                    "(the last 500)")
    library_version: int | None = Field(None, description="the version the trained primitive was saved as")
    waiting_for: str | None = Field(None, description="what the run waits for (empty while it runs): the reset "
                                                      "walk, the operator (POST /api/train/continue), cooling")
    operator_calls: int | None = None
    motors: MotorCareOut | None = None
    cooling: Cooling | None = None


class FitProgress(AsWritten):
    state: str | None = None
    played: int | None = Field(None, description="cycles played")
    tracked: int | None = Field(None, description="cycles played with the pose tracked")
    of: int | None = Field(None, description="cycles asked for")
    done: bool | None = None
    library_version: int | None = Field(None, description="the version the models were saved as (once done)")


class GoalProgress(AsWritten):
    """A goal run's progress: the fields of its plan (see :class:`Plan`)."""

    state: str | None = Field(None, description="running, arrived, gave_up, stuck, diverging, damaged, "
                                                "stopped...")
    waypoints: list[list[float]] | None = None
    index: int | None = None
    distance_m: float | None = None
    cycles: int | None = None
    sequence: list[str] | None = None
    predicted: list[list[float]] | None = None
    path: list[list[float]] | None = None
    reason: str | None = None
    obstacles: list[dict[str, Any]] | None = None
    adapted: dict[str, Any] | None = None
    damage: dict[str, Any] | None = None


class Displacement(BaseModel):
    """Body-frame pose change from the first cycle's start to the last cycle's end (m, m, rad)."""

    dx_m: float
    dy_m: float
    dyaw_rad: float


class PlayProgress(AsWritten):
    state: str | None = None
    cycles: int | None = Field(None, description="cycles played")
    of: int | None = Field(None, description="cycles asked for")
    primitive: str | None = None
    displacement: Displacement | None = Field(None, description="from the first tracked cycle on")


# -- runs as the daemon holds them -------------------------------------------------------------------
class RunSummaryBase(BaseModel):
    run_id: int
    error: str | None


class TrainRunSummary(RunSummaryBase):
    kind: Literal["train"]
    params: TrainParams
    progress: TrainProgress


class FitRunSummary(RunSummaryBase):
    kind: Literal["fit"]
    params: FitParams
    progress: FitProgress


class GoalRunSummary(RunSummaryBase):
    kind: Literal["goal"]
    params: GoalParams
    progress: GoalProgress


class PlayRunSummary(RunSummaryBase):
    kind: Literal["play"]
    params: PlayParams
    progress: PlayProgress


class RecoverRunSummary(RunSummaryBase):
    kind: Literal["recover"]
    params: RecoverParams
    progress: RecoverProgress


#: A run as the daemon holds it while (or after) it runs, of any kind.
RunSummary = Annotated[TrainRunSummary | FitRunSummary | GoalRunSummary | PlayRunSummary | RecoverRunSummary,
                       Field(discriminator="kind")]


class TrainRunStatus(TrainRunSummary):
    active: bool = Field(description="false once it has ended")


class FitRunStatus(FitRunSummary):
    active: bool = Field(description="false once it has ended")


class GoalRunStatus(GoalRunSummary):
    active: bool = Field(description="false once it has ended")


class PlayRunStatus(PlayRunSummary):
    active: bool = Field(description="false once it has ended")


class RecoverRunStatus(RecoverRunSummary):
    active: bool = Field(description="false once it has ended")


#: The run in progress, or the last one, of any kind.
JobStatus = Annotated[TrainRunStatus | FitRunStatus | GoalRunStatus | PlayRunStatus | RecoverRunStatus,
                      Field(discriminator="kind")]


class Status(BaseModel):
    """Everything at a glance."""

    version: str
    backend: Literal["sim", "hardware", "hebi"]
    enabled: bool
    uptime_s: float
    camera: bool
    area: AreaOut
    loop: LoopStatus
    estop: bool
    job: JobStatus | None
    plan: Plan | None
    clients: ClientStats
    library_version: int | None


# -- the robot ---------------------------------------------------------------------------------------
class Pose6(BaseModel):
    """Body pose, world frame (m, rad)."""

    x: float
    y: float
    z: float
    roll: float
    pitch: float
    yaw: float


class RobotStateOut(BaseModel):
    """The latest tick. Joint arrays: 18 values in ``joints`` order."""

    tick: int
    t: float = Field(description="the backend's time (s)")
    enabled: bool
    estop: bool
    pose: Pose6
    pose_valid: bool
    joints: list[str]
    q: list[float] = Field(description="joint angles (rad)")
    qd: list[float] = Field(description="joint speeds (rad/s)")
    command: list[float] = Field(description="commanded joint speeds (rad/s)")
    primitive: str
    phase: float
    faults: list[str]


class Enabled(BaseModel):
    enabled: bool


class Estop(BaseModel):
    estop: bool
    enabled: bool


class PlanarPose(BaseModel):
    x: float
    y: float
    yaw: float


class Placed(BaseModel):
    enabled: bool
    pose: PlanarPose


# -- runs, events, goals -----------------------------------------------------------------------------
class RunRow(BaseModel):
    """A row of the runs table, less what differs by kind."""

    id: int
    status: str = Field(description="running, done, stopped, failed or interrupted")
    run_dir: str | None
    error: str | None
    resumed_from: int | None
    created: float = Field(description="UTC epoch s")
    updated: float
    ended: float | None


class TrainRun(RunRow):
    kind: Literal["train"]
    params: TrainParams
    progress: TrainProgress = Field(description="the latest progress saved")


class FitRun(RunRow):
    kind: Literal["fit"]
    params: FitParams
    progress: FitProgress = Field(description="the latest progress saved")


class GoalRun(RunRow):
    kind: Literal["goal"]
    params: GoalParams
    progress: GoalProgress = Field(description="the latest progress saved")


class PlayRun(RunRow):
    kind: Literal["play"]
    params: PlayParams
    progress: PlayProgress = Field(description="the latest progress saved")


class RecoverRun(RunRow):
    kind: Literal["recover"]
    params: RecoverParams
    progress: RecoverProgress = Field(description="the latest progress saved")


#: A row of the runs table, of any kind.
RunRecord = Annotated[TrainRun | FitRun | GoalRun | PlayRun | RecoverRun, Field(discriminator="kind")]

RUN_RECORD: TypeAdapter[TrainRun | FitRun | GoalRun | PlayRun | RecoverRun] = TypeAdapter(RunRecord)
RUN_SUMMARY: TypeAdapter[TrainRunSummary | FitRunSummary | GoalRunSummary | PlayRunSummary | RecoverRunSummary] = \
    TypeAdapter(RunSummary)
JOB_STATUS: TypeAdapter[TrainRunStatus | FitRunStatus | GoalRunStatus | PlayRunStatus | RecoverRunStatus] = \
    TypeAdapter(JobStatus)


class EventOut(BaseModel):
    id: int
    t: float = Field(description="UTC epoch s")
    level: Literal["info", "warning", "error"]
    kind: str
    message: str
    data: dict[str, Any]


class GoalStarted(GoalRunSummary):
    plan: Plan


class GoalRecord(BaseModel):
    """A row of the goals table."""

    id: int
    run_id: int | None
    waypoints: list[list[float]]
    tolerance_m: float
    status: str
    reached: bool | None
    final_distance_m: float | None
    cycles: int | None
    path: list[list[float]]
    created: float
    ended: float | None


class GoalPlan(Plan):
    run_id: int
    active: bool


# -- the library -------------------------------------------------------------------------------------
class LibraryVersionInfo(BaseModel):
    version: int
    created: str | None
    primitives: list[str]
    sections: list[str]


class LibraryIndex(BaseModel):
    current: int | None
    versions: list[LibraryVersionInfo]


class LibraryDocument(BaseModel):
    """One library version as saved (``library.json``); keys a later format adds come through as they are."""

    model_config = ConfigDict(extra="allow")

    format: int
    version: int | None = None
    created: str | None = None
    primitives: dict[str, dict[str, Any]] = Field(description="per name: kind and parameters")
    sections: dict[str, Any] = Field(description="timing, coarse_models...")
    provenance: dict[str, Any]


class CoarseModel(BaseModel):
    """One primitive's pose change over a cycle: mean and std of [dx, dy, dyaw] (m, m, rad)."""

    model_config = ConfigDict(extra="allow")

    mean: list[float]
    std: list[float] | None = None
    cycles: int
    after: dict[str, dict[str, Any]] | None = Field(None, description="the same, per primitive played before")


class CoarseModelsOut(BaseModel):
    """The current library's coarse models (``models`` null when none are fitted)."""

    model_config = ConfigDict(extra="allow")

    library_version: int | None
    models: dict[str, CoarseModel] | None
    stale: str | None = Field(description="why goals refuse these models (null when they fit the primitives)")
    frame: str | None = None
    period_s: float | None = None
    info: dict[str, Any] | None = None
    fitted_on: dict[str, str] | None = Field(None, description="per primitive, the fingerprint fitted on")
    left_out: list[str] = Field(default_factory=list, description=(
        "primitives goals do not plan with: a recovery found them driving a healthy joint past the hardware's "
        "overspeed trip on the damaged robot"))


class AdaptedModelsOut(BaseModel):
    """The last goal run's adapted coarse models."""

    run_id: int
    active: bool
    library_version: int | None = Field(description="the library version the run walked with")
    adapted: dict[str, Any] | None = Field(description="as the plan's ``adapted``; null when the run does not adapt")


class AdaptedModelsSaved(BaseModel):
    """Adapted coarse models saved as a new library version."""

    run_id: int
    library_version: int = Field(description="the new version")
    from_version: int | None = Field(description="the version the run walked with, left as it was")
    adapted: dict[str, Any]


class WsTicket(BaseModel):
    """A one-use pass for the WebSocket: ``/ws?ticket=TICKET`` within ``expires_in_s``."""

    ticket: str
    expires_in_s: float


#: What any route can answer before it runs: another host name (``daisyd.daemon.origin``), a query
#: parameter given twice (``daisyd.daemon.routing``).
EVERY_ROUTE: Responses = {
    421: problem("the request named a host this daemon does not answer to ([daemon] allowed_hosts)"),
    **INVALID,
}
#: What any command (POST) can answer besides: a body that cannot be read or is too large, a page of
#: another origin.
COMMAND: Responses = {
    400: problem("the body could not be read (not JSON in the declared encoding)"),
    403: problem("sent by a page of another origin"),
    413: problem("the request body is too large"),
}


# -- obstacles ---------------------------------------------------------------------------------------
class ObstacleOut(BaseModel):
    """A keep-out zone (m, world frame): a circle (``x``, ``y``, ``radius``) or a polygon (``vertices``)."""

    id: int
    kind: Literal["circle", "polygon"]
    x: float | None = None
    y: float | None = None
    radius: float | None = None
    vertices: list[list[float]] | None = None


class ObstacleList(BaseModel):
    """The keep-out zones goals plan around, and the clearance the body keeps from them."""

    obstacles: list[ObstacleOut]
    body_radius_m: float = Field(description="the standing robot's footprint radius")
    margin_m: float = Field(description="added to the body radius")
    clearance_m: float = Field(description="the least distance from the body centre to a zone a plan allows")


class ObstaclesCleared(BaseModel):
    removed: int
