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
from daisyd.learning.validation import validation_score, within_limits
from daisyd.library import SHIPPED_LIBRARY, PrimitiveLibrary, fingerprint
from daisyd.planner.coarse import CoarseModels, check_fitted_on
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
    tucked,
)
from daisyd.planner.runner import run_goal_episode
from daisyd.primitives import SinusoidPrimitive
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
    entry = start_validation("forward", run, RecoveryConfig())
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
    config = RecoveryConfig(max_samples=1700, fit_cycles=1, settle_cycles=1, max_iterations=1, tuck=True,
                            cycles_per_iteration=3, validation_cycles=1, validation_warmup_cycles=1)
    result = recover(library, LIMP_SHOULDER, tmp_path / "lib", tmp_path / "runs", config)
    # The limp front shoulder drops the shipped forward gait well under 60 % of its healthy pace.
    assert result.carried["forward"] is False
    assert "forward" in result.retrained
    assert result.samples_by_step["fit"] == 4 * 2 * 100  # a settling and a fitted cycle of each primitive
    assert result.samples_by_step["tuck:forward"] == 200  # the tucked start's run: the same two cycles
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
    # Only a kept re-trained primitive is re-fitted.
    assert result.samples_by_step.get("refit", 0) == (200 if result.kept["forward"] == "retrained" else 0)
    assert result.samples == sum(result.samples_by_step.values()) <= config.max_samples
    saved = PrimitiveLibrary.load(tmp_path / "lib")
    assert saved.version == result.version
    models = CoarseModels.from_library(saved)
    check_fitted_on(saved, models)  # the models are of the primitives the recovered library holds
    assert models.info["dead_joint"] == "front_left_shoulder:limp"
    assert saved.provenance["recovery"]["samples"] == result.samples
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


def test_joint_speeds_name_the_fastest_healthy_joint_and_leave_the_dead_one_apart() -> None:
    peak = np.full(robot.N_JOINTS, 0.5)
    peak[LIMP_SHOULDER.index] = 3.0  # a limp joint swinging free
    peak[robot.JOINT_NAMES.index("back_left_shoulder")] = 1.9
    speeds = joint_speeds(peak, LIMP_SHOULDER)
    assert speeds == {"fastest_healthy": "back_left_shoulder", "ratio": 1.9, "dead_joint_ratio": 3.0, "past_trip": False}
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
