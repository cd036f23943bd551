"""The primitive library: its versions, one version in full, the coarse-model table, and fitting it."""

from __future__ import annotations

import json
from typing import Any

from fastapi import APIRouter, HTTPException

from daisyd.daemon.deps import DaemonDep, TokenDep
from daisyd.daemon.jobs import FitJob
from daisyd.daemon.loop import Conflict
from daisyd.daemon.schemas import FitRequest, Id
from daisyd.library import current_version, list_versions

router = APIRouter(prefix="/api", tags=["library"])


@router.get("/library", summary="Library versions and the current one")
def versions(daemon: DaemonDep) -> dict[str, Any]:
    directory = daemon.config.library_dir
    out = []
    for v in list_versions(directory):
        data = json.loads((directory / "versions" / f"{v:04d}" / "library.json").read_text())
        out.append({"version": v, "created": data.get("created"), "primitives": list(data.get("primitives", {})),
                    "sections": list(data.get("sections", {}))})
    return {"current": current_version(directory) if out else None, "versions": out}


@router.get("/library/{version}", summary="One library version as saved (primitives, sections, provenance)")
def version(daemon: DaemonDep, version: Id) -> dict[str, Any]:
    path = daemon.config.library_dir / "versions" / f"{version:04d}" / "library.json"
    if not path.exists():
        raise HTTPException(404, f"no library version {version}")
    data: dict[str, Any] = json.loads(path.read_text())
    return data


@router.get("/models", summary="The current library's coarse models: per primitive, the pose change per cycle; "
                               "``stale``: why goals refuse them (null when they fit the primitives)")
def models(daemon: DaemonDep) -> dict[str, Any]:
    from daisyd.planner.coarse import SECTION, CoarseModels, stale_models_problem

    library = daemon.library.current()
    section = library.sections.get(SECTION)
    if section is None:
        return {"library_version": library.version, "models": None, "stale": None}
    try:
        stale = stale_models_problem(library, CoarseModels.from_section(section, order=library.names))
    except ValueError as e:
        stale = str(e)
    return {"library_version": library.version, **section, "stale": stale}


@router.post("/fit", dependencies=[TokenDep], status_code=201,
             summary="Fit the coarse models on this robot, then save them as a new library version")
def fit(daemon: DaemonDep, body: FitRequest | None = None) -> dict[str, Any]:
    body = body or FitRequest.model_validate({})
    library = daemon.library.current()
    if not [n for n, p in library.primitives.items() if p.kind != "stand"]:
        raise Conflict("the library holds no primitive that moves the robot: train one first")
    try:
        job = FitJob(daemon.jobs.ctx, {"cycles": body.cycles, "seed": body.seed})
    except (ValueError, KeyError) as e:
        raise HTTPException(422, str(e)) from None
    return daemon.jobs.start(job).summary()
