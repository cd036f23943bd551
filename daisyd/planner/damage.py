"""Detecting a dead joint from what the control loop sees every tick.

A joint is dead when its motor stops answering or stops acting. :class:`DeadJointDetector` is a tick
listener of a :class:`daisyd.control.ControlLoop` that tells the three apart, on any backend:

* ``fault``: the backend lists the joint in :attr:`daisyd.types.RobotState.faults` (hardware: the
  motor reported an error code or missed ``watchdog.max_missed_replies`` replies in a row; the CAN
  emulator's ``dead`` fault is such a motor). Reported at the first tick that shows it.
* ``limp``: over the last window (one cycle of ticks) the joint was commanded through at least
  ``min_target_motion_rad``, did not follow (its speed missed the commanded speed by at least
  ``limp_follow_fraction`` of the commanded path: sum |qd - cmd| >= that fraction of sum |cmd|), and
  its motor never gave more than ``limp_torque_fraction`` of its peak torque. A limp motor gives only
  its gearbox's back-drive friction (0.4-0.8 N m) and the joint goes where the leg's weight and the
  floor take it: it misses 70-140 % of its commanded path. Torque alone does not tell: a healthy leg
  swinging through the air at the motors' top speed needs little of it, for a whole cycle at times
  (an elbow between a turn and a walk: 201 ticks under 2 N m at 200 Hz), but it follows its command
  to within 13 % (measured on both shipped libraries in the simulator, benchmarks/damage).
* ``locked``: over the window the joint's target moved by at least ``min_target_motion_rad``, it was
  commanded through as much (not held by its backend), and the joint moved by less than
  ``locked_fraction`` of the target's path (a seized joint moves by 0.02 rad when its target
  sweeps 0.75; the healthy joints of the shipped gaits move by 0.4-1.3 times their target's range).

"Moved" is the path length, the sum of the per-tick changes, leaving out the change at the first tick
of a cycle: there the next primitive's target starts from the angles the joints have, not from where
the last one's target was, and that jump (the joint's lag, 0.2-0.3 rad) is no motion asked of it.

The commanded path is what the backend says it sent (:attr:`daisyd.types.RobotState.sent`: after its
speed limits, and zero while it holds the joints because tracking was lost), else the loop's command
of the tick before: what moved the joints up to the tick read.

The window slides by one tick, so a joint that fails at any instant is reported once a whole window
of ticks of motion after the failure is in: within one cycle of walking. Ticks that hold still (a
stand: the same target as the tick before, nothing asked of the motors) are left out and the window
goes on after them. A tick disabled or without a target, a reading with a value that is not finite,
or a gap in the tick count (a stalled loop) starts the window afresh. Without torques (a backend that
measures none) limp is not judged; locked still is. Each joint is reported once (:attr:`events`, and
``on_event`` as it happens).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from daisyd import robot
from daisyd.control import Telemetry

DEAD_CAUSES = ("fault", "limp", "locked")
#: What each tick of the window holds per joint: |change| of its angle and of its target since the tick
#: before, its commanded path |cmd| dt and its miss |qd - cmd| dt, and 1 where its |torque| was strong.
_TERMS = ("dq", "dtarget", "dcmd", "miss", "strong")


@dataclass(frozen=True)
class DamageEvent:
    """Joint ``joint`` found dead (``cause``: fault, limp or locked) at backend time ``t`` (s), tick ``tick``."""

    joint: str
    cause: str
    t: float
    tick: int
    message: str

    def to_json(self) -> dict[str, Any]:
        return {"joint": self.joint, "cause": self.cause, "t": round(self.t, 4), "tick": self.tick,
                "message": self.message}


class DeadJointDetector:
    """See the module docstring. ``window_ticks``: ticks per window (one cycle: ``period_s * rate_hz``)."""

    def __init__(self, window_ticks: int, *, min_target_motion_rad: float = 0.1, limp_torque_fraction: float = 0.1,
                 limp_follow_fraction: float = 0.4, locked_fraction: float = 0.2,
                 on_event: Callable[[DamageEvent], None] | None = None):
        if window_ticks < 2:
            raise ValueError(f"window_ticks must be >= 2, got {window_ticks}")
        if not min_target_motion_rad > 0:
            raise ValueError(f"min_target_motion_rad must be > 0, got {min_target_motion_rad}")
        if not 0 < limp_torque_fraction < 1 or not 0 < locked_fraction < 1:
            raise ValueError("limp_torque_fraction and locked_fraction must be in (0, 1)")
        if not 0 < limp_follow_fraction < 2:
            raise ValueError(f"limp_follow_fraction must be in (0, 2), got {limp_follow_fraction}")
        self.window_ticks = int(window_ticks)
        self.min_target_motion_rad = float(min_target_motion_rad)
        self.limp_torque_nm = limp_torque_fraction * robot.MAX_TORQUE
        self.locked_fraction = float(locked_fraction)
        self.limp_follow_fraction = float(limp_follow_fraction)
        self.on_event = on_event
        self.events: list[DamageEvent] = []
        #: Per tick of the window, the :data:`_TERMS` of each joint.
        self._ring = np.zeros((self.window_ticks, len(_TERMS), robot.N_JOINTS))
        #: Their sums over the window, kept as ticks come and go (summed afresh at every wrap, against drift).
        self._sums = np.zeros((len(_TERMS), robot.N_JOINTS))
        self._filled = 0
        self._next = 0
        #: The last judged tick: angles, target, time, the loop's command and the tick's number.
        self._last: tuple[np.ndarray, np.ndarray, float, np.ndarray, int] | None = None

    @property
    def dead(self) -> dict[str, DamageEvent]:
        """The joints found dead so far, by name."""
        return {e.joint: e for e in self.events}

    def reset_window(self) -> None:
        self._filled = 0
        self._next = 0
        self._last = None
        self._ring[...] = 0
        self._sums[...] = 0

    def __call__(self, telemetry: Telemetry) -> None:
        self.on_tick(telemetry)

    def on_tick(self, telemetry: Telemetry) -> None:
        state = telemetry.state
        for name in state.faults:
            if name in robot.JOINT_NAMES:
                self._report(name, "fault", telemetry, f"motor {name} is faulted (it stopped answering or reported "
                                                       "an error)")
        if not telemetry.enabled or telemetry.target is None:
            self.reset_window()
            return
        q, target = np.asarray(state.q, dtype=float), np.asarray(telemetry.target, dtype=float)
        command = np.asarray(telemetry.command, dtype=float)
        qd = np.asarray(state.qd, dtype=float)
        tau = None if state.tau is None else np.abs(np.asarray(state.tau, dtype=float))
        if not all(np.isfinite(a).all() for a in (q, qd, target, command) + (() if tau is None else (tau,))):
            self.reset_window()  # a reading the detector cannot judge: it starts again after it
            return
        last, self._last = self._last, (q, target, float(state.t), command, int(telemetry.tick))
        if last is None:
            return
        if int(telemetry.tick) != last[4] + 1:
            self.reset_window()  # ticks missed (a stalled or silent loop): the window's time would not hold
            self._last = (q, target, float(state.t), command, int(telemetry.tick))
            return
        if np.array_equal(target, last[1]):
            return  # holding still (a stand): nothing asked of the motors; left out, the window goes on after it
        i = self._next
        dt = max(float(state.t) - last[2], 0.0)
        dq = np.abs(q - last[0])
        dtarget = np.zeros(robot.N_JOINTS) if telemetry.phase == 0.0 else np.abs(target - last[1])
        # What moved the joints up to this tick: what the backend sent after its own limits and holds
        # (a lost tracker's hold, a slower speed limit), else the loop's command of the tick before.
        sent = last[3] if state.sent is None else np.asarray(state.sent, dtype=float)
        if not np.isfinite(sent).all():
            self.reset_window()
            return
        dcmd, miss = np.abs(sent) * dt, np.abs(qd - sent) * dt
        # Without torques limp is not judged (every tick counts as strong); locked still is.
        strong = np.ones(robot.N_JOINTS, dtype=bool) if tau is None else tau >= self.limp_torque_nm
        row = np.stack([dq, dtarget, dcmd, miss, strong])
        self._sums += row - self._ring[i]
        self._ring[i] = row
        self._next = (i + 1) % self.window_ticks
        if self._next == 0:
            self._sums = self._ring.sum(axis=0)
        self._filled = min(self._filled + 1, self.window_ticks)
        if self._filled < self.window_ticks:
            return
        moved, asked, commanded, missed, strong_ticks = self._sums
        moving = asked >= self.min_target_motion_rad
        driven = commanded >= self.min_target_motion_rad
        if not (moving.any() or driven.any()):
            return
        limp = driven & (strong_ticks == 0) & (missed >= self.limp_follow_fraction * commanded)
        locked = moving & driven & (moved < self.locked_fraction * asked)
        for j in np.flatnonzero(limp | locked):
            name = robot.JOINT_NAMES[j]
            if limp[j]:
                self._report(name, "limp", telemetry,
                             f"joint {name} is limp: over the last {self.window_ticks} ticks it was commanded "
                             f"through {commanded[j]:.2f} rad, missed {missed[j]:.2f} rad of it and its "
                             f"motor never gave {self.limp_torque_nm[j]:.1f} N m")
            else:
                self._report(name, "locked", telemetry,
                             f"joint {name} is locked: its target moved {asked[j]:.2f} rad over the last "
                             f"{self.window_ticks} ticks and the joint {moved[j]:.3f} rad")

    def _report(self, name: str, cause: str, telemetry: Telemetry, message: str) -> None:
        if any(e.joint == name for e in self.events):
            return
        event = DamageEvent(name, cause, float(telemetry.state.t), int(telemetry.tick), message)
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)
