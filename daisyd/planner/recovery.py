"""Recovery from a dead joint: go on walking on five legs.

Once :class:`daisyd.planner.damage.DeadJointDetector` has found a dead joint, :func:`recover` makes a
library that carries the damaged robot, in the simulator (a :class:`~daisyd.sim.backend.PyBulletBackend`
with that :class:`~daisyd.sim.damage.DeadJoint`), counting every sample the robot spends on it:

1. *re-fit*: every primitive of the library is played in a run of its own from a stand (the simulator
   put back between runs): ``settle_cycles`` cycles that are not fitted, then ``fit_cycles`` that are
   (:func:`fit_on_damaged`). The coarse models are the damaged robot's steady state: played from a
   stand, the shipped forward gait with a limp front shoulder walks 0.32 m in its first cycle and
   0.03-0.05 m in each after, so a fit of two cycles from a stand (what this did before) said 0.23.
   The settling cycles are played and counted like the others.
2. *assess*: a primitive still carries the robot when its damaged model keeps ``carry_fraction`` of
   what the healthy one did (forward: the metres forward per cycle, with at most ``max_forward_turn_rad``
   of turn per cycle; turn right: the clockwise turn per cycle) and its healthy joints stay within
   :data:`~daisyd.learning.validation.SPEED_RATIO_LIMIT` times their rating at every tick of its re-fit
   run (the settling cycle from a stand included): the validation's margin under the hardware's
   overspeed trip, on one tick's speed. The trip itself needs a speed held for 3 readings at 200 Hz
   (:class:`daisyd.safety.OverspeedWatch`), and a foot's strike back-drives a joint past its speed for a
   tick or two without tripping it; but a gait that strikes that hard in its run trips when it follows
   another primitive in a walk (the limp shoulder's turn left: 2.97 times its rating at one tick, held
   1.07, tripping in walks right after a turn right), so the margin is kept on the tick. The healthy models are the library's own.
   The dead joint's own speed is left out of every speed figure of recovery (the fits', the
   validations', the training's charge): the body swings a limp joint, nothing commands it. With a limp
   front shoulder the shipped turn right held the back left shoulder at 3.2 times its rating (5.2 at
   one tick): carried by its motion, it would stop the robot in its first turn.
3. *tuck* (``tuck``, off by default; forward, sinusoid): the leg with the dead joint is a weight that
   drags or folds under the body. A second start, the library's forward with that leg held still and
   its healthy joints holding the foot up (:func:`tucked`, :data:`TUCK_OF_KIND`), is played as a re-fit
   run of its own, validated from it as the start is and ranked against it as the iterations are (step
   5); training starts from whichever ranks higher, and a tucked start kept is fitted from that run.
   With a limp front shoulder the shipped forward walked 0.12 m and turned 0.11 rad per cycle; tucked,
   0.18 m and 0.05 rad (a limp back elbow or middle base: less, 0.18 against 0.24 and 0.28 against 0.29
   m). Every seed's validation (0-2) took the tucked start, yet the five goals took more cycles with it
   (median 27 against 24, all reached either way; benchmarks/adaptation/README.md): off.
   The turns get the same (``tuck_turns``, on): a re-trained sinusoid turn right, and a turn left that
   does not carry while it is turn right's mirror. Turn left's tucked start is turn right's mirror image
   tucked (:func:`tuck_candidate`), judged through the mirror as a turn right; when it ranks higher it
   replaces the mirror as a sinusoid of its own, and turn right's re-training no longer moves it.
   With a limp front shoulder the shipped turns drove a healthy shoulder at 5.2 (right) and 2.4 (left)
   times its rating at one tick; tucked, 1.9 and 1.4, turning 0.68 and 0.86 rad per cycle.
4. *re-train* each learned primitive that does not carry (forward; turn right, whose mirror turn left
   follows it while it is the mirror; a weak turn left alone re-trains nothing), starting from the library's current one
   (:class:`daisyd.learning.warmstart.WarmStartSession`, the KL-constrained SAC of
   :mod:`daisyd.learning.train` as it is, without a gait symmetry: one dead leg makes the robot
   asymmetric), for as many iterations as the sample budget leaves. One whose joints went past the
   speed limit comes first, then forward; each is taken in that order while the budget still gives
   every one taken an iteration, and one it cannot is not re-trained (the planner turns either way
   with the turn it has). The run's speed multiplier
   starts where the start's own validation puts it (:meth:`~daisyd.learning.train.Constraint.multiplier`
   of that validation, as the run's floor), so the charge on a striking joint acts from the first
   sample. The turn's run also learns from the forward run's samples (relabelled), as the pipeline's
   does.
5. *keep* (:func:`choose_against_start`): every iteration is validated by the run itself
   (:mod:`daisyd.learning.validation`); the start is validated the same way from its own re-fit run
   (its first ``validation_warmup_cycles`` cycles unmeasured, the next ``validation_cycles``
   measured). The iterations are ranked by whether they still do the primitive's job
   (:func:`does_its_job`: the assessment's ``carry_fraction`` of the healthy cycle, the same way round),
   then within the limits, then by :func:`recovery_score` (a damaged body is not held to the healthy
   one's speed), and the best one is kept only if it ranks above the start. So a start that is already
   outside the tilt limit (the limp shoulder's forward pitches the body 0.22 rad) is replaced by a
   re-trained gait that is less bad, a start that turns is not replaced by an iteration that keeps the
   margins standing nearly still, and the result says whether the one kept is within the limits. The
   tucked starts are ranked against the library's own the same way.
6. *re-fit* the primitives whose re-trained iteration was kept, as in step 1.
7. *leave out* of planning every primitive of the recovered library that still drives a healthy joint
   past the hardware's overspeed trip in its re-fit run (:attr:`RecoveryResult.past_trip`, saved
   in the library's provenance; :func:`~daisyd.planner.coarse.unsafe_primitives`): on the robot the
   safety layer would stop it. The planner plans with the others (a turn one way only turns the other
   way in three quarters of a circle).

The recovered library (primitives, the damaged robot's coarse models, provenance with the samples)
is saved as a new version of ``out_dir``. :attr:`RecoveryResult.samples` counts every sample played
on the damaged robot: the fits with their settling cycles, the tucked start's run, the training cycles
and their validation cycles. The plan is checked against ``max_samples`` before anything is played.

A caller on another thread (the daemon's recovery job) can ask for a stop (``stop``): it is heard at
every tick of a fit and after every training cycle or update, and :func:`recover` then raises
:class:`RecoveryStopped` without saving a recovered version.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from daisyd import defaults, robot
from daisyd.control import ControlLoop, CycleRecord, CycleRequest
from daisyd.learning.evaluate import EvalResult
from daisyd.learning.validation import (
    SPEED_RATIO_LIMIT,
    TILT_COST_PER_RAD,
    TILT_LIMIT_RAD,
    figures_of,
    validation_figures,
    validation_score,
    within_limits,
)
from daisyd.library import FORWARD, TURN_LEFT, TURN_RIGHT, PrimitiveLibrary, fingerprint
from daisyd.planner.coarse import (
    FIT_TAG,
    RECOVERY_PROVENANCE,
    SECTION,
    CoarseModels,
    check_fitted_on,
    fit_records,
    planning_period_of,
    save_models,
)
from daisyd.primitives import MirroredPrimitive, SinusoidPrimitive
from daisyd.safety import OVERSPEED_FACTOR, OVERSPEED_PERSIST_S
from daisyd.sim.damage import DeadJoint

if TYPE_CHECKING:
    from daisyd.learning.train import Progress

#: The library's learned primitives that recovery can re-train, and the training run's name for each,
#: in the order the budget is given to them.
TRAINABLE = {FORWARD: "forward", TURN_RIGHT: "turn"}


@dataclass(frozen=True)
class RecoveryConfig:
    """How :func:`recover` spends its samples.

    ``max_samples``: the most samples recovery may play on the damaged robot (fits with their settling
    cycles, training and validation together). ``settle_cycles``: cycles each primitive plays from a
    stand before its fitted ones, not fitted (the transient). ``fit_cycles``: fitted cycles of each
    primitive in a re-fit. ``max_iterations``: the most training iterations per re-trained primitive
    (fewer when the budget leaves fewer). ``cycles_per_iteration``: training cycles per iteration (the
    paper's 10). ``validation_cycles`` / ``validation_warmup_cycles``: each iteration's validation, and
    the start's from its re-fit run (so ``settle_cycles + fit_cycles`` must cover them).
    ``carry_fraction`` and ``max_forward_turn_rad``: the assessment (module docstring). ``seed``:
    simulator and training seed. ``friction``: the floor's. ``tuck``: a re-trained sinusoid forward also
    has the tucked start (step 3 of the module docstring), played as a re-fit run (off: measured slower).
    ``tuck_turns``: the same for a re-trained sinusoid turn right, and for a turn left (turn right's
    mirror) that does not carry.
    """

    max_samples: int = 5000
    fit_cycles: int = 3
    settle_cycles: int = 1
    max_iterations: int = 3
    cycles_per_iteration: int = defaults.CYCLES_PER_ITERATION
    validation_cycles: int = 2
    validation_warmup_cycles: int = 1
    carry_fraction: float = 0.6
    max_forward_turn_rad: float = 0.15
    seed: int = 0
    friction: float = 0.85
    tuck: bool = False
    tuck_turns: bool = True

    def __post_init__(self) -> None:
        for name in ("max_samples", "fit_cycles", "max_iterations", "cycles_per_iteration"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.settle_cycles < 0:
            raise ValueError(f"settle_cycles must be >= 0, got {self.settle_cycles}")
        if self.validation_cycles < 1 or self.validation_warmup_cycles < 0:
            raise ValueError("recovery validates every iteration: validation_cycles >= 1, warm-up >= 0")
        if self.run_cycles < self.validation_warmup_cycles + self.validation_cycles:
            raise ValueError(f"the start is validated from its re-fit run: settle_cycles + fit_cycles "
                             f"({self.run_cycles}) must be at least validation_warmup_cycles + validation_cycles "
                             f"({self.validation_warmup_cycles + self.validation_cycles})")
        if not 0 < self.carry_fraction <= 1:
            raise ValueError(f"carry_fraction must be in (0, 1], got {self.carry_fraction}")
        if not (math.isfinite(self.max_forward_turn_rad) and self.max_forward_turn_rad > 0):
            raise ValueError(f"max_forward_turn_rad must be > 0, got {self.max_forward_turn_rad}")
        if not (math.isfinite(self.friction) and self.friction > 0):
            raise ValueError(f"friction must be > 0, got {self.friction}")

    @property
    def run_cycles(self) -> int:
        """Cycles of one primitive's run in a re-fit: the settling ones and the fitted ones."""
        return self.settle_cycles + self.fit_cycles

    def fit_samples(self, primitives: int) -> int:
        """Samples of a re-fit of ``primitives`` primitives, settling cycles included."""
        return self.run_cycles * primitives * defaults.SAMPLES_PER_CYCLE

    @property
    def samples_per_iteration(self) -> int:
        """Samples of one training iteration with its validation."""
        return (self.cycles_per_iteration + self.validation_cycles + self.validation_warmup_cycles) \
            * defaults.SAMPLES_PER_CYCLE


class RecoveryStopped(Exception):
    """:func:`recover` was asked to stop (its ``stop`` returned true) before it finished."""


@dataclass
class RecoveryResult:
    """What :func:`recover` did. ``samples``: all of them; ``samples_by_step``: per step (fit,
    train:forward, train:turn, refit). ``carried``: per primitive, whether the damaged robot's first
    fit still carried it; ``healthy`` / ``damaged`` / ``recovered``: mean (dx m, dy m, dyaw rad) per
    cycle of each primitive on the healthy robot, on the damaged one before and after re-training.
    ``retrained``: the primitives re-trained; ``kept``: per re-trained primitive "retrained", "start"
    (the library's own) or "tucked" (:func:`tucked`, the start training began from), and for a turn left
    played tucked or kept apart from turn right's re-training, "tucked" or "start".
    ``training``: per re-trained primitive (and turn left played tucked), the start's validation, every
    iteration's, which was kept and why. ``library`` and ``models``: the recovered library with its
    coarse models, saved as ``version`` of ``out_dir``. ``joint_speeds``: per primitive of the recovered
    library, from the run its coarse model came from (settling cycles included), :func:`joint_speeds`:
    its fastest healthy joint at any tick (``fastest_healthy``, ``ratio``, ``within_limit``), the dead
    joint's own (``dead_joint_ratio``), and the healthy joint that held the highest speed through the
    hardware's overspeed trip's duration (``held_joint``, ``held_ratio``; ``past_trip``: past
    :data:`~daisyd.safety.OVERSPEED_FACTOR` times its rating). The simulator stops for nothing; on the
    robot the safety layer would stop a primitive past the trip: one past the margin is re-trained where
    the budget allows (step 4 of the module docstring), and one still past the trip is left out of
    planning (step 7)."""

    dead_joint: DeadJoint
    library: PrimitiveLibrary
    models: CoarseModels
    out_dir: str
    version: int
    samples: int
    samples_by_step: dict[str, int]
    carried: dict[str, bool]
    healthy: dict[str, list[float]]
    damaged: dict[str, list[float]]
    recovered: dict[str, list[float]]
    retrained: list[str] = field(default_factory=list)
    kept: dict[str, str] = field(default_factory=dict)
    training: dict[str, dict[str, Any]] = field(default_factory=dict)
    joint_speeds: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def past_trip(self) -> list[str]:
        """The recovered library's primitives that drive a healthy joint past the overspeed trip."""
        return [n for n, v in self.joint_speeds.items() if v["past_trip"]]

    def overspeed_message(self) -> str:
        """What :attr:`past_trip` means for the robot, in a sentence ("" when no primitive is past the trip)."""
        if not self.past_trip:
            return ""
        drives = ", ".join(f"{n} holds {self.joint_speeds[n]['held_joint']} at {self.joint_speeds[n]['held_ratio']:.2f}"
                           for n in self.past_trip)
        return (f"on the damaged robot {drives} times its rating for {OVERSPEED_PERSIST_S * 1000:g} ms, past the "
                f"hardware's overspeed trip ({OVERSPEED_FACTOR:g}): the robot's safety layer would stop it, and the "
                f"planner leaves {'it' if len(self.past_trip) == 1 else 'them'} out")

    def summary(self) -> dict[str, Any]:
        return {"dead_joint": self.dead_joint.to_text(), "samples": self.samples,
                "samples_by_step": dict(self.samples_by_step), "carried": dict(self.carried),
                "retrained": list(self.retrained), "kept": dict(self.kept), "healthy": self.healthy,
                "damaged": self.damaged, "recovered": self.recovered, "training": self.training,
                "joint_speeds": self.joint_speeds, "past_trip": self.past_trip, "version": self.version}


def joint_speeds(peak: np.ndarray, dead: DeadJoint, held: np.ndarray | None = None) -> dict[str, Any]:
    """:attr:`RecoveryResult.joint_speeds`' entry of one primitive from its joints' ``peak`` speed ratios
    at any tick and the ratios they ``held`` through the overspeed trip's duration
    (:class:`daisyd.safety.OverspeedWatch`, what the trip sees; default: ``peak``): the fastest healthy
    joint at any tick (``fastest_healthy`` at ``ratio``, ``within_limit`` when that is within the
    validation's margin, :data:`~daisyd.learning.validation.SPEED_RATIO_LIMIT`) and the one that held
    the highest (``held_joint`` at ``held_ratio``, ``past_trip`` when that is past the trip)."""
    healthy = [i for i in range(robot.N_JOINTS) if i != dead.index]
    kept = peak if held is None else held
    fastest = max(healthy, key=lambda i: float(peak[i]))
    holding = max(healthy, key=lambda i: float(kept[i]))
    ratio, held_ratio = float(peak[fastest]), float(kept[holding])
    return {"fastest_healthy": robot.JOINT_NAMES[fastest], "ratio": round(ratio, 3),
            "dead_joint_ratio": round(float(peak[dead.index]), 3), "held_joint": robot.JOINT_NAMES[holding],
            "held_ratio": round(held_ratio, 3), "past_trip": held_ratio > OVERSPEED_FACTOR,
            "within_limit": ratio <= SPEED_RATIO_LIMIT}


def carries(name: str, healthy: np.ndarray, damaged: np.ndarray, config: RecoveryConfig,
            speed_ratio: float = 0.0) -> bool:
    """Whether primitive ``name``, whose mean cycle was ``healthy`` (3,) and is ``damaged`` (3,) now, with
    its fastest healthy joint at ``speed_ratio`` times its rating, still carries the robot (see the module
    docstring). Primitives other than forward and the turns (stand) always do."""
    if name in (FORWARD, TURN_RIGHT, TURN_LEFT) and not speed_ratio <= SPEED_RATIO_LIMIT:
        return False
    if name == FORWARD:
        return bool(damaged[0] >= config.carry_fraction * healthy[0] and abs(damaged[2]) <= config.max_forward_turn_rad)
    if name in (TURN_RIGHT, TURN_LEFT):
        return bool(np.sign(damaged[2]) == np.sign(healthy[2])
                    and abs(damaged[2]) >= config.carry_fraction * abs(healthy[2]))
    return True


#: Where the healthy joints of a leg hold its foot while another joint of it is dead, per kind of the
#: dead joint (rad): folded at the elbow (its upper limit) when the shoulder cannot lift the leg, raised
#: at the shoulder when the elbow cannot fold it, both when the base is dead. A kind not named keeps
#: the gait's own offset.
TUCK_OF_KIND: dict[str, dict[str, float]] = {
    "shoulder": {"elbow": robot.JOINT_LIMITS_OF_KIND["elbow"][1]},
    "elbow": {"shoulder": robot.JOINT_LIMITS_OF_KIND["shoulder"][1]},
    "base": {"shoulder": robot.JOINT_LIMITS_OF_KIND["shoulder"][1], "elbow": robot.JOINT_LIMITS_OF_KIND["elbow"][1]},
}


def tucked(start: SinusoidPrimitive, dead: DeadJoint) -> SinusoidPrimitive:
    """``start`` with ``dead``'s leg held still (amplitude 0 on its three joints) and its healthy joints at
    :data:`TUCK_OF_KIND`; every other leg plays as before."""
    amplitude, offset = start.amplitude.copy(), start.offset.copy()
    first = robot.LEGS.index(dead.leg) * len(robot.JOINT_KINDS)
    for k, kind in enumerate(robot.JOINT_KINDS):
        amplitude[first + k] = 0.0
        if kind in TUCK_OF_KIND[dead.kind]:
            offset[first + k] = TUCK_OF_KIND[dead.kind][kind]
    return SinusoidPrimitive(amplitude, start.phase_offset.copy(), offset)


#: Forward's recovery score: m/s paid per rad per cycle of turn past ``max_forward_turn_rad``.
FORWARD_TURN_COST = 1.0


def recovery_score(primitive: str, e: EvalResult, config: RecoveryConfig) -> float:
    """How much a validated gait helps the damaged robot reach goals, higher is better.

    Forward: the net forward speed (m/s), less :data:`FORWARD_TURN_COST` per rad per cycle of turn past
    the assessment's ``max_forward_turn_rad`` and the validation's tilt cost past its limit
    (:data:`~daisyd.learning.validation.TILT_COST_PER_RAD` past
    :data:`~daisyd.learning.validation.TILT_LIMIT_RAD`). The training's own score charges the sideways
    drift as a ratio to the distance forward, which is meant for gaits near their target and ranks
    gaits that barely walk by their ratio: on the limp shoulder it put an iteration that walked
    backwards (-0.066 m/s, tilt 0.31) above the start (0.043 m/s, tilt 0.26) and both above one that
    walked 0.110 m/s at a tilt of 0.16, turning 0.22 rad per cycle. The damaged robot's coarse model
    carries the sideways motion and the turn, and the planner plans with it. Turn: the training's score
    (:func:`~daisyd.learning.validation.validation_score`), which has no ratio."""
    if e.falls:
        return -math.inf
    if primitive == "forward":
        tilt_cost = TILT_COST_PER_RAD * max(0.0, e.max_tilt_rad - TILT_LIMIT_RAD)
        turn_cost = FORWARD_TURN_COST * max(0.0, abs(e.heading_change_rad_per_cycle) - config.max_forward_turn_rad)
        return float(e.speed_m_s - turn_cost - tilt_cost)
    return validation_score(primitive, e)


def does_its_job(primitive: str, e: EvalResult, reference: np.ndarray | None, config: RecoveryConfig) -> bool:
    """Whether validation figures ``e`` still do what the primitive is for, as the assessment asks of a
    model (:func:`carries`, its motion alone): ``carry_fraction`` of the healthy robot's cycle
    ``reference`` (dx m, dy m, dyaw rad), forward's distance or the turn's rate the same way round; True
    without a reference."""
    if reference is None:
        return True
    cycle = np.array([e.speed_m_s * e.period_s, e.lateral_m_per_cycle, e.heading_change_rad_per_cycle])
    return carries(FORWARD if primitive == "forward" else TURN_RIGHT, reference, np.nan_to_num(cycle), config)


def _rank(primitive: str, entry: Mapping[str, Any] | None, config: RecoveryConfig,
          reference: np.ndarray | None = None) -> tuple[bool, bool, float] | None:
    """A validation's rank, higher is better: doing the primitive's job (:func:`does_its_job` against the
    healthy cycle ``reference``) first, then within the limits, then :func:`recovery_score`; None when it
    has no figures or no finite score (a fall, tracking lost)."""
    e = figures_of(entry) if entry is not None else None
    if e is None:
        return None
    score = recovery_score(primitive, e, config)
    if not math.isfinite(score):
        return None
    return (does_its_job(primitive, e, reference, config), within_limits(primitive, e), score)


def choose_against_start(primitive: str, start: Mapping[str, Any] | None, rows: Sequence[Mapping[str, Any]],
                         config: RecoveryConfig, reference: np.ndarray | None = None) -> tuple[int, str]:
    """Which to keep of a re-training run's iterations and the primitive it started from (step 4 of
    the module docstring): the iteration (1-based), or 0 for the start, and why.

    ``primitive``: the training name ("forward" or "turn"). ``start``: the start's validation entry
    (:func:`start_validation`); ``rows``: the run's learning-curve rows (``validation`` entries with
    the figures). Each is ranked by (doing the primitive's job against the healthy cycle ``reference``,
    within the limits, :func:`recovery_score`); the best iteration is kept when it ranks above the
    start; ties keep the start (the gait the library had). A start without a score (it fell) ranks below
    every iteration that has one. The job comes first: with a limp front shoulder, one iteration from the
    tucked turn right (-0.68 rad per cycle, a healthy shoulder struck past the 1.8 margin at one tick)
    turned -0.13, +0.03 and -0.06 rad per cycle in three seeds within the limits, and ranked by the limits
    first it was kept."""
    ranked = [(rank, int(r["iteration"])) for r in rows
              if (rank := _rank(primitive, r.get("validation") if isinstance(r.get("validation"), dict) else None,
                                config, reference)) is not None]
    if not ranked:
        return 0, "start: no iteration validated with a score"
    (job, inside, score), iteration = max(ranked)  # ties: the later iteration, as the training run chooses
    where = f"{'' if job else 'not doing its job, '}{'within' if inside else 'outside'} the limits"
    start_rank = _rank(primitive, start, config, reference)
    if start_rank is None:
        return iteration, f"iteration {iteration} ({where}, recovery score {score:.4f}): the start scored nothing"
    start_where = f"{'' if start_rank[0] else 'not doing its job, '}{'within' if start_rank[1] else 'outside'} the limits"
    if (job, inside, score) > start_rank:
        return iteration, (f"iteration {iteration} ({where}, recovery score {score:.4f}) ranks above the start "
                           f"({start_where}, recovery score {start_rank[1]:.4f})")
    return 0, (f"start ({start_where}, recovery score {start_rank[1]:.4f}): no iteration ranks above it, the best "
               f"is iteration {iteration} ({where}, recovery score {score:.4f})")


def _speed_scale(dead: DeadJoint | None) -> np.ndarray:
    """The speed figures' weights with ``dead``'s joint left out (:func:`daisyd.robot.speed_scale`)."""
    return robot.speed_scale(() if dead is None else (dead.index,))


def damaged_backend(dead: DeadJoint, seed: int, friction: float, teleport: bool = True) -> Any:
    """The simulated Daisy with ``dead`` failed from the start, at the training rate."""
    from daisyd.sim.backend import PyBulletBackend

    return PyBulletBackend(rate_hz=defaults.SIM_RATE_HZ, physics_hz=defaults.SIM_RATE_HZ, friction=friction,
                           seed=seed, teleport=teleport, dead_joint=dead)


#: Tag of the settling cycles of a re-fit run (played and counted, not fitted).
SETTLE_TAG = "coarse-settle"


@dataclass
class DamagedFit:
    """What :func:`fit_on_damaged` played: per primitive, its run's cycles in order (the first
    ``settle_cycles`` tagged :data:`SETTLE_TAG`, the fitted ones :data:`~daisyd.planner.coarse.FIT_TAG`),
    and per primitive each joint's largest speed over its rating at any tick of its run (``peaks``, (18,)
    in :data:`daisyd.robot.JOINT_NAMES` order) and the largest it held through the overspeed trip's
    duration (``held``, :class:`daisyd.safety.OverspeedWatch`). The settling cycles count here: a walk
    starts from a stand as they do. Counted over the fitted cycles alone, a limp front shoulder's
    re-trained turn right held 1.04 times its rating, and in 6 of 15 walks it then tripped the robot in
    the walk's first cycle, from the stand, and in no cycle after."""

    runs: dict[str, list[CycleRecord]]
    settle_cycles: int
    peaks: dict[str, np.ndarray] = field(default_factory=dict)
    held: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def samples(self) -> int:
        """Every sample played, settling cycles included."""
        return sum(len(r.samples) for run in self.runs.values() for r in run)

    @property
    def records(self) -> list[CycleRecord]:
        """The fitted cycles, run after run (each run's back to back)."""
        return [r for run in self.runs.values() for r in run[self.settle_cycles:]]

    def joint_speeds(self, dead: DeadJoint) -> dict[str, dict[str, Any]]:
        """Per primitive played, :func:`joint_speeds` of its run."""
        return {n: joint_speeds(self.peaks[n], dead, self.held[n]) for n in self.runs}


def fit_on_damaged(library: PrimitiveLibrary, names: Sequence[str], cycles_each: int, dead: DeadJoint,
                   seed: int, friction: float, stop: Callable[[], bool] | None = None,
                   settle_cycles: int = 1) -> DamagedFit:
    """Play every primitive of ``names`` in a run of its own on the damaged robot, in lockstep: the
    simulator puts the robot back standing at the origin, then the primitive plays ``settle_cycles``
    cycles (not fitted) and ``cycles_each`` fitted ones back to back, at the library's planning
    period. Each cycle's speed figures leave the dead joint out; :attr:`DamagedFit.peaks` has every joint. Raises :class:`RecoveryStopped` at the first tick ``stop()`` is true."""
    if cycles_each < 1 or settle_cycles < 0:
        raise ValueError(f"a re-fit run needs cycles_each >= 1 and settle_cycles >= 0, got {cycles_each}, "
                         f"{settle_cycles}")
    period = planning_period_of(library)
    backend = damaged_backend(dead, seed, friction)
    runs: dict[str, list[CycleRecord]] = {}
    peaks: dict[str, np.ndarray] = {}
    held: dict[str, np.ndarray] = {}
    try:
        loop = ControlLoop(backend)
        loop.speed_scale = _speed_scale(dead)
        played: list[CycleRecord] = []
        loop.cycle_listeners.append(played.append)
        backend.enable()
        for name in names:
            backend.reset()
            loop.hold_here()
            loop.overspeed.reset()
            runs[name] = []
            peak = peaks[name] = np.zeros(robot.N_JOINTS)
            kept = held[name] = np.zeros(robot.N_JOINTS)
            for k in range(settle_cycles + cycles_each):
                tag = SETTLE_TAG if k < settle_cycles else FIT_TAG
                request = CycleRequest(name, library[name], period, defaults.SAMPLES_PER_CYCLE, tag=tag)
                loop.start(request)
                while loop.playing is request:
                    if not backend.enabled:
                        raise RuntimeError("the simulated robot disabled itself while fitting coarse models")
                    if stop is not None and stop():
                        raise RecoveryStopped("stopped while fitting coarse models on the damaged robot")
                    telemetry = loop.tick()
                    np.fmax(peak, np.abs(telemetry.state.qd) / robot.MAX_SPEED, out=peak)
                    np.fmax(kept, loop.overspeed.held, out=kept)
                runs[name].append(played[-1])
        backend.disable()
        return DamagedFit(runs, settle_cycles, peaks, held)
    finally:
        backend.close()


def start_validation(primitive: str, image: str, run: Sequence[CycleRecord], config: RecoveryConfig,
                     dead: DeadJoint | None = None) -> dict[str, Any]:
    """The start's validation entry from its re-fit ``run`` (played from a stand, as a validation is):
    its first ``validation_warmup_cycles`` cycles unmeasured, the next ``validation_cycles`` measured,
    read through ``image`` (:meth:`~daisyd.learning.evaluate.EvalResult.reflected`; "identity": as
    played) and scored as the training run scores its iterations (``primitive``: "forward" or "turn");
    ``dead``'s speed left out."""
    records = list(run)[:config.validation_warmup_cycles + config.validation_cycles]
    figures = validation_figures(records, config.validation_warmup_cycles, _speed_scale(dead))
    if figures is not None and image != "identity":
        figures = figures.reflected(image)
    if figures is None:
        return {"score": None, "note": "tracking lost during the start's re-fit run"}
    score = validation_score(primitive, figures)
    return {**figures.to_json(), "score": round(score, 5) if math.isfinite(score) else None,
            **_judged(primitive, figures, config)}


def _judged(primitive: str, figures: EvalResult | None, config: RecoveryConfig) -> dict[str, Any]:
    """What recovery reports of validation ``figures`` beside the training's own score: the recovery
    score and whether they are within the limits (None, False: no figures)."""
    ours = recovery_score(primitive, figures, config) if figures is not None else math.nan
    return {"recovery_score": round(ours, 5) if math.isfinite(ours) else None,
            "within_limits": figures is not None and within_limits(primitive, figures)}


def _validations(rows: Sequence[Mapping[str, Any]], primitive: str, config: RecoveryConfig) -> list[dict[str, Any]]:
    """Each iteration's validation as reported: the figures, the training's score, the recovery score
    and whether it is within the limits."""
    out = []
    for r in rows:
        v = r.get("validation")
        if not isinstance(v, dict):
            continue
        out.append({"iteration": int(r["iteration"]), **{k: v[k] for k in v if k != "samples"},
                    **_judged(primitive, figures_of(v), config)})
    return out


def _models(library: PrimitiveLibrary, records: Sequence[CycleRecord], dead: DeadJoint, samples: int,
            settle_cycles: int) -> CoarseModels:
    names = library.names
    return fit_records(records, names, planning_period_of(library),
                       {"backend": "pybullet", "dead_joint": dead.to_text(), "samples": samples,
                        "cycles_fitted": len(records), "settle_cycles_per_run": settle_cycles},
                       {n: fingerprint(library[n]) for n in names})


def _row(models: CoarseModels, name: str) -> list[float]:
    return [round(float(v), 4) for v in models.mean[models.index(name)]]


class _TrainingListener:
    """A training session's ``on_progress``: each event passed on as ``on_training(name, progress)``,
    and the session stopped (on its own thread, between cycles) once ``stop()`` is true."""

    def __init__(self, name: str, stop: Callable[[], bool] | None,
                 on_training: Callable[[str, Progress], None] | None):
        self.name, self.stop, self.on_training = name, stop, on_training
        self.session: Any = None

    def __call__(self, progress: Progress) -> None:
        if self.on_training is not None:
            self.on_training(self.name, progress)
        if self.stop is not None and self.stop() and self.session is not None:
            self.session.stop()


def _tucking(retrain: Sequence[str], library: PrimitiveLibrary, config: RecoveryConfig,
             carried: Mapping[str, bool]) -> list[str]:
    """The primitives that get a tucked start (step 3 of the module docstring): of ``retrain``, forward
    with ``tuck`` and turn right with ``tuck_turns`` (sinusoids); and, with ``tuck_turns``, turn left
    where it does not carry and is turn right's mirror."""
    out = [n for n in retrain if isinstance(library[n], SinusoidPrimitive)
           and (config.tuck if n == FORWARD else config.tuck_turns)]
    if config.tuck_turns and not carried.get(TURN_LEFT, True) and _mirrors_a_sinusoid(library):
        out.append(TURN_LEFT)
    return out


def _left_mirrors_right(library: PrimitiveLibrary) -> bool:
    """Whether the library's turn left is the mirror of its turn right (and so follows it)."""
    left = library.primitives.get(TURN_LEFT)
    return isinstance(left, MirroredPrimitive) and left.source_name == TURN_RIGHT


def _mirrors_a_sinusoid(library: PrimitiveLibrary) -> bool:
    """Whether the library's turn left is the mirror of its turn right, a sinusoid."""
    return _left_mirrors_right(library) and isinstance(library.primitives.get(TURN_RIGHT), SinusoidPrimitive)


#: How each primitive's validations are judged: the training's primitive and the image its figures are
#: read through (turn left, the mirror of a turn right, as the turn right it mirrors).
JUDGED_AS: dict[str, tuple[str, str]] = {FORWARD: ("forward", "identity"), TURN_RIGHT: ("turn", "identity"),
                                         TURN_LEFT: ("turn", "mirror")}


def tuck_candidate(name: str, library: PrimitiveLibrary, dead: DeadJoint) -> SinusoidPrimitive:
    """The tucked start of primitive ``name`` (:func:`tucked`): turn left's is turn right's mirror image
    (:meth:`~daisyd.primitives.SinusoidPrimitive.reflected`) tucked, a sinusoid of its own, since the
    mirror of a tucked turn right would hold the opposite leg still."""
    given = library[TURN_RIGHT] if name == TURN_LEFT else library[name]
    if not isinstance(given, SinusoidPrimitive):
        raise TypeError(f"only a sinusoid can be tucked, {name} plays a {given.kind}")
    return tucked(given.reflected("mirror") if name == TURN_LEFT else given, dead)


def _above(rank: tuple[bool, bool, float] | None, other: tuple[bool, bool, float] | None) -> bool:
    """Whether ``rank`` (:func:`_rank`) is above ``other``; one without a rank is below every one with."""
    return rank is not None and (other is None or rank > other)


def _group(name: str, library: PrimitiveLibrary) -> list[str]:
    """The primitives of ``library`` that change with ``name``: turn right and its mirror turn left (while
    turn left is the mirror)."""
    return [name, TURN_LEFT] if name == TURN_RIGHT and _left_mirrors_right(library) else [name]


def recover(library: PrimitiveLibrary, dead: DeadJoint, out_dir: str | Path, work_dir: str | Path,
            config: RecoveryConfig | None = None, log: Callable[[str], None] | None = None,
            stop: Callable[[], bool] | None = None,
            on_training: Callable[[str, Progress], None] | None = None) -> RecoveryResult:
    """Make ``library`` carry the robot with ``dead`` (see the module docstring). ``out_dir``: the
    library directory the recovered library is saved into (a new version; created if need be);
    ``work_dir``: where the training runs keep their run directories. ``library`` needs its coarse
    models (the healthy robot's): they are what the damaged robot is measured against. ``log``: each
    step as a sentence; ``stop``: polled (see the module docstring); ``on_training(name, progress)``:
    every training cycle and update of the primitive ``name`` being re-trained."""
    from daisyd.learning.rewards import RewardConfig
    from daisyd.learning.train import REPLAY_CAPACITY_DEFAULT, TrainingConfig, run_lockstep
    from daisyd.learning.warmstart import WarmStartSession
    from daisyd.planner.runner import controller_of

    c = config or RecoveryConfig()
    say = log or (lambda _m: None)
    if SECTION not in library.sections:
        raise ValueError("the library has no coarse models of the healthy robot to compare the damaged one with: "
                         "run daisyd fit first")
    names = library.names
    healthy = CoarseModels.from_section(library.sections[SECTION], order=names)  # every one, played or not
    check_fitted_on(library, healthy)
    if c.fit_samples(len(names)) > c.max_samples:
        raise ValueError(f"the re-fit alone takes {c.fit_samples(len(names))} samples, over the budget of "
                         f"{c.max_samples}")
    say(f"{dead.name} is {dead.mode}: re-fitting the coarse models on the damaged robot (each primitive from a "
        f"stand: {c.settle_cycles} settling cycle(s), then {c.fit_cycles} fitted)")
    first = fit_on_damaged(library, names, c.fit_cycles, dead, c.seed, c.friction, stop, c.settle_cycles)
    spent = {"fit": first.samples}
    damaged = _models(library, first.records, dead, spent["fit"], c.settle_cycles)
    fast = first.joint_speeds(dead)
    carried = {n: carries(n, healthy.delta(n), damaged.delta(n), c, fast[n]["ratio"]) for n in names}
    say("carried on five legs: " + ", ".join(
        f"{n} {'yes' if ok else 'no'} {_row(damaged, n)}"
        + ("" if fast[n]["within_limit"] else f" ({fast[n]['fastest_healthy']} at {fast[n]['ratio']:.2f} x its rating)")
        for n, ok in carried.items()))
    # Turn left is turn right's mirror: re-training turn right for a weak turn left would learn the wrong turn, and
    # the planner turns either way with the turn that is left (a turn of 3/4 of a circle the other way round).
    retrain = [n for n in TRAINABLE if n in library.primitives and library[n].kind in ("sinusoid", "nn")
               and not carried[n]]
    retrain.sort(key=lambda n: fast[n]["within_limit"])  # one past the speed limit first, then TRAINABLE's order
    # A turn left that carries keeps its gait while turn right is re-trained (below): a sinusoid of its own then,
    # turn right's mirror image as it is now (the same motion), which the re-training does not move.
    keep_left = bool(carried.get(TURN_LEFT)) and _mirrors_a_sinusoid(library)

    def iterations_for(trained: Sequence[str]) -> tuple[int, int]:
        """(iterations each of ``trained`` gets, samples left for training) once the first fit, their
        re-fits and their tucked starts are paid."""
        refit = [m for n in trained for m in ([n] if n == TURN_RIGHT and keep_left else _group(n, library))]
        left = c.max_samples - spent["fit"] - c.fit_samples(len(refit) + len(_tucking(trained, library, c, carried)))
        return min(c.max_iterations, left // (c.samples_per_iteration * max(1, len(trained)))), left

    budgeted: list[str] = []
    for name in retrain:  # in order, each taken while the budget still gives every one taken an iteration
        iterations, left = iterations_for([*budgeted, name])
        if iterations >= 1:
            budgeted.append(name)
        else:
            say(f"the budget leaves {left} samples: too few for one training iteration of each of "
                f"{', '.join([*budgeted, name])}; not re-training {name}")
    retrain = budgeted
    iterations = iterations_for(retrain)[0] if retrain else 0
    current = PrimitiveLibrary(dict(library.primitives), dict(library.sections), dict(library.provenance))
    left_kept = keep_left and TURN_RIGHT in retrain
    if left_kept:
        right = library[TURN_RIGHT]
        assert isinstance(right, SinusoidPrimitive)  # as _mirrors_a_sinusoid checked
        current.primitives[TURN_LEFT] = right.reflected("mirror")
        current.provenance[TURN_LEFT] = {"mirror_image_of": TURN_RIGHT, "kept": "carried on the damaged robot",
                                         "from_version": library.version}
        say("turn left carries: kept as it plays (turn right's mirror image, a sinusoid of its own) while turn "
            "right is re-trained")
    tucks = _tucking(retrain, library, c, carried)
    if not retrain and tucks and spent["fit"] + c.fit_samples(len(tucks)) > c.max_samples:
        say(f"the budget leaves {c.max_samples - spent['fit']} samples: too few to play {', '.join(tucks)} tucked")
        tucks = []
    # Each primitive's fitted cycles so far: the first re-fit's, a tucked start's run where that start is taken.
    fitted = {n: first.runs[n][c.settle_cycles:] for n in names}
    speeds = dict(fast)  # per primitive, from the run its coarse model comes from
    starts = {n: start_validation(*JUDGED_AS[n], first.runs[n], c, dead) for n in dict.fromkeys([*retrain, *tucks])}
    tuck_report: dict[str, dict[str, Any]] = {}
    training: dict[str, dict[str, Any]] = {}
    kept: dict[str, str] = {TURN_LEFT: "start"} if left_kept else {}
    for name in tucks:
        primitive, image = JUDGED_AS[name]
        candidate = tuck_candidate(name, library, dead)
        say(f"playing {name} with the {dead.leg.replace('_', ' ')} leg tucked up, from a stand")
        trial = PrimitiveLibrary({**library.primitives, name: candidate}, dict(library.sections))
        run = fit_on_damaged(trial, [name], c.fit_cycles, dead, c.seed, c.friction, stop, c.settle_cycles)
        spent[f"tuck:{name if name == TURN_LEFT else primitive}"] = run.samples
        validated = start_validation(primitive, image, run.runs[name], c, dead)
        reference = healthy.delta(TURN_RIGHT if name == TURN_LEFT else name)  # turn left judged through the mirror
        taken = _above(_rank(primitive, validated, c, reference), _rank(primitive, starts[name], c, reference))
        tuck_report[name] = {"validation": validated, "taken": taken}
        then = ("starting from it" if taken else "starting from the library's own") if name in retrain else \
            ("keeping it" if taken else "keeping the library's own")
        say(f"{name} tucked: recovery score {validated.get('recovery_score')} against the start's "
            f"{starts[name].get('recovery_score')}: {then}")
        if taken:
            current.primitives[name] = candidate
            current.provenance[name] = {**dict(library.provenance.get(name, {})),
                                        "tucked": {"dead_joint": dead.to_text(), "leg": dead.leg,
                                                   **({"mirror_of": TURN_RIGHT} if name == TURN_LEFT else {})}}
            starts[name] = validated
            fitted[name] = run.records
            speeds[name] = run.joint_speeds(dead)[name]
        if name not in retrain:  # played, not trained: what it is kept as
            kept[name] = "tucked" if taken else "start"
            training[name] = {"iterations": 0, "selected_iteration": 0, "samples": 0,
                              "selected_by": f"{'tucked' if taken else 'start'}: the tucked start "
                                             f"{'ranks' if taken else 'does not rank'} above the library's own",
                              "start_validation": starts[name], "validations": [], "tucked": tuck_report[name]}
    out = Path(out_dir)
    current.save(out)  # the start, as version 1 (or the next) of the recovered library
    controller = controller_of(library) or "sinusoid"
    runs: list[str] = []
    for name in retrain:
        primitive = TRAINABLE[name]
        start = current[name]
        before = starts[name]
        symmetry = getattr(start, "symmetry", "none") if controller == "nn" else "none"
        tc = TrainingConfig(primitive=primitive, controller=controller, iterations=iterations, seed=c.seed,
                            cycles_per_iteration=c.cycles_per_iteration, symmetry=symmetry, init_candidates=1,
                            follow_images=False,  # a damaged body is not its own image
                            validation_cycles=c.validation_cycles, validation_warmup_cycles=c.validation_warmup_cycles,
                            test_period_s=planning_period_of(library), prior_runs=tuple(runs),
                            # as recovery was measured (benchmarks/adaptation): the drift form, every sample replayed
                            rewards=RewardConfig(forward_form="drift"), replay_capacity=REPLAY_CAPACITY_DEFAULT,
                            speed_ignored=(dead.name,))
        speed = next((k for k in tc.constraints if k.name == "speed"), None)
        if speed is not None:  # the charge on a striking joint from the first sample, as the start validated
            tc = replace(tc, speed_multiplier_floor=speed.multiplier([before]))
        run_dir = Path(work_dir) / f"recover_{primitive}"
        say(f"re-training {name} from the library's own on the damaged robot: {iterations} iteration(s), "
            f"{iterations * c.samples_per_iteration} samples; the start validated recovery score "
            f"{before.get('recovery_score')}, "
            f"tilt {before.get('max_tilt_rad')} rad, {'within' if before.get('within_limits') else 'outside'} "
            f"the limits")
        listener = _TrainingListener(name, stop, on_training)
        session = WarmStartSession(run_dir, tc, start, on_progress=listener)
        listener.session = session
        backend = damaged_backend(dead, c.seed, c.friction)
        try:
            if stop is not None and stop():
                raise RecoveryStopped(f"stopped before re-training {name}")
            run_lockstep(session, backend)
            if session.stopped:
                raise RecoveryStopped(f"stopped while re-training {name}")
            rows = session.store.iterations()
            chosen, why = choose_against_start(primitive, before, rows, c, healthy.delta(name))
            from_tuck = bool(tuck_report.get(name, {}).get("taken"))
            if chosen:
                session.export_library(out, command=f"recover {dead.to_text()}", iteration=chosen,
                                       mirror_turn_left=_left_mirrors_right(current),
                                       extra_provenance={"selected_iteration": chosen, "selected_by": why,
                                                         **({"started_from": "tucked"} if from_tuck else {})})
            kept[name] = "retrained" if chosen else "tucked" if from_tuck else "start"
            say(f"{name}: keeping the {why}")
            spent[f"train:{primitive}"] = session.samples
            training[name] = {"iterations": iterations, "selected_iteration": chosen, "selected_by": why,
                              "samples": session.samples, "start_validation": before,
                              "validations": _validations(rows, primitive, c)}
            if name in tuck_report:
                training[name]["tucked"] = tuck_report[name]
        finally:
            backend.close()
            session.close()
        runs.append(str(run_dir))
    trained = PrimitiveLibrary.load(out)
    refit_names = [m for n in retrain if kept[n] == "retrained" for m in _group(n, trained)]
    if refit_names:
        say(f"re-fitting {', '.join(refit_names)} after re-training ({c.settle_cycles} settling and {c.fit_cycles} "
            "fitted cycles each)")
        second = fit_on_damaged(trained, refit_names, c.fit_cycles, dead, c.seed + 1, c.friction, stop,
                                c.settle_cycles)
        spent["refit"] = second.samples
        fitted.update({n: run[c.settle_cycles:] for n, run in second.runs.items()})
        speeds.update(second.joint_speeds(dead))
    records = [r for n in names for r in fitted[n]]
    samples = sum(spent.values())
    models = _models(trained, records, dead, samples, c.settle_cycles)
    trained.provenance = {**trained.provenance, RECOVERY_PROVENANCE: {
        "dead_joint": dead.to_text(), "samples": samples, "samples_by_step": spent, "kept": kept,
        "from_version": library.version, "past_trip": [n for n in names if speeds[n]["past_trip"]]}}
    version = save_models(trained, models, str(out))
    result = RecoveryResult(dead, PrimitiveLibrary.load(out), models, str(out), version, samples, spent, carried,
                            {n: _row(healthy, n) for n in names}, {n: _row(damaged, n) for n in names},
                            {n: _row(models, n) for n in names}, retrain, kept, training, speeds)
    if result.past_trip:
        say(result.overspeed_message())
    say(f"recovered in {samples} samples ({', '.join(f'{k} {v}' for k, v in spent.items())}); library version "
        f"{version} of {out}")
    return result
