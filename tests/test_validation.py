"""Choosing the iteration a run keeps: validation cycles of its own, counted in its samples, scored
from the tracked pose; the test evaluation is never read. Also the n-step critic targets."""

from __future__ import annotations

import math
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from daisyd import robot
from daisyd.control import CycleRecord, Sample
from daisyd.learning import train
from daisyd.learning.evaluate import EvalResult
from daisyd.learning.sac import SAC, Batch, ReplayBuffer, SACConfig, StateIndependentActor
from daisyd.learning.storage import STATE_LEN, STATE_QD, TransitionArrays
from daisyd.learning.train import (
    Constraint,
    TrainingConfig,
    TrainingSession,
    cycle_net_speed,
    n_step_returns,
    run_lockstep,
)
from daisyd.learning.trainer import train_primitive
from daisyd.learning.validation import (
    SPEED_EXCESS_COST,
    SPEED_RATIO_LIMIT,
    expected_drift_ratio,
    limits_met,
    purpose_met,
    select_iteration,
    validation_figures,
    validation_score,
    within_limits,
)
from daisyd.library import PrimitiveLibrary
from daisyd.robot import STAND_POSE
from daisyd.types import Pose, RobotState

torch.set_num_threads(1)

TINY = TrainingConfig(iterations=3, cycles_per_iteration=2, samples_per_cycle=20, train_period_s=0.5,
                      episode_cycles=2, updates_per_iteration=20, validation_cycles=1, validation_warmup_cycles=1, init_candidates=1,
                      sac=SACConfig(q_hidden=16, batch_size=16, kl_weight=1.0))


def _state(t: float, x: float, y: float = 0.0, yaw: float = 0.0, roll: float = 0.0, valid: bool = True) -> RobotState:
    return RobotState(t=t, q=STAND_POSE.copy(), qd=np.zeros(18), pose=Pose(x, y, 0.2, roll, 0.0, yaw),
                      pose_valid=valid)


def _record(x0: float, x1: float, period: float = 1.0, y1: float = 0.0, roll: float = 0.0,
            valid: bool = True) -> CycleRecord:
    """A cycle in which the body goes from x0 to (x1, y1) in a straight line, 10 samples."""
    samples = [Sample(k, k / 10, _state(k * period / 10, x0 + (x1 - x0) * k / 10, y1 * k / 10, roll=roll,
                                        valid=valid or k != 5), STAND_POSE, STAND_POSE) for k in range(10)]
    return CycleRecord("forward", period, _state(0.0, x0), samples, _state(period, x1, y1), complete=True)


def test_validation_figures_come_from_the_tracked_pose_after_the_warm_up() -> None:
    records = [_record(0.0, 0.5), _record(0.5, 0.8), _record(0.8, 1.1, y1=0.03)]
    e = validation_figures(records, warmup_cycles=1)
    assert e is not None and e.cycles == 2 and e.falls == 0
    assert e.speed_m_s == pytest.approx(0.3, abs=1e-6)
    assert e.lateral_drift_ratio == pytest.approx(0.05, abs=1e-6)
    assert e.lateral_m_per_cycle == pytest.approx(0.03 / 2, abs=1e-6)  # left, in each cycle's own frame
    assert e.displacement_m_per_cycle == pytest.approx((0.3 + math.hypot(0.3, 0.03)) / 2, abs=1e-6)
    # A sample the tracker lost makes the figures meaningless; warm-up cycles are not measured.
    assert validation_figures([_record(0.0, 0.5, valid=False), _record(0.5, 0.8)], warmup_cycles=1) is not None
    assert validation_figures([_record(0.0, 0.5), _record(0.5, 0.8, valid=False)], warmup_cycles=1) is None
    assert validation_figures([_record(0.0, 0.5)], warmup_cycles=1) is None
    fallen = validation_figures([_record(0.0, 0.3, roll=1.2)], warmup_cycles=0)
    assert fallen is not None and fallen.falls == 1


def _eval(speed: float = 0.3, drift: float = 0.0, turn: float = 0.0, disp: float = 0.0, tilt: float = 0.05,
          falls: int = 0) -> EvalResult:
    return EvalResult(speed, drift, turn, disp, tilt, falls, 2, 1.0)


def test_validation_score_ranks_by_the_targets() -> None:
    assert validation_score("forward", _eval(0.3)) > validation_score("forward", _eval(0.2))
    assert validation_score("forward", _eval(0.3, drift=0.3)) < validation_score("forward", _eval(0.3))
    assert validation_score("forward", _eval(0.3, tilt=0.25)) < validation_score("forward", _eval(0.3, tilt=0.14))
    assert validation_score("forward", _eval(0.3, tilt=0.14)) == validation_score("forward", _eval(0.3, tilt=0.05))
    assert validation_score("forward", _eval(0.5, falls=1)) == -math.inf
    # A gait that turns drifts more over the test's ten cycles than its two validation cycles show:
    # 0.04 rad per cycle adds 4 x 0.04 to the 0.05 seen, past the limit, and costs steeply.
    # Figures stored without their sideways motion: the drift seen plus the turn's share unseen.
    assert expected_drift_ratio(_eval(0.3, drift=0.05, turn=0.04)) == pytest.approx(0.21)
    assert expected_drift_ratio(replace(_eval(0.3, drift=0.05, turn=0.04), cycles=10)) == pytest.approx(0.05)
    # With it, the cycle's motion composed ten times: the arc of a turn alone (about h n / 2 of the
    # way, less the chord's shortening) ...
    arc = expected_drift_ratio(replace(_eval(0.3, turn=0.04), lateral_m_per_cycle=0.0))
    assert arc == pytest.approx(math.tan(4.5 * 0.04), rel=1e-6)  # the chord of ten equal steps turns 4.5 h
    # ... a straight crab of 3 cm per 30 cm cycle, 0.1 whatever the cycles ...
    crab = replace(_eval(0.3, drift=0.1), lateral_m_per_cycle=0.03)
    assert expected_drift_ratio(crab) == pytest.approx(0.1)
    # ... and a gait that crabs left while it turns right: the two cancel over the test's cycles, as
    # the walk of forward seed 11's iteration 12 did (validated 0.13 the old way, tested 0.014).
    cancel = replace(_eval(0.3, drift=0.08, turn=-0.0133), lateral_m_per_cycle=0.018)
    assert expected_drift_ratio(cancel) < 0.01 < expected_drift_ratio(replace(cancel, lateral_m_per_cycle=-0.018))
    for name in ("mirror", "half_turn", "front_back"):  # the same drift seen through each symmetry
        assert expected_drift_ratio(cancel.reflected(name)) == pytest.approx(expected_drift_ratio(cancel))
    assert validation_score("forward", _eval(0.34, drift=0.05, turn=0.04)) < validation_score("forward", _eval(0.29))
    assert validation_score("forward", _eval(0.0, drift=math.inf)) == 0.0
    # Turn right: the clockwise turn (negative heading change) less what the body moves.
    assert validation_score("turn", _eval(0.0, turn=-0.6, disp=0.01)) > validation_score("turn", _eval(0.0, turn=-0.6,
                                                                                                      disp=0.1))
    assert validation_score("turn", _eval(0.0, turn=-0.6)) > validation_score("turn", _eval(0.0, turn=0.6))
    with pytest.raises(ValueError):
        validation_score("jump", _eval())


def test_select_iteration_takes_the_best_validated_one() -> None:
    rows: list[dict[str, Any]] = [{"iteration": 1, "validation": {"score": 0.1}}, {"iteration": 2, "validation": {"score": 0.4}},
                                  {"iteration": 3, "validation": {"score": None}}, {"iteration": 4, "eval": {"speed": 9}}]
    assert select_iteration(rows, 4, "forward")[0] == 2  # no figures: none is known within the limits
    assert select_iteration([{"iteration": 1}], 5, "forward") == (5, "last iteration (no validated iteration)")


def test_the_kept_iteration_meets_the_most_limits_and_then_scores_best() -> None:
    def row(i: int, **figures: float) -> dict[str, Any]:
        e = _eval(**figures)
        return {"iteration": i, "validation": {**e.to_json(), "score": validation_score(primitive, e)}}

    primitive = "forward"  # a faster gait a little past the tilt limit scores higher than a level one
    fast_tilted, level = row(1, speed=0.498, tilt=0.148), row(2, speed=0.372, tilt=0.134)
    assert fast_tilted["validation"]["score"] > level["validation"]["score"]
    assert select_iteration([fast_tilted, level], 2, primitive)[0] == 2
    drifting = row(3, speed=0.6, drift=0.09, tilt=0.1)
    assert select_iteration([fast_tilted, level, drifting], 3, primitive)[0] == 2
    chosen, why = select_iteration([fast_tilted, drifting], 3, primitive)  # two limits each: the best score
    assert chosen == max((fast_tilted, drifting), key=lambda r: r["validation"]["score"])["iteration"]
    assert "met 2 of the 3 limits" in why
    # Within both margins but standing nearly still, against walking at the target a little past the
    # drift margin (a run kept the first, 0.04 m/s, over 0.53 at 8.6 %): the walk is kept.
    still, walking = row(4, speed=0.04, drift=0.05, tilt=0.12), row(5, speed=0.53, drift=0.086, tilt=0.125)
    assert within_limits(primitive, _eval(speed=0.04, drift=0.05, tilt=0.12))
    assert select_iteration([still, walking], 5, primitive)[0] == 5
    assert select_iteration([still, walking, level], 5, primitive)[0] == 2  # all three met
    fallen = {"iteration": 6, "validation": {**_eval(speed=0.9, falls=1).to_json(), "score": -math.inf}}
    assert select_iteration([still, fallen], 6, primitive)[0] == 4
    primitive = "turn"
    fast_moving = row(1, turn=-0.75, disp=0.049, tilt=0.14)
    slow = row(2, turn=-0.42, disp=0.007, tilt=0.136)
    on_the_spot = row(3, turn=-0.55, disp=0.02, tilt=0.12)
    assert select_iteration([fast_moving, slow, on_the_spot], 3, primitive)[0] == 3
    # Two limits each: the one turning at the rate, a little past the motion margin (0.04 m, inside the
    # target's 0.05), over the better-scoring one that turns too slowly (a run kept 0.448 rad per cycle
    # over 0.52 at 0.0405 m, which tested 0.54 at 0.048 m).
    assert slow["validation"]["score"] > fast_moving["validation"]["score"]
    chosen, why = select_iteration([fast_moving, slow], 3, primitive)
    assert chosen == 1 and "met 2 of the 3 limits, the turn among them" in why
    assert purpose_met("turn", _eval(turn=-0.5)) and not purpose_met("turn", _eval(turn=-0.49))
    assert purpose_met("forward", _eval(speed=0.3)) and not purpose_met("forward", _eval(speed=0.29))
    assert limits_met("turn", _eval(turn=-0.5, disp=0.04, tilt=0.14)) == 3
    assert limits_met("turn", _eval(turn=0.6, disp=0.04, tilt=0.14)) == 2  # the wrong way
    assert within_limits("turn", _eval(disp=0.04)) and not within_limits("turn", _eval(falls=1))


def test_a_joint_faster_than_the_limit_is_a_limit_missed_and_charged() -> None:
    """A gait whose fastest joint validated past SPEED_RATIO_LIMIT times its rating is outside the
    body's limits and pays for it; one whose speed was never measured (stored before) is not charged."""
    for primitive, figures in (("forward", {"speed": 0.4}), ("turn", {"speed": 0.0, "turn": -0.6})):
        calm = replace(_eval(**figures), peak_speed_ratio=SPEED_RATIO_LIMIT)
        swung = replace(calm, peak_speed_ratio=SPEED_RATIO_LIMIT + 0.3)
        unknown = _eval(**figures)
        assert within_limits(primitive, calm) and within_limits(primitive, unknown)
        assert not within_limits(primitive, swung)
        assert limits_met(primitive, swung) == limits_met(primitive, calm)
        assert validation_score(primitive, swung) == pytest.approx(
            validation_score(primitive, calm) - SPEED_EXCESS_COST * 0.3)
        assert validation_score(primitive, unknown) == validation_score(primitive, calm)
    # Kept: a gait under the limit over any that swings a leg past it, even one standing nearly still
    # (past the limit the hardware's safety layer stops the robot), and among those past it, as before.
    def row(i: int, e: EvalResult) -> dict[str, Any]:
        return {"iteration": i, "validation": {**e.to_json(), "score": validation_score("forward", e)}}

    fast, tilted_fast = replace(_eval(0.5), peak_speed_ratio=2.3), replace(_eval(0.6, tilt=0.16), peak_speed_ratio=2.0)
    slow = replace(_eval(0.05, tilt=0.16), peak_speed_ratio=1.6)
    assert select_iteration([row(1, fast), row(2, slow)], 2, "forward")[0] == 2
    chosen, why = select_iteration([row(1, fast), row(2, tilted_fast)], 2, "forward")
    assert chosen == 1 and "faster than" in why


def test_validation_figures_measure_the_fastest_joint_against_its_rating() -> None:
    records = [_record(0.0, 0.5), _record(0.5, 0.8)]
    still = validation_figures(records, warmup_cycles=1)
    assert still is not None and still.peak_speed_ratio == 0.0
    qd = np.zeros(18)
    qd[4] = -2.5 * robot.MAX_SPEED[4]
    records[1].samples[3] = replace(records[1].samples[3], state=replace(records[1].samples[3].state, qd=qd))
    swung = validation_figures(records, warmup_cycles=1)
    assert swung is not None and swung.peak_speed_ratio == pytest.approx(2.5)
    for check in (within_limits, limits_met, purpose_met):
        with pytest.raises(ValueError):
            check("jump", _eval())


def test_the_kept_iteration_is_chosen_by_validation_never_by_the_test_evaluation(tmp_path: Path) -> None:
    """Two identical runs whose test evaluations say opposite things keep the same iteration: the
    one their validation cycles score best. The validation cycles are stored and counted."""
    calls: list[int] = []

    def liar(sign: float) -> Any:
        def evaluate(_primitive: Any) -> dict[str, Any]:
            calls.append(1)
            return {"speed_m_s": sign * len(calls), "lateral_drift_ratio": 0.0, "heading_change_rad_per_cycle": 0.0,
                    "displacement_m_per_cycle": 0.0, "max_tilt_rad": 0.0, "falls": 0, "cycles": 10, "period_s": 1.0}
        return evaluate

    kept = []
    for i, sign in enumerate((1.0, -1.0)):
        calls.clear()
        out = train_primitive(tmp_path / f"lib{i}", TINY, command="test", evaluator=liar(sign), eval_cycles=1)
        assert out.finished and len(calls) == TINY.iterations
        # 2 training cycles + 1 warm-up + 1 measured validation cycle per iteration, 20 samples each.
        assert out.samples == TINY.iterations * (2 + 2) * 20
        scores = [r["validation"]["score"] for r in out.curve]
        assert all(s is not None for s in scores)
        assert out.exported_iteration == max(range(len(scores)), key=lambda j: (scores[j], j)) + 1
        assert "validation" in out.selected_by
        lib = PrimitiveLibrary.load(tmp_path / f"lib{i}")
        prov = lib.provenance["forward"]
        assert prov["selected_iteration"] == out.exported_iteration and prov["samples"] == out.samples
        kept.append((out.exported_iteration, lib["forward"].params.copy(), scores))
    assert kept[0][0] == kept[1][0]
    assert np.allclose(kept[0][1], kept[1][1]) and kept[0][2] == kept[1][2]


def test_validation_cycles_are_stored_apart_and_a_killed_validation_is_run_again(tmp_path: Path) -> None:
    from daisyd.control import ControlLoop
    from daisyd.sim.backend import PyBulletBackend

    config = replace(TINY, iterations=1)
    session = TrainingSession(tmp_path / "run", config)
    backend = PyBulletBackend(rate_hz=240.0, physics_hz=240.0)
    loop = ControlLoop(backend)
    session.attach(loop)
    backend.enable()
    try:
        while not session.update_due:
            if session.episode_over:
                backend.reset()
                session.start_episode()
            request = session.next_request()
            assert request is not None
            loop.play(request)
        session.update()
        assert session.validating and not session.finished and session.episode_over
        backend.reset()
        session.start_episode()
        request = session.next_request()
        assert request is not None and request.period_s == config.test_period_s and request.tag.startswith("validate:")
        loop.play(request)  # the warm-up; then the process "dies"
    finally:
        backend.close()
    session.close()
    import sqlite3

    con = sqlite3.connect(tmp_path / "run" / "samples.sqlite")
    purposes = dict(con.execute("SELECT purpose, COUNT(*) FROM cycles GROUP BY purpose").fetchall())
    con.close()
    assert purposes == {"train": 2, "validate": 1}
    again = TrainingSession(tmp_path / "run")
    assert again.validating and again.samples == 3 * 20
    run_lockstep(again)
    assert again.finished
    row = again.store.iterations()[0]
    assert row["validation"]["score"] is not None and row["validation"]["cycles"] == 1
    assert again.samples == (2 + 1 + 2) * 20  # the killed warm-up is kept, the validation played again
    # Validation cycles are not in the replay buffer.
    assert len(again.buffer) == len(again.store.transitions(purpose="train")) < len(again.store.transitions())
    again.close()


def test_n_step_returns_sum_within_a_cycle_and_stop_at_missing_rewards() -> None:
    r = np.array([1.0, 2.0, 3.0, 4.0, 5.0, np.nan, 7.0])
    cycle = np.array([1, 1, 1, 1, 2, 2, 2])
    nxt = np.arange(1, 8) / 10
    total, reach, steps = n_step_returns(r, nxt, cycle, 3, 0.5)
    assert total[:5].tolist() == [1 + 1 + 0.75, 2 + 1.5 + 1, 3 + 2, 4, 5]
    assert reach[:5].tolist() == pytest.approx([0.3, 0.4, 0.4, 0.4, 0.5])
    assert steps.tolist() == [3, 3, 2, 1, 1, 1, 1]
    one = n_step_returns(r, nxt, cycle, 1, 0.5)
    assert np.allclose(one[0][np.isfinite(r)], r[np.isfinite(r)]) and (one[2] == 1).all()


def test_sac_bootstraps_an_n_step_transition_with_gamma_to_the_n() -> None:
    """With zero rewards and every Q at the same value, a k-step target is gamma^k times it."""
    torch.manual_seed(0)
    actor = StateIndependentActor(torch.nn.Linear(1, 1), 1, -1.0)
    sac = SAC(1, 1, actor, SACConfig(gamma=0.5, q_hidden=4, batch_size=2, alpha=1e-9, autotune=False, tau=1.0))
    for q in (sac.qf1_target, sac.qf2_target):
        torch.nn.init.zeros_(q.net[-1].weight)
        torch.nn.init.constant_(q.net[-1].bias, 8.0)
    for q in (sac.qf1, sac.qf2):
        torch.nn.init.zeros_(q.net[-1].weight)
        torch.nn.init.constant_(q.net[-1].bias, 0.0)
    z = torch.zeros(2, 1)
    batch = Batch(z, z, torch.zeros(2), z, torch.zeros(2), torch.tensor([1.0, 3.0]))
    info = sac.update(batch)
    # q_loss is the sum of the two critics' MSE to the targets 4 and 1: 2 * (16 + 1) / 2.
    assert info["q_loss"] == pytest.approx(17.0, rel=1e-4)
    buf = ReplayBuffer(1, 1, capacity=4)
    buf.add_many(np.zeros((2, 1), np.float32), np.zeros((2, 1), np.float32), np.zeros(2), np.zeros((2, 1), np.float32),
                 np.zeros(2), np.array([1.0, 4.0]))
    assert sorted(buf.sample(64).steps.unique().tolist()) == [1.0, 4.0]
    with pytest.raises(ValueError, match="steps"):
        buf.add_many(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros(1), np.zeros((1, 1)), np.zeros(1), np.zeros(1))


def test_rollback_sends_the_policy_back_to_the_best_validated_iteration(tmp_path: Path) -> None:
    """With a rollback on every drop, an iteration that validates worse than the best is followed by
    training cycles played with the best iteration's primitive (its stored targets say so), and a
    session reopened on the run has that policy too."""
    import sqlite3

    config = replace(TINY, iterations=5, rollback_fraction=0.01, rollback_min=1e-9)
    session = TrainingSession(tmp_path / "run", config)
    run_lockstep(session)
    rows = session.store.iterations()
    back = [r for r in rows if r["validation"].get("rolled_back_to")]
    assert back, "no iteration validated worse than the best: the test needs another seed"
    con = sqlite3.connect(tmp_path / "run" / "samples.sqlite")
    for r in back:
        if r["iteration"] == config.iterations:
            continue
        target = session.primitive_at(int(r["validation"]["rolled_back_to"]))
        scores = {x["iteration"]: x["validation"]["score"] for x in rows if x["iteration"] <= r["iteration"]}
        assert scores[r["validation"]["rolled_back_to"]] == max(s for s in scores.values() if s is not None)
        # The next iteration's training cycles played the target's primitive.
        phase, want = con.execute(
            "SELECT s.phase, s.target FROM samples s JOIN cycles c ON c.id = s.cycle "
            "WHERE c.iteration = ? AND c.purpose = 'train' ORDER BY s.cycle, s.k LIMIT 1", (r["iteration"],)).fetchone()
        q, _ = target.evaluate(np.array([phase]), STAND_POSE)
        assert np.allclose(q[0], np.frombuffer(want), atol=1e-5)
    con.close()
    last = rows[-1]["validation"].get("rolled_back_to")
    primitive = session.primitive
    session.close()
    again = TrainingSession(tmp_path / "run")
    if last:
        assert np.allclose(again.primitive.params, again.primitive_at(int(last)).params)
    assert np.allclose(again.primitive.params, primitive.params)
    again.close()


def test_a_policy_whose_image_validates_better_is_played_through_it_from_then_on(tmp_path: Path) -> None:
    """With the image followed at any gain, an iteration whose walk went backwards (its half turn
    validates better) is followed by training cycles played with its image (the stored targets say
    so), the KL penalty measured from the image; a session reopened on the run has that policy too."""
    import sqlite3

    from daisyd import robot

    with pytest.raises(ValueError, match="reflection_margin"):
        replace(TINY, reflection_margin=-0.1)
    with pytest.raises(ValueError, match="validation"):
        replace(TINY, follow_images=True, validation_cycles=0)
    assert TrainingConfig(validation_cycles=0).follow_images is False
    assert TrainingConfig().follow_images is False  # off by default (FOLLOW_IMAGES)
    assert TrainingConfig(primitive="turn").follow_images is False
    config = replace(TINY, iterations=6, follow_images=True, reflection_margin=0.0)
    session = TrainingSession(tmp_path / "run", config)
    run_lockstep(session)
    rows = session.store.iterations()
    flipped = [r for r in rows if r["validation"].get("reflected_to")]
    assert flipped, "no iteration validated better as its image: the test needs another seed"
    perm, sign = robot.BODY_SYMMETRIES["half_turn"]
    con = sqlite3.connect(tmp_path / "run" / "samples.sqlite")
    for r in flipped:
        assert r["validation"]["reflected_to"] == "half_turn"
        assert r["validation"]["speed_m_s"] < 0  # what the half turn makes a walk forward
        if r["iteration"] == config.iterations:
            continue
        phase, want = con.execute(
            "SELECT s.phase, s.target FROM samples s JOIN cycles c ON c.id = s.cycle "
            "WHERE c.iteration = ? AND c.purpose = 'train' ORDER BY s.cycle, s.k LIMIT 1", (r["iteration"],)).fetchone()
        q, _ = session.primitive_at(r["iteration"]).evaluate(np.array([phase]), STAND_POSE)
        assert np.allclose(q[0][perm] * sign, np.frombuffer(want), atol=1e-5)
    con.close()
    primitive = session.primitive
    session.close()
    again = TrainingSession(tmp_path / "run")
    assert np.allclose(again.primitive.params, primitive.params)
    again.close()


def test_initial_candidates_are_scored_and_learning_starts_from_the_best(tmp_path: Path) -> None:
    """K initial draws are each validated (counted in the samples, stored as validation cycles of
    iteration 0); the run starts from the best, also when killed between two candidates."""
    import sqlite3

    from daisyd.learning.policies import actor_primitive, distinct_images, make_actor, reflect_actor

    config = replace(TINY, primitive="turn", iterations=1, init_candidates=3)
    with pytest.raises(ValueError, match="validation"):
        replace(config, validation_cycles=0)
    session = TrainingSession(tmp_path / "run", config)
    assert session.validating and not session.update_due
    # Play the first candidate's warm-up and validation cycle, then "die".
    from daisyd.control import ControlLoop
    from daisyd.sim.backend import PyBulletBackend

    backend = PyBulletBackend(rate_hz=240.0, physics_hz=240.0)
    loop = ControlLoop(backend)
    session.attach(loop)
    backend.enable()
    try:
        for _ in range(2):
            if session.episode_over:
                backend.reset()
                session.start_episode()
            request = session.next_request()
            assert request is not None and request.tag.startswith("validate:")
            loop.play(request)
    finally:
        backend.close()
    first = session.store.get_meta("init:0")
    assert first is not None and session.store.get_meta("init:1") is None
    session.close()
    again = TrainingSession(tmp_path / "run")
    run_lockstep(again)
    init = again.store.get_meta("init")
    assert init["scores"][0] == first["score"] and len(init["scores"]) == 3
    # The best of the draws and their images under the body's symmetries, each image scored from its
    # draw's own validation.
    IMAGES = distinct_images(config.gait_symmetry)
    assert len(IMAGES) > 1 and list(init["image_scores"]) == list(IMAGES)
    assert init["image_scores"]["identity"] == init["scores"]
    table = np.array([[-np.inf if v is None else v for v in init["image_scores"][name]] for name in IMAGES]).T
    best, image = np.unravel_index(int(np.argmax(table)), table.shape)
    assert (init["chosen"], init["image"]) == (best, IMAGES[image])
    for name in IMAGES[1:]:
        for k, score in enumerate(init["image_scores"][name]):
            entry = again.store.get_meta(f"init:{k}")
            assert score is None or score == pytest.approx(validation_score("turn", EvalResult(
                **{f.name: entry[f.name] for f in fields(EvalResult)}).reflected(name)), abs=1e-5)
    # The first iteration's training cycles played the chosen draw, through the chosen image.
    c = config
    draw = make_actor(c.controller, np.random.default_rng(c.seed if best == 0 else [c.seed, best]), c.init_log_std,
                      c.gait_symmetry, c.init_amplitude_rad or 0.0)
    if IMAGES[image] != "identity":
        reflect_actor(draw, IMAGES[image])
    con = sqlite3.connect(tmp_path / "run" / "samples.sqlite")
    phase, want = con.execute("SELECT s.phase, s.target FROM samples s JOIN cycles c ON c.id = s.cycle "
                              "WHERE c.purpose = 'train' ORDER BY s.cycle, s.k LIMIT 1").fetchone()
    counts = dict(con.execute("SELECT purpose, COUNT(*) FROM cycles GROUP BY purpose").fetchall())
    con.close()
    q, _ = actor_primitive(draw).evaluate(np.array([phase]), STAND_POSE)
    assert np.allclose(q[0], np.frombuffer(want), atol=1e-5)
    # 3 candidates x (warm-up + 1), 2 training cycles, then the iteration's warm-up + 1.
    assert counts == {"validate": 3 * 2 + 2, "train": 2} and again.samples == (3 * 2 + 2 + 2) * 20
    again.close()


def test_a_run_may_learn_from_its_initial_candidates_cycles_and_keeps_them_when_resumed(tmp_path: Path) -> None:
    """With learn_from_candidates, the initial draws' validation cycles (iteration 0) go into the replay
    once the start is chosen, and again when the run is resumed; the iterations' validation cycles
    never do."""
    config = replace(TINY, iterations=1, init_candidates=3, learn_from_candidates=True)
    session = TrainingSession(tmp_path / "run", config)
    run_lockstep(session)
    candidates = session.store.transitions(purpose="validate", iteration=0)
    every_validation = session.store.transitions(purpose="validate")
    trained = session.store.transitions(purpose="train")
    assert 0 < len(candidates) < len(every_validation)  # the iteration's own validation is there too
    assert session._candidate_samples == int(np.isfinite(candidates.rewards["forward"]).sum()) > 0
    assert len(session.buffer) == session._candidate_samples + int(np.isfinite(trained.rewards["forward"]).sum())
    held = len(session.buffer)
    session.close()
    again = TrainingSession(tmp_path / "run")
    assert again.config.learn_from_candidates and len(again.buffer) == held
    again.close()
    plain = TrainingSession(tmp_path / "plain", replace(config, learn_from_candidates=False))
    run_lockstep(plain)
    assert len(plain.buffer) == int(np.isfinite(plain.store.transitions(purpose="train").rewards["forward"]).sum())
    plain.close()


def test_the_tilt_multiplier_rises_while_validations_tilt_past_the_target_and_falls_back_to_zero() -> None:
    v = [{"max_tilt_rad": t} for t in (0.20, 0.20, None, 0.05, 0.05, 0.05)]
    v[2] = {"score": None, "note": "tracking lost during validation"}
    tilt = Constraint("tilt", "tilt_constraint_rad", "max_tilt_rad", 0.13, 500.0)
    lams = [tilt.multiplier(v[:i]) for i in range(len(v) + 1)]
    assert lams[:4] == pytest.approx([0.0, 35.0, 70.0, 70.0])  # a validation without a tilt changes nothing
    assert lams[4] == pytest.approx(30.0) and lams[5] == 0.0 and lams[6] == 0.0  # never below 0
    assert replace(tilt, rate=0.0).multiplier([None, {"max_tilt_rad": 0.3}]) == 0.0


def test_a_multiplier_with_a_floor_charges_from_the_first_sample_and_never_falls_under_it() -> None:
    speed = Constraint("speed", "speed_constraint_ratio", "peak_speed_ratio", 1.7, 10.0, floor=3.0)
    v = [{"peak_speed_ratio": r} for r in (2.2, 2.2, 1.0, 1.0)]
    assert [speed.multiplier(v[:i]) for i in range(len(v) + 1)] == pytest.approx([3.0, 8.0, 13.0, 6.0, 3.0])
    # An option (measured, not adopted): by default the joints' charge starts at 0.
    assert TrainingConfig(primitive="forward", speed_multiplier_floor=3.0).constraints[-1].multiplier([]) == 3.0
    assert TrainingConfig(primitive="forward").constraints[-1].multiplier([]) == 0.0
    stored = {k: v for k, v in TrainingConfig().to_json().items() if k != "speed_multiplier_floor"}
    assert TrainingConfig.from_json(stored).speed_multiplier_floor == 0.0  # a run stored before it: none
    with pytest.raises(ValueError, match="floor"):
        TrainingConfig(speed_multiplier_floor=-1.0)


def test_replay_buffer_charges_costs_at_the_weight_of_the_moment() -> None:
    buf = ReplayBuffer(1, 1, capacity=8, seed=0)
    buf.add_many(np.zeros((4, 1)), np.zeros((4, 1)), np.ones(4), np.zeros((4, 1)), np.zeros(4),
                 costs=np.array([0.0, 0.1, 0.2, 0.3]))
    with pytest.raises(ValueError):
        buf.add_many(np.zeros((1, 1)), np.zeros((1, 1)), np.ones(1), np.zeros((1, 1)), np.zeros(1),
                     costs=np.array([np.nan]))
    assert np.allclose(np.unique(buf.sample(64).rewards.numpy()), 1.0)
    buf.cost_weight = 10.0
    assert np.allclose(np.unique(buf.sample(64).rewards.numpy()), [-2.0, -1.0, 0.0, 1.0])
    two = ReplayBuffer(1, 1, capacity=8, seed=0, n_costs=2)  # one column per constraint, each at its weight
    two.add_many(np.zeros((2, 1)), np.zeros((2, 1)), np.ones(2), np.zeros((2, 1)), np.zeros(2),
                 costs=np.array([[0.1, 0.0], [0.0, 0.5]]))
    two.cost_weight = np.array([10.0, 4.0])
    assert np.allclose(np.unique(two.sample(64).rewards.numpy()), [-1.0, 0.0])
    with pytest.raises(ValueError):
        ReplayBuffer(1, 1, n_costs=0)


def _transitions(cycles: list[tuple[int, list[tuple[float, float, float, bool]]]]) -> TransitionArrays:
    """Transitions of the given cycles, each (id, states (t, x, y, tracked) from its start to its
    end), one transition per step, listed in shuffled order."""
    rows = []
    for cycle, states in cycles:
        n = len(states) - 1
        for k in range(n):
            prev, now, nxt = (states[max(k - 1, 0)] if k else states[0]), states[k], states[k + 1]
            rows.append((cycle, k / n, (k + 1) / n, prev, now, nxt))
    rows = [rows[i] for i in np.random.default_rng(0).permutation(len(rows))]

    def block(i: int) -> np.ndarray:
        a = np.zeros((len(rows), STATE_LEN))
        for j, r in enumerate(rows):
            t, x, y, tracked = r[i]
            a[j, :3], a[j, 7] = (t, x, y), float(tracked)
        return a

    n = len(rows)
    return TransitionArrays(np.array([r[1] for r in rows]), np.array([r[2] for r in rows]), np.zeros((n, 18)),
                            np.zeros(n), {}, np.array([r[0] for r in rows]), block(3), block(4), block(5))


def test_cycle_net_speed_is_the_straight_line_from_the_cycles_start_to_its_end_not_its_sway() -> None:
    sway = [(0.0, 0.0, 0.0, True), (0.5, 0.3, 0.2, True), (1.0, 0.0, 0.1, True)]  # 0.1 m in 1 s, swaying 0.36
    lost = [(1.0, 0.0, 0.1, True), (1.5, 0.5, 0.1, True), (2.0, 0.9, 0.1, False)]  # its end not tracked
    moved = [(2.0, 0.0, 0.0, True), (2.5, 0.1, 0.0, True), (3.0, 0.3, 0.4, True)]  # 0.5 m in 1 s
    tr = _transitions([(4, sway), (5, lost), (9, moved)])
    speed = cycle_net_speed(tr)
    assert np.allclose(speed[tr.cycle == 4], 0.1) and np.allclose(speed[tr.cycle == 9], 0.5)
    assert np.isnan(speed[tr.cycle == 5]).all()
    assert len(cycle_net_speed(_transitions([]))) == 0


def test_a_tilt_constrained_run_charges_the_tilt_it_measured_and_records_the_multiplier(tmp_path: Path) -> None:
    """On the simulator: the costs in the buffer are the stored samples' tilt past the limit, and the
    multiplier each iteration used is the one its validations so far give."""
    config = replace(TINY, tilt_constraint_rad=0.001, tilt_multiplier_rate=1000.0,
                     rewards=replace(TINY.rewards, tilt_limit_rad=0.0))
    with pytest.raises(ValueError):
        replace(TINY, tilt_constraint_rad=0.1, validation_cycles=0)
    session = TrainingSession(tmp_path / "run", config)
    run_lockstep(session)
    rows = session.store.iterations()
    assert [r["tilt_multiplier"] for r in rows] == pytest.approx(
        [config.constraints[0].multiplier([r.get("validation") for r in rows[:i]]) for i in range(len(rows))],
        abs=1e-3)
    assert rows[0]["tilt_multiplier"] == 0.0 and rows[-1]["tilt_multiplier"] > 0  # a standing body tilts a little
    tr = session.store.transitions(purpose="train", states=True)
    assert tr.next_state is not None
    tilt = np.arccos(np.cos(tr.next_state[:, 4]) * np.cos(tr.next_state[:, 5]))
    ok = np.isfinite(tr.rewards["forward"])
    assert len(session.buffer) == ok.sum()
    assert np.allclose(np.sort(session.buffer.costs[:len(session.buffer), 0]), np.sort(tilt[ok]), atol=1e-6)
    session.close()


def test_a_displacement_constrained_turn_charges_each_sample_its_cycles_net_speed(tmp_path: Path) -> None:
    """On the simulator: with the tilt's and the displacement's constraints, the buffer's second
    column is each stored sample's cycle's net planar speed, and the learning curve records both
    multipliers, each the one its validations so far give."""
    config = replace(TINY, primitive="turn", tilt_constraint_rad=0.13, displacement_constraint_m=0.001,
                     displacement_multiplier_rate=1000.0)
    with pytest.raises(ValueError, match="forward is meant to travel"):
        replace(TINY, displacement_constraint_m=0.04)
    with pytest.raises(ValueError, match="needs validation cycles"):
        replace(config, validation_cycles=0, tilt_constraint_rad=0.0)
    assert [c.name for c in config.constraints] == ["tilt", "displacement", "speed"]
    session = TrainingSession(tmp_path / "run", config)
    run_lockstep(session)
    rows = session.store.iterations()
    for i, row in enumerate(rows):
        validations = [r.get("validation") for r in rows[:i]]
        assert row["tilt_multiplier"] == pytest.approx(config.constraints[0].multiplier(validations), abs=1e-3)
        assert row["displacement_multiplier"] == pytest.approx(config.constraints[1].multiplier(validations),
                                                               abs=1e-3)
    assert rows[0]["displacement_multiplier"] == 0.0 and rows[-1]["displacement_multiplier"] > 0
    tr = session.store.transitions(purpose="train", states=True)
    ok = np.isfinite(tr.rewards["turn_right"])
    want = np.nan_to_num(cycle_net_speed(tr), nan=0.0)[ok]
    assert want.max() > 0
    assert np.allclose(np.sort(session.buffer.costs[:len(session.buffer), 1]), np.sort(want), atol=1e-5)
    session.close()


def test_a_speed_constrained_run_charges_each_sample_its_fastest_joint(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """On the simulator: the speed constraint's column is each stored sample's fastest joint's speed
    over its rating past the charge's start (moved to 0.1 here so that a slow tiny run pays), and its
    multiplier follows the validations' measured peak."""
    monkeypatch.setattr(train, "SPEED_COST_FROM_RATIO", 0.1)
    config = replace(TINY, tilt_constraint_rad=0.0, speed_constraint_ratio=0.01, speed_multiplier_rate=100.0)
    assert [c.name for c in config.constraints] == ["speed"]
    assert TrainingConfig(primitive="turn").speed_constraint_ratio == train.SPEED_CONSTRAINT_RATIO["turn"]
    assert TrainingConfig.from_json({**config.to_json(), "speed_constraint_ratio": None}).speed_constraint_ratio > 0
    stored = {k: v for k, v in config.to_json().items() if k != "speed_constraint_ratio"}
    assert TrainingConfig.from_json(stored).speed_constraint_ratio == 0.0  # a run stored before it: none
    session = TrainingSession(tmp_path / "run", config)
    run_lockstep(session)
    rows = session.store.iterations()
    peaks = [r["validation"]["peak_speed_ratio"] for r in rows]
    assert all(0 < p < 5 for p in peaks)
    for i, row in enumerate(rows):
        want = max(0.0, sum(100.0 * (p - 0.01) for p in peaks[:i])) if i else 0.0
        assert row["speed_multiplier"] == pytest.approx(want, rel=1e-3, abs=1e-3)
    tr = session.store.transitions(purpose="train", states=True)
    assert tr.next_state is not None
    ok = np.isfinite(tr.rewards["forward"])
    ratio = (np.abs(tr.next_state[:, STATE_QD]) / robot.MAX_SPEED).max(axis=1)
    want_costs = np.maximum(ratio - 0.1, 0.0)[ok]
    assert want_costs.max() > 0
    assert np.allclose(np.sort(session.buffer.costs[:len(session.buffer), 0]), np.sort(want_costs), atol=1e-5)
    session.close()
