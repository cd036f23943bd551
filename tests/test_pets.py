"""The PETS baseline (ensemble, trajectory sampling, CEM, SAC-data transitions) and ``daisyd experiment paper``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_coarse import gait_library

from daisyd import robot
from daisyd.cli import main
from daisyd.learning.rewards import RewardConfig
from daisyd.learning.storage import SampleStore
from daisyd.planner.pets import (
    ACTION_DIM,
    STATE_DIM,
    CEMPlanner,
    Dataset,
    PETSConfig,
    PETSModel,
    sac_run_budget,
    train_own_loop,
    transitions_from_sac_runs,
)
from daisyd.types import Pose, RobotState

SMALL = PETSConfig(hidden=32, layers=2, ensemble_size=5, particles=10, population=40, elites=6, horizon=3,
                   cem_iterations=3, train_steps=400)


def toy_data(n: int, rng: np.random.Generator) -> Dataset:
    """A robot whose body moves 0.1 m in x per rad/s of joint 0's velocity per step, and whose joints
    integrate their velocities over 0.1 s."""
    s = rng.normal(0.0, 0.3, (n, STATE_DIM))
    s[:, robot.N_JOINTS:robot.N_JOINTS + 2] = rng.uniform(-2, 2, (n, 2))
    s[:, -1] = rng.uniform(-np.pi, np.pi, n)
    a = rng.uniform(-1.5, 1.5, (n, ACTION_DIM))
    s2 = s.copy()
    s2[:, :robot.N_JOINTS] += 0.1 * a
    s2[:, robot.N_JOINTS] += 0.1 * a[:, 0]
    data = Dataset()
    data.add(s, a, s2)
    return data


def test_ensemble_learns_a_known_system_and_its_members_differ() -> None:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    model = PETSModel(SMALL)
    data = toy_data(2000, rng)
    model.train(data)
    test = toy_data(200, np.random.default_rng(1))
    gen = torch.Generator().manual_seed(0)
    states = torch.as_tensor(test.states, dtype=torch.float32).expand(5, 200, STATE_DIM).clone()
    actions = torch.as_tensor(test.actions, dtype=torch.float32).expand(5, 200, ACTION_DIM).clone()
    pred = model.step_particles(states, actions, gen).mean(0).numpy()
    true_dx = test.next_states[:, robot.N_JOINTS] - test.states[:, robot.N_JOINTS]
    pred_dx = pred[:, robot.N_JOINTS] - test.states[:, robot.N_JOINTS]
    assert np.corrcoef(true_dx, pred_dx)[0, 1] > 0.9
    assert np.mean(np.abs(pred_dx - true_dx)) < 0.04  # the effect spans +-0.15 m
    # Bootstrap resamples and separate initialisations: the members' means are not all the same.
    with torch.no_grad():
        from daisyd.planner.pets import model_input

        mean, _ = model.net(model_input(states, actions))
    assert float(mean.std(0).mean()) > 1e-4


def test_cem_through_the_model_drives_towards_the_goal() -> None:
    torch.set_num_threads(1)
    model = PETSModel(SMALL)
    model.train(toy_data(2000, np.random.default_rng(0)))
    start = np.zeros(STATE_DIM)
    ahead = CEMPlanner(model, np.array([2.0, 0.0])).act(start)
    behind = CEMPlanner(model, np.array([-2.0, 0.0])).act(start)
    assert ahead.shape == (ACTION_DIM,) and np.all(np.isfinite(ahead))
    assert ahead[0] > 0.5 and behind[0] < -0.5  # joint 0 is the one that moves the body
    assert np.all(np.abs(ahead) <= robot.MAX_SPEED + 1e-6)
    # Cost of a candidate is lower when its rollout ends nearer the goal.
    planner = CEMPlanner(model, np.array([2.0, 0.0]))
    cand = torch.zeros(2, SMALL.horizon, ACTION_DIM)
    cand[0, :, 0] = 1.5
    cand[1, :, 0] = -1.5
    cost = planner.cost(start, cand)
    assert cost[0] < cost[1]


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match="multiple"):
        PETSConfig(ensemble_size=7, particles=20)
    with pytest.raises(ValueError, match="elites"):
        PETSConfig(population=4, elites=5)


def _state(k: int, valid: bool = True) -> RobotState:
    q = robot.STAND_POSE + 0.01 * k
    return RobotState(t=0.02 * k, q=q, qd=np.zeros(robot.N_JOINTS), pose=Pose(0.01 * k, 0.0, 0.2, yaw=0.1),
                      pose_valid=valid)


def test_transitions_from_a_real_sac_sample_store(tmp_path: Path) -> None:
    run = tmp_path / "forward_sinusoid_seed0"
    store = SampleStore(run / "samples.sqlite")
    rewards = RewardConfig()
    for complete in (True, False):
        cycle = store.begin_cycle(0, 0, "forward", 2.0, _state(0), _state(0))
        for k in range(20):
            s = _state(k, valid=k != 7)
            store.add_sample(cycle, k, k / 100, s, s.q, s.q)
        store.close_cycle(cycle, _state(20), complete, rewards)
    store.close()
    data = transitions_from_sac_runs([run], stride=5)
    # 15 pairs 5 samples apart in the whole cycle, less the two that touch the untracked sample 7;
    # the cut-short cycle is left out.
    assert len(data) == 13
    np.testing.assert_allclose(data.actions, 0.5)  # 0.05 rad in 0.1 s
    np.testing.assert_allclose(data.next_states[:, robot.N_JOINTS] - data.states[:, robot.N_JOINTS], 0.05)
    assert sac_run_budget([run]) == (20, pytest.approx(0.4))  # the whole cycle's samples, 2 s / 100 each
    with pytest.raises(FileNotFoundError):
        transitions_from_sac_runs([tmp_path / "missing"], stride=5)


def test_own_loop_collects_its_budget_in_the_simulator() -> None:
    torch.set_num_threads(1)
    cfg = PETSConfig(hidden=32, layers=2, population=8, elites=2, horizon=2, cem_iterations=1, train_steps=20)
    model, result = train_own_loop(cfg, (1.0, 0.0), budget=12, trial_steps=3, random_steps=6)
    assert result.samples == 12 and result.trials == 2 and len(result.trial_distances_m) == 2
    assert model.trained_on == 12


def test_experiment_command_writes_results_table_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lib = tmp_path / "lib"
    gait_library().save(lib)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "daisyd", "experiment", "paper", "--library", str(lib), "--out", str(out),
           "--seeds", "1", "--tasks", "goal_5_0", "--methods", "hierarchy_sinusoid,pets,pets_sac", "--max-cycles", "3",
           "--pets-budget", "8", "--pets-random-steps", "4", "--pets-trial-steps", "4", "--pets-max-steps", "3",
           "--pets-population", "8", "--pets-horizon", "2", "--pets-train-steps", "10", "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)["summary"]
    hierarchy = summary["hierarchy_sinusoid"]["goal_5_0"]
    assert hierarchy["cycles_mean"] == 3.0 and hierarchy["successes"] == 0  # walking to goals: test_goto.py
    assert summary["pets"]["goal_5_0"]["steps_mean"] == 3.0
    assert "pets_sac" not in summary  # no SAC data beside this library: reported as not run
    results = json.loads((out / "results.json").read_text())
    assert results["methods"]["pets_sac"]["available"] is False
    assert results["methods"]["pets"]["samples"] == 8
    assert "| hierarchy_sinusoid | goal_5_0 | 0/1 |" in (out / "results.md").read_text()
    assert (out / "trajectories_hierarchy_sinusoid.png").stat().st_size > 10_000
    assert "episode" in done.stderr  # the progress bar
    assert main(["experiment", "paper", "--out", str(out), "--methods", "magic"]) == 2
    assert "unknown" in capsys.readouterr().err


def test_pets_budget_matches_the_hierarchys_robot_time() -> None:
    from daisyd.planner.experiment import ExperimentConfig, MethodInfo, matched_pets_budget

    cfg = ExperimentConfig(methods=("hierarchy_sinusoid", "pets"))
    infos = {"hierarchy_sinusoid": MethodInfo("hierarchy_sinusoid", 35_000, 700.0, "library")}
    assert matched_pets_budget(cfg, {"sinusoid": None}, infos, 0.2) == 3500
    with pytest.raises(ValueError, match="give its library or a PETS budget"):
        matched_pets_budget(cfg, {"sinusoid": None}, {}, 0.2)


def test_hierarchy_budget_counts_the_forward_run_the_turn_learned_from() -> None:
    from daisyd.library import PrimitiveLibrary
    from daisyd.planner.coarse import CoarseModels
    from daisyd.planner.experiment import hierarchy_budget

    lib = PrimitiveLibrary(provenance={"forward": {"samples": 12_000}, "turn_right": {"samples": 11_000,
                                                                                        "prior_samples": 20_000}},
                           sections={"timing": {"train_period_s": 2.0, "test_period_s": 1.0}})
    models = CoarseModels(("forward",), np.zeros((1, 3)), np.zeros((1, 3)), np.array([50]), 1.0, {"samples": 5000})
    samples, seconds, parts = hierarchy_budget(lib, models)
    assert samples == 12_000 + 11_000 + 8_000 + 5_000
    assert seconds == pytest.approx(31_000 * 2.0 / 100 + 5000 * 1.0 / 100)
    assert parts["forward_run_beyond_the_kept_iteration"] == 8_000
