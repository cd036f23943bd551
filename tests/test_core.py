"""The control core (daisyd.core): a process of its own that owns the simulated robot and its loop.

A stand-in daemon (``tests/core_walker.py``) walks the robot through the core; the tests stop its feed
(SIGSTOP) or kill it (SIGKILL) and check that the core stood the robot on its own, in time, without
letting the body down, and says so once a daemon is back."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from core_walker import KEY

from daisyd.control import AheadScheduler, CycleRecord, CycleRequest
from daisyd.core import CoreClient
from daisyd.core.client import HEARTBEAT_PRIORITY, CoreGone
from daisyd.daemon.config import load_config
from daisyd.daemon.loop import Conflict
from daisyd.gaits import tripod_forward
from daisyd.library import STAND
from daisyd.primitives import StandStill
from daisyd.sim.backend import PyBulletBackend
from daisyd.types import Pose

HERE = Path(__file__).resolve().parent


def attach(data_dir: Path, **overrides: Any) -> CoreClient:
    # The walker's settings (tests/core_walker.py), so that a test can attach to the core it started.
    overrides.setdefault("core_timeout_ms", 100.0)
    client = CoreClient(load_config(None, data_dir=str(data_dir), control_process=True, camera_hz=0.0,
                                    **overrides), None, KEY)
    client.start()
    return client


def wait_until(predicate: Any, timeout: float = 10.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise TimeoutError("condition not met in time")


@pytest.fixture
def core(tmp_path: Path) -> Iterator[CoreClient]:
    client = attach(tmp_path)
    yield client
    client.stop()
    client.close()


def test_commands_cycles_and_the_estop_go_through_the_core(core: CoreClient) -> None:
    assert core.core_pid != os.getpid() and core.process is not None
    # The daemon's side at normal priority, the receiver of the core's ticks included, but for the heartbeat
    # (the lowest real-time priority, where this process may ask for it: root, as CI); the core's loop real
    # time, and it says how the kernel preempts.
    assert os.sched_getscheduler(core._receiver.native_id or 0) == os.SCHED_OTHER
    if os.geteuid() == 0:
        assert os.sched_getscheduler(core._heart.native_id or 0) == os.SCHED_FIFO
        assert os.sched_getparam(core._heart.native_id or 0).sched_priority == HEARTBEAT_PRIORITY
        assert core.scheduling.split(": ", 1)[1].startswith("fifo 10, kernel preemption ")
    assert core.rate_hz == 240.0 and isinstance(core.backend, PyBulletBackend)
    records: list[CycleRecord] = []
    core.add_listeners(cycle=records.append)
    with pytest.raises(Conflict):
        core.start_cycle(CycleRequest("forward", tripod_forward(), 1.0))  # disabled
    core.enable()
    assert core.enabled
    cycles = iter([CycleRequest("forward", tripod_forward(), 1.0, tag="a"),
                   CycleRequest("forward", tripod_forward(), 1.0, tag="b")])
    core.scheduler = lambda last: next(cycles, None)
    wait_until(lambda: len(records) >= 2, timeout=5.0)
    a, b = records[:2]
    assert a.complete and b.complete and len(a.samples) == len(b.samples) == 100
    assert b.end is not None and b.end.pose.x > 0.5  # two cycles of the tripod gait: ~0.8 m
    # The second cycle was asked for as the first ended and queued: the robot stood a few ticks at most.
    assert b.start.t - a.end.t < 0.05  # type: ignore[union-attr]
    wait_until(lambda: core.control.active_name == "hold")
    assert core.health().healthy
    assert core.stats["ticks"] > 0 and core.scheduling.startswith(f"core process {core.core_pid}")

    core.estop("test")
    assert core.estopped and not core.enabled
    with pytest.raises(Conflict):
        core.enable()
    core.reset_estop()
    assert not core.estopped
    core.enable()
    assert core.enabled
    # A cycle started at once and cut short: its record (samples kept) is the one the listeners got.
    core.scheduler = None
    core.start_cycle(CycleRequest("forward", tripod_forward(), 1.0, tag="c"))
    wait_until(lambda: core.control.active_name == "forward")
    time.sleep(0.2)
    cut = core.abort_cycle()
    assert cut is not None and cut is records[-1] and not cut.complete and 0 < len(cut.samples) < 100
    # The simulator's reset, made by the core between two ticks.
    state = core.call_on_loop(lambda: core.backend.reset(Pose(1.0, 2.0, 0.2), settle_s=0.0)).result(timeout=10)  # type: ignore[attr-defined]
    assert state.pose.x == pytest.approx(1.0, abs=0.02) and state.pose.y == pytest.approx(2.0, abs=0.02)
    wait_until(lambda: abs(core.latest_state().pose.x - 1.0) < 0.05)  # type: ignore[union-attr]
    core.disable()
    assert not core.enabled


def test_an_ahead_scheduler_is_asked_while_the_cycle_before_plays_and_no_boundary_waits(tmp_path: Path) -> None:
    # A feed timeout this test's process keeps on a loaded machine: a stand is not what it is about.
    core = attach(tmp_path, core_timeout_ms=2000.0)
    try:
        _ahead(core)
    finally:
        core.stop()
        core.close()


def _ahead(core: CoreClient) -> None:
    records: list[CycleRecord] = []
    core.add_listeners(cycle=records.append)
    core.enable()
    #: (records the daemon had when the scheduler was asked, the tag of the record it was handed)
    asked: list[tuple[int, str | None]] = []
    tags = iter("abcd")

    def schedule(last: CycleRecord | None) -> CycleRequest | None:
        asked.append((len(records), last.tag if last is not None else None))
        tag = next(tags, None)
        return CycleRequest("forward", tripod_forward(), 0.5, tag=tag) if tag is not None else None

    core.scheduler = AheadScheduler(schedule)
    wait_until(lambda: len(records) >= 2)
    # b was asked for once a played (no record yet), c once b played, with a's record.
    assert asked[:3] == [(0, None), (0, None), (1, "a")]
    a, b = records[:2]
    assert a.complete and b.complete, [r.message() for r in core.held_reports]
    # b was waiting in the core when a ended: it began on the next tick (1/240 s on), no tick held between.
    assert b.start.t - a.end.t < 1.5 / core.rate_hz  # type: ignore[union-attr]

    # A cycle queued ahead that the core drops (the one playing cut short) is offered again, not lost.
    wait_until(lambda: core.control.active_name == "forward" and core.latest is not None
               and core.latest.cycle_tag == "c" and core._queued is not None)
    cut = core.abort_cycle()
    assert cut is not None and cut.tag == "c" and not cut.complete
    wait_until(lambda: any(r.tag == "d" and r.complete for r in records))
    assert [r.tag for r in records] == ["a", "b", "c", "d"]
    assert [r.complete for r in records] == [True, True, False, True]
    core.scheduler = None


class _Events:
    def __init__(self) -> None:
        self.posted: list[tuple[str, dict[str, Any]]] = []

    def post(self, kind: str, message: str, level: str = "info", **data: Any) -> None:
        self.posted.append((kind, data))


def test_a_silence_of_the_daemon_below_the_timeout_is_reported_without_a_stand(tmp_path: Path) -> None:
    events = _Events()
    client = CoreClient(load_config(None, data_dir=str(tmp_path), control_process=True, camera_hz=0.0,
                                    core_timeout_ms=5000.0), events, KEY)
    client.start()
    try:
        with client._send_lock:  # nothing (no heartbeat) reaches the core meanwhile
            time.sleep(0.3)
        # The silence held above is reported (a loaded machine may report a shorter one before it).
        late = wait_until(lambda: [d for k, d in events.posted if k == "core_feed_late" and d["silent_ms"] > 200.0])
        assert late[0]["silent_ms"] < 5000.0
        assert not client.held_reports and not any(k == "core_held" for k, _ in events.posted)
    finally:
        client.stop()
        client.close()


def test_a_core_with_other_settings_is_not_attached_to(core: CoreClient, tmp_path: Path) -> None:
    with pytest.raises(RuntimeError, match="other settings"):
        attach(tmp_path, rate_hz=200.0)
    assert core.health().healthy


def walker(data_dir: Path) -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen([sys.executable, str(HERE / "core_walker.py"), str(data_dir)], stdout=subprocess.PIPE,
                            text=True, cwd=HERE.parent)
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert line, "the walker did not start"
    return proc, int(json.loads(line)["core_pid"])


def stop_core(pid: int) -> None:
    os.kill(pid, signal.SIGTERM)
    wait_until(lambda: not os.path.exists(f"/proc/{pid}") or "zombie" in Path(f"/proc/{pid}/status").read_text(),
               timeout=20.0)


def test_the_core_stands_when_the_feed_stops_and_says_so_when_it_is_back(tmp_path: Path) -> None:
    proc, core_pid = walker(tmp_path)
    try:
        time.sleep(0.5)
        stopped = time.time()
        proc.send_signal(signal.SIGSTOP)
        time.sleep(0.5)
        proc.send_signal(signal.SIGCONT)
        assert proc.stdout is not None
        held = json.loads(proc.stdout.readline())["held"]
        assert "no message from the daemon" in held["reason"] and held["enabled"]
        assert held["was_playing"] == "forward"
        # Stood after the configured 100 ms of silence (the last heartbeat came up to 20 ms before the stop),
        # the hold's first tick within 50 ms of the decision.
        assert held["fed_before_s"] >= 0.1 and 0.07 < held["at"] - stopped < 0.3
        assert 0.45 < held["silent_s"] < 1.5  # stopped for 0.5 s
        assert held["held_at"] is not None and held["held_at"] - held["at"] < 0.05
        # Watched from the stand until the feed came back (0.4 s, 96 ticks): the body stayed up.
        assert held["ticks_watched"] > 50 and held["z_at_stop"] - held["z_min"] < 0.03
    finally:
        proc.send_signal(signal.SIGCONT)
        proc.terminate()
        proc.wait(30)
    assert not os.path.exists(f"/proc/{core_pid}") or "zombie" in Path(f"/proc/{core_pid}/status").read_text()


def test_the_core_stands_when_the_daemon_is_killed_and_a_new_daemon_takes_over(tmp_path: Path) -> None:
    proc, core_pid = walker(tmp_path)
    try:
        time.sleep(0.7)
        killed = time.time()
        proc.kill()
        proc.wait(10)
        time.sleep(1.0)
        client = attach(tmp_path)
    except BaseException:
        stop_core(core_pid)
        raise
    try:
        assert client.core_pid == core_pid and client.process is None  # the same core, not a new one
        report = wait_until(lambda: client.held_reports[:1], timeout=5.0)[0]
        # The walker's process seen dying (its main thread's /proc stat), or its connection closed (read) or
        # broken (written), or on a loaded machine the silence of a walker starved of the CPU for 100 ms
        # just before: stood within half a second of the kill on any load (how soon is a figure of
        # `daisyd bench failover`: 6-9 ms, benchmarks/core).
        assert any(why in report.reason for why in ("daemon's process", "connection", "no message")), report.reason
        assert report.was_playing == "forward"
        assert report.held_at is not None and report.held_at - killed < 0.5
        assert math.isfinite(report.z_min) and report.z_at_stop - report.z_min < 0.03
        # The robot stood, enabled, all along; the new daemon walks it on.
        assert client.enabled and client.latest_state().pose.z > 0.15  # type: ignore[union-attr]
        x0 = client.latest_state().pose.x  # type: ignore[union-attr]
        client.scheduler = lambda last: CycleRequest("forward", tripod_forward(), 1.0)
        wait_until(lambda: client.latest_state().pose.x > x0 + 0.2, timeout=5.0)  # type: ignore[union-attr]
        client.scheduler = lambda last: CycleRequest(STAND, StandStill(), 1.0)
    finally:
        client.stop()
        client.close()
    assert not os.path.exists(f"/proc/{core_pid}") or "zombie" in Path(f"/proc/{core_pid}/status").read_text()


def test_the_core_sees_a_killed_daemon_dying_before_its_connection_closes(tmp_path: Path) -> None:
    """The core's watch on the daemon's process (daisyd.core.process._Peer): nothing while the daemon
    lives or is stopped (SIGSTOP: the feed's timeout covers a hung daemon), dying from the moment it is
    killed, whether its socket has closed yet or not, as a zombie and once reaped."""
    from daisyd.core.process import _Peer

    address = str(tmp_path / "peer.sock")
    listener = socket.socket(socket.AF_UNIX)
    listener.bind(address)
    listener.listen()
    child = subprocess.Popen([sys.executable, "-c", "import socket, sys, time\n"
                              "s = socket.socket(socket.AF_UNIX); s.connect(sys.argv[1]); time.sleep(60)", address])
    try:
        conn, _ = listener.accept()
        peer = _Peer(conn)
        assert peer.pid == child.pid and peer.dying() is None
        child.send_signal(signal.SIGSTOP)
        wait_until(lambda: Path(f"/proc/{child.pid}/stat").read_text().split(") ")[1][0] == "T")
        assert peer.dying() is None
        child.kill()
        reason = wait_until(peer.dying, timeout=2.0)
        assert f"({child.pid})" in reason and ("killed" in reason or "exiting" in reason)
        child.wait(10)  # reaped: its /proc entry is gone, and a pid used again is not it
        assert peer.dying() == f"the daemon's process ({child.pid}) is gone"
        peer.close()
        assert peer.dying() is None
        conn.close()
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
        listener.close()
    # A connection from this process itself (or one whose peer is unknown) is not watched.
    a, b = socket.socketpair(socket.AF_UNIX)
    with a, b:
        assert _Peer(a).pid is None and _Peer(a).dying() is None


def test_a_message_the_core_cannot_read_stands_the_robot_and_ends_that_connection(tmp_path: Path) -> None:
    # What a tensor sent by file descriptor did (an AuthenticationError in the core's receiver): the thread
    # that reads the daemon's messages died, the loop went unfed and every call waited out its timeout.
    client = attach(tmp_path)  # started the core: closing it ends the core, so it stays open to the end
    try:
        client.enable()
        client.scheduler = lambda last: CycleRequest("forward", tripod_forward(), 1.0)
        wait_until(lambda: client.latest_state() is not None)
        x0 = client.latest_state().pose.x  # type: ignore[union-attr]
        wait_until(lambda: client.latest_state().pose.x > x0 + 0.05)  # type: ignore[union-attr]
        with client._send_lock:
            client._conn.send_bytes(b"\x80\x05 not a pickle")
        # The core lets this daemon go at once (its calls fail fast), and stands the robot.
        gone = wait_until(lambda: client._gone, timeout=5.0)
        assert "connection closed" in gone and not client.health().healthy
        with pytest.raises(CoreGone):
            client.enable()
        other = attach(tmp_path)
        try:
            assert other.core_pid == client.core_pid
            report = wait_until(lambda: other.held_reports[:1], timeout=5.0)[0]
            assert "could not be read" in report.reason and "UnpicklingError" in report.reason
            assert report.was_playing == "forward" and report.z_at_stop - report.z_min < 0.03
            assert other.enabled and other.latest_state().pose.z > 0.15  # type: ignore[union-attr]
        finally:
            other.close()
    finally:
        client.stop()
        client.close()
