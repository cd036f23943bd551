"""Online adaptation of the coarse models: every cycle walked updates its primitive's model.

The fitted models (:mod:`daisyd.planner.coarse`) hold for the floor they were fitted on. On another
floor (lower friction, a slope) a primitive's cycle moves the body differently, and the planner,
which only sees the models, keeps choosing by what the primitives did on the old floor.
:class:`ModelAdapter` follows the floor the robot is on: each tracked whole cycle of a primitive
updates that primitive's model.

The estimator, per primitive, is recursive least squares of its mean delta ``m`` (dx m, dy m,
dyaw rad) with exponential forgetting (factor ``forgetting``, lambda below): the weighted mean of
the cycles seen, each weighted by lambda per cycle after it, started from the fitted model.

* prior: the fitted mean ``m0`` counts for ``W = n0`` cycles, ``n0 = min(fitted cycles,
  prior_cycles)``: what the fit is worth on the floor now walked on; the spread ``s2`` (per
  component) starts at the fitted variance.
* each cycle's delta ``d``: the weight ``W <- lambda W + 1`` and the gain ``K = 1 / W``; the
  innovation ``e = d - m`` (yaw wrapped); ``m <- m + K e``; the spread
  ``s2 <- (1 - K) (s2 + K e**2)`` (West's update of a weighted variance), never below ``min_std``.
* the standard error of the mean: ``sqrt(s2 * W2) / W`` with ``W2 <- lambda**2 W2 + 1`` (the sum of
  the squared weights; ``W2 = n0`` at the start).

``1 / W`` is RLS's covariance in units of the noise variance. In the steady state ``W = 1 / (1 -
lambda)`` and ``K = 1 - lambda``: the mean is an exponentially weighted average of the recent cycles
over an effective window of ``1 / (1 - lambda)`` cycles (5 at the default 0.8). The first cycle on a
new floor already moves the mean by ``1 / (lambda n0 + 1)`` of the way (29 % with ``n0 = 3``).

:meth:`ModelAdapter.models` gives :class:`~daisyd.planner.coarse.CoarseModels` with the adapted
means and spreads (the context tables shifted by each primitive's drift, ``mean - m0``), for the
planner and for saving as a new library version; :meth:`ModelAdapter.summary` the drift for the API.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from daisyd.control import CycleRecord
from daisyd.planner.coarse import CoarseModels
from daisyd.types import body_frame_delta, wrap_angle


@dataclass(frozen=True)
class AdaptConfig:
    """How fast the models follow the cycles walked.

    ``forgetting``: lambda, the weight an observation keeps per cycle after it (0 < lambda <= 1; 1:
    nothing forgotten, a running mean of the fit and every cycle since). ``prior_cycles``: the most
    cycles the fitted model counts for at the start. ``min_std``: the least spread kept per component
    (m, m, rad), so that a run of identical cycles never makes the filter certain."""

    forgetting: float = 0.8
    prior_cycles: float = 3.0
    min_std: tuple[float, float, float] = (0.005, 0.005, 0.005)

    def __post_init__(self) -> None:
        if not math.isfinite(self.forgetting) or not 0 < self.forgetting <= 1:
            raise ValueError(f"forgetting must be in (0, 1], got {self.forgetting}")
        if not math.isfinite(self.prior_cycles) or self.prior_cycles <= 0:
            raise ValueError(f"prior_cycles must be > 0, got {self.prior_cycles}")
        if len(self.min_std) != 3 or not all(math.isfinite(s) and s > 0 for s in self.min_std):
            raise ValueError(f"min_std must be three numbers > 0, got {self.min_std}")

    @property
    def window_cycles(self) -> float:
        """The effective window (cycles) of the steady state: 1 / (1 - lambda), inf without forgetting."""
        return math.inf if self.forgetting == 1 else 1.0 / (1.0 - self.forgetting)


@dataclass(frozen=True)
class Innovation:
    """One cycle's update: the primitive, the delta seen (3,), the model's mean before (3,), the error
    ``seen - before`` (3,, yaw wrapped), and the mean after (3,)."""

    name: str
    seen: np.ndarray
    before: np.ndarray
    error: np.ndarray
    after: np.ndarray

    @property
    def position_error_m(self) -> float:
        """How far (m) the cycle ended from where the model before it predicted, in the body frame."""
        return float(math.hypot(self.error[0], self.error[1]))


class ModelAdapter:
    """The coarse models of ``base`` updated by every cycle seen (see the module docstring).

    Not thread-safe: one caller (the goal runner, under its lock)."""

    def __init__(self, base: CoarseModels, config: AdaptConfig | None = None):
        self.config = config or AdaptConfig()
        self.base = base
        k = len(base.names)
        floor = np.asarray(self.config.min_std, dtype=float)[None, :]
        self.mean = np.array(base.mean, dtype=float)
        self.s2 = np.maximum(np.asarray(base.std, dtype=float), floor) ** 2
        n0 = np.minimum(np.maximum(np.asarray(base.counts, dtype=float), 1.0), self.config.prior_cycles)
        #: Per primitive (K,): the sum of the weights of the prior and the cycles seen, and of their squares.
        self.weight = n0.copy()
        self.weight_sq = n0.copy()
        #: Cycles seen per primitive since the start.
        self.updates = np.zeros(k, dtype=int)
        self._version = 0
        self._models: CoarseModels | None = base

    @property
    def names(self) -> tuple[str, ...]:
        return self.base.names

    @property
    def total_updates(self) -> int:
        return int(self.updates.sum())

    def update(self, name: str, delta: np.ndarray) -> Innovation:
        """Update ``name``'s model with the body-frame delta (3,) of one whole cycle of it."""
        i = self.base.index(name)
        d = np.asarray(delta, dtype=float).reshape(3)
        if not np.all(np.isfinite(d)):
            raise ValueError(f"cycle delta must be finite, got {d}")
        lam = self.config.forgetting
        before = self.mean[i].copy()
        error = d - before
        error[2] = float(wrap_angle(error[2]))
        self.weight[i] = lam * self.weight[i] + 1.0
        self.weight_sq[i] = lam * lam * self.weight_sq[i] + 1.0
        gain = 1.0 / self.weight[i]
        self.mean[i] = before + gain * error
        self.mean[i, 2] = float(wrap_angle(self.mean[i, 2]))
        floor = np.asarray(self.config.min_std, dtype=float) ** 2
        self.s2[i] = np.maximum((1.0 - gain) * (self.s2[i] + gain * error ** 2), floor)
        self.updates[i] += 1
        self._models = None
        return Innovation(name, d, before, error, self.mean[i].copy())

    def update_record(self, record: CycleRecord) -> Innovation | None:
        """Update from a finished cycle record: only a whole cycle, tracked at both ends, of a modelled
        primitive played at the models' period counts (None otherwise)."""
        if not (record.complete and record.tracked) or record.name not in self.base.names:
            return None
        if not math.isclose(record.period_s, self.base.period_s, rel_tol=1e-6):
            return None
        d = body_frame_delta(record.start_pose, record.end_pose)
        if not np.all(np.isfinite(d)):
            return None
        return self.update(record.name, d)

    @property
    def drift(self) -> np.ndarray:
        """Adapted mean minus the fitted one, (K, 3) (yaw wrapped)."""
        out = self.mean - self.base.mean
        out[:, 2] = wrap_angle(out[:, 2])
        return out

    @property
    def mean_std_error(self) -> np.ndarray:
        """The standard error of each adapted mean, (K, 3): sqrt(s2 * W2) / W."""
        return np.sqrt(self.s2 * self.weight_sq[:, None]) / self.weight[:, None]

    def models(self, info: Mapping[str, Any] | None = None) -> CoarseModels:
        """The adapted models (the same object until the next update, unless ``info`` is given)."""
        if self._models is not None and info is None:
            return self._models
        b = self.base
        after = None
        if b.after_mean is not None:
            after = np.array(b.after_mean, dtype=float) + self.drift[None, :, :]
            after[..., 2] = wrap_angle(after[..., 2])
        meta = dict(b.info)
        meta["adapted"] = {"cycles": {n: int(c) for n, c in zip(b.names, self.updates, strict=True)},
                           "forgetting": self.config.forgetting, "prior_cycles": self.config.prior_cycles,
                           "fitted_mean": {n: [float(v) for v in b.mean[i]] for i, n in enumerate(b.names)},
                           **dict(info or {})}
        models = CoarseModels(b.names, self.mean.copy(), np.sqrt(self.s2), np.asarray(b.counts) + self.updates,
                              b.period_s, meta, after, b.after_counts, b.fitted_on)
        if info is None:
            self._models = models
        return models

    def summary(self) -> dict[str, Any]:
        """Per primitive: cycles seen, the fitted and adapted mean, the drift, the spread and the
        standard error of the mean (lists of (dx m, dy m, dyaw rad)), for the API and ``--json``."""
        drift = self.drift
        se = self.mean_std_error
        return {"updates": self.total_updates, "forgetting": self.config.forgetting,
                "models": {n: {"cycles": int(self.updates[i]), "fitted": _r(self.base.mean[i]), "mean": _r(self.mean[i]),
                               "drift": _r(drift[i]), "std": _r(np.sqrt(self.s2[i])), "mean_std_error": _r(se[i])}
                           for i, n in enumerate(self.names)}}


def _r(values: np.ndarray) -> list[float]:
    return [round(float(v), 4) for v in values]
