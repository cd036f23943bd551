"""The critics' view of the body (daisyd.learning.critic): features from stored states, transitions
with their states, and a training run whose critics see them."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from test_training import TINY

from daisyd import robot
from daisyd.learning.critic import CRITIC_DIM, QD_SCALE, critic_features
from daisyd.learning.storage import STATE_LEN, state_to_blob
from daisyd.learning.train import TrainingSession, run_lockstep
from daisyd.types import Pose, RobotState

torch.set_num_threads(1)


def stored(t: float, x: float, y: float, yaw: float, valid: bool = True) -> np.ndarray:
    s = RobotState(t, robot.STAND_POSE + 0.1, np.full(robot.N_JOINTS, 2.0),
                   Pose(x, y, robot.stand_height() + 0.01, 0.02, -0.03, yaw), valid)
    return np.frombuffer(state_to_blob(s), dtype=np.float64)


def test_features_carry_tilt_joints_and_the_body_frame_velocity_and_nothing_from_a_lost_pose() -> None:
    before = np.stack([stored(0.0, 1.0, 2.0, np.pi / 2), stored(0.0, 1.0, 2.0, 0.0)])
    # Facing +y and moving 0.01 m along +y in 0.01 s: 1 m/s forward in the body frame.
    now = np.stack([stored(0.01, 1.0, 2.01, np.pi / 2 + 0.002), stored(0.01, 1.5, 2.0, 0.0, valid=False)])
    f = critic_features(np.array([0.25, 0.5]), now, before)
    assert f.shape == (2, CRITIC_DIM) and f.dtype == np.float32
    assert np.allclose(f[0, :2], [1.0, 0.0], atol=1e-6)  # sin, cos of the phase
    assert np.allclose(f[0, 2:5], [0.01, 0.02, -0.03], atol=1e-6)
    assert np.allclose(f[0, 5:5 + 18], 0.1, atol=1e-6)
    assert np.allclose(f[0, 23:41], 2.0 * QD_SCALE, atol=1e-6)
    assert np.allclose(f[0, 41:44], [1.0, 0.0, 0.2], atol=5e-3)
    assert f[0, 44] == 1.0
    # The tracker lost the body: no pose terms, no velocity, the flag says so; joints still there.
    assert np.all(f[1, 2:5] == 0) and np.all(f[1, 41:45] == 0) and np.allclose(f[1, 5:23], 0.1, atol=1e-6)


def test_transitions_with_states_line_up_with_their_samples_and_a_run_learns_with_them(tmp_path: Path) -> None:
    config = replace(TINY, critic_state=True)
    session = TrainingSession(tmp_path / "run", config)
    run_lockstep(session)
    assert session.finished and session.sac.critic_obs_dim == CRITIC_DIM
    assert session.buffer.critic_obs is not None and len(session.buffer) == 80
    tr = session.store.transitions(states=True)
    assert tr.state is not None and tr.prev_state is not None and tr.next_state is not None
    assert tr.state.shape == (80, STATE_LEN)
    same_cycle = tr.cycle[1:] == tr.cycle[:-1]
    # Within a cycle, one transition's next state is the next one's state, and its state the next's before.
    assert np.array_equal(tr.next_state[:-1][same_cycle], tr.state[1:][same_cycle])
    assert np.array_equal(tr.prev_state[1:][same_cycle], tr.state[:-1][same_cycle])
    assert np.all(tr.state[1:, 0][same_cycle] > tr.state[:-1, 0][same_cycle])  # time goes on
    # The stored features are the critics' inputs, and they vary with the body as it moves.
    batch = session.buffer.sample(16)
    assert batch.critic_obs is not None and batch.critic_obs.shape == (16, CRITIC_DIM)
    assert float(batch.critic_obs[:, 5:23].std()) > 0
    session.close()
    # A resumed run rebuilds the same critics (the setting is in its stored configuration).
    again = TrainingSession(tmp_path / "run")
    assert again.config.critic_state and again.sac.critic_obs_dim == CRITIC_DIM
    again.close()
