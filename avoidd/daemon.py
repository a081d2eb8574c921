"""``avoidd serve``: the long-running daemon, the :class:`~avoidd.control.api.Controller` of the
control socket (issue 10).

::

    configs = load_config_dir("/etc/avoidd")          # ConfigDirError: exit 2, file + key
    async with Daemon(configs, notify=notifier) as daemon:
        ...                                          # the control socket calls daemon.start(...)
        await stop_requested.wait()

Start order (each step a log event, and ``status()["problems"]`` says what it waits for):
``daemon.configs_valid`` → ``planning.worker_started`` (the detours' planning process,
:mod:`avoidd.flight.planning_worker`; a failure is logged and detours are planned in threads)
→ ``daemon.sensors_opened`` (:class:`~avoidd.service.Sensing`) →
``daemon.vehicle_connected`` (MAVSDK, global position and home) → ``daemon.sensors_delivering``
→ ``daemon.ready``. The configs are checked before the daemon exists (:mod:`avoidd.cli.serve`);
invalid ones are exit 2, the only start failure that ends the process.

Choices
-------
* **A missing device is waited for, not fatal.** A sensor that cannot be opened, a vehicle
  that does not answer or sensors that deliver nothing keep the daemon in ``starting``, retrying
  every ``[service] retry_s``, with the reason in the status ("waiting for the vehicle at URL:
  ..."): on a drone the flight controller often boots after the Jetson, and a systemd restart
  loop would only hide the reason. systemd's restarts are for crashes (and the watchdog).
* **Lost later is degraded, not gone.** The link (MAVSDK ``is_connected``) and the sensors
  (:class:`~avoidd.service.SensorJudge`, the run's own rule for "lost") are watched every
  :data:`MONITOR_PERIOD_S`; a loss makes the daemon ``degraded`` with the problem listed, logged
  (``daemon.link_lost`` / ``daemon.sensor_lost`` and their ``_back``), and refuses ``start``;
  a run in progress reacts as it does on its own (blind hold, link lost). MAVSDK reconnects by
  itself, and the radar reader and the camera reopen by themselves.
* **One run at a time**, a :class:`~avoidd.flight.spray_run.SprayRun` and its
  :class:`~avoidd.service.Perception` (:func:`avoidd.service.new_run`) under the daemon's
  :class:`~avoidd._aio.TaskOwner`. Its progress file is ``state_dir/progress/<stem>.json`` and
  its metrics ``state_dir/progress/<stem>.metrics.json``, ``<stem>`` the field file's name
  without ``.toml`` (also the name the operator uses; the field's ``name`` works too when
  unique).
* **Resumes only when told** (``start`` ``mode``): ``"auto"`` flies afresh when there is no
  progress or the last run of the field completed, and *refuses* when a run was interrupted
  ("start with --resume to continue at row 3 of 5, or --fresh") — after a restart nobody may
  have looked at why it stopped; ``"resume"`` needs interrupted progress of the same route;
  ``"fresh"`` discards it. ``start`` replies once the run has passed its preflight (or with
  the preflight's refusal).
* **Operator commands without a run**: ``abort`` holds an airborne vehicle (a run that ended
  held leaves it hovering), ``rtl`` and ``land`` command PX4 directly; on the ground ``abort``
  has nothing to do and says so, ``rtl``/``land`` are refused. ``start`` is refused while PX4
  flies a Return or a Land.
* **Events** are taken from the log (:func:`avoidd.log.add_sink`): SprayRun, the avoidance,
  the perception and the daemon log every state change already, and publishing from there
  keeps one source. :data:`FORWARDED_EVENTS` lists them (module constant below); each reaches
  the :class:`~avoidd.control.api.EventBus` under its log name with its fields. A ``status``
  snapshot follows every change, at most :data:`~avoidd.control.api.STATUS_RATE_HZ` a second
  (speed and altitude change all the time in flight: effectively that rate).
* **Status numbers.** ``row`` is the row whose spray leg leads to the next item (None in
  turns and transits); ``sprayed_m2`` is the completed rows' length × swath plus, on a row,
  the vehicle's distance along it × swath (a detour's gap counts as sprayed: an estimate, not a
  measurement); ``area_m2`` the route's rows × swath.
* **``check``'s expected time** (:func:`expected_time_s`): each leg at the speed of the item it
  leaves, plus ``v / a`` for each stop point (row starts and ends; accelerating to and braking
  from v at the airframe's ``max_accel_mps2`` loses that much against flying through), plus the
  climb and descent at PX4's default take-off and landing speeds and the land detector.
* **Shutdown** (:meth:`Daemon.aclose`, SIGTERM/SIGINT): a run in progress is cancelled (it
  holds if airborne, as ``avoidd run`` does); without one an airborne vehicle is put in Hold;
  then every task is cancelled and awaited, the vehicle link and the sensors closed.
* **SIGHUP** (:meth:`Daemon.reload`) re-reads the field files, all or nothing (a broken file
  keeps the old set, logged with its file and key), and logs what was added, removed and
  changed; refused while a run is in progress (logged as ``daemon.reload_refused``).
* **systemd** (``notify``, :mod:`avoidd.sdnotify`): ``READY=1`` once the start order has gone
  through; ``STATUS=`` whenever :meth:`Daemon.status_line` changes (it is checked every monitor
  tick: the phase, what it waits for or what is wrong, the run's state and row, e.g. ``ready;
  run north: mission row 2/4``); ``RELOADING=1`` then ``READY=1`` around a SIGHUP reload that
  is carried out (not one refused, nor one before ready); ``STOPPING=1`` first thing in
  :meth:`Daemon.aclose`.
* **Heartbeats for the watchdog** (``watchdog``, a :class:`~avoidd.watchdog.WatchdogPinger`
  started before the daemon): ``monitor`` (every monitor tick, only while no task of the
  daemon has failed; stale after :data:`ALIVE_WITHIN_S`), ``fusion`` (every turn of the fusion
  loop, registered once the sensors are open; its waits for frames are bounded, so a camera
  that delivers nothing keeps it beating: that is degraded, not wedged; stale after
  :func:`fusion_max_age_s`) and ``flight`` (the run's, :class:`~avoidd.flight.spray_run.
  SprayRun`'s "Heartbeat", registered from ``start`` until the run ends; stale after
  :data:`FLIGHT_MAX_AGE_S`). A vehicle that is missing does not stop the pings: waiting for
  it is the daemon working (systemd's ``TimeoutStartSec=infinity``, ``systemd/README.md``).
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import enum
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import structlog

from avoidd import log as avoidd_log
from avoidd._aio import TaskOwner, wait_for
from avoidd.config import ConfigDir, FieldConfig, VehicleConfig, check_field_against_vehicle
from avoidd.config.loader import FIELDS_DIR, load_fields
from avoidd.control.api import (
    STATUS_RATE_HZ,
    CommandError,
    Controller,
    DetourStatus,
    ErrorCode,
    EventBus,
    InterruptedRun,
    LinkStatus,
    ObstacleStatus,
    RunStatus,
    SensorStatus,
    StartMode,
    Status,
    Subscription,
)
from avoidd.errors import (
    AvoiddError,
    CameraError,
    ConfigDirError,
    CoverageError,
    FlightError,
    SensorError,
)
from avoidd.flight.planning_worker import PlanningWorker
from avoidd.flight.spray_run import (
    MAX_TAKEOFF_OFFSET_M,
    MIN_BATTERY_PERCENT,
    PUMP_ACTUATOR,
    PUMP_OFF,
    SHUTDOWN_TIMEOUT_S,
    Progress,
    RunError,
    RunResult,
    RunState,
    SprayRun,
    load_progress,
    plan_spray_route,
    route_fingerprint,
    rows_completed,
)
from avoidd.flight.state import FlightMode, VehicleState
from avoidd.flight.vehicle import Vehicle
from avoidd.planning.coverage import Route
from avoidd.service import (
    DELIVERING_TIMEOUT_S,
    Health,
    Perception,
    Sensing,
    SensorJudge,
    SensorsSilentError,
    new_run,
)
from avoidd.watchdog import Heartbeat, WatchdogPinger

log = structlog.get_logger()

#: The monitor's period (link, sensors, status snapshots, heartbeat), wall seconds.
MONITOR_PERIOD_S = 0.1
#: ``start`` waits this long for the run to pass its preflight, wall seconds.
START_TIMEOUT_S = 30.0
#: ``abort``/``rtl``/``land`` wait this long for the run to carry the command out.
COMMAND_TIMEOUT_S = 10.0
#: The monitor's heartbeat is stale after this long without a tick, wall seconds.
ALIVE_WITHIN_S = 2.0
#: The run's heartbeat is stale after this long, wall seconds: longer than its longest step
#: between beats (a MAVSDK call, a brake-first stop; SprayRun's "Heartbeat").
FLIGHT_MAX_AGE_S = 10.0
#: PX4's take-off climb (MPC_TKO_SPEED with its ramp) and land descent (MPC_LAND_SPEED), m/s,
#: and the land detector's delay, s: for :func:`expected_time_s`.
TAKEOFF_CLIMB_MPS = 0.7
LAND_DESCENT_MPS = 0.7
LAND_DETECT_S = 5.0

#: Log events published on the bus (module docstring), by name or by prefix (ending in ".").
#: Run state changes: ``run.state`` (``avoiding`` = detour started; ``paused``, ``blind``,
#: the endings); items and rows: ``run.item_reached``, ``run.item_passed``,
#: ``run.row_completed``; obstacles: ``run.obstacle_reported``, ``run.obstacle_updated``,
#: ``perception.confirmed``; detours: ``avoid.*`` (``avoid.planned``, ``avoid.offboard_started``,
#: ``avoid.rejoined`` = detour finished, ``avoid.no_path``, ``avoid.watchdog``…); sensors:
#: ``sensing.radar_lost``/``_back``, ``sensing.camera_lost``/``_back`` (the run's view) and
#: ``daemon.sensor_lost``/``_back`` (the daemon's); link: ``run.link_lost``,
#: ``daemon.link_lost``/``_back``; the daemon: ``daemon.*`` (``daemon.ready``,
#: ``daemon.degraded``, ``daemon.run_started``, ``daemon.run_ended``…).
FORWARDED_EVENTS = frozenset({
    "run.state", "run.item_reached", "run.item_passed", "run.row_completed",
    "run.obstacle_reported", "run.obstacle_updated", "run.link_lost", "run.shutdown",
    "run.sensors", "run.blind_resume", "run.mission_resumed", "run.pause_requested",
    "run.resume_requested", "run.operator_command", "run.operator_resume",
    "run.progress_resumed", "run.progress_discarded", "perception.confirmed",
    "sensing.radar_lost", "sensing.radar_back", "sensing.camera_lost", "sensing.camera_back",
})
FORWARDED_PREFIXES = ("daemon.", "avoid.")
#: Log fields not forwarded (the renderer's own).
_DROPPED_FIELDS = frozenset({"timestamp", "level", "log_level", "logger"})


class Notify(Protocol):
    """What the daemon tells systemd (:mod:`avoidd.sdnotify`'s ``Notifier`` fits; the
    watchdog's pings are the :class:`~avoidd.watchdog.WatchdogPinger`'s)."""

    def ready(self) -> object: ...
    def status(self, text: str) -> object: ...
    def reloading(self) -> object: ...
    def stopping(self) -> object: ...


class NullNotify:
    """No systemd: every notification is dropped."""

    def ready(self) -> None:
        pass

    def status(self, text: str) -> None:
        pass

    def reloading(self) -> None:
        pass

    def stopping(self) -> None:
        pass


def fusion_max_age_s(config: VehicleConfig) -> float:
    """The fusion loop's heartbeat is stale after this long: it beats at least every
    ``sensing.camera_timeout_s`` (a frame or the wait for one timing out)."""
    return max(ALIVE_WITHIN_S, 4.0 * config.sensing.camera_timeout_s)


class Phase(enum.Enum):
    STARTING = "starting"
    READY = "ready"
    DEGRADED = "degraded"
    STOPPING = "stopping"


@dataclass
class FieldEntry:
    """One field file: the config, its route (None with ``route_error`` when the field cannot
    be covered), and its progress as last read (``progress_error`` if unreadable)."""

    stem: str
    path: Path
    config: FieldConfig
    route: Route | None
    route_error: str = ""
    progress: Progress | None = None
    progress_error: str = ""


@dataclass
class ActiveRun:
    """The run in progress, or the last one (until the next ``start``)."""

    entry: FieldEntry
    route: Route
    run: SprayRun
    perception: Perception
    mode: str
    task: asyncio.Task[None] | None = None
    result: RunResult | None = None
    error: str = ""
    detour_start: str | None = None

    @property
    def in_progress(self) -> bool:
        return self.task is not None and not self.task.done()


@dataclass
class _Watch:
    """The monitor's memory between ticks."""

    link: bool | None = None
    radar_ok: bool = True
    camera_ok: bool = True
    phase: Phase | None = None
    problems: list[str] = field(default_factory=list)
    last_status: Status | None = None
    last_publish: float = -math.inf
    dirty: bool = True


# ---------------------------------------------------------------------------------------------
# Pure helpers
# ---------------------------------------------------------------------------------------------


def expected_time_s(route: Route, config: VehicleConfig) -> float:
    """The route's flight time, seconds (module docstring, "check's expected time")."""
    accel = config.airframe.max_accel_mps2
    total = 0.0
    points = route.waypoints
    for i in range(len(route.items) - 1):
        item = route.items[i]
        a, b = points[i], points[i + 1]
        total += math.hypot(b.north - a.north, b.east - a.east) / item.speed_mps
        if not item.is_fly_through:
            total += item.speed_mps / accel
    alt = route.items[0].rel_alt_m if route.items else 0.0
    return total + alt / TAKEOFF_CLIMB_MPS + alt / LAND_DESCENT_MPS + LAND_DETECT_S


def current_row(route: Route, next_item: int) -> int | None:
    """The row whose spray leg leads to ``next_item``, None in turns and transits."""
    items = route.items
    if not 0 < next_item < len(items):
        return None
    row = items[next_item].row_index
    if row is None or items[next_item - 1].row_index != row or not items[next_item - 1].spray_on:
        return None
    return row


def sprayed_area_m2(route: Route, next_item: int, here_ne: tuple[float, float] | None) -> float:
    """Completed rows × swath, plus the current row up to ``here_ne`` (module docstring)."""
    done = rows_completed(route, next_item)
    length = sum(route.rows[r].length_m for r in done)
    row_index = current_row(route, next_item)
    if row_index is not None and here_ne is not None:
        row = route.rows[row_index]
        dn, de = row.direction
        along = (here_ne[0] - row.start_ned[0]) * dn + (here_ne[1] - row.start_ned[1]) * de
        length += min(max(along, 0.0), row.length_m)
    return length * route.swath_width_m


def interrupted_summary(stem: str, progress: Progress, route: Route | None) -> InterruptedRun:
    """``"field X: interrupted at row 3 of 5"`` (rows 1-based for the operator)."""
    rows_total = len(route.rows) if route is not None else len(progress.rows_completed) + 1
    done = set(progress.rows_completed)
    row = next((r for r in range(rows_total) if r not in done), rows_total - 1)
    summary = f"field {stem}: interrupted at row {row + 1} of {rows_total}"
    if route is None or progress.fingerprint != route_fingerprint(route):
        summary += " (the field file has changed since: only --fresh can start it)"
    return InterruptedRun(field=stem, next_item=progress.next_item,
                          items_total=progress.items_total,
                          rows_completed=list(progress.rows_completed), rows_total=rows_total,
                          summary=summary)


def _jsonable(value: Any) -> Any:
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, enum.Enum):
        return _jsonable(value.value)
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [_jsonable(v) for v in value]
    return str(value)


def _forwarded(name: str) -> bool:
    return name in FORWARDED_EVENTS or name.startswith(FORWARDED_PREFIXES)


# ---------------------------------------------------------------------------------------------
# The daemon
# ---------------------------------------------------------------------------------------------


class Daemon:
    """``avoidd serve`` (module docstring). Implements :class:`avoidd.control.api.Controller`.

    ``notify`` gets READY / STATUS / RELOADING / STOPPING (default: none); ``watchdog`` gets
    the heartbeats (module docstring; default: none); ``bus`` is where events go (default: a
    new :class:`EventBus`, also :attr:`bus`).
    """

    def __init__(self, configs: ConfigDir, *, notify: Notify | None = None,
                 watchdog: WatchdogPinger | None = None,
                 bus: EventBus | None = None) -> None:
        self.configs = configs
        self.vehicle_cfg = configs.vehicle
        self.url = configs.service.service.connect
        self.time_scale = configs.service.time_scale
        self.bus = bus if bus is not None else EventBus()
        self.notify: Notify = notify if notify is not None else NullNotify()
        self._pinger = watchdog
        self._beats: list[Heartbeat] = []
        self._sent_status: str | None = None
        self._tasks = TaskOwner("daemon", on_failure=self._task_failed)
        self._fields: dict[str, FieldEntry] = {}
        self._sensing: Sensing | None = None
        self._vehicle: Vehicle | None = None
        self._planner = PlanningWorker()   # the detours' own process (started in bring-up)
        self._up = False                   # the start order went through
        self._up_event = asyncio.Event()
        self._stopping = False
        self._closed = False
        self._waiting_for = "configs"
        self._active: ActiveRun | None = None
        self._launching = False
        self._judge = SensorJudge(self.vehicle_cfg.sensing,
                                  radar_only_width_m=self.vehicle_cfg.tracker.radar_only_width_m,
                                  time_scale=self.time_scale)
        self._watch = _Watch()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        self.progress_dir = configs.state_dir / "progress"
        self._set_fields(configs.fields)

    # -- lifecycle ------------------------------------------------------------------------------

    async def __aenter__(self) -> Daemon:
        await self.open()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.aclose()

    async def open(self) -> None:
        """Begin the start order in the background; returns at once (``status`` says where it
        is). :class:`AvoiddError` if the state directory cannot be made."""
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        avoidd_log.install_forwarder()
        avoidd_log.add_sink(self._on_log)
        try:
            await asyncio.to_thread(self.progress_dir.mkdir, parents=True, exist_ok=True)
        except OSError as err:
            avoidd_log.remove_sink(self._on_log)
            msg = f"state directory {self.configs.state_dir}: {err.strerror or err}"
            raise AvoiddError(msg) from err
        await self._refresh_progress()
        log.info("daemon.configs_valid", config_dir=str(self.configs.path),
                 fields=sorted(self._fields), state_dir=str(self.configs.state_dir),
                 connect=self.url, time_scale=self.time_scale)
        monitor = self._heartbeat("monitor", ALIVE_WITHIN_S)
        self._tasks.spawn(self._bring_up(), "bring-up")
        self._tasks.spawn(self._monitor(monitor), "monitor")

    async def aclose(self) -> None:
        """Shut down (module docstring, "Shutdown"). Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stopping = True
        self.notify.stopping()
        self._send_status()
        log.info("daemon.stopping", run_in_progress=self._run_in_progress())
        try:
            active = self._active
            if active is not None and active.task is not None and not active.task.done():
                active.task.cancel()   # the run holds if airborne (run.shutdown)
                await asyncio.wait({active.task})
            else:
                await self._hold_if_airborne("shutdown")
        finally:
            try:
                await self._tasks.aclose()
            finally:
                if self._vehicle is not None:
                    await self._vehicle.aclose()
                if self._sensing is not None:
                    await self._sensing.aclose()
                await self._planner.aclose()
                for beat in self._beats:
                    if self._pinger is not None:
                        self._pinger.unregister(beat)
                log.info("daemon.stopped")
                avoidd_log.remove_sink(self._on_log)

    async def _hold_if_airborne(self, why: str) -> None:
        v = self._vehicle
        s = v.state if v is not None else None
        if v is None or s is None or not s.connected or not s.in_air:
            return
        try:
            await wait_for(self._hold(v), SHUTDOWN_TIMEOUT_S)
            log.warning("daemon.hold", reason=why, mode=v.state.flight_mode.value)
        except (FlightError, asyncio.TimeoutError) as err:
            log.error("daemon.hold_failed", reason=why, error=str(err))

    @staticmethod
    async def _hold(v: Vehicle) -> None:
        if v.state.flight_mode is FlightMode.OFFBOARD:
            await v.stop_offboard()
        else:
            await v.hold()
        await v.set_actuator(PUMP_ACTUATOR, PUMP_OFF)

    def _task_failed(self, exc: BaseException) -> None:
        self._watch.dirty = True

    async def _bring_up(self) -> None:
        """The start order (module docstring), each missing device retried."""
        retry = self.configs.service.service.retry_s
        await self._planner.start()  # a failure is logged; detours are then planned in threads
        while self._sensing is None:
            fusion = Heartbeat("fusion", fusion_max_age_s(self.vehicle_cfg))
            sensing = Sensing(self.vehicle_cfg, heartbeat=fusion.beat)
            try:
                await sensing.open()
            except (SensorError, CameraError) as err:
                self._waiting(f"waiting for the sensors: {err}")
                await asyncio.sleep(retry)
                continue
            self._register(fusion)
            self._sensing = sensing
        log.info("daemon.sensors_opened", radar=self.vehicle_cfg.radar.port,
                 camera=self.vehicle_cfg.camera.source)
        while self._vehicle is None:
            self._waiting(f"waiting for the vehicle at {self.url}")
            vehicle = Vehicle.connect(self.url,
                                      timeout=self.configs.service.service.connect_timeout_s)
            try:
                await vehicle.open()        # closes itself when it fails
            except FlightError as err:
                self._waiting(f"waiting for the vehicle at {self.url}: {err}")
                await asyncio.sleep(retry)
                continue
            self._vehicle = vehicle
        log.info("daemon.vehicle_connected", url=self.url,
                 mode=self._vehicle.state.flight_mode.value,
                 in_air=self._vehicle.state.in_air)
        while True:
            self._waiting("waiting for the sensors to deliver")
            try:
                await self._sensing.wait_delivering(DELIVERING_TIMEOUT_S)
                break
            except SensorsSilentError as err:
                self._waiting(str(err))
        log.info("daemon.sensors_delivering")
        self._up = True
        self._up_event.set()
        self._waiting_for = ""
        self._watch.dirty = True
        log.info("daemon.ready", fields=sorted(self._fields),
                 interrupted=[i["summary"] for i in self._interrupted()])
        self._tick(time.monotonic())    # the status says ready (STATUS= too) before READY=1
        self.notify.ready()

    async def wait_up(self) -> None:
        """Until the start order has gone through (ready, or degraded since)."""
        await self._up_event.wait()

    def _waiting(self, what: str) -> None:
        if what != self._waiting_for:
            self._waiting_for = what
            log.warning("daemon.waiting", reason=what)
            self._watch.dirty = True

    # -- the monitor ----------------------------------------------------------------------------

    def _heartbeat(self, name: str, max_age_s: float) -> Heartbeat:
        return self._register(Heartbeat(name, max_age_s))

    def _register(self, beat: Heartbeat) -> Heartbeat:
        self._beats.append(beat)
        if self._pinger is not None:
            self._pinger.register(beat)
        return beat

    def _unregister(self, beat: Heartbeat) -> None:
        if beat in self._beats:
            self._beats.remove(beat)
        if self._pinger is not None:
            self._pinger.unregister(beat)

    async def _monitor(self, beat: Heartbeat) -> None:
        while True:
            now = time.monotonic()
            self._tick(now)
            if self._tasks.failure is None:
                beat.beat()
            await asyncio.sleep(MONITOR_PERIOD_S)

    def status_line(self) -> str:
        """The one line systemd shows (``STATUS=``): the phase and why, and the run."""
        phase = self.phase()
        if phase is Phase.STARTING:
            return f"starting: {self._waiting_for}"
        text: str = str(phase.value)
        if phase is Phase.DEGRADED:
            text += ": " + "; ".join(self._watch.problems)
        a = self._active
        if a is not None and a.in_progress:
            k = a.run.next_item
            row = current_row(a.route, k)
            total = len(a.route.rows)
            where = (f" row {row + 1}/{total}" if row is not None
                     else f", {len(rows_completed(a.route, k))}/{total} rows done")
            text += f"; run {a.entry.stem}: {a.run.state.value}{where}"
        return text

    def _send_status(self) -> None:
        line = self.status_line()
        if line != self._sent_status:
            self._sent_status = line
            self.notify.status(line)

    def _tick(self, now: float) -> None:
        w = self._watch
        problems: list[str] = []
        if self._up:
            v = self._vehicle
            assert v is not None
            connected = v.state.connected
            if w.link is not None and connected != w.link:
                if connected:
                    log.info("daemon.link_back", url=self.url)
                else:
                    log.warning("daemon.link_lost", url=self.url)
            w.link = connected
            if not connected:
                problems.append(f"no link to the vehicle at {self.url}")
            self._judge_sensors(now)
            if not w.radar_ok:
                problems.append(f"radar {self._health().radar} "
                                f"({self.vehicle_cfg.radar.port})")
            if not w.camera_ok:
                problems.append(f"camera silent ({self.vehicle_cfg.camera.source})")
            phase = Phase.DEGRADED if problems else Phase.READY
        else:
            problems.append(self._waiting_for)
            phase = Phase.STARTING
        if self._stopping:
            phase = Phase.STOPPING
        if phase is not w.phase or problems != w.problems:
            if phase is Phase.DEGRADED:
                log.warning("daemon.degraded", problems=problems)
            elif phase is Phase.READY and w.phase is Phase.DEGRADED:
                log.info("daemon.recovered")
            w.phase, w.problems = phase, problems
            w.dirty = True
        self._send_status()
        self._publish_status(now)

    def _judge_sensors(self, now: float) -> None:
        verdict = self._judge.judge(self._health(), now)
        for event, fields in verdict.events:
            sensor, change = event.removeprefix("sensing.").split("_")
            ok = change == "back"
            if sensor == "radar":
                self._watch.radar_ok = ok
            else:
                self._watch.camera_ok = ok
            if ok:
                log.info("daemon.sensor_back", sensor=sensor)
            else:
                log.warning("daemon.sensor_lost", sensor=sensor, **fields)

    def _health(self) -> Health:
        return self._sensing.health() if self._sensing is not None else Health("lost", "silent")

    def _publish_status(self, now: float) -> None:
        w = self._watch
        if self.bus.subscribers == 0:
            return
        if now - w.last_publish < 1.0 / STATUS_RATE_HZ:
            return
        status = self.status_now()
        if status == w.last_status and not w.dirty:
            return
        w.last_status, w.last_publish, w.dirty = status, now, False
        # Its own copy: the bus holds it until every subscriber's connection has written it.
        self.bus.status(copy.deepcopy(status))

    # -- events ---------------------------------------------------------------------------------

    def _on_log(self, name: str, fields: dict[str, Any]) -> None:
        """The log sink (module docstring, "Events"); any thread."""
        if not _forwarded(name):
            return
        line = {k: _jsonable(v) for k, v in fields.items() if k not in _DROPPED_FIELDS}
        loop = self._loop
        if loop is None or threading.get_ident() == self._loop_thread:
            self._publish_event(name, line)
        else:
            with contextlib.suppress(RuntimeError):  # the loop is closing
                loop.call_soon_threadsafe(self._publish_event, name, line)

    def _publish_event(self, name: str, line: dict[str, Any]) -> None:
        line.pop("name", None)
        line.pop("type", None)
        line.pop("t", None)
        self.bus.event(name, **line)
        self._watch.dirty = True
        if name == "run.state":
            self._send_status()

    def subscribe(self) -> Subscription:
        """A new subscriber of :attr:`bus` (the server replies with :meth:`status` first; the
        next snapshot follows within 1 / STATUS_RATE_HZ)."""
        self._watch.dirty = True
        return self.bus.subscribe()

    # -- fields and progress --------------------------------------------------------------------

    def _set_fields(self, fields: dict[str, tuple[Path, FieldConfig]]) -> None:
        entries: dict[str, FieldEntry] = {}
        for stem, (path, cfg) in fields.items():
            old = self._fields.get(stem)
            route: Route | None = None
            error = ""
            try:
                route = plan_spray_route(cfg, self.vehicle_cfg)
            except CoverageError as err:
                error = str(err)
            entry = FieldEntry(stem, path, cfg, route, error)
            if old is not None:
                entry.progress, entry.progress_error = old.progress, old.progress_error
            entries[stem] = entry
        self._fields = entries

    def progress_path(self, stem: str) -> Path:
        return self.progress_dir / f"{stem}.json"

    def metrics_path(self, stem: str) -> Path:
        return self.progress_dir / f"{stem}.metrics.json"

    async def _refresh_progress(self, only: str | None = None) -> None:
        """Re-read the progress files (off the event loop)."""
        for stem, entry in self._fields.items():
            if only is not None and stem != only:
                continue
            try:
                entry.progress = await asyncio.to_thread(load_progress, self.progress_path(stem))
                entry.progress_error = ""
            except RunError as err:
                entry.progress, entry.progress_error = None, str(err)
        self._watch.dirty = True

    def _lookup(self, name: str) -> FieldEntry:
        entry = self._fields.get(name)
        if entry is not None:
            return entry
        named = [e for e in self._fields.values() if e.config.name == name]
        if len(named) == 1:
            return named[0]
        known = ", ".join(sorted(self._fields)) or "none"
        detail = " (several fields have that name; use the file name)" if named else ""
        raise CommandError(ErrorCode.NOT_FOUND, f"no field {name!r}{detail}; fields: {known}")

    def _interrupted(self) -> list[InterruptedRun]:
        out: list[InterruptedRun] = []
        active = self._active
        for stem, entry in sorted(self._fields.items()):
            if active is not None and active.in_progress and active.entry.stem == stem:
                continue
            p = entry.progress
            if p is not None and p.next_item < p.items_total:
                out.append(interrupted_summary(stem, p, entry.route))
        return out

    def _progress_of(self, entry: FieldEntry) -> Any:
        a = self._active
        if a is not None and a.in_progress and a.entry.stem == entry.stem:
            return "running"
        if entry.progress_error:
            return {"error": entry.progress_error}
        p = entry.progress
        if p is None:
            return None
        if p.next_item >= p.items_total:
            return "done"
        return interrupted_summary(entry.stem, p, entry.route)

    async def reload(self) -> bool:
        """SIGHUP (module docstring); True if the field files were re-read."""
        if self._run_in_progress():
            a = self._active
            assert a is not None
            log.warning("daemon.reload_refused", reason=f"a run is in progress (field "
                        f"{a.entry.stem}, {a.run.state.value}); the field files are re-read "
                        "only between runs")
            return False
        up = self._up
        if up:
            self.notify.reloading()
        try:
            return await self._reload_fields()
        finally:
            if up:
                self.notify.ready()

    async def _reload_fields(self) -> bool:
        folder = self.configs.path / FIELDS_DIR
        try:
            fields = await asyncio.to_thread(load_fields, folder)
        except ConfigDirError as err:
            log.error("daemon.reload_failed", problems=[
                f"{e.path}: {p}" for e in err.errors for p in e.problems],
                action="kept the field files read before")
            return False
        before = {stem: e.config for stem, e in self._fields.items()}
        self._set_fields(fields)
        added = sorted(set(fields) - set(before))
        removed = sorted(set(before) - set(fields))
        changed = sorted(s for s in set(fields) & set(before) if fields[s][1] != before[s])
        await self._refresh_progress()
        log.info("daemon.fields_reloaded", fields=sorted(fields), added=added, removed=removed,
                 changed=changed)
        return True

    # -- Controller: queries --------------------------------------------------------------------

    async def status(self) -> Status:
        """A fresh :meth:`status_now`: nothing in it is shared with the daemon's state."""
        return copy.deepcopy(self.status_now())

    def phase(self) -> Phase:
        if self._stopping:
            return Phase.STOPPING
        return self._watch.phase or Phase.STARTING

    def status_now(self) -> Status:
        """The :class:`~avoidd.control.api.Status` now (no I/O)."""
        s = self._vehicle.state if self._vehicle is not None else VehicleState()
        link = LinkStatus(connected=self._vehicle is not None and s.connected,
                          armed=bool(s.armed), in_air=bool(s.in_air),
                          mode=s.flight_mode.value,
                          battery_percent=None if s.battery is None
                          else round(s.battery.remaining_percent, 1))
        health = self._health()
        a = self._active
        blind = a.run.blind if a is not None and a.in_progress else self._judge_blind()
        sensors = SensorStatus(radar_ok=self._sensing is not None and health.radar_ok,
                               camera_ok=self._sensing is not None and health.camera_ok,
                               blind=blind)
        problems = list(self._watch.problems)
        return Status(daemon=self.phase().value, problems=problems, link=link, sensors=sensors,
                      run=None if a is None else self._run_status(a, s),
                      interrupted=self._interrupted())

    def _judge_blind(self) -> str | None:
        if self._sensing is None:
            return "sensors not open"
        if not self._watch.radar_ok:
            return f"radar {self._health().radar}"
        if not self._watch.camera_ok and self.vehicle_cfg.sensing.camera_lost != "radar_only":
            return "camera silent"
        return None

    def _run_status(self, a: ActiveRun, s: VehicleState) -> RunStatus:
        run, route = a.run, a.route
        k = run.next_item
        here: tuple[float, float] | None = None
        if s.position is not None:
            n, e, _ = route.frame.to_ned(s.position.lat_deg, s.position.lon_deg)
            here = (float(n), float(e))
        detour = None
        if run.avoiding_obstacles:
            detour = DetourStatus(obstacles=list(run.avoiding_obstacles),
                                  start=a.detour_start or "motion")
        ended = not a.in_progress
        reason = ""
        if ended:
            reason = a.result.reason if a.result is not None else a.error
        return RunStatus(
            field=a.entry.stem, state=run.state.value, row=current_row(route, k),
            rows_total=len(route.rows), rows_completed=rows_completed(route, k), next_item=k,
            items_total=len(route.items),
            sprayed_m2=round(sprayed_area_m2(route, k, here), 1),
            area_m2=round(route.area_covered_m2, 1),
            speed_mps=None if s.velocity_ned is None
            else round(s.velocity_ned.ground_speed_mps, 2),
            alt_m=None if s.position is None or not math.isfinite(s.position.rel_alt_m)
            else round(s.position.rel_alt_m, 2),
            obstacles=[ObstacleStatus(index=i, north=round(c.x, 2), east=round(c.y, 2),
                                      width_m=round(2 * c.radius_m, 2))
                       for i, c in enumerate(run.obstacles)],
            detour=detour,
            detours_flown=sum(1 for d in run.metrics.detours if d.outcome == "flown"),
            reason=reason)

    async def fields(self) -> list[dict[str, Any]]:
        """Each field file: ``name`` (the file stem, what ``start`` takes), ``field_name``,
        ``file``, ``rows``, ``area_m2``, ``route_error``, and ``progress``: None, ``"done"``,
        ``"running"``, an :class:`~avoidd.control.api.InterruptedRun`, or ``{"error": ...}``
        for an unreadable progress file."""
        out: list[dict[str, Any]] = []
        for stem, e in sorted(self._fields.items()):
            out.append({"name": stem, "field_name": e.config.name, "file": str(e.path),
                        "rows": None if e.route is None else len(e.route.rows),
                        "area_m2": None if e.route is None else round(e.route.area_covered_m2, 1),
                        "route_error": e.route_error or None,
                        "progress": self._progress_of(e)})
        return out

    async def check(self, field: str) -> dict[str, Any]:
        entry = self._lookup(field)
        await self._refresh_progress(entry.stem)
        problems, warnings = self._preflight_problems(entry)
        route_doc: dict[str, Any] | None = None
        if entry.route is not None:
            r = entry.route
            route_doc = {"rows": len(r.rows), "spray_length_m": round(r.spray_length_m, 1),
                         "transit_length_m": round(r.transit_length_m, 1),
                         "area_m2": round(r.area_covered_m2, 1),
                         "expected_time_s": round(expected_time_s(r, self.vehicle_cfg), 0),
                         "speed_mps": entry.config.speed_mps,
                         "altitude_m": entry.config.spray_altitude_m,
                         "exclusion_zones": len(entry.config.exclusion_zones)}
        return {"ok": not problems, "field": entry.stem, "name": entry.config.name,
                "file": str(entry.path), "problems": problems, "warnings": warnings,
                "route": route_doc, "vehicle": self._vehicle_doc(entry),
                "sensors": dict(self.status_now()["sensors"]),
                "progress": self._progress_of(entry)}

    def _vehicle_doc(self, entry: FieldEntry) -> dict[str, Any] | None:
        v = self._vehicle
        if v is None or not v.state.connected:
            return None
        s = v.state
        doc: dict[str, Any] = {"in_air": bool(s.in_air), "armed": bool(s.armed),
                               "mode": s.flight_mode.value,
                               "battery_percent": None if s.battery is None
                               else round(s.battery.remaining_percent, 1)}
        if s.position is not None and entry.route is not None:
            n, e, _ = entry.route.frame.to_ned(s.position.lat_deg, s.position.lon_deg)
            doc["takeoff_distance_m"] = round(math.hypot(float(n), float(e)), 1)
        return doc

    def _preflight_problems(self, entry: FieldEntry) -> tuple[list[str], list[str]]:
        """What ``check`` reports and ``start`` refuses on (SprayRun's own preflight runs too,
        with the same rules)."""
        problems = [f"{entry.path}: {p}"
                    for p in check_field_against_vehicle(entry.config, self.vehicle_cfg)]
        warnings: list[str] = []
        if entry.route is None:
            problems.append(f"{entry.path}: cannot be covered: {entry.route_error}")
        if self._stopping:
            problems.append("the daemon is stopping")
        elif not self._up:
            problems.append(f"the daemon is starting: {self._waiting_for}")
        a = self._active
        if a is not None and a.in_progress:
            problems.append(f"a run is in progress (field {a.entry.stem}, {a.run.state.value})")
        v = self._vehicle
        if self._up and v is not None:
            s = v.state
            if not s.connected:
                problems.append(f"no link to the vehicle at {self.url}")
            elif s.in_air and s.flight_mode in (FlightMode.RETURN_TO_LAUNCH, FlightMode.LAND):
                problems.append(f"PX4 is flying {s.flight_mode.value}; wait until it is on the "
                                "ground, or abort (Hold) first")
            elif not (s.in_air and s.armed):
                if s.health is None or not s.health.armable:
                    problems.append("PX4 reports the vehicle not armable")
                if s.battery is not None and s.battery.remaining_percent < MIN_BATTERY_PERCENT:
                    problems.append(f"battery at {s.battery.remaining_percent:.0f} % "
                                    f"(< {MIN_BATTERY_PERCENT:.0f} %)")
                if s.position is not None and entry.route is not None:
                    n, e, _ = entry.route.frame.to_ned(s.position.lat_deg, s.position.lon_deg)
                    d = math.hypot(float(n), float(e))
                    if d > MAX_TAKEOFF_OFFSET_M:
                        problems.append(f"the vehicle is {d:.1f} m from the field's take-off "
                                        f"point (limit {MAX_TAKEOFF_OFFSET_M:g} m)")
            else:
                warnings.append("the vehicle is airborne: the run continues from the air")
        if self._up:
            blind = self._judge_blind()
            if blind is not None:
                problems.append(f"sensors: {blind}")
            elif not self._watch.camera_ok:
                warnings.append("camera silent: radar-only obstacles (sensing.camera_lost = "
                                '"radar_only")')
        if entry.progress_error:
            problems.append(entry.progress_error)
        return problems, warnings

    # -- Controller: the run --------------------------------------------------------------------

    def _run_in_progress(self) -> bool:
        return self._launching or (self._active is not None and self._active.in_progress)

    def _in_progress(self) -> ActiveRun:
        a = self._active
        if a is None or not a.in_progress:
            raise CommandError(ErrorCode.REFUSED, "no run in progress")
        return a

    async def start(self, field: str, mode: StartMode) -> dict[str, Any]:
        """Start a run of ``field`` (module docstring, "Resumes only when told")."""
        entry = self._lookup(field)
        if self._run_in_progress():
            a = self._active
            what = "" if a is None else f" (field {a.entry.stem}, {a.run.state.value})"
            raise CommandError(ErrorCode.BUSY, f"a run is in progress{what}")
        if mode not in ("auto", "resume", "fresh"):
            raise CommandError(ErrorCode.BAD_REQUEST,
                               f"mode must be auto, resume or fresh, got {mode!r}")
        self._launching = True
        try:
            await self._refresh_progress(entry.stem)
            fresh = self._decide_mode(entry, mode)
            problems, _warnings = self._preflight_problems(entry)
            if problems:
                raise CommandError(ErrorCode.REFUSED, "preflight: " + "; ".join(problems))
            active = self._launch(entry, mode, fresh=fresh)
        finally:
            self._launching = False
        return await self._until_flying(active)

    def _decide_mode(self, entry: FieldEntry, mode: str) -> bool:
        """``fresh`` for the run, or CommandError (module docstring)."""
        p, route = entry.progress, entry.route
        stem = entry.stem
        interrupted = p is not None and p.next_item < p.items_total
        same = (p is not None and route is not None
                and p.fingerprint == route_fingerprint(route)
                and p.items_total == len(route.items))
        if mode == "fresh":
            return True
        if mode == "resume":
            if not interrupted:
                what = "no progress" if p is None else "its last run completed"
                raise CommandError(ErrorCode.REFUSED, f"field {stem}: nothing to resume "
                                   f"({what}); start it without --resume")
            if not same:
                raise CommandError(ErrorCode.REFUSED, f"field {stem}: the progress is of "
                                   "another route (the field or vehicle file changed); start "
                                   "with --fresh")
            return False
        if interrupted:
            assert p is not None
            summary = interrupted_summary(stem, p, route)["summary"]
            raise CommandError(ErrorCode.REFUSED, f"{summary}; start with --resume to continue "
                               "there or --fresh to start the field over")
        return True  # no progress, or the last run completed: fly it again

    def _launch(self, entry: FieldEntry, mode: str, *, fresh: bool) -> ActiveRun:
        assert entry.route is not None
        assert self._sensing is not None
        assert self._vehicle is not None
        holder: list[ActiveRun] = []

        def avoid_started(_obstacles: tuple[int, ...], start: str) -> None:
            if holder:
                holder[0].detour_start = start

        beat = self._heartbeat("flight", FLIGHT_MAX_AGE_S)
        run, perception = new_run(
            self._sensing, self._vehicle, entry.route, self.vehicle_cfg, field_cfg=entry.config,
            progress=self.progress_path(entry.stem), metrics=self.metrics_path(entry.stem),
            fresh=fresh, time_scale=self.time_scale, on_avoid_start=avoid_started,
            heartbeat=beat.beat, planner=self._planner)
        active = ActiveRun(entry, entry.route, run, perception, mode)
        holder.append(active)
        self._active = active
        active.task = self._tasks.spawn(self._fly(active, beat), f"run:{entry.stem}")
        log.info("daemon.run_started", field=entry.stem, mode=mode, fresh=fresh)
        return active

    async def _fly(self, a: ActiveRun, beat: Heartbeat) -> None:
        try:
            async with a.perception:
                a.result = await a.run.run()
        except AvoiddError as err:
            a.error = str(err)
        except Exception as err:
            # A bug. The run has put an airborne vehicle in Hold (SprayRun.run); the daemon
            # goes on, and the watchdog keeps being fed: a restart would not fix the bug.
            log.exception("daemon.run_failed", field=a.entry.stem, error=repr(err))
            a.error = f"internal error: {err!r}"
        finally:
            self._unregister(beat)
            await self._refresh_progress(a.entry.stem)
            log.info("daemon.run_ended", field=a.entry.stem, state=a.run.state.value,
                     reason=a.result.reason if a.result is not None else a.error,
                     rows_completed=rows_completed(a.route, a.run.next_item))

    async def _until_flying(self, a: ActiveRun) -> dict[str, Any]:
        """Until the run has passed its preflight; its refusal as a CommandError."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + START_TIMEOUT_S
        assert a.task is not None
        while a.run.state is RunState.PREFLIGHT and not a.task.done():
            if loop.time() > deadline:
                break
            await asyncio.wait({a.task}, timeout=0.05)
        if a.task.done() and a.result is None:
            raise CommandError(ErrorCode.REFUSED, a.error or "the run did not start")
        return {"field": a.entry.stem, "mode": a.mode, "state": a.run.state.value,
                "next_item": a.run.next_item, "items_total": len(a.route.items),
                "rows_total": len(a.route.rows),
                "rows_completed": rows_completed(a.route, a.run.next_item)}

    async def pause(self) -> dict[str, Any]:
        a = self._in_progress()
        try:
            what = a.run.pause()
        except RunError as err:
            raise CommandError(ErrorCode.REFUSED, str(err)) from err
        return {"field": a.entry.stem, "state": a.run.state.value, "action": what}

    async def resume(self) -> dict[str, Any]:
        a = self._in_progress()
        try:
            what = a.run.resume()
        except RunError as err:
            raise CommandError(ErrorCode.REFUSED, str(err)) from err
        return {"field": a.entry.stem, "state": a.run.state.value, "action": what}

    async def abort(self) -> dict[str, Any]:
        return await self._end("abort")

    async def rtl(self) -> dict[str, Any]:
        return await self._end("rtl")

    async def land(self) -> dict[str, Any]:
        return await self._end("land")

    async def _end(self, command: str) -> dict[str, Any]:
        """abort / rtl / land: through the run when one is in progress, else on the vehicle."""
        a = self._active
        if a is not None and a.in_progress:
            assert a.task is not None
            try:
                getattr(a.run, command)()
                carried = True
            except RunError as err:
                # Ending already (or not flying yet): let it end, then act on the vehicle.
                log.info("daemon.command_after_run", command=command, reason=str(err))
                carried = False
            with contextlib.suppress(asyncio.TimeoutError):
                await wait_for(asyncio.wait({a.task}), COMMAND_TIMEOUT_S)
            if not a.task.done():
                return {"field": a.entry.stem, "state": a.run.state.value,
                        "action": f"{command} requested; the run is still ending"}
            if carried:
                return {"field": a.entry.stem, "state": a.run.state.value,
                        "action": a.result.reason if a.result is not None else a.error}
        return await self._direct(command)

    async def _direct(self, command: str) -> dict[str, Any]:
        v = self._vehicle
        if v is None or not v.state.connected:
            raise CommandError(ErrorCode.REFUSED, f"no link to the vehicle at {self.url}")
        s = v.state
        if not s.in_air:
            if command == "abort":
                return {"state": None, "action": "none: no run, and the vehicle is on the ground"}
            raise CommandError(ErrorCode.REFUSED, f"{command}: the vehicle is on the ground")
        try:
            if command == "abort":
                await wait_for(self._hold(v), SHUTDOWN_TIMEOUT_S)
                action = "hold, pump off"
            else:
                if v.state.flight_mode is FlightMode.OFFBOARD:
                    await v.stop_offboard()
                await v.set_actuator(PUMP_ACTUATOR, PUMP_OFF)
                if command == "rtl":
                    await v.return_to_launch()
                    action = "pump off, PX4 Return"
                else:
                    await v.land(wait=False)
                    action = "pump off, PX4 Land"
        except (FlightError, asyncio.TimeoutError) as err:
            raise CommandError(ErrorCode.REFUSED, f"{command}: PX4 refused or did not answer: "
                               f"{err}") from err
        log.warning("daemon.vehicle_command", command=command, action=action)
        return {"state": None, "action": action}

    @property
    def active(self) -> ActiveRun | None:
        """The run in progress, or the last one."""
        return self._active

    @property
    def vehicle(self) -> Vehicle | None:
        return self._vehicle

    @property
    def sensing(self) -> Sensing | None:
        return self._sensing


__all__ = [
    "FORWARDED_EVENTS",
    "FORWARDED_PREFIXES",
    "MONITOR_PERIOD_S",
    "ActiveRun",
    "Daemon",
    "FieldEntry",
    "Notify",
    "NullNotify",
    "Phase",
    "current_row",
    "expected_time_s",
    "interrupted_summary",
    "sprayed_area_m2",
]


def _is_controller(daemon: Daemon) -> Controller:
    """mypy checks here that :class:`Daemon` is a :class:`~avoidd.control.api.Controller`."""
    return daemon
