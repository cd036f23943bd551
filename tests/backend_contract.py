"""The contract every backend keeps, run against each of them (simulated, hardware over the emulator).

Subclass :class:`BackendContract` and define a ``backend`` fixture that yields a fresh, inactive
backend of the kind under test, standing still. :func:`assert_walks_like_the_simulator` and
:func:`assert_walks_to_a_goal` walk a hardware backend over its emulator against the simulator.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from daisyd import robot
from daisyd.backend import Backend, BackendInactive
from daisyd.types import Pose

#: Where :func:`assert_walks_to_a_goal` sends the robot (world frame, m).
GOAL = [(1.5, 1.0)]


def assert_walks_like_the_simulator(backend: Backend) -> None:
    """The reference tripod on ``backend`` (closed here) covers within 15 % of the distance it covers
    in the simulator in two cycles, without a fault."""
    from daisyd.control import ControlLoop, CycleRequest
    from daisyd.gaits import tripod_forward
    from daisyd.sim.backend import PyBulletBackend

    def walk(b: Backend) -> float:
        b.enable()
        loop = ControlLoop(b)
        start = b.read().pose
        for _ in range(2):
            loop.play(CycleRequest("forward", tripod_forward(), 1.0))
        end = b.read().pose
        return float(np.hypot(end.x - start.x, end.y - start.y))

    try:
        d_hw = walk(backend)
        assert backend.read().pose_valid and backend.read().faults == ()
    finally:
        backend.close()
    sim = PyBulletBackend(rate_hz=200.0, physics_hz=400.0)
    try:
        d_sim = walk(sim)
    finally:
        sim.close()
    assert d_sim > 0.5
    assert d_hw == pytest.approx(d_sim, rel=0.15)


def assert_walks_to_a_goal(backend: Backend, true_pose: Callable[[], Pose], library: Any, models: Any) -> None:
    """MPC over ``library``'s primitives with ``models`` on ``backend`` (closed here), as ``daisyd goto``
    does in the simulator: the goal reached within 20 cycles, the body truly within 0.5 m of
    :data:`GOAL` (``true_pose``: the emulator's own), no fault. Cycle counts differ a little from the
    simulator's (200 Hz, replies a tick late, a stale pose on a loaded machine makes the runner stand
    and wait): where the robot ends up is what must agree."""
    from daisyd.control import ControlLoop
    from daisyd.planner.goals import GoalRunner

    try:
        runner = GoalRunner(library, models, GOAL, max_cycles=20, tolerance_m=0.4, read_state=backend.read)
        loop = ControlLoop(backend, scheduler=runner)
        backend.enable()
        while not runner.done:
            loop.tick()
        status = runner.status()
        true = true_pose()
        assert backend.read().faults == ()
    finally:
        backend.close()
    assert status.reached and status.cycles <= 20
    assert np.hypot(true.x - GOAL[0][0], true.y - GOAL[0][1]) < 0.5


class BackendContract:
    def test_starts_inactive_and_reads(self, backend: Backend):
        assert not backend.enabled
        state = backend.read()
        assert state.q.shape == (18,) and state.qd.shape == (18,)
        assert np.all(np.isfinite(state.q)) and np.all(np.isfinite(state.qd))
        assert backend.rate_hz > 0

    def test_refuses_to_move_while_inactive(self, backend: Backend):
        with pytest.raises(BackendInactive):
            backend.write(np.zeros(18))
        backend.enable()
        backend.disable()
        assert not backend.enabled
        with pytest.raises(BackendInactive):
            backend.write(np.zeros(18))

    @pytest.mark.parametrize("bad", [np.zeros(17), np.zeros((2, 18)), np.full(18, np.nan), np.full(18, np.inf)])
    def test_refuses_malformed_commands(self, backend: Backend, bad):
        backend.enable()
        with pytest.raises(ValueError):
            backend.write(bad)

    def test_moves_a_joint_when_commanded_and_time_advances(self, backend: Backend):
        backend.enable()
        j = robot.joint_index("front_left", "base")
        start = backend.read()
        cmd = np.zeros(18)
        cmd[j] = 0.5
        for _ in range(int(0.2 * backend.rate_hz)):
            backend.write(cmd)
        end = backend.read()
        assert end.t > start.t
        assert end.q[j] - start.q[j] == pytest.approx(0.1, abs=0.04)
        others = np.delete(np.arange(18), j)
        assert np.all(np.abs(end.q[others] - start.q[others]) < 0.05)

    def test_speed_is_limited_to_the_motors(self, backend: Backend):
        backend.enable()
        j = robot.joint_index("middle_right", "shoulder")
        cmd = np.zeros(18)
        cmd[j] = -50.0  # far beyond the X8-16's 1.57 rad/s
        start = backend.read()
        n = int(0.1 * backend.rate_hz)
        for _ in range(n):
            backend.write(cmd)
        moved = abs(backend.read().q[j] - start.q[j])
        assert moved <= robot.MAX_SPEED[j] * n / backend.rate_hz * 1.1 + 0.01

    def test_disable_stops_the_motors(self, backend: Backend):
        backend.enable()
        cmd = np.zeros(18)
        cmd[robot.joint_index("back_left", "base")] = 0.5
        for _ in range(10):
            backend.write(cmd)
        backend.disable()
        backend.enable()
        before = backend.read().q
        for _ in range(int(0.1 * backend.rate_hz)):
            backend.write(np.zeros(18))
        assert np.all(np.abs(backend.read().q - before) < 0.03)
