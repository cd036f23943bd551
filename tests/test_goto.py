"""The goal runner as a loop scheduler, walking in the simulator, and ``daisyd goto``."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_coarse import gait_library, record, state
from test_mpc import toy_models

from daisyd.cli import main
from daisyd.control import ControlLoop, CycleRecord
from daisyd.library import PrimitiveLibrary
from daisyd.planner.coarse import SECTION, CoarseModels, fit_in_sim
from daisyd.planner.goals import GOAL_TAG, GoalRunner, parse_waypoints
from daisyd.planner.runner import run_goal_episode
from daisyd.primitives import StandStill


def goal_record(name: str, x: float, y: float, yaw: float, valid: bool = True) -> CycleRecord:
    return record(name, state(0, 0, 0), state(x, y, yaw, valid), tag=GOAL_TAG)


def test_parse_waypoints() -> None:
    assert parse_waypoints("0,4; -4,4;-4,0") == [(0.0, 4.0), (-4.0, 4.0), (-4.0, 0.0)]
    for bad in ("", "1,2,3", "1;2", "a,b", "nan,1", "1,inf"):
        with pytest.raises(ValueError):
            parse_waypoints(bad)


def test_runner_stands_while_tracking_is_lost_then_carries_on() -> None:
    runner = GoalRunner(gait_library(), toy_models(), [(0.0, 2.0)], max_cycles=10,
                        read_state=lambda: state(0.0, 0.0, 0.0))
    assert runner(None).name == "turn_left"  # type: ignore[union-attr]
    assert runner.status().plan == ("turn_left", "forward", "forward")
    lost = runner(goal_record("turn_left", 0.0, 0.0, math.pi / 2, valid=False))
    assert lost is not None and lost.name == "stand" and isinstance(lost.primitive, StandStill)
    assert runner.status().state == "waiting_for_tracker"
    back = runner(goal_record("stand", 0.0, 0.0, math.pi / 2))
    assert back is not None and back.name == "forward" and runner.status().state == "running"
    assert runner(goal_record("forward", 0.0, 1.0, math.pi / 2)).name == "forward"  # type: ignore[union-attr]
    assert runner(goal_record("forward", 0.05, 1.9, math.pi / 2)) is None  # within 0.3 m: arrived
    status = runner.status()
    assert status.reached and status.cycles == 4 and status.index == 1
    assert status.path == ((0.0, 0.0), (0.0, 0.0), (0.0, 1.0), (0.05, 1.9))
    assert json.loads(json.dumps(status.to_json()))["reached"] is True
    assert runner(None) is None


def test_runner_walks_waypoints_in_order_and_gives_up_after_max_cycles() -> None:
    runner = GoalRunner(gait_library(), toy_models(), [(1.0, 0.0), (1.0, 3.0)], max_cycles=3,
                        read_state=lambda: state(0.0, 0.0, 0.0))
    assert runner(None).name == "forward"  # type: ignore[union-attr]
    # At the first waypoint: the next one is 3 m to the left, so the plan turns left.
    assert runner(goal_record("forward", 1.0, 0.0, 0.0)).name == "turn_left"  # type: ignore[union-attr]
    assert runner.status().index == 1
    assert runner(goal_record("turn_left", 1.0, 0.0, math.pi / 2)) is not None
    assert runner(goal_record("forward", 1.0, 1.0, math.pi / 2)) is None
    assert runner.status().state == "gave_up" and not runner.status().reached


def test_runner_gives_up_when_no_sequence_makes_progress() -> None:
    # Turns that barely turn and step forward: for a goal behind, nothing beats standing, even at H=6.
    mean = np.array([[1.0, 0.0, 0.0], [0.1, 0.0, -0.05], [0.1, 0.0, 0.05], [0.0, 0.0, 0.0]])
    models = CoarseModels(("forward", "turn_right", "turn_left", "stand"), mean, np.zeros((4, 3)),
                          np.ones(4, dtype=int), 1.0)
    runner = GoalRunner(gait_library(), models, [(-3.0, 0.0)], stuck_cycles=4, read_state=lambda: state(0, 0, 0))
    names = [runner(None)]
    while names[-1] is not None:
        names.append(runner(goal_record("stand", 0.0, 0.0, 0.0)))
    assert [r.name for r in names[:-1] if r is not None] == ["stand"] * 4
    status = runner.status()
    assert status.state == "stuck" and status.done and not status.reached and status.cycles == 4
    # With a turn that turns, the deeper search finds the way round instead.
    assert GoalRunner(gait_library(), toy_models(), [(-3.0, 0.0)],
                      read_state=lambda: state(0, 0, 0))(None).name != "stand"  # type: ignore[union-attr]


def test_runner_without_a_state_source_stands_first() -> None:
    runner = GoalRunner(gait_library(), toy_models(), [(2.0, 0.0)])
    assert runner(None).name == "stand"  # type: ignore[union-attr]
    assert runner(goal_record("stand", 0.0, 0.0, 0.0)).name == "forward"  # type: ignore[union-attr]


def test_runner_refuses_bad_goals() -> None:
    for wps in ([], [(0.0, math.nan)]):
        with pytest.raises(ValueError):
            GoalRunner(gait_library(), toy_models(), wps)
    with pytest.raises(ValueError, match="tolerance"):
        GoalRunner(gait_library(), toy_models(), [(1.0, 1.0)], tolerance_m=0.0)


def test_runner_drives_a_real_loop_through_waypoints_with_tracker_noise_and_dropouts() -> None:
    lib = gait_library()
    models = fit_in_sim(lib, cycles=8, seed=0)
    seen: list[str] = []
    result = run_goal_episode(lib, models, [(1.0, 0.0), (1.0, 1.2)], tracking_noise_m=0.02, tracking_dropout=0.3,
                              max_cycles=40, seed=2, on_cycle=lambda s: seen.append(s.state))
    assert result.reached, result
    assert result.final_distance_m < 0.5
    assert max(result.waypoint_distances_m) < 0.5
    assert "waiting_for_tracker" in seen and "stand" in result.primitives  # dropouts were met and waited out
    assert result.cycles == len(result.primitives) and len(result.path) == result.cycles + 1


def test_runner_plugs_into_a_control_loop_it_does_not_own() -> None:
    from daisyd.sim.backend import PyBulletBackend

    backend = PyBulletBackend(seed=0)
    try:
        runner = GoalRunner(gait_library(), toy_models(), [(2.0, 0.0)], max_cycles=2, read_state=backend.read)
        loop = ControlLoop(backend, scheduler=runner)
        for _ in range(10):
            loop.tick()
        assert runner.status().cycles == 0  # not enabled: nothing is asked of the scheduler, nothing moves
        backend.enable()
        while not runner.done:
            loop.tick()
        assert runner.status().cycles == 2 and runner.status().state == "gave_up"
        assert backend.true_pose().x > 0.5  # two forward cycles of the real gait
    finally:
        backend.close()


def _goto(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "daisyd", "goto", *args], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def fitted_library(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("lib")
    lib = gait_library()
    lib.sections[SECTION] = fit_in_sim(lib, cycles=8, seed=0).to_section()
    lib.save(path)
    return path


def test_goto_prints_only_the_result_json(fitted_library: Path) -> None:
    out = _goto("-1", "1.5", "--library", str(fitted_library), "--tracking-noise", "0.02", "--seed", "1", "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert set(result) == {"reached", "final_distance_m", "cycles", "path"}
    assert result["reached"] is True and result["final_distance_m"] < 0.5
    assert len(result["path"]) == result["cycles"] + 1
    np.testing.assert_allclose(result["path"][0], [0.0, 0.0], atol=0.02)
    assert math.dist(result["path"][-1], [-1.0, 1.5]) == pytest.approx(result["final_distance_m"], abs=1e-3)


def test_goto_with_too_few_cycles_does_not_reach(fitted_library: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["goto", "3", "0", "--library", str(fitted_library), "--max-cycles", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["reached"] is False and result["cycles"] == 2 and result["final_distance_m"] > 2.0


def test_goto_rejects_bad_input_with_exit_2(fitted_library: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    lib = str(fitted_library)
    only_stand = tmp_path / "stand_only"
    PrimitiveLibrary({"stand": StandStill()}).save(only_stand)
    # One through a real process (exit status and clean stdout), the rest through the same entry point in-process.
    out = _goto("nan", "1", "--library", lib, "--json")
    assert out.returncode == 2 and "finite" in out.stderr and out.stdout == "", out.stderr
    cases = [
        (["1", "1", "--library", str(only_stand)], "no primitive that moves"),
        (["1", "1", "--waypoints", "1,2;oops", "--library", lib], "waypoint"),
        (["1", "1", "--controller", "lstm", "--library", lib], "invalid choice"),
        (["1", "1", "--controller", "nn", "--library", lib], "sinusoid"),
        (["1", "1", "--library", str(tmp_path / "missing")], "no primitive library"),
        (["1", "1", "--tracking-dropout", "1.5", "--library", lib], "probability"),
        (["1", "1", "--max-cycles", "0", "--library", lib], "max-cycles"),
    ]
    for args, message in cases:
        try:
            code = main(["goto", *args, "--json"])
        except SystemExit as e:  # argparse's own errors
            code = int(e.code or 0)
        captured = capsys.readouterr()
        assert code == 2, args
        assert message in captured.err and captured.out == "", (args, captured.err)
