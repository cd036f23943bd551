"""MCAP recordings of runs (daisyd.recording) and their summary (daisyd replay), read back with the mcap reader."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("foxglove")

from mcap.reader import make_reader  # noqa: E402

from daisyd import recording, robot  # noqa: E402
from daisyd.robot import N_JOINTS  # noqa: E402

RATE_HZ = 240.0


def read_all(path: Path) -> dict[str, list[tuple[int, bytes, str]]]:
    """Messages per topic, in file order: (log time ns, data, schema name)."""
    out: dict[str, list[tuple[int, bytes, str]]] = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, message.data,
                                                      schema.name if schema is not None else ""))
    return out


def daisyd(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "daisyd", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def goal_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("rec") / "goal.mcap"
    out = daisyd("goto", "1", "0.3", "--max-cycles", "6", "--tracking-dropout", "0.3", "--seed", "3",
                 "--record", str(path), "--json")
    assert out.returncode == 0, out.stderr
    return path, json.loads(out.stdout)


def test_goal_run_recording_has_every_topic_one_state_per_tick_and_one_plan_per_cycle(goal_recording):
    path, result = goal_recording
    topics = read_all(path)
    # Every topic a goal run produces has messages (a training run adds the learning curve).
    expected = set(recording.TOPICS) - {recording.LEARNING_CURVE}
    assert expected <= set(topics), sorted(topics)
    assert all(topics[t] for t in topics)
    for name, messages in topics.items():
        times = [t for t, _, _ in messages]
        assert times == sorted(times), f"{name}: log times go back"
    # The state topic: one message per loop tick, no tick missing, on the backend's clock.
    states = [recording.decode_state(d) for _, d, _ in topics[recording.STATE]]
    ticks = np.array([s["tick"] for s in states])
    assert ticks[0] == 0 and np.all(np.diff(ticks) == 1), "a tick is missing from /daisyd/state"
    stamps = np.array([t for t, _, _ in topics[recording.STATE]])
    assert np.all(np.diff(stamps) > 0)
    assert np.max(np.diff(stamps)) <= 2 * 1e9 / RATE_HZ + 1e3, "a gap of more than 2 ticks"
    assert np.allclose(np.diff(stamps) / 1e9, np.diff([s["t"] for s in states]), atol=1e-6)
    s = states[len(states) // 2]
    assert len(s["q"]) == len(s["qd"]) == len(s["command"]) == len(s["target"]) == N_JOINTS
    assert s["enabled"] and s["primitive"] in {"forward", "turn_left", "turn_right", "stand"}
    # The tracker dropped out at times: the state says so, and /daisyd/pose (at POSE_HZ) only has tracked ticks.
    valid = [st["pose_valid"] for st in states]
    assert 0 < sum(valid) < len(valid)
    tracked_s = sum(valid) / RATE_HZ
    assert abs(len(topics[recording.POSE]) - tracked_s * recording.POSE_HZ) <= 10
    tracked_stamps = {t for (t, _, _), v in zip(topics[recording.STATE], valid, strict=True) if v}
    assert {t for t, _, _ in topics[recording.POSE]} <= tracked_stamps
    # One plan per cycle played, each naming the primitive of its cycle, in order.
    cycles = [json.loads(d) for _, d, _ in topics[recording.CYCLE]]
    plans = [json.loads(d) for _, d, _ in topics[recording.PLAN]]
    assert len(cycles) == result["cycles"] == len(plans) == len(topics[recording.PLAN_SCENE])
    assert [p["playing"] for p in plans] == [c["name"] for c in cycles]
    assert all(c["samples"] > 0 and c["complete"] for c in cycles)
    # Each cycle's fastest joint is the largest of its ticks' (the state topic's joint speeds).
    t = np.array([st["t"] for st in states])
    for c in cycles:
        mine = [robot.speed_ratio(np.array(st["qd"])) for st, at in zip(states, t, strict=True)
                if c["start_t"] <= at < c["end_t"]]
        assert c["peak_speed_ratio"] == pytest.approx(max(mine), abs=1e-3)
    # Well-known schemas where they fit, so Foxglove's 3D panel draws the pose and the plan.
    assert topics[recording.STATE][0][2] == recording.STATE_SCHEMA_NAME
    assert topics[recording.POSE][0][2] == "foxglove.PoseInFrame"
    assert topics[recording.PLAN_SCENE][0][2] == "foxglove.SceneUpdate"
    assert topics[recording.EVENTS][0][2] == "foxglove.Log"
    outcome = json.loads(topics[recording.OUTCOME][-1][1])
    assert outcome["reached"] == result["reached"] and outcome["state"] == result["state"]


def test_replay_summarises_a_recording(goal_recording):
    path, result = goal_recording
    out = daisyd("replay", str(path), "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    topics = read_all(path)
    assert summary["topics"].keys() == topics.keys()
    assert all(summary["topics"][t]["messages"] == len(m) for t, m in topics.items())
    assert summary["cycles"] == result["cycles"]
    assert summary["outcome"]["state"] == result["state"]
    assert summary["metadata"]["kind"] == "goal"
    ticks = len(topics[recording.STATE])
    assert summary["duration_s"] == pytest.approx((ticks - 1) / RATE_HZ, abs=0.01)
    text = daisyd("replay", str(path))
    assert text.returncode == 0 and "goal:" in text.stdout and recording.STATE in text.stdout


def test_what_comes_before_the_first_tick_is_stamped_at_its_time(tmp_path, sim):
    """The first plan is queued during the first tick, before its telemetry; handled in an earlier batch
    of the recorder's thread than that tick, it still goes on the file's clock, not that batch's wall time."""
    import time

    from daisyd.control import ControlLoop

    rec = recording.Recorder()
    path = rec.open_file(tmp_path / "r.mcap", {"kind": "test"})
    rec.event("plan_ready", "the first decision")
    time.sleep(3 * recording.BATCH_S)  # handled alone, a batch or more before the first tick
    loop = ControlLoop(sim)
    loop.tick_listeners.append(rec.on_tick)
    sim.enable()
    for _ in range(10):
        loop.tick()
    rec.event("done", "after the last tick")
    rec.close_file(path)
    rec.close()
    topics = read_all(path)
    states = [t for t, _, _ in topics[recording.STATE]]
    assert [t for t, _, _ in topics[recording.EVENTS]] == [states[0], states[-1]]
    with path.open("rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert (stats.message_start_time, stats.message_end_time) == (states[0], states[-1])


def test_replay_refuses_what_is_not_a_recording(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    out = daisyd("replay", str(bad))
    assert out.returncode == 2 and "not a readable MCAP recording" in out.stderr
    assert daisyd("replay", str(tmp_path / "missing.mcap")).returncode == 2


def test_recorder_keeps_one_increasing_clock_when_the_backend_clock_starts_again(tmp_path, sim):
    """A simulator reset (training episodes) starts the backend's clock again: the file's log times do not."""
    from daisyd.control import ControlLoop

    rec = recording.Recorder()
    path = rec.open_file(tmp_path / "r.mcap", {"kind": "test"})
    loop = ControlLoop(sim)
    loop.tick_listeners.append(rec.on_tick)
    sim.enable()
    for _ in range(20):
        loop.tick()
    sim.reset()
    for _ in range(20):
        loop.tick()
    rec.curve({"iteration": 1, "samples": 300, "return": 0.5, "eval": None})
    written = rec.close_file(path)
    rec.close()
    topics = read_all(path)
    # 40 states, the poses at POSE_HZ over the 80 ticks (~0.33 s on the recording's clock), one curve row.
    assert 6 <= len(topics[recording.POSE]) <= 10
    assert written == 40 + len(topics[recording.POSE]) + 1
    stamps = [t for t, _, _ in topics[recording.STATE]]
    assert len(stamps) == 40 and all(b > a for a, b in zip(stamps, stamps[1:], strict=False))
    assert json.loads(topics[recording.LEARNING_CURVE][0][1])["iteration"] == 1


def test_state_message_round_trips_and_has_the_declared_layout():
    from daisyd.control import Sample, Telemetry
    from daisyd.types import Pose, RobotState

    rng = np.random.default_rng(0)
    q, qd, cmd, target = (rng.normal(size=N_JOINTS) for _ in range(4))
    state = RobotState(12.5, q, qd, Pose(1.0, -2.0, 0.2, 0.01, -0.02, 3.0), False, tau=rng.normal(size=N_JOINTS),
                       faults=("left_front_base", "right_back_elbow"))
    sample = Sample(7, 0.25, state, target, target)
    data = recording.encode_state(Telemetry(42, state, cmd, "forward", 0.25, True, sample, "train-3", target))
    # ROS 1 layout: tick, t, four float64[18], six pose float64, two bools, phase, int32, then the variable part.
    assert len(data) == 4 + 8 + 4 * 18 * 8 + 6 * 8 + 2 + 8 + 4 + (4 + 7) + (4 + 7) + 4 + (4 + 15) + (4 + 16) \
        + (4 + 18 * 8) + 4
    m = recording.decode_state(data)
    assert m["tick"] == 42 and m["t"] == 12.5 and m["sample"] == 7 and m["primitive"] == "forward"
    assert m["cycle_tag"] == "train-3" and m["faults"] == ["left_front_base", "right_back_elbow"]
    assert np.array_equal(m["q"], q) and np.array_equal(m["command"], cmd) and np.array_equal(m["target"], target)
    assert np.array_equal(m["tau"], state.tau) and m["temperature"].size == 0
    assert m["pose"]["yaw"] == 3.0 and m["pose_valid"] is False and m["enabled"] is True
    disabled = recording.decode_state(recording.encode_state(Telemetry(1, state, cmd, "idle", 0.0, False)))
    assert np.all(np.isnan(disabled["target"])) and disabled["sample"] is None
    assert "float64[18] q" in recording.STATE_DEFINITION
    with pytest.raises(ValueError):
        recording.decode_state(data + b"\0")
    # The recorder's path: ticks written into rows (float32 arrays converted, a target missing, the
    # temperature on some ticks only, the strings by index) give each tick the bytes it has alone.
    state32 = RobotState(12.5, q.astype(np.float32), qd, state.pose, False, tau=state.tau.astype(np.float32),
                         faults=state.faults, temperature=np.full(N_JOINTS, 41.0))
    tels = [Telemetry(42, state, cmd, "forward", 0.25, True, sample, "train-3", target),
            Telemetry(43, state32, cmd, "forward", 0.5, True, None, "train-3", target),
            Telemetry(2**32 + 5, state, cmd, "idle", 0.0, False),
            Telemetry(45, state32, cmd, "turn_right", 0.75, True, sample, "", target)]
    keys = [(t.primitive, t.cycle_tag, t.state.faults) for t in tels]
    table = list(dict.fromkeys(keys))
    rows = np.empty((len(tels), recording.ROW_WIDTH))
    for row, t, k in zip(rows, tels, keys, strict=True):
        recording.fill_row(row, t.tick, t.state, t.command, t.target, t.phase, t.enabled,
                           t.sample.index if t.sample is not None else -1, table.index(k))
    assert recording.encode_rows(rows, [recording.strings_bytes(k) for k in table]) == \
        [recording.encode_state(t) for t in tels]
    assert recording.decode_state(recording.encode_state(tels[2]))["tick"] == 5
    assert np.array_equal(recording.decode_state(recording.encode_state(tels[1]))["tau"], state.tau.astype(np.float32))
    assert np.array_equal(recording.decode_state(recording.encode_state(tels[1]))["temperature"],
                          np.full(N_JOINTS, 41.0))
    with pytest.raises(ValueError):  # a joint array of another size is refused, not recorded
        recording.fill_row(rows[0], 1, RobotState(0.0, q[:6], qd, state.pose, True), cmd, target, 0.0, True, -1, 0)


def test_quaternion_is_the_intrinsic_zyx_rotation():
    qx, qy, qz, qw = recording.quaternion(0.0, 0.0, np.pi / 2)
    assert np.allclose([qx, qy, qz, qw], [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    q = np.array(recording.quaternion(0.3, -0.2, 1.1))
    assert np.isclose(np.linalg.norm(q), 1.0)


# -- playing a recording back into the dashboard (daisyd.playback, daisyd replay --serve) ------------------
def test_playback_makes_the_dashboards_messages_at_the_recorded_times(goal_recording, sim):
    from daisyd import playback
    from daisyd.control import ControlLoop
    from daisyd.daemon.telemetry import telemetry_frame

    path, result = goal_recording
    items = list(playback.messages(path, rate_hz=20.0))
    offsets = [o for o, _ in items]
    assert offsets == sorted(offsets) and offsets[0] == 0.0
    frames = [(o, m) for o, m in items if m["type"] == "telemetry"]
    states = [recording.decode_state(d) for _, d, _ in read_all(path)[recording.STATE]]
    duration = (len(states) - 1) / RATE_HZ
    # Every 50 ms of the recording's clock, the tick of that moment (12 ticks of 240 Hz apart), then the end.
    periodic = [(o, m) for o, m in frames if m["replay"]["position_s"] < duration - 1e-9]
    assert len(periodic) == int(duration * 20 + 1e-9) and len(frames) >= len(periodic) + 1
    for k, (o, m) in enumerate(periodic):
        assert o == pytest.approx(k / 20) and m["tick"] == 12 * k
        assert m["pose"]["x"] == round(float(states[12 * k]["pose"]["x"]), 4)
    last = frames[-1][1]
    assert last["tick"] == states[-1]["tick"] and last["replay"]["position_s"] == pytest.approx(duration, abs=1e-3)
    # The plan is there from the first frame (the decision made at the first tick), the outcome at the end.
    assert all(m["plan"] is not None for _, m in frames)
    assert frames[0][1]["plan"]["state"] == "running" and last["plan"]["state"] == result["state"]
    events = [m for _, m in items if m["type"] == "event"]
    assert [e["kind"] for e in events] == [f"goal_{result['state']}"] and events[0]["level"] == "info"
    # The daemon's frame format: a live frame's keys, each of the same kind.
    loop = ControlLoop(sim)
    live = telemetry_frame(loop.tick(), {"loop": {}, "estop": False, "job": None, "plan": None, "clients": {},
                                         "library_version": None})
    assert set(live) <= set(last) and all(type(last[k]) is type(v) for k, v in live.items() if v is not None)


def test_replay_serve_streams_a_recording_to_the_dashboard(goal_recording):
    import asyncio
    import urllib.error
    import urllib.request

    import websockets
    from test_daemon_support import REPO, free_port, wait_for

    from daisyd import playback

    path, result = goal_recording
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "daisyd", "replay", str(path), "--serve", "--port", str(port),
                             "--speed", "4"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)

    def request(method: str, where: str, host: str | None = None) -> tuple[int, bytes]:
        req = urllib.request.Request(url + where, method=method, headers={"Host": host} if host else {})
        try:
            with urllib.request.urlopen(req, timeout=5) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.read()
        except OSError:
            return 0, b""

    try:
        wait_for(lambda: request("GET", "/api/status")[0] == 200, timeout=60)
        status = json.loads(request("GET", "/api/status")[1])
        assert status["backend"] == "replay" and status["area"]["x_max"] > 1.0 + 0.5
        code, page = request("GET", "/")
        assert code == 200 and b"app.js" in page  # the dashboard itself
        code, body = request("POST", "/api/enable")
        assert code == 409 and "replay" in json.loads(body)["detail"]
        assert request("GET", "/api/status", host="attacker.example")[0] == 421
        assert request("POST", "/api/ws/ticket")[0] == 200

        # What the file holds, every message in order: what playback.messages makes of it.
        expected = [m for _, m in playback.messages(path)]

        async def follow() -> list[dict]:
            async with websockets.connect(f"ws://127.0.0.1:{port}/ws", open_timeout=10) as ws:
                hello = json.loads(await asyncio.wait_for(ws.recv(), 10))
                assert hello["type"] == "hello" and hello["backend"] == "replay"
                return [json.loads(await asyncio.wait_for(ws.recv(), 30)) for _ in expected]

        got = asyncio.run(follow())
        assert [(m["type"], m.get("tick"), m.get("kind")) for m in got] == [
            (m["type"], m.get("tick"), m.get("kind")) for m in expected]
        assert got[-1]["plan"]["state"] == result["state"]
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
def test_the_dashboard_shows_a_replayed_recording(goal_recording):
    from playwright.sync_api import sync_playwright
    from test_daemon_support import REPO, free_port, wait_for
    from test_dashboard import FLAGS

    from daisyd.commands.replay import summarise

    path, result = goal_recording
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "daisyd", "replay", str(path), "--serve", "--port", str(port),
                             "--speed", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=shutil.which("chromium"), args=FLAGS)
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            wait_for(lambda: _reachable(f"http://127.0.0.1:{port}/api/status"), timeout=60)
            page.goto(f"http://127.0.0.1:{port}/")
            page.wait_for_function("document.getElementById('conn').textContent.startsWith('replay of goal.mcap')",
                                   timeout=15_000)
            page.wait_for_function(f"document.getElementById('goal-status').textContent.startsWith("
                                   f"'{result['state']}')", timeout=30_000)
            end = result["path"][-1]
            assert float(page.text_content("#pose-x")) == pytest.approx(end[0], abs=0.1)
            assert float(page.text_content("#pose-y")) == pytest.approx(end[1], abs=0.1)
            duration = summarise(path)["duration_s"]
            assert page.text_content("#conn").endswith(f"{duration:.1f} / {duration:.1f} s")
            # The page asks for commands as ever; the replay refuses them and the page says why.
            page.click("#enable")
            page.wait_for_function("document.getElementById('message').textContent.includes('replay')",
                                   timeout=5_000)
            browser.close()
            assert not errors, errors
    finally:
        proc.terminate()
        proc.wait(10)


def _reachable(url: str) -> bool:
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=2) as r:
            return r.status == 200
    except OSError:
        return False


# -- a session's rotating files (Recorder.open_session) -----------------------------------------------------
@pytest.mark.parametrize("limit", ["time", "size"])
def test_a_session_rotates_its_files_and_keeps_the_newest(tmp_path, sim, limit):
    """Files end when full (by the span of their log times, or their size on disk), each starting with the
    tick after the last one's, and no more than ``keep`` stay on disk, earlier sessions' counted."""
    import time

    from daisyd.control import ControlLoop

    (tmp_path / "session-20000101-000000-0001.mcap").write_bytes(b"an earlier session's")
    max_s, max_bytes = (0.25, 10**9) if limit == "time" else (1e6, 1)
    rec = recording.Recorder()
    first = rec.open_session(tmp_path, max_bytes, max_s, keep=3, metadata={"kind": "session"})
    assert first.parent == tmp_path and first.name.startswith("session-")
    loop = ControlLoop(sim)
    loop.tick_listeners.append(rec.on_tick)
    sim.enable()
    for _ in range(12):
        for _ in range(30):  # 1/8 s of the recording's clock
            loop.tick()
        time.sleep(2 * recording.BATCH_S)  # a batch ends here: where a file may be rotated
    rec.event("end", "the last message")
    rec.close()
    files = sorted(tmp_path.glob(recording.SESSION_GLOB))
    assert len(files) == 3 and int(files[-1].stem.rsplit("-", 1)[1]) > 3  # rotated, the oldest removed
    ticks = []
    for f in files:
        topics = read_all(f)
        states = topics.get(recording.STATE, [])
        assert states or f == files[-1]  # the newest may hold only what came after the last tick
        if f != files[-1]:
            # Finished because full: it spans max_s, or it held max_bytes.
            span_s = (states[-1][0] - states[0][0]) / 1e9
            assert span_s >= max_s if limit == "time" else f.stat().st_size >= max_bytes
        if states:
            ticks.append([recording.decode_state(d)["tick"] for _, d, _ in states])
            assert ticks[-1] == list(range(ticks[-1][0], ticks[-1][-1] + 1))
    assert len(ticks) >= 2 and all(b[0] == a[-1] + 1 for a, b in zip(ticks, ticks[1:], strict=False)), \
        "a tick lost at a rotation"
    assert ticks[-1][-1] == 12 * 30 - 1 and recording.EVENTS in read_all(files[-1])
    with pytest.raises(ValueError):
        recording.Session(tmp_path, 0, 1.0, 1, {})


def test_train_and_fit_record_their_runs(tmp_path: Path) -> None:
    """``daisyd train --record`` and ``daisyd fit --record``: every tick's state (no tick missing),
    every cycle, and for the training its learning curve, one row per iteration; ``replay`` reads them."""
    library = tmp_path / "lib"
    shutil.copytree(Path(__file__).resolve().parent.parent / "daisyd" / "default_library", library)
    train = tmp_path / "train.mcap"
    out = daisyd("train", "forward", "--library", str(library), "--iterations", "2", "--updates-per-iteration", "20",
                 "--eval-cycles", "1", "--validation-cycles", "1", "--record", str(train), "--json", timeout=300.0)
    assert out.returncode == 0, out.stderr
    topics = read_all(train)
    states = [recording.decode_state(d) for _, d, _ in topics[recording.STATE]]
    ticks = np.array([s["tick"] for s in states])
    assert ticks[0] == 0 and np.all(np.diff(ticks) == 1), "a tick is missing from /daisyd/state"
    curve = [json.loads(d) for _, d, _ in topics[recording.LEARNING_CURVE]]
    assert [row["iteration"] for row in curve] == [1, 2] and all(row["eval"] for row in curve)
    cycles = [json.loads(d) for _, d, _ in topics[recording.CYCLE]]
    assert cycles and all(c["name"] == "forward" for c in cycles)
    summary = json.loads(daisyd("replay", str(train), "--json").stdout)
    assert summary["metadata"]["kind"] == "train" and summary["topics"][recording.LEARNING_CURVE]["messages"] == 2
    fit = tmp_path / "fit.mcap"
    out = daisyd("fit", "--library", str(library), "--cycles", "4", "--record", str(fit), "--json")
    assert out.returncode == 0, out.stderr
    topics = read_all(fit)
    assert len(topics[recording.CYCLE]) >= 4 and topics[recording.STATE]
    assert json.loads(daisyd("replay", str(fit), "--json").stdout)["metadata"]["kind"] == "fit"


# -- the recording process -------------------------------------------------------------------------------------
_KILLED_MID_RUN = """
import os, signal, sys, time
from daisyd import recording
from daisyd.control import ControlLoop
from daisyd.sim.backend import PyBulletBackend
sim = PyBulletBackend(rate_hz=240.0, physics_hz=240.0)
rec = recording.Recorder()
rec.open_file(sys.argv[1], {"kind": "test"})
loop = ControlLoop(sim)
rec.attach(loop)
sim.enable()
for _ in range(120):
    loop.tick()
rec.event("last", "the last message before the kill")
time.sleep(4 * recording.BATCH_S)  # sent to the recording process
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_recording_survives_its_process_being_killed(tmp_path):
    """kill -9 of the process that records: the recording process reads the end of its input and finishes
    the file, every tick in it (nothing is lost with the process that made it)."""
    path = tmp_path / "killed.mcap"
    out = subprocess.run([sys.executable, "-c", _KILLED_MID_RUN, str(path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == -9, out.stderr
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            with path.open("rb") as f:
                summary = make_reader(f).get_summary()
            if summary is not None:
                break
        except Exception:  # noqa: BLE001 - not finished yet
            pass
        time.sleep(0.1)
    topics = read_all(path)
    assert summary is not None and summary.statistics.message_count == sum(len(v) for v in topics.values())
    ticks = [recording.decode_state(d)["tick"] for _, d, _ in topics[recording.STATE]]
    assert ticks == list(range(120))
    assert len(topics[recording.EVENTS]) == 1


def test_a_recording_process_that_dies_is_reported_not_waited_for(tmp_path):
    """The recording process killed: the next command says so at once, and ticks are dropped, not queued."""
    rec = recording.Recorder()
    rec.open_file(tmp_path / "r.mcap", {"kind": "test"})
    rec._process.kill()
    rec._process.wait()
    deadline = time.monotonic() + 10
    while rec._gone is None and time.monotonic() < deadline:
        time.sleep(0.01)
    started = time.monotonic()
    with pytest.raises(recording.RecorderGone, match="ended"):
        rec.open_file(tmp_path / "s.mcap")
    assert time.monotonic() - started < 1.0
    rec.close()
    before = rec.dropped
    rec.event("after", "the recorder is closed")
    assert rec.dropped == before + 1


def test_ticks_go_round_the_ring_in_order_and_past_it_are_dropped(tmp_path, sim):
    """A ring of 64 rows, written 40 ticks at a time between batches, wraps and keeps every tick and the
    place of the items between them; a burst longer than the ring loses its excess, counted."""
    rec = recording.Recorder(max_ticks=64)
    path = rec.open_file(tmp_path / "ring.mcap", {"kind": "test"})
    state = sim.read()
    command = np.zeros(N_JOINTS)
    for burst in range(10):
        for i in range(40):
            rec.on_step(40 * burst + i, replace(state, t=(40 * burst + i) / RATE_HZ), command, None, "idle")
        rec.event("burst", f"after {40 * (burst + 1)} ticks")
        time.sleep(3 * recording.BATCH_S)
    assert rec.dropped == 0
    for i in range(100):
        rec.on_step(400 + i, replace(state, t=(400 + i) / RATE_HZ), command, None, "idle")
    assert rec.dropped == 36
    rec.close_file(path)
    rec.close()
    topics = read_all(path)
    states = topics[recording.STATE]
    assert [recording.decode_state(d)["tick"] for _, d, _ in states] == list(range(464))
    stamp = {recording.decode_state(d)["tick"]: t for t, d, _ in states}
    assert [t for t, _, _ in topics[recording.EVENTS]] == [stamp[40 * (b + 1) - 1] for b in range(10)]
