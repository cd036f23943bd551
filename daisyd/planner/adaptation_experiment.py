"""``daisyd experiment adaptation``: the paper's goal tasks on floors the coarse models were not fitted on,
with and without online adaptation (:mod:`daisyd.planner.adapt`).

Each scenario is one of the paper's goal tasks (:data:`daisyd.planner.experiment.TASKS`) on one of
:data:`FLOORS`: friction 0.3 (the models were fitted at 0.85) beyond x = 2 m, or everywhere beyond
the 4 m x 4 m square around the start, both on a slope of 1 deg rising towards +x. Every scenario
runs for every seed with the models adapting (``adapt``) and with the models as fitted (``fixed``),
from the same library and its saved coarse models, with the tracker's noise on. A run succeeds as in
``daisyd experiment paper``: the true body ends within ``success_m`` of the last waypoint (and, for
the square, passed that close to every corner).

Besides success, final distance and cycles, every run reports its mean one-cycle prediction error:
how far (m) each tracked cycle ended from where the model in force at its start said it would.
:func:`run_adaptation` writes ``results.json``, ``results.md`` and a plot of the paths.
"""

from __future__ import annotations

import concurrent.futures
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from daisyd import defaults
from daisyd.library import PrimitiveLibrary
from daisyd.planner.adapt import AdaptConfig
from daisyd.planner.coarse import CoarseModels
from daisyd.planner.experiment import TASKS, success_of
from daisyd.planner.runner import run_goal_episode
from daisyd.sim.floor import Floor, FrictionZone

#: Beyond the floor's edge of the zones (m): farther than any task walks.
_FAR = 50.0
#: The floors of the scenarios: the models' own friction (0.85) near the start, 0.3 beyond, a 1 deg slope.
FLOORS: dict[str, Floor] = {
    "slippery_beyond_x2": Floor.of([FrictionZone(2.0, -_FAR, _FAR, _FAR, 0.3)], 1.0),
    "slippery_beyond_2m": Floor.of([FrictionZone(2.0, -_FAR, _FAR, _FAR, 0.3),
                                    FrictionZone(-_FAR, -_FAR, -2.0, _FAR, 0.3),
                                    FrictionZone(-_FAR, 2.0, _FAR, _FAR, 0.3),
                                    FrictionZone(-_FAR, -_FAR, _FAR, -2.0, 0.3)], 1.0),
}
METHODS = ("adapt", "fixed")
#: The plot's path resolution (s): every fifth of the episode's 0.1 s points.
PATH_EVERY_S = 0.5


def thin_path(fine: Sequence[Sequence[float]]) -> list[tuple[float, float]]:
    """The 0.1 s path (N, 2) at :data:`PATH_EVERY_S`, rounded to the centimetre, its last point kept."""
    step = int(round(PATH_EVERY_S / 0.1))
    keep = list(fine[::step]) + ([fine[-1]] if len(fine) and (len(fine) - 1) % step else [])
    return [(round(float(x), 2), round(float(y), 2)) for x, y in keep]


@dataclass(frozen=True)
class AdaptationConfig:
    """What to run: seeds, tasks, floors, the tracker's noise, the cap per run and the adaptation's settings."""

    seeds: tuple[int, ...] = (0, 1, 2)
    tasks: tuple[str, ...] = tuple(TASKS)
    floors: tuple[str, ...] = tuple(FLOORS)
    tracking_noise_m: float = 0.03
    max_cycles: int = 200
    success_m: float = 0.5
    horizon: int = defaults.PLANNER_HORIZON
    forgetting: float = AdaptConfig().forgetting
    prior_cycles: float = AdaptConfig().prior_cycles

    def __post_init__(self) -> None:
        unknown = [t for t in self.tasks if t not in TASKS] + [f for f in self.floors if f not in FLOORS]
        if unknown:
            raise ValueError(f"unknown tasks or floors {unknown}; tasks: {list(TASKS)}, floors: {list(FLOORS)}")
        if not self.seeds:
            raise ValueError("give at least one seed")
        AdaptConfig(self.forgetting, self.prior_cycles)  # refuses bad settings here, not in a worker


@dataclass
class Run:
    """One scenario, seed and method."""

    floor: str
    task: str
    seed: int
    method: str
    success: bool
    state: str
    final_distance_m: float
    waypoint_distances_m: list[float]
    cycles: int
    prediction_error_m: float
    wall_s: float
    #: The adapted models' drift at the end (``ModelAdapter.summary``); None for ``fixed``.
    adapted: dict[str, Any] | None = None
    #: True (x, y) every :data:`PATH_EVERY_S`, for the plot.
    path: list[tuple[float, float]] = field(default_factory=list)


def _one(library_dir: str, cfg: AdaptationConfig, floor: str, task: str, seed: int, method: str) -> Run:
    library = PrimitiveLibrary.load(library_dir)
    models = CoarseModels.from_library(library)
    started = time.monotonic()
    adapt = AdaptConfig(cfg.forgetting, cfg.prior_cycles) if method == "adapt" else None
    result = run_goal_episode(library, models, TASKS[task], tracking_noise_m=cfg.tracking_noise_m,
                              max_cycles=cfg.max_cycles, seed=seed, horizon=cfg.horizon, floor=FLOORS[floor],
                              adapt=adapt)
    errors = result.prediction_errors_m
    return Run(floor, task, seed, method,
               success_of(result.final_distance_m, result.waypoint_distances_m, cfg.success_m), result.state,
               result.final_distance_m, result.waypoint_distances_m, result.cycles,
               float(np.mean(errors)) if errors else float("nan"), time.monotonic() - started, result.adapted,
               thin_path(result.fine_path))


def run_adaptation(cfg: AdaptationConfig, out: Path, library_dir: Path, *, workers: int = 1, command: str = "",
                   progress: Callable[[Run], None] | None = None) -> dict[str, Any]:
    """Every floor x task x seed x method; writes ``results.json``, ``results.md`` and ``paths.png`` under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    library = PrimitiveLibrary.load(library_dir)
    CoarseModels.from_library(library)  # refuses a library without (fresh) models before any run starts
    jobs = [(f, t, s, m) for f in cfg.floors for t in cfg.tasks for s in cfg.seeds for m in METHODS]
    started = time.monotonic()
    runs: list[Run] = []
    if workers <= 1:
        for job in jobs:
            runs.append(_one(str(library_dir), cfg, *job))
            if progress is not None:
                progress(runs[-1])
    else:
        with concurrent.futures.ProcessPoolExecutor(workers) as pool:
            futures = [pool.submit(_one, str(library_dir), cfg, *job) for job in jobs]
            for future in concurrent.futures.as_completed(futures):
                runs.append(future.result())
                if progress is not None:
                    progress(runs[-1])
    order = {job: i for i, job in enumerate(jobs)}
    runs.sort(key=lambda r: order[(r.floor, r.task, r.seed, r.method)])
    results = {"config": asdict(cfg), "command": command, "library": _recorded_path(library_dir),
               "library_version": library.version, "floors": {n: FLOORS[n].describe() for n in cfg.floors},
               "summary": summarise(runs), "runs": [asdict(r) for r in runs],
               "wall_s": round(time.monotonic() - started, 1)}
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "results.md").write_text(markdown(results))
    plot_paths(runs, cfg, out / "paths.png")
    return results


def _recorded_path(path: Path) -> str:
    """``path`` as results record it: relative to the repository when inside it (the shipped library),
    so that committed results name no directory of the machine that made them."""
    repo = Path(__file__).resolve().parents[2]
    resolved = Path(path).resolve()
    return str(resolved.relative_to(repo)) if resolved.is_relative_to(repo) else str(path)


def summarise(runs: Sequence[Run]) -> dict[str, dict[str, Any]]:
    """Per method: runs, successes, the worst final distance (m), the median cycles of the successes,
    the mean one-cycle prediction error (m), and each failure's scenario and seed."""
    out: dict[str, dict[str, Any]] = {}
    for method in METHODS:
        mine = [r for r in runs if r.method == method]
        if not mine:
            continue
        won = [r for r in mine if r.success]
        out[method] = {
            "runs": len(mine), "successes": len(won),
            "worst_final_distance_m": round(max(r.final_distance_m for r in mine), 3),
            "median_cycles_of_successes": float(np.median([r.cycles for r in won])) if won else None,
            "mean_cycles": round(float(np.mean([r.cycles for r in mine])), 1),
            "mean_prediction_error_m": round(float(np.nanmean([r.prediction_error_m for r in mine])), 3),
            "failures": [{"floor": r.floor, "task": r.task, "seed": r.seed, "state": r.state,
                          "final_distance_m": round(r.final_distance_m, 3)} for r in mine if not r.success],
        }
    return out


def markdown(results: dict[str, Any]) -> str:
    cfg = results["config"]
    seeds = cfg["seeds"]
    lines = ["# Adaptation: the paper's goal tasks on floors the coarse models were not fitted on", ""]
    if results.get("command"):
        lines += ["```sh", results["command"], "```", ""]
    lines += [f"Library {results['library']} (version {results['library_version']}), tracker noise "
              f"{cfg['tracking_noise_m']} m / rad, cap {cfg['max_cycles']} cycles, H = {cfg['horizon']}; adaptation: "
              f"forgetting {cfg['forgetting']}, prior {cfg['prior_cycles']:g} cycles. Success: true final distance "
              f"<= {cfg['success_m']} m (square: every corner too). Cells: success, final distance (m), cycles, "
              "mean one-cycle prediction error (m).", ""]
    for name, text in results["floors"].items():
        lines.append(f"- **{name}**: {text}")
    lines += ["", "| floor | task | method | " + " | ".join(f"seed {s}" for s in seeds) + " |",
              "|---|---|---|" + "---|" * len(seeds)]
    by = {(r["floor"], r["task"], r["method"], r["seed"]): r for r in results["runs"]}
    for floor in cfg["floors"]:
        for task in cfg["tasks"]:
            for method in METHODS:
                cells = []
                for s in seeds:
                    r = by.get((floor, task, method, s))
                    if r is None:
                        cells.append("-")
                        continue
                    verdict = "yes" if r["success"] else f"**no** ({r['state']})"
                    cells.append(f"{verdict} {r['final_distance_m']:.2f} / {r['cycles']} / {r['prediction_error_m']:.3f}")
                lines.append(f"| {floor} | {task} | {method} | " + " | ".join(cells) + " |")
    lines += ["", "| method | reached | worst final distance (m) | median cycles (reached) | mean cycles | "
              "mean prediction error (m) |", "|---|---|---|---|---|---|"]
    for method, s in results["summary"].items():
        lines.append(f"| {method} | {s['successes']}/{s['runs']} | {s['worst_final_distance_m']:.3f} | "
                     f"{s['median_cycles_of_successes']} | {s['mean_cycles']} | {s['mean_prediction_error_m']:.3f} |")
    for method, s in results["summary"].items():
        if s["failures"]:
            lines.append("")
            lines.append(f"{method} failed: " + "; ".join(
                f"{f['task']} on {f['floor']}, seed {f['seed']} ({f['state']}, {f['final_distance_m']:.2f} m)"
                for f in s["failures"]))
    lines += ["", f"Wall time {results['wall_s']:.0f} s.", ""]
    return "\n".join(lines)


def plot_paths(runs: Sequence[Run], cfg: AdaptationConfig, path: Path) -> None:
    """One panel per floor and method: every task's true paths (all seeds), the slippery zones shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(len(cfg.floors), len(METHODS), figsize=(5.5 * len(METHODS), 5 * len(cfg.floors)),
                             squeeze=False)
    for row, floor in enumerate(cfg.floors):
        for col, method in enumerate(METHODS):
            ax = axes[row][col]
            for zone in FLOORS[floor].zones:
                ax.add_patch(plt.Rectangle((zone.x0, zone.y0), zone.x1 - zone.x0, zone.y1 - zone.y0,
                                           color="#74c0fc", alpha=0.25, lw=0))
            for i, task in enumerate(cfg.tasks):
                color = colors[i % len(colors)]
                for r in (r for r in runs if r.floor == floor and r.method == method and r.task == task):
                    p = np.asarray(r.path)
                    if len(p):
                        ax.plot(p[:, 0], p[:, 1], color=color, lw=1.0, alpha=0.8,
                                ls="-" if r.success else "--", label=task if r.seed == cfg.seeds[0] else None)
                wp = np.asarray(TASKS[task])
                ax.plot(wp[:, 0], wp[:, 1], "x", color=color, ms=8, mew=2)
            ax.plot([0], [0], "ko", ms=4)
            ax.set_xlim(-7, 10)
            ax.set_ylim(-3, 10)
            ax.set_aspect("equal")
            ax.grid(True, alpha=0.3)
            ax.set_title(f"{floor}, {method} (dashed: not reached)", fontsize=9)
            ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
