"""A dead joint in the simulator (limp or locked) and its detection within a cycle."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from daisyd import defaults, robot
from daisyd.control import ControlLoop, CycleRequest, Telemetry
from daisyd.library import SHIPPED_LIBRARY, PrimitiveLibrary
from daisyd.planner.damage import DeadJointDetector
from daisyd.sim.backend import PyBulletBackend
from daisyd.sim.damage import DeadJoint, parse_dead_joint
from daisyd.types import Pose, RobotState

RATE = defaults.SIM_RATE_HZ
CYCLE_TICKS = int(round(defaults.TEST_PERIOD_S * RATE))


@pytest.fixture(scope="module")
def library() -> PrimitiveLibrary:
    return PrimitiveLibrary.load(SHIPPED_LIBRARY)


def test_parse_dead_joint() -> None:
    assert parse_dead_joint("front_left_elbow") == DeadJoint("front_left_elbow", "limp")
    assert parse_dead_joint("back_right_base:locked") == DeadJoint("back_right_base", "locked")
    assert parse_dead_joint("middle_left_shoulder:locked").index == robot.JOINT_NAMES.index("middle_left_shoulder")
    for bad in ("front_left_knee", "front_left_elbow:broken", "front_left_elbow:", ""):
        with pytest.raises(ValueError):
            parse_dead_joint(bad)


def _walk(library: PrimitiveLibrary, backend: PyBulletBackend, names: list[str],
          kill: tuple[int, DeadJoint] | None = None) -> tuple[DeadJointDetector, list[Telemetry]]:
    detector = DeadJointDetector(CYCLE_TICKS)
    ticks: list[Telemetry] = []
    loop = ControlLoop(backend)
    loop.tick_listeners += [detector.on_tick, ticks.append]
    if kill is not None:
        at, dead = kill
        loop.tick_listeners.append(lambda t: backend.kill_joint(dead) if t.tick == at else None)
    backend.enable()
    for name in names:
        loop.play(CycleRequest(name, library[name], defaults.TEST_PERIOD_S))
    backend.disable()
    return detector, ticks


def test_a_healthy_robot_has_no_dead_joint(library: PrimitiveLibrary) -> None:
    backend = PyBulletBackend(rate_hz=RATE, physics_hz=RATE)
    try:
        detector, _ = _walk(library, backend, ["forward", "forward", "turn_right", "turn_left", "stand", "forward"])
    finally:
        backend.close()
    assert detector.events == []


def test_healthy_joints_weak_for_over_a_cycle_are_not_limp(library: PrimitiveLibrary) -> None:
    """Between turns, stands and walks some healthy joints swing through the air or hold a light leg
    and give under a tenth of their peak torque for more than a whole cycle (at the daemon's 200 Hz):
    torque alone would call them limp. They follow their commands, so they are not."""
    rate = 200.0
    window = int(round(defaults.TEST_PERIOD_S * rate))
    backend = PyBulletBackend(rate_hz=rate, physics_hz=2 * rate)
    detector = DeadJointDetector(window)
    ticks: list[Telemetry] = []
    loop = ControlLoop(backend)
    loop.tick_listeners += [detector.on_tick, ticks.append]
    backend.enable()
    try:
        for name in ["forward", "forward", "stand", "forward", "turn_left", "turn_left", "forward", "forward"]:
            loop.play(CycleRequest(name, library[name], defaults.TEST_PERIOD_S))
    finally:
        backend.disable()
        backend.close()
    weak = np.array([np.abs(t.state.tau) < detector.limp_torque_nm for t in ticks if t.state.tau is not None])
    longest = np.zeros(weak.shape[1], dtype=int)
    run = np.zeros(weak.shape[1], dtype=int)
    for row in weak:
        run = np.where(row, run + 1, 0)
        longest = np.maximum(longest, run)
    weak_joints = [robot.JOINT_NAMES[j] for j in np.flatnonzero(longest >= window)]
    assert weak_joints  # the case torque alone gets wrong is in this walk
    assert detector.events == []


@pytest.mark.parametrize("dead", [DeadJoint("front_left_shoulder", "limp"), DeadJoint("back_right_elbow", "limp"),
                                  DeadJoint("middle_right_base", "limp"), DeadJoint("front_left_elbow", "locked")])
def test_a_joint_dead_from_the_start_is_found_within_the_first_cycle(library: PrimitiveLibrary, dead: DeadJoint) -> None:
    backend = PyBulletBackend(rate_hz=RATE, physics_hz=RATE, dead_joint=dead)
    try:
        detector, _ = _walk(library, backend, ["forward", "forward"])
    finally:
        backend.close()
    assert [(e.joint, e.cause) for e in detector.events] == [(dead.name, dead.mode)]
    assert detector.events[0].tick <= CYCLE_TICKS  # the first whole window already shows it


def test_a_joint_that_locks_mid_walk_is_found_within_a_cycle_and_stays_put(library: PrimitiveLibrary) -> None:
    dead = DeadJoint("middle_left_shoulder", "locked")
    at = CYCLE_TICKS + CYCLE_TICKS // 3
    backend = PyBulletBackend(rate_hz=RATE, physics_hz=RATE)
    try:
        detector, ticks = _walk(library, backend, ["forward"] * 4, kill=(at, dead))
    finally:
        backend.close()
    assert [(e.joint, e.cause) for e in detector.events] == [(dead.name, "locked")]
    assert at < detector.events[0].tick <= at + CYCLE_TICKS + 1
    q = np.array([t.state.q[dead.index] for t in ticks[at + 2:]])
    target = np.array([t.target[dead.index] for t in ticks[at + 2:] if t.target is not None])
    assert np.ptp(q) < 0.03 < 0.1 < np.ptp(target)  # commanded through over 0.1 rad, it did not move


def test_a_limp_joint_gives_no_torque_and_sags(library: PrimitiveLibrary) -> None:
    dead = DeadJoint("front_left_shoulder", "limp")
    backend = PyBulletBackend(rate_hz=RATE, physics_hz=RATE, dead_joint=dead)
    try:
        _, ticks = _walk(library, backend, ["forward", "forward"])
    finally:
        backend.close()
    tau = np.array([t.state.tau[dead.index] for t in ticks if t.state.tau is not None])
    assert np.abs(tau).max() <= robot.BACKDRIVE_FRICTION[dead.index] + 1e-6
    healthy = np.array([t.state.tau[dead.index + 9] for t in ticks if t.state.tau is not None])  # front_right_shoulder
    assert np.abs(healthy).max() > 10.0


def test_a_faulted_motor_is_reported_at_the_first_tick_that_shows_it() -> None:
    detector = DeadJointDetector(CYCLE_TICKS)
    q = robot.STAND_POSE.copy()
    for tick, faults in enumerate([(), (), ("back_left_elbow", "estop"), ("back_left_elbow",)]):
        state = RobotState(t=tick / RATE, q=q, qd=np.zeros(18), pose=Pose(0, 0, 0.2), pose_valid=True,
                           tau=np.zeros(18), faults=faults)
        detector.on_tick(Telemetry(tick, state, np.zeros(18), "stand", 0.0, True, target=q))
    assert [(e.joint, e.cause, e.tick) for e in detector.events] == [("back_left_elbow", "fault", 2)]


def _sweeping_ticks(n: int, *, sent_zero: bool = False, nan_at: int | None = None, skip_at: int | None = None,
                    start: int = 0) -> list[Telemetry]:
    """Ticks of a joint-space sweep in which every joint is commanded at 1 rad/s and none moves or
    gives torque (a robot whose motors do nothing): limp by the loop's command, unless the backend
    says it sent nothing (``sent_zero``: it held the joints, as a lost tracker's hold does)."""
    out: list[Telemetry] = []
    q = robot.STAND_POSE.copy()
    tick = start
    for k in range(n):
        if skip_at is not None and k == skip_at:
            tick += 3
        qd = np.full(18, np.nan) if k == nan_at else np.zeros(18)
        state = RobotState(t=tick / RATE, q=q, qd=qd, pose=Pose(0, 0, 0.2), pose_valid=True, tau=np.zeros(18),
                           sent=np.zeros(18) if sent_zero else None)
        target = q + 0.3 * np.sin(2 * np.pi * k / CYCLE_TICKS)
        out.append(Telemetry(tick, state, np.ones(18), "forward", (k % CYCLE_TICKS) / CYCLE_TICKS, True,
                             target=target))
        tick += 1
    return out


def test_motors_the_backend_held_are_not_called_dead() -> None:
    """A backend that holds the joints (tracking lost) says it sent them nothing: the loop's moving
    command is then no motion asked of them. Told nothing, the same ticks are a robot that does not move."""
    held, told_nothing = DeadJointDetector(CYCLE_TICKS), DeadJointDetector(CYCLE_TICKS)
    for t in _sweeping_ticks(CYCLE_TICKS + 5, sent_zero=True):
        held.on_tick(t)
    for t in _sweeping_ticks(CYCLE_TICKS + 5):
        told_nothing.on_tick(t)
    assert held.events == []
    assert {e.cause for e in told_nothing.events} == {"limp"} and len(told_nothing.events) == 18
    assert told_nothing.events[0].tick == CYCLE_TICKS  # the first whole window (the first tick has no tick before)


@pytest.mark.parametrize("gap", ["nan", "skipped"])
def test_a_reading_not_finite_or_ticks_missed_start_the_window_afresh(gap: str) -> None:
    detector = DeadJointDetector(CYCLE_TICKS)
    at = CYCLE_TICKS // 2
    for t in _sweeping_ticks(2 * CYCLE_TICKS, nan_at=at if gap == "nan" else None,
                             skip_at=at if gap == "skipped" else None):
        detector.on_tick(t)
    first = min(e.tick for e in detector.events)
    # A whole window after the gap, not the window that began before it.
    assert first >= at + CYCLE_TICKS


def test_a_joint_that_goes_limp_mid_walk_between_stands_is_found_within_a_cycle_of_walking(
        library: PrimitiveLibrary) -> None:
    """Stands between the cycles are left out of the window without starting it afresh: the joint is
    reported once a cycle of walking after it died is in."""
    dead = DeadJoint("back_left_shoulder", "limp")
    at = CYCLE_TICKS + CYCLE_TICKS // 2
    backend = PyBulletBackend(rate_hz=RATE, physics_hz=RATE)
    try:
        detector, ticks = _walk(library, backend, ["forward", "forward", "stand", "forward", "stand", "forward"],
                                kill=(at, dead))
    finally:
        backend.close()
    assert [(e.joint, e.cause) for e in detector.events] == [(dead.name, "limp")]
    walking_after = [t.tick for t in ticks if t.tick > at and t.primitive != "stand"]
    assert detector.events[0].tick <= walking_after[min(CYCLE_TICKS, len(walking_after) - 1)]


def test_detector_refuses_bad_settings() -> None:
    with pytest.raises(ValueError):
        DeadJointDetector(1)
    with pytest.raises(ValueError):
        DeadJointDetector(100, limp_torque_fraction=1.5)


def test_a_dead_motor_on_the_emulated_robot_is_found_within_a_cycle() -> None:
    from test_hardware_faults import Rig

    from daisyd.backend import BackendInactive
    from daisyd.drivers.emulator import Fault

    rig = Rig()
    try:
        window = int(round(defaults.TEST_PERIOD_S * rig.cfg.rate_hz))
        detector = DeadJointDetector(window)
        loop = ControlLoop(rig.backend)  # no scheduler: the enabled robot holds its joints
        loop.tick_listeners.append(detector.on_tick)
        rig.backend.enable()
        for _ in range(20):
            with contextlib.suppress(BackendInactive):
                loop.tick()
        at = loop.ticks
        rig.emu.inject(Fault("dead", "middle_right_shoulder"))
        for _ in range(window):
            if "middle_right_shoulder" in detector.dead:
                break
            with contextlib.suppress(BackendInactive):  # the backend trips on the fault; the loop goes on reading
                loop.tick()
    finally:
        rig.close()
    # On a loaded machine other motors may miss replies too (as in test_hardware_faults), before or after the
    # injection: the dead one must be among those found, as a fault, within its missed replies.
    found = detector.dead["middle_right_shoulder"]
    assert found.cause == "fault"
    assert found.tick <= at + rig.cfg.watchdog.max_missed_replies + 2
