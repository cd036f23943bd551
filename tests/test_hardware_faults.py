"""The safety layer: pure checks, then every injected fault on the hardware backend over the emulated
Daisy (PyBullet behind python-can virtual buses): each must end with the robot stopped (every motor told
zero velocity and, from a trip on, to hold its angle) within one tick of its detection, and an event."""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import replace

import numpy as np
import pytest

from daisyd import robot
from daisyd.backend import BackendError, BackendInactive
from daisyd.drivers.config import CONFIG_DIR, HardwareConfig, load_config, with_channels
from daisyd.drivers.emulator import EmulatedDaisy, Fault, parse_fault
from daisyd.drivers.hardware import HardwareBackend
from daisyd.drivers.motors import SentExchange
from daisyd.drivers.safety import (
    CommandWatchdog,
    EStopLatch,
    EventHub,
    SafetyEvent,
    check_limits,
    safe_velocities,
)
from daisyd.drivers.tracker import UdpPoseTracker

# -- pure functions --------------------------------------------------------------------------------


def test_safe_velocities_sanitizes_clamps_and_blocks() -> None:
    q = robot.STAND_POSE.copy()
    cmd = np.full(robot.N_JOINTS, 10.0)
    cmd[0] = np.nan
    blocked = np.zeros(robot.N_JOINTS, bool)
    blocked[5] = True
    out = safe_velocities(cmd, q, velocity_scale=0.5, blocked=blocked)
    assert out[0] == 0.0 and out[5] == 0.0
    np.testing.assert_allclose(np.delete(out, [0, 5]), np.delete(robot.MAX_SPEED * 0.5, [0, 5]))


def test_safe_velocities_never_drives_further_past_a_limit() -> None:
    q = robot.JOINT_UPPER + 0.05
    out = safe_velocities(np.ones(robot.N_JOINTS), q)
    assert np.all(out == 0.0)
    back = safe_velocities(-np.ones(robot.N_JOINTS), q)
    assert np.all(back < 0.0)  # moving back into range is allowed


def test_check_limits_reports_each_kind() -> None:
    q = robot.STAND_POSE.copy()
    qd = np.zeros(robot.N_JOINTS)
    tau = np.zeros(robot.N_JOINTS)
    assert check_limits(q, qd, tau, 0.1, 1.5, 1.2) == []
    q[2] = robot.JOINT_UPPER[2] + 0.2
    qd[4] = -robot.MAX_SPEED[4] * 2
    tau[7] = robot.MAX_TORQUE[7] * 1.3
    found = {(v.kind, v.joint) for v in check_limits(q, qd, tau, 0.1, 1.5, 1.2)}
    assert found == {("limit", robot.JOINT_NAMES[2]), ("overspeed", robot.JOINT_NAMES[4]),
                     ("overtorque", robot.JOINT_NAMES[7])}
    valid = np.ones(robot.N_JOINTS, bool)
    valid[[2, 4, 7]] = False
    assert check_limits(q, qd, tau, 0.1, 1.5, 1.2, valid) == []


def test_watchdog_and_latch() -> None:
    wd = CommandWatchdog(0.05)
    assert not wd.expired(100.0)  # never fed: nothing to watch yet
    wd.feed(100.0)
    assert not wd.expired(100.04) and wd.expired(100.06)
    wd.clear()
    assert not wd.expired(200.0)
    with pytest.raises(ValueError):
        CommandWatchdog(0.0)
    latch = EStopLatch()
    assert latch.trip("button") and not latch.trip("again")
    assert latch.tripped and latch.reason == "button"
    latch.reset()
    assert not latch.tripped


def test_event_hub_fans_out_and_queues() -> None:
    hub = EventHub(maxsize=2)
    got: list[SafetyEvent] = []
    hub.subscribe(got.append)
    for k in range(3):
        hub.publish("motor_fault", f"m{k}", joint="front_left_base")
    assert [e.message for e in got] == ["m0", "m1", "m2"]
    assert [e.message for e in hub.drain()] == ["m0", "m1"] and hub.dropped == 1
    assert hub.drain() == []


def test_fault_text_parses() -> None:
    f = parse_fault("dead:front_left_elbow@2+0.5")
    assert (f.kind, f.target, f.at_s, f.duration_s) == ("dead", "front_left_elbow", 2.0, 0.5)
    assert parse_fault("late=0.01").value == 0.01
    assert parse_fault("bus_off:front").target == "front"
    assert math.isinf(parse_fault("tracking_loss").duration_s)
    for bad in ("explode", "late", "dead:left_knee", "drop=2", "noise=abc"):
        with pytest.raises(ValueError):
            parse_fault(bad)


# -- faults on the backend -------------------------------------------------------------------------

_ids = itertools.count()
ZERO_TOL = 20.0 / 4095  # one velocity count of the emulated models' +-10 rad/s range


def _config() -> HardwareConfig:
    cfg = with_channels(load_config(CONFIG_DIR / "emulated.toml"), f"-faults-{next(_ids)}")
    # 100 Hz and an 8 ms reply deadline: margin for a machine shared with other work. A short stop: closing
    # waits for it (tests/test_stops.py tries the robot's).
    return replace(cfg, rate_hz=100.0, watchdog=replace(cfg.watchdog, reply_timeout_s=0.008, max_missed_replies=5,
                                                        command_timeout_s=0.05, motor_timeout_s=0.3),
                   stop=replace(cfg.stop, max_s=1.0, stand_down_max_s=1.0))


class Rig:
    """A hardware backend over an emulated Daisy that notes, for each kind of event, when it came and
    how many exchanges had been made."""

    def __init__(self, cfg: HardwareConfig | None = None, emu_cfg: HardwareConfig | None = None):
        self.cfg = cfg or _config()
        self.tracker = UdpPoseTracker("127.0.0.1", 0, stale_s=0.1)
        self.emu = EmulatedDaisy(emu_cfg or self.cfg, tracker_port=self.tracker.address[1])
        self.backend = HardwareBackend(self.cfg, tracker=self.tracker, owned=(self.emu,))
        self.seen: dict[str, tuple[float, int]] = {}
        self.backend.events.subscribe(self._on_event)
        deadline = time.monotonic() + 5.0
        while not self.backend.read().pose_valid and time.monotonic() < deadline:
            time.sleep(0.01)

    def _on_event(self, event: SafetyEvent) -> None:
        self.seen.setdefault(event.kind, (time.monotonic(), self.backend.motors.stats.exchanges))

    def walk(self, ticks: int, qd: float = 0.3) -> None:
        cmd = np.zeros(robot.N_JOINTS)
        cmd[[0, 3, 6, 9, 12, 15]] = qd  # the yaw joints swing; nothing falls
        for k in range(ticks):
            cmd *= -1 if k % 20 == 0 else 1
            self.backend.write(cmd)

    def walk_until_tripped(self, max_ticks: int = 50, pause_s: float = 0.0) -> int:
        for k in range(max_ticks):
            try:
                self.walk(1)
            except BackendInactive:
                return k
            time.sleep(pause_s)
        raise AssertionError(f"no trip after {max_ticks} ticks; events {self.backend.events.kinds()}")

    def first_exchange_after(self, kind: str) -> SentExchange:
        assert kind in self.seen, self.backend.events.kinds()
        t, _ = self.seen[kind]
        return next(e for e in self.backend.motors.sent_log if e.t > t)

    def assert_zero_within_one_tick(self, detected: str) -> None:
        """The exchange right after the detection (at most one exchange later) told every motor zero."""
        t, count = self.seen[detected]
        first = self.first_exchange_after(detected)
        assert first.kind == "stop" and np.all(first.velocities == 0.0)
        assert first.n <= count + 1
        assert "tripped" in self.seen
        assert not self.backend.enabled and self.backend.tripped
        with pytest.raises(BackendInactive):
            self.backend.write(np.zeros(robot.N_JOINTS))
        # And the motors have it (the emulator may lag behind on a loaded machine: allow it a moment).
        self.eventually(lambda: all(abs(m.command.v) <= ZERO_TOL for m in self.emu.motors if m.mode == "motor"))

    @staticmethod
    def eventually(condition, timeout_s: float = 2.0) -> None:  # type: ignore[no-untyped-def]
        deadline = time.monotonic() + timeout_s
        while not condition():
            assert time.monotonic() < deadline, "condition not met in time"
            time.sleep(0.01)

    def close(self) -> None:
        self.backend.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_dead_motor(rig: Rig) -> None:
    rig.backend.enable()
    rig.walk(20)
    rig.emu.inject(Fault("dead", "middle_right_shoulder"))
    ticks = rig.walk_until_tripped()
    assert ticks <= rig.cfg.watchdog.max_missed_replies + 1
    rig.assert_zero_within_one_tick("motor_fault")
    assert "middle_right_shoulder" in rig.backend.read().faults
    # Re-enabling re-tests every motor: a dead one is refused by name.
    with pytest.raises(BackendError, match="middle_right_shoulder"):
        rig.backend.enable()


@pytest.mark.parametrize("fault", [Fault("drop", "front_left_elbow"), Fault("late", "back_left_base", value=0.03)])
def test_dropped_or_late_replies(rig: Rig, fault: Fault) -> None:
    rig.backend.enable()
    rig.walk(10)
    rig.emu.inject(fault)
    # Ticks 50 ms apart: a reply 30 ms late lands between exchanges, where the next one finds it late.
    rig.walk_until_tripped(pause_s=0.05)
    rig.assert_zero_within_one_tick("motor_fault")
    assert "reply_missed" in rig.backend.events.kinds()
    i = robot.JOINT_NAMES.index(fault.target)
    assert rig.backend.motors.stats.missed[i] >= rig.cfg.watchdog.max_missed_replies
    if fault.kind == "late":
        assert rig.backend.motors.stats.late[i] >= rig.cfg.watchdog.max_missed_replies - 1
    # Once the replies come back, enable starts again.
    rig.emu.clear_faults()
    time.sleep(0.05)
    rig.backend.enable()
    rig.walk(5)
    assert rig.backend.enabled and rig.backend.read().faults == ()


def test_bus_off(rig: Rig) -> None:
    rig.backend.enable()
    rig.walk(10)
    rig.emu.inject(Fault("bus_off", "back"))
    time.sleep(0.01)
    rig.walk_until_tripped()
    back = {j.joint for j in rig.cfg.joints if j.bus == "back"}
    assert set(rig.backend.read().faults) == back
    # Zero goes out at once (it reaches the motors on the other buses) ...
    rig.assert_zero_within_one_tick("bus_off")
    # ... and those on the dead bus stop on their own timeout, the second line.
    rig.eventually(lambda: {rig.emu.motor_modes()[j] for j in back} == {"timeout"},
                   rig.cfg.watchdog.motor_timeout_s + 2.0)


def test_noise_large_enough_to_read_as_overspeed(rig: Rig) -> None:
    rig.backend.enable()
    rig.walk(10)
    rig.emu.inject(Fault("noise", "front_right_base", value=20.0))
    rig.walk_until_tripped()
    rig.assert_zero_within_one_tick("overspeed")


def test_small_noise_is_not_a_fault(rig: Rig) -> None:
    rig.backend.enable()
    rig.emu.inject(Fault("noise", value=0.002))
    rig.emu.inject(Fault("pose_noise", value=0.002))
    rig.walk(40)
    assert rig.backend.enabled and rig.backend.read().faults == ()


def test_tracking_loss_holds_still_until_tracking_returns(rig: Rig) -> None:
    rig.backend.enable()
    rig.walk(10)
    assert rig.backend.read().pose_valid
    rig.emu.inject(Fault("tracking_loss", duration_s=0.25))
    deadline = time.monotonic() + 1.0
    while "tracking_lost" not in rig.seen and time.monotonic() < deadline:
        rig.walk(1)
    # The joints held where they were from the very exchange that followed the loss (a position hold:
    # zero velocity alone would let the body sink); the backend stays enabled (no latch).
    first = rig.first_exchange_after("tracking_lost")
    assert first.kind == "stop" and np.all(first.velocities == 0.0)
    assert rig.backend.enabled and not rig.backend.read().pose_valid
    rig.eventually(lambda: all(abs(m.command.v) <= ZERO_TOL for m in rig.emu.motors))
    deadline = time.monotonic() + 3.0
    while not rig.backend.read().pose_valid and time.monotonic() < deadline:
        rig.walk(1)
    rig.walk(2)
    kinds = rig.backend.events.kinds()
    assert kinds.index("tracking_restored", kinds.index("tracking_lost")) > 0
    assert rig.backend.read().pose_valid and np.any(rig.backend.last_sent != 0.0)


def test_command_watchdog(rig: Rig) -> None:
    rig.backend.enable()
    rig.walk(10)
    time.sleep(0.15)  # the daemon's loop stalls: no fresh command
    first = rig.first_exchange_after("watchdog")
    assert first.kind == "stop" and np.all(first.velocities == 0.0)
    last_write = max(e.t for e in rig.backend.motors.sent_log if e.kind == "command")
    assert first.t - last_write < rig.cfg.watchdog.command_timeout_s + 2.0 / rig.cfg.rate_hz + 0.05
    rig.eventually(lambda: all(abs(m.command.v) <= ZERO_TOL for m in rig.emu.motors))
    assert rig.backend.enabled  # not a latch: the next command takes over
    rig.walk(3)
    assert "watchdog_cleared" in rig.backend.events.kinds()
    assert np.any(rig.backend.last_sent != 0.0)


def test_motor_timeout_is_the_second_line(rig: Rig) -> None:
    rig.backend.enable()
    rig.walk(10)
    with rig.backend._lock:  # the whole process hangs: not even the keeper thread gets to the bus
        time.sleep(rig.cfg.watchdog.motor_timeout_s)
        # Each motor's own timer fires in the emulator's thread, which a loaded machine may run late.
        rig.eventually(lambda: set(rig.emu.motor_modes().values()) == {"timeout"})
    rig.eventually(lambda: "motor_fault" in rig.seen)
    assert any("error code 1" in e.message for e in rig.backend.events.history)
    rig.assert_zero_within_one_tick("motor_fault")


def test_estop_latches_until_reset(rig: Rig) -> None:
    rig.backend.enable()
    rig.walk(10)
    rig.backend.estop("operator pressed stop")
    rig.assert_zero_within_one_tick("estop")
    assert "estop" in rig.backend.read().faults
    with pytest.raises(BackendError, match="reset it first"):
        rig.backend.enable()
    rig.backend.reset_estop()
    rig.backend.enable()
    rig.walk(3)
    assert rig.backend.enabled and rig.backend.read().faults == ()


def test_enable_refused_when_a_joint_reads_out_of_range() -> None:
    emu_cfg = _config()
    joints = list(emu_cfg.joints)
    joints[1] = replace(joints[1], offset_rad=3.0)  # the backend's calibration is off by 3 rad
    rig = Rig(cfg=replace(emu_cfg, joints=tuple(joints)), emu_cfg=emu_cfg)
    try:
        with pytest.raises(BackendError, match="front_left_shoulder"):
            rig.backend.enable()
        assert not rig.backend.enabled
        assert set(rig.emu.motor_modes().values()) == {"rest"}
    finally:
        rig.close()
