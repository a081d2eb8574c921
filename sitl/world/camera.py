"""The camera emulator: what the vehicle's camera sees from the vehicle's true pose (pure).

The paper's camera (Remote Sens. 2021, 13, 3364, Table 1: 1920×1080 at 30 fps; intrinsics M1 of
Table 3) is mounted ``H_c`` high and ``L_c`` forward of the body origin (§2.2.1 Eq. 4, values in
§3.1), turned by the vehicle file's ``camera_roll/pitch/yaw_deg``. :class:`CameraRenderer`
draws its frames with exactly that model — :func:`avoidd.perception.projection.scale_camera` of
the vehicle file's ``[camera]`` and :class:`~avoidd.perception.projection.Extrinsics` of its
``[mounting]`` — from the vehicle's **true** pose (:class:`Pose`: NED position of the body
origin, roll/pitch/yaw; :class:`sitl.world.pose.Pose`, shared with the radar emulator), so
that avoidd's projection of a radar target (Eq. 1–3) lands on the obstacle exactly where a
perfectly calibrated real camera would put it.

**Resolution.** Frames are rendered at ``width × height`` (default :data:`DEFAULT_SIZE`,
480×270: a quarter of 1920×1080 each way) with the intrinsics scaled accordingly
(``f' = f·s``, ``c' = (c + ½)·s − ½``; distortion coefficients unchanged). avoidd must then
be configured with the same scaled ``[camera]`` (:func:`camera_config`), as it would be for a
camera streaming a resized image.

**Method** (vectorised numpy, no per-pixel Python; the building blocks are those of the fusion
bench's renderer, :mod:`avoidd.bench.scene`, so both draw the same field, sky and shading):

* Once per renderer: every pixel's ray in the camera frame (:func:`~avoidd.bench.scene.
  pixel_grid`, undistorted through the lens model), the same on a grid 8× coarser for the sky,
  the field texture, the sun, the obstacle colours and a bank of sensor-noise frames.
* Per frame: the rays turned into the scene frame (``x`` east, ``y`` north, ``z`` up from the
  ground ``down = scene.ground_down_m``) by the camera's rotation (mounting × attitude); the
  **ground** plane intersected analytically, textured, its detail faded by pixel footprint
  and hazed with distance; the **sky** by elevation with clouds fixed in the world, on the
  coarse grid and resized; each obstacle **part** (the scene's vertical cylinders:
  :meth:`sitl.world.scene.Pole.parts`, :meth:`~sitl.world.scene.Tree.parts`) intersected
  analytically inside the pixel box its bounding box projects to, nearest surface first,
  shaded by a fixed sun (Lambert with ambient), textured per part (streaked concrete pole,
  bark, leafy canopy) and hazed; then a slight optical blur and sensor noise.

:meth:`CameraRenderer.render` gives the BGR ``uint8`` image for a pose; :meth:`CameraRenderer.
render_layers` adds the truth per pixel (sky, ground, obstacle index) for tests. Delivery to
``cv2.VideoCapture`` is :mod:`sitl.world.camera_server`; :class:`FrameClock` says when a frame
is due in simulated time (30 fps, Table 1).

Not modelled: shadows, motion blur and rolling shutter, exposure changes, lens vignetting.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from avoidd.bench.scene import (
    TEXEL_M,
    TILE_M,
    TILE_PX,
    Style,
    cylinder_hits,
    ground_fade,
    ground_tiles,
    lambert,
    periodic_noise,
    pixel_box,
    pixel_grid,
    sky_gradient,
    sky_palette,
    turn_rays,
)
from avoidd.config import load_vehicle
from avoidd.config.models import CameraConfig, MountingConfig
from avoidd.perception.projection import Extrinsics, normalised, scale_camera
from sitl.world.pose import Pose, body_to_ned
from sitl.world.scene import Cylinder, Part, Scene, shipped_scene

FloatArray = npt.NDArray[np.float64]
Image = npt.NDArray[np.uint8]

#: The default render size: a quarter of the paper's 1920×1080 each way (same aspect ratio).
DEFAULT_SIZE = (480, 270)

#: :attr:`Layers.labels` values: sky, ground, then obstacle ``i`` of the scene is ``2 + i``.
SKY, GROUND = 0, 1

_SKY_STEP = 8          # the sky is computed on a grid this many pixels apart and resized
_NOISE_FRAMES = 4      # sensor-noise frames drawn once and cycled
_NOISE_SIGMA = 3.0     # grey levels (the bench's 2–6 at 1080p, less after a 4× downscale)
_BLUR_SIGMA_PX = 0.6   # optics and the resize's antialiasing, at the render resolution
_CLOUD_HEIGHT_M = 800.0
_SMOOTH_STEP = 4       # the blurred field tile is kept at 1/4 of the texels

#: NED → the render's scene frame axes (east, north, up): the first two swapped, the third
#: negated (its own inverse).
_SWAP = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True, slots=True, eq=False)
class Layers:
    """A rendered frame and its truth: ``labels`` per pixel (:data:`SKY`, :data:`GROUND`, or
    ``2 + i`` for the scene's obstacle ``i``) and ``depth`` (camera depth ``Z_c`` in metres of
    what the pixel sees; ``inf`` for the sky), before blur and noise."""

    image: Image
    labels: npt.NDArray[np.uint8]
    depth: npt.NDArray[np.float32]


def ned_to_scene(points_ned: npt.ArrayLike, ground_down_m: float) -> FloatArray:
    """NED points ``(N, 3)`` → the render's scene frame (east, north, height above ground)."""
    p: FloatArray = np.asarray(points_ned, dtype=np.float64).reshape(-1, 3) @ _SWAP.T
    p[:, 2] += ground_down_m
    return p


def camera_config(camera: CameraConfig, width: int, height: int, source: str) -> CameraConfig:
    """The ``[camera]`` avoidd must be given for frames rendered at ``width × height`` and
    served at ``source``: the vehicle file's camera with its intrinsics scaled (Table 3's M1
    for the smaller image)."""
    return scale_camera(camera, width, height).model_copy(update={"source": source})


@dataclass(frozen=True, slots=True)
class _Material:
    """How a part looks: BGR albedo (0–1), texture contrast (fraction) and texel size (m)."""

    albedo: tuple[float, float, float]
    contrast: float
    texel_m: float


_MATERIALS: dict[Part, _Material] = {
    "pole": _Material((0.52, 0.53, 0.55), 0.06, 0.05),    # weathered concrete
    "trunk": _Material((0.20, 0.27, 0.36), 0.18, 0.03),   # bark
    "canopy": _Material((0.16, 0.40, 0.22), 0.35, 0.08),  # leaves
}


def _wrap(x: npt.NDArray[np.float32], period: float) -> npt.NDArray[np.float32]:
    """``x`` modulo ``period`` (``np.mod`` is several times slower on float32)."""
    p = np.float32(period)
    return np.asarray(x - np.floor(x / p) * p, dtype=np.float32)


class CameraRenderer:
    """Renders the camera's view of ``scene`` for any :class:`Pose`; see the module docstring.

    ``camera`` and ``mounting`` are the vehicle file's ``[camera]`` (at its calibrated
    resolution) and ``[mounting]``; ``width × height`` the render size (same aspect ratio);
    ``seed`` fixes the field texture, sky, sun and noise, so a seed and a pose always give the
    same image (the noise cycles through :data:`_NOISE_FRAMES` frames with the frame count).
    """

    def __init__(self, scene: Scene, camera: CameraConfig, mounting: MountingConfig, *,
                 width: int = DEFAULT_SIZE[0], height: int = DEFAULT_SIZE[1], seed: int = 0,
                 style: Style | None = None) -> None:
        self.scene = scene
        self.camera = scale_camera(camera, width, height)
        self.mounting = mounting
        self.extrinsics = Extrinsics.from_config(mounting)
        self._t_c = mounting.camera_translation_m
        st = style if style is not None else Style()
        rng = np.random.default_rng(seed)
        self._xn, self._yn = pixel_grid(self.camera)
        # The cone holding every pixel ray, for culling parts beside or behind the camera
        # (pixel_box must test the whole image for a part straddling the camera plane).
        self._cone = (float(self._xn.min()), float(self._xn.max()),
                      float(self._yn.min()), float(self._yn.max()))
        # The sky grid: pixel centres that cv2.resize (INTER_LINEAR) maps the coarse image to.
        w, h = width, height
        sw, sh = -(-w // _SKY_STEP), -(-h // _SKY_STEP)
        su = (np.arange(sw) + 0.5) * (w / sw) - 0.5
        sv = (np.arange(sh) + 0.5) * (h / sh) - 0.5
        uu, vv = np.meshgrid(su, sv)
        xy = normalised(np.stack([uu.ravel(), vv.ravel()], axis=-1), self.camera)
        self._sky_xn = xy[:, 0].reshape(sh, sw).astype(np.float32)
        self._sky_yn = xy[:, 1].reshape(sh, sw).astype(np.float32)
        self._horizon, self._zenith = sky_palette(rng)
        self._horizon_image = np.empty((h, w, 3), dtype=np.float32)
        self._horizon_image[:] = self._horizon
        tiles = ground_tiles(rng, st)
        self._fine = np.clip(np.rint(tiles.fine), 0, 255).astype(np.uint8)
        # The blurred tile (6-texel Gaussian) loses nothing at a quarter of the texels.
        self._smooth = cv2.resize(tiles.smooth, (TILE_PX // _SMOOTH_STEP,) * 2,
                                  interpolation=cv2.INTER_AREA)
        self._clouds = periodic_noise(rng, 64, 3.0).astype(np.float32)
        sun_az = rng.uniform(0.0, 2 * math.pi)
        sun_el = math.radians(rng.uniform(*st.sun_elevation_deg))
        self._sun = np.array([math.cos(sun_el) * math.sin(sun_az),
                              math.cos(sun_el) * math.cos(sun_az), math.sin(sun_el)])
        self._part_texture = periodic_noise(rng, 128, 1.2).astype(np.float32)
        self._noise = (rng.standard_normal((_NOISE_FRAMES, h, w, 3)).astype(np.float32)
                       * np.float32(_NOISE_SIGMA) + np.float32(0.5))  # +0.5: round on the cast
        self._parts: list[tuple[int, Cylinder]] = [
            (i, cyl) for i, obstacle in enumerate(scene.obstacles) for cyl in obstacle.parts()]
        self.frames = 0

    # -- geometry ------------------------------------------------------------------------------

    def camera_pose(self, pose: Pose) -> tuple[FloatArray, FloatArray]:
        """``(R, origin)``: ``R`` takes scene-frame vectors to the OpenCV camera frame (M2's
        rotation of Eq. 3 composed with the vehicle's attitude), ``origin`` is the camera
        centre in the scene frame (the body origin plus ``R_body·T_c``, Eq. 4)."""
        r_ned_body = body_to_ned(pose)
        r_scene_body = _SWAP @ r_ned_body
        body = ned_to_scene((pose.north_m, pose.east_m, pose.down_m),
                            self.scene.ground_down_m)[0]
        origin = body + r_scene_body @ self._t_c
        rotation = self.extrinsics.rotation @ r_scene_body.T
        return np.asarray(rotation), np.asarray(origin)

    # -- rendering -----------------------------------------------------------------------------

    def render(self, pose: Pose) -> Image:
        """The BGR ``uint8`` frame the camera sees from ``pose``."""
        return self.render_layers(pose).image

    def render_layers(self, pose: Pose) -> Layers:
        """The frame and its per-pixel truth (:class:`Layers`)."""
        rot, origin = self.camera_pose(pose)
        cam = self.camera
        w, h = cam.width, cam.height
        ox, oy, oz = (float(v) for v in origin)
        dx, dy, dz = turn_rays(self._xn, self._yn, rot)

        # Sky, on the coarse grid: gradient by elevation, clouds on a plane high above.
        sdx, sdy, sdz = turn_rays(self._sky_xn, self._sky_yn, rot)
        s_across = np.sqrt(sdx * sdx + sdy * sdy)
        s_length = np.sqrt(s_across * s_across + sdz * sdz)
        sky = sky_gradient(sdz, s_length, self._horizon, self._zenith)
        up = np.maximum(sdz, np.float32(1e-3))
        k = np.float32(_CLOUD_HEIGHT_M / 40.0) / up  # cloud texels (40 m) along the ray
        cloud = cv2.remap(self._clouds, _wrap(np.float32(ox / 40.0) + k * sdx, 64),
                          _wrap(np.float32(oy / 40.0) + k * sdy, 64), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_WRAP)
        fade = np.clip(sdz / s_length / np.float32(0.15), 0, 1)
        sky = sky + (np.float32(6.0) * cloud * fade)[..., None]
        img = cv2.resize(sky, (w, h), interpolation=cv2.INTER_LINEAR)

        # Ground, wherever a ray points down and the camera is above the ground: the texture
        # sampled per pixel (only from the first row holding ground down: not the sky's), its
        # footprint fade and haze (smooth) on the coarse grid.
        below = dz < np.float32(-1e-6)
        rows = np.flatnonzero(below.any(axis=1))
        if oz > 0 and rows.size:
            r0 = int(rows[0])
            ndz = np.minimum(dz[r0:], np.float32(-1e-6))
            s = np.float32(oz) / -ndz
            # Texel coordinates wrapped into one period: remap is slow far outside the tile.
            tx = _wrap(np.float32((ox % TILE_M) / TEXEL_M)
                       + s * (dx[r0:] / np.float32(TEXEL_M)), TILE_PX)
            ty = _wrap(np.float32((oy % TILE_M) / TEXEL_M)
                       + s * (dy[r0:] / np.float32(TEXEL_M)), TILE_PX)
            maps = cv2.convertMaps(tx, ty, cv2.CV_16SC2)
            fine = np.asarray(cv2.remap(self._fine, maps[0], maps[1], cv2.INTER_LINEAR,
                                        borderMode=cv2.BORDER_WRAP), dtype=np.float32)
            coarse = cv2.remap(self._smooth, tx * np.float32(1 / _SMOOTH_STEP),
                               ty * np.float32(1 / _SMOOTH_STEP), cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_WRAP)
            sndz = np.minimum(sdz, np.float32(-1e-6))
            fade_c, haze_c = ground_fade(np.float32(oz) / -sndz, s_length, s_across, sndz,
                                         cam.fy)
            detail = cv2.resize(fade_c[..., 0], (w, h), interpolation=cv2.INTER_LINEAR)[r0:]
            haze = cv2.resize(haze_c[..., 0], (w, h), interpolation=cv2.INTER_LINEAR)[r0:]
            # avoidd.bench.scene.ground_mix, with OpenCV's per-pixel blend (3× faster).
            ground = cv2.blendLinear(fine, coarse, detail, 1 - detail)
            ground = cv2.blendLinear(ground, self._horizon_image[r0:], 1 - haze, haze)
            labels = below.astype(np.uint8)  # GROUND where below, SKY elsewhere
            cv2.copyTo(ground, labels[r0:], img[r0:])
            depth = np.full((h, w), np.inf, dtype=np.float32)
            depth[r0:] = np.where(below[r0:], s, np.float32(np.inf))
        else:
            labels = np.zeros((h, w), dtype=np.uint8)
            depth = np.full((h, w), np.inf, dtype=np.float32)

        # Obstacles, part by part inside their projected boxes, nearest surface wins.
        for index, cyl in self._parts:
            self._draw_part(index, cyl, rot, origin, (dx, dy, dz), img, labels, depth)

        frame = cv2.GaussianBlur(img, (0, 0), _BLUR_SIGMA_PX)
        frame += self._noise[self.frames % _NOISE_FRAMES]
        self.frames += 1
        np.clip(frame, 0, 255, out=frame)
        return Layers(frame.astype(np.uint8), labels, depth)

    def _may_see(self, corners: FloatArray) -> bool:
        """False when the box of ``corners`` (camera frame) lies wholly outside one face of
        the cone of pixel rays (``x ≥ x_min·z`` …, or behind the camera): no ray can hit it.
        Exact for a convex box, so nothing visible is culled; it saves the whole-image ray
        test for a part beside the camera (e.g. standing at the home facing away)."""
        x, y, z = corners[:, 0], corners[:, 1], corners[:, 2]
        x_min, x_max, y_min, y_max = self._cone
        return not (bool((z <= 0).all()) or bool((x < x_min * z).all())
                    or bool((x > x_max * z).all()) or bool((y < y_min * z).all())
                    or bool((y > y_max * z).all()))

    def _draw_part(self, index: int, cyl: Cylinder, rot: FloatArray, origin: FloatArray,
                   rays: tuple[npt.NDArray[np.float32], ...], img: npt.NDArray[np.float32],
                   labels: npt.NDArray[np.uint8], depth: npt.NDArray[np.float32]) -> None:
        r = cyl.radius
        corners = np.array([(cyl.east + sx * r, cyl.north + sy * r, z)
                            for sx in (-1, 1) for sy in (-1, 1)
                            for z in (cyl.bottom_up, cyl.top_up)])
        in_camera = (corners - origin) @ rot.T
        if not self._may_see(in_camera):
            return
        x0, y0, x1, y1 = pixel_box(in_camera, self.camera, margin=2)
        if x0 >= x1 or y0 >= y1:
            return
        d = np.stack([c[y0:y1, x0:x1].astype(np.float64).ravel() for c in rays], axis=-1)
        s_hit, normal = cylinder_hits(origin, d, (cyl.east, cyl.north), r, cyl.bottom_up,
                                      cyl.top_up)
        region_depth = depth[y0:y1, x0:x1]
        hit = (s_hit < region_depth.ravel()).reshape(y1 - y0, x1 - x0)
        if not hit.any():
            return
        flat = hit.ravel()
        s = s_hit[flat]
        p = origin + s[:, None] * d[flat]
        material = _MATERIALS[cyl.part]
        # Texture coordinates on the surface: around the axis (arc length) and up.
        arc = np.arctan2(p[:, 0] - cyl.east, p[:, 1] - cyl.north) * r
        tu = (np.floor(arc / material.texel_m).astype(np.int64) + 7 * index) % 128
        if cyl.part == "pole":  # vertical streaks of a cast or weathered pole
            tv = np.zeros_like(tu)
        else:
            tv = np.floor(p[:, 2] / material.texel_m).astype(np.int64) % 128
        texture = 1.0 + material.contrast * self._part_texture[tv, tu]
        shade = lambert(normal[flat], self._sun) * texture
        colour = 255.0 * np.asarray(material.albedo)[None, :] * shade[:, None]
        haze = 1 - np.exp(-s * np.hypot(d[flat, 0], d[flat, 1]) / 60.0)
        colour += (self._horizon[None, :] - colour) * haze[:, None]
        img[y0:y1, x0:x1][hit] = colour
        labels[y0:y1, x0:x1][hit] = 2 + index
        region_depth[hit] = s


@dataclass(slots=True)
class FrameClock:
    """When the next frame is due in simulated time, at ``fps`` (Table 1: 30 fps).

    :meth:`due` is asked with the current simulated time and answers whether a frame is due
    now. Frames fall on the grid ``t0 + k/fps``; when the caller falls behind (rendering slower
    than the simulation), the missed grid points are skipped, counted in :attr:`skipped`, and
    the next frame is the newest one: a late camera delivers fewer frames, never old ones.
    """

    fps: float
    next_t: float | None = None
    frames: int = 0
    skipped: int = 0

    def __post_init__(self) -> None:
        if not (self.fps > 0 and math.isfinite(self.fps)):
            msg = f"fps must be positive, got {self.fps!r}"
            raise ValueError(msg)

    def due(self, t_sim: float) -> bool:
        """True when a frame is due at ``t_sim`` (then the next one is scheduled)."""
        period = 1.0 / self.fps
        if self.next_t is None:
            self.next_t = t_sim
        if t_sim < self.next_t:
            return False
        behind = math.floor((t_sim - self.next_t) / period)
        self.skipped += behind
        self.next_t += (behind + 1) * period
        self.frames += 1
        return True


def bench(renderer: CameraRenderer, poses: list[Pose], *, quality: int = 90, repeats: int = 3
          ) -> dict[str, float]:
    """Wall and CPU (this process, all threads) seconds per frame to render each pose and to
    JPEG-encode it as :class:`~sitl.world.camera_server.MjpegServer` does: the best of
    ``repeats`` passes (other processes on the machine only ever slow a pass down)."""
    renderer.render(poses[0])  # warm caches
    best: dict[str, float] = {}
    for _ in range(repeats):
        wall0, cpu0 = time.perf_counter(), time.process_time()
        images = [renderer.render(p) for p in poses]
        wall1, cpu1 = time.perf_counter(), time.process_time()
        for image in images:
            cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        wall2, cpu2 = time.perf_counter(), time.process_time()
        n = len(poses)
        this = {"render_wall_s": (wall1 - wall0) / n, "render_cpu_s": (cpu1 - cpu0) / n,
                "encode_wall_s": (wall2 - wall1) / n, "encode_cpu_s": (cpu2 - cpu1) / n}
        best = {k: min(v, best.get(k, math.inf)) for k, v in this.items()}
    return best


def main(argv: list[str] | None = None) -> int:
    """``python -m sitl.world.camera``: render time per frame along a Scenario C approach."""
    parser = argparse.ArgumentParser(prog="python -m sitl.world.camera", description=main.__doc__)
    parser.add_argument("--vehicle", type=Path, default=Path("configs/vehicle.toml"))
    parser.add_argument("--scene", default="C", help="shipped scene A, B or C (default C)")
    parser.add_argument("--size", action="append", default=None,
                        help="WxH, repeatable (default 480x270 and 640x360)")
    parser.add_argument("--frames", type=int, default=90)
    parser.add_argument("--fps", type=float, default=None, help="default: the vehicle file's")
    parser.add_argument("--save", type=Path, default=None, help="write the last frame (PNG)")
    parser.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads")
    args = parser.parse_args(argv)
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    vehicle = load_vehicle(args.vehicle)
    scene = shipped_scene(args.scene, ground_down_m=vehicle.mounting.h_u_m)
    fps = args.fps or vehicle.camera.fps
    # Flying west at 2 m at 2 m/s from 15 m short of the first obstacle, tilted as in a row.
    poses = [Pose(0.0, -15.0 - 2.0 * k / fps, -2.0, yaw_rad=-math.pi / 2, pitch_rad=-0.05,
                  roll_rad=0.01) for k in range(args.frames)]
    print(f"cv2 threads {cv2.getNumThreads()}, {args.frames} frames of scene {scene.name} "
          f"from 15 m, {fps:g} fps in simulated time; best of 3 passes")
    for size in args.size or ["480x270", "640x360"]:
        w, h = (int(v) for v in size.lower().split("x"))
        renderer = CameraRenderer(scene, vehicle.camera, vehicle.mounting, width=w, height=h)
        t = bench(renderer, poses)
        per_frame = t["render_cpu_s"] + t["encode_cpu_s"]
        print(f"{w}x{h}: render {1e3 * t['render_wall_s']:5.1f} ms wall "
              f"{1e3 * t['render_cpu_s']:5.1f} ms CPU, JPEG {1e3 * t['encode_wall_s']:4.1f} ms "
              f"wall {1e3 * t['encode_cpu_s']:4.1f} ms CPU per frame: {fps:g} fps simulated "
              f"keeps up to {1 / (fps * per_frame):4.1f}x real time on one free core")
        if args.save is not None:
            cv2.imwrite(str(args.save.with_stem(f"{args.save.stem}_{w}x{h}")),
                        renderer.render(poses[-1]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
