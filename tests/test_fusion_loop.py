"""The fusion loop (§2.2.2) on real parts: a RadarReader on a pty fed by the NRA24 encoder at
90 Hz and a Camera replaying an MJPG file of rendered column frames at 30 fps."""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
import tty
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import replace
from pathlib import Path

import cv2
import pytest
from structlog.testing import capture_logs

from avoidd.bench.scene import Column, radar_height, render
from avoidd.config import load_vehicle
from avoidd.config.models import CameraConfig, VehicleConfig
from avoidd.perception.contour import ContourParams
from avoidd.perception.loop import FusionLoop
from avoidd.perception.projection import Extrinsics, scale_camera
from avoidd.perception.timesync import FusionParams
from avoidd.sensors.camera import Camera, CameraFrame
from avoidd.sensors.radar import PAPER_RADAR_FOV, RadarReader, RadarTarget
from sitl.radar_encoder import nra24_cycle
from tests.conftest import ROOT

W, H = 480, 270
RANGE_M = 3.0


@pytest.fixture(scope="module")
def vehicle() -> VehicleConfig:
    return load_vehicle(ROOT / "configs" / "vehicle.toml")


@pytest.fixture(scope="module")
def small_camera(vehicle: VehicleConfig) -> CameraConfig:
    return scale_camera(vehicle.camera, W, H)


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory, vehicle: VehicleConfig,
         small_camera: CameraConfig) -> Path:
    """Six rendered frames of the paper's column 3 m ahead, as an MJPG AVI."""
    path = tmp_path_factory.mktemp("fusion") / "column.avi"
    extrinsics = Extrinsics.from_config(vehicle.mounting)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0, (W, H))
    for seed in range(6):
        scene = render(Column(RANGE_M + 0.055), camera=small_camera, extrinsics=extrinsics,
                       radar_height_m=radar_height(vehicle.mounting, vehicle.mounting.h_u_m),
                       seed=seed)
        writer.write(scene.image)
    writer.release()
    return path


@pytest.fixture(scope="module")
def half_camera(vehicle: VehicleConfig) -> CameraConfig:
    return scale_camera(vehicle.camera, 2 * W, 2 * H)


@pytest.fixture(scope="module")
def half_clip(tmp_path_factory: pytest.TempPathFactory, vehicle: VehicleConfig,
              half_camera: CameraConfig) -> Path:
    """Three rendered 960×540 frames of the column 3 m ahead (24 px wide), as an MJPG AVI."""
    path = tmp_path_factory.mktemp("fusion-half") / "column.avi"
    extrinsics = Extrinsics.from_config(vehicle.mounting)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30.0,
                             (half_camera.width, half_camera.height))
    for seed in range(3):
        scene = render(Column(RANGE_M + 0.055), camera=half_camera, extrinsics=extrinsics,
                       radar_height_m=radar_height(vehicle.mounting, 1.0), seed=seed)
        writer.write(scene.image)
    writer.release()
    return path


@pytest.fixture
def pty_link(tmp_path: Path) -> Iterator[tuple[int, Path]]:
    """A pty reached through a link; its master is non-blocking (see :func:`radar_stream`)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    link = tmp_path / "radar"
    link.symlink_to(os.ttyname(slave))
    yield master, link
    os.close(master)
    os.close(slave)


@contextlib.asynccontextmanager
async def radar_stream(master: int, hz: float = 90.0) -> AsyncIterator[asyncio.Event]:
    """Write one NRA24 cycle with a target at RANGE_M every 1/hz s while the event is set.

    A cycle that does not fit in the pty's buffer is dropped, as a UART would drop it: a
    blocking write from this task would stop the event loop the reader drains it from."""
    running = asyncio.Event()
    running.set()

    async def write() -> None:
        period = 1.0 / hz
        next_t = time.monotonic()
        while True:
            await running.wait()
            with contextlib.suppress(BlockingIOError):
                os.write(master, nra24_cycle([RadarTarget(RANGE_M, 0.0)]))
            next_t = max(next_t + period, time.monotonic() - period)
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    task = asyncio.create_task(write())
    try:
        yield running
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def until(condition: Callable[[], bool], timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail("condition not reached in time")
        await asyncio.sleep(0.01)


def params(vehicle: VehicleConfig) -> FusionParams:
    return FusionParams(warning_distance_m=vehicle.avoidance.warning_distance_m + 0.5,
                        fov=PAPER_RADAR_FOV, stale_after_s=0.1)


class Recording:
    """A camera that remembers the frames it hands to the loop."""

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        self.frames: list[CameraFrame] = []

    async def next_frame(self, timeout: float | None = 1.0) -> CameraFrame:
        frame = await self.camera.next_frame(timeout=timeout)
        self.frames.append(frame)
        return frame


class TestFusionLoop:
    @pytest.mark.asyncio
    async def test_only_extracted_frames_are_decoded(self, vehicle: VehicleConfig,
                                                     small_camera: CameraConfig, clip: Path,
                                                     pty_link: tuple[int, Path]) -> None:
        """The MJPG clip is read raw: with the radar target beyond the warning distance no
        frame is decoded (but the first after the open, checked by the camera); inside it,
        every extracted frame is decoded once, and extraction still finds the column."""
        master, link = pty_link
        async with (radar_stream(master),
                    RadarReader(str(link), "nra24", stale_after_s=0.1) as radar,
                    Camera(str(clip), loop=True, max_fps=30.0) as camera):
            recording = Recording(camera)
            async with FusionLoop(recording, radar, params=params(vehicle),
                                  extrinsics=Extrinsics.from_config(vehicle.mounting),
                                  camera_config=small_camera) as fusion:
                fusion.set_warning_distance(RANGE_M - 1.0)
                await until(lambda: fusion.stats.reasons.get("beyond_warning", 0) >= 8)
                assert camera.stats.raw
                beyond = list(recording.frames)
                fusion.set_warning_distance(RANGE_M + 1.0)
                extracted = fusion.stats.extracted
                await until(lambda: fusion.stats.extracted >= extracted + 6)
                inside = recording.frames[len(beyond) + 1:-1]  # one each side may straddle
                latest = fusion.latest
        assert fusion.stats.extracted >= 6
        skipped = [f for f in beyond if f.seq > 1]
        assert skipped
        assert all(f.decodes == 0 for f in skipped)
        assert inside
        assert all(f.decodes == 1 for f in inside if f.seq > 1)
        assert latest is not None
        assert latest.source == "fused"
        assert latest.range_m == pytest.approx(RANGE_M)


    @pytest.mark.asyncio
    @pytest.mark.parametrize(("min_width_px", "reduction"), [(10.0, 2), (30.0, 1)])
    async def test_reduction_follows_the_column_width(
            self, vehicle: VehicleConfig, half_camera: CameraConfig, half_clip: Path,
            pty_link: tuple[int, Path], min_width_px: float, reduction: int) -> None:
        """The 0.11 m column 3 m ahead is 24 px wide: searched at half size while 12 half-size
        pixels are enough (reduced_min_width_px 10), at full size when they are not (30);
        either way each extracted frame is decoded once, and the column is found with its
        size and a box in the camera's full pixels."""
        master, link = pty_link
        contour = replace(ContourParams.for_radar(vehicle.radar),
                          reduced_min_width_px=min_width_px)
        async with (radar_stream(master),
                    RadarReader(str(link), "nra24", stale_after_s=0.1) as radar,
                    Camera(str(half_clip), loop=True, max_fps=30.0) as camera):
            recording = Recording(camera)
            async with FusionLoop(recording, radar, params=params(vehicle),
                                  extrinsics=Extrinsics.from_config(vehicle.mounting),
                                  camera_config=half_camera, contour=contour) as fusion:
                obstacles = [await asyncio.wait_for(fusion.get(), 5.0) for _ in range(6)]
                frames = list(recording.frames[1:-1])
        assert set(fusion.stats.reductions) == {reduction}
        assert fusion.stats.reductions[reduction] == fusion.stats.extracted
        assert all(f.decodes == 1 for f in frames if f.seq > 1)
        fused = [o for o in obstacles if o is not None and o.source == "fused"]
        assert len(fused) >= 4
        for o in fused:
            assert o.width_m == pytest.approx(0.11, abs=0.02)
            assert o.height_m == pytest.approx(2.1, rel=0.1)
            assert o.bbox_px is not None
            x0, y0, x1, y1 = o.bbox_px
            assert 0 <= x0 < x1 <= half_camera.width
            assert 0 <= y0 < y1 <= half_camera.height
            assert x1 - x0 == pytest.approx(24, abs=4)  # full-size pixels at either size

    @pytest.mark.asyncio
    async def test_obstacles_from_real_sensors(self, vehicle: VehicleConfig,
                                               small_camera: CameraConfig, clip: Path,
                                               pty_link: tuple[int, Path]) -> None:
        """Camera frames pair with 90 Hz radar, trigger inside the warning distance, and give
        the column fused with its metric size."""
        master, link = pty_link
        async with (radar_stream(master),
                    RadarReader(str(link), "nra24", stale_after_s=0.1) as radar,
                    Camera(str(clip), loop=True, max_fps=30.0) as camera,
                    FusionLoop(camera, radar, params=params(vehicle),
                               extrinsics=Extrinsics.from_config(vehicle.mounting),
                               camera_config=small_camera) as fusion):
            obstacles = [await asyncio.wait_for(fusion.get(), 5.0) for _ in range(6)]
            assert fusion.healthy
        assert all(o is not None for o in obstacles)
        fused = [o for o in obstacles if o is not None and o.source == "fused"]
        assert len(fused) >= 4
        for o in fused:
            assert o.range_m == pytest.approx(RANGE_M)
            assert 0.06 < o.width_m < 0.2
            assert 1.5 < o.height_m < 2.5
        assert fusion.stats.reasons.get("trigger", 0) >= 6
        assert fusion.stats.radar_frames > fusion.stats.frames

    @pytest.mark.asyncio
    async def test_stale_radar_stops_extraction(self, vehicle: VehicleConfig,
                                                small_camera: CameraConfig, clip: Path,
                                                pty_link: tuple[int, Path]) -> None:
        """When the radar goes quiet frames are counted stale, nothing is extracted and the
        loop reports itself unhealthy; when it resumes extraction resumes."""
        master, link = pty_link
        async with (radar_stream(master) as running,
                    RadarReader(str(link), "nra24", stale_after_s=0.1) as radar,
                    Camera(str(clip), loop=True, max_fps=30.0) as camera,
                    FusionLoop(camera, radar, params=params(vehicle),
                               extrinsics=Extrinsics.from_config(vehicle.mounting),
                               camera_config=small_camera) as fusion):
            await until(lambda: fusion.stats.extracted >= 2)
            running.clear()
            await until(lambda: fusion.stats.reasons.get("stale", 0) >= 3)
            assert not fusion.healthy
            extracted = fusion.stats.extracted
            await asyncio.sleep(0.2)
            assert fusion.stats.extracted <= extracted + 1  # one may have been under way
            running.set()
            await until(lambda: fusion.stats.extracted >= extracted + 3)
            assert fusion.healthy

    @pytest.mark.asyncio
    async def test_silent_camera_is_reported(self, vehicle: VehicleConfig,
                                             small_camera: CameraConfig, clip: Path,
                                             pty_link: tuple[int, Path]) -> None:
        """A camera that stops delivering (a file at its end, reopened after 1 s) is logged as
        silent and as back, and the loop is unhealthy meanwhile."""
        master, link = pty_link
        with capture_logs() as logs:
            async with (radar_stream(master),
                        RadarReader(str(link), "nra24", stale_after_s=0.1) as radar,
                        Camera(str(clip), loop=False, max_fps=30.0, reopen_min_s=1.0,
                               reopen_max_s=1.0) as camera,
                        FusionLoop(camera, radar, params=params(vehicle),
                                   extrinsics=Extrinsics.from_config(vehicle.mounting),
                                   camera_config=small_camera, camera_timeout_s=0.3) as fusion):
                await until(lambda: fusion.stats.camera_silences >= 1)
                assert not fusion.healthy
                assert not fusion.camera_ok
                # Meanwhile the radar alone ranges the column: radar-only obstacles.
                await until(lambda: fusion.stats.radar_only >= 3)
                ob = fusion.latest
                assert ob is not None
                assert ob.source == "radar_only"
                assert ob.bbox_px is None
                assert ob.range_m == pytest.approx(RANGE_M, abs=0.01)
                assert time.monotonic() - ob.t < 0.2  # stamped with a fresh radar frame
                frames = fusion.stats.frames
                await until(lambda: fusion.stats.frames > frames)
                assert fusion.healthy
                assert fusion.camera_ok
                radar_only = fusion.stats.radar_only
                await asyncio.sleep(0.2)
                assert fusion.stats.radar_only == radar_only  # fused again, not radar-only
        events = [e["event"] for e in logs]
        assert "fusion.camera_silent" in events
        assert events.index("fusion.camera_back") > events.index("fusion.camera_silent")

    @pytest.mark.asyncio
    async def test_close_twice(self, vehicle: VehicleConfig, small_camera: CameraConfig,
                               clip: Path, pty_link: tuple[int, Path]) -> None:
        """aclose() twice is fine, and iteration ends after it; OpenCV runs on one thread
        while the loop runs and gets its thread count back after it."""
        _master, link = pty_link
        before = cv2.getNumThreads()
        cv2.setNumThreads(2)
        try:
            async with (RadarReader(str(link), "nra24") as radar,
                        Camera(str(clip), loop=True, max_fps=30.0) as camera):
                fusion = FusionLoop(camera, radar, params=params(vehicle),
                                    extrinsics=Extrinsics.from_config(vehicle.mounting),
                                    camera_config=small_camera)
                fusion.start()
                assert cv2.getNumThreads() == 1
                await fusion.aclose()
                assert cv2.getNumThreads() == 2
                await fusion.aclose()
                assert [o async for o in fusion] == []
                with pytest.raises(RuntimeError, match="single-use"):
                    fusion.start()
        finally:
            cv2.setNumThreads(before)
