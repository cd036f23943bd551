"""``daisyd serve --backend hardware`` against the emulated Daisy (MIT-mode CAN on python-can virtual
buses, PyBullet behind the protocol, the tracker as a UDP stream): the same API walks the robot, and
the hardware's own events reach the daemon's events table."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from test_daemon_support import REPO, Served, free_port, gait_library, wait_for

EMULATED = REPO / "daisyd" / "drivers" / "configs" / "emulated.toml"

pytestmark = pytest.mark.skipif(not EMULATED.exists(), reason="the emulated hardware configuration is missing")


def test_hardware_backend_walks_and_reports_its_events(tmp_path: Path) -> None:
    gait_library(tmp_path / "library", fit_cycles=0)
    config = tmp_path / "emulated.toml"
    # A free UDP port for the emulated tracker, so that parallel runs do not meet.
    text = re.sub(r"(?m)^port = \d+", f"port = {free_port()}", EMULATED.read_text())
    config.write_text("[daemon]\nbackend = \"hardware\"\ncamera_hz = 0\n\n" + text)
    with Served(tmp_path, config=config) as s:
        status = s.call("GET", "/api/status")
        assert status["backend"] == "hardware" and status["loop"]["rate_hz"] == 200.0
        s.call("POST", "/api/enable")
        run = s.call("POST", "/api/play", {"primitive": "forward", "cycles": 2})
        done = wait_for(lambda: (r := s.call("GET", f"/api/runs/{run['run_id']}"))["status"] == "done" and r,
                        timeout=20.0)
        assert done["progress"]["displacement"]["dx_m"] > 0.2
        s.call("POST", "/api/estop")
        events = wait_for(lambda: [e for e in s.call("GET", "/api/events?limit=200")
                                   if e["kind"] == "hardware_estop"] and s.call("GET", "/api/events?limit=200"),
                          timeout=5.0)
        kinds = [e["kind"] for e in events]
        assert "estop" in kinds and "hardware_estop" in kinds
        assert "loop_fault" not in kinds
        assert s.call("GET", "/api/state")["enabled"] is False


def test_a_dead_motor_stops_the_run_and_reaches_state_and_events(tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from daisyd.daemon.app import create_app
    from daisyd.daemon.config import load_config
    from daisyd.daemon.service import Daemon
    from daisyd.drivers.emulator import parse_fault

    gait_library(tmp_path / "library", fit_cycles=0)
    config = tmp_path / "emulated.toml"
    config.write_text(re.sub(r"(?m)^port = \d+", f"port = {free_port()}", EMULATED.read_text()))
    daemon = Daemon(load_config(config, backend="hardware", data_dir=str(tmp_path), camera_hz=0.0, allowed_hosts=["testserver"]))
    with TestClient(create_app(daemon)) as c:
        c.headers["Authorization"] = f"Bearer {daemon.token}"
        assert c.post("/api/enable").status_code == 200
        run = c.post("/api/play", json={"primitive": "forward", "cycles": 20}).json()
        wait_for(lambda: c.get("/api/state").json()["primitive"] == "forward", timeout=5.0)
        emulator = daemon.backend._owned[0]  # type: ignore[attr-defined]  # the in-process emulated Daisy
        emulator.inject(parse_fault("dead:front_left_elbow"))
        ended = wait_for(lambda: (r := c.get(f"/api/runs/{run['run_id']}").json())["status"] != "running" and r,
                         timeout=10.0)
        assert ended["status"] == "stopped"
        state = c.get("/api/state").json()
        assert not state["enabled"] and "front_left_elbow" in state["faults"]
        assert not any(state["command"])
        kinds = [e["kind"] for e in c.get("/api/events?limit=200").json()]
        assert "loop_fault" in kinds and any(k.startswith("hardware_") for k in kinds)
        # The loop itself still ticks (reading only): it stays healthy, so systemd does not restart it.
        assert c.get("/api/health").json()["healthy"]
        assert c.post("/api/play", json={"primitive": "forward"}).status_code == 409  # disabled until enabled
