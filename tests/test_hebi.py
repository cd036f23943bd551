"""The HEBI backend: the backend contract over the emulated group (PyBullet behind hebi-py's Group), its
command path against hebi-py's own imitation group, its stops, faults and watchdogs, its configuration, and
``daisyd serve --backend hebi``."""

from __future__ import annotations

import re
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

hebi = pytest.importorskip("hebi", reason="the HEBI backend needs hebi-py (pip install 'daisyd[hebi]')")

from test_daemon_support import Served, free_port, wait_for  # noqa: E402

from backend_contract import BackendContract, assert_walks_like_the_simulator, assert_walks_to_a_goal  # noqa: E402
from daisyd import robot  # noqa: E402
from daisyd.backend import BackendError, BackendInactive  # noqa: E402
from daisyd.drivers.config import CONFIG_DIR  # noqa: E402
from daisyd.drivers.hebi import (  # noqa: E402
    HebiBackend,
    HebiConfig,
    emulated_hebi_backend,
    load_hebi_config,
    make_hebi_backend,
)
from daisyd.drivers.hebi_emulator import EmulatedGroup  # noqa: E402

EMULATED = CONFIG_DIR / "hebi_emulated.toml"
IMITATION = CONFIG_DIR / "hebi_imitation.toml"
DAISY = CONFIG_DIR / "hebi_daisy.toml"


def _config(path: Path = EMULATED, **changes: object) -> HebiConfig:
    cfg = load_hebi_config(path)
    # 100 Hz and a short stop: margin for a machine shared with other work; closing waits for the stop.
    return replace(cfg, rate_hz=100.0, stop=replace(cfg.stop, max_s=1.0, stand_down_max_s=1.0), **changes)  # type: ignore[arg-type]


def _emulated(**changes: object) -> HebiBackend:
    return emulated_hebi_backend(_config(**changes))


class TestHebiBackend(BackendContract):
    @pytest.fixture
    def backend(self):
        b = _emulated()
        yield b
        b.close()


@pytest.fixture
def emulated():
    b = _emulated()
    yield b
    b.close()


def _group(b: HebiBackend) -> EmulatedGroup:
    assert isinstance(b.group, EmulatedGroup)
    return b.group


def test_the_shipped_configurations_load() -> None:
    daisy = load_hebi_config(DAISY)
    assert daisy.group == "lookup" and daisy.family == "Daisy"
    assert daisy.names[:3] == ["base1", "shoulder1", "elbow1"] and daisy.names[3:6] == ["base3", "shoulder3", "elbow3"]
    assert daisy.models["X8-9"].max_speed == 3.14 and daisy.models["X8-16"].max_torque == 38.0
    assert [j.model for j in daisy.joints[:3]] == ["X8-9", "X8-16", "X8-9"]
    assert daisy.gains_file is not None and daisy.gains_file.is_file() and daisy.tracker.kind == "openvr"
    assert load_hebi_config(IMITATION).group == "imitation" and load_hebi_config(EMULATED).group == "emulated"


@pytest.mark.parametrize(("change", "message"), [
    (("group", '"wifi"'), "group must be one of"),
    (("command_mode", '"torque"'), "command_mode"),
    (("command_lifetime_s", "0.001"), "must cover two ticks"),
    (("gains_file", '"missing.xml"'), "does not exist"),
    (("family", '""'), "family"),
])
def test_bad_configurations_are_refused(tmp_path: Path, change: tuple[str, str], message: str) -> None:
    key, value = change
    text = re.sub(rf"(?m)^{key} = .*$", f"{key} = {value}", IMITATION.read_text())
    (tmp_path / "hebi_daisy_gains.xml").write_text((CONFIG_DIR / "hebi_daisy_gains.xml").read_text())
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_hebi_config(path)
    path.write_text(IMITATION.read_text().replace('back_right_elbow = { name = "elbow6"', 'back_right_elbow = { name = "elbow5"'))
    with pytest.raises(ValueError, match="used twice"):
        load_hebi_config(path)


def test_the_backend_sets_the_groups_feedback_rate_lifetime_and_gains(emulated: HebiBackend) -> None:
    g = _group(emulated)
    assert g.feedback_frequency == 100.0 and g.command_lifetime == 100
    # The gains file's position gains (30 N m/rad, 1 N m s/rad), sent at start and again at enable.
    assert np.all(g.position_kp == 30.0) and np.all(g.position_kd == 1.0) and np.all(g.velocity_kp == 5.0)
    emulated.enable()
    assert np.all(g.position_kp == 30.0)
    emulated.disable()  # the stop's hold carries the stop's gains
    assert np.all(g.position_kp == 200.0) and np.all(g.position_kd == 3.0)
    emulated.enable()
    assert np.all(g.position_kp == 30.0)


def test_state_carries_effort_and_temperature(emulated: HebiBackend) -> None:
    emulated.enable()
    for _ in range(20):
        emulated.write(np.zeros(18))
    s = emulated.read()
    assert s.temperature is not None and np.allclose(s.temperature, 25.0, atol=1.0)
    shoulders = [robot.joint_index(leg, "shoulder") for leg in robot.LEGS]
    assert s.tau is not None and np.all(np.abs(s.tau[shoulders]) > 0.5)  # the shoulders carry the body
    assert s.pose_valid and s.pose.z == pytest.approx(robot.stand_height(), abs=0.03)


def test_a_disabled_robot_is_held_up_then_laid_down(emulated: HebiBackend) -> None:
    """The damped stop, as on the CAN motors: the body does not drop when the robot is disabled."""
    g = _group(emulated)
    emulated.enable()
    for _ in range(20):
        emulated.write(np.zeros(18))
    standing = g.true_pose().z
    emulated.disable()
    assert emulated.stop_phase == "hold"
    heights = []
    t0 = time.monotonic()
    while emulated.stop_phase not in ("", "off") and time.monotonic() - t0 < 8.0:
        heights.append(g.true_pose().z)
        time.sleep(0.02)
    assert emulated.stop_phase == ""
    assert "motors_off" in emulated.events.kinds() and "stand_down" in emulated.events.kinds()
    # Held within 2 cm during the hold (the first 0.5 s), never below the belly.
    assert min(heights[:20]) > standing - 0.02
    assert min(heights) > 0.03


def test_modules_fall_without_commands_after_their_lifetime() -> None:
    """HEBI's command lifetime is the modules' own watchdog: with the host gone, the robot is let go of."""
    cfg = _config()
    with EmulatedGroup(cfg) as g:
        g.command_lifetime = 100
        cmd = hebi.GroupCommand(18)
        cmd.velocity = np.zeros(18)
        cmd.position = np.full(18, np.nan)
        for _ in range(10):
            g.send_command(cmd)
        standing = g.true_pose().z
        time.sleep(0.05)
        assert g.true_pose().z > standing - 0.01  # within its lifetime the last command still holds
        time.sleep(1.0)
        fbk = g.get_next_feedback()
        assert fbk is not None and np.all(fbk.command_lifetime_state == 0)
        assert g.true_pose().z < standing - 0.05  # let go of: it folds


def test_a_silent_group_trips_the_backend(emulated: HebiBackend) -> None:
    emulated.enable()
    for _ in range(5):
        emulated.write(np.zeros(18))
    _group(emulated).silence()
    time.sleep(0.4)  # past feedback_timeout_s (0.25 s)
    with pytest.raises(BackendInactive, match="tripped"):
        emulated.write(np.zeros(18))
    state = emulated.read()
    assert set(state.faults) == set(robot.JOINT_NAMES)
    assert "tripped" in emulated.events.kinds()
    _group(emulated).silence(False)
    time.sleep(0.2)
    assert emulated.read().faults == ()


def test_an_overheated_module_trips_and_the_mstop_latches(emulated: HebiBackend) -> None:
    emulated.enable()
    emulated.write(np.zeros(18))
    _group(emulated).heat("middle_left_shoulder", 105.0)
    with pytest.raises(BackendInactive):  # at the write after the hot module's feedback arrived
        for _ in range(100):
            emulated.write(np.zeros(18))
            time.sleep(0.01)
    assert "middle_left_shoulder" in emulated.read().faults
    with pytest.raises(BackendError, match="faulted"):
        emulated.enable()
    _group(emulated).heat("middle_left_shoulder", 30.0)
    time.sleep(0.1)
    emulated.enable()
    _group(emulated).press_mstop()
    time.sleep(0.1)
    state = emulated.read()
    assert "estop" in state.faults and not emulated.enabled
    with pytest.raises(BackendError, match="e-stop"):
        emulated.enable()


def test_the_host_watchdog_holds_the_joints(emulated: HebiBackend) -> None:
    g = _group(emulated)
    emulated.enable()
    cmd = np.zeros(18)
    cmd[robot.joint_index("front_right", "base")] = 0.5
    for _ in range(5):
        emulated.write(cmd)
    time.sleep(0.3)
    assert "watchdog" in emulated.events.kinds()
    fbk = g.get_next_feedback()
    assert fbk is not None and np.all(np.isfinite(fbk.position_command)) and np.all(fbk.velocity_command == 0.0)
    emulated.write(np.zeros(18))
    assert "watchdog_cleared" in emulated.events.kinds()


def test_walks_like_the_simulated_backend() -> None:
    """The reference tripod over the HEBI interface covers about the distance it covers in the simulator."""
    assert_walks_like_the_simulator(emulated_hebi_backend(replace(_config(), rate_hz=200.0)))


def test_walks_to_a_goal_with_the_planner() -> None:
    """MPC over primitives on the HEBI backend over the emulated group, as ``daisyd goto`` does in the simulator
    (the hand-written reference gaits as primitives, coarse models fitted in the simulator)."""
    from test_coarse import gait_library

    from daisyd.planner.coarse import fit_in_sim

    library = gait_library()
    models = fit_in_sim(library, cycles=8)
    backend = emulated_hebi_backend(replace(_config(), rate_hz=200.0))
    assert_walks_to_a_goal(backend, _group(backend).true_pose, library, models)


# -- the command path against hebi-py's imitation group ----------------------------------------------


@pytest.fixture
def imitation():
    b = make_hebi_backend(replace(load_hebi_config(IMITATION), command_mode="velocity"))
    yield b
    b.close()


def _fbk(b: HebiBackend):  # type: ignore[no-untyped-def]
    time.sleep(0.015)  # the imitation group's own feedback thread (200 Hz), well within the host watchdog
    fbk = b.group.get_next_feedback()
    assert fbk is not None
    return fbk


def test_imitation_velocity_commands_reach_the_modules_clamped(imitation: HebiBackend) -> None:
    assert isinstance(imitation.group, hebi.Group) and not isinstance(imitation.group, EmulatedGroup)
    assert imitation.group.command_lifetime == 100
    state = imitation.read()
    assert np.allclose(state.q, robot.STAND_POSE, atol=1e-6)  # told the stand pose once
    imitation.enable()
    cmd = np.zeros(18)
    shoulder = robot.joint_index("middle_right", "shoulder")
    base = robot.joint_index("front_left", "base")
    cmd[shoulder], cmd[base] = -50.0, 0.3
    imitation.write(cmd)
    fbk = _fbk(imitation)
    assert fbk.velocity_command[shoulder] == pytest.approx(-1.57, abs=1e-5)  # the X8-16's top speed
    assert fbk.velocity_command[base] == pytest.approx(0.3, abs=1e-6)
    assert np.all(np.isnan(fbk.position_command))  # velocity mode: no position set
    with pytest.raises(ValueError):
        imitation.write(np.full(18, np.nan))


def test_imitation_stop_holds_then_lets_go(imitation: HebiBackend) -> None:
    imitation.enable()
    imitation.write(np.zeros(18))
    q = imitation.read().q
    imitation.estop("test")
    fbk = _fbk(imitation)
    assert np.allclose(fbk.position_command, q, atol=1e-5) and np.all(fbk.velocity_command == 0.0)
    assert "estop" in imitation.read().faults
    with pytest.raises(BackendInactive):
        imitation.write(np.zeros(18))
    # Nothing moves on an imitation group: the stop rests, gives way and ends with nothing commanded.
    wait_for(lambda: "motors_off" in imitation.events.kinds(), timeout=5.0)
    fbk = _fbk(imitation)
    assert np.all(np.isnan(fbk.velocity_command))


def test_imitation_position_velocity_mode_integrates_the_reference() -> None:
    b = make_hebi_backend(IMITATION)
    try:
        b.enable()
        j = robot.joint_index("back_left", "elbow")
        cmd = np.zeros(18)
        cmd[j] = -1.0
        start = b.read().q[j]
        for _ in range(20):
            b.write(cmd)
            time.sleep(0.002)
        fbk = _fbk(b)
        assert fbk.velocity_command[j] == pytest.approx(-1.0)
        # The reference ran 20 ticks at -1 rad/s (0.1 s) but never more than position_lead_rad ahead of the
        # echoed position.
        assert start - 0.1 - 1e-6 <= b.read().q[j] < start - 0.02
    finally:
        b.close()


# -- the daemon ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("config", [IMITATION, EMULATED], ids=["imitation", "emulated"])
def test_daisyd_serve_backend_hebi_answers_health(tmp_path: Path, config: Path) -> None:
    text = re.sub(r"(?m)^port = \d+", f"port = {free_port()}", config.read_text())
    text = text.replace('gains_file = "hebi_daisy_gains.xml"', f'gains_file = "{CONFIG_DIR / "hebi_daisy_gains.xml"}"')
    path = tmp_path / "hebi.toml"
    path.write_text("[daemon]\ncamera_hz = 0\n\n" + text)
    with Served(tmp_path, "--backend", "hebi", config=path) as s:
        assert s.request("GET", "/api/health")[0] == 200
        assert s.call("GET", "/api/loop")["rate_hz"] == 200.0
        assert s.call("GET", "/api/status")["backend"] == "hebi"
        s.call("POST", "/api/enable")
        assert s.call("GET", "/api/state")["enabled"] is True
        s.call("POST", "/api/estop")
        assert s.call("GET", "/api/state")["enabled"] is False
