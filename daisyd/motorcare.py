"""Motor care: per-motor temperature and work over a run, and when a run should rest its motors.

:class:`MotorCare` is fed one :class:`~daisyd.types.RobotState` per control tick and keeps, per motor
(:data:`daisyd.robot.JOINT_NAMES` order):

* the latest and the peak temperature (deg C; NaN where the motor does not report one);
* the mechanical work, ``integral |tau qd| dt`` (J): how hard the run worked the joint;
* ``integral tau^2 dt`` (N^2 m^2 s): the heating proxy, the winding's I^2 R losses being proportional
  to it (torque is proportional to current) whether the joint moves or holds.

:class:`MotorCareSettings` is when to rest: a run pauses once a motor is above ``pause_above_c`` and
goes on once every motor is below ``resume_below_c`` (the gap keeps it from toggling on one degree).
The monitor only counts and compares; what pausing means is the caller's (the daemon's training
run stands the robot still between cycles, see :mod:`daisyd.daemon.jobs`).

Threads: :meth:`MotorCare.observe` runs on the control loop's thread and never blocks; it replaces
its arrays rather than writing into them, so a reader on another thread sees one tick or the next,
never a torn array.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from daisyd import robot
from daisyd.types import RobotState

#: A gap between two readings longer than this (s) is not integrated (the loop stalled or was stopped).
MAX_GAP_S = 0.5


@dataclass(frozen=True)
class MotorCareSettings:
    """When a run rests its motors (deg C, the motors' own reports).

    The defaults are for X8-class actuators (HEBI X8-9 / X8-16, and CAN motors of their size): their
    windings are rated well above 100 deg C, but what the motor reports is a sensor next to the winding
    that lags it, the firmware's own thermal limiting cuts torque near its limit (on a standing robot
    that means sagging, not a clean stop), and the magnets and grease age faster the hotter they run.
    70 deg C leaves that margin; resuming at 55 gives a 15 deg C rest, about two minutes of cooling
    on the emulated motors (:mod:`daisyd.drivers.emulator`), so a pause is rare and not short. A rest
    is spent standing, so ``resume_below_c`` must lie above what the stand's own load settles a motor
    at (on the emulated Daisy 50 deg C or below): else the run waits until someone stops it.
    """

    pause_above_c: float = 70.0
    resume_below_c: float = 55.0
    #: A rest longer than this (s) asks the operator instead of waiting on: a motor the stand itself
    #: keeps warm, or one that no longer cools, needs a person (15 minutes: several times the two
    #: minutes an emulated X8 takes from 70 to 55).
    max_rest_s: float = 900.0
    #: A rest whose hottest motor fell less than ``min_cooling_c`` over the last ``cooling_window_s``
    #: asks the operator at once: the stand's own load holds it there, and waiting out ``max_rest_s``
    #: would not cool it. An emulated X8 cooling from 70 towards a stand at 50 still falls 3.7 deg C
    #: in the two minutes before it reaches 55; one settling above 55 falls less than 1 within about
    #: five minutes of rest.
    cooling_window_s: float = 120.0
    min_cooling_c: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.pause_above_c) and math.isfinite(self.resume_below_c)):
            raise ValueError("motor_care: pause_above_c and resume_below_c must be finite")
        for name in ("max_rest_s", "cooling_window_s", "min_cooling_c"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"motor_care: {name} must be > 0, got {value}")
        if not self.resume_below_c < self.pause_above_c:
            raise ValueError(f"motor_care: resume_below_c ({self.resume_below_c}) must be below pause_above_c "
                             f"({self.pause_above_c})")


class CoolingWatch:
    """Whether a rest still cools its motors: the hottest temperature over the last ``window_s``
    (readings at any pace, the clock the caller's)."""

    def __init__(self, window_s: float, min_drop_c: float):
        self.window_s, self.min_drop_c = window_s, min_drop_c
        #: Readings from the latest one a whole window old (or the first) on.
        self._readings: deque[tuple[float, float]] = deque()

    def add(self, t: float, hottest_c: float) -> None:
        self._readings.append((t, hottest_c))
        while len(self._readings) > 1 and t - self._readings[1][0] >= self.window_s:
            self._readings.popleft()

    def stalled(self) -> bool:
        """Readings cover a whole window and the hottest motor fell less than ``min_drop_c`` over it
        (from the window's warmest reading to the latest)."""
        if not self._readings or self._readings[-1][0] - self._readings[0][0] < self.window_s:
            return False
        return max(c for _, c in self._readings) - self._readings[-1][1] < self.min_drop_c


class MotorCare:
    """Per-motor temperature and work of one run (see the module docstring)."""

    def __init__(self, settings: MotorCareSettings | None = None):
        self.settings = settings or MotorCareSettings()
        n = robot.N_JOINTS
        #: Latest and peak temperature per motor (deg C, NaN: not reported).
        self.temperature = np.full(n, np.nan)
        self.peak = np.full(n, np.nan)
        #: integral |tau qd| dt (J) and integral tau^2 dt (N^2 m^2 s) per motor.
        self.work = np.zeros(n)
        self.heat = np.zeros(n)
        #: Seconds integrated (ticks with torque readings).
        self.seconds = 0.0
        self._last_t: float | None = None

    def observe(self, state: RobotState) -> None:
        """One tick's reading. Without ``tau`` only temperatures are kept; without ``temperature``
        only work."""
        t = float(state.t)
        last, self._last_t = self._last_t, t
        if state.tau is not None and last is not None and 0.0 < t - last <= MAX_GAP_S:
            dt = t - last
            tau = np.where(np.isfinite(state.tau), state.tau, 0.0)
            qd = np.where(np.isfinite(state.qd), state.qd, 0.0)
            self.work = self.work + np.abs(tau * qd) * dt
            self.heat = self.heat + tau * tau * dt
            self.seconds += dt
        if state.temperature is not None:
            temp = np.asarray(state.temperature, dtype=float)
            self.temperature = temp.copy()
            self.peak = np.fmax(self.peak, temp)

    def hottest(self) -> tuple[str, float] | None:
        """The hottest motor that reports a temperature, and its temperature (deg C); None if none does."""
        temp = self.temperature
        if not np.any(np.isfinite(temp)):
            return None
        i = int(np.nanargmax(temp))
        return robot.JOINT_NAMES[i], float(temp[i])

    def too_hot(self) -> tuple[str, float] | None:
        """The hottest motor if it is above ``pause_above_c`` (the run should rest), else None."""
        h = self.hottest()
        return h if h is not None and h[1] > self.settings.pause_above_c else None

    def cooled(self) -> bool:
        """Every motor that reports a temperature is below ``resume_below_c``."""
        h = self.hottest()
        return h is None or h[1] < self.settings.resume_below_c

    def summary(self) -> dict[str, Any]:
        """JSON: the limits, and per motor (lists in joint order) the latest and peak temperature (deg C,
        None where not reported), the work (J) and the heating integral (N^2 m^2 s)."""
        def temps(a: np.ndarray) -> list[float | None]:
            return [round(float(v), 1) if np.isfinite(v) else None for v in a]

        return {"pause_above_c": self.settings.pause_above_c, "resume_below_c": self.settings.resume_below_c,
                "joints": list(robot.JOINT_NAMES), "temperature_c": temps(self.temperature),
                "peak_c": temps(self.peak), "work_j": [round(float(v), 2) for v in self.work],
                "heat_nm2s": [round(float(v), 1) for v in self.heat], "seconds": round(self.seconds, 1)}

    def restore(self, summary: Mapping[str, Any]) -> None:
        """Carry on the totals of an earlier :meth:`summary` (a resumed run): work, heating, peaks."""
        if list(summary.get("joints", ())) != list(robot.JOINT_NAMES):
            return
        self.work = self.work + np.asarray(summary.get("work_j", np.zeros(robot.N_JOINTS)), dtype=float)
        self.heat = self.heat + np.asarray(summary.get("heat_nm2s", np.zeros(robot.N_JOINTS)), dtype=float)
        peak = np.array([np.nan if v is None else float(v) for v in summary.get("peak_c", [None] * robot.N_JOINTS)])
        self.peak = np.fmax(self.peak, peak)
        self.seconds += float(summary.get("seconds", 0.0))
