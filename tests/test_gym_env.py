import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import daisyd.sim.gym_env  # noqa: F401  (registers daisyd/Daisy-v0)
from daisyd import robot
from daisyd.sim.gym_env import OBS_DIM, DaisyEnv


def test_passes_gymnasiums_checker():
    env = DaisyEnv(max_steps=20)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_registered_and_steps():
    env = gym.make("daisyd/Daisy-v0", max_steps=5)
    try:
        obs, info = env.reset(seed=0)
        assert obs.shape == (OBS_DIM,) and env.action_space.shape == (18,)
        assert np.allclose(obs[:18], robot.STAND_POSE, atol=0.02)
        done = False
        steps = 0
        while not done:
            obs, reward, terminated, truncated, info = env.step(np.zeros(18, dtype=np.float32))
            steps += 1
            done = terminated or truncated
        assert steps == 5 and truncated and not terminated
    finally:
        env.close()


def test_actions_move_the_joints_within_the_speed_limits():
    env = DaisyEnv(action_repeat=8)
    try:
        obs, _ = env.reset(seed=1)
        j = robot.joint_index("middle_left", "base")
        action = np.zeros(18, dtype=np.float32)
        action[j] = 100.0  # beyond the limit: clamped to 3.14 rad/s
        obs2, *_ = env.step(action)
        moved = obs2[j] - obs[j]
        assert 0.0 < moved <= robot.MAX_SPEED[j] * env.dt * 1.1
        nan = np.full(18, np.nan, dtype=np.float32)
        obs3, *_ = env.step(nan)  # NaN commands hold still instead of reaching a motor
        assert np.all(np.isfinite(obs3))
    finally:
        env.close()


def test_rejects_bad_arguments():
    with pytest.raises(ValueError):
        DaisyEnv(action_repeat=0)
