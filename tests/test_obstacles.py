"""Keep-out zones: their geometry and validation, plans that never enter them, goals inside them refused,
and a simulated walk round two of them without a contact."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from test_coarse import gait_library, state
from test_goto import LIKE_SHIPPED, ToyWorld, like_shipped_models

from daisyd.library import PrimitiveLibrary
from daisyd.obstacles import (
    RECOVER_SLACK_M,
    Circle,
    KeepOut,
    Polygon,
    Zone,
    body_radius,
    parse_circle,
    parse_polygon,
)
from daisyd.planner.coarse import CoarseModels
from daisyd.planner.goals import GoalRunner, GoalStatus
from daisyd.planner.mpc import CoarsePlanner

NAMES = ("forward", "turn_right", "turn_left", "stand")


def test_zones_are_validated() -> None:
    for bad in ((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (math.nan, 0.0, 1.0), (0.0, math.inf, 1.0)):
        with pytest.raises(ValueError):
            Circle(*bad)
    with pytest.raises(ValueError, match="at least 3"):
        Polygon(((0.0, 0.0), (1.0, 0.0)))
    with pytest.raises(ValueError, match="simple"):
        Polygon(((0.0, 0.0), (2.0, 1.0), (2.0, 0.0), (0.0, 2.0)))  # a bow tie
    with pytest.raises(ValueError, match="area"):
        Polygon(((0.0, 0.0), (1.0, 1.0), (2.0, 2.0)))
    with pytest.raises(ValueError, match="finite"):
        Polygon(((0.0, 0.0), (1.0, math.nan), (1.0, 0.0)))
    assert parse_circle("1,-2,0.5") == Circle(1.0, -2.0, 0.5)
    assert parse_polygon("0,0,1,0,0,1").vertices == ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0))
    for text in ("1,2", "1,2,x", "1,2,nan"):
        with pytest.raises(ValueError):
            parse_circle(text)
    with pytest.raises(ValueError):
        parse_polygon("0,0,1,0,1")
    with pytest.raises(ValueError, match="margin"):
        KeepOut([Circle(0, 0, 1)], margin_m=-0.1)


def test_the_body_radius_holds_the_standing_feet() -> None:
    # Mount 0.2375 m + reach 0.477 m + foot 0.025 m for the front and back legs.
    assert body_radius() == pytest.approx(0.2375 + 0.4771 + 0.025, abs=2e-3)


def _sampled_segment_distance(zone: Zone, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    t = np.linspace(0.0, 1.0, 2001)
    return np.array([zone.distance(a[i] + t[:, None] * (b[i] - a[i])).min() for i in range(len(a))])


def test_segment_distances_match_dense_sampling() -> None:
    rng = np.random.default_rng(0)
    l_shape = Polygon(((0.0, 0.0), (2.0, 0.0), (2.0, 0.5), (0.5, 0.5), (0.5, 2.0), (0.0, 2.0)))  # not convex
    zones: list[Zone] = [Circle(0.3, -0.2, 0.7), l_shape]
    a = rng.uniform(-3, 3, (200, 2))
    b = a + rng.uniform(-2, 2, (200, 2))
    for zone in zones:
        np.testing.assert_allclose(zone.segment_distance(a, b), _sampled_segment_distance(zone, a, b), atol=3e-3)
    assert l_shape.contains(np.array([[1.0, 1.0]]))[0] == np.False_  # the notch of the L
    assert l_shape.contains(np.array([[0.25, 1.5]]))[0]
    # The triangles the simulator builds cover the polygon's area exactly.
    v = np.asarray(l_shape.vertices)
    def twice_area(a: np.ndarray, b: np.ndarray) -> float:
        return float(abs(a[0] * b[1] - a[1] * b[0]))
    area = sum(twice_area(v[j] - v[i], v[k] - v[i]) / 2 for i, j, k in l_shape.triangles())
    assert area == pytest.approx(2.0 * 0.5 + 0.5 * 1.5)


@pytest.mark.filterwarnings("error")
def test_a_polygon_with_an_edge_a_hair_from_level_is_measured_without_overflow() -> None:
    # An edge rising 5e-324 m over 10 m (a fuzzed vertex): the crossing test divided by that rise for every
    # point, and numpy warned of an overflow in the daemon's log.
    wedge = Polygon(((0.0, 0.0), (10.0, 5e-324), (10.0, 10.0)))
    points = np.array([[5.0, 2.0], [2.0, 5.0], [9.0, 1e-300], [11.0, 1.0], [5.0, -1.0]])
    assert wedge.contains(points).tolist() == [True, False, True, False, False]
    np.testing.assert_allclose(wedge.distance(points), [0.0, 3.0 / math.sqrt(2.0), 0.0, 1.0, 1.0])
    assert KeepOut([wedge]).blocked((5.0, 2.0)) == [0]


def test_cost_to_go_is_straight_in_the_open_and_goes_round_a_zone() -> None:
    keep = KeepOut([Circle(2.5, 0.0, 0.3)])
    r = keep.clearance_m + 0.3
    # Round the inflated circle: two tangents and the arc between them, and the band's extra cost on top.
    tangent = math.sqrt(2.5 ** 2 - r ** 2)
    shortest = 2 * tangent + 2 * r * (math.pi / 2 - math.acos(r / 2.5))
    behind = float(keep.cost_to_go(np.array([[0.0, 0.0]]), (5.0, 0.0))[0])
    assert shortest <= behind <= 1.15 * shortest
    # Far from the zone: the straight distance, within the grid's 3 %.
    far = float(keep.cost_to_go(np.array([[0.0, 6.0]]), (5.0, 6.0))[0])
    assert 5.0 <= far <= 5.0 * 1.03
    assert KeepOut([]).cost_to_go(np.array([[0.0, 0.0]]), (3.0, 4.0))[0] == 5.0


def _random_zone(rng: np.random.Generator) -> Zone:
    c = rng.uniform(-4, 4, 2)
    if rng.random() < 0.5:
        return Circle(float(c[0]), float(c[1]), float(rng.uniform(0.1, 0.8)))
    angles = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(3, 7))))
    radii = rng.uniform(0.2, 0.9, len(angles))
    return Polygon(tuple((float(c[0] + r * math.cos(a)), float(c[1] + r * math.sin(a)))
                         for a, r in zip(angles, radii, strict=True)))


def _scenarios(n: int, seed: int) -> list[tuple[KeepOut, tuple[float, float]]]:
    """``n`` random zone sets (1-3 circles or star-shaped polygons) and goals, with the start at the
    origin and the goal both outside the clearance and a path between them."""
    rng = np.random.default_rng(seed)
    out: list[tuple[KeepOut, tuple[float, float]]] = []
    while len(out) < n:
        zones = []
        while len(zones) < int(rng.integers(1, 4)):
            try:
                zones.append(_random_zone(rng))
            except ValueError:  # a draw whose polygon is not simple
                continue
        keep = KeepOut(zones)
        goal = (float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5)))
        if keep.blocked((0.0, 0.0)) or math.hypot(*goal) < 1.0:
            continue
        try:
            keep.check_goal(goal, (0.0, 0.0))
        except ValueError:
            continue
        out.append((keep, goal))
    return out


def _min_gap(keep: KeepOut, path: list[tuple[float, float]]) -> float:
    """The least distance (m) from the segments of ``path`` to any zone, sampled every centimetre."""
    p = np.asarray(path)
    return min(float(_sampled_segment_distance(z, p[:-1], p[1:]).min()) for z in keep.zones)


def test_plans_never_enter_a_keep_out_zone_and_reach_the_goal_around_them() -> None:
    """Property over random zones and goals (fixed seeds): with coarse models that are exact, every
    plan and the path walked keep the body's clearance from every zone, and the goal is reached; with
    the models' spread and tracker noise, every plan keeps the clearance it may from where it starts."""
    reached = 0
    scenarios = _scenarios(16, seed=7)
    for i, (keep, goal) in enumerate(scenarios):
        runner = GoalRunner(gait_library(), like_shipped_models(), [goal], max_cycles=120, obstacles=keep,
                            read_state=lambda: state(0.0, 0.0, 0.0))
        status, path = _drive_exact(runner)
        assert _min_gap(keep, path) >= keep.clearance_m - 1e-6, (i, status)
        for plan in runner.plans:
            assert _min_gap(keep, [tuple(p[:2]) for p in plan.predicted]) >= keep.clearance_m - 1e-6
        reached += status.reached
        assert status.reached, (i, status)
    assert reached == len(scenarios)
    for i, (keep, goal) in enumerate(scenarios[:8]):
        runner = GoalRunner(gait_library(), like_shipped_models(), [goal], max_cycles=120, obstacles=keep,
                            read_state=lambda: state(0.0, 0.0, 0.0))
        ToyWorld(dict(zip(NAMES, LIKE_SHIPPED, strict=True)), noise_m=0.02, seed=i).drive(runner)
        assert runner.plans
        for plan in runner.plans:
            start = plan.predicted[0, :2]
            # From within the clearance (the models' spread took it there) a step may dip the slack deeper.
            allowed = min(keep.clearance_m, float(keep.distances(start[None])[0].min()) - RECOVER_SLACK_M)
            if math.isfinite(plan.cost):
                assert _min_gap(keep, [tuple(p[:2]) for p in plan.predicted]) >= allowed - 1e-6


def _drive_exact(runner: GoalRunner, max_cycles: int = 500) -> tuple[GoalStatus, list[tuple[float, float]]]:
    """Drive ``runner`` with a robot that plays every primitive exactly as its model says, tracked
    without noise; the status at the end and the path walked (x, y)."""
    from daisyd.control import CycleRecord
    from daisyd.planner.coarse import compose
    from daisyd.planner.goals import GOAL_TAG

    deltas = dict(zip(NAMES, LIKE_SHIPPED, strict=True))
    pose = np.zeros(3)
    path = [(0.0, 0.0)]
    start = state(0.0, 0.0, 0.0)
    request = runner(None)
    while request is not None and len(path) <= max_cycles:
        pose = compose(pose, deltas[request.name])
        path.append((float(pose[0]), float(pose[1])))
        end = state(float(pose[0]), float(pose[1]), float(pose[2]))
        request = runner(CycleRecord(request.name, 1.0, start, end=end, complete=True, tag=GOAL_TAG))
        start = end
    return runner.status(), path


def test_a_goal_behind_a_wall_is_reached_round_it_where_the_straight_distance_stops_at_its_face() -> None:
    wall = Polygon(((2.0, -2.0), (2.4, -2.0), (2.4, 2.0), (2.0, 2.0)))
    outcomes = {}
    for detour in (False, True):
        keep = KeepOut([wall], detour=detour)
        runner = GoalRunner(gait_library(), like_shipped_models(), [(4.5, 0.0)], max_cycles=80, obstacles=keep,
                            read_state=lambda: state(0.0, 0.0, 0.0))
        status, path = _drive_exact(runner)
        assert _min_gap(keep, path) >= keep.clearance_m - 1e-6
        outcomes[detour] = status
    assert not outcomes[False].reached and outcomes[False].state in ("stuck", "gave_up")
    assert outcomes[True].reached, outcomes[True]


def test_a_decision_whose_every_sequence_is_refused_stands_and_ends_the_run() -> None:
    # Every primitive, standing included, moves the body 0.1 m forward or more.
    drifting = np.array([[1.0, 0.0, 0.0], [0.1, 0.0, -1.0], [0.1, 0.0, 1.0], [0.1, 0.0, 0.0]])
    models = CoarseModels(NAMES, drifting, np.zeros((4, 3)), np.ones(4, dtype=int), 1.0)
    keep = KeepOut([Circle(1.0, 0.0, 0.1)], clearance_m=0.5)
    planner = CoarsePlanner(models, horizon=2, obstacles=keep)
    assert planner.plan(np.array([0.0, 0.0, math.pi]), np.array([-3.0, 0.0])).first == "forward"  # away from it
    facing = planner.plan(np.array([0.35, 0.0, 0.0]), np.array([3.0, 0.0]))
    assert facing.sequence == ("stand", "stand") and facing.cost == math.inf
    runner = GoalRunner(gait_library(), models, [(3.0, 0.0)], obstacles=keep, horizon=2, plan_ahead=False,
                        read_state=lambda: state(0.35, 0.0, 0.0))
    assert runner(None) is None
    assert runner.status().state == "stuck" and "keep-out zone" in runner.status().reason


def test_a_goal_inside_a_zone_is_refused() -> None:
    keep = KeepOut([Circle(3.0, 0.0, 0.5)])
    with pytest.raises(ValueError, match="inside a keep-out zone"):
        GoalRunner(gait_library(), like_shipped_models(), [(3.0, 1.0)], obstacles=keep)  # within the clearance
    enclosed = KeepOut([Polygon(((2.0, -3.0), (3.0, -3.0), (3.0, 3.0), (2.0, 3.0))),
                        Polygon(((-3.0, 2.0), (2.5, 2.0), (2.5, 3.0), (-3.0, 3.0)))], clearance_m=0.0)
    enclosed.check_goal((2.5, 0.0))
    assert math.isfinite(enclosed.cost_to_go(np.array([[0.0, 0.0]]), (4.0, 0.0))[0])
    ring = KeepOut([Circle(0.0, 0.0, 0.1)], clearance_m=0.0)
    ring.check_goal((1.0, 0.0), (0.0, 2.0))
    boxed = [Polygon(((x0, y0), (x1, y0), (x1, y1), (x0, y1))) for x0, y0, x1, y1 in
             ((3.0, -2.0, 3.5, 2.0), (5.5, -2.0, 6.0, 2.0), (3.0, 1.5, 6.0, 2.0), (3.0, -2.0, 6.0, -1.5))]
    with pytest.raises(ValueError, match="cannot be reached"):
        KeepOut(boxed, clearance_m=0.2).check_goal((4.5, 0.0), (0.0, 0.0))


def test_goto_refuses_a_goal_inside_an_obstacle_and_malformed_obstacles() -> None:
    def goto(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "daisyd", "goto", *args], capture_output=True, text=True,
                              timeout=60)

    out = goto("3", "0", "--obstacle", "3,0.5,0.4")
    assert out.returncode == 2 and "inside a keep-out zone" in out.stderr and out.stdout == ""
    out = goto("3", "0", "--obstacle", "1,2", "--obstacle-poly", "0,0,1,1,2,2")
    assert out.returncode == 2 and "x,y,r" in out.stderr


def test_the_simulator_counts_contacts_with_the_obstacles_solids() -> None:
    from daisyd.sim.backend import PyBulletBackend

    # A block through which the front left leg stands, and one well clear of the robot.
    backend = PyBulletBackend(obstacles=(Polygon(((0.5, 0.3), (1.0, 0.3), (1.0, 0.6), (0.5, 0.6))),))
    try:
        assert backend.obstacle_contacts() > 0 and backend.collisions == 1
    finally:
        backend.close()
    backend = PyBulletBackend(obstacles=(Circle(1.2, 0.0, 0.3),))
    try:
        backend.enable()
        for _ in range(240):
            backend.write(np.zeros(18))
        assert backend.collisions == 0 and backend.contact_ticks == 0
        backend.clear_obstacles()
        assert backend.obstacles == []
    finally:
        backend.close()


def test_a_simulated_walk_round_two_obstacles_on_the_line_reaches_the_goal_without_a_contact() -> None:
    from daisyd.library import SHIPPED_LIBRARY
    from daisyd.planner.runner import run_goal_episode

    library = PrimitiveLibrary.load(SHIPPED_LIBRARY)
    zones = [Circle(4 / 3, 0.0, 0.25), Circle(8 / 3, 0.0, 0.25)]
    result = run_goal_episode(library, CoarseModels.from_library(library), [(4.0, 0.0)], tracking_noise_m=0.03,
                              max_cycles=60, seed=0, obstacles=zones)
    assert result.reached and result.collisions == 0, result.summary()
    fine = np.asarray(result.fine_path)
    closest = min(float(np.min(np.hypot(fine[:, 0] - z.x, fine[:, 1] - z.y))) - z.radius for z in zones)
    assert closest > body_radius()
    # It went round: off the straight line by more than the obstacles' clearance somewhere.
    assert np.max(np.abs(fine[:, 1])) > 0.25 + body_radius()
