"""``daisyd experiment adaptation``: the paper's goal tasks where the coarse models no longer hold, with
and without what daisyd does about it.

Each run is one goal task (:data:`daisyd.planner.experiment.TASKS`) in one of :data:`SCENARIOS`:

* **a floor** the models were not fitted on (:data:`FLOORS`): friction 0.3 (the models were fitted at
  0.85) beyond x = 2 m, or everywhere beyond the 4 m x 4 m square around the start, both on a slope of
  1 deg rising towards +x; every task;
* **obstacles**: two round keep-out zones of :data:`OBSTACLE_RADIUS_M` on the straight line to each of
  the paper's five goals (a third and two thirds of the way), solids in the simulator;
* **a dead joint**, one of each kind (:data:`DEAD_JOINTS`: a base, a shoulder, an elbow), limp or
  locked where it stopped; the five goals;
* **all three together**: the first floor, the obstacles and the dead base.

Every scenario runs for every seed with daisyd's answer (``adapt``) and without it (``fixed``), from
the same library and its saved coarse models, with the tracker's noise on. ``adapt``: the coarse
models adapt to every cycle walked (:mod:`daisyd.planner.adapt`) and, with a dead joint, the library
is first recovered on the damaged robot (:func:`daisyd.planner.recovery.recover`: re-fit, and
re-training where a primitive no longer carries it, within its sample budget; once per joint and
seed, its samples reported). ``fixed``: the healthy models as fitted, nothing recovered. The planner
keeps clear of the obstacles in both. A run succeeds as in ``daisyd experiment paper``: the true body
ends within ``success_m`` of the last waypoint (and, for the square, passed that close to every
corner); contacts with the obstacles' solids are counted.

Besides success, final distance and cycles, every run reports its mean one-cycle prediction error:
how far (m) each tracked cycle ended from where the model in force at its start said it would.
:func:`run_adaptation` writes ``results.json``, ``results.md`` and a plot of the paths; recovered
libraries are kept under ``OUT/recovered`` and reused by the same command again.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from daisyd import defaults
from daisyd.library import PrimitiveLibrary, atomic_write_text
from daisyd.obstacles import Circle
from daisyd.planner.adapt import AdaptConfig
from daisyd.planner.coarse import CoarseModels
from daisyd.planner.experiment import TASKS, success_of
from daisyd.planner.pipeline import finite_json
from daisyd.planner.recovery import RecoveryConfig
from daisyd.planner.runner import run_goal_episode
from daisyd.sim.damage import parse_dead_joint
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
#: The paper's five goals (each a single waypoint): the obstacle and dead-joint scenarios' tasks.
PAPER_GOALS = ("goal_5_0", "goal_5_5", "goal_0_5", "goal_-5_5", "goal_-5_0")
#: Radius (m) of each of the two obstacles on the line to a goal.
OBSTACLE_RADIUS_M = 0.3
#: One dead joint of each kind (base, shoulder, elbow), on three different legs, limp (the first
#: three) and locked where it stopped (the scenarios' names end in ``_locked``).
DEAD_JOINTS = ("middle_right_base:limp", "front_left_shoulder:limp", "back_right_elbow:limp",
               "middle_right_base:locked", "front_left_shoulder:locked", "back_right_elbow:locked")


def _dead_scenario_name(joint: str) -> str:
    name, _, mode = joint.partition(":")
    return f"dead_{name}" + ("" if mode == "limp" else f"_{mode}")


@dataclass(frozen=True)
class Scenario:
    """What is wrong with the world the models were fitted in: a floor (a :data:`FLOORS` key), the
    obstacles on the line to the goal, a dead joint (``NAME:mode``); and the tasks it is walked for."""

    floor: str | None = None
    obstacles: bool = False
    dead_joint: str | None = None
    tasks: tuple[str, ...] = tuple(TASKS)

    def describe(self) -> str:
        parts = ([FLOORS[self.floor].describe()] if self.floor else []) + (
            [f"two obstacles of radius {OBSTACLE_RADIUS_M} m on the straight line to the goal, at 1/3 and 2/3"]
            if self.obstacles else []) + ([f"dead joint {self.dead_joint}"] if self.dead_joint else [])
        return "; ".join(parts) + f" (tasks: {', '.join(self.tasks)})"


SCENARIOS: dict[str, Scenario] = {
    **{name: Scenario(floor=name) for name in FLOORS},
    "obstacles": Scenario(obstacles=True, tasks=PAPER_GOALS),
    **{_dead_scenario_name(joint): Scenario(dead_joint=joint, tasks=PAPER_GOALS) for joint in DEAD_JOINTS},
    "all_three": Scenario(floor="slippery_beyond_x2", obstacles=True, dead_joint=DEAD_JOINTS[0], tasks=PAPER_GOALS),
}
METHODS = ("adapt", "fixed")


def obstacles_for(goal: Sequence[float], radius: float = OBSTACLE_RADIUS_M) -> list[Circle]:
    """Two circles centred on the line from the origin to ``goal``, at 1/3 and 2/3 of it."""
    return [Circle(float(goal[0]) * f, float(goal[1]) * f, radius) for f in (1 / 3, 2 / 3)]


#: The plot's path resolution (s): every fifth of the episode's 0.1 s points.
PATH_EVERY_S = 0.5


def thin_path(fine: Sequence[Sequence[float]]) -> list[tuple[float, float]]:
    """The 0.1 s path (N, 2) at :data:`PATH_EVERY_S`, rounded to the centimetre, its last point kept."""
    step = int(round(PATH_EVERY_S / 0.1))
    keep = list(fine[::step]) + ([fine[-1]] if len(fine) and (len(fine) - 1) % step else [])
    return [(round(float(x), 2), round(float(y), 2)) for x, y in keep]


@dataclass(frozen=True)
class AdaptationConfig:
    """What to run: seeds, scenarios, tasks (each scenario walks those of its own that are named here),
    the tracker's noise, the cap per run, the adaptation's settings and the recovery's sample budget."""

    seeds: tuple[int, ...] = (0, 1, 2)
    tasks: tuple[str, ...] = tuple(TASKS)
    scenarios: tuple[str, ...] = tuple(SCENARIOS)
    tracking_noise_m: float = 0.03
    max_cycles: int = 200
    success_m: float = 0.5
    horizon: int = defaults.PLANNER_HORIZON
    forgetting: float = AdaptConfig().forgetting
    prior_cycles: float = AdaptConfig().prior_cycles
    recovery_samples: int = RecoveryConfig().max_samples
    recovery_iterations: int = RecoveryConfig().max_iterations
    #: Whether a recovery's re-trained sinusoid forward also has the tucked start
    #: (:func:`daisyd.planner.recovery.tucked`).
    recovery_tuck: bool = RecoveryConfig().tuck
    #: Whether a recovery's turns have the tucked start (``RecoveryConfig.tuck_turns``).
    recovery_tuck_turns: bool = RecoveryConfig().tuck_turns

    def __post_init__(self) -> None:
        object.__setattr__(self, "seeds", tuple(self.seeds))
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "scenarios", tuple(self.scenarios))
        unknown = [t for t in self.tasks if t not in TASKS] + [f for f in self.scenarios if f not in SCENARIOS]
        if unknown:
            raise ValueError(f"unknown tasks or scenarios {unknown}; tasks: {list(TASKS)}, "
                             f"scenarios: {list(SCENARIOS)}")
        if not self.seeds:
            raise ValueError("give at least one seed")
        if not self.jobs():
            raise ValueError(f"none of the scenarios {list(self.scenarios)} walks any of the tasks {list(self.tasks)}")
        AdaptConfig(self.forgetting, self.prior_cycles)  # refuses bad settings here, not in a worker
        RecoveryConfig(max_samples=self.recovery_samples, max_iterations=self.recovery_iterations)

    def tasks_of(self, scenario: str) -> list[str]:
        return [t for t in SCENARIOS[scenario].tasks if t in self.tasks]

    def jobs(self) -> list[tuple[str, str, int, str]]:
        """Every (scenario, task, seed, method) to walk, in the tables' order."""
        return [(sc, t, s, m) for sc in self.scenarios for t in self.tasks_of(sc) for s in self.seeds for m in METHODS]

    def recoveries(self) -> list[tuple[str, int]]:
        """Every (dead joint, seed) to recover from before the ``adapt`` walks."""
        joints = dict.fromkeys(SCENARIOS[sc].dead_joint for sc in self.scenarios if self.tasks_of(sc))
        return [(j, s) for j in joints if j is not None for s in self.seeds]


@dataclass
class Run:
    """One scenario, task, seed and method."""

    scenario: str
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
    #: Contacts begun between the robot and the obstacles' solids.
    collisions: int = 0
    #: Samples the recovery from the scenario's dead joint took (played once per joint and seed;
    #: every ``adapt`` walk of it names them); None without a recovery.
    recovery_samples: int | None = None
    #: The adapted models' drift at the end (``ModelAdapter.summary``); None for ``fixed``.
    adapted: dict[str, Any] | None = None
    #: True (x, y) every :data:`PATH_EVERY_S`, for the plot.
    path: list[tuple[float, float]] = field(default_factory=list)
    #: Cycles with a healthy joint past the hardware's overspeed trip, and the first (``EpisodeResult``'s).
    trip_cycles: int = 0
    first_trip_cycle: int | None = None


def _one(library_dir: str, cfg: AdaptationConfig, scenario: str, task: str, seed: int, method: str,
         recovered: dict[str, Any] | None = None) -> Run:
    """One walk. ``recovered``: for ``adapt`` with a dead joint, :func:`_recover`'s record."""
    sc = SCENARIOS[scenario]
    started = time.monotonic()
    if recovered is not None and recovered.get("error"):
        return Run(scenario, task, seed, method, False, "not_recovered", math.nan, [], 0, math.nan, 0.0,
                   recovery_samples=recovered.get("samples"))
    library = PrimitiveLibrary.load(recovered["library"] if recovered is not None else library_dir)
    models = CoarseModels.from_library(library)
    adapt = AdaptConfig(cfg.forgetting, cfg.prior_cycles) if method == "adapt" else None
    waypoints = TASKS[task]
    result = run_goal_episode(library, models, waypoints, tracking_noise_m=cfg.tracking_noise_m,
                              max_cycles=cfg.max_cycles, seed=seed, horizon=cfg.horizon,
                              floor=FLOORS[sc.floor] if sc.floor else None, adapt=adapt,
                              obstacles=obstacles_for(waypoints[-1]) if sc.obstacles else (),
                              dead_joint=parse_dead_joint(sc.dead_joint) if sc.dead_joint else None)
    errors = result.prediction_errors_m
    return Run(scenario, task, seed, method,
               success_of(result.final_distance_m, result.waypoint_distances_m, cfg.success_m), result.state,
               result.final_distance_m, result.waypoint_distances_m, result.cycles,
               float(np.mean(errors)) if errors else float("nan"), time.monotonic() - started, result.collisions,
               recovered.get("samples") if recovered is not None else None, result.adapted,
               thin_path(result.fine_path), result.trip_cycles, result.first_trip_cycle)


def _recover(library_dir: str, out: str, joint: str, seed: int, budget: int, iterations: int,
             tuck: bool, tuck_turns: bool) -> dict[str, Any]:
    """The library recovered from ``joint`` for ``seed``, under ``OUT/recovered/<joint>_seed<S>``:
    ``{"joint", "seed", "budget", "iterations", "tuck", "tuck_turns", "library_version", "samples",
    "retrained", "kept", "library"}``, or with ``"error"`` where recovery failed. A record for the same
    library version, budget, iterations and tucks is reused."""
    import torch

    from daisyd.planner.recovery import recover

    torch.set_num_threads(1)
    library = PrimitiveLibrary.load(library_dir)
    where = Path(out) / "recovered" / f"{joint.replace(':', '_')}_seed{seed}"
    record_path = where / "recovery.json"
    key = {"joint": joint, "seed": seed, "budget": budget, "iterations": iterations, "tuck": tuck,
           "tuck_turns": tuck_turns, "library_version": library.version,
           "library_dir": str(Path(library_dir).resolve())}
    if record_path.exists():
        saved = json.loads(record_path.read_text())
        if {k: saved.get(k) for k in key} == key:
            return saved
    if where.exists():
        shutil.rmtree(where)
    where.mkdir(parents=True)
    started = time.monotonic()
    try:
        rec = recover(library, parse_dead_joint(joint), where / "library", where / "runs",
                      RecoveryConfig(max_samples=budget, max_iterations=iterations, seed=seed, tuck=tuck,
                                     tuck_turns=tuck_turns))
        record = {**key, "samples": rec.samples, "samples_by_step": rec.samples_by_step,
                  "retrained": rec.retrained, "kept": rec.kept, "joint_speeds": rec.joint_speeds,
                  "past_trip": rec.past_trip, "library": str(where / "library")}
    except (ValueError, RuntimeError) as e:
        record = {**key, "error": f"{type(e).__name__}: {e}", "samples": None}
    record["wall_s"] = round(time.monotonic() - started, 1)
    atomic_write_text(record_path, json.dumps(record, indent=1))
    return record


def _pool_map(fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], workers: int,
              done: Callable[[Any], None] | None = None) -> list[Any]:
    """``fn(*job)`` for every job, in ``workers`` processes (1: here), results in the jobs' order."""
    if workers <= 1:
        results = []
        for job in jobs:
            results.append(fn(*job))
            if done is not None:
                done(results[-1])
        return results
    with concurrent.futures.ProcessPoolExecutor(workers) as pool:
        futures = {pool.submit(fn, *job): i for i, job in enumerate(jobs)}
        out: dict[int, Any] = {}
        for future in concurrent.futures.as_completed(futures):
            out[futures[future]] = future.result()
            if done is not None:
                done(out[futures[future]])
    return [out[i] for i in range(len(jobs))]


def run_adaptation(cfg: AdaptationConfig, out: Path, library_dir: Path, *, workers: int = 1, command: str = "",
                   progress: Callable[[Run], None] | None = None,
                   log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every scenario x task x seed x method, the recoveries first; writes ``results.json``,
    ``results.md`` and ``paths.png`` under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    library = PrimitiveLibrary.load(library_dir)
    CoarseModels.from_library(library)  # refuses a library without (fresh) models before any run starts
    started = time.monotonic()

    def recovered_one(record: dict[str, Any]) -> None:
        if log is not None:
            log(f"{record['joint']} seed {record['seed']}: " + (
                f"recovery failed: {record['error']}" if record.get("error") else
                f"recovered in {record['samples']} samples (re-trained: {', '.join(record['retrained']) or 'none'})"))

    recoveries = cfg.recoveries()
    records = _pool_map(_recover, [(str(library_dir), str(out), j, s, cfg.recovery_samples, cfg.recovery_iterations,
                                    cfg.recovery_tuck, cfg.recovery_tuck_turns) for j, s in recoveries],
                        workers, recovered_one)
    by_joint = dict(zip(recoveries, records, strict=True))
    jobs = cfg.jobs()

    def recovered(scenario: str, seed: int, method: str) -> dict[str, Any] | None:
        joint = SCENARIOS[scenario].dead_joint
        return by_joint[(joint, seed)] if method == "adapt" and joint is not None else None

    walks = [(str(library_dir), cfg, sc, t, s, m, recovered(sc, s, m)) for sc, t, s, m in jobs]
    runs: list[Run] = _pool_map(_one, walks, workers, progress)
    results = {"config": asdict(cfg), "command": command, "library": _recorded_path(library_dir),
               "library_version": library.version,
               "scenarios": {n: SCENARIOS[n].describe() for n in cfg.scenarios},
               "recoveries": [{k: v for k, v in r.items() if k not in ("library", "library_dir")} for r in records],
               "summary": summarise(runs), "by_scenario": by_scenario(runs),
               "runs": [asdict(r) for r in runs], "wall_s": round(time.monotonic() - started, 1)}
    results = finite_json(results)
    atomic_write_text(out / "results.json", json.dumps(results, indent=1))
    atomic_write_text(out / "results.md", markdown(results))
    plot_paths(runs, cfg, out / "paths.png")
    return results


def _recorded_path(path: Path) -> str:
    """``path`` as results record it: relative to the repository when inside it (the shipped library),
    so that committed results name no directory of the machine that made them."""
    repo = Path(__file__).resolve().parents[2]
    resolved = Path(path).resolve()
    return str(resolved.relative_to(repo)) if resolved.is_relative_to(repo) else str(path)


def _outcomes(runs: Sequence[Run]) -> dict[str, Any]:
    """What every table says of a group of runs: how many, how many reached, how many drove a healthy
    joint past the overspeed trip (where the robot's safety layer would have stopped the walk) and how many
    reached without, the contacts with obstacles, the worst final distance (m) and the median cycles of
    those reached."""
    won = [r for r in runs if r.success]
    distances = [r.final_distance_m for r in runs if math.isfinite(r.final_distance_m)]
    return {"runs": len(runs), "successes": len(won), "tripped": sum(r.trip_cycles > 0 for r in runs),
            "successes_without_trip": sum(r.trip_cycles == 0 for r in won),
            "collisions": sum(r.collisions for r in runs),
            "worst_final_distance_m": round(max(distances), 3) if distances else None,
            "median_cycles_of_successes": float(np.median([r.cycles for r in won])) if won else None}


def summarise(runs: Sequence[Run]) -> dict[str, dict[str, Any]]:
    """Per method: :func:`_outcomes`, the mean cycles and one-cycle prediction error (m), and each
    failure's scenario, task and seed."""
    out: dict[str, dict[str, Any]] = {}
    for method in METHODS:
        mine = [r for r in runs if r.method == method]
        if not mine:
            continue
        errors = [r.prediction_error_m for r in mine if math.isfinite(r.prediction_error_m)]
        out[method] = {
            **_outcomes(mine),
            "mean_cycles": round(float(np.mean([r.cycles for r in mine])), 1),
            "mean_prediction_error_m": round(float(np.mean(errors)), 3) if errors else None,
            "failures": [{"scenario": r.scenario, "task": r.task, "seed": r.seed, "state": r.state,
                          "final_distance_m": round(r.final_distance_m, 3)} for r in mine if not r.success],
        }
    return out


def by_scenario(runs: Sequence[Run]) -> list[dict[str, Any]]:
    """Per scenario and method: :func:`_outcomes` and the most samples a recovery of it took (over seeds)."""
    rows = []
    for scenario in dict.fromkeys(r.scenario for r in runs):
        for method in METHODS:
            mine = [r for r in runs if r.scenario == scenario and r.method == method]
            if not mine:
                continue
            spent = [r.recovery_samples for r in mine if r.recovery_samples is not None]
            rows.append({"scenario": scenario, "method": method, **_outcomes(mine),
                         "recovery_samples_max": max(spent) if spent else None})
    return rows


def _num(v: Any, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _trips(row: Mapping[str, Any]) -> str:
    """The two trip columns of a table row (n/a for results recorded before trips were counted)."""
    if "tripped" not in row:
        return "n/a | n/a"
    return f"{row['tripped']}/{row['runs']} | {row['successes_without_trip']}/{row['runs']}"


def markdown(results: dict[str, Any]) -> str:
    cfg = results["config"]
    seeds = cfg["seeds"]
    lines = ["# Adaptation: the paper's goal tasks where the coarse models no longer hold", ""]
    if results.get("command"):
        lines += ["```sh", results["command"], "```", ""]
    iterations = cfg.get("recovery_iterations", 3)  # results stored before it could be set: the default then
    tuck = cfg.get("recovery_tuck", False)  # and before the tucked start existed
    turns = cfg.get("recovery_tuck_turns", False)  # and before the turns had one
    lines += [f"Library {results['library']} (version {results['library_version']}), tracker noise "
              f"{cfg['tracking_noise_m']} m / rad, cap {cfg['max_cycles']} cycles, H = {cfg['horizon']}; adaptation: "
              f"forgetting {cfg['forgetting']}, prior {cfg['prior_cycles']:g} cycles; recovery budget "
              f"{cfg['recovery_samples']} samples, at most {iterations} iterations per re-trained "
              f"primitive, {'with' if tuck else 'without'} the tucked start of forward, {'with' if turns else 'without'} "
              f"the turns'. adapt: the models adapting (and, with a dead joint, the library "
              "recovered first); fixed: the healthy models as fitted. Success: true final distance "
              f"<= {cfg['success_m']} m (square: every corner too). Cells: success, final distance (m), cycles, "
              "mean one-cycle prediction error (m), contacts with the obstacles where there were any, and the first "
              "cycle a healthy joint went past the hardware's overspeed trip where one did (the simulator walks on; "
              "the robot's safety layer would stop there).", ""]
    for name, text in results["scenarios"].items():
        lines.append(f"- **{name}**: {text}")
    if results.get("recoveries"):
        lines += ["", "| dead joint | seed | recovery samples | re-trained | kept | past the overspeed trip, left out "
                  "of planning (healthy joint, x rating held) |", "|---|---|---|---|---|---|"]
        for r in results["recoveries"]:
            if r.get("error"):
                lines.append(f"| {r['joint']} | {r['seed']} | failed: {r['error']} | | | |")
            else:
                speeds = r.get("joint_speeds")  # recorded before they were measured: n/a
                tripped = "n/a" if speeds is None else ", ".join(
                    f"{n} ({speeds[n].get('held_joint', speeds[n]['fastest_healthy'])}, "
                    f"{speeds[n].get('held_ratio', speeds[n]['ratio']):.2f})" for n in r["past_trip"]) or "none"
                lines.append(f"| {r['joint']} | {r['seed']} | {r['samples']} | {', '.join(r['retrained']) or '-'} | "
                             + (", ".join(f"{k}: {v}" for k, v in r["kept"].items()) or "-") + f" | {tripped} |")
    lines += ["", "| scenario | task | method | " + " | ".join(f"seed {s}" for s in seeds) + " |",
              "|---|---|---|" + "---|" * len(seeds)]
    by = {(r["scenario"], r["task"], r["method"], r["seed"]): r for r in results["runs"]}
    for scenario in cfg["scenarios"]:
        for task in SCENARIOS[scenario].tasks:
            if task not in cfg["tasks"]:
                continue
            for method in METHODS:
                cells = []
                for s in seeds:
                    r = by.get((scenario, task, method, s))
                    if r is None:
                        cells.append("-")
                        continue
                    verdict = "yes" if r["success"] else f"**no** ({r['state']})"
                    hits = f" / **{r['collisions']} contacts**" if r["collisions"] else ""
                    if r.get("trip_cycles"):  # recorded before trips were counted: none shown
                        hits += f" / **trip at cycle {r['first_trip_cycle']}**"
                    cells.append(f"{verdict} {_num(r['final_distance_m'], '.2f')} / {r['cycles']} / "
                                 f"{_num(r['prediction_error_m'], '.3f')}{hits}")
                lines.append(f"| {scenario} | {task} | {method} | " + " | ".join(cells) + " |")
    lines += ["", "| scenario | method | reached | past the trip | reached without | contacts | worst final distance (m) | "
              "median cycles (reached) | recovery samples (most) |", "|---|---|---|---|---|---|---|---|---|"]
    for row in results["by_scenario"]:
        lines.append(f"| {row['scenario']} | {row['method']} | {row['successes']}/{row['runs']} | {_trips(row)} | "
                     f"{row['collisions']} | "
                     f"{_num(row['worst_final_distance_m'], '.3f')} | {_num(row['median_cycles_of_successes'], 'g')} | "
                     f"{_num(row['recovery_samples_max'], 'd')} |")
    lines += ["", "| method | reached | past the trip | reached without | contacts | worst final distance (m) | "
              "median cycles (reached) | mean cycles | mean prediction error (m) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for method, s in results["summary"].items():
        lines.append(f"| {method} | {s['successes']}/{s['runs']} | {_trips(s)} | {s['collisions']} | "
                     f"{_num(s['worst_final_distance_m'], '.3f')} | {_num(s['median_cycles_of_successes'], 'g')} | "
                     f"{s['mean_cycles']} | {_num(s['mean_prediction_error_m'], '.3f')} |")
    for method, s in results["summary"].items():
        if s["failures"]:
            lines.append("")
            lines.append(f"{method} failed: " + "; ".join(
                f"{f['task']} in {f['scenario']}, seed {f['seed']} ({f['state']}, "
                f"{_num(f['final_distance_m'], '.2f')} m)" for f in s["failures"]))
    lines += ["", f"Wall time {results['wall_s']:.0f} s.", ""]
    return "\n".join(lines)


def plot_paths(runs: Sequence[Run], cfg: AdaptationConfig, path: Path) -> None:
    """One panel per scenario and method: every task's true paths (all seeds), the slippery zones
    shaded, the obstacles drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    scenarios = [sc for sc in cfg.scenarios if cfg.tasks_of(sc)]
    fig, axes = plt.subplots(len(scenarios), len(METHODS), figsize=(5.5 * len(METHODS), 5 * len(scenarios)),
                             squeeze=False)
    for row, scenario in enumerate(scenarios):
        sc = SCENARIOS[scenario]
        for col, method in enumerate(METHODS):
            ax = axes[row][col]
            for zone in FLOORS[sc.floor].zones if sc.floor else ():
                ax.add_patch(plt.Rectangle((zone.x0, zone.y0), zone.x1 - zone.x0, zone.y1 - zone.y0,
                                           color="#74c0fc", alpha=0.25, lw=0))
            for i, task in enumerate(cfg.tasks_of(scenario)):
                color = colors[i % len(colors)]
                if sc.obstacles:
                    for c in obstacles_for(TASKS[task][-1]):
                        ax.add_patch(plt.Circle((c.x, c.y), c.radius, color="#495057", alpha=0.6, lw=0))
                for r in (r for r in runs if r.scenario == scenario and r.method == method and r.task == task):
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
            ax.set_title(f"{scenario}, {method} (dashed: not reached)", fontsize=9)
            ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
