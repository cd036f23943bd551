"""The hardware backend keeps the backend contract, over the emulated Daisy on python-can virtual
buses; and the emulator works from the command line, in one process and between two."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from backend_contract import GOAL, BackendContract, assert_walks_like_the_simulator, assert_walks_to_a_goal
from daisyd import robot
from daisyd.drivers.config import CONFIG_DIR, load_config, with_channels
from daisyd.drivers.hardware import HardwareBackend, emulated_backend, make_hardware_backend

_ids = itertools.count()
ROOT = Path(__file__).resolve().parents[1]


def _backend(rate_hz: float = 100.0) -> HardwareBackend:
    cfg = with_channels(load_config(CONFIG_DIR / "emulated.toml"), f"-contract-{next(_ids)}")
    # 100 Hz and an 8 ms reply deadline: margin for a machine shared with other work. A short stop: closing
    # waits for it (tests/test_stops.py tries the robot's).
    return emulated_backend(replace(cfg, rate_hz=rate_hz, watchdog=replace(cfg.watchdog, reply_timeout_s=0.008),
                                    stop=replace(cfg.stop, max_s=1.0, stand_down_max_s=1.0)))


class TestHardwareBackend(BackendContract):
    @pytest.fixture
    def backend(self):
        b = _backend()
        yield b
        b.close()


def test_walks_like_the_simulated_backend() -> None:
    """The reference tripod over the protocol covers about the distance it covers in the simulator."""
    assert_walks_like_the_simulator(_backend(rate_hz=200.0))


def test_walks_to_a_goal_with_the_planner_like_the_simulated_backend() -> None:
    """MPC over primitives on the hardware backend over the protocol, as ``daisyd goto`` does in the
    simulator. The primitives are the hand-written reference gaits (a test of the hardware path, not of
    learning); the coarse models are fitted in the simulator."""
    from test_coarse import gait_library

    from daisyd.planner.coarse import fit_in_sim
    from daisyd.planner.runner import run_goal_episode

    library = gait_library()
    models = fit_in_sim(library, cycles=8)
    assert run_goal_episode(library, models, GOAL, max_cycles=12, tolerance_m=0.4).reached
    backend = _backend(rate_hz=200.0)
    assert_walks_to_a_goal(backend, backend._owned[0].true_pose, library, models)


def test_factory_starts_the_in_process_emulator() -> None:
    path = CONFIG_DIR / "emulated.toml"
    backend = make_hardware_backend(path)
    try:
        assert backend.rate_hz == load_config(path).rate_hz
        state = backend.read()
        assert state.q.shape == (18,) and np.allclose(state.q, robot.STAND_POSE, atol=0.05)
    finally:
        backend.close()


def _cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "daisyd", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def _lenient_config(tmp_path: Path) -> str:
    """emulated.toml with room for a machine shared with other work (100 Hz, long reply deadlines)."""
    text = (CONFIG_DIR / "emulated.toml").read_text()
    for a, b in (("rate_hz = 200.0", "rate_hz = 100.0"), ("reply_timeout_s = 0.004", "reply_timeout_s = 0.008"),
                 ("max_missed_replies = 20", "max_missed_replies = 50")):
        assert a in text
        text = text.replace(a, b)
    path = tmp_path / "emulated.toml"
    path.write_text(text)
    return str(path)


def test_cli_emulate_drive_walks_and_reports_an_injected_fault(tmp_path: Path) -> None:
    """It walks for the first emulated second, then a motor dies: the robot is stopped and says why."""
    r = _cli("emulate", "--drive", "--config", _lenient_config(tmp_path), "--seconds", "2.5", "--json", "--fault",
             "dead:back_right_base@1.0")
    assert r.returncode == 0, r.stderr
    figures = json.loads(r.stdout)
    assert figures["distance_m"] > 0.2
    assert figures["faults"] == ["back_right_base"] and "motor_fault" in figures["events"]
    assert figures["stopped_by"].startswith("trip") and figures["max_joint_speed_sent"] == 0.0


def test_cli_emulate_rejects_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    from daisyd.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["emulate", "--fault", "explode"])
    assert exc.value.code == 2 and "unknown fault kind" in capsys.readouterr().err
    assert main(["emulate", "--config", "/nonexistent.toml"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["emulate", "--seconds", "-1"]) == 2
    assert "--seconds" in capsys.readouterr().err
    assert main(["emulate", "--config", str(CONFIG_DIR / "emulated.toml")]) == 2
    assert "virtual buses exist inside one process" in capsys.readouterr().err
    bad = _cli("emulate", "--drive", "--config", str(CONFIG_DIR / "emulated-multicast.toml"), "--seconds", "1")
    assert bad.returncode == 2 and "virtual" in bad.stderr


MULTICAST_CLIENT = textwrap.dedent("""
    import json, sys, time
    from dataclasses import replace
    import numpy as np
    from daisyd.control import ControlLoop, CycleRequest
    from daisyd.drivers.config import load_config
    from daisyd.drivers.hardware import make_hardware_backend
    from daisyd.gaits import tripod_forward

    cfg = load_config(sys.argv[1])
    cfg = replace(cfg, watchdog=replace(cfg.watchdog, enable_timeout_s=1.0))
    backend = make_hardware_backend(cfg)
    deadline = time.monotonic() + 10
    while not backend.read().pose_valid and time.monotonic() < deadline:
        time.sleep(0.05)
    start = backend.read().pose
    backend.enable()
    ControlLoop(backend).play(CycleRequest("forward", tripod_forward(), 1.0))
    end = backend.read().pose
    print(json.dumps({"distance_m": float(np.hypot(end.x - start.x, end.y - start.y)),
                      "faults": list(backend.read().faults), "valid": backend.read().pose_valid,
                      "exchanges": backend.motors.stats.exchanges}))
    backend.close()
""")


def test_between_processes_over_udp_multicast(tmp_path: Path) -> None:
    """``daisyd emulate`` in one process, the hardware backend in another, python-can udp_multicast
    buses between them, inside a private network namespace (multicast needs a route on lo)."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare(1) and ip(8) to make a private network namespace")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"the kernel refuses a private network namespace: {probe.stderr.strip()}")
    client = tmp_path / "client.py"
    client.write_text(MULTICAST_CLIENT)
    config = CONFIG_DIR / "emulated-multicast.toml"
    # The emulator is ended by its pid once the client is done (it would stop by itself after 40 s).
    script = (f"ip link set lo up && ip route add 224.0.0.0/4 dev lo || exit 3; "
              f"{sys.executable} -m daisyd emulate --config {config} --seconds 40 --json > {tmp_path}/emu.log 2>&1 & "
              f"emu=$!; sleep 1.5; {sys.executable} {client} {config}; rc=$?; kill $emu; wait $emu; exit $rc")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run(["unshare", "-n", "sh", "-c", script], capture_output=True, text=True, timeout=60,
                       cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr + (tmp_path / "emu.log").read_text()
    figures = json.loads(r.stdout.strip().splitlines()[-1])
    assert figures["valid"] and figures["faults"] == []
    assert figures["distance_m"] > 0.2
    emulator = json.loads((tmp_path / "emu.log").read_text().strip().splitlines()[-1])
    assert emulator["frames_received"] > 18 * 100 and emulator["ticks"] >= 100
