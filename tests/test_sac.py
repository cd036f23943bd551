"""SAC: its pieces against closed forms, a bandit it must solve, and a Pendulum smoke run."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from daisyd.learning.sac import (
    SAC,
    MLPActor,
    ReplayBuffer,
    SACConfig,
    StateIndependentActor,
    gaussian_kl,
    train_gym,
)

torch.set_num_threads(1)


class ConstantMean(nn.Module):
    """A state-independent mean: the simplest pluggable actor body."""

    def __init__(self, dim: int):
        super().__init__()
        self.value = nn.Parameter(torch.zeros(dim))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.value.expand(obs.shape[0], -1)


def test_gaussian_kl_matches_torch() -> None:
    g = torch.Generator().manual_seed(0)
    m, m0 = torch.randn(4, 3, generator=g), torch.randn(4, 3, generator=g)
    s, s0 = torch.randn(4, 3, generator=g) * 0.3, torch.randn(4, 3, generator=g) * 0.3
    ours = gaussian_kl(m, s, m0, s0)
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(m, s.exp()),
                                            torch.distributions.Normal(m0, s0.exp())).sum(-1)
    assert torch.allclose(ours, ref, atol=1e-5)
    assert torch.allclose(gaussian_kl(m, s, m, s), torch.zeros(4), atol=1e-6)


def test_state_independent_log_prob_is_the_gaussian_density() -> None:
    actor = StateIndependentActor(ConstantMean(3), 3, init_log_std=-0.5)
    obs = torch.zeros(5, 2)
    torch.manual_seed(0)
    action, logp, det = actor.sample(obs)
    ref = torch.distributions.Normal(torch.zeros(3), torch.full((3,), np.exp(-0.5))).log_prob(action).sum(-1)
    assert torch.allclose(logp, ref, atol=1e-5)
    assert torch.allclose(det, torch.zeros(5, 3))


def test_mlp_actor_stays_in_its_box_and_corrects_the_density() -> None:
    low, high = np.array([-2.0, 0.0]), np.array([2.0, 1.0])
    actor = MLPActor(3, 2, low, high, hidden=16)
    action, logp, _ = actor.sample(torch.randn(1000, 3))
    assert torch.all(action >= torch.tensor(low, dtype=torch.float32))
    assert torch.all(action <= torch.tensor(high, dtype=torch.float32))
    assert torch.all(torch.isfinite(logp))


def test_state_independent_actor_clips_into_its_box_as_the_robot_plays() -> None:
    low, high = np.array([0.0, -1.0]), np.array([0.5, 1.0])
    mean = ConstantMean(2)
    with torch.no_grad():
        mean.value.copy_(torch.tensor([0.45, 0.0]))
    actor = StateIndependentActor(mean, 2, init_log_std=-1.0, low=low, high=high)
    torch.manual_seed(0)
    action, logp, det = actor.sample(torch.zeros(4000, 2))
    assert torch.all(action >= torch.tensor(low, dtype=torch.float32) - 1e-7)
    assert torch.all(action <= torch.tensor(high, dtype=torch.float32) + 1e-7)
    assert torch.all(torch.isfinite(logp)) and torch.allclose(det, torch.tensor([[0.45, 0.0]]).expand(4000, 2))
    # The critics' gradient reaches the mean only through samples inside the box.
    action[:, 0].sum().backward()
    inside = int(((action[:, 0] > 0.0) & (action[:, 0] < 0.5)).sum())
    assert mean.value.grad is not None and float(mean.value.grad[0]) == inside
    assert 0 < inside < 4000
    with pytest.raises(ValueError, match="both"):
        StateIndependentActor(ConstantMean(2), 2, low=low)


def test_sac_solves_a_bandit_and_kl_slows_the_policy() -> None:
    """Reward -(a - 0.7)^2 whatever the state: the mean must move to 0.7; a heavy KL penalty to the
    policy it started from must keep it much closer to where it was."""

    def run(kl_weight: float) -> float:
        torch.manual_seed(0)
        actor = StateIndependentActor(ConstantMean(1), 1, init_log_std=-1.0)
        cfg = SACConfig(gamma=0.0, q_hidden=32, batch_size=64, policy_lr=5e-3, q_lr=3e-3, kl_weight=kl_weight)
        agent = SAC(1, 1, actor, cfg)
        rng = np.random.default_rng(0)
        buf = ReplayBuffer(1, 1, 2000, seed=0)
        a = rng.uniform(-1.5, 1.5, (2000, 1)).astype(np.float32)
        buf.add_many(np.zeros((2000, 1), np.float32), a, -(a[:, 0] - 0.7) ** 2, np.zeros((2000, 1), np.float32),
                     np.ones(2000))
        agent.snapshot_old_policy()
        for _ in range(250):
            agent.update(buf.sample(64))
        return float(actor.mean_net.value.detach()[0])

    free = run(0.0)
    assert abs(free - 0.7) < 0.15
    assert abs(run(1000.0)) < 0.5 * abs(free)


def test_replay_buffer_refuses_nan_rewards_and_wraps() -> None:
    buf = ReplayBuffer(2, 1, capacity=3)
    with pytest.raises(ValueError):
        buf.add(np.zeros(2), np.zeros(1), float("nan"), np.zeros(2), False)
    for i in range(5):
        buf.add(np.full(2, i), np.zeros(1), float(i), np.zeros(2), False)
    assert len(buf) == 3
    assert sorted(buf.rewards.tolist()) == [2.0, 3.0, 4.0]


def test_state_dict_round_trip() -> None:
    a = SAC(3, 1, MLPActor(3, 1, np.array([-1.0]), np.array([1.0]), hidden=8), SACConfig(q_hidden=8))
    b = SAC(3, 1, MLPActor(3, 1, np.array([-1.0]), np.array([1.0]), hidden=8), SACConfig(q_hidden=8))
    a.updates = 7
    b.load_state_dict(a.state_dict())
    obs = np.ones(3, np.float32)
    assert np.allclose(a.act(obs, deterministic=True), b.act(obs, deterministic=True))
    assert b.updates == 7


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError):
        SACConfig(gamma=1.0)
    with pytest.raises(ValueError):
        SACConfig(kl_weight=-1.0)


def test_pendulum_smoke_run() -> None:
    """A tiny Pendulum-v1 budget: the generic driver runs end to end and the actor is trained."""
    result = train_gym("Pendulum-v1", total_steps=400, seed=0, learning_starts=200, eval_every=400,
                       eval_episodes=1, config=SACConfig(q_hidden=64, batch_size=64, kl_weight=0.5))
    assert len(result.curve) == 1 and result.curve[0][0] == 400
    assert np.isfinite(result.final_return) and -2000 < result.final_return <= 0
    assert result.steps_per_s > 0


def test_offsets_learn_at_their_own_rate() -> None:
    """``offset_lr_scale`` 0 holds the sinusoid's constant terms where they started while its
    amplitudes and phases learn; the default moves them all."""
    from daisyd.learning.policies import make_actor

    def run(scale: float) -> tuple[np.ndarray, np.ndarray]:
        torch.manual_seed(0)
        actor = make_actor("sinusoid", np.random.default_rng(0), -2.0, "mirror", 0.1)
        inner = actor.mean_net.inner
        before = (inner.offset.detach().clone(), inner.amplitude.detach().clone())
        agent = SAC(2, 18, actor, SACConfig(batch_size=32, q_hidden=16, policy_lr=1e-2, offset_lr_scale=scale))
        buf = ReplayBuffer(2, 18, 256, seed=0)
        rng = np.random.default_rng(1)
        obs = rng.normal(size=(256, 2)).astype(np.float32)
        act = rng.normal(size=(256, 18)).astype(np.float32)
        buf.add_many(obs, act, act.sum(axis=1), obs, np.ones(256))
        for _ in range(20):
            agent.update(buf.sample(32))
        return ((inner.offset.detach() - before[0]).abs().max().item(),
                (inner.amplitude.detach() - before[1]).abs().max().item())

    held, free = run(0.0), run(1.0)
    assert held[0] == 0.0 and held[1] > 0.01
    assert free[0] > 0.01
    with pytest.raises(ValueError):
        SACConfig(offset_lr_scale=-1.0)


def test_an_update_is_the_textbook_step() -> None:
    """One update of the critics and two of the actor (policy_frequency 2, with the KL penalty) give
    the parameters that CleanRL's plain form of the same step gives from the same state and draws."""
    import copy

    import torch.nn.functional as F

    from daisyd.learning.policies import make_actor

    cfg = SACConfig(gamma=0.9, q_hidden=16, batch_size=32, policy_lr=1e-2, q_lr=1e-2, alpha_lr=1e-2,
                    kl_weight=0.3, policy_frequency=2)
    agent = SAC(2, 18, make_actor("sinusoid", np.random.default_rng(0), -1.0, "mirror", 0.2), cfg, critic_obs_dim=5)
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(2, 18, 64, critic_obs_dim=5)
    buf.add_many(rng.normal(size=(64, 2)).astype(np.float32), rng.normal(size=(64, 18)).astype(np.float32),
                 rng.normal(size=64).astype(np.float32), rng.normal(size=(64, 2)).astype(np.float32), np.zeros(64),
                 critic_obs=rng.normal(size=(64, 5)).astype(np.float32),
                 next_critic_obs=rng.normal(size=(64, 5)).astype(np.float32))
    with torch.no_grad():
        agent.actor.mean_net.inner.offset.add_(0.1)  # pi differs from pi_old: the KL term acts
    batch = buf.sample(32)
    ref = copy.deepcopy(agent)
    torch.manual_seed(5)
    agent.update(batch)

    torch.manual_seed(5)
    q_opt = torch.optim.Adam(list(ref.qf1.parameters()) + list(ref.qf2.parameters()), lr=cfg.q_lr)
    a_opt = torch.optim.Adam(ref.actor.parameters(), lr=cfg.policy_lr)
    al_opt = torch.optim.Adam([ref.log_alpha], lr=cfg.alpha_lr)
    alpha = ref.alpha
    with torch.no_grad():
        next_a, next_logp, _ = ref.actor.sample(batch.next_obs)
        q_next = torch.min(ref.qf1_target(batch.next_critic_obs, next_a), ref.qf2_target(batch.next_critic_obs, next_a))
        target = batch.rewards + cfg.gamma ** batch.steps * (1 - batch.dones) * (q_next - alpha * next_logp)
    q_loss = F.mse_loss(ref.qf1(batch.critic_obs, batch.actions), target) + \
        F.mse_loss(ref.qf2(batch.critic_obs, batch.actions), target)
    q_opt.zero_grad()
    q_loss.backward()
    q_opt.step()
    for _ in range(2):
        action, logp, _ = ref.actor.sample(batch.obs)
        q_pi = torch.min(ref.qf1(batch.critic_obs, action), ref.qf2(batch.critic_obs, action))
        mean, log_std = ref.actor.distribution(batch.obs)
        with torch.no_grad():
            old = ref.actor_old.distribution(batch.obs)
        loss = (alpha * logp - q_pi).mean() + cfg.kl_weight * gaussian_kl(mean, log_std, *old).mean()
        a_opt.zero_grad()
        loss.backward()
        a_opt.step()
        alpha_loss = -(ref.log_alpha.exp() * (logp.detach() + ref.target_entropy)).mean()
        al_opt.zero_grad()
        alpha_loss.backward()
        al_opt.step()
        alpha = ref.alpha
    with torch.no_grad():
        for net, tgt in ((ref.qf1, ref.qf1_target), (ref.qf2, ref.qf2_target)):
            for p, tp in zip(net.parameters(), tgt.parameters(), strict=True):
                tp.mul_(1 - cfg.tau).add_(p, alpha=cfg.tau)

    for name in ("actor", "qf1", "qf2", "qf1_target", "qf2_target"):
        for (key, p), q in zip(getattr(agent, name).state_dict().items(), getattr(ref, name).state_dict().values(),
                               strict=True):
            assert torch.allclose(p, q, atol=1e-6), (name, key)
    assert torch.allclose(agent.log_alpha, ref.log_alpha, atol=1e-6)
    assert all(p.requires_grad for net in (agent.qf1, agent.qf2) for p in net.parameters())
