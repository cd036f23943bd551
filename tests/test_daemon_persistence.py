"""Persistence: the SQLite file of runs, events and goals; a daemon killed with SIGKILL in the middle of a
training run comes back with its library and history, marks the run interrupted, and resumes it without
losing a sample; a fit resumes from the cycles it had."""

from __future__ import annotations

import signal
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from test_daemon_support import Served, gait_library, in_process_daemon, wait_for

from daisyd.daemon import db as dbm
from daisyd.daemon.app import create_app
from daisyd.daemon.config import load_config
from daisyd.daemon.service import Daemon


def test_database_round_trip_and_interrupted_marking(tmp_path: Path) -> None:
    db = dbm.Database(tmp_path / "d.sqlite")
    run = db.create_run("goal", {"waypoints": [[1, 2]]})
    goal = db.create_goal(run, [[1.0, 2.0]], 0.3)
    done = db.create_run("play", {})
    db.finish_run(done, dbm.DONE)
    db.update_progress(run, {"cycles": 3})
    log = dbm.EventLog(db)
    log.post("estop", "e-stop latched", level="warning", source="test")
    log.flush()
    log.close()
    db.close()
    # A new process opens the same file: what was running is now interrupted, the rest as it was.
    db = dbm.Database(tmp_path / "d.sqlite")
    assert db.mark_interrupted() == [run]
    assert db.get_run(run)["status"] == "interrupted" and db.get_run(run)["progress"] == {"cycles": 3}  # type: ignore[index]
    assert db.get_run(done)["status"] == "done"  # type: ignore[index]
    g, = db.list_goals()
    assert g["id"] == goal and g["status"] == "interrupted" and g["waypoints"] == [[1.0, 2.0]]
    e, = db.list_events()
    assert e["kind"] == "estop" and e["data"] == {"source": "test"} and e["level"] == "warning"
    assert db.mark_interrupted() == []


def sample_keys(run_dir: Path) -> set[tuple[int, int]]:
    con = sqlite3.connect(run_dir / "samples.sqlite")
    try:
        return {(int(c), int(k)) for c, k in con.execute("SELECT cycle, k FROM samples")}
    finally:
        con.close()


TRAIN = {"primitive": "forward", "iterations": 1, "cycles_per_iteration": 3, "updates_per_iteration": 20,
         "episode_cycles": 3}


@pytest.mark.slow
def test_sigkill_mid_training_then_resume_keeps_every_sample(tmp_path: Path) -> None:
    gait_library(tmp_path / "library", fit_cycles=0)
    s = Served(tmp_path, "--camera-hz", "0").wait_ready()
    try:
        s.call("POST", "/api/enable")
        run = s.call("POST", "/api/train", TRAIN)
        run_id = run["run_id"]
        # Into the second 2 s training cycle, then kill the process outright (20 s was not always enough on a
        # loaded machine: load 12-16, the daemon at normal priority).
        wait_for(lambda: (s.call("GET", "/api/train")["progress"].get("samples") or 0) >= 100, timeout=60.0)
        time.sleep(0.6)
        s.proc.send_signal(signal.SIGKILL)
        s.proc.wait(10)
    finally:
        s.kill()
    run_dir = Path(sqlite3.connect(tmp_path / "daisyd.sqlite").execute(
        "SELECT run_dir FROM runs WHERE id = ?", (run_id,)).fetchone()[0])
    before = sample_keys(run_dir)
    assert len(before) > 100  # the first cycle and part of the second

    with Served(tmp_path, "--camera-hz", "0") as s2:
        old = s2.call("GET", f"/api/runs/{run_id}")
        assert old["status"] == "interrupted"
        kinds = [e["kind"] for e in s2.call("GET", "/api/events")]
        assert "run_interrupted" in kinds
        assert s2.call("GET", "/api/library")["current"] == 1  # the library came back as it was
        s2.call("POST", "/api/enable")
        resumed = s2.call("POST", f"/api/runs/{run_id}/resume")
        assert resumed["kind"] == "train"
        new = wait_for(lambda: (r := s2.call("GET", f"/api/runs/{resumed['run_id']}"))["status"] != "running" and r,
                       timeout=40.0)
        assert new["status"] == "done", new
        assert new["resumed_from"] == run_id and new["run_dir"] == str(run_dir)
        assert new["progress"]["library_version"] == 2
        lib = s2.call("GET", "/api/library/2")
        assert lib["provenance"]["forward"]["samples"] >= 300
    after = sample_keys(run_dir)
    assert before <= after and len(after) >= 300


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    gait_library(tmp_path / "library", fit_cycles=0)
    # In process; test_core_daemon runs the fit test again on the control core.
    daemon = Daemon(load_config(None, data_dir=str(tmp_path), camera_hz=0.0, allowed_hosts=["testserver"],
                                control_process=False))
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        yield c


def test_fit_stopped_then_resumed_saves_coarse_models(client: TestClient, tmp_path: Path) -> None:
    assert client.get("/api/models").json()["models"] is None
    assert client.post("/api/goals", json={"x": 1.0, "y": 0.0}).status_code == 409  # no coarse models yet
    client.post("/api/enable")
    # Recovery measures the damaged robot against the healthy one's coarse models: none yet.
    refused = client.post("/api/recover", json={"joint": "front_left_shoulder"})
    assert refused.status_code == 409 and "no coarse models of the healthy robot" in refused.json()["detail"]
    assert client.get("/api/recover").status_code == 404 and client.get("/api/runs/active").status_code == 404
    run = client.post("/api/fit", json={"cycles": 4, "seed": 1}).json()
    wait_for(lambda: client.get(f"/api/runs/{run['run_id']}").json()["progress"].get("played", 0) >= 1
             or client.get("/api/runs/active").json()["progress"]["played"] >= 1, timeout=10.0)
    stopped = client.post("/api/runs/stop").json()
    assert stopped["progress"]["played"] >= 1
    assert client.get(f"/api/runs/{run['run_id']}").json()["status"] == "stopped"
    kept = (tmp_path / "runs" / f"{run['run_id']:05d}" / "cycles.jsonl").read_text().splitlines()
    resumed = client.post(f"/api/runs/{run['run_id']}/resume").json()
    assert resumed["progress"]["played"] >= len([r for r in kept if '"complete": true' in r])
    done = wait_for(lambda: (r := client.get(f"/api/runs/{resumed['run_id']}").json())["status"] != "running" and r,
                    timeout=20.0)
    assert done["status"] == "done" and done["progress"]["library_version"] == 2
    models = client.get("/api/models").json()
    assert models["library_version"] == 2 and models["models"]["forward"]["mean"][0] > 0.2
    assert models["info"]["cycles_played"] >= 4


def test_a_stop_during_the_updates_ends_the_run_at_once_and_the_resumed_run_finds_them_due(
        client: TestClient, tmp_path: Path) -> None:
    """20,000 gradient steps take minutes here; a stop among them undoes them and ends the run within
    the stop's wait (the run is ``stopped`` in the stop's own answer), every sample kept. The
    resumed run finds the update due again: it starts updating before it plays another cycle."""
    client.post("/api/enable")
    run = client.post("/api/train", json={"primitive": "forward", "iterations": 1, "cycles_per_iteration": 3,
                                          "updates_per_iteration": 20000, "init_candidates": 1,
                                          "episode_cycles": 3}).json()
    # Three training cycles from the seed's own draw (a batch's worth of 256 samples): the update is due.
    wait_for(lambda: (client.get("/api/train").json()["progress"].get("samples") or 0) >= 300, timeout=60.0)
    time.sleep(1.0)
    answer = client.post("/api/runs/stop")
    assert answer.status_code == 200, answer.text
    stopped = answer.json()
    assert stopped["progress"]["state"] == "stopped", stopped["progress"]["state"]
    assert client.get(f"/api/runs/{run['run_id']}").json()["status"] == "stopped"
    assert stopped["progress"]["iteration"] == 0 and stopped["progress"]["samples"] >= 300
    run_dir = Path(client.get(f"/api/runs/{run['run_id']}").json()["run_dir"])
    kept = sample_keys(run_dir)
    assert len(kept) >= 300
    from daisyd.learning.storage import SampleStore

    store = SampleStore(run_dir / "samples.sqlite")
    try:
        assert store.iterations() == []  # no row of an update undone
    finally:
        store.close()
    assert client.get("/api/library").json()["current"] == 1  # nothing saved from it
    resumed = client.post(f"/api/runs/{run['run_id']}/resume").json()
    time.sleep(3.0)  # longer than a training cycle
    again = client.post("/api/runs/stop").json()
    assert again["run_id"] == resumed["run_id"] and again["progress"]["state"] == "stopped"
    assert again["progress"]["samples"] == stopped["progress"]["samples"] and sample_keys(run_dir) == kept


def test_a_stop_that_comes_after_the_work_is_done_leaves_the_run_done(tmp_path: Path) -> None:
    """A run that played all it was asked, stopped in the moment before it is closed: done, not stopped."""
    from daisyd.daemon.jobs import PlayJob

    gait_library(tmp_path / "library")
    ended, release = threading.Event(), threading.Event()

    class ClosingLate(PlayJob):
        def work(self) -> None:
            super().work()
            ended.set()
            release.wait(10.0)  # the moment between the work's end and the run's closing, made long

    with in_process_daemon(tmp_path) as (daemon, client):
        assert client.post("/api/enable").status_code == 200
        job = daemon.jobs.start(ClosingLate(daemon.jobs.ctx, {"primitive": "forward", "cycles": 1, "period_s": 0.5}))
        assert ended.wait(20.0)
        stopper = threading.Thread(target=daemon.jobs.stop, args=("a stop too late",))
        stopper.start()
        wait_for(lambda: job.stop_event.is_set(), timeout=5.0)
        release.set()
        stopper.join(10.0)
        run = client.get(f"/api/runs/{job.run_id}").json()
        assert run["status"] == dbm.DONE and run["progress"]["cycles"] == 1, run
