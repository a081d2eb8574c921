"""avoidd.flight.avoidance: frames, detour records, and a manoeuvre with PX4's origin elsewhere."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from avoidd.config import load_vehicle
from avoidd.flight import Vehicle
from avoidd.flight.avoidance import AvoidanceExecutor, DetourRecord, Frames, _FlyArgs
from avoidd.flight.spray_run import RunState, SprayRun, plan_spray_route
from avoidd.planning.geo import LocalFrame
from avoidd.planning.raster import Circle
from sitl.vehicle.harness import SimVehicle
from tests.test_spray_run import HOME, SPEED, row_point, small_field

ROOT = Path(__file__).resolve().parent.parent


class TestFrames:
    def test_route_and_px4_frames_convert_through_latlon(self) -> None:
        """Origins 300 m apart: the route origin lands at the offset, and back exactly."""
        route = LocalFrame(HOME[0], HOME[1])
        lat, lon, _ = route.to_geodetic(-200.0, 224.0)
        frames = Frames(route, LocalFrame(lat, lon, 20.0))
        n, e = frames.route_to_px4(0.0, 0.0)
        assert (n, e) == pytest.approx((200.0, -224.0), abs=0.01)
        for p in [(0.0, 0.0), (12.5, -40.0), (-3.0, 7.0)]:
            assert frames.px4_to_route(*frames.route_to_px4(*p)) == pytest.approx(p, abs=1e-6)

    def test_frames_are_not_a_pure_translation(self) -> None:
        """Far apart, the two projections differ by more than a shift (meridian convergence)."""
        route = LocalFrame(HOME[0], HOME[1])
        lat, lon, _ = route.to_geodetic(0.0, 5000.0)
        frames = Frames(route, LocalFrame(lat, lon))
        a, b = frames.route_to_px4(0.0, 0.0), frames.route_to_px4(100.0, 0.0)
        shift = (b[0] - a[0], b[1] - a[1])
        assert abs(shift[1]) > 1e-3  # north in one frame is not north in the other
        assert math.hypot(*shift) == pytest.approx(100.0, abs=0.01)


class TestDetourRecord:
    def test_offset_and_length(self) -> None:
        """Offset is the largest distance of a flown sample from the planned polyline."""
        rec = DetourRecord(0, (0.0, 0.0), [])
        rec.planned_ne = [(0.0, 0.0), (0.0, 10.0), (5.0, 10.0)]
        rec.flown_ne = [(0.0, 0.0), (0.3, 5.0), (1.0, 10.4), (5.0, 10.0)]
        assert rec.max_offset_m == pytest.approx(0.4)
        assert rec.flown_length_m == pytest.approx(
            math.dist((0, 0), (0.3, 5)) + math.dist((0.3, 5), (1, 10.4))
            + math.dist((1, 10.4), (5, 10)))
        assert rec.max_offset_at_ne == (1.0, 10.4)
        doc = rec.as_dict()
        assert doc["max_offset_m"] == pytest.approx(0.4)
        assert doc["max_offset_at_ne"] == [1.0, 10.4]
        empty = DetourRecord(0, (0.0, 0.0), []).as_dict()
        assert empty["max_offset_m"] is None
        assert empty["max_offset_at_ne"] is None

    def test_offset_behind_the_start_is_measured_across_the_first_leg(self) -> None:
        """A detour from motion starts where the vehicle will be: samples behind the start
        on the line it came along are lag, not offset; beside that line they count."""
        rec = DetourRecord(0, (0.0, 0.0), [])
        rec.planned_ne = [(0.0, 0.0), (0.0, 10.0)]
        rec.flown_ne = [(0.0, -0.8), (0.1, 5.0)]
        assert rec.max_offset_m == pytest.approx(0.1)
        rec.flown_ne = [(0.3, -0.8), (0.1, 5.0)]
        assert rec.max_offset_m == pytest.approx(0.3)


class TestPreparedDetour:
    """A detour planned ahead is flown only while it is still good (_check_prepared)."""

    @staticmethod
    def setup() -> tuple[AvoidanceExecutor, _FlyArgs, list[Circle], tuple[float, float]]:
        cfg = load_vehicle(ROOT / "configs" / "vehicle.toml")
        field = small_field(length_m=60.0)
        route = plan_spray_route(field, cfg)
        frames = Frames(route.frame, route.frame)
        ex = AvoidanceExecutor(Vehicle("udpin://0.0.0.0:1"), route, cfg, frames,
                               field_cfg=field)
        pole = Circle(*row_point(route, 0, 30.0), 0.3)

        async def rejoin(_ne: tuple[float, float]) -> None:
            raise AssertionError

        fly = _FlyArgs(route.rows[0], [pole], 2.0, rejoin, 1.0, 0.2, 8.0, 6.0)
        return ex, fly, [pole], row_point(route, 0, 18.0)

    def test_good_when_ahead_and_clear(self) -> None:
        ex, fly, obstacles, start = self.setup()
        detour = ex._plan(start, fly.row, obstacles, escape=False)
        here = row_point(ex._route, 0, 17.0)
        assert ex._check_prepared(detour, here, row_point(ex._route, 0, 17.6), fly) is detour

    def test_stale_when_passed_or_beside_its_start(self) -> None:
        """Past the start by more than PREPARED_PAST_M (a few decimetres are a trigger a
        tick late: still good), or beside it: plan again."""
        ex, fly, obstacles, start = self.setup()
        detour = ex._plan(start, fly.row, obstacles, escape=False)
        here = row_point(ex._route, 0, 17.8)
        assert ex._check_prepared(detour, here, row_point(ex._route, 0, 18.3), fly) is detour
        assert ex._check_prepared(detour, here, row_point(ex._route, 0, 18.6), fly) is None
        beside = (start[0] + 0.8, start[1])  # rows run east-west: 0.8 m across
        assert ex._check_prepared(detour, here, beside, fly) is None

    def test_stale_when_the_obstacles_changed(self) -> None:
        """The tracker refined the pole to a 3 m crown, or confirmed a second obstacle on the
        prepared path: plan again."""
        ex, fly, obstacles, start = self.setup()
        detour = ex._plan(start, fly.row, obstacles, escape=False)
        here, ahead = row_point(ex._route, 0, 17.0), row_point(ex._route, 0, 17.6)
        pole = obstacles[0]
        wider = dataclasses.replace(fly, obstacles=[Circle(pole.x, pole.y, 1.5)])
        assert ex._check_prepared(detour, here, ahead, wider) is None
        apex = max(detour.waypoints_ne, key=lambda p: abs(p[0] - pole.x))
        second = dataclasses.replace(fly, obstacles=[pole, Circle(apex[0], apex[1], 0.3)])
        assert ex._check_prepared(detour, here, ahead, second) is None
        assert ex._check_prepared(detour, here, ahead, fly) is detour


@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(60)
async def test_detour_with_px4_origin_away_from_the_takeoff_point() -> None:
    """PX4 boots (EKF origin) 6 m from the field's take-off point: setpoints converted through
    lat/lon still fly the planned detour (truth clearance ≥ safety radius) and rejoin."""
    cfg = load_vehicle(ROOT / "configs" / "vehicle.toml")
    field = small_field()
    route = plan_spray_route(field, cfg)
    route_frame = LocalFrame(HOME[0], HOME[1])
    boot_lat, boot_lon, _ = route_frame.to_geodetic(4.0, -4.5)
    north, east = row_point(route, 1, 16.0)
    # Simulator obstacles are in its own NED (about the boot point).
    sim_n, sim_e = north - 4.0, east + 4.5
    with SimVehicle(speed_factor=SPEED, seed=11, home=(boot_lat, boot_lon, HOME[2]),
                    extra_args=[f"--obstacle={sim_n},{sim_e},0.3"]) as sim:
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            run = SprayRun(v, route, cfg, field_cfg=field, time_scale=SPEED)
            await run.report_obstacle(north, east, 0.6)
            result = await run.run()
        truth = await sim.wait_for_async(lambda s: not s["armed"], 5.0, "disarmed")
    assert result.state is RunState.DONE, result.reason
    (detour,) = result.detours
    assert detour.row_index == 1
    assert truth["obstacles"][0]["min_distance_m"] >= run.metrics.safety_radius_m
    assert detour.max_offset_m < 1.0
    assert result.rows_completed == [0, 1]
