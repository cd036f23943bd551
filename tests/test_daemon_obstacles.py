"""Keep-out zones through the daemon's API: added, listed and removed with the token, built as solids on
the simulated Daisy, refused where they cannot be, and planned around by the goals dispatched."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from test_daemon_support import gait_library, in_process_daemon, wait_for

from daisyd.daemon.service import Daemon
from daisyd.obstacles import Circle, KeepOut, body_radius


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    d: Path = tmp_path_factory.mktemp("daemon-obstacles")
    gait_library(d / "library")
    # In process: the tests look at the solids in the daemon's own simulator.
    with in_process_daemon(d) as (_, c):
        yield c


def test_obstacles_are_added_listed_and_removed_with_the_token(client: TestClient) -> None:
    daemon: Daemon = client.app.state.daemon  # type: ignore[attr-defined]
    listed = client.get("/api/obstacles").json()
    assert listed["margin_m"] == 0.15  # [daemon] obstacle_margin_m's default
    assert listed["obstacles"] == [] and listed["body_radius_m"] == pytest.approx(body_radius(), abs=1e-3)
    assert listed["clearance_m"] == pytest.approx(listed["body_radius_m"] + listed["margin_m"], abs=1e-3)
    circle = {"kind": "circle", "x": 3.0, "y": 0.0, "radius": 0.4}
    assert client.post("/api/obstacles", json=circle, headers={"Authorization": ""}).status_code == 401
    assert client.delete("/api/obstacles", headers={"Authorization": ""}).status_code == 401
    r = client.post("/api/obstacles", json=circle)
    assert r.status_code == 201, r.text
    first = r.json()["id"]
    square = {"kind": "polygon", "vertices": [[-3.0, -3.0], [-2.0, -3.0], [-2.0, -2.0], [-3.0, -2.0]]}
    second = client.post("/api/obstacles", json=square).json()["id"]
    listed = client.get("/api/obstacles").json()["obstacles"]
    assert [o["id"] for o in listed] == [first, second]
    assert listed[0] == {"id": first, "kind": "circle", "x": 3.0, "y": 0.0, "radius": 0.4, "vertices": None}
    assert listed[1]["vertices"] == square["vertices"]
    assert len(daemon.backend.obstacles) == 2  # type: ignore[attr-defined]  # solids in the simulator
    assert client.delete(f"/api/obstacles/{first}").json() == {"removed": 1}
    assert client.delete(f"/api/obstacles/{first}").status_code == 404
    assert len(daemon.backend.obstacles) == 1  # type: ignore[attr-defined]
    assert client.delete("/api/obstacles").json() == {"removed": 1}
    assert client.get("/api/obstacles").json()["obstacles"] == []
    assert daemon.backend.obstacles == []  # type: ignore[attr-defined]


def test_zones_that_cannot_be_are_refused(client: TestClient) -> None:
    bow_tie = {"kind": "polygon", "vertices": [[0.0, 0.0], [2.0, 1.0], [2.0, 0.0], [0.0, 2.0]]}
    r = client.post("/api/obstacles", json=bow_tie)
    assert r.status_code == 422 and "simple" in r.json()["detail"]
    for bad in ({"kind": "circle", "x": 3.0, "y": 0.0, "radius": 0.0},
                {"kind": "circle", "x": 3.0, "y": 0.0},
                {"kind": "polygon", "vertices": [[0.0, 0.0], [1.0, 0.0]]},
                {"kind": "blob", "x": 1.0}):
        assert client.post("/api/obstacles", json=bad).status_code == 422
    over_the_robot = client.post("/api/obstacles", json={"kind": "circle", "x": 0.5, "y": 0.0, "radius": 0.3})
    assert over_the_robot.status_code == 422 and "the robot stands within" in over_the_robot.json()["detail"]
    assert client.get("/api/obstacles").json()["obstacles"] == []


def test_a_goal_inside_an_obstacle_is_a_422_and_one_behind_it_is_planned_around(client: TestClient) -> None:
    client.post("/api/enable")
    try:
        added = client.post("/api/obstacles", json={"kind": "circle", "x": 2.0, "y": 0.0, "radius": 0.3})
        assert added.status_code == 201
        inside = client.post("/api/goals", json={"x": 2.0, "y": 0.9})  # outside the zone, within the clearance
        assert inside.status_code == 422 and "inside a keep-out zone" in inside.json()["detail"]
        r = client.post("/api/goals", json={"x": 4.0, "y": 0.0})
        assert r.status_code == 201, r.text
        plan = wait_for(lambda: (lambda j: j if j["sequence"] else None)(client.get("/api/plan").json()), timeout=5.0)
        assert plan["obstacles"] == [{"id": added.json()["id"], "kind": "circle", "x": 2.0, "y": 0.0, "radius": 0.3}]
        keep = KeepOut([Circle(2.0, 0.0, 0.3)])
        assert keep.path_clear(np.asarray(plan["predicted"])[None])[0]
        # The zones of a running goal stay as they are.
        assert client.post("/api/obstacles", json={"kind": "circle", "x": -3.0, "y": 0.0, "radius": 0.3}) \
            .status_code == 409
        assert client.delete("/api/obstacles").status_code == 409
        assert client.post("/api/goals/cancel").status_code == 200
    finally:
        client.app.state.daemon.jobs.stop("test over")  # type: ignore[attr-defined]
        client.post("/api/disable")
    assert client.delete("/api/obstacles").json() == {"removed": 1}
