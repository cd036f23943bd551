"""The tracked area the robot may move in, and walking back into it between training episodes.

On the robot, samples are only worth anything where the tracker sees the body (the paper's Vive
base stations cover a few metres), and nothing puts the robot back at the start of an episode but
the robot itself or a person. :class:`Area` is that rectangle (world frame, m): goals must lie in
it, and training ends an episode when the body comes within a margin of its edge.

:class:`Homing` walks the robot back to a start pose between episodes with a conservative reset
gait (the hand-written tripod gaits of :mod:`daisyd.gaits`, slow and symmetric; the learned
primitives are what is being trained and may not walk yet): at each cycle boundary it turns towards
the start point while the bearing is off by more than ``turn_within_rad`` and walks forward
otherwise, until the body is within ``tolerance_m``; then it turns to the start heading. Given the
area, it walks only as far as it must: as soon as the robot, facing the start point, has
``room_m`` ahead inside the area's margin it turns to face it and the episode begins there (an
episode that ended at one edge begins again turned towards the other). It is a
control-loop scheduler like the goal runner: cycles tagged :data:`RESET_TAG`, None once done. A
body lying level below a fall's height (on its belly: a policy that folded its legs) is stood up
first, with a cycle to the stand pose, at most ``max_stand_ups`` times in a row: an episode never
begins lying down. It gives up (``needs_operator``, with the reason) when the body tilts past
``max_tilt_rad``, when it stays down after those stand-ups, when it has not arrived within
``max_cycles``, or when tracking stays lost for ``max_blind_cycles``: then a person must help, and
the caller pauses for them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from daisyd import defaults, gaits, robot
from daisyd.control import CycleRecord, CycleRequest
from daisyd.learning.storage import FALL_HEIGHT_FRACTION
from daisyd.primitives import MirroredPrimitive, Primitive, StandStill, ToPose
from daisyd.types import Pose, RobotState, wrap_angle

#: Tag of the cycles that walk the robot back between episodes.
RESET_TAG = "reset"
#: Reset gait: stride (m) and turn (rad per half cycle) of the hand-written tripods, and their period (s).
RESET_STRIDE_M = 0.16
RESET_TURN_RAD = 0.4
RESET_PERIOD_S = 1.0
#: How long the reset's stand-up takes (s): from lying on the belly to the stand pose.
STAND_UP_PERIOD_S = 2.0
#: Room (m) ahead that lets an episode begin where the robot is, facing the area's centre: 5 cycles
#: of the reset walk's forward or about 4 of a learned one.
ROOM_M = 1.5


@dataclass(frozen=True)
class Area:
    """A rectangle of the world frame (m): where the tracker sees the robot, and goals may lie."""

    x_min: float = -10.0
    x_max: float = 10.0
    y_min: float = -10.0
    y_max: float = 10.0

    def __post_init__(self) -> None:
        for name in ("x_min", "x_max", "y_min", "y_max"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"area.{name} must be finite")
        if self.x_min >= self.x_max or self.y_min >= self.y_max:
            raise ValueError(f"area is empty: x [{self.x_min}, {self.x_max}], y [{self.y_min}, {self.y_max}]")

    @classmethod
    def parse(cls, text: str) -> Area:
        """``"X0,Y0,X1,Y1"`` (two opposite corners, m) -> Area; ValueError on anything else."""
        parts = text.split(",")
        if len(parts) != 4:
            raise ValueError(f"area {text!r} is not of the form X0,Y0,X1,Y1")
        try:
            x0, y0, x1, y1 = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"area {text!r} is not four numbers") from None
        return cls(min(x0, x1), max(x0, x1), min(y0, y1), max(y0, y1))

    def contains(self, x: float, y: float) -> bool:
        return self.x_min <= x <= self.x_max and self.y_min <= y <= self.y_max

    def edge_distance(self, x: float, y: float) -> float:
        """Distance (m) from (x, y) to the nearest edge: negative outside."""
        return float(min(x - self.x_min, self.x_max - x, y - self.y_min, self.y_max - y))

    @property
    def centre(self) -> tuple[float, float]:
        return (0.5 * (self.x_min + self.x_max), 0.5 * (self.y_min + self.y_max))

    def to_json(self) -> dict[str, float]:
        return {"x_min": self.x_min, "x_max": self.x_max, "y_min": self.y_min, "y_max": self.y_max}


def reset_gaits() -> dict[str, Primitive]:
    """The conservative reset gait: forward, turn right and its mirror, and stand."""
    right = gaits.tripod_turn_right(RESET_TURN_RAD)
    return {"forward": gaits.tripod_forward(RESET_STRIDE_M), "turn_right": right,
            "turn_left": MirroredPrimitive(right), "stand": StandStill()}


class Homing:
    """Walks the robot to ``home`` (x, y, yaw) with the reset gait (see the module docstring)."""

    def __init__(self, home: tuple[float, float, float], *, read_state: Callable[[], RobotState | None] | None = None,
                 tolerance_m: float = 0.3, heading_tolerance_rad: float = 0.5, turn_within_rad: float = 0.4,
                 max_cycles: int = 60, max_blind_cycles: int = 5, max_tilt_rad: float = 0.5,
                 period_s: float = RESET_PERIOD_S, area: Area | None = None, margin_m: float = 0.5,
                 room_m: float = ROOM_M, min_height_m: float | None = None, max_stand_ups: int = 2):
        self.home = (float(home[0]), float(home[1]), float(home[2]))
        if not all(math.isfinite(v) for v in self.home):
            raise ValueError(f"home pose must be finite, got {home}")
        #: With an area: the robot is ready as soon as it faces ``home`` with this much room ahead
        #: (m, inside the margin), capped at 90 % of the margin-shrunk area's shorter side.
        self.area = area
        self.margin_m = float(margin_m)
        self.room_m = 0.0
        if area is not None:
            short = min(area.x_max - area.x_min, area.y_max - area.y_min) - 2 * self.margin_m
            self.room_m = max(0.0, min(float(room_m), 0.9 * short))
        self.read_state = read_state
        self.tolerance_m = tolerance_m
        self.heading_tolerance_rad = heading_tolerance_rad
        self.turn_within_rad = turn_within_rad
        self.max_cycles = max_cycles
        self.max_blind_cycles = max_blind_cycles
        self.max_tilt_rad = max_tilt_rad
        self.period_s = period_s
        #: Below this body height (m) the robot is down (a fall's height, as the run's samples count it).
        self.min_height_m = FALL_HEIGHT_FRACTION * robot.stand_height() if min_height_m is None else float(min_height_m)
        self.max_stand_ups = max_stand_ups
        self.stand_ups = 0
        self.gaits = reset_gaits()
        self.gaits["stand_up"] = ToPose(robot.STAND_POSE)
        self.cycles = 0
        self.blind = 0
        self.done = False
        #: Why a person must help ("" while homing works or once it arrived).
        self.needs_operator = ""

    def _request(self, name: str) -> CycleRequest:
        period = STAND_UP_PERIOD_S if name == "stand_up" else self.period_s
        return CycleRequest(f"reset_{name}", self.gaits[name], period, defaults.SAMPLES_PER_CYCLE, tag=RESET_TAG)

    def _give_up(self, reason: str) -> None:
        self.done = True
        self.needs_operator = reason

    def decide(self, state: RobotState | None) -> str | None:
        """The reset gait's next primitive from the tracked ``state``, or None when done (arrived, or
        given up: see ``needs_operator``)."""
        if self.done:
            return None
        if state is None or not (state.pose_valid and state.pose.is_finite()):
            self.blind += 1
            if self.blind > self.max_blind_cycles:
                self._give_up(f"tracking lost for {self.blind} reset cycles")
                return None
            return "stand"
        self.blind = 0
        pose = state.pose
        if pose.tilt > self.max_tilt_rad:
            self._give_up(f"the body tilts {pose.tilt:.2f} rad: it may have fallen")
            return None
        if pose.z < self.min_height_m:
            # Down on its belly, level: stand up before anything else (an episode never begins lying down).
            if self.stand_ups >= self.max_stand_ups:
                self._give_up(f"the body is down at {pose.z:.2f} m and did not stand up in {self.stand_ups} tries")
                return None
            self.stand_ups += 1
            return "stand_up"
        self.stand_ups = 0
        dx, dy = self.home[0] - pose.x, self.home[1] - pose.y
        distance = math.hypot(dx, dy)
        bearing = math.atan2(dy, dx)
        if distance > self.tolerance_m and self.room_m > 0 and self.room_ahead(pose.x, pose.y, bearing) >= self.room_m:
            # Room enough towards the start point: face it and begin there, no walk.
            err = float(wrap_angle(bearing - pose.yaw))
            if abs(err) <= self.heading_tolerance_rad:
                self.done = True
                return None
            if self.cycles >= self.max_cycles:
                self._give_up(f"not turned towards the start within {self.max_cycles} reset cycles")
                return None
            return "turn_left" if err > 0 else "turn_right"
        if distance <= self.tolerance_m:
            err = float(wrap_angle(self.home[2] - pose.yaw))
            if abs(err) <= self.heading_tolerance_rad:
                self.done = True
                return None
        else:
            err = float(wrap_angle(math.atan2(dy, dx) - pose.yaw))
        if self.cycles >= self.max_cycles:
            self._give_up(f"not back at the start within {self.max_cycles} reset cycles ({distance:.2f} m from it)")
            return None
        if abs(err) > (self.turn_within_rad if distance > self.tolerance_m else self.heading_tolerance_rad):
            return "turn_left" if err > 0 else "turn_right"
        return "forward"

    def room_ahead(self, x: float, y: float, heading: float) -> float:
        """Distance (m) from (x, y) along ``heading`` to the area's edge less the margin (0 outside it)."""
        if self.area is None:
            return math.inf
        a, m = self.area, self.margin_m
        lo, hi = (a.x_min + m, a.y_min + m), (a.x_max - m, a.y_max - m)
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]):
            return 0.0
        room = math.inf
        for p, d, low, high in ((x, math.cos(heading), lo[0], hi[0]), (y, math.sin(heading), lo[1], hi[1])):
            if d > 1e-9:
                room = min(room, (high - p) / d)
            elif d < -1e-9:
                room = min(room, (low - p) / d)
        return room

    def __call__(self, last: CycleRecord | None) -> CycleRequest | None:
        """Control-loop scheduler: the next reset cycle, or None when done."""
        if last is not None and last.tag == RESET_TAG:
            self.cycles += 1
        state = last.end if last is not None and last.end is not None else (
            self.read_state() if self.read_state is not None else None)
        name = self.decide(state)
        return None if name is None else self._request(name)


def near_edge(area: Area | None, pose: Pose, margin_m: float) -> bool:
    """True when ``pose`` is within ``margin_m`` of ``area``'s edge, or outside it (False without an area)."""
    return area is not None and area.edge_distance(pose.x, pose.y) < margin_m


def home_pose(area: Area | None) -> tuple[float, float, float]:
    """Where episodes start when nothing teleports the robot: the area's centre, facing +x."""
    x, y = area.centre if area is not None else (0.0, 0.0)
    return (x, y, 0.0)

