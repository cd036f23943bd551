"""Recovery from a dead joint: go on walking on five legs.

Once :class:`daisyd.planner.damage.DeadJointDetector` has found a dead joint, :func:`recover` makes a
library that carries the damaged robot, in the simulator (a :class:`~daisyd.sim.backend.PyBulletBackend`
with that :class:`~daisyd.sim.damage.DeadJoint`), counting every sample the robot spends on it:

1. *re-fit*: every primitive of the library is played ``fit_cycles`` times on the damaged robot and
   its coarse model fitted from those cycles (:class:`~daisyd.planner.coarse.CoarseFitter`).
2. *assess*: a primitive still carries the robot when its damaged model keeps ``carry_fraction`` of
   what the healthy one did (forward: the metres forward per cycle, with at most ``max_forward_turn_rad``
   of turn per cycle; turn right: the clockwise turn per cycle). The healthy models are the library's own.
3. *re-train* each learned primitive that does not carry (forward; turn right, whose mirror turn left
   follows it; a weak turn left alone re-trains nothing), starting from the library's current one (:class:`daisyd.learning.warmstart.WarmStartSession`,
   the KL-constrained SAC of :mod:`daisyd.learning.train` as it is, without a gait symmetry: one dead
   leg makes the robot asymmetric), for as many iterations as the sample budget leaves. The turn's run
   also learns from the forward run's samples (relabelled), as the pipeline's does. The run keeps its
   best-validated iteration.
4. *re-fit* the re-trained primitives; one whose model is worse by the same measure than the
   primitive it started from is dropped again, and the start kept.

The recovered library (primitives, the damaged robot's coarse models, provenance with the samples)
is saved as a new version of ``out_dir``. :attr:`RecoveryResult.samples` counts every sample played
on the damaged robot: the fits, the training cycles and their validation cycles. The plan is checked
against ``max_samples`` before anything is played.

A caller on another thread (the daemon's recovery job) can ask for a stop (``stop``): it is heard at
every tick of a fit and after every training cycle or update, and :func:`recover` then raises
:class:`RecoveryStopped` without saving a recovered version.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from daisyd import defaults
from daisyd.control import ControlLoop, CycleRecord
from daisyd.library import FORWARD, TURN_LEFT, TURN_RIGHT, PrimitiveLibrary, fingerprint
from daisyd.planner.coarse import (
    SECTION,
    CoarseFitter,
    CoarseModels,
    fit_records,
    planning_period_of,
    save_models,
)
from daisyd.sim.damage import DeadJoint

if TYPE_CHECKING:
    from daisyd.learning.train import Progress

#: The library's learned primitives that recovery can re-train, and the training run's name for each.
TRAINABLE = {FORWARD: "forward", TURN_RIGHT: "turn"}


@dataclass(frozen=True)
class RecoveryConfig:
    """How :func:`recover` spends its samples.

    ``max_samples``: the most samples recovery may play on the damaged robot (fits, training and
    validation together). ``fit_cycles``: cycles of each primitive in the re-fit. ``max_iterations``:
    the most training iterations per re-trained primitive (fewer when the budget leaves fewer).
    ``cycles_per_iteration``: training cycles per iteration (the paper's 10). ``carry_fraction`` and
    ``max_forward_turn_rad``: the assessment (module docstring). ``seed``: simulator, fit and training
    seed. ``friction``: the floor's.
    """

    max_samples: int = 5000
    fit_cycles: int = 2
    max_iterations: int = 3
    cycles_per_iteration: int = defaults.CYCLES_PER_ITERATION
    validation_cycles: int = 2
    validation_warmup_cycles: int = 1
    carry_fraction: float = 0.6
    max_forward_turn_rad: float = 0.15
    seed: int = 0
    friction: float = 0.85

    def __post_init__(self) -> None:
        for name in ("max_samples", "fit_cycles", "max_iterations", "cycles_per_iteration"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.validation_cycles < 1 or self.validation_warmup_cycles < 0:
            raise ValueError("recovery validates every iteration: validation_cycles >= 1, warm-up >= 0")
        if not 0 < self.carry_fraction <= 1:
            raise ValueError(f"carry_fraction must be in (0, 1], got {self.carry_fraction}")
        if not (math.isfinite(self.max_forward_turn_rad) and self.max_forward_turn_rad > 0):
            raise ValueError(f"max_forward_turn_rad must be > 0, got {self.max_forward_turn_rad}")
        if not (math.isfinite(self.friction) and self.friction > 0):
            raise ValueError(f"friction must be > 0, got {self.friction}")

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
    ``retrained``: the primitives re-trained; ``kept``: per re-trained primitive "retrained" or "start".
    ``library`` and ``models``: the recovered library with its coarse models, saved as ``version`` of
    ``out_dir``."""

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

    def summary(self) -> dict[str, Any]:
        return {"dead_joint": self.dead_joint.to_text(), "samples": self.samples,
                "samples_by_step": dict(self.samples_by_step), "carried": dict(self.carried),
                "retrained": list(self.retrained), "kept": dict(self.kept), "healthy": self.healthy,
                "damaged": self.damaged, "recovered": self.recovered, "training": self.training,
                "version": self.version}


def carries(name: str, healthy: np.ndarray, damaged: np.ndarray, config: RecoveryConfig) -> bool:
    """Whether primitive ``name``, whose mean cycle was ``healthy`` (3,) and is ``damaged`` (3,) now,
    still carries the robot (see the module docstring). Primitives other than forward and the turns
    (stand) always do."""
    if name == FORWARD:
        return bool(damaged[0] >= config.carry_fraction * healthy[0] and abs(damaged[2]) <= config.max_forward_turn_rad)
    if name in (TURN_RIGHT, TURN_LEFT):
        return bool(np.sign(damaged[2]) == np.sign(healthy[2])
                    and abs(damaged[2]) >= config.carry_fraction * abs(healthy[2]))
    return True


def _score(name: str, delta: np.ndarray) -> float:
    """Forward: metres forward less the turn's share; a turn: the turn per cycle in its direction."""
    if name == FORWARD:
        return float(delta[0] - abs(delta[2]) * 0.5)
    return float(abs(delta[2]) - 5.0 * math.hypot(delta[0], delta[1]))


def damaged_backend(dead: DeadJoint, seed: int, friction: float, teleport: bool = True) -> Any:
    """The simulated Daisy with ``dead`` failed from the start, at the training rate."""
    from daisyd.sim.backend import PyBulletBackend

    return PyBulletBackend(rate_hz=defaults.SIM_RATE_HZ, physics_hz=defaults.SIM_RATE_HZ, friction=friction,
                           seed=seed, teleport=teleport, dead_joint=dead)


def fit_on_damaged(library: PrimitiveLibrary, names: Sequence[str], cycles_each: int, dead: DeadJoint,
                   seed: int, friction: float, stop: Callable[[], bool] | None = None) -> list[CycleRecord]:
    """Play every primitive of ``names`` ``cycles_each`` times (shuffled rounds) on the damaged robot,
    in lockstep; returns the fitter's cycle records. Raises :class:`RecoveryStopped` at the first tick
    ``stop()`` is true."""
    backend = damaged_backend(dead, seed, friction)
    try:
        fitter = CoarseFitter(library, cycles=cycles_each * len(names), seed=seed, names=names)
        loop = ControlLoop(backend, scheduler=fitter)
        backend.enable()
        while not fitter.done:
            if not backend.enabled:
                raise RuntimeError("the simulated robot disabled itself while fitting coarse models")
            if stop is not None and stop():
                raise RecoveryStopped("stopped while fitting coarse models on the damaged robot")
            loop.tick()
        backend.disable()
        return list(fitter.records)
    finally:
        backend.close()


def _models(library: PrimitiveLibrary, records: Sequence[CycleRecord], dead: DeadJoint, samples: int) -> CoarseModels:
    names = library.names
    return fit_records(records, names, planning_period_of(library),
                       {"backend": "pybullet", "dead_joint": dead.to_text(), "samples": samples,
                        "cycles_played": len(records)},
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
    from daisyd.learning.train import TrainingConfig, run_lockstep
    from daisyd.learning.warmstart import WarmStartSession
    from daisyd.planner.runner import controller_of

    c = config or RecoveryConfig()
    say = log or (lambda _m: None)
    if SECTION not in library.sections:
        raise ValueError("the library has no coarse models of the healthy robot to compare the damaged one with: "
                         "run daisyd fit first")
    healthy = CoarseModels.from_library(library)
    names = library.names
    per_cycle = defaults.SAMPLES_PER_CYCLE
    fit_samples = c.fit_cycles * len(names) * per_cycle
    if fit_samples > c.max_samples:
        raise ValueError(f"the re-fit alone takes {fit_samples} samples, over the budget of {c.max_samples}")
    say(f"{dead.name} is {dead.mode}: re-fitting the coarse models on the damaged robot "
        f"({c.fit_cycles} cycles of each primitive)")
    first = fit_on_damaged(library, names, c.fit_cycles, dead, c.seed, c.friction, stop)
    spent = {"fit": sum(len(r.samples) for r in first)}
    damaged = _models(library, first, dead, spent["fit"])
    carried = {n: carries(n, healthy.delta(n), damaged.delta(n), c) for n in names}
    say("carried on five legs: " + ", ".join(f"{n} {'yes' if ok else 'no'} {_row(damaged, n)}"
                                           for n, ok in carried.items()))
    # Turn left is turn right's mirror: re-training turn right for a weak turn left would learn the wrong turn, and
    # the planner turns either way with the turn that is left (a turn of 3/4 of a circle the other way round).
    retrain = [n for n in TRAINABLE if n in library.primitives and library[n].kind in ("sinusoid", "nn")
               and not carried[n]]
    refit_names = [m for n in retrain for m in ([n, TURN_LEFT] if n == TURN_RIGHT and TURN_LEFT in names else [n])]
    left = c.max_samples - spent["fit"] - c.fit_cycles * len(refit_names) * per_cycle
    iterations = min(c.max_iterations, left // (c.samples_per_iteration * len(retrain))) if retrain else 0
    if retrain and iterations < 1:
        say(f"the budget leaves {left} samples: too few for one training iteration of {', '.join(retrain)}")
        retrain, refit_names = [], []
    out = Path(out_dir)
    current = PrimitiveLibrary(dict(library.primitives), dict(library.sections), dict(library.provenance))
    current.save(out)  # the start, as version 1 (or the next) of the recovered library
    controller = controller_of(library) or "sinusoid"
    runs: list[str] = []
    training: dict[str, dict[str, Any]] = {}
    for name in retrain:
        primitive = TRAINABLE[name]
        start = library[name]
        symmetry = getattr(start, "symmetry", "none") if controller == "nn" else "none"
        tc = TrainingConfig(primitive=primitive, controller=controller, iterations=iterations, seed=c.seed,
                            cycles_per_iteration=c.cycles_per_iteration, symmetry=symmetry, init_candidates=1,
                            validation_cycles=c.validation_cycles, validation_warmup_cycles=c.validation_warmup_cycles,
                            test_period_s=planning_period_of(library), prior_runs=tuple(runs))
        run_dir = Path(work_dir) / f"recover_{primitive}"
        say(f"re-training {name} from the library's own on the damaged robot: {iterations} iteration(s), "
            f"{iterations * c.samples_per_iteration} samples")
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
            version, chosen, why = session.export_selected(out, command=f"recover {dead.to_text()}")
            spent[f"train:{primitive}"] = session.samples
            training[name] = {"iterations": iterations, "selected_iteration": chosen, "selected_by": why,
                              "samples": session.samples}
        finally:
            backend.close()
            session.close()
        runs.append(str(run_dir))
    trained = PrimitiveLibrary.load(out) if retrain else current
    kept: dict[str, str] = {}
    records = [r for r in first if r.name not in refit_names]
    if refit_names:
        say(f"re-fitting {', '.join(refit_names)} after re-training ({c.fit_cycles} cycles each)")
        second = fit_on_damaged(trained, refit_names, c.fit_cycles, dead, c.seed + 1, c.friction, stop)
        spent["refit"] = sum(len(r.samples) for r in second)
        after = fit_records(second, refit_names, planning_period_of(trained))
        primitives = dict(trained.primitives)
        for name in retrain:
            better = _score(name, after.delta(name)) > _score(name, damaged.delta(name))
            kept[name] = "retrained" if better else "start"
            group = [m for m in refit_names if m == name or (name == TURN_RIGHT and m == TURN_LEFT)]
            if better:
                records += [r for r in second if r.name in group]
            else:
                say(f"re-trained {name} does worse on the damaged robot than the one it started from: keeping that")
                primitives[name] = library[name]
                if name == TURN_RIGHT and TURN_LEFT in primitives:
                    primitives[TURN_LEFT] = library[TURN_LEFT]
                records += [r for r in first if r.name in group]
        trained = PrimitiveLibrary(primitives, dict(trained.sections), dict(trained.provenance))
    samples = sum(spent.values())
    models = _models(trained, records, dead, samples)
    trained.provenance = {**trained.provenance, "recovery": {
        "dead_joint": dead.to_text(), "samples": samples, "samples_by_step": spent, "kept": kept,
        "from_version": library.version}}
    version = save_models(trained, models, str(out))
    result = RecoveryResult(dead, PrimitiveLibrary.load(out), models, str(out), version, samples, spent, carried,
                            {n: _row(healthy, n) for n in names}, {n: _row(damaged, n) for n in names},
                            {n: _row(models, n) for n in names}, retrain, kept, training)
    say(f"recovered in {samples} samples ({', '.join(f'{k} {v}' for k, v in spent.items())}); library version "
        f"{version} of {out}")
    return result

