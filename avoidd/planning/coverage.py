"""The coverage route: a field polygon → boustrophedon spray rows → PX4 mission items.

Everything is computed in PX4's local NED frame of the take-off point (:class:`LocalFrame`
with ``ref_alt = 0``, see :mod:`avoidd.planning.geo`), so distances are the metres PX4 flies,
and converted back to lat/lon only for the mission items. Pure and synchronous, no I/O.

Decisions (where the brief left room)
-------------------------------------
*Headland margin* ``m``. The sprayable region is the field eroded by ``m`` minus the
exclusion zones dilated by ``m``: every point of every spray row, and every waypoint and
leg of the route, is at least ``m`` (horizontal Euclidean distance) from the field boundary
and from every exclusion-zone outline. This is an exact polygon offset, not "trim ``m``
along the row": each sweep line is clipped against the field (even-odd), the zones are cut
out, and then every boundary edge's capsule of radius ``m`` is cut out — so a row running
at a slant to the boundary stops where it is ``m`` away *perpendicularly*, a row closer
than ``m`` to a side along its length disappears there, and concave and convex outlines
are handled alike. ``m`` constrains the flight path (the centre of the boom); the swath
reaches ``w/2`` either side of it.

*Rows*. Lines parallel to ``row_heading_deg`` (0 = north, 90 = east, clockwise), spaced by
the swath width ``w``. The first line lies ``w/2`` inside the eroded field's extent across
the rows, on the side nearer the take-off point (ties: the left side looking along the
heading), so its swath edge runs along the eroded boundary; further lines follow every
``w`` as long as they still lie inside the eroded extent. The strip between the last swath's
outer edge and the eroded boundary is therefore in (−w/2, w/2]: negative means the last
swath reaches up to ``w/2`` into the headland, positive that a strip narrower than ``w/2``
stays unsprayed. A field whose eroded width is a multiple of ``w`` (the Jiangsu file:
16 m = 4 × 4 m) has neither. Exclusion zones only cut rows; they do not move the lines.

*Segments and order*. A concave outline or a zone splits a line into several segments
(:class:`Row`\\ s); segments shorter than ``min_row_length_m`` are dropped. Lines are flown
in order across the field, the first along the heading and each next one in the opposite
direction (boustrophedon), and the segments of a line in the line's direction. This is not
a cell decomposition: a U-shaped field flown across its arms pays a transit around the U's
bottom on every line.

*Transits* (the turns between rows, the gaps across zones and notches, and the legs from and
back to the take-off point) have the pump off and follow the shortest path found in the
sprayable region, i.e. they too keep ``m`` from the boundary and from the zones. A straight
leg is used when it is clear; otherwise the path runs through nodes on a 16-gon drawn
around each zone vertex and each reflex field vertex, circumscribing a circle of radius
``m + 5 cm`` (a visibility graph, searched with Dijkstra), so an exclusion zone is passed
along its offset outline. The legs from and to the take-off point keep
``min(m, take-off clearance)``, as the vehicle starts wherever it stands.

*Waypoints and mission items*. The route starts and ends over the take-off point
(``kind="home"``). Each row contributes ``row_start`` (pump on), intermediate ``row``
items at most ``row_item_spacing_m`` apart (so an avoidance manoeuvre can rejoin close ahead
on the row rather than at its far end), and ``row_end`` (pump off). ``spray_on`` on a
waypoint or item is the pump state on the leg *leaving* it; ``pump_command`` is ``"on"``/
``"off"`` exactly on the items where the pump must be switched. ``speed_mps`` is likewise
for the leg leaving the item, which is how MAVSDK encodes it (a ``DO_CHANGE_SPEED`` after
the waypoint). ``row_start``, ``row_end`` and ``home`` items are stop points
(``is_fly_through=False``), so the pump switches where the vehicle is and a turn does not
overshoot into the headland; ``row`` and ``transit`` items are flown through.

Errors: arguments that are wrong whatever the field (a non-finite number, a swath ≤ 0, a
self-intersecting polygon) raise ``ValueError``; a field that cannot be covered (nothing
left inside the margin, swath wider than the sprayable width, take-off more than
:data:`MAX_TAKEOFF_DISTANCE_M` from the field or outside it, a row unreachable without
crossing a zone) raises :class:`~avoidd.errors.CoverageError` naming the problem.

Reused rather than rewritten: :func:`avoidd.config._geometry.polygon_defect` validates the
metre polygons (simple, non-degenerate) and its ``signed_area`` gives their winding;
:class:`avoidd.planning.raster.Polygon` (x = north, y = east) is accepted as the metre polygon
type. The sweep-line clipping, the offset and the transit search are new and vectorised with
numpy, since ``_geometry``'s helpers are scalar point tests.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, TypeAlias

import numpy as np
import numpy.typing as npt

from avoidd._checks import finite, non_negative, positive
from avoidd.config import _geometry as geometry
from avoidd.errors import CoverageError
from avoidd.planning.geo import LocalFrame
from avoidd.planning.raster import Polygon

__all__ = [
    "MAX_TAKEOFF_DISTANCE_M",
    "FieldLike",
    "MissionItem",
    "PumpCommand",
    "Route",
    "RouteWaypoint",
    "Row",
    "WaypointKind",
    "next_item_on_row",
    "plan_route",
    "plan_rows",
]

FloatArray: TypeAlias = npt.NDArray[np.float64]
BoolArray: TypeAlias = npt.NDArray[np.bool_]
NE: TypeAlias = tuple[float, float]
WaypointKind: TypeAlias = Literal["home", "transit", "row_start", "row", "row_end"]
PumpCommand: TypeAlias = Literal["on", "off"]

#: The field's farthest vertex may be this far from the take-off point, metres. Farther means
#: a wrong coordinate or the wrong field, not a spraying mission at 1-3 m altitude.
MAX_TAKEOFF_DISTANCE_M = 5_000.0
# Geometric tolerance, metres: far above float rounding at field scale (1e-12 m), far below
# anything that matters in flight.
_TOL = 1e-6
# Transit nodes sit this much farther out than the clearance, so legs between them pass.
_NODE_SLACK_M = 0.05
_NODE_SIDES = 16
# Candidate points per block when measuring clearances (points × edges temporaries).
_BLOCK = 4096


# --------------------------------------------------------------------------------------------
# Output types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Row:
    """One sprayed segment, flown from ``start_ned`` (pump on) to ``end_ned`` (pump off).

    ``index`` is its place in the flying order (0-based) and what :class:`RouteWaypoint` and
    :class:`MissionItem` call ``row_index``; ``line`` is the sweep line it lies on (segments
    split by a zone or a notch share a line). Positions are ``(north, east)`` metres in the
    route's frame; a row is horizontal, at the route's spray altitude.
    """

    index: int
    line: int
    start_ned: NE
    end_ned: NE

    @property
    def length_m(self) -> float:
        return math.hypot(self.end_ned[0] - self.start_ned[0], self.end_ned[1] - self.start_ned[1])

    @property
    def direction(self) -> NE:
        """Unit ``(north, east)`` vector of the flying direction."""
        length = self.length_m
        return ((self.end_ned[0] - self.start_ned[0]) / length,
                (self.end_ned[1] - self.start_ned[1]) / length)

    def along_across(self, north: float, east: float) -> NE:
        """A point's distance along the row from its start, and across it (positive to the
        right of the flying direction)."""
        dn, de = self.direction
        rel_n, rel_e = north - self.start_ned[0], east - self.start_ned[1]
        return rel_n * dn + rel_e * de, -rel_n * de + rel_e * dn


@dataclass(frozen=True, slots=True)
class RouteWaypoint:
    """A point of the route in the local frame (metres); ``spray_on_after`` is the pump state
    on the leg leaving it; ``row_index`` is the :class:`Row` it lies on (``None`` for home and
    transit points)."""

    north: float
    east: float
    spray_on_after: bool
    row_index: int | None
    kind: WaypointKind


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One PX4 mission waypoint, ready for MAVSDK's ``MissionItem`` (``latitude_deg``,
    ``longitude_deg``, ``relative_altitude_m``, ``speed_m_s``, ``is_fly_through``,
    ``acceptance_radius_m``).

    ``rel_alt_m`` is above the home (take-off) altitude. ``speed_mps`` and ``spray_on`` hold
    for the leg leaving this item. ``pump_command`` is where to put the actuator command that
    switches the pump (MAVSDK's ``Mission`` plugin has no actuator action: upload through
    ``MissionRaw`` with a ``MAV_CMD_DO_SET_ACTUATOR`` after this waypoint, or switch it from
    the daemon on ``mission_progress``). ``row_index`` is the :class:`Row` the item lies on.
    """

    lat: float
    lon: float
    rel_alt_m: float
    speed_mps: float
    acceptance_radius_m: float
    is_fly_through: bool
    spray_on: bool
    pump_command: PumpCommand | None
    row_index: int | None
    kind: WaypointKind

    @property
    def is_row_start(self) -> bool:
        return self.kind == "row_start"

    @property
    def is_row_end(self) -> bool:
        return self.kind == "row_end"


@dataclass(frozen=True, slots=True)
class Route:
    """The planned coverage route. ``waypoints[i]`` and ``items[i]`` are the same point.

    ``spray_length_m`` sums the rows, ``transit_length_m`` every other leg (turns, gaps and
    the legs from and back to home); ``area_covered_m2`` is ``spray_length_m × swath`` (it
    ignores overlap at slanted row ends and any swath reaching into the headland).
    """

    field_name: str
    frame: LocalFrame
    swath_width_m: float
    rows: tuple[Row, ...]
    waypoints: tuple[RouteWaypoint, ...]
    items: tuple[MissionItem, ...]
    spray_length_m: float
    transit_length_m: float
    area_covered_m2: float

    def items_on_row(self, row_index: int) -> range:
        """Indices of the items on row ``row_index``: its start, its ``row`` items, its end."""
        if not 0 <= row_index < len(self.rows):
            raise ValueError(f"row_index must be within 0..{len(self.rows) - 1}, "
                             f"got {row_index!r}")
        first = next(i for i, item in enumerate(self.items)
                     if item.row_index == row_index and item.is_row_start)
        last = next(i for i in range(first, len(self.items)) if self.items[i].is_row_end)
        return range(first, last + 1)


class _LatLon(Protocol):
    @property
    def lat(self) -> float: ...
    @property
    def lon(self) -> float: ...


class FieldLike(Protocol):
    """What :func:`plan_route` reads: :class:`avoidd.config.FieldConfig` has it all.

    Polygons are ``(lat, lon)`` degree pairs, either winding, no closing repeat needed.
    """

    @property
    def name(self) -> str: ...
    @property
    def boundary(self) -> Sequence[tuple[float, float]]: ...
    @property
    def exclusion_zones(self) -> Sequence[Sequence[tuple[float, float]]]: ...
    @property
    def spray_altitude_m(self) -> float: ...
    @property
    def speed_mps(self) -> float: ...
    @property
    def swath_width_m(self) -> float: ...
    @property
    def row_heading_deg(self) -> float: ...
    @property
    def headland_margin_m(self) -> float: ...
    @property
    def takeoff(self) -> _LatLon: ...


# --------------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------------








def _vertices(name: str, polygon: Polygon | Sequence[tuple[float, float]]) -> FloatArray:
    """``(n, 2)`` north/east vertices of a simple polygon, closing repeat dropped."""
    raw = polygon.vertices if isinstance(polygon, Polygon) else tuple(polygon)
    pts = [(finite(f"{name}[{i}].north", p[0]), finite(f"{name}[{i}].east", p[1]))
           for i, p in enumerate(raw)]
    if len(pts) > 1 and pts[-1] == pts[0]:
        pts.pop()
    if len(pts) < 3:
        raise ValueError(f"{name}: a polygon needs at least 3 vertices, got {len(pts)}")
    seen: dict[tuple[float, float], int] = {}
    for i, p in enumerate(pts):
        if p in seen:
            raise ValueError(f"{name}: vertex {i} repeats vertex {seen[p]} ({list(p)})")
        seen[p] = i
    defect = geometry.polygon_defect(pts)
    if defect is not None:
        raise ValueError(f"{name}: {defect}")
    return np.asarray(pts, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# Plane geometry in the row frame: s along the rows, t across them (a rotation of north/east)
# --------------------------------------------------------------------------------------------


class _RowFrame:
    """Rotation between ``(north, east)`` and ``(s, t)``: ``s`` along the heading, ``t`` to
    its right."""

    def __init__(self, heading_deg: float) -> None:
        h = math.radians(heading_deg)
        self.cos, self.sin = math.cos(h), math.sin(h)

    def to_st(self, ne: FloatArray) -> FloatArray:
        n, e = ne[..., 0], ne[..., 1]
        return np.stack([n * self.cos + e * self.sin, -n * self.sin + e * self.cos], axis=-1)

    def to_ne(self, st: FloatArray) -> FloatArray:
        s, t = st[..., 0], st[..., 1]
        return np.stack([s * self.cos - t * self.sin, s * self.sin + t * self.cos], axis=-1)


def _cross(ax: FloatArray, ay: FloatArray, bx: FloatArray, by: FloatArray) -> FloatArray:
    out: FloatArray = ax * by - ay * bx
    return out


def _point_segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance from each point ``p (..., 2)`` to each segment ``a``–``b``, broadcast."""
    d = b - a
    w = p - a
    num = (w * d).sum(axis=-1)
    len2 = np.broadcast_to((d * d).sum(axis=-1), num.shape)
    t = np.clip(np.where(len2 > 0.0, num / np.where(len2 > 0.0, len2, 1.0), 0.0), 0.0, 1.0)
    r = w - t[..., None] * d
    out: FloatArray = np.hypot(r[..., 0], r[..., 1])
    return out


def _segments_distance(p0: FloatArray, p1: FloatArray, a: FloatArray, b: FloatArray
                       ) -> FloatArray:
    """Distance between segments ``p0``–``p1`` (M, 1, 2) and ``a``–``b`` (1, K, 2): (M, K)."""
    d = p1 - p0
    e = b - a
    o1 = _cross(e[..., 0], e[..., 1], (p0 - a)[..., 0], (p0 - a)[..., 1])
    o2 = _cross(e[..., 0], e[..., 1], (p1 - a)[..., 0], (p1 - a)[..., 1])
    o3 = _cross(d[..., 0], d[..., 1], (a - p0)[..., 0], (a - p0)[..., 1])
    o4 = _cross(d[..., 0], d[..., 1], (b - p0)[..., 0], (b - p0)[..., 1])
    proper = (o1 * o2 < 0.0) & (o3 * o4 < 0.0)
    dist = np.minimum(
        np.minimum(_point_segment_distance(p0, a, b), _point_segment_distance(p1, a, b)),
        np.minimum(_point_segment_distance(a, p0, p1), _point_segment_distance(b, p0, p1)))
    out: FloatArray = np.where(proper, 0.0, dist)
    return out


def _inside(points: FloatArray, poly: FloatArray) -> BoolArray:
    """Even-odd point-in-polygon for ``points (K, 2)``; points on an edge may go either way."""
    a = poly[None, :, :]
    b = np.roll(poly, -1, axis=0)[None, :, :]
    px, py = points[:, None, 0], points[:, None, 1]
    straddles = (a[..., 1] > py) != (b[..., 1] > py)
    dy = b[..., 1] - a[..., 1]
    slope = np.divide(b[..., 0] - a[..., 0], dy, out=np.zeros_like(dy), where=dy != 0.0)
    ahead = px < a[..., 0] + (py - a[..., 1]) * slope
    out: BoolArray = (np.count_nonzero(straddles & ahead, axis=1) % 2).astype(np.bool_)
    return out


def _edges(poly: FloatArray) -> tuple[FloatArray, FloatArray]:
    return poly, np.roll(poly, -1, axis=0)


def _subtract(intervals: list[tuple[float, float]], lo: float, hi: float
              ) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for a, b in intervals:
        if hi <= a or lo >= b:
            out.append((a, b))
            continue
        if a < lo:
            out.append((a, lo))
        if hi < b:
            out.append((hi, b))
    return out


def _linear_interval(alpha: FloatArray, beta: FloatArray, lo: float | FloatArray,
                     hi: float | FloatArray) -> tuple[FloatArray, FloatArray]:
    """The ``s`` with ``lo ≤ alpha·s + beta ≤ hi``, elementwise; empty as ``(inf, -inf)``."""
    flat = np.abs(alpha) < 1e-12
    safe = np.where(flat, 1.0, alpha)
    s1 = (lo - beta) / safe
    s2 = (hi - beta) / safe
    low = np.where(flat, -np.inf, np.minimum(s1, s2))
    high = np.where(flat, np.inf, np.maximum(s1, s2))
    holds = (lo <= beta) & (beta <= hi)
    low = np.where(flat & ~holds, np.inf, low)
    high = np.where(flat & ~holds, -np.inf, high)
    return low, high


class _Region:
    """The field and its exclusion zones in the row frame, with the headland margin."""

    def __init__(self, field: FloatArray, zones: list[FloatArray], margin: float) -> None:
        self.field = field
        self.zones = zones
        self.margin = margin
        parts = [_edges(field), *(_edges(z) for z in zones)]
        self.edge_a = np.concatenate([p[0] for p in parts])
        self.edge_b = np.concatenate([p[1] for p in parts])

    # -- clearances ----------------------------------------------------------------------------

    def clearance(self, points: FloatArray, *, field_only: bool = False) -> FloatArray:
        """Distance from each point ``(K, 2)`` to the nearest boundary or zone edge."""
        n_edges = len(self.field) if field_only else len(self.edge_a)
        a = self.edge_a[None, :n_edges]
        b = self.edge_b[None, :n_edges]
        out = np.empty(len(points))
        for k in range(0, len(points), _BLOCK):
            block = points[k:k + _BLOCK, None, :]
            out[k:k + _BLOCK] = _point_segment_distance(block, a, b).min(axis=1)
        return out

    def free(self, points: FloatArray) -> BoolArray:
        """Inside the field and outside every zone (even-odd; boundary points either way)."""
        ok = _inside(points, self.field)
        for zone in self.zones:
            ok &= ~_inside(points, zone)
        return ok

    def legs_clear(self, p0: FloatArray, p1: FloatArray, clearance: float) -> BoolArray:
        """Whether each leg ``p0[i]``–``p1[i]`` (endpoints already free) stays inside the
        field, outside the zones and at least ``clearance`` from every edge."""
        out = np.empty(len(p0), dtype=np.bool_)
        a, b = self.edge_a[None], self.edge_b[None]
        for k in range(0, len(p0), _BLOCK):
            q0, q1 = p0[k:k + _BLOCK], p1[k:k + _BLOCK]
            dist = _segments_distance(q0[:, None], q1[:, None], a, b)
            ok = dist.min(axis=1) >= clearance - _TOL
            # A leg touching the outline (clearance 0) may cut across outside it between two
            # boundary points without crossing an edge properly; its midpoint tells.
            ok &= (dist > _TOL).all(axis=1) | self.free(0.5 * (q0 + q1))
            out[k:k + _BLOCK] = ok
        return out

    # -- sweep lines ---------------------------------------------------------------------------

    def chords(self, t: float) -> list[tuple[float, float]]:
        """``[s0, s1]`` intervals of the line ``t`` inside the sprayable region, sorted."""
        intervals = _crossings(self.field, t)
        for zone in self.zones:
            for lo, hi in _crossings(zone, t):
                intervals = _subtract(intervals, lo, hi)
        if self.margin > 0.0 and intervals:
            cap_lo, cap_hi = _capsule_intervals(self.edge_a, self.edge_b, t, self.margin)
            for i in np.nonzero(cap_lo <= cap_hi)[0]:
                intervals = _subtract(intervals, float(cap_lo[i]), float(cap_hi[i]))
        return intervals

    def extent(self) -> tuple[float, float] | None:
        """``(t_min, t_max)`` of the field eroded by the margin (zones ignored), or ``None``
        when nothing is left."""
        pts = _erosion_candidates(self.field, self.margin)
        dist = self.clearance(pts, field_only=True)
        # Candidates are exact to rounding (1e-12 m); a looser tolerance would let points just
        # outside the field through when the margin itself is tiny.
        tol = 1e-9
        keep = (dist >= self.margin - tol) & (_inside(pts, self.field) | (dist <= tol))
        if not keep.any():
            return None
        t = pts[keep, 1]
        return float(t.min()), float(t.max())


def _crossings(poly: FloatArray, t: float) -> list[tuple[float, float]]:
    """Even-odd intervals of the line ``t`` inside ``poly``."""
    a, b = _edges(poly)
    straddles = (a[:, 1] > t) != (b[:, 1] > t)
    a, b = a[straddles], b[straddles]
    s = np.sort(a[:, 0] + (t - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1]))
    return [(float(s[i]), float(s[i + 1])) for i in range(0, len(s) - 1, 2)]


def _capsule_intervals(a: FloatArray, b: FloatArray, t: float, m: float
                       ) -> tuple[FloatArray, FloatArray]:
    """For each edge, the ``s`` interval of the line ``t`` within ``m`` of the edge (a capsule
    is convex, so the hull of its two end discs' and its rectangle's intervals); empty as
    ``lo > hi``."""
    lo = np.full(len(a), np.inf)
    hi = np.full(len(a), -np.inf)
    for end in (a, b):
        dt = t - end[:, 1]
        inside = np.abs(dt) <= m
        h = np.sqrt(np.maximum(m * m - dt * dt, 0.0))
        lo = np.where(inside, np.minimum(lo, end[:, 0] - h), lo)
        hi = np.where(inside, np.maximum(hi, end[:, 0] + h), hi)
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    us = np.divide(d[:, 0], length, out=np.zeros_like(length), where=length > 0)
    ut = np.divide(d[:, 1], length, out=np.zeros_like(length), where=length > 0)
    dt = t - a[:, 1]
    # along(s) = (s - a_s)·us + dt·ut ∈ [0, L];  across(s) = -(s - a_s)·ut + dt·us ∈ [-m, m]
    lo1, hi1 = _linear_interval(us, -a[:, 0] * us + dt * ut, 0.0, length)
    lo2, hi2 = _linear_interval(-ut, a[:, 0] * ut + dt * us, -m, m)
    r_lo, r_hi = np.maximum(lo1, lo2), np.minimum(hi1, hi2)
    rect = (r_lo <= r_hi) & (length > 0)
    lo = np.where(rect, np.minimum(lo, r_lo), lo)
    hi = np.where(rect, np.maximum(hi, r_hi), hi)
    return lo, hi


def _erosion_candidates(poly: FloatArray, m: float) -> FloatArray:
    """Points among which the extreme ``t`` of ``poly`` eroded by ``m`` is found.

    The eroded outline is made of pieces of the edges' offset lines and of radius-``m`` arcs
    about vertices, so its lowest and highest points are piece junctions (line∩line,
    line∩circle, circle∩circle, the offset edges' ends) or an arc's own extreme.
    """
    a, b = _edges(poly)
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    u = d / length[:, None]
    ccw = geometry.signed_area([(float(x), float(y)) for x, y in poly]) > 0.0
    sign = 1.0 if ccw else -1.0
    normal = sign * np.stack([-u[:, 1], u[:, 0]], axis=1)  # towards the inside
    p = a + m * normal
    up = np.array([0.0, m])
    out = [p, b + m * normal, poly + up, poly - up]
    # Offset line i with offset line j.
    den = _cross(u[:, None, 0], u[:, None, 1], u[None, :, 0], u[None, :, 1])
    dp = p[None, :, :] - p[:, None, :]
    ok = np.abs(den) > 1e-12
    lam = np.divide(_cross(dp[..., 0], dp[..., 1], u[None, :, 0], u[None, :, 1]), den,
                    out=np.zeros_like(den), where=ok)
    out.append((p[:, None, :] + lam[..., None] * u[:, None, :])[ok])
    if m > 0.0:
        # Offset line i with the circle about vertex k.
        w = p[:, None, :] - poly[None, :, :]
        wu = (w * u[:, None, :]).sum(axis=-1)
        disc = wu * wu - (w * w).sum(axis=-1) + m * m
        hit = disc >= 0.0
        root = np.sqrt(np.where(hit, disc, 0.0))
        for lam2 in (-wu + root, -wu - root):
            out.append((p[:, None, :] + lam2[..., None] * u[:, None, :])[hit])
        # Circle about vertex j with circle about vertex k.
        dv = poly[None, :, :] - poly[:, None, :]
        dist = np.hypot(dv[..., 0], dv[..., 1])
        meet = (dist > 0.0) & (dist <= 2.0 * m)
        half = np.sqrt(np.where(meet, m * m - dist * dist / 4.0, 0.0))
        mid = 0.5 * (poly[None, :, :] + poly[:, None, :])
        perp = np.stack([-dv[..., 1], dv[..., 0]], axis=-1) / np.where(dist > 0, dist, 1.0)[
            ..., None]
        for sgn in (1.0, -1.0):
            out.append((mid + sgn * half[..., None] * perp)[meet])
    return np.concatenate(out)


# --------------------------------------------------------------------------------------------
# Rows
# --------------------------------------------------------------------------------------------


def _rows_st(region: _Region, swath: float, start_t: float, min_length: float
             ) -> list[tuple[int, FloatArray, FloatArray]]:
    """``(line, start_st, end_st)`` of every row in flying order."""
    extent = region.extent()
    if extent is None:
        raise CoverageError(f"nothing of the field is left inside the {region.margin:g} m "
                            "headland margin")
    lo, hi = extent
    if swath > hi - lo + _TOL:
        raise CoverageError(f"swath_width_m {swath:g} is wider than the field inside the "
                            f"headland margin ({hi - lo:.2f} m across the rows)")
    from_low = start_t <= 0.5 * (lo + hi)
    rows: list[tuple[int, FloatArray, FloatArray]] = []
    forward = True
    k = 0
    while True:
        t = lo + swath / 2 + k * swath if from_low else hi - swath / 2 - k * swath
        if (from_low and t > hi + _TOL) or (not from_low and t < lo - _TOL):
            break
        chords = [c for c in region.chords(t) if c[1] - c[0] >= min_length]
        if not forward:
            chords = [(s1, s0) for s0, s1 in reversed(chords)]
        for s0, s1 in chords:
            rows.append((k, np.array([s0, t]), np.array([s1, t])))
        if chords:
            forward = not forward
        k += 1
    if not rows:
        raise CoverageError(f"no row of at least {min_length:g} m fits inside the "
                            f"{region.margin:g} m headland margin")
    return rows


def plan_rows(
    boundary: Polygon | Sequence[tuple[float, float]],
    *,
    swath_width_m: float,
    row_heading_deg: float,
    headland_margin_m: float = 0.0,
    exclusion_zones: Sequence[Polygon | Sequence[tuple[float, float]]] = (),
    start_near: NE = (0.0, 0.0),
    min_row_length_m: float = 1.0,
) -> tuple[Row, ...]:
    """The spray rows of a field given in metres, in flying order.

    ``boundary`` and ``exclusion_zones`` are simple polygons of ``(north, east)`` metres (a
    :class:`~avoidd.planning.raster.Polygon` with x = north, y = east, or plain pairs);
    ``start_near`` picks the side the first line is on. See the module docstring for what the
    margin, the line placement and the order mean.
    """
    swath = positive("swath_width_m", swath_width_m)
    heading = finite("row_heading_deg", row_heading_deg) % 360.0
    margin = non_negative("headland_margin_m", headland_margin_m)
    min_length = positive("min_row_length_m", min_row_length_m)
    start = np.array([finite("start_near.north", start_near[0]),
                      finite("start_near.east", start_near[1])])
    field = _vertices("boundary", boundary)
    zones = [_vertices(f"exclusion_zones[{i}]", z) for i, z in enumerate(exclusion_zones)]
    rf = _RowFrame(heading)
    region = _Region(rf.to_st(field), [rf.to_st(z) for z in zones], margin)
    return _make_rows(rf, _rows_st(region, swath, float(rf.to_st(start)[1]), min_length))


def _make_rows(rf: _RowFrame, rows_st: list[tuple[int, FloatArray, FloatArray]]
               ) -> tuple[Row, ...]:
    out = []
    for i, (line, s0, s1) in enumerate(rows_st):
        a, b = rf.to_ne(s0), rf.to_ne(s1)
        out.append(Row(i, line, (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))))
    return tuple(out)


# --------------------------------------------------------------------------------------------
# Transits
# --------------------------------------------------------------------------------------------


class _Transits:
    """Shortest legs between two free points that keep the clearance (a visibility graph)."""

    def __init__(self, region: _Region, clearance: float) -> None:
        self.region = region
        self.clearance = clearance
        self._graph: tuple[FloatArray, npt.NDArray[np.float64]] | None = None

    def _nodes(self) -> tuple[FloatArray, npt.NDArray[np.float64]]:
        """Nodes around the vertices a shortest path can bend at, and the node-to-node leg
        lengths (``inf`` where the leg is not clear)."""
        if self._graph is not None:
            return self._graph
        region = self.region
        field = region.field
        prev, nxt = np.roll(field, 1, axis=0), np.roll(field, -1, axis=0)
        turn = _cross((field - prev)[:, 0], (field - prev)[:, 1],
                      (nxt - field)[:, 0], (nxt - field)[:, 1])
        ccw = geometry.signed_area([(float(x), float(y)) for x, y in field]) > 0.0
        reflex = field[(turn < 0.0) if ccw else (turn > 0.0)]
        corners = np.concatenate([reflex, *region.zones]) if region.zones else reflex
        radius = (self.clearance + _NODE_SLACK_M) / math.cos(math.pi / _NODE_SIDES)
        angles = np.arange(_NODE_SIDES) * (2.0 * math.pi / _NODE_SIDES)
        ring = radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        nodes = (corners[:, None, :] + ring[None, :, :]).reshape(-1, 2)
        keep = region.free(nodes) & (
            region.clearance(nodes) >= self.clearance + _NODE_SLACK_M / 2)
        nodes = nodes[keep]
        n = len(nodes)
        weights = np.full((n, n), np.inf)
        i, j = np.triu_indices(n, k=1)
        if len(i):
            clear = region.legs_clear(nodes[i], nodes[j], self.clearance)
            length = np.hypot(*(nodes[j] - nodes[i]).T)
            weights[i[clear], j[clear]] = length[clear]
            weights[j[clear], i[clear]] = length[clear]
        self._graph = (nodes, weights)
        return self._graph

    def path(self, p: FloatArray, q: FloatArray, clearance: float) -> list[FloatArray]:
        """The intermediate points of the shortest clear path from ``p`` to ``q``."""
        region = self.region
        if region.legs_clear(p[None], q[None], clearance)[0]:
            return []
        nodes, weights = self._nodes()
        n = len(nodes)
        if n == 0:
            raise CoverageError(_no_path(p, q, clearance))
        from_p = region.legs_clear(np.repeat(p[None], n, axis=0), nodes, clearance)
        to_q = region.legs_clear(nodes, np.repeat(q[None], n, axis=0), clearance)
        d_p = np.where(from_p, np.hypot(*(nodes - p).T), np.inf)
        d_q = np.where(to_q, np.hypot(*(nodes - q).T), np.inf)
        # Dijkstra from p over the nodes; q is reached from any node that sees it.
        best = d_p.copy()
        back = np.full(n, -1)
        heap = [(float(best[k]), int(k)) for k in np.nonzero(np.isfinite(best))[0]]
        heapq.heapify(heap)
        done = np.zeros(n, dtype=np.bool_)
        while heap:
            dist, k = heapq.heappop(heap)
            if done[k]:
                continue
            done[k] = True
            alt = dist + weights[k]
            better = (alt < best) & ~done
            for j in np.nonzero(better)[0]:
                best[j] = alt[j]
                back[j] = k
                heapq.heappush(heap, (float(alt[j]), int(j)))
        total = best + d_q
        last = int(np.argmin(total))
        if not np.isfinite(total[last]):
            raise CoverageError(_no_path(p, q, clearance))
        chain = [last]
        while back[chain[-1]] >= 0:
            chain.append(int(back[chain[-1]]))
        return [nodes[k] for k in reversed(chain)]


def _no_path(p: FloatArray, q: FloatArray, clearance: float) -> str:
    return (f"no transit inside the field keeping {clearance:g} m from the boundary and the "
            f"exclusion zones joins (s, t) = ({p[0]:.1f}, {p[1]:.1f}) to ({q[0]:.1f}, "
            f"{q[1]:.1f}) m: the sprayable region is split")


# --------------------------------------------------------------------------------------------
# The route
# --------------------------------------------------------------------------------------------


def plan_route(
    field: FieldLike,
    *,
    acceptance_radius_m: float,
    row_item_spacing_m: float | None = 5.0,
    transit_speed_mps: float | None = None,
    min_row_length_m: float = 1.0,
) -> Route:
    """The coverage route of ``field`` (a :class:`~avoidd.config.FieldConfig` or alike).

    ``acceptance_radius_m`` goes on every item (keep it small, 0.3-1 m: the pump switches when
    PX4 counts a row end as reached). ``row_item_spacing_m`` bounds the distance between items
    along a row (``None``: only the row's start and end); it must exceed twice the acceptance
    radius, or PX4 would count several items reached at once. ``transit_speed_mps`` defaults
    to the field's spraying speed.
    """
    name = str(field.name)
    radius = positive("acceptance_radius_m", acceptance_radius_m)
    spacing = None if row_item_spacing_m is None else positive(
        "row_item_spacing_m", row_item_spacing_m)
    if spacing is not None and spacing <= 2.0 * radius:
        raise ValueError(f"row_item_spacing_m ({spacing:g}) must exceed twice "
                         f"acceptance_radius_m ({radius:g})")
    speed = positive("speed_mps", field.speed_mps)
    transit_speed = speed if transit_speed_mps is None else positive(
        "transit_speed_mps", transit_speed_mps)
    altitude = positive("spray_altitude_m", field.spray_altitude_m)
    swath = positive("swath_width_m", field.swath_width_m)
    heading = finite("row_heading_deg", field.row_heading_deg) % 360.0
    margin = non_negative("headland_margin_m", field.headland_margin_m)
    min_length = positive("min_row_length_m", min_row_length_m)

    frame = LocalFrame(field.takeoff.lat, field.takeoff.lon, 0.0)
    boundary = _to_ne(frame, "boundary", field.boundary)
    far = float(np.hypot(boundary[:, 0], boundary[:, 1]).max())
    if far > MAX_TAKEOFF_DISTANCE_M:
        raise CoverageError(f"{name}: the take-off point is {far / 1000:.1f} km from the "
                            f"field's farthest corner (limit {MAX_TAKEOFF_DISTANCE_M / 1000:g} "
                            "km); check takeoff and boundary")
    field_ne = _vertices("boundary", [tuple(p) for p in boundary])
    zones_ne = [_vertices(f"exclusion_zones[{i}]",
                          [tuple(p) for p in _to_ne(frame, f"exclusion_zones[{i}]", z)])
                for i, z in enumerate(field.exclusion_zones)]

    rf = _RowFrame(heading)
    region = _Region(rf.to_st(field_ne), [rf.to_st(z) for z in zones_ne], margin)
    home = np.zeros(2)
    if not region.free(home[None])[0] and region.clearance(home[None])[0] > _TOL:
        raise CoverageError(f"{name}: the take-off point is outside the field or inside an "
                            "exclusion zone")
    try:
        rows_st = _rows_st(region, swath, 0.0, min_length)
        points = _route_st(region, rows_st, spacing)
    except CoverageError as err:
        raise CoverageError(f"{name}: {err}") from None
    rows = _make_rows(rf, rows_st)

    ne = rf.to_ne(np.array([p for p, _, _ in points]))
    waypoints = tuple(RouteWaypoint(float(n), float(e), kind in ("row_start", "row"),
                                    row, kind)
                      for (n, e), (_, row, kind) in zip(ne, points, strict=True))
    lat, lon, _ = frame.to_geodetic(ne[:, 0], ne[:, 1])
    items = tuple(
        MissionItem(
            lat=float(la), lon=float(lo), rel_alt_m=altitude,
            speed_mps=speed if wp.spray_on_after else transit_speed,
            acceptance_radius_m=radius,
            is_fly_through=wp.kind in ("row", "transit"),
            spray_on=wp.spray_on_after,
            pump_command="on" if wp.kind == "row_start" else (
                "off" if wp.kind == "row_end" else None),
            row_index=wp.row_index, kind=wp.kind)
        for la, lo, wp in zip(lat, lon, waypoints, strict=True))
    legs = np.hypot(*np.diff(ne, axis=0).T)
    sprayed = np.array([wp.spray_on_after for wp in waypoints[:-1]])
    spray_length = float(legs[sprayed].sum())
    return Route(
        field_name=name, frame=frame, swath_width_m=swath, rows=rows, waypoints=waypoints,
        items=items, spray_length_m=spray_length,
        transit_length_m=float(legs[~sprayed].sum()),
        area_covered_m2=spray_length * swath)


def _to_ne(frame: LocalFrame, name: str, polygon: Sequence[tuple[float, float]]) -> FloatArray:
    try:
        pts = np.asarray([(float(p[0]), float(p[1])) for p in polygon], dtype=np.float64)
    except (TypeError, ValueError, IndexError) as err:
        raise ValueError(f"{name} must be [lat, lon] pairs, got {polygon!r}") from err
    if pts.ndim != 2 or len(pts) < 3:
        raise ValueError(f"{name}: a polygon needs at least 3 [lat, lon] vertices")
    try:
        n, e, _ = frame.to_ned(pts[:, 0], pts[:, 1])
    except ValueError as err:
        raise CoverageError(f"{name}: {err}") from err
    return np.stack([n, e], axis=1)


def _route_st(region: _Region, rows: list[tuple[int, FloatArray, FloatArray]],
              spacing: float | None) -> list[tuple[FloatArray, int | None, WaypointKind]]:
    """``(point, row, kind)`` from home through every row and back, in the row frame."""
    home = np.zeros(2)
    home_clearance = min(region.margin, float(region.clearance(home[None])[0]))
    transits = _Transits(region, region.margin)
    out: list[tuple[FloatArray, int | None, WaypointKind]] = [(home, None, "home")]
    here = home
    for index, (_, start, end) in enumerate(rows):
        clearance = home_clearance if index == 0 else region.margin
        out.extend((p, None, "transit") for p in transits.path(here, start, clearance))
        out.append((start, index, "row_start"))
        length = float(np.hypot(*(end - start)))
        pieces = 1 if spacing is None else max(1, math.ceil(length / spacing - 1e-9))
        out.extend((start + (end - start) * (j / pieces), index, "row")
                   for j in range(1, pieces))
        out.append((end, index, "row_end"))
        here = end
    out.extend((p, None, "transit") for p in transits.path(here, home, home_clearance))
    out.append((home, None, "home"))
    return out


def next_item_on_row(
    route: Route, row_index: int, north: float, east: float, *, min_ahead_m: float = 0.0
) -> int | None:
    """Index of the first item on row ``row_index`` not yet passed by the point, or ``None``.

    The point ``(north, east)`` (route frame metres: the vehicle, or where an avoidance
    manoeuvre ends) is projected onto the row's line; an item is passed when its position
    along the row is at or behind the projection plus ``min_ahead_m`` (use a few metres so
    the vehicle does not turn back for an item it is about to reach). ``None`` means the row
    is finished: continue with the item after the row's end.
    """
    spans = route.items_on_row(row_index)
    row = route.rows[row_index]
    ahead = non_negative("min_ahead_m", min_ahead_m)
    dn, de = row.direction
    s_here = ((finite("north", north) - row.start_ned[0]) * dn
              + (finite("east", east) - row.start_ned[1]) * de)
    for i in spans:
        wp = route.waypoints[i]
        s = (wp.north - row.start_ned[0]) * dn + (wp.east - row.start_ned[1]) * de
        if s > s_here + ahead:
            return i
    return None
