"""The fusion loop's rate and CPU on real parts (§2.2.2): 90 Hz radar, 30 fps 1920×1080 camera.

A pty pair carries NRA24 frames from the simulator's encoder at 90 Hz; the camera replays an
MJPG file of rendered 1920×1080 column scenes at 30 fps through the real capture thread; the
real :class:`~avoidd.perception.loop.FusionLoop` pairs and extracts, its warning distance set
with :meth:`~avoidd.perception.loop.FusionLoop.set_warning_distance` as the daemon sets it.
Four cases, run one after the other in the same process:

* ``triggered``: the paper's column RANGE_M ahead, inside the warning distance, so every
  camera frame is decoded and extracted; the camera reads the MJPEG raw and the loop decodes
  what it extracts (:mod:`avoidd.sensors.camera`, "Raw MJPEG"), here at half resolution
  (:func:`~avoidd.perception.contour.reduction_for`: the column spans enough pixels);
* ``far``: ``triggered`` with the column FAR_RANGE_M ahead, still inside the warning distance,
  where it is too thin for half resolution: every frame decoded and searched at full
  resolution (the narrower window of a farther target makes the search cheaper, the decoding
  is the full frame's);
* ``beyond``: the radar target BEYOND_RANGE_M ahead, beyond the warning distance: no frame is
  extracted, so none is decoded;
* ``baseline``: ``triggered`` with the camera decoding every frame in its thread
  (``raw_mjpeg=False``), the path before raw reading: the reference the speed-up is a ratio
  of, measured in the same run rather than quoted from another day or machine.

Reported per case: camera frames processed per second (target ≥ 29.5 Hz), radar frames received
per second, extractions (per image reduction) and their time (decoding included), camera frames
dropped, and the process's CPU use (CPU seconds of all threads per wall second: 1.0 is one full
core; the radar writer of the pty is in the process too, a small part). Targets: the rate, and
the CPU use of ``triggered`` and of ``far`` under CPU_TARGET of one core. The clip is MJPG as
OpenCV's FFmpeg writer encodes it (``jpeg_kb``: its mean frame size, about 70 kB); the
simulator's camera streams quality 90 (several times larger, slower to decode).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import tempfile
import time
import tty
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import cv2

from avoidd.bench.scene import Column, radar_height, render
from avoidd.config.models import VehicleConfig
from avoidd.perception.contour import ContourParams
from avoidd.perception.loop import FusionLoop
from avoidd.perception.projection import Extrinsics
from avoidd.perception.timesync import FusionParams
from avoidd.sensors.camera import Camera
from avoidd.sensors.radar import FieldOfView, RadarReader, RadarTarget
from sitl.radar_encoder import nra24_cycle

RADAR_HZ = 90.0
CAMERA_FPS = 30.0
RANGE_M = 3.0
#: Inside the warning distance, beyond the range of half-resolution search (about 4.5 m).
FAR_RANGE_M = 7.0
BEYOND_RANGE_M = 12.0
#: Extraction range set on the loop, as the daemon sets its planning horizon; any value between
#: RANGE_M and BEYOND_RANGE_M gives the same two cases (extract every frame, or none).
WARNING_M = 8.0
TARGET_HZ = 29.5
#: The fusion issue's target: the triggered loop under 35 % of one core on this machine.
CPU_TARGET = 0.35
CASES = ("triggered", "far", "beyond", "baseline")


def write_clip(path: Path, vehicle: VehicleConfig, frames: int, body_height_m: float, *,
               seconds: float, range_m: float = RANGE_M) -> None:
    """``frames`` rendered scenes of the column ``range_m`` ahead, repeated in turn to fill
    ``seconds`` of 30 fps MJPG (rendering is slow, encoding is not; a clip longer than the run
    keeps the replay's rewind out of the measurement)."""
    extrinsics = Extrinsics.from_config(vehicle.mounting)
    cam = vehicle.camera
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), CAMERA_FPS,
                             (cam.width, cam.height))
    if not writer.isOpened():
        msg = f"OpenCV cannot write MJPG video to {path}"
        raise OSError(msg)
    try:
        images = [render(Column(range_m + 0.055), camera=cam, extrinsics=extrinsics,
                         radar_height_m=radar_height(vehicle.mounting, body_height_m),
                         seed=seed).image for seed in range(frames)]
        for k in range(max(frames, math.ceil(seconds * CAMERA_FPS))):
            writer.write(images[k % frames])
    finally:
        writer.release()


def _jpeg_kb(clip: Path) -> float:
    """The clip's mean JPEG frame size in kB (from its size and frame count)."""
    capture = cv2.VideoCapture(str(clip))
    try:
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        capture.release()
    return clip.stat().st_size / max(1, count) / 1e3


@contextlib.asynccontextmanager
async def _radar_on_pty(folder: Path, range_m: float) -> AsyncIterator[Path]:
    """A pty whose slave (reached through a link) receives NRA24 cycles at RADAR_HZ, with one
    target ``range_m`` ahead.

    The master is non-blocking and a cycle that does not fit in the pty's buffer is dropped,
    as a UART drops what nobody reads: a blocking write here would stop the event loop that
    the radar reader needs to drain the buffer (a deadlock on a loaded machine)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    link = folder / "radar"
    link.symlink_to(os.ttyname(slave))

    async def write() -> None:
        period = 1.0 / RADAR_HZ
        due = time.monotonic()
        frame = nra24_cycle([RadarTarget(range_m, 0.0)])
        while True:
            with contextlib.suppress(BlockingIOError):
                os.write(master, frame)
            due += period
            await asyncio.sleep(max(0.0, due - time.monotonic()))

    task = asyncio.create_task(write(), name="bench-radar-writer")
    try:
        yield link
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        os.close(master)
        os.close(slave)
        link.unlink()  # the next case links its own pty here


async def _measure(vehicle: VehicleConfig, clip: Path, folder: Path, seconds: float, *,
                   range_m: float, raw_mjpeg: bool) -> dict[str, Any]:
    params = FusionParams(warning_distance_m=vehicle.avoidance.warning_distance_m,
                          fov=FieldOfView(), stale_after_s=vehicle.radar.stale_after_s)
    async with (_radar_on_pty(folder, range_m) as link,
                RadarReader(str(link), "nra24", stale_after_s=vehicle.radar.stale_after_s)
                as radar,
                Camera(str(clip), loop=True, max_fps=CAMERA_FPS, raw_mjpeg=raw_mjpeg) as camera,
                FusionLoop(camera, radar, params=params,
                           extrinsics=Extrinsics.from_config(vehicle.mounting),
                           camera_config=vehicle.camera,
                           contour=ContourParams.for_radar(vehicle.radar)) as fusion):
        fusion.set_warning_distance(WARNING_M)
        await radar.wait_fresh()
        await asyncio.sleep(0.5)  # let the camera thread reach its pace
        s0 = fusion.stats
        frames0, radar0, extracted0 = s0.frames, s0.radar_frames, s0.extracted
        ms0, reasons0, reductions0 = s0.extract_ms_total, dict(s0.reasons), dict(s0.reductions)
        wall0, cpu0 = time.monotonic(), time.process_time()
        await asyncio.sleep(seconds)
        wall, cpu = time.monotonic() - wall0, time.process_time() - cpu0
        s = fusion.stats
        extracted = s.extracted - extracted0
        return {
            "seconds": wall,
            "radar_range_m": range_m,
            "warning_distance_m": fusion.params.warning_distance_m,
            "raw_mjpeg": camera.stats.raw,
            "camera_hz": (s.frames - frames0) / wall,
            "radar_hz": (s.radar_frames - radar0) / wall,
            "extractions": extracted,
            "extract_ms_mean": (s.extract_ms_total - ms0) / extracted if extracted else None,
            "extract_ms_max": s.extract_ms_max,
            "fused": s.fused,
            "reasons": {k: v - reasons0.get(k, 0) for k, v in s.reasons.items()},
            "reductions": {str(k): v - reductions0.get(k, 0) for k, v in s.reductions.items()
                           if v - reductions0.get(k, 0)},
            "jpeg_kb": _jpeg_kb(clip),
            "camera_dropped": camera.stats.dropped,
            "cpu_use": cpu / wall,
            "image": f"{vehicle.camera.width}x{vehicle.camera.height}",
            "radar_target_hz": RADAR_HZ,
            "camera_target_fps": CAMERA_FPS,
        }


def measure(vehicle: VehicleConfig, *, seconds: float = 5.0, clip_frames: int = 8,
            body_height_m: float = 1.0) -> dict[str, Any]:
    """Run the loop ``seconds`` in each case (module docstring) on freshly rendered frames.

    The triggered case's numbers are the document's top level (as before the cases); the
    cases are under ``"cases"``, and ``"cpu_ratio"`` is triggered over baseline CPU use."""
    with tempfile.TemporaryDirectory(prefix="avoidd-fusion-loop-") as tmp:
        folder = Path(tmp)
        clips = {r: folder / f"column-{r:g}m.avi" for r in (RANGE_M, FAR_RANGE_M)}
        for r, clip in clips.items():
            write_clip(clip, vehicle, clip_frames, body_height_m, seconds=seconds + 2.0,
                       range_m=r)
        # The beyond case replays the near clip: nothing of it is decoded.
        settings = {"triggered": (RANGE_M, RANGE_M, True),
                    "far": (FAR_RANGE_M, FAR_RANGE_M, True),
                    "beyond": (BEYOND_RANGE_M, RANGE_M, True),
                    "baseline": (RANGE_M, RANGE_M, False)}
        cases = {name: asyncio.run(_measure(vehicle, clips[c], folder, seconds, range_m=r,
                                            raw_mjpeg=raw))
                 for name, (r, c, raw) in settings.items()}
    triggered, baseline = cases["triggered"], cases["baseline"]
    return {**triggered, "cases": cases, "cpu_target": CPU_TARGET,
            "cpu_ratio": triggered["cpu_use"] / baseline["cpu_use"]}
