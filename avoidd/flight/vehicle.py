"""The vehicle over MAVSDK 4: connect, one telemetry state, and every command avoidd sends.

::

    async with Vehicle.connect("udpin://0.0.0.0:14540", timeout=30) as v:
        await v.arm()
        await v.takeoff(3.0)
        plan = await v.upload_mission(waypoints)
        await v.start_mission()
        await v.wait_for(lambda s: s.mission is not None and s.mission.finished,
                         timeout=600, what="mission finished")
        await v.land()

How it works
------------
* **MAVSDK 4 is the native C binding** (``mavsdk`` ≥ 4, ctypes over ``libcmavsdk``), not the
  gRPC MAVSDK-Python of ≤ 3. Its plugin calls (``Action.arm()``, ``MissionRaw.upload_mission()``
  …) *block* the calling thread until PX4 answers or MAVSDK's own retries time out; its
  ``mavsdk.asyncio`` wrappers run them in the loop's default executor. This module calls the
  blocking plugins itself in a private :class:`~concurrent.futures.ThreadPoolExecutor`, so that
  on close it can wait for every call still inside the C library before destroying it (a call
  abandoned by a cancelled coroutine keeps running in its thread), and wraps each call in a
  timeout of its own. Failures become :class:`~avoidd.errors.FlightError` carrying the
  operation and MAVSDK's result enum.
* **One plugin instance per kind** (Telemetry, Action, MissionRaw, Offboard). This matters for
  MissionRaw: its progress ``total`` is the item count of the last upload/download *by that
  instance*, so progress must come from the instance that uploaded.
* **Telemetry** subscriptions are async generators fed by MAVSDK's callback thread through
  ``loop.call_soon_threadsafe`` into a small :class:`~avoidd._aio.DropOldestQueue` (a stale
  position is worse than none); each is consumed by a task owned by one
  :class:`~avoidd._aio.TaskOwner` and folded into an immutable
  :class:`~avoidd.flight.state.VehicleState`. :meth:`wait_for` waits for a predicate on it.
  A failed telemetry task fails every waiter at once.
* **Close** (``__aexit__``/:meth:`aclose`, idempotent): cancel and await the tasks (their
  ``finally`` unsubscribes), wait for calls in flight, destroy MAVSDK — off the event loop,
  since ``mavsdk_destroy`` joins threads. Closing sends nothing to the vehicle: in offboard,
  PX4 then sees its setpoints stop and after ``COM_OF_LOSS_T`` runs its failsafe (Hold).

MAVSDK 4 behaviours this module works around (see ``sitl/README.md`` for the full list):

* After ``offboard.set_position_ned()`` MAVSDK re-sends that setpoint at 20 Hz by itself, and
  stops (forgetting it) on the first heartbeat that is not in offboard mode more than 3 s after
  the last ``offboard.start()`` — including the *first* heartbeat after a ``set`` that was
  never followed by ``start``. :meth:`start_offboard` therefore re-sends the setpoint and
  starts in one executor job.
* Because MAVSDK keeps re-sending, PX4's setpoint-loss failsafe never fires while this process
  lives, however stale the planner's last setpoint is. :meth:`offboard` sessions have an
  optional watchdog that stops offboard (PX4 Hold) when the caller stops updating.
* ``Offboard.stop()`` always commands Hold. Sessions only stop offboard if no other mode was
  commanded through this object since it started.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncGenerator, Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from types import TracebackType
from typing import Any, TypeVar

import structlog
from mavsdk import ComponentType, Configuration, ForwardingOption, Mavsdk, MavsdkError
from mavsdk.logging import LogLevel, log_subscribe
from mavsdk.plugins.action import Action
from mavsdk.plugins.mission_raw import MissionItem, MissionRaw
from mavsdk.plugins.offboard import (
    Offboard,
    OffboardError,
    OffboardResult,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.plugins.telemetry import Telemetry

from avoidd._aio import DropOldestQueue, TaskOwner, wait_for
from avoidd.errors import FlightError
from avoidd.flight.mission_items import MissionPlan, RawItem, Waypoint, build_mission
from avoidd.flight.state import (
    Attitude,
    Battery,
    FlightMode,
    GeoPosition,
    Health,
    LandedState,
    MissionProgress,
    PositionNed,
    VehicleState,
    VelocityNed,
)
from avoidd.planning.velocity_bias import VelocityBias

log = structlog.get_logger()

T = TypeVar("T")

CALL_TIMEOUT_S = 30.0  # above MAVSDK's own command retries (≈ 3 × 0.5 s) and mission transfers
QUEUE_DEPTH = 16
TAKEOFF_ALT_TOLERANCE_M = 0.8  # PX4 NAV_MC_ALT_RAD
TAKEOFF_SETTLED_M = 0.3  # the rest of the climb, in Hold, before takeoff() returns



_MAVSDK_LEVELS = {LogLevel.DEBUG: "debug", LogLevel.INFO: "info", LogLevel.WARN: "warning",
                  LogLevel.ERROR: "error"}
_mavsdk_logs_routed = False


def _route_mavsdk_logs() -> None:
    """Send the MAVSDK C library's own log lines through structlog (event ``mavsdk.log``) instead
    of its coloured stderr, so they reach journald as JSON and obey the log level. Called once
    per process; the callback runs on MAVSDK's threads, which structlog's writer tolerates."""
    global _mavsdk_logs_routed
    if _mavsdk_logs_routed:
        return
    _mavsdk_logs_routed = True

    def forward(level: LogLevel, message: str, file: str | None, line: int) -> bool:
        getattr(log, _MAVSDK_LEVELS.get(level, "info"))("mavsdk.log", message=message,
                                                         source=f"{file}:{line}" if file else None)
        return True  # handled: MAVSDK prints nothing itself

    log_subscribe(forward)

class Vehicle:
    """A PX4 vehicle reached through MAVSDK. Use as ``async with Vehicle.connect(url) as v``."""

    def __init__(self, url: str, *, timeout: float = 30.0, require_home: bool = True,
                 call_timeout: float = CALL_TIMEOUT_S) -> None:
        self.url = url
        self._timeout = timeout
        self._require_home = require_home
        self._call_timeout = call_timeout
        self._state = VehicleState()
        self._bias = VelocityBias()
        self._changed: asyncio.Event | None = None
        self._tasks: TaskOwner | None = None
        self._executor: ThreadPoolExecutor | None = None
        self._mavsdk: Any = None
        self._system: Any = None
        self._telemetry: Any = None
        self._action: Any = None
        self._mission: Any = None
        self._offboard: Any = None
        # The last setpoint sent, as the call that re-sends it (start_offboard needs one).
        self._setpoint: Callable[[], None] | None = None
        self._offboard_intent = False
        self._opened = False
        self._closed = False

    @classmethod
    def connect(cls, url: str, *, timeout: float = 30.0, require_home: bool = True,
                call_timeout: float = CALL_TIMEOUT_S) -> Vehicle:
        """A vehicle to open with ``async with``: connects, then waits for health.

        ``url`` is a MAVSDK connection URL: ``udpin://0.0.0.0:14540`` for PX4 SITL,
        ``udpout://127.0.0.1:PORT`` for :mod:`sitl.vehicle`, ``serial:///dev/ttyTHS1:921600``.
        ``timeout`` bounds discovery plus the wait for global position (and home, unless
        ``require_home=False``).
        """
        return cls(url, timeout=timeout, require_home=require_home, call_timeout=call_timeout)

    async def __aenter__(self) -> Vehicle:
        await self.open()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        await self.aclose()

    # -- lifecycle ----------------------------------------------------------------------------

    async def open(self) -> None:
        """Connect, discover the autopilot, subscribe, wait for health; FlightError if not."""
        if self._opened:
            msg = "Vehicle.open() called twice"
            raise RuntimeError(msg)
        self._opened = True
        _route_mavsdk_logs()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self._timeout
        self._changed = asyncio.Event()
        self._executor = ThreadPoolExecutor(max_workers=4, thread_name_prefix="avoidd-mavsdk")
        self._tasks = TaskOwner("vehicle", self._task_failed)
        log.info("flight.connecting", url=self.url)
        try:
            config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
            self._mavsdk = await self._run("connect", lambda: Mavsdk(config))
            mavsdk = self._mavsdk
            await self._run("connect", lambda: mavsdk.add_any_connection_with_handle_and_forwarding(
                self.url, ForwardingOption.OFF))
            system = self._system = await self._first_autopilot(
                max(0.0, deadline - loop.time()))
            # Plugin constructors call into the C library (and may send); keep them off the loop.
            self._telemetry = await self._run("connect", lambda: Telemetry(system))
            self._action = await self._run("connect", lambda: Action(system))
            self._mission = await self._run("connect", lambda: MissionRaw(system))
            self._offboard = await self._run("connect", lambda: Offboard(system))
            self._subscribe_all()
            await self.wait_for(self._healthy, timeout=max(0.0, deadline - loop.time()),
                                what="global position" + (" and home" if self._require_home
                                                          else ""))
        except BaseException:
            await self.aclose()
            raise
        log.info("flight.connected", url=self.url, mode=self._state.flight_mode.value)

    def _healthy(self, s: VehicleState) -> bool:
        """Position (and home) valid, and the basic state known, so callers never see None."""
        h = s.health
        return (h is not None and h.global_position_ok
                and (h.home_position_ok or not self._require_home)
                and s.armed is not None and s.in_air is not None
                and s.flight_mode is not FlightMode.UNKNOWN and s.position is not None)

    async def _first_autopilot(self, timeout: float) -> Any:
        loop = asyncio.get_running_loop()
        found: asyncio.Future[Any] = loop.create_future()

        def settle(system: Any) -> None:
            if not found.done():
                found.set_result(system)

        def on_result(system: Any) -> None:  # on MAVSDK's callback thread
            loop.call_soon_threadsafe(settle, system)

        handle = self._mavsdk.first_autopilot_async(timeout, on_result)
        try:
            system = await found
        finally:
            self._mavsdk.cancel_first_autopilot(handle)
        if system is None:
            raise FlightError("connect", "TIMEOUT",
                              f"no autopilot on {self.url} in {timeout:.1f} s")
        return system

    async def aclose(self) -> None:
        """Stop telemetry, wait for calls in flight, destroy MAVSDK. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._tasks is not None:
                await self._tasks.aclose()
        finally:
            executor, mavsdk = self._executor, self._mavsdk
            self._mavsdk = self._system = None
            if executor is not None:
                loop = asyncio.get_running_loop()
                # Off the loop: waits for blocking MAVSDK calls, then joins MAVSDK's threads.
                await loop.run_in_executor(None, _shutdown, executor, mavsdk)
            self._wake()
            log.info("flight.closed", url=self.url)

    @property
    def state(self) -> VehicleState:
        """The latest telemetry snapshot."""
        return self._state

    # -- waiting ------------------------------------------------------------------------------

    async def wait_for(self, predicate: Callable[[VehicleState], bool], *, timeout: float,
                       what: str) -> VehicleState:
        """The first state satisfying ``predicate``; FlightError("wait: …", "TIMEOUT") if none."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            self._check_usable()
            changed = self._changed
            assert changed is not None
            state = self._state
            if predicate(state):
                return state
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise FlightError(f"wait: {what}", "TIMEOUT", f"not within {timeout:.1f} s; "
                                  f"last state: {_describe(state)}")
            with contextlib.suppress(asyncio.TimeoutError):
                await wait_for(changed.wait(), remaining)

    def _check_usable(self) -> None:
        if self._tasks is not None and self._tasks.failure is not None:
            raise FlightError("telemetry", "TASK_FAILED", repr(self._tasks.failure))
        if self._closed:
            raise FlightError("vehicle", "CLOSED", "the vehicle connection is closed")

    def _task_failed(self, exc: BaseException) -> None:
        self._wake()

    def _wake(self) -> None:
        if self._changed is not None:
            self._changed.set()
            self._changed = asyncio.Event()

    def _update(self, **fields: Any) -> None:
        self._state = replace(self._state, updated_s=time.monotonic(), **fields)
        self._wake()

    # -- blocking MAVSDK calls ----------------------------------------------------------------

    async def _run(self, operation: str, fn: Callable[[], T], *,
                   timeout: float | None = None) -> T:
        """``fn()`` in the MAVSDK executor; MAVSDK errors and timeouts become FlightError."""
        if self._executor is None:
            raise FlightError(operation, "NOT_CONNECTED", "open() the vehicle first")
        loop = asyncio.get_running_loop()
        limit = self._call_timeout if timeout is None else timeout
        try:
            return await wait_for(loop.run_in_executor(self._executor, fn), limit)
        except asyncio.TimeoutError as err:
            raise FlightError(operation, "TIMEOUT", f"no answer within {limit:.1f} s") from err
        except MavsdkError as err:
            result = getattr(err, "result", None)
            raise FlightError(operation, result if result is not None else type(err).__name__,
                              str(err)) from err

    async def _call(self, operation: str, fn: Callable[[], T], *,
                    timeout: float | None = None) -> T:
        self._check_usable()
        result = await self._run(operation, fn, timeout=timeout)
        log.debug("flight.call", operation=operation)
        return result

    # -- telemetry ----------------------------------------------------------------------------

    async def _stream(self, subscribe: Callable[..., Any],
                      unsubscribe: Callable[[Any], None]) -> AsyncGenerator[Any, None]:
        """Updates of one MAVSDK subscription; unsubscribes when closed or cancelled."""
        loop = asyncio.get_running_loop()
        queue: DropOldestQueue[Any] = DropOldestQueue(QUEUE_DEPTH)

        def on_update(data: Any, _user_data: Any = None) -> None:  # MAVSDK's callback thread
            loop.call_soon_threadsafe(queue.put_nowait, data)

        handle = subscribe(on_update)
        try:
            while (item := await queue.get()) is not None:
                yield item
        finally:
            unsubscribe(handle)

    async def _follow(self, subscribe: Callable[..., Any], unsubscribe: Callable[[Any], None],
                      apply: Callable[[Any], None]) -> None:
        async with contextlib.aclosing(self._stream(subscribe, unsubscribe)) as updates:
            async for data in updates:
                apply(data)

    def _subscribe_all(self) -> None:
        assert self._tasks is not None
        tel, sysm = self._telemetry, self._system
        feeds: list[tuple[str, Callable[..., Any], Callable[[Any], None],
                          Callable[[Any], None]]] = [
            ("connected", sysm.subscribe_is_connected, sysm.unsubscribe_is_connected,
             lambda c: self._update(connected=bool(c))),
            ("position", tel.subscribe_position, tel.unsubscribe_position,
             self._apply_position),
            ("position_velocity_ned", tel.subscribe_position_velocity_ned,
             tel.unsubscribe_position_velocity_ned, self._apply_ned),
            ("heading", tel.subscribe_heading, tel.unsubscribe_heading,
             lambda h: self._update(heading_deg=float(h.heading_deg))),
            ("attitude", tel.subscribe_attitude_euler, tel.unsubscribe_attitude_euler,
             self._apply_attitude),
            ("flight_mode", tel.subscribe_flight_mode, tel.unsubscribe_flight_mode,
             lambda m: self._update(flight_mode=FlightMode.from_name(m.name))),
            ("armed", tel.subscribe_armed, tel.unsubscribe_armed,
             lambda a: self._update(armed=bool(a))),
            ("in_air", tel.subscribe_in_air, tel.unsubscribe_in_air,
             lambda a: self._update(in_air=bool(a))),
            ("landed_state", tel.subscribe_landed_state, tel.unsubscribe_landed_state,
             lambda ls: self._update(landed_state=LandedState.from_name(ls.name))),
            ("home", tel.subscribe_home, tel.unsubscribe_home, self._apply_home),
            ("battery", tel.subscribe_battery, tel.unsubscribe_battery,
             lambda b: self._update(battery=Battery(float(b.remaining_percent),
                                                    float(b.voltage_v)))),
            ("health", tel.subscribe_health, tel.unsubscribe_health,
             lambda h: self._update(health=Health(
                 bool(h.is_global_position_ok), bool(h.is_home_position_ok),
                 bool(h.is_local_position_ok), bool(h.is_armable)))),
            ("mission_progress", self._mission.subscribe_mission_progress,
             self._mission.unsubscribe_mission_progress,
             lambda p: self._update(mission=MissionProgress(int(p.current), int(p.total)))),
            ("status_text", tel.subscribe_status_text, tel.unsubscribe_status_text,
             lambda t: log.info("flight.statustext", severity=t.type.name, text=t.text)),
        ]
        for name, subscribe, unsubscribe, apply in feeds:
            self._tasks.spawn(self._follow(subscribe, unsubscribe, apply), name)
        # The connection subscription reports changes only; the current state is read once.
        self._update(connected=bool(sysm.is_connected()))

    def _apply_position(self, p: Any) -> None:
        self._update(position=GeoPosition(p.latitude_deg, p.longitude_deg,
                                          p.absolute_altitude_m, p.relative_altitude_m),
                     position_t_s=time.monotonic())

    def _apply_ned(self, pv: Any) -> None:
        p, v = pv.position, pv.velocity
        if not all(math.isfinite(x) for x in (p.north_m, p.east_m, p.down_m,
                                               v.north_m_s, v.east_m_s, v.down_m_s)):
            return  # an invalid estimate is none: the last one ages (position_ned_t_s)
        now = time.monotonic()
        self._bias.add(now, (p.north_m, p.east_m), (v.north_m_s, v.east_m_s))
        self._update(position_ned=PositionNed(p.north_m, p.east_m, p.down_m),
                     velocity_ned=VelocityNed(v.north_m_s, v.east_m_s, v.down_m_s),
                     position_ned_t_s=now)

    def velocity_bias(self, time_scale: float = 1.0) -> tuple[float, float] | None:
        """How far the reported horizontal velocity reads above the reported position's own
        rate over the last 2 s of vehicle time, (north, east) m/s
        (:mod:`avoidd.planning.velocity_bias`); None until telemetry covers the window.
        ``time_scale``: vehicle seconds per wall-clock second (a simulator running faster)."""
        return self._bias.estimate(time_scale)

    def _apply_attitude(self, a: Any) -> None:
        roll, pitch = float(a.roll_deg), float(a.pitch_deg)
        if math.isfinite(roll) and math.isfinite(pitch):
            self._update(attitude=Attitude(roll, pitch))

    def _apply_home(self, h: Any) -> None:
        ned = None
        if all(math.isfinite(x) for x in (h.local_north_m, h.local_east_m, h.local_down_m)):
            ned = PositionNed(h.local_north_m, h.local_east_m, h.local_down_m)
        self._update(home=GeoPosition(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m,
                                      h.relative_altitude_m), home_ned=ned)

    async def gps_global_origin(self) -> GeoPosition:
        """The geodetic point of the local NED origin (GPS_GLOBAL_ORIGIN), asked for once."""
        o = await self._call("gps_global_origin", self._telemetry.get_gps_global_origin)
        return GeoPosition(o.latitude_deg, o.longitude_deg, o.altitude_m)

    # -- actions ------------------------------------------------------------------------------

    async def arm(self) -> None:
        await self._call("arm", self._action.arm)

    async def disarm(self) -> None:
        await self._call("disarm", self._action.disarm)

    async def takeoff(self, altitude_m: float | None = None, *, wait: bool = True,
                      timeout: float = 60.0) -> None:
        """Take off to ``altitude_m`` above home (PX4 MIS_TAKEOFF_ALT if None).

        With ``wait``, returns once PX4 has switched to Hold (it does so within NAV_MC_ALT_RAD,
        0.8 m, below the target, and finishes the climb in Hold) and the vehicle is within
        :data:`TAKEOFF_SETTLED_M` of the altitude.
        """
        if altitude_m is not None:
            if not (math.isfinite(altitude_m) and altitude_m > 0):
                msg = f"altitude_m must be > 0, got {altitude_m!r}"
                raise ValueError(msg)
            await self._call("set_takeoff_altitude",
                             lambda: self._action.set_takeoff_altitude(altitude_m))
            target = altitude_m
        else:
            target = await self._call("get_takeoff_altitude", self._action.get_takeoff_altitude)
        self._offboard_intent = False
        await self._call("takeoff", self._action.takeoff)
        if wait:
            await self.wait_for(
                lambda s: bool(s.in_air) and s.position is not None
                and s.position.rel_alt_m >= target - TAKEOFF_ALT_TOLERANCE_M
                and s.flight_mode is FlightMode.HOLD,
                timeout=timeout, what=f"takeoff to {target:.1f} m")
            await self.wait_for(
                lambda s: s.position is not None
                and s.position.rel_alt_m >= target - TAKEOFF_SETTLED_M,
                timeout=timeout, what=f"climb to {target:.1f} m in Hold")

    async def land(self, *, wait: bool = True, wait_disarmed: bool = False,
                   timeout: float = 120.0) -> None:
        """Land here. With ``wait``, returns once PX4 reports on the ground (not by NED z)."""
        self._offboard_intent = False
        await self._call("land", self._action.land)
        if wait:
            await self.wait_for(lambda s: s.in_air is False and (not wait_disarmed
                                                                 or s.armed is False),
                                timeout=timeout, what="landed" + (" and disarmed"
                                                                  if wait_disarmed else ""))

    async def hold(self) -> None:
        self._offboard_intent = False
        await self._call("hold", self._action.hold)

    async def return_to_launch(self) -> None:
        self._offboard_intent = False
        await self._call("return_to_launch", self._action.return_to_launch)

    async def set_actuator(self, index: int, value: float) -> None:
        """MAV_CMD_DO_SET_ACTUATOR for PX4's "Peripheral via Actuator Set" output ``index``.

        MAVSDK sends NaN for the five other outputs of the set, which PX4 turns off.
        """
        if not 1 <= index <= 6:
            msg = f"index must be 1..6, got {index}"
            raise ValueError(msg)
        if not -1.0 <= value <= 1.0:
            msg = f"value must be within [-1, 1], got {value!r}"
            raise ValueError(msg)
        await self._call("set_actuator", lambda: self._action.set_actuator(index, value))

    # -- mission ------------------------------------------------------------------------------

    async def upload_mission(self, mission: MissionPlan | Sequence[Waypoint], *,
                             actuator_index: int = 1, timeout: float = 60.0) -> MissionPlan:
        """Upload a mission (replacing the vehicle's); returns the plan of raw items sent."""
        plan = mission if isinstance(mission, MissionPlan) else build_mission(
            mission, actuator_index=actuator_index)
        items = [MissionItem(i.seq, i.frame, i.command, i.current, i.autocontinue, i.param1,
                             i.param2, i.param3, i.param4, i.x, i.y, i.z, i.mission_type)
                 for i in plan.items]
        await self._call("upload_mission", lambda: self._mission.upload_mission(items),
                         timeout=timeout)
        log.info("flight.mission_uploaded", items=len(items), waypoints=len(plan.waypoint_seq))
        return plan

    async def download_mission(self, *, timeout: float = 60.0) -> tuple[RawItem, ...]:
        items = await self._call("download_mission", self._mission.download_mission,
                                 timeout=timeout)
        return tuple(RawItem(i.seq, i.frame, i.command, i.current, i.autocontinue, i.param1,
                             i.param2, i.param3, i.param4, i.x, i.y, i.z, i.mission_type)
                     for i in items)

    async def clear_mission(self) -> None:
        await self._call("clear_mission", self._mission.clear_mission)

    async def start_mission(self) -> None:
        """Switch to Mission mode (PX4 takes off first if on the ground and armed)."""
        self._offboard_intent = False
        await self._call("start_mission", self._mission.start_mission)

    async def pause_mission(self) -> None:
        """Switch to Hold; the mission keeps its current item."""
        self._offboard_intent = False
        await self._call("pause_mission", self._mission.pause_mission)

    async def set_current_mission_item(self, seq: int) -> None:
        """Make raw item ``seq`` the next one (see :meth:`MissionPlan.resume_seq`)."""
        await self._call("set_current_mission_item",
                         lambda: self._mission.set_current_mission_item(seq))

    # -- offboard -----------------------------------------------------------------------------

    async def set_position_ned(self, position: PositionNed, yaw_deg: float | None = None) -> None:
        """Send a position setpoint (MAVSDK then repeats it at 20 Hz until stopped).

        ``yaw_deg`` defaults to the current heading, so the vehicle does not turn.
        """
        if yaw_deg is None:
            yaw_deg = self._state.heading_deg if self._state.heading_deg is not None else 0.0
        values = (position.north_m, position.east_m, position.down_m, yaw_deg)
        if not all(math.isfinite(v) for v in values):
            msg = f"setpoint must be finite, got {position} yaw {yaw_deg}"
            raise ValueError(msg)
        sp = PositionNedYaw(*values)

        def send() -> None:
            self._offboard.set_position_ned(sp)

        self._setpoint = send
        await self._call("offboard.set_position_ned", send)

    async def set_position_velocity_ned(self, position: PositionNed, velocity: VelocityNed,
                                        yaw_deg: float | None = None) -> None:
        """A position setpoint with velocity feed-forward (PX4 adds the velocity to its
        position loop's output), repeated by MAVSDK at 20 Hz like :meth:`set_position_ned`."""
        if yaw_deg is None:
            yaw_deg = self._state.heading_deg if self._state.heading_deg is not None else 0.0
        values = (position.north_m, position.east_m, position.down_m, yaw_deg,
                  velocity.north_mps, velocity.east_mps, velocity.down_mps)
        if not all(math.isfinite(v) for v in values):
            msg = f"setpoint must be finite, got {position} {velocity} yaw {yaw_deg}"
            raise ValueError(msg)
        sp = PositionNedYaw(position.north_m, position.east_m, position.down_m, yaw_deg)
        vel = VelocityNedYaw(velocity.north_mps, velocity.east_mps, velocity.down_mps, yaw_deg)

        def send() -> None:
            self._offboard.set_position_velocity_ned(sp, vel)

        self._setpoint = send
        await self._call("offboard.set_position_velocity_ned", send)

    async def start_offboard(self) -> None:
        """Switch to offboard with the last setpoint; FlightError(NO_SETPOINT_SET) without one."""
        sp = self._setpoint

        def start() -> None:
            for attempt in range(2):
                if sp is not None:
                    sp()
                try:
                    self._offboard.start()
                except OffboardError as err:
                    # MAVSDK dropped the setpoint on a heartbeat between set and start.
                    if err.result is OffboardResult.NO_SETPOINT_SET and sp is not None \
                            and attempt == 0:
                        continue
                    raise
                return

        await self._call("offboard.start", start)
        self._offboard_intent = True

    async def stop_offboard(self) -> None:
        """Leave offboard (MAVSDK commands Hold) and stop MAVSDK's setpoint stream."""
        self._offboard_intent = False
        await self._call("offboard.stop", self._offboard.stop)

    def offboard(self, first: PositionNed, *, yaw_deg: float | None = None,
                 watchdog_s: float | None = None, velocity: VelocityNed | None = None,
                 on_first_sent: Callable[[], None] | None = None) -> OffboardSession:
        """An offboard session: ``async with v.offboard(first) as ob: await ob.set(p)``.

        Entering sends ``first`` (with ``velocity`` feed-forward if given: entering offboard
        from motion without a jolt) and starts offboard; leaving stops offboard (Hold) unless
        another mode was commanded meanwhile. With ``watchdog_s``, offboard is stopped when
        :meth:`OffboardSession.set` has not been called for that long (wall-clock seconds).
        ``on_first_sent`` is called once ``first`` has been handed to MAVSDK, before the mode
        change is commanded (the latency metrics' "first avoidance setpoint").
        """
        return OffboardSession(self, first, yaw_deg, watchdog_s, velocity, on_first_sent)


class OffboardSession:
    """See :meth:`Vehicle.offboard`."""

    def __init__(self, vehicle: Vehicle, first: PositionNed, yaw_deg: float | None,
                 watchdog_s: float | None, velocity: VelocityNed | None = None,
                 on_first_sent: Callable[[], None] | None = None) -> None:
        if watchdog_s is not None and not watchdog_s > 0:
            msg = f"watchdog_s must be > 0, got {watchdog_s!r}"
            raise ValueError(msg)
        self._v = vehicle
        self._first = first
        self._yaw = yaw_deg
        self._velocity = velocity
        self._on_first_sent = on_first_sent
        self._watchdog_s = watchdog_s
        self._last_set = 0.0
        self._watchdog: asyncio.Task[None] | None = None
        self.expired = False
        self._closed = False

    async def __aenter__(self) -> OffboardSession:
        if self._velocity is None:
            await self._v.set_position_ned(self._first, self._yaw)
        else:
            await self._v.set_position_velocity_ned(self._first, self._velocity, self._yaw)
        if self._on_first_sent is not None:
            self._on_first_sent()
        await self._v.start_offboard()
        self._last_set = time.monotonic()
        if self._watchdog_s is not None:
            assert self._v._tasks is not None
            self._watchdog = self._v._tasks.spawn(self._watch(self._watchdog_s),
                                                  "offboard-watchdog")
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        await self.aclose()

    async def set(self, position: PositionNed, yaw_deg: float | None = None, *,
                  velocity: VelocityNed | None = None) -> None:
        """A new setpoint (with ``velocity`` feed-forward if given); FlightError(
        WATCHDOG_EXPIRED) once the watchdog has stopped us."""
        if self.expired:
            raise FlightError("offboard.set", "WATCHDOG_EXPIRED",
                              f"no setpoint for {self._watchdog_s} s; offboard was stopped")
        if velocity is None:
            await self._v.set_position_ned(position, yaw_deg)
        else:
            await self._v.set_position_velocity_ned(position, velocity, yaw_deg)
        self._last_set = time.monotonic()

    def release(self) -> None:
        """Stop the watchdog without leaving offboard: the caller is about to command another
        mode itself (mission resume straight from the detour) and stops sending setpoints."""
        if self._watchdog is not None and not self._watchdog.done():
            self._watchdog.cancel()

    async def _watch(self, limit: float) -> None:
        while True:
            stale = time.monotonic() - self._last_set
            if stale >= limit:
                break
            await asyncio.sleep(limit - stale)
        self.expired = True
        log.warning("flight.offboard_watchdog", stale_s=round(stale, 3), limit_s=limit)
        if self._v._offboard_intent:
            try:
                await self._v.stop_offboard()
            except FlightError as err:
                # Not fatal to the connection: PX4's own loss failsafe is the backstop.
                log.error("flight.offboard_watchdog_stop_failed", error=str(err))

    async def aclose(self) -> None:
        """Stop the watchdog and, if still ours, offboard. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._watchdog is not None and not self._watchdog.done():
            self._watchdog.cancel()
            # asyncio.wait does not raise the watchdog's CancelledError, only our own.
            await asyncio.wait([self._watchdog])
        if self._v._offboard_intent and not self._v._closed:
            await self._v.stop_offboard()


def _shutdown(executor: ThreadPoolExecutor, mavsdk: Any) -> None:
    executor.shutdown(wait=True)
    if mavsdk is not None:
        mavsdk.destroy()


def _describe(s: VehicleState) -> str:
    alt = None if s.position is None else round(s.position.rel_alt_m, 2)
    return (f"mode={s.flight_mode.value} armed={s.armed} in_air={s.in_air} rel_alt={alt} "
            f"mission={s.mission}")

