"""Tests for avoidd.planning.detour: the avoidance detour around obstacles back onto the row."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from avoidd.errors import NoPathError
from avoidd.planning import Circle, Row, inflation_m
from avoidd.planning.detour import _free_leg, detour_conflict, plan_detour, warning_distance_m
from avoidd.planning.raster import GridFrame
from avoidd.planning.trajectory import remainder

INFLATE = inflation_m(1.2, 1.0)  # the paper's 1.2 m wheelbase, 1 m margin: 1.6 m
EAST_ROW = Row(index=0, line=0, start_ned=(0.0, 0.0), end_ned=(0.0, 100.0))  # flown west→east
WEST_ROW = Row(index=1, line=1, start_ned=(4.0, 100.0), end_ned=(4.0, 0.0))
FIELD = [(-10.0, -5.0), (-10.0, 105.0), (14.0, 105.0), (14.0, -5.0)]


def detour(position: tuple[float, float], row: Row, obstacles: list[Circle], **kw: object):  # type: ignore[no-untyped-def]
    args: dict[str, object] = {"resolution_m": 0.25, "extent_m": (30.0, 20.0),
                               "inflation_m": INFLATE, "field_ne": FIELD}
    args.update(kw)
    return plan_detour(position, row, obstacles, **args)  # type: ignore[arg-type]


class TestPlanDetour:
    def test_pole_on_the_row(self) -> None:
        """A pole 3 m ahead on the row: the detour keeps the safety radius and rejoins the row
        past it."""
        pole = Circle(0.0, 23.0, 0.055)  # the paper's 110 mm column
        d = detour((0.0, 20.0), EAST_ROW, [pole])
        assert d.min_clearance_m > INFLATE
        n, e = d.rejoin_ne
        assert abs(n) <= 0.25
        assert e > 23.0 + 0.055 + INFLATE
        assert d.waypoints_ne[0] == pytest.approx((0.0, 20.0), abs=0.25)
        assert 1 <= d.plan.turns <= 6
        assert d.length_m < 2 * (e - 20.0)

    def test_row_flown_westwards(self) -> None:
        """On a row flown west, the rejoin point is further west than the obstacle."""
        d = detour((4.0, 60.0), WEST_ROW, [Circle(4.2, 56.0, 0.3)])
        assert d.rejoin_ne[1] < 56.0 - 0.3 - INFLATE
        assert d.min_clearance_m > INFLATE

    def test_two_obstacles_nine_metres_apart(self) -> None:
        """Scenario C of §2.6: a pole and a tree 9 m apart on the row, passed in one detour."""
        pole, tree = Circle(0.0, 24.0, 0.1), Circle(0.3, 33.0, 1.5)
        d = detour((0.0, 20.0), EAST_ROW, [pole, tree])
        assert d.rejoin_ne[1] > 33.0 + 1.5 + INFLATE
        assert d.min_clearance_m > INFLATE

    @pytest.mark.parametrize("pole_east", [24.0, 26.5])
    def test_gentle_rejoin(self, pole_east: float) -> None:
        """With ``rejoin_angle_deg`` the last leg meets the row at no more than that angle
        (the shortest path comes back at 45°), still clear of the inflated obstacle, the
        rejoin point moved down the row to make it so."""
        pole = Circle(0.0, pole_east, 0.15)
        steep = detour((0.0, 14.0), EAST_ROW, [pole])
        gentle = detour((0.0, 14.0), EAST_ROW, [pole], rejoin_angle_deg=20.0)

        def last_angle(d: object) -> float:
            (n0, e0), (n1, e1) = d.waypoints_ne[-2], d.waypoints_ne[-1]  # type: ignore[attr-defined]
            return math.degrees(math.atan2(abs(n1 - n0), abs(e1 - e0)))

        assert last_angle(steep) > 30.0
        assert last_angle(gentle) <= 20.0 + 1e-6
        assert gentle.rejoin_ne[0] == pytest.approx(0.0, abs=1e-9)  # on the row line
        assert gentle.rejoin_ne[1] > steep.rejoin_ne[1]
        assert gentle.rejoin_along_m == pytest.approx(gentle.rejoin_ne[1])
        assert gentle.min_clearance_m > INFLATE
        assert gentle.waypoints_ne[:2] == steep.waypoints_ne[:2]

    def test_gentle_rejoin_reaches_past_the_grid(self) -> None:
        """The obstacle near the grid's far edge (30 m ahead): the 20° leg back ends beyond
        the grid (the closed loop's steep 58° rejoin overshot 1.1 m at 3 m/s), checked
        against the obstacles there geometrically; one beside that leg keeps it off."""
        pole = Circle(0.0, 26.0, 0.15)
        gentle = detour((0.0, 0.0), EAST_ROW, [pole], rejoin_angle_deg=20.0)
        (n0, e0), (n1, e1) = gentle.waypoints_ne[-2:]
        assert math.degrees(math.atan2(abs(n1 - n0), abs(e1 - e0))) <= 20.0 + 1e-6
        assert gentle.rejoin_along_m > 30.0
        assert gentle.min_clearance_m > INFLATE
        # An obstacle off the row's corridor (2.3 m aside) but within the inflation of that
        # leg, beyond the grid: the leg is refused, the rejoin stays clear of it.
        beside = Circle(math.copysign(2.3, n0), 30.5, 0.2)
        kept = detour((0.0, 0.0), EAST_ROW, [pole, beside], rejoin_angle_deg=20.0)
        seg = np.array(kept.waypoints_ne)
        fine = np.concatenate([np.linspace(a, b, 200) for a, b in itertools.pairwise(seg)])
        assert min(math.dist(p, (beside.x, beside.y)) - beside.radius_m
                   for p in fine) > INFLATE

    def test_a_leg_beyond_the_grid_is_checked_against_field_and_zones(self) -> None:
        """Past the grid's edge a leg is measured geometrically: it must keep a cell's width
        inside the field and the inflation from an exclusion zone, at every point."""
        frame = GridFrame(0.0, 0.0, 0.25, 20, 20)  # 5 m × 5 m; the leg runs on to 12 m
        blocked = np.zeros((20, 20), dtype=np.bool_)
        a, b = (2.0, 2.0), (12.0, 2.0)
        field = [(-1.0, -1.0), (-1.0, 6.0), (20.0, 6.0), (20.0, -1.0)]
        assert _free_leg(frame, blocked, a, b, [], 1.0, field, [])
        short = [(-1.0, -1.0), (-1.0, 6.0), (11.9, 6.0), (11.9, -1.0)]  # b a cell from its edge
        assert not _free_leg(frame, blocked, a, b, [], 1.0, short, [])
        zone = [(9.0, 3.5), (10.0, 3.5), (10.0, 4.5)]  # 1.5 m aside of the leg's far part
        assert _free_leg(frame, blocked, a, b, [], 1.0, field, [zone])
        assert not _free_leg(frame, blocked, a, b, [], 2.0, field, [zone])
        assert not _free_leg(frame, blocked, a, b, [Circle(10.0, 3.0, 0.2)], 1.0, field, [])

    def test_gentle_rejoin_kept_steep_when_the_row_ends(self) -> None:
        """No room down the row for a gentle leg (the row ends just past the obstacle): the
        plan is the shortest path's."""
        short = Row(index=0, line=0, start_ned=(0.0, 0.0), end_ned=(0.0, 31.0))
        pole = Circle(0.0, 24.0, 0.15)
        steep = detour((0.0, 14.0), short, [pole])
        gentle = detour((0.0, 14.0), short, [pole], rejoin_angle_deg=5.0)
        assert gentle.waypoints_ne == steep.waypoints_ne
        assert gentle.rejoin_along_m == steep.rejoin_along_m

    def test_stays_inside_the_field(self) -> None:
        """With the row along the field's edge the detour goes round on the inside."""
        field = [(-1.0, -5.0), (-1.0, 105.0), (14.0, 105.0), (14.0, -5.0)]
        d = detour((0.0, 20.0), EAST_ROW, [Circle(0.0, 24.0, 0.3)], field_ne=field)
        assert all(n > -1.0 for n, _ in d.waypoints_ne)
        assert min(n for n, _ in d.waypoints_ne) >= -1.0 + 0.25

    def test_vehicle_inside_the_safety_radius(self) -> None:
        """Already within the inflated obstacle: no path, with the reason."""
        with pytest.raises(NoPathError, match="inside an obstacle's safety radius"):
            detour((0.0, 20.0), EAST_ROW, [Circle(0.0, 21.0, 0.1)])

    def test_wall_across_the_field(self) -> None:
        """An obstacle spanning the field leaves no way round: no path."""
        with pytest.raises(NoPathError):
            detour((0.0, 20.0), EAST_ROW, [Circle(2.0, 25.0, 12.5)])

    def test_no_rejoin_point_within_the_grid(self) -> None:
        """Obstacles covering the row to the grid's far edge leave no rejoin point."""
        wall = [Circle(0.0, e, 0.5) for e in np.arange(24.0, 60.0, 1.0)]
        with pytest.raises(NoPathError, match="no free rejoin point"):
            detour((0.0, 20.0), EAST_ROW, wall)

    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(ahead=st.floats(4.5, 12.0), offset=st.floats(-1.0, 1.0),
           radius=st.floats(0.05, 1.5), heading=st.floats(0.0, 360.0))
    def test_clearance_property(self, ahead: float, offset: float, radius: float,
                                heading: float) -> None:
        """For any row heading and an obstacle ahead near the row, the planned detour keeps
        more than the safety radius from the obstacle's surface at every point."""
        h = math.radians(heading)
        d_ne = (math.cos(h), math.sin(h))
        row = Row(0, 0, (0.0, 0.0), (100 * d_ne[0], 100 * d_ne[1]))
        left = (-d_ne[1], d_ne[0])
        pos = (10 * d_ne[0], 10 * d_ne[1])
        centre = (pos[0] + (ahead + radius) * d_ne[0] + offset * left[0],
                  pos[1] + (ahead + radius) * d_ne[1] + offset * left[1])
        d = plan_detour(pos, row, [Circle(*centre, radius)], resolution_m=0.25,
                        extent_m=(30.0, 20.0), inflation_m=INFLATE)
        assert d.min_clearance_m > INFLATE
        along = (d.rejoin_ne[0] * d_ne[0] + d.rejoin_ne[1] * d_ne[1])
        assert along > 10 + ahead + 2 * radius


class TestWarningDistance:
    def test_grows_with_speed(self) -> None:
        """v·t + d_stop + clearance, with the paper's 3 m floor holding at low speed."""
        kw = {"latency_s": 0.2, "clearance_m": INFLATE, "minimum_m": 3.0}
        assert warning_distance_m(1.0, stop_distance_m=1.0, **kw) == 3.0
        assert warning_distance_m(3.0, stop_distance_m=4.8, **kw) == pytest.approx(
            0.6 + 4.8 + INFLATE)


class TestWayOut:
    def test_stopped_inside_the_inflation_leads_away_first(self) -> None:
        """Stopped 1.5 m from a pole's surface (inside the 2.1 m planning inflation and the
        1.6 m safety radius, outside the 0.6 m rotor reach): the first leg leads straight
        away with growing clearance, then the detour goes round and rejoins past the pole."""
        pole = Circle(0.0, 23.0, 0.15)
        start = (0.0, 23.0 - 0.15 - 1.5)
        d = detour(start, EAST_ROW, [pole], inflation_m=2.1, reach_m=0.6)
        assert d.escape_ne is not None
        assert d.waypoints_ne[0] == start
        exit_n, exit_e = d.escape_ne
        assert math.dist(d.escape_ne, (pole.x, pole.y)) - pole.radius_m >= 2.1
        # The way out: clearance never shrinks along the first leg.
        samples = [(start[0] + (exit_n - start[0]) * k / 50,
                    start[1] + (exit_e - start[1]) * k / 50) for k in range(51)]
        c = [math.dist(p, (pole.x, pole.y)) - pole.radius_m for p in samples]
        assert all(b >= a - 0.13 for a, b in itertools.pairwise(c))  # ≤ half a cell
        assert d.rejoin_ne[1] > 23.0 + 0.15 + 2.1
        assert d.min_clearance_m > 2.1

    def test_within_the_rotor_reach_is_no_path(self) -> None:
        """0.5 m from the surface is within the 0.6 m rotor reach: hold, no motion."""
        pole = Circle(0.0, 23.0, 0.15)
        with pytest.raises(NoPathError, match="no straight leg"):
            detour((0.0, 23.0 - 0.15 - 0.5), EAST_ROW, [pole], inflation_m=2.1, reach_m=0.6)

    def test_boxed_in_by_the_field_edge(self) -> None:
        """Between the pole and the field edge with no direction that opens up: no path."""
        field = [(-0.5, -5.0), (-0.5, 105.0), (0.8, 105.0), (0.8, -5.0)]
        pole = Circle(0.0, 23.0, 0.15)
        with pytest.raises(NoPathError):
            detour((0.0, 21.0), EAST_ROW, [pole], inflation_m=2.1, reach_m=0.6, field_ne=field)

    def test_without_reach_the_old_rule_holds(self) -> None:
        """No ``reach_m``: a start inside the inflation is refused outright."""
        with pytest.raises(NoPathError, match="inside an obstacle's safety radius"):
            detour((0.0, 21.3), EAST_ROW, [Circle(0.0, 23.0, 0.15)], inflation_m=2.1)


class TestDetourConflict:
    """detour_conflict: does a detour being flown still hold against what is known now?"""

    def _pole_detour(self):  # type: ignore[no-untyped-def]
        pole = Circle(0.0, 24.0, 0.1)
        return pole, detour((0.0, 14.0), EAST_ROW, [pole], rejoin_angle_deg=20.0)

    def _conflict(self, d, obstacles: list[Circle], clear_past_m: float = 8.0):  # type: ignore[no-untyped-def]
        return detour_conflict(d.waypoints_ne, EAST_ROW, obstacles,
                               rejoin_along_m=d.rejoin_along_m, inflation_m=INFLATE,
                               clear_past_m=clear_past_m, resolution_m=0.25)

    def test_the_plan_holds_against_its_own_obstacle(self) -> None:
        pole, d = self._pole_detour()
        assert self._conflict(d, [pole]) is None

    def test_a_second_obstacle_just_past_the_rejoin_point(self) -> None:
        """Scenario C: the tree, confirmed once in radar reach, 3 m past where the detour
        round the pole rejoins: rejoining would meet it inside the braking distance."""
        pole, d = self._pole_detour()
        tree = Circle(0.0, d.rejoin_along_m + 3.0 + 1.25, 1.25)
        kind, index, metres = self._conflict(d, [pole, tree])
        assert (kind, index) == ("past_rejoin", 1)
        assert metres == pytest.approx(3.0, abs=1e-9)
        # Far enough past the rejoin point (more than the room asked for): no conflict.
        far = Circle(0.0, d.rejoin_along_m + 9.0 + 1.25, 1.25)
        assert self._conflict(d, [pole, far]) is None
        # Off the row's corridor: none either, however close.
        aside = Circle(INFLATE + 1.25 + 0.5, d.rejoin_along_m + 3.0, 1.25)
        assert self._conflict(d, [pole, aside]) is None

    def test_an_obstacle_on_the_path_or_a_wider_one(self) -> None:
        pole, d = self._pole_detour()
        # The turning point farthest from the row: an obstacle there is on the path.
        apex = max(d.waypoints_ne, key=lambda p: abs(p[0]))
        kind, index, metres = self._conflict(d, [pole, Circle(apex[0], apex[1], 0.2)])
        assert (kind, index) == ("path", 1)
        assert metres == 0.0
        # The pole turns out 2 m wide (the plan assumed 0.2 m): the path is now too close.
        kind, index, metres = self._conflict(d, [Circle(0.0, 24.0, 1.0)])
        assert (kind, index) == ("path", 0)
        assert metres < INFLATE

    def test_only_the_rest_of_the_path_counts(self) -> None:
        """An obstacle beside a part already flown is behind the vehicle."""
        pole, d = self._pole_detour()
        first = d.waypoints_ne[0]
        behind = Circle(first[0] + 0.5, first[1], 0.2)
        rest = remainder(list(d.waypoints_ne), 4.0)
        assert detour_conflict(rest, EAST_ROW, [pole, behind], rejoin_along_m=d.rejoin_along_m,
                               inflation_m=INFLATE, clear_past_m=8.0, resolution_m=0.25) is None
        assert self._conflict(d, [pole, behind]) is not None
