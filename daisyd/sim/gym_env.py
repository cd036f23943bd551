"""A gymnasium environment over the simulated Daisy, for standard RL libraries and the PETS baseline.

Observation, shape (42,): joint angles q (18, rad), joint velocities qd (18, rad/s), the tracker's body
pose (x, y, z in m; roll, pitch, yaw in rad). Action, shape (18,): desired joint velocities (rad/s),
bounded by the motors' speed limits; the same safety clamps as every other command path apply
(speed limits, no driving past a joint limit). One environment step holds the action for
``action_repeat`` control ticks of the backend.

The default reward is forward progress along the world x axis over the step (m), with an episode
ending when the robot falls (tilt > ``fall_tilt`` rad or body below ``fall_height`` m). Pass
``reward_fn(prev_pose, pose, action) -> float`` for another task.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from daisyd import robot, safety
from daisyd.sim.backend import PyBulletBackend, TrackerConfig
from daisyd.types import Pose, RobotState

RewardFn = Callable[[Pose, Pose, np.ndarray], float]
OBS_DIM = 2 * robot.N_JOINTS + 6


def observation_of(state: RobotState) -> np.ndarray:
    """The environment's observation vector (42,) of a robot state."""
    return np.concatenate([state.q, state.qd, state.pose.as_array()]).astype(np.float32)


def forward_progress(prev: Pose, pose: Pose, action: np.ndarray) -> float:
    return pose.x - prev.x


class DaisyEnv(gym.Env[np.ndarray, np.ndarray]):
    """Daisy on flat ground in PyBullet, commanded with 18 joint velocities."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, action_repeat: int = 8, max_steps: int = 1000, friction: float = 0.85,
                 tracker: TrackerConfig | None = None, reward_fn: RewardFn | None = None,
                 fall_tilt: float = 1.0, fall_height: float = 0.06, render_mode: str | None = None):
        if action_repeat < 1 or max_steps < 1:
            raise ValueError("action_repeat and max_steps must be >= 1")
        self.backend = PyBulletBackend(friction=friction, tracker=tracker)
        self.action_repeat = action_repeat
        self.max_steps = max_steps
        self.reward_fn = reward_fn or forward_progress
        self.fall_tilt = fall_tilt
        self.fall_height = fall_height
        self.render_mode = render_mode
        high = robot.MAX_SPEED.astype(np.float32)
        self.action_space = spaces.Box(-high, high, dtype=np.float32)
        # Generous finite bounds: joint angles (rad), joint velocities (rad/s), position (m), angles (rad).
        obs_high = np.concatenate([np.full(18, 2 * np.pi), np.full(18, 100.0), np.full(3, 1e4),
                                   np.full(3, np.pi)]).astype(np.float32)
        self.observation_space = spaces.Box(-obs_high, obs_high, dtype=np.float32)
        self._steps = 0
        self._state: RobotState | None = None

    @property
    def dt(self) -> float:
        """Seconds of simulated time per environment step."""
        return self.action_repeat * self.backend.dt

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self.backend.rng = np.random.default_rng(seed)
            self.backend.tracker.rng = self.backend.rng
        options = options or {}
        self._state = self.backend.reset(options.get("pose"), options.get("q"))
        self.backend.enable()
        self._steps = 0
        return observation_of(self._state), {"true_pose": self.backend.true_pose()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=float).reshape(robot.N_JOINTS)
        prev = self._state
        for _ in range(self.action_repeat):
            cmd = safety.stop_at_limits(safety.clamp_velocities(safety.sanitize(a)), self._state.q)
            self.backend.write(cmd)
            self._state = self.backend.read()
        self._steps += 1
        true_pose = self.backend.true_pose()
        reward = float(self.reward_fn(prev.pose, self._state.pose, a))
        fell = true_pose.tilt > self.fall_tilt or true_pose.z < self.fall_height
        truncated = self._steps >= self.max_steps
        info = {"true_pose": true_pose, "pose_valid": self._state.pose_valid, "fell": fell}
        return observation_of(self._state), reward, fell, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from daisyd.sim.pybullet_import import pybullet as p

        pose = self.backend.true_pose()
        view = p.computeViewMatrixFromYawPitchRoll([pose.x, pose.y, 0.1], 1.6, 45.0, -30.0, 0.0, 2)
        proj = p.computeProjectionMatrixFOV(60.0, 4 / 3, 0.05, 20.0)
        _, _, rgba, _, _ = p.getCameraImage(320, 240, view, proj, renderer=p.ER_TINY_RENDERER,
                                            physicsClientId=self.backend.client)
        return np.asarray(rgba, dtype=np.uint8).reshape(240, 320, 4)[..., :3]

    def close(self) -> None:
        self.backend.close()


gym.register(id="daisyd/Daisy-v0", entry_point="daisyd.sim.gym_env:DaisyEnv")
