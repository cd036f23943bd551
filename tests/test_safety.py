import numpy as np
import pytest

from daisyd import robot, safety


def test_command_law_is_the_papers():
    q = robot.STAND_POSE.copy()
    q_des = q + 0.01
    qd = np.full(18, 0.2)
    ff = np.full(18, 0.05)
    out = safety.command_law(q_des, q, qd, ff, safety.Gains(kp=20.0, kd=0.1))
    assert np.allclose(out, 20.0 * 0.01 - 0.1 * 0.2 + 0.05)


def test_velocity_is_clamped_to_each_motors_limit():
    q = robot.STAND_POSE.copy()
    out = safety.command_law(q + 1.0, q - 0.0, np.zeros(18))
    assert np.allclose(out, np.minimum(20.0 * np.minimum(q + 1.0, robot.JOINT_UPPER) - 20.0 * q, robot.MAX_SPEED))
    assert np.all(np.abs(safety.command_law(q - 5.0, q, np.zeros(18))) <= robot.MAX_SPEED)


def test_targets_outside_the_range_are_clipped():
    q = robot.STAND_POSE.copy()
    far = np.full(18, 100.0)
    assert np.allclose(safety.clamp_positions(far), robot.JOINT_UPPER)
    out = safety.command_law(far, q, np.zeros(18), gains=safety.Gains(kp=1.0, kd=0.0))
    assert np.allclose(out, np.minimum(robot.JOINT_UPPER - q, robot.MAX_SPEED))


def test_never_drives_further_past_a_limit():
    q = robot.JOINT_UPPER + 0.05
    qd = safety.stop_at_limits(np.full(18, 1.0), q)
    assert np.all(qd == 0.0)
    assert np.all(safety.stop_at_limits(np.full(18, -1.0), q) == -1.0)  # back inside is allowed
    q = robot.JOINT_LOWER - 0.05
    assert np.all(safety.stop_at_limits(np.full(18, -1.0), q) == 0.0)


def test_nan_never_reaches_a_motor():
    q = robot.STAND_POSE.copy()
    q_des = q.copy()
    q_des[3] = np.nan
    qd = np.zeros(18)
    qd[5] = np.inf
    out = safety.command_law(q_des, q, qd)
    assert np.all(np.isfinite(out))
    assert out[3] == 0.0 and out[5] == 0.0
    bad_q = q.copy()
    bad_q[7] = np.nan
    assert safety.command_law(q, bad_q, np.zeros(18))[7] == 0.0


@pytest.mark.parametrize("kp,kd", [(-1.0, 0.1), (20.0, float("nan")), (float("inf"), 0.0)])
def test_bad_gains_are_refused(kp, kd):
    with pytest.raises(ValueError):
        safety.Gains(kp=kp, kd=kd)


def test_folded_law_equals_the_composition_of_the_clamps(rng):
    for _ in range(200):
        q = rng.uniform(robot.JOINT_LOWER - 0.2, robot.JOINT_UPPER + 0.2)
        q_des = rng.uniform(-3, 3, 18)
        qd = rng.normal(0, 2, 18)
        ff = rng.normal(0, 2, 18)
        g = safety.Gains(kp=float(rng.uniform(0, 40)), kd=float(rng.uniform(0, 1)))
        raw = g.kp * (safety.clamp_positions(q_des) - q) - g.kd * qd + ff
        expected = safety.stop_at_limits(safety.clamp_velocities(safety.sanitize(raw)), q)
        assert np.allclose(safety.command_law(q_des, q, qd, ff, g), expected)


def test_the_overspeed_watch_sees_what_the_hardware_trip_sees():
    """A speed past twice the rating trips only when held for the trip's readings at the hardware's rate
    (3 at 200 Hz: 15 ms, 4 readings at the simulator's 240 Hz); a one-tick strike does not."""
    watch = safety.OverspeedWatch(240.0)
    assert watch.readings == 4 and pytest.approx(0.015) == safety.OVERSPEED_PERSIST_S
    scale = robot.speed_scale()
    fast = np.zeros(robot.N_JOINTS)
    fast[4] = 2.5 * robot.MAX_SPEED[4]
    assert watch.update(fast, scale) == 0.0  # fewer readings than the trip needs
    for _ in range(3):
        watch.update(np.zeros(robot.N_JOINTS), scale)
    assert watch.update(fast, scale) == 0.0  # a strike of one tick: held at 0
    held = [watch.update(fast, scale) for _ in range(3)]
    assert held[-1] == pytest.approx(2.5) and watch.held[4] == pytest.approx(2.5) and max(held[:-1]) == 0.0
    # A joint left out (known dead) is never held, NaN readings count as still.
    watch.reset()
    nan = np.full(robot.N_JOINTS, np.nan)
    assert max(watch.update(fast, robot.speed_scale([4])) for _ in range(5)) == 0.0
    assert max(watch.update(nan, scale) for _ in range(5)) == 0.0
    with pytest.raises(ValueError):
        safety.OverspeedWatch(0.0)
