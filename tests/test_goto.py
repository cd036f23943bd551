"""The goal runner as a loop scheduler, walking in the simulator, and ``daisyd goto``."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_coarse import gait_library, record, state
from test_mpc import toy_models

from daisyd.cli import main
from daisyd.control import ControlLoop, CycleRecord
from daisyd.library import PrimitiveLibrary
from daisyd.planner.coarse import SECTION, CoarseModels, fit_in_sim
from daisyd.planner.goals import GOAL_TAG, GoalRunner, GoalStatus, parse_waypoints
from daisyd.planner.runner import run_goal_episode
from daisyd.primitives import StandStill
from daisyd.types import RobotState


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


def test_horizons_the_search_cannot_afford_are_refused_and_the_deeper_search_is_capped() -> None:
    from daisyd.planner.mpc import MAX_PLAN_SEQUENCES

    assert MAX_PLAN_SEQUENCES == 4 ** 8
    with pytest.raises(ValueError, match="at most 8"):
        GoalRunner(gait_library(), toy_models(), [(3.0, 0.0)], horizon=9)
    assert GoalRunner(gait_library(), toy_models(), [(3.0, 0.0)], horizon=6).deep_horizon == 8
    assert GoalRunner(gait_library(), toy_models(), [(3.0, 0.0)], horizon=3).deep_horizon == 6
    assert GoalRunner(gait_library(), toy_models(), [(3.0, 0.0)], horizon=8).deep_horizon == 0


#: Mean cycle deltas (dx m, dy m, dyaw rad) like the shipped sinusoid library's, and their spread from
#: cycle to cycle: the toy world below walks like that library does.
LIKE_SHIPPED = np.array([[0.36, -0.012, -0.066], [-0.055, 0.010, -0.70], [-0.010, -0.071, 0.81], [0.015, 0.0, 0.006]])
SPREAD = np.array([0.03, 0.04, 0.15])


def like_shipped_models() -> CoarseModels:
    return CoarseModels(("forward", "turn_right", "turn_left", "stand"), LIKE_SHIPPED, np.zeros((4, 3)),
                        np.ones(4, dtype=int), 1.0)


class ToyWorld:
    """A robot that plays each asked-for cycle as ``deltas[name]`` (body frame, plus a random spread)
    from its true pose, seen through a tracker with ``noise_m`` (m, and rad for heading) and lost at
    the end of the cycles numbered in ``lost``. Drives a :class:`GoalRunner` through its scheduler
    interface, as a control loop would."""

    def __init__(self, deltas: dict[str, np.ndarray], noise_m: float = 0.0, seed: int = 0,
                 lost: frozenset[int] = frozenset()):
        self.deltas = deltas
        self.noise_m = noise_m
        self.rng = np.random.default_rng(seed)
        self.lost = lost
        self.pose = np.zeros(3)
        self.true_path = [(0.0, 0.0)]
        self.played: list[str] = []

    def seen(self, valid: bool) -> RobotState:
        x, y, yaw = self.pose + self.rng.normal(0.0, self.noise_m, 3)
        return state(float(x), float(y), float(yaw), valid)

    def drive(self, runner: GoalRunner, max_cycles: int = 500) -> GoalStatus:
        from daisyd.planner.coarse import compose

        start = self.seen(True)
        request = runner(None)
        while request is not None and len(self.played) < max_cycles:
            d = self.deltas[request.name] + (self.rng.normal(0.0, 1.0, 3) * SPREAD if request.name != "stand" else 0)
            self.pose = compose(self.pose, d)
            self.played.append(request.name)
            self.true_path.append((float(self.pose[0]), float(self.pose[1])))
            end = self.seen(len(self.played) not in self.lost)
            request = runner(CycleRecord(request.name, 1.0, start, end=end, complete=True, tag=GOAL_TAG))
            start = end
        return runner.status()


def drive_waiting(world: ToyWorld, runner: GoalRunner, max_cycles: int = 500) -> list[str]:
    """Drive ``runner`` as a control loop on its own thread would: a None while the runner is not done
    holds the joints for a tick and asks again; each cycle lasts until the search made ahead is done
    (a cycle is a second; a search, milliseconds). Returns the names of every call's answer."""
    from daisyd.planner.coarse import compose

    answers: list[str] = []
    start = world.seen(True)
    request = runner(None)
    while len(world.played) < max_cycles:
        while request is None and not runner.done:
            answers.append("hold")
            time.sleep(0.001)
            request = runner(None)
        if request is None:
            break
        answers.append(request.name)
        assert runner.planned(5.0)
        world.pose = compose(world.pose, world.deltas[request.name])
        world.played.append(request.name)
        end = world.seen(True)
        request = runner(CycleRecord(request.name, 1.0, start, end=end, complete=True, tag=GOAL_TAG))
        start = end
    return answers


def test_planning_ahead_on_its_thread_decides_as_in_lockstep_and_never_on_the_callers_thread() -> None:
    import threading

    from daisyd.planner import mpc

    deltas = dict(zip(("forward", "turn_right", "turn_left", "stand"), LIKE_SHIPPED, strict=True))
    waypoints = [(4.0, 3.0), (0.0, 5.0), (-3.0, 0.0)]
    lockstep = GoalRunner(gait_library(), like_shipped_models(), waypoints, horizon=6, max_cycles=200)
    world = ToyWorld(deltas, noise_m=0.03, seed=3)
    expected = drive_waiting(world, lockstep)
    assert lockstep.status().reached and "hold" not in expected

    threads: list[str] = []
    plan = mpc.CoarsePlanner.plan

    def spy(self: mpc.CoarsePlanner, *a: object, **kw: object) -> mpc.Plan:
        threads.append(threading.current_thread().name)
        return plan(self, *a, **kw)  # type: ignore[arg-type]

    mpc.CoarsePlanner.plan = spy  # type: ignore[method-assign]
    try:
        threaded = GoalRunner(gait_library(), like_shipped_models(), waypoints, horizon=6, max_cycles=200,
                              planning_thread=True)
        answers = drive_waiting(ToyWorld(deltas, noise_m=0.03, seed=3), threaded)
    finally:
        mpc.CoarsePlanner.plan = plan  # type: ignore[method-assign]
        threaded.close()
    assert threaded.status().reached
    # The same decisions; the caller held the joints only while a search from the tracked pose ran
    # (nothing planned ahead yet, or a waypoint reached sooner than predicted).
    assert [a for a in answers if a != "hold"] == expected
    # Each wait is a run of 1 ms holds, as long as the search took (longer on a busy machine): the
    # waits are counted, not the ticks (each cycle ends only once the search made ahead is done, so
    # the waits do not depend on the machine's speed: 7 here, for 3 waypoints).
    waits = sum(1 for i, a in enumerate(answers) if a == "hold" and (i == 0 or answers[i - 1] != "hold"))
    assert 0 < waits < len(waypoints) + 10, waits
    assert threads and all(name.startswith("daisyd-plan") for name in threads)


def negated_forward(deltas: np.ndarray) -> dict[str, np.ndarray]:
    """The world of a library whose forward walks backwards: every primitive as ``deltas`` says, but forward."""
    world = dict(zip(("forward", "turn_right", "turn_left", "stand"), deltas, strict=True))
    world["forward"] = -deltas[0]
    return world


def test_divergence_stop_fires_when_the_robot_walks_away_from_what_the_models_predict() -> None:
    world = ToyWorld(negated_forward(LIKE_SHIPPED), noise_m=0.03, seed=0)
    runner = GoalRunner(gait_library(), like_shipped_models(), [(5.0, 0.0)], max_cycles=200,
                        read_state=lambda: state(0.0, 0.0, 0.0))
    status = world.drive(runner)
    assert status.state == "diverging" and status.done and not status.reached
    # Six forward cycles walk 2.2 m the wrong way: the stop comes at the end of the window, not at the cap.
    assert status.cycles == runner.diverge_cycles and set(world.played) == {"forward"}
    assert math.hypot(*world.true_path[-1]) < 2.5
    assert re.fullmatch(r"distance to waypoint 1 grew from 5\.0 m to 7\.\d m over the last 6 moving cycles while "
                        r"the plans predicted 2\.\d m of progress: the coarse models do not match the robot; "
                        r"refit them \(daisyd fit\)", status.reason), status.reason
    assert status.to_json()["state"] == "diverging" and status.to_json()["reason"] == status.reason
    assert runner(None) is None  # a terminal state
    # Where the models are wrong only about a turn, the goal behind is reached all the same (no false stop).
    wrong_turn = dict(zip(("forward", "turn_right", "turn_left", "stand"), LIKE_SHIPPED, strict=True))
    wrong_turn["turn_left"] = np.array([0.0, 0.0, 0.4])
    status = ToyWorld(wrong_turn, noise_m=0.03).drive(
        GoalRunner(gait_library(), like_shipped_models(), [(-3.0, 2.0)], read_state=lambda: state(0, 0, 0)))
    assert status.state == "arrived", status


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_divergence_stop_never_fires_on_right_models_with_tracker_noise(seed: int) -> None:
    # Every paper task, goals behind the robot (turns first) and the square's corners included.
    for waypoints in ([(5.0, 0.0)], [(5.0, 5.0)], [(0.0, 5.0)], [(-5.0, 5.0)], [(-5.0, 0.0)], [(0.0, -5.0)],
                      [(0.0, 4.0), (-4.0, 4.0), (-4.0, 0.0)], [(8.5, 8.5)]):
        world = ToyWorld(dict(zip(like_shipped_models().names, LIKE_SHIPPED, strict=True)), noise_m=0.03, seed=seed,
                         lost=frozenset(range(10, 14)))
        runner = GoalRunner(gait_library(), like_shipped_models(), waypoints, max_cycles=300,
                            read_state=lambda: state(0.0, 0.0, 0.0))
        status = world.drive(runner)
        assert status.state == "arrived", (waypoints, status.state, status.reason)


def test_stand_stills_while_tracking_is_lost_are_no_moving_cycles() -> None:
    # Tracking is lost at the end of cycle 2 and comes back after five stand-stills: the stop still
    # waits for six moving cycles, and the stands are counted in the run's cycles only.
    world = ToyWorld(negated_forward(LIKE_SHIPPED), noise_m=0.03, seed=0, lost=frozenset(range(2, 7)))
    runner = GoalRunner(gait_library(), like_shipped_models(), [(5.0, 0.0)], max_cycles=200,
                        read_state=lambda: state(0.0, 0.0, 0.0))
    status = world.drive(runner)
    assert world.played == ["forward"] * 2 + ["stand"] * 5 + ["forward"] * 4
    assert status.state == "diverging" and status.cycles == 11 and "last 6 moving cycles" in status.reason
    # A run that stands for tracking longer than the window is no run that diverges.
    world = ToyWorld(negated_forward(LIKE_SHIPPED), lost=frozenset(range(1, 30)))
    runner = GoalRunner(gait_library(), like_shipped_models(), [(5.0, 0.0)], max_cycles=25,
                        read_state=lambda: state(0.0, 0.0, 0.0))
    assert world.drive(runner).state == "gave_up" and world.played == ["forward"] + ["stand"] * 24


def test_divergence_window_and_margin_are_checked() -> None:
    for kw in ({"diverge_cycles": 1}, {"diverge_margin_m": 0.0}, {"diverge_margin_m": math.nan}):
        with pytest.raises(ValueError, match="diverge"):
            GoalRunner(gait_library(), toy_models(), [(1.0, 1.0)], **kw)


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
    assert set(result) == {"reached", "state", "reason", "final_distance_m", "cycles", "path", "collisions", "adapted",
                           "trip_cycles", "first_trip_cycle"}
    assert result["collisions"] == 0  # no obstacles: nothing to touch
    # The fitted library's gaits keep every joint under the hardware's overspeed trip on the healthy robot.
    assert result["trip_cycles"] == 0 and result["first_trip_cycle"] is None
    assert result["reached"] is True and result["state"] == "arrived" and result["reason"] == ""
    assert result["final_distance_m"] < 0.5
    assert len(result["path"]) == result["cycles"] + 1
    np.testing.assert_allclose(result["path"][0], [0.0, 0.0], atol=0.02)
    assert math.dist(result["path"][-1], [-1.0, 1.5]) == pytest.approx(result["final_distance_m"], abs=1e-3)


def test_goto_with_too_few_cycles_does_not_reach(fitted_library: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["goto", "3", "0", "--library", str(fitted_library), "--max-cycles", "2", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["reached"] is False and result["cycles"] == 2 and result["final_distance_m"] > 2.0
    assert result["state"] == "gave_up" and "cap of 2 cycles" in result["reason"]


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


def test_real_simulator_with_a_negated_forward_model_stops_diverging(fitted_library: Path) -> None:
    import dataclasses

    lib = PrimitiveLibrary.load(fitted_library)
    models = CoarseModels.from_library(lib)
    i = models.index("forward")
    mean = models.mean.copy()
    mean[i] *= -1  # fitted on these very primitives (the fingerprints match), but forward's model is wrong
    wrong = dataclasses.replace(models, mean=mean, after_mean=None, after_counts=None)
    result = run_goal_episode(lib, wrong, [(3.0, 0.0)], tracking_noise_m=0.03, max_cycles=100, seed=0)
    assert result.state == "diverging" and not result.reached, result.summary()
    assert "the coarse models do not match the robot" in result.reason
    assert result.cycles <= 12 and result.final_distance_m < 3.0 + 3.0, result.summary()
    assert result.summary()["state"] == "diverging" and result.summary()["reason"] == result.reason


def stale_library(fitted: Path, directory: Path, *, predate: bool = False) -> Path:
    """``fitted`` saved again with a new forward primitive beside its old coarse models (what
    ``daisyd train`` leaves), or with models saved before fingerprints were recorded."""
    from daisyd.gaits import tripod_forward

    lib = PrimitiveLibrary.load(fitted)
    if predate:
        lib.sections[SECTION] = {k: v for k, v in lib.sections[SECTION].items() if k != "fitted_on"}
    else:
        lib.primitives["forward"] = tripod_forward(stride=0.15)
    lib.save(directory)
    return directory


def test_stale_coarse_models_are_refused_by_every_goal_path_until_refitted(
        fitted_library: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from daisyd.planner.coarse import StaleModelsError
    from daisyd.planner.runner import coarse_models_for

    stale = stale_library(fitted_library, tmp_path / "stale")
    lib = PrimitiveLibrary.load(stale)
    with pytest.raises(StaleModelsError, match="'forward' of library version 1 has changed"):
        coarse_models_for(lib)
    # Models handed in directly are checked too, before anything is simulated.
    old = CoarseModels.from_section(lib.sections[SECTION], order=lib.names)
    with pytest.raises(StaleModelsError, match="forward"):
        run_goal_episode(lib, old, [(1.0, 0.0)])
    out = tmp_path / "paper"
    commands = (["goto", "1", "0", "--library", str(stale), "--json"],
                ["experiment", "paper", "--library", str(stale), "--methods", "hierarchy_sinusoid", "--seeds", "1",
                 "--tasks", "goal_5_0", "--out", str(out)])
    for args in commands:
        assert main(args) == 2, args
        captured = capsys.readouterr()
        assert "'forward'" in captured.err and "run `daisyd fit`" in captured.err and captured.out == "", captured
    assert not out.exists()  # refused before anything ran
    predates = stale_library(fitted_library, tmp_path / "old", predate=True)
    assert main(["goto", "1", "0", "--library", str(predates), "--json"]) == 2
    assert "predate" in capsys.readouterr().err
    # Refitted, the library is accepted.
    assert main(["fit", "--library", str(stale), "--cycles", "8", "--json"]) == 0
    capsys.readouterr()
    assert main(["goto", "1", "0", "--library", str(stale), "--max-cycles", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["cycles"] == 3
