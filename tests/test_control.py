import numpy as np
import pytest

from daisyd import robot
from daisyd.control import ControlLoop, CycleRequest
from daisyd.gaits import tripod_forward
from daisyd.primitives import SinusoidPrimitive, StandStill


def _still() -> SinusoidPrimitive:
    return SinusoidPrimitive(np.zeros(18), np.zeros(18), robot.STAND_POSE)


@pytest.mark.parametrize("period_s", [0.5, 1.0, 2.0])
def test_a_cycle_has_its_period_and_its_samples(sim, period_s):
    sim.enable()
    loop = ControlLoop(sim)
    record = loop.play(CycleRequest("forward", tripod_forward(), period_s, samples_per_cycle=100))
    assert record.complete and record.end is not None
    assert record.end.t - record.start.t == pytest.approx(period_s, abs=1.5 / sim.rate_hz)
    assert len(record.samples) == 100
    phases = np.array([s.phase for s in record.samples])
    assert phases[0] == 0.0 and np.all(np.diff(phases) > 0) and phases[-1] < 1.0
    # Samples are spread evenly over the cycle, whatever the ticks per cycle.
    assert np.allclose(phases, np.arange(100) / 100, atol=1.0 / (period_s * sim.rate_hz))
    assert [s.index for s in record.samples] == list(range(100))


def test_a_cycle_records_its_fastest_joint_at_every_tick(sim):
    """The record's peak joint speed is the largest of every tick's, not only the samples' (one tick
    in two or three at 240 Hz and 100 samples per cycle)."""
    sim.enable()
    loop = ControlLoop(sim)
    ticks: list[float] = []
    loop.tick_listeners.append(lambda t: ticks.append(robot.speed_ratio(t.state.qd)) if t.primitive == "forward" else None)
    loop.play(CycleRequest("forward", tripod_forward(), 1.0))
    ticks.clear()
    record = loop.play(CycleRequest("forward", tripod_forward(), 1.0))
    samples = max(robot.speed_ratio(s.state.qd) for s in record.samples)
    assert record.peak_speed_ratio == pytest.approx(max(ticks)) and record.peak_speed_ratio >= samples > 0.5
    qd = np.zeros(18)
    qd[[2, 5]] = [np.nan, -3.0 * robot.MAX_SPEED[5]]
    assert robot.speed_ratio(qd) == pytest.approx(3.0)  # a joint that gives no reading is skipped
    assert robot.speed_ratio(np.full(18, np.nan)) == 0.0


def test_the_primitive_is_tracked(sim):
    sim.enable()
    loop = ControlLoop(sim)
    loop.play(CycleRequest("forward", tripod_forward(), 1.0))
    record = loop.play(CycleRequest("forward", tripod_forward(), 1.0))
    err = np.array([s.state.q - s.target for s in record.samples[10:]])
    assert np.sqrt(np.mean(err ** 2)) < 0.08  # rad: the feed-forward keeps the PD lag small


def test_exploration_offsets_are_recorded_held_and_reported_by_their_ticks(sim):
    sim.enable()
    loop = ControlLoop(sim)
    offset = np.zeros(18)
    offset[robot.joint_index("front_right", "base")] = 0.2
    ticks = []
    loop.tick_listeners.append(ticks.append)
    request = CycleRequest("explore", _still(), 1.0, samples_per_cycle=10, noise=np.tile(offset, (10, 1)), tag="x")
    record = loop.play(request)
    assert [s.index for s in record.samples] == list(range(10))
    assert all(np.allclose(s.action - s.target, offset) for s in record.samples)
    taken = [t for t in ticks if t.sample is not None]
    assert [t.sample.index for t in taken] == list(range(10)) and all(t.cycle_tag == "x" for t in taken)
    assert all(t.sample is s for t, s in zip(taken, record.samples, strict=True))
    with pytest.raises(ValueError, match="shape"):
        CycleRequest("explore", _still(), 1.0, samples_per_cycle=10, noise=np.zeros((9, 18)))
    j = robot.joint_index("front_right", "base")
    assert record.end.q[j] - robot.STAND_POSE[j] == pytest.approx(0.2, abs=0.03)


def test_abort_keeps_the_samples_and_holds(sim):
    sim.enable()
    seen = []
    loop = ControlLoop(sim)
    loop.cycle_listeners.append(seen.append)
    loop.start(CycleRequest("forward", tripod_forward(), 1.0))
    for _ in range(60):
        loop.tick()
    record = loop.abort()
    assert record is not None and not record.complete and seen == [record]
    assert len(record.samples) == 25
    assert loop.active_name == "hold"
    for _ in range(50):
        loop.tick()
    assert np.all(np.abs(sim.read().qd) < 0.3)


def test_inactive_backend_is_only_read(sim):
    loop = ControlLoop(sim, scheduler=lambda last: CycleRequest("forward", tripod_forward(), 1.0))
    t0 = sim.read().t
    telemetry = [loop.tick() for _ in range(5)]
    assert all(not t.enabled and np.all(t.command == 0) for t in telemetry)
    assert sim.read().t == t0  # nothing was written, nothing moved
    with pytest.raises(RuntimeError):
        loop.play(CycleRequest("stand", StandStill(), 0.1))


def test_scheduler_chains_cycles(sim):
    sim.enable()
    asked = []

    def scheduler(last):
        asked.append(last)
        return CycleRequest("forward", tripod_forward(), 0.25) if len(asked) < 3 else None

    loop = ControlLoop(sim, scheduler=scheduler)
    records = []
    loop.cycle_listeners.append(records.append)
    for _ in range(int(0.25 * 240) * 3 + 5):
        loop.tick()
    assert len(records) == 2 and asked[0] is None and asked[1] is records[0]
    assert loop.active_name == "hold"
