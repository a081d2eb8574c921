"""The composition root: sensors → fusion → tracker → spray run, under one owner.

``avoidd run`` (and the long-running service after it) builds the system here and nowhere
else; the CLI only parses arguments and prints. Nothing here imports from ``sitl/``::

    async with Sensing(vehicle_cfg) as sensing:              # radar, camera, fusion loop
        async with Vehicle.connect(url) as vehicle:
            await sensing.wait_delivering(timeout=10)
            run = SprayRun(vehicle, route, vehicle_cfg, ...)
            async with Perception(sensing, vehicle, run, vehicle_cfg):
                result = await run.run()

or all of it in one call, :func:`fly_field`.

* :class:`Sensing` owns the :class:`~avoidd.sensors.radar.RadarReader` (the vehicle file's
  ``[radar]`` port and protocol), the :class:`~avoidd.sensors.camera.Camera` (``[camera]``)
  and the :class:`~avoidd.perception.loop.FusionLoop` (§2.2.2). It lives as long as the process
  that flies, not one run. A sensor missing at start is a configuration error (it raises);
  one lost later is reported by :meth:`Sensing.health` and the sensors' own log events.
* :class:`Perception` connects them to one :class:`~avoidd.flight.spray_run.SprayRun`, with
  three tasks under one :class:`~avoidd._aio.TaskOwner`:

  - *poses*: every position update of the vehicle goes into a
    :class:`~avoidd.perception.pose_history.PoseHistory` (route frame, ``time.monotonic()``
    stamps: the sensors' clock);
  - *detections*: each fused obstacle (while PX4 reports the vehicle in the air: standing,
    the radar looks along the ground) goes through the
    :class:`~avoidd.perception.tracker.Tracker`, placed with the pose at the frame's time;
    ``Confirmed`` → ``SprayRun.report_obstacle``, ``Updated`` → ``SprayRun.update_obstacle``;
  - *health* ("blind is not clear", the vehicle file's ``[sensing]``): every
    :data:`HEALTH_PERIOD_S` the radar (its port gone, or stale for
    ``sensing.radar_lost_after_s`` beyond ``radar.stale_after_s``) and the camera (silent for
    ``sensing.camera_timeout_s``) are judged by :class:`SensorJudge` (pure); each transition
    is a structured log event
    (``sensing.radar_lost`` / ``sensing.radar_back`` / ``sensing.camera_lost`` /
    ``sensing.camera_back``, with the action taken), and the verdict goes to
    ``SprayRun.set_blind``: a lost radar always blinds the run (``radar_lost`` says whether it
    waits or ends held); a lost camera blinds it only under ``camera_lost = "hold"`` /
    ``"hold_for_operator"``; under ``"radar_only"`` the fusion loop ranges obstacles with the
    radar alone and the tracker gives them ``tracker.radar_only_width_m``.

* **Every radar target in view is tracked**: the fusion loop's nearest target inside the
  extraction distance gets its contour, the others go to the tracker radar-only
  (:mod:`avoidd.perception.loop`, "Every target in reach"); ground returns are rejected by
  the tracker, and detections are ignored while PX4 reports the vehicle on the ground and
  while the run takes off or lands (:data:`CLIMB_AND_DESCENT`).
* **How far ahead the fusion works.** Contours are extracted only for radar targets within
  ``SprayRun.planning_horizon(v) + v · sensing.lead_s`` (v the route's fastest leg), at most
  the radar's range: far enough that a track is confirmed before the run must act on it,
  and no contour work on frames whose nearest target is farther (§2.2.2's trigger, with the
  warning distance of the speed-aware planner instead of the fixed 3 m).
* **Metrics** (``perception`` in the run's metrics document, kept current while flying): per
  confirmed track the first detection and the confirmation (seconds after the run started, and
  the range of the confirming detection), the final estimate and its width source, hits; per
  manoeuvre the latency, wall time from the sensing that set it off (``basis``,
  :meth:`Perception.on_avoid_start`): the newest detection of the obstacles it avoids (the
  receipt of its camera frame, within 17 ms of the paired radar frame; a radar-only detection's
  radar frame), or, when the vehicle's motion brought a known obstacle inside the horizon, the
  receipt of that position, or the run's decision when neither applies:
  ``sense_to_command_s`` until the detour is planned and its first command goes out,
  ``sense_to_first_setpoint_s`` until its first setpoint is handed to MAVSDK (the issue's
  "first avoidance setpoint"), ``sense_to_setpoint_s`` until offboard runs on it, PX4's
  acknowledgement of the mode change included (both from motion only; for a stop-first
  manoeuvre the stop command is the avoidance command and there is no setpoint yet), and
  ``detection_to_first_setpoint_s`` from the newest detection whatever the basis; the sensor
  events; the loop's and the tracker's counters.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import structlog

from avoidd._aio import TaskOwner
from avoidd.config import FieldConfig, SensingConfig, VehicleConfig
from avoidd.errors import AvoiddError, FlightError
from avoidd.flight.planning_worker import PlanningWorker
from avoidd.flight.spray_run import RunResult, RunState, SprayRun, plan_spray_route
from avoidd.flight.state import PositionNed, VehicleState
from avoidd.flight.vehicle import Vehicle
from avoidd.perception.contour import ContourParams
from avoidd.perception.loop import FusionLoop
from avoidd.perception.obstacle import Obstacle
from avoidd.perception.pose_history import PoseHistory, pose_from_state
from avoidd.perception.projection import Extrinsics
from avoidd.perception.timesync import FusionParams
from avoidd.perception.tracker import Confirmed, Reacquired, Rejected, Stale, Tracker, Updated
from avoidd.planning.coverage import Route
from avoidd.planning.geo import LocalFrame
from avoidd.sensors.camera import Camera
from avoidd.sensors.radar import FieldOfView, RadarReader

log = structlog.get_logger()

#: How often the health task judges the sensors and ages the tracks, wall seconds.
HEALTH_PERIOD_S = 0.02
#: The run's states in which detections are not tracked (Perception._detection).
CLIMB_AND_DESCENT = frozenset({RunState.PREFLIGHT, RunState.ARMING, RunState.TAKEOFF,
                               RunState.LANDING})
#: A detection this much older than the run's decision to avoid did not trigger it, wall s
#: (three camera periods at 30 fps: the obstacle was in view when the decision was taken).
IN_VIEW_S = 0.1
#: Detection times kept per obstacle for the latency (2 s at 30 fps: longer than any plan).
SEEN_KEPT = 64
#: How long the first radar frame and camera frame may take at start, wall seconds.
DELIVERING_TIMEOUT_S = 15.0


def radar_fov(config: VehicleConfig) -> FieldOfView:
    """The vehicle file's radar field of view and range window (Table 1)."""
    r = config.radar
    return FieldOfView(azimuth_half_rad=math.radians(r.fov_azimuth_deg),
                       elevation_half_rad=math.radians(r.fov_elevation_deg),
                       min_range_m=r.min_range_m, max_range_m=r.max_range_m)


@dataclass(frozen=True, slots=True)
class Health:
    """The sensors now: ``radar`` ``"ok"``, ``"stale"`` (no frame for ``stale_after_s``) or
    ``"lost"`` (port gone); ``camera`` ``"ok"`` or ``"silent"``."""

    radar: str
    camera: str

    @property
    def radar_ok(self) -> bool:
        return self.radar == "ok"

    @property
    def camera_ok(self) -> bool:
        return self.camera == "ok"


class SensorsSilentError(AvoiddError):
    """A sensor opened but delivered nothing at start: the run must not begin blind."""


@dataclass(frozen=True, slots=True)
class Verdict:
    """One judgement of the sensors: why the run is blind (None: it can see), whether the
    operator must take over, and the transitions to log (event name, fields)."""

    blind: str | None
    for_operator: bool
    events: tuple[tuple[str, dict[str, Any]], ...] = ()


class SensorJudge:
    """Health samples → the run's blind verdict and the transitions ("blind is not clear", the
    module docstring). Pure: the caller passes the time (wall seconds).

    The radar counts as lost when it has been stale for ``sensing.radar_lost_after_s`` of
    flight (``/ time_scale`` of wall time against a simulator) beyond its own
    ``stale_after_s``, or at once when its port is gone; the camera when the fusion loop says
    it is silent (``sensing.camera_timeout_s``)."""

    def __init__(self, sensing: SensingConfig, *, radar_only_width_m: float,
                 time_scale: float = 1.0) -> None:
        self.sensing = sensing
        self.radar_only_width_m = radar_only_width_m
        self.time_scale = time_scale
        self._radar_bad_since: float | None = None
        self._last: Health | None = None

    def judge(self, health: Health, now: float) -> Verdict:
        policy = self.sensing
        if not health.radar_ok:
            since = self._radar_bad_since = self._radar_bad_since or now
            grace = policy.radar_lost_after_s / self.time_scale
            if health.radar == "stale" and now - since < grace:
                health = Health("ok", health.camera)  # stale, not yet lost
        else:
            self._radar_bad_since = None
        before, self._last = self._last, health
        events: list[tuple[str, dict[str, Any]]] = []
        if before is None or before.radar_ok != health.radar_ok:
            if not health.radar_ok:
                events.append(("sensing.radar_lost", {"radar": health.radar,
                                                      "action": policy.radar_lost}))
            elif before is not None:
                events.append(("sensing.radar_back",
                               {"action": f"resume after {policy.resume_after_s:g} s"}))
        if before is None or before.camera_ok != health.camera_ok:
            if not health.camera_ok:
                events.append(("sensing.camera_lost", {
                    "action": policy.camera_lost,
                    "radar_only_width_m": self.radar_only_width_m}))
            elif before is not None:
                events.append(("sensing.camera_back", {"action": "fused obstacles again"}))
        if not health.radar_ok:
            return Verdict(f"radar {health.radar}", policy.radar_lost == "hold_for_operator",
                           tuple(events))
        if not health.camera_ok and policy.camera_lost != "radar_only":
            return Verdict("camera silent", policy.camera_lost == "hold_for_operator",
                           tuple(events))
        return Verdict(None, False, tuple(events))


class Sensing:
    """The radar reader, the camera and the fusion loop of one vehicle (module docstring)."""

    def __init__(self, config: VehicleConfig, *,
                 heartbeat: Callable[[], None] | None = None) -> None:
        """``heartbeat``: the fusion loop's, called every iteration (:class:`FusionLoop`)."""
        self.config = config
        r, s = config.radar, config.sensing
        self.radar = RadarReader(r.port, r.protocol, baud=r.baud, stale_after_s=r.stale_after_s)
        self.camera = Camera.from_config(config.camera)
        self.fusion = FusionLoop(
            self.camera, self.radar,
            params=FusionParams(warning_distance_m=config.avoidance.warning_distance_m,
                                fov=radar_fov(config), stale_after_s=r.stale_after_s),
            extrinsics=Extrinsics.from_config(config.mounting), camera_config=config.camera,
            contour=ContourParams.for_radar(r), camera_timeout_s=s.camera_timeout_s,
            radar_only_when_camera_silent=s.camera_lost == "radar_only",
            camera_fps=config.camera.fps, heartbeat=heartbeat)
        self._opened: list[Any] = []

    async def __aenter__(self) -> Sensing:
        await self.open()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.aclose()

    async def open(self) -> None:
        """Open the radar port and the camera, start the fusion loop; a sensor that cannot be
        opened raises (:class:`~avoidd.errors.SensorError` naming the port,
        :class:`~avoidd.errors.CameraError` the source) after the ones already open are
        closed."""
        try:
            await self.radar.open()
            self._opened.append(self.radar)
            await self.camera.open()
            self._opened.append(self.camera)
        except BaseException:
            await self.aclose()
            raise
        self.fusion.start()
        self._opened.append(self.fusion)
        log.info("sensing.open", radar=self.radar.port, protocol=self.radar.protocol,
                 camera=self.config.camera.source)

    async def aclose(self) -> None:
        """Stop the loop, then close the camera and the radar. Safe to call twice."""
        while self._opened:
            part = self._opened.pop()
            await part.aclose()

    def health(self) -> Health:
        radar = "lost" if not self.radar.connected else "stale" if self.radar.stale else "ok"
        return Health(radar, "ok" if self.fusion.camera_ok else "silent")

    async def wait_delivering(self, timeout: float = DELIVERING_TIMEOUT_S) -> None:
        """Until the radar is fresh and a camera frame has been processed;
        :class:`SensorsSilentError` naming the silent sensor after ``timeout``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while loop.time() < deadline:
            if not self.radar.stale and self.fusion.stats.frames > 0 and self.fusion.camera_ok:
                log.info("sensing.delivering", radar_frames=self.fusion.stats.radar_frames,
                         camera_frames=self.fusion.stats.frames)
                return
            await asyncio.sleep(0.05)
        silent = [name for name, ok in (
            (f"radar on {self.radar.port}", not self.radar.stale),
            (f"camera {self.config.camera.source}",
             self.fusion.stats.frames > 0 and self.fusion.camera_ok)) if not ok]
        msg = f"sensors not delivering within {timeout:g} s: {', '.join(silent)}"
        raise SensorsSilentError(msg)


def latency_origin(seen: list[float], decided: float | None) -> tuple[float | None, str]:
    """Where a manoeuvre's latency starts (:meth:`Perception.on_avoid_start`): the newest of
    the ``seen`` detection times *at or before the decision*, basis ``"detection"`` — the ones
    that came in while the detour was being planned did not trigger it, and counting them
    hid the planning time — or the decision itself, basis ``"map"``, when none is within
    :data:`IN_VIEW_S` of it."""
    before = [t for t in seen if decided is None or t <= decided]
    newest = max(before, default=None)
    if decided is not None and (newest is None or decided - newest > IN_VIEW_S):
        return decided, "map"
    return newest, "detection"


class Perception:
    """Tracker, pose history and sensor health for one :class:`SprayRun` (module docstring)."""

    def __init__(self, sensing: Sensing, vehicle: Vehicle, run: SprayRun, config: VehicleConfig,
                 *, time_scale: float = 1.0) -> None:
        self._sensing = sensing
        self._vehicle = vehicle
        self._run = run
        self._cfg = config
        self._frame: LocalFrame = run.route.frame
        self.history = PoseHistory()
        self.tracker = Tracker.from_vehicle(config)
        self._tasks = TaskOwner("perception", on_failure=self._failed)
        self._index: dict[int, int] = {}  # track id → the run's obstacle index
        # run index → its recent detections (frame times), newest last
        self._last_seen: dict[int, deque[float]] = {}
        self._t0 = time.monotonic()
        self._judge_health = SensorJudge(config.sensing,
                                         radar_only_width_m=config.tracker.radar_only_width_m,
                                         time_scale=time_scale)
        self._latencies: list[dict[str, Any]] = []
        self._pending: dict[str, Any] | None = None
        self._seen_t: float | None = None
        self._detection_t: float | None = None
        self._on_ground = 0
        self._tracks: dict[int, dict[str, Any]] = {}
        self.report: dict[str, Any] = run.metrics.perception
        speeds = [i.speed_mps for i in run.route.items] or [config.airframe.min_speed_mps]
        v = max(speeds)
        self.extract_within_m = min(config.radar.max_range_m,
                                    run.planning_horizon(v) + v * config.sensing.lead_s)

    async def __aenter__(self) -> Perception:
        self.start()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.aclose()

    def start(self) -> None:
        self._run.metrics.collectors.append(self._finish_report)
        self._sensing.fusion.set_warning_distance(self.extract_within_m)
        self._t0 = time.monotonic()
        self.report.update({"extract_within_m": round(self.extract_within_m, 2), "tracks": [],
                            "latencies": self._latencies, "sensor_events": []})
        log.info("perception.start", extract_within_m=round(self.extract_within_m, 2),
                 radar_lost=self._cfg.sensing.radar_lost,
                 camera_lost=self._cfg.sensing.camera_lost)
        self._tasks.spawn(self._poses(), "poses")
        self._tasks.spawn(self._detections(), "detections")
        self._tasks.spawn(self._watch_health(), "health")

    async def aclose(self) -> None:
        await self._tasks.aclose()
        self._finish_report()

    def _failed(self, exc: BaseException) -> None:
        # A perception task that dies leaves the run blind: it must not fly on.
        self._run.set_blind(f"perception failed: {exc!r}")

    def on_avoid_start(self, obstacles: tuple[int, ...], start: str) -> None:
        """The run's manoeuvre hook: planned, about to command (the stop, or offboard).

        The latency runs from the sensing that made the run act. When the run decided on the
        vehicle's motion alone (:attr:`SprayRun.trigger_pose_time`: the obstacle estimates
        unchanged since an evaluation that found nothing inside the horizon), from the receipt
        of the position that brought the obstacle inside (``basis = "motion"``; a detection
        that came in meanwhile moved no estimate, so it put nothing inside). Otherwise from
        the newest detection of the manoeuvre's obstacles before the decision
        (:func:`latency_origin`, ``basis = "detection"``), when it is at most
        :data:`IN_VIEW_S` older than the decision, else from the decision itself (``"map"``).
        Beside it, whatever the basis, ``detection_to_first_setpoint_s``: from that newest
        detection (the measure before the basis was told; a motion trigger's is longer when
        the obstacle's detections are sparse, at the edge of the field of view)."""
        seen = [t for i in obstacles for t in self._last_seen.get(i, ())]
        newest, basis = latency_origin(seen, self._run.trigger_time)
        self._detection_t = newest if basis == "detection" else None
        pose_t = self._run.trigger_pose_time
        if pose_t is not None:
            newest, basis = pose_t, "motion"
        self._seen_t = newest
        self._pending = {"start": start, "obstacles": list(obstacles), "basis": basis,
                         "sense_to_command_s": self._since(self._seen_t)}
        if start == "stop":  # the first avoidance command is the stop itself
            self._close_latency(None)

    def on_first_setpoint(self) -> None:
        """The first setpoint of a manoeuvre from motion has been handed to MAVSDK (the
        mode change to offboard is still to be commanded): ``sense_to_first_setpoint_s``."""
        if self._pending is not None:
            self._pending["sense_to_first_setpoint_s"] = self._since(self._seen_t)
            self._pending["detection_to_first_setpoint_s"] = self._since(self._detection_t)

    async def before_setpoint(self, index: int, _target: PositionNed) -> None:
        """The run's setpoint hook: the first setpoint of a manoeuvre from motion closes its
        latency (offboard is then running: the first setpoint was acknowledged)."""
        if index == 0 and self._pending is not None:
            self._close_latency(self._since(self._seen_t))

    @staticmethod
    def _since(t: float | None) -> float | None:
        return None if t is None else round(time.monotonic() - t, 4)

    def _close_latency(self, to_setpoint: float | None) -> None:
        entry = self._pending
        assert entry is not None
        self._pending = None
        entry["sense_to_setpoint_s"] = to_setpoint
        self._latencies.append(entry)
        log.info("perception.latency", **entry)

    # -- tasks ----------------------------------------------------------------------------------

    async def _poses(self) -> None:
        last: list[float | None] = [None]
        while True:
            try:
                state = await self._vehicle.wait_for(
                    lambda s: s.position_t_s is not None and s.position_t_s != last[0],
                    timeout=5.0, what="a position update")
            except FlightError as err:
                if err.result != "TIMEOUT":
                    raise
                continue  # no telemetry: the history goes stale and detections are refused
            last[0] = state.position_t_s
            self._add_pose(state)

    def _add_pose(self, state: VehicleState) -> None:
        pose = pose_from_state(state, self._frame)
        if pose is not None:
            self.history.add(pose)

    async def _detections(self) -> None:
        fusion = self._sensing.fusion
        while (obstacle := await fusion.get()) is not None:
            await self._detection(obstacle)

    async def _detection(self, obstacle: Obstacle) -> None:
        if not self._vehicle.state.in_air or self._run.state in CLIMB_AND_DESCENT:
            # Standing, climbing off or settling onto the ground: the radar looks along it,
            # and what it returns there is clutter (a ghost confirmed in the climb, 5 m from
            # the take-off point, once ended a run held); nothing is flown around then.
            self._on_ground += 1
            return
        for event in self.tracker.update(obstacle, self.history):
            match event:
                case Confirmed(track):
                    self._index[track.id] = len(self._run.obstacles)
                    await self._run.report_obstacle(track.north_m, track.east_m, track.width_m)
                    entry = {"track": track.id, "index": self._index[track.id],
                             "first_detected_s": round(track.first_t - self._t0, 3),
                             "confirmed_s": round(obstacle.t - self._t0, 3),
                             "confirmed_range_m": round(obstacle.range_m, 2),
                             "source_at_confirmation": obstacle.source}
                    self._tracks[track.id] = entry
                    self.report["tracks"].append(entry)
                    log.info("perception.confirmed", track=track.id,
                             index=self._index[track.id], north=round(track.north_m, 2),
                             east=round(track.east_m, 2), width=round(track.width_m, 2),
                             range_m=round(obstacle.range_m, 2), source=obstacle.source)
                case Updated(track):
                    await self._run.update_obstacle(self._index[track.id], track.north_m,
                                                    track.east_m, track.width_m)
                case Stale(track) | Reacquired(track):
                    log.debug("perception.track", kind=type(event).__name__, track=track.id)
                case Rejected(t, reason, detail):
                    log.debug("perception.rejected", t=t, reason=reason, detail=detail)
        track_id = self.tracker.last_track_id
        if track_id is not None and track_id in self._index:
            self._last_seen.setdefault(self._index[track_id],
                                       deque(maxlen=SEEN_KEPT)).append(obstacle.t)

    async def _watch_health(self) -> None:
        while True:
            self._judge(self._sensing.health(), time.monotonic())
            for event in self.tracker.tick(time.monotonic()):
                if isinstance(event, Stale | Reacquired):
                    log.debug("perception.track", kind=type(event).__name__,
                              track=event.track.id)
            await asyncio.sleep(HEALTH_PERIOD_S)

    def _judge(self, health: Health, now: float) -> None:
        verdict = self._judge_health.judge(health, now)
        for event, fields in verdict.events:
            self._sensor_event(event, **fields)
        self._run.set_blind(verdict.blind, for_operator=verdict.for_operator)

    def _sensor_event(self, event: str, **fields: Any) -> None:
        log.warning(event, run_state=self._run.state.value, **fields)
        self.report["sensor_events"].append(
            {"event": event, "t_s": round(time.monotonic() - self._t0, 3), **fields})

    def _finish_report(self) -> None:
        by_id = {t.id: t for t in self.tracker.confirmed}
        for track_id, entry in self._tracks.items():
            t = by_id.get(track_id)
            if t is not None:
                entry.update({"north_m": round(t.north_m, 3), "east_m": round(t.east_m, 3),
                              "width_m": round(t.width_m, 3), "width_source": t.width_source,
                              "hits": t.hits, "fused_hits": t.fused_hits,
                              "measured_hits": t.measured_hits, "wide_hits": t.wide_hits,
                              "wide": t.wide, "sigma_m": round(t.sigma_m, 3)})
        stats = self._sensing.fusion.stats
        self.report.update({
            "detections": self.tracker.detections, "rejected": dict(self.tracker.rejected),
            "ignored_on_ground": self._on_ground,
            "tentative_dropped": self.tracker.dropped_tentative,
            "fusion": {"frames": stats.frames, "radar_frames": stats.radar_frames,
                       "extracted": stats.extracted, "fused": stats.fused,
                       "radar_only": stats.radar_only, "secondary": stats.secondary,
                       "camera_silences": stats.camera_silences,
                       "extract_ms_mean": round(stats.extract_ms_mean, 2),
                       "extract_ms_max": round(stats.extract_ms_max, 2),
                       "reasons": dict(stats.reasons)},
            "radar": {"queue_dropped": self._sensing.radar.stats.queue_dropped,
                      "port_lost": self._sensing.radar.stats.port_lost,
                      "reopened": self._sensing.radar.stats.reopened},
        })


async def fly_field(vehicle_cfg: VehicleConfig, field_cfg: FieldConfig, url: str, *,
                    progress: Path | None = None, metrics: Path | None = None,
                    fresh: bool = False, time_scale: float = 1.0,
                    connect_timeout_s: float = 60.0) -> RunResult:
    """``avoidd run``: sensors up, vehicle connected, sensors delivering, then the run.

    Start order (each step logged): the route, the planning process
    (:class:`~avoidd.flight.planning_worker.PlanningWorker`), the sensors opened (a wrong port
    or source raises here, before anything flies), the vehicle connected, the sensors
    delivering. The perception is closed before the vehicle and the sensors, whatever happens.
    """
    route = plan_spray_route(field_cfg, vehicle_cfg)
    log.info("run.route_planned", field=route.field_name, rows=len(route.rows),
             items=len(route.items), spray_m=round(route.spray_length_m, 1))
    async with PlanningWorker() as planner, Sensing(vehicle_cfg) as sensing, \
            Vehicle.connect(url, timeout=connect_timeout_s) as vehicle:
        await sensing.wait_delivering()
        run, perception = new_run(sensing, vehicle, route, vehicle_cfg, field_cfg=field_cfg,
                                  progress=progress, metrics=metrics, fresh=fresh,
                                  time_scale=time_scale, planner=planner)
        async with perception:
            return await run.run()


def new_run(sensing: Sensing, vehicle: Vehicle, route: Route, vehicle_cfg: VehicleConfig, *,
            field_cfg: FieldConfig, progress: Path | None = None, metrics: Path | None = None,
            fresh: bool = False, time_scale: float = 1.0,
            on_avoid_start: Callable[[tuple[int, ...], str], None] | None = None,
            heartbeat: Callable[[], None] | None = None,
            planner: PlanningWorker | None = None,
            ) -> tuple[SprayRun, Perception]:
    """One :class:`SprayRun` and the :class:`Perception` that feeds it, wired together (the
    manoeuvre and setpoint hooks for the latency metrics); ``on_avoid_start`` is called too
    (``avoidd serve`` keeps the detour's start for its status); ``heartbeat`` is the flight
    loop's (:class:`SprayRun`); ``planner`` the planning process the run's detours are
    planned in (None: in threads). Start the perception (``async
    with``) around ``run.run()``."""
    perception: Perception | None = None

    async def hook(index: int, target: PositionNed) -> None:
        if perception is not None:
            await perception.before_setpoint(index, target)

    def first_setpoint() -> None:
        if perception is not None:
            perception.on_first_setpoint()

    def started(obstacles: tuple[int, ...], start: str) -> None:
        if perception is not None:
            perception.on_avoid_start(obstacles, start)
        if on_avoid_start is not None:
            on_avoid_start(obstacles, start)

    run = SprayRun(vehicle, route, vehicle_cfg, field_cfg=field_cfg, progress_path=progress,
                   metrics_path=metrics, fresh=fresh, time_scale=time_scale,
                   before_setpoint=hook, on_avoid_start=started, heartbeat=heartbeat,
                   on_first_setpoint=first_setpoint, planner=planner)
    perception = Perception(sensing, vehicle, run, vehicle_cfg, time_scale=time_scale)
    return run, perception


__all__ = [
    "DELIVERING_TIMEOUT_S",
    "HEALTH_PERIOD_S",
    "Health",
    "Perception",
    "RunState",
    "Sensing",
    "SensorJudge",
    "SensorsSilentError",
    "Verdict",
    "fly_field",
    "new_run",
    "radar_fov",
]
