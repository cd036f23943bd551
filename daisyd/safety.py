"""Pure safety functions: every joint command passes through these before it reaches a motor.

The paper's command law turns desired joint angles into desired joint velocities:
``qd_des = kp (q_des - q) - kd qd + qd_ff``. The clamps keep the targets inside the joint range and
the velocities inside the motors' speed limits, and never drive a joint further past a limit.

Stops: :class:`StopSequence` is how every backend stops the robot (hold the joints, stand down by
yielding, then let go), a state machine told the time and the joint readings, so that the hardware
backend and the simulator run the same one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from daisyd import robot
from daisyd.defaults import HARDWARE_RATE_HZ

#: The hardware safety layer's overspeed trip by default (:class:`daisyd.drivers.config.LimitSettings`):
#: a joint measured faster than ``OVERSPEED_FACTOR`` times its rating for ``PERSIST_TICKS`` readings in a
#: row stops the robot. One reading is not enough: a foot striking the ground back-drives a joint for a
#: moment. At the hardware's rate that is ``OVERSPEED_PERSIST_S`` seconds.
OVERSPEED_FACTOR = 2.0
PERSIST_TICKS = 3
OVERSPEED_PERSIST_S = PERSIST_TICKS / HARDWARE_RATE_HZ


class OverspeedWatch:
    """What the hardware's overspeed trip sees of joint speeds read at ``rate_hz``: per joint, the speed
    over its rating that it held through the last ``persist_s`` seconds of readings (the least of them),
    ``held`` (18,); a joint whose held ratio passes :data:`OVERSPEED_FACTOR` would have tripped. The
    ``scale`` of each reading (:func:`daisyd.robot.speed_scale`) leaves joints out (a joint known dead).
    ``latest`` (18,): the last reading's ratios (NaN readings as 0), whose largest is that tick's
    :func:`daisyd.robot.speed_ratio`."""

    def __init__(self, rate_hz: float, persist_s: float = OVERSPEED_PERSIST_S):
        if not (math.isfinite(rate_hz) and rate_hz > 0 and math.isfinite(persist_s) and persist_s >= 0):
            raise ValueError(f"an overspeed watch needs a rate > 0 and a duration >= 0, got {rate_hz}, {persist_s}")
        #: Readings a held speed spans (at least one).
        self.readings = max(1, math.ceil(persist_s * rate_hz - 1e-9))
        self._window = np.zeros((self.readings, robot.N_JOINTS))
        self._seen = 0
        self.held = np.zeros(robot.N_JOINTS)
        self.latest = np.zeros(robot.N_JOINTS)

    def update(self, qd: np.ndarray, scale: np.ndarray) -> float:
        """Take one reading of joint speeds ``qd`` (rad/s, (18,); NaN: 0); the fastest held ratio now."""
        ratios = np.nan_to_num(np.abs(np.asarray(qd, float)) * scale, nan=0.0, posinf=np.inf)
        self.latest = ratios
        self._window[self._seen % self.readings] = ratios
        self._seen += 1
        if self._seen < self.readings:
            return 0.0
        np.min(self._window, axis=0, out=self.held)
        return float(self.held.max())

    def reset(self) -> None:
        """Forget the readings (after a stop: the next held speed starts from new ones)."""
        self._window[:] = 0.0
        self._seen = 0
        self.held[:] = 0.0
        self.latest = np.zeros(robot.N_JOINTS)


@dataclass(frozen=True)
class Gains:
    """Hand-tuned gains of the command law: kp (1/s) and kd (dimensionless)."""

    kp: float = 20.0
    kd: float = 0.1

    def __post_init__(self) -> None:
        if not (np.isfinite(self.kp) and np.isfinite(self.kd)) or self.kp < 0 or self.kd < 0:
            raise ValueError(f"gains must be finite and non-negative, got kp={self.kp}, kd={self.kd}")


def clamp_positions(q_des: np.ndarray, lower: np.ndarray = robot.JOINT_LOWER,
                    upper: np.ndarray = robot.JOINT_UPPER) -> np.ndarray:
    """Clip desired joint angles (rad), shape (..., 18), into the joint range."""
    # minimum/maximum rather than np.clip: same result, a fraction of the overhead at 240 Hz.
    return np.minimum(np.maximum(q_des, lower), upper)


def clamp_velocities(qd: np.ndarray, max_speed: np.ndarray = robot.MAX_SPEED) -> np.ndarray:
    """Clip joint velocities (rad/s), shape (..., 18), to the motors' speed limits."""
    return np.minimum(np.maximum(qd, -max_speed), max_speed)


def stop_at_limits(qd: np.ndarray, q: np.ndarray, lower: np.ndarray = robot.JOINT_LOWER,
                   upper: np.ndarray = robot.JOINT_UPPER) -> np.ndarray:
    """Zero any velocity that would take a joint at or beyond a limit further out."""
    out = np.where(q >= upper, np.minimum(qd, 0.0), qd)
    return np.where(q <= lower, np.maximum(out, 0.0), out)


def sanitize(qd: np.ndarray) -> np.ndarray:
    """Replace any non-finite velocity with zero: a NaN must never reach a motor."""
    return np.where(np.isfinite(qd), qd, 0.0)


def command_law(q_des: np.ndarray, q: np.ndarray, qd: np.ndarray, qd_ff: np.ndarray | None = None,
                gains: Gains = Gains()) -> np.ndarray:
    """Desired joint velocities (rad/s) for desired angles ``q_des`` (rad), safety clamps applied.

    All arrays are (18,). Non-finite inputs give zero velocity on the joints they touch. Equal to
    ``stop_at_limits(clamp_velocities(sanitize(raw)), q)``, folded into one velocity window per joint
    because it runs every tick.
    """
    raw = gains.kp * (clamp_positions(q_des) - q) - gains.kd * qd
    if qd_ff is not None:
        raw += qd_ff
    high = np.where(q >= robot.JOINT_UPPER, 0.0, robot.MAX_SPEED)
    low = np.where(q <= robot.JOINT_LOWER, 0.0, _NEG_MAX_SPEED)
    return np.minimum(np.maximum(sanitize(raw), low), high)


_NEG_MAX_SPEED = -robot.MAX_SPEED


# -- stops -------------------------------------------------------------------------------------------

#: Phases of a stop, in order: the hold, the stand-down (the hold yields), and the end: ``held`` (the
#: hold kept for good) or ``off`` (the motors left motor mode: zero torque).
STOP_PHASES = ("hold", "stand_down", "held", "off")


@dataclass(frozen=True)
class StopSettings:
    """How a stop lays the robot down. Every stop (e-stop, trip, disable) is the same sequence.

    ``kp`` (N m / rad) and ``kd`` (N m s / rad): each motor holds the joint angle it had when the
    stop began, ``tau = kp (q_target - q) - kd qd``; ``kp = 0`` is damping alone (the Mini Cheetah's
    damping mode). The hold lasts until the robot rests (every joint slower than
    ``rest_speed_rad_s`` for ``rest_s``) or ``max_s`` has passed. Then, with ``exit_motor_mode``,
    the stand-down: each target follows its joint at at most ``stand_down_speed_rad_s``, so a joint
    gives way where the robot's weight pushes it, that slowly, and an unloaded one stays (the motors
    only yield, they never drive a joint), until the robot rests again, on its belly, or
    ``stand_down_max_s`` has passed; then the motors leave motor mode. ``stand_down_speed_rad_s = 0``
    leaves motor mode straight after the hold (a robot on its belly or on a stand). Without
    ``exit_motor_mode`` the hold is kept until the robot is enabled again. ``max_s = 0`` with no
    stand-down leaves motor mode at once.
    """

    kp: float = 200.0
    kd: float = 3.0
    rest_speed_rad_s: float = 0.05
    rest_s: float = 0.5
    max_s: float = 5.0
    stand_down_speed_rad_s: float = 0.15
    stand_down_max_s: float = 10.0
    exit_motor_mode: bool = True

    def __post_init__(self) -> None:
        for name in ("kp", "kd", "rest_s", "max_s", "stand_down_speed_rad_s", "stand_down_max_s"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"stop {name} must be finite and >= 0, got {v}")
        if not (np.isfinite(self.rest_speed_rad_s) and self.rest_speed_rad_s > 0):
            raise ValueError(f"stop rest_speed_rad_s must be finite and > 0, got {self.rest_speed_rad_s}")
        if 0 < self.stand_down_speed_rad_s <= self.rest_speed_rad_s:
            # A joint giving way slower than the rest threshold would read as resting: the stand-down would end at once.
            raise ValueError(f"stop stand_down_speed_rad_s ({self.stand_down_speed_rad_s}) must be above "
                             f"rest_speed_rad_s ({self.rest_speed_rad_s})")

    @property
    def longest_s(self) -> float:
        """The longest a stop that ends in ``off`` can take (s)."""
        return self.max_s + (self.stand_down_max_s if self.stand_down_speed_rad_s > 0 else 0.0)


@dataclass(frozen=True)
class StopStep:
    """What the motors do on one tick of a stop: the ``phase`` (:data:`STOP_PHASES`), the target angles
    ``q`` (rad, (18,); NaN where a joint was never read) and the hold's gains ``kp`` (N m / rad) and ``kd``
    (N m s / rad). In phase ``off`` the motors leave motor mode."""

    phase: str
    q: np.ndarray
    kp: float
    kd: float

    @property
    def off(self) -> bool:
        return self.phase == "off"


class StopSequence:
    """One stop as a state machine: each tick, :meth:`update` takes the time (s, any monotonic clock) and the
    measured joint angles (rad) and speeds (rad/s), each (18,), and says what the motors are to do.
    ``q_hold``: the joint angles (rad, (18,)) measured when the stop began, which the hold keeps."""

    def __init__(self, settings: StopSettings, q_hold: np.ndarray, t: float):
        self.settings = settings
        self.q_target = np.array(q_hold, dtype=float)  # where the joints are, in range or not: a stop moves nothing
        self.t0 = t
        self.phase = "hold"
        self._t = t
        self._phase_t = t
        self._rest_since: float | None = None
        self._release = settings.exit_motor_mode

    @property
    def done(self) -> bool:
        """The motors are out of motor mode."""
        return self.phase == "off"

    def release(self) -> None:
        """Go on to the stand-down and the exit from motor mode even where ``exit_motor_mode`` is false (the
        host is going away: motors left in motor mode would stop on their own timeout, with zero torque)."""
        self._release = True

    def _go(self, phase: str, t: float) -> None:
        self.phase, self._phase_t, self._rest_since = phase, t, None

    def update(self, t: float, q: np.ndarray, qd: np.ndarray, valid: np.ndarray | None = None) -> StopStep:
        """Advance to time ``t`` with joint angles ``q`` and speeds ``qd``; ``valid`` masks the joints whose
        reading is current (a faulted motor's is not). Returns this tick's :class:`StopStep`."""
        s = self.settings
        q = np.asarray(q, dtype=float)
        speed = np.abs(np.asarray(qd, dtype=float))
        known = np.isfinite(speed) & np.isfinite(q)
        if valid is not None:
            known &= np.asarray(valid, bool)
        if np.all(speed[known] < s.rest_speed_rad_s):
            if self._rest_since is None:
                self._rest_since = t
        else:
            self._rest_since = None
        rested = self._rest_since is not None and t - self._rest_since >= s.rest_s
        elapsed = t - self._phase_t
        dt, self._t = max(t - self._t, 0.0), t
        if self.phase in ("hold", "held"):
            ready = self.phase == "held" or rested or elapsed >= s.max_s
            if self._release and ready:
                self._go("stand_down" if s.stand_down_speed_rad_s > 0 else "off", t)
            elif self.phase == "hold" and ready:
                self._go("held", t)
        elif self.phase == "stand_down":
            if rested or elapsed >= s.stand_down_max_s:
                self._go("off", t)
            else:
                # Yield: each target moves towards where its joint is pushed, never further, and not out of the
                # joint's range (a target already outside it stays where it is).
                step = np.clip(q - self.q_target, -s.stand_down_speed_rad_s * dt, s.stand_down_speed_rad_s * dt)
                moved = np.clip(self.q_target + step, np.minimum(robot.JOINT_LOWER, self.q_target),
                                np.maximum(robot.JOINT_UPPER, self.q_target))
                self.q_target = np.where(known, moved, self.q_target)
        return self.step()

    def step(self) -> StopStep:
        """What the motors do in the current phase."""
        s = self.settings
        if self.phase == "off":
            return StopStep("off", self.q_target.copy(), 0.0, 0.0)
        return StopStep(self.phase, self.q_target.copy(), s.kp, s.kd)
