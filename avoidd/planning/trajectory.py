"""Flying a planned polyline: arc length, projection, a speed profile and the carrot (pure).

The planner (§2.4) returns turning points; the paper flies them one after another and stops at
each. Here the detour is flown as a continuous path so that it can start from motion and end
back on the row at spray speed (issue: avoid from motion). Each control tick the flight layer
asks :meth:`PathTracker.command` for a position and velocity setpoint
(``set_position_velocity_ned``), given the vehicle's position:

* **Projection.** The vehicle is projected onto the path within a window around the last
  projection (:data:`SEARCH_BACK_M` behind, :data:`SEARCH_AHEAD_M` ahead), so a path that
  doubles back on itself cannot make the tracker jump ahead or back.
* **Setpoint.** The position setpoint is the point :attr:`lead_m` × (profile speed / cruise,
  at least 0.1) ahead of the projection, the velocity feed-forward is the profile speed there
  along the path's tangent. PX4's position loop adds ``MPC_XY_P × (setpoint − position)`` to
  the feed-forward, so the cross-track error is pulled in and the vehicle runs slightly ahead
  of the profile speed by ``P × lead``; the lead is kept small so that this stays a few tenths
  of a metre per second, and shrinks with the profile so that a corner taken at 0.7 m/s is
  not flown at 1 m/s.
  Nothing here depends on time: the carrot is placed from where the vehicle *is*, so a slow
  link, a loaded companion computer or a simulator running faster than real time cannot make
  the setpoint run away from the vehicle. Convergence to within a radius of each turning point
  is never required — PX4 in offboard position hold sits 0.5–0.8 m from its setpoint (SIH
  traces), and a tracker that waited for 0.5 m might never advance.
* **Speed profile.** Cruise speed, limited at each interior turning point to
  ``cruise · max(min_corner_fraction, cos θ)`` for a turn of θ — and, with
  ``corner_overshoot_m``, to ``corner_overshoot_m / (response_s · sin θ)``: a vehicle that
  answers a new direction ``response_s`` late runs on about ``v · response_s · sin θ`` to the
  outside of the corner (at 3 m/s the fitted PX4 simulator overshot a 20° corner by 0.66 m, and
  cut a 57° slalom crossing to within 2.3 m of a tree planned at 3.25 m); past 90°, where the
  path doubles back, ``v · response_s`` (sin θ taken as 1: with sin 170° a replanned reversal
  was taken at 0.75 m/s, not 0.2, and run 0.53 m past) — approached and left with
  ``accel_mps2``; starting from ``start_speed_mps`` (the vehicle's speed now: 0 after a brake,
  the row speed when avoiding from motion). ``end_speed_mps`` is the speed at the path's end
  (the row speed when the mission resumes there, so the vehicle need not stop). With
  ``anticipate_s`` a slow-down is commanded that much flight time early: the speed sent is the
  lowest of the profile's from the carrot to ``anticipate_s · v`` beyond it (the whole window:
  the profile at its far end alone rises again once the window passes over a corner, and
  commanded 1.6 m/s, not 0.7, a second before a 20° corner at 3 m/s, which the vehicle ran
  0.7 m wide of), and a corner between the vehicle and its carrot at its own speed. PX4 follows a
  falling speed late (its velocity loop and the tilt it needs to brake), so a vehicle sent the
  profile itself reached a 90° corner at 2.3 m/s, not 0.3 m/s, and ran 1.2 m wide of it
  towards a tree at 5 m/s (closed loop); speeding up is never anticipated.
* **Cross-track trim** (with ``trim_gain_per_m`` > 0). PX4 holds an offboard position
  setpoint 0.5–0.8 m off in SIH (its EKF's velocity estimate is biased against the position's
  rate; the position loop settles ``bias / MPC_XY_P`` away), and a steady wind-model or tuning
  error does the same on a real airframe: along a detour that is a steady cross-track offset
  the setpoints alone never remove. The tracker integrates the vehicle's cross-track error
  vector (vehicle − its projection, a world-frame vector) over the *distance* flown along the
  path — ``trim += gain · error · Δs``, never over time, so a stalled vehicle winds nothing up
  — clamped to ``trim_limit_m``, and shifts the position setpoint by −trim across the path
  (the part of the trim along the tangent is left out: it would only change the speed). The
  estimate is a world-frame vector because the bias is: it carries through corners and into a
  replanned path (``trim_ne``). The flight layer's choice
  (:data:`avoidd.flight.avoidance.TRIM_GAIN_PER_M`): 0.3 /m (at 3 m/s an integral gain of
  0.9 /s against PX4's MPC_XY_P 0.95 /s, damping 0.5; at 1 m/s overdamped), limited to its
  tracking allowance (0.5 m, :data:`avoidd.flight.avoidance.TRIM_LIMIT_M`). On the pure
  simulator flying session 8's recorded detours (``python -m sitl.tracking_lab``, 3 seeds
  each) 0.15 /m gave a largest offset of 0.322 m at 3 m/s (0.322 at 1, 0.298 at 2, 0.340 at
  5 m/s), 0.3 /m 0.296 m (0.289, 0.267, 0.339), 0.45 /m 0.293 m; with 0.35 s of telemetry
  delay 0.418, 0.425 and 0.432 m: no oscillation, the gain is not taken further.
* **Cross-track and over-speed feedback** (with the vehicle's velocity given to
  :meth:`PathTracker.command`). PX4's position loop alone is a stiffness of MPC_XY_P
  (0.95 /s) on a vehicle whose velocity loop holds the airframe's drag with its integrator:
  after a corner the integrator still pushes along the old leg and unwinds at
  MPC_XY_VEL_I_ACC × error, so the vehicle ran 0.6–0.75 m wide of 20° corners at 3 m/s and
  flew 1.3–1.6 m/s where the profile said 0.75 (SIH's drag of 1 /s against an integrator
  of 0.4). Two corrections of the velocity feed-forward close that loop from here:
  ``−cross_gain_per_s · e − cross_damping · v_c`` across the path (``e`` the signed
  cross-track error of the given position from its projection, ``v_c`` the vehicle's
  velocity across the path), clamped to ``cross_limit_mps``; and along it the profile speed
  less ``overspeed_gain`` × what the vehicle flies above it (never below zero, never more
  than the profile: speeding up is left to PX4). Our choice, from the pure simulator
  flying the 16 recorded 3 m/s detours of the flight bench × 3 seeds (``python -m
  sitl.tracking_lab``): 2 /s, 1.0, 1.5 m/s and 1.0 took the largest offset from 0.75 m to
  0.33 m (on a straight line: from 0.47 to 0.34 m, the floor its turbulence leaves); 3 /s
  went unstable with 0.35 s of telemetry delay, 2 /s degraded to 0.44 m there.
* **Velocity bias** (with ``bias_limit_mps`` > 0 and a ``velocity_bias`` given to
  :meth:`PathTracker.command`: :mod:`avoidd.planning.velocity_bias`). PX4 flies the
  *reported* velocity, so a reported velocity ``b`` above the position's own rate moves the
  vehicle at ``−b`` against whatever it is sent, and the damping term above, fed the same
  reported velocity, pushes with it: the trim had to learn 2·b / MPC_XY_P, not b / MPC_XY_P
  (0.44 m for 0.21 m/s in ``sitl.tracking_lab``; a third of the 3 m/s detours there ran into
  its 0.5 m limit), and learnt it only over the distance flown. The bias across the path,
  clamped to ``bias_limit_mps``, is added to the velocity feed-forward and taken off the
  velocity the damping sees; along the path nothing changes (the over-speed feedback and the
  corner speeds were fitted with the along-track reading as it is). The trim learns what
  is left. On the pure simulator's recorded detours (session 10's two flight benches, 3
  seeds) the mean largest offset at 3 m/s went from 0.215/0.217 m to 0.189/0.181 m, the p90
  from 0.280/0.282 to 0.234/0.230 m.
* **Lag** (with ``lag_gain`` > 0 and the period ``dt_s`` given to :meth:`PathTracker.command`).
  The carrot is placed from the vehicle, so a vehicle held back — the estimator's velocity
  bias is whole at low speed (0.2–0.3 m/s in SIH), as much as a 110° corner's speed of
  0.21 m/s — settles ``bias / MPC_XY_P`` behind a carrot only a few centimetres ahead and
  never advances (a way out in the closed loop sat at its first corner until the stall
  timeout). Each command the shortfall of the progress against the speed last asked for ×
  ``dt_s`` (the setpoint period, vehicle seconds: nominal, so a late loop only underestimates
  it) is integrated, × ``lag_gain``, into an extra lead clamped to [0, ``lag_limit_m``]: held back,
  the carrot moves on at up to the profile's pace until PX4's pull beats the bias; keeping
  up, it shrinks back. The speed asked for is the profile's with the anticipated slow-down,
  not the profile at the vehicle: against that, a vehicle slowing 1 s ahead of a corner as
  told read as held back, the lead wound up to its 1 m limit, and PX4 flew a 0.58 m/s corner
  at 1.5 m/s (0.30 m off a 20° corner at 3 m/s in ``sitl.tracking_lab``).
* **Done** when the projection is within :attr:`done_m` of the end.

All positions are (north, east) metres in one frame, the caller's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise

NE = tuple[float, float]

#: How far behind the last projection the next one may fall, metres (the vehicle may drift
#: back a little; it never legitimately goes back further along its own path).
SEARCH_BACK_M = 1.0
#: How far ahead of the last projection the next one may be, metres: more than the vehicle
#: flies between two setpoints, less than the legs of a path that doubles back on itself.
SEARCH_AHEAD_M = 5.0


@dataclass(frozen=True, slots=True)
class Command:
    """One setpoint: position and velocity feed-forward (north, east), where along the path."""

    position: NE
    velocity: NE
    progress_m: float
    cross_track_m: float
    done: bool


class PathTracker:
    """See the module docstring. ``points`` are the polyline's vertices (≥ 2, distinct)."""

    def __init__(self, points: Sequence[NE], *, cruise_mps: float, accel_mps2: float,
                 start_speed_mps: float = 0.0, end_speed_mps: float = 0.0,
                 lead_m: float = 0.3, done_m: float = 0.5,
                 min_corner_fraction: float = 0.25, corner_overshoot_m: float | None = None,
                 response_s: float = 0.6, anticipate_s: float = 0.0,
                 trim_gain_per_m: float = 0.0, trim_limit_m: float = 1.0,
                 trim_ne: NE = (0.0, 0.0), cross_gain_per_s: float = 0.0,
                 cross_damping: float = 0.0, cross_limit_mps: float = 1.5,
                 overspeed_gain: float = 0.0, lag_gain: float = 0.0,
                 lag_limit_m: float = 1.0, bias_limit_mps: float = 0.0) -> None:
        pts = [points[0]]
        for p in points[1:]:
            if math.dist(p, pts[-1]) > 1e-6:
                pts.append(p)
        if len(pts) < 2:
            msg = "a path needs two distinct points"
            raise ValueError(msg)
        if not (cruise_mps > 0 and accel_mps2 > 0 and lead_m >= 0 and done_m > 0):
            msg = "cruise_mps, accel_mps2 and done_m must be > 0, lead_m >= 0"
            raise ValueError(msg)
        if not (trim_gain_per_m >= 0 and trim_limit_m >= 0):
            msg = "trim_gain_per_m and trim_limit_m must be >= 0"
            raise ValueError(msg)
        if not (cross_gain_per_s >= 0 and cross_damping >= 0 and cross_limit_mps >= 0
                and overspeed_gain >= 0):
            msg = "cross_gain_per_s, cross_damping, cross_limit_mps, overspeed_gain must be >= 0"
            raise ValueError(msg)
        if not (lag_gain >= 0 and lag_limit_m >= 0 and bias_limit_mps >= 0):
            msg = "lag_gain, lag_limit_m and bias_limit_mps must be >= 0"
            raise ValueError(msg)
        self.points = tuple(pts)
        self.cruise_mps = cruise_mps
        self.accel_mps2 = accel_mps2
        self.lead_m = lead_m
        self.done_m = done_m
        self.anticipate_s = max(0.0, anticipate_s)
        self.trim_gain_per_m = trim_gain_per_m
        self.trim_limit_m = trim_limit_m
        self._trim = _clamp(trim_ne, trim_limit_m)
        self.cross_gain_per_s = cross_gain_per_s
        self.cross_damping = cross_damping
        self.cross_limit_mps = cross_limit_mps
        self.overspeed_gain = overspeed_gain
        self.lag_gain = lag_gain
        self.lag_limit_m = lag_limit_m
        self.bias_limit_mps = bias_limit_mps
        self._lag = 0.0
        self._asked_mps = min(cruise_mps, max(0.0, start_speed_mps))
        self._cum = [0.0]
        for a, b in pairwise(pts):
            self._cum.append(self._cum[-1] + math.dist(a, b))
        self.length_m = self._cum[-1]
        self._corner_speed = [min(cruise_mps, max(0.0, start_speed_mps))]
        for a, b, c in zip(pts, pts[1:], pts[2:], strict=False):
            cos_turn = _cos_turn(a, b, c)
            v = cruise_mps * max(min_corner_fraction, cos_turn)
            # Past 90° the new leg heads back: a vehicle running on past the vertex is that
            # far from the path (the vertex is the nearest point of it), not d · sin θ.
            sin_turn = 1.0 if cos_turn < 0 else math.sqrt(max(0.0, 1.0 - min(1.0, cos_turn) ** 2))
            if corner_overshoot_m is not None and sin_turn > 1e-9:
                v = min(v, corner_overshoot_m / (response_s * sin_turn))
            self._corner_speed.append(v)
        self._corner_speed.append(min(cruise_mps, max(0.0, end_speed_mps)))
        self._progress = 0.0

    @property
    def progress_m(self) -> float:
        return self._progress

    @property
    def trim_ne(self) -> NE:
        """The cross-track trim learnt so far (module docstring), world-frame metres."""
        return self._trim

    def speed_at(self, s: float) -> float:
        """The profile speed at arc length ``s``: cruise, limited by every vertex's speed and
        the acceleration to and from it (v² ≤ v_k² + 2a·|s − s_k|)."""
        v2 = self.cruise_mps ** 2
        for s_k, v_k in zip(self._cum, self._corner_speed, strict=True):
            v2 = min(v2, v_k * v_k + 2.0 * self.accel_mps2 * abs(s - s_k))
        # From the start the vehicle may only speed up from its current speed; before a vertex
        # it must slow down to that vertex's speed. Both are covered by |s − s_k| above.
        return math.sqrt(max(0.0, v2))

    def lowest_speed(self, s0: float, s1: float) -> float:
        """The lowest profile speed over arc lengths ``[s0, s1]``: a vertex inside the window
        counts at its own speed (looking only at ``s1`` would miss a corner the window
        has already passed over, and command speed up before the vehicle reached it)."""
        v2 = self.cruise_mps ** 2
        for s_k, v_k in zip(self._cum, self._corner_speed, strict=True):
            gap = 0.0 if s0 <= s_k <= s1 else min(abs(s0 - s_k), abs(s1 - s_k))
            v2 = min(v2, v_k * v_k + 2.0 * self.accel_mps2 * gap)
        return math.sqrt(max(0.0, v2))

    def point_at(self, s: float) -> tuple[NE, NE]:
        """The point at arc length ``s`` (clamped to the path) and the unit tangent there."""
        s = min(max(s, 0.0), self.length_m)
        i = self._segment(s)
        a, b = self.points[i], self.points[i + 1]
        seg = self._cum[i + 1] - self._cum[i]
        u = (s - self._cum[i]) / seg
        t = ((b[0] - a[0]) / seg, (b[1] - a[1]) / seg)
        return (a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])), t

    def project(self, p: NE) -> tuple[float, float]:
        """Arc length of the nearest point in the search window (module docstring), and the
        distance to it."""
        lo = max(0.0, self._progress - SEARCH_BACK_M)
        hi = min(self.length_m, self._progress + SEARCH_AHEAD_M)
        best_s, best_d = lo, math.inf
        for i, (a, b) in enumerate(pairwise(self.points)):
            if self._cum[i + 1] < lo or self._cum[i] > hi:
                continue
            dn, de = b[0] - a[0], b[1] - a[1]
            seg2 = dn * dn + de * de
            u = ((p[0] - a[0]) * dn + (p[1] - a[1]) * de) / seg2
            s = min(max(self._cum[i] + max(0.0, min(1.0, u)) * math.sqrt(seg2), lo), hi)
            q, _ = self.point_at(s)
            d = math.dist(p, q)
            if d < best_d - 1e-9:
                best_s, best_d = s, d
        return best_s, best_d

    @property
    def lag_m(self) -> float:
        """The extra lead learnt so far (module docstring, "Lag"), metres."""
        return self._lag

    def command(self, position: NE, velocity: NE | None = None,
                dt_s: float | None = None, velocity_bias: NE | None = None) -> Command:
        """The setpoint for a vehicle at ``position``; progress only moves forward. With the
        vehicle's ``velocity`` the feedback of the module docstring is added; with the period
        ``dt_s`` since the last command, the lag; with the reported velocity's
        ``velocity_bias`` (and ``bias_limit_mps`` > 0), its compensation."""
        s, cross = self.project(position)
        advanced = max(0.0, s - self._progress)
        if dt_s is not None and self.lag_gain > 0 and math.isfinite(s):
            # Against the speed last asked for (the anticipated slow-down included): against the
            # profile at the vehicle, a vehicle slowing for a corner ahead as it was told to
            # read as held back, and the extra lead carried it through the corner too fast.
            shortfall = self._asked_mps * dt_s - advanced
            self._lag = min(self.lag_limit_m,
                            max(0.0, self._lag + self.lag_gain * shortfall))
        self._progress = max(self._progress, s)
        if self.trim_gain_per_m > 0 and advanced > 0:
            # The error where the vehicle is (its own projection), before the progress clamp.
            at, _ = self.point_at(s)
            k = self.trim_gain_per_m * advanced
            self._trim = _clamp((self._trim[0] + k * (position[0] - at[0]),
                                 self._trim[1] + k * (position[1] - at[1])), self.trim_limit_m)
        s = self._progress
        # The lead adds MPC_XY_P × lead to the speed PX4 flies: scaled with the profile, so a
        # corner taken at 0.7 m/s is not flown at 1 m/s (never under a tenth of it).
        lead = self.lead_m * max(0.1, self.speed_at(s) / self.cruise_mps) + self._lag
        target_s = min(self.length_m, s + lead)
        target, tangent = self.point_at(target_s)
        along = self._trim[0] * tangent[0] + self._trim[1] * tangent[1]
        target = (target[0] - (self._trim[0] - along * tangent[0]),
                  target[1] - (self._trim[1] - along * tangent[1]))
        speed = self.speed_at(target_s)
        if self.anticipate_s > 0:
            speed = self.lowest_speed(target_s, target_s + speed * self.anticipate_s)
            # A corner between the vehicle and its carrot is still ahead of the vehicle.
            for s_k, v_k in zip(self._cum[1:], self._corner_speed[1:], strict=True):
                if s <= s_k < target_s:
                    speed = min(speed, v_k)
        self._asked_mps = speed
        vel = (tangent[0] * speed, tangent[1] * speed)
        if velocity is not None:
            vel = self._feedback(position, velocity, s, tangent, speed, velocity_bias)
        done = self.length_m - s <= self.done_m
        return Command(target, vel, s, cross, done)

    def _feedback(self, position: NE, velocity: NE, s: float, tangent: NE,
                  speed: float, bias: NE | None) -> NE:
        """The velocity feed-forward with the cross-track and over-speed corrections and
        the bias compensation (module docstring): ``tangent`` and ``speed`` at the carrot,
        ``s`` the progress."""
        plain = (tangent[0] * speed, tangent[1] * speed)
        over = max(0.0, velocity[0] * tangent[0] + velocity[1] * tangent[1] - speed)
        speed = max(0.0, speed - self.overspeed_gain * over)
        at, _ = self.point_at(s)
        # Across the leg flown from here on: at a vertex (where a vehicle outside the corner
        # projects) the leg after it, towards which the vehicle must come back; the leg
        # before would measure its overshoot along that leg, as no error at all.
        leg = self._leg_from(s)
        (an, ae), (bn, be) = self.points[leg], self.points[leg + 1]
        length = self._cum[leg + 1] - self._cum[leg]
        normal = (-(be - ae) / length, (bn - an) / length)
        error = (position[0] - at[0]) * normal[0] + (position[1] - at[1]) * normal[1]
        bias_across = 0.0
        if bias is not None and self.bias_limit_mps > 0 and all(map(math.isfinite, bias)):
            bias_across = max(-self.bias_limit_mps, min(self.bias_limit_mps,
                                                         bias[0] * normal[0] + bias[1] * normal[1]))
        # The vehicle's own motion across the path: the reported velocity less its bias.
        across = velocity[0] * normal[0] + velocity[1] * normal[1] - bias_across
        push = -self.cross_gain_per_s * error - self.cross_damping * across + bias_across
        if not (math.isfinite(push) and math.isfinite(speed)):
            return plain  # a position or velocity that is no number earns no correction
        push = max(-self.cross_limit_mps, min(self.cross_limit_mps, push))
        return (tangent[0] * speed + push * normal[0], tangent[1] * speed + push * normal[1])

    def _leg_from(self, s: float) -> int:
        """The leg flown from arc length ``s`` on (at a vertex, the one after it)."""
        for i in range(len(self.points) - 1):
            if s < self._cum[i + 1]:
                return i
        return len(self.points) - 2

    def _segment(self, s: float) -> int:
        for i in range(len(self.points) - 1):
            if s <= self._cum[i + 1]:
                return i
        return len(self.points) - 2


def _clamp(v: NE, limit: float) -> NE:
    n = math.hypot(*v)
    return v if n <= limit else (v[0] * limit / n, v[1] * limit / n)


def _cos_turn(a: NE, b: NE, c: NE) -> float:
    u = (b[0] - a[0], b[1] - a[1])
    w = (c[0] - b[0], c[1] - b[1])
    lu, lw = math.hypot(*u), math.hypot(*w)
    return (u[0] * w[0] + u[1] * w[1]) / (lu * lw)


def remainder(points: Sequence[NE], s: float) -> list[NE]:
    """The part of the polyline ``points`` after arc length ``s`` (its point at ``s`` first);
    the last point alone when ``s`` is at or past the end."""
    travelled = 0.0
    for i, (a, b) in enumerate(pairwise(points)):
        seg = math.dist(a, b)
        if travelled + seg > s:
            u = max(0.0, s - travelled) / seg
            return [(a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])), *points[i + 1:]]
        travelled += seg
    return [points[-1]]


def section(points: Sequence[NE], s0: float, s1: float) -> list[NE]:
    """The part of the polyline ``points`` between arc lengths ``s0`` and ``s1`` (clamped to
    the polyline; at least one point)."""
    rest = remainder(points, s0)
    length = max(0.0, s1 - max(0.0, s0))
    out = [rest[0]]
    for a, b in pairwise(rest):
        seg = math.dist(a, b)
        if seg >= length:
            u = length / seg if seg > 0 else 0.0
            out.append((a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])))
            return out
        out.append(b)
        length -= seg
    return out


def extend(points: Sequence[NE], direction: NE, length_m: float) -> list[NE]:
    """``points`` with one more vertex ``length_m`` beyond the last along unit ``direction``."""
    last = points[-1]
    return [*points, (last[0] + direction[0] * length_m, last[1] + direction[1] * length_m)]
