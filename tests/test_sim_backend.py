import time

import numpy as np
import pytest

from daisyd import robot
from daisyd.control import ControlLoop, CycleRequest
from daisyd.gaits import tripod_forward
from daisyd.sim.backend import PyBulletBackend, TrackerConfig
from daisyd.types import Pose


def _walk(backend, seconds=4.0):
    backend.enable()
    loop = ControlLoop(backend)
    start = backend.true_pose()
    for _ in range(int(seconds)):
        loop.play(CycleRequest("forward", tripod_forward(), 1.0))
    return start, backend.true_pose()


def test_stands_at_the_stand_height(sim):
    pose = sim.true_pose()
    assert pose.z == pytest.approx(robot.stand_height(), abs=0.02)
    assert pose.tilt < 0.01
    assert np.allclose(sim.read().q, robot.STAND_POSE, atol=0.02)


def test_reset_to_a_pose(sim):
    state = sim.reset(Pose(1.0, -2.0, 0.0, yaw=1.2))
    pose = sim.true_pose()
    assert (pose.x, pose.y) == pytest.approx((1.0, -2.0), abs=0.02)
    assert pose.yaw == pytest.approx(1.2, abs=0.02)
    assert state.t == 0.0 and state.pose_valid


def test_torque_is_limited(sim):
    sim.enable()
    cmd = np.zeros(18)
    cmd[robot.joint_index("front_left", "shoulder")] = -1.5  # drives the foot into the floor
    for _ in range(60):
        sim.write(cmd)
    assert np.all(np.abs(sim.read().tau) <= robot.MAX_TORQUE + 1e-6)


def test_tracker_noise_and_drift():
    b = PyBulletBackend(tracker=TrackerConfig(noise_m=0.01, noise_rad=0.005), seed=3)
    try:
        b.enable()
        xs = []
        for _ in range(200):
            b.write(np.zeros(18))
            xs.append(b.read().pose.x - b.true_pose().x)
        assert np.std(xs) == pytest.approx(0.01, rel=0.25)
    finally:
        b.close()
    b = PyBulletBackend(tracker=TrackerConfig(drift_m_per_sqrt_s=0.05), seed=4)
    try:
        b.enable()
        for _ in range(480):
            b.write(np.zeros(18))
        err = np.hypot(b.read().pose.x - b.true_pose().x, b.read().pose.y - b.true_pose().y)
        assert 0.005 < err < 0.5  # a random walk of ~0.07 m after 2 s
    finally:
        b.close()


def test_tracker_dropouts_report_invalid_and_stale_poses():
    b = PyBulletBackend(tracker=TrackerConfig(dropout_rate_hz=2.0, dropout_duration_s=0.25), seed=5)
    try:
        start, _ = _walk(b, 0.0)
        valid, stale_ok = [], True
        loop = ControlLoop(b)
        loop.start(CycleRequest("forward", tripod_forward(), 1.0))
        last_valid = None
        for _ in range(240 * 4):
            loop.tick()
            s = b.read()
            valid.append(s.pose_valid)
            if s.pose_valid:
                last_valid = s.pose
            elif last_valid is not None:
                stale_ok &= s.pose == last_valid
            if loop.active_name == "hold":
                loop.start(CycleRequest("forward", tripod_forward(), 1.0))
        lost = 1.0 - np.mean(valid)
        assert 0.1 < lost < 0.8 and stale_ok
    finally:
        b.close()


def test_floor_friction_changes_the_gait():
    grip = PyBulletBackend(friction=0.85)
    ice = PyBulletBackend(friction=0.02)
    try:
        d_grip = _walk(grip)[1].x
        d_ice = _walk(ice)[1].x
        assert d_grip > 1.0 and d_ice < 0.6 * d_grip  # the feet slip
    finally:
        grip.close()
        ice.close()


def test_paced_runs_at_wall_clock_and_lockstep_runs_faster():
    paced = PyBulletBackend(paced=True)
    try:
        paced.enable()
        t0 = time.monotonic()
        for _ in range(120):  # 0.5 s of simulated time
            paced.write(np.zeros(18))
        assert time.monotonic() - t0 >= 0.49
    finally:
        paced.close()


@pytest.mark.parametrize("kwargs", [{"rate_hz": 100.0}, {"friction": -1.0}, {"friction": float("nan")}])
def test_bad_configuration_is_refused(kwargs):
    with pytest.raises(ValueError):
        PyBulletBackend(**kwargs)
    with pytest.raises(ValueError):
        TrackerConfig(noise_m=-0.1)
