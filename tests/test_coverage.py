"""Tests for avoidd.planning.coverage: spray rows, transits and PX4 mission items."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from avoidd.config import FieldConfig, load_field
from avoidd.errors import CoverageError
from avoidd.planning.coverage import (
    MAX_TAKEOFF_DISTANCE_M,
    Route,
    Row,
    next_item_on_row,
    plan_route,
    plan_rows,
)
from avoidd.planning.geo import LocalFrame
from avoidd.planning.raster import Polygon, distance_to

JIANGSU = Path(__file__).resolve().parent.parent / "configs" / "fields" / "jiangsu-test-field.toml"
Pts = Sequence[tuple[float, float]]
EPS = 1e-6

# The L: a 40 m × 10 m leg along north and a 10 m × 40 m leg along east sharing a corner.
L_SHAPE = [(0.0, 0.0), (40.0, 0.0), (40.0, 10.0), (10.0, 10.0), (10.0, 40.0), (0.0, 40.0)]
# A 20 m × 100 m field (north × east) with the take-off 5 m inside its east edge, like Jiangsu.
RECT = [(-10.0, -95.0), (-10.0, 5.0), (10.0, 5.0), (10.0, -95.0)]
MIDDLE_ZONE = [(-3.0, -50.0), (-3.0, -40.0), (3.0, -40.0), (3.0, -50.0)]


@dataclass(frozen=True)
class Point:
    lat: float
    lon: float


@dataclass(frozen=True)
class FieldSpec:
    """A FieldLike built in the test (no FieldConfig validation, so bad inputs reach us)."""

    boundary: list[tuple[float, float]]
    takeoff: Point
    exclusion_zones: list[list[tuple[float, float]]] = field(default_factory=list)
    name: str = "test field"
    spray_altitude_m: float = 2.0
    speed_mps: float = 2.0
    swath_width_m: float = 4.0
    row_heading_deg: float = 270.0
    headland_margin_m: float = 2.0


REF = LocalFrame(32.2, 119.5)


def geodetic(poly_ne: Pts) -> list[tuple[float, float]]:
    lat, lon, _ = REF.to_geodetic(np.array([p[0] for p in poly_ne]),
                                  np.array([p[1] for p in poly_ne]))
    return list(zip(lat.tolist(), lon.tolist(), strict=True))


def spec(boundary_ne: Pts, takeoff_ne: tuple[float, float] = (0.0, 0.0),
         zones_ne: Sequence[Pts] = (), **kw: float) -> FieldSpec:
    """A FieldSpec whose take-off is ``takeoff_ne`` in the frame REF (so, to 1e-9 m, the
    route's frame is REF shifted by ``takeoff_ne``)."""
    lat, lon, _ = REF.to_geodetic(*takeoff_ne)
    return FieldSpec(boundary=geodetic(boundary_ne), takeoff=Point(lat, lon),
                     exclusion_zones=[geodetic(z) for z in zones_ne], **kw)  # type: ignore[arg-type]


# --- independent geometry (winding number and per-edge loops, not the module's numpy) --------


def winding_inside(p: tuple[float, float], poly: Pts) -> bool:
    total = 0.0
    for (ax, ay), (bx, by) in zip(poly, [*poly[1:], poly[0]], strict=True):
        total += math.atan2((ax - p[0]) * (by - p[1]) - (ay - p[1]) * (bx - p[0]),
                            (ax - p[0]) * (bx - p[0]) + (ay - p[1]) * (by - p[1]))
    return abs(total) > math.pi


def edge_distance(p: tuple[float, float], poly: Pts) -> float:
    best = math.inf
    for (ax, ay), (bx, by) in zip(poly, [*poly[1:], poly[0]], strict=True):
        ex, ey = bx - ax, by - ay
        t = max(0.0, min(1.0, ((p[0] - ax) * ex + (p[1] - ay) * ey) / (ex * ex + ey * ey)))
        best = min(best, math.hypot(p[0] - ax - t * ex, p[1] - ay - t * ey))
    return best


def leg_samples(a: tuple[float, float], b: tuple[float, float], step: float = 0.05
                ) -> list[tuple[float, float]]:
    n = max(2, math.ceil(math.hypot(b[0] - a[0], b[1] - a[1]) / step) + 1)
    return [(a[0] + (b[0] - a[0]) * k / (n - 1), a[1] + (b[1] - a[1]) * k / (n - 1))
            for k in range(n)]


def route_ne(route: Route) -> list[tuple[float, float]]:
    """The route's mission items in REF's frame, where the test's polygons are drawn."""
    n, e, _ = REF.to_ned(np.array([i.lat for i in route.items]),
                         np.array([i.lon for i in route.items]))
    return list(zip(n.tolist(), e.tolist(), strict=True))


@pytest.fixture(scope="module")
def jiangsu() -> FieldConfig:
    return load_field(JIANGSU)


@pytest.fixture(scope="module")
def jiangsu_route(jiangsu: FieldConfig) -> Route:
    return plan_route(jiangsu, acceptance_radius_m=0.5)


class TestJiangsuField:
    def test_four_east_west_rows_of_the_field_length_minus_margins(
        self, jiangsu: FieldConfig, jiangsu_route: Route
    ) -> None:
        """20 m less 2 × 2 m margin over a 4 m swath: 4 rows, each the field length − 4 m."""
        frame = jiangsu_route.frame
        _n, e, _ = frame.to_ned(np.array([p[0] for p in jiangsu.boundary]),
                               np.array([p[1] for p in jiangsu.boundary]))
        length = e.max() - e.min() - 2 * 2.0
        assert len(jiangsu_route.rows) == 4
        for row in jiangsu_route.rows:
            assert abs(row.direction[0]) < 1e-6  # east-west
            assert row.length_m == pytest.approx(length, abs=1e-3)  # meridians converge
            assert row.length_m == pytest.approx(95.8, abs=0.1)  # PX4 metres, see geo.py

    def test_rows_half_a_swath_inside_then_every_swath(
        self, jiangsu: FieldConfig, jiangsu_route: Route
    ) -> None:
        """The first row is margin + w/2 = 4 m inside the south edge, the next every 4 m."""
        n, _, _ = jiangsu_route.frame.to_ned(np.array([p[0] for p in jiangsu.boundary]),
                                             np.array([p[1] for p in jiangsu.boundary]))
        norths = [r.start_ned[0] for r in jiangsu_route.rows]
        # A parallel is not quite straight in the frame (sub-millimetre over 100 m).
        assert norths[0] == pytest.approx(n.min() + 4.0, abs=1e-4)
        assert np.diff(norths) == pytest.approx([4.0, 4.0, 4.0], abs=1e-9)
        assert norths[-1] + 2.0 == pytest.approx(n.max() - 2.0, abs=0.05)  # tiles the 16 m

    def test_first_row_east_to_west_then_alternating(self, jiangsu_route: Route) -> None:
        """Heading 270°: row 0 is flown westwards from the take-off end, then back and forth."""
        easts = [r.direction[1] for r in jiangsu_route.rows]
        assert easts == pytest.approx([-1.0, 1.0, -1.0, 1.0], abs=1e-9)
        assert jiangsu_route.rows[0].start_ned[1] > 0  # starts at the east end

    def test_pump_on_along_rows_and_off_in_turns(self, jiangsu_route: Route) -> None:
        """Every sprayed leg lies on one row; every leg between rows has the pump off."""
        wps = jiangsu_route.waypoints
        for a, b in itertools.pairwise(wps):
            if a.spray_on_after:
                assert a.row_index is not None
                assert a.row_index == b.row_index
                assert b.kind in ("row", "row_end")
            else:
                assert b.kind in ("row_start", "transit", "home")
        commands = [(i.pump_command, i.kind) for i in jiangsu_route.items if i.pump_command]
        assert commands == [("on", "row_start"), ("off", "row_end")] * 4
        assert [i.spray_on for i in jiangsu_route.items] == [w.spray_on_after for w in wps]

    def test_starts_and_ends_over_the_takeoff_point(
        self, jiangsu: FieldConfig, jiangsu_route: Route
    ) -> None:
        """The first and last items are 'home', at the take-off lat/lon."""
        for item in (jiangsu_route.items[0], jiangsu_route.items[-1]):
            assert item.kind == "home"
            assert not item.is_fly_through
            assert not item.spray_on
            assert (item.lat, item.lon) == pytest.approx(
                (jiangsu.takeoff.lat, jiangsu.takeoff.lon), abs=1e-12)

    def test_mission_items_round_trip_to_the_route_ned(
        self, jiangsu: FieldConfig, jiangsu_route: Route
    ) -> None:
        """Items' lat/lon, projected from the take-off, are the waypoints to 1e-6 m."""
        frame = LocalFrame(jiangsu.takeoff.lat, jiangsu.takeoff.lon)
        lat = np.array([i.lat for i in jiangsu_route.items])
        lon = np.array([i.lon for i in jiangsu_route.items])
        n, e, _ = frame.to_ned(lat, lon)
        wn = np.array([w.north for w in jiangsu_route.waypoints])
        we = np.array([w.east for w in jiangsu_route.waypoints])
        assert np.max(np.hypot(n - wn, e - we)) < 1e-6
        assert {i.rel_alt_m for i in jiangsu_route.items} == {2.0}
        assert {i.speed_mps for i in jiangsu_route.items} == {2.0}
        assert {i.acceptance_radius_m for i in jiangsu_route.items} == {0.5}

    def test_row_items_at_most_the_spacing_apart_and_flown_through(
        self, jiangsu_route: Route
    ) -> None:
        """Between a row's start and end, items are ≤ 5 m apart and fly-through."""
        for row in jiangsu_route.rows:
            span = jiangsu_route.items_on_row(row.index)
            pts = [jiangsu_route.waypoints[i] for i in span]
            gaps = np.hypot(np.diff([p.north for p in pts]), np.diff([p.east for p in pts]))
            assert gaps.max() <= 5.0 + 1e-9
            assert sum(gaps) == pytest.approx(row.length_m)
            kinds = [jiangsu_route.items[i] for i in span]
            assert kinds[0].is_row_start
            assert kinds[-1].is_row_end
            assert all(i.is_fly_through for i in kinds[1:-1])
            assert not kinds[0].is_fly_through
            assert not kinds[-1].is_fly_through

    def test_totals(self, jiangsu_route: Route) -> None:
        """Spray length sums the rows, area is that × swath, transits are the rest."""
        r = jiangsu_route
        assert r.spray_length_m == pytest.approx(sum(row.length_m for row in r.rows))
        assert r.area_covered_m2 == pytest.approx(r.spray_length_m * 4.0)
        total = sum(math.dist((a.north, a.east), (b.north, b.east))
                    for a, b in zip(r.waypoints, r.waypoints[1:], strict=False))
        assert r.transit_length_m == pytest.approx(total - r.spray_length_m)
        # Home to the first row, three 4 m turns, the last row back home.
        assert r.transit_length_m == pytest.approx(
            math.dist((0, 0), r.rows[0].start_ned) + 12.0 + math.dist(r.rows[-1].end_ned, (0, 0)))


class TestNextItemOnRow:
    def test_first_item_beyond_the_point(self, jiangsu_route: Route) -> None:
        """12.3 m along row 1 the next item is the first one more than 12.3 m along."""
        r = jiangsu_route
        row = r.rows[1]
        dn, de = row.direction
        n, e = row.start_ned[0] + 12.3 * dn + 1.5, row.start_ned[1] + 12.3 * de  # 1.5 m off
        i = next_item_on_row(r, 1, n, e)
        assert i is not None
        assert i in r.items_on_row(1)

        def along(k: int) -> float:
            w = r.waypoints[k]
            return (w.north - row.start_ned[0]) * dn + (w.east - row.start_ned[1]) * de

        assert along(i) > 12.3 >= along(i - 1)
        j = next_item_on_row(r, 1, n, e, min_ahead_m=3.0)
        assert j is not None
        assert along(j) > 15.3 >= along(j - 1)

    def test_before_the_row_and_after_it(self, jiangsu_route: Route) -> None:
        """Before its start: the row start; past its end: None (the row is done)."""
        r = jiangsu_route
        row = r.rows[2]
        dn, de = row.direction
        before = (row.start_ned[0] - 3 * dn, row.start_ned[1] - 3 * de)
        assert next_item_on_row(r, 2, *before) == r.items_on_row(2)[0]
        at_end = row.end_ned
        assert next_item_on_row(r, 2, *at_end) is None
        assert next_item_on_row(r, 2, row.end_ned[0] - 0.5 * dn, row.end_ned[1] - 0.5 * de
                                ) == r.items_on_row(2)[-1]

    def test_bad_row_is_refused(self, jiangsu_route: Route) -> None:
        """A row index outside the route raises ValueError."""
        with pytest.raises(ValueError, match="row_index"):
            next_item_on_row(jiangsu_route, 4, 0.0, 0.0)
        with pytest.raises(ValueError, match="min_ahead_m"):
            next_item_on_row(jiangsu_route, 0, 0.0, 0.0, min_ahead_m=-1.0)


# --- random convex fields ---------------------------------------------------------------------


def convex_clip(poly: list[tuple[float, float]], point: tuple[float, float],
                normal: tuple[float, float]) -> list[tuple[float, float]]:
    """Sutherland–Hodgman: keep the part of ``poly`` with (x − point)·normal ≥ 0."""
    def side(p: tuple[float, float]) -> float:
        return (p[0] - point[0]) * normal[0] + (p[1] - point[1]) * normal[1]

    out: list[tuple[float, float]] = []
    for a, b in zip(poly, [*poly[1:], poly[0]], strict=True):
        sa, sb = side(a), side(b)
        if sa >= 0:
            out.append(a)
        if (sa >= 0) != (sb >= 0):
            k = sa / (sa - sb)
            out.append((a[0] + k * (b[0] - a[0]), a[1] + k * (b[1] - a[1])))
    return out


def eroded_convex(poly: list[tuple[float, float]], m: float) -> list[tuple[float, float]]:
    """A convex polygon eroded by m is the intersection of its edges' inward offsets."""
    area = sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(poly, [*poly[1:], poly[0]],
                                                         strict=True))
    sign = 1.0 if area > 0 else -1.0
    out = list(poly)
    for a, b in zip(poly, [*poly[1:], poly[0]], strict=True):
        length = math.dist(a, b)
        nrm = (-sign * (b[1] - a[1]) / length, sign * (b[0] - a[0]) / length)
        out = convex_clip(out, (a[0] + m * nrm[0], a[1] + m * nrm[1]), nrm)
        if len(out) < 3:
            return []
    return out


def chord(poly: list[tuple[float, float]], across: tuple[float, float], t: float,
          along: tuple[float, float]) -> tuple[float, float] | None:
    """The ``s`` range of a convex polygon on the line ``p·across = t``."""
    ss = []
    for a, b in zip(poly, [*poly[1:], poly[0]], strict=True):
        ta, tb = a[0] * across[0] + a[1] * across[1], b[0] * across[0] + b[1] * across[1]
        if (ta - t) * (tb - t) <= 0 and ta != tb:
            k = (t - ta) / (tb - ta)
            p = (a[0] + k * (b[0] - a[0]), a[1] + k * (b[1] - a[1]))
            ss.append(p[0] * along[0] + p[1] * along[1])
    return (min(ss), max(ss)) if ss else None


@st.composite
def convex_fields(draw: st.DrawFn) -> tuple[list[tuple[float, float]], float, float, float]:
    k = draw(st.integers(3, 9))
    angles = sorted(draw(st.lists(st.floats(0, 2 * math.pi, exclude_max=True), min_size=k,
                                  max_size=k, unique=True)))
    a, b = draw(st.floats(15, 150)), draw(st.floats(15, 150))
    rot = draw(st.floats(0, math.pi))
    cx, cy = draw(st.floats(-50, 50)), draw(st.floats(-50, 50))
    pts = [(cx + a * math.cos(t) * math.cos(rot) - b * math.sin(t) * math.sin(rot),
            cy + a * math.cos(t) * math.sin(rot) + b * math.sin(t) * math.cos(rot))
           for t in angles]
    if draw(st.booleans()):
        pts.reverse()  # either winding
    swath = draw(st.floats(1.0, 12.0))
    heading = draw(st.floats(0.0, 360.0, exclude_max=True))
    margin = draw(st.floats(0.0, 6.0))
    return pts, swath, heading, margin


def signed_area(poly: Pts) -> float:
    return 0.5 * sum(a[0] * b[1] - b[0] * a[1]
                     for a, b in zip(poly, [*poly[1:], poly[0]], strict=True))


class TestConvexProperty:
    @settings(max_examples=150, deadline=None)
    @given(convex_fields())
    def test_rows_are_the_chords_of_the_eroded_field(
        self, case: tuple[list[tuple[float, float]], float, float, float]
    ) -> None:
        """Rows lie ≥ margin inside, parallel to the heading, every swath from half a swath
        inside the eroded field (on the side of the origin), and each row is that eroded
        field's whole chord on its line; no line with a chord ≥ 0.5 m is missing."""
        poly, swath, heading, margin = case
        assume(abs(signed_area(poly)) > 1.0)
        assume(all(math.dist(p, q) > 0.5 for p, q in zip(poly, [*poly[1:], poly[0]],
                                                           strict=True)))
        h = math.radians(heading)
        along, across = (math.cos(h), math.sin(h)), (-math.sin(h), math.cos(h))
        eroded = eroded_convex(poly, margin)
        expected: dict[int, tuple[float, float]] = {}
        if eroded:
            ts = [p[0] * across[0] + p[1] * across[1] for p in eroded]
            lo, hi = min(ts), max(ts)
            assume(abs(0.5 * (lo + hi)) > 1e-3)  # which side is nearer the origin is clear
            low = 0.5 * (lo + hi) >= 0.0
            first, step = (lo + swath / 2, swath) if low else (hi - swath / 2, -swath)
            k = 0
            while lo - 1e-9 <= first + k * step <= hi + 1e-9 and hi - lo >= swath:
                c = chord(eroded, across, first + k * step, along)
                if c is not None:
                    expected[k] = c
                k += 1
        clear = {k for k, c in expected.items() if c[1] - c[0] > 0.5 + 1e-6}
        unclear = {k for k, c in expected.items() if abs(c[1] - c[0] - 0.5) <= 1e-6}
        try:
            rows = plan_rows(poly, swath_width_m=swath, row_heading_deg=heading,
                             headland_margin_m=margin, min_row_length_m=0.5)
        except CoverageError:
            assert not clear  # refused only when no row of 0.5 m fits
            return
        lines = [r.line for r in rows]
        assert len(set(lines)) == len(lines)  # a convex field never splits a row
        assert clear <= set(lines) <= clear | unclear
        for r in rows:
            d = r.direction
            assert abs(d[0] * across[0] + d[1] * across[1]) < 1e-9  # parallel to the heading
            t = r.start_ned[0] * across[0] + r.start_ned[1] * across[1]
            assert t == pytest.approx(first + r.line * step, abs=1e-6)  # spaced by the swath
            s0 = r.start_ned[0] * along[0] + r.start_ned[1] * along[1]
            s1 = r.end_ned[0] * along[0] + r.end_ned[1] * along[1]
            assert (min(s0, s1), max(s0, s1)) == pytest.approx(expected[r.line], abs=1e-5)
            for p in leg_samples(r.start_ned, r.end_ned, step=max(r.length_m / 20, 0.05)):
                assert winding_inside(p, poly) or edge_distance(p, poly) < EPS  # margin 0
                assert edge_distance(p, poly) >= margin - EPS
        # Boustrophedon: each row is flown opposite to the one before, the first along.
        assert rows[0].direction == pytest.approx(along)
        for a, b in itertools.pairwise(rows):
            assert a.direction[0] * b.direction[0] + a.direction[1] * b.direction[1] == (
                pytest.approx(-1.0))


# --- concave field and exclusion zones ----------------------------------------------------------


def segment_distance(p0: tuple[float, float], p1: tuple[float, float],
                     a: tuple[float, float], b: tuple[float, float]) -> float:
    """Distance between two closed segments: 0 if they cross, else the nearest endpoint."""
    def orient(o: tuple[float, float], u: tuple[float, float], v: tuple[float, float]) -> float:
        return (u[0] - o[0]) * (v[1] - o[1]) - (u[1] - o[1]) * (v[0] - o[0])

    if orient(a, b, p0) * orient(a, b, p1) < 0 and orient(p0, p1, a) * orient(p0, p1, b) < 0:
        return 0.0
    return min(edge_distance(p0, [a, b]), edge_distance(p1, [a, b]),
               edge_distance(a, [p0, p1]), edge_distance(b, [p0, p1]))


def assert_route_keeps_clear(route: Route, boundary: Pts, zones: Sequence[Pts], margin: float
                             ) -> None:
    """Every waypoint and leg stays inside the field and outside the zones by ``margin``; the
    legs between home and the first and last rows by min(margin, home's own clearance)."""
    pts = route_ne(route)
    home_clear = min([edge_distance(pts[0], boundary),
                      *(edge_distance(pts[0], z) for z in zones)])
    kinds = [w.kind for w in route.waypoints]
    first = kinds.index("row_start")
    last = len(kinds) - 1 - kinds[::-1].index("row_end")
    for k, (a, b) in enumerate(itertools.pairwise(pts)):
        leg_margin = margin if first <= k < last else min(margin, home_clear)
        for p in (a, b, ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)):
            assert winding_inside(p, boundary) or edge_distance(p, boundary) < EPS
            assert all(not winding_inside(p, z) or edge_distance(p, z) < EPS for z in zones)
        for poly in (boundary, *zones):
            for e0, e1 in zip(poly, [*poly[1:], poly[0]], strict=True):
                assert segment_distance(a, b, e0, e1) >= leg_margin - EPS, (k, a, b)


StarCase = tuple[list[tuple[float, float]], list[list[tuple[float, float]]], float, float, float]


@st.composite
def star_fields(draw: st.DrawFn) -> StarCase:
    """Star-shaped (so simple, often concave) fields round the origin, with 0-2 zones."""
    gaps = draw(st.lists(st.floats(0.2, 1.5), min_size=5, max_size=11))
    total = sum(gaps)
    assume(max(gaps) / total * 2 * math.pi < 0.9 * math.pi)
    angles = np.cumsum(gaps) / total * 2 * math.pi
    radii = draw(st.lists(st.floats(15, 80), min_size=len(gaps), max_size=len(gaps)))
    poly = [(r * math.cos(a), r * math.sin(a)) for r, a in zip(radii, angles, strict=True)]
    zones = []
    for _ in range(draw(st.integers(0, 2))):
        cn, ce = draw(st.floats(-25, 25)), draw(st.floats(-25, 25))
        size = draw(st.floats(1.5, 6))
        assume(math.hypot(cn, ce) > 2.5 * size)  # keep the take-off (origin) clear
        zones.append([(cn - size, ce - size), (cn - size, ce + 0.7 * size),
                      (cn + 0.6 * size, ce + size), (cn + size, ce - 0.5 * size)])
    return (poly, zones, draw(st.floats(2.0, 8.0)), draw(st.floats(0.0, 360.0)),
            draw(st.floats(0.0, 3.0)))


class TestConcaveProperty:
    @settings(max_examples=40, deadline=None)
    @given(star_fields())
    def test_route_keeps_the_margin_everywhere(self, case: StarCase) -> None:
        """On concave fields with zones every leg, turns and detours included, keeps the
        margin from the outline and the zones, or the field is refused as split."""
        poly, zones, swath, heading, margin = case
        field = spec(poly, zones_ne=zones, swath_width_m=swath, row_heading_deg=heading,
                     headland_margin_m=margin)
        try:
            route = plan_route(field, acceptance_radius_m=0.3)
        except CoverageError as err:
            refused = str(err)
        else:
            refused = ""
        if refused:
            assert any(why in refused for why in ("split", "no row", "wider")), refused
            return
        assert_route_keeps_clear(route, poly, zones, margin)
        sprayed = [w for w in route.waypoints if w.spray_on_after]
        assert all(w.kind in ("row_start", "row") for w in sprayed)


class TestLShapedField:
    def test_rows_across_the_notch_split(self) -> None:
        """At 135° the lines cross the L's notch: some line gives two rows, all inside."""
        rows = plan_rows(L_SHAPE, swath_width_m=3.0, row_heading_deg=135.0,
                         headland_margin_m=1.0)
        per_line: dict[int, list[Row]] = {}
        for r in rows:
            per_line.setdefault(r.line, []).append(r)
        assert any(len(v) == 2 for v in per_line.values())
        for r in rows:
            for p in leg_samples(r.start_ned, r.end_ned):
                assert winding_inside(p, L_SHAPE)
                assert edge_distance(p, L_SHAPE) >= 1.0 - EPS
        # Segments of one line are flown in the line's direction, one after the other.
        for segs in per_line.values():
            for a, b in itertools.pairwise(segs):
                assert b.index == a.index + 1
                gap = (b.start_ned[0] - a.end_ned[0], b.start_ned[1] - a.end_ned[1])
                assert gap[0] * a.direction[0] + gap[1] * a.direction[1] > 0

    def test_axis_aligned_rows_do_not_split(self) -> None:
        """An L is monotone along its legs: north-south rows are never split."""
        rows = plan_rows(L_SHAPE, swath_width_m=3.0, row_heading_deg=0.0,
                         headland_margin_m=1.0)
        assert len({r.line for r in rows}) == len(rows)

    def test_transits_stay_inside_the_l(self) -> None:
        """Turns and the jump across the notch keep the margin from the L's outline."""
        route = plan_route(spec(L_SHAPE, (5.0, 5.0), row_heading_deg=135.0,
                                swath_width_m=3.0, headland_margin_m=1.0),
                           acceptance_radius_m=0.5)
        assert_route_keeps_clear(route, L_SHAPE, (), 1.0)
        # A jump across the notch is not a straight line: it bends round the inner corner.
        splits = [(a, b) for a, b in itertools.pairwise(route.rows) if a.line == b.line]
        assert splits
        for a, b in splits:
            between = route.waypoints[route.items_on_row(a.index)[-1] + 1:
                                      route.items_on_row(b.index)[0]]
            assert between
            assert all(w.kind == "transit" and not w.spray_on_after for w in between)


@pytest.fixture(scope="module")
def zone_route() -> Route:
    return plan_route(spec(RECT, zones_ne=[MIDDLE_ZONE]), acceptance_radius_m=0.5)


class TestExclusionZone:
    def test_rows_through_the_zone_are_split(self, zone_route: Route) -> None:
        """The two lines crossing the 6 m zone give two rows each, ending 2 m from it."""
        crossing = [r for r in zone_route.rows if abs(r.start_ned[0]) < 3.0]
        assert len(crossing) == 4
        for r in crossing:
            ends = sorted([r.start_ned[1], r.end_ned[1]])
            assert ends[1] == pytest.approx(-52.0, abs=1e-6) or ends[0] == pytest.approx(
                -38.0, abs=1e-6)

    def test_no_waypoint_or_leg_comes_near_the_zone(self, zone_route: Route) -> None:
        """Every waypoint and leg keeps the 2 m margin from the zone and the boundary."""
        assert_route_keeps_clear(zone_route, RECT, [MIDDLE_ZONE], 2.0)

    def test_pump_is_off_across_the_zone(self, zone_route: Route) -> None:
        """Between the two rows of a line through the zone, every leg has the pump off and
        the path goes round the zone (outside its north–south band)."""
        r = zone_route
        pairs = [(a, b) for a, b in zip(r.rows, r.rows[1:], strict=False) if a.line == b.line]
        assert len(pairs) == 2
        for a, b in pairs:
            end = r.items_on_row(a.index)[-1]
            start = r.items_on_row(b.index)[0]
            assert all(not w.spray_on_after for w in r.waypoints[end:start])
            detour = r.waypoints[end + 1:start]
            assert detour
            assert all(w.kind == "transit" for w in detour)
            assert max(abs(w.north) for w in detour) >= 3.0 + 2.0 - EPS

    def test_zone_across_the_whole_field_is_refused(self) -> None:
        """A zone cutting the field in two leaves no transit: CoverageError says so."""
        wall = [(-12.0, -50.0), (-12.0, -45.0), (12.0, -45.0), (12.0, -50.0)]
        with pytest.raises(CoverageError, match="split"):
            plan_route(spec(RECT, zones_ne=[wall]), acceptance_radius_m=0.5)

    def test_takeoff_near_a_zone_keeps_its_own_clearance(self) -> None:
        """A take-off 1 m from a zone flies its first leg 1 m clear, not through it."""
        zone = [(-3.0, -6.0), (-3.0, -1.0), (3.0, -1.0), (3.0, -6.0)]
        route = plan_route(spec(RECT, zones_ne=[zone]), acceptance_radius_m=0.5)
        first = route_ne(route)[:3]
        for a, b in itertools.pairwise(first):
            for p in leg_samples(a, b):
                assert distance_to(Polygon(tuple(zone)), p[0], p[1]) >= 1.0 - EPS


class TestValidation:
    def test_swath_must_be_positive(self) -> None:
        """swath ≤ 0 is an argument error (ValueError) in both entry points."""
        with pytest.raises(ValueError, match="swath_width_m"):
            plan_rows(RECT, swath_width_m=0.0, row_heading_deg=0.0)
        with pytest.raises(ValueError, match="swath_width_m"):
            plan_route(spec(RECT, swath_width_m=-1.0), acceptance_radius_m=0.5)

    def test_swath_wider_than_the_field(self) -> None:
        """A 30 m swath over the 16 m left inside the margin is refused, naming both."""
        with pytest.raises(CoverageError, match=r"swath_width_m 30 .*\(16\.00 m across"):
            plan_route(spec(RECT, swath_width_m=30.0), acceptance_radius_m=0.5)

    def test_margin_leaves_nothing(self) -> None:
        """A 10 m margin on a 20 m wide field leaves nothing: CoverageError."""
        with pytest.raises(CoverageError, match="headland margin"):
            plan_route(spec(RECT, headland_margin_m=10.5), acceptance_radius_m=0.5)

    def test_takeoff_far_from_the_field(self) -> None:
        """A take-off 10 km from the field is refused with the distance."""
        far = replace(spec(RECT), takeoff=Point(32.29, 119.5))
        with pytest.raises(CoverageError, match=r"take-off point is 10\.\d km"):
            plan_route(far, acceptance_radius_m=0.5)
        assert MAX_TAKEOFF_DISTANCE_M == 5000.0

    def test_takeoff_outside_the_field(self) -> None:
        """A take-off 20 m outside the boundary is refused."""
        with pytest.raises(CoverageError, match="outside the field"):
            plan_route(spec(RECT, (30.0, 0.0)), acceptance_radius_m=0.5)

    def test_mission_options(self, jiangsu: FieldConfig) -> None:
        """A non-positive acceptance radius, or items closer than two radii, are refused."""
        with pytest.raises(ValueError, match="acceptance_radius_m"):
            plan_route(jiangsu, acceptance_radius_m=0.0)
        with pytest.raises(ValueError, match="twice"):
            plan_route(jiangsu, acceptance_radius_m=2.0, row_item_spacing_m=3.0)

    def test_only_row_ends_without_spacing(self, jiangsu: FieldConfig) -> None:
        """row_item_spacing_m=None gives two items per row; transit speed is honoured."""
        route = plan_route(jiangsu, acceptance_radius_m=0.5, row_item_spacing_m=None,
                           transit_speed_mps=5.0)
        assert [i.kind for i in route.items[1:3]] == ["row_start", "row_end"]
        assert len(route.items) == 2 + 2 * len(route.rows)
        assert [i.speed_mps for i in route.items[:3]] == [5.0, 2.0, 5.0]

    def test_repeated_vertex_and_zero_row_length(self) -> None:
        """A repeated vertex and a zero minimum row length are argument errors."""
        with pytest.raises(ValueError, match="repeats vertex 0"):
            plan_rows([*RECT[:2], RECT[0], *RECT[2:]], swath_width_m=2.0, row_heading_deg=0.0)
        with pytest.raises(ValueError, match="min_row_length_m"):
            plan_rows(RECT, swath_width_m=2.0, row_heading_deg=0.0, min_row_length_m=0.0)

    def test_self_intersecting_boundary(self) -> None:
        """A bow-tie boundary is an argument error naming the defect."""
        bowtie = [(0.0, 0.0), (10.0, 10.0), (10.0, 0.0), (0.0, 10.0)]
        with pytest.raises(ValueError, match="self-intersecting"):
            plan_rows(bowtie, swath_width_m=2.0, row_heading_deg=0.0)


def test_row_along_across() -> None:
    """Along from the row's start, across positive to the right of the flying direction."""
    west = Row(0, 0, (2.0, 10.0), (2.0, -30.0))  # flown westwards: north is to the right
    assert west.along_across(3.0, 4.0) == pytest.approx((6.0, 1.0))
    assert west.along_across(2.0, 12.0) == pytest.approx((-2.0, 0.0))
