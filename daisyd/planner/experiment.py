"""The paper's simulation experiments: goals far from the training data, for the hierarchy and for PETS.

Tasks (from the origin, facing +x): the goals (5, 0) (5, 5) (0, 5) (-5, 5) (-5, 0); the waypoint
square (0, 4) (-4, 4) (-4, 0); and a goal 12 m away. Methods:

* ``hierarchy_sinusoid`` / ``hierarchy_nn``: MPC over the library's primitives (coarse models, H = 3).
* ``pets``: PETS trained in its own loop on the goal (5, 0), then sent to every task.
* ``pets_sac``: PETS trained on the SAC runs' data (the primitives' training samples).

Every method runs every task for each seed with the tracker's noise on. A task succeeds when the
true body ends within ``success_m`` (0.5 m) of its last waypoint (and, for the square, came that
close to every corner). :func:`run_paper` writes ``results.json``, ``results.md`` (the table) and
trajectory plots, and reports progress through a callback (the command shows a tqdm bar).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from daisyd import defaults
from daisyd.library import FORWARD, PrimitiveLibrary
from daisyd.planner.coarse import SECTION, CoarseModels, fit_in_sim
from daisyd.planner.mpc import DEFAULT_PROGRESS_WEIGHT
from daisyd.planner.runner import run_goal_episode

TASKS: dict[str, list[tuple[float, float]]] = {
    "goal_5_0": [(5.0, 0.0)],
    "goal_5_5": [(5.0, 5.0)],
    "goal_0_5": [(0.0, 5.0)],
    "goal_-5_5": [(-5.0, 5.0)],
    "goal_-5_0": [(-5.0, 0.0)],
    "square": [(0.0, 4.0), (-4.0, 4.0), (-4.0, 0.0)],
    "goal_12m": [(12.0 / math.sqrt(2), 12.0 / math.sqrt(2))],
}
METHODS = ("hierarchy_sinusoid", "hierarchy_nn", "pets", "pets_sac")
#: The goal PETS trains on in its own loop (the paper trains it on one goal and tests on the others).
PETS_TRAIN_GOAL = (5.0, 0.0)


@dataclass(frozen=True)
class ExperimentConfig:
    """What to run. Cycle and step caps are per task; PETS' step is ``pets.action_repeat`` ticks (0.2 s)."""

    seeds: tuple[int, ...] = (0, 1, 2)
    tasks: tuple[str, ...] = tuple(TASKS)
    methods: tuple[str, ...] = METHODS
    tracking_noise_m: float = 0.03
    success_m: float = 0.5
    tolerance_m: float = 0.3
    horizon: int = defaults.PLANNER_HORIZON
    orientation_weight: float = 0.0
    progress_weight: float = DEFAULT_PROGRESS_WEIGHT
    coarse_context: bool = False
    max_cycles: int = 120
    #: PETS own-loop transitions; None gives PETS the robot time the sinusoid hierarchy's library
    #: and coarse models took to learn (the paper: "the same amount of data").
    pets_budget: int | None = None
    pets_trial_steps: int = 100
    pets_random_steps: int = 50
    pets_max_steps: int = 150
    pets_stall_steps: int = 40
    pets_sac_stride: int = 10
    coarse_cycles: int = 50

    def __post_init__(self) -> None:
        unknown = [t for t in self.tasks if t not in TASKS] + [m for m in self.methods if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown tasks or methods {unknown}; tasks: {list(TASKS)}, methods: {list(METHODS)}")
        if not self.seeds:
            raise ValueError("give at least one seed")


@dataclass
class Episode:
    """One method on one task and seed."""

    method: str
    task: str
    seed: int
    success: bool
    final_distance_m: float
    waypoint_distances_m: list[float]
    cycles: int | None
    steps: int | None
    robot_time_s: float
    wall_s: float
    #: True (x, y): every 0.1 s for the hierarchy, every step for PETS.
    path: list[tuple[float, float]]
    fell: bool = False
    note: str = ""
    #: How the hierarchy's run ended (``GoalStatus.state``: arrived, gave_up, stuck, diverging); "" for PETS.
    state: str = ""


@dataclass
class MethodInfo:
    """How a method was trained: samples and robot time (s) spent learning, and where they came from."""

    method: str
    samples: int | None
    robot_time_s: float | None
    source: str
    details: dict[str, Any] = field(default_factory=dict)
    available: bool = True


def success_of(final_m: float, waypoint_m: Sequence[float], success_m: float) -> bool:
    return final_m <= success_m and all(d <= success_m for d in waypoint_m)


def hierarchy_budget(library: PrimitiveLibrary, models: CoarseModels) -> tuple[int | None, float | None, dict[str, Any]]:
    """Samples behind a library (its primitives' training runs and the coarse-model cycles) and the
    robot time they took, from its provenance."""
    samples, seconds, parts = 0, 0.0, {}
    timing = library.sections.get("timing", {})
    train_period = float(timing.get("train_period_s", defaults.TRAIN_PERIOD_S)) if isinstance(timing, dict) \
        else defaults.TRAIN_PERIOD_S
    prior = 0
    for name, prov in library.provenance.items():
        if isinstance(prov, dict) and isinstance(prov.get("samples"), int):
            samples += prov["samples"]
            seconds += prov["samples"] * train_period / defaults.SAMPLES_PER_CYCLE
            parts[name] = prov["samples"]
            prior = max(prior, int(prov.get("prior_samples") or 0))
    # Turn learns from the forward run's samples too; the forward run may have gone on past the
    # iteration whose primitive the library keeps: those samples count as well.
    beyond = prior - int(parts.get(FORWARD, 0))
    if beyond > 0:
        samples += beyond
        seconds += beyond * train_period / defaults.SAMPLES_PER_CYCLE
        parts["forward_run_beyond_the_kept_iteration"] = beyond
    coarse = models.info.get("samples")
    if isinstance(coarse, int):
        samples += coarse
        seconds += coarse * models.period_s / defaults.SAMPLES_PER_CYCLE
        parts["coarse_models"] = coarse
    if not parts:
        return None, None, {}
    return samples, seconds, parts


def find_sac_runs(library_dirs: Sequence[Path]) -> list[Path]:
    """SAC run directories that trained the given libraries: those named in each primitive's provenance
    (``run_dir``) and any ``LIBRARY/runs/*``, where their ``samples.sqlite`` is still on disk."""
    runs: list[Path] = []
    for d in library_dirs:
        found = [p.parent for p in (d / "runs").glob("*/samples.sqlite")]
        library = PrimitiveLibrary.load(d)
        for prov in library.provenance.values():
            if isinstance(prov, dict) and isinstance(prov.get("run_dir"), str):
                found.append(Path(prov["run_dir"]))
        runs += [r for r in found if (r / "samples.sqlite").exists()]
    return sorted({r.resolve() for r in runs})


def matched_pets_budget(cfg: ExperimentConfig, libraries: dict[str, Path | None], infos: dict[str, MethodInfo],
                        step_s: float) -> int:
    """PETS steps of ``step_s`` that take as much robot time as the sinusoid hierarchy took to learn."""
    info = infos.get("hierarchy_sinusoid")
    seconds = info.robot_time_s if info is not None else None
    if seconds is None:
        lib_dir = libraries.get("sinusoid")
        if lib_dir is None:
            raise ValueError("PETS' budget matches the sinusoid hierarchy's: give its library or a PETS budget")
        library = PrimitiveLibrary.load(lib_dir)
        seconds = hierarchy_budget(library, _models_for(library, cfg, cfg.seeds[0])[0])[1]
        if seconds is None:
            raise ValueError(f"{lib_dir} records no training samples: give a PETS budget")
    return max(cfg.pets_random_steps + 1, round(seconds / step_s))


def _models_for(library: PrimitiveLibrary, cfg: ExperimentConfig, seed: int) -> tuple[CoarseModels, str]:
    """The library's saved models (refused when stale: ``CoarseModels.from_library``), or models fitted now."""
    if SECTION in library.sections:
        return CoarseModels.from_library(library), f"saved in library version {library.version}"
    return (fit_in_sim(library, cycles=cfg.coarse_cycles, seed=seed, tracking_noise_m=cfg.tracking_noise_m),
            f"fitted for this run from {cfg.coarse_cycles} cycles (seed {seed})")


def run_paper(cfg: ExperimentConfig, out: Path, libraries: dict[str, Path | None], *,
              sac_runs: Sequence[Path] = (), pets_config: Any = None, merge: bool = False,
              progress: Callable[[str], None] | None = None, total: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Run every method on every task and seed; write results.json, results.md and plots under ``out``.

    With ``merge``, the methods of an earlier ``results.json`` in ``out`` that this run does not run are
    kept beside the new ones (the seeds, tasks and tracker noise must be the same)."""
    import torch

    from daisyd.planner.pets import (
        PETSConfig,
        PETSModel,
        run_pets_episode,
        sac_run_budget,
        train_own_loop,
        transitions_from_sac_runs,
    )

    for method in cfg.methods:
        # Refuse a library with stale coarse models now, not after the methods before it have run.
        lib_dir = libraries.get(method.split("_", 1)[1]) if method.startswith("hierarchy") else None
        if lib_dir is not None:
            library = PrimitiveLibrary.load(lib_dir)
            if SECTION in library.sections:
                CoarseModels.from_library(library)
    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    if merge:
        _earlier_results(out, cfg)  # fail now, not after hours, if the earlier results do not fit
    pcfg: PETSConfig = pets_config or PETSConfig()
    step_s = pcfg.action_repeat / defaults.SIM_RATE_HZ
    episodes: list[Episode] = []
    infos: dict[str, MethodInfo] = {}
    n_eps = len(cfg.methods) * len(cfg.tasks) * len(cfg.seeds)
    if total is not None:
        total(n_eps)
    tick = progress or (lambda _: None)
    t_start = time.perf_counter()

    for method in cfg.methods:
        if method.startswith("hierarchy"):
            controller = method.split("_", 1)[1]
            lib_dir = libraries.get(controller)
            if lib_dir is None:
                infos[method] = MethodInfo(method, None, None, f"no {controller} library given", available=False)
                for _ in range(len(cfg.tasks) * len(cfg.seeds)):
                    tick(f"{method}: skipped")
                continue
            library = PrimitiveLibrary.load(lib_dir)
            models, models_note = _models_for(library, cfg, cfg.seeds[0])
            samples, seconds, parts = hierarchy_budget(library, models)
            infos[method] = MethodInfo(method, samples, seconds, f"{lib_dir} version {library.version}",
                                       {"coarse_models": models_note, "samples_by_part": parts,
                                        "coarse_means": {n: models.mean[i].round(4).tolist()
                                                         for i, n in enumerate(models.names)}})
            for seed in cfg.seeds:
                for task in cfg.tasks:
                    t0 = time.perf_counter()
                    r = run_goal_episode(library, models, TASKS[task], tracking_noise_m=cfg.tracking_noise_m,
                                         max_cycles=cfg.max_cycles, seed=seed, horizon=cfg.horizon,
                                         tolerance_m=cfg.tolerance_m, orientation_weight=cfg.orientation_weight,
                                         progress_weight=cfg.progress_weight, context=cfg.coarse_context)
                    episodes.append(Episode(method, task, seed,
                                            success_of(r.final_distance_m, r.waypoint_distances_m, cfg.success_m),
                                            r.final_distance_m, r.waypoint_distances_m, r.cycles, None,
                                            r.cycles * models.period_s, time.perf_counter() - t0, r.fine_path,
                                            note=r.reason, state=r.state))
                    tick(f"{method} {task} seed {seed}: {r.final_distance_m:.2f} m")
        elif method == "pets_sac" and not sac_runs:
            infos[method] = MethodInfo(method, None, None, "no SAC run data found", available=False)
            for _ in range(len(cfg.tasks) * len(cfg.seeds)):
                tick(f"{method}: skipped")
        else:
            sac_data = transitions_from_sac_runs(sac_runs, cfg.pets_sac_stride) if method == "pets_sac" else None
            per_seed: dict[str, Any] = {}
            if method == "pets":
                budget = cfg.pets_budget or matched_pets_budget(cfg, libraries, infos, step_s)
            for seed in cfg.seeds:
                seeded = replace(pcfg, seed=seed)
                if method == "pets":
                    model, own = train_own_loop(seeded, PETS_TRAIN_GOAL, budget,
                                                trial_steps=cfg.pets_trial_steps, random_steps=cfg.pets_random_steps,
                                                tracking_noise_m=cfg.tracking_noise_m)
                    per_seed[str(seed)] = {"samples": own.samples, "trials": own.trials,
                                           "trial_final_distances_m": own.trial_distances_m,
                                           "train_wall_s": round(own.wall_s, 1)}
                    pets_samples = own.samples
                else:
                    assert sac_data is not None
                    model = PETSModel(seeded)
                    model.train(sac_data)
                    pets_samples = len(sac_data)
                for task in cfg.tasks:
                    ep = run_pets_episode(model, TASKS[task], cfg.pets_max_steps, tracking_noise_m=cfg.tracking_noise_m,
                                          seed=1000 + seed, tolerance_m=cfg.tolerance_m,
                                          stall_steps=cfg.pets_stall_steps)
                    episodes.append(Episode(method, task, seed,
                                            success_of(ep.final_distance_m, ep.waypoint_distances_m, cfg.success_m),
                                            ep.final_distance_m, ep.waypoint_distances_m, None, ep.steps,
                                            ep.steps * step_s, ep.wall_s, ep.path, fell=ep.fell))
                    tick(f"{method} {task} seed {seed}: {ep.final_distance_m:.2f} m")
            if method == "pets":
                infos[method] = MethodInfo(method, pets_samples, pets_samples * step_s,
                                           f"own PETS loop on goal {PETS_TRAIN_GOAL}", {"per_seed": per_seed})
            else:
                raw, seconds = sac_run_budget(sac_runs)
                infos[method] = MethodInfo(method, raw, seconds,
                                           f"{len(sac_runs)} SAC runs' samples as {pets_samples} transitions "
                                           f"(states {cfg.pets_sac_stride} samples apart)",
                                           {"runs": [str(r) for r in sac_runs], "transitions": pets_samples})

    run = {"methods": list(cfg.methods), "config": asdict(cfg), "pets_config": asdict(pcfg),
           "wall_s": round(time.perf_counter() - t_start, 1)}
    runs = [run]
    # Read the earlier results only now, so that runs of other methods that finished meanwhile are kept.
    earlier = _earlier_results(out, cfg) if merge else None
    if earlier is not None:
        kept = [m for m in earlier["methods"] if m not in cfg.methods]
        episodes = [Episode(**e) for e in earlier["episodes"] if e["method"] in kept] + episodes
        infos = {**{m: MethodInfo(**earlier["methods"][m]) for m in kept}, **infos}
        runs = [r for r in earlier.get("runs", []) if set(r["methods"]) & set(kept)] + runs
        cfg = replace(cfg, methods=tuple(m for m in METHODS if m in infos))
    results = {
        "config": asdict(cfg), "pets_step_s": step_s, "runs": runs,
        "methods": {m: asdict(i) for m, i in infos.items()},
        "summary": summarise(episodes, cfg),
        "episodes": [asdict(e) for e in episodes],
    }
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "results.md").write_text(markdown_table(results))
    plot_trajectories(episodes, cfg, out)
    return results


def _earlier_results(out: Path, cfg: ExperimentConfig) -> dict[str, Any] | None:
    path = out / "results.json"
    if not path.exists():
        return None
    earlier: dict[str, Any] = json.loads(path.read_text())
    old = earlier["config"]
    def norm(v: Any) -> Any:
        return list(v) if isinstance(v, list | tuple) else v

    for key in ("seeds", "tasks", "tracking_noise_m", "success_m"):
        if norm(old[key]) != norm(getattr(cfg, key)):
            raise ValueError(f"cannot merge into {path}: its {key} differs from this run's")
    return earlier


def summarise(episodes: Sequence[Episode], cfg: ExperimentConfig) -> dict[str, dict[str, Any]]:
    """Per method and task: successes out of seeds, final distance mean and std (m), cycles or steps, falls,
    and the hierarchy's runs stopped as diverging."""
    table: dict[str, dict[str, Any]] = {}
    for method in cfg.methods:
        for task in cfg.tasks:
            eps = [e for e in episodes if e.method == method and e.task == task]
            if not eps:
                continue
            d = np.array([e.final_distance_m for e in eps])
            table.setdefault(method, {})[task] = {
                "successes": int(sum(e.success for e in eps)), "runs": len(eps),
                "final_distance_mean_m": round(float(d.mean()), 3), "final_distance_std_m": round(float(d.std()), 3),
                "cycles_mean": round(float(np.mean([e.cycles for e in eps if e.cycles is not None])), 1)
                if eps[0].cycles is not None else None,
                "steps_mean": round(float(np.mean([e.steps for e in eps if e.steps is not None])), 1)
                if eps[0].steps is not None else None,
                "robot_time_mean_s": round(float(np.mean([e.robot_time_s for e in eps])), 1),
                "falls": int(sum(e.fell for e in eps)),
                "diverging": int(sum(e.state == "diverging" for e in eps)),
            }
    return table


def markdown_table(results: dict[str, Any]) -> str:
    cfg = results["config"]
    lines = [
        "# Goal experiments (simulation)", "",
        f"Seeds {', '.join(map(str, cfg['seeds']))}, tracker noise {cfg['tracking_noise_m']} m / rad (std), success = true final "
        f"distance <= {cfg['success_m']} m (square: and every corner passed that close). PETS step = "
        f"{results['pets_step_s']:.2f} s.", "",
        "| method | task | success | final distance (m) | cycles / PETS steps | robot time (s) | training samples |",
        "|---|---|---|---|---|---|---|",
    ]
    for method, tasks in results["summary"].items():
        info = results["methods"][method]
        samples = "n/a" if info["samples"] is None else f"{info['samples']:,}"
        if info["robot_time_s"] is not None:
            samples += f" ({info['robot_time_s']:.0f} s)"
        for task, s in tasks.items():
            count = s["cycles_mean"] if s["cycles_mean"] is not None else s["steps_mean"]
            lines.append(f"| {method} | {task} | {s['successes']}/{s['runs']} | {s['final_distance_mean_m']:.2f} ± "
                         f"{s['final_distance_std_m']:.2f} | {count} | {s['robot_time_mean_s']} | {samples} |")
    lines += ["", "## Methods", ""]
    for method, info in results["methods"].items():
        state = "" if info["available"] else " (not run)"
        lines.append(f"- **{method}**{state}: {info['source']}.")
    lines += ["", "## Runs", ""]
    for run in results["runs"]:
        c, p = run["config"], run["pets_config"]
        line = f"- {', '.join(run['methods'])}: {run['wall_s']:.0f} s wall; hierarchy H={c['horizon']}, " \
               f"orientation weight {c['orientation_weight']}, progress weight {c.get('progress_weight', 0.0)}, coarse context {c.get('coarse_context', False)}, tolerance {c['tolerance_m']} m, " \
               f"cap {c['max_cycles']} cycles"
        if any(m.startswith("pets") for m in run["methods"]):
            line += (f"; PETS ensemble {p['ensemble_size']} x {p['layers']}x{p['hidden']}, {p['particles']} particles "
                     f"(TS-inf), CEM population {p['population']}, {p['elites']} elites, {p['cem_iterations']} "
                     f"iterations, horizon {p['horizon']} steps, {p['train_steps']} gradient steps per training, "
                     f"own-loop budget {c['pets_budget'] or 'matched to the hierarchy'} steps "
                     f"({c['pets_random_steps']} random, trials of "
                     f"{c['pets_trial_steps']}), cap {c['pets_max_steps']} steps, stall after "
                     f"{c['pets_stall_steps']} steps without 0.25 m of progress")
        lines.append(line)
    lines.append("")
    return "\n".join(lines)


def plot_trajectories(episodes: Sequence[Episode], cfg: ExperimentConfig, out: Path) -> list[Path]:
    """One figure per method: every goal task's true paths (all seeds) with the goals marked, and one of
    the square; like the paper's Figure 4 (c, d)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for method in cfg.methods:
        eps = [e for e in episodes if e.method == method]
        if not eps:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(11, 5))
        for ax, group in zip(axes, (lambda t: t != "square", lambda t: t == "square"), strict=True):
            for i, task in enumerate(t for t in cfg.tasks if group(t)):
                color = colors[i % len(colors)]
                for e in (e for e in eps if e.task == task):
                    p = np.asarray(e.path)
                    ax.plot(p[:, 0], p[:, 1], color=color, alpha=0.8, lw=1.2,
                            label=task if e.seed == cfg.seeds[0] else None)
                wp = np.asarray(TASKS[task])
                ax.plot(wp[:, 0], wp[:, 1], "x" if task != "square" else "s", color=color, ms=10, mew=2,
                        mfc="none")
                for x, y in wp:
                    ax.add_patch(plt.Circle((x, y), cfg.success_m, color=color, fill=False, ls=":"))
            ax.plot([0], [0], "ko", ms=5)
            ax.set_aspect("equal")
            ax.grid(True, alpha=0.3)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            ax.legend(fontsize=7, loc="best")
        axes[0].set_title(f"{method}: goals")
        axes[1].set_title(f"{method}: waypoint square")
        fig.tight_layout()
        path = out / f"trajectories_{method}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
