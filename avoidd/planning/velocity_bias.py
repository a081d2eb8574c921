"""The bias of the reported velocity against the reported position's own rate (pure).

PX4's position loop acts on the estimator's velocity: where that velocity reads ``b`` above
what the position estimate actually does, the vehicle settles ``b / MPC_XY_P`` away from a
position setpoint (EKF2 on SIH: 0.1–0.7 m/s, 0.5–0.8 m off in the offboard traces of
``px4-sih/``, whose README measures it exactly so, as the estimated velocity minus the smoothed
position's rate). The bias is observable from telemetry alone: over a window ``[t0, t1]``

    b = (∫ v dt − (p(t1) − p(t0))) / (t1 − t0)

which holds whatever the vehicle does in the window (it needs no steady flight), and an
estimator that reports no bias gives 0 and changes nothing. The detour tracker
(:class:`avoidd.planning.trajectory.PathTracker`, "Velocity bias") adds the part across its
path to the velocity feed-forward, so the vehicle is where the path is from the first setpoint
instead of after the cross-track trim has been learnt over tens of metres.

Our choices (the paper has no such term):

* The window is :data:`WINDOW_S` vehicle seconds (2 s: the bias of the SIH traces wanders over
  tens of seconds, its fast part over 3 s; at 3 m/s a 2 s window spans 6 m, and a 5 ms error in
  an arrival time is 0.25 % of it), measured on the caller's clock (``time.monotonic()`` of
  arrival) and scaled by ``time_scale`` (vehicle seconds per clock second) for a simulator
  running faster than real time.
* No estimate (None) until the samples cover 3/4 of the window, or when two samples in it are
  more than a quarter of the window apart (a telemetry gap: the integral would be guessed).
* A position that jumps — moves more than :data:`JUMP_M` beyond what the reported velocity
  explains between two samples (an EKF reset or a GPS glitch) — starts the window again after
  the jump: the jump is no velocity and must not read as one for a whole window.
* The caller clamps what it uses (:data:`avoidd.flight.avoidance.VELOCITY_BIAS_LIMIT_MPS`).

All positions and velocities are (north, east) in one frame, the caller's.
"""

from __future__ import annotations

import math
from collections import deque
from itertools import pairwise

NE = tuple[float, float]

#: The estimation window, vehicle seconds (module docstring).
WINDOW_S = 2.0
#: A position step beyond what the velocity explains, metres: the history starts again.
JUMP_M = 0.5
#: How many clock seconds of samples are kept at most (a window at time_scale ≥ 0.5).
KEEP_S = 2.0 * WINDOW_S


class VelocityBias:
    """See the module docstring: :meth:`add` each telemetry sample, :meth:`estimate`."""

    def __init__(self, window_s: float = WINDOW_S, keep_s: float = KEEP_S) -> None:
        if not (window_s > 0 and keep_s >= window_s):
            msg = "window_s must be > 0 and keep_s >= window_s"
            raise ValueError(msg)
        self.window_s = window_s
        self.keep_s = keep_s
        self._samples: deque[tuple[float, NE, NE]] = deque()

    def add(self, t_s: float, position: NE, velocity: NE) -> None:
        """One sample: clock time, reported position and velocity. Out of order, repeated or
        not finite: ignored."""
        if not all(math.isfinite(x) for x in (t_s, *position, *velocity)):
            return
        if self._samples and t_s <= self._samples[-1][0]:
            return
        self._samples.append((t_s, position, velocity))
        while self._samples[0][0] < t_s - self.keep_s:
            self._samples.popleft()

    def estimate(self, time_scale: float = 1.0) -> NE | None:
        """The bias over the last window (module docstring), m/s in the vehicle's time; None
        without enough samples. Only the samples after the last jump count."""
        if not time_scale > 0 or len(self._samples) < 2:
            return None
        span = self.window_s / time_scale  # clock seconds
        t_end = self._samples[-1][0]
        window = [x for x in self._samples if x[0] >= t_end - span]
        integral_n = integral_e = 0.0
        first = 0
        for i, ((ta, pa, va), (tb, pb, vb)) in enumerate(pairwise(window)):
            dt = tb - ta
            step_n = 0.5 * (va[0] + vb[0]) * dt * time_scale
            step_e = 0.5 * (va[1] + vb[1]) * dt * time_scale
            if math.hypot(pb[0] - pa[0] - step_n, pb[1] - pa[1] - step_e) > JUMP_M:
                integral_n = integral_e = 0.0
                first = i + 1
                continue
            if dt > 0.25 * span:
                return None  # a telemetry gap: the integral would be guessed
            integral_n += step_n
            integral_e += step_e
        window = window[first:]
        if len(window) < 2 or window[-1][0] - window[0][0] < 0.75 * span:
            return None
        duration = (window[-1][0] - window[0][0]) * time_scale
        (n0, e0), (n1, e1) = window[0][1], window[-1][1]
        return ((integral_n - (n1 - n0)) / duration, (integral_e - (e1 - e0)) / duration)
