"""Tests for avoidd.planning.trajectory: flying a polyline with a carrot and feed-forward."""

from __future__ import annotations

import math
from itertools import pairwise

import pytest
from hypothesis import given
from hypothesis import strategies as st

from avoidd.planning.trajectory import PathTracker, extend, remainder, section

L_PATH = [(0.0, 0.0), (0.0, 10.0), (5.0, 10.0)]  # east 10 m, then a 90° left turn north 5 m
# Off the axes and away from the origin, so that every coordinate of every vertex counts: legs
# of 5 m (3, 4), 13 m (5, 12) and 2 m (0, 2); the vertices at arc length 0, 5, 18 and 20 m.
BENT = [(1.0, 2.0), (4.0, 6.0), (9.0, 18.0), (9.0, 20.0)]
# One diagonal leg of 30 m from (1, 2): tangent (0.6, 0.8), normal (−0.8, 0.6); the point at
# arc length s is (1 + 0.6 s, 2 + 0.8 s).
DIAG = ((1.0, 2.0), (19.0, 26.0))


def _on_diag(s: float, across: float = 0.0) -> tuple[float, float]:
    """The point at arc length ``s`` of DIAG, ``across`` metres along its normal."""
    return (1.0 + 0.6 * s - 0.8 * across, 2.0 + 0.8 * s + 0.6 * across)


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

    def test_a_path_that_doubles_back_is_taken_at_overshoot_over_response(self) -> None:
        """Past 90° the vertex is the nearest point of the path to a vehicle running on past
        it: a 169° reversal is taken at overshoot / response = 0.2 m/s (with sin 169° it was
        the 0.75 m/s floor of cruise × 0.25), and a 120° turn at the same."""
        for turn_deg in (169.0, 120.0):
            a = math.radians(180.0 - turn_deg)
            pts = [(0.0, 0.0), (0.0, 10.0), (5 * math.sin(a), 10.0 - 5 * math.cos(a))]
            t = PathTracker(pts, cruise_mps=3.0, accel_mps2=1.5, start_speed_mps=3.0,
                            end_speed_mps=3.0, corner_overshoot_m=0.2, response_s=1.0)
            assert t.speed_at(10.0) == pytest.approx(0.2)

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

    def test_the_velocity_bias_across_is_fed_forward_and_not_damped(self) -> None:
        """A reported velocity reading ``b`` above the truth: PX4 flies ``−b`` against its
        setpoint, so ``b`` across the path is added to the feed-forward and taken off the
        velocity the damping sees; along the path nothing changes; beyond ``bias_limit_mps``
        it is clamped; with no limit, or a bias that is no number, it is not used."""
        kw = {"cruise_mps": 2.0, "accel_mps2": 1.0, "start_speed_mps": 2.0,
              "end_speed_mps": 2.0, "lead_m": 0.3, "cross_gain_per_s": 2.0,
              "cross_damping": 1.0, "cross_limit_mps": 1.5}
        t = PathTracker(self.STRAIGHT, bias_limit_mps=0.5, **kw)
        # On the path, reading 0.3 m/s north that is all bias: 0.3 north sent, no damping.
        c = t.command((0.0, 5.0), (0.3, 2.0), None, (0.3, 0.1))
        assert c.velocity == pytest.approx((0.3, 2.0))
        # Without the bias the reading is damped: 0.3 m/s south.
        assert t.command((0.0, 5.0), (0.3, 2.0)).velocity == pytest.approx((-0.3, 2.0))
        # 0.2 m north, drifting north 0.1 m/s beyond a bias of 0.2: −0.4 − 0.1 + 0.2.
        c = t.command((0.2, 5.0), (0.3, 2.0), None, (0.2, 0.0))
        assert c.velocity == pytest.approx((-0.3, 2.0))
        # Clamped: a bias of 0.9 m/s counts as 0.5 (−1·(0.9 − 0.5) + 0.5).
        c = t.command((0.0, 5.0), (0.9, 2.0), None, (0.9, 0.0))
        assert c.velocity == pytest.approx((0.1, 2.0))
        # Not used: no limit, or no number.
        off = PathTracker(self.STRAIGHT, **kw)
        assert off.command((0.0, 5.0), (0.3, 2.0), None, (0.3, 0.0)).velocity == \
            pytest.approx((-0.3, 2.0))
        assert t.command((0.0, 5.0), (0.3, 2.0), None, (math.nan, 0.0)).velocity == \
            pytest.approx((-0.3, 2.0))
        # The position setpoint is the same with or without it.
        assert c.position == t.command((0.0, 5.0)).position
        with pytest.raises(ValueError, match="bias_limit_mps"):
            PathTracker(self.STRAIGHT, bias_limit_mps=-1.0, **kw)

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


class TestConstruction:
    """What a tracker built with the defaults does, and which arguments it accepts."""

    def test_the_defaults(self) -> None:
        """Left out, the end speed is a stop, ``done_m`` half a metre, the trim limit a metre,
        the corner response 0.6 s, and the feedback off: a velocity given changes nothing."""
        t = PathTracker(L_PATH, cruise_mps=2.0, accel_mps2=1.0)
        assert t.speed_at(15.0) == 0.0
        for e in (4.0, 8.0):
            t.command((0.0, e))
        assert not t.command((2.0, 10.0)).done
        assert not t.command((4.4, 10.0)).done  # 0.6 m short of the end
        assert t.command((4.6, 10.0)).done
        assert PathTracker(L_PATH, cruise_mps=2.0, accel_mps2=1.0,
                           trim_ne=(3.0, 4.0)).trim_ne == pytest.approx((0.6, 0.8))
        sharp = [(0.0, 0.0), (0.0, 10.0), (10 * math.sin(math.radians(60)),
                                            10.0 + 10 * math.cos(math.radians(60)))]
        overshoot = PathTracker(sharp, cruise_mps=3.0, accel_mps2=1.5, start_speed_mps=3.0,
                                end_speed_mps=3.0, corner_overshoot_m=0.25)
        assert overshoot.speed_at(10.0) == pytest.approx(
            0.25 / (0.6 * math.sin(math.radians(60))))
        straight = [(0.0, 0.0), (0.0, 40.0)]
        plain = PathTracker(straight, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                            end_speed_mps=2.0)
        # 0.3 m off, drifting away and 0.5 m/s too fast: no push, no slow-down.
        assert plain.command((0.3, 5.0), (0.5, 2.5)).velocity == pytest.approx((0.0, 2.0))
        pull = PathTracker(straight, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                           end_speed_mps=2.0, cross_gain_per_s=2.0)
        assert pull.command((3.0, 5.0), (0.0, 2.0)).velocity[0] == pytest.approx(-1.5)

    def test_short_legs_are_kept_and_duplicates_dropped(self) -> None:
        """A leg of half a metre is a leg; a vertex within a micrometre of the one before is
        the same vertex (the planner's output may repeat a point)."""
        short = PathTracker([(0.0, 0.0), (0.0, 0.5)], cruise_mps=1.0, accel_mps2=1.0)
        assert short.length_m == pytest.approx(0.5)
        t = PathTracker([(0.0, 0.0), (0.0, 1e-7), (0.0, 5.0), (0.0, 5.0)], cruise_mps=1.0,
                        accel_mps2=1.0)
        assert t.points == ((0.0, 0.0), (0.0, 5.0))

    def test_the_limits_of_the_arguments(self) -> None:
        """Zero is a valid lead (the carrot at the projection), trim limit (no trim) and
        feedback limit (no push); a slow cruise is valid; zero acceleration or done distance
        is not (the profile and the end would be undefined)."""
        straight = [(0.0, 0.0), (0.0, 40.0)]
        kw = {"cruise_mps": 2.0, "accel_mps2": 1.0, "start_speed_mps": 2.0,
              "end_speed_mps": 2.0}
        slow = PathTracker(straight, cruise_mps=0.5, accel_mps2=1.0, start_speed_mps=0.5)
        assert slow.speed_at(20.0) == pytest.approx(0.5)
        at_projection = PathTracker(straight, lead_m=0.0, **kw)
        assert at_projection.command((0.2, 5.0)).position == pytest.approx((0.0, 5.0))
        untrimmed = PathTracker(straight, trim_gain_per_m=0.15, trim_limit_m=0.0, **kw)
        for k in range(1, 20):
            c = untrimmed.command((0.5, 1.0 * k))
        assert untrimmed.trim_ne == (0.0, 0.0)
        assert c.position == pytest.approx((0.0, 19.3))
        for limit, push in ((0.0, 0.0), (0.5, -0.5)):
            clamped = PathTracker(straight, cross_gain_per_s=2.0, cross_limit_mps=limit, **kw)
            assert clamped.command((1.0, 5.0), (0.0, 2.0)).velocity == pytest.approx(
                (push, 2.0))
        with pytest.raises(ValueError, match="must be > 0"):
            PathTracker(straight, cruise_mps=2.0, accel_mps2=0.0)
        with pytest.raises(ValueError, match="must be > 0"):
            PathTracker(straight, cruise_mps=2.0, accel_mps2=1.0, done_m=0.0)


class TestGeometry:
    """Points, tangents and projections on legs in every direction, not only along the axes."""

    def test_point_at_every_leg_and_clamped_to_the_path(self) -> None:
        """The point at arc length s and the unit tangent of its leg; before the start and
        past the end, the end points."""
        t = PathTracker(BENT, cruise_mps=2.0, accel_mps2=1.0)
        assert t.length_m == pytest.approx(20.0)
        for s, point, tangent in ((2.0, (2.2, 3.6), (0.6, 0.8)),
                                  (11.5, (6.5, 12.0), (5 / 13, 12 / 13)),
                                  (19.0, (9.0, 19.0), (0.0, 1.0)),
                                  (-3.0, (1.0, 2.0), (0.6, 0.8)),
                                  (30.0, (9.0, 20.0), (0.0, 1.0))):
            p, u = t.point_at(s)
            assert p == pytest.approx(point)
            assert u == pytest.approx(tangent)

    def test_projection_onto_a_leg_off_the_axes(self) -> None:
        """A vehicle 1.3 m to the left of the middle leg of BENT at (6.5, 12) is projected
        there: progress 11.5 m, cross-track 1.3 m."""
        t = PathTracker(BENT, cruise_mps=2.0, accel_mps2=1.0)
        for s in (4.0, 8.0):
            t.command(t.point_at(s)[0])
        c = t.command((6.5 - 1.3 * 12 / 13, 12.0 + 1.3 * 5 / 13))
        assert c.progress_m == pytest.approx(11.5)
        assert c.cross_track_m == pytest.approx(1.3)

    def test_equidistant_legs_of_a_hairpin_keep_the_one_flown(self) -> None:
        """Exactly between the outgoing and the return leg of a 1 m wide hairpin (both in the
        search window), the tracker stays on the leg it is on: the first of equally near
        points wins, it never jumps 5 m ahead to the return leg."""
        hairpin = [(0.0, 0.0), (0.0, 10.0), (1.0, 10.0), (1.0, 0.0)]
        t = PathTracker(hairpin, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0)
        for e in (4.0, 8.0):
            t.command((0.0, e))
        c = t.command((0.5, 8.0))  # 0.5 m from (0, 8) at 8 m and from (1, 8) at 13 m
        assert c.progress_m == pytest.approx(8.0)
        assert c.cross_track_m == pytest.approx(0.5)

    def test_a_position_without_a_fix_holds_the_tracker(self) -> None:
        """A NaN position (no estimate) moves no progress, raises nothing and leaves the trim
        as it was (no NaN learnt into it): the setpoint is the carrot from the last
        progress, shifted by the trim."""
        t = PathTracker(L_PATH, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                        end_speed_mps=2.0, trim_gain_per_m=0.15, trim_ne=(0.2, 0.0))
        t.command((0.0, 4.0))
        c = t.command((math.nan, math.nan))
        assert c.progress_m == pytest.approx(4.0)
        assert t.trim_ne == pytest.approx((0.2, 0.0))
        assert c.position == pytest.approx((-0.2, 4.3))
        assert not c.done

    def test_done_within_done_m_of_the_end_inclusive(self) -> None:
        """Exactly ``done_m`` from the end is done (within, the boundary included)."""
        t = PathTracker([(0.0, 0.0), (0.0, 8.0)], cruise_mps=2.0, accel_mps2=1.0, done_m=2.0)
        t.command((0.0, 4.0))
        assert t.command((0.0, 6.0)).done


class TestCornerSpeeds:
    """The profile at corners off the axes, and what the anticipation sends before, at and
    after a corner."""

    def test_corner_speed_from_the_turn_angle(self) -> None:
        """At BENT's first vertex the legs (3, 4) and (5, 12) turn by cos θ = 63/65, at the
        second (5, 12) and (0, 2) by cos θ = 12/13: cruise × cos θ there."""
        t = PathTracker(BENT, cruise_mps=3.0, accel_mps2=1.0, start_speed_mps=3.0,
                        end_speed_mps=3.0)
        assert t.speed_at(5.0) == pytest.approx(3.0 * 63 / 65)
        assert t.speed_at(18.0) == pytest.approx(3.0 * 12 / 13)

    def test_lowest_speed_counts_a_corner_from_the_near_end(self) -> None:
        """A corner behind the window limits it from the window's start, one ahead from its
        end, one inside at its own speed (the 90° corner of L_PATH at 10 m, 0.75 m/s)."""
        t = PathTracker(L_PATH, cruise_mps=3.0, accel_mps2=1.0, start_speed_mps=3.0,
                        end_speed_mps=3.0)
        assert t.lowest_speed(12.0, 13.0) == pytest.approx(math.sqrt(0.75**2 + 2 * 2.0))
        assert t.lowest_speed(7.0, 8.0) == pytest.approx(math.sqrt(0.75**2 + 2 * 2.0))
        assert t.lowest_speed(9.0, 11.0) == pytest.approx(0.75)

    def test_without_anticipation_the_profile_at_the_carrot(self) -> None:
        """With ``anticipate_s`` 0 the speed sent is the profile's at the carrot, even when
        the carrot is already past a corner the vehicle has not reached."""
        t = PathTracker(L_PATH, cruise_mps=3.0, accel_mps2=1.0, start_speed_mps=3.0,
                        end_speed_mps=3.0, lead_m=2.0)
        t.command((0.0, 5.0))
        c = t.command((0.0, 9.9))
        here = math.sqrt(0.75**2 + 2 * 0.1)  # the profile 0.1 m before the corner
        carrot = 9.9 + 2.0 * here / 3.0
        assert c.position == pytest.approx((carrot - 10.0, 10.0))
        assert c.velocity == pytest.approx((math.sqrt(0.75**2 + 2 * (carrot - 10.0)), 0.0))

    def test_the_window_is_anticipate_s_of_flight(self) -> None:
        """With ``anticipate_s`` 0.5 the window runs half a second at the carrot's speed
        beyond it (4 m/s cruise, a 1 m/s corner at 10 m, 1.5 m/s²)."""
        t = PathTracker(L_PATH, cruise_mps=4.0, accel_mps2=1.5, start_speed_mps=4.0,
                        end_speed_mps=4.0, lead_m=0.3, anticipate_s=0.5)
        c = t.command((0.0, 5.0))
        at_carrot = math.sqrt(1.0 + 3.0 * (10.0 - 5.3))
        far_end = 5.3 + 0.5 * at_carrot
        assert c.velocity == pytest.approx((0.0, math.sqrt(1.0 + 3.0 * (10.0 - far_end))))

    def test_a_vehicle_at_the_corner_is_sent_the_corner_speed(self) -> None:
        """With anticipation, a vehicle exactly at a corner (its carrot just beyond) is sent
        that corner's speed, not the profile's past it."""
        t = PathTracker(L_PATH, cruise_mps=4.0, accel_mps2=1.5, start_speed_mps=4.0,
                        end_speed_mps=4.0, lead_m=0.3, anticipate_s=1.0)
        t.command((0.0, 5.0))
        c = t.command((0.0, 10.0))
        assert c.progress_m == 10.0
        assert c.position == pytest.approx((0.3 * 0.25, 10.0))  # the lead at a quarter
        assert c.velocity == pytest.approx((1.0, 0.0))


class TestOffAxisTrimAndFeedback:
    """The trim and the feedback on the diagonal DIAG, where every component of the tangent
    and the normal counts."""

    def test_the_trim_learnt_on_a_diagonal(self) -> None:
        """0.25 m to the left of the leg after 4 m: trim = 0.15 /m × 4 m × 0.25 m along the
        normal, a world-frame vector; the setpoint moves against it."""
        t = PathTracker(DIAG, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                        end_speed_mps=2.0, lead_m=0.3, trim_gain_per_m=0.15)
        c = t.command(_on_diag(4.0, 0.25))
        assert c.progress_m == pytest.approx(4.0)
        assert c.cross_track_m == pytest.approx(0.25)
        assert t.trim_ne == pytest.approx((-0.12, 0.09))
        assert c.position == pytest.approx(_on_diag(4.3, -0.15))

    def test_only_the_trim_across_the_path_moves_the_setpoint(self) -> None:
        """A trim along the tangent leaves the carrot on the path; one along the normal
        moves it by minus the trim."""
        for trim, across in (((0.3, 0.4), 0.0), ((0.4, -0.3), 0.5)):
            t = PathTracker(DIAG, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                            end_speed_mps=2.0, lead_m=0.3, trim_ne=trim)
            assert t.command(_on_diag(4.0)).position == pytest.approx(_on_diag(4.3, across))

    def test_a_handed_trim_is_clamped_to_the_limit(self) -> None:
        """A trim of 2 m handed to a tracker limited to 0.5 m keeps its direction."""
        t = PathTracker(DIAG, cruise_mps=2.0, accel_mps2=1.0, trim_ne=(1.2, 1.6),
                        trim_limit_m=0.5)
        assert t.trim_ne == pytest.approx((0.3, 0.4))

    def test_feedback_on_a_diagonal(self) -> None:
        """0.25 m left and drifting left at 0.1 m/s: −2·0.25 − 1·0.1 = −0.6 m/s along the
        normal, on top of 2 m/s along the tangent; flying 2.5 m/s along the leg: 1.5 m/s."""
        t = PathTracker(DIAG, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                        end_speed_mps=2.0, lead_m=0.3, cross_gain_per_s=2.0,
                        cross_damping=1.0, overspeed_gain=1.0)
        c = t.command(_on_diag(4.0, 0.25), (2.0 * 0.6 - 0.1 * 0.8, 2.0 * 0.8 + 0.1 * 0.6))
        assert c.velocity == pytest.approx((2.0 * 0.6 + 0.6 * 0.8, 2.0 * 0.8 - 0.6 * 0.6))
        fast = t.command(_on_diag(4.0), (2.5 * 0.6, 2.5 * 0.8))
        assert fast.velocity == pytest.approx((1.5 * 0.6, 1.5 * 0.8))

    def test_a_vehicle_wide_of_a_corner_is_pulled_towards_the_leg_after_it(self) -> None:
        """Past L_PATH's corner and outside it, the vehicle projects onto the vertex itself:
        the feedback measures it against the leg it must fly next (north), 0.4 m east of it
        and still going east at 1 m/s → −2·0.4 − 1·1 → −1.5 m/s (the clamp) westwards, as a
        few centimetres further on along that leg; measured against the leg before (east),
        the same vehicle got no pull back at all."""
        kw = {"cruise_mps": 3.0, "accel_mps2": 1.0, "start_speed_mps": 3.0, "lead_m": 0.3,
              "cross_gain_per_s": 2.0, "cross_damping": 1.0, "cross_limit_mps": 1.5}
        at_vertex = PathTracker(L_PATH, **kw)
        at_vertex.command((0.0, 9.0))
        c = at_vertex.command((-0.3, 10.4), (0.0, 1.0))
        assert c.progress_m == pytest.approx(10.0)
        assert c.velocity[1] == pytest.approx(-1.5)
        beyond = PathTracker(L_PATH, **kw)
        beyond.command((0.0, 9.0))
        assert beyond.command((0.05, 10.6), (0.0, 1.0)).velocity[1] == pytest.approx(-1.5)
        # Just short of the corner and 0.2 m south of the first leg: measured against it.
        before = PathTracker(L_PATH, **kw)
        before.command((0.0, 9.0))
        assert before.command((-0.2, 9.5), (0.0, 1.0)).velocity[0] == pytest.approx(0.4)

    def test_a_position_that_is_no_number_earns_no_correction(self) -> None:
        """A NaN position (an estimator fault) must not turn into the full sideways push of
        the clamp: the feed-forward is the plain profile's."""
        t = PathTracker(_straight(), cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                        end_speed_mps=2.0, cross_gain_per_s=2.0, cross_damping=1.0)
        t.command((0.0, 5.0))
        c = t.command((math.nan, math.nan), (0.0, 2.0))
        assert c.velocity == pytest.approx((0.0, 2.0))
        assert t.command((0.0, 6.0), (math.nan, 2.0)).velocity == pytest.approx((0.0, 2.0))


def _straight() -> list[tuple[float, float]]:
    return [(0.0, 0.0), (0.0, 40.0)]  # east 40 m


def _length(points: list[tuple[float, float]]) -> float:
    return sum(math.dist(a, b) for a, b in pairwise(points))


def _flat(points: list[tuple[float, float]]) -> list[float]:
    """The coordinates in a row, for ``pytest.approx`` (which compares no nested lists)."""
    return [x for p in points for x in p]


class TestPolylines:
    """remainder, section and extend: the pieces the flight layer cuts and splices paths
    from (the rest of a detour to replan from, the prefix kept, the runout along the row)."""

    def test_remainder(self) -> None:
        """The point at s first, then the vertices after it; at a vertex no vertex twice;
        before the start the whole path; at or past the end the last point alone."""
        assert _flat(remainder(BENT, 2.0)) == pytest.approx(_flat([(2.2, 3.6), *BENT[1:]]))
        assert remainder(BENT, 5.0) == [(4.0, 6.0), (9.0, 18.0), (9.0, 20.0)]
        assert remainder(BENT, 11.5) == [(6.5, 12.0), (9.0, 18.0), (9.0, 20.0)]
        assert remainder(BENT, 19.0) == [(9.0, 19.0), (9.0, 20.0)]
        assert remainder(BENT, -1.0) == BENT
        assert remainder(BENT, 20.0) == [(9.0, 20.0)]
        assert remainder(BENT, 25.0) == [(9.0, 20.0)]

    def test_section(self) -> None:
        """The points between s0 and s1, clamped to the path; ending at a vertex, no vertex
        twice; past the end, the last point alone."""
        assert _flat(section(BENT, 2.0, 11.5)) == pytest.approx(
            _flat([(2.2, 3.6), (4.0, 6.0), (6.5, 12.0)]))
        assert _flat(section(BENT, -3.0, 2.0)) == pytest.approx(_flat([(1.0, 2.0), (2.2, 3.6)]))
        assert section(BENT, 5.0, 18.0) == [(4.0, 6.0), (9.0, 18.0)]
        assert section(BENT, 0.0, 19.0) == [*BENT[:3], (9.0, 19.0)]
        assert section(BENT, 19.0, 30.0) == [(9.0, 19.0), (9.0, 20.0)]
        assert section(BENT, 25.0, 30.0) == [(9.0, 20.0)]
        # Legs shorter than a metre: cut where s1 falls, not at a leg's start.
        short = [(0.0, 0.0), (0.0, 0.8), (0.6, 0.8)]
        assert _flat(section(short, 0.2, 1.1)) == pytest.approx(
            _flat([(0.0, 0.2), (0.0, 0.8), (0.3, 0.8)]))

    def test_a_section_of_no_length_at_a_vertex(self) -> None:
        """A section from and to an arc length a rounding short of a vertex: remainder's first
        point rounds onto the vertex, a leg of zero length follows, and the section is that
        point (twice), not a division by zero."""
        s = math.nextafter(1.0, 0.0)
        assert section([(0.0, 3.0), (0.0, 4.0)], s, s) == [(0.0, 4.0), (0.0, 4.0)]

    @given(st.lists(st.tuples(st.integers(-20, 20), st.integers(-20, 20)), min_size=2,
                    max_size=6, unique=True),
           st.floats(-5.0, 100.0), st.floats(0.0, 50.0))
    def test_pieces_have_the_lengths_cut(self, vertices: list[tuple[int, int]], s0: float,
                                         span: float) -> None:
        """The remainder after s is L − s long and ends where the path does; the section
        [s0, s0 + span] is as long as its part inside [0, L] and starts where the remainder
        does."""
        pts = [(float(n), float(e)) for n, e in vertices]
        total = _length(pts)
        rest = remainder(pts, s0)
        assert _length(rest) == pytest.approx(max(0.0, total - max(0.0, s0)), abs=1e-9)
        assert rest[-1] == pts[-1]
        piece = section(pts, s0, s0 + span)
        inside = min(total, s0 + span) - min(total, max(0.0, s0))
        assert _length(piece) == pytest.approx(max(0.0, inside), abs=1e-9)
        assert piece[0] == rest[0]

    def test_extend(self) -> None:
        """One vertex more, ``length_m`` on along the direction; the path itself unchanged."""
        assert extend(BENT, (0.6, 0.8), 5.0) == [*BENT, (12.0, 24.0)]


LAG_KW = {"cruise_mps": 1.0, "accel_mps2": 1.0, "start_speed_mps": 1.0, "end_speed_mps": 1.0,
          "lead_m": 0.3, "lag_gain": 0.5, "lag_limit_m": 1.0}


class TestLag:
    """The lag integrator (module docstring, "Lag")."""


    def test_a_vehicle_held_back_gets_its_carrot_moved_on(self) -> None:
        """Held at 5 m (a bias PX4's pull does not beat): each 0.15 s command adds half of the
        0.15 m it should have flown, up to the limit; the carrot goes with it."""
        t = PathTracker(_straight(), **LAG_KW)
        t.command((0.0, 5.0))
        c = t.command((0.0, 5.0), None, 0.15)
        assert t.lag_m == pytest.approx(0.075)
        assert c.position == pytest.approx((0.0, 5.0 + 0.3 + 0.075))
        for _ in range(30):
            c = t.command((0.0, 5.0), None, 0.15)
        assert t.lag_m == pytest.approx(1.0)
        assert c.position == pytest.approx((0.0, 6.3))

    def test_keeping_up_it_shrinks_back_and_without_a_period_nothing(self) -> None:
        """A vehicle that flies its 0.15 m per command learns nothing; one that catches up
        (0.45 m in a command) takes the lag back; no period, no lag."""
        t = PathTracker(_straight(), **LAG_KW)
        t.command((0.0, 5.0))
        for k in range(1, 6):
            t.command((0.0, 5.0 + 0.15 * k), None, 0.15)
        assert t.lag_m == pytest.approx(0.0)
        for _ in range(4):
            t.command((0.0, 5.75), None, 0.15)
        assert t.lag_m == pytest.approx(0.3)
        t.command((0.0, 6.2), None, 0.15)
        assert t.lag_m == pytest.approx(0.15)
        plain = PathTracker(_straight(), **LAG_KW)
        for _ in range(5):
            plain.command((0.0, 5.0))
        assert plain.lag_m == 0.0
        with pytest.raises(ValueError, match="lag"):
            PathTracker(_straight(), cruise_mps=1.0, accel_mps2=1.0, lag_gain=-0.1)

    def test_a_vehicle_slowing_as_told_for_a_corner_ahead_is_not_held_back(self) -> None:
        """The shortfall is against the speed asked for: a vehicle that flies each command's
        speed into the anticipated slow-down before a 90° corner learns no lag (against the
        profile at the vehicle it learnt 1 m, and PX4 flew the corner at twice its speed)."""
        t = PathTracker([(0.0, 0.0), (0.0, 30.0), (10.0, 30.0)], cruise_mps=3.0,
                        accel_mps2=1.5, start_speed_mps=3.0, end_speed_mps=3.0, lead_m=0.3,
                        anticipate_s=1.0, lag_gain=0.5, lag_limit_m=1.0)
        east, asked = 10.0, 3.0
        t.command((0.0, east))
        slowed = False
        while east < 29.5:
            east += asked * 0.15
            c = t.command((0.0, east), None, 0.15)
            asked = math.hypot(*c.velocity)
            slowed = slowed or asked < 0.6 * t.speed_at(c.progress_m)
            assert t.lag_m == pytest.approx(0.0, abs=1e-9)
        assert slowed  # the anticipation did ask for less than the profile at the vehicle

    def test_off_by_default_and_its_limits(self) -> None:
        """Without ``lag_gain`` a period learns nothing; the default limit is 1 m; a limit of
        0 (off) and of half a metre are accepted."""
        t = PathTracker(_straight(), cruise_mps=1.0, accel_mps2=1.0, start_speed_mps=1.0)
        for _ in range(40):
            t.command((0.0, 5.0), None, 0.15)
        assert t.lag_m == 0.0
        t = PathTracker(_straight(), cruise_mps=1.0, accel_mps2=1.0, start_speed_mps=1.0,
                        lag_gain=0.5)
        for _ in range(40):
            t.command((0.0, 5.0), None, 0.15)
        assert t.lag_m == pytest.approx(1.0)
        for limit in (0.0, 0.5):
            t = PathTracker(_straight(), cruise_mps=1.0, accel_mps2=1.0,
                            start_speed_mps=1.0, lag_gain=0.5, lag_limit_m=limit)
            for _ in range(40):
                t.command((0.0, 5.0), None, 0.15)
            assert t.lag_m == pytest.approx(limit)


class TestFeedbackAtTheEnds:
    """The feedback's leg at the path's ends (``_leg_from``)."""

    def test_at_the_very_end_the_last_leg_counts(self) -> None:
        """A vehicle at L_PATH's end, 0.2 m east of the last (north) leg: pulled west, by the
        last leg's normal."""
        t = PathTracker(L_PATH, cruise_mps=1.0, accel_mps2=1.0, start_speed_mps=1.0,
                        end_speed_mps=1.0, lead_m=0.3, cross_gain_per_s=2.0)
        t.command((0.0, 9.0))
        t.command((2.0, 10.2))
        c = t.command((5.0, 10.2), (0.0, 0.0))
        assert c.progress_m == pytest.approx(t.length_m)
        assert c.velocity == pytest.approx((1.0, -0.4))

    def test_no_number_earns_the_plain_profile_on_a_diagonal(self) -> None:
        """On DIAG (every component of the tangent counts): a NaN velocity gets the profile's
        2 m/s along the tangent, nothing else."""
        t = PathTracker(DIAG, cruise_mps=2.0, accel_mps2=1.0, start_speed_mps=2.0,
                        end_speed_mps=2.0, cross_gain_per_s=2.0, cross_damping=1.0)
        t.command(_on_diag(4.0))
        c = t.command(_on_diag(5.0, 0.1), (math.nan, 1.0))
        assert c.velocity == pytest.approx((1.2, 1.6))
