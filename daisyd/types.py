"""Core value types that cross layer boundaries.

Units: metres, radians, seconds, rad/s, N m. Joint arrays are shape (18,) in ``daisyd.robot`` order.
Poses are in the world (tracker) frame; roll/pitch/yaw are intrinsic z-y-x Euler angles of the body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Pose:
    """Body pose in the world frame: position (m) and roll, pitch, yaw (rad)."""

    x: float
    y: float
    z: float
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])

    @property
    def tilt(self) -> float:
        """Angle between the body z axis and the world z axis (rad)."""
        c = math.cos(self.roll) * math.cos(self.pitch)
        return math.acos(max(-1.0, min(1.0, c)))

    def as_array(self) -> np.ndarray:
        """(x, y, z, roll, pitch, yaw), shape (6,)."""
        return np.array([self.x, self.y, self.z, self.roll, self.pitch, self.yaw])

    @staticmethod
    def from_array(a: np.ndarray) -> Pose:
        v = [float(x) for x in np.asarray(a, dtype=float).reshape(6)]
        return Pose(*v)

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite(self.as_array())))


def wrap_angle(a: Any) -> Any:
    """Wrap an angle or an array of angles (rad) to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def body_frame_delta(start: Pose, end: Pose) -> np.ndarray:
    """Planar motion from ``start`` to ``end`` in the body frame at ``start``: (dx, dy, dyaw)."""
    dx, dy = end.x - start.x, end.y - start.y
    c, s = math.cos(start.yaw), math.sin(start.yaw)
    return np.array([c * dx + s * dy, -s * dx + c * dy, float(wrap_angle(end.yaw - start.yaw))])


@dataclass(frozen=True)
class RobotState:
    """One reading of the robot.

    ``t``: backend clock (s). ``q``, ``qd``: joint positions (rad) and velocities (rad/s), (18,).
    ``tau``: joint torques (N m), (18,), when the backend measures them.
    ``pose``: the tracker's body pose; only meaningful while ``pose_valid``.
    ``faults``: joint names that are faulted (hardware), empty when all is well.
    ``temperature``: each motor's own temperature report (deg C), (18,), NaN where a motor does not
    report one; None where the backend has no temperatures at all.
    ``sent``: the joint velocities (rad/s, (18,)) the backend last sent to the motors, after its own
    limits and holds (what moved the joints up to ``t``); None where the backend does not say.
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    pose: Pose
    pose_valid: bool
    tau: np.ndarray | None = None
    faults: tuple[str, ...] = field(default_factory=tuple)
    temperature: np.ndarray | None = None
    sent: np.ndarray | None = None
