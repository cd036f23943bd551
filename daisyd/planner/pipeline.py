"""The whole method from nothing, per seed: train forward, train turn on forward's data, fit the coarse
models, walk the paper's goal tasks, and score every seed against the targets.

Per seed ``S`` everything lives in ``OUT/seed<S>/``, which is that seed's primitive library (``versions/``,
``CURRENT``) with its training runs under ``runs/`` and ``state.json``, the stages done so far:

1. ``forward``: :func:`daisyd.learning.trainer.train_primitive` on a :class:`TrainingConfig` that names
   only primitive, controller, seed, iterations (and ``prior_runs`` for the turn), so that the
   project's training defaults apply.
2. ``turn``: the same, with the seed's forward run as prior data (as the paper does), and with
   ``turn_from_forward`` one more initial candidate made from the forward gait it kept.
3. ``fit``: :func:`daisyd.planner.coarse.fit_in_sim` on the library the turn saved, stored as a new
   library version (what ``daisyd fit`` does).
4. ``goals``: :func:`daisyd.planner.runner.run_goal_episode` on each of
   :data:`daisyd.planner.experiment.TASKS`, scored as ``daisyd experiment paper`` scores them
   (:func:`~daisyd.planner.experiment.success_of`: true final distance <= 0.5 m, and for the square
   every corner passed that close), with the coarse models adapting to every cycle walked
   (:class:`daisyd.planner.adapt.AdaptConfig`'s defaults) as ``daisyd goto`` and the daemon do,
   unless the configuration says ``adapt=False`` (the models as fitted, as the paper does).

Durability: a training run resumes from its run directory (:class:`TrainingSession`); each finished
stage (and each goal task) is written to ``state.json`` atomically with a key of everything it depends
on, so a seed started again (the same command, or a retried Ray task after a worker died) skips what
is done for the same primitives and models and carries on with the rest. Training, fitting and goal
episodes are seeded, so a seed gives the same figures in-process, in a process pool, on Ray, or
resumed.

Seeds run side by side: in a local process pool (one torch thread per process) or as Ray tasks
(:func:`run_pipeline` with ``ray_address``). :func:`run_pipeline` writes ``OUT/results.json`` and
``OUT/results.md``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import operator
import os
import re
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from daisyd.learning.rewards import RewardConfig
from daisyd.learning.validation import FORWARD_SPEED_TARGET_M_S, TURN_RATE_TARGET_RAD
from daisyd.library import PrimitiveLibrary, atomic_write_text, list_versions
from daisyd.planner.adapt import AdaptConfig
from daisyd.planner.coarse import SECTION, CoarseModels, fit_in_sim, save_models
from daisyd.planner.experiment import TASKS, ExperimentConfig, success_of
from daisyd.planner.mpc import DEFAULT_SWITCH_COST_M
from daisyd.planner.runner import CONTROLLERS, run_goal_episode
from daisyd.safety import OVERSPEED_FACTOR

#: How the goal tasks are planned and scored: as ``daisyd experiment paper`` does by default.
PAPER = ExperimentConfig()
#: Format of ``state.json``; a file of another format is started afresh.
STATE_FORMAT = 1
#: Ray retries of a seed whose worker died (the retry resumes from the seed's durable state).
RAY_MAX_RETRIES = 3


@dataclass(frozen=True)
class Target:
    """One target a seed is held to: ``figure`` (a key of the seed's ``figures``) compared with ``threshold``."""

    name: str
    figure: str
    op: str  # ">=", "<", "=="
    threshold: float
    text: str

    def met(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        if self.op == ">=":
            return value >= self.threshold
        if self.op == "<":
            return value < self.threshold
        return value == self.threshold


#: The targets of the issue "Learning that works from any seed", in the order the table shows them.
TARGETS = (
    Target("forward_speed", "forward_speed_m_s", ">=", FORWARD_SPEED_TARGET_M_S, "forward >= 0.30 m/s"),
    Target("forward_drift", "forward_lateral_drift_ratio", "<", 0.10, "lateral drift < 10 %"),
    Target("forward_tilt", "forward_max_tilt_rad", "<", 0.15, "tilt < 0.15 rad"),
    Target("forward_no_falls", "forward_falls", "==", 0, "no falls walking forward"),
    Target("turn_rate", "turn_rate_rad_per_cycle", ">=", TURN_RATE_TARGET_RAD, "turn >= 0.5 rad/cycle clockwise"),
    Target("turn_on_the_spot", "turn_displacement_m_per_cycle", "<", 0.05, "turn moves the body < 0.05 m/cycle"),
    Target("joint_speeds", "peak_speed_ratio", "<", OVERSPEED_FACTOR,
           f"joint speeds under the overspeed trip ({OVERSPEED_FACTOR:g} x rating), forward and turn"),
    Target("goals_all_reached", "goals_missed", "==", 0, "every goal task reached"),
)
#: Per figure: True when a larger value is better (for the worst seed's figures).
FIGURES = {
    "forward_speed_m_s": True, "forward_lateral_drift_ratio": False, "forward_max_tilt_rad": False,
    "forward_falls": False, "turn_rate_rad_per_cycle": True, "turn_displacement_m_per_cycle": False,
    "peak_speed_ratio": False, "goals_reached": True, "goals_missed": False, "goal_final_distance_max_m": False, "goal_cycles": False,
    "samples": False, "wall_s": False, "cpu_s": False,
}


@dataclass(frozen=True)
class PipelineConfig:
    """What :func:`run_pipeline` runs for each seed.

    Iterations are of the project's default size (1,000 samples: 10 cycles of 100) unless
    ``cycles_per_iteration`` says otherwise (tiny runs for tests). ``coarse_cycles``: cycles of
    randomly chosen primitives the coarse models are fitted from. ``max_cycles``: cap per goal task.
    ``tracking_noise_m``: tracker position noise std, m (and rad for heading), while fitting and
    walking to goals. ``eval_cycles``: test cycles per evaluation (after each iteration and of the
    primitive kept). ``adapt``: the goal tasks adapt the coarse models online, as ``daisyd goto``
    and the daemon do by default. ``command``: recorded in the library's provenance only.
    """

    seeds: tuple[int, ...]
    controller: str = "sinusoid"
    #: An iteration is 1,000 training samples and 300 validation samples (a warm-up and two cycles
    #: of the mean); each primitive first validates 5 initial draws (1,500 samples), so 14 forward
    #: iterations are 19,700 samples (the target's budget: 20,000) and 10 turn iterations 14,500 (15,000).
    forward_iterations: int = 14
    turn_iterations: int = 10
    coarse_cycles: int = 50
    tasks: tuple[str, ...] = tuple(TASKS)
    max_cycles: int = PAPER.max_cycles
    tracking_noise_m: float = 0.03
    eval_cycles: int = 10
    cycles_per_iteration: int | None = None
    adapt: bool = True
    #: Forward's reward form (:attr:`~daisyd.learning.rewards.RewardConfig.forward_form`; None: the
    #: controller's own, :data:`daisyd.learning.train.FORWARD_FORM`); the rest of the rewards are the
    #: defaults.
    forward_form: str | None = None
    #: The turn's initial candidates include one made from the seed's forward gait
    #: (:func:`daisyd.learning.train.turn_from_forward`); sinusoid only.
    turn_from_forward: bool = False
    command: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "seeds", tuple(self.seeds))
        object.__setattr__(self, "tasks", tuple(self.tasks))
        if not self.seeds:
            raise ValueError("give at least one seed")
        bad = [s for s in self.seeds if not isinstance(s, int) or isinstance(s, bool) or s < 0]
        if bad:
            raise ValueError(f"seeds must be whole numbers >= 0, got {bad}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds repeat: {list(self.seeds)}")
        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; choose from {', '.join(CONTROLLERS)}")
        if not self.tasks:
            raise ValueError("give at least one goal task")
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown or len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"unknown or repeated tasks {unknown or list(self.tasks)}; tasks: {list(TASKS)}")
        for name in ("forward_iterations", "turn_iterations", "coarse_cycles", "max_cycles", "eval_cycles"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        RewardConfig(forward_form=self.forward_form)  # refuses an unknown form here, not in a worker
        if self.turn_from_forward and self.controller != "sinusoid":
            raise ValueError("turn_from_forward makes a sinusoid turn: for the sinusoid controller only")
        if self.cycles_per_iteration is not None and self.cycles_per_iteration < 1:
            raise ValueError(f"cycles_per_iteration must be >= 1, got {self.cycles_per_iteration}")
        if not (math.isfinite(self.tracking_noise_m) and self.tracking_noise_m >= 0):
            raise ValueError(f"tracking noise must be finite and >= 0 m, got {self.tracking_noise_m}")

    def training_config(self, primitive: str, seed: int, prior_runs: Sequence[str] = (),
                        init_gait: Sequence[float] | None = None) -> Any:
        """The :class:`~daisyd.learning.train.TrainingConfig` of ``primitive``'s run: everything not
        named here is the project's default."""
        from daisyd.learning.train import TrainingConfig

        iterations = self.forward_iterations if primitive == "forward" else self.turn_iterations
        extra: dict[str, Any] = {} if self.cycles_per_iteration is None else {
            "cycles_per_iteration": self.cycles_per_iteration}
        if init_gait is not None:
            extra["init_gait"] = tuple(init_gait)
        return TrainingConfig(primitive=primitive, controller=self.controller, seed=seed, iterations=iterations,
                              prior_runs=tuple(prior_runs), rewards=RewardConfig(forward_form=self.forward_form),
                              **extra)


def processor() -> str:
    """The processor and torch's CPU kernels this process trains on. Runs of one seed have parted
    between machine starts (another processor's kernels round otherwise), so a result says where
    its runs were trained."""
    import platform

    import torch

    info: dict[str, str] = {}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    name = info.get("model name") or platform.processor() or platform.machine()
    family = f" (family {info['cpu family']} model {info.get('model', '?')})" if "cpu family" in info else ""
    return f"{name}{family}, torch {torch.__version__} {torch.backends.cpu.get_cpu_capability()}"


def seed_dir(out: str | os.PathLike[str], seed: int) -> Path:
    """``OUT/seed<S>``: the seed's library, its runs and its ``state.json``."""
    return Path(out) / f"seed{seed}"


def _key(*parts: Any) -> str:
    """A digest of JSON-able ``parts``: what a stage's result depends on."""
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


class SeedState:
    """``state.json`` of a seed: each stage done, with the key it was done for. Saved atomically."""

    def __init__(self, directory: Path, controller: str):
        self.path = directory / "state.json"
        self.data: dict[str, Any] = {"format": STATE_FORMAT, "controller": controller, "stages": {}}
        if self.path.exists():
            saved = json.loads(self.path.read_text())
            if saved.get("format") == STATE_FORMAT:
                if saved.get("controller") != controller:
                    raise ValueError(f"{directory} holds a {saved.get('controller')} pipeline, not {controller}; "
                                     "use another output directory")
                self.data = saved

    def get(self, stage: str, key: Any, same: Callable[[Any, Any], bool] = operator.eq) -> dict[str, Any] | None:
        """The result ``stage`` was done with, if it was done for ``key`` (``same(saved key, key)``)."""
        entry = self.data["stages"].get(stage)
        if entry is None or not same(entry.get("key"), key):
            return None
        result: dict[str, Any] = entry["result"]
        return result

    def put(self, stage: str, key: Any, result: dict[str, Any]) -> None:
        self.data["stages"][stage] = {"key": key, "result": result}
        atomic_write_text(self.path, json.dumps(self.data, indent=1))


def _log_stderr(message: str) -> None:
    print(f"daisyd pipeline: {message}", file=sys.stderr, flush=True)


def _same_training(saved: Any, key: Mapping[str, Any]) -> bool:
    """Whether a training stage saved with key ``saved`` was done for ``key``: the same configuration
    (read back as a :class:`TrainingConfig`, so that a field added since with its default still
    matches) after the same earlier stage, the kept iteration chosen by the same rule
    (:data:`daisyd.learning.validation.SELECTION`; under another, the finished run chooses again)."""
    from daisyd.learning.train import TrainingConfig

    if not isinstance(saved, Mapping) or saved.get("after") != key["after"] or \
            saved.get("selection") != key["selection"]:
        return False
    try:
        return bool(TrainingConfig.from_json(saved["config"]) == TrainingConfig.from_json(key["config"]))
    except (KeyError, TypeError, ValueError):
        return False


def _train(cfg: PipelineConfig, lib: Path, state: SeedState, primitive: str, seed: int, ran: list[str],
           log: Callable[[str], None], prior_runs: Sequence[str] = (), after: Any = None,
           init_gait: Sequence[float] | None = None) -> dict[str, Any]:
    """Train ``primitive`` (or resume its run), unless ``state`` holds it done with the same
    configuration after the same earlier stage (``after``). Returns the stage's result."""
    from daisyd.learning.evaluate import evaluate_primitive
    from daisyd.learning.trainer import train_primitive
    from daisyd.learning.validation import SELECTION

    config = cfg.training_config(primitive, seed, prior_runs, init_gait)
    key = {"config": config.to_json(), "after": after, "selection": SELECTION}
    done = state.get(primitive, key, _same_training)
    if done is not None and done["version"] in list_versions(lib):
        return done

    def evaluator(p: Any) -> dict[str, Any]:
        return evaluate_primitive(p, config.test_period_s, cycles=cfg.eval_cycles, seed=seed).to_json()

    def progress(p: Any) -> None:
        if p.event == "update":
            log(f"seed {seed} {primitive} iteration {p.iteration}/{p.iterations}, {p.samples} samples")

    log(f"seed {seed}: training {primitive} ({cfg.controller}, {config.iterations} iterations)")
    r = train_primitive(lib, config, command=cfg.command, on_progress=progress, evaluator=evaluator,
                        eval_cycles=cfg.eval_cycles)
    if not r.finished:
        raise RuntimeError(f"seed {seed}: the {primitive} run in {r.run_dir} stopped before its end")
    session_wall = float(r.curve[-1].get("wall_s", 0.0)) if r.curve else 0.0
    result = {"eval": r.final_eval, "samples": r.samples, "prior_samples": r.prior_samples,
              "version": r.version, "iteration": r.exported_iteration, "selected_by": r.selected_by,
              "run_dir": str(r.run_dir), "wall_s": round(max(r.wall_s, session_wall), 1),
              "cpu_s": r.curve[-1].get("cpu_s") if r.curve else None, "processor": processor()}
    state.put(primitive, key, result)
    ran.append(primitive)
    return result


def run_seed(cfg: PipelineConfig, out: str | os.PathLike[str], seed: int,
             log: Callable[[str], None] = _log_stderr) -> dict[str, Any]:
    """Everything for one seed in ``OUT/seed<S>`` (see the module docstring); returns its row of
    ``results.json`` (figures at the test period; distances m, rates rad/cycle, times s)."""
    import torch

    from daisyd.learning.trainer import forward_runs

    torch.set_num_threads(1)
    lib = seed_dir(out, seed).resolve()
    lib.mkdir(parents=True, exist_ok=True)
    state = SeedState(lib, cfg.controller)
    ran: list[str] = []

    forward = _train(cfg, lib, state, "forward", seed, ran, log)
    gait = None
    if cfg.turn_from_forward:
        from daisyd.learning.train import turn_from_forward

        gait = turn_from_forward(PrimitiveLibrary.load(lib, version=forward["version"])["forward"])
    turn = _train(cfg, lib, state, "turn", seed, ran, log, forward_runs(lib),
                  after={"forward_version": forward["version"], "forward_samples": forward["samples"]},
                  init_gait=gait)

    trained = PrimitiveLibrary.load(lib, version=turn["version"])
    fit_key = _key("fit", trained.to_json()["primitives"], cfg.coarse_cycles, seed, cfg.tracking_noise_m)
    fit = state.get("fit", fit_key)
    if fit is None or fit["version"] not in list_versions(lib):
        log(f"seed {seed}: fitting coarse models from {cfg.coarse_cycles} cycles")
        t0, c0 = time.perf_counter(), time.process_time()
        models = fit_in_sim(trained, cycles=cfg.coarse_cycles, seed=seed, tracking_noise_m=cfg.tracking_noise_m)
        version = save_models(trained, models, str(lib))
        fit = {"version": version, "samples": int(models.info.get("samples", 0)),
               "cycles": int(models.counts.sum()), "wall_s": round(time.perf_counter() - t0, 1),
               "cpu_s": round(time.process_time() - c0, 1),
               "means": {n: models.mean[i].round(4).tolist() for i, n in enumerate(models.names)}}
        state.put("fit", fit_key, fit)
        ran.append("fit")

    library = PrimitiveLibrary.load(lib, version=fit["version"])
    models = CoarseModels.from_library(library)
    goals = []
    for task in cfg.tasks:
        goal_key = _key("goal", fit_key, fit["version"], library.sections[SECTION], TASKS[task],
                        cfg.tracking_noise_m, cfg.max_cycles, seed, PAPER.success_m, PAPER.tolerance_m,
                        PAPER.horizon, PAPER.orientation_weight, PAPER.progress_weight, PAPER.coarse_context,
                        DEFAULT_SWITCH_COST_M, "switch cost: reversing a turn",
                        asdict(AdaptConfig()) if cfg.adapt else None)
        goal = state.get(f"goal:{task}", goal_key)
        if goal is None:
            log(f"seed {seed}: goal task {task}")
            t0, c0 = time.perf_counter(), time.process_time()
            r = run_goal_episode(library, models, TASKS[task], tracking_noise_m=cfg.tracking_noise_m,
                                 max_cycles=cfg.max_cycles, seed=seed, horizon=PAPER.horizon,
                                 tolerance_m=PAPER.tolerance_m, orientation_weight=PAPER.orientation_weight,
                                 progress_weight=PAPER.progress_weight, context=PAPER.coarse_context,
                                 adapt=AdaptConfig() if cfg.adapt else None)
            goal = {"goal": task,
                    "reached": success_of(r.final_distance_m, r.waypoint_distances_m, PAPER.success_m),
                    "final_distance_m": round(r.final_distance_m, 4),
                    "waypoint_distances_m": [round(d, 4) for d in r.waypoint_distances_m],
                    "cycles": r.cycles, "state": r.state, "reason": r.reason,
                    "wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(time.process_time() - c0, 1)}
            state.put(f"goal:{task}", goal_key, goal)
            ran.append(f"goal:{task}")
        goals.append(goal)

    samples = {"forward": forward["samples"], "turn": turn["samples"], "coarse_models": fit["samples"]}
    wall = forward["wall_s"] + turn["wall_s"] + fit["wall_s"] + sum(g["wall_s"] for g in goals)
    # None where a stage was done before its CPU time was counted.
    stage_cpu: list[float | None] = [stage.get("cpu_s") for stage in (forward, turn, fit, *goals)]
    known = [float(c) for c in stage_cpu if c is not None]
    cpu = round(math.fsum(known), 1) if len(known) == len(stage_cpu) else None
    row: dict[str, Any] = {
        "seed": seed, "controller": cfg.controller, "forward": forward["eval"], "turn": turn["eval"],
        "goals": goals, "samples": sum(samples.values()), "samples_by_part": samples, "wall_s": round(wall, 1),
        "cpu_s": cpu,
        "library": str(lib), "library_version": fit["version"],
        "kept_iterations": {"forward": forward["iteration"], "turn": turn["iteration"]},
        "selected_by": {"forward": forward["selected_by"], "turn": turn["selected_by"]},
        "ran": ran,
        "processor": {"forward": forward.get("processor"), "turn": turn.get("processor")},
    }
    row["figures"] = seed_figures(row)
    row["targets"] = {t.name: t.met(row["figures"][t.figure]) for t in TARGETS}
    row["targets"]["all"] = all(row["targets"].values())
    log(f"seed {seed}: done ({', '.join(ran) or 'all stages already done'})")
    return row


def seed_figures(row: Mapping[str, Any]) -> dict[str, float]:
    """The figures the targets and the summary read from a seed's row (test period; m/s, rad, m, counts, s)."""
    fwd, turn, goals = row["forward"], row["turn"], row["goals"]
    reached = sum(bool(g["reached"]) for g in goals)
    return {
        "forward_speed_m_s": float(fwd["speed_m_s"]),
        "forward_lateral_drift_ratio": float(fwd["lateral_drift_ratio"]),
        "forward_max_tilt_rad": float(fwd["max_tilt_rad"]),
        "forward_falls": float(fwd["falls"]),
        "turn_rate_rad_per_cycle": -float(turn["heading_change_rad_per_cycle"]),
        "turn_displacement_m_per_cycle": float(turn["displacement_m_per_cycle"]),
        "peak_speed_ratio": _fastest(fwd, turn),
        "goals_reached": float(reached),
        "goals_missed": float(len(goals) - reached),
        "goal_final_distance_max_m": max(float(g["final_distance_m"]) for g in goals),
        "goal_cycles": float(sum(int(g["cycles"]) for g in goals)),
        "samples": float(row["samples"]),
        "wall_s": float(row["wall_s"]),
        "cpu_s": math.nan if row.get("cpu_s") is None else float(row["cpu_s"]),
    }


def _fastest(*figures: Mapping[str, Any]) -> float:
    """The largest ``peak_speed_ratio`` of evaluation ``figures``; NaN (the target not met) where one
    was made before the joints' speed was measured."""
    peaks = [float(f.get("peak_speed_ratio", math.nan)) for f in figures]
    return math.nan if any(math.isnan(p) for p in peaks) else max(peaks)


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Across seeds: how many reached every goal task, each target per seed, each figure's worst seed
    and median, and the worst seed (fewest targets met, then fewest goals, then the slowest forward)."""
    seeds = [r["seed"] for r in rows]
    targets = {}
    for t in TARGETS:
        per_seed = {str(r["seed"]): bool(r["targets"][t.name]) for r in rows}
        targets[t.name] = {"target": t.text, "per_seed": per_seed, "met": sum(per_seed.values())}
    worst, median = {}, {}
    for name, higher_better in FIGURES.items():
        values = [(r["figures"][name], r["seed"]) for r in rows]
        # A non-finite figure (a drift ratio of a gait that did not move) counts as the worst.
        def badness(v: tuple[float, int], hb: bool = higher_better) -> float:
            return math.inf if not math.isfinite(v[0]) else (-v[0] if hb else v[0])

        value, seed = max(values, key=badness)
        worst[name] = {"seed": seed, "value": value}
        median[name] = float(np.median([v for v, _ in values]))
    worst_row = min(rows, key=lambda r: (sum(r["targets"][t.name] for t in TARGETS), r["figures"]["goals_reached"],
                                         r["figures"]["forward_speed_m_s"]))
    return {
        "seeds": seeds,
        "seeds_all_reached": sum(bool(r["targets"]["goals_all_reached"]) for r in rows),
        "seeds_all_targets": sum(bool(r["targets"]["all"]) for r in rows),
        "targets": targets,
        "worst": worst,
        "worst_seed": {"seed": worst_row["seed"], "figures": worst_row["figures"],
                       "targets_met": sum(worst_row["targets"][t.name] for t in TARGETS)},
        "median": median,
    }


def finite_json(value: Any) -> Any:
    """``value`` with every non-finite float as None, so that the JSON is strict."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_json(v) for v in value]
    return value


def _forward_form_of(cfg: Mapping[str, Any]) -> str:
    """The forward form a pipeline's configuration trained with: named, the controller's own where it
    named none, drift in results written before the form could be chosen."""
    from daisyd.learning.train import FORWARD_FORM

    form = cfg.get("forward_form", "drift")
    return str(form) if form is not None else FORWARD_FORM[cfg["controller"]]


def _fmt(v: float, spec: str) -> str:
    return format(v, spec) if math.isfinite(v) else "n/a"


def markdown_table(results: Mapping[str, Any]) -> str:
    """``results.md``: one row per seed, then the median and the worst value of each column."""
    cfg, rows, summary = results["config"], results["seeds"], results["summary"]
    n_tasks = len(cfg["tasks"])
    head = ("| seed | samples | wall (s) | CPU (s) | forward (m/s) | drift (%) | tilt (rad) | falls | turn (rad/cycle) | "
            "turn motion (m/cycle) | peak joint speed (x rating) | goals reached | cycles | targets met |")

    def line(label: str, f: Mapping[str, float], met: str) -> str:
        return (f"| {label} | {f['samples']:,.0f} | {f['wall_s']:.0f} | {_fmt(f['cpu_s'], '.0f')} | {_fmt(f['forward_speed_m_s'], '.3f')} | "
                f"{_fmt(100 * f['forward_lateral_drift_ratio'], '.1f')} | "
                f"{_fmt(f['forward_max_tilt_rad'], '.3f')} | {f['forward_falls']:.0f} | "
                f"{_fmt(f['turn_rate_rad_per_cycle'], '.3f')} | {_fmt(f['turn_displacement_m_per_cycle'], '.3f')} | "
                f"{_fmt(f['peak_speed_ratio'], '.2f')} | {f['goals_reached']:.0f}/{n_tasks} | {f['goal_cycles']:.0f} | {met} |")

    def nums(f: Mapping[str, Any]) -> dict[str, float]:
        return {k: (math.nan if v is None else float(v)) for k, v in f.items()}

    lines = [
        "# The pipeline from scratch (simulation)", "",
        f"Controller {cfg['controller']}; per seed: forward {cfg['forward_iterations']} iterations "
        f"({_forward_form_of(cfg)} reward form), turn "
        f"{'(one initial candidate made from the forward gait) ' if cfg.get('turn_from_forward') else ''}"
        f"{cfg['turn_iterations']} iterations on the forward run's data, coarse models from {cfg['coarse_cycles']} "
        f"cycles, then {n_tasks} goal tasks ({', '.join(cfg['tasks'])}) with tracker noise {cfg['tracking_noise_m']} "
        f"m / rad, at most {cfg['max_cycles']} cycles each, the coarse models "
        f"{'adapting to every cycle walked' if cfg.get('adapt') else 'as fitted'}; success = true final distance <= {PAPER.success_m} m "
        f"(square: every corner too). Figures at the {results['test_period_s']} s test cycle.", "",
        head, "|" + "---|" * 14,
    ]
    for r in rows:
        met = sum(r["targets"][t.name] for t in TARGETS)
        lines.append(line(str(r["seed"]), nums(r["figures"]), f"{met}/{len(TARGETS)}"))
    lines.append(line("median", nums(summary["median"]), ""))
    lines.append(line("worst", nums({k: w["value"] for k, w in summary["worst"].items()}), ""))
    lines += ["", f"Seeds that reached every goal task: {summary['seeds_all_reached']}/{len(rows)}; "
              f"that met every target: {summary['seeds_all_targets']}/{len(rows)}.", "",
              "| target | seeds meeting it |", "|---|---|"]
    for t in TARGETS:
        entry = summary["targets"][t.name]
        missed = [s for s, ok in entry["per_seed"].items() if not ok]
        lines.append(f"| {t.text} | {entry['met']}/{len(rows)}" + (f" (missed: {', '.join(missed)})" if missed else "")
                     + " |")
    lines += ["", f"Wall time of this command: {results['wall_s']:.0f} s ({results['execution']}).", ""]
    trained_on = sorted({p for r in rows for p in (r.get("processor") or {}).values() if p})
    if trained_on:
        lines += [f"Trained on: {'; '.join(trained_on)}.", ""]
    return "\n".join(lines)


_HOST_PORT = re.compile(r"^(ray://)?(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.-]+):(\d{1,5})$")


def check_ray_address(address: str) -> str:
    """``address`` if Ray can be asked to connect to it: ``auto``, ``local``, ``HOST:PORT`` or
    ``ray://HOST:PORT``; ValueError otherwise."""
    if address in ("auto", "local"):
        return address
    m = _HOST_PORT.match(address)
    if m is None or not 1 <= int(m.group(3)) <= 65535:
        raise ValueError(f"Ray address {address!r} is not auto, local, HOST:PORT or ray://HOST:PORT")
    return address


def probe_ray_address(address: str, timeout_s: float = 5.0) -> None:
    """ValueError unless something accepts TCP connections at ``address``'s HOST:PORT within
    ``timeout_s`` (s): ``ray.init`` itself retries an unreachable address for many minutes."""
    import socket

    m = _HOST_PORT.match(check_ray_address(address))
    if m is None:  # auto or local: Ray answers those at once
        return
    host = m.group(2).strip("[]")
    try:
        socket.create_connection((host, int(m.group(3))), timeout=timeout_s).close()
    except OSError as e:
        raise ValueError(f"no Ray cluster answers at {address}: {e}") from None


def default_workers() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _run_pool(cfg: PipelineConfig, out: Path, workers: int, log: Callable[[str], None],
              done: Callable[[dict[str, Any]], None]) -> list[dict[str, Any]]:
    if workers == 1 or len(cfg.seeds) == 1:
        rows = []
        for s in cfg.seeds:
            rows.append(run_seed(cfg, out, s, log))
            done(rows[-1])
        return rows
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: a fresh interpreter per worker, so no torch or PyBullet state is inherited through fork.
    with ProcessPoolExecutor(max_workers=min(workers, len(cfg.seeds)),
                             mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_seed, cfg, out, s, log): s for s in cfg.seeds}
        by_seed = {}
        for f in as_completed(futures):
            by_seed[futures[f]] = f.result()
            done(by_seed[futures[f]])
    return [by_seed[s] for s in cfg.seeds]


@contextlib.contextmanager
def _ray_connection(address: str) -> Iterator[Any]:
    """Ray, connected to ``address`` for the block (and shut down after it), or the connection this
    process already has (kept)."""
    try:
        import ray
    except ImportError:
        raise ValueError("--ray needs Ray: pip install 'daisyd[ray]'") from None
    if ray.is_initialized():
        yield ray
        return
    probe_ray_address(address)
    try:
        ray.init(address=address)
    except (ConnectionError, RuntimeError, TimeoutError) as e:
        raise ValueError(f"cannot connect to the Ray cluster at {address!r}: {e}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _run_ray(ray: Any, cfg: PipelineConfig, out: Path, log: Callable[[str], None],
             done: Callable[[dict[str, Any]], None]) -> list[dict[str, Any]]:
    # A worker that dies (killed, out of memory, node lost) is retried; the retry resumes the seed
    # from its durable state. An error raised by the seed's own code is not retried.
    task = ray.remote(num_cpus=1, max_retries=RAY_MAX_RETRIES)(run_seed)
    refs = {task.remote(cfg, str(out), s, log): s for s in cfg.seeds}
    by_seed: dict[int, dict[str, Any]] = {}
    pending = list(refs)
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        for ref in ready:
            by_seed[refs[ref]] = ray.get(ref)
            done(by_seed[refs[ref]])
    return [by_seed[s] for s in cfg.seeds]


def run_pipeline(cfg: PipelineConfig, out: str | os.PathLike[str], *, workers: int | None = None,
                 ray_address: str | None = None, log: Callable[[str], None] = _log_stderr) -> dict[str, Any]:
    """Run every seed of ``cfg`` under ``out`` and write ``out/results.json`` and ``out/results.md``.

    Seeds run in a local process pool of ``workers`` processes (default: the cores this process may
    use; one worker, or one seed, runs in this process), or, with ``ray_address``, as Ray tasks
    (``ray.init(address=...)``; a process already connected to Ray keeps its connection). On a
    cluster ``out`` must be a directory every node sees at the same path. Returns the results:
    ``{"config", "seeds": [row per seed], "summary", "wall_s", ...}`` (non-finite figures as None).
    """
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if ray_address is not None:
        check_ray_address(ray_address)
    t0 = time.perf_counter()

    def done(row: dict[str, Any]) -> None:
        f = row["figures"]
        log(f"seed {row['seed']}: forward {_fmt(f['forward_speed_m_s'], '.3f')} m/s, turn "
            f"{_fmt(f['turn_rate_rad_per_cycle'], '.3f')} rad/cycle, goals {f['goals_reached']:.0f}/{len(cfg.tasks)}")

    root = Path(out).resolve()
    if ray_address is not None:
        with _ray_connection(ray_address) as ray:
            root.mkdir(parents=True, exist_ok=True)
            rows = _run_ray(ray, cfg, root, log, done)
        execution = f"Ray at {ray_address}"
    else:
        root.mkdir(parents=True, exist_ok=True)
        n = workers or default_workers()
        rows = _run_pool(cfg, root, n, log, done)
        execution = f"{min(n, len(cfg.seeds))} local process(es)"
    results = {
        "config": {k: v for k, v in asdict(cfg).items() if k != "command"},
        "test_period_s": rows[0]["forward"]["period_s"],
        "targets": {t.name: t.text for t in TARGETS},
        "seeds": rows,
        "summary": summarise(rows),
        "wall_s": round(time.perf_counter() - t0, 1),
        "execution": execution,
    }
    results = finite_json(results)
    atomic_write_text(root / "results.json", json.dumps(results, indent=1))
    atomic_write_text(root / "results.md", markdown_table(results))
    return results
