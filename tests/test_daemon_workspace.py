"""Training on a robot that nothing teleports, through the daemon: the simulator set to behave as
hardware (``[sim] teleport = false``, tracked only inside ``[area]``). The reset gait walks the robot
back between episodes; where it cannot, the run waits for the operator and goes on after
``POST /api/train/continue`` with every sample kept."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from fastapi.testclient import TestClient
from test_daemon_support import gait_library, wait_for

from daisyd.daemon.app import create_app
from daisyd.daemon.config import load_config
from daisyd.daemon.service import Daemon

TRAIN = {"primitive": "forward", "iterations": 1, "cycles_per_iteration": 2, "updates_per_iteration": 10,
         "episode_cycles": 2}


def test_a_robot_outside_the_tracked_area_waits_for_the_operator_then_trains_and_walks_back(tmp_path: Path) -> None:
    gait_library(tmp_path / "library")
    # The robot stands at the origin, outside the tracked area: the tracker cannot see it, so the
    # reset gait cannot bring it in and the run asks for the operator.
    (tmp_path / "daisyd.toml").write_text("[area]\nx_min = 1.0\nx_max = 5.0\ny_min = -2.0\ny_max = 2.0\n"
                                          "[sim]\nteleport = false\n")
    config = load_config(tmp_path / "daisyd.toml", data_dir=str(tmp_path), camera_hz=0.0, allowed_hosts=["testserver"])
    daemon = Daemon(config)
    with TestClient(create_app(daemon)) as client:
        client.headers["Authorization"] = f"Bearer {daemon.token}"
        assert client.post("/api/enable").status_code == 200
        assert client.post("/api/train/continue").status_code == 409  # nothing waits yet
        r = client.post("/api/train", json=TRAIN)
        assert r.status_code == 201, r.text
        waiting = wait_for(lambda: p if (p := client.get("/api/train").json()["progress"])["waiting_for"]
                           .startswith("operator") else None, timeout=30.0)
        assert "tracking lost" in waiting["waiting_for"] and waiting["operator_calls"] == 1
        # The operator carries the robot to the start, then continues.
        placed = client.post("/api/sim/place", json={"x": 3.0, "y": 0.0, "yaw": 0.0})
        assert placed.status_code == 200, placed.text
        assert client.post("/api/train/continue").status_code == 200
        done = wait_for(lambda: p if (p := client.get("/api/train").json())["progress"]["state"] in
                        ("done", "failed") else None, timeout=60.0)
        assert done["progress"]["state"] == "done", done
        run_dir = Path(done["run_dir"]) if done.get("run_dir") else None
        health = client.get("/api/health").json()
        assert health["healthy"], health
    runs = sorted((tmp_path / "runs").glob("*/samples.sqlite"))
    assert run_dir is None or (run_dir / "samples.sqlite") in runs
    con = sqlite3.connect(runs[-1])
    purposes = dict(con.execute("SELECT purpose, COUNT(*) FROM cycles GROUP BY purpose").fetchall())
    con.close()
    # Stand cycles while blind are reset cycles too: stored, apart from the training cycles.
    assert purposes.get("reset", 0) >= 5 and purposes["train"] == 2
