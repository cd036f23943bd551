"""The daemon adapts its coarse models while walking to a goal, shows their drift, and saves them as a new
library version without overwriting any (in process, on the simulated Daisy)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from test_daemon_support import gait_library, in_process_daemon, wait_for


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    d = tmp_path_factory.mktemp("daemon-adapt")
    gait_library(d / "library")
    with in_process_daemon(d) as (_, c):
        yield c


def _walk(c: TestClient, **options: object) -> dict:  # type: ignore[type-arg]
    c.post("/api/enable")
    r = c.post("/api/goals", json={"x": 3.0, "y": 0.0, "max_cycles": 3, **options})
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    return wait_for(lambda: (lambda j: j if j["status"] == "done" else None)(c.get(f"/api/runs/{run_id}").json()),
                    timeout=25.0)  # type: ignore[no-any-return]


def test_the_daemon_adapts_by_default_and_saves_a_new_version_without_overwriting(client: TestClient) -> None:
    c = client
    library_dir = Path(c.app.state.daemon.config.library_dir)  # type: ignore[attr-defined]
    before = c.get("/api/library").json()
    current = before["current"]
    saved = (library_dir / "versions" / f"{current:04d}" / "library.json").read_bytes()
    run = _walk(c)
    adapted = run["progress"]["adapted"]
    assert adapted is not None and adapted["updates"] >= 2
    assert adapted["models"]["forward"]["cycles"] >= 1
    shown = c.get("/api/models/adapted").json()
    assert shown["run_id"] == run["id"] and shown["library_version"] == current
    assert shown["adapted"]["models"]["forward"]["mean"] == adapted["models"]["forward"]["mean"]
    r = c.post("/api/models/adapted")
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["from_version"] == current and body["library_version"] == current + 1
    # Nothing overwritten: the version walked with is byte for byte as it was, the new one holds the adapted models.
    assert (library_dir / "versions" / f"{current:04d}" / "library.json").read_bytes() == saved
    after = c.get("/api/library").json()
    assert after["current"] == current + 1 and len(after["versions"]) == len(before["versions"]) + 1
    models = c.get("/api/models").json()
    assert models["library_version"] == current + 1 and models["stale"] is None
    assert models["info"]["adapted"]["cycles"]["forward"] == adapted["models"]["forward"]["cycles"]
    for i, v in enumerate(adapted["models"]["forward"]["mean"]):
        assert models["models"]["forward"]["mean"][i] == pytest.approx(v, abs=1e-4)
    assert any(e["kind"] == "models_adapted_saved" for e in c.get("/api/events").json())
    # Saved once: the run began on a version that is no longer the newest, so a second save is refused.
    assert c.post("/api/models/adapted").status_code == 409


def test_a_goal_without_adaptation_keeps_the_models_and_has_nothing_to_save(client: TestClient) -> None:
    c = client
    models = c.get("/api/models").json()["models"]
    run = _walk(c, adapt=False)
    assert run["progress"]["adapted"] is None
    assert c.get("/api/models/adapted").json()["adapted"] is None
    r = c.post("/api/models/adapted")
    assert r.status_code == 409 and "does not adapt" in r.text
    assert c.get("/api/models").json()["models"] == models
    assert c.post("/api/goals", json={"x": 1.0, "y": 0.0, "adapt": "yes"}).status_code == 422
