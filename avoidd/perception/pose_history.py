"""A short history of timestamped vehicle poses, to place a detection where the vehicle WAS.

A fused obstacle (§2.2–2.3) is measured in the body frame (Figure 2a) at its frame's timestamp
``t``; by the time the contour extraction has finished, the vehicle has flown on (at 2 m/s,
6–7 cm per camera frame; more when the fusion loop falls behind). Putting the detection into
the route frame with the pose of "now" would smear every obstacle along the track by the
processing delay, so the tracker asks this history for the pose *at* ``t``::

    history = PoseHistory()
    history.add(pose_from_state(vehicle.state, route.frame))   # on each telemetry update
    pose = history.at(obstacle.t)                              # PoseUnavailable if it cannot

The paper does not keep one (its obstacles go straight to the planner in the body frame); what
follows is our choice.

* **Clock.** Poses are stamped with ``time.monotonic()`` on arrival of the telemetry
  (:attr:`avoidd.flight.state.VehicleState.position_t_s`), the clock of the sensors' ``t_rx``
  and so of :attr:`avoidd.perception.obstacle.Obstacle.t`.
* **Frame.** Route-frame north/east/down metres (:class:`avoidd.planning.geo.LocalFrame` on
  the take-off point, the frame of ``SprayRun.report_obstacle``) and the heading in degrees
  clockwise from north, as PX4 reports it; roll and pitch in degrees (ATTITUDE, as last
  received when the position arrived: PX4 sends both at 50 Hz or more).
* **Inside the window**: linear interpolation of position (and velocity, when both ends have
  one) between the two poses around ``t``; the heading along the shorter arc (359° and 1°
  interpolate through 0°, never through 180°), roll and pitch linearly. Two poses more than
  ``max_gap_s`` apart are a telemetry dropout, not a segment: refused (``"gap"``), since
  over a long gap the vehicle may have turned or stopped.
* **Outside the window**: within ``max_extrapolate_s`` (0.1 s) of the newest pose (a camera
  frame read just after the last telemetry message: half of all frames at equal rates) or of
  the oldest (a detection just before the history began), extrapolated linearly with that end
  pose's velocity (the telemetry velocity if recorded, else the difference of the two end
  poses), the heading and attitude held (no yaw rate is known; on a row it is constant). At
  8 m/s a 0.1 s extrapolation with a velocity 10 % off is 8 cm. Farther out: refused,
  ``"too_new"`` (the telemetry is late or has stopped: a detection must not be placed with a
  guess) or ``"too_old"`` (older than anything kept). ``"empty"`` before the first pose.
* **Bounds.** Poses older than ``horizon_s`` (2 s) before the newest are dropped, and at most
  ``max_poses`` are kept; a pose older than the newest is refused (counted in
  :attr:`PoseHistory.out_of_order`), one with the same time replaces it.

Pure: no clock, no I/O.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from avoidd.flight.state import VehicleState
    from avoidd.planning.geo import LocalFrame

Reason = Literal["empty", "too_old", "too_new", "gap"]
Vector3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Pose:
    """Where the vehicle was at ``t``: route-frame metres, heading (degrees clockwise from
    north), optionally its velocity (north, east, down m/s), and its roll and pitch (degrees,
    0 when the telemetry has no attitude)."""

    t: float
    north_m: float
    east_m: float
    down_m: float
    heading_deg: float
    velocity_ned: Vector3 | None = None
    roll_deg: float = 0.0
    pitch_deg: float = 0.0

    def body_to_route(self, x_right: float, y_forward: float) -> tuple[float, float]:
        """A body-frame horizontal point (Figure 2a: ``X`` right, ``Y`` to the nose) in the
        route frame ``(north, east)``, with the vehicle level (heading only)."""
        psi = math.radians(self.heading_deg)
        c, s = math.cos(psi), math.sin(psi)
        return (self.north_m + y_forward * c - x_right * s,
                self.east_m + y_forward * s + x_right * c)

    def point_to_route(self, x_right: float, y_forward: float,
                       z_up: float) -> tuple[float, float, float]:
        """A body-frame point (Figure 2a, Eq. 4's frame) in the route frame: ``(north, east)``
        and its height above the body origin, through the full attitude (3-2-1: heading, pitch,
        roll). The radar is fixed to the body, so a vehicle pitched 12° nose down to
        accelerate looks 12° lower: its lower beam edge meets the ground 2.9 m ahead at 1.3 m
        instead of 4.9 m, and with the vehicle taken as level that ground return would be
        placed 0.5 m up, an obstacle."""
        psi, theta, phi = (math.radians(a) for a in (self.heading_deg, self.pitch_deg,
                                                     self.roll_deg))
        cps, sps = math.cos(psi), math.sin(psi)
        cth, sth = math.cos(theta), math.sin(theta)
        cph, sph = math.cos(phi), math.sin(phi)
        # FRD body axes: forward = Y, right = X, down = -Z.
        f, r, d = y_forward, x_right, -z_up
        north = (cps * cth * f + (cps * sth * sph - sps * cph) * r
                 + (cps * sth * cph + sps * sph) * d)
        east = (sps * cth * f + (sps * sth * sph + cps * cph) * r
                + (sps * sth * cph - cps * sph) * d)
        down = -sth * f + cth * sph * r + cth * cph * d
        return self.north_m + north, self.east_m + east, -down


class PoseUnavailable(LookupError):
    """No pose can be given at ``t``; ``reason`` says why (see the module docstring)."""

    def __init__(self, reason: Reason, t: float, detail: str) -> None:
        self.reason: Reason = reason
        self.t = t
        super().__init__(f"no pose at t={t:.3f}: {detail}")


def shortest_arc_deg(a_deg: float, b_deg: float, u: float) -> float:
    """The heading ``u`` of the way from ``a`` to ``b`` along the shorter arc, in [0, 360)."""
    delta = (b_deg - a_deg + 180.0) % 360.0 - 180.0
    heading = (a_deg + u * delta) % 360.0
    return 0.0 if heading >= 360.0 else heading  # -1e-17 % 360.0 is 360.0 in floating point


def _lerp(a: float, b: float, u: float) -> float:
    return a + u * (b - a)


class PoseHistory:
    """Timestamped poses with lookup at any ``t`` in (or just outside) the window."""

    def __init__(self, *, horizon_s: float = 2.0, max_poses: int = 256,
                 max_gap_s: float = 0.5, max_extrapolate_s: float = 0.1) -> None:
        for name, value in (("horizon_s", horizon_s), ("max_gap_s", max_gap_s)):
            if not (math.isfinite(value) and value > 0):
                msg = f"{name} must be > 0, got {value!r}"
                raise ValueError(msg)
        if not (math.isfinite(max_extrapolate_s) and max_extrapolate_s >= 0):
            msg = f"max_extrapolate_s must be >= 0, got {max_extrapolate_s!r}"
            raise ValueError(msg)
        if max_poses < 2:
            msg = f"max_poses must be at least 2, got {max_poses}"
            raise ValueError(msg)
        self.horizon_s = horizon_s
        self.max_gap_s = max_gap_s
        self.max_extrapolate_s = max_extrapolate_s
        self.max_poses = max_poses
        self._poses: list[Pose] = []
        self._times: list[float] = []
        self.out_of_order = 0

    def __len__(self) -> int:
        return len(self._poses)

    @property
    def newest(self) -> Pose | None:
        return self._poses[-1] if self._poses else None

    @property
    def oldest(self) -> Pose | None:
        return self._poses[0] if self._poses else None

    def add(self, pose: Pose) -> bool:
        """Record ``pose``; False (and counted) when it is older than the newest one."""
        values = (pose.t, pose.north_m, pose.east_m, pose.heading_deg)
        if not all(math.isfinite(v) for v in values):
            msg = f"pose must have a finite time, position and heading, got {pose}"
            raise ValueError(msg)
        if self._poses and pose.t < self._times[-1]:
            self.out_of_order += 1
            return False
        if self._poses and pose.t == self._times[-1]:
            self._poses.pop()
            self._times.pop()
        self._poses.append(pose)
        self._times.append(pose.t)
        cut = max(len(self._poses) - self.max_poses,
                  bisect.bisect_left(self._times, pose.t - self.horizon_s))
        if cut > 0:
            del self._poses[:cut], self._times[:cut]
        return True

    def at(self, t: float) -> Pose:
        """The pose at ``t`` (module docstring); :class:`PoseUnavailable` when there is none."""
        if not self._poses:
            raise PoseUnavailable("empty", t, "no pose recorded yet")
        first, last = self._poses[0], self._poses[-1]
        if t > last.t:
            return self._extrapolate(last, self._end_velocity(-1), t, "too_new")
        if t < first.t:
            return self._extrapolate(first, self._end_velocity(0), t, "too_old")
        i = bisect.bisect_left(self._times, t)
        if self._times[i] == t:
            return self._poses[i]
        p0, p1 = self._poses[i - 1], self._poses[i]
        if p1.t - p0.t > self.max_gap_s:
            raise PoseUnavailable("gap", t, f"telemetry gap of {p1.t - p0.t:.3f} s around it "
                                  f"(max_gap_s {self.max_gap_s} s)")
        u = (t - p0.t) / (p1.t - p0.t)
        velocity: Vector3 | None = None
        if p0.velocity_ned is not None and p1.velocity_ned is not None:
            v0, v1 = p0.velocity_ned, p1.velocity_ned
            velocity = (_lerp(v0[0], v1[0], u), _lerp(v0[1], v1[1], u), _lerp(v0[2], v1[2], u))
        return Pose(t, _lerp(p0.north_m, p1.north_m, u), _lerp(p0.east_m, p1.east_m, u),
                    _lerp(p0.down_m, p1.down_m, u),
                    shortest_arc_deg(p0.heading_deg, p1.heading_deg, u), velocity,
                    _lerp(p0.roll_deg, p1.roll_deg, u), _lerp(p0.pitch_deg, p1.pitch_deg, u))

    def _end_velocity(self, end: int) -> Vector3 | None:
        """The recorded velocity of the end pose, else the difference of the two end poses."""
        pose = self._poses[end]
        if pose.velocity_ned is not None:
            return pose.velocity_ned
        if len(self._poses) < 2:
            return None
        a, b = (self._poses[-2], self._poses[-1]) if end == -1 else (self._poses[0],
                                                                       self._poses[1])
        dt = b.t - a.t
        if dt > self.max_gap_s:
            return None
        return ((b.north_m - a.north_m) / dt, (b.east_m - a.east_m) / dt,
                (b.down_m - a.down_m) / dt)

    def _extrapolate(self, pose: Pose, velocity: Vector3 | None, t: float,
                     reason: Reason) -> Pose:
        dt = t - pose.t
        side = "after the newest" if dt > 0 else "before the oldest"
        if abs(dt) > self.max_extrapolate_s:
            raise PoseUnavailable(reason, t, f"{abs(dt):.3f} s {side} pose (max_extrapolate_s "
                                  f"{self.max_extrapolate_s} s)")
        if velocity is None:
            raise PoseUnavailable(reason, t, f"{abs(dt):.3f} s {side} pose and no velocity to "
                                  "extrapolate with")
        return replace(pose, t=t, north_m=pose.north_m + velocity[0] * dt,
                       east_m=pose.east_m + velocity[1] * dt,
                       down_m=pose.down_m + velocity[2] * dt, velocity_ned=velocity)


def pose_from_state(state: VehicleState, route_frame: LocalFrame) -> Pose | None:
    """The route-frame pose in a telemetry snapshot, stamped with ``state.position_t_s``.

    Position from GLOBAL_POSITION (lat/lon through ``route_frame``, the way ``SprayRun``
    locates the vehicle; ``down`` = −altitude above home, the route frame's datum), heading
    from the same message (MAVSDK's heading is GLOBAL_POSITION_INT's ``hdg``), velocity from
    LOCAL_POSITION_NED (PX4's local axes; over one field they are the route frame's to within
    micro-radians), roll and pitch from ATTITUDE as last received (0 before the first: level).
    None until position, heading and the stamp are all known.
    """
    p, t, heading = state.position, state.position_t_s, state.heading_deg
    if p is None or t is None or heading is None or not math.isfinite(heading):
        return None
    north, east, _ = route_frame.to_ned(p.lat_deg, p.lon_deg)
    v = state.velocity_ned
    velocity = None if v is None else (v.north_mps, v.east_mps, v.down_mps)
    a = state.attitude
    roll, pitch = (0.0, 0.0) if a is None else (a.roll_deg, a.pitch_deg)
    return Pose(t, north, east, -p.rel_alt_m, heading, velocity, roll, pitch)
