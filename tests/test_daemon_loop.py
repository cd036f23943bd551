"""The daemon's loop thread on the simulated Daisy: fixed rate, commands between ticks, e-stop, health."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from daisyd.control import CycleRequest
from daisyd.daemon.loop import Conflict, LoopRunner
from daisyd.gaits import tripod_forward
from daisyd.sim.backend import PyBulletBackend


@pytest.fixture
def runner() -> Iterator[LoopRunner]:
    backend = PyBulletBackend()
    r = LoopRunner(backend, 240.0, realtime_priority=10)  # falls back to normal scheduling without permission
    r.start()
    yield r
    r.stop()
    backend.close()


def test_ticks_at_the_rate_and_runs_calls_on_its_own_thread(runner: LoopRunner) -> None:
    t0, n0 = time.perf_counter(), runner.control.ticks
    time.sleep(1.0)
    rate = (runner.control.ticks - n0) / (time.perf_counter() - t0)
    assert rate == pytest.approx(240.0, rel=0.1)
    ident = runner.call_on_loop(threading.get_ident).result(timeout=1.0)
    assert ident != threading.get_ident() and ident == runner._thread.ident  # type: ignore[union-attr]
    assert runner.health().healthy
    assert runner.error_histogram.sum() > 200


def test_nothing_moves_until_enabled_and_estop_stops_within_a_tick(runner: LoopRunner) -> None:
    with pytest.raises(Conflict, match="enable"):
        runner.start_cycle(CycleRequest("forward", tripod_forward(), 1.0))
    q0 = runner.latest.state.q.copy()  # type: ignore[union-attr]
    time.sleep(0.2)
    assert np.allclose(runner.latest.state.q, q0, atol=1e-3)  # type: ignore[union-attr]
    runner.enable()
    runner.start_cycle(CycleRequest("forward", tripod_forward(), 1.0))
    time.sleep(0.3)
    assert runner.latest.primitive == "forward" and np.abs(runner.latest.command).max() > 0.1  # type: ignore[union-attr]
    runner.estop("test")
    tick = runner.control.ticks
    assert not runner.backend.enabled
    time.sleep(0.05)
    after = runner.latest
    assert after is not None and not after.enabled and not after.command.any() and after.tick >= tick
    with pytest.raises(Conflict, match="e-stop"):
        runner.enable()
    runner.reset_estop()
    assert not runner.backend.enabled  # a reset does not re-enable
    runner.enable()
    assert runner.backend.enabled


def test_a_stalled_loop_is_unhealthy_until_it_ticks_again(runner: LoopRunner) -> None:
    assert runner.health().healthy
    with runner._lock:  # a tick that cannot proceed, as a stuck backend would leave it
        time.sleep(0.3)
        h = runner.health()
    assert not h.healthy and "no tick" in h.reason
    time.sleep(0.1)
    assert runner.health().healthy
    runner.stop()
    assert not runner.health().healthy and "not running" in runner.health().reason


def test_a_late_tick_is_kept_with_the_work_before_it_and_the_wait_for_a_cpu(runner: LoopRunner) -> None:
    runner.call_on_loop(lambda: time.sleep(0.02)).result(timeout=2.0)  # 20 ms of work handed to the loop
    stall = wait_for_stall(runner)
    assert stall["calls_before_ms"] >= 19.0 and stall["work_before_ms"] >= stall["calls_before_ms"]
    # The kernel's schedstat, where it has one: the sleeping thread was not waiting for a CPU meanwhile.
    assert stall["cpu_wait_ms"] is None or 0.0 <= stall["cpu_wait_ms"] < stall["error_ms"]


def wait_for_stall(runner: LoopRunner) -> dict[str, Any]:
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        late = [s for s in list(runner.stalls) if s["calls_before_ms"] > 10.0]
        if late:
            return late[-1]
        time.sleep(0.01)
    raise AssertionError(f"no stall kept: {list(runner.stalls)}")


def test_the_pacer_statistics_are_numpys_percentiles() -> None:
    from daisyd.clock import Pacer

    pacer = Pacer(200.0)
    periods = np.random.default_rng(0).normal(0.005, 0.0002, 1999)
    pacer.periods.extend(periods)
    stats = pacer.stats()
    errors = np.abs(periods - 0.005) * 1e3
    assert stats["p50_error_ms"] == pytest.approx(np.percentile(errors, 50), abs=1e-12)
    assert stats["p99_error_ms"] == pytest.approx(np.percentile(errors, 99), abs=1e-12)
    assert stats["max_error_ms"] == pytest.approx(errors.max())


def test_the_heap_frozen_at_start_is_out_of_the_collectors_reach() -> None:
    import gc

    from daisyd.daemon.loop import freeze_heap

    try:
        freeze_heap()
        assert gc.get_freeze_count() > 10_000  # this process's modules and objects: none traversed again
        started = time.thread_time()  # CPU time: a full collection took 100-200 ms of it before the freeze
        gc.collect()
        assert time.thread_time() - started < 0.05
    finally:
        gc.unfreeze()


def test_the_kernels_preemption_model_is_named() -> None:
    from daisyd.daemon.loop import kernel_preemption

    assert kernel_preemption() in {"full", "rt", "lazy", "voluntary", "none", "unknown"}


def test_a_cycle_past_the_overspeed_trip_is_warned_of_once_per_primitive() -> None:
    """A job's finished cycle whose fastest joint moved past the hardware's overspeed trip posts one
    warning per primitive and run (the simulator does not stop; the robot would)."""
    from types import SimpleNamespace

    from daisyd.control import CycleRecord
    from daisyd.daemon.jobs.base import Job
    from daisyd.robot import STAND_POSE
    from daisyd.safety import OVERSPEED_FACTOR
    from daisyd.types import Pose, RobotState

    posted: list[tuple[str, str, dict[str, Any]]] = []

    class Events:
        def post(self, kind: str, message: str, level: str = "info", **data: Any) -> None:
            posted.append((kind, level, data))

    class Walk(Job):
        kind = "play"

        def next_cycle(self, last: CycleRecord | None) -> CycleRequest | None:
            return None

        def work(self) -> None:
            pass

    start = RobotState(0.0, STAND_POSE.copy(), np.zeros(18), Pose(0, 0, 0.2, 0, 0, 0), True)
    job = Walk(SimpleNamespace(events=Events()), {})  # type: ignore[arg-type]
    for name, peak in (("forward", 1.5), ("forward", OVERSPEED_FACTOR + 0.3), ("forward", 3.0), ("turn_right", 2.2)):
        job.records.put(CycleRecord(name, 1.0, start, complete=True, peak_speed_ratio=peak))
    assert len(job.take_records(timeout=0.0)) == 4
    assert [(k, lvl, d["primitive"], d["peak_speed_ratio"]) for k, lvl, d in posted] == [
        ("joint_overspeed", "warning", "forward", round(OVERSPEED_FACTOR + 0.3, 3)),
        ("joint_overspeed", "warning", "turn_right", 2.2)]
