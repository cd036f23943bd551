"""Training inside the tracked area: episodes end at the edge, on a tilt and on tracking loss; blind
samples are kept and not rewarded; without teleports the reset gait walks the robot back, and the
simulator that behaves as hardware never moves the robot by itself."""

from __future__ import annotations

import math
import sqlite3
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from test_training import TINY

from daisyd import robot
from daisyd.control import ControlLoop, CycleRecord, CycleRequest, Sample
from daisyd.learning.storage import blob_to_state
from daisyd.learning.train import TrainingSession, run_lockstep
from daisyd.primitives import ToPose
from daisyd.sim.backend import PyBulletBackend, TeleportRefused
from daisyd.types import Pose, RobotState
from daisyd.workspace import RESET_TAG, Area, Homing

torch.set_num_threads(1)


def standing(x: float, y: float, yaw: float = 0.0, valid: bool = True, roll: float = 0.0, t: float = 0.0) -> RobotState:
    return RobotState(t, robot.STAND_POSE.copy(), np.zeros(robot.N_JOINTS),
                      Pose(x, y, robot.stand_height(), roll, 0.0, yaw), valid)


def test_area_parses_and_measures_the_edge() -> None:
    a = Area.parse("2,-2,-2,2")
    assert (a.x_min, a.x_max, a.y_min, a.y_max) == (-2.0, 2.0, -2.0, 2.0) and a.centre == (0.0, 0.0)
    assert a.edge_distance(1.5, 0.0) == pytest.approx(0.5) and a.edge_distance(3.0, 0.0) == pytest.approx(-1.0)
    for bad in ("1,2,3", "a,b,c,d", "0,0,0,1", "nan,0,1,1"):
        with pytest.raises(ValueError):
            Area.parse(bad)


def test_the_no_teleport_simulator_never_moves_the_robot_by_itself() -> None:
    sim = PyBulletBackend(teleport=False, tracked_area=Area(-1.0, 1.0, -1.0, 1.0))
    try:
        with pytest.raises(TeleportRefused):
            sim.reset()
        assert sim.read().pose_valid
        sim.operator_place(Pose(2.0, 0.0, robot.stand_height()))  # a person carries it out of the area
        assert sim.operator_placements == 1
        s = sim.read()
        assert not s.pose_valid  # the tracker does not see it there
        assert math.hypot(sim.true_pose().x - 2.0, sim.true_pose().y) < 0.05
    finally:
        sim.close()


def test_episodes_end_at_the_edge_on_a_tilt_and_when_tracking_is_lost(tmp_path: Path) -> None:
    session = TrainingSession(tmp_path / "run", replace(TINY, area=(-2.0, -2.0, 2.0, 2.0), area_margin_m=0.5))

    def cycle(states: list[RobotState], end: RobotState) -> CycleRecord:
        samples = [Sample(k, k / len(states), s, s.q, s.q) for k, s in enumerate(states)]
        return CycleRecord("forward", 0.5, states[0], samples, end, True)

    assert session._workspace_end(cycle([standing(0, 0), standing(0.5, 0)], standing(1.0, 0))) == ""
    assert "edge" in session._workspace_end(cycle([standing(0, 0), standing(1.2, 0)], standing(1.6, 0)))
    assert "tilted" in session._workspace_end(cycle([standing(0, 0), standing(0.1, 0, roll=0.6)], standing(0.2, 0)))
    assert session._workspace_end(cycle([standing(0, 0), standing(0.1, 0, valid=False)], standing(0.2, 0))) \
        == "tracking lost"
    session.close()
    # Without an area, none of these rules apply (the simulator's teleporting runs).
    free = TrainingSession(tmp_path / "free", TINY)
    assert free._workspace_end(cycle([standing(0, 0)], standing(5.0, 0, valid=False))) == ""
    free.close()


def test_blind_samples_are_stored_but_get_no_reward_and_are_not_learned_from(tmp_path: Path) -> None:
    session = TrainingSession(tmp_path / "run", TINY)
    store = session.store
    cid = store.begin_cycle(1, 0, "forward", 0.5, standing(0, 0), standing(0, 0), "train")
    for k in range(6):
        store.add_sample(cid, k, k / 6, standing(0.01 * k, 0, valid=k not in (2, 3), t=0.05 * k), robot.STAND_POSE,
                         robot.STAND_POSE)
    store.close_cycle(cid, standing(0.06, 0, t=0.3), True, session.config.rewards)
    assert store.count_samples() == 6
    tr = store.transitions()
    blind = ~np.isfinite(tr.rewards["forward"])
    # Samples 1->2, 2->3 and 3->4 touch an untracked pose: no reward for them.
    assert blind.sum() == 3 and np.isfinite(tr.rewards["forward"][[0, 4, 5]]).all()
    before = len(session.buffer)
    session._load_new_transitions()
    assert len(session.buffer) - before == 3
    session.close()


def test_homing_walks_the_simulated_robot_from_a_corner_to_the_centre() -> None:
    sim = PyBulletBackend()
    try:
        sim.reset(Pose(1.2, -1.0, robot.stand_height(), yaw=2.5))
        loop = ControlLoop(sim)
        sim.enable()
        homing = Homing((0.0, 0.0, 0.0), read_state=sim.read)
        request = homing(None)
        names = []
        while request is not None:
            assert request.tag == RESET_TAG
            names.append(request.name)
            request = homing(loop.play(request))
        end = sim.true_pose()
        assert not homing.needs_operator, homing.needs_operator
        assert math.hypot(end.x, end.y) < 0.35 and abs(end.yaw) < 0.6
        assert "reset_forward" in names and len(names) < 40
    finally:
        sim.close()


def test_without_teleports_training_stays_in_the_area_and_resets_are_stored_apart(tmp_path: Path) -> None:
    # The robot starts 0.5 m from two edges, inside the margin: the reset gait walks it to the centre first.
    area = (-0.5, -0.5, 3.0, 3.0)
    config = replace(TINY, area=area, area_margin_m=0.6, teleport=False)
    session = run_lockstep(TrainingSession(tmp_path / "run", config))
    assert session.finished and session.samples == 80 and session.reset_samples > 0
    assert session.operator_calls() == []
    con = sqlite3.connect(tmp_path / "run" / "samples.sqlite")
    purposes = dict(con.execute("SELECT purpose, COUNT(*) FROM cycles GROUP BY purpose").fetchall())
    states = [blob_to_state(b) for (b,) in con.execute("SELECT state FROM samples")]
    con.close()
    assert purposes["reset"] >= 1 and purposes["train"] == 4
    a = Area(area[0], area[2], area[1], area[3])
    assert all(s.pose_valid and a.contains(s.pose.x, s.pose.y) for s in states)
    # Training began where the reset gait left it: inside the margin, facing the centre with room ahead.
    first = session.store.transitions(purpose="train", states=True)
    session.close()
    assert first.state is not None
    x, y, yaw = first.state[0, 1], first.state[0, 2], first.state[0, 6]
    homing = Homing((1.25, 1.25, 0.0), area=a, margin_m=0.6)
    assert a.edge_distance(x, y) >= 0.6 and homing.room_ahead(x, y, yaw) >= 1.0
    assert abs(math.remainder(math.atan2(1.25 - y, 1.25 - x) - yaw, 2 * math.pi)) < 0.6


def test_room_ahead_and_the_turn_that_starts_an_episode_where_the_robot_is() -> None:
    area = Area(-2.0, 2.0, -2.0, 2.0)
    homing = Homing((0.0, 0.0, 0.0), area=area, margin_m=0.5)
    assert homing.room_m == pytest.approx(1.5)
    assert homing.room_ahead(1.4, 0.0, math.pi) == pytest.approx(2.9)  # across to the far margin
    assert homing.room_ahead(1.4, 0.0, 0.0) == pytest.approx(0.1)
    assert homing.room_ahead(1.8, 0.0, math.pi) == 0.0  # inside the margin: no room
    # Near the +x edge facing it: turn round towards the centre, no walk.
    assert homing.decide(standing(1.4, 0.0, yaw=0.0)) in ("turn_left", "turn_right")
    assert homing.decide(standing(1.4, 0.0, yaw=math.pi - 0.2)) is None and not homing.needs_operator
    # Inside the margin: walk in first.
    walker = Homing((0.0, 0.0, 0.0), area=area, margin_m=0.5)
    assert walker.decide(standing(1.8, 0.0, yaw=math.pi)) == "forward"


def test_homing_stands_a_robot_lying_on_its_belly_up_before_it_walks_and_asks_when_it_stays_down() -> None:
    """A robot lying level on its belly (a policy that folded its legs) is not home: the reset stands it up
    first, then walks it back; one that stays down after the stand-ups asks the operator."""
    sim = PyBulletBackend()
    try:
        sim.reset(Pose(0.3, 0.2, robot.stand_height()))
        loop = ControlLoop(sim)
        sim.enable()
        down = robot.STAND_POSE.copy()
        down[1::3] += 0.9  # every knee lifted: the body lands on its belly, level
        loop.play(CycleRequest("lie_down", ToPose(down), 2.0, 100))
        assert sim.true_pose().z < 0.45 * robot.stand_height() and sim.true_pose().tilt < 0.1
        homing = Homing((0.0, 0.0, 0.0), read_state=sim.read)
        request = homing(None)
        names = []
        while request is not None:
            names.append(request.name)
            request = homing(loop.play(request))
        assert names[0] == "reset_stand_up" and names.count("reset_stand_up") == 1, names
        assert not homing.needs_operator, homing.needs_operator
        end = sim.true_pose()
        assert end.z > 0.9 * robot.stand_height() and math.hypot(end.x, end.y) < 0.35
    finally:
        sim.close()
    lying = standing(0.5, 0.0)
    lying = RobotState(lying.t, lying.q, lying.qd, Pose(0.5, 0.0, 0.05), True)
    homing = Homing((0.0, 0.0, 0.0), max_stand_ups=2)
    assert [homing.decide(lying) for _ in range(2)] == ["stand_up", "stand_up"]
    assert homing.decide(lying) is None and homing.done
    assert homing.needs_operator.startswith("the body is down at 0.05 m"), homing.needs_operator
