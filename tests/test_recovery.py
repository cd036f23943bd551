"""Recovery from a dead joint: the steady-state re-fit, the choice against the start, and the whole of it on a
tiny budget (re-fit, re-train from the library's own, re-fit)."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daisyd import robot
from daisyd.cli import main
from daisyd.learning.evaluate import EvalResult
from daisyd.learning.storage import read_run
from daisyd.learning.validation import validation_score, within_limits
from daisyd.library import SHIPPED_LIBRARY, PrimitiveLibrary, fingerprint
from daisyd.planner.coarse import SECTION, CoarseModels, check_fitted_on, unsafe_primitives
from daisyd.planner.recovery import (
    SETTLE_TAG,
    TUCK_OF_KIND,
    RecoveryConfig,
    carries,
    choose_against_start,
    fit_on_damaged,
    joint_speeds,
    recover,
    recovery_score,
    start_validation,
    tuck_candidate,
    tucked,
)
from daisyd.planner.runner import run_goal_episode
from daisyd.primitives import MirroredPrimitive, SinusoidPrimitive
from daisyd.sim.damage import DeadJoint

LIMP_SHOULDER = DeadJoint("front_left_shoulder", "limp")


def test_carries() -> None:
    c = RecoveryConfig()
    healthy = np.array([0.5, 0.0, 0.0])
    assert carries("forward", healthy, np.array([0.45, 0.02, 0.05]), c)
    assert not carries("forward", healthy, np.array([0.2, 0.0, 0.0]), c)  # too slow
    assert not carries("forward", healthy, np.array([0.45, 0.0, -0.4]), c)  # walks in a circle
    turn = np.array([0.0, 0.0, -0.8])
    assert carries("turn_right", turn, np.array([0.0, 0.0, -0.6]), c)
    assert not carries("turn_right", turn, np.array([0.0, 0.0, -0.2]), c)
    assert not carries("turn_right", turn, np.array([0.0, 0.0, 0.6]), c)  # the wrong way round
    assert carries("stand", np.zeros(3), np.array([0.1, 0.1, 0.1]), c)
    # A gait that moves as it did but drives a healthy joint past the validation's speed limit does not.
    assert carries("turn_right", turn, np.array([0.0, 0.0, -0.6]), c, speed_ratio=1.79)
    assert not carries("turn_right", turn, np.array([0.0, 0.0, -0.6]), c, speed_ratio=1.81)
    assert not carries("forward", healthy, np.array([0.45, 0.02, 0.05]), c, speed_ratio=math.nan)
    assert carries("stand", np.zeros(3), np.zeros(3), c, speed_ratio=5.0)


def test_config_refusals() -> None:
    for bad in ({"max_samples": 0}, {"fit_cycles": 0}, {"settle_cycles": -1}, {"carry_fraction": 0.0},
                {"validation_cycles": 0}, {"friction": -1.0}):
        with pytest.raises(ValueError):
            RecoveryConfig(**bad)  # type: ignore[arg-type]
    # The start is validated from its re-fit run, which must be as long as a validation.
    with pytest.raises(ValueError, match="settle_cycles \\+ fit_cycles"):
        RecoveryConfig(settle_cycles=0, fit_cycles=2, validation_warmup_cycles=1, validation_cycles=2)
    assert RecoveryConfig(settle_cycles=1, fit_cycles=3).fit_samples(4) == 1600  # settling cycles count


def _validation(speed: float, tilt: float, turn: float = 0.0, drift: float = 0.0) -> dict[str, object]:
    """A forward validation entry as a training run stores it (2 cycles at 1 s), with the training's score."""
    e = EvalResult(speed, drift, turn, math.hypot(speed, drift * speed), tilt, 0, 2, 1.0)
    return {**e.to_json(), "score": validation_score("forward", e)}


def _rows(*validations: dict[str, object]) -> list[dict[str, object]]:
    return [{"iteration": i + 1, "validation": v} for i, v in enumerate(validations)]


def test_an_iteration_less_bad_than_a_start_outside_the_limits_is_kept() -> None:
    """The limp shoulder's figures: the start barely walks with the body tilted past the limit, the first
    iteration walks backwards, the second walks, turning, nearer the limit: the second is kept."""
    c = RecoveryConfig()
    start = _validation(0.0425, 0.258, turn=0.038, drift=0.958)
    backwards, walks = _validation(-0.066, 0.312, turn=0.012, drift=0.387), _validation(0.110, 0.160, turn=0.223,
                                                                                        drift=0.688)
    chosen, why = choose_against_start("forward", start, _rows(backwards, walks), c)
    assert chosen == 2 and "outside the limits" in why and "ranks above the start" in why
    # The training's own score, its drift a ratio to the distance forward, ranks them the other way round.
    assert backwards["score"] > start["score"] > walks["score"]  # type: ignore[operator]
    # No iteration better than the start: the start is kept; a tie keeps it too.
    chosen, why = choose_against_start("forward", start, _rows(backwards, _validation(0.02, 0.3)), c)
    assert chosen == 0 and why.startswith("start") and "iteration 1" not in why
    assert choose_against_start("forward", start, _rows(dict(start)), c)[0] == 0


def test_a_turn_that_still_turns_ranks_above_one_that_keeps_the_limits_standing_still() -> None:
    """The limp shoulder's turn right: its tucked start turns 0.68 rad per cycle with a healthy shoulder
    struck past the speed margin at one tick; the re-trained iteration keeps the margins and turns 0.13.
    Against the healthy turn (0.75 rad per cycle) only the start does a turn's job, and it is kept."""
    c = RecoveryConfig()

    def turn(rate: float, peak: float) -> dict[str, object]:
        e = EvalResult(-0.05, 1.0, -rate, 0.03, 0.1, 0, 2, 1.0, 0.0, peak)
        return {**e.to_json(), "score": validation_score("turn", e)}

    start, still = turn(0.68, 1.94), turn(0.13, 1.1)
    healthy = np.array([-0.03, -0.03, -0.75])
    assert choose_against_start("turn", start, _rows(still), c)[0] == 1  # the limits first, without the healthy turn
    chosen, why = choose_against_start("turn", start, _rows(still), c, healthy)
    assert chosen == 0 and "not doing its job" in why
    # Among those that turn, the limits still come first; one that turns the wrong way does no job.
    assert choose_against_start("turn", start, _rows(still, turn(0.5, 1.2)), c, healthy)[0] == 2
    assert choose_against_start("turn", turn(-0.4, 1.0), _rows(still), c, healthy)[0] == 1


def test_within_the_limits_ranks_above_any_score_outside_them() -> None:
    c = RecoveryConfig()
    outside, inside = _validation(0.5, 0.2), _validation(0.05, 0.1)
    assert within_limits("forward", EvalResult(0.05, 0.0, 0.0, 0.05, 0.1, 0, 2, 1.0))
    assert choose_against_start("forward", outside, _rows(_validation(-0.1, 0.3), inside), c)[0] == 2
    # A start within the limits is not replaced by an iteration outside them, however fast.
    assert choose_against_start("forward", inside, _rows(outside, _validation(0.6, 0.3)), c)[0] == 0
    # Among iterations within the limits, the fastest; a start that fell is beaten by any that scored.
    rows = _rows(_validation(0.02, 0.1), _validation(0.04, 0.12), _validation(0.5, 0.3))
    assert choose_against_start("forward", {"score": None, "falls": 1, "note": "fell during the warm-up"}, rows,
                                c)[0] == 2
    assert choose_against_start("forward", outside, _rows({"score": None, "note": "tracking lost"}), c)[0] == 0
    # Forward that turns past the assessment's limit pays for the turn.
    assert recovery_score("forward", EvalResult(0.3, 0.0, 0.45, 0.3, 0.1, 0, 2, 1.0), c) == pytest.approx(0.0)


def test_the_refit_leaves_out_the_transient_after_a_stand() -> None:
    """Played from a stand with the limp front shoulder, the shipped forward gait's first cycle is the
    move from the stand into the damaged gait (the body rises or lunges): it is played and counted, not
    fitted, and the fitted cycles follow on from where it ended."""
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    fit = fit_on_damaged(library, ["forward"], 2, LIMP_SHOULDER, seed=0, friction=0.85, settle_cycles=1)
    run = fit.runs["forward"]
    assert [r.tag for r in run] == [SETTLE_TAG, "coarse-fit", "coarse-fit"] and fit.records == run[1:]
    assert fit.samples == 300  # the settling cycle's samples count
    for before, after in itertools.pairwise(run):
        assert after.start_pose == before.end_pose
    # The start's validation is its run's: one warm-up cycle, then the validation's cycles, from the stand.
    entry = start_validation("forward", "identity", run, RecoveryConfig())
    healthy = CoarseModels.from_library(library)
    pace = float(healthy.mean[healthy.names.index("forward")][0])
    # The start is already outside the limits: the corner sags, and the gait slows and veers.
    assert entry["cycles"] == 2 and entry["within_limits"] is False and entry["speed_m_s"] < 0.6 * pace


def test_a_budget_under_the_refit_is_refused(tmp_path: Path) -> None:
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    with pytest.raises(ValueError, match="budget"):
        recover(library, LIMP_SHOULDER, tmp_path / "lib", tmp_path / "runs", RecoveryConfig(max_samples=300))


def test_recovery_on_a_tiny_budget(tmp_path: Path) -> None:
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    config = RecoveryConfig(max_samples=3000, fit_cycles=1, settle_cycles=1, max_iterations=1, tuck=True,
                            cycles_per_iteration=3, validation_cycles=1, validation_warmup_cycles=1)
    result = recover(library, LIMP_SHOULDER, tmp_path / "lib", tmp_path / "runs", config)
    # The limp front shoulder drops the shipped forward gait well under 60 % of its healthy pace, and its
    # turn right, which still turns, drives a healthy shoulder past the speed limit: re-trained first.
    assert result.carried["forward"] is False
    assert result.carried["turn_right"] is False
    assert result.retrained == ["turn_right", "forward"]
    assert result.samples_by_step["fit"] == 4 * 2 * 100  # a settling and a fitted cycle of each primitive
    assert result.samples_by_step["tuck:forward"] == 200  # the tucked start's run: the same two cycles
    assert result.samples_by_step["tuck:turn"] == 200  # and turn right's
    # Turn left strikes past the margin in its run's settling cycle from the stand: played tucked, not trained.
    assert result.carried["turn_left"] is False and result.samples_by_step["tuck:turn_left"] == 200
    assert "turn_left" not in result.retrained and result.training["turn_left"]["iterations"] == 0
    left_tucked = result.training["turn_left"]["tucked"]["taken"]
    assert result.kept["turn_left"] == ("tucked" if left_tucked else "start")
    left = PrimitiveLibrary.load(tmp_path / "lib")["turn_left"]
    if left_tucked:  # a sinusoid of its own, which turn right's re-training does not move
        assert fingerprint(left) == fingerprint(tuck_candidate("turn_left", library, LIMP_SHOULDER))
    else:
        assert isinstance(left, MirroredPrimitive)
    training = result.training["forward"]
    assert training["samples"] == 500  # 3 training cycles, a warm-up and a validation cycle
    assert [v["iteration"] for v in training["validations"]] == [1]
    tuck = training["tucked"]
    assert tuck["validation"]["cycles"] == 1 and isinstance(tuck["taken"], bool)
    start = tuck["validation"] if tuck["taken"] else None
    assert training["start_validation"]["cycles"] == 1 and (start is None or training["start_validation"] == start)
    if not training["selected_iteration"]:
        assert result.kept["forward"] == ("tucked" if tuck["taken"] else "start")
    else:
        assert result.kept["forward"] == "retrained"
    # Only a kept re-trained primitive is re-fitted (turn right with turn left while it is the mirror).
    refits = 200 * ((result.kept["forward"] == "retrained")
                    + (result.kept["turn_right"] == "retrained") * (1 if left_tucked else 2))
    assert result.samples_by_step.get("refit", 0) == refits
    assert result.samples == sum(result.samples_by_step.values()) <= config.max_samples
    saved = PrimitiveLibrary.load(tmp_path / "lib")
    assert saved.version == result.version
    models = CoarseModels.from_library(saved)
    check_fitted_on(saved, models)  # the models are of the primitives the recovered library holds
    assert models.info["dead_joint"] == "front_left_shoulder:limp"
    assert saved.provenance["recovery"]["samples"] == result.samples
    # The dead joint's speed is neither charged nor validated in the re-training; the turn's speed charge
    # acts from its first sample, at what its start's validation put it.
    config_of_turn, _ = read_run(tmp_path / "runs" / "recover_turn")
    assert config_of_turn["speed_ignored"] == [LIMP_SHOULDER.name]
    assert config_of_turn["speed_multiplier_floor"] > 0.0
    # What still drives a healthy joint past the trip is left out of planning.
    assert saved.provenance["recovery"]["past_trip"] == result.past_trip
    assert unsafe_primitives(saved) == tuple(result.past_trip)
    assert set(models.names) == set(saved.names) - set(result.past_trip)
    assert CoarseModels.from_library(saved, every=True).names == tuple(saved.names)
    # Every primitive's joint speeds on the damaged robot, from the cycles its model was fitted on.
    assert set(result.joint_speeds) == set(saved.names)
    for name, speeds in result.joint_speeds.items():
        assert speeds["fastest_healthy"] != LIMP_SHOULDER.name and speeds["ratio"] > 0.0
        assert speeds["past_trip"] == (speeds["ratio"] > 2.0) and (name in result.past_trip) == speeds["past_trip"]
    assert result.summary()["past_trip"] == result.past_trip
    kept = {"start": library["forward"], "tucked": tucked(library["forward"], LIMP_SHOULDER)}.get(result.kept["forward"])
    assert kept is None or fingerprint(saved["forward"]) == fingerprint(kept)
    assert fingerprint(saved["forward"]) != fingerprint(library["forward"]) or result.kept["forward"] == "start"
    json.dumps(result.summary())


def test_a_turn_left_past_the_speed_limit_is_played_tucked(tmp_path: Path) -> None:
    """A limp back left shoulder: the shipped turn left (turn right's mirror) drives a healthy joint past the
    speed limit in its first cycle. With no budget left to train, it is still played tucked, and kept
    tucked (a sinusoid of its own) where that ranks above the mirror."""
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    dead = DeadJoint("back_left_shoulder", "limp")
    config = RecoveryConfig(max_samples=1000, fit_cycles=1, settle_cycles=1, validation_cycles=1,
                            validation_warmup_cycles=1)
    result = recover(library, dead, tmp_path / "lib", tmp_path / "runs", config)
    assert result.carried["turn_left"] is False and result.retrained == []
    assert result.samples_by_step == {"fit": 800, "tuck:turn_left": 200} and result.samples == 1000
    report = result.training["turn_left"]
    assert report["iterations"] == 0 and report["samples"] == 0
    assert report["start_validation"]["cycles"] == 1 and report["tucked"]["validation"]["cycles"] == 1
    taken = report["tucked"]["taken"]
    assert result.kept == {"turn_left": "tucked" if taken else "start"}
    saved = PrimitiveLibrary.load(tmp_path / "lib")
    if taken:
        assert fingerprint(saved["turn_left"]) == fingerprint(tuck_candidate("turn_left", library, dead))
        assert saved.provenance["turn_left"]["tucked"]["mirror_of"] == "turn_right"
    else:
        assert isinstance(saved["turn_left"], MirroredPrimitive)
    # Judged through the mirror, as the turn right it mirrors: a turn left turns clockwise there.
    assert report["start_validation"]["heading_change_rad_per_cycle"] < 0
    check_fitted_on(saved, CoarseModels.from_library(saved, every=True))


def test_joint_speeds_name_the_fastest_healthy_joint_and_leave_the_dead_one_apart() -> None:
    peak = np.full(robot.N_JOINTS, 0.5)
    peak[LIMP_SHOULDER.index] = 3.0  # a limp joint swinging free
    peak[robot.JOINT_NAMES.index("back_left_shoulder")] = 1.9
    speeds = joint_speeds(peak, LIMP_SHOULDER)
    assert speeds == {"fastest_healthy": "back_left_shoulder", "ratio": 1.9, "dead_joint_ratio": 3.0,
                      "held_joint": "back_left_shoulder", "held_ratio": 1.9, "past_trip": False, "within_limit": False}
    # What trips is a speed held through the trip's duration, not one tick's: a strike to 2.6 times the
    # rating held at 1.2 is no trip (yet past the validation's margin, which is kept on the tick); held at
    # 2.1 it is.
    peak[robot.JOINT_NAMES.index("middle_right_elbow")] = 2.6
    held = np.minimum(peak, 0.4)
    held[robot.JOINT_NAMES.index("middle_right_elbow")] = 1.2
    spike = joint_speeds(peak, LIMP_SHOULDER, held)
    assert spike["fastest_healthy"] == "middle_right_elbow" and spike["ratio"] == 2.6
    assert spike["held_ratio"] == 1.2 and not spike["past_trip"] and not spike["within_limit"]
    held[robot.JOINT_NAMES.index("middle_right_elbow")] = 2.1
    assert joint_speeds(peak, LIMP_SHOULDER, held)["past_trip"] is True
    peak[robot.JOINT_NAMES.index("middle_right_elbow")] = 0.5
    peak[robot.JOINT_NAMES.index("back_left_shoulder")] = 5.2
    assert joint_speeds(peak, LIMP_SHOULDER)["past_trip"] is True


def test_the_tucked_start_holds_the_damaged_leg_still_and_its_foot_up() -> None:
    gait = PrimitiveLibrary.load(SHIPPED_LIBRARY)["forward"]
    assert isinstance(gait, SinusoidPrimitive)
    for dead in (LIMP_SHOULDER, DeadJoint("back_right_elbow", "locked"), DeadJoint("middle_right_base", "limp")):
        tuck = tucked(gait, dead)
        leg = [i for i, name in enumerate(robot.JOINT_NAMES) if name.startswith(dead.leg + "_")]
        others = [i for i in range(robot.N_JOINTS) if i not in leg]
        assert np.all(tuck.amplitude[leg] == 0.0)
        assert np.array_equal(tuck.amplitude[others], gait.amplitude[others])
        assert np.array_equal(tuck.offset[others], gait.offset[others])
        assert np.array_equal(tuck.phase_offset, gait.phase_offset)
        held = dict(zip(robot.JOINT_KINDS, tuck.offset[leg], strict=True))
        for kind in robot.JOINT_KINDS:
            if kind == dead.kind or kind not in TUCK_OF_KIND[dead.kind]:
                assert held[kind] == gait.offset[leg][robot.JOINT_KINDS.index(kind)]
            else:
                assert held[kind] == robot.JOINT_LIMITS_OF_KIND[kind][1]
        # Wherever the dead joint is, the foot is held no lower than the gait's stance puts it: with a dead base or
        # elbow 0.1 m and more above it, with a dead shoulder (the leg hangs from it) folded up to it.
        q, _ = gait.evaluate(np.linspace(0, 1, 50, endpoint=False), robot.STAND_POSE)
        stance = min(robot.foot_position_leg_frame(row[leg])[2] for row in q)
        clearance = 0.0 if dead.kind == "shoulder" else 0.1
        for angle in np.linspace(*robot.JOINT_LIMITS_OF_KIND[dead.kind], 7):
            pose = tuck.offset[leg].copy()
            pose[robot.JOINT_KINDS.index(dead.kind)] = angle
            assert robot.foot_position_leg_frame(pose)[2] >= stance + clearance


def test_goto_dead_joint_detects_recovers_and_walks(tmp_path: Path) -> None:
    out = tmp_path / "recovered"
    proc = subprocess.run([sys.executable, "-m", "daisyd", "goto", "1", "0", "--dead-joint", "back_right_elbow:locked",
                           "--recovery-samples", "1600", "--max-cycles", "2", "--recover-into", str(out), "--json"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    damage = result["damage"]
    assert [(e["joint"], e["cause"]) for e in damage["events"]] == [("back_right_elbow", "locked")]
    assert damage["detected_after_cycles"] <= 1 and damage["first_walk"]["state"] == "damaged"
    assert damage["recovery"]["samples"] == 1600 and damage["recovery"]["retrained"] == []  # the re-fit took it all
    # From where the first walk stopped (about a cycle on), the second may arrive within its 2 cycles.
    assert 1 <= result["cycles"] <= 2 and "dead joint" in proc.stderr
    assert PrimitiveLibrary.load(out).provenance["recovery"]["dead_joint"] == "back_right_elbow:locked"
    # The walk after recovery goes on from where the first one stopped, not from the origin.
    x, y, _ = damage["continued_from"]
    assert math.hypot(x, y) > 0.1  # the first walk got somewhere before the joint was found
    assert result["path"][0] == pytest.approx([x, y], abs=0.05)


def test_a_walk_starts_where_it_is_put_down() -> None:
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    models = CoarseModels.from_library(library)
    r = run_goal_episode(library, models, [(3.0, -2.0)], max_cycles=1, start_pose=(1.5, -0.5, -1.0))
    assert r.path[0] == pytest.approx((1.5, -0.5), abs=0.03)
    assert r.cycles == 1 and r.waypoint_index == 0
    assert math.hypot(r.end_pose[0] - 1.5, r.end_pose[1] + 0.5) > 0.05  # it walked from there
    # Where it stands once stopped: the last cycle's end, and what the stop sequence moved it on from there.
    assert math.hypot(r.end_pose[0] - r.path[-1][0], r.end_pose[1] - r.path[-1][1]) < 0.15
    with pytest.raises(ValueError, match="finite"):
        run_goal_episode(library, models, [(3.0, -2.0)], max_cycles=1, start_pose=(math.nan, 0.0, 0.0))


def test_goto_refuses_an_unknown_dead_joint(capsys: pytest.CaptureFixture[str]) -> None:
    try:
        code = main(["goto", "1", "0", "--dead-joint", "front_left_knee"])
    except SystemExit as e:  # argparse's own error
        code = int(e.code or 0)
    assert code == 2 and "unknown joint" in capsys.readouterr().err


def test_a_sinusoid_reflected_through_the_mirror_plays_the_mirrored_primitive() -> None:
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    right, left = library["turn_right"], library["turn_left"]
    assert isinstance(right, SinusoidPrimitive) and isinstance(left, MirroredPrimitive)
    phases = np.linspace(0.0, 1.0, 40, endpoint=False)
    for got, want in zip(right.reflected("mirror").evaluate(phases, robot.STAND_POSE),
                         left.evaluate(phases, robot.STAND_POSE), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)
    # Turn left's tucked start holds the dead joint's own leg still, not its mirror image's.
    tuck = tuck_candidate("turn_left", library, LIMP_SHOULDER)
    leg = [i for i, name in enumerate(robot.JOINT_NAMES) if name.startswith(LIMP_SHOULDER.leg + "_")]
    assert np.all(tuck.amplitude[leg] == 0.0) and np.any(tuck.amplitude[robot.MIRROR_PERMUTATION[leg]] != 0.0)


def test_a_goal_walk_counts_the_cycles_that_would_trip_the_robot() -> None:
    """On a limp front left shoulder the shipped turn right drives the back left shoulder past twice its
    rating: the walk counts those cycles (the limp joint's own swing not among them), and planning with a
    library that marks the turn unsafe leaves it out."""
    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    models = CoarseModels.from_library(library)
    turning = CoarseModels.from_section(library.sections[SECTION], order=["turn_right"])
    r = run_goal_episode(library, turning, [(-1.0, -1.0)], max_cycles=3, dead_joint=LIMP_SHOULDER)
    assert r.primitives[:2] == ["turn_right", "turn_right"]  # the one primitive it plans with
    assert r.trip_cycles >= 1 and r.first_trip_cycle is not None and r.first_trip_cycle <= 2
    healthy = run_goal_episode(library, models, [(1.0, 0.0)], max_cycles=2)
    assert healthy.trip_cycles == 0 and healthy.first_trip_cycle is None
    # Forward on the limp shoulder swings the limp joint past twice its rating, its healthy joints stay under.
    ahead = CoarseModels.from_section(library.sections[SECTION], order=["forward"])
    limping = run_goal_episode(library, ahead, [(3.0, 0.0)], max_cycles=4, dead_joint=LIMP_SHOULDER)
    assert limping.cycles == 4 and limping.trip_cycles == 0
    marked = PrimitiveLibrary(dict(library.primitives), dict(library.sections),
                              {**library.provenance, "recovery": {"past_trip": ["turn_right", "not_a_primitive"]}})
    assert unsafe_primitives(marked) == ("turn_right",)
    assert CoarseModels.from_library(marked).names == tuple(n for n in library.names if n != "turn_right")
