"""Tests for avoidd.planning.trajectory: flying a polyline with a carrot and feed-forward."""

from __future__ import annotations

import math

import pytest

from avoidd.planning.trajectory import PathTracker, extend

L_PATH = [(0.0, 0.0), (0.0, 10.0), (5.0, 10.0)]  # east 10 m, then a 90° left turn north 5 m


class TestPathTracker:
    def test_carrot_is_ahead_on_the_path(self) -> None:
        """On the path, the setpoint is ``lead_m`` ahead and the feed-forward along it."""
        t = PathTracker(L_PATH, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                        end_speed_mps=2.0, lead_m=0.5)
        c = t.command((0.0, 4.0))
        assert c.position == pytest.approx((0.0, 4.5))
        assert c.velocity == pytest.approx((0.0, 2.0))
        assert c.cross_track_m == pytest.approx(0.0)
        assert not c.done

    def test_off_the_path_the_setpoint_pulls_back(self) -> None:
        """A vehicle 0.7 m beside the path (PX4's hold offset) still makes progress: the
        setpoint is on the path, never a turning point it must first come within 0.5 m of."""
        t = PathTracker(L_PATH, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                        lead_m=0.3)
        t.command((0.7, 3.0))
        c = t.command((0.7, 6.0))
        assert c.position == pytest.approx((0.0, 6.3))
        assert c.cross_track_m == pytest.approx(0.7)
        assert c.progress_m == pytest.approx(6.0)

    def test_slows_for_a_corner_and_from_a_stop(self) -> None:
        """Speed rises from the start speed at ``accel``, falls to cruise·max(f, cos θ) at a
        corner of θ, and reaches the end speed at the end."""
        t = PathTracker(L_PATH, cruise_mps=3.0, accel_mps2=1.0, start_speed_mps=0.0,
                        end_speed_mps=1.0, min_corner_fraction=0.25)
        assert t.speed_at(0.0) == 0.0
        assert t.speed_at(2.0) == pytest.approx(2.0)  # √(2·1·2)
        assert t.speed_at(10.0) == pytest.approx(0.75)  # 90°: the 0.25 floor
        assert t.speed_at(8.0) == pytest.approx(math.sqrt(0.75**2 + 4.0))
        assert t.speed_at(15.0) == pytest.approx(1.0)

    def test_corner_overshoot_limits_the_corner_speed(self) -> None:
        """With ``corner_overshoot_m`` a turn of θ is taken at no more than
        overshoot / (response · sin θ): 0.25 / (0.6 · sin 60°) = 0.48 m/s at a 60° corner and
        2.4 m/s at a 10° one (cruise · cos θ alone would be 2.95 m/s)."""
        sharp = [(0.0, 0.0), (0.0, 10.0), (10 * math.sin(math.radians(60)),
                                            10.0 + 10 * math.cos(math.radians(60)))]
        gentle = [(0.0, 0.0), (0.0, 10.0), (10 * math.sin(math.radians(10)),
                                             10.0 + 10 * math.cos(math.radians(10)))]
        for pts, expected in ((sharp, 0.25 / (0.6 * math.sin(math.radians(60)))),
                              (gentle, 0.25 / (0.6 * math.sin(math.radians(10))))):
            t = PathTracker(pts, cruise_mps=3.0, accel_mps2=1.5, start_speed_mps=3.0,
                            end_speed_mps=3.0, corner_overshoot_m=0.25, response_s=0.6)
            assert t.speed_at(10.0) == pytest.approx(expected)
            plain = PathTracker(pts, cruise_mps=3.0, accel_mps2=1.5, start_speed_mps=3.0,
                                end_speed_mps=3.0)
            assert t.speed_at(10.0) <= plain.speed_at(10.0) + 1e-12

    def test_a_slow_down_is_commanded_early_not_a_speed_up(self) -> None:
        """With ``anticipate_s`` the speed sent before a corner is the profile's that much
        flight time further on (PX4 follows a falling speed late); from a stop it is not."""
        kw = {"cruise_mps": 4.0, "accel_mps2": 1.5, "start_speed_mps": 4.0,
              "end_speed_mps": 4.0, "lead_m": 0.3}
        plain = PathTracker(L_PATH, **kw)
        early = PathTracker(L_PATH, anticipate_s=1.0, **kw)
        c_plain, c_early = plain.command((0.0, 5.0)), early.command((0.0, 5.0))
        v = plain.speed_at(5.3)
        assert math.hypot(*c_plain.velocity) == pytest.approx(v)
        assert math.hypot(*c_early.velocity) == pytest.approx(plain.speed_at(5.3 + v))
        assert math.hypot(*c_early.velocity) < v
        # Speeding up from a stop: the same speed as without anticipation.
        kw["start_speed_mps"] = 0.0
        start_plain = PathTracker(L_PATH, **kw).command((0.0, 0.5))
        start_early = PathTracker(L_PATH, anticipate_s=1.0, **kw).command((0.0, 0.5))
        assert start_early.velocity == pytest.approx(start_plain.velocity)

    def test_the_anticipated_slow_down_holds_over_the_corner(self) -> None:
        """The speed sent is the lowest over the whole anticipation window: once the window
        passes over a corner the profile at its far end rises again, but the vehicle has yet
        to reach the corner (two close corners of a detour, at 3 m/s)."""
        pts = [(-1.81, -29.76), (-2.0, -31.5), (2.5, -49.0), (2.5, -50.75), (-2.0, -63.11)]
        t = PathTracker(extend(pts, (0.0, -1.0), 5.0), cruise_mps=3.0, accel_mps2=1.5,
                        start_speed_mps=3.0, end_speed_mps=3.0, lead_m=0.3,
                        corner_overshoot_m=0.25, response_s=1.0, anticipate_s=1.0)
        corner_s = t._cum[3]
        corner_v = t.speed_at(corner_s)
        for k in range(int(corner_s / 0.05)):
            s = 0.05 * k  # flown along the path, the last metre before the corner checked
            c = t.command(t.point_at(s)[0])
            if s >= corner_s - 1.0:
                assert math.hypot(*c.velocity) <= corner_v + 1e-9
        assert t.lowest_speed(corner_s - 1.0, corner_s + 1.0) == pytest.approx(corner_v)
        assert t.lowest_speed(5.0, 6.0) == pytest.approx(t.speed_at(6.0))  # falling: far end

    def test_the_lead_shrinks_with_the_profile(self) -> None:
        """PX4 adds MPC_XY_P × lead to the speed: at a corner speed of a quarter of cruise
        the carrot is a quarter as far ahead (at least a tenth of the lead)."""
        t = PathTracker(L_PATH, cruise_mps=3.0, accel_mps2=1.0, start_speed_mps=3.0,
                        end_speed_mps=3.0, lead_m=0.4, min_corner_fraction=0.25)
        for e in (1.0, 3.0, 5.0, 7.0, 9.0):
            c = t.command((0.0, e))
            assert c.position[1] - e == pytest.approx(0.4 * t.speed_at(e) / 3.0)
        stopped = PathTracker(L_PATH, cruise_mps=3.0, accel_mps2=1.0, lead_m=0.4)
        assert stopped.command((0.0, 0.0)).position[1] == pytest.approx(0.04)

    def test_progress_never_runs_back(self) -> None:
        """Progress is monotonic, and a doubled-back path does not let it jump ahead."""
        hairpin = [(0.0, 0.0), (0.0, 10.0), (1.0, 10.0), (1.0, 0.0)]
        t = PathTracker(hairpin, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0)
        assert t.command((0.2, 2.0)).progress_m == pytest.approx(2.0)
        # Near the return leg's point (1, 2), but the tracker only searches forward from 2 m.
        c = t.command((0.8, 2.0))
        assert c.progress_m < 4.0
        back = t.command((0.0, 1.0))
        assert back.progress_m >= c.progress_m

    def test_done_at_the_end(self) -> None:
        t = PathTracker(L_PATH, cruise_mps=2.0, accel_mps2=1.0, done_m=0.5)
        for e in range(0, 11, 2):
            assert not t.command((0.0, float(e))).done
        assert t.command((4.7, 10.0)).done

    def test_a_jump_beyond_the_window_is_not_followed(self) -> None:
        """A position far ahead along the path (a glitch, a path that meets itself) moves
        progress by at most the search window."""
        t = PathTracker(L_PATH, cruise_mps=2.0, accel_mps2=1.0)
        assert t.command((4.0, 10.0)).progress_m <= 5.0

    def test_rejects_degenerate_paths(self) -> None:
        with pytest.raises(ValueError, match="two distinct points"):
            PathTracker([(1.0, 1.0), (1.0, 1.0)], cruise_mps=1.0, accel_mps2=1.0)
        with pytest.raises(ValueError, match="must be > 0"):
            PathTracker(L_PATH, cruise_mps=0.0, accel_mps2=1.0)

    def test_extend(self) -> None:
        assert extend(L_PATH, (1.0, 0.0), 3.0)[-1] == (8.0, 10.0)


class TestCrossTrackTrim:
    """The trim learns a steady cross-track offset over the distance flown and cancels it."""

    STRAIGHT = ((0.0, 0.0), (0.0, 40.0))  # east 40 m

    def test_a_steady_offset_is_trimmed_out(self) -> None:
        """A vehicle that settles 0.5 m north of its setpoint (PX4 SIH's hold offset): flown
        through the trim, the offset from the path falls under 0.1 m within 25 m; without
        it, it stays at 0.5 m."""
        for gain, settled in ((0.15, 0.1), (0.0, 0.5)):
            t = PathTracker(self.STRAIGHT, cruise_mps=3.0, accel_mps2=1.5,
                            start_speed_mps=3.0, end_speed_mps=3.0, lead_m=0.3,
                            trim_gain_per_m=gain)
            north = 0.5
            for k in range(1, 126):
                c = t.command((north, 0.2 * k))
                north = c.position[0] + 0.5  # the vehicle goes to its setpoint, 0.5 m off
            assert abs(north) <= settled + 1e-9
        assert t.trim_ne == (0.0, 0.0)

    def test_no_trim_without_progress_and_within_the_limit(self) -> None:
        """Standing still winds nothing up; far off, the trim stops at its limit; it is a
        world-frame vector handed to the next path."""
        t = PathTracker(self.STRAIGHT, cruise_mps=2.0, accel_mps2=1.0, trim_gain_per_m=0.15,
                        trim_limit_m=1.0)
        for _ in range(50):
            t.command((3.0, 0.0))
        stalled = t.trim_ne
        assert stalled == pytest.approx((0.0, 0.0))
        for k in range(1, 200):
            t.command((3.0, 0.1 * k))
        assert math.hypot(*t.trim_ne) == pytest.approx(1.0)
        assert t.trim_ne[0] > 0.99  # the error was north
        # Across the path only: a trim along the tangent would change the speed, not the line.
        c = t.command((0.0, 24.0))
        assert c.position[1] == pytest.approx(24.3)
        assert c.position[0] == pytest.approx(-t.trim_ne[0])
        handed = PathTracker([(0.0, 0.0), (10.0, 0.0)], cruise_mps=2.0, accel_mps2=1.0,
                             start_speed_mps=2.0, trim_gain_per_m=0.15, trim_ne=(0.0, 0.6))
        assert handed.command((1.0, 0.0)).position == pytest.approx((1.3, -0.6))
        with pytest.raises(ValueError, match="trim"):
            PathTracker(self.STRAIGHT, cruise_mps=2.0, accel_mps2=1.0, trim_gain_per_m=-1.0)

    def test_cross_track_feedback_pulls_towards_the_path_and_damps(self) -> None:
        """With the velocity given, the feed-forward gains −gain·e − damping·v_c across the
        path (clamped), the along part untouched; without it, nothing changes."""
        kw = {"cruise_mps": 2.0, "accel_mps2": 1.0, "start_speed_mps": 2.0,
              "end_speed_mps": 2.0, "lead_m": 0.3, "cross_gain_per_s": 2.0,
              "cross_damping": 1.0, "cross_limit_mps": 1.5}
        t = PathTracker(self.STRAIGHT, **kw)
        plain = t.command((0.2, 5.0))
        assert plain.velocity == pytest.approx((0.0, 2.0))
        # 0.2 m north, drifting north at 0.1 m/s: 2·0.2 + 1·0.1 = 0.5 m/s back south.
        c = t.command((0.2, 5.0), (0.1, 2.0))
        assert c.velocity == pytest.approx((-0.5, 2.0))
        # Moving back towards the path at 0.4 m/s: the damping eases the pull.
        assert t.command((0.2, 5.0), (-0.4, 2.0)).velocity[0] == pytest.approx(0.0)
        # The other side, the other sign; far off, the clamp.
        assert t.command((-0.2, 5.0), (0.0, 2.0)).velocity[0] == pytest.approx(0.4)
        assert t.command((3.0, 5.0), (0.0, 2.0)).velocity[0] == pytest.approx(-1.5)
        # The position setpoint is the same with or without the feedback.
        assert c.position == plain.position

    def test_overspeed_feedback_slows_only_a_vehicle_too_fast(self) -> None:
        """A vehicle flying above the profile speed gets it less gain × the excess (never
        below zero); one slower than the profile gets the profile, no more."""
        t = PathTracker(self.STRAIGHT, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                        end_speed_mps=2.0, lead_m=0.3, overspeed_gain=1.0)
        assert t.command((0.0, 5.0), (0.0, 2.5)).velocity == pytest.approx((0.0, 1.5))
        assert t.command((0.0, 5.0), (0.0, 1.0)).velocity == pytest.approx((0.0, 2.0))
        assert t.command((0.0, 5.0), (0.0, 9.0)).velocity == pytest.approx((0.0, 0.0))
        # Only the part along the path counts as speed.
        assert t.command((0.0, 5.0), (2.0, 2.0)).velocity == pytest.approx((0.0, 2.0))
        with pytest.raises(ValueError, match="overspeed_gain"):
            PathTracker(self.STRAIGHT, cruise_mps=2.0, accel_mps2=1.0, overspeed_gain=-1.0)
