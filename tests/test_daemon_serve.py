"""``daisyd serve`` as a real process: SIGTERM stops the motors first, then saves, then exits; systemd's
notify protocol (READY, a watchdog fed only while the loop is healthy); bad configuration is refused."""

from __future__ import annotations

import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_daemon_support import REPO, Served, gait_library, wait_for

from daisyd.daemon.config import load_config
from daisyd.daemon.notify import Notifier, Watchdog
from daisyd.daemon.service import make_backend


@pytest.fixture(scope="module")
def library(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return gait_library(tmp_path_factory.mktemp("serve-lib") / "library", fit_cycles=0)


def data_dir_with(library: Path, tmp_path: Path) -> Path:
    import shutil

    shutil.copytree(library, tmp_path / "library")
    return tmp_path


def test_sigterm_stops_motors_then_saves_then_exits(library: Path, tmp_path: Path) -> None:
    data = data_dir_with(library, tmp_path)
    s = Served(data, "--camera-hz", "0").wait_ready()
    try:
        s.call("POST", "/api/enable")
        run = s.call("POST", "/api/play", {"primitive": "forward", "cycles": 30})
        wait_for(lambda: s.call("GET", "/api/state")["primitive"] == "forward", timeout=5.0)
        time.sleep(0.5)
    finally:
        code = s.terminate()
    assert code == 0
    db = sqlite3.connect(data / "daisyd.sqlite")
    events = db.execute("SELECT id, kind, message FROM events ORDER BY id").fetchall()
    kinds = [k for _, k, _ in events]
    first_stop = next(i for i, (_, k, m) in enumerate(events) if k == "motors_stopped" and "signal 15" in m)
    saved = kinds.index("state_saved")
    assert first_stop < saved < kinds.index("stopped")
    # Nothing moved after the signal: no event between the signal and the save restarts the motors.
    assert "enabled" not in kinds[first_stop:]
    status, = db.execute("SELECT status FROM runs WHERE id = ?", (run["run_id"],)).fetchone()
    assert status == "interrupted"


def test_sd_notify_ready_and_watchdog(library: Path, tmp_path: Path) -> None:
    data = data_dir_with(library, tmp_path)
    sock_path = str(tmp_path / "notify.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(sock_path)
        sock.settimeout(20.0)
        s = Served(data, "--camera-hz", "0", env={"NOTIFY_SOCKET": sock_path, "WATCHDOG_USEC": "300000"})
        try:
            messages: list[str] = []
            while not any(m.startswith("READY=1") for m in messages):
                messages.append(sock.recv(4096).decode())
            # READY comes once the loop ticks and the API answers.
            s.wait_ready(timeout=2.0)
            pings = 0
            deadline = time.monotonic() + 3.0
            while pings < 3 and time.monotonic() < deadline:
                if sock.recv(4096).decode() == "WATCHDOG=1":
                    pings += 1
            assert pings >= 3
        finally:
            assert s.terminate() == 0
        sock.settimeout(2.0)
        rest = []
        try:
            while True:
                rest.append(sock.recv(4096).decode())
        except TimeoutError:
            pass
        assert "STOPPING=1" in rest


def test_watchdog_is_withheld_while_the_loop_is_unhealthy(tmp_path: Path) -> None:
    path = str(tmp_path / "wd.sock")
    healthy = [True]
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(path)
        sock.settimeout(1.0)
        dog = Watchdog(Notifier(path), 0.02, lambda: (healthy[0], "no tick for 0.5 s"))
        dog.start()
        try:
            assert sock.recv(100) == b"WATCHDOG=1"
            healthy[0] = False
            time.sleep(0.05)
            got = []
            sock.settimeout(0.2)
            try:
                while True:
                    got.append(sock.recv(200).decode())
            except TimeoutError:
                pass
            later = got[got.index(next(m for m in got if m.startswith("STATUS=control loop unhealthy"))) + 1:]
            assert "WATCHDOG=1" not in later and dog.withheld > 0
        finally:
            dog.stop()


def test_the_watchdog_is_withheld_while_the_api_s_event_loop_is_hung(library: Path, tmp_path: Path) -> None:
    import threading

    from fastapi.testclient import TestClient

    from daisyd.daemon.app import create_app
    from daisyd.daemon.service import Daemon

    data = data_dir_with(library, tmp_path)
    daemon = Daemon(load_config(None, data_dir=str(data), camera_hz=0.0, allowed_hosts=["testserver"]))
    with TestClient(create_app(daemon)) as client:
        wait_for(lambda: daemon.watchdog_health()[0], timeout=10.0)
        release = threading.Event()
        # A handler that blocks the event loop (a sync call made on the loop's thread), until released.
        assert client.portal is not None
        hung = threading.Thread(target=client.portal.call, args=(release.wait,))
        hung.start()
        try:
            ok, reason = wait_for(lambda: None if (h := daemon.watchdog_health())[0] else h, timeout=10.0)
            assert not ok and "event loop has not run" in reason
            assert daemon.runner.health().healthy  # the loop itself is fine: only the API is hung
        finally:
            release.set()
            hung.join()
        wait_for(lambda: daemon.watchdog_health()[0], timeout=10.0)


def run_cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "daisyd", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=REPO)


def test_bad_configuration_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[daemon]\nport = 8080\nbakend = "sim"\n')
    r = run_cli("serve", "--config", str(bad), "--data-dir", str(tmp_path / "d"))
    assert r.returncode == 2 and "unknown key(s) in [daemon]: bakend" in r.stderr
    with pytest.raises(ValueError, match=r"\[hardware\] table"):
        make_backend(load_config(None, backend="hardware", data_dir=str(tmp_path / "d")))
    with pytest.raises(ValueError, match="port"):
        load_config(None, port=70000)
    with pytest.raises(ValueError, match="backend"):
        load_config(None, backend="quantum")


def test_config_defaults_bind_loopback(tmp_path: Path) -> None:
    c = load_config(None, data_dir=str(tmp_path))
    assert c.host == "127.0.0.1" and c.token_path == tmp_path / "token" and c.loop_rate_hz == 240.0
    f = tmp_path / "c.toml"
    f.write_text('[daemon]\nbackend = "sim"\nrate_hz = 200\ntoken_file = "secret/tok"\n[area]\nx_min = -3.0\n'
                 'x_max = 3.0\ny_min = -2\ny_max = 2\n[sim]\nfriction = 0.6\n')
    c = load_config(f, data_dir=str(tmp_path))
    assert c.loop_rate_hz == 200.0 and c.token_path == tmp_path / "secret" / "tok" and c.sim.friction == 0.6
    assert c.area.contains(2.9, -1.9) and not c.area.contains(3.1, 0.0)
    f.write_text("[area]\nx_min = 1.0\nx_max = 0.0\n")
    with pytest.raises(ValueError, match="area is empty"):
        load_config(f)


def test_every_value_is_checked_for_its_type_and_range_wherever_it_comes_from(tmp_path: Path) -> None:
    from daisyd.daemon.config import DaemonConfig, SimConfig

    f = tmp_path / "c.toml"
    for text, message in (('[daemon]\nport = "8080"\n', "[daemon] port: input should be a valid integer"),
                          ("[daemon]\ncontrol_process = 1\n", "[daemon] control_process: input should be a valid boolean"),
                          ("[daemon]\nrate_hz = nan\n", "[daemon] rate_hz: input should be a finite number"),
                          ("[daemon]\ntelemetry_hz = 0\n", "[daemon] telemetry_hz: input should be greater than or equal to 1"),
                          ("[daemon]\nfoxglove_port = 8080\n", "foxglove_port must not be the API's port"),
                          ('[daemon]\nallowed_hosts = "robot"\n', "[daemon] allowed_hosts: must be a list of host names"),
                          ("[daemon]\ndata_dir = 3\n", "[daemon] data_dir must be a path"),
                          ('[sim]\nfriction = "high"\n', "[sim] friction: input should be a valid number"),
                          ("[sim]\nfrction = 0.5\n", "unknown key(s) in [sim]: frction"),
                          ('[area]\nx_min = "a"\n', "[area] x_min: input should be a valid number"),
                          ("hardware = 3\n", "[hardware] must be a table")):
        f.write_text(text)
        with pytest.raises(ValueError) as raised:
            load_config(f)
        assert message in str(raised.value), (text, str(raised.value))
    with pytest.raises(ValueError, match="port"):
        load_config(None, port=0)  # a command-line override, checked the same way
    with pytest.raises(ValueError, match="realtime_priority"):
        DaemonConfig(realtime_priority=100)  # and a configuration built in code
    with pytest.raises(ValueError, match="seed"):
        SimConfig(seed=True)  # type: ignore[arg-type]
    f.write_text('[daemon]\nallowed_hosts = ["Robot.Lab"]\nestop_origins = ["HTTPS://Panel.lab:8443/"]\n'
                 "[sim]\nfriction = 1\n[area]\ny_min = -2\n")
    c = load_config(f, data_dir=str(tmp_path))
    assert c.allowed_hosts == ("robot.lab",) and c.estop_origins == ("https://panel.lab:8443",)
    assert isinstance(c.sim.friction, float) and c.area.y_min == -2.0 and c.control_process
