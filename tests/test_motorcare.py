"""Motor care: the emulated motors' thermal model (pure, then over the CAN replies of the emulated
Daisy), temperatures in the hardware backend's state, and the monitor that counts each motor's work
and says when a run should rest."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from daisyd import robot
from daisyd.drivers.config import CONFIG_DIR, HardwareConfig, load_config, with_channels
from daisyd.drivers.emulator import EmulatedDaisy, thermal_step
from daisyd.drivers.hardware import emulated_backend
from daisyd.drivers.motors import MotorArray
from daisyd.motorcare import MotorCare, MotorCareSettings
from daisyd.types import Pose, RobotState

_ids = itertools.count()


def config(heating_scale: float = 1.0, time_constant_s: float | None = None, **emulator: object) -> HardwareConfig:
    """The emulated Daisy at 100 Hz with an 8 ms reply deadline (margin for a loaded machine), its motors'
    heating scaled by ``heating_scale`` (and their cooling time constant set) so that seconds do what
    minutes would."""
    base = with_channels(load_config(CONFIG_DIR / "emulated.toml"), f"-care-{next(_ids)}")
    models = {n: replace(m, heating_c_per_nm2_s=m.heating_c_per_nm2_s * heating_scale,
                         cooling_time_constant_s=time_constant_s or m.cooling_time_constant_s)
              for n, m in base.models.items()}
    assert base.emulator is not None
    return replace(base, rate_hz=100.0, models=models, emulator=replace(base.emulator, **emulator),
                   watchdog=replace(base.watchdog, reply_timeout_s=0.008, enable_timeout_s=0.1, command_timeout_s=1.0),
                   stop=replace(base.stop, max_s=0.5, stand_down_max_s=0.5))


# -- the thermal model -------------------------------------------------------------------------------


def test_thermal_step_rises_under_torque_settles_and_cools_at_rest() -> None:
    x8_9 = load_config(CONFIG_DIR / "emulated.toml").models["x8-9"]  # the shipped model of an X8-9
    heating, tc, ambient = np.array([x8_9.heating_c_per_nm2_s]), np.array([x8_9.cooling_time_constant_s]), 25.0

    def after(seconds: float, torque: float, start: float = ambient) -> float:
        return float(thermal_step(np.array([start]), np.array([torque]), seconds, heating, tc, ambient)[0])

    # 9 N m held (its continuous torque): 35 deg C above the room once settled, reached step by step.
    t = np.array([ambient])
    for _ in range(int(600 / 0.005)):
        t = thermal_step(t, np.array([9.0]), 0.005, heating, tc, ambient)
    assert t[0] == pytest.approx(60.0, abs=0.5)
    # The step is the exact solution: one 60 s step equals 12,000 short ones.
    many = np.array([ambient])
    for _ in range(12_000):
        many = thermal_step(many, np.array([15.0]), 0.005, heating, tc, ambient)
    assert after(60.0, 15.0) == pytest.approx(many[0], rel=1e-9)
    # The 70 deg C pause: at 12 N m within 3 minutes, at 20 N m (the peak) within a minute; never at the
    # six-foot stand's 7.5 N m, which settles under the 55 that ends a rest.
    assert after(180.0, 12.0) > 70.0 > after(120.0, 12.0)
    assert after(60.0, 20.0) > 70.0
    assert after(1e6, 7.5) < 50.0
    # At rest it cools towards the room with the time constant: from 70, e^-1 of the way after 120 s.
    assert after(120.0, 0.0, start=70.0) == pytest.approx(ambient + 45.0 / math.e)


def test_the_emulated_motors_heat_under_torque_and_cool_at_rest_in_their_replies() -> None:
    # A 1 s time constant (the shipped model's is 120 s) and 600 times the heating: steady rises 5 times the
    # shipped model's, reached within seconds.
    cfg = config(heating_scale=600.0, time_constant_s=1.0)
    emu = EmulatedDaisy(cfg, tracker_port=None)
    arr = MotorArray(cfg)
    try:
        start = arr.query().temperature
        assert np.all(start == 25.0)  # the room: 8-byte replies carry the temperature
        arr.enable()
        for _ in range(100):  # 1 s standing: every motor carries its share of the robot's weight
            reading = arr.command(np.zeros(robot.N_JOINTS))
        hot = reading.temperature
        loaded = robot.JOINT_NAMES.index("back_right_shoulder")
        assert hot[loaded] > 40.0 and np.all(hot >= 25.0)
        # The reply carries whole degrees of the emulated winding temperature.
        emulated = np.array(list(emu.temperatures().values()))
        assert np.all(np.abs(hot - emulated) <= 1.0)
        arr.exit_motor_mode()  # no current, no losses: only the gearbox's friction holds the legs
        for _ in range(500):  # 5 time constants
            reading = arr.query()
        assert np.all(reading.temperature <= 26.0) and reading.temperature[loaded] < hot[loaded] - 10.0
    finally:
        arr.close()
        emu.close()


def test_temperatures_reach_the_hardware_backends_state() -> None:
    backend = emulated_backend(config(heating_scale=300.0, time_constant_s=2.0))
    try:
        state = backend.read()
        assert state.temperature is not None and state.temperature.shape == (robot.N_JOINTS,)
        assert np.all(state.temperature == 25.0)
        backend.enable()
        for _ in range(150):
            backend.write(np.zeros(robot.N_JOINTS))
        warm = backend.read().temperature
        assert warm is not None and np.nanmax(warm) > 35.0
    finally:
        backend.close()
    # 6-byte replies carry no temperature: NaN, the state's other fields as before.
    backend = emulated_backend(config(reply_length=6))
    try:
        state = backend.read()
        assert state.temperature is not None and np.all(np.isnan(state.temperature))
        assert np.all(np.isfinite(state.q))
    finally:
        backend.close()


# -- the monitor -------------------------------------------------------------------------------------


def _state(t: float, tau: float | None = 2.0, qd: float = 0.5, temp: np.ndarray | None = None) -> RobotState:
    n = robot.N_JOINTS
    return RobotState(t=t, q=np.zeros(n), qd=np.full(n, qd), pose=Pose(0, 0, 0.2), pose_valid=True,
                      tau=None if tau is None else np.full(n, tau), temperature=temp)


def test_monitor_integrates_work_and_heating_and_keeps_peaks() -> None:
    care = MotorCare()
    temps = np.full(robot.N_JOINTS, 30.0)
    temps[4] = 61.0
    for k in range(101):  # 1 s at 100 Hz
        if k == 50:
            temps = temps.copy()
            temps[4] = 48.0
        care.observe(_state(k * 0.01, temp=temps))
    assert care.seconds == pytest.approx(1.0)
    np.testing.assert_allclose(care.work, 2.0 * 0.5 * 1.0)  # |tau qd| dt, J
    np.testing.assert_allclose(care.heat, 4.0 * 1.0)  # tau^2 dt
    assert care.peak[4] == 61.0 and care.temperature[4] == 48.0
    # A gap (the loop stopped) is not integrated; a state without torques adds nothing.
    care.observe(_state(10.0))
    care.observe(_state(10.01, tau=None))
    assert care.seconds == pytest.approx(1.0)
    s = care.summary()
    assert s["joints"][4] == robot.JOINT_NAMES[4] and s["peak_c"][4] == 61.0 and s["work_j"][0] == 1.0
    # A resumed run carries the totals on.
    again = MotorCare()
    again.restore(s)
    assert again.work[0] == pytest.approx(1.0) and again.peak[4] == 61.0 and math.isnan(again.temperature[4])


def test_monitor_pauses_above_the_limit_and_resumes_below_the_lower_one() -> None:
    care = MotorCare(MotorCareSettings(pause_above_c=70.0, resume_below_c=55.0))
    assert care.too_hot() is None and care.cooled()  # nothing reported yet
    temps = np.full(robot.N_JOINTS, np.nan)  # motors that report nothing never pause a run
    temps[7] = 71.0
    care.observe(_state(0.0, temp=temps))
    assert care.too_hot() == (robot.JOINT_NAMES[7], 71.0) and not care.cooled()
    temps[7] = 60.0
    care.observe(_state(0.01, temp=temps))
    assert care.too_hot() is None and not care.cooled()  # between the two: keep resting
    temps[7] = 54.0
    care.observe(_state(0.02, temp=temps))
    assert care.cooled()


def test_motor_care_settings_are_checked_and_read_from_the_hardware_config() -> None:
    with pytest.raises(ValueError, match="below"):
        MotorCareSettings(pause_above_c=50.0, resume_below_c=60.0)
    import tomllib

    table = tomllib.loads((CONFIG_DIR / "emulated.toml").read_text())
    assert HardwareConfig.from_dict(table).motor_care == MotorCareSettings(70.0, 55.0)
    table["hardware"]["motor_care"] = {"pause_above_c": 45.0, "resume_below_c": 40.0}
    assert HardwareConfig.from_dict(table).motor_care == MotorCareSettings(45.0, 40.0)
    table["hardware"]["motor_care"] = {"pause_above_c": 45.0, "resume_below_c": 50.0}
    with pytest.raises(ValueError, match="hardware config: motor_care"):
        HardwareConfig.from_dict(table)
    table["hardware"]["motor_care"] = {"pause_at": 45.0}
    with pytest.raises(ValueError, match="unknown key"):
        HardwareConfig.from_dict(table)


def test_cooling_watch_stalls_only_after_a_whole_window_without_the_drop() -> None:
    """A rest still cooling never stalls; one that settled stalls once its readings cover a whole
    window with less than the drop asked for, whatever their pace."""
    from daisyd.motorcare import CoolingWatch

    cooling, settled = CoolingWatch(10.0, 1.0), CoolingWatch(10.0, 1.0)
    for k in range(200):
        t = 0.1 * k
        cooling.add(t, 70.0 - 0.5 * t)  # 5 deg C per window
        settled.add(t, 56.0 + 0.2 * math.exp(-t))  # within 0.2 of where the stand holds it
        assert not cooling.stalled()
        assert settled.stalled() == (t >= 10.0)
    slow = CoolingWatch(10.0, 1.0)  # one reading a window apart is enough
    slow.add(0.0, 60.0)
    slow.add(10.0, 59.5)
    assert slow.stalled()
    with pytest.raises(ValueError, match="cooling_window_s"):
        MotorCareSettings(cooling_window_s=0.0)
    with pytest.raises(ValueError, match="min_cooling_c"):
        MotorCareSettings(min_cooling_c=math.nan)
