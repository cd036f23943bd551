"""The PETS baseline (Chua et al. 2018): a probabilistic ensemble of the full robot's dynamics, and MPC
by the cross-entropy method (CEM) over 18 desired joint velocities, with trajectory sampling.

State ``s`` (24,): joint angles q (18, rad) and the tracker's body pose (x, y, z in m; roll, pitch,
yaw in rad), world frame, as the paper's PETS has it: no body-frame trick, so that what the model
learns of one part of the floor says nothing of another. One step holds an action of 18 desired joint
velocities (rad/s) for ``action_repeat`` control ticks (default 48 at 240 Hz: 0.2 s).

* :class:`Ensemble`: E members (default 5), each an MLP of ``layers`` x ``hidden`` (4 x 200) SiLU
  units giving a Gaussian over the standardised change of state, with learned bounds on the
  log-variance (PETS' soft clamp); trained by Gaussian NLL on bootstrap resamples of the data.
* :class:`CEMPlanner`: population ``population``, ``elites``, ``cem_iterations`` refinements, horizon
  ``horizon`` steps, warm-started from the previous plan shifted by one step. Every candidate is
  rolled out with ``particles`` (20) particles, each bound to one member for the whole horizon
  (TS-inf); its cost is the particle mean of the summed distance (m) of the body to the goal over the
  horizon, plus a penalty for a tilted body.
* :func:`train_own_loop`: the standard PETS loop on one goal: random steps first, then trials of
  CEM-MPC towards the goal, retraining the ensemble on all the data after each trial.
* :func:`transitions_from_sac_runs`: the SAC runs' stored samples (``daisyd.learning.storage``) as
  PETS transitions: states ``stride`` samples apart in a cycle; the action is the joint velocity the
  robot realised between them, (q' - q) / dt, clipped to the motors' limits.
* :func:`run_pets_episode`: CEM-MPC towards waypoints with a trained ensemble in the simulator.
"""

from __future__ import annotations

import math
import sqlite3
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from daisyd import robot
from daisyd.types import wrap_angle

STATE_DIM = robot.N_JOINTS + 6
ACTION_DIM = robot.N_JOINTS
_YAW = STATE_DIM - 1


@dataclass(frozen=True)
class PETSConfig:
    """Sizes of the ensemble, the CEM search and the training, with PETS / mbrl-lib defaults where the
    2-core budget allows (horizon, population and CEM iterations are cut down from theirs)."""

    ensemble_size: int = 5
    hidden: int = 200
    layers: int = 4
    particles: int = 20
    horizon: int = 5
    population: int = 50
    elites: int = 5
    cem_iterations: int = 3
    cem_alpha: float = 0.1
    action_repeat: int = 48
    lr: float = 1e-3
    weight_decay: float = 5e-5
    batch_size: int = 256
    train_steps: int = 300
    tilt_penalty: float = 5.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.particles % self.ensemble_size:
            raise ValueError("particles must be a multiple of the ensemble size (each particle keeps one member)")
        for name in ("ensemble_size", "hidden", "layers", "particles", "horizon", "population", "elites",
                     "cem_iterations", "action_repeat", "batch_size", "train_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"PETS {name} must be >= 1")
        if self.elites > self.population:
            raise ValueError("elites must not exceed the population")


def model_input(states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """(..., 24) states and (..., 18) actions -> (..., 43) model input: yaw as its sine and cosine."""
    yaw = states[..., _YAW:]
    return torch.cat([states[..., :_YAW], torch.sin(yaw), torch.cos(yaw), actions], dim=-1)


def state_delta(states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
    d = next_states - states
    d[..., _YAW] = wrap_angle(d[..., _YAW])
    return d


class _EnsembleLinear(nn.Module):
    def __init__(self, members: int, n_in: int, n_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(members, n_in, n_out) / math.sqrt(n_in))
        self.bias = nn.Parameter(torch.zeros(members, 1, n_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class Ensemble(nn.Module):
    """E Gaussian MLPs over the change of state, batched: input (E, N, 43) -> mean, log-variance (E, N, 24),
    in standardised units (:meth:`fit_normaliser` sets the scales from data)."""

    in_mean: torch.Tensor
    in_std: torch.Tensor
    out_mean: torch.Tensor
    out_std: torch.Tensor

    def __init__(self, config: PETSConfig):
        super().__init__()
        e, h = config.ensemble_size, config.hidden
        n_in = STATE_DIM + 1 + ACTION_DIM
        dims = [n_in] + [h] * config.layers
        self.hidden_layers = nn.ModuleList(_EnsembleLinear(e, a, b) for a, b in zip(dims[:-1], dims[1:], strict=True))
        self.out = _EnsembleLinear(e, h, 2 * STATE_DIM)
        self.max_logvar = nn.Parameter(torch.full((1, 1, STATE_DIM), 0.5))
        self.min_logvar = nn.Parameter(torch.full((1, 1, STATE_DIM), -10.0))
        self.register_buffer("in_mean", torch.zeros(n_in))
        self.register_buffer("in_std", torch.ones(n_in))
        self.register_buffer("out_mean", torch.zeros(STATE_DIM))
        self.register_buffer("out_std", torch.ones(STATE_DIM))
        self.members = e

    def fit_normaliser(self, inputs: torch.Tensor, deltas: torch.Tensor) -> None:
        self.in_mean.copy_(inputs.mean(0))
        self.in_std.copy_(inputs.std(0).clamp_min(1e-6))
        self.out_mean.copy_(deltas.mean(0))
        self.out_std.copy_(deltas.std(0).clamp_min(1e-6))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = (x - self.in_mean) / self.in_std
        for layer in self.hidden_layers:
            h = torch.nn.functional.silu(layer(h))
        mean, logvar = self.out(h).chunk(2, dim=-1)
        logvar = self.max_logvar - torch.nn.functional.softplus(self.max_logvar - logvar)
        logvar = self.min_logvar + torch.nn.functional.softplus(logvar - self.min_logvar)
        return mean, logvar


@dataclass
class Dataset:
    """PETS transitions: states (N, 24), actions (N, 18), next states (N, 24)."""

    states: np.ndarray = field(default_factory=lambda: np.zeros((0, STATE_DIM)))
    actions: np.ndarray = field(default_factory=lambda: np.zeros((0, ACTION_DIM)))
    next_states: np.ndarray = field(default_factory=lambda: np.zeros((0, STATE_DIM)))

    def __len__(self) -> int:
        return len(self.states)

    def add(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray) -> None:
        self.states = np.concatenate([self.states, np.asarray(states, float).reshape(-1, STATE_DIM)])
        self.actions = np.concatenate([self.actions, np.asarray(actions, float).reshape(-1, ACTION_DIM)])
        self.next_states = np.concatenate([self.next_states, np.asarray(next_states, float).reshape(-1, STATE_DIM)])


class PETSModel:
    """The ensemble, its training, and trajectory sampling through it."""

    def __init__(self, config: PETSConfig):
        self.config = config
        torch.manual_seed(config.seed)
        self.net = Ensemble(config)
        self.rng = np.random.default_rng(config.seed)
        self.trained_on = 0

    def train(self, data: Dataset, steps: int | None = None) -> float:
        """Gradient steps of Gaussian NLL on bootstrap resamples (one per member). Returns the last loss."""
        if len(data) < 2:
            raise ValueError("PETS needs at least 2 transitions to train on")
        c = self.config
        x = model_input(torch.as_tensor(data.states, dtype=torch.float32),
                        torch.as_tensor(data.actions, dtype=torch.float32))
        y = torch.as_tensor(state_delta(data.states, data.next_states), dtype=torch.float32)
        self.net.fit_normaliser(x, y)
        y_std = (y - self.net.out_mean) / self.net.out_std
        n = len(data)
        boot = torch.as_tensor(self.rng.integers(0, n, (c.ensemble_size, n)))
        opt = torch.optim.Adam(self.net.parameters(), lr=c.lr, weight_decay=c.weight_decay)
        loss = torch.tensor(0.0)
        for _ in range(steps or c.train_steps):
            pick = torch.as_tensor(self.rng.integers(0, n, (c.ensemble_size, min(c.batch_size, n))))
            idx = torch.gather(boot, 1, pick)
            mean, logvar = self.net(x[idx])
            nll = (((mean - y_std[idx]) ** 2) * torch.exp(-logvar) + logvar).mean()
            loss = nll + 0.01 * (self.net.max_logvar.sum() - self.net.min_logvar.sum())
            opt.zero_grad()
            loss.backward()
            opt.step()
        self.trained_on = n
        return float(loss.detach())

    @torch.no_grad()
    def step_particles(self, states: torch.Tensor, actions: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """One sampled step for particles arranged (E, M, .): member e moves its own M particles."""
        mean, logvar = self.net(model_input(states, actions))
        delta = mean + torch.exp(0.5 * logvar) * torch.randn(mean.shape, generator=gen)
        nxt = states + delta * self.net.out_std + self.net.out_mean
        nxt[..., _YAW] = torch.remainder(nxt[..., _YAW] + math.pi, 2 * math.pi) - math.pi
        return nxt


class CEMPlanner:
    """CEM over action sequences (H, 18); the search sees only a cost function over (B, H, 18) candidates."""

    def __init__(self, model: PETSModel, goal: np.ndarray):
        self.model = model
        self.config = model.config
        self.goal = torch.as_tensor(np.asarray(goal, float).reshape(2), dtype=torch.float32)
        self.high = torch.tensor(robot.MAX_SPEED, dtype=torch.float32)
        self.mean = torch.zeros(self.config.horizon, ACTION_DIM)
        self.gen = torch.Generator().manual_seed(self.config.seed)

    @torch.no_grad()
    def cost(self, state: np.ndarray, candidates: torch.Tensor) -> torch.Tensor:
        """Particle-mean cost of (B, H, 18) candidates from ``state`` (24,): summed distance to the goal (m)
        over the horizon plus the tilt penalty. Particle p of every candidate stays with member p % E."""
        c = self.config
        b, h, _ = candidates.shape
        e, per = c.ensemble_size, c.particles // c.ensemble_size
        # Rows (E, B * per): member e carries particles e, e + E, ... of every candidate.
        acts = candidates[None, :, None].expand(e, b, per, h, ACTION_DIM).reshape(e, b * per, h, ACTION_DIM)
        s = torch.as_tensor(state, dtype=torch.float32).expand(e, b * per, STATE_DIM).clone()
        total = torch.zeros(e, b * per)
        for k in range(h):
            s = self.model.step_particles(s, acts[:, :, k], self.gen)
            total += torch.linalg.vector_norm(s[..., robot.N_JOINTS:robot.N_JOINTS + 2] - self.goal, dim=-1)
            tilt = torch.abs(s[..., robot.N_JOINTS + 3]) + torch.abs(s[..., robot.N_JOINTS + 4])
            total += c.tilt_penalty * torch.relu(tilt - 0.3)
        total = torch.nan_to_num(total, nan=1e6, posinf=1e6)
        return total.reshape(e, b, per).mean(dim=(0, 2))

    @torch.no_grad()
    def act(self, state: np.ndarray) -> np.ndarray:
        """The first action (18,) of the CEM solution from ``state``; the solution warm-starts the next call."""
        c = self.config
        mean = torch.cat([self.mean[1:], torch.zeros(1, ACTION_DIM)])
        std = (self.high / 2).expand(c.horizon, ACTION_DIM).clone()
        for _ in range(c.cem_iterations):
            noise = torch.randn((c.population, c.horizon, ACTION_DIM), generator=self.gen)
            cand = torch.maximum(torch.minimum(mean + std * noise, self.high), -self.high)
            cost = self.cost(state, cand)
            elite = cand[torch.topk(-cost, c.elites).indices]
            mean = c.cem_alpha * mean + (1 - c.cem_alpha) * elite.mean(0)
            std = c.cem_alpha * std + (1 - c.cem_alpha) * elite.std(0)
        self.mean = mean
        action = mean[0].double().numpy()
        return np.where(np.isfinite(action), action, 0.0)


def state_of_obs(obs: np.ndarray) -> np.ndarray:
    """PETS state (24,) from a ``daisyd.sim.gym_env`` observation (42,): q and the tracker pose."""
    return np.concatenate([obs[:robot.N_JOINTS], obs[2 * robot.N_JOINTS:2 * robot.N_JOINTS + 6]]).astype(float)


@dataclass(frozen=True)
class PETSEpisode:
    """One PETS episode: the true (x, y) path, the steps taken, whether the body fell, the distances of the
    path's closest approach to each waypoint, and the wall time (s)."""

    path: list[tuple[float, float]]
    steps: int
    fell: bool
    reached: bool
    final_distance_m: float
    waypoint_distances_m: list[float]
    wall_s: float


def make_env(config: PETSConfig, max_steps: int, tracking_noise_m: float, seed: int, friction: float = 0.85) -> Any:
    from daisyd.sim.backend import TrackerConfig
    from daisyd.sim.gym_env import DaisyEnv

    tracker = TrackerConfig(noise_m=tracking_noise_m, noise_rad=tracking_noise_m)
    env = DaisyEnv(action_repeat=config.action_repeat, max_steps=max_steps, friction=friction, tracker=tracker)
    env.reset(seed=seed)
    return env


def run_pets_episode(model: PETSModel | None, waypoints: Sequence[tuple[float, float]], max_steps: int, *,
                     tracking_noise_m: float = 0.0, seed: int = 0, tolerance_m: float = 0.3,
                     stall_steps: int | None = None, stall_m: float = 0.25,
                     data: Dataset | None = None, on_step: Callable[[int], None] | None = None) -> PETSEpisode:
    """CEM-MPC through ``waypoints`` from the origin for at most ``max_steps`` steps (a ``model`` of None
    takes uniformly random actions). Every transition is added to ``data`` when given.

    With ``stall_steps``, the episode also ends once the tracked distance to the current waypoint has not
    improved on its best by ``stall_m`` metres for that many steps (it saves compute on a stuck robot;
    the hierarchy walks about 0.35 m per second)."""
    config = model.config if model is not None else PETSConfig(seed=seed)
    env = make_env(config, max_steps, tracking_noise_m, seed)
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    try:
        obs, info = env.reset(seed=seed)
        pose = info["true_pose"]
        path = [(pose.x, pose.y)]
        index, fell, steps = 0, False, 0
        best, best_step = math.inf, 0
        planner = CEMPlanner(model, np.asarray(waypoints[0])) if model is not None else None
        for steps in range(1, max_steps + 1):  # noqa: B007 - steps is reported after the loop
            s = state_of_obs(obs)
            action = planner.act(s) if planner is not None else rng.uniform(-robot.MAX_SPEED, robot.MAX_SPEED)
            obs, _, terminated, truncated, info = env.step(action)
            if data is not None:
                data.add(s, action, state_of_obs(obs))
            pose = info["true_pose"]
            path.append((pose.x, pose.y))
            if on_step is not None:
                on_step(steps)
            fell = bool(info["fell"])
            tracked = state_of_obs(obs)[robot.N_JOINTS:robot.N_JOINTS + 2]
            if math.dist(tracked, waypoints[index]) <= tolerance_m:
                index += 1
                if index == len(waypoints):
                    break
                if planner is not None:
                    planner.goal = torch.as_tensor(np.asarray(waypoints[index], float), dtype=torch.float32)
            if terminated or truncated:
                break
            d = math.dist(tracked, waypoints[index])
            if d < best - stall_m:
                best, best_step = d, steps
            if stall_steps is not None and steps - best_step >= stall_steps:
                break
    finally:
        env.close()
    p = np.asarray(path)
    wp_d = [float(np.min(np.hypot(p[:, 0] - x, p[:, 1] - y))) for x, y in waypoints]
    gx, gy = waypoints[-1]
    return PETSEpisode(path, steps, fell, index == len(waypoints), float(math.hypot(p[-1, 0] - gx, p[-1, 1] - gy)),
                       wp_d, time.perf_counter() - t0)


@dataclass(frozen=True)
class OwnLoopResult:
    """What :func:`train_own_loop` did: transitions used, trials, and each trial's final distance (m)."""

    samples: int
    trials: int
    trial_distances_m: list[float]
    wall_s: float
    config: dict[str, Any]


def train_own_loop(config: PETSConfig, goal: tuple[float, float], budget: int, *, trial_steps: int = 50,
                   random_steps: int = 50, tracking_noise_m: float = 0.0,
                   on_progress: Callable[[int], None] | None = None) -> tuple[PETSModel, OwnLoopResult]:
    """The PETS loop on one goal: ``random_steps`` random steps, then trials of ``trial_steps`` CEM-MPC steps
    towards ``goal``, retraining after each, until ``budget`` transitions are collected."""
    if budget < random_steps + 1:
        raise ValueError(f"a PETS budget of {budget} steps leaves nothing after {random_steps} random ones")
    t0 = time.perf_counter()
    data = Dataset()
    run_pets_episode(None, [goal], random_steps, tracking_noise_m=tracking_noise_m, seed=config.seed, data=data)
    model = PETSModel(config)
    distances: list[float] = []
    trial = 0
    while len(data) < budget:
        model.train(data)
        steps = min(trial_steps, budget - len(data))
        ep = run_pets_episode(model, [goal], steps, tracking_noise_m=tracking_noise_m,
                              seed=config.seed + 1 + trial, data=data)
        distances.append(round(ep.final_distance_m, 4))
        trial += 1
        if on_progress is not None:
            on_progress(len(data))
    model.train(data)
    return model, OwnLoopResult(len(data), trial, distances, time.perf_counter() - t0, asdict(config))


def sac_run_budget(run_dirs: Sequence[str | Path]) -> tuple[int, float]:
    """Samples in the SAC runs' whole cycles and the robot time (s) they took: one sample per
    ``period_s / 100`` of its cycle."""
    from daisyd.defaults import SAMPLES_PER_CYCLE

    samples, seconds = 0, 0.0
    for run in run_dirs:
        db = sqlite3.connect(f"file:{Path(run) / 'samples.sqlite'}?mode=ro", uri=True)
        try:
            n, total = db.execute("SELECT COUNT(*), SUM(c.period_s) FROM samples s JOIN cycles c ON s.cycle = c.id "
                                  "WHERE c.complete = 1").fetchone()
        finally:
            db.close()
        samples += int(n)
        seconds += float(total or 0.0) / SAMPLES_PER_CYCLE
    return samples, seconds


def transitions_from_sac_runs(run_dirs: Sequence[str | Path], stride: int) -> Dataset:
    """PETS transitions from the SAC runs' ``samples.sqlite`` files: states ``stride`` samples apart within
    each whole cycle; action = realised joint velocity (q' - q) / dt, clipped to the motor limits."""
    from daisyd.learning.storage import blob_to_state

    states: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    nexts: list[np.ndarray] = []
    for run in run_dirs:
        path = Path(run) / "samples.sqlite"
        if not path.exists():
            raise FileNotFoundError(f"no SAC samples at {path}")
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            rows = db.execute("SELECT s.cycle, s.k, s.state FROM samples s JOIN cycles c ON s.cycle = c.id "
                              "WHERE c.complete = 1 ORDER BY s.cycle, s.k").fetchall()
        finally:
            db.close()
        by_cycle: dict[int, list[Any]] = {}
        for cycle, _k, blob in rows:
            by_cycle.setdefault(cycle, []).append(blob_to_state(blob))
        for cycle_states in by_cycle.values():
            for a, b in zip(cycle_states[:-stride], cycle_states[stride:], strict=True):
                if not (a.pose_valid and b.pose_valid) or b.t <= a.t:
                    continue
                states.append(np.concatenate([a.q, a.pose.as_array()]))
                nexts.append(np.concatenate([b.q, b.pose.as_array()]))
                actions.append(np.clip((b.q - a.q) / (b.t - a.t), -robot.MAX_SPEED, robot.MAX_SPEED))
    data = Dataset()
    if states:
        data.add(np.array(states), np.array(actions), np.array(nexts))
    return data
