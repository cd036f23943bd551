"""``daisyd serve --backend hardware`` against the emulated Daisy (MIT-mode CAN on python-can virtual
buses, PyBullet behind the protocol, the tracker as a UDP stream): the same API walks the robot, and
the hardware's own events reach the daemon's events table."""

from __future__ import annotations

import contextlib
import json
import math
import re
import sqlite3
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from test_daemon_support import REPO, Served, free_port, gait_library, wait_for, wait_for_events
from test_daemon_support import in_process_daemon as support_daemon

from daisyd import robot

EMULATED = REPO / "daisyd" / "drivers" / "configs" / "emulated.toml"

pytestmark = pytest.mark.skipif(not EMULATED.exists(), reason="the emulated hardware configuration is missing")


def in_process_daemon(config: Path, data_dir: Path) -> contextlib.AbstractContextManager[tuple[Any, Any]]:
    """The daemon on the emulated Daisy of ``config`` in this process (its backend reachable, for fault
    injection), and a test client with its token: (daemon, client)."""
    return support_daemon(data_dir, config, backend="hardware")


def test_hardware_backend_walks_and_reports_its_events(tmp_path: Path) -> None:
    gait_library(tmp_path / "library", fit_cycles=0)
    config = tmp_path / "emulated.toml"
    # A free UDP port for the emulated tracker, so that parallel runs do not meet.
    text = re.sub(r"(?m)^port = \d+", f"port = {free_port()}", EMULATED.read_text())
    # The loop on a thread of the daemon's process (test_core_daemon walks the same robot on the control core).
    config.write_text("[daemon]\nbackend = \"hardware\"\ncamera_hz = 0\ncontrol_process = false\n\n" + text)
    with Served(tmp_path, config=config) as s:
        status = s.call("GET", "/api/status")
        assert status["backend"] == "hardware" and status["loop"]["rate_hz"] == 200.0
        s.call("POST", "/api/enable")
        run = s.call("POST", "/api/play", {"primitive": "forward", "cycles": 2})
        done = wait_for(lambda: (r := s.call("GET", f"/api/runs/{run['run_id']}"))["status"] == "done" and r,
                        timeout=20.0)
        assert done["progress"]["displacement"]["dx_m"] > 0.2
        s.call("POST", "/api/estop")
        events = wait_for_events(s, {"estop", "hardware_estop"})
        kinds = [e["kind"] for e in events]
        assert "estop" in kinds and "hardware_estop" in kinds
        assert "loop_fault" not in kinds
        assert s.call("GET", "/api/state")["enabled"] is False


def test_a_dead_motor_stops_the_run_and_reaches_state_and_events(tmp_path: Path) -> None:
    from daisyd.drivers.emulator import parse_fault

    gait_library(tmp_path / "library", fit_cycles=0)
    config = tmp_path / "emulated.toml"
    config.write_text(re.sub(r"(?m)^port = \d+", f"port = {free_port()}", EMULATED.read_text()))
    with in_process_daemon(config, tmp_path) as (daemon, c):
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


def hot_shoulders_config(tmp_path: Path, **changes: float) -> Path:
    """The emulated Daisy's configuration with margins for a shared machine and shoulder motors that heat
    and cool in seconds (``changes``: [hardware.motor_care] values to set)."""
    gait_library(tmp_path / "library", fit_cycles=0)
    text = re.sub(r"(?m)^port = \d+", f"port = {free_port()}", EMULATED.read_text())
    # Margins for a machine shared with other work: 100 Hz, 8 ms per exchange, half a second of misses.
    text = text.replace("rate_hz = 200.0", "rate_hz = 100.0").replace("reply_timeout_s = 0.004", "reply_timeout_s = 0.008")
    text = text.replace("max_missed_replies = 20", "max_missed_replies = 50")
    text = text.replace("command_timeout_s = 0.05 ", "command_timeout_s = 0.2 ").replace("motor_timeout_s = 0.3", "motor_timeout_s = 1.0")
    # Only the X8-16 (shoulder) motors heat, with a 2 s time constant: a stand's 7 N m settles near 40
    # deg C, a stride's 15 N m far past 60, within seconds.
    x8_9, x8_16 = text.split("[hardware.models.x8-16]")
    x8_9 = re.sub(r"(?m)^heating_c_per_nm2_s = .*$", "heating_c_per_nm2_s = 0.0", x8_9)
    x8_16 = re.sub(r"(?m)^heating_c_per_nm2_s = .*$", "heating_c_per_nm2_s = 0.15", x8_16)
    text = re.sub(r"(?m)^cooling_time_constant_s = .*$", "cooling_time_constant_s = 2.0",
                  x8_9 + "[hardware.models.x8-16]" + x8_16)
    # Resuming below 52: a stand of up to 9.5 N m on a shoulder still cools under it (a rest that stood at
    # 48 stayed above it for 12 minutes).
    text = text.replace("pause_above_c = 70.0", "pause_above_c = 60.0").replace("resume_below_c = 55.0",
                                                                              "resume_below_c = 52.0")
    for key, value in changes.items():
        text = re.sub(rf"(?m)^{key} = .*$", f"{key} = {value}", text)
    config = tmp_path / "emulated.toml"
    config.write_text(text)
    return config


def test_a_hot_motor_rests_the_training_run_until_it_cooled(tmp_path: Path) -> None:
    """Training on the emulated Daisy with the hardware's defaults (500 samples per iteration, Table I's
    hardware rewards), its shoulder motors made to heat and cool in seconds rather than minutes: a
    shoulder past the limit rests the run, the robot standing, and the run goes on by itself once every
    motor cooled, with every sample kept and each motor's work and peak temperature in its record."""
    from daisyd.learning.rewards import PRESETS

    config = hot_shoulders_config(tmp_path)
    with in_process_daemon(config, tmp_path) as (daemon, c):
        assert c.post("/api/enable").status_code == 200
        # One initial draw: the test is about the rest, not the choice between draws.
        r = c.post("/api/train", json={"primitive": "forward", "iterations": 1, "updates_per_iteration": 10,
                                       "init_candidates": 1})
        assert r.status_code == 201, r.text
        run_id = r.json()["run_id"]
        assert r.json()["params"]["cycles_per_iteration"] == 5  # the paper's 500 samples per iteration
        job = daemon.jobs.active
        assert job is not None and job.config is not None
        assert job.config.rewards.forward == PRESETS["hw-forward"] and job.config.rewards.turn_right == PRESETS["hw-turn"]
        resting = wait_for(lambda: p if (p := c.get("/api/train").json()["progress"])["waiting_for"]
                           .startswith("cooling") else None, timeout=60.0)
        assert re.match(r"cooling: motor \w+_shoulder at \d+ deg C", resting["waiting_for"]), resting["waiting_for"]
        samples_at_rest = resting["samples"]
        # While its motors cool the robot lies down on its chassis and stays there: no training cycle plays.
        seen, lowest = set(), math.inf
        deadline = time.monotonic() + 120.0
        while True:
            state = c.get("/api/state").json()
            p = c.get("/api/train").json()["progress"]
            if not p["waiting_for"].startswith("cooling"):
                break
            assert time.monotonic() < deadline, f"the rest did not end within 120 s: {p['waiting_for']}"
            seen.add(state["primitive"])
            lowest = min(lowest, state["pose"]["z"])
            assert p["samples"] == samples_at_rest
            time.sleep(0.05)
        # "idle": no cycle at all for a moment between two of the rest's (seen on a loaded machine, on
        # the code before this test's last change too); never a training cycle.
        assert seen and seen <= {"rest_lie_down", "hold", "idle"} and seen & {"rest_lie_down", "hold"}, seen
        assert lowest < 0.5 * robot.stand_height(), lowest  # down on its chassis (the stand: 0.2 m)
        # It went on by itself: the next training cycle plays. Stopped there, the run keeps what it has.
        wait_for(lambda: c.get("/api/train").json()["progress"]["samples"] > samples_at_rest, timeout=30.0)
        assert c.get("/api/state").json()["pose"]["z"] > 0.6 * robot.stand_height()  # stood up to train on (lying: 0.05 m)
        assert c.post("/api/train/stop").status_code == 200
        done = c.get(f"/api/runs/{run_id}").json()
        assert done["status"] == "stopped", done
        p = done["progress"]
        assert p["waiting_for"] == "" and p["cooling"]["pauses"] >= 1 and p["cooling"]["seconds"] > 1.0
        motors = p["motors"]
        assert motors["joints"] == [j.joint for j in daemon.backend.config.joints]  # type: ignore[attr-defined]
        shoulders = [i for i, j in enumerate(motors["joints"]) if j.endswith("shoulder")]
        assert max(motors["peak_c"][i] for i in shoulders) > 60.0
        assert all(motors["peak_c"][i] == 25.0 for i in range(18) if i not in shoulders)  # they do not heat here
        assert all(w > 0.0 for w in motors["work_j"]) and all(h > 0.0 for h in motors["heat_nm2s"])
        kinds = [e["kind"] for e in c.get("/api/events?limit=500").json()]
        assert "train_cooling" in kinds and "train_cooled" in kinds and "loop_fault" not in kinds
        # The run directory keeps the same record beside the samples; a resumed run carries the totals on.
        record = json.loads((Path(done["run_dir"]) / "motor_care.json").read_text())
        assert record["peak_c"] == motors["peak_c"] and record["cooling"]["pauses"] == p["cooling"]["pauses"]
        resumed = c.post(f"/api/runs/{run_id}/resume")
        assert resumed.status_code == 201, resumed.text
        again = c.get("/api/train").json()["progress"]
        assert all(w >= w0 for w, w0 in zip(again["motors"]["work_j"], motors["work_j"], strict=True))
        assert again["cooling"]["pauses"] >= p["cooling"]["pauses"]
        assert c.post("/api/train/stop").status_code == 200
    # Every sample kept: each complete cycle has its 100, and the run has what it had when it rested and more.
    store = sqlite3.connect(Path(done["run_dir"]) / "samples.sqlite")
    short = store.execute("SELECT COUNT(*) FROM cycles c WHERE complete = 1 AND purpose != 'reset' AND "
                          "(SELECT COUNT(*) FROM samples s WHERE s.cycle = c.id) != 100").fetchone()[0]
    stored = store.execute("SELECT COUNT(*) FROM samples s JOIN cycles c ON c.id = s.cycle "
                           "WHERE c.purpose != 'reset'").fetchone()[0]
    store.close()
    assert short == 0 and stored > samples_at_rest and stored >= p["samples"]


def start_short_training(c: TestClient) -> None:
    """Enable the robot and start one forward iteration of the hardware's size from one initial draw."""
    assert c.post("/api/enable").status_code == 200
    assert c.post("/api/train", json={"primitive": "forward", "iterations": 1, "updates_per_iteration": 10,
                                      "init_candidates": 1}).status_code == 201


def progress_waiting_for(c: TestClient, what: str) -> dict[str, Any]:
    """The training run's progress once its ``waiting_for`` starts with ``what`` (within 60 s)."""
    return wait_for(lambda: p if (p := c.get("/api/train").json()["progress"])["waiting_for"]
                    .startswith(what) else None, timeout=60.0)


def test_a_rest_that_does_not_cool_asks_the_operator_and_goes_on_after_continue(tmp_path: Path) -> None:
    """A motor the stand keeps warmer than resume_below_c: after max_rest_s the run asks the operator
    instead of waiting for ever, and goes on once they continue."""

    config = hot_shoulders_config(tmp_path, resume_below_c=20.0, max_rest_s=1.0)
    with in_process_daemon(config, tmp_path) as (daemon, c):
        start_short_training(c)
        asked = progress_waiting_for(c, "operator")
        assert re.search(r"motor \w+ still at \d+ deg C after 1 s of rest", asked["waiting_for"]), asked["waiting_for"]
        assert asked["operator_calls"] == 1
        samples = asked["samples"]
        assert c.post("/api/train/continue").status_code == 200
        wait_for(lambda: c.get("/api/train").json()["progress"]["samples"] > samples, timeout=30.0)
        assert c.post("/api/train/stop").status_code == 200


def test_a_rest_that_stopped_cooling_asks_the_operator_before_max_rest_s(tmp_path: Path) -> None:
    """A motor the stand keeps warmer than resume_below_c, with max_rest_s far away: once the hottest
    motor fell less than min_cooling_c over cooling_window_s, the run asks the operator at once."""
    config = hot_shoulders_config(tmp_path, resume_below_c=20.0, max_rest_s=900.0, cooling_window_s=3.0,
                                  min_cooling_c=0.5)
    with in_process_daemon(config, tmp_path) as (daemon, c):
        start_short_training(c)
        resting = progress_waiting_for(c, "cooling")
        assert resting["operator_calls"] == 0
        asked = progress_waiting_for(c, "operator")
        assert re.search(r"motor \w+ at \d+ deg C has not cooled by 0.5 deg C in the last 3 s of rest",
                         asked["waiting_for"]), asked["waiting_for"]
        assert asked["operator_calls"] == 1 and asked["cooling"]["seconds"] < 900.0
        kinds = [e["kind"] for e in c.get("/api/events?limit=500").json()]
        assert "train_waiting" in kinds
        assert c.post("/api/train/stop").status_code == 200


def test_a_trip_while_training_waits_for_the_operator_and_goes_on_after_continue(tmp_path: Path) -> None:
    """A motor that stops answering mid-run trips the robot: the training run does not end, it waits for
    the operator with every sample kept, and their continue enables the motors and the run goes on."""
    from daisyd.drivers.emulator import parse_fault

    config = hot_shoulders_config(tmp_path, pause_above_c=200.0, resume_below_c=150.0)
    with in_process_daemon(config, tmp_path) as (daemon, c):
        assert c.post("/api/enable").status_code == 200
        # One initial draw: the test is about the trip, not the choice between draws.
        run = c.post("/api/train", json={"primitive": "forward", "iterations": 2, "updates_per_iteration": 10,
                                         "init_candidates": 1})
        assert run.status_code == 201
        run_id = run.json()["run_id"]
        wait_for(lambda: c.get("/api/train").json()["progress"].get("samples", 0) > 0, timeout=30.0)
        emulator = daemon.backend._owned[0]  # type: ignore[attr-defined]  # the in-process emulated Daisy
        emulator.inject(parse_fault("dead:front_left_elbow+1.5"))  # for 1.5 emulated seconds from now
        asked = wait_for(lambda: p if (p := c.get("/api/train").json()["progress"])["waiting_for"]
                         .startswith("operator") else None, timeout=30.0)
        assert "stopped itself" in asked["waiting_for"], asked["waiting_for"]
        assert c.get(f"/api/runs/{run_id}").json()["status"] == "running"
        assert c.get("/api/state").json()["enabled"] is False  # nothing moves it until the operator says so
        kinds = [e["kind"] for e in c.get("/api/events?limit=200").json()]
        assert "loop_fault" in kinds and "train_fault" in kinds and "train_waiting" in kinds
        samples, asked_at = asked["samples"], emulator.t
        wait_for(lambda: emulator.t > asked_at + 2.0, timeout=30.0)  # the motor answers again
        assert c.post("/api/train/continue").status_code == 200
        wait_for(lambda: c.get("/api/state").json()["enabled"], timeout=10.0)
        wait_for(lambda: c.get("/api/train").json()["progress"]["samples"] > samples, timeout=60.0)
        assert c.post("/api/train/stop").status_code == 200
