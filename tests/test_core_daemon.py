"""The daemon's API tests again, with the control loop in the control core's process
(``[daemon] control_process = true``): the same test functions, collected here with fixtures that
start the daemon that way."""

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
