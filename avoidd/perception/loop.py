"""The fusion loop (§2.2.2): camera-rate pairing of frames with radar, obstacles out.

The paper's time-fusion model has a radar thread, a camera thread and a processing thread joined
by a buffer queue, triggered at the camera's 30 Hz. Here the two acquisition threads are the
sensors' own (:class:`~avoidd.sensors.radar.RadarReader` on the event loop's reader,
:class:`~avoidd.sensors.camera.Camera` in its capture thread); this loop is the processing side::

    async with FusionLoop(camera, radar, params=..., extrinsics=..., camera_config=...) as fusion:
        async for obstacle in fusion:
            ...

* One task moves radar frames into a :class:`~avoidd.perception.timesync.RadarHistory`.
* One task waits for each new camera frame, asks :func:`~avoidd.perception.timesync.decide`
  whether it pairs and triggers, and if so runs contour extraction (§2.3) in a worker thread —
  it is CPU work of several milliseconds, which must not stall the event loop. Only what the
  extraction needs is decoded: the JPEG's luma, at half size while the thinnest obstacle
  looked for still spans enough pixels at the target's range (about 4.5 m with the paper's
  camera; :func:`~avoidd.perception.contour.reduction_for`), at full size beyond. A frame that
  arrives while one is being extracted waits in the camera's one-frame slot (older ones are
  dropped there, and counted), so the loop always works on the newest image.
* Obstacles go to a bounded queue that drops the oldest (iterate the loop or ``await get()``),
  and to :attr:`latest`.
* Sensor health is watched, not hidden: a camera that delivers nothing for
  ``camera_timeout_s`` logs ``fusion.camera_silent`` (and ``fusion.camera_back`` when frames
  return); stale radar shows in :attr:`stats` and in the radar reader's own ``radar.stale``
  events. :attr:`healthy` is what a supervisor checks before trusting "no obstacle".
* **Camera silent → radar only** (``radar_only_when_camera_silent``, the default): while no frame
  comes, the loop wakes at the camera's nominal period and turns the nearest radar target
  inside the warning distance into a ``"radar_only"`` obstacle
  (:func:`~avoidd.perception.contour.radar_only_obstacle`: the radar's point, the fallback
  size), stamped with that radar frame's time, so the tracker still sees the obstacle and
  gives it its conservative width. The first ``camera_timeout_s`` of the silence has no
  obstacles (the camera might only be late); :attr:`camera_ok` says which mode the loop is in.
* **Every target in reach.** The contour is extracted for the nearest target inside the
  warning distance only (§2.2.2); every other target of a paired frame inside the radar's field
  of view and range (``params.fov``) goes out as a ``"radar_only"`` obstacle
  (``stats.secondary``; no pixels are touched for it). So an obstacle is tracked from its first
  return at the radar's 30 m, the one behind another (Scenario C's tree 9 m behind the pole)
  too, and the camera measures each once it is the nearest inside the warning distance.

* **Heartbeat** (``heartbeat``, for the systemd watchdog, :mod:`avoidd.watchdog`): called at
  the top of every iteration of the processing task, a frame processed or a wait for one timed
  out. The wait is bounded (``camera_timeout_s``, then the camera's period), so an unplugged
  camera keeps it beating: a silent sensor is a degraded daemon, not a dead one.
* **OpenCV on one thread** (``opencv_threads=1``, the default). OpenCV's thread count is
  process-wide, and this loop is the process's only heavy OpenCV user. Its pool's workers spin
  between the short parallel jobs of one extraction (blur, Canny and closing of a window of a
  few hundred thousand pixels): with the default pool the loop used 2–3 % of a core more at
  30 fps here, for no shorter extraction (three alternating runs of each in ``avoidd bench
  fusion``'s loop). The count is set on start and the previous one restored on close;
  ``None`` leaves OpenCV alone.

``aclose()`` cancels and awaits both tasks and ends iteration; it is safe to call twice.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field, replace
from types import TracebackType
from typing import Protocol

import cv2
import structlog

from avoidd._aio import DropOldestQueue, TaskOwner
from avoidd.config.models import CameraConfig
from avoidd.perception.contour import (
    ContourParams,
    extract_obstacle,
    radar_only_obstacle,
    reduction_for,
)
from avoidd.perception.obstacle import Obstacle
from avoidd.perception.projection import Extrinsics
from avoidd.perception.timesync import Decision, FusionParams, RadarHistory, decide
from avoidd.sensors.camera import CameraFrame, FrameDecodeError
from avoidd.sensors.radar.base import RadarFrame

log = structlog.get_logger()


class FrameSource(Protocol):
    """What the loop needs of a camera (:class:`avoidd.sensors.camera.Camera` has it)."""

    async def next_frame(self, timeout: float | None = ...) -> CameraFrame: ...


class RadarSource(Protocol):
    """What the loop needs of a radar (:class:`avoidd.sensors.radar.RadarReader` has it)."""

    def __aiter__(self) -> AsyncIterator[RadarFrame]: ...


@dataclass(slots=True)
class FusionStats:
    """Counters since the loop started. ``reasons`` counts each :class:`Decision` reason,
    ``reductions`` the extractions at each image reduction."""

    frames: int = 0
    radar_frames: int = 0
    extracted: int = 0
    fused: int = 0
    dropped_obstacles: int = 0
    camera_silences: int = 0
    radar_only: int = 0
    secondary: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    #: Extractions per image reduction (1: full resolution, 2: half; see ``_extract``).
    reductions: dict[int, int] = field(default_factory=dict)
    extract_ms_total: float = 0.0
    extract_ms_max: float = 0.0
    started: float = 0.0
    last_frame: float = 0.0

    @property
    def frame_rate_hz(self) -> float:
        """Camera frames processed per second since the first one."""
        span = self.last_frame - self.started
        return (self.frames - 1) / span if self.frames > 1 and span > 0 else 0.0

    @property
    def extract_ms_mean(self) -> float:
        return self.extract_ms_total / self.extracted if self.extracted else 0.0


def _no_beat() -> None:
    pass


class FusionLoop:
    """Pairs camera frames with radar frames and extracts obstacles; see the module docstring."""

    def __init__(
        self,
        camera: FrameSource,
        radar: RadarSource,
        *,
        params: FusionParams,
        extrinsics: Extrinsics,
        camera_config: CameraConfig,
        contour: ContourParams | None = None,
        camera_timeout_s: float = 0.5,
        radar_only_when_camera_silent: bool = True,
        camera_fps: float = 30.0,
        queue_size: int = 8,
        clock: Callable[[], float] = time.monotonic,
        heartbeat: Callable[[], None] | None = None,
        opencv_threads: int | None = 1,
    ) -> None:
        self._camera = camera
        self._radar = radar
        self._params = params
        self._extrinsics = extrinsics
        self._camera_config = camera_config
        self._camera_timeout_s = camera_timeout_s
        self._radar_only = radar_only_when_camera_silent
        self._radar_only_period_s = 1.0 / camera_fps
        self._contour_params = contour or ContourParams()
        self._clock = clock
        self._beat = heartbeat if heartbeat is not None else _no_beat
        self._opencv_threads = opencv_threads
        self._opencv_threads_before: int | None = None
        self._history = RadarHistory(horizon_s=max(1.0, 4 * params.stale_after_s))
        self._queue: DropOldestQueue[Obstacle] = DropOldestQueue(queue_size)
        self._tasks = TaskOwner("fusion")
        self._started = False
        self._closing: asyncio.Event | None = None
        self._camera_ok = True
        self.latest: Obstacle | None = None
        self.last_decision: Decision | None = None
        self.stats = FusionStats()

    async def __aenter__(self) -> FusionLoop:
        self.start()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.aclose()

    def start(self) -> None:
        """Start the two tasks (from inside the running loop)."""
        if self._started or self._closing is not None:
            msg = "FusionLoop is single-use: already started"
            raise RuntimeError(msg)
        self._started = True
        if self._opencv_threads is not None:
            self._opencv_threads_before = cv2.getNumThreads()
            cv2.setNumThreads(self._opencv_threads)
        self.stats.started = self._clock()
        self._tasks.spawn(self._feed_radar(), "radar")
        self._tasks.spawn(self._process(), "camera")

    async def aclose(self) -> None:
        """Cancel and await the tasks and end iteration. Safe to call again."""
        if self._closing is not None:
            await self._closing.wait()
            return
        self._closing = asyncio.Event()
        try:
            await self._tasks.aclose()
            self._queue.close()
        finally:
            if self._opencv_threads_before is not None:
                cv2.setNumThreads(self._opencv_threads_before)
            self._closing.set()

    @property
    def running(self) -> bool:
        """Both tasks (radar feed, processing) alive: the loop is not dead, whatever it sees."""
        return self._tasks.running == 2

    @property
    def healthy(self) -> bool:
        """Both tasks running, the camera delivering, and the last decision not starved of radar."""
        if self._tasks.running != 2 or not self._camera_ok:
            return False
        d = self.last_decision
        return d is None or d.reason not in ("no_radar", "stale")

    @property
    def params(self) -> FusionParams:
        return self._params

    def set_warning_distance(self, metres: float) -> None:
        """Extract (and range radar-only) obstacles from this far on: the flight side sets it
        from the speed it flies (:mod:`avoidd.service`)."""
        self._params = replace(self._params, warning_distance_m=metres)

    @property
    def camera_ok(self) -> bool:
        """False from ``camera_timeout_s`` without a frame until the next frame."""
        return self._camera_ok

    async def get(self) -> Obstacle | None:
        """The oldest queued obstacle, waiting for one; None once the loop is closed."""
        return await self._queue.get()

    def __aiter__(self) -> FusionLoop:
        return self

    async def __anext__(self) -> Obstacle:
        obstacle = await self._queue.get()
        if obstacle is None:
            raise StopAsyncIteration
        return obstacle

    async def _feed_radar(self) -> None:
        async for frame in self._radar:
            self._history.add(frame)
            self.stats.radar_frames += 1
        log.warning("fusion.radar_ended")

    async def _process(self) -> None:
        while True:
            self._beat()
            # Camera silent: wake at its nominal period and range the radar alone.
            timeout = self._camera_timeout_s if self._camera_ok else self._radar_only_period_s
            try:
                frame = await self._camera.next_frame(timeout=timeout)
            except TimeoutError:
                if self._camera_ok:
                    self._camera_ok = False
                    self.stats.camera_silences += 1
                    log.warning("fusion.camera_silent", timeout_s=self._camera_timeout_s,
                                action="radar-only obstacles" if self._radar_only else "none")
                if self._radar_only:
                    self._radar_only_step()
                continue
            if not self._camera_ok:
                self._camera_ok = True
                log.info("fusion.camera_back")
            now = self._clock()
            stats = self.stats
            stats.frames += 1
            if stats.frames == 1:
                stats.started = now
            stats.last_frame = now
            decision = decide(frame.t_rx, now, self._history, self._params)
            self.last_decision = decision
            stats.reasons[decision.reason] = stats.reasons.get(decision.reason, 0) + 1
            extracted = decision.extract and decision.target is not None
            if extracted:
                await self._extract(frame, decision)
            self._secondary(decision, extracted)

    def _secondary(self, decision: Decision, extracted: bool) -> None:
        """The paired frame's targets in the field of view that got no contour, as
        ``"radar_only"`` obstacles (module docstring, "Every target in reach")."""
        frame, nearest = decision.radar, decision.target
        if frame is None or nearest is None:
            return
        p = self._params
        for target in frame.targets:
            if (extracted and target is nearest) or not p.fov.contains(target):
                continue
            self.stats.secondary += 1
            self._emit(radar_only_obstacle(
                target.range_m, target.azimuth_rad, target.elevation_rad,
                extrinsics=self._extrinsics, params=self._contour_params, t=frame.t_rx))

    def _radar_only_step(self) -> None:
        """One camera period without a camera: the nearest radar target inside the warning
        distance becomes a ``"radar_only"`` obstacle at the radar frame's time."""
        now = self._clock()
        decision = decide(now, now, self._history, self._params)
        self.last_decision = decision
        reason = f"radar_only_{decision.reason}"
        self.stats.reasons[reason] = self.stats.reasons.get(reason, 0) + 1
        if not decision.extract or decision.target is None or decision.radar is None:
            return
        target = decision.target
        obstacle = radar_only_obstacle(
            target.range_m, target.azimuth_rad, target.elevation_rad,
            extrinsics=self._extrinsics, params=self._contour_params, t=decision.radar.t_rx)
        self.stats.radar_only += 1
        self._emit(obstacle)

    def _emit(self, obstacle: Obstacle) -> None:
        before = self._queue.dropped
        self._queue.put_nowait(obstacle)
        self.stats.dropped_obstacles += self._queue.dropped - before
        self.latest = obstacle

    async def _extract(self, frame: CameraFrame, decision: Decision) -> None:
        """Decode (when the frame came raw, see :mod:`avoidd.sensors.camera`) and extract in a
        worker thread. Only frames that get here are decoded: the decision before it needed
        the receipt time alone, so frames beyond the warning distance cost no decoding. The
        frame gives the greyscale the extraction uses (:meth:`CameraFrame.contour_image`), not
        the colour image it would throw away, at the reduction that still resolves the
        thinnest obstacle at the target's range
        (:func:`~avoidd.perception.contour.reduction_for`: half resolution for the near
        targets, full for the far; ``stats.reductions``); ``extract_ms`` counts decoding and
        extraction. A frame that does not decode is skipped (reason ``"undecodable"``), as a
        dropped one."""
        target = decision.target
        assert target is not None
        reduction = reduction_for(
            target.range_m, target.azimuth_rad, extrinsics=self._extrinsics,
            camera=self._camera_config, params=self._contour_params,
            elevation_rad=target.elevation_rad)

        def work() -> Obstacle:
            return extract_obstacle(
                frame.contour_image(reduction), target.range_m, target.azimuth_rad,
                extrinsics=self._extrinsics, camera=self._camera_config,
                params=self._contour_params, elevation_rad=target.elevation_rad, t=frame.t_rx,
                reduction=reduction)

        t0 = time.perf_counter()
        try:
            obstacle = await asyncio.to_thread(work)
        except FrameDecodeError as err:
            self.stats.reasons["undecodable"] = self.stats.reasons.get("undecodable", 0) + 1
            log.warning("fusion.frame_undecodable", seq=frame.seq, error=str(err))
            return
        ms = (time.perf_counter() - t0) * 1e3
        stats = self.stats
        stats.extracted += 1
        stats.reductions[reduction] = stats.reductions.get(reduction, 0) + 1
        stats.fused += obstacle.source == "fused"
        stats.extract_ms_total += ms
        stats.extract_ms_max = max(stats.extract_ms_max, ms)
        self._emit(obstacle)
        log.debug("fusion.obstacle", range_m=obstacle.range_m, source=obstacle.source,
                  width_m=obstacle.width_m, ms=round(ms, 2))
