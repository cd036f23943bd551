"""Cyclic primitives: phase t in [0, 1) -> 18 desired joint angles.

Every primitive maps a batch of phases, shape (N,), to desired joint angles (N, 18) in rad and their
derivative with respect to phase (N, 18) in rad per cycle; the control loop divides the derivative by
the cycle period to get the feed-forward velocity, so the same primitive plays at any speed.

* :class:`SinusoidPrimitive`: q_j(t) = A_j sin(2 pi t + B_j) + C_j, 54 parameters.
* :class:`NeuralPrimitive`: t -> 64 ReLU -> 64 ReLU -> 18 tanh, mapped into the joint range.
* :class:`MirroredPrimitive`: the left/right mirror of another primitive (turn left from turn right).
* :class:`StandStill`: holds the joint angles the robot had when the cycle began.
* :class:`ToPose`: from the angles the cycle began with to a fixed pose, smoothly (not cyclic: a
  transition, e.g. onto all six feet before the motors rest; never kept in a library).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np
import torch
from torch import nn

from daisyd import robot

JOINT_MID = (robot.JOINT_LOWER + robot.JOINT_UPPER) / 2.0
JOINT_HALF_RANGE = (robot.JOINT_UPPER - robot.JOINT_LOWER) / 2.0


def _phases(phase: np.ndarray | float) -> np.ndarray:
    t = np.atleast_1d(np.asarray(phase, dtype=float))
    if t.ndim != 1:
        raise ValueError(f"phase must be a scalar or shape (N,), got {t.shape}")
    return t


class Primitive(ABC):
    """A cyclic low-level skill."""

    #: Serialisation tag, one per class.
    kind: str = ""

    @abstractmethod
    def evaluate(self, phase: np.ndarray | float, q_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Desired angles (N, 18) rad and d(angle)/d(phase) (N, 18) rad/cycle at ``phase`` (N,).

        ``q_start`` (18,) is the joint state when the cycle began (used by :class:`StandStill`).
        """

    @abstractmethod
    def to_config(self) -> dict[str, Any]:
        """JSON-serialisable description; arrays as lists."""


class SinusoidPrimitive(Primitive):
    """q_des_j(t) = A_j sin(2 pi t + B_j) + C_j: amplitudes A (rad), phases B (rad), offsets C (rad)."""

    kind = "sinusoid"
    n_params = 3 * robot.N_JOINTS

    def __init__(self, amplitude: np.ndarray, phase_offset: np.ndarray, offset: np.ndarray):
        self.amplitude = np.asarray(amplitude, dtype=float).reshape(robot.N_JOINTS)
        self.phase_offset = np.asarray(phase_offset, dtype=float).reshape(robot.N_JOINTS)
        self.offset = np.asarray(offset, dtype=float).reshape(robot.N_JOINTS)
        if not np.all(np.isfinite(self.params)):
            raise ValueError("sinusoid parameters must be finite")

    @property
    def params(self) -> np.ndarray:
        """The 54 parameters as one vector: A (18), B (18), C (18)."""
        return np.concatenate([self.amplitude, self.phase_offset, self.offset])

    @classmethod
    def from_params(cls, params: np.ndarray) -> SinusoidPrimitive:
        p = np.asarray(params, dtype=float)
        if p.shape != (cls.n_params,):
            raise ValueError(f"sinusoid needs {cls.n_params} parameters, got shape {p.shape}")
        return cls(p[:18], p[18:36], p[36:])

    def reflected(self, symmetry: str) -> SinusoidPrimitive:
        """The same gait played through one of the body's symmetries (:data:`daisyd.robot.BODY_SYMMETRIES`;
        "mirror": turn right's sinusoid becomes turn left's): each joint takes the amplitude, phase and
        offset of the joint it maps from, a sign flip being half a cycle of phase and a negated offset."""
        perm, sign = robot.BODY_SYMMETRIES[symmetry]
        return SinusoidPrimitive(self.amplitude[perm], self.phase_offset[perm] + np.pi * (sign < 0),
                                 self.offset[perm] * sign)

    def evaluate(self, phase: np.ndarray | float, q_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        arg = 2.0 * np.pi * _phases(phase)[:, None] + self.phase_offset
        q = self.amplitude * np.sin(arg) + self.offset
        dq = 2.0 * np.pi * self.amplitude * np.cos(arg)
        return q, dq

    def to_config(self) -> dict[str, Any]:
        return {"amplitude": self.amplitude.tolist(), "phase_offset": self.phase_offset.tolist(),
                "offset": self.offset.tolist()}

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> SinusoidPrimitive:
        return cls(np.array(cfg["amplitude"]), np.array(cfg["phase_offset"]), np.array(cfg["offset"]))


class PhaseMLP(nn.Module):
    """The paper's network: phase (N, 1) -> 64 ReLU -> 64 ReLU -> 18, tanh, scaled into the joint range."""

    joint_mid: torch.Tensor
    joint_half_range: torch.Tensor

    def __init__(self, hidden: int = 64):
        super().__init__()
        self.body = nn.Sequential(
            nn.Linear(1, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, robot.N_JOINTS)
        )
        # Constants from the robot description, not learned and not saved.
        self.register_buffer("joint_mid", torch.as_tensor(JOINT_MID, dtype=torch.float32), persistent=False)
        self.register_buffer("joint_half_range", torch.as_tensor(JOINT_HALF_RANGE, dtype=torch.float32),
                             persistent=False)

    def forward(self, phase: torch.Tensor) -> torch.Tensor:
        return self.joint_mid + self.joint_half_range * torch.tanh(self.body(phase))


class NeuralPrimitive(Primitive):
    """A :class:`PhaseMLP` played as a primitive; its phase derivative comes from autograd.

    With a ``symmetry`` (a name of :data:`daisyd.robot.GAIT_SYMMETRIES`) it plays the network's
    symmetric part ``(f(t) + S f_P(t + 1/2)) / 2``, whose second half-cycle is its first played by
    the legs opposite (as :class:`daisyd.learning.policies.SymmetricMean` trains it)."""

    kind = "nn"

    def __init__(self, net: PhaseMLP | None = None, symmetry: str = "none"):
        if symmetry != "none" and symmetry not in robot.GAIT_SYMMETRIES:
            raise ValueError(f"unknown symmetry {symmetry!r}; choose from {['none', *robot.GAIT_SYMMETRIES]}")
        self.net = net if net is not None else PhaseMLP()
        self.symmetry = symmetry

    def _angles(self, t: torch.Tensor) -> torch.Tensor:
        q = self.net(t)
        if self.symmetry == "none":
            return q
        perm, sign = robot.GAIT_SYMMETRIES[self.symmetry]
        half = self.net(torch.remainder(t + 0.5, 1.0))[:, torch.as_tensor(perm)]
        return 0.5 * (q + half * torch.as_tensor(sign, dtype=q.dtype))

    def evaluate(self, phase: np.ndarray | float, q_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = torch.as_tensor(_phases(phase), dtype=torch.float32)[:, None].requires_grad_(True)
        with torch.enable_grad():
            q = self._angles(t)
            # Each output depends only on its own row's phase, so one backward per joint gives dq/dt.
            dq = torch.stack(
                [torch.autograd.grad(q[:, j].sum(), t, retain_graph=True)[0][:, 0] for j in range(q.shape[1])],
                dim=1,
            )
        return q.detach().double().numpy(), dq.detach().double().numpy()

    def to_config(self) -> dict[str, Any]:
        cfg: dict[str, Any] = {"state_dict": {k: v.tolist() for k, v in self.net.state_dict().items()}}
        if self.symmetry != "none":
            cfg["symmetry"] = self.symmetry
        return cfg

    def __reduce__(self) -> tuple[Any, ...]:
        # Pickled as its numbers: multiprocessing's pickler (the control core's connection) would send the
        # tensors as file descriptors that only a child of this process may fetch, and the core could not
        # read the cycle (its receiver died on "digest sent was rejected", wedging the loop).
        return NeuralPrimitive.from_config, (self.to_config(),)

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> NeuralPrimitive:
        net = PhaseMLP()
        net.load_state_dict({k: torch.tensor(v, dtype=torch.float32) for k, v in cfg["state_dict"].items()})
        return cls(net, str(cfg.get("symmetry", "none")))


class MirroredPrimitive(Primitive):
    """The left/right mirror image of ``source``: turn left played from turn right."""

    kind = "mirror"

    def __init__(self, source: Primitive, source_name: str = ""):
        self.source = source
        self.source_name = source_name

    def evaluate(self, phase: np.ndarray | float, q_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q, dq = self.source.evaluate(phase, robot.mirror_joints(q_start))
        return robot.mirror_joints(q), robot.mirror_joints(dq)

    def to_config(self) -> dict[str, Any]:
        return {"source": self.source_name}


class StandStill(Primitive):
    """Holds the joint angles the robot had at the start of the cycle."""

    kind = "stand"

    def evaluate(self, phase: np.ndarray | float, q_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = _phases(phase).shape[0]
        q = np.broadcast_to(np.clip(q_start, robot.JOINT_LOWER, robot.JOINT_UPPER), (n, robot.N_JOINTS)).copy()
        return q, np.zeros_like(q)

    def to_config(self) -> dict[str, Any]:
        return {}


class ToPose(Primitive):
    """Moves every joint from where the cycle began to ``target`` (rad, (18,), clipped into the joint
    range) along a smoothstep, ``q_start + (target - q_start) (3 t^2 - 2 t^3)``: it starts and ends at
    rest, and ends on ``target`` whatever the cycle period."""

    kind = "to_pose"

    def __init__(self, target: np.ndarray):
        self.target = np.clip(np.asarray(target, dtype=float).reshape(robot.N_JOINTS), robot.JOINT_LOWER,
                              robot.JOINT_UPPER)

    def evaluate(self, phase: np.ndarray | float, q_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.clip(_phases(phase), 0.0, 1.0)[:, None]
        start = np.clip(np.asarray(q_start, dtype=float), robot.JOINT_LOWER, robot.JOINT_UPPER)
        span = self.target - start
        return start + span * (3 * t ** 2 - 2 * t ** 3), span * (6 * t * (1 - t))

    def to_config(self) -> dict[str, Any]:
        return {"target": self.target.tolist()}
