"""Pure safety functions: every joint command passes through these before it reaches a motor.

The paper's command law turns desired joint angles into desired joint velocities:
``qd_des = kp (q_des - q) - kd qd + qd_ff``. The clamps keep the targets inside the joint range and
the velocities inside the motors' speed limits, and never drive a joint further past a limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from daisyd import robot


@dataclass(frozen=True)
class Gains:
    """Hand-tuned gains of the command law: kp (1/s) and kd (dimensionless)."""

    kp: float = 20.0
    kd: float = 0.1

    def __post_init__(self) -> None:
        if not (np.isfinite(self.kp) and np.isfinite(self.kd)) or self.kp < 0 or self.kd < 0:
            raise ValueError(f"gains must be finite and non-negative, got kp={self.kp}, kd={self.kd}")


def clamp_positions(q_des: np.ndarray, lower: np.ndarray = robot.JOINT_LOWER,
                    upper: np.ndarray = robot.JOINT_UPPER) -> np.ndarray:
    """Clip desired joint angles (rad), shape (..., 18), into the joint range."""
    # minimum/maximum rather than np.clip: same result, a fraction of the overhead at 240 Hz.
    return np.minimum(np.maximum(q_des, lower), upper)


def clamp_velocities(qd: np.ndarray, max_speed: np.ndarray = robot.MAX_SPEED) -> np.ndarray:
    """Clip joint velocities (rad/s), shape (..., 18), to the motors' speed limits."""
    return np.minimum(np.maximum(qd, -max_speed), max_speed)


def stop_at_limits(qd: np.ndarray, q: np.ndarray, lower: np.ndarray = robot.JOINT_LOWER,
                   upper: np.ndarray = robot.JOINT_UPPER) -> np.ndarray:
    """Zero any velocity that would take a joint at or beyond a limit further out."""
    out = np.where(q >= upper, np.minimum(qd, 0.0), qd)
    return np.where(q <= lower, np.maximum(out, 0.0), out)


def sanitize(qd: np.ndarray) -> np.ndarray:
    """Replace any non-finite velocity with zero: a NaN must never reach a motor."""
    return np.where(np.isfinite(qd), qd, 0.0)


def command_law(q_des: np.ndarray, q: np.ndarray, qd: np.ndarray, qd_ff: np.ndarray | None = None,
                gains: Gains = Gains()) -> np.ndarray:
    """Desired joint velocities (rad/s) for desired angles ``q_des`` (rad), safety clamps applied.

    All arrays are (18,). Non-finite inputs give zero velocity on the joints they touch. Equal to
    ``stop_at_limits(clamp_velocities(sanitize(raw)), q)``, folded into one velocity window per joint
    because it runs every tick.
    """
    raw = gains.kp * (clamp_positions(q_des) - q) - gains.kd * qd
    if qd_ff is not None:
        raw += qd_ff
    high = np.where(q >= robot.JOINT_UPPER, 0.0, robot.MAX_SPEED)
    low = np.where(q <= robot.JOINT_LOWER, 0.0, _NEG_MAX_SPEED)
    return np.minimum(np.maximum(sanitize(raw), low), high)


_NEG_MAX_SPEED = -robot.MAX_SPEED
