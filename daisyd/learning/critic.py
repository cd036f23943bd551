"""What the critics see: the phase and the robot's body (an asymmetric actor-critic).

The primitive's policy acts on the phase alone (the paper's design: a cyclic skill, no feedback).
Its critics need not: they exist only while learning, and a critic that sees only the phase must
explain the reward of an action from the action and the phase, though the body's motion at that
sample depends on how the body was already moving (its tilt, its speed, where the legs are). Given
the body's state the critics explain more of each reward, and the next state depends on the action,
so a one-step target can carry an action's effect on the samples after it (Pinto et al., "Asymmetric
Actor Critic for Image-Based Robot Learning", 2017, for the idea; here the actor's input is the
phase).

Features (:data:`CRITIC_DIM`) of a stored state (``storage.STATE_LEN`` layout) and the one before it:
the phase as (sin, cos); the body's height above its stand height, roll and pitch; each joint's
angle from the stand pose (rad) and its speed (rad/s, times 0.1); the body-frame planar velocity
(m/s) and yaw rate (rad/s) from the tracked pose since the sample before; and whether the tracker
saw the body (the pose terms are zero when it did not). Everything comes from what the robot
measures, so the same critic learns on the hardware.
"""

from __future__ import annotations

import numpy as np

from daisyd import robot
from daisyd.learning.policies import OBS_DIM, phase_features
from daisyd.types import wrap_angle

#: Length of a critic observation.
CRITIC_DIM = OBS_DIM + 3 + 2 * robot.N_JOINTS + 3 + 1
#: Joint speeds are scaled by this so that the features are of the order of one.
QD_SCALE = 0.1


def critic_features(phase: np.ndarray, state: np.ndarray, before: np.ndarray) -> np.ndarray:
    """Critic observations (N, CRITIC_DIM) float32 from phases (N,), stored states (N, STATE_LEN) and
    the stored states one sample earlier (N, STATE_LEN)."""
    state = np.atleast_2d(np.asarray(state, dtype=float))
    before = np.atleast_2d(np.asarray(before, dtype=float))
    t, pose, valid = state[:, 0], state[:, 1:7], state[:, 7] > 0.5
    q, qd = state[:, 8:8 + robot.N_JOINTS], state[:, 8 + robot.N_JOINTS:8 + 2 * robot.N_JOINTS]
    dt = t - before[:, 0]
    both = valid & (before[:, 7] > 0.5) & (dt > 1e-6) & np.all(np.isfinite(pose), axis=1) \
        & np.all(np.isfinite(before[:, 1:7]), axis=1)
    safe_dt = np.where(both, dt, 1.0)
    yaw = pose[:, 5]
    dx, dy = pose[:, 0] - before[:, 1], pose[:, 1] - before[:, 2]
    c, s = np.cos(yaw), np.sin(yaw)
    velocity = np.stack([(c * dx + s * dy) / safe_dt, (-s * dx + c * dy) / safe_dt,
                         wrap_angle(yaw - before[:, 6]) / safe_dt], axis=1)
    velocity = np.where(both[:, None], velocity, 0.0)
    body = np.stack([pose[:, 2] - robot.stand_height(), pose[:, 3], pose[:, 4]], axis=1)
    body = np.where(valid[:, None] & np.all(np.isfinite(body), axis=1, keepdims=True), body, 0.0)
    out = np.concatenate([phase_features(phase), body, q - robot.STAND_POSE, QD_SCALE * qd, velocity,
                          valid[:, None].astype(float)], axis=1)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
