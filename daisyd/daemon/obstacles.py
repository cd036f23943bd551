"""The daemon's keep-out zones: what ``/api/obstacles`` adds and removes, and what goals plan around.

Zones live in memory for the daemon's lifetime (the world they describe is the one the robot stands in
now; the simulator's solids are rebuilt with it). On the simulated Daisy each zone is also built as a
solid there (:meth:`daisyd.sim.backend.PyBulletBackend.add_obstacle`), so that walking into one is a
contact; on the hardware the zones only steer the planner. A goal dispatched takes the zones of that
moment: they are not changed while a goal runs (the routes answer 409).
"""

from __future__ import annotations

import threading
from typing import Any

from daisyd.backend import Backend
from daisyd.obstacles import DEFAULT_MARGIN_M, Circle, KeepOut, Polygon, Zone, body_radius


class ObstacleStore:
    """Zones by id (1, 2, ... in the order added), thread-safe; mirrored into a simulated backend."""

    def __init__(self, backend: Backend | None = None, margin_m: float = DEFAULT_MARGIN_M):
        self._lock = threading.Lock()
        self._zones: dict[int, Zone] = {}
        self._next = 1
        self.margin_m = float(margin_m)
        self._sim = _simulated(backend)

    def keep_out(self) -> KeepOut:
        """The zones as the planner takes them (with the body radius plus the margin)."""
        with self._lock:
            return KeepOut(list(self._zones.values()), self.margin_m)

    def add(self, zone: Zone) -> int:
        with self._lock:
            zid = self._next
            self._next += 1
            self._zones[zid] = zone
            if self._sim is not None:
                self._sim.add_obstacle(zone)
            return zid

    def remove(self, zid: int) -> bool:
        """Take zone ``zid`` out; False when there is none of that id."""
        with self._lock:
            zone = self._zones.pop(zid, None)
            if zone is None:
                return False
            if self._sim is not None:
                self._sim.remove_obstacle(zone)
            return True

    def clear(self) -> int:
        """Take every zone out; how many there were."""
        with self._lock:
            n = len(self._zones)
            self._zones.clear()
            if self._sim is not None:
                self._sim.clear_obstacles()
            return n

    def items(self) -> list[tuple[int, Zone]]:
        with self._lock:
            return list(self._zones.items())

    def to_json(self) -> list[dict[str, Any]]:
        return [{"id": zid, **zone.to_json()} for zid, zone in self.items()]

    def clearance_m(self) -> float:
        return body_radius() + self.margin_m


def zones_from_json(items: list[dict[str, Any]]) -> list[Zone]:
    """Zones back from :meth:`ObstacleStore.to_json` (a goal run's params)."""
    out: list[Zone] = []
    for item in items:
        if item["kind"] == "circle":
            out.append(Circle(float(item["x"]), float(item["y"]), float(item["radius"])))
        else:
            out.append(Polygon(tuple((float(x), float(y)) for x, y in item["vertices"])))
    return out


def _simulated(backend: Backend | None) -> Any:
    """The in-process simulated backend, if that is what the daemon drives (else None)."""
    if backend is None:
        return None
    from daisyd.sim.backend import PyBulletBackend

    return backend if isinstance(backend, PyBulletBackend) else None
