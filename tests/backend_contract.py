"""The contract every backend keeps, run against each of them (simulated, hardware over the emulator).

Subclass :class:`BackendContract` and define a ``backend`` fixture that yields a fresh, inactive
backend of the kind under test, standing still.
"""

from __future__ import annotations

import numpy as np
import pytest

from daisyd import robot
from daisyd.backend import Backend, BackendInactive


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
