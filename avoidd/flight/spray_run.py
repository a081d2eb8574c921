"""The spray run (§2.6): preflight → arm → takeoff → mission (with avoidance) → land.

::

    async with Vehicle.connect(url) as v:
        run = SprayRun(v, route, vehicle_cfg, field_cfg=field, progress_path=Path("p.json"))
        task = asyncio.create_task(run.run())
        await run.report_obstacle(north=20.0, east=-3.0, width=0.4)   # route frame, metres
        result = await task

States (logged as ``run.state`` with ``state``/``previous``): ``preflight`` (health,
armable, the vehicle at the route's take-off point, field within the airframe's limits, the
progress file) → ``arming`` → ``takeoff`` (to the spray altitude; skipped when the vehicle is
already airborne, e.g. a daemon restarted mid-run) → ``mission`` ⇄ ``avoiding`` → ``landing``
→ ``done``, with ``blind`` and ``paused`` (held for a sensor or the operator) inside the
mission. Endings other than ``done``: ``held`` (no path, avoidance watchdog, a refused
command, ``abort``: the vehicle hovers in Hold and the operator takes over), ``stopped``
(cancelled, SIGTERM: Hold if airborne), ``link_lost``, ``rtl`` and ``land`` (the operator's
commands: PX4 returns, or lands where it is).

Choices
-------
* **The mission** is the coverage route uploaded through MissionRaw, one NAV_WAYPOINT per
  route item, each followed by DO_CHANGE_SPEED and DO_SET_ACTUATOR: the pump state is set on
  *every* waypoint (on along rows, off in turns: :data:`PUMP_ON`/:data:`PUMP_OFF`), not only
  where it changes, so that resuming at any item (:meth:`MissionPlan.resume_seq`) re-applies
  the right pump state. ``-1`` is the output's minimum (pump off); NaN would be the
  disarmed value, which some ESC/relay setups treat differently.
* **Acceptance radius** of the mission items (:func:`plan_spray_route`): 0.5 m
  (``avoidance.acceptance_radius_m``) at row starts and ends, so the vehicle enters each row
  on its line; at least :data:`MISSION_ACCEPTANCE_M` (2 m) on fly-through items, which a
  wobble across the track must not make it miss.
* **Return and land.** The route begins and ends over the take-off point (``kind="home"``),
  so "return" is the mission's last leg, flown at spray altitude inside the field; then
  ``land()`` there. PX4's RTL is not used: it climbs to RTL_RETURN_ALT (60 m by default).
* **Progress** is written atomically (:func:`~avoidd.flight.metrics.write_json_atomic`) each
  time the next item to reach advances, with the field name and a fingerprint of the route
  (every item's position, altitude, speed, pump state, kind and row). A restart with the same
  fingerprint resumes at the next not-completed item; a different fingerprint is refused
  (:class:`ProgressMismatchError`) unless ``fresh=True``. When the leg into the resume item is
  a spray leg (mid-row), the vehicle first flies, pump off, to the item before it (already
  reached), so it neither sprays across the field from where it took off nor re-sprays a
  completed row.
* **Avoidance trigger** (§2.6). An obstacle reported through :meth:`SprayRun.report_obstacle`
  is acted on when the vehicle is on a row leg, the obstacle's inflated disc touches the row's
  corridor, and its surface is ahead within the *planning horizon*
  (:meth:`SprayRun.planning_horizon`): the braking point plus ``avoidance.planning_horizon_s``
  of flight. The *braking point* (:meth:`SprayRun.warning_distance`,
  :func:`~avoidd.planning.detour.warning_distance_m`) is v·t_latency + d_stop(v) + r, never
  below ``avoidance.min_warning_distance_m``, with v the larger of the ground speed and the
  row's commanded speed (a vehicle still accelerating gets there during the latency), d_stop PX4's
  measured stop from v (the vehicle file's ``[braking]`` table: a jerk-limited stop with a
  slow tail, 2.4 m from 2 m/s where v²/2a with a = 3 m/s² gives 0.7 m) and r the planning
  inflation (half the wheelbase plus ``safety_margin_m`` plus the tracking allowance,
  :func:`~avoidd.flight.avoidance.planning_inflation_m`) plus two grid cells, so a vehicle
  that brakes there stops outside the cells the planner blocks. Between the horizon and the
  braking point the detour is planned and entered from motion; an obstacle first seen inside
  the braking point (late) makes the vehicle brake first (:mod:`avoidd.flight.avoidance`).
  ``avoid_from_motion=False`` always brakes (the paper's way, for comparison). When no
  detour can be planned from motion while the obstacle is still beyond the braking point
  (typically: the rejoin point past a far obstacle group lies beyond the planning grid), the
  vehicle flies on and the plan is tried again :data:`DEFER_STEP_M` closer.
  ``avoidance.warning_distance_m`` (§2.6's fixed 3 m) is not used for flight. ``latency_s``
  is wall time on the companion computer; against a simulator running ``time_scale`` times
  faster than real time it is multiplied by ``time_scale``, because each wall second of
  avoidd's latency is that many seconds of simulated flight. Obstacles off the rows (in
  turns, transits) are not acted on yet.
* **Prepared detours.** Planning takes 0.5–3 ms of CPU, but in a thread, sharing the
  interpreter with the fusion loop, 10–270 ms of wall time (``planner``: a
  :class:`~avoidd.flight.planning_worker.PlanningWorker` plans in a process of its own), and
  all of it is latency if it starts at the trigger. So while the nearest obstacle ahead on
  the row is within :data:`PREPARE_AHEAD_S` of flight beyond the planning horizon, the detour
  is planned ahead
  (:meth:`~avoidd.flight.avoidance.AvoidanceExecutor.prepare`) from the point the trigger
  would plan from — where the vehicle will be when the obstacle reaches the horizon (or the
  retry point of a deferred plan), ``lead_s`` of flight on, plus :data:`PREPARE_SLACK_S` —
  against the obstacles known then; one plan at a time, made again when the obstacles or that
  point have changed (by more than :data:`PREPARE_JITTER_M` along the row or
  :data:`PREPARE_ACROSS_JITTER_M` across it — across, the vehicle ``lead_s`` on at its
  velocity, where the trigger judges the start from) and the last one is done (the newest finished
  one is kept meanwhile; one still running at the trigger is waited for, up to
  :data:`PREPARED_WAIT_S`).
  After a deferral (no path from motion yet) the preparation is for a retry
  :data:`PREPARE_DEFER_M` closer, and the retries before it are dropped (each would plan anew
  at the trigger; inside the braking point the vehicle brakes, preparation or not). At the
  trigger the executor flies it only if the vehicle has not passed its start (by more than
  :data:`~avoidd.flight.avoidance.PREPARED_PAST_M`), is
  within :data:`~avoidd.flight.avoidance.PREPARED_ACROSS_M` of it across the row, and the
  path still clears every obstacle known *now* (:meth:`~avoidd.flight.avoidance.
  AvoidanceExecutor._check_prepared`); otherwise it plans then, as without preparation. The
  detour's record says which (``prepared``). A preparation still running after
  :data:`PREPARED_WAIT_S` at the trigger, or at the end of the run, is cancelled and awaited.
* **After the detour** the next not-yet-passed item on the row (:func:`~avoidd.planning.
  coverage.next_item_on_row`, at least one acceptance diameter ahead of the rejoin point)
  becomes current, the pump goes back on and the mission resumes — straight from offboard,
  while the vehicle is still moving along the row.
* **Blind is not clear** (:meth:`SprayRun.set_blind`, called by the sensing side,
  :mod:`avoidd.service`): while a sensor the run depends on is lost, the run does not fly on
  into what it cannot see. In ``mission`` (rows, turns, transits) it enters ``blind``: pump off
  and PX4 Hold (PX4 brakes to a stop), and waits; once the sensors have been back for
  ``sensing.resume_after_s`` it resumes the mission at the next item (the pump as that leg
  needs it). Blind for longer than ``sensing.max_blind_s``, or told ``for_operator``
  (the ``hold_for_operator`` policies), the run ends ``held``. A detour in progress is
  finished first (it flies around obstacles already known); the hold follows at the rejoin.
  Blind at preflight refuses to start. Both durations are of flight time, divided by
  ``time_scale`` against a simulator. Each hold is in the metrics (``blind_holds``).
* **Operator commands** (``avoidd serve``'s pause, resume, abort, rtl, land; see each method).
  ``pause`` holds for the operator (state ``paused``) the way a lost sensor does: pump off,
  PX4 Hold, a detour in progress finished first; ``resume`` goes on at the next item. The
  three endings are carried to the run by cancelling the route's own task under
  :meth:`SprayRun.run` (the only way that reaches a detour's setpoint loop at once; run()
  itself is not cancelled, so nothing is swallowed) and carried out there: ``abort`` →
  ``held`` ("aborted by the operator"), ``rtl`` → ``rtl`` (PX4 Return), ``land`` → ``land``
  (PX4 Land here). They never wait for a detour: cutting it stops offboard, which is Hold.
  Every ending keeps the progress file at the items reached, so a later run with the same
  file resumes (from the air if the vehicle is still flying).
* **Shutdown** (cancellation, which the CLI maps SIGTERM/SIGINT to): the pump off and Hold
  if airborne (never left in offboard: the offboard session's exit stops offboard first),
  logged as ``run.shutdown``; ``CancelledError`` is re-raised.
* **Heartbeat** (``heartbeat``: the flight loop's, for ``avoidd serve``'s systemd watchdog,
  :mod:`avoidd.watchdog`): called on every turn of the mission monitor and of the pause and
  blind holds, on every detour setpoint, and every monitor period while take-off and landing
  wait for PX4. The steps between (preflight, the mission upload, a brake-first stop) are
  single MAVSDK calls or waits, each with its own timeout, of a few seconds.
* **Link lost** (MAVSDK ``is_connected`` false): logged as ``run.link_lost`` and nothing more
  is sent. PX4's own failsafes act: NAV_DLL_ACT for the data link (set it on the vehicle;
  avoidd does not), COM_OF_LOSS_T/COM_OBL_RC_ACT if it was in offboard. The simulator
  implements only the offboard-loss one.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import hashlib
import json
import math
import time
from collections.abc import Callable, Coroutine
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import structlog

from avoidd._aio import wait_for
from avoidd.config import FieldConfig, VehicleConfig, check_field_against_vehicle
from avoidd.errors import AvoiddError, FlightError
from avoidd.flight.avoidance import (
    AvoidanceExecutor,
    DetourRecord,
    Frames,
    SetpointHook,
    planning_inflation_m,
    velocity_ne,
)
from avoidd.flight.metrics import FlightMetrics, ObstacleTrack, write_json_atomic
from avoidd.flight.mission_items import MissionPlan, Waypoint
from avoidd.flight.state import FlightMode, PositionNed, VehicleState
from avoidd.flight.vehicle import Vehicle
from avoidd.planning.coverage import Route, next_item_on_row, plan_route
from avoidd.planning.detour import Detour, warning_distance_m
from avoidd.planning.geo import LocalFrame
from avoidd.planning.raster import Circle, inflation_m

if TYPE_CHECKING:
    from avoidd.flight.planning_worker import PlanningWorker

log = structlog.get_logger()
T = TypeVar("T")

PUMP_ON = 1.0
PUMP_OFF = -1.0
PUMP_ACTUATOR = 1
PROGRESS_VERSION = 1
#: The smallest acceptance radius put on mission items, metres (see :func:`plan_spray_route`).
MISSION_ACCEPTANCE_M = 2.0
#: The closest spacing of the items along a row, metres (see :func:`plan_spray_route`).
ROW_ITEM_SPACING_M = 5.0
#: A detour that could not be planned from motion is tried again this much closer, metres.
DEFER_STEP_M = 1.0
#: Route item kinds that get the small acceptance radius (see :func:`plan_spray_route`).
ROW_ENDS = frozenset({"row_start", "row_end"})
#: Prepared detours (module docstring): planned when the nearest obstacle ahead is within
#: this much flight time beyond the planning horizon, s; the plan starts PREPARE_SLACK_S of
#: flight further on than execute() would plan from at the trigger; it is made again when the
#: vehicle would plan from past its start, or more than PREPARE_MOVED_M short of it, m.
PREPARE_AHEAD_S = 2.0
PREPARE_SLACK_S = 0.3
PREPARE_MOVED_M = 2.0
#: After a deferred plan the preparation is for the retry this much closer, m.
PREPARE_DEFER_M = 3.0
#: A start computed this little further on than the last preparation's is the same start
#: (the along-row estimate jitters by centimetres from tick to tick; without this each
#: tick planned again, in vain when the last plan had found no path), m: a grid cell.
PREPARE_JITTER_M = 0.25
#: ... and it is made again when the point the trigger would judge it from (the vehicle
#: ``latency_s`` on at its velocity) has moved this far across the row since, m: half of
#: :data:`~avoidd.flight.avoidance.PREPARED_ACROSS_M`, so that a start that stands is well
#: inside what the trigger accepts (at 1 m/s and 1 m the vehicle wanders tenths of a metre
#: about the row line; a start made 0.42 m off it was 0.57 m from the vehicle at the
#: trigger, and the plan made there instead was 52 ms of latency).
PREPARE_ACROSS_JITTER_M = 0.25
#: At the trigger a preparation still running is waited for this long, wall-clock s (a plan
#: takes 1–10 ms in the planning process; one that is not done by then is cancelled).
PREPARED_WAIT_S = 0.1
#: The mission monitor's period, wall-clock seconds (50 Hz, the telemetry cap).
MONITOR_PERIOD_S = 0.02
#: The vehicle must stand this close to the route's take-off point to start, metres.
MAX_TAKEOFF_OFFSET_M = 10.0
#: Refuse to start below this battery charge, percent (when the battery is reported).
MIN_BATTERY_PERCENT = 30.0
#: Timeouts, wall-clock seconds.
TAKEOFF_TIMEOUT_S = 60.0
LAND_TIMEOUT_S = 120.0
MISSION_TIMEOUT_S = 3600.0
SHUTDOWN_TIMEOUT_S = 5.0


class RunState(enum.Enum):
    PREFLIGHT = "preflight"
    ARMING = "arming"
    TAKEOFF = "takeoff"
    MISSION = "mission"
    AVOIDING = "avoiding"
    BLIND = "blind"
    PAUSED = "paused"
    LANDING = "landing"
    DONE = "done"
    HELD = "held"
    STOPPED = "stopped"
    LINK_LOST = "link_lost"
    RTL = "rtl"
    LAND = "land"


#: Where the operator may pause (:meth:`SprayRun.pause`); elsewhere ``abort`` holds.
PAUSABLE = frozenset({RunState.MISSION, RunState.AVOIDING, RunState.BLIND, RunState.PAUSED})
#: The endings an operator command gives (:meth:`SprayRun.abort`, ``rtl``, ``land``).
OPERATOR_ENDINGS = {"abort": "aborted by the operator",
                    "rtl": "returning to launch: told by the operator (rtl)",
                    "land": "landing where it is: told by the operator (land)"}


class RunError(AvoiddError):
    """The run refused to start or could not go on (preflight, progress file)."""


class ProgressMismatchError(RunError):
    """The progress file is for another field or route."""


class LinkLostError(RunError):
    """MAVSDK reports the vehicle disconnected; avoidd stops commanding."""


@dataclass(frozen=True, slots=True)
class Progress:
    """What the progress file holds."""

    field_name: str
    fingerprint: str
    next_item: int
    items_total: int
    rows_completed: tuple[int, ...]
    version: int = PROGRESS_VERSION


@dataclass
class RunResult:
    """How a run ended."""

    state: RunState
    reason: str
    rows_completed: list[int]
    detours: list[DetourRecord] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)


def plan_spray_route(field_cfg: FieldConfig, config: VehicleConfig) -> Route:
    """The coverage route flown by the run: :func:`plan_route`, with acceptance radii by item.

    * ``row_start`` and ``row_end`` (stop points, where the pump switches) get
      ``avoidance.acceptance_radius_m`` (0.5 m). With a 2 m radius PX4 counts the row start
      reached while still up to 2 m off the row line — it approaches from the side, out of the
      turn — and enters the row there: that was most of the 1.4–1.7 m row offset seen on the
      Jiangsu field (fitted simulator; 1.36 m on PX4 SITL), against 0.5–0.8 m with 0.5 m. A
      stop point is converged on, so the small radius is reached even with PX4's 0.5–0.8 m
      position-hold offset (it sits off the point, not off the radius for long).
    * Row items are at least :data:`ROW_ITEM_SPACING_M` apart, and at least twice the
      measured stopping distance at the field's speed: PX4's trajectory generator looks one
      waypoint ahead and keeps the speed at which it could stop at the next one, so 5 m
      spacing holds a 4–6 m/s field to about 3.3 m/s (fitted simulator).
    * Fly-through ``row`` and ``transit`` items and ``home`` get at least
      :data:`MISSION_ACCEPTANCE_M` (2 m): on a straight row the early switch costs nothing,
      and a fly-through item missed across the track by the wobble would never be reached.
    """
    radius = max(config.avoidance.acceptance_radius_m, MISSION_ACCEPTANCE_M)
    spacing = max(ROW_ITEM_SPACING_M, 2.0 * config.braking.stop_distance_at(field_cfg.speed_mps))
    route = plan_route(field_cfg, acceptance_radius_m=radius, row_item_spacing_m=spacing)
    tight = config.avoidance.acceptance_radius_m
    items = tuple(replace(i, acceptance_radius_m=tight) if i.kind in ROW_ENDS else i
                  for i in route.items)
    return replace(route, items=items)


def route_fingerprint(route: Route) -> str:
    """SHA-256 of everything the vehicle flies: item positions (1e-7°), altitude, speed, pump."""
    rows = [[round(i.lat, 7), round(i.lon, 7), round(i.rel_alt_m, 3), round(i.speed_mps, 3),
             round(i.acceptance_radius_m, 3), i.is_fly_through, i.spray_on, i.kind,
             i.row_index] for i in route.items]
    text = json.dumps({"field": route.field_name, "items": rows}, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def load_progress(path: Path) -> Progress | None:
    """The progress file, None if it does not exist; RunError if it is unreadable."""
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
        progress = Progress(str(raw["field_name"]), str(raw["fingerprint"]),
                            int(raw["next_item"]), int(raw["items_total"]),
                            tuple(int(r) for r in raw["rows_completed"]), int(raw["version"]))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as err:
        msg = f"{path}: unreadable progress file ({err}); delete it or pass --fresh"
        raise RunError(msg) from err
    if progress.version != PROGRESS_VERSION:
        msg = f"{path}: progress file version {progress.version}, expected {PROGRESS_VERSION}"
        raise RunError(msg)
    return progress


def mission_waypoints(route: Route) -> list[Waypoint]:
    """One waypoint per route item; each sets the speed and the pump for the leg leaving it."""
    return [Waypoint(i.lat, i.lon, i.rel_alt_m, speed_mps=i.speed_mps,
                     acceptance_radius_m=i.acceptance_radius_m, fly_through=i.is_fly_through,
                     actuator=PUMP_ON if i.spray_on else PUMP_OFF) for i in route.items]


def rows_completed(route: Route, next_item: int) -> list[int]:
    """Rows whose end item is before ``next_item`` (every item of them reached or passed)."""
    return [r for r in range(len(route.rows)) if route.items_on_row(r).stop <= next_item]


def _no_beat() -> None:
    pass


@dataclass(frozen=True, slots=True)
class _RowAhead:
    """What :meth:`SprayRun._row_ahead` finds: the row, the vehicle along and across it (m),
    its speed, the braking point and horizon at the speed that counts, and ``(obstacle index,
    surface distance ahead)`` of each obstacle on the row ahead."""

    row_index: int
    s_here: float
    across_m: float
    speed_mps: float
    warning_m: float
    horizon_m: float
    obstacles: list[tuple[int, float]]


@dataclass(frozen=True, slots=True)
class _Prepared:
    """A detour being planned (or planned) ahead of its trigger."""

    row_index: int
    s_start: float
    across_m: float
    obstacles: tuple[Circle, ...]
    task: asyncio.Task[Detour | None]


class SprayRun:
    """One spray run over ``route`` (see the module docstring)."""

    def __init__(self, vehicle: Vehicle, route: Route, config: VehicleConfig, *,
                 field_cfg: FieldConfig | None = None, progress_path: Path | None = None,
                 metrics_path: Path | None = None, fresh: bool = False,
                 time_scale: float = 1.0, before_setpoint: SetpointHook | None = None,
                 avoid_from_motion: bool = True,
                 on_avoid_start: Callable[[tuple[int, ...], str], None] | None = None,
                 heartbeat: Callable[[], None] | None = None,
                 on_first_setpoint: Callable[[], None] | None = None,
                 planner: PlanningWorker | None = None) -> None:
        if not time_scale > 0:
            msg = f"time_scale must be > 0, got {time_scale!r}"
            raise ValueError(msg)
        self._v = vehicle
        self._route = route
        self._cfg = config
        self._field = field_cfg
        self._progress_path = progress_path
        self._metrics_path = metrics_path
        self._fresh = fresh
        self._time_scale = time_scale
        self._before_setpoint: SetpointHook | None = self._beating_setpoint
        self._setpoint_hook = before_setpoint
        self._beat = heartbeat if heartbeat is not None else _no_beat
        self._from_motion = avoid_from_motion
        self._on_avoid_start = on_avoid_start
        self._on_first_setpoint = on_first_setpoint
        self._planner = planner
        self._trigger: dict[str, float] = {}
        self._trigger_t: float | None = None
        self._trigger_pose_t: float | None = None
        # Obstacle estimates: changed on each report or update; as of the last evaluation
        # that found none inside the horizon (what tells a trigger by motion, trigger_pose_time)
        self._estimates_seq = 0
        self._quiet_seq: int | None = None
        self._retry_ahead_m = math.inf
        self._just_deferred = False  # a deferral's retry not yet moved by _prepare
        self._state = RunState.PREFLIGHT
        self._fingerprint = route_fingerprint(route)
        self._next = 0
        self._plan: MissionPlan | None = None
        self._frames: Frames | None = None
        self._obstacles: list[Circle] = []
        self._handled: set[tuple[int, int]] = set()  # (obstacle index, row)
        self._prepared: _Prepared | None = None  # the newest preparation (module docstring)
        self._ready: tuple[int, Detour] | None = None  # (row, detour) of the newest finished
        safety_radius = inflation_m(config.airframe.wheelbase_m,
                                    config.avoidance.safety_margin_m)
        self._inflation = planning_inflation_m(config)
        self.metrics = FlightMetrics(route.field_name, len(route.rows), safety_radius)
        self._wake = asyncio.Event()
        self._blind: str | None = None
        self._blind_for_operator = False
        self._avoiding: tuple[int, ...] = ()
        self._t0 = time.monotonic()
        # Operator commands (module docstring, "Operator commands").
        self._pause_requested = False
        self._ending: str | None = None   # "abort" | "rtl" | "land", once asked
        self._ending_started = False
        self._body: asyncio.Task[str] | None = None  # the route, under run()
        self._sampler: asyncio.Task[None] | None = None
        self._flying = False              # inside run(), not yet in its finally

    @property
    def state(self) -> RunState:
        return self._state

    @property
    def next_item(self) -> int:
        """The first route item not yet reached (or passed by a detour)."""
        return self._next

    @property
    def obstacles(self) -> tuple[Circle, ...]:
        return tuple(self._obstacles)

    @property
    def route(self) -> Route:
        return self._route

    @property
    def trigger_time(self) -> float | None:
        """``time.monotonic()`` when the latest manoeuvre was decided (obstacles found inside
        the planning horizon), None before the first."""
        return self._trigger_t

    @property
    def trigger_pose_time(self) -> float | None:
        """When the latest manoeuvre was decided on the vehicle's motion alone: the receipt
        (``time.monotonic()``) of the position that brought a known obstacle inside the
        planning horizon — the obstacle estimates were the same at the evaluation before,
        which found nothing inside. None when an estimate had changed since (a detection may
        have put it inside: the sensing side measures from that), or before the first."""
        return self._trigger_pose_t

    @property
    def avoiding_obstacles(self) -> tuple[int, ...]:
        """The obstacles (report order) of the manoeuvre in progress, else empty."""
        return self._avoiding

    @property
    def blind(self) -> str | None:
        """Why the run cannot see now (the sensing side's last verdict), None when it can."""
        return self._blind

    @property
    def pause_requested(self) -> bool:
        """Paused by the operator, or about to be (after the detour in progress)."""
        return self._pause_requested

    def set_blind(self, reason: str | None, *, for_operator: bool = False) -> None:
        """The sensing side's verdict: ``reason`` why the run cannot see, or None when it can
        (module docstring, "Blind is not clear"). ``for_operator``: end the run held rather
        than wait for the sensor."""
        if reason == self._blind and for_operator == self._blind_for_operator:
            return
        # A detour in progress is finished first: the operator is told the hold waits for it.
        hold = (None if reason is None else
                "after the detour" if self._state is RunState.AVOIDING else "now")
        log.info("run.sensors", blind=reason is not None, reason=reason,
                 for_operator=for_operator, state=self._state.value, hold=hold)
        self._blind = reason
        self._blind_for_operator = for_operator
        self._wake.set()

    async def report_obstacle(self, north: float, east: float, width: float) -> None:
        """An obstacle at route-frame ``(north, east)`` metres, ``width`` metres across.

        The entry point for the (future) fusion loop; today tests and the demo call it.
        """
        circle = Circle(north, east, width / 2)
        self._obstacles.append(circle)
        self.metrics.obstacles.append(ObstacleTrack(north, east, width))
        log.info("run.obstacle_reported", north=north, east=east, width=width,
                 index=len(self._obstacles) - 1)
        self._estimates_seq += 1
        self._wake.set()

    async def update_obstacle(self, index: int, north: float, east: float, width: float) -> None:
        """A refined estimate of obstacle ``index`` (0-based, in :meth:`report_obstacle` order).

        The disc the avoidance uses is replaced, and so is the metrics entry's position and
        width (its closest approach so far is kept). An obstacle a detour has already passed
        on a row stays passed on that row. ``IndexError`` for an index never reported. The
        entry point for :class:`avoidd.perception.tracker.Tracker`'s ``Updated`` events.
        """
        if not 0 <= index < len(self._obstacles):
            msg = f"no obstacle {index}: {len(self._obstacles)} reported"
            raise IndexError(msg)
        self._obstacles[index] = Circle(north, east, width / 2)
        track = self.metrics.obstacles[index]
        track.north, track.east, track.width_m = north, east, width
        log.info("run.obstacle_updated", north=north, east=east, width=width, index=index)
        self._estimates_seq += 1
        self._wake.set()

    # -- operator commands (module docstring, "Operator commands") ----------------------------

    def pause(self) -> str:
        """Hold where it is, pump off, until :meth:`resume` (state ``paused``).

        In ``mission`` and ``blind`` the hold is commanded within one monitor period; during a
        detour (``avoiding``) the detour is finished first and the vehicle holds at the rejoin,
        as for a lost sensor: it flies round obstacles already known, and stopping in the middle
        of it would leave the vehicle off the row beside them. Returns what will happen;
        :class:`RunError` outside the mission (take-off, landing: use :meth:`abort`).
        """
        if self._state not in PAUSABLE or self._ending is not None:
            msg = (f"cannot pause in {self._state.value}: pause holds only while the route is "
                   "flown; abort holds at once")
            raise RunError(msg)
        if self._pause_requested:
            return "already paused"
        self._pause_requested = True
        log.info("run.pause_requested", state=self._state.value, next_item=self._next)
        self._wake.set()
        if self._state is RunState.AVOIDING:
            return "holding after the detour in progress"
        return "holding"

    def resume(self) -> str:
        """Go on after :meth:`pause`: the mission resumes at the next item with the pump as
        that leg needs it (still blind: the blind hold takes over and resumes once the sensors
        are back). A pause still waiting for its detour is simply withdrawn."""
        if not self._pause_requested or self._ending is not None:
            msg = f"not paused (the run is in {self._state.value})"
            raise RunError(msg)
        self._pause_requested = False
        log.info("run.resume_requested", state=self._state.value, next_item=self._next)
        self._wake.set()
        return "resuming the mission" if self._state is RunState.PAUSED else "pause withdrawn"

    def abort(self) -> None:
        """End the run now, holding (``held``, "aborted by the operator"). Never waits: a
        detour in progress is cut (offboard stopped, which is PX4 Hold), then Hold and pump
        off; the progress file keeps the items reached, so ``start --resume`` goes on."""
        self._request_end("abort")

    def rtl(self) -> None:
        """End the run and have PX4 return to launch (``rtl``): pump off, offboard stopped if
        flying a detour, then PX4 Return. PX4 climbs first to ``RTL_RETURN_ALT`` above home
        when lower (60 m by default, well above the field's poles and trees; a vehicle already
        higher keeps its altitude), flies straight home, descends to ``RTL_DESCEND_ALT``, lands
        and disarms (PX4-Autopilot ``src/modules/navigator/rtl_direct.cpp``,
        ``RtlDirect::_updateRtlState``: CLIMBING → MOVE_TO_LOITER → LOITER_DOWN → LAND). The run
        does not wait for it: the vehicle is PX4's from here. The progress file is kept."""
        self._request_end("rtl")

    def land(self) -> None:
        """End the run and land where the vehicle is (``land``): pump off, offboard stopped if
        flying a detour, PX4 Land. The progress file is kept for a later ``start --resume``."""
        self._request_end("land")

    def _request_end(self, action: str) -> None:
        if not self._flying or self._body is None or self._body.done():
            msg = f"the run is not flying (state {self._state.value})"
            raise RunError(msg)
        if self._ending_started:
            msg = f"the run is already ending ({self._ending})"
            raise RunError(msg)
        self._ending = action
        log.warning("run.operator_command", command=action, state=self._state.value,
                    next_item=self._next)
        # Cancelling the route task reaches it wherever it waits, a detour's setpoint loop
        # included; run() then carries the ending out (_fly_until_operator).
        self._body.cancel()

    def warning_distance(self, speed_mps: float) -> float:
        """The braking point: the distance to the obstacle's surface at which a stop must be
        commanded so that the vehicle comes to rest outside the planner's inflated obstacle
        (module docstring)."""
        av = self._cfg.avoidance
        return warning_distance_m(
            speed_mps, latency_s=av.latency_s * self._time_scale,
            stop_distance_m=self._cfg.braking.stop_distance_at(speed_mps),
            clearance_m=self._inflation + 2 * av.grid_resolution_m,
            minimum_m=av.min_warning_distance_m)

    def planning_horizon(self, speed_mps: float) -> float:
        """How far ahead an obstacle on the row starts a detour from motion: the braking
        point plus ``avoidance.planning_horizon_s`` of flight, capped so that the obstacle and
        its inflation fit in the planning grid ahead of the vehicle."""
        av = self._cfg.avoidance
        cap = av.grid_extent_m[0] - 2 * self._inflation - 2 * av.grid_resolution_m
        horizon = self.warning_distance(speed_mps) + max(0.0, speed_mps) * av.planning_horizon_s
        return max(self.warning_distance(speed_mps), min(horizon, cap))

    # -- the state machine --------------------------------------------------------------------

    def _enter(self, state: RunState, **info: Any) -> None:
        log.info("run.state", state=state.value, previous=self._state.value, **info)
        self._state = state

    async def run(self) -> RunResult:
        """Fly the run to its end; see the module docstring for the states and endings."""
        t0 = self._t0 = time.monotonic()
        reason = ""
        self._flying = True
        log.info("run.state", state=self._state.value, previous=None,
                 field=self._route.field_name, rows=len(self._route.rows),
                 items=len(self._route.items))
        try:
            reason = await self._fly_until_operator()
        except asyncio.CancelledError:
            await self._safe_stop("cancelled")
            reason = "cancelled"
            raise
        except LinkLostError as err:
            reason = str(err)
            self._enter(RunState.LINK_LOST, reason=reason,
                        action="no further commands; PX4 failsafes (NAV_DLL_ACT, COM_OF_LOSS_T) "
                               "take over")
            log.error("run.link_lost", reason=reason)
        except Exception as err:
            # FlightError, RunError, or a bug: whatever it is, an airborne vehicle holds.
            reason = str(err) or type(err).__name__
            if self._state is not RunState.PREFLIGHT:
                await self._safe_stop(reason)
            else:
                self._enter(RunState.STOPPED, reason=reason)
            raise
        finally:
            self._flying = False
            sampler = self._sampler
            if sampler is not None:
                sampler.cancel()
                await asyncio.wait({sampler})
                if not sampler.cancelled() and sampler.exception() is not None:
                    log.error("run.sampler_failed", error=repr(sampler.exception()))
            self.metrics.duration_s = time.monotonic() - t0
            self.metrics.outcome = self._state.value
            self.metrics.reason = reason
            self.metrics.rows_completed = self._rows_done()
            if self._metrics_path is not None:
                await asyncio.to_thread(write_json_atomic, self._metrics_path,
                                        self.metrics.as_dict())
                log.info("run.metrics_written", path=str(self._metrics_path))
        return RunResult(self._state, reason, self._rows_done(), list(self.metrics.detours),
                         self.metrics.as_dict())

    async def _fly_until_operator(self) -> str:
        """The route (:meth:`_fly_route`) in a task of its own, which only an operator ending
        cancels (:meth:`_request_end`): then that ending is carried out here. A cancellation
        of run() itself (shutdown) cancels the route task, waits for it (a detour's offboard
        session stops offboard on its way out) and propagates."""
        body = asyncio.create_task(self._fly_route(), name="run:route")
        self._body = body
        try:
            await asyncio.wait({body})
        except asyncio.CancelledError:
            body.cancel()
            await asyncio.wait({body})
            raise
        if body.cancelled():
            assert self._ending is not None
            self._ending_started = True
            return await self._end_for_operator(self._ending)
        return body.result()

    async def _fly_route(self) -> str:
        await self._preflight()
        self._sampler = asyncio.create_task(self._sample(), name="run:sampler")
        await self._start()
        reason = await self._fly_mission()
        if self._state is RunState.MISSION:
            self._enter(RunState.LANDING)
            await self._beating(self._v.land(wait=True, wait_disarmed=True,
                                             timeout=LAND_TIMEOUT_S))
            await self._save_progress()
            self._enter(RunState.DONE, rows_completed=len(self._rows_done()))
            reason = "all rows sprayed, landed"
        return reason

    async def _preflight(self) -> None:
        s = self._v.state
        problems: list[str] = []
        if self._field is not None:
            problems += [str(p) for p in check_field_against_vehicle(self._field, self._cfg)]
        airborne = bool(s.in_air) and bool(s.armed)
        if not airborne:
            if s.health is None or not (s.health.global_position_ok
                                        and s.health.home_position_ok):
                problems.append("no global position or home yet")
            elif not s.health.armable:
                problems.append("PX4 reports the vehicle not armable")
            if s.battery is not None and s.battery.remaining_percent < MIN_BATTERY_PERCENT:
                problems.append(f"battery at {s.battery.remaining_percent:.0f} % "
                                f"(< {MIN_BATTERY_PERCENT:.0f} %)")
            if s.position is not None:
                n, e, _ = self._route.frame.to_ned(s.position.lat_deg, s.position.lon_deg)
                if math.hypot(n, e) > MAX_TAKEOFF_OFFSET_M:
                    problems.append(f"the vehicle is {math.hypot(n, e):.1f} m from the field's "
                                    f"take-off point (limit {MAX_TAKEOFF_OFFSET_M:g} m)")
        self._next = await asyncio.to_thread(self._resume_point)  # reads the file
        if self._blind is not None:
            problems.append(f"sensors: {self._blind}")
        if problems:
            msg = "preflight: " + "; ".join(problems)
            raise RunError(msg)
        origin = await self._v.gps_global_origin()
        self._frames = Frames(self._route.frame,
                              LocalFrame(origin.lat_deg, origin.lon_deg, origin.abs_alt_m))
        log.info("run.preflight_ok", airborne=airborne, resume_item=self._next,
                 px4_origin=(origin.lat_deg, origin.lon_deg),
                 rows_completed=self._rows_done())

    def _resume_point(self) -> int:
        path = self._progress_path
        if path is None:
            return 0
        progress = load_progress(path)
        if progress is None:
            log.info("run.progress_new", path=str(path))
            return 0
        same = (progress.field_name == self._route.field_name
                and progress.fingerprint == self._fingerprint
                and progress.items_total == len(self._route.items))
        if not same:
            if self._fresh:
                log.warning("run.progress_discarded", path=str(path),
                            reason="another field or route; starting afresh as told")
                return 0
            msg = (f"{path} is the progress of field {progress.field_name!r} with another route "
                   f"(fingerprint {progress.fingerprint[:12]}…, this route "
                   f"{self._fingerprint[:12]}…); refusing to resume. Use --fresh to start the "
                   "route from the beginning, or delete the file")
            raise ProgressMismatchError(msg)
        if self._fresh:
            log.warning("run.progress_discarded", path=str(path), reason="fresh start as told")
            return 0
        if progress.next_item >= len(self._route.items):
            msg = f"{path}: this route was already completed; use --fresh to fly it again"
            raise RunError(msg)
        log.info("run.progress_resumed", path=str(path), next_item=progress.next_item,
                 rows_completed=list(progress.rows_completed))
        return progress.next_item

    async def _start(self) -> None:
        self._plan = await self._v.upload_mission(mission_waypoints(self._route),
                                                  actuator_index=PUMP_ACTUATOR)
        s = self._v.state
        if not (s.in_air and s.armed):
            self._enter(RunState.ARMING)
            await self._v.set_actuator(PUMP_ACTUATOR, PUMP_OFF)
            await self._v.arm()
            self._enter(RunState.TAKEOFF, altitude_m=self._route.items[0].rel_alt_m)
            await self._beating(self._v.takeoff(self._route.items[0].rel_alt_m,
                                                timeout=TAKEOFF_TIMEOUT_S))
        else:
            log.info("run.already_airborne", mode=s.flight_mode.value)
        await self._resume_mission_at(self._next, from_restart=True)
        self._enter(RunState.MISSION, next_item=self._next)

    async def _resume_mission_at(self, k: int, *, from_restart: bool) -> None:
        """Make route item ``k`` the next one and start the mission (see the docstring)."""
        plan = self._plan
        assert plan is not None
        items = self._route.items
        if k == 0:
            pump, seq = PUMP_OFF, 0
        elif from_restart and items[k - 1].spray_on:
            # Mid-row after a restart: pump off to the item before (already reached); its own
            # actuator item switches the pump on for the leg into k.
            pump, seq = PUMP_OFF, plan.waypoint_seq[k - 1]
        else:
            pump = PUMP_ON if items[k - 1].spray_on else PUMP_OFF
            seq = plan.resume_seq(k)
        await self._v.set_actuator(PUMP_ACTUATOR, pump)
        if seq != 0 or from_restart:
            await self._v.set_current_mission_item(seq)
        await self._v.start_mission()
        log.info("run.mission_resumed", item=k, seq=seq, pump="on" if pump > 0 else "off",
                 row=items[k].row_index)

    async def _fly_mission(self) -> str:
        """Monitor the mission until finished; run avoidance; returns why it ended."""
        try:
            return await self._monitor_mission()
        finally:
            await self._take_prepared(-1, wait=False)  # a preparation still running: not needed

    async def _monitor_mission(self) -> str:
        plan = self._plan
        assert plan is not None
        deadline = time.monotonic() + MISSION_TIMEOUT_S
        while True:
            self._beat()
            s = self._v.state
            if not s.connected:
                msg = "MAVSDK reports the vehicle disconnected"
                raise LinkLostError(msg)
            if s.mission is not None and s.mission.total == len(plan.items):
                await self._note_progress(plan.waypoint_index(s.mission.current))
                if s.mission.finished:
                    log.info("run.mission_finished", rows_completed=len(self._rows_done()))
                    return "mission finished"
            if self._pause_requested:
                await self._hold_paused()
                continue
            if self._blind is not None:
                ended = await self._hold_blind()
                if ended is not None:
                    return ended
                continue
            trigger = self._obstacle_ahead(s)
            if trigger is not None:
                ended = await self._avoid(*trigger)
                if ended is not None:
                    return ended
                continue
            self._prepare(s)
            if time.monotonic() > deadline:
                raise FlightError("mission", "TIMEOUT", f"not finished in {MISSION_TIMEOUT_S} s")
            self._wake.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await wait_for(self._wake.wait(), MONITOR_PERIOD_S)

    async def _hold_blind(self) -> str | None:
        """Hold while blind (module docstring); None once resumed, else why the run ended."""
        loop = asyncio.get_running_loop()
        reason = self._blind
        started = loop.time()
        s = self._v.state
        ne = None if self._frames is None else self._frames.vehicle_route_ne(s)
        record: dict[str, Any] = {
            "reason": reason, "t_s": round(started - self._t0, 3),
            "at_ne": None if ne is None else [round(ne[0], 2), round(ne[1], 2)],
            "next_item": self._next, "outcome": "held"}
        self.metrics.blind_holds.append(record)
        self._enter(RunState.BLIND, reason=reason, action="hold, pump off",
                    for_operator=self._blind_for_operator)
        await self._hold_and_pump_off()
        sensing = self._cfg.sensing
        deadline = started + sensing.max_blind_s / self._time_scale
        settle = sensing.resume_after_s / self._time_scale
        clear_since: float | None = None
        while True:
            self._beat()
            now = loop.time()
            if not self._v.state.connected:
                msg = "MAVSDK reports the vehicle disconnected"
                raise LinkLostError(msg)
            if self._blind_for_operator or now > deadline:
                why = (f"blind: {self._blind or reason}" if self._blind_for_operator else
                       f"blind for more than {sensing.max_blind_s:g} s: {self._blind or reason}")
                record["blind_s"] = round((now - started) * self._time_scale, 3)
                self._enter(RunState.HELD, reason=why, action="holding; operator takes over")
                return why
            if self._pause_requested:
                # The operator's pause takes the hold over (the vehicle is holding already);
                # after resume() the blind hold follows if the sensors are still out.
                record["blind_s"] = round((now - started) * self._time_scale, 3)
                record["outcome"] = "paused"
                return None
            if self._blind is None:
                clear_since = now if clear_since is None else clear_since
                if now - clear_since >= settle:
                    break
            else:
                clear_since = None
            self._wake.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await wait_for(self._wake.wait(), MONITOR_PERIOD_S)
        record["blind_s"] = round((loop.time() - started) * self._time_scale, 3)
        record["outcome"] = "resumed"
        log.info("run.blind_resume", reason=reason, blind_s=record["blind_s"], item=self._next)
        await self._resume_mission_at(self._next, from_restart=False)
        self._enter(RunState.MISSION, next_item=self._next, after="blind")
        return None

    async def _hold_paused(self) -> None:
        """Hold for the operator until :meth:`resume`; the mission resumes at the next item
        (unless blind: the loop's blind hold follows, and resumes once the sensors are back)."""
        loop = asyncio.get_running_loop()
        started = loop.time()
        self._enter(RunState.PAUSED, reason="paused by the operator", action="hold, pump off",
                    next_item=self._next)
        await self._hold_and_pump_off()
        while self._pause_requested:
            self._beat()
            if not self._v.state.connected:
                msg = "MAVSDK reports the vehicle disconnected"
                raise LinkLostError(msg)
            self._wake.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await wait_for(self._wake.wait(), MONITOR_PERIOD_S)
        paused_s = round((loop.time() - started) * self._time_scale, 3)
        self.metrics.pauses.append({"t_s": round(started - self._t0, 3), "paused_s": paused_s,
                                    "next_item": self._next})
        if self._blind is not None:
            log.info("run.operator_resume", paused_s=paused_s, item=self._next,
                     then=f"blind hold: {self._blind}")
            return
        log.info("run.operator_resume", paused_s=paused_s, item=self._next)
        await self._resume_mission_at(self._next, from_restart=False)
        self._enter(RunState.MISSION, next_item=self._next, after="pause")

    async def _end_for_operator(self, action: str) -> str:
        """Carry out ``abort`` / ``rtl`` / ``land`` (module docstring); returns the reason.
        Never raises a FlightError: a refused Return or Land falls back to Hold."""
        reason = OPERATOR_ENDINGS[action]
        s = self._v.state
        ending = {"abort": RunState.HELD, "rtl": RunState.RTL, "land": RunState.LAND}[action]
        if not s.connected:
            self._enter(RunState.LINK_LOST, reason=reason,
                        action="none: link lost, PX4 failsafes take over")
            return f"{reason}; link lost"
        if not s.in_air:
            self._enter(RunState.STOPPED, reason=reason, action="none: on the ground")
            return f"{reason} (on the ground)"
        done = {"abort": "hold, pump off", "rtl": "pump off, PX4 Return",
                "land": "pump off, PX4 Land"}[action]
        try:
            if action == "abort":
                await wait_for(self._hold_and_pump_off(), SHUTDOWN_TIMEOUT_S)
            else:
                await wait_for(self._leave_offboard_pump_off(), SHUTDOWN_TIMEOUT_S)
                if action == "rtl":
                    await self._v.return_to_launch()
                else:
                    await self._v.land(wait=False)
        except (FlightError, asyncio.TimeoutError) as err:
            log.error("run.operator_command_failed", command=action, error=str(err))
            ending, done = RunState.HELD, f"{action} failed ({err}); hold"
            reason = f"{reason}; {action} failed, holding"
            with contextlib.suppress(FlightError, asyncio.TimeoutError):
                await wait_for(self._hold_and_pump_off(), SHUTDOWN_TIMEOUT_S)
        self._enter(ending, reason=reason, action=done, next_item=self._next,
                    rows_completed=self._rows_done())
        return reason

    async def _leave_offboard_pump_off(self) -> None:
        if self._v.state.flight_mode is FlightMode.OFFBOARD:
            await self._v.stop_offboard()  # MAVSDK commands Hold and stops its resend
        await self._v.set_actuator(PUMP_ACTUATOR, PUMP_OFF)

    async def _note_progress(self, k: int, *, passed: bool = False) -> None:
        """Items before ``k`` are done (reached, or ``passed`` by a detour); save progress."""
        if k <= self._next:
            return
        event = "run.item_passed" if passed else "run.item_reached"
        for i in range(self._next, min(k, len(self._route.items))):
            item = self._route.items[i]
            log.info(event, item=i, kind=item.kind, row=item.row_index)
            if item.is_row_end:
                log.info("run.row_completed", row=item.row_index)
        self._next = k
        await self._save_progress()

    async def _save_progress(self) -> None:
        if self._state is RunState.LANDING:
            self._next = len(self._route.items)
        if self._progress_path is None:
            return
        progress = Progress(self._route.field_name, self._fingerprint, self._next,
                            len(self._route.items), tuple(self._rows_done()))
        await asyncio.to_thread(write_json_atomic, self._progress_path, asdict(progress))

    def _rows_done(self) -> list[int]:
        return rows_completed(self._route, self._next)

    def _current_row_leg(self, s: VehicleState) -> int | None:
        """The row being sprayed now: the leg from item k−1 to k lies on one row."""
        if s.flight_mode is not FlightMode.MISSION or s.mission is None or self._plan is None:
            return None
        k = self._plan.waypoint_index(s.mission.current)
        items = self._route.items
        if not 0 < k < len(items):
            return None
        row = items[k].row_index
        if row is None or items[k - 1].row_index != row or not items[k - 1].spray_on:
            return None
        return row

    def _row_ahead(self, s: VehicleState) -> _RowAhead | None:
        """The row being sprayed, where the vehicle is along it, and every obstacle not yet
        handled on it whose inflated disc touches the row's corridor ahead of the vehicle."""
        if not self._obstacles or self._frames is None:
            return None
        row_index = self._current_row_leg(s)
        here = self._frames.vehicle_route_ne(s)
        if row_index is None or here is None:
            return None
        row = self._route.rows[row_index]
        s_here, across_here = row.along_across(*here)
        speed = 0.0 if s.velocity_ned is None else s.velocity_ned.ground_speed_mps
        # The leg's commanded speed too: a vehicle still speeding up reaches it during the
        # latency and brakes from there (at 6 m/s, braking at the braking point of 3.9 m/s left
        # 0.24 m in the fitted simulator).
        items = self._route.items_on_row(row_index)
        margin_speed = max(speed, self._route.items[items.start].speed_mps)
        corridor = self._inflation + self._cfg.avoidance.grid_resolution_m
        ahead: list[tuple[int, float]] = []
        for i, ob in enumerate(self._obstacles):
            if (i, row_index) in self._handled:
                continue
            along, across = row.along_across(ob.x, ob.y)
            if abs(across) > ob.radius_m + corridor or along + ob.radius_m < s_here:
                continue
            ahead.append((i, along - ob.radius_m - s_here))
        return _RowAhead(row_index, s_here, across_here, speed,
                         self.warning_distance(margin_speed),
                         self.planning_horizon(margin_speed), ahead)

    def _obstacle_ahead(self, s: VehicleState) -> tuple[int, list[int], bool] | None:
        """``(row, obstacles, late)`` when obstacles on the row being sprayed are inside the
        planning horizon; ``late`` when one is already inside the braking point."""
        r = self._row_ahead(s)
        if r is None:
            self._quiet_seq = self._estimates_seq
            return None
        hits: list[int] = []
        late = False
        nearest = math.inf
        for i, ahead in r.obstacles:
            if ahead <= (r.horizon_m if self._from_motion else r.warning_m):
                if ahead > r.warning_m and ahead > self._retry_ahead_m:
                    continue  # a deferred plan: not yet DEFER_STEP_M closer
                hits.append(i)
                late = late or ahead <= r.warning_m or not self._from_motion
                nearest = min(nearest, ahead)
                log.info("run.obstacle_ahead", obstacle=i, row=r.row_index,
                         surface_ahead_m=round(ahead, 2), warning_m=round(r.warning_m, 2),
                         horizon_m=round(r.horizon_m, 2), speed_mps=round(r.speed_mps, 2))
        if not hits:
            self._quiet_seq = self._estimates_seq
            return None
        self._trigger_t = time.monotonic()
        self._trigger_pose_t = (s.position_t_s if self._quiet_seq == self._estimates_seq
                                else None)
        self._trigger = {"surface_ahead_m": round(nearest, 3), "warning_m": round(r.warning_m, 3),
                         "horizon_m": round(r.horizon_m, 3),
                         "speed_mps": round(r.speed_mps, 3)}
        return (r.row_index, hits, late)

    def _prepare(self, s: VehicleState) -> None:
        """Plan the next detour before it is due (module docstring, "Prepared detours")."""
        if not self._from_motion or self._frames is None:
            return
        r = self._row_ahead(s)
        if r is None or not r.obstacles:
            return
        nearest = min(ahead for _i, ahead in r.obstacles)
        # The next trigger: the horizon, or the retry point of a deferred plan — just after
        # a deferral, PREPARE_DEFER_M closer than that (the retries in between are dropped:
        # each would plan anew, and none would leave a prepared plan the time to finish).
        trigger_m = min(r.horizon_m, max(r.warning_m, self._retry_ahead_m))
        p = self._prepared
        if p is not None and not p.task.done():
            return  # one plan at a time; the newest obstacles go into the next one
        self._keep_ready(p)
        deferred = self._just_deferred
        if deferred:
            trigger_m = max(r.warning_m, trigger_m - PREPARE_DEFER_M)
        if nearest <= trigger_m or nearest > trigger_m + r.speed_mps * PREPARE_AHEAD_S:
            return
        obstacles = tuple(self._obstacles)
        row = self._route.rows[r.row_index]
        dn, de = row.direction
        # Where execute() will plan from: the vehicle at the trigger, ``lead_s`` of flight on,
        # and PREPARE_SLACK_S more (the trigger may come a monitor period late). Across the
        # row, the point execute() judges the start against (_check_prepared): the vehicle
        # ``lead_s`` on at its velocity now (a start made at its offset alone was 0.52 m
        # across from that point at the trigger, and the plan made then 50 ms of latency).
        trigger_lead_s = self._cfg.avoidance.latency_s * self._time_scale
        lead_s = trigger_lead_s + PREPARE_SLACK_S
        s_start = r.s_here + (nearest - trigger_m) + r.speed_mps * lead_s
        vn, ve = velocity_ne(s)
        across_m = r.across_m + (ve * dn - vn * de) * trigger_lead_s
        # The last one stands while its start is still ahead of where the vehicle will plan
        # from, by no more than PREPARE_MOVED_M (a start further on only lengthens the
        # straight run into the detour; _check_prepared judges it at the trigger).
        if (p is not None and p.row_index == r.row_index and p.obstacles == obstacles
                and p.s_start - PREPARE_MOVED_M <= s_start <= p.s_start + PREPARE_JITTER_M
                and abs(across_m - p.across_m) <= PREPARE_ACROSS_JITTER_M):
            return
        start = (row.start_ned[0] + s_start * dn - across_m * de,
                 row.start_ned[1] + s_start * de + across_m * dn)
        executor = self._executor()
        log.info("run.prepare", row=r.row_index, start_ne=(round(start[0], 2), round(start[1], 2)),
                 trigger_m=round(trigger_m, 2), obstacles=len(obstacles))
        task = asyncio.create_task(executor.prepare(start, r.row_index, obstacles),
                                   name="run:prepare")
        self._prepared = _Prepared(r.row_index, s_start, across_m, obstacles, task)
        if deferred:
            self._retry_ahead_m, self._just_deferred = trigger_m, False

    def _keep_ready(self, p: _Prepared | None) -> None:
        """A finished preparation with a detour becomes the one ready for the trigger (the
        newest finished one wins); a failed one is logged."""
        if p is None or not p.task.done() or p.task.cancelled():
            return
        err = p.task.exception()
        if err is not None:
            log.warning("run.prepare_failed", row=p.row_index, error=repr(err),
                        action="planning at the trigger")
        elif (detour := p.task.result()) is not None:
            self._ready = (p.row_index, detour)

    async def _take_prepared(self, row_index: int, *, wait: bool) -> Detour | None:
        """The prepared detour for ``row_index``: with ``wait`` (a detour from motion), a
        preparation for it still running is awaited up to :data:`PREPARED_WAIT_S` (its plan is
        already running in the planner, which a cancel does not stop: a plan made now would
        queue behind it); one still running then is cancelled; then the newest finished one,
        if any. Without ``wait`` (the vehicle brakes first) nothing delays the stop."""
        p, self._prepared = self._prepared, None
        if p is not None and not p.task.done():
            if wait and p.row_index == row_index:
                await asyncio.wait({p.task}, timeout=PREPARED_WAIT_S)
            if not p.task.done():
                p.task.cancel()
                await asyncio.wait({p.task})
        self._keep_ready(p)
        ready, self._ready = self._ready, None
        return ready[1] if ready is not None and ready[0] == row_index else None

    def _executor(self) -> AvoidanceExecutor:
        assert self._frames is not None
        return AvoidanceExecutor(self._v, self._route, self._cfg, self._frames,
                                 field_cfg=self._field, pump_actuator=PUMP_ACTUATOR,
                                 pump_off=PUMP_OFF, before_setpoint=self._before_setpoint,
                                 on_first_setpoint=self._on_first_setpoint,
                                 planner=self._planner)

    async def _avoid(self, row_index: int, hits: list[int], late: bool) -> str | None:
        """One manoeuvre; None when the mission resumed, else why the run ended (held)."""
        assert self._frames is not None

        def started(start: str) -> None:
            self._avoiding = tuple(hits)
            if self._on_avoid_start is not None:
                self._on_avoid_start(self._avoiding, start)
            self._enter(RunState.AVOIDING, row=row_index, obstacles=hits, start=start)

        prepared = await self._take_prepared(row_index, wait=not late)
        executor = self._executor()
        row = self._route.rows[row_index]
        items = self._route.items_on_row(row_index)
        cruise = self._route.items[items.start].speed_mps
        resumed_at: list[int] = []

        async def rejoin(at_ne: tuple[float, float]) -> None:
            k = next_item_on_row(self._route, row_index, *at_ne,
                                 min_ahead_m=2 * self._cfg.avoidance.acceptance_radius_m)
            if k is None:
                k = items.stop
            k = min(k, len(self._route.items) - 1)
            await self._note_progress(k, passed=True)
            await self._resume_mission_at(k, from_restart=False)
            resumed_at.append(k)

        record = await executor.execute(
            row_index, self._obstacles, cruise_mps=cruise, rejoin=rejoin, from_motion=not late,
            brake_if_no_path=False, on_start=started, prepared=prepared,
            lead_s=self._cfg.avoidance.latency_s * self._time_scale, time_scale=self._time_scale,
            clear_past_rejoin_m=self.planning_horizon(cruise),
            brake_past_rejoin_m=self.warning_distance(cruise))
        self._avoiding = ()
        record.trigger = self._trigger
        if record.outcome == "deferred":
            # No path from here yet (e.g. the rejoin point beyond the grid): fly on and plan
            # again DEFER_STEP_M closer; inside the braking point the vehicle brakes first.
            self._retry_ahead_m = self._trigger["surface_ahead_m"] - DEFER_STEP_M
            self._just_deferred = True
            log.info("run.avoid_deferred", row=row_index, obstacles=hits, reason=record.reason,
                     retry_at_m=round(self._retry_ahead_m, 2))
            return None
        self._retry_ahead_m, self._just_deferred = math.inf, False
        self.metrics.detours.append(record)
        if record.outcome != "flown":
            reason = f"avoidance {record.outcome}: {record.reason}"
            self._enter(RunState.HELD, reason=reason, action="holding; operator takes over")
            return reason
        rejoin_ne = record.rejoin_ne
        assert rejoin_ne is not None
        assert resumed_at
        rejoin_along, _ = row.along_across(*rejoin_ne)
        for i, ob in enumerate(self._obstacles):
            if row.along_across(ob.x, ob.y)[0] < rejoin_along:
                self._handled.add((i, row_index))
        self._enter(RunState.MISSION, next_item=resumed_at[0], start=record.start,
                    detour_length_m=round(record.flown_length_m, 2))
        return None

    async def _beating_setpoint(self, index: int, target: PositionNed) -> None:
        """Each detour setpoint beats the heartbeat (module docstring, "Heartbeat")."""
        self._beat()
        if self._setpoint_hook is not None:
            await self._setpoint_hook(index, target)

    async def _beating(self, call: Coroutine[Any, Any, T]) -> T:
        """Await ``call`` (a PX4 wait with its own timeout), beating every monitor period."""
        task = asyncio.ensure_future(call)
        try:
            while not task.done():
                self._beat()
                await asyncio.wait({task}, timeout=MONITOR_PERIOD_S)
        finally:
            if not task.done():
                task.cancel()
                await asyncio.wait({task})
        return task.result()

    async def _sample(self) -> None:
        """Closest approach to each obstacle and the offset from the row, from telemetry."""
        while True:
            s = self._v.state
            frames = self._frames
            ne = None if frames is None else frames.vehicle_route_ne(s)
            if ne is not None and s.in_air:
                for track in self.metrics.obstacles:
                    track.update(ne)
                row_index = self._current_row_leg(s)
                if row_index is not None and self._state is RunState.MISSION:
                    row = self._route.rows[row_index]
                    dn, de = row.direction
                    off = abs(-(ne[0] - row.start_ned[0]) * de + (ne[1] - row.start_ned[1]) * dn)
                    self.metrics.max_row_offset_m = max(self.metrics.max_row_offset_m, off)
            await asyncio.sleep(MONITOR_PERIOD_S)

    async def _safe_stop(self, reason: str) -> None:
        """Pump off and Hold if airborne and connected; logs what was done. Never raises."""
        s = self._v.state
        if self._state in (RunState.DONE, RunState.LINK_LOST):
            return
        if not s.connected:
            action = "none: link lost, PX4 failsafes take over"
        elif not s.in_air:
            action = "none: on the ground"
        else:
            action = "hold"
            try:
                await wait_for(self._hold_and_pump_off(), SHUTDOWN_TIMEOUT_S)
            except (FlightError, asyncio.TimeoutError) as err:
                action = f"hold failed ({err}); PX4 failsafes are the backstop"
        new = RunState.STOPPED if reason == "cancelled" else RunState.HELD
        self._enter(new, reason=reason)
        log.warning("run.shutdown", reason=reason, action=action,
                    mode=self._v.state.flight_mode.value)

    async def _hold_and_pump_off(self) -> None:
        if self._v.state.flight_mode is FlightMode.OFFBOARD:
            await self._v.stop_offboard()  # MAVSDK commands Hold and stops its resend
        else:
            await self._v.hold()
        await self._v.set_actuator(PUMP_ACTUATOR, PUMP_OFF)
