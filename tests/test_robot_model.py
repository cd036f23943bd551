"""The generated PyBullet model agrees with the one robot description."""

import math

import numpy as np
import pytest

from daisyd import robot
from daisyd.sim.pybullet_import import pybullet as p


def test_description_is_consistent():
    assert len(robot.JOINT_NAMES) == 18 and len(set(robot.JOINT_NAMES)) == 18
    assert robot.JOINT_NAMES[robot.joint_index("back_right", "elbow")] == "back_right_elbow"
    assert np.all(robot.JOINT_LOWER < robot.STAND_POSE) and np.all(robot.STAND_POSE < robot.JOINT_UPPER)
    assert robot.MAX_SPEED[robot.joint_index("front_left", "shoulder")] == pytest.approx(1.57)
    assert robot.MAX_TORQUE[robot.joint_index("front_left", "elbow")] == pytest.approx(20.0)
    # The stand pose puts the body about 0.2 m up, as on the real robot.
    assert 0.17 < robot.stand_height() < 0.23


def test_generated_model_matches_description(sim):
    c, body = sim.client, sim.body
    infos = [p.getJointInfo(body, j, physicsClientId=c) for j in range(p.getNumJoints(body, physicsClientId=c))]
    revolute = [i for i in infos if i[2] == p.JOINT_REVOLUTE]
    assert len(revolute) == 18
    assert [i[1].decode() for i in revolute] == list(robot.JOINT_NAMES)
    for k, info in enumerate(revolute):
        assert info[8] == pytest.approx(robot.JOINT_LOWER[k])
        assert info[9] == pytest.approx(robot.JOINT_UPPER[k])
        assert info[10] == pytest.approx(robot.MAX_TORQUE[k], rel=1e-3)
        assert info[11] == pytest.approx(robot.MAX_SPEED[k], rel=1e-3)
    mass = p.getDynamicsInfo(body, -1, physicsClientId=c)[0] + sum(
        p.getDynamicsInfo(body, j, physicsClientId=c)[0] for j in range(len(infos)))
    assert mass == pytest.approx(robot.total_mass(), rel=1e-6)
    assert 14.0 < mass < 18.0
    for mount in robot.MOUNTS:
        base = infos[robot.joint_index(mount.leg, "base")]
        assert np.allclose(base[14], mount.position, atol=1e-5)  # parent frame position = mount point
        # Link frames sit on the joint axes: the shoulder-to-elbow distance is the upper link.
        upper, lower = (p.getLinkState(body, robot.joint_index(mount.leg, k), computeForwardKinematics=True,
                                       physicsClientId=c)[4] for k in ("shoulder", "elbow"))
        assert np.linalg.norm(np.subtract(lower, upper)) == pytest.approx(robot.UPPER_LINK_LENGTH, abs=1e-6)


def test_forward_kinematics_matches_simulator(sim):
    """The kinematics the gaits are built on agree with where the simulator puts the feet."""
    c = sim.client
    q = robot.STAND_POSE.copy()
    q[robot.joint_index("front_left", "base")] = 0.3
    q[robot.joint_index("front_left", "shoulder")] = 0.7
    p.resetBasePositionAndOrientation(sim.body, [0, 0, 1.0], [0, 0, 0, 1], physicsClientId=c)
    for j, v in zip(sim.joint_ids, q, strict=True):
        p.resetJointState(sim.body, j, float(v), physicsClientId=c)
    for mount in robot.MOUNTS:
        i = 3 * robot.LEGS.index(mount.leg)
        link = sim.joint_ids[i + 2]
        pos, orn = p.getLinkState(sim.body, link, computeForwardKinematics=True, physicsClientId=c)[4:6]
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        foot_world = np.array(pos) + rot @ np.array([robot.LOWER_LINK_LENGTH, 0, 0]) - np.array([0, 0, 1.0])
        f = robot.foot_position_leg_frame(q[i:i + 3])
        ca, sa = math.cos(mount.angle), math.sin(mount.angle)
        expected = mount.position + np.array([ca * f[0] - sa * f[1], sa * f[0] + ca * f[1], f[2]])
        assert np.allclose(foot_world, expected, atol=1e-4), mount.leg


def test_mirror_swaps_sides_and_flips_yaw():
    q = np.arange(18, dtype=float)
    m = robot.mirror_joints(q)
    assert np.allclose(robot.mirror_joints(m), q)
    fl, fr = robot.joint_index("front_left", "base"), robot.joint_index("front_right", "base")
    assert m[fl] == -q[fr] and m[fr] == -q[fl]
    sl, sr = robot.joint_index("middle_left", "shoulder"), robot.joint_index("middle_right", "shoulder")
    assert m[sl] == q[sr]
    # A batch mirrors row by row.
    assert np.allclose(robot.mirror_joints(np.stack([q, 2 * q])), np.stack([m, 2 * m]))


def test_half_turn_sends_each_foot_to_the_point_opposite():
    q = np.tile([0.3, 0.5, 1.2], 6) + np.linspace(0, 0.1, 18)
    qt = q[robot.HALF_TURN_PERMUTATION] * robot.HALF_TURN_SIGN
    assert np.allclose(qt[robot.HALF_TURN_PERMUTATION] * robot.HALF_TURN_SIGN, q)  # an involution

    def foot(i, joints):
        mount = robot.MOUNTS[i]
        f = robot.foot_position_leg_frame(joints[3 * i: 3 * i + 3])
        ca, sa = math.cos(mount.angle), math.sin(mount.angle)
        return mount.position + np.array([ca * f[0] - sa * f[1], sa * f[0] + ca * f[1], f[2]])

    for i in range(robot.N_LEGS):
        # Leg i with the opposite leg's joints stands where that leg's foot stands, turned by pi.
        j = robot.HALF_TURN_PERMUTATION[3 * i] // 3
        assert np.allclose(foot(i, qt), foot(j, q) * np.array([-1, -1, 1])), robot.LEGS[i]
