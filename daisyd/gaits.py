"""Hand-written tripod gaits, expressed as 54 sinusoid parameters.

Legs move in two tripods half a cycle apart (front-left, back-left, middle-right against the other
three). Each foot follows a small ellipse around its stand position: a horizontal stroke of
``stride`` metres and a lift of ``lift`` metres, a quarter cycle apart, so that it is up while it
moves forward. The stroke is mapped to joint angles through the leg's kinematics linearised at the
stand pose; sinusoids are what the 54-parameter family can express, so the feet also press down by
``lift`` in stance. These are a reference that the model can walk and a fair starting point to
compare learned primitives against; the learned primitives do not start from them.
"""

from __future__ import annotations

import math

import numpy as np

from daisyd import robot
from daisyd.primitives import SinusoidPrimitive

TRIPOD_A = ("front_left", "back_left", "middle_right")


def _leg_jacobian(q_leg: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    """d(foot position in mount frame)/d(q_leg), shape (3, 3), by central differences."""
    jac = np.zeros((3, 3))
    for k in range(3):
        dq = np.zeros(3)
        dq[k] = eps
        jac[:, k] = (robot.foot_position_leg_frame(q_leg + dq) - robot.foot_position_leg_frame(q_leg - dq)) / (2 * eps)
    return jac


def _foot_ellipse(direction_of: dict[str, np.ndarray], lift: float) -> SinusoidPrimitive:
    """Sinusoids that move each foot along ``direction_of[leg]`` (body-frame xy stroke vector,
    amplitude in metres) with ``lift`` metres of lift while it moves forward along it."""
    amp, phase, off = np.zeros(18), np.zeros(18), robot.STAND_POSE.copy()
    for mount in robot.MOUNTS:
        i = 3 * robot.LEGS.index(mount.leg)
        c, s = math.cos(mount.angle), math.sin(mount.angle)
        stroke_body = direction_of[mount.leg]
        # Into the mount frame (x out along the mount, y tangential).
        stroke = np.array([c * stroke_body[0] + s * stroke_body[1], -s * stroke_body[0] + c * stroke_body[1], 0.0])
        jinv = np.linalg.inv(_leg_jacobian(robot.STAND_POSE[i:i + 3]))
        q_sin = jinv @ stroke  # joint motion per unit sin(theta): the stroke
        q_cos = jinv @ np.array([0.0, 0.0, lift])  # per unit cos(theta): the lift, leading the stroke
        psi = 0.0 if mount.leg in TRIPOD_A else math.pi
        for k in range(3):
            a, b = q_sin[k], q_cos[k]
            amp[i + k] = math.hypot(a, b)
            phase[i + k] = math.atan2(b, a) + psi
    return SinusoidPrimitive(amp, phase, off)


def tripod_forward(stride: float = 0.20, lift: float = 0.04) -> SinusoidPrimitive:
    """Walk forward: every foot strokes ``stride`` metres (peak to peak) along the body x axis."""
    return _foot_ellipse({leg: np.array([stride / 2, 0.0]) for leg in robot.LEGS}, lift)


def tripod_turn_right(angle: float = 0.5, lift: float = 0.04) -> SinusoidPrimitive:
    """Turn on the spot clockwise: each foot strokes along its circle about the body centre so that
    one stroke turns the body by about ``angle`` rad per half cycle."""
    dirs = {}
    for mount in robot.MOUNTS:
        foot = mount.position[:2] + (robot.HIP_LINK_LENGTH + 0.418) * np.array([math.cos(mount.angle),
                                                                                 math.sin(mount.angle)])
        # The body turns clockwise when feet in stance sweep counter-clockwise about it; the stroke
        # vector is the direction the foot moves while lifted, so it points clockwise.
        tangent_cw = np.array([foot[1], -foot[0]])
        dirs[mount.leg] = tangent_cw * (angle / 2)
    return _foot_ellipse(dirs, lift)
