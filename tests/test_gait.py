"""The model is walkable: the hand-written gaits walk and turn, and mirroring behaves as it must."""

import math

import numpy as np
import pytest

from daisyd.control import ControlLoop, CycleRequest
from daisyd.gaits import tripod_forward, tripod_turn_right
from daisyd.primitives import MirroredPrimitive
from daisyd.types import wrap_angle


def _play(sim, primitive, cycles, period_s=1.0):
    sim.reset()
    sim.enable()
    loop = ControlLoop(sim)
    start = sim.true_pose()
    yaw, prev, max_tilt, min_z = 0.0, start.yaw, 0.0, math.inf
    for _ in range(cycles):
        loop.play(CycleRequest("gait", primitive, period_s))
        pose = sim.true_pose()
        yaw += float(wrap_angle(pose.yaw - prev))
        prev = pose.yaw
        max_tilt, min_z = max(max_tilt, pose.tilt), min(min_z, pose.z)
    end = sim.true_pose()
    return end.x - start.x, end.y - start.y, yaw, max_tilt, min_z


def test_tripod_walks_a_metre_in_twenty_seconds_without_falling(sim):
    dx, dy, _, tilt, min_z = _play(sim, tripod_forward(), 20)
    assert dx >= 1.0
    assert abs(dy) < 0.1 * dx
    assert tilt < 0.15 and min_z > 0.12


def test_mirrored_forward_gait_still_walks_straight(sim):
    dx, dy, yaw, _, _ = _play(sim, tripod_forward(), 6)
    mdx, mdy, myaw, _, _ = _play(sim, MirroredPrimitive(tripod_forward()), 6)
    assert mdx == pytest.approx(dx, rel=0.05)
    assert abs(mdy) < 0.05 * mdx and abs(myaw) < 0.1


def test_mirrored_right_turn_turns_left_by_the_same_angle(sim):
    _, _, right, _, _ = _play(sim, tripod_turn_right(), 4)
    _, _, left, _, _ = _play(sim, MirroredPrimitive(tripod_turn_right()), 4)
    assert right < -0.5 * 4  # clockwise, over 0.5 rad per cycle
    assert left == pytest.approx(-right, rel=0.05)


def test_turn_stays_on_the_spot(sim):
    dx, dy, _, _, _ = _play(sim, tripod_turn_right(), 4)
    assert np.hypot(dx, dy) < 0.05 * 4
