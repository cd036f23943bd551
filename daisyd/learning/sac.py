"""Soft Actor-Critic with automatic entropy tuning and the paper's KL penalty to the previous policy.

One algorithm, one file, in the manner of CleanRL's ``sac_continuous_action.py``: twin Q networks
with Polyak-averaged targets, a reparameterised Gaussian actor, and a learned temperature ``alpha``
driven towards a target entropy (default ``-act_dim``). The paper (Li et al., ICRA 2020, "SAC with
KL constraint") adds ``eps * KL(pi(.|s) || pi_old(.|s))`` to the policy loss, ``pi_old`` being the
policy of the previous iteration: call :meth:`SAC.snapshot_old_policy` when an iteration begins.
``kl_weight = 0`` turns the penalty off and gives plain SAC.

The actor is pluggable. Any :class:`GaussianActor` works; two are provided:

* :class:`MLPActor`: the standard state-dependent tanh-Gaussian (CleanRL, SB3) for gymnasium Box
  environments such as Pendulum-v1; actions are squashed into ``[low, high]``.
* :class:`StateIndependentActor`: ``N(mean_net(obs), diag(exp(log_std)^2))`` with a learned
  state-independent log-std and no squashing. The daisyd primitives use it with the sinusoid or the
  phase MLP as ``mean_net`` (:mod:`daisyd.learning.policies`).

Shapes: observations (B, obs_dim), actions (B, act_dim), rewards and dones (B,). Everything runs on
the CPU in float32; set ``torch.set_num_threads(1)`` beside a simulator.
"""

from __future__ import annotations

import copy
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


@dataclass(frozen=True)
class SACConfig:
    """SAC hyper-parameters (defaults follow Stable-Baselines3 / the SAC paper)."""

    #: Discount per step.
    gamma: float = 0.99
    #: Polyak factor of the target Q networks, per update.
    tau: float = 0.005
    #: Transitions per gradient step.
    batch_size: int = 256
    #: Adam learning rates of the actor, the critics and the temperature.
    policy_lr: float = 3e-4
    q_lr: float = 3e-4
    alpha_lr: float = 3e-4
    #: Hidden units of each of the critics' two hidden layers.
    q_hidden: int = 256
    #: Layer normalisation after each of the critics' hidden layers (Ball et al., "Efficient Online
    #: Reinforcement Learning with Offline Data", 2023): it bounds what a critic extrapolates, which
    #: is what many gradient steps on few samples otherwise feed the actor. Off: forward's seeds 0-4
    #: kept gaits at the target on 2 of 5 with it as without, the worst at 0.03 m/s against 0.20
    #: (benchmarks/learning/README.md).
    critic_layer_norm: bool = False
    #: Initial temperature; learned when ``autotune``.
    alpha: float = 0.2
    autotune: bool = True
    #: Entropy target (nats); None means ``-act_dim``.
    target_entropy: float | None = None
    #: eps, the weight of KL(pi || pi_old) in the policy loss; 0 disables it.
    kl_weight: float = 0.0
    #: Actor and temperature update every this many critic updates (CleanRL uses 2, SB3 1).
    policy_frequency: int = 1
    #: The actor's parameters named ``offset`` (the sinusoid's constant terms) learn at this
    #: multiple of ``policy_lr``; 0 holds them where they started.
    offset_lr_scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"tau must be in (0, 1], got {self.tau}")
        if self.batch_size < 1 or self.q_hidden < 1 or self.policy_frequency < 1:
            raise ValueError("batch_size, q_hidden and policy_frequency must be >= 1")
        if self.kl_weight < 0 or not math.isfinite(self.kl_weight):
            raise ValueError(f"kl_weight must be finite and >= 0, got {self.kl_weight}")
        for name in ("policy_lr", "q_lr", "alpha_lr", "alpha"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not (math.isfinite(self.offset_lr_scale) and self.offset_lr_scale >= 0):
            raise ValueError(f"offset_lr_scale must be finite and >= 0, got {self.offset_lr_scale}")


def _actor_groups(actor: nn.Module, c: SACConfig) -> list[dict[str, Any]]:
    """The actor's optimiser parameter groups: one, or the offsets apart at their own rate."""
    named = list(actor.named_parameters())
    offsets = [p for name, p in named if name.rsplit(".", 1)[-1] == "offset"]
    if c.offset_lr_scale == 1.0 or not offsets:
        return [{"params": [p for _, p in named]}]
    rest = [p for name, p in named if name.rsplit(".", 1)[-1] != "offset"]
    return [{"params": rest}, {"params": offsets, "lr": c.policy_lr * c.offset_lr_scale}]


class GaussianActor(nn.Module, ABC):
    """A diagonal Gaussian policy, optionally tanh-squashed into an action box."""

    @abstractmethod
    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean (B, A) and log-std (B, A) of the Gaussian before any squashing."""

    def squash(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Map a Gaussian sample to an action; returns (action, log|det d action / d u|) summed, (B,).

        The identity by default (no squashing)."""
        return u, torch.zeros(u.shape[0], dtype=u.dtype)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reparameterised sample: action (B, A), its log-probability (B,), deterministic action (B, A)."""
        return self.sample_from(*self.distribution(obs))

    def sample_from(self, mean: torch.Tensor, log_std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`sample` from the Gaussian's mean and log-std already computed (see :meth:`distribution`)."""
        noise = torch.randn_like(mean)
        u = mean + log_std.exp() * noise
        log_prob = (-0.5 * noise.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        action, log_det = self.squash(u)
        det_action, _ = self.squash(mean)
        return action, log_prob - log_det, det_action


class MLPActor(GaussianActor):
    """State-dependent tanh-Gaussian actor for a Box action space ``[low, high]`` (CleanRL's ``Actor``)."""

    def __init__(self, obs_dim: int, act_dim: int, low: np.ndarray, high: np.ndarray, hidden: int = 256):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mean = nn.Linear(hidden, act_dim)
        self.log_std = nn.Linear(hidden, act_dim)
        self.register_buffer("scale", torch.as_tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("bias", torch.as_tensor((high + low) / 2.0, dtype=torch.float32))

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(obs)
        log_std = torch.tanh(self.log_std(h))
        # Squash the log-std into its range smoothly (as CleanRL does) rather than clipping it.
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.mean(h), log_std

    def squash(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        y = torch.tanh(u)
        scale, bias = self.get_buffer("scale"), self.get_buffer("bias")
        log_det = (torch.log(scale * (1 - y.pow(2)) + 1e-6)).sum(-1)
        return y * scale + bias, log_det


class StateIndependentActor(GaussianActor):
    """``N(mean_net(obs), exp(log_std)^2)`` with a learned log-std (A,) shared by every state.

    With ``low`` and ``high`` its actions are clipped into that box, as an environment that clips
    them plays them: the critics then never value an action beyond the box, which they have never
    seen (a mean pushed past a joint limit by the critics' extrapolation would otherwise keep going).
    A clipped sample has no gradient, so a mean outside the box is pulled back by the samples inside it.
    """

    low: torch.Tensor | None
    high: torch.Tensor | None

    def __init__(self, mean_net: nn.Module, act_dim: int, init_log_std: float = -1.0,
                 low: np.ndarray | None = None, high: np.ndarray | None = None):
        super().__init__()
        self.mean_net = mean_net
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        if (low is None) != (high is None):
            raise ValueError("give both low and high, or neither")
        for name, bound in (("low", low), ("high", high)):
            self.register_buffer(name, None if bound is None else torch.tensor(np.array(bound), dtype=torch.float32),
                                 persistent=False)

    def squash(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.low is None or self.high is None:
            return super().squash(u)
        return torch.clamp(u, self.low, self.high), torch.zeros(u.shape[0], dtype=u.dtype)

    def distribution(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean = self.mean_net(obs)
        log_std = self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).expand_as(mean)
        return mean, log_std


class QNetwork(nn.Module):
    """Q(s, a): (B, obs_dim) x (B, act_dim) -> (B,)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, layer_norm: bool = False):
        super().__init__()

        def hidden_layer(n_in: int) -> list[nn.Module]:
            return [nn.Linear(n_in, hidden), *([nn.LayerNorm(hidden)] if layer_norm else []), nn.ReLU()]

        self.net = nn.Sequential(*hidden_layer(obs_dim + act_dim), *hidden_layer(hidden), nn.Linear(hidden, 1))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1)).squeeze(-1)


def gaussian_kl(mean: torch.Tensor, log_std: torch.Tensor, mean_old: torch.Tensor,
                log_std_old: torch.Tensor) -> torch.Tensor:
    """KL(N(mean, std) || N(mean_old, std_old)) of diagonal Gaussians, summed over the last axis: (B,).

    A tanh squash is a bijection, so this is also the KL of the squashed policies."""
    var, var_old = (2 * log_std).exp(), (2 * log_std_old).exp()
    return (log_std_old - log_std + (var + (mean - mean_old) ** 2) / (2 * var_old) - 0.5).sum(-1)


@dataclass(frozen=True)
class Batch:
    """A batch of transitions as float32 tensors: obs (B, O), actions (B, A), rewards (B,),
    next_obs (B, O), dones (B,) (1 where the episode terminated: no bootstrap), and steps (B,): the
    number of steps from obs to next_obs (an n-step transition's reward is the discounted sum over
    its steps, and it bootstraps with ``gamma ** steps``; None means one step each); optionally the
    critics' own observations (B, C) (see :class:`SAC`'s ``critic_obs_dim``)."""

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    dones: torch.Tensor
    steps: torch.Tensor | None = None
    #: What the critics see instead of ``obs`` / ``next_obs`` (an asymmetric actor-critic), or None.
    critic_obs: torch.Tensor | None = None
    next_critic_obs: torch.Tensor | None = None


class ReplayBuffer:
    """A fixed-capacity ring buffer of transitions in numpy, sampled uniformly."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int = 1_000_000, seed: int = 0,
                 critic_obs_dim: int | None = None, n_costs: int = 1):
        self.capacity = int(capacity)
        self.obs = np.zeros((self.capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((self.capacity, obs_dim), np.float32)
        self.critic_obs = None if critic_obs_dim is None else np.zeros((self.capacity, critic_obs_dim), np.float32)
        self.next_critic_obs = None if critic_obs_dim is None else np.zeros((self.capacity, critic_obs_dim),
                                                                            np.float32)
        self.actions = np.zeros((self.capacity, act_dim), np.float32)
        self.rewards = np.zeros(self.capacity, np.float32)
        self.dones = np.zeros(self.capacity, np.float32)
        self.steps = np.ones(self.capacity, np.float32)
        #: Per-transition costs, one column per constraint (default 0), charged at ``cost_weight``
        #: (a number, or one per column) in the rewards sampled: constraints' multipliers that
        #: change while the transitions stay.
        if n_costs < 1:
            raise ValueError(f"n_costs must be >= 1, got {n_costs}")
        self.costs = np.zeros((self.capacity, n_costs), np.float32)
        self.cost_weight: float | np.ndarray = 0.0
        self.size = 0
        self._next = 0
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, action: np.ndarray, reward: float, next_obs: np.ndarray, done: bool) -> None:
        self.add_many(obs[None], action[None], np.array([reward]), next_obs[None], np.array([float(done)]))

    def add_many(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_obs: np.ndarray,
                 dones: np.ndarray, steps: np.ndarray | None = None, critic_obs: np.ndarray | None = None,
                 next_critic_obs: np.ndarray | None = None, costs: np.ndarray | None = None) -> None:
        """Append N transitions (arrays with a leading axis N; ``steps`` (N,) >= 1 for n-step
        transitions, default 1; the critics' observations exactly when the buffer keeps them;
        ``costs`` (N,) or (N, n_costs), default 0). Non-finite rewards or costs are refused."""
        n = len(rewards)
        if not np.all(np.isfinite(rewards)):
            raise ValueError("rewards must be finite (drop transitions without a reward before adding)")
        if costs is not None and not np.all(np.isfinite(costs)):
            raise ValueError("costs must be finite")
        if steps is not None and not np.all(np.asarray(steps) >= 1):
            raise ValueError("steps must be >= 1")
        if (critic_obs is None or next_critic_obs is None) != (self.critic_obs is None):
            raise ValueError("give the critics' observations exactly when the buffer was made with critic_obs_dim")
        idx = (self._next + np.arange(n)) % self.capacity
        self.obs[idx], self.actions[idx], self.rewards[idx] = obs, actions, rewards
        self.next_obs[idx], self.dones[idx] = next_obs, dones
        if self.critic_obs is not None and self.next_critic_obs is not None:
            self.critic_obs[idx], self.next_critic_obs[idx] = critic_obs, next_critic_obs
        self.steps[idx] = 1.0 if steps is None else steps
        self.costs[idx] = 0.0 if costs is None else np.asarray(costs).reshape(n, -1)
        self._next = int((self._next + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, batch_size: int) -> Batch:
        idx = self.rng.integers(0, self.size, batch_size)
        critic = (None, None) if self.critic_obs is None or self.next_critic_obs is None else \
            (torch.from_numpy(self.critic_obs[idx]), torch.from_numpy(self.next_critic_obs[idx]))
        weight = np.broadcast_to(np.asarray(self.cost_weight, np.float32), self.costs.shape[1:])
        rewards = self.rewards[idx] - self.costs[idx] @ weight if weight.any() else self.rewards[idx]
        return Batch(torch.from_numpy(self.obs[idx]), torch.from_numpy(self.actions[idx]),
                     torch.from_numpy(rewards), torch.from_numpy(self.next_obs[idx]),
                     torch.from_numpy(self.dones[idx]), torch.from_numpy(self.steps[idx]), *critic)


class SAC:
    """The learner: ``update(batch)`` is one gradient step of the critics (and, every
    ``policy_frequency`` steps, of the actor and the temperature)."""

    def __init__(self, obs_dim: int, act_dim: int, actor: GaussianActor, config: SACConfig | None = None,
                 critic_obs_dim: int | None = None):
        self.config = config or SACConfig()
        c = self.config
        self.obs_dim, self.act_dim = obs_dim, act_dim
        #: The critics' input size when they see more than the actor (batches then carry critic_obs).
        self.critic_obs_dim = critic_obs_dim
        q_in = obs_dim if critic_obs_dim is None else critic_obs_dim
        self.actor = actor
        self.actor_old = copy.deepcopy(actor).requires_grad_(False)
        self.qf1, self.qf2 = (QNetwork(q_in, act_dim, c.q_hidden, c.critic_layer_norm) for _ in range(2))
        self.qf1_target, self.qf2_target = copy.deepcopy(self.qf1), copy.deepcopy(self.qf2)
        self.q_optimizer = torch.optim.Adam(list(self.qf1.parameters()) + list(self.qf2.parameters()), lr=c.q_lr,
                                            fused=True)
        self.reset_actor_optimizer()
        self.target_entropy = float(c.target_entropy if c.target_entropy is not None else -act_dim)
        self.log_alpha = torch.tensor(math.log(c.alpha), requires_grad=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=c.alpha_lr, fused=True)
        self.updates = 0

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp()) if self.config.autotune else self.config.alpha

    def reset_actor_optimizer(self) -> None:
        """A fresh optimiser for the actor: its moments start again (after its parameters were set
        from elsewhere: another iteration's policy, its image)."""
        self.actor_optimizer = torch.optim.Adam(_actor_groups(self.actor, self.config), lr=self.config.policy_lr,
                                                fused=True)

    def snapshot_old_policy(self) -> None:
        """Make the current actor the ``pi_old`` of the KL penalty (call at the start of an iteration)."""
        self.actor_old.load_state_dict(self.actor.state_dict())

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action(s) for observation(s) ``obs`` ((O,) or (B, O)) as numpy."""
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        single = o.ndim == 1
        action, _, mean = self.actor.sample(o[None] if single else o)
        out = (mean if deterministic else action).numpy()
        return out[0] if single else out

    def update(self, batch: Batch) -> dict[str, float]:
        """One gradient step; returns the losses (floats) for logging."""
        c = self.config
        alpha = self.alpha
        if (batch.critic_obs is None) != (self.critic_obs_dim is None):
            raise ValueError("the batch must carry the critics' observations exactly when critic_obs_dim is set")
        q_obs = batch.obs if batch.critic_obs is None else batch.critic_obs
        q_next_obs = batch.next_obs if batch.next_critic_obs is None else batch.next_critic_obs
        with torch.no_grad():
            next_a, next_logp, _ = self.actor.sample(batch.next_obs)
            q_next = torch.min(self.qf1_target(q_next_obs, next_a), self.qf2_target(q_next_obs, next_a))
            discount = c.gamma if batch.steps is None else torch.pow(c.gamma, batch.steps)
            target = batch.rewards + discount * (1.0 - batch.dones) * (q_next - alpha * next_logp)
        q1, q2 = self.qf1(q_obs, batch.actions), self.qf2(q_obs, batch.actions)
        q_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
        info = {"q_loss": float(q_loss.detach()), "q_mean": float(q1.detach().mean()), "alpha": alpha}

        if self.updates % c.policy_frequency == 0:
            # The actor's loss differentiates the critics with respect to the actions only: their own
            # gradients would be computed and then thrown away.
            critics = [p for net in (self.qf1, self.qf2) for p in net.parameters()]
            old = None
            if c.kl_weight > 0:
                with torch.no_grad():
                    old = self.actor_old.distribution(batch.obs)
            try:
                for p in critics:
                    p.requires_grad_(False)
                for _ in range(c.policy_frequency):
                    mean, log_std = self.actor.distribution(batch.obs)
                    action, logp, _ = self.actor.sample_from(mean, log_std)
                    q_pi = torch.min(self.qf1(q_obs, action), self.qf2(q_obs, action))
                    actor_loss = (alpha * logp - q_pi).mean()
                    if old is not None:
                        kl = gaussian_kl(mean, log_std, *old).mean()
                        actor_loss = actor_loss + c.kl_weight * kl
                        info["kl"] = float(kl.detach())
                    info["actor_loss"] = float(actor_loss.detach())
                    # One backward pass for the actor's and the temperature's losses: neither depends
                    # on the other's parameters (alpha enters the actor's loss as a number, the
                    # log-probability the temperature's detached).
                    loss = actor_loss
                    if c.autotune:
                        loss = loss - (self.log_alpha.exp() * (logp.detach() + self.target_entropy)).mean()
                        self.alpha_optimizer.zero_grad()
                    self.actor_optimizer.zero_grad()
                    loss.backward()
                    self.actor_optimizer.step()
                    if c.autotune:
                        self.alpha_optimizer.step()
                        alpha = self.alpha
                    info["entropy"] = float(-logp.detach().mean())
            finally:
                for p in critics:
                    p.requires_grad_(True)

        with torch.no_grad():
            for net, tgt in ((self.qf1, self.qf1_target), (self.qf2, self.qf2_target)):
                for p, tp in zip(net.parameters(), tgt.parameters(), strict=True):
                    tp.mul_(1.0 - c.tau).add_(p, alpha=c.tau)
        self.updates += 1
        return info

    # -- checkpoints -------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "config": asdict(self.config), "actor": self.actor.state_dict(), "actor_old": self.actor_old.state_dict(),
            "qf1": self.qf1.state_dict(), "qf2": self.qf2.state_dict(), "qf1_target": self.qf1_target.state_dict(),
            "qf2_target": self.qf2_target.state_dict(), "q_optimizer": self.q_optimizer.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
            "alpha_optimizer": self.alpha_optimizer.state_dict(), "updates": self.updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("actor", "actor_old", "qf1", "qf2", "qf1_target", "qf2_target", "q_optimizer",
                     "actor_optimizer", "alpha_optimizer"):
            getattr(self, name).load_state_dict(state[name])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.updates = int(state["updates"])


# -- gymnasium driver ------------------------------------------------------------------------------
@dataclass(frozen=True)
class GymRunResult:
    """A gymnasium run: (step, mean evaluation return) pairs, the final mean return, training wall
    time and CPU time of this process (s), evaluation excluded."""

    curve: list[tuple[int, float]]
    final_return: float
    wall_s: float
    steps_per_s: float
    cpu_s: float = float("nan")


def evaluate_gym(env_id: str, policy: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int) -> float:
    """Mean undiscounted return of a deterministic ``policy`` over ``episodes`` episodes."""
    import gymnasium as gym

    env = gym.make(env_id)
    total = 0.0
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total += float(reward)
            done = terminated or truncated
    env.close()
    return total / episodes


def train_gym(env_id: str = "Pendulum-v1", total_steps: int = 20_000, seed: int = 0,
              config: SACConfig | None = None, learning_starts: int = 100, eval_every: int = 2_000,
              eval_episodes: int = 10, iteration_steps: int = 1_000) -> GymRunResult:
    """Train SAC with an :class:`MLPActor` on a gymnasium Box environment, one update per step.

    The KL anchor (``pi_old``) is refreshed every ``iteration_steps`` steps. Evaluation runs the
    deterministic policy every ``eval_every`` steps and at the end (its time is excluded from the
    steps-per-second figure)."""
    import gymnasium as gym

    torch.manual_seed(seed)
    env = gym.make(env_id)
    assert isinstance(env.observation_space, gym.spaces.Box) and isinstance(env.action_space, gym.spaces.Box)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    agent = SAC(obs_dim, act_dim, MLPActor(obs_dim, act_dim, low, high), config)
    buffer = ReplayBuffer(obs_dim, act_dim, capacity=total_steps, seed=seed)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    curve: list[tuple[int, float]] = []
    train_s = cpu_s = 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    for step in range(1, total_steps + 1):
        action = rng.uniform(low, high).astype(np.float32) if step <= learning_starts else agent.act(obs)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs.astype(np.float32), action, float(reward), next_obs.astype(np.float32), terminated)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
        if step % iteration_steps == 1:
            agent.snapshot_old_policy()
        if step > learning_starts:
            agent.update(buffer.sample(agent.config.batch_size))
        if step % eval_every == 0 or step == total_steps:
            train_s += time.perf_counter() - t0
            cpu_s += time.process_time() - c0
            curve.append((step, evaluate_gym(env_id, lambda o: agent.act(o, deterministic=True), eval_episodes,
                                             seed=10_000 + step)))
            t0, c0 = time.perf_counter(), time.process_time()
    env.close()
    return GymRunResult(curve, curve[-1][1], train_s, total_steps / train_s, cpu_s)
