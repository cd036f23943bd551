"""Coarse models: what one whole cycle of each primitive does to the body's planar pose.

The paper's "look-up table" delta model, ``delta s = f(pi_i)``: for every primitive the change of
pose over one cycle, expressed in the body frame at the cycle's start, so that one table serves every
position and heading (the delta form is what lets the planner reach goals far from the training data).

A delta is ``(dx, dy, dyaw)``: metres forward and to the left of where the body stood and faced at
the start of the cycle, and the heading change in rad (``daisyd.types.body_frame_delta``). Each
model keeps the mean and the standard deviation of its deltas and how many cycles it came from.

Fitting plays cycles of randomly chosen primitives back to back (the paper: 50 cycles in all)
through a :class:`daisyd.control.ControlLoop` on any backend. :class:`CoarseFitter` is the loop's
*scheduler*: the daemon plugs it into its own loop, the CLI drives it in lockstep on a private
simulator (:func:`fit_in_sim`). Only cycles the tracker saw at both ends count.

The models record the :func:`daisyd.library.fingerprint` of every primitive they were fitted on
(``fitted_on``). A library whose primitives have changed since (``daisyd train`` saves a new primitive
beside the old models) is refused for planning by :func:`check_fitted_on`, and so by
:meth:`CoarseModels.from_library`: a model of another primitive would send the planner the wrong way.
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from daisyd import defaults
from daisyd.control import CycleRecord, CycleRequest
from daisyd.library import MirroredPrimitive, PrimitiveLibrary, fingerprint
from daisyd.types import body_frame_delta, wrap_angle

if TYPE_CHECKING:
    from daisyd.recording import Recorder

#: Key of the coarse models in ``PrimitiveLibrary.sections``.
SECTION = "coarse_models"
#: Cycles of a (previous, next) pair needed before its own mean replaces the primitive's overall mean.
MIN_PAIR_CYCLES = 2
#: Tag on the cycles the fitter asks for, so that it never mistakes another caller's cycle for its own.
FIT_TAG = "coarse-fit"


def planning_period_of(library: PrimitiveLibrary) -> float:
    """The cycle period (s) the library's primitives are played at for evaluation and planning."""
    timing = library.sections.get("timing", {})
    period = float(timing.get("test_period_s", defaults.TEST_PERIOD_S)) if isinstance(timing, Mapping) \
        else defaults.TEST_PERIOD_S
    if not math.isfinite(period) or period <= 0:
        raise ValueError(f"library timing test_period_s must be > 0 s, got {period}")
    return period


@dataclass(frozen=True)
class CoarseModels:
    """Per-primitive pose change over one cycle.

    ``names``: primitives in planning order, (K,). ``mean`` and ``std``: (K, 3) of (dx m, dy m,
    dyaw rad) in the body frame at the cycle's start. ``counts``: (K,) tracked cycles behind each row.
    ``period_s``: the cycle period the deltas hold for.
    """

    names: tuple[str, ...]
    mean: np.ndarray
    std: np.ndarray
    counts: np.ndarray
    period_s: float
    info: Mapping[str, Any] = field(default_factory=dict)
    #: Optional context tables: ``after_mean[p, a]`` (K, K, 3) is the mean delta of primitive ``a`` in
    #: cycles that directly followed a cycle of ``p`` (the marginal mean where fewer than
    #: ``MIN_PAIR_CYCLES`` such cycles were seen); ``after_counts`` (K, K) how many there were.
    after_mean: np.ndarray | None = None
    after_counts: np.ndarray | None = None
    #: Primitive name -> :func:`daisyd.library.fingerprint` of the primitive each model was fitted on;
    #: None for models saved before fingerprints were recorded (or built by hand).
    fitted_on: Mapping[str, str] | None = None

    def __post_init__(self) -> None:
        k = len(self.names)
        if k == 0:
            raise ValueError("coarse models need at least one primitive")
        if len(set(self.names)) != k:
            raise ValueError(f"duplicate primitive names in coarse models: {self.names}")
        for label, arr in (("mean", self.mean), ("std", self.std)):
            if np.shape(arr) != (k, 3) or not np.all(np.isfinite(arr)):
                raise ValueError(f"coarse model {label} must be finite with shape ({k}, 3), got {np.shape(arr)}")
        if np.shape(self.counts) != (k,):
            raise ValueError(f"coarse model counts must have shape ({k},)")
        if not math.isfinite(self.period_s) or self.period_s <= 0:
            raise ValueError(f"coarse model period must be > 0 s, got {self.period_s}")

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no coarse model for {name!r}; have {list(self.names)}") from None

    def delta(self, name: str) -> np.ndarray:
        """Mean (dx, dy, dyaw) of ``name``, shape (3,)."""
        return self.mean[self.index(name)].copy()

    # -- the library section -----------------------------------------------------------------------
    def to_section(self) -> dict[str, Any]:
        models: dict[str, Any] = {}
        for i, n in enumerate(self.names):
            models[n] = {"mean": self.mean[i].tolist(), "std": self.std[i].tolist(), "cycles": int(self.counts[i])}
            if self.after_mean is not None and self.after_counts is not None:
                models[n]["after"] = {p: {"mean": self.after_mean[j, i].tolist(), "cycles": int(self.after_counts[j, i])}
                                      for j, p in enumerate(self.names)}
        section: dict[str, Any] = {
            "frame": "body frame at the cycle start: dx forward (m), dy left (m), dyaw counter-clockwise (rad)",
            "period_s": self.period_s, "models": models, "info": dict(self.info),
        }
        if self.fitted_on is not None:
            section["fitted_on"] = dict(self.fitted_on)
        return section

    @classmethod
    def from_section(cls, section: Mapping[str, Any], order: Sequence[str] | None = None) -> CoarseModels:
        """Read the library section; ``order`` (default: as saved) picks and orders the primitives."""
        try:
            models = section["models"]
            names = tuple(order) if order is not None else tuple(models)
            missing = [n for n in names if n not in models]
            if missing:
                raise ValueError(f"the library's coarse models lack {missing}; run `daisyd fit`")
            mean = np.array([models[n]["mean"] for n in names], dtype=float).reshape(len(names), 3)
            std = np.array([models[n]["std"] for n in names], dtype=float).reshape(len(names), 3)
            counts = np.array([int(models[n]["cycles"]) for n in names])
            after_mean = after_counts = None
            if all("after" in models[n] and all(p in models[n]["after"] for p in names) for n in names):
                after_mean = np.array([[models[a]["after"][p]["mean"] for a in names] for p in names], dtype=float)
                after_counts = np.array([[int(models[a]["after"][p]["cycles"]) for a in names] for p in names])
            fitted_on = section.get("fitted_on")
            if fitted_on is not None:
                fitted_on = {str(n): str(f) for n, f in dict(fitted_on).items()}
            return cls(names, mean, std, counts, float(section["period_s"]), dict(section.get("info", {})),
                       after_mean, after_counts, fitted_on)
        except (KeyError, TypeError) as e:
            raise ValueError(f"malformed coarse-model section: {e!r}") from None

    @classmethod
    def from_library(cls, library: PrimitiveLibrary, every: bool = False) -> CoarseModels:
        """The coarse models saved in ``library``, in the library's primitive order, for planning: the
        primitives the library marks unsafe to play (:func:`unsafe_primitives`) left out, unless
        ``every``.

        Raises :class:`StaleModelsError` when they were not fitted on the primitives the library holds
        now (see :func:`check_fitted_on`), ValueError when there are none or they are malformed."""
        if SECTION not in library.sections:
            raise ValueError("the library has no coarse models; run `daisyd fit` first")
        unsafe = () if every else unsafe_primitives(library)
        models = cls.from_section(library.sections[SECTION], order=[n for n in library.names if n not in unsafe])
        check_fitted_on(library, models)
        return models


#: The library provenance's entry a recovery writes (:mod:`daisyd.planner.recovery`).
RECOVERY_PROVENANCE = "recovery"


def unsafe_primitives(library: PrimitiveLibrary) -> tuple[str, ...]:
    """The primitives of ``library`` that are not to be played: those its recovery found driving a healthy
    joint past the hardware's overspeed trip on the damaged robot (provenance ``recovery.past_trip``;
    the safety layer would stop the robot in them). Planning leaves them out."""
    recovery = library.provenance.get(RECOVERY_PROVENANCE)
    past = recovery.get("past_trip", ()) if isinstance(recovery, dict) else ()
    return tuple(n for n in library.names if n in past)


class StaleModelsError(ValueError):
    """The coarse models were fitted on other primitives than those the library holds now."""


def _label(library: PrimitiveLibrary, name: str) -> str:
    p = library[name]
    if isinstance(p, MirroredPrimitive) and p.source_name:
        return f"{name!r} (the mirror of {p.source_name!r})"
    return repr(name)


def stale_models_problem(library: PrimitiveLibrary, models: CoarseModels) -> str | None:
    """Why ``models`` must not plan for ``library``'s primitives, or None when they may.

    They may when every model's recorded fingerprint is that of the library's primitive of the same
    name now. Models without fingerprints (saved before they were recorded) may not: nothing says
    which primitives they describe."""
    where = f"library version {library.version}" if library.version is not None else "the library"
    missing = [n for n in models.names if n not in library]
    if missing:
        return f"the coarse models name primitives {where} lacks: {missing}; run `daisyd fit` to refit them"
    if models.fitted_on is None:
        return (f"the coarse models of {where} predate the check of which primitives they were fitted on "
                "(they record no primitive fingerprints) and must be refitted: run `daisyd fit`")
    unrecorded = [n for n in models.names if n not in models.fitted_on]
    changed = [n for n in models.names if n in models.fitted_on and models.fitted_on[n] != fingerprint(library[n])]
    if not unrecorded and not changed:
        return None
    parts = []
    if changed:
        names = ", ".join(_label(library, n) for n in changed)
        parts.append(f"{'primitive' if len(changed) == 1 else 'primitives'} {names} of {where} "
                     f"{'has' if len(changed) == 1 else 'have'} changed since the coarse models were fitted "
                     "(a primitive trained after the fit?)")
    if unrecorded:
        parts.append(f"the coarse models record no fingerprint for {', '.join(map(repr, unrecorded))}")
    return "; ".join(parts) + ": the models do not describe what the primitives do now; run `daisyd fit` to refit them"


def check_fitted_on(library: PrimitiveLibrary, models: CoarseModels) -> None:
    """Raise :class:`StaleModelsError` unless ``models`` were fitted on ``library``'s primitives as they
    are now (:func:`stale_models_problem`)."""
    problem = stale_models_problem(library, models)
    if problem is not None:
        raise StaleModelsError(problem)


def compose(poses: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """Apply body-frame deltas to planar poses: (..., 3) (x, y, yaw) and (..., 3) -> (..., 3)."""
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    out = np.empty(np.broadcast_shapes(poses.shape, deltas.shape))
    out[..., 0] = poses[..., 0] + c * deltas[..., 0] - s * deltas[..., 1]
    out[..., 1] = poses[..., 1] + s * deltas[..., 0] + c * deltas[..., 1]
    out[..., 2] = wrap_angle(poses[..., 2] + deltas[..., 2])
    return out


def fit_records(records: Sequence[CycleRecord], names: Sequence[str], period_s: float,
                info: Mapping[str, Any] | None = None, fitted_on: Mapping[str, str] | None = None) -> CoarseModels:
    """Fit the models from finished cycle records. Cycles that were cut short, not tracked at both
    ends, or of a primitive not in ``names`` are left out. Every name needs at least one cycle.
    ``fitted_on``: the fingerprints of the primitives that played the cycles (kept in the models)."""
    deltas: dict[str, list[np.ndarray]] = {n: [] for n in names}
    for r in records:
        if r.name in deltas and r.complete and r.tracked:
            d = body_frame_delta(r.start_pose, r.end_pose)
            if np.all(np.isfinite(d)):
                deltas[r.name].append(d)
    empty = [n for n, d in deltas.items() if not d]
    if empty:
        raise ValueError(f"no tracked whole cycle of {empty} to fit a coarse model from")
    mean = np.zeros((len(names), 3))
    std = np.zeros((len(names), 3))
    for i, n in enumerate(names):
        d = np.array(deltas[n])
        mean[i, :2] = d[:, :2].mean(axis=0)
        # Heading changes are averaged on the circle, so that +-pi turns do not cancel.
        mean[i, 2] = math.atan2(np.sin(d[:, 2]).mean(), np.cos(d[:, 2]).mean())
        std[i, :2] = d[:, :2].std(axis=0)
        std[i, 2] = np.asarray(wrap_angle(d[:, 2] - mean[i, 2])).std()
    counts = np.array([len(deltas[n]) for n in names])
    index = {n: i for i, n in enumerate(names)}
    pairs: dict[tuple[int, int], list[np.ndarray]] = {}
    for prev, r in zip(records[:-1], records[1:], strict=True):
        # Back to back: the cycle began where the previous one ended.
        if (prev.name in index and r.name in index and r.complete and r.tracked and prev.end is not None
                and prev.end.t == r.start.t):
            pairs.setdefault((index[prev.name], index[r.name]), []).append(body_frame_delta(r.start_pose, r.end_pose))
    after_mean = np.repeat(mean[None], len(names), axis=0)
    after_counts = np.zeros((len(names), len(names)), dtype=int)
    for (j, i), ds in pairs.items():
        after_counts[j, i] = len(ds)
        if len(ds) >= MIN_PAIR_CYCLES:
            d = np.array(ds)
            after_mean[j, i, :2] = d[:, :2].mean(axis=0)
            after_mean[j, i, 2] = math.atan2(np.sin(d[:, 2]).mean(), np.cos(d[:, 2]).mean())
    return CoarseModels(tuple(names), mean, std, counts, float(period_s), dict(info or {}), after_mean, after_counts,
                        dict(fitted_on) if fitted_on is not None else None)


@dataclass(frozen=True)
class FitProgress:
    """Where a fit stands: cycles played and tracked so far out of those asked for."""

    played: int
    tracked: int
    target: int
    done: bool


class CoarseFitter:
    """A control-loop scheduler that plays random primitives and then fits their coarse models.

    Primitives are drawn in shuffled rounds (each round plays every primitive once, in random
    order), so that 50 cycles give each of 4 primitives 12 or 13 cycles. When the ``cycles`` have
    been played, any primitive still without ``min_tracked`` tracked cycles (tracking was lost)
    gets more, up to ``cycles`` extra in all; then the scheduler returns None and :meth:`result`
    gives the models. Records of cycles it did not ask for are ignored; all of its own are kept in
    :attr:`records`.

    Its next cycle does not depend on the record of the one playing, so it can be asked ahead
    (:class:`daisyd.control.AheadScheduler`): the cycles handed out whose records are not in yet
    (:attr:`outstanding`) count as played, and as tracked for their primitive. It is :attr:`done` only
    once every record is in (a cycle out may come back untracked and call for another); until then
    a None means "nothing more for now".
    """

    def __init__(self, library: PrimitiveLibrary, cycles: int = 50, period_s: float | None = None,
                 seed: int = 0, min_tracked: int = 1, names: Sequence[str] | None = None):
        if cycles < 1:
            raise ValueError(f"cycles must be >= 1, got {cycles}")
        self.library = library
        self.names = tuple(names) if names is not None else tuple(library.names)
        if not self.names:
            raise ValueError("the library holds no primitives to fit")
        for n in self.names:
            library[n]  # noqa: B018 - raises a clear KeyError for an unknown name
        self.cycles = cycles
        self.period_s = planning_period_of(library) if period_s is None else float(period_s)
        self.min_tracked = min_tracked
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.records: list[CycleRecord] = []
        self._round: list[str] = []
        self._done = False
        #: The primitives of the cycles handed out whose records are not in yet, oldest first.
        self._out: collections.deque[str] = collections.deque()
        self._lock = threading.Lock()

    def _tracked_counts(self) -> dict[str, int]:
        counts = dict.fromkeys(self.names, 0)
        for r in self.records:
            if r.complete and r.tracked:
                counts[r.name] += 1
        return counts

    def _next_name(self) -> str | None:
        played = len(self.records) + len(self._out)
        if played < self.cycles:
            if not self._round:
                self._round = [str(n) for n in self.rng.permutation(list(self.names))]
            return self._round.pop()
        if played >= 2 * self.cycles:
            return None
        # Those short of tracked cycles, counting the ones out as tracked: the one furthest short first
        # (ties drawn), so that no primitive waits behind another's draws until the cap.
        counts = self._tracked_counts()
        for name in self._out:
            counts[name] += 1
        short = [n for n in self.names if counts[n] < self.min_tracked]
        if not short:
            return None
        draws = self.rng.random(len(short))
        return min(zip(short, draws, strict=True), key=lambda nd: (counts[nd[0]], nd[1]))[0]

    def __call__(self, last: CycleRecord | None) -> CycleRequest | None:
        with self._lock:
            if last is not None and last.tag == FIT_TAG:
                self.records.append(last)
                if self._out:
                    self._out.popleft()
            if self._done:
                return None
            name = self._next_name()
            if name is None:
                self._done = not self._out  # with cycles out, their records may still call for more
                return None
            self._out.append(name)
            return CycleRequest(name, self.library[name], self.period_s, defaults.SAMPLES_PER_CYCLE, tag=FIT_TAG)

    @property
    def done(self) -> bool:
        return self._done

    @property
    def outstanding(self) -> int:
        """Cycles handed out whose records have not come back yet."""
        return len(self._out)

    def progress(self) -> FitProgress:
        with self._lock:
            return FitProgress(len(self.records), sum(self._tracked_counts().values()), self.cycles, self._done)

    def result(self, info: Mapping[str, Any] | None = None) -> CoarseModels:
        """The fitted models (call once :attr:`done`)."""
        with self._lock:
            meta = {"cycles_played": len(self.records), "seed": self.seed,
                    "samples": sum(len(r.samples) for r in self.records), **(info or {})}
            return fit_records(self.records, self.names, self.period_s, meta,
                               {n: fingerprint(self.library[n]) for n in self.names})


def save_models(library: PrimitiveLibrary, models: CoarseModels, directory: str) -> int:
    """Store ``models`` in ``library`` and save it as a new version under ``directory``."""
    library.sections[SECTION] = models.to_section()
    return library.save(directory)


def fit_in_sim(library: PrimitiveLibrary, cycles: int = 50, seed: int = 0, friction: float = 0.85,
               tracking_noise_m: float = 0.0, period_s: float | None = None,
               recorder: Recorder | None = None) -> CoarseModels:
    """Fit coarse models in lockstep on a private simulated Daisy (started standing at the origin);
    with ``recorder`` (:class:`daisyd.recording.Recorder`) every tick and cycle goes to its outputs."""
    from daisyd.control import ControlLoop
    from daisyd.sim.backend import PyBulletBackend, TrackerConfig

    tracker = TrackerConfig(noise_m=tracking_noise_m, noise_rad=tracking_noise_m / 2)
    backend = PyBulletBackend(friction=friction, tracker=tracker, seed=seed)
    try:
        fitter = CoarseFitter(library, cycles=cycles, period_s=period_s, seed=seed)
        loop = ControlLoop(backend, scheduler=fitter)
        if recorder is not None:
            recorder.attach(loop)
        backend.enable()
        while not fitter.done:
            if not backend.enabled:  # a backend that trips stops being asked for cycles: do not wait for ever
                raise RuntimeError("the backend disabled itself while fitting coarse models")
            loop.tick()
        backend.disable()
        return fitter.result({"backend": "pybullet", "friction": friction, "tracking_noise_m": tracking_noise_m})
    finally:
        backend.close()
