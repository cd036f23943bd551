"""The motor array on real python-can virtual buses, against the emulated motors (no physics)."""

from __future__ import annotations

import itertools
import time
from dataclasses import replace

import can
import numpy as np
import pytest

from daisyd import robot
from daisyd.drivers.config import CONFIG_DIR, HardwareConfig, load_config, with_channels
from daisyd.drivers.emulator import EmulatedDaisy, Fault
from daisyd.drivers.motors import CAN_ERR_BUSOFF, MotorArray, MotorError
from daisyd.drivers.protocol import EXIT_MOTOR_MODE, MitCommand, decode_command

_ids = itertools.count()


def config(**watchdog: float) -> HardwareConfig:
    base = with_channels(load_config(CONFIG_DIR / "emulated.toml"), f"-motors-{next(_ids)}")
    # 100 Hz and an 8 ms reply deadline: margin for a machine shared with other work.
    wd = replace(base.watchdog, reply_timeout_s=0.008, max_missed_replies=3, enable_timeout_s=0.1)
    return replace(base, rate_hz=100.0, watchdog=replace(wd, **watchdog))


@pytest.fixture
def rig():
    cfg = config()
    emu = EmulatedDaisy(cfg, physics=False, tracker_port=None)
    arr = MotorArray(cfg)
    yield cfg, emu, arr
    arr.close()
    emu.close()


# -- configuration ---------------------------------------------------------------------------------


def test_example_configs_load() -> None:
    for name in ("daisy", "emulated", "emulated-multicast"):
        cfg = load_config(CONFIG_DIR / f"{name}.toml")
        assert [j.joint for j in cfg.joints] == list(robot.JOINT_NAMES)
        assert len(cfg.buses) == 3
    assert load_config(CONFIG_DIR / "daisy.toml").buses[0].interface == "socketcan"


def _table() -> dict:
    import tomllib

    return tomllib.loads((CONFIG_DIR / "emulated.toml").read_text())


@pytest.mark.parametrize("edit, message", [
    (lambda h: h["joints"].pop("front_left_base"), "missing"),
    (lambda h: h["joints"]["front_left_base"].update(bus="nowhere"), "not a configured bus"),
    (lambda h: h["joints"]["front_left_base"].update(id=2), "used twice"),
    (lambda h: h["joints"]["front_left_base"].update(model="x9"), "not a configured model"),
    (lambda h: h["joints"]["front_left_base"].update(sign=2), "sign"),
    (lambda h: h["models"]["x8-9"].update(v_min=20.0), "min < max"),
    (lambda h: h["watchdog"].update(reply_timeout_s=0.01), "shorter than one tick"),
    (lambda h: h["tracker"].update(kind="gps"), "tracker.kind"),
    (lambda h: h.update(protocol="canopen"), "unknown protocol"),
    (lambda h: (h.update(protocol="cansimple"), h["joints"]["back_right_elbow"].update(id=99)), "node id"),
    (lambda h: h.update(colour="red"), "unknown key"),
    (lambda h: h["limits"].update(velocity_scale=float("nan")), "finite"),
])
def test_bad_configs_are_refused_with_the_key_named(edit, message: str) -> None:
    table = _table()
    edit(table["hardware"])
    with pytest.raises(ValueError, match=message):
        HardwareConfig.from_dict(table)


def test_missing_config_file() -> None:
    with pytest.raises(FileNotFoundError):
        load_config("/nonexistent/daisy.toml")


# -- exchanges -------------------------------------------------------------------------------------


def test_enable_then_velocity_commands_reach_the_motors(rig) -> None:
    cfg, emu, arr = rig
    reading = arr.enable()
    assert arr.enabled and reading.fresh.all() and not reading.faulted
    assert set(emu.motor_modes().values()) == {"motor"}
    np.testing.assert_allclose(reading.q, robot.STAND_POSE, atol=1e-3)
    qd = np.linspace(-1.0, 1.0, robot.N_JOINTS)
    for _ in range(10):
        reading = arr.command(qd)
    assert reading.fresh.all()
    # The motors follow exactly in the kinematic world, one tick per exchange; the reply lags a tick.
    # (On a loaded machine a reply can miss its deadline and shift the emulator's batches by a tick.)
    np.testing.assert_allclose(reading.qd, qd, atol=2 * 20.0 / 4095)
    ticks = (reading.q - robot.STAND_POSE) / (qd / cfg.rate_hz)
    assert np.all(np.abs(ticks - 9) <= 1.2), ticks
    for m in emu.motors:
        assert m.command.v == pytest.approx(qd[m.index], abs=20.0 / 4095)
        assert m.command.kp == 0.0 and m.command.kd == pytest.approx(cfg.model_of(m.joint).velocity_kd, abs=0.01)
    assert arr.stats.exchanges >= 10


def test_sign_and_offset_map_joint_to_motor() -> None:
    cfg = config()
    joints = list(cfg.joints)
    joints[4] = replace(joints[4], sign=-1.0, offset_rad=0.25)
    cfg = replace(cfg, joints=tuple(joints))
    with EmulatedDaisy(cfg, physics=False, tracker_port=None) as emu:
        arr = MotorArray(cfg)
        try:
            arr.enable()
            reading = arr.command(np.full(robot.N_JOINTS, 0.5))
            assert emu.motors[4].command.v == pytest.approx(-0.5, abs=0.01)  # motor side
            assert reading.q[4] == pytest.approx(robot.STAND_POSE[4], abs=1e-3)  # joint side round trip
        finally:
            arr.close()


def test_nan_and_wrong_shape_never_reach_the_bus(rig) -> None:
    _, emu, arr = rig
    arr.enable()
    before = emu.frames_received
    with pytest.raises(ValueError):
        arr.command(np.full(robot.N_JOINTS, np.nan))
    with pytest.raises(ValueError):
        arr.command(np.zeros(17))
    assert emu.frames_received == before


def test_command_refused_before_enable() -> None:
    # A reply deadline that a loaded machine meets: what is tested is the refusal, not the timing.
    cfg = config(reply_timeout_s=0.2)
    with EmulatedDaisy(cfg, physics=False, tracker_port=None):
        arr = MotorArray(cfg)
        try:
            with pytest.raises(MotorError, match="not enabled"):
                arr.command(np.zeros(robot.N_JOINTS))
            reading = arr.query()  # reading is always allowed
            assert reading.fresh.all()
        finally:
            arr.close()


def test_enable_sequencing_stops_at_a_dead_motor_and_backs_out() -> None:
    cfg = config(enable_timeout_s=0.02)
    with EmulatedDaisy(cfg, physics=False, tracker_port=None, faults=(Fault("dead", "middle_left_base"),)) as emu:
        arr = MotorArray(cfg)
        try:
            with pytest.raises(MotorError, match="middle_left_base"):
                arr.enable()
            assert not arr.enabled
            # Motors are enabled in joint order: those before the dead one were disabled again, those after never
            # entered motor mode.
            assert set(emu.motor_modes().values()) == {"rest"}
        finally:
            arr.close()


def test_missing_replies_are_counted_then_the_motor_faulted(rig) -> None:
    _, emu, arr = rig
    arr.enable()
    emu.inject(Fault("drop", "back_right_elbow"))
    new: list[str] = []
    for k in range(5):
        reading = arr.command(np.zeros(robot.N_JOINTS))
        new += reading.new_faults
        if k < 2:
            assert not reading.faulted
    assert new == ["back_right_elbow"] and reading.faulted == ("back_right_elbow",)
    i = robot.JOINT_NAMES.index("back_right_elbow")
    assert arr.stats.missed[i] == 5
    assert not reading.fresh[i]
    kinds = arr.events.kinds()
    assert kinds.count("reply_missed") == 1 and kinds.count("motor_fault") == 1
    # A faulted motor is sent zero whatever it is asked.
    arr.command(np.ones(robot.N_JOINTS))
    assert emu.motors[i].command.v == pytest.approx(0.0, abs=20.0 / 4095)
    # Enable clears the fault once the motor answers again.
    emu.clear_faults()
    assert arr.enable().faulted == ()


def test_late_replies_are_counted_as_late(rig) -> None:
    _, emu, arr = rig
    arr.enable()
    emu.inject(Fault("late", "front_right_shoulder", value=0.015))
    for _ in range(2):
        arr.command(np.zeros(robot.N_JOINTS))
        time.sleep(0.06)  # the late reply lands between exchanges, where the next one finds it
    arr.command(np.zeros(robot.N_JOINTS))
    i = robot.JOINT_NAMES.index("front_right_shoulder")
    assert arr.stats.missed[i] == 3 and arr.stats.late[i] >= 2
    assert arr.faulted == ("front_right_shoulder",)


def test_motor_error_code_faults_at_once(rig) -> None:
    cfg, emu, arr = rig
    arr.enable()
    emu.motors[2].mode = "timeout"  # the motor's own watchdog latched: it reports error code 1
    reading = arr.command(np.zeros(robot.N_JOINTS))
    assert reading.new_faults == ("front_left_elbow",)
    assert any("error code 1" in e.message for e in arr.events.history)


def test_bus_off_faults_every_motor_on_that_bus(rig) -> None:
    cfg, emu, arr = rig
    arr.enable()
    emu.inject(Fault("bus_off", "middle"))
    deadline = time.monotonic() + 2.0
    while not emu._bus_off_sent and time.monotonic() < deadline:  # its interface reports bus-off within 1 ms
        time.sleep(0.005)
    reading = arr.command(np.zeros(robot.N_JOINTS))
    middle = {j.joint for j in cfg.joints if j.bus == "middle"}
    assert set(reading.faulted) == middle and len(middle) == 6
    assert arr.off_buses == {"middle"} and arr.stats.bus_off["middle"] == 1
    assert "bus_off" in arr.events.kinds()
    # The other buses go on; an off bus is not written to.
    assert not reading.fresh[[j.bus == "middle" for j in cfg.joints]].any()
    emu.clear_faults()
    assert arr.enable().faulted == ()  # enable re-opens the bus


def test_bus_off_error_frame_from_the_interface(rig) -> None:
    """An error frame with the bus-off class bit, as SocketCAN delivers it, whoever sends it."""
    cfg, emu, arr = rig
    arr.enable()
    other = can.Bus(interface="virtual", channel=cfg.bus("back").channel, receive_own_messages=False)
    try:
        other.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))
        reading = arr.command(np.zeros(robot.N_JOINTS))
    finally:
        other.shutdown()
    assert set(reading.faulted) == {j.joint for j in cfg.joints if j.bus == "back"}


def test_disable_sends_zero_velocity_then_exit(rig) -> None:
    cfg, _, arr = rig
    arr.enable()
    arr.command(np.ones(robot.N_JOINTS))
    spy = can.Bus(interface="virtual", channel=cfg.bus("front").channel, receive_own_messages=False)
    try:
        arr.disable()
        frames = []
        while (m := spy.recv(0.0)) is not None:
            if m.arbitration_id != cfg.reply_id:
                frames.append(bytes(m.data))
    finally:
        spy.shutdown()
    n = sum(1 for j in cfg.joints if j.bus == "front")
    assert len(frames) == 2 * n
    assert all(abs(decode_command(f, cfg.models["x8-9"].ranges).v) < 0.01 for f in frames[:n])
    assert frames[n:] == [EXIT_MOTOR_MODE] * n
    assert not arr.enabled
    assert MitCommand().kp == 0.0


def test_exchange_rate_on_the_virtual_bus(rig) -> None:
    """A floor, not the benchmark: one exchange must fit well inside a 200 Hz tick on this machine."""
    _, _, arr = rig
    arr.enable()
    n = 200
    start = time.perf_counter()
    for _ in range(n):
        arr.command(np.zeros(robot.N_JOINTS))
    rate = n / (time.perf_counter() - start)
    assert rate > 50, rate


def test_other_error_frames_are_counted_and_reported_once(rig) -> None:
    cfg, _, arr = rig
    arr.enable()
    other = can.Bus(interface="virtual", channel=cfg.bus("front").channel, receive_own_messages=False)
    try:
        for _ in range(3):
            other.send(can.Message(arbitration_id=0x04, is_error_frame=True, data=bytes(8)))  # controller problem
        reading = arr.command(np.zeros(robot.N_JOINTS))
    finally:
        other.shutdown()
    assert arr.stats.bus_errors["front"] == 3 and arr.events.kinds().count("bus_error") == 1
    assert reading.faulted == () and not arr.off_buses


# -- the same array on another protocol ------------------------------------------------------------


class FakeODrives:
    """ODrives on one virtual bus, as far as CANSimple velocity control goes: the axis state, the
    input velocity, and the encoder estimates answered to a remote request (position integrates the
    velocity by the time between requests)."""

    def __init__(self, channel: str, nodes: list[int], dead: tuple[int, ...] = ()):
        import struct
        import threading

        self.struct = struct
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.state = dict.fromkeys(nodes, 1)
        self.vel = dict.fromkeys(nodes, 0.0)
        self.pos = dict.fromkeys(nodes, 0.1)
        self.dead = set(dead)
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while self.running:
            m = self.bus.recv(0.05)
            if m is None:
                continue
            node, cmd = m.arbitration_id >> 5, m.arbitration_id & 0x1F
            if node not in self.state or node in self.dead:
                continue
            if cmd == 0x007:
                self.state[node] = self.struct.unpack("<I", bytes(m.data))[0]
            elif cmd == 0x00D:
                self.vel[node] = self.struct.unpack("<ff", bytes(m.data))[0] if self.state[node] == 8 else 0.0
            elif cmd == 0x009 and m.is_remote_frame:
                self.pos[node] += self.vel[node] * 0.01
                data = self.struct.pack("<ff", self.pos[node], self.vel[node])
                self.bus.send(can.Message(arbitration_id=m.arbitration_id, data=data, is_extended_id=False))

    def close(self) -> None:
        self.running = False
        self.thread.join(1.0)
        self.bus.shutdown()


def _cansimple_config() -> HardwareConfig:
    base = config()
    one = replace(base.buses[0], name="odrive", channel=f"odrive-{next(_ids)}")
    joints = tuple(replace(j, bus="odrive", motor_id=i + 1) for i, j in enumerate(base.joints))
    return replace(base, protocol="cansimple", buses=(one,), joints=joints)


def test_cansimple_array_without_touching_the_loop() -> None:
    cfg = _cansimple_config()
    odrives = FakeODrives(cfg.buses[0].channel, [j.motor_id for j in cfg.joints])
    arr = MotorArray(cfg)
    try:
        reading = arr.enable()
        assert set(odrives.state.values()) == {8} and reading.fresh.all()
        assert reading.q == pytest.approx(np.full(robot.N_JOINTS, 0.1 * 2 * np.pi), abs=1e-6)
        qd = np.linspace(-1.0, 1.0, robot.N_JOINTS)
        for _ in range(5):
            reading = arr.command(qd)
        np.testing.assert_allclose(reading.qd, qd, atol=1e-6)  # floats on the wire: no quantisation
        assert np.all(np.isnan(reading.tau))  # CANSimple's estimates carry no torque
        arr.disable()
        assert set(odrives.state.values()) == {1}
    finally:
        arr.close()
        odrives.close()


def test_cansimple_dead_node_is_faulted_by_the_same_rules() -> None:
    cfg = _cansimple_config()
    odrives = FakeODrives(cfg.buses[0].channel, [j.motor_id for j in cfg.joints])
    arr = MotorArray(cfg)
    try:
        arr.enable()
        odrives.dead.add(5)
        faults: list[str] = []
        for _ in range(4):
            faults += arr.command(np.zeros(robot.N_JOINTS)).new_faults
        assert faults == [robot.JOINT_NAMES[4]]
    finally:
        arr.close()
        odrives.close()
