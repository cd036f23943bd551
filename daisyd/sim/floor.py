"""The simulated floor: zones of their own friction and a uniform slope.

A :class:`FrictionZone` is an axis-aligned rectangle of the floor (world frame, m) with its own
friction coefficient between foot and floor; where zones overlap the one given last holds, and
outside every zone the backend's ``friction`` does. :class:`Floor` is what the simulator is given;
it is pure (no PyBullet), so that commands and the planner's experiments can describe a floor
without starting a simulator.

The slope is a floor inclined by ``slope_deg`` rising towards +x (negative: falling towards +x). The
simulator keeps the floor as the plane z = 0 and leans gravity by the angle instead, which is the same
physics with the tracker's frame lying in the floor: x and y are measured along it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

#: The steepest slope the simulator accepts (deg): a gentle floor, not a climb.
MAX_SLOPE_DEG = 15.0


@dataclass(frozen=True)
class FrictionZone:
    """Floor with friction coefficient ``mu`` over x0 <= x <= x1, y0 <= y <= y1 (m, world frame)."""

    x0: float
    y0: float
    x1: float
    y1: float
    mu: float

    def __post_init__(self) -> None:
        values = (self.x0, self.y0, self.x1, self.y1, self.mu)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"friction zone values must be finite, got {values}")
        if self.x1 <= self.x0 or self.y1 <= self.y0:
            raise ValueError(f"friction zone needs x0 < x1 and y0 < y1, got ({self.x0}, {self.y0}, {self.x1}, {self.y1})")
        if self.mu <= 0:
            raise ValueError(f"friction zone coefficient must be > 0, got {self.mu}")

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1

    def to_text(self) -> str:
        return f"{self.x0:g},{self.y0:g},{self.x1:g},{self.y1:g},{self.mu:g}"


def parse_friction_zone(text: str) -> FrictionZone:
    """``"x0,y0,x1,y1,MU"`` -> :class:`FrictionZone`. Raises ValueError on anything else."""
    parts = text.split(",")
    if len(parts) != 5:
        raise ValueError(f"friction zone {text!r} is not of the form x0,y0,x1,y1,MU")
    try:
        x0, y0, x1, y1, mu = (float(v) for v in parts)
    except ValueError:
        raise ValueError(f"friction zone {text!r} is not five numbers") from None
    return FrictionZone(x0, y0, x1, y1, mu)


@dataclass(frozen=True)
class Floor:
    """Friction zones over the base friction, and the slope (deg, rising towards +x)."""

    zones: tuple[FrictionZone, ...] = ()
    slope_deg: float = 0.0

    def __post_init__(self) -> None:
        if not math.isfinite(self.slope_deg) or abs(self.slope_deg) > MAX_SLOPE_DEG:
            raise ValueError(f"slope must be finite and within +-{MAX_SLOPE_DEG:g} deg, got {self.slope_deg}")

    @classmethod
    def of(cls, zones: Sequence[FrictionZone] = (), slope_deg: float = 0.0) -> Floor:
        return cls(tuple(zones), float(slope_deg))

    @property
    def flat_and_even(self) -> bool:
        return not self.zones and self.slope_deg == 0.0

    def friction_at(self, x: float, y: float, base: float) -> float:
        """The foot-floor friction coefficient at (x, y) (m): the last zone holding it, else ``base``."""
        for zone in reversed(self.zones):
            if zone.contains(x, y):
                return zone.mu
        return base

    def gravity(self, g: float = 9.81) -> tuple[float, float, float]:
        """Gravity (m/s^2) in the floor's frame: leaning towards -x on a floor rising towards +x."""
        a = math.radians(self.slope_deg)
        return (-g * math.sin(a), 0.0, -g * math.cos(a))

    def describe(self) -> str:
        parts = [f"friction {z.mu:g} over x [{z.x0:g}, {z.x1:g}], y [{z.y0:g}, {z.y1:g}]" for z in self.zones]
        if self.slope_deg:
            parts.append(f"slope {self.slope_deg:g} deg rising towards +x")
        return "; ".join(parts) or "flat, even floor"
