"""A client generated from the daemon's own ``/openapi.json`` (openapi-python-client) drives a goal.

What the contract is for: a client written by nobody, from the spec alone, typed by it, enables the
robot, dispatches a point goal, follows the run to its end and reads where the robot went.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from test_daemon_support import Served, gait_library

from daisyd import recording

PACKAGE = "daisyd_generated_client"
#: The files the daemon answers (a camera frame, a run's recording), read as bytes by the generated client:
#: openapi-python-client types only application/octet-stream as a file unless told the others are alike.
CONFIG = """content_type_overrides:
  image/jpeg: application/octet-stream
  application/x-mcap: application/octet-stream
"""
MCAP_MAGIC = b"\x89MCAP0\r\n"


def generate(spec: dict, out: Path) -> None:
    """Run openapi-python-client on ``spec``; the package lands in ``out / PACKAGE``."""
    (out / "spec.json").write_text(json.dumps(spec))
    (out / "config.yaml").write_text(CONFIG)
    bin_dir = Path(sys.executable).parent
    tool = shutil.which("openapi-python-client", path=str(bin_dir)) or shutil.which("openapi-python-client")
    assert tool, "openapi-python-client is in the dev extra"
    subprocess.run([tool, "generate", "--path", str(out / "spec.json"), "--output-path", str(out / PACKAGE),
                    "--meta", "none", "--config", str(out / "config.yaml")], check=True, capture_output=True, text=True, timeout=120,
                   env={**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}"})


def test_a_client_generated_from_the_spec_walks_the_robot_to_a_goal(tmp_path: Path) -> None:
    data = tmp_path / "data"
    gait_library(data / "library")
    with Served(data, "--camera-hz", "0") as s:
        with urllib.request.urlopen(s.url + "/openapi.json", timeout=60) as r:  # built on first request
            generate(json.loads(r.read()), tmp_path)
        sys.path.insert(0, str(tmp_path))
        try:
            client_mod = importlib.import_module(PACKAGE)
            goals = importlib.import_module(f"{PACKAGE}.api.goals.dispatch_api_goals_post")
            enable = importlib.import_module(f"{PACKAGE}.api.robot.enable_api_enable_post")
            get_run = importlib.import_module(f"{PACKAGE}.api.runs.get_run_api_runs_run_id_get")
            get_recording = importlib.import_module(f"{PACKAGE}.api.runs.run_recording_api_runs_run_id_recording_get")
            state = importlib.import_module(f"{PACKAGE}.api.robot.state_api_state_get")
            models = importlib.import_module(f"{PACKAGE}.models")
            types = importlib.import_module(f"{PACKAGE}.types")

            client = client_mod.AuthenticatedClient(base_url=s.url, token=s.token, raise_on_unexpected_status=True)
            anonymous = client_mod.Client(base_url=s.url)
            # The spec's own error bodies come back typed: no token, then a goal the schema refuses.
            refused = goals.sync_detailed(client=anonymous, body=models.PointGoal(x=1.0, y=0.0))
            assert refused.status_code == 401
            assert isinstance(enable.sync(client=client), models.Enabled)
            started = goals.sync(client=client, body=models.PointGoal(x=1.0, y=0.0, tolerance_m=0.3, max_cycles=30))
            assert isinstance(started, models.GoalStarted), started
            deadline = time.monotonic() + 120
            while True:
                run = get_run.sync(client=client, run_id=started.run_id)
                assert isinstance(run, models.GoalRun), run  # the union of runs, told apart by kind
                if run.status != "running" or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            assert run.status == "done", run.to_dict()
            assert run.progress.to_dict().get("state") == "arrived", run.to_dict()
            now = state.sync(client=client)
            assert isinstance(now, models.RobotStateOut) and now.pose_valid, now
            assert ((now.pose.x - 1.0) ** 2 + now.pose.y**2) ** 0.5 < 0.5, now.pose
            if recording.available():  # runs are recorded where the record extra is installed (the dev extra)
                # The binary answer the spec declares comes back as a file: the run's MCAP recording.
                recorded = get_recording.sync(client=client, run_id=started.run_id)
                assert isinstance(recorded, types.File), recorded
                assert recorded.payload.read().startswith(MCAP_MAGIC)
                missing = get_recording.sync(client=client, run_id=started.run_id + 1000)
                assert isinstance(missing, models.Problem), missing
        finally:
            sys.path.remove(str(tmp_path))
            for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
                del sys.modules[name]
