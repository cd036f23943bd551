"""The primitives as SAC policies: a Gaussian whose mean is the primitive and whose spread is learned.

SAC's state is the phase t in [0, 1), as in the paper. It is given to the networks as the pair
``(sin 2 pi t, cos 2 pi t)`` so that the critic sees the cycle as a circle (phase 0.99 is next to
phase 0); the means recover what they need from it exactly.

* :class:`SinusoidMean`: ``A sin(2 pi t + B) + C``, 54 parameters, written as
  ``A (sin 2 pi t cos B + cos 2 pi t sin B) + C`` so that it reads the features directly.
* :class:`PhaseMLPMean`: the paper's phase network (:class:`daisyd.primitives.PhaseMLP`) on
  ``t = atan2(sin, cos) / 2 pi``.

Both start "randomly" as the paper's do, but near the standing pose (offsets at stand plus noise,
small amplitudes), so that the robot does not start by throwing itself over.

The sinusoid can be held to a gait symmetry (:class:`SymmetricMean`): the second half of every cycle
is the first half played by the legs opposite, ``q(t + 1/2) = S q_P(t)`` (``P`` a permutation of the
joints, ``S`` their signs). With the left/right mirror as ``P`` (``"mirror"``) the second half undoes
the first half's turn and sideways step, so a forward gait cannot drift or turn over a cycle however
it sways within it; with the half turn about the vertical (``"half_turn"``) the second half repeats
the first half's turn and undoes its step, so a turn stays on the spot. Both are what a tripod gait
is; the symmetry fixes only which leg copies which, half a cycle later, not the gait.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from daisyd import robot
from daisyd.learning.sac import StateIndependentActor
from daisyd.primitives import (
    NeuralPrimitive,
    PhaseMLP,
    Primitive,
    SinusoidPrimitive,
)

OBS_DIM = 2
ACT_DIM = robot.N_JOINTS
CONTROLLERS = ("sinusoid", "nn")
#: Adam steps that fit a network's initial draw to its sinusoid: largest error ~0.04 rad (at the
#: cycle's wrap, where the network on the phase is not continuous), 0.6 s on one core.
FIT_STEPS = 600
#: Gait symmetries a mean can be held to: name -> (joint permutation, signs); "none" for no symmetry.
SYMMETRIES = robot.GAIT_SYMMETRIES


def phase_features(phase: np.ndarray | float) -> np.ndarray:
    """Phase (N,) in cycles -> SAC observations (N, 2) float32: (sin 2 pi t, cos 2 pi t)."""
    t = np.atleast_1d(np.asarray(phase, dtype=float))
    return np.stack([np.sin(2 * np.pi * t), np.cos(2 * np.pi * t)], axis=-1).astype(np.float32)


class SinusoidMean(nn.Module):
    """The sinusoid primitive as a torch module: obs (B, 2) -> desired angles (B, 18), rad."""

    def __init__(self, amplitude: np.ndarray, phase_offset: np.ndarray, offset: np.ndarray):
        super().__init__()
        self.amplitude = nn.Parameter(torch.as_tensor(amplitude, dtype=torch.float32).clone())
        self.phase_offset = nn.Parameter(torch.as_tensor(phase_offset, dtype=torch.float32).clone())
        self.offset = nn.Parameter(torch.as_tensor(offset, dtype=torch.float32).clone())

    @classmethod
    def random(cls, rng: np.random.Generator, amplitude: float = 0.1, offset_noise: float = 0.05) -> SinusoidMean:
        """Amplitudes uniform in [0, ``amplitude``] rad, phases uniform, offsets stand + N(0, ``offset_noise``)."""
        return cls(rng.uniform(0.0, amplitude, ACT_DIM), rng.uniform(-np.pi, np.pi, ACT_DIM),
                   robot.STAND_POSE + rng.normal(0.0, offset_noise, ACT_DIM))

    def coefficients(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean as ``obs @ W + C``: ``W`` (2, 18), the coefficients of sin and cos, and ``C`` (18,)."""
        return torch.stack([self.amplitude * torch.cos(self.phase_offset),
                            self.amplitude * torch.sin(self.phase_offset)]), self.offset

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        weight, offset = self.coefficients()
        return torch.addmm(offset, obs, weight)

    def primitive(self) -> SinusoidPrimitive:
        with torch.no_grad():
            return SinusoidPrimitive(self.amplitude.double().numpy(), self.phase_offset.double().numpy(),
                                     self.offset.double().numpy())


class PhaseMLPMean(nn.Module):
    """The paper's neural primitive as a torch module: obs (B, 2) -> desired angles (B, 18), rad."""

    def __init__(self, net: PhaseMLP):
        super().__init__()
        self.net = net

    @classmethod
    def random(cls, rng: np.random.Generator, amplitude: float = 0.1, offset_noise: float = 0.05,
               fit_steps: int = FIT_STEPS) -> PhaseMLPMean:
        """A network drawn as the sinusoid's initial policies are: fitted to
        ``SinusoidMean.random(rng, amplitude, offset_noise)`` over the cycle.

        The same prior over initial gaits for both controllers. The default torch initialisation
        instead gives a near-constant output that ramps over the cycle and jumps back at its end, and
        scaled down to start near the stand it moves far less than the turn's 0.3 rad draws, which is
        where the turn's learning starts (benchmarks/learning/README.md)."""
        target = SinusoidMean.random(rng, amplitude, offset_noise)
        torch.manual_seed(int(rng.integers(0, 2**31 - 1)))
        mean = cls(PhaseMLP())
        mean.fit(target, fit_steps)
        return mean

    def fit(self, target: nn.Module, steps: int = FIT_STEPS, points: int = 64) -> float:
        """Fit the network by least squares to ``target`` (obs -> angles) at ``points`` phases;
        returns the largest error (rad) on a finer grid."""
        obs = torch.as_tensor(phase_features(np.arange(points) / points))
        with torch.no_grad():
            want = target(obs)
        opt = torch.optim.Adam(self.net.parameters(), lr=1e-2)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
        for _ in range(steps):
            loss = (self(obs) - want).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            schedule.step()
        fine = torch.as_tensor(phase_features(np.arange(10 * points + 1) / (10 * points + 1)))
        with torch.no_grad():
            return float((self(fine) - target(fine)).abs().max())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        t = torch.remainder(torch.atan2(obs[:, :1], obs[:, 1:2]) / (2 * math.pi), 1.0)
        return self.net(t)

    def primitive(self, symmetry: str = "none") -> NeuralPrimitive:
        net = PhaseMLP()
        net.load_state_dict(self.net.state_dict())
        return NeuralPrimitive(net, symmetry)


class SymmetricMean(nn.Module):
    """``inner`` (a sinusoid or the phase network) held to a gait symmetry:
    ``q(t) = (f(t) + S f_P(t + 1/2)) / 2`` for the inner mean ``f``.

    The average is the projection onto the symmetric gaits (the map ``f -> S f_P(. + 1/2)`` is an
    involution), so gradients reach only the symmetric part of the inner parameters. Half a cycle
    on is ``-(sin, cos)`` in the observation.
    """

    perm: torch.Tensor
    sign: torch.Tensor

    def __init__(self, inner: SinusoidMean | PhaseMLPMean, symmetry: str):
        super().__init__()
        if symmetry not in SYMMETRIES:
            raise ValueError(f"unknown symmetry {symmetry!r}; choose from {['none', *SYMMETRIES]}")
        perm, sign = SYMMETRIES[symmetry]
        self.inner = inner
        self.symmetry = symmetry
        self.register_buffer("perm", torch.as_tensor(perm, dtype=torch.long), persistent=False)
        self.register_buffer("sign", torch.as_tensor(sign, dtype=torch.float32), persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if isinstance(self.inner, SinusoidMean):
            # A sinusoid's symmetric part is a sinusoid (see symmetrize_sinusoid): one product per batch.
            weight, offset = self.inner.coefficients()
            return torch.addmm(0.5 * (offset + offset[self.perm] * self.sign), obs,
                               0.5 * (weight - weight[:, self.perm] * self.sign))
        both = self.inner(torch.cat([obs, -obs]))  # the phases and half a cycle on, in one pass
        return 0.5 * (both[:len(obs)] + both[len(obs):, self.perm] * self.sign)

    def primitive(self) -> SinusoidPrimitive | NeuralPrimitive:
        if isinstance(self.inner, PhaseMLPMean):
            return self.inner.primitive(self.symmetry)
        return symmetrize_sinusoid(self.inner.primitive(), self.symmetry)


def symmetrize_sinusoid(prim: SinusoidPrimitive, symmetry: str) -> SinusoidPrimitive:
    """The symmetric part of a sinusoid, again a sinusoid: with ``z = A e^{iB}``, half a cycle on
    is ``-z``, so ``z <- (z - S z_P) / 2`` and ``C <- (C + S C_P) / 2``."""
    perm, sign = SYMMETRIES[symmetry]
    z = prim.amplitude * np.exp(1j * prim.phase_offset)
    z_sym = 0.5 * (z - sign * z[perm])
    c_sym = 0.5 * (prim.offset + sign * prim.offset[perm])
    return SinusoidPrimitive(np.abs(z_sym), np.angle(z_sym), c_sym)


def make_actor(controller: str, rng: np.random.Generator, init_log_std: float,
               symmetry: str = "none", amplitude: float = 0.1) -> StateIndependentActor:
    """A fresh policy for ``controller`` ("sinusoid" or "nn"), held to ``symmetry`` (see :data:`SYMMETRIES`);
    its mean starts as a sinusoid whose amplitudes are uniform in [0, ``amplitude``] rad (the network
    fitted to one)."""
    mean: nn.Module
    if controller == "sinusoid":
        mean = SinusoidMean.random(rng, amplitude)
    elif controller == "nn":
        mean = PhaseMLPMean.random(rng, amplitude)
    else:
        raise ValueError(f"unknown controller {controller!r}; choose from {CONTROLLERS}")
    if symmetry != "none":
        mean = SymmetricMean(mean, symmetry)
    return StateIndependentActor(mean, ACT_DIM, init_log_std, robot.JOINT_LOWER, robot.JOINT_UPPER)


def distinct_images(symmetry: str = "none") -> tuple[str, ...]:
    """"identity" and the body's symmetries (:data:`daisyd.robot.BODY_SYMMETRIES`) that take a gait
    held to ``symmetry`` to another gait, one of each pair that give the same one: a gait's own
    symmetry gives it back half a cycle on, and so takes each image to another image's gait (for a
    mirror-symmetric walk, the half turn and the front/back reflection are the same walk)."""
    maps = {"identity": robot.IDENTITY_MAP, **robot.BODY_SYMMETRIES}
    own = robot.IDENTITY_MAP if symmetry == "none" else SYMMETRIES[symmetry]

    def same(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
        return bool(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]))

    kept: list[str] = []
    for name, m in maps.items():
        if not any(same(m, maps[k]) or same(m, robot.then(maps[k], own)) for k in kept):
            kept.append(name)
    return tuple(kept)


def _inner_mean(actor: StateIndependentActor) -> nn.Module:
    """The mean a policy learns: the inner one where it is held to a gait symmetry."""
    mean = actor.mean_net
    return mean.inner if isinstance(mean, SymmetricMean) else mean


def reflect_actor(actor: StateIndependentActor, symmetry: str) -> None:
    """Play ``actor``'s policy through one of the body's symmetries from now on (in place): its mean
    becomes ``S q_P`` (see :data:`daisyd.robot.BODY_SYMMETRIES`) and its spread follows the joints.

    A sinusoid's amplitudes and phases move to the joints they now drive, a sign flip being half a
    cycle of phase; the network's last layer is reflected, exact because the joint range is its own
    image under every symmetry. A gait symmetry is kept, each body symmetry commuting with the others.
    """
    perm_np, sign_np = robot.BODY_SYMMETRIES[symmetry]
    perm, sign = torch.as_tensor(perm_np), torch.as_tensor(sign_np, dtype=torch.float32)
    inner = _inner_mean(actor)
    with torch.no_grad():
        if isinstance(inner, SinusoidMean):
            inner.phase_offset.copy_(inner.phase_offset[perm] + math.pi * (sign < 0))
            inner.amplitude.copy_(inner.amplitude[perm])
            inner.offset.copy_(inner.offset[perm] * sign)
        elif isinstance(inner, PhaseMLPMean):
            last = inner.net.body[-1]
            assert isinstance(last, nn.Linear)
            last.weight.copy_(last.weight[perm] * sign[:, None])
            last.bias.copy_(last.bias[perm] * sign)
        else:
            raise TypeError(f"actor mean {type(inner).__name__} cannot be reflected")
        actor.log_std.copy_(actor.log_std[perm])


def set_sinusoid(actor: StateIndependentActor, prim: SinusoidPrimitive) -> None:
    """Make a sinusoid policy's mean ``prim`` (in place; a gait symmetry the mean is held to then
    plays ``prim``'s symmetric part, :func:`symmetrize_sinusoid`)."""
    inner = _inner_mean(actor)
    if not isinstance(inner, SinusoidMean):
        raise TypeError(f"actor mean {type(inner).__name__} is not a sinusoid")
    with torch.no_grad():
        inner.amplitude.copy_(torch.as_tensor(prim.amplitude, dtype=torch.float32))
        inner.phase_offset.copy_(torch.as_tensor(prim.phase_offset, dtype=torch.float32))
        inner.offset.copy_(torch.as_tensor(prim.offset, dtype=torch.float32))


def actor_primitive(actor: StateIndependentActor) -> Primitive:
    """The policy's mean as a playable primitive (a copy: later training does not change it)."""
    mean = actor.mean_net
    if isinstance(mean, SinusoidMean | PhaseMLPMean | SymmetricMean):
        return mean.primitive()
    raise TypeError(f"actor mean {type(mean).__name__} is not a primitive")


def actor_std(actor: StateIndependentActor) -> np.ndarray:
    """The policy's exploration spread (18,), rad."""
    with torch.no_grad():
        return actor.log_std.exp().double().numpy()
