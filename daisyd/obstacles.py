"""Keep-out zones in the world frame, and the planner's view of them.

A zone is a :class:`Circle` or a simple :class:`Polygon` (convex or not, not self-intersecting), in
metres in the world (tracker) frame. The robot is a circle of radius :func:`body_radius` (its stand
footprint: the feet's reach from the body centre) plus a margin (:data:`DEFAULT_MARGIN_M`, for the legs'
swing past the stand footprint while walking, the tracker's noise and a cycle's model error): a body
centre closer to a zone than that ``clearance`` is a pose the planner never plans.

:class:`KeepOut` answers what the planner asks: whether the straight segments between consecutive
predicted poses come within the clearance of a zone (the poses are the segments' ends, so they are
checked with them), and the cost-to-go around the zones. The Euclidean distance to a goal behind an
obstacle has its minimum at the obstacle's face: a planner that scores it pushes into the face and
stays there. :meth:`KeepOut.cost_to_go` is instead the length of the shortest path to the goal that keeps
the clearance, computed once per goal on a grid (Dijkstra-like relaxation over 16 neighbours, so that
paths in open space are within 3 % of straight) and read at any point as the best neighbouring cell's
value plus the straight distance to it. Without zones it is the Euclidean distance exactly. A metre walked
within :data:`BAND_M` of the clearance's edge costs up to twice as much, so that the paths it leads along pass
the zones with room to spare instead of grazing the clearance, where a cycle's model error takes the body in.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from daisyd import robot

#: Default margin (m) added to the body radius: the forward gait's feet reach 0.1 m past the stand
#: footprint at the ends of their swing, and the tracker and the coarse model are off by a few cm a cycle.
DEFAULT_MARGIN_M = 0.15
#: How much closer to a zone (m) than it starts a plan from within the clearance may take the body.
RECOVER_SLACK_M = 0.05
#: Cell size (m) of the cost-to-go grid.
GRID_M = 0.1
#: Free space (m) the grid keeps around the start, the goal and the zones.
GRID_PAD_M = 3.0
#: Width (m) of the band beyond the clearance where the cost-to-go charges more per metre, and how much more
#: at the clearance's edge (falling linearly to nothing at the band's far side).
BAND_M = 0.4
BAND_WEIGHT = 1.0
#: The largest grid side (cells): a field over an area this wide at :data:`GRID_M` still takes tens of ms.
MAX_GRID_CELLS = 600


def body_radius() -> float:
    """Radius (m) of the circle that holds the standing robot seen from above: the farthest foot's
    reach from the body centre in the stand pose, plus the foot's own radius (0.74 m for the Daisy)."""
    q = robot.STAND_POSE
    reach = 0.0
    for i, mount in enumerate(robot.MOUNTS):
        leg = q[3 * i:3 * i + 3]
        out = float(robot.foot_position_leg_frame(leg)[0])
        angle = mount.angle + float(leg[0])
        foot = mount.position[:2] + out * np.array([math.cos(angle), math.sin(angle)])
        reach = max(reach, float(np.hypot(*foot)))
    return reach + robot.FOOT_RADIUS


def _finite(label: str, *values: float) -> None:
    for v in values:
        if not (isinstance(v, int | float) and math.isfinite(v)):
            raise ValueError(f"{label} must be finite numbers, got {v!r}")


@dataclass(frozen=True)
class Circle:
    """A round keep-out zone: centre (x, y) and radius (m), world frame."""

    x: float
    y: float
    radius: float

    def __post_init__(self) -> None:
        _finite("a circle's centre and radius", self.x, self.y, self.radius)
        if self.radius <= 0:
            raise ValueError(f"a circle's radius must be > 0 m, got {self.radius}")

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) from ``points`` (N, 2) to the zone (0 inside), (N,)."""
        d = np.hypot(points[:, 0] - self.x, points[:, 1] - self.y) - self.radius
        return np.maximum(d, 0.0)

    def segment_distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Distance (m) from the segments ``a`` -> ``b`` (N, 2 each) to the zone (0 where one enters it), (N,)."""
        return np.maximum(_point_segment_distance(np.array([self.x, self.y]), a, b) - self.radius, 0.0)

    def bounds(self) -> tuple[float, float, float, float]:
        return self.x - self.radius, self.y - self.radius, self.x + self.radius, self.y + self.radius

    def to_json(self) -> dict[str, object]:
        return {"kind": "circle", "x": self.x, "y": self.y, "radius": self.radius}


@dataclass(frozen=True)
class Polygon:
    """A polygonal keep-out zone: at least 3 vertices (x, y) (m, world frame), in order (either way
    round), the last joined to the first; simple (no edge crosses another), convex or not."""

    vertices: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        verts = tuple((float(x), float(y)) for x, y in self.vertices)
        object.__setattr__(self, "vertices", verts)
        if len(verts) < 3:
            raise ValueError(f"a polygon needs at least 3 vertices, got {len(verts)}")
        for vertex in verts:
            _finite("a polygon's vertices", *vertex)
        v = np.asarray(verts)
        area = 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
        if abs(area) < 1e-6:
            raise ValueError("a polygon must enclose an area (its vertices are on one line or repeated)")
        n = len(verts)
        for i in range(n):
            for j in range(i + 1, n):
                if j == i + 1 or (i == 0 and j == n - 1):
                    continue  # neighbours share a vertex
                if _segments_cross(v[i], v[(i + 1) % n], v[j], v[(j + 1) % n]):
                    raise ValueError(f"a polygon must be simple: edges {i} and {j} cross")

    @property
    def _edges(self) -> tuple[np.ndarray, np.ndarray]:
        v = np.asarray(self.vertices)
        return v, np.roll(v, -1, axis=0)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether ``points`` (N, 2) are inside (even-odd rule), (N,) bool."""
        a, b = self._edges
        px, py = points[:, 0:1], points[:, 1:2]
        crosses = ((a[:, 1] > py) != (b[:, 1] > py))
        # Where the edge crosses the point's row, (py - ay) / (by - ay) is in [0, 1]: divided there only, an
        # edge a hair from level (a fuzzed vertex 1e-320 m off) gives no overflow and no infinity.
        rise = np.broadcast_to(b[:, 1] - a[:, 1], crosses.shape)
        t = np.divide(py - a[:, 1], rise, out=np.zeros(crosses.shape), where=crosses)
        x_at = a[:, 0] + t * (b[:, 0] - a[:, 0])
        return np.asarray((crosses & (px < x_at)).sum(axis=1) % 2 == 1)

    def distance(self, points: np.ndarray) -> np.ndarray:
        a, b = self._edges
        d = np.min(np.stack([_point_segment_distance(points, a[i], b[i]) for i in range(len(a))]), axis=0)
        return np.where(self.contains(points), 0.0, d)

    def segment_distance(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        a, b = self._edges
        n = len(p)
        d = np.minimum(self.distance(p), self.distance(q))
        crossing = np.zeros(n, dtype=bool)
        for i in range(len(a)):
            ai, bi = np.broadcast_to(a[i], (n, 2)), np.broadcast_to(b[i], (n, 2))
            crossing |= _segments_cross_many(p, q, ai, bi)
            # Between two segments that do not cross, the closest points include an end of one of them.
            d = np.minimum(d, np.minimum(_point_segment_distance(a[i], p, q), _point_segment_distance(b[i], p, q)))
        return np.where(crossing, 0.0, d)

    def bounds(self) -> tuple[float, float, float, float]:
        v = np.asarray(self.vertices)
        return float(v[:, 0].min()), float(v[:, 1].min()), float(v[:, 0].max()), float(v[:, 1].max())

    def triangles(self) -> list[tuple[int, int, int]]:
        """The polygon cut into triangles (ear clipping), as vertex indices, for building its solid."""
        v = np.asarray(self.vertices)
        order = list(range(len(v)))
        if _signed_area(v) < 0:
            order.reverse()
        out: list[tuple[int, int, int]] = []
        while len(order) > 3:
            for k in range(len(order)):
                i, j, m = order[k - 1], order[k], order[(k + 1) % len(order)]
                if _cross(v[j] - v[i], v[m] - v[j]) <= 1e-12:
                    continue  # a reflex (or flat) corner is no ear
                others = [o for o in order if o not in (i, j, m)]
                if others and np.any(_in_triangle(v[others], v[i], v[j], v[m])):
                    continue
                out.append((i, j, m))
                order.pop(k)
                break
            else:  # only flat corners left (collinear vertices): drop one
                order.pop(0)
        out.append((order[0], order[1], order[2]))
        return out

    def to_json(self) -> dict[str, object]:
        return {"kind": "polygon", "vertices": [list(p) for p in self.vertices]}


Zone = Circle | Polygon


def _cross(u: np.ndarray, w: np.ndarray) -> float:
    return float(u[0] * w[1] - u[1] * w[0])


def _signed_area(v: np.ndarray) -> float:
    return 0.5 * float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))


def _in_triangle(pts: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    def side(p: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return (w[0] - u[0]) * (p[:, 1] - u[1]) - (w[1] - u[1]) * (p[:, 0] - u[0])
    s1, s2, s3 = side(pts, a, b), side(pts, b, c), side(pts, c, a)
    return np.asarray((s1 >= 0) & (s2 >= 0) & (s3 >= 0))


def _point_segment_distance(point: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from ``point`` ((2,) or (N, 2)) to the segments ``a`` -> ``b`` ((2,) or (N, 2)), broadcast."""
    ab = b - a
    ap = point - a
    length2 = np.sum(ab * ab, axis=-1)
    t = np.clip(np.sum(ap * ab, axis=-1) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    closest = a + t[..., None] * ab
    diff = point - closest
    return np.asarray(np.hypot(diff[..., 0], diff[..., 1]))


def _segments_cross_many(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether segments p -> q and a -> b (N, 2 each) properly cross or touch, (N,)."""
    def orient(u: np.ndarray, w: np.ndarray, z: np.ndarray) -> np.ndarray:
        return (w[:, 0] - u[:, 0]) * (z[:, 1] - u[:, 1]) - (w[:, 1] - u[:, 1]) * (z[:, 0] - u[:, 0])
    d1, d2 = orient(a, b, p), orient(a, b, q)
    d3, d4 = orient(p, q, a), orient(p, q, b)
    return np.asarray((d1 * d2 <= 0) & (d3 * d4 <= 0) & ~((d1 == 0) & (d2 == 0)))


def _segments_cross(p: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray) -> bool:
    return bool(_segments_cross_many(p[None], q[None], a[None], b[None])[0])


#: The 16 grid moves of the cost-to-go field: the 8 neighbours and the 8 knight's moves.
_MOVES = [(di, dj) for di in range(-2, 3) for dj in range(-2, 3)
          if (di, dj) != (0, 0) and math.gcd(abs(di), abs(dj)) == 1]


class KeepOut:
    """Zones and the clearance (m) the body centre keeps from them; what the planner checks and scores.

    ``clearance`` defaults to :func:`body_radius` plus ``margin_m`` (:data:`DEFAULT_MARGIN_M`).
    ``detour``: False scores the straight distance to the goal, the zones only refusing plans (the
    baseline ``benchmarks/obstacles/goals.py --straight`` measures: it stops at the first obstacle's face)."""

    def __init__(self, zones: Sequence[Zone], margin_m: float = DEFAULT_MARGIN_M, clearance_m: float | None = None,
                 detour: bool = True):
        if not math.isfinite(margin_m) or margin_m < 0:
            raise ValueError(f"the obstacle margin must be finite and >= 0 m, got {margin_m}")
        self.zones: tuple[Zone, ...] = tuple(zones)
        self.margin_m = float(margin_m)
        self.clearance_m = body_radius() + self.margin_m if clearance_m is None else float(clearance_m)
        if not math.isfinite(self.clearance_m) or self.clearance_m < 0:
            raise ValueError(f"the clearance must be finite and >= 0 m, got {self.clearance_m}")
        self.detour = detour
        self._fields: dict[tuple[float, float], _Field] = {}
        self._lock = threading.Lock()

    def __bool__(self) -> bool:
        return bool(self.zones)

    # -- checks ---------------------------------------------------------------------------------------
    def distances(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) from ``points`` (N, 2) to each zone, (N, Z)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        if not self.zones:
            return np.full((len(pts), 0), np.inf)
        return np.stack([z.distance(pts) for z in self.zones], axis=1)

    def segment_distances(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Distance (m) from the segments ``a`` -> ``b`` (N, 2 each) to each zone, (N, Z)."""
        if not self.zones:
            return np.full((len(a), 0), np.inf)
        return np.stack([z.segment_distance(a, b) for z in self.zones], axis=1)

    def blocked(self, point: Sequence[float]) -> list[int]:
        """Indexes of the zones ``point`` (x, y) is within the clearance of (where the body would enter one)."""
        d = self.distances(np.asarray(point, dtype=float).reshape(1, 2))[0]
        return [int(i) for i in np.flatnonzero(d < self.clearance_m)]

    def allowed_clearance(self, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per zone (Z,), the clearance a plan from ``start`` (x, y, ...) must keep along its steps and at
        the poses they end at: :attr:`clearance_m` for both, or, where the start is already closer than
        that (a coarse model's error, a zone added beside the robot), the start's distance at the poses
        (no plan ends a step deeper than it starts, so standing cannot creep in) and the start's distance
        less :data:`RECOVER_SLACK_M` along the steps (so that a body a little inside may still walk along
        the zone's edge; the cost-to-go grows inwards, so plans lead out)."""
        d = self.distances(np.asarray(start[:2], dtype=float).reshape(1, 2))[0]
        return np.minimum(self.clearance_m, d - RECOVER_SLACK_M), np.minimum(self.clearance_m, d - 1e-9)

    def segments_clear(self, a: np.ndarray, b: np.ndarray,
                       clearance: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Whether each step ``a`` -> ``b`` (N, 2 each) keeps ``clearance`` (Z,) from every zone along
        it and the second (Z,) at ``b`` (default: :attr:`clearance_m` for both; see
        :meth:`allowed_clearance`), (N,)."""
        if not self.zones:
            return np.ones(len(a), dtype=bool)
        along, at = clearance if clearance is not None else (np.full(len(self.zones), self.clearance_m),) * 2
        return np.asarray(np.all(self.segment_distances(a, b) >= along[None, :], axis=1)
                          & np.all(self.distances(b) >= at[None, :], axis=1))

    def path_clear(self, poses: np.ndarray, clearance: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Whether each path of poses (B, T, >= 2) keeps the clearance along every step, (B,)."""
        poses = np.asarray(poses, dtype=float)
        ok = np.ones(len(poses), dtype=bool)
        for k in range(poses.shape[1] - 1):
            ok &= self.segments_clear(poses[:, k, :2], poses[:, k + 1, :2], clearance)
        return ok

    # -- cost-to-go -------------------------------------------------------------------------------------
    def check_goal(self, goal: Sequence[float] | np.ndarray, start: Sequence[float] | np.ndarray | None = None) -> None:
        """Raise ValueError for a goal the body cannot stand at (within the clearance of a zone) or, given
        ``start``, cannot reach from there without entering one."""
        gx, gy = float(goal[0]), float(goal[1])
        hit = self.blocked((gx, gy))
        if hit:
            zone = self.zones[hit[0]]
            raise ValueError(f"goal ({gx:g}, {gy:g}) is inside a keep-out zone ({_describe(zone)}) "
                             f"inflated by the body's clearance of {self.clearance_m:.2f} m")
        if start is not None and not math.isfinite(float(self.cost_to_go(np.asarray([start[:2]]), (gx, gy))[0])):
            raise ValueError(f"goal ({gx:g}, {gy:g}) cannot be reached from ({start[0]:g}, {start[1]:g}) without "
                             f"entering a keep-out zone (clearance {self.clearance_m:.2f} m)")

    def cost_to_go(self, points: np.ndarray, goal: Sequence[float] | np.ndarray) -> np.ndarray:
        """Length (m) of the shortest path from each of ``points`` (N, 2) to ``goal`` that keeps the
        clearance (Euclidean without zones), (N,); inf where none exists."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        g = (float(goal[0]), float(goal[1]))
        if not self.zones or not self.detour:
            return np.asarray(np.hypot(pts[:, 0] - g[0], pts[:, 1] - g[1]))
        return self._field(g, pts).at(pts)

    def _field(self, goal: tuple[float, float], points: np.ndarray) -> _Field:
        with self._lock:
            found = self._fields.get(goal)
            if found is None or not found.covers(points):
                lo = np.min(points, axis=0) if found is None else np.minimum(np.min(points, axis=0), found.lo)
                hi = np.max(points, axis=0) if found is None else np.maximum(np.max(points, axis=0), found.hi)
                found = _Field(self, goal, lo, hi)
                self._fields[goal] = found
            return found


def _describe(zone: Zone) -> str:
    if isinstance(zone, Circle):
        return f"circle at ({zone.x:g}, {zone.y:g}), radius {zone.radius:g} m"
    return f"polygon of {len(zone.vertices)} vertices"


class _Field:
    """The cost-to-go to one goal on a grid covering the goal, the zones and the points it was asked
    for, padded by :data:`GRID_PAD_M`."""

    def __init__(self, keep: KeepOut, goal: tuple[float, float], lo: np.ndarray, hi: np.ndarray):
        boxes = np.array([z.bounds() for z in keep.zones])
        lo = np.minimum(np.minimum(lo, goal), boxes[:, :2].min(axis=0)) - GRID_PAD_M - keep.clearance_m
        hi = np.maximum(np.maximum(hi, goal), boxes[:, 2:].max(axis=0)) + GRID_PAD_M + keep.clearance_m
        size = np.ceil((hi - lo) / GRID_M).astype(int) + 1
        if np.any(size > MAX_GRID_CELLS):
            raise ValueError(f"the start, goal and zones span {hi - lo} m, more than the {MAX_GRID_CELLS * GRID_M:g} m "
                             "the planner's obstacle field covers")
        self.lo, self.hi = lo, lo + (size - 1) * GRID_M
        self.goal = np.asarray(goal)
        xs = lo[0] + GRID_M * np.arange(size[0])
        ys = lo[1] + GRID_M * np.arange(size[1])
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        cells = np.stack([gx.ravel(), gy.ravel()], axis=1)
        # Cells a half cell inside the clearance are free: a pose the exact check allows has free cells by it.
        gap = (np.min(keep.distances(cells), axis=1) - keep.clearance_m).reshape(size)
        free = gap >= -0.75 * GRID_M
        # A metre in the band beyond the clearance costs up to 1 + BAND_WEIGHT metres, so that the paths
        # pass zones with room to spare rather than on the clearance's edge, where any error of the coarse
        # model takes the body within it.
        weight = 1.0 + BAND_WEIGHT * np.clip(1.0 - gap / BAND_M, 0.0, 1.0)
        value = np.full(size, np.inf)
        # Seed the cells around the goal with their straight distance (the goal keeps the clearance).
        i0, j0 = np.floor((self.goal - lo) / GRID_M).astype(int)
        for di in (0, 1):
            for dj in (0, 1):
                i, j = i0 + di, j0 + dj
                if 0 <= i < size[0] and 0 <= j < size[1]:
                    value[i, j] = math.hypot(xs[i] - goal[0], ys[j] - goal[1])
        value[~free] = np.inf
        # A move between cells is allowed when both are free and so is the cell its middle is nearest to
        # (the knight's moves pass beside two cells: both must be free).
        moves = []
        for di, dj in _MOVES:
            ok = free & _shift(free, di, dj, False)
            for mi, mj in _between(di, dj):
                ok &= _shift(free, mi, mj, False)
            length = GRID_M * math.hypot(di, dj)
            moves.append((di, dj, np.where(ok, length * 0.5 * (weight + _shift(weight, di, dj, 1.0)), np.inf)))
        while True:
            before = value
            value = value.copy()
            for di, dj, step in moves:
                np.minimum(value, _shift(before, di, dj) + step, out=value)
            if np.array_equal(value, before):
                break
        self.value = value
        self.xs, self.ys = xs, ys

    def covers(self, points: np.ndarray) -> bool:
        return bool(np.all(points >= self.lo) and np.all(points <= self.hi))

    def at(self, points: np.ndarray) -> np.ndarray:
        """The best of the 4 x 4 cells around each point: their value plus the straight distance to them."""
        n = np.asarray(self.value.shape)
        base = np.floor((points - self.lo) / GRID_M).astype(int)
        best = np.full(len(points), np.inf)
        for di in (-1, 0, 1, 2):
            for dj in (-1, 0, 1, 2):
                i = np.clip(base[:, 0] + di, 0, n[0] - 1)
                j = np.clip(base[:, 1] + dj, 0, n[1] - 1)
                d = np.hypot(points[:, 0] - self.xs[i], points[:, 1] - self.ys[j])
                best = np.minimum(best, self.value[i, j] + d)
        # Within a cell of the goal the straight distance is exact (the goal keeps the clearance).
        direct = np.hypot(points[:, 0] - self.goal[0], points[:, 1] - self.goal[1])
        return np.asarray(np.where(direct < GRID_M, direct, best))


def _between(di: int, dj: int) -> list[tuple[int, int]]:
    """Cell offsets a move (di, dj) of the cost-to-go grid passes beside (for a knight's move, the two
    cells its straight line crosses), relative to the cell it ends at."""
    if max(abs(di), abs(dj)) < 2:
        return []
    # The move goes from (i + di, j + dj) to (i, j): the cells half way along, rounded both ways.
    hi, hj = di / 2, dj / 2
    return sorted({(math.floor(hi), math.floor(hj)), (math.ceil(hi), math.ceil(hj))})


def _shift(a: np.ndarray, di: int, dj: int, fill: float | bool = np.inf) -> np.ndarray:
    """``out[i, j] = a[i + di, j + dj]`` (``fill`` where that is off the grid)."""
    out = np.full_like(a, fill)
    n0, n1 = a.shape
    out[max(0, -di):n0 - max(0, di), max(0, -dj):n1 - max(0, dj)] = \
        a[max(0, di):n0 - max(0, -di), max(0, dj):n1 - max(0, -dj)]
    return out


def parse_circle(text: str) -> Circle:
    """``"x,y,r"`` (m) -> :class:`Circle`; ValueError on anything else."""
    values = _numbers(text, "obstacle")
    if len(values) != 3:
        raise ValueError(f"obstacle {text!r} is not of the form x,y,r")
    return Circle(*values)


def parse_polygon(text: str) -> Polygon:
    """``"x1,y1,x2,y2,x3,y3,..."`` (m) -> :class:`Polygon`; ValueError on anything else."""
    values = _numbers(text, "polygon obstacle")
    if len(values) < 6 or len(values) % 2:
        raise ValueError(f"polygon obstacle {text!r} is not of the form x1,y1,x2,y2,x3,y3[,...]")
    return Polygon(tuple(zip(values[::2], values[1::2], strict=True)))


def _numbers(text: str, label: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"{label} {text!r} is not a list of numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{label} {text!r} is not finite")
    return values
