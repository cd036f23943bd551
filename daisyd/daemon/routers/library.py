"""The primitive library: its versions, one version in full, the coarse-model table, and fitting it."""

from __future__ import annotations

import json

from fastapi import APIRouter, HTTPException

from daisyd.daemon.deps import AUTH, DaemonDep, ReadDep, TokenDep
from daisyd.daemon.jobs import FitJob
from daisyd.daemon.loop import Conflict
from daisyd.daemon.responses import (
    COMMAND,
    CONFLICT,
    INVALID,
    NOT_FOUND,
    AdaptedModelsOut,
    AdaptedModelsSaved,
    CoarseModelsOut,
    FitRunSummary,
    LibraryDocument,
    LibraryIndex,
    links,
)
from daisyd.daemon.schemas import FitRequest, Id
from daisyd.library import current_version, list_versions

router = APIRouter(prefix="/api", tags=["library"])


@router.get("/library", dependencies=[ReadDep], responses={**AUTH, **links(200, version="/versions/0/version")},
            summary="Library versions and the current one")
def versions(daemon: DaemonDep) -> LibraryIndex:
    directory = daemon.config.library_dir
    out = []
    for v in list_versions(directory):
        data = json.loads((directory / "versions" / f"{v:04d}" / "library.json").read_text())
        out.append({"version": v, "created": data.get("created"), "primitives": list(data.get("primitives", {})),
                    "sections": list(data.get("sections", {}))})
    return LibraryIndex.model_validate({"current": current_version(directory) if out else None, "versions": out})


@router.get("/library/{version}", dependencies=[ReadDep], responses={**AUTH, **NOT_FOUND},
            summary="One library version as saved (primitives, sections, provenance)")
def version(daemon: DaemonDep, version: Id) -> LibraryDocument:
    path = daemon.config.library_dir / "versions" / f"{version:04d}" / "library.json"
    if not path.exists():
        raise HTTPException(404, f"no library version {version}")
    return LibraryDocument.model_validate_json(path.read_text())


@router.get("/models", dependencies=[ReadDep], responses=AUTH,
            summary="The current library's coarse models: per primitive, the pose change per cycle; "
                    "``stale``: why goals refuse them (null when they fit the primitives); ``left_out``: the "
                    "primitives goals do not plan with")
def models(daemon: DaemonDep) -> CoarseModelsOut:
    from daisyd.planner.coarse import SECTION, CoarseModels, stale_models_problem, unsafe_primitives

    library = daemon.library.current()
    section = library.sections.get(SECTION)
    if section is None:
        return CoarseModelsOut.model_validate({"library_version": library.version, "models": None, "stale": None})
    try:
        stale = stale_models_problem(library, CoarseModels.from_section(section, order=library.names))
    except ValueError as e:
        stale = str(e)
    return CoarseModelsOut.model_validate({"library_version": library.version, **section, "stale": stale,
                                           "left_out": list(unsafe_primitives(library))})


@router.get("/models/adapted", dependencies=[ReadDep], responses={**AUTH, **NOT_FOUND, **links(200, run="/run_id")},
            summary="The current (or last) goal run's coarse models as adapted by the cycles it walked: per "
                    "primitive the drift from the fitted model")
def adapted_models(daemon: DaemonDep) -> AdaptedModelsOut:
    job = daemon.goal_job()
    if job is None:
        raise HTTPException(404, "no goal since the daemon started")
    return AdaptedModelsOut.model_validate({"run_id": job.run_id, "active": daemon.jobs.is_active(job),
                                            "library_version": job.library.version, "adapted": job.plan()["adapted"]})


@router.post("/models/adapted", dependencies=[TokenDep], status_code=201,
             responses={**AUTH, **COMMAND, **NOT_FOUND, **CONFLICT,
                        **links(201, run="/run_id", version="/library_version")},
             summary="Save the current (or last) goal run's adapted coarse models as a new library version (nothing "
                     "overwritten; 409 when the run does not adapt, has adapted nothing yet, or another version was "
                     "saved since it began)")
def save_adapted_models(daemon: DaemonDep) -> AdaptedModelsSaved:
    job = daemon.goal_job()
    if job is None:
        raise HTTPException(404, "no goal since the daemon started")
    version, adapted = job.save_adapted()
    daemon.jobs.ctx.events.post("models_adapted_saved", f"adapted coarse models of goal run {job.run_id} saved as "
                                f"library version {version} ({adapted['updates']} cycles)", run_id=job.run_id,
                                library_version=version)
    return AdaptedModelsSaved.model_validate({"run_id": job.run_id, "library_version": version,
                                              "from_version": job.library.version, "adapted": adapted})


@router.post("/fit", dependencies=[TokenDep], status_code=201,
             responses={**AUTH, **COMMAND, **INVALID, **CONFLICT, **links(201, run="/run_id")},
             summary="Fit the coarse models on this robot, then save them as a new library version (409 while "
                     "another run is active, with the robot disabled or no primitive that moves)")
def fit(daemon: DaemonDep, body: FitRequest | None = None) -> FitRunSummary:
    body = body or FitRequest.model_validate({})
    library = daemon.library.current()
    if not [n for n, p in library.primitives.items() if p.kind != "stand"]:
        raise Conflict("the library holds no primitive that moves the robot: train one first")
    try:
        job = FitJob(daemon.jobs.ctx, {"cycles": body.cycles, "seed": body.seed})
    except (ValueError, KeyError) as e:
        raise HTTPException(422, str(e)) from None
    return FitRunSummary.model_validate(daemon.jobs.start(job).summary())
