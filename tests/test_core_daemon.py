"""The daemon's API tests again, with the control loop in the control core's process
(``[daemon] control_process = true``, the default): the same test functions as test_daemon_api's, which
run them with the loop on a thread of the test's own process, collected here with fixtures that start
the daemon on the core."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from test_daemon_api import (  # noqa: F401 - collected here against the control core
    idle,
    test_commands_need_the_token,
    test_estop_always_accepted_and_latches,
    test_goal_is_planned_and_cancelled,
    test_health_status_and_openapi,
    test_library_versions,
    test_moving_commands_need_an_enabled_robot,
    test_play_moves_the_robot_and_conflicts_get_409,
    test_sim_reset_puts_the_robot_where_asked,
    test_token_file_is_private_and_stable,
    test_validation_errors_are_4xx_with_a_message,
)
from test_daemon_api import (
    test_a_horizon_6_goal_is_planned_off_the_loops_thread as test_a_horizon_6_goal_is_planned_off_the_core,
)
from test_daemon_persistence import (
    test_fit_stopped_then_resumed_saves_coarse_models as fit_stopped_then_resumed,
)
from test_daemon_support import gait_library

from daisyd.core import CoreClient
from daisyd.daemon.app import create_app
from daisyd.daemon.config import load_config
from daisyd.daemon.service import Daemon

__all__ = ["test_a_horizon_6_goal_is_planned_off_the_core"]


def core_daemon(data_dir: Path) -> Daemon:
    config = load_config(None, data_dir=str(data_dir), camera_hz=0.0, allowed_hosts=["testserver"],
                         control_process=True)
    return Daemon(config)


def served(daemon: Daemon) -> Iterator[TestClient]:
    assert isinstance(daemon.runner, CoreClient)
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        yield c
    # The daemon's shutdown stopped the core: its process is gone.
    assert daemon.runner.process is not None and daemon.runner.process.poll() == 0
    assert not os.path.exists(daemon.runner.address)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("daemon-core-api")
    gait_library(d / "library")
    return d


@pytest.fixture(scope="module")
def client(data_dir: Path) -> Iterator[TestClient]:
    yield from served(core_daemon(data_dir))


@pytest.fixture
def fit_client(tmp_path: Path) -> Iterator[TestClient]:
    gait_library(tmp_path / "library", fit_cycles=0)
    yield from served(core_daemon(tmp_path))


def test_fit_stopped_then_resumed_on_the_core(fit_client: TestClient, tmp_path: Path) -> None:
    fit_stopped_then_resumed(fit_client, tmp_path)


def test_the_daemon_s_workers_at_normal_priority_and_the_loop_in_the_core(client: TestClient) -> None:
    daemon: Daemon = client.app.state.daemon  # type: ignore[attr-defined]
    runner = daemon.runner
    assert isinstance(runner, CoreClient) and runner.core_pid != os.getpid()
    assert daemon.jobs.ctx.worker_priority == 0
    loop = client.get("/api/loop").json()
    assert loop["scheduling"].startswith(f"core process {runner.core_pid}")
    if os.geteuid() == 0:
        assert "fifo" in loop["scheduling"]
    assert client.get("/api/health").json()["healthy"]


def test_keep_out_zones_are_built_as_solids_in_the_core_s_simulator(client: TestClient) -> None:
    from daisyd.obstacles import Circle

    daemon: Daemon = client.app.state.daemon  # type: ignore[attr-defined]
    circle = {"kind": "circle", "x": 3.0, "y": 0.0, "radius": 0.4}
    square = {"kind": "polygon", "vertices": [[-3.0, -3.0], [-2.0, -3.0], [-2.0, -2.0], [-3.0, -2.0]]}
    assert client.post("/api/obstacles", json=circle).status_code == 201
    assert client.post("/api/obstacles", json=square).status_code == 201
    # The core's simulator holds the circle's solid: taking it out there finds it, once.
    assert daemon.backend.remove_obstacle(Circle(3.0, 0.0, 0.4))  # type: ignore[attr-defined]
    assert not daemon.backend.remove_obstacle(Circle(3.0, 0.0, 0.4))  # type: ignore[attr-defined]
    assert client.delete("/api/obstacles").json() == {"removed": 2}
    assert client.get("/api/obstacles").json()["obstacles"] == []


def test_the_emulated_hardware_on_the_core_walks_and_its_events_and_estop_reach_the_daemon(tmp_path: Path) -> None:
    import re

    from test_daemon_support import REPO, Served, free_port, wait_for, wait_for_events

    emulated = REPO / "daisyd" / "drivers" / "configs" / "emulated.toml"
    gait_library(tmp_path / "library", fit_cycles=0)
    config = tmp_path / "emulated.toml"
    text = re.sub(r"(?m)^port = \d+", f"port = {free_port()}", emulated.read_text())
    config.write_text("[daemon]\nbackend = \"hardware\"\ncamera_hz = 0\ncontrol_process = true\n\n" + text)
    with Served(tmp_path, config=config) as s:
        status = s.call("GET", "/api/status")
        assert status["backend"] == "hardware" and status["loop"]["scheduling"].startswith("core process")
        core_pid = int(status["loop"]["scheduling"].split()[2].rstrip(":"))
        s.call("POST", "/api/enable")
        run = s.call("POST", "/api/play", {"primitive": "forward", "cycles": 2})
        done = wait_for(lambda: (r := s.call("GET", f"/api/runs/{run['run_id']}"))["status"] == "done" and r,
                        timeout=20.0)
        assert done["progress"]["displacement"]["dx_m"] > 0.2
        s.call("POST", "/api/estop")
        events = wait_for_events(s, {"estop", "hardware_estop"})
        kinds = [e["kind"] for e in events]
        assert "estop" in kinds and "loop_fault" not in kinds
        assert s.call("GET", "/api/state")["enabled"] is False
        assert s.call("GET", "/api/health")["healthy"]
    # The daemon's orderly stop (SIGTERM) stopped the core with it.
    wait_for(lambda: not Path(f"/proc/{core_pid}").exists(), timeout=10.0)
