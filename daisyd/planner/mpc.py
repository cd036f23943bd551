"""Receding-horizon planning over primitive sequences by exhaustive search.

As in mbrl-lib, the optimiser knows nothing about models or goals: it hands every candidate
sequence, an int array (B, H) of primitive indices, to a scoring function that returns (B,) costs,
and keeps the cheapest. With a library of K primitives and horizon H there are K**H candidates
(the paper: 4**3 = 64), all scored in one vectorised call.

:class:`CoarsePlanner` builds the scoring function from the coarse models: it rolls every sequence
out from the current planar pose by composing the mean body-frame deltas, and scores the distance
to the goal at the end of the horizon (the paper's simulation cost), plus, optionally, the angle
between the heading and the direction to the goal there (its hardware setting, where position
sensing drifts). The first primitive of the best sequence is played, then the planner runs again.
With keep-out zones (:class:`daisyd.obstacles.KeepOut`) a sequence whose steps bring the body within
their clearance is refused, and the distances are path lengths around the zones.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from daisyd import defaults
from daisyd.library import STAND
from daisyd.obstacles import KeepOut
from daisyd.planner.coarse import CoarseModels, compose
from daisyd.types import wrap_angle

#: (B, H) int sequences of primitive indices -> (B,) costs (lower is better).
ScoreFn = Callable[[np.ndarray], np.ndarray]
#: Most sequences one exhaustive search may score: 4 primitives at horizon 8. One plan of this many
#: took 21 ms on a 2-core machine under load (``benchmarks/planner/plan_time.py``); a horizon whose
#: search would exceed it is refused when the goal is given, not found out while walking.
MAX_PLAN_SEQUENCES = 4 ** 8


def check_search_size(n_actions: int, horizon: int) -> None:
    """Raise ValueError when ``n_actions ** horizon`` sequences exceed :data:`MAX_PLAN_SEQUENCES`."""
    if n_actions < 1 or horizon < 1:
        raise ValueError(f"need n_actions >= 1 and horizon >= 1, got {n_actions}, {horizon}")
    if n_actions ** horizon > MAX_PLAN_SEQUENCES:
        largest = max_affordable_horizon(n_actions)
        raise ValueError(f"horizon {horizon} over {n_actions} primitives is {n_actions ** horizon:,} sequences, more "
                         f"than the {MAX_PLAN_SEQUENCES:,} one plan may search: use a horizon of at most {largest}")


def max_affordable_horizon(n_actions: int) -> int:
    """The longest horizon whose exhaustive search fits :data:`MAX_PLAN_SEQUENCES` (at least 1)."""
    h = 1
    while n_actions > 1 and n_actions ** (h + 1) <= MAX_PLAN_SEQUENCES:
        h += 1
    return h


def all_sequences(n_actions: int, horizon: int) -> np.ndarray:
    """Every sequence of ``horizon`` actions out of ``n_actions``: int array (n_actions**horizon, horizon),
    in lexicographic order (the first action varies slowest)."""
    check_search_size(n_actions, horizon)
    return np.array(list(itertools.product(range(n_actions), repeat=horizon)), dtype=np.int64).reshape(-1, horizon)


class ExhaustiveSearch:
    """Scores all ``n_actions ** horizon`` sequences and returns the cheapest.

    Ties go to the sequence first in lexicographic order, i.e. to the primitives listed first.
    """

    def __init__(self, n_actions: int, horizon: int):
        self.n_actions = n_actions
        self.horizon = horizon
        self.sequences = all_sequences(n_actions, horizon)
        self.sequences.setflags(write=False)

    def optimize(self, score: ScoreFn) -> tuple[np.ndarray, float]:
        """The best sequence (H,) and its cost."""
        costs = np.asarray(score(self.sequences), dtype=float)
        if costs.shape != (len(self.sequences),):
            raise ValueError(f"score function returned shape {costs.shape}, expected ({len(self.sequences)},)")
        costs = np.where(np.isfinite(costs), costs, np.inf)
        best = int(np.argmin(costs))
        return self.sequences[best].copy(), float(costs[best])


def _step_deltas(models: CoarseModels, prev: np.ndarray | None, actions: np.ndarray, context: bool) -> np.ndarray:
    """Deltas (N, 3) of ``actions`` (N,) after ``prev`` (N,) (None: unknown -> overall means)."""
    if not context or prev is None or models.after_mean is None:
        return models.mean[actions]
    return models.after_mean[prev, actions]


def rollout(models: CoarseModels, start: np.ndarray, sequences: np.ndarray, prev: int | None = None,
            context: bool = False) -> np.ndarray:
    """Planar poses along each sequence: start (3,) (x, y, yaw), sequences (B, H) -> (B, H + 1, 3).

    With ``context`` (and the models' ``after_mean`` tables) each step uses the delta of its primitive
    after the one before it; the first step's "before" is ``prev``, the primitive just played."""
    b, h = sequences.shape
    out = np.empty((b, h + 1, 3))
    out[:, 0] = start
    last = None if prev is None else np.full(b, prev)
    for k in range(h):
        out[:, k + 1] = compose(out[:, k], _step_deltas(models, last, sequences[:, k], context))
        last = sequences[:, k]
    return out


def rollout_all(models: CoarseModels, start: np.ndarray, horizon: int, goal: np.ndarray | None = None,
                prev: int | None = None, context: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """End poses of every sequence, (K**H, 3), in :func:`all_sequences` order, sharing common prefixes:
    level k holds the K**k poses after k primitives, so the work is K**H * K / (K - 1) compositions
    instead of H * K**H. Also returns, per sequence (K**H,), the sum of the distances (m) to ``goal``
    of its poses after 1..H primitives (zeros without a goal). ``prev``/``context`` as :func:`rollout`."""
    to_go = None if goal is None else (lambda xy: np.hypot(xy[:, 0] - goal[0], xy[:, 1] - goal[1]))
    end, summed, _ = rollout_tree(models, start, horizon, to_go, prev, context)
    return end, summed


#: Points (N, 2) -> (N,): a cost-to-go (m) to the goal, or whether segments (N, 2), (N, 2) keep clear.
ToGoFn = Callable[[np.ndarray], np.ndarray]
ClearFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def rollout_tree(models: CoarseModels, start: np.ndarray, horizon: int, to_go: ToGoFn | None = None,
                 prev: int | None = None, context: bool = False,
                 clear: ClearFn | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`rollout_all` with any cost-to-go: end poses (K**H, 3), the sum of ``to_go`` over each
    sequence's poses after 1..H primitives (K**H,) (zeros without it), and whether every step of the
    sequence, the straight segment from one predicted pose to the next, is ``clear`` (K**H,) bool (all
    True without it). A step is checked once for all the sequences that share it."""
    k = len(models.names)
    level = np.asarray(start, dtype=float).reshape(1, 3)
    summed = np.zeros(1)
    ok = np.ones(1, dtype=bool)
    last = None if prev is None else np.array([prev])
    for _ in range(horizon):
        # Child i * K + a is parent i followed by primitive a: the first primitive varies slowest.
        actions = np.tile(np.arange(k), len(level))
        parents = None if last is None else np.repeat(last, k)
        before = np.repeat(level, k, axis=0)
        level = compose(before, _step_deltas(models, parents, actions, context))
        last = actions
        summed = np.repeat(summed, k)
        ok = np.repeat(ok, k)
        if clear is not None:
            ok = ok & clear(before[:, :2], level[:, :2])
        if to_go is not None:
            summed = summed + to_go(level[:, :2])
    return level, summed, ok


def goal_cost(end_poses: np.ndarray, goal: np.ndarray, orientation_weight: float = 0.0,
              to_go: np.ndarray | None = None) -> np.ndarray:
    """Cost of reaching ``end_poses`` (B, 3): distance (m) to ``goal`` (2,) (or ``to_go`` (B,), a
    cost-to-go such as the path length around keep-out zones), plus ``orientation_weight`` (m per rad)
    times the angle between the heading and the bearing of the goal (the hardware cost)."""
    to_goal = goal[None, :] - end_poses[:, :2]
    cost = np.hypot(to_goal[:, 0], to_goal[:, 1]) if to_go is None else np.asarray(to_go, dtype=float)
    if orientation_weight:
        bearing = np.arctan2(to_goal[:, 1], to_goal[:, 0])
        cost = cost + orientation_weight * np.abs(wrap_angle(bearing - end_poses[:, 2]))
    return cost


@dataclass(frozen=True)
class Plan:
    """One planning decision: the chosen sequence (names), its predicted planar poses (H + 1, 3) from
    the current pose, and its cost (m, plus the orientation term when it is on)."""

    sequence: tuple[str, ...]
    predicted: np.ndarray
    cost: float

    @property
    def first(self) -> str:
        return self.sequence[0]


#: Default weight of the running term of the cost (see :class:`CoarsePlanner`).
DEFAULT_PROGRESS_WEIGHT = 0.1
#: Default cost (m) of a plan whose first primitive turns the other way from the one just played
#: (see :class:`CoarsePlanner`).
DEFAULT_SWITCH_COST_M = 0.1
#: A primitive whose coarse model turns more than this (rad per cycle) counts as a turn for the switch cost.
TURN_RAD = 0.1


class CoarsePlanner:
    """MPC over the coarse models: exhaustive search at horizon ``horizon`` (the paper: 3).

    Cost of a sequence: the distance to the goal at the end of the horizon (the paper's), plus
    ``orientation_weight`` times the heading error there (its hardware setting), plus
    ``progress_weight`` times the mean distance after each of the H primitives. The last term is
    small and only breaks near-ties: with the end distance alone, "stand, stand, forward" scores as
    well as "forward, stand, stand" (better, if the fitted stand drifts the right way), and a
    receding-horizon planner that puts progress off to the end of its horizon puts it off for ever.
    ``progress_weight=0`` is the paper's cost exactly.

    ``switch_cost_m``: added to every sequence whose first primitive turns the other way from the one
    just played (``plan``'s ``prev``; primitives whose models turn more than :data:`TURN_RAD` per
    cycle). For a goal straight behind, turning left and turning right cost about the same, and with
    tracker noise the best of the two flips from one decision to the next: each cycle's turn undoes
    the last one's and the robot stays where it is. The cost commits to a turning direction until the
    other is clearly better; going from a turn to walking is free. (Charging every change of primitive
    instead kept a library whose turns also move the body 0.1 m per cycle circling.)

    ``context``: predict each primitive's cycle from the models' tables of deltas after each previous
    primitive (``CoarseModels.after_mean``), starting from the primitive just played (``plan``'s
    ``prev``), for primitives whose cycles depend on what came before; off, the paper's one delta per
    primitive.

    ``obstacles``: keep-out zones (:class:`daisyd.obstacles.KeepOut`). A sequence any of whose
    steps (the straight segment between consecutive predicted poses) brings the body centre within the
    clearance of a zone costs infinity, and the distances in the cost are the path length to the goal
    around the zones (:meth:`~daisyd.obstacles.KeepOut.cost_to_go`) instead of the straight one,
    so that a goal behind an obstacle draws the robot round it rather than against its face. From a
    start already within the clearance of a zone (tracker noise) plans may move away from that zone,
    never closer. When every sequence is refused the plan is to stand still (cost infinity).
    """

    def __init__(self, models: CoarseModels, horizon: int = defaults.PLANNER_HORIZON,
                 orientation_weight: float = 0.0, progress_weight: float = DEFAULT_PROGRESS_WEIGHT,
                 context: bool = False, switch_cost_m: float = 0.0, obstacles: KeepOut | None = None):
        for label, w in (("orientation", orientation_weight), ("progress", progress_weight),
                         ("switch", switch_cost_m)):
            if not math.isfinite(w) or w < 0:
                raise ValueError(f"{label} weight must be finite and >= 0, got {w}")
        self.models = models
        self.horizon = horizon
        self.orientation_weight = orientation_weight
        self.progress_weight = progress_weight
        self.switch_cost_m = switch_cost_m
        yaw = models.mean[:, 2]
        self._turn_sign = np.where(np.abs(yaw) > TURN_RAD, np.sign(yaw), 0.0)
        if context and models.after_mean is None:
            raise ValueError("context planning needs coarse models fitted with their after-primitive tables")
        self.context = context
        self.obstacles = obstacles if obstacles else None
        self.search = ExhaustiveSearch(len(models.names), horizon)

    def with_models(self, models: CoarseModels) -> CoarsePlanner:
        """The same planner over other models of the same primitives (adapted ones), sharing the search."""
        if models.names != self.models.names:
            raise ValueError(f"models of {models.names} cannot replace models of {self.models.names}")
        if self.context and models.after_mean is None:
            raise ValueError("context planning needs coarse models fitted with their after-primitive tables")
        out = copy.copy(self)
        out.models = models
        yaw = models.mean[:, 2]
        out._turn_sign = np.where(np.abs(yaw) > TURN_RAD, np.sign(yaw), 0.0)
        return out

    def to_go(self, points: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The distance (m) the cost measures from ``points`` (N, 2) to ``goal``: straight, or around the
        keep-out zones when there are any (inf where no path keeps clear of them), (N,)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        if self.obstacles is None:
            return np.asarray(np.hypot(pts[:, 0] - goal[0], pts[:, 1] - goal[1]))
        return self.obstacles.cost_to_go(pts, goal)

    def score_fn(self, start: np.ndarray, goal: np.ndarray, prev: int | None = None) -> ScoreFn:
        keep = self.obstacles
        clear: ClearFn | None = None
        allowed: tuple[np.ndarray, np.ndarray] | None = None
        if keep is not None:
            allowed = keep.allowed_clearance(start)
            clear = lambda a, b: keep.segments_clear(a, b, allowed)  # noqa: E731

        def to_go(xy: np.ndarray) -> np.ndarray:
            return self.to_go(xy, goal)

        def score(sequences: np.ndarray) -> np.ndarray:
            if sequences is self.search.sequences:  # the full enumeration: roll out as a prefix tree
                end, summed, ok = rollout_tree(self.models, start, self.horizon, to_go, prev, self.context, clear)
            else:
                poses = rollout(self.models, start, sequences, prev, self.context)
                end = poses[:, -1]
                summed = np.sum([to_go(poses[:, k, :2]) for k in range(1, poses.shape[1])], axis=0)
                ok = np.ones(len(sequences), dtype=bool) if keep is None else keep.path_clear(poses, allowed)
            cost = goal_cost(end, goal, self.orientation_weight, None if keep is None else to_go(end[:, :2]))
            if self.progress_weight:
                cost = cost + self.progress_weight * summed / self.horizon
            if self.switch_cost_m and prev is not None and self._turn_sign[prev]:
                cost = cost + self.switch_cost_m * (self._turn_sign[sequences[:, 0]] == -self._turn_sign[prev])
            return np.where(ok, cost, np.inf)
        return score

    def plan(self, start: np.ndarray, goal: np.ndarray, prev: str | None = None) -> Plan:
        """Plan from planar pose ``start`` (x, y, yaw) towards ``goal`` (x, y); ``prev``: the primitive
        just played (used with ``context``; None or an unknown name: no context for the first step)."""
        start = np.asarray(start, dtype=float).reshape(3)
        goal = np.asarray(goal, dtype=float).reshape(2)
        if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
            raise ValueError("planner start pose and goal must be finite")
        last = self.models.names.index(prev) if prev in self.models.names else None
        seq, cost = self.search.optimize(self.score_fn(start, goal, last))
        if not math.isfinite(cost) and STAND in self.models.names:
            seq = np.full(self.horizon, self.models.names.index(STAND))  # nothing keeps clear: stand still
        predicted = rollout(self.models, start, seq[None, :], last, self.context)[0]
        return Plan(tuple(self.models.names[i] for i in seq), predicted, cost)
