"""Online coarse-model adaptation: the estimator, the goal runner that feeds it, the simulated floor's
friction zones and slope, and ``daisyd goto``'s adaptation flags."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from test_coarse import gait_library
from test_goto import LIKE_SHIPPED, ToyWorld, like_shipped_models

from daisyd.planner.adapt import AdaptConfig, ModelAdapter
from daisyd.planner.coarse import CoarseModels
from daisyd.planner.goals import GoalRunner
from daisyd.sim.floor import Floor, FrictionZone, parse_friction_zone

NAMES = ("forward", "turn_right", "turn_left", "stand")


def fitted(std: float = 0.03, counts: int = 12) -> CoarseModels:
    return CoarseModels(NAMES, LIKE_SHIPPED.copy(), np.full((4, 3), std), np.full(4, counts), 1.0)


def test_adaptation_moves_the_model_towards_the_cycles_it_sees() -> None:
    adapter = ModelAdapter(fitted(), AdaptConfig(forgetting=0.8, prior_cycles=3))
    slow = np.array([0.12, 0.0, -0.02])  # forward on a slippery floor: a third of the fitted 0.36 m
    before = adapter.mean[0].copy()
    first = adapter.update("forward", slow)
    # The prior counts for 3 cycles, discounted by 0.8: the first cycle takes 1 / 3.4 = 29 % of the way.
    gain = 1 / (0.8 * 3 + 1)
    np.testing.assert_allclose(first.after, before + gain * (slow - before), atol=1e-12)
    assert first.position_error_m == pytest.approx(math.hypot(*(slow - before)[:2]))
    for _ in range(30):
        adapter.update("forward", slow)
    np.testing.assert_allclose(adapter.mean[0], slow, atol=1e-3)
    # The other primitives are untouched; the drift says how far forward's model moved.
    np.testing.assert_allclose(adapter.mean[1:], LIKE_SHIPPED[1:])
    np.testing.assert_allclose(adapter.drift[0], slow - LIKE_SHIPPED[0], atol=1e-3)
    models = adapter.models()
    np.testing.assert_allclose(models.delta("forward"), adapter.mean[0])
    assert models.counts[0] == 12 + 31 and models.fitted_on is None
    assert models.info["adapted"]["cycles"]["forward"] == 31
    # Identical cycles shrink the spread towards its floor, never below it.
    assert np.all(models.std[0] >= 0.005) and models.std[0, 0] < 0.02 < 0.03 < models.std[1, 0] + 1e-12
    summary = json.loads(json.dumps(adapter.summary()))
    assert summary["updates"] == 31 and summary["models"]["turn_left"]["cycles"] == 0


def test_steady_state_is_an_exponential_window_of_the_recent_cycles() -> None:
    lam = 0.8
    adapter = ModelAdapter(fitted(std=0.05), AdaptConfig(forgetting=lam))
    rng = np.random.default_rng(0)
    for _ in range(200):
        adapter.update("forward", np.array([0.2, 0.0, 0.0]) + rng.normal(0, 0.05, 3))
    # In the steady state the weight is 1 / (1 - lambda): the gain is 1 - lambda, a window of 5 cycles,
    # and the spread is the cycles' (0.05), the mean's standard error sqrt((1 - lambda) / (1 + lambda)) of it.
    assert 1 / adapter.weight[0] == pytest.approx(1 - lam)
    assert AdaptConfig(forgetting=lam).window_cycles == pytest.approx(5.0)
    np.testing.assert_allclose(adapter.s2[0] ** 0.5, 0.05, rtol=0.3)
    np.testing.assert_allclose(adapter.mean_std_error[0], adapter.s2[0] ** 0.5 * (0.2 / 1.8) ** 0.5, rtol=1e-6)
    # A change of floor is followed within a few windows.
    for _ in range(25):
        adapter.update("forward", np.array([0.05, 0.0, 0.0]))
    assert adapter.mean[0, 0] == pytest.approx(0.05, abs=0.002)


def test_heading_changes_adapt_on_the_circle() -> None:
    base = CoarseModels(("spin",), np.array([[0.0, 0.0, 3.1]]), np.full((1, 3), 0.05), np.array([10]), 1.0)
    adapter = ModelAdapter(base)
    for _ in range(20):
        adapter.update("spin", np.array([0.0, 0.0, -3.1]))  # 0.08 rad on from +3.1 across +-pi, not 6.2 back
    assert abs(math.remainder(adapter.mean[0, 2] - (-3.1), 2 * math.pi)) < 0.01


def test_bad_settings_and_cycles_are_refused() -> None:
    for bad in (dict(forgetting=0.0), dict(forgetting=1.5), dict(prior_cycles=0.0), dict(min_std=(0.0, 1.0, 1.0))):
        with pytest.raises(ValueError):
            AdaptConfig(**bad)  # type: ignore[arg-type]
    adapter = ModelAdapter(fitted())
    with pytest.raises(ValueError):
        adapter.update("forward", np.array([math.nan, 0.0, 0.0]))
    with pytest.raises(KeyError):
        adapter.update("jump", np.zeros(3))


def test_goal_runner_adapts_to_the_floor_and_no_adapt_keeps_the_model_fixed() -> None:
    # The robot's forward walks a third of what the fitted model says (a slippery floor).
    slippery = {n: LIKE_SHIPPED[i].copy() for i, n in enumerate(NAMES)}
    slippery["forward"] = LIKE_SHIPPED[0] * [1 / 3, 1, 1]
    runs = {}
    for adapt in (AdaptConfig(), None):
        runner = GoalRunner(gait_library(), like_shipped_models(), [(4.0, 0.0)], max_cycles=100,
                            read_state=lambda: ToyWorld({}).seen(True), adapt=adapt)
        status = ToyWorld(slippery, seed=1).drive(runner)
        assert status.reached
        runs["adapt" if adapt else "fixed"] = runner
    adapted, fixed = runs["adapt"], runs["fixed"]
    assert abs(adapted.models.delta("forward")[0] - 0.12) < 0.06  # from 0.36: the cycles' spread is 0.03 m
    np.testing.assert_array_equal(fixed.models.mean, LIKE_SHIPPED)
    assert fixed.adaptation() is None and adapted.adaptation()["updates"] > 0  # type: ignore[index]
    # The planner in force plans with the adapted model, so its one-cycle predictions come right.
    assert adapted.planner.models is adapted.models
    assert np.mean(adapted.prediction_errors_m[-5:]) < 0.05 < np.mean(fixed.prediction_errors_m[-5:])


def test_floor_zones_and_slope() -> None:
    floor = Floor.of([FrictionZone(2, -50, 50, 50, 0.3), parse_friction_zone("3,-1,4,1,0.6")], 1.0)
    assert floor.friction_at(0.0, 0.0, 0.85) == 0.85
    assert floor.friction_at(2.5, 0.0, 0.85) == 0.3
    assert floor.friction_at(3.5, 0.0, 0.85) == 0.6  # the zone given last holds
    gx, gy, gz = floor.gravity()
    assert gx < 0 and gy == 0 and math.hypot(gx, gz) == pytest.approx(9.81)
    assert floor.zones[1].to_text() == "3,-1,4,1,0.6"
    for bad in ("1,2,3", "0,0,1,1,a", "1,0,0,1,0.3", "0,0,1,1,0"):
        with pytest.raises(ValueError):
            parse_friction_zone(bad)
    with pytest.raises(ValueError):
        Floor.of((), 20.0)


def _forward_distance(floor: Floor, cycles: int = 3) -> tuple[float, list[float]]:
    from daisyd.control import ControlLoop, CycleRequest
    from daisyd.gaits import tripod_forward
    from daisyd.sim.backend import PyBulletBackend

    backend = PyBulletBackend(floor=floor)
    try:
        backend.enable()
        loop = ControlLoop(backend)
        for _ in range(cycles):
            loop.play(CycleRequest("forward", tripod_forward(), 1.0))
        pose = backend.true_pose()
        return math.hypot(pose.x, pose.y), list(backend.foot_friction)
    finally:
        backend.close()


def test_a_friction_zone_changes_the_simulated_motion() -> None:
    even, feet_even = _forward_distance(Floor())
    slippery, feet_slippery = _forward_distance(Floor.of([FrictionZone(-50, -50, 50, 50, 0.1)]))
    assert feet_even == [0.85] * 6 and feet_slippery == [0.1] * 6
    assert even > 0.8 and slippery < even - 0.2


def test_each_foot_gets_the_friction_of_the_floor_under_it() -> None:
    from daisyd import robot
    from daisyd.sim.backend import PyBulletBackend

    backend = PyBulletBackend(floor=Floor.of([FrictionZone(0.0, -50, 50, 50, 0.3)]))
    try:
        backend.enable()
        backend.write(np.zeros(robot.N_JOINTS))
        feet = backend.foot_positions()
        expected = [0.3 if x >= 0 else 0.85 for x in feet[:, 0]]
        assert backend.foot_friction == expected and 0.3 in expected and 0.85 in expected
    finally:
        backend.close()


def _goto(*args: str) -> dict:  # type: ignore[type-arg]
    out = subprocess.run([sys.executable, "-m", "daisyd", "goto", *args, "--json"], capture_output=True, text=True,
                         timeout=120, check=True)
    return json.loads(out.stdout)  # type: ignore[no-any-return]


def test_goto_adapts_by_default_and_no_adapt_keeps_the_models() -> None:
    floor = ("--friction-zone=-50,-50,50,50,0.15", "--slope-deg", "2", "--max-cycles", "6")
    adapted = _goto("2", "0", *floor)
    fixed = _goto("2", "0", *floor, "--no-adapt")
    for result in (adapted, fixed):
        assert {"reached", "state", "reason", "final_distance_m", "cycles", "path", "collisions",
                "adapted"} <= set(result)
    assert fixed["adapted"] is None
    forward = adapted["adapted"]["models"]["forward"]
    assert adapted["adapted"]["updates"] >= 4 and forward["cycles"] >= 4
    # On friction 0.15, 2 degrees uphill, the shipped forward walks less per cycle than on the floor it was
    # fitted on (the shipped gait of seed 1: 0.40 m against 0.51; at 1 degree 0.46, within 10 %).
    assert forward["drift"][0] < -0.1 * forward["fitted"][0] and forward["mean"][0] < forward["fitted"][0]


def _experiment(tmp_path: Any, *args: str) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-m", "daisyd", "experiment", "adaptation", *args, "--out", str(tmp_path),
                          "--json"], capture_output=True, text=True, timeout=300, check=True)
    return json.loads(out.stdout)  # type: ignore[no-any-return]


def test_experiment_adaptation_writes_its_table_for_every_seed_and_method(tmp_path) -> None:  # type: ignore[no-untyped-def]
    result = _experiment(tmp_path, "--seeds", "0", "1", "--tasks", "goal_0_5", "--scenarios", "slippery_beyond_x2",
                         "--max-cycles", "2")
    runs = result["runs"]
    assert sorted((r["seed"], r["method"]) for r in runs) == [(0, "adapt"), (0, "fixed"), (1, "adapt"), (1, "fixed")]
    assert all(r["cycles"] == 2 and not r["success"] and r["state"] == "gave_up" for r in runs)
    assert all((r["adapted"] is None) == (r["method"] == "fixed") for r in runs)
    assert all(r["collisions"] == 0 and r["recovery_samples"] is None for r in runs) and result["recoveries"] == []
    assert result["summary"]["adapt"]["runs"] == 2 and len(result["summary"]["fixed"]["failures"]) == 2
    # Every walk counts the cycles that would have tripped the robot (none here: a healthy robot's two cycles).
    assert all(r["trip_cycles"] == 0 and r["first_trip_cycle"] is None for r in runs)
    assert result["summary"]["adapt"]["tripped"] == 0 and result["summary"]["adapt"]["successes_without_trip"] == 0
    table = (tmp_path / "results.md").read_text()
    assert "| past the trip | reached without |" in table
    assert "daisyd experiment adaptation --seeds 0 1" in table and table.count("| slippery_beyond_x2 | goal_0_5 |") == 2
    assert (tmp_path / "paths.png").stat().st_size > 0 and json.loads((tmp_path / "results.json").read_text())["runs"]


def test_experiment_adaptation_recovers_from_a_dead_joint_once_and_walks_around_obstacles(tmp_path) -> None:  # type: ignore[no-untyped-def]
    args = ("--seeds", "0", "--tasks", "goal_5_0", "--scenarios", "dead_middle_right_base,all_three",
            "--max-cycles", "2", "--recovery-samples", "1600")
    result = _experiment(tmp_path, *args)
    # One recovery for the joint and seed, shared by both scenarios' adapt walks: the base still carries
    # the limp robot, so it is a re-fit of the four primitives, 1,600 samples.
    [recovery] = result["recoveries"]
    assert recovery["joint"] == "middle_right_base:limp" and recovery["samples"] == 1600
    assert recovery["retrained"] == [] and "error" not in recovery
    for r in result["runs"]:
        assert r["recovery_samples"] == (1600 if r["method"] == "adapt" else None)
    rows = {(row["scenario"], row["method"]): row for row in result["by_scenario"]}
    assert set(rows) == {(s, m) for s in ("dead_middle_right_base", "all_three") for m in ("adapt", "fixed")}
    assert rows[("all_three", "adapt")]["recovery_samples_max"] == 1600
    saved = tmp_path / "recovered" / "middle_right_base_limp_seed0" / "recovery.json"
    first = saved.stat().st_mtime_ns
    again = _experiment(tmp_path, *args)  # the same command again: the recovery is reused, not played again
    assert saved.stat().st_mtime_ns == first and again["recoveries"] == result["recoveries"]
    table = (tmp_path / "results.md").read_text()
    assert "| middle_right_base:limp | 0 | 1600 |" in table and "| all_three | goal_5_0 | adapt |" in table


def test_every_obstacle_scenario_keeps_its_goal_clear() -> None:
    from daisyd.obstacles import KeepOut
    from daisyd.planner.adaptation_experiment import SCENARIOS, obstacles_for
    from daisyd.planner.experiment import TASKS

    for scenario in SCENARIOS.values():
        if scenario.obstacles:
            for task in scenario.tasks:
                goal = TASKS[task][-1]
                KeepOut(obstacles_for(goal)).check_goal(goal, (0.0, 0.0))  # raises for a goal inside a zone


def test_goto_saves_the_adapted_models_as_a_new_version_without_overwriting(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import shutil

    from daisyd.library import SHIPPED_LIBRARY, PrimitiveLibrary, list_versions

    library = tmp_path / "lib"
    shutil.copytree(SHIPPED_LIBRARY, library)
    walked = PrimitiveLibrary.load(library).version
    before = {v: (library / "versions" / f"{v:04d}" / "library.json").read_bytes() for v in list_versions(library)}
    result = _goto("2", "0", "--library", str(library), "--friction-zone=-50,-50,50,50,0.3", "--max-cycles", "3",
                   "--save-adapted")
    assert list_versions(library) == [*before, walked + 1]
    assert all((library / "versions" / f"{v:04d}" / "library.json").read_bytes() == b for v, b in before.items())
    saved = PrimitiveLibrary.load(library)
    models = CoarseModels.from_library(saved)  # fitted on the same primitives: accepted for planning
    forward = result["adapted"]["models"]["forward"]
    np.testing.assert_allclose(models.delta("forward"), forward["mean"], atol=1e-4)
    assert saved.provenance["coarse_models"]["adapted_from_version"] == walked
    with pytest.raises(subprocess.CalledProcessError):
        _goto("2", "0", "--save-adapted")  # not into the shipped library
