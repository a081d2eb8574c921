"""The avoidance manoeuvre (§2.4, §2.6): plan around the obstacle, fly it offboard, rejoin.

:class:`AvoidanceExecutor` flies one manoeuvre for :class:`avoidd.flight.spray_run.SprayRun`
when an obstacle is ahead on the row being sprayed. The paper reacts at a fixed 3 m and stops;
here the detour is planned while the vehicle is still flying when the obstacle is known early
enough (from motion), and the paper's brake-then-plan is the fallback:

1. **From motion** (``from_motion=True``: the obstacle is inside the planning horizon but
   beyond the braking point, :meth:`SprayRun.warning_distance`). The detour is planned from
   where the vehicle will be after ``lead_s`` (the sensing-to-setpoint latency) of flight at
   its current velocity; the pump goes off and offboard starts with a position *and velocity*
   setpoint continuous with the current motion, so there is no stop before the first turn. If
   no path exists from there, the vehicle brakes and 2. follows.
2. **Brake, then plan.** ``pause_mission`` (PX4 Hold keeps the current item) and the pump off;
   wait until the ground speed is below :data:`STOPPED_MPS` (bounded by
   :data:`BRAKE_TIMEOUT_S`), so the grid is laid around where the vehicle actually stopped.
   PX4 may stop closer than planned (its stop is jerk-limited, with a slow tail): if the
   vehicle ends inside the planning inflation, :func:`~avoidd.planning.detour.plan_detour`'s
   way out (``reach_m``) first leads it straight away through ever-growing clearance; Hold
   and hand-over only when no such way exists.
3. **Plan.** :func:`avoidd.planning.detour.plan_detour` rasterises the obstacles, inflated by
   half the wheelbase plus ``avoidance.safety_margin_m`` (:func:`~avoidd.planning.raster.
   inflation_m`, the *safety radius*) plus :data:`TRACKING_ALLOWANCE_M` for the difference
   between the planned and the flown track, and the field outside its boundary, on the
   row-aligned grid of ``grid_extent_m`` at ``grid_resolution_m``, and plans with
   ``planner_method`` (§2.4) to the rejoin point on the current row beyond the obstacles. The
   planner is pure CPU work and runs in the run's
   :class:`~avoidd.flight.planning_worker.PlanningWorker` process when it has one (never
   sharing the interpreter lock with the event loop), else in a worker thread
   (``asyncio.to_thread``), so telemetry keeps flowing.
   :class:`~avoidd.errors.NoPathError` from the stop → the vehicle stays in Hold and the
   outcome says why.
4. **Fly.** The planned polyline (extended :data:`REJOIN_RUNOUT_M` along the row) is flown
   as a continuous path by :class:`~avoidd.planning.trajectory.PathTracker`: every
   :data:`SETPOINT_PERIOD_S` a position setpoint :data:`CARROT_LEAD_M` ahead of the vehicle's
   projection on the path, with the profile speed along the path as velocity feed-forward
   (``set_position_velocity_ned``), yaw along the direction of travel. Progress is measured
   along the path, never by waiting to come within a radius of a turning point: PX4 in
   offboard position hold sits 0.5–0.8 m from its setpoint (SIH traces).
5. **Rejoin.** At the rejoin point, still in offboard and still moving, the caller's
   ``rejoin`` hook makes the next row item current, turns the pump on and switches straight to
   mission mode, so the vehicle carries on along the row at spray speed.

Coordinates. The route and the detour are in the route's :class:`~avoidd.planning.geo.
LocalFrame` (take-off point). PX4's offboard NED is about its EKF origin
(``gps_global_origin()``), which in general is elsewhere (the boot point, not the take-off
point); :class:`Frames` converts between them through lat/lon with PX4's own projection,
never by assuming the two coincide. The vehicle's route-frame position is taken from its
global position (lat/lon), its PX4 position from LOCAL_POSITION_NED.

Watchdog. MAVSDK re-sends the last setpoint at 20 Hz on its own thread even when the code
that produced it has stalled, which hides a stalled controller from PX4's offboard-loss
failsafe. The setpoints here therefore go through an :class:`~avoidd.flight.vehicle.
OffboardSession` with ``watchdog_s = avoidance.setpoint_timeout_s``: no fresh setpoint for
that long (wall-clock seconds on the companion computer) → offboard stopped, PX4 in Hold.
The producer (:meth:`AvoidanceExecutor._produce`) runs as its own task and is supervised:
once the watchdog has fired it is cancelled and the outcome is ``"watchdog"``. A producer
that blocks the whole event loop (synchronous code) also stops the watchdog task; that case
is left to PX4's failsafe only if MAVSDK's resend stops too, i.e. it is *not* covered.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from typing import Any, Literal

import structlog

from avoidd.config import FieldConfig, VehicleConfig
from avoidd.errors import FlightError, NoPathError
from avoidd.flight.planning_worker import PlanningWorker
from avoidd.flight.state import FlightMode, PositionNed, VehicleState, VelocityNed
from avoidd.flight.vehicle import OffboardSession, Vehicle
from avoidd.planning.coverage import Route, Row
from avoidd.planning.detour import Detour, detour_conflict, plan_detour
from avoidd.planning.geo import LocalFrame
from avoidd.planning.raster import Circle, clearance_m, inflation_m
from avoidd.planning.trajectory import PathTracker, extend, remainder, section

log = structlog.get_logger()

NE = tuple[float, float]
Outcome = Literal["flown", "no_path", "deferred", "watchdog", "failed", "braking"]
Start = Literal["motion", "stop"]

#: Below this ground speed the vehicle counts as stopped after the pause (m/s).
STOPPED_MPS = 0.3
#: Longest wait for the brake, wall-clock seconds; planning starts from wherever it is then.
BRAKE_TIMEOUT_S = 10.0
#: How often the producer sends a setpoint, wall-clock seconds (20 Hz, MAVSDK's own resend
#: rate; the watchdog limit of 0.5 s is ten periods).
SETPOINT_PERIOD_S = 0.05
#: The carrot: the position setpoint this far ahead of the vehicle's projection on the path, m.
#: Small, because PX4's position loop turns it into MPC_XY_P × lead of extra speed.
CARROT_LEAD_M = 0.3
#: The detour is flown with this fraction of ``airframe.max_accel_mps2`` when speeding up or
#: slowing for a corner: PX4's own limits are higher, and a gentle profile is tracked closer.
DETOUR_ACCEL_FRACTION = 0.75
#: Corner speeds of the detour (trajectory.PathTracker): at most this overshoot to the outside
#: of a turning point, metres (our choice: within the tracking allowance), for a vehicle that
#: answers a new direction RESPONSE_S late: 1 s, because with 0.6 s (the fitted simulator's
#: response) the real PX4 SITL cut a slalom crossing at 3 m/s to 2.40 m of a tree planned at
#: 3.25 m, inside the 2.5 m safety radius; with 1 s it stays outside. 0.2 m, not the 0.25 of
#: the first fit: with the cross-track feedback below, the corners were what was left of the
#: offset at 3 m/s (0.33 m at most on the pure simulator's recorded detours; 0.31 with 0.2).
CORNER_OVERSHOOT_M = 0.2
RESPONSE_S = 1.0
#: The tracker's cross-track trim (trajectory.PathTracker): gain per metre flown and limit, m.
#: The limit is the tracking allowance (defined below): a trim learnt against an offset that
#: then vanishes (an EKF reset) moves the vehicle off the path by at most what the planning
#: inflation already keeps for tracking, never into the safety radius.
TRIM_GAIN_PER_M = 0.3  # trajectory's docstring, "Cross-track trim": how it was chosen
TRIM_LIMIT_M = 0.5
#: The tracker's cross-track and over-speed feedback (trajectory.PathTracker): gain per
#: second, damping, clamp (m/s) and over-speed gain. Our choice, tried on the pure simulator
#: against the flight bench's recorded detours (see trajectory's docstring): a stiffer gain
#: (3 /s) oscillated with 0.35 s of telemetry delay, which a loaded link can give.
CROSS_GAIN_PER_S = 2.0
CROSS_DAMPING = 1.0
CROSS_LIMIT_MPS = 1.5
OVERSPEED_GAIN = 1.0
#: The tracker's lag integrator (trajectory.PathTracker, "Lag"): gain and limit, m. Our
#: choice: half the shortfall, at most 1 m of extra lead (PX4's pull of ~1 m/s at most).
LAG_GAIN = 0.5
LAG_LIMIT_M = 1.0
#: The largest reported-velocity bias across the path the tracker compensates
#: (trajectory.PathTracker, "Velocity bias"), m/s. A wrong estimate moves the vehicle
#: (1 + CROSS_DAMPING) × error / (CROSS_GAIN_PER_S + MPC_XY_P) off the path at most: 0.34 m
#: at this limit, inside the tracking allowance. EKF2 on SIH reads 0.1–0.7 m/s.
VELOCITY_BIAS_LIMIT_MPS = 0.5
#: A prepared detour is flown only if its start is within this distance across the row
#: of where the vehicle would plan from, m (it flies a straight line to the start).
PREPARED_ACROSS_M = 0.5
#: ... and only if the point the vehicle plans from is not past that start by more than this
#: along the row, m: a trigger a monitor tick late, or a slower vehicle than at the
#: preparation, lands a few decimetres on, which leaves it on the first leg's line (the
#: tracker takes it up from its projection); further on, the first turn may be behind it.
PREPARED_PAST_M = 0.5
#: The path is extended this far along the row past the rejoin point (so the feed-forward at
#: the handover points down the row), metres.
REJOIN_RUNOUT_M = 5.0
#: The mission takes over this close (along the path) before the rejoin point, metres.
REJOIN_TOLERANCE_M = 0.5
#: No progress of STALL_PROGRESS_M along the path for STALL_TIMEOUT_S wall-clock seconds →
#: the detour is abandoned (Hold).
STALL_PROGRESS_M = 0.2
STALL_TIMEOUT_S = 20.0

#: An unresolved conflict mid-detour (no new path yet) is planned again this much further
#: along the path, metres.
DEFER_STEP_M = 1.0
#: A replan mid-detour starts at least this far along the old path, metres (see _splice);
#: the new path keeps the old one from SPLICE_BACK_M behind the vehicle on.
SPLICE_MIN_M = 2.0
SPLICE_BACK_M = 1.0

#: Added to the obstacle inflation when planning, metres. The planned path keeps the safety
#: radius (half the wheelbase + ``safety_margin_m``) from every obstacle, and its turning points
#: lie on that boundary; the flown track deviates from it by the hover wobble (≈ 0.5 m in the
#: simulator's default turbulence, similar to GNSS-RTK-less PX4 position hold) and cuts
#: corners by up to the acceptance radius, always towards the obstacle the path wraps around.
#: Measured against the simulator's truth without the allowance, the closest approach fell
#: 0.1 m below the safety radius on one seed of three; the allowance keeps that budget out of
#: the safety margin, which stays for what avoidd cannot measure (obstacle size error, §4).
TRACKING_ALLOWANCE_M = 0.5
#: The steepest angle at which a detour's last leg meets the row, degrees (planning.detour,
#: step 5). Our choice: the 45° of the grid's shortest path left 2.5 m of overshoot at 3 m/s in
#: the closed-loop Scenario A; a 20° leg is one the approach legs showed PX4 tracks within
#: 0.3 m.
REJOIN_ANGLE_DEG = 20.0

#: A coroutine run before each setpoint is sent (index, setpoint): an observation point, and
#: the fault-injection point for the stalled-producer test.
SetpointHook = Callable[[int, PositionNed], Awaitable[None]]


def detour_tracker(points: Sequence[NE], *, cruise_mps: float, start_speed_mps: float,
                   max_accel_mps2: float, trim_ne: NE = (0.0, 0.0)) -> PathTracker:
    """The tracker a detour is flown with (``points`` in PX4's frame, the runout included):
    this module's profile, trim and feedback constants; ending at cruise speed, where the
    mission takes over."""
    return PathTracker(points, cruise_mps=cruise_mps,
                       accel_mps2=DETOUR_ACCEL_FRACTION * max_accel_mps2,
                       start_speed_mps=start_speed_mps, end_speed_mps=cruise_mps,
                       lead_m=CARROT_LEAD_M, corner_overshoot_m=CORNER_OVERSHOOT_M,
                       response_s=RESPONSE_S, anticipate_s=RESPONSE_S,
                       trim_gain_per_m=TRIM_GAIN_PER_M, trim_limit_m=TRIM_LIMIT_M,
                       trim_ne=trim_ne, cross_gain_per_s=CROSS_GAIN_PER_S,
                       cross_damping=CROSS_DAMPING, cross_limit_mps=CROSS_LIMIT_MPS,
                       overspeed_gain=OVERSPEED_GAIN, lag_gain=LAG_GAIN,
                       lag_limit_m=LAG_LIMIT_M, bias_limit_mps=VELOCITY_BIAS_LIMIT_MPS)


def planning_inflation_m(config: VehicleConfig) -> float:
    """Obstacle inflation for the detour grid: safety radius + :data:`TRACKING_ALLOWANCE_M`."""
    return inflation_m(config.airframe.wheelbase_m,
                       config.avoidance.safety_margin_m) + TRACKING_ALLOWANCE_M


class Frames:
    """The route frame (take-off point) and PX4's local frame (EKF origin), through lat/lon."""

    def __init__(self, route_frame: LocalFrame, px4_origin: LocalFrame) -> None:
        self.route = route_frame
        self.px4 = px4_origin

    def route_to_px4(self, north: float, east: float) -> NE:
        lat, lon, _ = self.route.to_geodetic(north, east)
        n, e, _ = self.px4.to_ned(lat, lon)
        return n, e

    def px4_to_route(self, north: float, east: float) -> NE:
        lat, lon, _ = self.px4.to_geodetic(north, east)
        n, e, _ = self.route.to_ned(lat, lon)
        return n, e

    def vehicle_route_ne(self, state: VehicleState) -> NE | None:
        """The vehicle's route-frame (north, east) from its global position, None if unknown."""
        if state.position is None:
            return None
        n, e, _ = self.route.to_ned(state.position.lat_deg, state.position.lon_deg)
        return n, e


@dataclass
class DetourRecord:
    """What one manoeuvre did, for the log and the metrics file (route-frame metres)."""

    row_index: int
    started_at_ne: NE
    obstacles: list[tuple[float, float, float]]
    start: Start = "stop"
    outcome: Outcome = "failed"
    reason: str = ""
    planned_ne: list[NE] = field(default_factory=list)
    planned_length_m: float = 0.0
    planned_min_clearance_m: float = math.nan
    flown_ne: list[NE] = field(default_factory=list)
    duration_s: float = 0.0
    plan_time_s: float = 0.0
    rejoin_ne: NE | None = None
    #: What started it: the nearest obstacle surface ahead, the braking point, the planning
    #: horizon and the ground speed then (SprayRun fills it in).
    trigger: dict[str, float] = field(default_factory=dict)
    #: Clearance to the nearest obstacle surface where the vehicle stopped (brake first only).
    stopped_clearance_m: float = math.nan
    #: Each replan mid-detour (AvoidanceExecutor._produce): why, where, what came of it.
    replans: list[dict[str, object]] = field(default_factory=list)
    #: The plans flown before the last replan (``planned_ne`` is the last).
    earlier_plans: list[list[NE]] = field(default_factory=list)
    #: Flown from a detour planned ahead of the trigger (AvoidanceExecutor.prepare).
    prepared: bool = False

    @property
    def flown_length_m(self) -> float:
        return sum(math.dist(a, b) for a, b in pairwise(self.flown_ne))

    @property
    def max_offset_m(self) -> float:
        """Largest distance from a flown sample to the planned polyline (nan without both).

        Each plan is taken with its first leg extended :data:`APPROACH_M` back: the first
        samples of a detour from motion can lie behind its start on the line the vehicle came
        along (the plan starts where the vehicle *will* be), and that is lag along the track,
        not an offset from it."""
        return self._max_offset()[0]

    @property
    def max_offset_at_ne(self) -> NE | None:
        """The flown sample :attr:`max_offset_m` was measured at (None without one)."""
        return self._max_offset()[1]

    def _max_offset(self) -> tuple[float, NE | None]:
        plans = [_approach(p) for p in (*self.earlier_plans, self.planned_ne) if len(p) >= 2]
        if not plans or not self.flown_ne:
            return math.nan, None
        return max(((min(_distance_to_polyline(p, plan) for plan in plans), p)
                    for p in self.flown_ne), key=lambda x: x[0])

    def as_dict(self) -> dict[str, object]:
        offset, at = self._max_offset()
        return {
            "row": self.row_index, "start": self.start, "outcome": self.outcome,
            "reason": self.reason,
            "started_at_ne": list(self.started_at_ne), "obstacles": self.obstacles,
            "planned_ne": [list(p) for p in self.planned_ne],
            "planned_length_m": _num(self.planned_length_m),
            "planned_min_clearance_m": _num(self.planned_min_clearance_m),
            "flown_length_m": _num(self.flown_length_m),
            "max_offset_m": _num(offset), "max_offset_at_ne": None if at is None else list(at),
            "duration_s": round(self.duration_s, 3), "plan_time_s": round(self.plan_time_s, 4),
            "rejoin_ne": None if self.rejoin_ne is None else list(self.rejoin_ne),
            "trigger": self.trigger,
            "stopped_clearance_m": _num(self.stopped_clearance_m),
            "replans": self.replans, "prepared": self.prepared,
        }


def _num(x: float) -> float | None:
    return None if not math.isfinite(x) else round(x, 3)


#: How far back along its first leg a plan is extended for the offset measure, metres.
APPROACH_M = 3.0


def _approach(plan: Sequence[NE]) -> list[NE]:
    (n0, e0), (n1, e1) = plan[0], plan[1]
    length = math.hypot(n1 - n0, e1 - e0)
    if length == 0:
        return list(plan)
    k = APPROACH_M / length
    return [(n0 - k * (n1 - n0), e0 - k * (e1 - e0)), *plan]


def _distance_to_polyline(p: NE, line: Sequence[NE]) -> float:
    best = math.inf
    for a, b in pairwise(line):
        dn, de = b[0] - a[0], b[1] - a[1]
        length2 = dn * dn + de * de
        t = 0.0 if length2 == 0 else max(0.0, min(1.0, ((p[0] - a[0]) * dn
                                                         + (p[1] - a[1]) * de) / length2))
        best = min(best, math.hypot(p[0] - a[0] - t * dn, p[1] - a[1] - t * de))
    return best


def field_ne(route: Route, field_cfg: FieldConfig | None) -> list[NE] | None:
    """The field boundary in the route frame (None: no boundary constraint)."""
    if field_cfg is None:
        return None
    return [_ne(route.frame, lat, lon) for lat, lon in field_cfg.boundary]


def _ne(frame: LocalFrame, lat: float, lon: float) -> NE:
    n, e, _ = frame.to_ned(lat, lon)
    return (n, e)


#: Rejoin hook: called with the rejoin point (route frame) while offboard is still active and
#: the vehicle is still flying the detour; it resumes the mission (a mode change straight from
#: offboard to mission, so the vehicle need not stop at the rejoin point).
RejoinHook = Callable[[NE], Awaitable[None]]


class AvoidanceExecutor:
    """Flies one manoeuvre at a time (see the module docstring)."""

    def __init__(self, vehicle: Vehicle, route: Route, config: VehicleConfig, frames: Frames,
                 *, field_cfg: FieldConfig | None = None, pump_actuator: int = 1,
                 pump_off: float = -1.0, before_setpoint: SetpointHook | None = None,
                 on_first_setpoint: Callable[[], None] | None = None,
                 planner: PlanningWorker | None = None) -> None:
        self._v = vehicle
        # Never started, a PlanningWorker plans in threads (tests, sim-run).
        self._planner = planner if planner is not None else PlanningWorker()
        self._route = route
        self._cfg = config
        self._frames = frames
        self._field_ne = field_ne(route, field_cfg)
        self._zones_ne = [[_ne(route.frame, lat, lon) for lat, lon in zone]
                          for zone in (field_cfg.exclusion_zones if field_cfg else ())]
        self._pump_actuator = pump_actuator
        self._pump_off = pump_off
        self._before_setpoint = before_setpoint
        self._on_first_setpoint = on_first_setpoint
        #: The safety radius: half the wheelbase plus the safety margin (§2.4).
        self.safety_radius_m = inflation_m(config.airframe.wheelbase_m,
                                           config.avoidance.safety_margin_m)
        #: What the obstacles are grown by for planning: the safety radius plus the tracking
        #: allowance (see :data:`TRACKING_ALLOWANCE_M`).
        self.inflation_m = planning_inflation_m(config)

    async def execute(self, row_index: int, obstacles: Sequence[Circle], *, cruise_mps: float,
                      rejoin: RejoinHook, from_motion: bool = False,
                      brake_if_no_path: bool = True, lead_s: float = 0.0,
                      time_scale: float = 1.0,
                      on_start: Callable[[Start], None] | None = None,
                      clear_past_rejoin_m: float = 0.0,
                      brake_past_rejoin_m: float = 0.0,
                      prepared: Detour | None = None) -> DetourRecord:
        """Plan and fly the detour on ``row_index``; returns what happened.

        ``from_motion``: plan from where the vehicle will be ``lead_s`` seconds of flight from
        now and enter offboard already flying the detour at its current speed; if that plan
        fails, brake and plan from the stop — or, with ``brake_if_no_path=False`` (the
        obstacle is still beyond the braking point), return ``"deferred"`` with the vehicle
        still flying its mission, so the caller can try again closer (a rejoin point past a
        far obstacle may lie beyond the planning grid). Otherwise brake first.
        ``time_scale`` is vehicle seconds per wall-clock second (a simulator running faster
        than real time): the
        setpoints are placed for where the vehicle will be when they arrive, one setpoint
        period of *vehicle* time ahead. ``on_start`` is called once the manoeuvre really
        begins (a plan from motion, or the brake), never for ``"deferred"``. On ``"flown"``
        ``rejoin``
        has resumed the mission; on any other outcome the vehicle is in Hold (where it stopped,
        or where the watchdog stopped it). FlightError from a command propagates (the caller
        holds and reports).

        ``obstacles`` is read again while the detour is flown (the caller's live list: the
        tracker confirms and refines obstacles mid-detour); see "Replanning" in
        :meth:`_produce`. ``clear_past_rejoin_m``: the room wanted between the rejoin point
        and the next obstacle on the row (the planning horizon at cruise speed);
        ``brake_past_rejoin_m``: less room than this (the braking point) and no new plan →
        brake now rather than rejoin into it. ``prepared``: a detour planned ahead from where
        the vehicle was expected to be now (:meth:`prepare`), flown instead of planning when
        :meth:`_check_prepared` finds it still good.
        """
        t0 = time.monotonic()
        row = self._route.rows[row_index]
        fly = _FlyArgs(row, obstacles, cruise_mps, rejoin, time_scale, lead_s,
                       clear_past_rejoin_m, brake_past_rejoin_m)
        record: DetourRecord | None = None
        if from_motion:
            state = self._v.state
            here = self._frames.vehicle_route_ne(state)
            assert here is not None  # healthy on connect: the global position is known
            vn, ve = velocity_ne(state)
            ahead = (here[0] + vn * lead_s, here[1] + ve * lead_s)
            record = DetourRecord(row_index, here,
                                  [(c.x, c.y, 2 * c.radius_m) for c in obstacles], start="motion")
            t_plan = time.monotonic()
            try:
                detour = None if prepared is None else self._check_prepared(
                    prepared, here, ahead, fly)
                record.prepared = detour is not None
                if detour is None:
                    detour = await self._plan_async(ahead, row, list(obstacles), escape=False)
            except NoPathError as err:
                if not brake_if_no_path:
                    record.outcome, record.reason = "deferred", str(err)
                    record.plan_time_s = time.monotonic() - t_plan
                    log.info("avoid.deferred", row=row_index, reason=str(err),
                             action="flying on; planning again closer")
                    return record
                log.warning("avoid.no_path_from_motion", row=row_index, reason=str(err),
                            action="braking; planning again from the stop")
                record = None
            else:
                record.plan_time_s = time.monotonic() - t_plan
                # The path begins where the vehicle is: the straight run along its velocity to
                # the planned start is what it flies during the latency anyway.
                detour = dataclasses.replace(detour, waypoints_ne=(here, *detour.waypoints_ne))
                if on_start is not None:
                    on_start("motion")
                self._note_plan(record, detour, row_index)
                await self._fly(detour, record, fly, start_speed=math.hypot(vn, ve))
                if record.outcome != "braking":
                    record.duration_s = time.monotonic() - t0
                    return record
                # A replan found no path while the one flown ran into an obstacle confirmed
                # mid-detour: offboard is stopped (PX4 Hold brakes); plan again from the stop.
        if record is None:
            if on_start is not None:
                on_start("stop")
            await self._v.pause_mission()
            await self._v.set_actuator(self._pump_actuator, self._pump_off)
        state = await self._wait_braked()
        here = self._frames.vehicle_route_ne(state)
        assert here is not None
        if record is None:
            record = DetourRecord(row_index, here,
                                  [(c.x, c.y, 2 * c.radius_m) for c in obstacles], start="stop")
        known = list(obstacles)
        record.obstacles = [(c.x, c.y, 2 * c.radius_m) for c in known]
        clearance = float(clearance_m(known, here[0], here[1])) if known else math.inf
        record.stopped_clearance_m = clearance
        log.info("avoid.braked", row=row_index, at_ne=_r(here),
                 speed_mps=round(_speed(state), 2), clearance_m=round(clearance, 2),
                 planning_inflation_m=self.inflation_m)
        t_plan = time.monotonic()
        try:
            detour = await self._plan_async(here, row, known, escape=True)
        except NoPathError as err:
            record.outcome, record.reason = "no_path", str(err)
            record.plan_time_s = time.monotonic() - t_plan
            record.duration_s = time.monotonic() - t0
            log.error("avoid.no_path", row=row_index, reason=str(err),
                      action="holding; the operator must take over")
            return record
        record.plan_time_s = time.monotonic() - t_plan
        if record.planned_ne:  # braked after flying from motion: that plan was flown too
            record.earlier_plans.append(record.planned_ne)
        self._note_plan(record, detour, row_index)
        if detour.escape_ne is not None:
            log.warning("avoid.way_out", row=row_index, clearance_m=round(clearance, 2),
                        safety_radius_m=self.safety_radius_m, to_ne=_r(detour.escape_ne),
                        reason="stopped inside the planning inflation; leaving it first")
        await self._fly(detour, record, fly, start_speed=_speed(state))
        if record.outcome == "braking":
            # Braked a second time (a replan from motion failed again): hand over.
            record.outcome = "no_path"
        record.duration_s = time.monotonic() - t0
        return record

    async def prepare(self, start: NE, row_index: int,
                      obstacles: Sequence[Circle]) -> Detour | None:
        """A detour from motion planned ahead, from ``start`` (where the vehicle is expected
        to be when the run triggers it) against ``obstacles`` as known now; None when there
        is no path from there (the trigger plans again, and defers or brakes as it must)."""
        try:
            return await self._plan_async(start, self._route.rows[row_index], list(obstacles),
                                          escape=False)
        except NoPathError as err:
            log.info("avoid.prepare_no_path", row=row_index, start_ne=_r(start), reason=str(err))
            return None

    def _check_prepared(self, prepared: Detour, here: NE, ahead: NE,
                        fly: _FlyArgs) -> Detour | None:
        """``prepared`` if it can be flown from here, else None (logged: plan now).

        Good when the point the vehicle plans from (``ahead``, its position ``lead_s`` on) is
        not past the prepared start along the row by more than :data:`PREPARED_PAST_M`, is
        within :data:`PREPARED_ACROSS_M` of it across, and the path from the vehicle
        through the prepared one clears every obstacle known *now* — a wider or moved
        estimate, a newly confirmed obstacle — by the planning inflation less one grid cell
        (the planner's own discretisation), with the room past the rejoin point a fresh plan
        would need."""
        row = fly.row
        first = prepared.waypoints_ne[0]
        (s_ahead, t_ahead), (s_first, t_first) = row.along_across(*ahead), row.along_across(*first)
        why = None
        if s_ahead > s_first + PREPARED_PAST_M:
            why = f"the vehicle is {s_ahead - s_first:.2f} m past its start"
        elif abs(t_ahead - t_first) > PREPARED_ACROSS_M:
            why = f"its start is {abs(t_ahead - t_first):.2f} m across from the vehicle"
        else:
            av = self._cfg.avoidance
            conflict = detour_conflict(
                [here, *prepared.waypoints_ne], row, fly.obstacles,
                rejoin_along_m=prepared.rejoin_along_m,
                inflation_m=self.inflation_m - av.grid_resolution_m,
                clear_past_m=fly.clear_past_rejoin_m, resolution_m=av.grid_resolution_m)
            if conflict is not None:
                kind, index, metres = conflict
                why = f"{kind} conflict with obstacle {index} ({metres:.2f} m)"
        if why is not None:
            log.info("avoid.prepared_stale", reason=why, action="planning now")
            return None
        log.info("avoid.prepared_used", start_ne=_r(first), lead_m=round(s_first - s_ahead, 2))
        return prepared

    async def _wait_braked(self) -> VehicleState:
        """The vehicle state once it has stopped in Hold (or after BRAKE_TIMEOUT_S)."""
        try:
            return await self._v.wait_for(
                lambda s: s.velocity_ned is not None
                and s.velocity_ned.ground_speed_mps < STOPPED_MPS
                and s.flight_mode is FlightMode.HOLD, timeout=BRAKE_TIMEOUT_S, what="braked")
        except FlightError as err:
            if err.result_name != "TIMEOUT":
                raise
            log.warning("avoid.brake_slow", timeout_s=BRAKE_TIMEOUT_S)
            return self._v.state

    def _plan_args(self, escape: bool) -> dict[str, Any]:
        av = self._cfg.avoidance
        return {"resolution_m": av.grid_resolution_m, "extent_m": av.grid_extent_m,
                "inflation_m": self.inflation_m, "method": av.planner_method,
                "field_ne": self._field_ne, "zones_ne": self._zones_ne,
                "reach_m": self._cfg.airframe.wheelbase_m / 2 if escape else None,
                "rejoin_angle_deg": REJOIN_ANGLE_DEG}

    def _plan(self, start: NE, row: Row, obstacles: Sequence[Circle], *,
              escape: bool) -> Detour:
        """The detour from ``start`` (step 3 of the module docstring), here and now."""
        return plan_detour(start, row, list(obstacles), **self._plan_args(escape))

    async def _plan_async(self, start: NE, row: Row, obstacles: list[Circle], *,
                          escape: bool) -> Detour:
        """:meth:`_plan` in the run's planning process, or in a thread when it has none
        (:class:`~avoidd.flight.planning_worker.PlanningWorker`)."""
        return await self._planner.plan(start, row, obstacles, **self._plan_args(escape))

    def _note_plan(self, record: DetourRecord, detour: Detour, row_index: int) -> None:
        av = self._cfg.avoidance
        record.planned_ne = [_r(p) for p in detour.waypoints_ne]
        record.planned_length_m = detour.length_m
        record.planned_min_clearance_m = detour.min_clearance_m
        log.info("avoid.planned", row=row_index, method=av.planner_method, start=record.start,
                 waypoints=len(detour.waypoints_ne), length_m=round(detour.length_m, 2),
                 min_clearance_m=round(detour.min_clearance_m, 2),
                 inflation_m=self.inflation_m, safety_radius_m=self.safety_radius_m,
                 plan_time_s=round(record.plan_time_s, 4),
                 rejoin_ne=_r(detour.rejoin_ne))

    def _path(self, detour: Detour, row: Row, *, cruise_mps: float,
              start_speed: float, trim_ne: NE = (0.0, 0.0)) -> _Path:
        """The detour in PX4's frame, extended along the row past the rejoin point so that the
        carrot and the velocity feed-forward point down the row when the mission takes over."""
        pts = [self._frames.route_to_px4(*p) for p in detour.waypoints_ne]
        rejoin_s = sum(math.dist(a, b) for a, b in pairwise(pts))
        pts = extend(pts, row.direction, REJOIN_RUNOUT_M)
        tracker = detour_tracker(pts, cruise_mps=cruise_mps, start_speed_mps=start_speed,
                                 max_accel_mps2=self._cfg.airframe.max_accel_mps2,
                                 trim_ne=trim_ne)
        return _Path(detour.waypoints_ne, tracker, rejoin_s, detour.rejoin_along_m)

    async def _fly(self, detour: Detour, record: DetourRecord, fly: _FlyArgs, *,
                   start_speed: float) -> None:
        av = self._cfg.avoidance
        s = self._v.state
        assert s.position_ned is not None
        down = s.position_ned.down_m
        path = self._path(detour, fly.row, cruise_mps=fly.cruise_mps, start_speed=start_speed)
        first = path.tracker.command((s.position_ned.north_m, s.position_ned.east_m),
                                     None if s.velocity_ned is None else velocity_ne(s))
        yaw0 = (_heading_deg(first.velocity) if start_speed > STOPPED_MPS
                else _path_yaw(path.tracker.points))
        async with self._v.offboard(PositionNed(*first.position, down), yaw_deg=yaw0,
                                    watchdog_s=av.setpoint_timeout_s,
                                    velocity=VelocityNed(*first.velocity, 0.0),
                                    on_first_sent=self._on_first_setpoint) as session:
            log.info("avoid.offboard_started", start=record.start,
                     path_m=round(path.rejoin_s, 2), speed_mps=round(start_speed, 2),
                     watchdog_s=av.setpoint_timeout_s)
            # The pump after the first setpoint: from motion, every millisecond before the
            # vehicle turns counts; a few more centimetres sprayed do not.
            await self._v.set_actuator(self._pump_actuator, self._pump_off)
            producer = asyncio.create_task(
                self._produce(session, path, down, yaw0, record, fly), name="avoid:setpoints")
            try:
                while not producer.done():
                    await asyncio.wait({producer}, timeout=SETPOINT_PERIOD_S / 2)
                    if session.expired and not producer.done():
                        producer.cancel()
                        await asyncio.wait({producer})
                        record.outcome = "watchdog"
                        record.reason = (f"no fresh setpoint for {av.setpoint_timeout_s} s; "
                                         "offboard stopped, PX4 holds")
                        log.error("avoid.watchdog", reason=record.reason)
                        return
            finally:
                if not producer.done():
                    producer.cancel()
                    await asyncio.wait({producer})
            exc = producer.exception()
            if isinstance(exc, _MustBrake):
                record.outcome, record.reason = "braking", str(exc)
                log.warning("avoid.replan_brake", reason=str(exc),
                            action="offboard stopped, PX4 holds; planning again from the stop")
                return  # leaving the session stops offboard: PX4 Hold brakes
            if exc is not None:
                if isinstance(exc, FlightError) and exc.result_name == "WATCHDOG_EXPIRED":
                    record.outcome, record.reason = "watchdog", str(exc)
                    log.error("avoid.watchdog", reason=record.reason)
                    return
                raise exc
            record.outcome = "flown"
        log.info("avoid.rejoined", outcome=record.outcome, mode=self._v.state.flight_mode.value)

    async def _produce(self, session: OffboardSession, path: _Path, down: float,
                       yaw: float | None, record: DetourRecord, fly: _FlyArgs) -> None:
        """Stream the tracker's setpoints until the rejoin point, then hand over to ``rejoin``.

        Progress is judged along the path (:class:`~avoidd.planning.trajectory.PathTracker`),
        never by coming within a radius of a turning point. No progress for
        :data:`STALL_TIMEOUT_S` (a wind it cannot beat, an estimator fault) → FlightError.

        **Replanning.** Each time the obstacles change (the caller's list: one confirmed,
        one refined) the rest of the path is checked (:func:`~avoidd.planning.detour.
        detour_conflict`): within :attr:`safety_radius_m` + half the tracking allowance of
        an obstacle surface, or an obstacle on the row less than ``clear_past_rejoin_m``
        past the rejoin point (a second obstacle just behind the first, confirmed only once
        the vehicle came within radar reach of it: rejoining there would meet it inside its
        braking distance). Then a new detour around every known obstacle is planned from a
        splice point on the old path a stopping distance ahead (:meth:`_splice`), in a
        worker thread while the setpoints go on; the old path to the splice point and the
        new plan from it become the path flown. No new path yet (typically: the far side of
        an obstacle just confirmed at the radar's reach lies beyond the planning grid) → the
        old path goes on and the plan is tried again every :data:`DEFER_STEP_M` of progress;
        :class:`_MustBrake` ends the offboard flight (PX4 Hold brakes, the caller plans from
        the stop) only when waiting is not safe: the path passes inside the safety radius of
        an obstacle before the splice point (no new plan could take over in time), or the
        rejoin point is reached with the conflict open and a path conflict or less than
        ``brake_past_rejoin_m`` (the braking point) of room past it. With more room the
        mission resumes and its own trigger takes the next obstacle from motion.
        """
        best, best_t = -1.0, time.monotonic()
        index = 0
        predict_s = SETPOINT_PERIOD_S * fly.time_scale
        seen = tuple(fly.obstacles)
        pending: asyncio.Task[Detour] | None = None
        conflict: tuple[str, int, float] | None = None
        prefix: list[NE] | None = None  # the old path kept until the splice point
        retry_at = math.inf  # progress (m) at which an unresolved conflict is planned again
        try:
            while True:
                s = self._v.state
                if s.position_ned is None:
                    raise FlightError("avoid.fly", "NO_POSITION", "no local position")
                vn, ve = velocity_ne(s)
                # Where the vehicle will be when this setpoint takes effect (one period on).
                here = (s.position_ned.north_m + vn * predict_s,
                        s.position_ned.east_m + ve * predict_s)
                ne = self._frames.vehicle_route_ne(s)
                if pending is not None and pending.done() and ne is not None:
                    assert conflict is not None
                    assert prefix is not None
                    replanned = self._take_replan(pending, conflict, record, fly, prefix,
                                                  math.hypot(vn, ve), path.tracker.trim_ne)
                    pending = None
                    if replanned is not None:
                        path, conflict, retry_at = replanned, None, math.inf
                        # Progress is along the new path from here: the stall watch too.
                        best, best_t = -1.0, time.monotonic()
                    else:
                        # Planned again closer; a conflict that comes within the stopping
                        # distance first makes _splice refuse, and the vehicle brakes.
                        retry_at = path.tracker.progress_m + DEFER_STEP_M
                changed = tuple(fly.obstacles) != seen
                if pending is None and ne is not None and (
                        changed or (conflict is not None
                                    and path.tracker.progress_m >= retry_at)):
                    seen = tuple(fly.obstacles)
                    conflict = self._conflict(path, seen, fly)
                    if conflict is not None:
                        prefix = self._splice(path, seen, record, fly, math.hypot(vn, ve))
                        if prefix is None:
                            raise _MustBrake(self._brake_reason(
                                conflict, "within the stopping distance"))
                        log.warning("avoid.replan", kind=conflict[0], obstacle=conflict[1],
                                    metres=round(conflict[2], 2), from_ne=_r(prefix[-1]),
                                    splice_m=round(_length(prefix), 2), obstacles=len(seen))
                        pending = asyncio.create_task(self._plan_async(
                            prefix[-1], fly.row, list(seen), escape=False),
                            name="avoid:replan")
                bias = self._v.velocity_bias(fly.time_scale)
                cmd = path.tracker.command(
                    here, None if s.velocity_ned is None else (vn, ve), predict_s, bias)
                if ne is not None:
                    record.flown_ne.append(_r(ne))
                # At the rejoin point with a replan still running, fly on along the runout.
                if cmd.progress_m >= path.rejoin_s - REJOIN_TOLERANCE_M and pending is None:
                    if conflict is not None and (conflict[0] == "path"
                                                 or conflict[2] < fly.brake_past_rejoin_m):
                        raise _MustBrake(self._brake_reason(conflict, "at the rejoin point"))
                    log.info("avoid.rejoin_reached", progress_m=round(cmd.progress_m, 2),
                             cross_track_m=round(cmd.cross_track_m, 2),
                             trim_ne=_r(path.tracker.trim_ne),
                             velocity_bias_ne=None if bias is None else _r(bias),
                             open_conflict=None if conflict is None else conflict[0])
                    record.rejoin_ne = record.planned_ne[-1] if record.planned_ne else None
                    assert record.rejoin_ne is not None
                    session.release()
                    await fly.rejoin(record.rejoin_ne)
                    return
                heading = _heading_deg(cmd.velocity)
                if heading is not None:
                    yaw = heading
                target = PositionNed(*cmd.position, down)
                if self._before_setpoint is not None:
                    await self._before_setpoint(index, target)
                await session.set(target, yaw, velocity=VelocityNed(*cmd.velocity, 0.0))
                index += 1
                now = time.monotonic()
                if cmd.progress_m > best + STALL_PROGRESS_M:
                    best, best_t = cmd.progress_m, now
                elif now - best_t > STALL_TIMEOUT_S:
                    raise FlightError("avoid.fly", "TIMEOUT",
                                      f"no progress along the detour for {STALL_TIMEOUT_S} s "
                                      f"(at {cmd.progress_m:.1f} of {path.rejoin_s:.1f} m)")
                await asyncio.sleep(SETPOINT_PERIOD_S)
        finally:
            if pending is not None and not pending.done():
                pending.cancel()
                await asyncio.wait({pending})

    @staticmethod
    def _brake_reason(conflict: tuple[str, int, float], when: str) -> str:
        kind, obstacle, metres = conflict
        what = ("the path passes" if kind == "path" else "it lies")
        return (f"obstacle {obstacle} found mid-detour ({what} {metres:.2f} m away: {kind}); "
                f"{when}")

    def _conflict(self, path: _Path, obstacles: Sequence[Circle],
                  fly: _FlyArgs) -> tuple[str, int, float] | None:
        """The first conflict of the rest of ``path`` with ``obstacles`` (see :meth:`_produce`)."""
        # The tracker's arc length is along the PX4-frame copy; the two frames differ by a
        # rotation of micro-degrees, so the same length cuts the route-frame polyline.
        rest = remainder(path.waypoints_ne, min(path.tracker.progress_m, path.rejoin_s))
        return detour_conflict(
            rest, fly.row, obstacles, rejoin_along_m=path.rejoin_along_m,
            inflation_m=self.safety_radius_m + TRACKING_ALLOWANCE_M / 2,
            clear_past_m=fly.clear_past_rejoin_m,
            resolution_m=self._cfg.avoidance.grid_resolution_m)

    def _splice(self, path: _Path, obstacles: Sequence[Circle], record: DetourRecord,
                fly: _FlyArgs, speed: float) -> list[NE] | None:
        """The old path from the vehicle's projection on it to the splice point, where the
        new plan starts (route frame); None when that stretch itself passes inside the safety
        radius of an obstacle (there is no time to turn off before it).

        The splice point lies along the old path by what the vehicle flies during the latency
        and the planning time plus its stopping distance from its speed (the vehicle file's
        ``[braking]``) and :data:`SPLICE_MIN_M`: a new plan started beside the vehicle can
        turn the other way round an obstacle (a 100° turn at 5 m/s overshot 9 m, into the
        pole); from the splice point on, any corner of the new plan is at least a stopping
        distance ahead, so the tracker's corner speeds can be met.
        """
        lead = fly.lead_s + record.plan_time_s * fly.time_scale
        ahead = max(SPLICE_MIN_M, speed * lead + self._cfg.braking.stop_distance_at(speed))
        done = path.tracker.progress_m
        route_pts = extend(list(path.waypoints_ne), fly.row.direction, REJOIN_RUNOUT_M)
        # From SPLICE_BACK_M behind the vehicle's projection: a new path that began at the
        # projection would hide the corner the vehicle may be in (its first vertex has no
        # incoming leg), and the tracker would fly through it at full speed.
        prefix = section(route_pts, max(0.0, done - SPLICE_BACK_M), done + ahead)
        if len(prefix) < 2:
            prefix = [prefix[0], prefix[0]]
        c = detour_conflict(prefix, fly.row, obstacles, rejoin_along_m=math.inf,
                            inflation_m=self.safety_radius_m, clear_past_m=0.0,
                            resolution_m=self._cfg.avoidance.grid_resolution_m)
        return None if c is not None else prefix

    def _take_replan(self, pending: asyncio.Task[Detour], conflict: tuple[str, int, float],
                     record: DetourRecord, fly: _FlyArgs, prefix: list[NE],
                     speed: float, trim_ne: NE) -> _Path | None:
        """The new path: ``prefix`` (the old path from the vehicle to the splice point), then
        the new plan from there; None when no path was found (see :meth:`_produce`)."""
        kind, obstacle, metres = conflict
        entry: dict[str, object] = {"kind": kind, "obstacle": obstacle,
                                    "metres": round(metres, 3), "at_ne": list(_r(prefix[0])),
                                    "splice_ne": list(_r(prefix[-1]))}
        record.replans.append(entry)
        try:
            detour = pending.result()
        except NoPathError as err:
            entry["outcome"] = "no_path"
            log.warning("avoid.replan_no_path", reason=str(err), kind=kind,
                        metres=round(metres, 2), retry_after_m=DEFER_STEP_M)
            return None
        # The plan's first point is the splice point's cell centre: the splice point itself
        # instead, so no jog of a fraction of a cell makes a corner the tracker slows for.
        waypoints = (*prefix, *detour.waypoints_ne[1:])
        detour = dataclasses.replace(detour, waypoints_ne=waypoints)
        new = self._path(detour, fly.row, cruise_mps=fly.cruise_mps, start_speed=speed,
                         trim_ne=trim_ne)
        record.earlier_plans.append(record.planned_ne)
        self._note_plan(record, detour, record.row_index)
        record.obstacles = [(c.x, c.y, 2 * c.radius_m) for c in fly.obstacles]
        entry["outcome"] = "replanned"
        log.info("avoid.replanned", length_m=round(detour.length_m, 2),
                 rejoin_ne=_r(detour.rejoin_ne), replans=len(record.replans))
        return new


class _MustBrake(Exception):
    """A detour that can no longer be flown and has no replacement from motion."""


@dataclass
class _Path:
    """The path being flown: route-frame waypoints to the rejoin point, the tracker on its
    PX4-frame copy (with the runout), the arc length of the rejoin point along that copy."""

    waypoints_ne: tuple[NE, ...]
    tracker: PathTracker
    rejoin_s: float
    rejoin_along_m: float


@dataclass(frozen=True)
class _FlyArgs:
    """What :meth:`AvoidanceExecutor.execute` was told, for the flight of its detours."""

    row: Row
    obstacles: Sequence[Circle]
    cruise_mps: float
    rejoin: RejoinHook
    time_scale: float
    lead_s: float
    clear_past_rejoin_m: float
    brake_past_rejoin_m: float


def _length(points: Sequence[NE]) -> float:
    return sum(math.dist(a, b) for a, b in pairwise(points))


def velocity_ne(s: VehicleState) -> NE:
    """The vehicle's horizontal velocity (north, east), m/s; zero when none is reported."""
    return (0.0, 0.0) if s.velocity_ned is None else (s.velocity_ned.north_mps,
                                                      s.velocity_ned.east_mps)


def _heading_deg(v: NE) -> float | None:
    if math.hypot(*v) < 0.05:
        return None
    return math.degrees(math.atan2(v[1], v[0]))


def _path_yaw(points: Sequence[NE]) -> float | None:
    for a, b in pairwise(points):
        h = _heading_deg((b[0] - a[0], b[1] - a[1]))
        if h is not None:
            return h
    return None


def _speed(s: VehicleState) -> float:
    return 0.0 if s.velocity_ned is None else s.velocity_ned.ground_speed_mps


def _r(p: NE) -> NE:
    return (round(p[0], 3), round(p[1], 3))
