"""The pose history (:mod:`avoidd.perception.pose_history`) and the telemetry pose stamps."""

from __future__ import annotations

import math
import time
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from avoidd.flight.state import Attitude, GeoPosition, VehicleState, VelocityNed
from avoidd.flight.vehicle import Vehicle
from avoidd.perception.pose_history import (
    Pose,
    PoseHistory,
    PoseUnavailable,
    pose_from_state,
    shortest_arc_deg,
)
from avoidd.planning.geo import LocalFrame


def angle_between(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def straight(n: int = 11, dt: float = 0.02, v: float = 2.0, heading: float = 270.0,
             with_velocity: bool = True) -> PoseHistory:
    """Flying west at ``v`` from (0, 0), a pose every ``dt`` from t = 10 s."""
    h = PoseHistory()
    for i in range(n):
        t = 10.0 + i * dt
        h.add(Pose(t, 0.0, -v * i * dt, -2.0, heading,
                   (0.0, -v, 0.0) if with_velocity else None))
    return h


class TestInterpolation:
    def test_exact_and_linear_between(self) -> None:
        h = straight()
        assert h.at(10.04).east_m == pytest.approx(-0.08)
        p = h.at(10.05)
        assert (p.t, p.north_m, p.east_m, p.down_m) == pytest.approx((10.05, 0.0, -0.10, -2.0))
        assert p.velocity_ned == pytest.approx((0.0, -2.0, 0.0))
        assert p.heading_deg == pytest.approx(270.0)

    @pytest.mark.parametrize(("a", "b", "mid"), [
        (179.0, 181.0, 180.0), (170.0, -170.0, 180.0), (350.0, 10.0, 0.0), (10.0, 350.0, 0.0),
        (359.0, 1.0, 0.0), (90.0, 90.0, 90.0)])
    def test_heading_takes_the_shorter_arc(self, a: float, b: float, mid: float) -> None:
        """Across ±180° and across 0°/360° the midpoint is on the short side, in [0, 360)."""
        h = PoseHistory()
        h.add(Pose(0.0, 0.0, 0.0, 0.0, a))
        h.add(Pose(0.1, 0.0, 0.0, 0.0, b))
        got = h.at(0.05).heading_deg
        assert 0.0 <= got < 360.0
        assert angle_between(got, mid) == pytest.approx(0.0, abs=1e-9)

    @given(st.floats(-720, 720), st.floats(-720, 720), st.floats(0, 1))
    def test_heading_stays_on_the_shorter_arc(self, a: float, b: float, u: float) -> None:
        """Property: the interpolated heading splits the shorter arc from a to b at u."""
        got = shortest_arc_deg(a, b, u)
        arc = angle_between(a, b)
        assert 0.0 <= got < 360.0
        assert angle_between(a, got) == pytest.approx(u * arc, abs=1e-6)
        assert angle_between(got, b) == pytest.approx((1 - u) * arc, abs=1e-6)

    def test_gap_is_refused(self) -> None:
        """Two poses 1 s apart are a telemetry dropout: no pose between them."""
        h = PoseHistory(max_gap_s=0.5)
        h.add(Pose(0.0, 0.0, 0.0, 0.0, 0.0))
        h.add(Pose(1.0, 2.0, 0.0, 0.0, 0.0))
        with pytest.raises(PoseUnavailable) as info:
            h.at(0.5)
        assert info.value.reason == "gap"
        assert h.at(1.0).north_m == 2.0


class TestOutsideTheWindow:
    def test_newer_extrapolates_with_the_velocity_within_the_bound(self) -> None:
        h = straight()  # newest at t = 10.2, east −0.4
        p = h.at(10.25)
        assert p.east_m == pytest.approx(-0.5)
        assert p.heading_deg == 270.0
        with pytest.raises(PoseUnavailable) as info:
            h.at(10.31)
        assert info.value.reason == "too_new"
        assert "after the newest" in str(info.value)

    def test_older_extrapolates_back_within_the_bound(self) -> None:
        h = straight()
        assert h.at(9.95).east_m == pytest.approx(0.1)
        with pytest.raises(PoseUnavailable) as info:
            h.at(9.8)
        assert info.value.reason == "too_old"

    def test_without_velocity_the_end_poses_give_it(self) -> None:
        h = straight(with_velocity=False)
        assert h.at(10.25).east_m == pytest.approx(-0.5)
        one = PoseHistory()
        one.add(Pose(0.0, 0.0, 0.0, 0.0, 0.0))
        with pytest.raises(PoseUnavailable, match="no velocity"):
            one.at(0.01)
        assert one.at(0.0).north_m == 0.0

    def test_empty(self) -> None:
        with pytest.raises(PoseUnavailable) as info:
            PoseHistory().at(1.0)
        assert info.value.reason == "empty"


class TestBounds:
    def test_horizon_and_size(self) -> None:
        h = PoseHistory(horizon_s=1.0, max_poses=30)
        for i in range(200):
            h.add(Pose(i * 0.02, 0.0, 0.0, 0.0, 0.0))
        assert len(h) == 30
        h2 = PoseHistory(horizon_s=1.0)
        for i in range(200):
            h2.add(Pose(i * 0.02, 0.0, 0.0, 0.0, 0.0))
        assert h2.oldest is not None
        assert h2.newest is not None
        assert h2.newest.t - h2.oldest.t <= 1.0 + 1e-9
        assert len(h2) == 51

    def test_out_of_order_is_refused_and_same_time_replaces(self) -> None:
        h = PoseHistory()
        assert h.add(Pose(1.0, 0.0, 0.0, 0.0, 0.0))
        assert not h.add(Pose(0.5, 9.0, 0.0, 0.0, 0.0))
        assert h.out_of_order == 1
        assert h.add(Pose(1.0, 1.0, 0.0, 0.0, 0.0))
        assert len(h) == 1
        assert h.at(1.0).north_m == 1.0

    def test_bad_values(self) -> None:
        with pytest.raises(ValueError, match="finite"):
            PoseHistory().add(Pose(math.nan, 0.0, 0.0, 0.0, 0.0))
        with pytest.raises(ValueError, match="max_gap_s"):
            PoseHistory(max_gap_s=0.0)


class TestFromTelemetry:
    def test_pose_from_state(self) -> None:
        """Lat/lon through the route frame, down = −altitude above home, stamped."""
        frame = LocalFrame(32.2, 119.5)
        lat, lon, _ = frame.to_geodetic(3.0, -4.0)
        s = VehicleState(position=GeoPosition(lat, lon, 22.0, 2.0), heading_deg=270.0,
                         velocity_ned=VelocityNed(0.0, -2.0, 0.1), position_t_s=5.0)
        p = pose_from_state(s, frame)
        assert p is not None
        assert (p.t, p.north_m, p.east_m, p.down_m, p.heading_deg) == pytest.approx(
            (5.0, 3.0, -4.0, -2.0, 270.0))
        assert p.velocity_ned == (0.0, -2.0, 0.1)
        assert pose_from_state(VehicleState(position=s.position, heading_deg=270.0), frame) \
            is None

    def test_vehicle_stamps_positions_on_arrival(self) -> None:
        """GLOBAL_POSITION and LOCAL_POSITION_NED updates carry time.monotonic() stamps."""
        v = Vehicle("udpin://0.0.0.0:1")
        t0 = time.monotonic()
        v._apply_position(SimpleNamespace(latitude_deg=32.2, longitude_deg=119.5,
                                          absolute_altitude_m=22.0, relative_altitude_m=2.0))
        t1 = time.monotonic()
        v._apply_ned(SimpleNamespace(
            position=SimpleNamespace(north_m=1.0, east_m=2.0, down_m=-2.0),
            velocity=SimpleNamespace(north_m_s=0.0, east_m_s=-2.0, down_m_s=0.0)))
        t2 = time.monotonic()
        s = v.state
        assert s.position_t_s is not None
        assert s.position_ned_t_s is not None
        assert t0 <= s.position_t_s <= t1 <= s.position_ned_t_s <= t2
        assert s.position is not None
        assert s.position.rel_alt_m == 2.0


def _rotation(heading_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Body FRD → NED as the product of the three elementary rotations (3-2-1)."""
    psi, theta, phi = np.radians([heading_deg, pitch_deg, roll_deg])
    rz = np.array([[np.cos(psi), -np.sin(psi), 0], [np.sin(psi), np.cos(psi), 0], [0, 0, 1]])
    ry = np.array([[np.cos(theta), 0, np.sin(theta)], [0, 1, 0],
                   [-np.sin(theta), 0, np.cos(theta)]])
    rx = np.array([[1, 0, 0], [0, np.cos(phi), -np.sin(phi)], [0, np.sin(phi), np.cos(phi)]])
    return rz @ ry @ rx


class TestAttitude:
    """Roll and pitch place body-frame points (the radar is fixed to the body)."""

    @given(st.floats(0.0, 359.0), st.floats(-30.0, 30.0), st.floats(-30.0, 30.0),
           st.tuples(st.floats(-10.0, 10.0), st.floats(-30.0, 30.0), st.floats(-3.0, 3.0)))
    def test_point_matches_the_composed_rotation(self, heading: float, pitch: float,
                                                 roll: float,
                                                 point: tuple[float, float, float]) -> None:
        pose = Pose(0.0, 5.0, -7.0, -2.0, heading, None, roll, pitch)
        x, y, z = point
        ned = _rotation(heading, pitch, roll) @ np.array([y, x, -z])
        n, e, up = pose.point_to_route(x, y, z)
        assert (n, e, up) == pytest.approx((5.0 + ned[0], -7.0 + ned[1], -ned[2]), abs=1e-9)

    def test_level_is_the_heading_rotation(self) -> None:
        pose = Pose(0.0, 1.0, 2.0, -2.0, 270.0)
        n, e, up = pose.point_to_route(0.5, 8.0, -0.14)
        assert (n, e) == pytest.approx(pose.body_to_route(0.5, 8.0))
        assert up == pytest.approx(-0.14)

    def test_nose_down_lowers_what_is_ahead(self) -> None:
        """Pitched 12° nose down (accelerating), a point 3 m along the body's Y is 0.62 m
        lower and 6 cm nearer (horizontally) than with the vehicle level."""
        pose = Pose(0.0, 0.0, 0.0, -1.0, 0.0, None, 0.0, -12.0)
        n, e, up = pose.point_to_route(0.0, 3.0, 0.0)
        assert up == pytest.approx(-3.0 * math.sin(math.radians(12.0)))
        assert n == pytest.approx(3.0 * math.cos(math.radians(12.0)))
        assert e == pytest.approx(0.0)
        # Right wing down (roll +10°): a point to the right is lower.
        rolled = Pose(0.0, 0.0, 0.0, -1.0, 0.0, None, 10.0, 0.0)
        assert rolled.point_to_route(2.0, 0.0, 0.0)[2] == pytest.approx(
            -2.0 * math.sin(math.radians(10.0)))

    def test_interpolated_and_from_state(self) -> None:
        h = PoseHistory()
        h.add(Pose(0.0, 0.0, 0.0, -1.0, 90.0, None, 2.0, -10.0))
        h.add(Pose(0.1, 0.0, 0.2, -1.0, 90.0, None, 4.0, -6.0))
        p = h.at(0.025)
        assert (p.roll_deg, p.pitch_deg) == pytest.approx((2.5, -9.0))
        frame = LocalFrame(32.2, 119.5)
        s = VehicleState(position=GeoPosition(32.2, 119.5, 21.0, 1.0), heading_deg=90.0,
                         position_t_s=1.0, attitude=Attitude(3.0, -11.0))
        pose = pose_from_state(s, frame)
        assert pose is not None
        assert (pose.roll_deg, pose.pitch_deg) == (3.0, -11.0)
        level = pose_from_state(VehicleState(position=s.position, heading_deg=90.0,
                                             position_t_s=1.0), frame)
        assert level is not None
        assert (level.roll_deg, level.pitch_deg) == (0.0, 0.0)

    def test_vehicle_applies_attitude_and_skips_nan(self) -> None:
        v = Vehicle("udpin://0.0.0.0:1")
        v._apply_attitude(SimpleNamespace(roll_deg=1.5, pitch_deg=-8.0, yaw_deg=270.0))
        assert v.state.attitude == Attitude(1.5, -8.0)
        v._apply_attitude(SimpleNamespace(roll_deg=math.nan, pitch_deg=0.0, yaw_deg=0.0))
        assert v.state.attitude == Attitude(1.5, -8.0)
