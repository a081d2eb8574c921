"""Tests for avoidd.planning.velocity_bias: the reported velocity's bias against the position."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from avoidd.planning.velocity_bias import JUMP_M, WINDOW_S, VelocityBias

RATE_HZ = 50.0


def _feed(est: VelocityBias, duration_s: float, bias: tuple[float, float], *,
          time_scale: float = 1.0, speed: float = 3.0, turn_rate: float = 0.0,
          accel: float = 0.0, t0: float = 0.0) -> float:
    """Samples of a vehicle flying an arc (``turn_rate`` rad/s, speeding up at ``accel``)
    whose reported velocity reads ``bias`` above the truth; clock time = vehicle time /
    ``time_scale``. Returns the last clock time."""
    n = round(duration_s * RATE_HZ)
    t = t0
    for k in range(n + 1):
        tau = k / RATE_HZ  # vehicle seconds
        v = speed + accel * tau
        heading = turn_rate * tau
        if abs(turn_rate) < 1e-9:  # straight: speed / turn_rate would overflow
            dist = speed * tau + 0.5 * accel * tau * tau
            p = (0.0, dist)
        elif accel == 0.0:
            r = speed / turn_rate
            p = (r * (1.0 - math.cos(heading)), r * math.sin(heading))
        else:  # the accelerating arc, integrated numerically
            p = _arc(speed, accel, turn_rate, tau)
        vel = (v * math.sin(heading) + bias[0], v * math.cos(heading) + bias[1])
        t = t0 + tau / time_scale
        est.add(t, p, vel)
    return t


def _arc(speed: float, accel: float, turn_rate: float, tau: float) -> tuple[float, float]:
    steps = 2000
    n = e = 0.0
    h = tau / steps
    for i in range(steps):
        x = (i + 0.5) * h
        v = speed + accel * x
        n += v * math.sin(turn_rate * x) * h
        e += v * math.cos(turn_rate * x) * h
    return (n, e)


class TestEstimate:
    def test_a_steady_bias_is_read_on_a_straight_line(self) -> None:
        est = VelocityBias()
        _feed(est, 3.0, (0.3, -0.1))
        assert est.estimate() == pytest.approx((0.3, -0.1), abs=1e-6)

    def test_an_unbiased_velocity_reads_none(self) -> None:
        est = VelocityBias()
        _feed(est, 3.0, (0.0, 0.0), speed=5.0, accel=0.5)
        assert est.estimate() == pytest.approx((0.0, 0.0), abs=1e-6)

    def test_turning_and_speeding_up_it_is_still_the_bias(self) -> None:
        """The window needs no steady flight: an arc at 0.5 rad/s, speeding up at 1 m/s²."""
        est = VelocityBias()
        _feed(est, 3.0, (-0.2, 0.25), turn_rate=0.5, accel=1.0)
        assert est.estimate() == pytest.approx((-0.2, 0.25), abs=2e-3)

    def test_a_faster_simulator_is_read_with_its_time_scale(self) -> None:
        """At 3× the clock window is a third as long: the same bias, in vehicle m/s; read
        as if at 1× (2 clock seconds, but only 1 s of samples), no estimate."""
        est = VelocityBias()
        _feed(est, 3.0, (0.2, 0.1), time_scale=3.0)
        assert est.estimate(3.0) == pytest.approx((0.2, 0.1), abs=1e-6)
        assert est.estimate(1.0) is None

    def test_none_until_three_quarters_of_the_window(self) -> None:
        est = VelocityBias()
        assert est.estimate() is None
        _feed(est, 0.7 * WINDOW_S, (0.3, 0.0))
        assert est.estimate() is None
        _feed(est, 0.76 * WINDOW_S, (0.3, 0.0))
        assert est.estimate() == pytest.approx((0.3, 0.0), abs=1e-6)
        with pytest.raises(ValueError, match="window_s"):
            VelocityBias(window_s=0.0)
        assert est.estimate(0.0) is None

    def test_a_telemetry_gap_gives_no_estimate(self) -> None:
        """Two samples more than a quarter of the window apart: the integral would be
        guessed."""
        est = VelocityBias()
        est.add(0.0, (0.0, 0.0), (0.0, 1.0))
        est.add(0.6, (0.0, 0.6), (0.0, 1.0))
        est.add(2.0, (0.0, 2.0), (0.0, 1.0))
        assert est.estimate() is None

    def test_a_position_jump_starts_the_window_again(self) -> None:
        """A 1 m step (an EKF reset) is no velocity: no estimate until 3/4 of a window after
        it, then the bias again, never the 0.5 m/s the jump would read as."""
        est = VelocityBias()
        t = _feed(est, 3.0, (0.1, 0.0))
        last = (0.0, 9.0)
        jumped = (last[0] + 2 * JUMP_M, last[1] + 3.0 / RATE_HZ)
        est.add(t + 1 / RATE_HZ, jumped, (0.1, 3.0))
        assert est.estimate() is None
        for k in range(2, round(0.7 * WINDOW_S * RATE_HZ)):
            est.add(t + k / RATE_HZ, (jumped[0], jumped[1] + 3.0 * (k - 1) / RATE_HZ), (0.1, 3.0))
        assert est.estimate() is None
        for k in range(round(0.7 * WINDOW_S * RATE_HZ), round(1.2 * WINDOW_S * RATE_HZ)):
            est.add(t + k / RATE_HZ, (jumped[0], jumped[1] + 3.0 * (k - 1) / RATE_HZ), (0.1, 3.0))
        assert est.estimate() == pytest.approx((0.1, 0.0), abs=1e-6)

    def test_samples_out_of_order_or_no_number_are_ignored(self) -> None:
        est = VelocityBias()
        t = _feed(est, 3.0, (0.2, 0.0))
        est.add(t, (50.0, 50.0), (0.0, 0.0))  # repeated time
        est.add(t - 0.5, (50.0, 50.0), (0.0, 0.0))  # from the past
        est.add(t + 0.01, (math.nan, 0.0), (0.0, 0.0))
        est.add(t + 0.01, (0.0, 0.0), (0.0, math.inf))
        assert est.estimate() == pytest.approx((0.2, 0.0), abs=1e-6)

    @given(st.floats(-0.7, 0.7), st.floats(-0.7, 0.7), st.floats(0.0, 6.0),
           st.floats(-0.4, 0.4), st.sampled_from([1.0, 3.0, 10.0]))
    def test_any_steady_bias_any_arc_any_scale(self, bn: float, be: float, speed: float,
                                               turn_rate: float, time_scale: float) -> None:
        est = VelocityBias()
        _feed(est, 2.5, (bn, be), speed=speed, turn_rate=turn_rate, time_scale=time_scale)
        got = est.estimate(time_scale)
        assert got is not None
        assert got == pytest.approx((bn, be), abs=5e-3)
