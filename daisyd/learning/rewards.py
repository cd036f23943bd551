"""The paper's rewards for the move-forward and turn primitives, and its four weight presets.

Per learning sample k (from sample k to the next sample, or to the cycle's end for the last one):

* forward: ``r = w1 . v - w2 . |theta| - w3 |qdot|``
* turn:    ``r = -w1 . |v| - w2 . |theta - theta_des| - w3 |qdot|`` (the paper's, ``turn_form="error"``),
  or with the heading term as the clockwise rate paid linearly, ``+w2[2] (-dyaw/dt)``
  (``turn_form="rate"``), or as the cycle's mean clockwise rate paid to every sample of the cycle
  (``turn_form="cycle"``, daisyd's default)

Why the cycle form: SAC's state is the phase alone, so the next state does not depend on the action,
and the critics learn only what an action does to its own sample's reward. A joint target held
higher at one phase turns the body at that sample, and the joint comes back later in the cycle:
per-sample rates credit the first and never see the second. Paid per sample, turn runs that started
from a turning gait unlearned it (seed 1: 0.21 to 0.01 rad per cycle in three iterations); paid
the cycle's mean, the same starts climbed to 0.70 and 1.00 (benchmarks/learning/README.md).

Definitions and units (the paper leaves them open; these are daisyd's choices):

* ``v`` (m/s, (3,)): the body's displacement over the sample, divided by its duration, in the frame
  of the body's heading at the start of that sample (x forward, y left, z up). Rates rather than
  displacements keep the weights independent of the cycle period and of the samples per cycle, and
  the sample's own frame makes the reward depend on what the sample's action can change (SAC's
  state is only the phase: the robot's heading is not in it). The x term of forward is signed
  (forward is rewarded, backward penalised); the lateral and vertical terms use the magnitude
  ``-|w| |v|`` (the paper's text: "penalty for lateral ... movements").
* ``theta`` (3,): roll and pitch at the end of the sample (rad), and the heading as a rate error
  (rad/s): ``|dyaw/dt - omega_des|`` over the sample. Forward wants ``omega_des = 0``; turn *right*
  (clockwise, negative yaw) wants ``omega_des = -turn_per_cycle_rad / period``, so the best turn is
  on the spot at a constant rate. The heading error accumulated since the episode began (the
  literal reading of the paper) is a poor signal for a learner that does not see it: every sample
  pays for the errors of the samples before it. Here, a forward gait learned that way turned
  0.2 rad per cycle (the rate form: 0.02-0.09), and a turn anchored once per cycle learned no turn
  in 5,000 samples. (Charging instead the cycle's *net* drift and turn, shared over its samples by
  their signed rates, gives each sample a reward dominated by the gait's sway and wiggle: with it
  the forward gait did not learn to walk in 9,000 samples.)
* ``|qdot|`` (rad/s): the sum over the 18 joints of the absolute joint velocity at the sample's end.

The paper's simulator weights are written in its axis order: ``w1 = [-1, 5, -0.1]`` reads as
(lateral, forward, vertical), forward being the weight 5. :meth:`RewardWeights.from_paper` maps
them onto daisyd's body frame, so ``RewardWeights.w1`` is (forward x, lateral y, vertical z);
``w2`` is (roll, pitch, yaw) in both. A sample whose pose was not tracked at either end has no
reward (NaN); it is stored but not learned from.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from daisyd.types import Pose, RobotState, wrap_angle

#: Primitive names whose reward every transition carries (turn left is the mirror of turn right).
REWARD_NAMES = ("forward", "turn_right")
TURN_FORMS = ("error", "rate", "cycle")
FORWARD_FORMS = ("sample", "cycle", "drift", "mixed")
#: The "mixed" forward form's share of the cycle's net forward speed, unless set.
FORWARD_CYCLE_SHARE = 0.5
#: The forward form of a :class:`RewardConfig` whose ``forward_form`` no training configuration resolved.
UNRESOLVED_FORWARD_FORM = "drift"


@dataclass(frozen=True)
class RewardWeights:
    """Weights in daisyd's frame: ``w1`` (forward, lateral, vertical), ``w2`` (roll, pitch, yaw), ``w3``."""

    w1: tuple[float, float, float]
    w2: tuple[float, float, float]
    w3: float

    def __post_init__(self) -> None:
        values = [*self.w1, *self.w2, self.w3]
        if len(self.w1) != 3 or len(self.w2) != 3 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"reward weights must be finite with w1, w2 of length 3, got {self}")

    @classmethod
    def from_paper(cls, w1: Sequence[float], w2: Sequence[float], w3: float) -> RewardWeights:
        """From the paper's order: ``w1`` = (lateral, forward, vertical)."""
        return cls((float(w1[1]), float(w1[0]), float(w1[2])), (float(w2[0]), float(w2[1]), float(w2[2])),
                   float(w3))


#: Table I of the paper, mapped onto daisyd's body frame.
PRESETS: dict[str, RewardWeights] = {
    "sim-forward": RewardWeights.from_paper([-1, 5, -0.1], [0.1, 0.1, 0.1], 0.01),
    "sim-turn": RewardWeights.from_paper([0.1, 0.1, 0.1], [0.1, 0.1, 20], 0.002),
    "hw-forward": RewardWeights.from_paper([-50, 300, -10], [1, 1, 1], 0.01),
    "hw-turn": RewardWeights.from_paper([1, 1, 1], [0.1, 0.1, 40], 0.002),
}
#: daisyd's simulator defaults (not the paper's; daisyd's frame). With Table I's sim weights the
#: learned forward gait turned ~0.4 rad per cycle, and the turn moved the body 0.06-0.14 m per
#: cycle while turning under 0.15 rad: these charge sideways motion, tilt and the turn rate more.
#: Forward's roll and pitch weigh 5: a mirror-symmetric gait rocked or pitched 0.16-0.24 rad at 1
#: and 0.16-0.19 at 3 (benchmarks/learning/README.md).
PRESETS["daisyd-forward"] = RewardWeights((5.0, -3.0, -0.1), (5.0, 5.0, 8.0), 0.01)
PRESETS["daisyd-turn"] = RewardWeights((2.0, 2.0, 0.5), (1.0, 1.0, 20.0), 0.002)


def preset(name: str) -> RewardWeights:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown reward preset {name!r}; choose from {sorted(PRESETS)}") from None


@dataclass(frozen=True)
class RewardConfig:
    """The weights of each primitive's reward and the turn's desired rate."""

    forward: RewardWeights = field(default_factory=lambda: PRESETS["daisyd-forward"])
    turn_right: RewardWeights = field(default_factory=lambda: PRESETS["daisyd-turn"])
    #: Desired clockwise turn over one cycle (rad); the desired heading falls linearly with phase.
    turn_per_cycle_rad: float = 1.0
    #: The turn's heading term: "error" charges ``w2[2] |dyaw/dt - omega_des|`` (the paper's form);
    #: "rate" pays ``w2[2]`` per rad/s turned clockwise at each sample, linear in the rate as
    #: forward's speed term; "cycle" (the default) pays every sample the cycle's mean clockwise rate
    #: (see the module docstring). A gait's heading rate wiggles within a cycle by more than its
    #: mean; the error's magnitude then hardly changes with the mean, and the turn learned with it
    #: turned less (benchmarks/learning/README.md).
    turn_form: str = "cycle"
    #: Forward's motion terms (w1, and the heading rate of w2): "sample" charges each sample's own
    #: velocity and rate; "cycle" pays every sample the cycle's net velocity and heading rate (in
    #: the frame of the cycle's start), as the "cycle" turn form does for the heading; "drift" (the
    #: network's default) keeps the forward speed per sample and charges the cycle's net sideways
    #: speed and net heading rate (what the drift target measures) instead of each sample's sway and
    #: wiggle; "mixed" (the sinusoid's default) is the drift form with the forward speed paid
    #: ``forward_cycle_share`` of the cycle's net speed and the rest the sample's own. Per sample,
    #: the heading's wiggle cost 1.0-1.6 a sample where the speed earned 0.1-1.3, and slow seeds
    #: stayed slow: the sway of a faster gait cost more than its speed paid. None (the default): the training configuration's own for its
    #: controller (:data:`daisyd.learning.train.FORWARD_FORM`), read as :data:`UNRESOLVED_FORWARD_FORM`
    #: where unresolved.
    forward_form: str | None = None
    #: Each sample is charged, per rad that the body's tilt (from vertical) at its end exceeds
    #: ``tilt_limit_rad``, ``tilt_limit_weight`` in forward's reward and ``turn_tilt_limit_weight``
    #: in the turn's: the paper's roll and pitch terms are linear, so a learner may trade more
    #: rocking for more speed, while what a gait must meet is a peak. Forward's is off (at 50, on
    #: held-out seeds no better: benchmarks/learning/README.md). ``turn_tilt_limit_weight`` None (the
    #: default) is the primitive's own, resolved by the training configuration
    #: (:data:`daisyd.learning.train.TURN_TILT_LIMIT_WEIGHT` for a turn run, 0 for forward); read as
    #: 0 where unresolved.
    tilt_limit_rad: float = 0.12
    tilt_limit_weight: float = 0.0
    turn_tilt_limit_weight: float | None = None
    #: The "mixed" forward form's share of the cycle's net forward speed in each sample's.
    forward_cycle_share: float = FORWARD_CYCLE_SHARE

    def __post_init__(self) -> None:
        for name in ("tilt_limit_rad", "tilt_limit_weight", "turn_tilt_limit_weight"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if not (math.isfinite(self.forward_cycle_share) and 0.0 <= self.forward_cycle_share <= 1.0):
            raise ValueError(f"forward_cycle_share must be within [0, 1], got {self.forward_cycle_share}")
        if not math.isfinite(self.turn_per_cycle_rad):
            raise ValueError("turn_per_cycle_rad must be finite")
        if self.turn_form not in TURN_FORMS:
            raise ValueError(f"unknown turn reward form {self.turn_form!r}; choose from {list(TURN_FORMS)}")
        if self.forward_form is not None and self.forward_form not in FORWARD_FORMS:
            raise ValueError(f"unknown forward reward form {self.forward_form!r}; choose from {list(FORWARD_FORMS)}")

    @classmethod
    def from_presets(cls, forward: str = "daisyd-forward", turn: str = "daisyd-turn",
                     overrides: Mapping[str, Any] | None = None, turn_per_cycle_rad: float = 1.0,
                     turn_form: str = "cycle", forward_form: str | None = None,
                     tilt_limit_weight: float | None = None,
                     turn_tilt_limit_weight: float | None = None,
                     forward_cycle_share: float = FORWARD_CYCLE_SHARE) -> RewardConfig:
        """Presets by name, then overrides such as ``{"forward.w3": 0.02, "turn_right.w2": [0.1, 0.1, 10]}``
        (daisyd's frame)."""
        weights = {"forward": preset(forward), "turn_right": preset(turn)}
        for key, value in (overrides or {}).items():
            name, _, term = key.partition(".")
            if name not in weights or term not in ("w1", "w2", "w3"):
                raise ValueError(f"reward override {key!r} must be <forward|turn_right>.<w1|w2|w3>")
            if term == "w3":
                weights[name] = replace(weights[name], w3=float(value))
                continue
            v = tuple(float(x) for x in value)
            if len(v) != 3:
                raise ValueError(f"reward override {key!r} needs 3 values")
            weights[name] = replace(weights[name], **{term: (v[0], v[1], v[2])})  # type: ignore[arg-type]
        return cls(weights["forward"], weights["turn_right"], turn_per_cycle_rad, turn_form, forward_form,
                   **({} if tilt_limit_weight is None else {"tilt_limit_weight": float(tilt_limit_weight)}),
                   **({} if turn_tilt_limit_weight is None else
                      {"turn_tilt_limit_weight": float(turn_tilt_limit_weight)}),
                   forward_cycle_share=float(forward_cycle_share))

    def to_json(self) -> dict[str, Any]:
        return {"forward": {"w1": list(self.forward.w1), "w2": list(self.forward.w2), "w3": self.forward.w3},
                "turn_right": {"w1": list(self.turn_right.w1), "w2": list(self.turn_right.w2),
                               "w3": self.turn_right.w3},
                "turn_per_cycle_rad": self.turn_per_cycle_rad, "turn_form": self.turn_form,
                "forward_form": self.forward_form, "tilt_limit_rad": self.tilt_limit_rad,
                "tilt_limit_weight": self.tilt_limit_weight, "turn_tilt_limit_weight": self.turn_tilt_limit_weight,
                "forward_cycle_share": self.forward_cycle_share}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> RewardConfig:
        def weights(d: Mapping[str, Any]) -> RewardWeights:
            w1, w2 = [float(x) for x in d["w1"]], [float(x) for x in d["w2"]]
            return RewardWeights((w1[0], w1[1], w1[2]), (w2[0], w2[1], w2[2]), float(d["w3"]))

        return cls(weights(data["forward"]), weights(data["turn_right"]), float(data["turn_per_cycle_rad"]),
                   str(data.get("turn_form", "error")),  # stored before the rate form existed
                   _optional_str(data.get("forward_form", "sample")), float(data.get("tilt_limit_rad", 0.12)),
                   # stored before the tilt limit existed: off; before the turn had its own: the same
                   float(data.get("tilt_limit_weight", 0.0)), _optional_float(
                       data.get("turn_tilt_limit_weight", data.get("tilt_limit_weight", 0.0))),
                   float(data.get("forward_cycle_share", FORWARD_CYCLE_SHARE)))


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)


def _optional_str(value: Any) -> str | None:
    return None if value is None else str(value)


@dataclass(frozen=True)
class CycleStates:
    """What the rewards of one cycle need, as arrays.

    ``t`` (N+1,) s, ``phase`` (N+1,) cycles (the last is 1.0, the cycle's end), ``pose`` (N+1, 6)
    (x, y, z, roll, pitch, yaw), ``valid`` (N+1,) bool, ``qd`` (N+1, 18) rad/s: the N samples then
    the end state. ``cycle_start`` and ``episode_start`` are the poses the frames are taken from.
    """

    t: np.ndarray
    phase: np.ndarray
    pose: np.ndarray
    valid: np.ndarray
    qd: np.ndarray
    cycle_start: Pose
    episode_start: Pose

    @classmethod
    def from_states(cls, states: Sequence[RobotState], phases: Sequence[float], cycle_start: Pose,
                    episode_start: Pose) -> CycleStates:
        return cls(np.array([s.t for s in states], dtype=float), np.asarray(phases, dtype=float),
                   np.array([s.pose.as_array() for s in states]).reshape(-1, 6),
                   np.array([s.pose_valid for s in states], dtype=bool),
                   np.array([s.qd for s in states]).reshape(-1, 18), cycle_start, episode_start)


def _velocities(c: CycleStates) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample velocity (N, 3) m/s in the frame of the heading at each sample's start, and the
    durations (N,) s."""
    dt = np.diff(c.t)
    dt = np.where(dt > 0, dt, np.nan)
    d = np.diff(c.pose[:, :3], axis=0)
    yaw = c.pose[:-1, 5]
    cy, sy = np.cos(yaw), np.sin(yaw)
    v = np.stack([cy * d[:, 0] + sy * d[:, 1], -sy * d[:, 0] + cy * d[:, 1], d[:, 2]], axis=-1) / dt[:, None]
    return v, dt


def _theta(c: CycleStates, dt: np.ndarray, omega_des: np.ndarray | float) -> np.ndarray:
    """|roll|, |pitch| at each sample's end and the heading rate error |dyaw/dt - omega_des|, (N, 3)."""
    end = c.pose[1:]
    rate_error = wrap_angle(np.diff(c.pose[:, 5])) / dt - omega_des
    return np.abs(np.stack([end[:, 3], end[:, 4], rate_error], axis=-1))


def _cycle_means(c: CycleStates, dt: np.ndarray) -> tuple[np.ndarray, float]:
    """The cycle's net velocity (3,) m/s in the frame of its first sample's heading, and its net
    heading rate (rad/s), over the samples tracked."""
    ok = np.isfinite(dt) & c.valid[:-1] & c.valid[1:]
    if not ok.any():
        return np.full(3, np.nan), math.nan
    seconds = float(dt[ok].sum())
    d = c.pose[-1, :3] - c.pose[0, :3]
    yaw = c.pose[0, 5]
    cy, sy = math.cos(yaw), math.sin(yaw)
    v = np.array([cy * d[0] + sy * d[1], -sy * d[0] + cy * d[1], d[2]]) / seconds
    turned = wrap_angle(np.diff(c.pose[:, 5]))
    return v, float(turned[ok].sum()) / seconds


def forward_reward(c: CycleStates, w: RewardWeights, form: str = "sample",
                   cycle_share: float = FORWARD_CYCLE_SHARE) -> np.ndarray:
    """The move-forward reward of each of the cycle's N samples, (N,); ``cycle_share`` is the
    "mixed" form's share of the cycle's net forward speed."""
    v, dt = _velocities(c)
    theta = _theta(c, dt, 0.0)
    if form in ("cycle", "drift", "mixed"):
        net, rate = _cycle_means(c, dt)
        if form == "cycle":
            v = np.broadcast_to(net, v.shape)
        else:
            v = v.copy()
            v[:, 1] = net[1]
            if form == "mixed":
                v[:, 0] = cycle_share * net[0] + (1.0 - cycle_share) * v[:, 0]
        theta[:, 2] = abs(rate)
    r = (w.w1[0] * v[:, 0] - abs(w.w1[1]) * np.abs(v[:, 1]) - abs(w.w1[2]) * np.abs(v[:, 2])
         - theta @ np.asarray(w.w2) - w.w3 * np.abs(c.qd[1:]).sum(axis=1))
    return np.where(c.valid[:-1] & c.valid[1:], r, np.nan)


def turn_reward(c: CycleStates, w: RewardWeights, turn_per_cycle_rad: float, form: str) -> np.ndarray:
    """The turn-right reward of each of the cycle's N samples, (N,)."""
    v, dt = _velocities(c)
    period = dt / np.where(np.diff(c.phase) > 0, np.diff(c.phase), np.nan)
    theta = _theta(c, dt, -turn_per_cycle_rad / period)
    if form == "rate":
        theta[:, 2] = wrap_angle(np.diff(c.pose[:, 5])) / dt  # charged +w per rad/s: clockwise pays
    elif form == "cycle":
        # Every sample is paid the cycle's mean rate: what a sample's action does to the heading
        # shows over the cycle (a target held higher now moves the joint now and back later).
        turned = wrap_angle(np.diff(c.pose[:, 5]))
        ok = np.isfinite(turned) & np.isfinite(dt)
        theta[:, 2] = turned[ok].sum() / dt[ok].sum() if ok.any() else np.nan
    r = -np.abs(v) @ np.abs(np.asarray(w.w1)) - theta @ np.asarray(w.w2) - w.w3 * np.abs(c.qd[1:]).sum(axis=1)
    return np.where(c.valid[:-1] & c.valid[1:], r, np.nan)


def tilt_excess_of(roll: np.ndarray, pitch: np.ndarray, limit_rad: float) -> np.ndarray:
    """How far (rad) the tilt from vertical of bodies at ``roll``, ``pitch`` exceeds ``limit_rad``."""
    tilt = np.arccos(np.clip(np.cos(roll) * np.cos(pitch), -1.0, 1.0))
    return np.maximum(tilt - limit_rad, 0.0)


def tilt_excess(c: CycleStates, limit_rad: float) -> np.ndarray:
    """How far (rad) the body's tilt from vertical at each sample's end exceeds ``limit_rad``, (N,)."""
    return tilt_excess_of(c.pose[1:, 3], c.pose[1:, 4], limit_rad)


def all_rewards(c: CycleStates, config: RewardConfig) -> dict[str, np.ndarray]:
    """The reward of every primitive for each of the cycle's samples: name -> (N,)."""
    out = {"forward": forward_reward(c, config.forward, config.forward_form or UNRESOLVED_FORWARD_FORM,
                                     config.forward_cycle_share),
           "turn_right": turn_reward(c, config.turn_right, config.turn_per_cycle_rad, config.turn_form)}
    turn_weight = config.turn_tilt_limit_weight or 0.0
    if config.tilt_limit_weight or turn_weight:
        excess = tilt_excess(c, config.tilt_limit_rad)
        out["forward"] = out["forward"] - config.tilt_limit_weight * excess
        out["turn_right"] = out["turn_right"] - turn_weight * excess
    return out
