"""The simulated autopilot: PX4's commander and navigator rules over a point-mass airframe.

Pure and synchronous (no sockets, no clocks): :meth:`Autopilot.step` advances simulated time
by a fixed ``dt``; commands and setpoints are method calls that return what PX4 would answer.
:mod:`sitl.vehicle.link` turns MAVLink into these calls and the state back into MAVLink.

What it reproduces (PX4 v1.16, SIH quadrotor, as observed in SITL and read in the source):

* **Start-up.** GPS fix after ``gps_fix_after_s`` (2 s), global position and home after
  ``ready_after_s`` (4 s) of simulated time. Before that arming is refused. No RC or
  ground-station check blocks arming (SITL defaults).
* **Modes and failsafes.** A mode request sets the *user intention*; the navigation state is
  the intention unless a failsafe overrides it (PX4's ``UserModeIntention`` and
  ``Failsafe::checkModeFallback``). While disarmed every mode change is accepted; while armed
  only modes that can run (PX4: ``canRun``). The intention at boot is Position mode, which
  needs sticks, so once armed without RC PX4 falls back to Hold — and so does this.
* **Offboard.** Accepted (armed) only if a setpoint arrived less than ``COM_OF_LOSS_T`` ago
  (PX4 ``offboardCheck``: "data is recent"). When setpoints stop for ``COM_OF_LOSS_T`` the
  failsafe action of ``COM_OBL_RC_ACT`` runs (0 = Position, which without RC becomes Hold;
  3 = Return, 4 = Land, 5 = Hold); when setpoints return, offboard resumes, as PX4's mode
  fallback clears with its condition.
* **Auto-disarm.** ``COM_DISARM_PRFLT`` (10 s) after arming without taking off, and
  ``COM_DISARM_LAND`` (2 s) after landing. Landing is detected after 1 s of ground contact.
* **Home and origin.** The local NED origin is the boot position; home is set when the
  position first becomes valid and again at every arming (PX4 ``setHomePosition`` on arm).
* **Estimator.** Reported position = true position + a barometric bias in ``down`` that
  wanders between 0.2 and 0.8 m (sign from the seed), as PX4 SIH's local ``z`` drifts on the
  ground; reported velocity = :class:`~sitl.vehicle.dynamics.Estimator` (scaled, biased). The
  controllers act on the estimate, as PX4's do.
* **Auto modes** (Mission, Hold, Takeoff, Return, Land) follow ``FlightTaskAuto``: the waypoint
  triplet (previous, target, next; ``_getCurrentState`` / ``_updateInternalWaypoints``) feeds
  PX4's jerk-limited :class:`~sitl.vehicle.trajectory.PositionSmoothing` (MPC_JERK_AUTO,
  MPC_ACC_HOR, cruise speed, corner speed from the item's acceptance radius); the trajectory
  persists across auto modes and restarts from the current state after offboard or the
  ground. Its position/velocity/acceleration go to
  :class:`~sitl.vehicle.control.PositionControl`; offboard setpoints go there unsmoothed.
* **Hold** entered by a mode change: the Hold point is ``Navigator::preproject_stop_point``
  (braking distance along the estimated velocity,
  :func:`~sitl.vehicle.trajectory.braking_distance`);
  after a takeoff it is the takeoff point (PX4's takeoff leaves a reposition there).
* **Takeoff** to ``MIS_TAKEOFF_ALT``: ``COM_SPOOLUP_TIME`` (1 s), then mc_pos_control's takeoff
  ramp (``MPC_TKO_RAMP_T`` 3 s), climbing along the trajectory (≤ ``MPC_TKO_SPEED``, acceleration
  ``MPC_TKO_SPEED / MPC_TKO_RAMP_T``, altitude setpoint held at the current one as
  FlightTaskAuto does below ``MPC_LAND_ALT1``); Hold once within ``NAV_MC_ALT_RAD``.
  **Land** at the current position, ``MPC_LAND_SPEED`` below ``MPC_LAND_ALT2``; landed after
  ``LAND_DETECT_S`` of ground contact (fitted). **Return**: climb to ``RTL_RETURN_ALT`` (if
  lower), fly home, descend, land.
* **Mission.** NAV_WAYPOINT (hold time, acceptance radius = param2, else NAV_ACC_RAD,
  fly-through when the hold time is 0), NAV_LOITER_TIME, NAV_TAKEOFF, NAV_LAND,
  NAV_RETURN_TO_LAUNCH, DO_CHANGE_SPEED, DO_SET_ACTUATOR. Starting on the ground climbs
  vertically first (PX4's mission takeoff). An item is reached within its acceptance radius
  horizontally and NAV_MC_ALT_RAD vertically (``is_mission_item_reached``). Every item, DO
  items included, is reported reached in order.

The fit to the PX4 v1.16 SIH recordings is tested trace by trace in ``tests/test_sim_fit.py``.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from sitl.vehicle.control import GRAVITY, OptVec3, PositionControl
from sitl.vehicle.dynamics import Estimator, Limits, PointMass, Weather, wrap_pi
from sitl.vehicle.geo import Projection
from sitl.vehicle.obstacles import ClosestApproach, Obstacle
from sitl.vehicle.px4 import PARAMS, NavState, nav_state_from_set_mode
from sitl.vehicle.trajectory import PositionSmoothing, Vec3, braking_distance

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_LANDED_STATE
ON_GROUND, IN_AIR, TAKEOFF, LANDING = 1, 2, 3, 4
# MISSION_STATE
NO_MISSION, NOT_STARTED, ACTIVE, PAUSED, COMPLETE = 1, 2, 3, 4, 5
# MAV_SEVERITY
CRITICAL, WARNING, INFO = 2, 4, 6

CMD_WAYPOINT, CMD_LOITER_TIME, CMD_RTL, CMD_LAND, CMD_TAKEOFF = 16, 19, 20, 21, 22
CMD_CHANGE_SPEED, CMD_SET_ACTUATOR = 178, 187
MISSION_COMMANDS = frozenset({CMD_WAYPOINT, CMD_LOITER_TIME, CMD_RTL, CMD_LAND, CMD_TAKEOFF,
                              CMD_CHANGE_SPEED, CMD_SET_ACTUATOR})
NAV_COMMANDS = frozenset({CMD_WAYPOINT, CMD_LOITER_TIME, CMD_LAND, CMD_TAKEOFF})
# MAV_FRAME: GLOBAL, MISSION, GLOBAL_RELATIVE_ALT, GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT
FRAME_GLOBAL, FRAME_MISSION, FRAME_GLOBAL_REL, FRAME_GLOBAL_INT, FRAME_GLOBAL_REL_INT = (
    0, 2, 3, 5, 6)
MISSION_FRAMES = frozenset({FRAME_GLOBAL, FRAME_MISSION, FRAME_GLOBAL_REL, FRAME_GLOBAL_INT,
                            FRAME_GLOBAL_REL_INT})
FORCE_DISARM_MAGIC = 21196

NAV_MC_ALT_RAD_M = 0.8  # PX4 NAV_MC_ALT_RAD: vertical acceptance of mission items
# Ground contact before "landed": PX4's MulticopterLandDetector needs ground contact, then
# maybe-landed, then landed, each for LNDMC_TRIG_TIME / 3 (×3 while the thrust is not yet
# minimal), plus the low-thrust checks; 5.1 s fitted to takeoff_land.csv (land → disarm
# 11.7 s with COM_DISARM_LAND 2 s and the 1 Hz heartbeat).
LAND_DETECT_S = 5.1
COM_SPOOLUP_TIME_S = 1.0  # PX4 COM_SPOOLUP_TIME: no takeoff before the motors spooled up
MPC_TKO_RAMP_T_S = 3.0  # PX4 MPC_TKO_RAMP_T: takeoff velocity ramp
TAKEOFF_DETECT_M = 0.3  # altitude above ground at which the vehicle counts as airborne


# The paper's field at Jiangsu University, 32°11′57.1″ N 119°30′07.9″ E (§2.6); altitude ours.
DEFAULT_HOME = (32.199194, 119.502194, 20.0)
DEFAULT_READY_AFTER_S = 4.0


@dataclass(frozen=True, slots=True)
class _Sp:
    """A trajectory setpoint: position (None = axis velocity-controlled), velocity and
    acceleration feed-forward, as PX4's ``trajectory_setpoint``."""

    pos: OptVec3
    vel: Vec3 = (0.0, 0.0, 0.0)
    acc: Vec3 = (0.0, 0.0, 0.0)


def _internal_waypoints(pos: Vec3, prev: Vec3, target: Vec3, nxt: Vec3,
                        radius: float) -> tuple[Vec3, Vec3, Vec3]:
    """FlightTaskAuto ``_getCurrentState`` + ``_updateInternalWaypoints``.

    Target behind: straight to it; previous waypoint ahead: to it first; more than the
    acceptance radius off the line: to the closest point on it; else the triplet as it is.
    """
    u = (target[0] - prev[0], target[1] - prev[1], target[2] - prev[2])
    ln = math.sqrt(u[0] ** 2 + u[1] ** 2 + u[2] ** 2)
    if ln <= 1e-6:
        return (prev, target, nxt)
    u = (u[0] / ln, u[1] / ln, u[2] / ln)
    pp = (pos[0] - prev[0], pos[1] - prev[1], pos[2] - prev[2])
    pt = (target[0] - pos[0], target[1] - pos[1], target[2] - pos[2])
    s = pp[0] * u[0] + pp[1] * u[1] + pp[2] * u[2]
    closest = (prev[0] + u[0] * s, prev[1] + u[1] * s, prev[2] + u[2] * s)
    if u[0] * pt[0] + u[1] * pt[1] + u[2] * pt[2] < 0.0:
        return (pos, target, nxt)
    if s < 0.0 and math.sqrt(pp[0] ** 2 + pp[1] ** 2 + pp[2] ** 2) > radius:
        return (pos, prev, target)
    if math.dist(pos, closest) > radius:
        return (pos, closest, target)
    return (prev, target, nxt)


def as_int(value: float, default: int = -1) -> int:
    """A command parameter as an integer; NaN/inf (MAVLink's "unset") give ``default``."""
    return int(value) if math.isfinite(value) else default


@dataclass(frozen=True, slots=True)
class SimConfig:
    """Everything that makes one simulated vehicle."""

    home_lat_deg: float = DEFAULT_HOME[0]
    home_lon_deg: float = DEFAULT_HOME[1]
    home_alt_m: float = DEFAULT_HOME[2]
    seed: int = 0
    limits: Limits = field(default_factory=Limits)
    weather: Weather = field(default_factory=Weather)
    params: tuple[tuple[str, float], ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    gps_fix_after_s: float = 2.0
    ready_after_s: float = DEFAULT_READY_AFTER_S


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One stored mission item, exactly as MISSION_ITEM_INT carries it."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = 0


@dataclass(frozen=True, slots=True)
class Setpoint:
    """The last SET_POSITION_TARGET_LOCAL_NED, reduced to what the simulator acts on."""

    position: tuple[float, float, float] | None
    velocity: tuple[float, float, float] | None
    yaw: float | None


@dataclass(frozen=True, slots=True)
class Notice:
    """Something the link must tell the ground: a status text or mission progress."""

    kind: str  # "statustext" | "item_reached" | "mission_current"
    severity: int = INFO
    text: str = ""
    seq: int = 0


@dataclass
class _Battery:
    cells: int = 6
    capacity_mah: float = 16000.0
    consumed_mah: float = 0.0
    current_a: float = 0.5

    @property
    def remaining(self) -> float:
        return max(0.0, 1.0 - self.consumed_mah / self.capacity_mah)

    @property
    def cell_v(self) -> float:
        return 3.6 + 0.6 * self.remaining

    def step(self, dt: float, armed: bool, airborne: bool) -> None:
        self.current_a = 60.0 if airborne else (3.0 if armed else 0.5)
        self.consumed_mah += self.current_a * dt / 3.6


class Autopilot:
    """One PX4-like vehicle. All times are simulated seconds since boot."""

    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg
        self.params: dict[str, float] = {name: spec.default for name, spec in PARAMS.items()}
        for name, value in cfg.params:
            self.params[name] = value
        seeder = random.Random(cfg.seed)
        self.body = PointMass(cfg.limits, cfg.weather, random.Random(seeder.getrandbits(64)))
        self.noise = random.Random(seeder.getrandbits(64))
        self.estimator = Estimator(random.Random(seeder.getrandbits(64)))
        self.traj = PositionSmoothing()
        self.ctrl = PositionControl()
        self._traj_live = False
        self._dt = 0.02
        self._tko_state = "ground"  # mc_pos_control TakeoffHandling: ground, ramp, flight
        self._tko_progress = 0.0
        self._rtl_climb_xy: tuple[float, float] | None = None
        self._mission_takeoff_xy = (0.0, 0.0)
        self._loiter_at: Vec3 | None = None
        self.proj = Projection(cfg.home_lat_deg, cfg.home_lon_deg)
        self.ref_alt = cfg.home_alt_m
        self._bias_sign = 1.0 if seeder.random() < 0.5 else -1.0
        self._bias = 0.5
        self.t = 0.0
        self.armed = False
        self.armed_at = 0.0
        self.taken_off = False
        self.landed = True
        self._contact_s = 0.0
        self._landed_for_s = 0.0
        self.user_mode = NavState.POSCTL
        self.nav_state = NavState.POSCTL
        self.failsafe: str | None = None
        self.home: dict[str, float] | None = None
        self.actuators = [math.nan] * 6
        self.battery = _Battery()
        self.items: list[MissionItem] = []
        self.fence: list[MissionItem] = []
        self.rally: list[MissionItem] = []
        self.mission_current = 0
        self._mission_started = False
        self._mission_speed: float | None = None
        self._leg_start: tuple[float, float, float] | None = None
        self._hold_until: float | None = None
        self._mission_takeoff = False
        self.setpoint: Setpoint | None = None
        self.setpoint_t: float | None = None
        self._target: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._rtl_phase = "climb"
        self._rtl_alt = 0.0
        self._mission_landing = False
        self._takeoff_alt = self.params["MIS_TAKEOFF_ALT"]
        self._cruise_override: float | None = None
        self._yaw_hold = 0.0
        self.v_cmd: tuple[float, float, float] | None = None
        self.approaches = [ClosestApproach(o) for o in cfg.obstacles]
        self.events: deque[dict[str, Any]] = deque(maxlen=500)
        self.notices: list[Notice] = []
        self._was_ready = False

    # -- state the link reports ---------------------------------------------------------------

    @property
    def gps_ok(self) -> bool:
        return self.t >= self.cfg.gps_fix_after_s

    @property
    def ready(self) -> bool:
        """Global position valid (PX4: EKF2 has aligned and uses GPS)."""
        return self.t >= self.cfg.ready_after_s

    @property
    def est_pos(self) -> tuple[float, float, float]:
        """The estimated local NED position (boot origin), as LOCAL_POSITION_NED reports it."""
        p = self.body.pos
        return (p[0], p[1], p[2] + self._bias_sign * self._bias)

    @property
    def est_vel(self) -> Vec3:
        """The estimated NED velocity (EKF2 on SIH: scaled and biased, see dynamics)."""
        return self.estimator.velocity(self.body.vel, airborne=not self.body.on_ground)

    def est_geodetic(self) -> tuple[float, float, float]:
        """Estimated ``(lat, lon, alt AMSL)``."""
        n, e, d = self.est_pos
        lat, lon = self.proj.reproject(n, e)
        return lat, lon, self.ref_alt - d

    def true_geodetic(self) -> tuple[float, float, float]:
        n, e, d = self.body.pos
        lat, lon = self.proj.reproject(n, e)
        return lat, lon, self.ref_alt - d

    @property
    def landed_state(self) -> int:
        if self.landed:
            return ON_GROUND
        if self.nav_state is NavState.AUTO_TAKEOFF or self._mission_takeoff:
            return TAKEOFF
        if self.nav_state is NavState.AUTO_LAND or (
                self.nav_state is NavState.AUTO_RTL and self._rtl_phase == "land") or (
                self.nav_state is NavState.AUTO_MISSION and self._mission_landing):
            return LANDING
        return IN_AIR

    @property
    def mission_state(self) -> int:
        if not self.items:
            return NO_MISSION
        if self.mission_current >= len(self.items):
            return COMPLETE
        if self.nav_state is NavState.AUTO_MISSION and self.armed:
            return ACTIVE
        return PAUSED if self._mission_started else NOT_STARTED

    def can_arm(self) -> tuple[bool, str]:
        if not self.ready:
            return False, "Arming denied: system not ready (global position invalid)"
        if self.user_mode is NavState.OFFBOARD and not self._offboard_ok():
            return False, "Arming denied: offboard control signal lost"
        if self.user_mode is NavState.AUTO_MISSION and not self._mission_valid():
            return False, "Arming denied: no valid mission"
        return True, ""

    # -- commands -----------------------------------------------------------------------------

    def command(self, command: int, p: tuple[float, ...], *, is_int: bool = False,
                frame: int = 0) -> int:
        """Execute a COMMAND_LONG/COMMAND_INT; returns the MAV_RESULT PX4 would ack.

        ``p`` is param1..7; for COMMAND_INT, p[4]/p[5] are the raw x/y integers.
        """
        if command == 400:
            return self._arm_disarm(p)
        if command == 176:
            nav = nav_state_from_set_mode(as_int(p[0]), as_int(p[1]), as_int(p[2]))
            if nav is None:
                self.say(CRITICAL, "Unsupported mode")
                return TEMPORARILY_REJECTED
            return ACCEPTED if self.request_mode(nav, "command") else TEMPORARILY_REJECTED
        if command == CMD_TAKEOFF:
            alt = None
            if math.isfinite(p[6]) and self.home is not None:
                alt = p[6] - self.home["alt"]
            ok = self.request_mode(NavState.AUTO_TAKEOFF, "command", takeoff_alt=alt)
            return ACCEPTED if ok else TEMPORARILY_REJECTED
        if command == CMD_LAND:
            ok = self.request_mode(NavState.AUTO_LAND, "command")
            if ok:
                self.say(INFO, "Landing at current position")
            return ACCEPTED if ok else TEMPORARILY_REJECTED
        if command == CMD_RTL:
            ok = self.request_mode(NavState.AUTO_RTL, "command")
            if ok:
                self.say(INFO, "Returning to launch")
            return ACCEPTED if ok else TEMPORARILY_REJECTED
        if command == 300:  # MISSION_START: switch to mission and arm
            if not self._mission_valid():
                self.say(CRITICAL, "Mission start denied! No valid mission")
                return DENIED
            first = p[0]
            if not (math.isfinite(first) and -1 <= first < len(self.items)):
                return DENIED
            if first >= 0:
                self.set_current(int(first))
            if self.request_mode(NavState.AUTO_MISSION, "command") and self._arm("mission start"):
                return ACCEPTED
            return TEMPORARILY_REJECTED
        if command == 224:  # DO_SET_MISSION_CURRENT
            seq = as_int(p[0])
            if seq == -1:
                return ACCEPTED
            return ACCEPTED if self.set_current(seq) else DENIED
        if command == CMD_SET_ACTUATOR:
            self._set_actuators(p, from_int_message=is_int)
            return ACCEPTED
        if command == CMD_CHANGE_SPEED:
            if p[1] > 0:
                self._cruise_override = p[1]
            elif p[1] == -1:
                self._cruise_override = None
            return ACCEPTED
        if command == 179:  # DO_SET_HOME
            if p[0] > 0.5:
                self._set_home()
                return ACCEPTED
            lat, lon = (p[4] * 1e-7, p[5] * 1e-7) if is_int else (p[4], p[5])
            if not all(math.isfinite(v) for v in (lat, lon, p[6])):
                return DENIED
            n, e = self.proj.project(lat, lon)
            self.home = {"lat": lat, "lon": lon, "alt": p[6], "n": n, "e": e,
                         "d": self.ref_alt - p[6]}
            self.event("home_set", source="command")
            return ACCEPTED
        if command == 192:  # DO_REPOSITION
            return self._reposition(p, is_int=is_int, frame=frame)
        return UNSUPPORTED

    def _arm_disarm(self, p: tuple[float, ...]) -> int:
        action = round(p[0]) if math.isfinite(p[0]) else -1
        forced = math.isfinite(p[1]) and round(p[1]) == FORCE_DISARM_MAGIC
        if action == 1:
            return ACCEPTED if self._arm("external command") else TEMPORARILY_REJECTED
        if action == 0:
            if not self.armed:
                return ACCEPTED
            if not self.landed and not forced:
                self.say(CRITICAL, "Disarming denied: not landed")
                return TEMPORARILY_REJECTED
            self._disarm("external command")
            return ACCEPTED
        self.say(CRITICAL, f"Unsupported ARM_DISARM param: {p[0]:.3f}")
        return UNSUPPORTED

    def _arm(self, reason: str) -> bool:
        if self.armed:
            return True
        ok, why = self.can_arm()
        if not ok:
            self.say(CRITICAL, why)
            return False
        self.armed = True
        self.armed_at = self.t
        self.taken_off = False
        self._landed_for_s = 0.0
        self._set_home()
        self.say(INFO, f"Armed by {reason}")
        self.event("armed", reason=reason)
        self._update_nav("arming")
        return True

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.taken_off = False
        self._mission_takeoff = False
        self.say(INFO, f"Disarmed by {reason}")
        self.event("disarmed", reason=reason)
        self._update_nav("disarming")

    def request_mode(self, nav: NavState, cause: str, *,
                     takeoff_alt: float | None = None) -> bool:
        """Change the user intention if PX4 would; always allowed while disarmed.

        ``takeoff_alt`` (above home) comes from NAV_TAKEOFF's param7; else MIS_TAKEOFF_ALT.
        """
        if self.armed and not self._can_run(nav):
            self.say(CRITICAL, f"Switching to {nav.value} is currently not possible")
            self.event("mode_rejected", mode=nav.value, cause=cause)
            return False
        if nav is NavState.AUTO_TAKEOFF:
            minimum = self.params["MIS_TAKEOFF_ALT"]
            if takeoff_alt is not None and takeoff_alt < minimum:
                self.say(CRITICAL, f"Using minimum takeoff altitude: {minimum:.2f} m")
            self._takeoff_alt = max(minimum, takeoff_alt if takeoff_alt is not None else minimum)
        self.user_mode = nav
        self._update_nav(cause, force_enter=True)
        return True

    def _can_run(self, nav: NavState) -> bool:
        if nav is NavState.OFFBOARD:
            return self._offboard_ok()
        if nav is NavState.POSCTL:
            return False  # needs manual control; there is no RC in SITL
        if nav is NavState.AUTO_MISSION:
            return self.ready and self._mission_valid()
        return self.ready

    def _offboard_ok(self) -> bool:
        return (self.setpoint is not None and self.setpoint_t is not None and self.gps_ok
                and self.t - self.setpoint_t < self.params["COM_OF_LOSS_T"])

    def _mission_valid(self) -> bool:
        return bool(self.items)

    def _update_nav(self, cause: str, *, force_enter: bool = False) -> None:
        """Apply failsafes to the user intention (PX4 ``checkModeFallback``)."""
        desired, failsafe = self.user_mode, None
        if self.armed:
            if self.user_mode is NavState.OFFBOARD and not self._offboard_ok():
                failsafe = "offboard_loss"
                action = int(self.params["COM_OBL_RC_ACT"])
                desired = {3: NavState.AUTO_RTL, 4: NavState.AUTO_LAND}.get(
                    action, NavState.AUTO_LOITER)
            elif self.user_mode is NavState.POSCTL:
                failsafe, desired = "no_manual_control", NavState.AUTO_LOITER
            elif self.user_mode is NavState.AUTO_MISSION and not self._mission_valid():
                failsafe, desired = "mission_invalid", NavState.AUTO_RTL
        if failsafe != self.failsafe:
            if failsafe is not None:
                if failsafe != "no_manual_control":  # the expected SITL state: not worth a text
                    self.say(CRITICAL, f"Failsafe activated: {failsafe.replace('_', ' ')}")
                last = None if self.setpoint_t is None else round(self.setpoint_t, 3)
                self.event("failsafe", reason=failsafe, action=desired.value,
                            last_setpoint_t=last)
            else:
                self.event("failsafe_cleared", reason=self.failsafe)
            self.failsafe = failsafe
        if desired is not self.nav_state or force_enter:
            self._enter(desired, failsafe if failsafe is not None else cause)

    def _enter(self, nav: NavState, cause: str) -> None:
        if nav is not self.nav_state:
            self.event("mode", mode=nav.value, cause=cause)
        self.nav_state = nav
        pos = self.est_pos
        self._yaw_hold = self.body.yaw
        if nav is NavState.AUTO_LOITER:
            self._target = self._loiter_at or self._stopping_point()
            self._loiter_at = None
        elif nav is NavState.AUTO_TAKEOFF:
            alt = self._takeoff_alt
            home_d = self.home["d"] if self.home else 0.0
            self._target = (pos[0], pos[1], home_d - alt)
            if self._takeoff_reached(pos[2]):
                self._takeoff_done()
        elif nav is NavState.AUTO_LAND:
            self._target = (pos[0], pos[1], pos[2])
        elif nav is NavState.AUTO_RTL:
            home_d = self.home["d"] if self.home else 0.0
            self._rtl_alt = max(home_d - pos[2], self.params["RTL_RETURN_ALT"])
            self._rtl_phase = "climb"
        elif nav is NavState.AUTO_MISSION:
            self._leg_start = pos
            self._hold_until = None
            self._mission_started = True
            self.notices.append(Notice("mission_current", seq=self.mission_current))

    def _takeoff_reached(self, down: float) -> bool:
        """PX4 ``MissionBlock::is_mission_item_reached`` for a multicopter takeoff: never while
        the land detector says landed, and within NAV_MC_ALT_RAD of the altitude, or half the
        takeoff altitude when that is smaller (a 1 m takeoff is reached at 0.5 m, not on the
        ground: estimator noise there had put it in Loiter on the ground and auto-disarmed)."""
        if self.landed:
            return False
        home_d = self.home["d"] if self.home else 0.0
        alt = home_d - self._target[2]
        radius = alt / 2 if 0 < alt < NAV_MC_ALT_RAD_M else NAV_MC_ALT_RAD_M
        return down <= self._target[2] + radius

    def _takeoff_done(self) -> None:
        # PX4's takeoff leaves a reposition to the takeoff point, which Loiter takes over.
        self._loiter_at = self._target
        self.event("takeoff_complete")
        self.user_mode = NavState.AUTO_LOITER
        self._update_nav("takeoff complete")

    def _stopping_point(self) -> tuple[float, float, float]:
        """PX4 ``Navigator::preproject_stop_point``: the Hold point ahead of a moving vehicle.

        Along the estimated course, ``v · (v / (2 MPC_ACC_HOR) + 0.6 MPC_JERK_AUTO /
        MPC_JERK_AUTO)`` from the estimated position (TrajMath
        ``computeBrakingDistanceFromVelocity``); the altitude is the current one.
        """
        n, e, d = self.est_pos
        vn, ve, _ = self.est_vel
        speed = math.hypot(vn, ve)
        if speed < 1e-3:
            return (n, e, d)
        dist = braking_distance(speed, self.params["MPC_JERK_AUTO"], self.params["MPC_ACC_HOR"])
        return (n + vn / speed * dist, e + ve / speed * dist, d)
    def _set_home(self) -> None:
        if not self.ready:
            return
        n, e, d = self.est_pos
        lat, lon, alt = self.est_geodetic()
        self.home = {"lat": lat, "lon": lon, "alt": alt, "n": n, "e": e, "d": d}
        self.event("home_set", lat=round(lat, 7), lon=round(lon, 7), alt=round(alt, 2))

    def _set_actuators(self, p: tuple[float, ...], *, from_int_message: bool) -> None:
        """PX4 ``FunctionActuatorSet``: index 0 (param7) sets all six, NaN included.

        A NaN value means "disarmed value" (off) on PX4, so MAVSDK's ``set_actuator(i, v)``,
        which sends NaN for the other five, turns them off. In MISSION_ITEM_INT/COMMAND_INT
        actuators 5 and 6 travel in the integer x/y fields; PX4 copies them as plain numbers.
        """
        index = p[6] if math.isfinite(p[6]) else 0.0
        if round(index) != 0:
            return
        values = list(p[:6])
        if from_int_message:
            values[4], values[5] = float(p[4]), float(p[5])
        self.actuators = [max(-1.0, min(1.0, v)) if math.isfinite(v) else math.nan
                          for v in values]
        self.event("actuators", values=[None if math.isnan(v) else round(v, 4)
                                          for v in self.actuators])

    def _reposition(self, p: tuple[float, ...], *, is_int: bool, frame: int) -> int:
        flags = as_int(p[1], 0)
        if not flags & 1 or flags & ~1:
            return UNSUPPORTED
        lat, lon = (p[4] * 1e-7, p[5] * 1e-7) if is_int else (p[4], p[5])
        if not self.request_mode(NavState.AUTO_LOITER, "reposition"):
            return TEMPORARILY_REJECTED
        n, e = self.proj.project(lat, lon) if math.isfinite(lat) else self._target[:2]
        d = self._target[2]
        if math.isfinite(p[6]):
            relative = frame in (FRAME_GLOBAL_REL, FRAME_GLOBAL_REL_INT)
            home_alt = self.home["alt"] if self.home else self.ref_alt
            d = self.ref_alt - (p[6] + home_alt if relative else p[6])
        self._target = (n, e, d)
        self._cruise_override = p[0] if math.isfinite(p[0]) and p[0] > 0 else None
        return ACCEPTED

    # -- offboard -----------------------------------------------------------------------------

    def position_target(self, frame: int, type_mask: int, pos: tuple[float, float, float],
                        vel: tuple[float, float, float], yaw: float) -> bool:
        """A SET_POSITION_TARGET_LOCAL_NED; False (ignored) for what PX4 would not act on."""
        values = (*pos, *vel, yaw)
        if frame != 1 or not all(math.isfinite(v) for v in values):
            return False
        use_pos = not type_mask & 0x7
        use_vel = not type_mask & 0x38
        if not (use_pos or use_vel):
            return False
        self.setpoint = Setpoint(pos if use_pos else None, vel if use_vel else None,
                                 None if type_mask & 0x400 else yaw)
        self.setpoint_t = self.t
        if self.failsafe == "offboard_loss":
            self._update_nav("offboard signal regained")
        return True

    # -- mission storage (the transfer protocol lives in sitl.vehicle.mission) ----------------

    def replace_items(self, mission_type: int, items: list[MissionItem]) -> None:
        if mission_type == 1:
            self.fence = items
            return
        if mission_type == 2:
            self.rally = items
            return
        self.items = items
        self.mission_current = 0
        self._mission_started = False
        self._mission_speed = None
        self._hold_until = None
        self._leg_start = self.est_pos
        self.event("mission_uploaded", count=len(items))
        self.notices.append(Notice("mission_current", seq=0))
        if self.armed:
            self._update_nav("mission changed")

    def stored_items(self, mission_type: int) -> list[MissionItem]:
        return {0: self.items, 1: self.fence, 2: self.rally}.get(mission_type, [])

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < len(self.items):
            return False
        self.mission_current = seq
        self._hold_until = None
        self._leg_start = self.est_pos
        self.event("mission_current", seq=seq)
        self.notices.append(Notice("mission_current", seq=seq))
        return True

    # -- simulation step ----------------------------------------------------------------------

    def step(self, dt: float) -> None:
        self.t += dt
        self._dt = dt
        self._bias = min(0.8, max(0.2, self._bias + 0.02 * math.sqrt(dt)
                                  * self.noise.gauss(0.0, 1.0)))
        self.estimator.step(dt)
        if self.ready and not self._was_ready:
            self._was_ready = True
            self._set_home()
            self.say(INFO, "Ready for takeoff!")
            self.event("ready")
        if self.armed and self.user_mode is NavState.OFFBOARD:
            self._update_nav("offboard check")
        a_cmd, yaw_cmd = None, None
        self.v_cmd = None
        if self.armed:
            sp, yaw_cmd = self._control()
            a_cmd = self._actuate(sp, dt)
        else:
            self._tko_state = "ground"
            self.ctrl.reset()
        self.body.step(dt, a_cmd, yaw_cmd)
        self._land_detector(dt)
        self.battery.step(dt, self.armed, not self.landed)
        if self.armed and not self.landed:
            n, e, d = self.body.pos
            for approach in self.approaches:
                approach.update(self.t, n, e, d)

    def _actuate(self, sp: _Sp | None, dt: float) -> Vec3 | None:
        """PX4 mc_pos_control: takeoff handling, then :class:`PositionControl`."""
        up = self.params["MPC_Z_VEL_MAX_UP"]
        if sp is None:  # idle on the ground
            self.ctrl.reset()
            self._tko_state = "ground" if self.landed else self._tko_state
            return (0.0, 0.0, GRAVITY)
        pos, vel = self.est_pos, self.est_vel
        if self._tko_state == "ground":
            wants = sp.vel[2] < -0.3 or (sp.pos[2] is not None and sp.pos[2] < pos[2] - 0.3)
            spooled = self.t - self.armed_at >= COM_SPOOLUP_TIME_S
            if not (self.landed and not (wants and spooled)):
                self._tko_state = "ramp" if self.landed else "flight"
                self._tko_progress = 0.0
            else:
                self.ctrl.reset()
                return (0.0, 0.0, GRAVITY)
        if self._tko_state == "ramp":
            # Takeoff.cpp: the upward velocity limit ramps from −g / MPC_Z_VEL_P_ACC to the
            # climb limit over MPC_TKO_RAMP_T.
            self._tko_progress += dt / MPC_TKO_RAMP_T_S
            vz_init = -GRAVITY / self.ctrl.gains.z_vel_p
            if self._tko_progress >= 1.0:
                self._tko_state = "flight"
            else:
                up = vz_init + self._tko_progress * (up - vz_init)
        elif self.landed and sp.vel[2] >= 0.0 and (sp.pos[2] is None or sp.pos[2] >= pos[2]):
            self._tko_state = "ground"
        v_max = min(self.params["MPC_XY_VEL_MAX"], self.cfg.limits.max_speed_mps)
        acc = self.ctrl.update(dt, pos, vel, tuple(self.body.accel),  # type: ignore[arg-type]
                               sp.pos, sp.vel, sp.acc, vel_max_xy=v_max, vel_up=up,
                               vel_down=max(self.params["MPC_Z_VEL_MAX_DN"],
                                            1.2 * self.params["MPC_Z_VEL_MAX_DN"]),
                               xy_p=self.params["MPC_XY_P"], z_p=self.params["MPC_Z_P"])
        self.v_cmd = self.ctrl.vel_sp
        return acc

    def _land_detector(self, dt: float) -> None:
        height = -self.body.pos[2]
        climbing = self.v_cmd is not None and self.v_cmd[2] < 0.0
        if height > TAKEOFF_DETECT_M:
            if self.landed:
                self.event("takeoff_detected")
            self.landed = False
            self._contact_s = 0.0
            if self.armed:
                self.taken_off = True
        elif self.body.on_ground and not climbing:
            self._contact_s += dt
            if not self.landed and self._contact_s >= LAND_DETECT_S:
                self.landed = True
                self.event("landed")
                self.say(INFO, "Landing detected")
        if not self.armed:
            return
        if not self.taken_off:
            limit = self.params["COM_DISARM_PRFLT"]
            if limit > 0 and self.t - self.armed_at >= limit:
                self._disarm("auto preflight disarming")
            return
        self._landed_for_s = self._landed_for_s + dt if self.landed else 0.0
        limit = self.params["COM_DISARM_LAND"]
        if self.landed and limit > 0 and self._landed_for_s >= limit:
            self._disarm("landing")

    # -- setpoint generation (FlightTaskAuto + PositionSmoothing, or offboard) ------------------

    def _control(self) -> tuple[_Sp | None, float | None]:
        """The setpoint and yaw command of the active mode; None = idle on the ground."""
        nav = self.nav_state
        if nav is NavState.OFFBOARD and self.setpoint is not None:
            self._traj_live = False
            return self._offboard_sp(self.setpoint), self.setpoint.yaw
        if nav is NavState.AUTO_TAKEOFF:
            sp = self._auto(self._target, self._target, self._target, takeoff=True)
            if self._takeoff_reached(self.est_pos[2]):
                self._takeoff_done()
            return sp, self._yaw_hold
        if nav is NavState.AUTO_LAND:
            return self._land_sp(self._target[:2]), self._yaw_hold
        if nav is NavState.AUTO_RTL:
            return self._rtl_control()
        if nav is NavState.AUTO_MISSION:
            return self._mission_control()
        if self.landed:
            self._traj_live = False
            return None, None
        cruise = self._cruise_override or self.params["MPC_XY_CRUISE"]
        return self._auto(self._target, self._target, self._target, cruise=cruise), \
            self._yaw_hold

    def _offboard_sp(self, sp: Setpoint) -> _Sp:
        """Offboard: the setpoint goes to the position controller as it is (no smoothing)."""
        vel = sp.velocity or (0.0, 0.0, 0.0)
        if sp.position is None:
            return _Sp((None, None, None), vel)
        return _Sp(sp.position, vel)

    def _auto(self, prev: Vec3, target: Vec3, nxt: Vec3, *, cruise: float | None = None,
              accept: float | None = None, takeoff: bool = False) -> _Sp:
        """One FlightTaskAuto step: internal waypoints, constraints, PositionSmoothing."""
        pos = self.est_pos
        tr = self.traj
        if not self._traj_live:
            # FlightTaskAuto::activate: start from the last setpoint, else the current state.
            last = self.setpoint if self.nav_state is not NavState.OFFBOARD else None
            p0 = last.position if last is not None and last.position is not None else pos
            v0 = last.velocity if last is not None and last.velocity is not None else (
                self.est_vel)
            if self.landed:
                p0, v0 = pos, (0.0, 0.0, 0.0)
            tr.reset((0.0, 0.0, 0.0), v0, p0)
            self._traj_live = True
        radius = self.params["NAV_ACC_RAD"] if accept is None else accept
        wps = _internal_waypoints(pos, prev, target, nxt, radius)
        p = self.params
        up = wps[1][2] < tr.axes[2].x - 0.01
        if takeoff and up:
            acc_z, vel_z = min(p["MPC_ACC_UP_MAX"], p["MPC_TKO_SPEED"] / MPC_TKO_RAMP_T_S), \
                p["MPC_TKO_SPEED"]
        elif up:
            acc_z, vel_z = p["MPC_ACC_UP_MAX"], p["MPC_Z_V_AUTO_UP"]
        else:
            acc_z, vel_z = p["MPC_ACC_DOWN_MAX"], p["MPC_Z_V_AUTO_DN"]
        tr.set_limits(jerk=p["MPC_JERK_AUTO"], acc_xy=p["MPC_ACC_HOR"],
                      vel_xy=p["MPC_XY_VEL_MAX"], acc_z=acc_z, vel_z=vel_z)
        tr.cruise_speed = min(cruise or p["MPC_XY_CRUISE"], p["MPC_XY_VEL_MAX"])
        tr.accept_radius = radius
        tr.update(pos, wps, self._dt)
        if takeoff and up and -pos[2] < p["MPC_LAND_ALT1"]:
            tr.force_position_z(pos[2])  # FlightTaskAuto keeps the altitude setpoint here
        return _Sp(tr.position, tr.velocity, tr.acceleration)

    def _land_speed(self) -> float:
        """PX4 descends at MPC_Z_VEL_MAX_DN above MPC_LAND_ALT1, MPC_LAND_SPEED below ALT2."""
        height = -self.body.pos[2]
        fast, slow = self.params["MPC_Z_VEL_MAX_DN"], self.params["MPC_LAND_SPEED"]
        alt1, alt2 = self.params["MPC_LAND_ALT1"], self.params["MPC_LAND_ALT2"]
        if height <= alt2:
            return slow
        if height >= alt1:
            return fast
        return slow + (fast - slow) * (height - alt2) / (alt1 - alt2)

    def _land_sp(self, xy: tuple[float, float]) -> _Sp | None:
        """FlightTaskAuto::_prepareLandSetpoints: hold xy, descend at the landing speed."""
        if self.landed:
            return None
        d = self.est_pos[2]
        sp = self._auto((xy[0], xy[1], d), (xy[0], xy[1], d), (xy[0], xy[1], d))
        return _Sp((sp.pos[0], sp.pos[1], None), (sp.vel[0], sp.vel[1], self._land_speed()),
                   (sp.acc[0], sp.acc[1], 0.0))

    def _rtl_control(self) -> tuple[_Sp | None, float | None]:
        home = self.home or {"n": 0.0, "e": 0.0, "d": 0.0}
        n, e, d = self.est_pos
        cruise = self._cruise_override or self.params["MPC_XY_CRUISE"]
        return_d = home["d"] - self._rtl_alt
        if self._rtl_phase == "climb":
            if d <= return_d + NAV_MC_ALT_RAD_M:
                self._rtl_phase = "return"
                self._leg_start = self.est_pos
            if self._rtl_climb_xy is None:
                self._rtl_climb_xy = (n, e)
            tgt = (self._rtl_climb_xy[0], self._rtl_climb_xy[1], return_d)
            return self._auto(tgt, tgt, tgt), self._yaw_hold
        self._rtl_climb_xy = None
        if self._rtl_phase == "return":
            target = (home["n"], home["e"], return_d)
            if math.hypot(target[0] - n, target[1] - e) < self.params["NAV_ACC_RAD"]:
                self._rtl_phase = "descend"
            start = self._leg_start or self.est_pos
            return self._auto(start, target, target, cruise=cruise), self._heading_to(target)
        descend_d = home["d"] - min(self._rtl_alt, self.params["RTL_DESCEND_ALT"])
        if self._rtl_phase == "descend":
            if d >= descend_d - NAV_MC_ALT_RAD_M:
                self._rtl_phase = "land"
            tgt = (home["n"], home["e"], descend_d)
            return self._auto(tgt, tgt, tgt, cruise=cruise), None
        return self._land_sp((home["n"], home["e"])), None

    def _heading_to(self, target: Vec3) -> float | None:
        n, e, _ = self.est_pos
        if math.hypot(target[0] - n, target[1] - e) < 2.0:
            return None
        return math.atan2(target[1] - e, target[0] - n)

    # -- mission execution --------------------------------------------------------------------

    def _item_target(self, item: MissionItem) -> tuple[float, float, float]:
        """The item's position in the estimate frame; lat/lon 0,0 means "here"."""
        n, e, d = self.est_pos
        if item.frame in (FRAME_GLOBAL_INT, FRAME_GLOBAL_REL_INT):
            lat, lon = item.x * 1e-7, item.y * 1e-7
        else:
            lat, lon = float(item.x), float(item.y)
        if item.x != 0 or item.y != 0:
            n, e = self.proj.project(lat, lon)
        if item.frame in (FRAME_GLOBAL_REL, FRAME_GLOBAL_REL_INT):
            home_alt = self.home["alt"] if self.home else self.ref_alt
            d = self.ref_alt - (home_alt + item.z)
        elif item.frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT):
            d = self.ref_alt - item.z
        return (n, e, d)

    def _mission_speed_now(self) -> float:
        return self._mission_speed or self._cruise_override or self.params["MPC_XY_CRUISE"]

    def _advance(self, seq: int) -> None:
        self.notices.append(Notice("item_reached", seq=seq))
        self.event("item_reached", seq=seq)
        self.mission_current = seq + 1
        self._hold_until = None
        self.notices.append(Notice("mission_current", seq=self.mission_current))
        if self.mission_current >= len(self.items):
            self.event("mission_complete")
            self.say(INFO, "Mission finished, loitering")
            self._target = self._stopping_point() if not self.landed else self.est_pos

    def _next_target(self, seq: int) -> Vec3 | None:
        """The next position item's point (PX4's triplet ``next``), None before RTL/end."""
        for nxt in self.items[seq + 1:]:
            if nxt.command in (CMD_WAYPOINT, CMD_LOITER_TIME, CMD_LAND):
                return self._item_target(nxt)
            if nxt.command in (CMD_RTL, CMD_TAKEOFF):
                return None
        return None

    def _mission_control(self) -> tuple[_Sp | None, float | None]:
        # DO items run at once, in order, until a NAV item (PX4 runs them between legs).
        while 0 <= self.mission_current < len(self.items):
            item = self.items[self.mission_current]
            if item.command == CMD_SET_ACTUATOR:
                p = (item.param1, item.param2, item.param3, item.param4,
                     float(item.x), float(item.y), item.z)
                self._set_actuators(p, from_int_message=True)
            elif item.command == CMD_CHANGE_SPEED:
                self._mission_speed = item.param2 if item.param2 > 0 else None
            elif item.command == CMD_RTL:
                self._advance(item.seq)
                self.user_mode = NavState.AUTO_RTL
                self._update_nav("mission RTL item")
                return self._rtl_control()
            else:
                break
            self._advance(item.seq)
        if self.mission_current >= len(self.items):
            if self.landed:
                self._traj_live = False
                return None, None
            return self._auto(self._target, self._target, self._target), None
        item = self.items[self.mission_current]
        target = self._item_target(item)
        n, e, d = self.est_pos
        # Mission takeoff: on the ground, climb straight up before the first leg.
        if self.landed and item.command != CMD_LAND:
            if not self._mission_takeoff:
                self._mission_takeoff_xy = (n, e)
            self._mission_takeoff = True
        if self._mission_takeoff:
            home_d = self.home["d"] if self.home else 0.0
            climb_d = min(target[2], home_d - self.params["MIS_TAKEOFF_ALT"])
            if item.command == CMD_TAKEOFF:
                climb_d = target[2]
            if d > climb_d + NAV_MC_ALT_RAD_M:
                xy = self._mission_takeoff_xy
                tgt = (xy[0], xy[1], climb_d)
                return self._auto(tgt, tgt, tgt, takeoff=True), None
            self._mission_takeoff = False
            self._leg_start = self.est_pos
            if item.command == CMD_TAKEOFF:
                self._advance(item.seq)
                return self._mission_control()
        speed = self._mission_speed_now()
        if item.command == CMD_TAKEOFF:
            target = (n, e, target[2])
            if abs(d - target[2]) <= NAV_MC_ALT_RAD_M:
                self._advance(item.seq)
            return self._auto(target, target, target, takeoff=True), None
        start = self._leg_start or self.est_pos
        if item.command == CMD_LAND:
            if math.hypot(target[0] - n, target[1] - e) > 1.0 and not self._mission_landing:
                tgt = (target[0], target[1], d)
                return self._auto(start, tgt, tgt, cruise=speed), self._heading_to(target)
            self._mission_landing = True
            if self.landed:
                self._mission_landing = False
                self._advance(item.seq)
                return None, None
            return self._land_sp(target[:2]), None
        hold = item.param1 if item.command == CMD_LOITER_TIME else max(0.0, item.param1)
        accept = item.param2 if item.command == CMD_WAYPOINT and item.param2 > 0 else (
            self.params["NAV_ACC_RAD"])
        fly_through = item.command == CMD_WAYPOINT and hold <= 0.0
        h_dist = math.hypot(target[0] - n, target[1] - e)
        if self._hold_until is None and h_dist <= accept and abs(target[2] - d) <= (
                NAV_MC_ALT_RAD_M):
            if fly_through:
                self._leg_start = target
                self._advance(item.seq)
                return self._mission_control()
            self._hold_until = self.t + hold
        if self._hold_until is not None:
            if self.t >= self._hold_until:
                self._leg_start = target
                self._advance(item.seq)
            return self._auto(start, target, target, cruise=speed, accept=accept), None
        nxt = self._next_target(item.seq) if fly_through else None
        sp = self._auto(start, target, nxt or target, cruise=speed, accept=accept)
        return sp, self._heading_to(target)

    # -- output helpers -----------------------------------------------------------------------

    def say(self, severity: int, text: str) -> None:
        self.notices.append(Notice("statustext", severity=severity, text=text))

    def event(self, kind: str, **detail: Any) -> None:
        self.events.append({"t": round(self.t, 3), "kind": kind, **detail})

    def snapshot(self) -> dict[str, Any]:
        """The ground truth for the status file."""
        lat, lon, alt = self.true_geodetic()
        return {
            "t_sim": round(self.t, 3),
            "ready": self.ready,
            "armed": self.armed,
            "nav_state": self.nav_state.value,
            "user_mode": self.user_mode.value,
            "failsafe": self.failsafe,
            "landed": self.landed,
            "landed_state": {1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}[
                self.landed_state],
            "position_ned": [round(v, 3) for v in self.body.pos],
            "estimated_ned": [round(v, 3) for v in self.est_pos],
            "velocity_ned": [round(v, 3) for v in self.body.vel],
            # The estimated velocity's bias (whole in hover; along the track it fades with speed).
            "velocity_bias_ne": [round(self.estimator.slow[i] + self.estimator.fast[i], 4)
                                 for i in range(2)],
            "yaw_deg": round(math.degrees(self.body.yaw), 2),
            "lat_deg": round(lat, 8), "lon_deg": round(lon, 8), "alt_amsl_m": round(alt, 3),
            "home": self.home,
            "actuators": [None if math.isnan(v) else v for v in self.actuators],
            "outputs_armed": self.armed,
            "mission": {"count": len(self.items), "current": self.mission_current,
                        "state": self.mission_state},
            "last_setpoint_t": self.setpoint_t,
            "battery_remaining": round(self.battery.remaining, 4),
            "obstacles": [a.as_json() for a in self.approaches],
            "params": dict(self.params),
            "events": list(self.events),
        }


def wrap_heading_deg(yaw_rad: float) -> float:
    """Heading in [0, 360) degrees."""
    return math.degrees(wrap_pi(yaw_rad)) % 360.0
