"""POST /api/recover through the real app: a daemon whose simulated robot has a limp front-left shoulder
recovers its library on a tiny budget, the result saved as a new version that becomes the current one."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from test_daemon_support import in_process_daemon, wait_for

from daisyd.daemon.config import load_config
from daisyd.daemon.service import Daemon

#: The smallest recovery that still re-trains: a settling and a fitted cycle of each of the 4 primitives, one
#: iteration of 3 training cycles and 1 validation cycle, and a settling and a fitted cycle of forward if the
#: iteration is kept (1,200 or 1,400 samples).
TINY = {"max_samples": 1600, "fit_cycles": 1, "max_iterations": 1, "cycles_per_iteration": 3,
        "validation_cycles": 1, "validation_warmup_cycles": 0}


@pytest.fixture(scope="module")
def damaged(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Daemon, TestClient]]:
    d = tmp_path_factory.mktemp("daemon-recovery")
    config = d / "daisyd.toml"
    config.write_text('[sim]\ndead_joint = "front_left_shoulder:limp"\n')
    with in_process_daemon(d / "data", config) as (daemon, client):
        yield daemon, client


@pytest.fixture(autouse=True)
def idle(damaged: tuple[Daemon, TestClient]) -> Iterator[None]:
    yield
    daemon = damaged[0]
    daemon.jobs.stop("test over")
    daemon.runner.disable()


def _versions(c: TestClient) -> dict[str, Any]:
    r = c.get("/api/library")
    assert r.status_code == 200, r.text
    return dict(r.json())


def test_the_sim_config_names_a_dead_joint_and_refuses_an_unknown_one(tmp_path: Path) -> None:
    config = tmp_path / "bad.toml"
    config.write_text('[sim]\ndead_joint = "front_left_wing"\n')
    with pytest.raises(ValueError, match="unknown joint 'front_left_wing'"):
        load_config(config, data_dir=str(tmp_path))
    config.write_text('[sim]\ndead_joint = "back_right_elbow:stuck"\n')
    with pytest.raises(ValueError, match="unknown dead-joint mode 'stuck'"):
        load_config(config, data_dir=str(tmp_path))


def test_refusals(damaged: tuple[Daemon, TestClient]) -> None:
    daemon, c = damaged
    assert daemon.backend.dead_joint is not None  # type: ignore[attr-defined]
    assert daemon.backend.dead_joint.to_text() == "front_left_shoulder:limp"  # type: ignore[attr-defined]
    before = _versions(c)
    # The module's daemon is shared: a recovery of another test may have run on it before this one.
    last = c.get("/api/recover")
    body = {"joint": "front_left_shoulder", **TINY}
    no_token = c.post("/api/recover", json=body, headers={"Authorization": ""})
    assert no_token.status_code == 401
    r = c.post("/api/recover", json={**body, "joint": "front_left_wing"})
    assert r.status_code == 422 and "no joint 'front_left_wing'" in r.json()["detail"]
    r = c.post("/api/recover", json={**body, "mode": "stuck"})
    assert r.status_code == 422
    r = c.post("/api/recover", json=body)
    assert r.status_code == 409 and "disabled" in r.json()["detail"]
    c.post("/api/enable")
    r = c.post("/api/recover", json={**body, "max_samples": 300})
    assert r.status_code == 422 and "re-fit alone takes 800 samples" in r.json()["detail"]
    after = c.get("/api/recover")  # nothing ran: what it reports is what it reported before
    assert after.status_code == last.status_code and (after.status_code == 404 or after.json() == last.json())
    assert _versions(c) == before


def test_a_stopped_recovery_saves_nothing(damaged: tuple[Daemon, TestClient]) -> None:
    _, c = damaged
    before = _versions(c)
    c.post("/api/enable")
    # The limp front shoulder: its forward is re-trained, so the stop lands while the run works (a
    # recovery that only re-fits can end before the stop reaches it).
    r = c.post("/api/recover", json={"joint": "front_left_shoulder", "mode": "limp", **TINY})
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    assert c.post("/api/runs/stop").status_code == 200
    run = wait_for(lambda: (lambda j: j if j["status"] != "running" else None)(c.get(f"/api/runs/{run_id}").json()),
                   timeout=120)
    assert run["status"] == "stopped" and run["kind"] == "recover"
    assert run["params"]["dead_joint"] == "front_left_shoulder:limp"
    assert _versions(c) == before


def test_recovery_end_to_end(damaged: tuple[Daemon, TestClient]) -> None:
    daemon, c = damaged
    before = _versions(c)
    start = before["current"]
    old = c.get(f"/api/library/{start}").json()
    c.post("/api/enable")
    r = c.post("/api/recover", json={"joint": "front_left_shoulder", **TINY})
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    assert r.json()["params"]["dead_joint"] == "front_left_shoulder:limp"
    assert r.json()["params"]["from_version"] == start
    again = c.post("/api/recover", json={"joint": "front_left_shoulder", **TINY})
    assert again.status_code == 409 and "in progress" in again.json()["detail"]
    active = c.get("/api/runs/active")
    assert active.status_code == 200 and active.json()["kind"] == "recover", active.text
    assert c.get("/api/status").json()["job"]["kind"] == "recover"

    # Nice-15 tests on a loaded machine: the SAC update of 900 steps alone can take minutes.
    status = wait_for(lambda: (lambda j: j if not j["active"] else None)(c.get("/api/recover").json()), timeout=900,
                      interval=0.5)
    assert status["error"] is None, status["error"]
    p = status["progress"]
    assert p["state"] == "done"
    # Turn right strikes past the margin, but the budget gives it no iteration beside its re-fits and tucked
    # starts; forward gets one. Turn left, past it too, is played tucked.
    assert p["carried"]["forward"] is False and p["retrained"] == ["forward"]
    assert p["carried"]["turn_right"] is False and p["carried"]["turn_left"] is False
    refit = {"refit": 200} if p["kept"]["forward"] == "retrained" else {}  # only a kept iteration is re-fitted
    assert p["samples_by_step"] == {"fit": 800, "tuck:turn_left": 200, "train:forward": 400, **refit}
    assert p["samples"] == 1400 + sum(refit.values()) <= TINY["max_samples"]
    assert p["training"]["primitive"] == "forward" and p["training"]["samples"] == 400
    assert any("re-training forward" in m for m in p["log"])

    # One new version, the current one; the one it started from is as it was.
    after = _versions(c)
    assert [v["version"] for v in after["versions"]] == [v["version"] for v in before["versions"]] + [start + 1]
    assert after["current"] == p["library_version"] == start + 1
    assert c.get(f"/api/library/{start}").json() == old
    saved = c.get(f"/api/library/{start + 1}").json()
    assert saved["provenance"]["recovery"]["run_id"] == run_id
    assert saved["provenance"]["recovery"]["from_version"] == start
    assert saved["provenance"]["recovery"]["samples"] == p["samples"]
    models = c.get("/api/models").json()
    assert models["library_version"] == start + 1 and models["stale"] is None
    assert models["info"]["dead_joint"] == "front_left_shoulder:limp"

    events = c.get("/api/events", params={"limit": 200}).json()
    mine = [e for e in events if e.get("data", {}).get("run_id") == run_id]
    kinds = {e["kind"] for e in mine}
    assert {"run_started", "recovery_step", "library_recovered", "run_ended"} <= kinds, kinds
    # Every primitive's joint speeds on the damaged robot; a primitive past the hardware's trip is warned of.
    assert set(p["joint_speeds"]) == set(saved["primitives"])
    assert p["past_trip"] == [n for n, v in p["joint_speeds"].items() if v["ratio"] > 2.0]
    assert ("recovery_overspeed" in kinds) == bool(p["past_trip"])
    # Goals do not plan with what would trip the robot.
    assert models["left_out"] == p["past_trip"] == saved["provenance"]["recovery"]["past_trip"]
    run = c.get(f"/api/runs/{run_id}").json()
    assert run["status"] == "done" and run["progress"]["library_version"] == start + 1
    assert daemon.library.current().version == start + 1


def test_a_goal_walk_ends_on_the_dead_joint_and_says_how_to_go_on(damaged: tuple[Daemon, TestClient]) -> None:
    """The limp shoulder is found within the walk's first cycles: the run ends failed in state damaged, the
    robot stands (no run active), and a joint_dead event names the joint and the recovery to ask for."""
    _, c = damaged
    c.post("/api/enable")
    r = c.post("/api/goals", json={"x": 3.0, "y": 0.0, "max_cycles": 30})
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    run = wait_for(lambda: (lambda j: j if j["status"] != "running" else None)(c.get(f"/api/runs/{run_id}").json()),
                   timeout=60.0)
    assert run["status"] == "failed", run
    progress = run["progress"]
    assert progress["state"] == "damaged" and progress["sequence"] == [], progress
    damage = progress["damage"]
    assert (damage["joint"], damage["cause"]) == ("front_left_shoulder", "limp") and damage["after_cycles"] <= 3
    assert progress["cycles"] <= damage["after_cycles"] + 1  # not a cycle more than the one cut
    active = c.get("/api/runs/active").json()
    assert active["run_id"] == run_id and active["active"] is False, active
    assert 'POST /api/recover {"joint": "front_left_shoulder", "mode": "limp"}' in active["error"]
    event = wait_for(lambda: [e for e in c.get("/api/events").json() if e["kind"] == "joint_dead"], timeout=5.0)[0]
    assert event["level"] == "error" and event["data"]["joint"] == "front_left_shoulder"
    assert 'POST /api/recover {"joint": "front_left_shoulder", "mode": "limp"}' in event["message"]
    assert c.get("/api/plan").json()["state"] == "damaged"


def test_on_the_control_core_a_goal_walk_ends_on_the_dead_joint_too(tmp_path: Path) -> None:
    """The daemon's default: the loop in the control core's process, its ticks reaching the goal run's
    detector over the core's connection. The limp shoulder ends the walk there as it does in-process."""
    config = tmp_path / "daisyd.toml"
    config.write_text('[sim]\ndead_joint = "front_left_shoulder:limp"\n')
    with in_process_daemon(tmp_path / "data", config, control_process=True) as (_, c):
        assert c.post("/api/enable").status_code == 200
        r = c.post("/api/goals", json={"x": 3.0, "y": 0.0, "max_cycles": 30})
        assert r.status_code == 201, r.text
        run_id = r.json()["run_id"]
        run = wait_for(lambda: (lambda j: j if j["status"] != "running" else None)(
            c.get(f"/api/runs/{run_id}").json()), timeout=90.0)
        assert run["status"] == "failed", run
        damage = run["progress"]["damage"]
        assert (damage["joint"], damage["cause"]) == ("front_left_shoulder", "limp") and damage["after_cycles"] <= 3
