"""Stops that fit a legged robot: the stop sequence as a pure state machine, then the body height after a
stop on the emulated Daisy (MIT-mode motors on python-can virtual buses, PyBullet behind them, motors
out of motor mode giving no torque) and on the simulator.

On the emulated robot a motor out of motor mode has only its gearbox's back-drive friction, so a stop
that lets go of the robot shows as a fall: the first test below is the stop the hardware backend made
before (zero velocity, then out of motor mode at once), and the body is on the floor within a second.
"""

from __future__ import annotations

import itertools
import time
import tomllib
from dataclasses import replace

import numpy as np
import pytest

from daisyd import robot, safety
from daisyd.backend import BackendError, BackendInactive
from daisyd.drivers.config import CONFIG_DIR, HardwareConfig, load_config, with_channels
from daisyd.drivers.emulator import EmulatedDaisy
from daisyd.drivers.hardware import HardwareBackend, emulated_backend
from daisyd.drivers.motors import MotorArray
from daisyd.drivers.protocol import MitProtocol, MotorSpec, decode_command, encode_command
from daisyd.sim.backend import SIM_STOP, PyBulletBackend

#: Chassis centre with the belly on the floor (m): half the chassis' 0.1 m height.
ON_THE_FLOOR_M = 0.07


# -- the sequence, pure ------------------------------------------------------------------------------

STILL = np.zeros(robot.N_JOINTS)


def _moving(speed: float = 1.0) -> np.ndarray:
    qd = np.zeros(robot.N_JOINTS)
    qd[4] = speed
    return qd


def test_hold_until_rest_then_held_without_exit() -> None:
    s = safety.StopSettings(rest_s=0.5, max_s=5.0, exit_motor_mode=False)
    seq = safety.StopSequence(s, robot.STAND_POSE, t=10.0)
    assert seq.update(10.0, robot.STAND_POSE, _moving()).phase == "hold"
    step = seq.update(10.4, robot.STAND_POSE, STILL)
    assert step.phase == "hold" and step.kp == s.kp and step.kd == s.kd
    assert np.array_equal(step.q, robot.STAND_POSE)
    assert seq.update(10.8, robot.STAND_POSE, STILL).phase == "hold"  # still for 0.4 s only
    assert seq.update(10.95, robot.STAND_POSE, STILL).phase == "held"
    assert seq.update(100.0, robot.STAND_POSE, STILL).phase == "held"  # for good ...
    seq.release()  # ... until the host goes away
    assert seq.update(100.1, robot.STAND_POSE, STILL).phase == "stand_down"


def test_hold_gives_up_waiting_after_max_s_then_stands_down_and_exits() -> None:
    s = safety.StopSettings(rest_s=0.5, max_s=2.0, stand_down_speed_rad_s=0.2, stand_down_max_s=3.0)
    seq = safety.StopSequence(s, robot.STAND_POSE, t=0.0)
    for t in np.arange(0.0, 2.0, 0.1):
        assert seq.update(float(t), robot.STAND_POSE, _moving()).phase == "hold"  # never rests
    assert seq.update(2.0, robot.STAND_POSE, _moving()).phase == "stand_down"
    for t in np.arange(2.1, 5.0, 0.1):
        assert seq.update(float(t), robot.STAND_POSE, _moving()).phase == "stand_down"
    step = seq.update(5.01, robot.STAND_POSE, _moving())
    assert step.off and step.kp == 0.0 and seq.done


def test_stand_down_yields_towards_the_joint_never_beyond() -> None:
    s = safety.StopSettings(max_s=0.0, stand_down_speed_rad_s=0.2)
    seq = safety.StopSequence(s, robot.STAND_POSE, t=0.0)
    assert seq.update(0.0, robot.STAND_POSE, STILL).phase == "stand_down"
    pushed = robot.STAND_POSE.copy()
    pushed[4] += 0.05  # the weight pushes one shoulder 0.05 rad away from its target
    step = seq.update(0.1, pushed, _moving(0.3))
    assert step.q[4] == pytest.approx(robot.STAND_POSE[4] + 0.02)  # 0.2 rad/s for 0.1 s
    assert np.array_equal(np.delete(step.q, 4), np.delete(robot.STAND_POSE, 4))  # unloaded joints stay
    for k in range(2, 20):
        step = seq.update(0.1 * k, pushed, _moving(0.3))
    assert step.q[4] == pytest.approx(pushed[4])  # caught up, and no further
    far = robot.STAND_POSE.copy()
    far[4] = 5.0
    for k in range(20, 200):
        step = seq.update(0.1 * k, far, _moving(0.3))
    assert step.q[4] == robot.JOINT_UPPER[4]  # never past the joint's range
    outside = robot.STAND_POSE.copy()
    outside[5] = robot.JOINT_UPPER[5] + 0.05  # a joint already past its range when the stop began
    seq = safety.StopSequence(s, outside, t=0.0)
    assert seq.update(0.0, outside, STILL).q[5] == outside[5]  # held there, not pulled back in
    assert seq.update(0.1, outside, STILL).q[5] == outside[5]


def test_exit_at_once_and_bad_settings() -> None:
    seq = safety.StopSequence(safety.StopSettings(max_s=0.0, stand_down_speed_rad_s=0.0), robot.STAND_POSE, 0.0)
    assert seq.update(0.0, robot.STAND_POSE, _moving()).off
    for bad in ({"kp": -1.0}, {"rest_speed_rad_s": 0.0}, {"max_s": float("nan")},
                {"stand_down_speed_rad_s": 0.04, "rest_speed_rad_s": 0.05}):
        with pytest.raises(ValueError):
            safety.StopSettings(**bad)  # type: ignore[arg-type]


def test_config_reads_the_stop_and_checks_it() -> None:
    base = tomllib.loads((CONFIG_DIR / "emulated.toml").read_text())
    cfg = HardwareConfig.from_dict(base)
    assert cfg.stop == safety.StopSettings(kp=200.0, kd=3.0, rest_speed_rad_s=0.05, rest_s=0.5, max_s=5.0,
                                           stand_down_speed_rad_s=0.15, stand_down_max_s=10.0, exit_motor_mode=True)
    assert cfg.models["x8-16"].backdrive_friction_nm == 0.8
    for bad, match in (({"kp": 600.0}, "outside model"), ({"kd": 6.0}, "outside model"),
                       ({"exit_motor_mode": 1}, "true or false"), ({"brake": True}, "unknown key"),
                       ({"rest_speed_rad_s": 0.0}, "rest_speed_rad_s")):
        d = {"hardware": dict(base["hardware"], stop=dict(base["hardware"]["stop"], **bad))}
        with pytest.raises(ValueError, match=match):
            HardwareConfig.from_dict(d)


def test_mit_hold_frame() -> None:
    """The hold is the MIT law with v = 0, t = 0: golden bytes for 1.0 rad, kp 200, kd 3 on the x8-9 ranges."""
    model = load_config(CONFIG_DIR / "emulated.toml").models["x8-9"]
    spec = MotorSpec(7, model.ranges, model.velocity_kd)
    (frame,) = MitProtocol().hold_frames(spec, 1.0, 200.0, 3.0)
    assert frame.arbitration_id == 7
    assert frame.data == encode_command(decode_command(frame.data, model.ranges), model.ranges)
    assert frame.data.hex() == "8a3c7ff6669997ff"  # p 0x8a3c, v 0x7ff, kp 0x666, kd 0x999, t 0x7ff
    cmd = decode_command(frame.data, model.ranges)
    assert cmd.p == pytest.approx(1.0, abs=model.ranges.quantum("p"))
    assert cmd.kp == pytest.approx(200.0, abs=model.ranges.quantum("kp"))
    assert cmd.kd == pytest.approx(3.0, abs=model.ranges.quantum("kd"))
    assert abs(cmd.v) <= model.ranges.quantum("v") and abs(cmd.t) <= model.ranges.quantum("t")


# -- on the emulated Daisy ---------------------------------------------------------------------------

_ids = itertools.count()


def _config(**stop: object) -> HardwareConfig:
    cfg = with_channels(load_config(CONFIG_DIR / "emulated.toml"), f"-stops-{next(_ids)}")
    # 100 Hz and an 8 ms reply deadline: margin for a machine shared with other work.
    return replace(cfg, rate_hz=100.0, watchdog=replace(cfg.watchdog, reply_timeout_s=0.008),
                   stop=replace(cfg.stop, **stop))  # type: ignore[arg-type]


def _stand(backend: HardwareBackend, seconds: float = 1.0) -> None:
    backend.enable()
    for _ in range(int(seconds * backend.rate_hz)):
        backend.write(np.zeros(robot.N_JOINTS))


class Heights:
    """The emulated body's true height (m) against emulated time (s), sampled while ``poll`` reads."""

    def __init__(self, emu: EmulatedDaisy):
        self.emu = emu
        self.samples: list[tuple[float, float]] = []

    def sample(self) -> None:
        self.samples.append((self.emu.t, self.emu.true_pose().z))

    def poll(self, read, seconds: float, emulated: bool = False) -> None:  # type: ignore[no-untyped-def]
        """Read (which exchanges, so emulated time passes) and sample for ``seconds`` of wall time, or
        with ``emulated`` until ``seconds`` of emulated time have passed (a loaded machine runs the
        emulator slower than the wall clock; at most ten times ``seconds`` of wall time)."""
        end, until = time.monotonic() + (10 * seconds if emulated else seconds), self.emu.t + seconds
        while time.monotonic() < end and not (emulated and self.emu.t >= until):
            read()
            self.sample()
            time.sleep(0.005)

    @property
    def last(self) -> float:
        return self.samples[-1][1]

    def fastest_fall(self) -> float:
        """The fastest the body went down between two samples at least 20 ms apart (m/s, > 0 down)."""
        worst, (t0, z0) = 0.0, self.samples[0]
        for t, z in self.samples[1:]:
            if t - t0 >= 0.02:
                worst, t0, z0 = max(worst, (z0 - z) / (t - t0)), t, z
        return worst


def test_leaving_motor_mode_at_once_drops_the_robot() -> None:
    """The stop as it was: zero velocity, then out of motor mode at once. The emulated robot falls."""
    cfg = _config()
    emu = EmulatedDaisy(cfg, tracker_port=None)
    arr = MotorArray(cfg)
    try:
        before = emu.true_pose().z
        arr.enable()
        for _ in range(100):
            arr.command(np.zeros(robot.N_JOINTS))
        standing = emu.true_pose().z
        heights = Heights(emu)
        heights.sample()
        arr.disable()
        t0 = emu.t
        while emu.t - t0 < 1.0:
            arr.query()  # the host keeps reading; the world goes on
            heights.sample()
        assert set(emu.motor_modes().values()) == {"rest"}
    finally:
        arr.close()
        emu.close()
    assert before == pytest.approx(robot.stand_height(), abs=0.005)
    assert standing > 0.18
    assert heights.last < ON_THE_FLOOR_M  # on its belly within one emulated second
    assert heights.fastest_fall() > 1.0


def test_estop_holds_the_robot_up() -> None:
    """A held e-stop (no exit configured): the body a few seconds later is still near its stand height, and
    nothing moves it until the latch is reset and the robot enabled again."""
    backend = emulated_backend(_config(exit_motor_mode=False))
    emu = backend._owned[0]
    assert isinstance(emu, EmulatedDaisy)
    try:
        _stand(backend)
        standing = emu.true_pose().z
        backend.estop("test")
        with pytest.raises(BackendInactive):
            backend.write(np.ones(robot.N_JOINTS))
        heights = Heights(emu)
        t_stop = emu.t
        heights.poll(backend.read, 3.0, emulated=True)
        assert emu.t - t_stop >= 3.0  # the keeper commanded the stop every tick: time passed
        assert backend.stop_phase == "held"
        assert set(emu.motor_modes().values()) == {"motor"}
        assert all(m.command.kp == pytest.approx(backend.config.stop.kp, abs=0.2) for m in emu.motors)
        with pytest.raises(BackendError, match="reset it first"):
            backend.enable()
        kinds = backend.events.kinds()
        assert kinds.index("estop") < kinds.index("stop") and "motors_off" not in kinds
        backend.reset_estop()
        assert backend.stop_phase == "held" and not backend.enabled  # a reset alone moves nothing
        backend.enable()
        assert backend.stop_phase == "" and backend.enabled
        backend.write(np.zeros(robot.N_JOINTS))
    finally:
        backend.close()
    assert heights.last == pytest.approx(standing, abs=0.02)
    assert min(z for _, z in heights.samples) > standing - 0.02


def test_estop_lays_the_robot_down_slowly_then_lets_go() -> None:
    """The robot's stop as configured: hold, the stand-down, the motors off, with the body lowered
    gently onto its belly, and none of it undone by the daemon's disable that follows an e-stop."""
    backend = emulated_backend(_config())
    emu = backend._owned[0]
    assert isinstance(emu, EmulatedDaisy)
    try:
        _stand(backend)
        heights = Heights(emu)
        heights.sample()
        backend.estop("test")
        backend.disable()  # as the daemon's e-stop does: it neither cuts the stop short nor starts another
        deadline = time.monotonic() + backend.config.stop.longest_s + 5.0
        while "motors_off" not in backend.events.kinds() and time.monotonic() < deadline:
            heights.poll(backend.read, 0.1)
        heights.poll(backend.read, 1.0)  # and after the motors are off it stays down
        kinds = backend.events.kinds()
        assert kinds.count("stop") == 1
        assert kinds.index("stop") < kinds.index("stand_down") < kinds.index("motors_off")
        assert set(emu.motor_modes().values()) == {"rest"} and backend.stop_phase == ""
        with pytest.raises(BackendError, match="reset it first"):
            backend.enable()
    finally:
        backend.close()
    assert heights.last < ON_THE_FLOOR_M
    assert heights.fastest_fall() < 0.3  # vs > 1 m/s let go of at once


def test_damping_alone_does_not_carry_the_robot() -> None:
    """Why the stop holds with kp > 0: the Mini Cheetah's damping mode (kp = 0) lands this body within a second."""
    backend = emulated_backend(_config(kp=0.0, exit_motor_mode=False, max_s=1.0))
    emu = backend._owned[0]
    assert isinstance(emu, EmulatedDaisy)
    try:
        _stand(backend)
        heights = Heights(emu)
        heights.sample()
        backend.estop("test")
        t0 = emu.t
        while emu.t - t0 < 1.0:
            heights.poll(backend.read, 0.1)
    finally:
        backend.close()
    assert heights.last < ON_THE_FLOOR_M


# -- on the simulator --------------------------------------------------------------------------------


def _sim(stop: safety.StopSettings | None = None) -> PyBulletBackend:
    sim = PyBulletBackend(rate_hz=200.0, physics_hz=400.0, stop=stop)
    sim.enable()
    for _ in range(100):
        sim.write(np.zeros(robot.N_JOINTS))
    return sim


def test_sim_estop_holds_the_robot_up() -> None:
    sim = _sim(replace(SIM_STOP, rest_s=3.0))  # held and still for 3 s
    try:
        standing = sim.true_pose().z
        t0 = sim.read().t
        sim.estop("test")
        assert sim.read().t - t0 >= 3.0 and sim.motors == "held" and "estop" in sim.read().faults
        assert sim.true_pose().z == pytest.approx(standing, abs=0.02)
        with pytest.raises(BackendInactive):
            sim.write(np.ones(robot.N_JOINTS))
        with pytest.raises(BackendError, match="reset it first"):
            sim.enable()
        sim.reset_estop()
        sim.enable()
        sim.write(np.zeros(robot.N_JOINTS))
        assert sim.true_pose().z == pytest.approx(standing, abs=0.02)
    finally:
        sim.close()


def test_sim_stops_as_the_robot_does() -> None:
    """With the robot's stop the simulated Daisy is laid on its belly, motors off; let go of at once, it falls
    there too, only faster."""
    sim = _sim(load_config(CONFIG_DIR / "daisy.toml").stop)
    try:
        sim.disable()
        assert [phase for phase, _ in sim.last_stop] == ["hold", "stand_down", "off"]
        assert sim.motors == "off" and sim.true_pose().z < ON_THE_FLOOR_M
        gentle = sim.last_stop[-1][1] - sim.last_stop[1][1]
    finally:
        sim.close()
    sim = _sim(safety.StopSettings(max_s=0.0, stand_down_speed_rad_s=0.0))
    try:
        sim.disable()
        assert [phase for phase, _ in sim.last_stop] == ["hold", "off"]
        assert sim.motors == "off" and sim.true_pose().z < ON_THE_FLOOR_M
    finally:
        sim.close()
    assert gentle > 1.5  # seconds to reach the floor and rest there
