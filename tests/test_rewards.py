"""The paper's rewards on hand-made motions whose reward is known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daisyd.learning.rewards import (
    PRESETS,
    CycleStates,
    RewardConfig,
    RewardWeights,
    all_rewards,
    forward_reward,
    turn_reward,
)
from daisyd.types import Pose


def straight(v: tuple[float, float, float], n: int = 10, period: float = 1.0, yaw0: float = 0.0,
             yaw_rate: float = 0.0, qd: float = 0.0, tilt: float = 0.0) -> CycleStates:
    """A body moving at world velocity ``v`` (m/s) and turning at ``yaw_rate`` (rad/s) over one cycle."""
    t = np.linspace(0.0, period, n + 1)
    pose = np.zeros((n + 1, 6))
    pose[:, :3] = np.outer(t, v)
    pose[:, 3] = tilt
    pose[:, 5] = yaw0 + yaw_rate * t
    start = Pose(0.0, 0.0, 0.0, yaw=yaw0)
    return CycleStates(t, t / period, pose, np.ones(n + 1, bool), np.full((n + 1, 18), qd), start, start)


def wiggling_turn() -> CycleStates:
    """A body on the spot turning clockwise at 0.3 rad/s on average, its heading wiggling 0.1 rad
    three times a cycle (100 samples, 1 s)."""
    c = straight((0, 0, 0), n=100)
    pose = c.pose.copy()
    pose[:, 5] = -0.3 * c.t + 0.1 * np.sin(2 * np.pi * 3 * c.t)
    return CycleStates(c.t, c.phase, pose, c.valid, c.qd, c.cycle_start, c.episode_start)


def test_presets_map_the_papers_axes_onto_daisyd() -> None:
    # Paper w1 = [-1, 5, -0.1] is (lateral, forward, vertical): forward is 5.
    assert PRESETS["sim-forward"].w1 == (5.0, -1.0, -0.1)
    assert PRESETS["hw-forward"].w1 == (300.0, -50.0, -10.0)
    assert PRESETS["sim-turn"].w2 == (0.1, 0.1, 20.0)
    assert PRESETS["hw-turn"].w3 == 0.002
    assert {"sim-forward", "sim-turn", "hw-forward", "hw-turn"} <= set(PRESETS)


def test_forward_reward_rewards_forward_and_penalises_sideways() -> None:
    w = PRESETS["sim-forward"]
    assert np.allclose(forward_reward(straight((0.3, 0.0, 0.0)), w), 5 * 0.3)
    assert np.allclose(forward_reward(straight((-0.3, 0.0, 0.0)), w), -5 * 0.3)
    # Sideways either way costs |w| |v|, so the sign of the paper's -1 does not reward drifting right.
    assert np.allclose(forward_reward(straight((0.0, 0.2, 0.0)), w), -0.2)
    assert np.allclose(forward_reward(straight((0.0, -0.2, 0.0)), w), -0.2)
    # Tilt and joint speed cost w2 |roll| and w3 sum|qd|.
    assert np.allclose(forward_reward(straight((0.0, 0.0, 0.0), tilt=0.1, qd=1.0), w), -0.1 * 0.1 - 0.01 * 18)


def test_forward_cycle_form_pays_every_sample_the_cycles_net_motion() -> None:
    """A body that sways sideways and back while it walks 0.3 m forward: the sample form charges the
    sway at every sample, the cycle form pays each sample the net 0.3 m/s and charges no sway."""
    w = PRESETS["daisyd-forward"]
    c = straight((0.3, 0.0, 0.0), n=100)
    pose = c.pose.copy()
    pose[:, 1] = 0.05 * np.sin(2 * np.pi * c.phase)
    pose[:, 5] = 0.05 * np.sin(2 * np.pi * c.phase)
    sway = CycleStates(c.t, c.phase, pose, c.valid, c.qd, c.cycle_start, c.episode_start)
    cycle = forward_reward(sway, w, "cycle")
    assert np.allclose(cycle, 5.0 * 0.3, atol=1e-6)
    assert forward_reward(sway, w, "sample").mean() < cycle.mean() - 0.5
    # A net sideways step is still charged, in the frame of the cycle's start.
    side = forward_reward(straight((0.3, 0.1, 0.0), n=100), w, "cycle")
    assert np.allclose(side, 5.0 * 0.3 - 3.0 * 0.1, atol=1e-6)
    assert RewardConfig.from_json(RewardConfig(forward_form="cycle").to_json()).forward_form == "cycle"
    with pytest.raises(ValueError, match="forward reward form"):
        RewardConfig(forward_form="stride")


def surging_and_swaying() -> CycleStates:
    """A cycle walking 0.3 m/s forward that surges 0.02 m ahead and back and sways 0.05 m sideways."""
    c = straight((0.3, 0.0, 0.0), n=100)
    pose = c.pose.copy()
    pose[:, 0] += 0.02 * np.sin(2 * np.pi * c.phase)
    pose[:, 1] = 0.05 * np.sin(2 * np.pi * c.phase)
    return CycleStates(c.t, c.phase, pose, c.valid, c.qd, c.cycle_start, c.episode_start)


def test_forward_drift_form_pays_each_samples_speed_and_charges_the_cycles_net_drift() -> None:
    """The drift form keeps the speed per sample (a surge within the cycle is paid where it
    happens) and charges sideways motion and the heading rate by the cycle's net, not its sway."""
    w = PRESETS["daisyd-forward"]
    sway = surging_and_swaying()
    c, pose = sway, sway.pose.copy()
    drift = forward_reward(sway, w, "drift")
    vx = np.diff(pose[:, 0]) / np.diff(c.t)
    assert np.allclose(drift, 5.0 * vx, atol=1e-6)
    assert drift.std() > 0.1 and np.isclose(drift.mean(), 5.0 * 0.3, atol=0.01)
    assert forward_reward(sway, w, "sample").mean() < drift.mean() - 0.5
    # The heading's wiggle is not charged either: only its net rate.
    pose[:, 5] = 0.05 * np.sin(2 * np.pi * c.phase)
    wiggle = CycleStates(c.t, c.phase, pose, c.valid, c.qd, c.cycle_start, c.episode_start)
    assert abs(forward_reward(wiggle, w, "drift").mean() - drift.mean()) < 0.05
    # A net sideways step and a net turn are charged at every sample.
    side = forward_reward(straight((0.3, 0.1, 0.0), n=100, yaw_rate=-0.05), w, "drift")
    assert np.allclose(side.mean(), 5.0 * 0.3 - 3.0 * 0.1 - 8.0 * 0.05, atol=0.03)


def test_forward_mixed_form_pays_a_share_of_the_cycles_net_speed() -> None:
    """The mixed form is the drift form with each sample's speed term a blend: ``share`` of the cycle's
    net forward speed and the rest the sample's own; share 0 is the drift form, share 1 pays every
    sample the net speed."""
    w = PRESETS["daisyd-forward"]
    surge = surging_and_swaying()
    drift = forward_reward(surge, w, "drift")
    assert np.allclose(forward_reward(surge, w, "mixed", 0.0), drift)
    assert np.allclose(forward_reward(surge, w, "mixed", 1.0), 5.0 * 0.3, atol=1e-6)
    half = forward_reward(surge, w, "mixed", 0.5)
    assert np.allclose(half, 0.5 * drift + 0.5 * 5.0 * 0.3, atol=1e-6)
    config = RewardConfig(forward_form="mixed", forward_cycle_share=0.25)
    back = RewardConfig.from_json(config.to_json())
    assert (back.forward_form, back.forward_cycle_share) == ("mixed", 0.25)
    assert np.allclose(all_rewards(surge, config)["forward"], forward_reward(surge, w, "mixed", 0.25))
    for bad in (-0.1, 1.5, math.nan):
        with pytest.raises(ValueError, match="forward_cycle_share"):
            RewardConfig(forward_cycle_share=bad)


def test_forward_is_measured_in_the_heading_of_each_sample() -> None:
    # Facing +y (yaw 90 deg) and moving along world +y is forward.
    c = straight((0.0, 0.3, 0.0), yaw0=math.pi / 2)
    assert np.allclose(forward_reward(c, PRESETS["sim-forward"]), 1.5)


def test_forward_penalises_the_turn_rate_not_the_heading_so_far() -> None:
    w = RewardWeights((5.0, -1.0, -0.1), (0.1, 0.1, 3.0), 0.0)
    # A heading far from the episode's costs nothing by itself ...
    assert np.allclose(forward_reward(straight((0.0, 0.0, 0.0), yaw0=2.0), w), 0.0)
    # ... turning does, per rad/s, whichever way.
    assert np.allclose(forward_reward(straight((0.0, 0.0, 0.0), yaw_rate=0.5), w), -3.0 * 0.5)
    assert np.allclose(forward_reward(straight((0.0, 0.0, 0.0), yaw_rate=-0.5), w), -3.0 * 0.5)


def test_turn_reward_is_best_on_the_spot_at_the_desired_rate() -> None:
    w = PRESETS["sim-turn"]
    on_rate = turn_reward(straight((0, 0, 0), yaw_rate=-1.0), w, turn_per_cycle_rad=1.0, form="error")
    assert np.allclose(on_rate, 0.0, atol=1e-9)
    still = turn_reward(straight((0, 0, 0)), w, 1.0, "error")
    # Not turning at a 1 s cycle: 1 rad/s short of the desired rate, 20 per rad/s.
    assert np.allclose(still, -20 * 1.0)
    # At a 2 s cycle the desired rate is half as fast.
    assert np.allclose(turn_reward(straight((0, 0, 0), period=2.0), w, 1.0, "error"), -20 * 0.5)
    wrong_way = turn_reward(straight((0, 0, 0), yaw_rate=1.0), w, 1.0, "error")
    assert np.all(wrong_way < still)
    # Moving costs w1 |v| (summed over the axes of the body frame at each sample's start).
    moving = turn_reward(straight((0.2, 0, 0), yaw_rate=-1.0), w, 1.0, "error")
    assert np.all(moving < -0.1 * 0.2 + 1e-9) and np.all(moving > -0.1 * 0.2 * math.sqrt(2) - 1e-9)
    assert np.allclose(moving[0], -0.1 * 0.2, atol=1e-3)


def test_turn_rate_form_pays_the_clockwise_rate_linearly() -> None:
    w = PRESETS["sim-turn"]
    still = turn_reward(straight((0, 0, 0)), w, 1.0, form="rate")
    assert np.allclose(still, 0.0)
    # 20 per rad/s clockwise, at any cycle period, beyond the desired rate too ...
    assert np.allclose(turn_reward(straight((0, 0, 0), yaw_rate=-0.5, period=2.0), w, 1.0, form="rate"), 10.0)
    assert np.allclose(turn_reward(straight((0, 0, 0), yaw_rate=-2.0), w, 1.0, form="rate"), 40.0)
    # ... so a wiggle about a mean rate is paid its mean (the error form charges the wiggle).
    wiggle = wiggling_turn()
    assert math.isclose(turn_reward(wiggle, w, 1.0, form="rate").mean(), 20 * 0.3, rel_tol=1e-6)
    steady = turn_reward(straight((0, 0, 0), n=100, yaw_rate=-0.3), w, 1.0, "error")
    assert turn_reward(wiggle, w, 1.0, "error").mean() < steady.mean() - 5.0
    assert turn_reward(straight((0, 0, 0), yaw_rate=1.0), w, 1.0, form="rate").mean() < 0
    with pytest.raises(ValueError, match="turn reward form"):
        RewardConfig(turn_form="heading")
    assert RewardConfig.from_json(RewardConfig(turn_form="rate").to_json()).turn_form == "rate"
    legacy = RewardConfig().to_json()
    del legacy["turn_form"]
    assert RewardConfig.from_json(legacy).turn_form == "error"


def test_turn_cycle_form_pays_every_sample_the_cycles_mean_rate() -> None:
    """Each sample is paid the cycle's net clockwise rate, however the heading wiggles within it."""
    w = PRESETS["sim-turn"]
    wiggle = wiggling_turn()
    cycle = turn_reward(wiggle, w, 1.0, form="cycle")
    rate = turn_reward(wiggle, w, 1.0, form="rate")
    heading_part = cycle - turn_reward(straight((0, 0, 0), n=100), w, 1.0, form="cycle")
    assert np.allclose(heading_part, 20 * 0.3, atol=1e-6)
    assert math.isclose(cycle.mean(), rate.mean(), rel_tol=1e-6)


def test_untracked_samples_have_no_reward() -> None:
    c = straight((0.3, 0, 0))
    valid = c.valid.copy()
    valid[3] = False
    c = CycleStates(c.t, c.phase, c.pose, valid, c.qd, c.cycle_start, c.episode_start)
    r = all_rewards(c, RewardConfig())
    for name in ("forward", "turn_right"):
        assert np.isnan(r[name][2]) and np.isnan(r[name][3]) and np.isfinite(r[name][4])


def test_overrides_and_round_trip() -> None:
    cfg = RewardConfig.from_presets("hw-forward", "hw-turn", {"forward.w3": 0.05, "turn_right.w2": [0, 0, 10]})
    assert cfg.forward.w3 == 0.05 and cfg.forward.w1 == PRESETS["hw-forward"].w1
    assert cfg.turn_right.w2 == (0.0, 0.0, 10.0)
    assert RewardConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="preset"):
        RewardConfig.from_presets("sim-sideways")
    with pytest.raises(ValueError, match="override"):
        RewardConfig.from_presets(overrides={"forward.w4": 1})
    with pytest.raises(ValueError, match="3 values"):
        RewardConfig.from_presets(overrides={"forward.w1": [1, 2]})
    with pytest.raises(ValueError):
        RewardWeights((1.0, float("nan"), 0.0), (0.0, 0.0, 0.0), 0.0)


def test_the_tilt_limit_charges_each_primitive_past_the_limit_only() -> None:
    from daisyd.learning.rewards import CycleStates, RewardConfig, all_rewards, tilt_excess
    from daisyd.types import Pose

    n = 5
    roll = np.array([0.0, 0.05, 0.12, 0.2, 0.3, 0.1])  # the tilt at each sample's end: 0.05 ... 0.1
    pose = np.zeros((n + 1, 6))
    pose[:, 3] = roll
    c = CycleStates(np.linspace(0.0, 0.5, n + 1), np.linspace(0.0, 1.0, n + 1), pose, np.ones(n + 1, bool),
                    np.zeros((n + 1, 18)), Pose(0, 0, 0), Pose(0, 0, 0))
    assert np.allclose(tilt_excess(c, 0.12), [0.0, 0.0, 0.08, 0.18, 0.0])
    off = all_rewards(c, RewardConfig(tilt_limit_weight=0.0, turn_tilt_limit_weight=0.0))
    on = all_rewards(c, RewardConfig(tilt_limit_weight=50.0, turn_tilt_limit_weight=200.0))
    assert np.allclose(off["forward"] - on["forward"], 50.0 * np.array([0.0, 0.0, 0.08, 0.18, 0.0]))
    assert np.allclose(off["turn_right"] - on["turn_right"], 200.0 * np.array([0.0, 0.0, 0.08, 0.18, 0.0]))
    # Stored configurations: before the limit, off; before the turn had its own, the same as forward's.
    old = RewardConfig(tilt_limit_weight=50.0, turn_tilt_limit_weight=200.0).to_json()
    del old["turn_tilt_limit_weight"]
    assert RewardConfig.from_json(old).turn_tilt_limit_weight == 50.0
    del old["tilt_limit_weight"]
    assert RewardConfig.from_json(old).tilt_limit_weight == 0.0


def test_the_turns_tilt_weight_is_its_own_and_forwards_configuration_does_not_change() -> None:
    """A training configuration resolves an unset turn tilt weight: the turn's own for a turn run, 0 for
    forward (so a forward run stored before the turn had a default keeps its configuration); one given
    is kept, and an unresolved configuration charges nothing."""
    from daisyd.learning.rewards import RewardConfig
    from daisyd.learning.train import TURN_TILT_LIMIT_WEIGHT, TrainingConfig

    assert RewardConfig().turn_tilt_limit_weight is None
    turn, forward = TrainingConfig(primitive="turn"), TrainingConfig(primitive="forward")
    assert turn.rewards.turn_tilt_limit_weight == TURN_TILT_LIMIT_WEIGHT > 0
    assert forward.rewards.turn_tilt_limit_weight == 0.0
    assert TrainingConfig(primitive="turn", rewards=RewardConfig(turn_tilt_limit_weight=0.0)) \
        .rewards.turn_tilt_limit_weight == 0.0
    for config in (turn, forward):
        assert TrainingConfig.from_json(config.to_json()) == config
    stored = forward.to_json()
    stored["rewards"]["turn_tilt_limit_weight"] = 0.0  # as a forward run stored it before
    assert TrainingConfig.from_json(stored) == forward
    with pytest.raises(ValueError, match="turn_tilt_limit_weight"):
        RewardConfig(turn_tilt_limit_weight=-1.0)
