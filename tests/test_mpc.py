"""The exhaustive-search planner in a toy world whose best primitive sequences are known."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from daisyd.planner.coarse import CoarseModels, compose
from daisyd.planner.mpc import (
    CoarsePlanner,
    ExhaustiveSearch,
    all_sequences,
    goal_cost,
    rollout,
    rollout_all,
)

NAMES = ("forward", "turn_right", "turn_left", "stand")


def toy_models() -> CoarseModels:
    """Forward 1 m; turns of exactly a quarter turn on the spot; stand does nothing."""
    mean = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -math.pi / 2], [0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.0]])
    return CoarseModels(NAMES, mean, np.zeros((4, 3)), np.ones(4, dtype=int), 1.0)


def test_all_sequences_enumerates_every_sequence_once() -> None:
    seqs = all_sequences(4, 3)
    assert seqs.shape == (64, 3)
    assert len({tuple(s) for s in seqs}) == 64
    assert list(seqs[0]) == [0, 0, 0] and list(seqs[-1]) == [3, 3, 3]
    assert all_sequences(4, 6).shape == (4096, 6)
    with pytest.raises(ValueError):
        all_sequences(0, 3)


def test_search_sees_only_the_score_function_and_finds_its_minimum() -> None:
    target = np.array([2, 0, 3, 1])
    search = ExhaustiveSearch(4, 4)
    calls: list[tuple[int, ...]] = []

    def mismatches(seqs: np.ndarray) -> np.ndarray:
        calls.append(seqs.shape)
        return (seqs != target).sum(axis=1).astype(float)

    best, cost = search.optimize(mismatches)
    assert list(best) == list(target) and cost == 0.0
    assert calls == [(256, 4)]  # one vectorised call over all 4**4 candidates
    # NaN costs never win; a wrong shape is refused.
    best, _ = search.optimize(lambda s: np.where((s == target).all(axis=1), np.nan, 1.0 + s[:, 0]))
    assert list(best) != list(target) and best[0] == 0
    with pytest.raises(ValueError, match="shape"):
        search.optimize(lambda s: np.zeros(3))


def test_rollout_composes_the_mean_deltas_in_the_body_frame() -> None:
    models = toy_models()
    poses = rollout(models, np.array([1.0, 2.0, 0.0]), np.array([[2, 0, 0], [1, 0, 3]]))
    np.testing.assert_allclose(poses[0, -1], [1.0, 4.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(poses[1, -1], [1.0, 1.0, -math.pi / 2], atol=1e-12)
    start = np.array([0.3, -0.2, 2.5])
    seq = np.array([[0, 2, 0, 1]])
    step = start
    for a in seq[0]:
        step = compose(step, models.mean[a])
    np.testing.assert_allclose(rollout(models, start, seq)[0, -1], step)


def test_prefix_tree_rollout_matches_the_sequence_rollout() -> None:
    rng = np.random.default_rng(5)
    models = CoarseModels(NAMES, rng.normal(0, 0.5, (4, 3)), np.zeros((4, 3)), np.ones(4, dtype=int), 1.0)
    start = np.array([0.5, -1.0, 2.0])
    for horizon in (1, 3, 5):
        seqs = all_sequences(4, horizon)
        poses = rollout(models, start, seqs)
        end, summed = rollout_all(models, start, horizon, np.array([1.0, 2.0]))
        np.testing.assert_allclose(end, poses[:, -1], atol=1e-12)
        np.testing.assert_allclose(summed, np.hypot(poses[:, 1:, 0] - 1.0, poses[:, 1:, 1] - 2.0).sum(axis=1))


@pytest.mark.parametrize(("goal", "first"), [((3.0, 0.0), "forward"), ((0.0, 2.0), "turn_left"),
                                             ((0.0, -2.0), "turn_right")])
def test_planner_picks_the_known_best_first_primitive(goal: tuple[float, float], first: str) -> None:
    plan = CoarsePlanner(toy_models(), horizon=3, progress_weight=0.0).plan(np.zeros(3), np.array(goal))
    assert plan.first == first
    if goal == (0.0, 2.0):
        assert plan.sequence == ("turn_left", "forward", "forward") and plan.cost == pytest.approx(0.0)
    np.testing.assert_allclose(plan.predicted[0], [0.0, 0.0, 0.0])
    assert plan.predicted.shape == (4, 3)


def test_goal_behind_needs_the_longer_horizon() -> None:
    # At H=1 no primitive gets closer to a goal 1 m behind; at H=3 the robot turns round and gets there.
    models = toy_models()
    assert CoarsePlanner(models, horizon=1, progress_weight=0.0).plan(np.zeros(3), np.array([-1.0, 0.0])).cost == \
        pytest.approx(1.0)
    plan = CoarsePlanner(models, horizon=3, progress_weight=0.0).plan(np.zeros(3), np.array([-1.0, 0.0]))
    assert plan.sequence[:2] in (("turn_left", "turn_left"), ("turn_right", "turn_right"))
    assert plan.cost == pytest.approx(0.0, abs=1e-12)


def test_orientation_term_prefers_ending_faced_to_the_goal() -> None:
    models = toy_models()
    end = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, math.pi]])
    np.testing.assert_allclose(goal_cost(end, np.array([2.0, 0.0]), orientation_weight=1.0), [2.0, 2.0 + math.pi])
    # Goal (1, 1) at H=2: "forward, turn_right", "forward, turn_left" and "turn_left, forward" all end 1 m
    # from it; by distance alone any of them may win, and only the second ends facing the goal.
    plain = CoarsePlanner(models, horizon=2, progress_weight=0.0).plan(np.zeros(3), np.array([1.0, 1.0]))
    assert plain.cost == pytest.approx(1.0) and plain.sequence != ("forward", "turn_left")
    faced = CoarsePlanner(models, horizon=2, orientation_weight=1.0, progress_weight=0.0).plan(
        np.zeros(3), np.array([1.0, 1.0]))
    assert faced.sequence == ("forward", "turn_left") and faced.cost == pytest.approx(1.0)


def test_running_term_stops_putting_progress_off() -> None:
    # A stand whose fitted heading drifts 0.02 rad per cycle (tracker noise): with the end distance
    # alone, standing twice and then walking ends on a goal just left of the forward line, so the
    # planner stands at every decision; the running term makes it walk now.
    mean = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -math.pi / 2], [0.0, 0.0, math.pi / 2], [0.0, 0.0, 0.02]])
    models = CoarseModels(NAMES, mean, np.zeros((4, 3)), np.ones(4, dtype=int), 1.0)
    goal = np.array([math.cos(0.04), math.sin(0.04)])
    paper = CoarsePlanner(models, horizon=3, progress_weight=0.0).plan(np.zeros(3), goal)
    assert paper.first == "stand" and paper.sequence[-1] == "forward"
    assert CoarsePlanner(models, horizon=3).plan(np.zeros(3), goal).first == "forward"


def test_context_tables_let_the_planner_use_a_turn_that_only_works_once() -> None:
    # A turn that turns a quarter on its first cycle after standing and hardly at all when repeated.
    mean = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -0.1], [0.0, 0.0, 0.1], [0.0, 0.0, 0.0]])
    after = np.repeat(mean[None], 4, axis=0)
    after[3, 2] = [0.0, 0.0, math.pi / 2]  # turn_left after stand
    after[3, 1] = [0.0, 0.0, -math.pi / 2]
    models = CoarseModels(NAMES, mean, np.zeros((4, 3)), np.ones(4, dtype=int), 1.0, after_mean=after,
                          after_counts=np.full((4, 4), 3))
    goal = np.array([0.0, 2.0])
    plain = CoarsePlanner(models, horizon=3, progress_weight=0.0).plan(np.zeros(3), goal, prev="stand")
    ctx = CoarsePlanner(models, horizon=3, progress_weight=0.0, context=True).plan(np.zeros(3), goal, prev="stand")
    assert ctx.sequence == ("turn_left", "forward", "forward") and ctx.cost == pytest.approx(0.0, abs=1e-9)
    assert plain.cost > 1.0  # without the table a turn is worth 0.1 rad
    # After a turn, the table says the next turn is the weak one: stand first, then turn.
    again = CoarsePlanner(models, horizon=3, progress_weight=0.0, context=True).plan(np.zeros(3), goal,
                                                                                    prev="turn_left")
    assert again.sequence == ("stand", "turn_left", "forward") and again.cost == pytest.approx(1.0)
    with pytest.raises(ValueError, match="after-primitive"):
        CoarsePlanner(toy_models(), context=True)


def test_planner_refuses_non_finite_input() -> None:
    planner = CoarsePlanner(toy_models())
    with pytest.raises(ValueError, match="finite"):
        planner.plan(np.array([0.0, np.nan, 0.0]), np.zeros(2))
    with pytest.raises(ValueError, match="orientation"):
        CoarsePlanner(toy_models(), orientation_weight=-1.0)
    with pytest.raises(ValueError, match="progress"):
        CoarsePlanner(toy_models(), progress_weight=math.nan)


def test_decisions_are_fast() -> None:
    # Loose bounds (the benchmark measures the real figures): shared CI cores must not make this flaky.
    for horizon, bound_s in ((3, 0.01), (6, 0.2)):
        planner = CoarsePlanner(toy_models(), horizon=horizon)
        planner.plan(np.zeros(3), np.array([4.0, 3.0]))
        t0 = time.perf_counter()
        for _ in range(10):
            planner.plan(np.zeros(3), np.array([4.0, 3.0]))
        assert (time.perf_counter() - t0) / 10 < bound_s


def test_switch_cost_commits_to_the_turn_just_played_for_a_goal_behind() -> None:
    """A goal straight behind: turning either way costs the same, so a planner without commitment
    picks by noise; with a switch cost it keeps turning the way it just turned, and it still walks
    as soon as walking is clearly better."""
    models = toy_models()
    behind = np.array([-3.0, 0.0])
    for prev in ("turn_right", "turn_left"):
        plan = CoarsePlanner(models, horizon=3, switch_cost_m=0.1).plan(np.zeros(3), behind, prev)
        assert plan.first == prev
    # Walking after a turn is free; only reversing the turn pays.
    assert CoarsePlanner(models, horizon=3, switch_cost_m=0.1).plan(np.zeros(3), np.array([3.0, 0.0]),
                                                                    "turn_left").first == "forward"
    ahead = CoarsePlanner(models, horizon=3, switch_cost_m=0.1).plan(np.zeros(3), np.array([3.0, 0.0]), "turn_left")
    assert ahead.cost == CoarsePlanner(models, horizon=3).plan(np.zeros(3), np.array([3.0, 0.0]), "turn_left").cost
    # After stand still there is nothing to commit to: the cost is the paper's.
    free = CoarsePlanner(models, horizon=3, switch_cost_m=0.1).plan(np.zeros(3), behind, "stand")
    assert free.cost == CoarsePlanner(models, horizon=3).plan(np.zeros(3), behind, "stand").cost
    with pytest.raises(ValueError, match="switch"):
        CoarsePlanner(models, switch_cost_m=-1.0)
