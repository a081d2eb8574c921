"""Spatial fusion of the radar and the camera (§2.2.1, Eq. 1–4): radar polar → camera → pixel.

Frames (all right-handed, metres):

* **body** (Figure 2a): origin at the flight-controller mount, ``X`` right, ``Y`` to the nose,
  ``Z`` up.
* **radar** (Figure 2b): origin at the radar, axes parallel to the body's (the paper mounts the
  radar on the tank with its ``YOZ`` plane in the body's). A target ``(R, α, ε)`` — range,
  azimuth positive to the right (``+X``), elevation positive up — is at
  ``(R cos ε sin α, R cos ε cos α, R sin ε)``; see :func:`radar_to_cartesian`.
* **camera** (OpenCV, Figure 2c): origin at the camera, ``x`` right, ``y`` down, ``z`` along the
  optical axis. ``Z_c`` of Eq. 2–3 is this ``z``: the *depth*, not the range.
* **pixel** (Figure 2e): ``(u, v)``, ``u`` to the right, ``v`` down, in OpenCV's convention:
  the pixel in column ``i`` and row ``j`` has its centre at ``(i, j)``.

**What ``z_w = −H_r`` in Eq. 1 means, and what is used here.** The paper puts the world origin
"at the centre of the obstacle" and writes the obstacle point as ``(R sin α, R cos α, −H_r)``
relative to the radar: that is the obstacle's *foot*, the point on the ground ``H_r`` below the
radar's horizontal plane, with ``R`` taken as the horizontal distance. It holds only while the
vehicle stands on level ground (as in §3.1, where ``H_r`` was measured) and the obstacle stands
on that ground; in flight the ground is ``H_r`` plus the altitude gained below the radar, and a
level camera at 2 m altitude does not even see the foot of a pole 3 m away (it is 32° down, the
camera's half view is 22°). What the radar measures is the reflecting point *in its beam*: at the
measured elevation if the sensor gives one, otherwise on its boresight plane (``ε = 0``). That
point is on the obstacle whatever the altitude and whether or not the obstacle touches the
ground, so it is the one projected into the image to seed the contour search
(:func:`radar_to_cartesian`). Eq. 1 literally is :func:`ground_point`, for a caller that knows
the ground height (the scene renderer, a check against the paper's geometry).

**Extrinsics (M2 of Eq. 3).** Eq. 4 gives ``T = T_r − T_c = [0, L_r − L_c, H_r − H_c]``, the
radar origin seen from the camera origin *along the body axes* (the paper's ``[0, 130, −280]``
mm). With the camera's mounting rotation ``R_bc`` (camera-mount axes → body axes) and the fixed
axis change ``C`` from body-style axes (right, forward, up) to OpenCV's (right, down, forward),
a radar point ``p`` is at ``C · R_bcᵀ · (p + T)`` in the camera frame, so
``M2 = [R | t]`` with ``R = C·R_bcᵀ`` and ``t = R·T``. The paper reports no camera rotation
("the YOZ planes ... were located in the same plane"); ``R_bc`` comes from the configured
roll/pitch/yaw, composed as yaw, then pitch, then roll about the turned axes
(``R_bc = Rz(−yaw)·Rx(pitch)·Ry(roll)``): **yaw > 0 turns the optical axis to the right**
(the same sense as the radar azimuth), **pitch > 0 tilts it up**, **roll > 0 lowers the
camera's right side** (clockwise seen from behind).

**Intrinsics (M1, Table 3).** ``u = f_x·x/z + c_x``, ``v = f_y·y/z + c_y``; when the configured
distortion has any non-zero coefficient, :func:`cv2.projectPoints` applies it (and
:func:`cv2.undistortPoints` removes it on the way back).

**Sizes (§2.3).** A length of ``w`` pixels across an object at depth ``Z`` is ``w·Z/f_x``
metres, a height of ``h`` pixels ``h·Z/f_y`` (:func:`metric_size`).

Everything here is pure numpy (OpenCV only for distortion) and works on arrays of points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from avoidd.config.models import CameraConfig, MountingConfig

FloatArray = npt.NDArray[np.float64]
ArrayLike = npt.ArrayLike

#: Body-style axes (right, forward, up) → OpenCV camera axes (right, down, forward).
AXES_BODY_TO_OPENCV: FloatArray = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
AXES_BODY_TO_OPENCV.setflags(write=False)


def _rot_x(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mount_rotation(roll_deg: float, pitch_deg: float, yaw_deg: float) -> FloatArray:
    """``R_bc``: camera-mount axes → body axes (see the module docstring for the senses)."""
    return (_rot_z(-math.radians(yaw_deg)) @ _rot_x(math.radians(pitch_deg))
            @ _rot_y(math.radians(roll_deg)))


@dataclass(frozen=True, slots=True, eq=False)
class Extrinsics:
    """M2 of Eq. 3: ``p_camera = rotation @ p_radar + translation`` (OpenCV camera frame).

    ``radar_in_body_m`` is ``T_r`` of Eq. 4, the radar origin in the body frame, used to report
    positions in the body frame (:meth:`radar_to_body`).
    """

    rotation: FloatArray
    translation: FloatArray
    radar_in_body_m: FloatArray

    @classmethod
    def from_geometry(cls, radar_to_camera_m: ArrayLike, *, roll_deg: float = 0.0,
                      pitch_deg: float = 0.0, yaw_deg: float = 0.0,
                      radar_in_body_m: ArrayLike = (0.0, 0.0, 0.0)) -> Extrinsics:
        """From ``T`` of Eq. 4 (body axes, metres) and the camera's mounting rotation."""
        t_body = np.asarray(radar_to_camera_m, dtype=np.float64).reshape(3)
        rotation = AXES_BODY_TO_OPENCV @ mount_rotation(roll_deg, pitch_deg, yaw_deg).T
        translation = rotation @ t_body
        radar = np.asarray(radar_in_body_m, dtype=np.float64).reshape(3)
        for a in (rotation, translation, radar):
            a.setflags(write=False)
        return cls(rotation, translation, radar)

    @classmethod
    def from_config(cls, mounting: MountingConfig) -> Extrinsics:
        """From the vehicle file's ``[mounting]`` (§3.1: T = [0, 0.13, −0.28] m)."""
        return cls.from_geometry(mounting.radar_to_camera_m, roll_deg=mounting.camera_roll_deg,
                                 pitch_deg=mounting.camera_pitch_deg,
                                 yaw_deg=mounting.camera_yaw_deg,
                                 radar_in_body_m=mounting.radar_translation_m)

    @property
    def camera_in_radar_m(self) -> FloatArray:
        """The camera origin in the radar frame (``−T`` for an unrotated camera)."""
        return np.asarray(-self.rotation.T @ self.translation)

    def radar_to_camera(self, points: ArrayLike) -> FloatArray:
        """Radar-frame points ``(N, 3)`` (or one ``(3,)``) → OpenCV camera frame."""
        p = _points(points)
        return np.asarray(p @ self.rotation.T + self.translation)

    def camera_to_radar(self, points: ArrayLike) -> FloatArray:
        """OpenCV camera-frame points ``(N, 3)`` → radar frame."""
        p = _points(points)
        return np.asarray((p - self.translation) @ self.rotation)

    def radar_to_body(self, points: ArrayLike) -> FloatArray:
        """Radar-frame points → body frame (the radar's axes are the body's; Eq. 4's ``T_r``)."""
        return np.asarray(_points(points) + self.radar_in_body_m)


def _points(points: ArrayLike) -> FloatArray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1:] != (3,):
        msg = f"expected points of shape (N, 3) or (3,), got {p.shape}"
        raise ValueError(msg)
    return p.reshape(-1, 3)


def radar_to_cartesian(range_m: ArrayLike, azimuth_rad: ArrayLike,
                       elevation_rad: ArrayLike = 0.0) -> FloatArray:
    """Radar polar targets → radar-frame points ``(N, 3)``: the reflecting point in the beam.

    Eq. 1 with the height taken from the measured elevation (``0`` = on the radar's boresight
    plane) instead of ``−H_r``; see the module docstring for why.
    """
    r, a, e = np.broadcast_arrays(np.asarray(range_m, dtype=np.float64),
                                  np.asarray(azimuth_rad, dtype=np.float64),
                                  np.asarray(elevation_rad, dtype=np.float64))
    horizontal = r * np.cos(e)
    return np.stack([horizontal * np.sin(a), horizontal * np.cos(a), r * np.sin(e)],
                    axis=-1).reshape(-1, 3)


def ground_point(range_m: ArrayLike, azimuth_rad: ArrayLike, height_m: ArrayLike) -> FloatArray:
    """Eq. 1 literally: ``(R sin α, R cos α, −H)``, the foot of an obstacle ``H`` below the radar.

    ``R`` is the horizontal distance and ``H`` the radar's height above the ground (``H_r`` with
    the vehicle standing, §3.1).
    """
    r, a, h = np.broadcast_arrays(np.asarray(range_m, dtype=np.float64),
                                  np.asarray(azimuth_rad, dtype=np.float64),
                                  np.asarray(height_m, dtype=np.float64))
    return np.stack([r * np.sin(a), r * np.cos(a), -h], axis=-1).reshape(-1, 3)


def has_distortion(camera: CameraConfig) -> bool:
    """Whether any distortion coefficient is non-zero (else the pinhole M1 alone is exact)."""
    return any(c != 0.0 for c in camera.distortion)


def project_camera(points_camera: ArrayLike, camera: CameraConfig) -> FloatArray:
    """OpenCV camera-frame points ``(N, 3)`` → pixels ``(N, 2)``; NaN where ``z ≤ 0``."""
    p = _points(points_camera)
    pixels = np.full((len(p), 2), np.nan)
    front = p[:, 2] > 0
    if not front.any():
        return pixels
    q = p[front]
    if has_distortion(camera):
        zero = np.zeros(3)
        projected, _ = cv2.projectPoints(q.reshape(-1, 1, 3), zero, zero,
                                         camera.camera_matrix, camera.dist_coeffs)
        pixels[front] = projected.reshape(-1, 2)
    else:
        pixels[front, 0] = camera.fx * q[:, 0] / q[:, 2] + camera.cx
        pixels[front, 1] = camera.fy * q[:, 1] / q[:, 2] + camera.cy
    return pixels


def project(points_radar: ArrayLike, extrinsics: Extrinsics, camera: CameraConfig
            ) -> tuple[FloatArray, FloatArray]:
    """Eq. 3: radar-frame points ``(N, 3)`` → ``(pixels (N, 2), depth Z_c (N,))``.

    Points on or behind the camera plane (``Z_c ≤ 0``) get NaN pixels; their depth is returned
    as computed so a caller can tell why.
    """
    cam = extrinsics.radar_to_camera(points_radar)
    return project_camera(cam, camera), cam[:, 2].copy()


def normalised(pixels: ArrayLike, camera: CameraConfig) -> FloatArray:
    """Pixels ``(N, 2)`` → undistorted normalised image coordinates ``(x/z, y/z)``."""
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if has_distortion(camera):
        out = cv2.undistortPoints(px.reshape(-1, 1, 2), camera.camera_matrix,
                                  camera.dist_coeffs)
        return np.asarray(out.reshape(-1, 2), dtype=np.float64)
    return np.stack([(px[:, 0] - camera.cx) / camera.fx, (px[:, 1] - camera.cy) / camera.fy],
                    axis=-1)


def pixel_to_ray(pixels: ArrayLike, camera: CameraConfig) -> FloatArray:
    """Pixels ``(N, 2)`` → unit viewing rays ``(N, 3)`` in the OpenCV camera frame."""
    xy = normalised(pixels, camera)
    rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return np.asarray(rays / np.linalg.norm(rays, axis=1, keepdims=True))


def back_project(pixels: ArrayLike, depth: ArrayLike, extrinsics: Extrinsics,
                 camera: CameraConfig) -> FloatArray:
    """The inverse of :func:`project` given the depth ``Z_c``: pixels → radar-frame points."""
    xy = normalised(pixels, camera)
    z = np.broadcast_to(np.asarray(depth, dtype=np.float64).reshape(-1), (len(xy),))
    cam = np.stack([xy[:, 0] * z, xy[:, 1] * z, z], axis=-1)
    return extrinsics.camera_to_radar(cam)


def pixel_to_bearing(pixels: ArrayLike, extrinsics: Extrinsics, camera: CameraConfig
                     ) -> tuple[FloatArray, FloatArray]:
    """Pixels → ``(azimuth, elevation)`` in radians of the viewing ray, in the body/radar axes.

    The ray starts at the camera origin; azimuth is positive to the right, elevation up, as for a
    radar target. (The radar's own azimuth of the same object differs by the parallax of
    ``T``, which needs the range; :func:`back_project` handles that.)
    """
    rays = pixel_to_ray(pixels, camera) @ extrinsics.rotation  # camera → body-style axes
    return (np.arctan2(rays[:, 0], rays[:, 1]),
            np.arctan2(rays[:, 2], np.hypot(rays[:, 0], rays[:, 1])))


def bearing_to_pixel(azimuth_rad: ArrayLike, elevation_rad: ArrayLike, extrinsics: Extrinsics,
                     camera: CameraConfig) -> FloatArray:
    """The pixel where a direction seen from the camera (body/radar axes) lands; NaN behind."""
    a, e = np.broadcast_arrays(np.asarray(azimuth_rad, dtype=np.float64),
                               np.asarray(elevation_rad, dtype=np.float64))
    d = np.stack([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)], axis=-1)
    return project_camera(d.reshape(-1, 3) @ extrinsics.rotation.T, camera)


def metric_size(width_px: ArrayLike, height_px: ArrayLike, depth_m: ArrayLike,
                camera: CameraConfig) -> tuple[FloatArray, FloatArray]:
    """§2.3: ``width = w_px·Z/f_x``, ``height = h_px·Z/f_y`` at depth ``Z`` (metres)."""
    z = np.asarray(depth_m, dtype=np.float64)
    return (np.asarray(width_px, dtype=np.float64) * z / camera.fx,
            np.asarray(height_px, dtype=np.float64) * z / camera.fy)


def pixel_size(width_m: ArrayLike, height_m: ArrayLike, depth_m: ArrayLike,
               camera: CameraConfig) -> tuple[FloatArray, FloatArray]:
    """The inverse of :func:`metric_size`: metres at depth ``Z`` → pixels."""
    z = np.asarray(depth_m, dtype=np.float64)
    return (np.asarray(width_m, dtype=np.float64) * camera.fx / z,
            np.asarray(height_m, dtype=np.float64) * camera.fy / z)


def scale_camera(camera: CameraConfig, width: int, height: int) -> CameraConfig:
    """The same camera delivering ``width × height`` images (a resized stream).

    Focal lengths scale with the image; the principal point scales about the image's corner in
    OpenCV's pixel-centre convention (``c' = (c + ½)·s − ½``). Distortion coefficients act on
    normalised coordinates and are unchanged. A different aspect ratio is a crop, whose
    intrinsics cannot be inferred: :class:`ValueError` (more than 1 % apart).
    """
    sx, sy = width / camera.width, height / camera.height
    if abs(sx / sy - 1.0) > 0.01:
        msg = (f"image is {width}x{height} but the camera is calibrated for "
               f"{camera.width}x{camera.height}: a different aspect ratio is a crop, not a "
               "resize, and its intrinsics cannot be derived")
        raise ValueError(msg)
    return camera.model_copy(update={
        "width": width, "height": height, "fx": camera.fx * sx, "fy": camera.fy * sy,
        "cx": (camera.cx + 0.5) * sx - 0.5, "cy": (camera.cy + 0.5) * sy - 0.5})


#: Reductions a JPEG decoder gives for the cost of fewer IDCT outputs (libjpeg's DCT scaling,
#: ``cv2.IMREAD_REDUCED_*``), and :func:`reduce_camera` models.
REDUCTIONS: tuple[int, ...] = (1, 2, 4, 8)


def reduce_camera(camera: CameraConfig, factor: int) -> CameraConfig:
    """The camera's image reduced ``factor`` times on each side, as a JPEG decoder's DCT scaling
    (``cv2.IMREAD_REDUCED_GRAYSCALE_2``, ...) delivers it.

    Pixel ``(i, j)`` of the reduced image stands for the ``factor × factor`` block whose corner
    is at ``(factor·i, factor·j)``: the scale is exactly ``1/factor`` about the image's corner
    (``f' = f/factor``, ``c' = (c + ½)/factor − ½``, as :func:`scale_camera`), and a side that
    is not a multiple of ``factor`` ends in a partial pixel (sizes are rounded up, as libjpeg
    rounds them). ``factor`` must be one of :data:`REDUCTIONS`; 1 is the camera itself.
    """
    if factor not in REDUCTIONS:
        msg = f"image reduction must be one of {REDUCTIONS}, got {factor!r}"
        raise ValueError(msg)
    if factor == 1:
        return camera
    return camera.model_copy(update={
        "width": -(-camera.width // factor), "height": -(-camera.height // factor),
        "fx": camera.fx / factor, "fy": camera.fy / factor,
        "cx": (camera.cx + 0.5) / factor - 0.5, "cy": (camera.cy + 0.5) / factor - 0.5})
