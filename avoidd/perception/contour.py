"""Obstacle contour and size at a radar target (§2.3, Eq. 5; Figure 4): pure, arrays in and out.

The steps of Figure 4, each a function here:

1. **Search window** (:func:`search_window`). The radar target is projected into the image
   (:mod:`avoidd.perception.projection`). Only a window around it is processed, sized for the
   largest obstacle looked for at that range: columns ``±(max_obstacle_width_m/2 + R·tan σ_α)``
   converted to pixels with ``f_x/Z``, rows ``±(max_obstacle_height_m + R·tan σ_ε)·f_y/Z``
   (clipped to the image; with the defaults this is every row — a 12 m pole at 3 m fills more
   than the view). ``σ_α`` is the radar's azimuth error; ``σ_ε`` its elevation error (taken
   equal to ``σ_α``) when it measures elevation, else the half-height of its beam. The paper
   does not say how it associates the radar target with a contour; this window is our choice.
   The obstacle must also reach the *band* of columns ``u₀ ± R·tan σ_α·f_x/Z`` and of rows
   ``v₀ ± R·tan σ_ε·f_y/Z`` around the projected point ``(u₀, v₀)``: that is where the radar
   saw it.
2. **Greyscale** (:func:`grayscale`, Eq. 5): ``0.299 R + 0.587 G + 0.114 B`` with the weights
   written out (OpenCV images are BGR), rounded to the nearest integer. A grey image (H×W) is
   taken as that grey already (:func:`as_grey`): a JPEG's luma is Eq. 5 of the camera's
   pixels, and the fusion loop decodes only the luma (:mod:`avoidd.sensors.camera`).
3. **Gaussian blur** 5×5, **Canny** and a **morphological closing** with a 3×15 (wide × tall)
   rectangle that joins the breaks of vertical edges (:func:`edge_map`). The paper names the
   steps, not their parameters. Canny's thresholds are 25 and 75 (Canny's own 1:3 ratio):
   Eq. 5 throws the hue away, and a grey pole in front of a green field is often the field's
   grey level; with OpenCV's customary 50/150 the lower part of such a pole vanishes (the
   heights come out short, as the paper's Table 4 heights do), and the outlines of the real
   pole photos in ``shared/data`` overlap their boxes less.
4. **Contours** (``cv2.findContours``, external outlines of the closed edge map). The chosen
   one is the *tallest* outline reaching both bands (farm obstacles — poles, trunks — are tall
   and thin; ties go to the one nearest the radar column); outlines at least half as tall,
   overlapping it vertically by half their height and within one maximum obstacle width of it
   are merged in (the two sides of a pole whose top is outside the view are two outlines).
5. **Size** (:class:`ContourMatch`). Only the outline's own edge pixels are measured. Rows that
   run out of the window on either side belong to something wider than any obstacle looked for
   (the horizon, a furrow, a tree line) and are dropped — and counted: ``min_height_px`` of them
   or more make the obstacle ``wide`` (a tree's crown joined to its trunk; the width measured is
   the trunk's, and the tracker keeps its conservative width; a horizon or a furrow is a row or
   two). Rows with a gap between their outline pixels show both sides. On those, each side is
   placed at the peak of the image gradient next to it, to a fraction of a pixel (Canny's edge
   pixel sits on either side of the step, which would be worth 3 % of a 30-pixel pole), and the
   *median* span is the width (a crossarm or a patch of texture touching the pole widens a few
   rows, not the median).
   The obstacle's axis ``u = a + b·v`` takes its slope from the straighter of its two sides (the
   side with more rows within 3 px of one line: poles lean, and one side may be invisible
   against the sky; slopes beyond 30° count as upright) and its offset from the median centre.
   The height is the vertical extent of the outline's rows within one width of that axis,
   taking only the unbroken run (gaps up to the closing kernel's height) that holds the radar's
   row, so a wire or a furrow crossing the band elsewhere does not stretch it; the width is
   measured across the axis. An outline within 2 px of the image's edge (Canny marks nothing
   in the outermost pixels), or of the window's top or bottom inside the image, is *clipped*:
   its size is a lower bound. Metres (§2.3): ``h·Z/f_y`` with ``Z`` the depth of the reflecting
   face (the camera depth of the radar point); the silhouette of a round obstacle lies at its
   axis, half a width further, so ``w_m = w·(Z + w_m/2)/f_x``, i.e. ``w_m = w·Z/(f_x − w/2)``
   (for a flat obstacle this overestimates the width by ``w/2f_x``: the safe side). The
   obstacle's bearing is that of the axis at the radar's row, at the depth of the axis.

**Known limits** (see ``avoidd bench fusion``): a pole seen from one side only (the lit side
as bright as the sky) is measured on the few rows that show both sides, which can be far too
narrow; wires joined to a pole's top and ground texture joined to its base can pull its axis
and stretch its box (two of the six real pole photos). The same joined wires or texture can
make a pole ``wide`` (searched two pole widths about their column, three of the six photos
have 19–400 rows running out): such a pole keeps the tracker's conservative width, a longer
detour, never a shorter one. A tree whose crown is not joined to its trunk's outline is not
``wide``, and is sized by its trunk.

**Reduced images** (``extract(..., reduction=2)``). Decoding a JPEG at half its size (libjpeg's DCT
scaling) and searching a quarter of the pixels costs about half as much CPU as full resolution
(``avoidd bench fusion``). The image is then the camera's reduced ``reduction`` times per side
(:func:`~avoidd.perception.projection.reduce_camera`: the intrinsics scaled exactly about the
corner), and every parameter in pixels is scaled with it (:meth:`ContourParams.reduced`): the
blur and closing kernels to the nearest odd size, the minimum height rounded up — at half size
a 3×3 blur, a 1×7 closing and 5 rows. (A 3 px wide closing at half size, 6 px of the full
image, joined texture to the poles of the real photos and lost two of their four hits.)
Grey-level thresholds, metres, angles and fractions are kept, and so are the tolerances about
the processed pixels themselves (Canny places an edge to ±1 of its pixels and marks nothing in
its outermost 2, the sub-pixel search spans ±2). The obstacle's ``bbox_px`` is given back in
the camera's full-resolution pixels; :class:`Extraction`'s match and window stay in the
reduced image's. A width of few pixels is measured worse at half resolution: on rendered
scenes of the 0.11 m column (hovering) the worst undersizing went from 3.2 % to 5.6 % at 6 m
(12 pixels at half size, 20 scenes), from 4.5 % to 5.0 % at 5 m (14.5 pixels, 30 scenes) and
from 3.6 % to 4.4 % at 4.5 m (16 pixels, 30 scenes), where the mean error grows by 0.3 %.
So :func:`reduction_for` reduces only while the thinnest obstacle looked for
(``thinnest_obstacle_m``, Table 4's column) spans at least ``reduced_min_width_px`` (16)
reduced pixels at the radar target's depth: to about 4.5 m with the paper's camera, beyond
the paper's 3 m warning distance; farther targets are searched at full resolution. A quarter
(``reduction=4``) undersized the column by up to 13 % at 5 m and is not used by default
(``max_reduction = 2``).

**Radar-only fallback.** Without a contour the obstacle is reported at the radar's range and
bearing with a conservative size: ``fallback_width_m`` (1 m: the widest obstacle the window looks
for, wider than the trunks and poles of §2.6) plus twice the lateral uncertainty ``R·tan σ_α``,
and ``fallback_height_m`` (12 m: the tallest obstacle the window looks for, a wire pole of a rural
distribution line, §2.6; it was 3 m, the highest spraying altitude of §2.6, but an unmeasured
obstacle in a field of poles and trees may be four times that tall, and the size must bound the
obstacle, not the flight). So an obstacle that cannot be measured is never assumed narrower or
lower than the field's obstacles may be. A contour whose rows never show both sides (one edge
line) gets the fallback width with its measured height.

**Heights that are lower bounds.** When the outline is ``clipped`` (the top out of view: at 3 m a
level camera 0.46 m up sees only the lowest 1.8 m of a 2.1 m column) the height is what was seen,
a lower bound, and flagged. avoidd's avoidance never uses the height: every obstacle is flown
around in the horizontal plane at spraying altitude (the planner's obstacles are discs of
``width_m``), so a short reading cannot make it fly over; anything that would must treat a
clipped height as at least ``fallback_height_m``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
import numpy.typing as npt

from avoidd.config.models import CameraConfig, RadarConfig
from avoidd.perception.obstacle import BBox, Obstacle
from avoidd.perception.projection import (
    REDUCTIONS,
    Extrinsics,
    back_project,
    project,
    radar_to_cartesian,
    reduce_camera,
)

Image = npt.NDArray[np.uint8]

#: Eq. 5 weights in OpenCV's channel order (B, G, R).
GRAY_WEIGHTS_BGR: tuple[float, float, float] = (0.114, 0.587, 0.299)
#: Steeper fitted axes (more than 30° from the vertical) are noise: the axis is taken upright.
_MAX_LEAN = math.tan(math.radians(30.0))
#: A straight side's edge pixels lie within this of their line (Canny places them to ±1 px).
_LEAN_TOL_PX = 3.0
_BORDER_PX = 2


@dataclass(frozen=True, slots=True)
class ContourParams:
    """Parameters of the contour search; see the module docstring for each choice."""

    blur_ksize: int = 5
    canny_low: float = 25.0
    canny_high: float = 75.0
    close_kernel_wh: tuple[int, int] = (3, 15)
    max_obstacle_width_m: float = 1.0
    max_obstacle_height_m: float = 12.0
    #: Our choice: the paper's radar datasheet (Table 1) gives no angular accuracy.
    azimuth_error_deg: float = 2.0
    #: Used when the radar reports no elevation: half the vertical beam (Table 1: ±15°).
    elevation_error_deg: float = 15.0
    min_height_px: int = 10
    merge_fraction: float = 0.5
    fallback_width_m: float = 1.0
    fallback_height_m: float = 12.0
    #: The thinnest obstacle measured (Table 4's column): whether a reduced image still
    #: resolves it decides the reduction (:func:`reduction_for`).
    thinnest_obstacle_m: float = 0.11
    #: A reduced image is searched only while the thinnest obstacle spans this many of its
    #: pixels (module docstring, "Reduced images").
    reduced_min_width_px: float = 16.0
    #: The largest reduction :func:`reduction_for` chooses (1: always full resolution).
    max_reduction: int = 2

    @classmethod
    def for_radar(cls, radar: RadarConfig) -> ContourParams:
        """Defaults with the elevation uncertainty set to the configured radar's beam."""
        return cls(elevation_error_deg=radar.fov_elevation_deg)

    def lateral_error_m(self, range_m: float) -> float:
        """``R·tan σ_α``: how far to the side of the radar bearing the obstacle may be."""
        return range_m * math.tan(math.radians(self.azimuth_error_deg))

    def reduced(self, factor: int) -> ContourParams:
        """These parameters for an image reduced ``factor`` times per side (one of
        :data:`~avoidd.perception.projection.REDUCTIONS`): the kernels' sizes divided, to the
        nearest odd size (at least 1), the minimum height divided and rounded up; the rest
        is not in pixels and is kept (module docstring, "Reduced images")."""
        if factor not in REDUCTIONS:
            msg = f"image reduction must be one of {REDUCTIONS}, got {factor!r}"
            raise ValueError(msg)
        return self if factor == 1 else _reduced(self, factor)


@functools.lru_cache(maxsize=16)
def _reduced(params: ContourParams, factor: int) -> ContourParams:
    """:meth:`ContourParams.reduced`, made once per parameters and factor (every frame asks)."""
    w, h = params.close_kernel_wh
    return replace(params, blur_ksize=_odd_size(params.blur_ksize / factor),
                   close_kernel_wh=(_odd_size(w / factor), _odd_size(h / factor)),
                   min_height_px=math.ceil(params.min_height_px / factor))


def _odd_size(size: float) -> int:
    """The odd kernel size nearest ``size``, at least 1 (7.5 → 7, 2.5 → 3, 1.5 → 1)."""
    return max(1, 2 * round((size - 1) / 2) + 1)


@dataclass(frozen=True, slots=True)
class SearchWindow:
    """Where to look: the window processed and the bands the obstacle must reach (pixels).

    ``x0, y0, x1, y1`` is the window (ends exclusive); ``band_u`` and ``band_v`` are closed
    ranges of columns and rows. ``anchor`` is the projected radar point, ``depth_m`` its camera
    depth (``None`` for a window given in pixels, with no radar behind it), ``max_width_px`` the
    widest obstacle looked for, in pixels.
    """

    x0: int
    y0: int
    x1: int
    y1: int
    band_u: tuple[float, float]
    band_v: tuple[float, float]
    anchor: tuple[float, float]
    max_width_px: float
    depth_m: float | None = None

    @classmethod
    def pixels(cls, image_shape: tuple[int, ...], box: tuple[float, float, float, float],
               band_u: tuple[float, float] | None = None,
               band_v: tuple[float, float] | None = None) -> SearchWindow:
        """A window given in pixels (clipped to the image); bands default to the whole window."""
        height, width = image_shape[:2]
        x0, y0 = max(0, math.floor(box[0])), max(0, math.floor(box[1]))
        x1, y1 = min(width, math.ceil(box[2])), min(height, math.ceil(box[3]))
        if x1 <= x0 or y1 <= y0:
            msg = f"search window {box} does not overlap the {width}x{height} image"
            raise ValueError(msg)
        bu = band_u if band_u is not None else (float(x0), float(x1 - 1))
        bv = band_v if band_v is not None else (float(y0), float(y1 - 1))
        return cls(x0, y0, x1, y1, bu, bv, ((bu[0] + bu[1]) / 2, (bv[0] + bv[1]) / 2),
                   float(x1 - x0))


@dataclass(frozen=True, slots=True, eq=False)
class ContourMatch:
    """One outline in the image, measured (pixels; boxes end-exclusive, in image coordinates).

    ``bbox_px`` is the obstacle's box (the band along its axis, by the outline's extent in
    it); ``extent_px`` the box of every outline pixel, attached background and protrusions
    included. ``width_px`` is across the axis, ``height_px`` the vertical extent; the axis is
    ``u = a + b·v`` (``b = 0`` for an upright obstacle). ``area_px`` counts the outline's edge
    pixels; ``contours`` are its outer contours, ``(K, 1, 2)`` int32 as ``cv2.drawContours``
    takes them. ``clipped``: the outline reaches the image border, or the window's where the
    window is inside the image, so the size is a lower bound. ``two_sided_rows`` counts the
    rows that show both sides; with none, ``width_px`` is only the outline's thickness.
    ``wide_rows`` counts the rows that run out of the window on either side (dropped from the
    width: module docstring, step 5).
    """

    bbox_px: BBox
    extent_px: BBox
    width_px: float
    height_px: float
    axis: tuple[float, float]
    area_px: int
    clipped: bool
    contours: tuple[npt.NDArray[np.int32], ...]
    two_sided_rows: int
    wide_rows: int = 0

    def centre_u(self, v: float) -> float:
        """The axis column at row ``v``, clamped to the obstacle's rows."""
        a, b = self.axis
        return a + b * min(max(v, self.bbox_px[1]), self.bbox_px[3] - 1)


@dataclass(frozen=True, slots=True, eq=False)
class Extraction:
    """An :class:`Obstacle` with the evidence behind it (for drawing and diagnostics).

    ``match`` and ``window`` are in the pixels of the image searched, reduced ``reduction``
    times per side; the obstacle's ``bbox_px`` is in the camera's full-resolution pixels.
    """

    obstacle: Obstacle
    match: ContourMatch | None
    window: SearchWindow | None
    reduction: int = 1


def grayscale(image_bgr: Image) -> Image:
    """Eq. 5: ``Gray = 0.299 R + 0.587 G + 0.114 B`` of a BGR ``uint8`` image, rounded."""
    if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
        msg = f"expected a BGR uint8 image (H, W, 3), got {image_bgr.dtype} {image_bgr.shape}"
        raise ValueError(msg)
    # cv2.transform is a per-pixel dot product with exactly these weights (and rounds).
    weights = np.array([GRAY_WEIGHTS_BGR], dtype=np.float32)
    out = cv2.transform(image_bgr, weights)
    return np.asarray(out.reshape(image_bgr.shape[:2]), dtype=np.uint8)


def as_grey(image: Image) -> Image:
    """The Eq. 5 grey of ``image``: a BGR image is converted (:func:`grayscale`), a grey one
    (H×W ``uint8``, e.g. a JPEG's luma, see :meth:`avoidd.sensors.camera.CameraFrame.grey`) is
    already that grey and is returned as it is."""
    if image.ndim == 2 and image.dtype == np.uint8:
        return image
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return grayscale(image)
    msg = (f"expected a BGR (H, W, 3) or grey (H, W) uint8 image, got {image.dtype} "
           f"{image.shape}")
    raise ValueError(msg)


def edge_map(gray: Image, params: ContourParams) -> Image:
    """Gaussian blur, Canny and closing (Figure 4): 255 on the obstacle outlines, else 0."""
    return _edges(_blur(gray, params), params)


def _blur(gray: Image, params: ContourParams) -> Image:
    k = params.blur_ksize
    return np.asarray(cv2.GaussianBlur(gray, (k, k), 0), dtype=np.uint8)


def _edges(blurred: Image, params: ContourParams) -> Image:
    edges = cv2.Canny(blurred, params.canny_low, params.canny_high)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, params.close_kernel_wh)
    return np.asarray(cv2.morphologyEx(edges, cv2.MORPH_CLOSE, kernel), dtype=np.uint8)


def search_window(range_m: float, azimuth_rad: float, *, extrinsics: Extrinsics,
                  camera: CameraConfig, params: ContourParams,
                  elevation_rad: float | None = None) -> SearchWindow | None:
    """The window and bands for a radar target, or ``None`` when it projects outside the image."""
    point = radar_to_cartesian(range_m, azimuth_rad, elevation_rad or 0.0)
    pixels, depth = project(point, extrinsics, camera)
    u, v = (float(c) for c in pixels[0])
    z = float(depth[0])
    if not (z > 0 and 0 <= u < camera.width and 0 <= v < camera.height):
        return None
    lateral = params.lateral_error_m(range_m)
    el_err = (params.azimuth_error_deg if elevation_rad is not None
              else params.elevation_error_deg)
    vertical = range_m * math.tan(math.radians(el_err))
    band_u = max(1.0, lateral * camera.fx / z)
    band_v = max(1.0, vertical * camera.fy / z)
    half_w = (params.max_obstacle_width_m / 2 + lateral) * camera.fx / z
    half_h = (params.max_obstacle_height_m + vertical) * camera.fy / z
    return SearchWindow(
        x0=max(0, math.floor(u - half_w)), y0=max(0, math.floor(v - half_h)),
        x1=min(camera.width, math.ceil(u + half_w) + 1),
        y1=min(camera.height, math.ceil(v + half_h) + 1),
        band_u=(u - band_u, u + band_u), band_v=(v - band_v, v + band_v), anchor=(u, v),
        max_width_px=params.max_obstacle_width_m * camera.fx / z, depth_m=z)


@dataclass(frozen=True, slots=True, eq=False)
class _Outlines:
    """The window's outlines: contours and boxes (window coordinates), the usable ones, the
    closed edge map and the blurred greyscale window they came from."""

    contours: list[npt.NDArray[np.int32]]
    boxes: npt.NDArray[np.int64]
    ok: list[int]
    edges: Image
    blurred: Image


def _outlines(image_bgr: Image, window: SearchWindow, params: ContourParams) -> _Outlines:
    """Steps 2–4 in the window; ``ok`` are the outlines that reach both bands."""
    roi = image_bgr[window.y0:window.y1, window.x0:window.x1]
    blurred = _blur(as_grey(roi), params)
    edges = _edges(blurred, params)
    found, _ = cv2.findContours(edges, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    contours = [np.asarray(c, dtype=np.int32) for c in found]
    boxes = np.array([cv2.boundingRect(c) for c in contours], dtype=np.int64).reshape(-1, 4)
    x, y = boxes[:, 0] + window.x0, boxes[:, 1] + window.y0
    w, h = boxes[:, 2], boxes[:, 3]
    ok = ((h >= params.min_height_px)
          & (x <= window.band_u[1]) & (x + w - 1 >= window.band_u[0])
          & (y <= window.band_v[1]) & (y + h - 1 >= window.band_v[0]))
    return _Outlines(contours, boxes, [int(i) for i in np.flatnonzero(ok)], edges, blurred)


def _mask_of(out: _Outlines, chosen: list[int], window: SearchWindow
             ) -> tuple[npt.NDArray[np.bool_], int, int]:
    """The edge pixels of the chosen outlines, in their joint box, and the box's corner."""
    b = out.boxes[chosen]
    x0, y0 = int(b[:, 0].min()), int(b[:, 1].min())
    x1, y1 = int((b[:, 0] + b[:, 2]).max()), int((b[:, 1] + b[:, 3]).max())
    inside = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    cv2.drawContours(inside, [out.contours[i] for i in chosen], -1, 1, thickness=-1,
                     offset=(-x0, -y0))
    mask = (inside > 0) & (out.edges[y0:y1, x0:x1] > 0)
    return mask, x0 + window.x0, y0 + window.y0


def _round(x: float) -> int:
    return math.floor(x + 0.5)


def _fit_line(y: npt.NDArray[np.float64], x: npt.NDArray[np.float64], tol: float
              ) -> tuple[float, float, int]:
    """``x = a + b·y`` by least squares, refitted without points off by more than ``tol``;
    returns ``a``, ``b`` and how many points lie within ``tol`` of the line."""
    if len(y) < 2 or np.ptp(y) == 0:
        return float(np.median(x)), 0.0, len(y)
    keep = np.ones(len(y), dtype=bool)
    a = b = 0.0
    for _ in range(3):
        # The least-squares line in closed form (np.polyfit's answer, a tenth of its time).
        yk, xk = y[keep], x[keep]
        ym, xm = float(yk.mean()), float(xk.mean())
        dy = yk - ym
        var = float(dy @ dy)
        b = float(dy @ (xk - xm)) / var if var > 0 else 0.0
        a = xm - b * ym
        keep = np.abs(x - (a + b * y)) <= tol
        if keep.sum() < 2:
            break
    return a, b, int(keep.sum())


def _lean(y: npt.NDArray[np.float64], left: npt.NDArray[np.float64],
          right: npt.NDArray[np.float64], tol: float) -> float:
    """The slope ``du/dv`` of the obstacle: that of its straightest long side.

    Either side alone gives it (a pole lit on one side and as bright as the sky on the other
    shows one edge over most of its height); the side with more rows on one line wins.
    """
    fits = [_fit_line(y, left, tol), _fit_line(y, right, tol)]
    b = max(fits, key=lambda f: f[2])[1]
    return b if abs(b) <= _MAX_LEAN else 0.0


def _subpixel(blurred: Image, rows: npt.NDArray[np.intp], cols: npt.NDArray[np.intp]
              ) -> npt.NDArray[np.float64]:
    """The step nearest each outline pixel, to a fraction of a pixel (window coordinates):
    the peak of the horizontal gradient within two pixels, refined by a parabola through it
    and its neighbours."""
    n = blurred.shape[1]
    if n < 7:
        return cols.astype(np.float64)
    # Gradient |I(x+1) − I(x−1)| at x = c−3 … c+3, from the grey levels at c−4 … c+4.
    centre = np.clip(cols, 4, n - 5)
    grey = blurred[rows[:, None], centre[:, None] + np.arange(-4, 5)[None, :]].astype(np.float64)
    g = np.abs(grey[:, 2:] - grey[:, :-2])
    k = np.clip(cols - centre, -2, 2) + 3          # the outline pixel's index in g
    r = np.arange(len(rows))
    peak = np.clip(k[:, None] + np.arange(-2, 3)[None, :], 1, 5)  # keep both neighbours
    best = peak[r, g[r[:, None], peak].argmax(axis=1)]
    gm, g0, gp = g[r, best - 1], g[r, best], g[r, best + 1]
    curve = gm - 2 * g0 + gp
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(curve < 0, 0.5 * (gm - gp) / curve, 0.0)
    return np.asarray(centre - 3 + best + np.clip(delta, -0.5, 0.5), dtype=np.float64)


def _run_at(rows: npt.NDArray[np.intp], at: float, gap: int) -> tuple[int, int]:
    """First and last row of the run of ``rows`` (sorted; breaks longer than ``gap``) that
    holds row ``at``, or the run nearest to it."""
    breaks = np.flatnonzero(np.diff(rows) > gap)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [len(rows) - 1]])
    lo, hi = rows[starts].astype(np.float64), rows[ends].astype(np.float64)
    k = int(np.argmin(np.maximum(lo - at, 0) + np.maximum(at - hi, 0)))
    return int(rows[starts[k]]), int(rows[ends[k]])


def _measure(out: _Outlines, chosen: list[int], window: SearchWindow,
             image_shape: tuple[int, ...], gap_px: int) -> ContourMatch:
    """Width, axis and height of the chosen outlines (step 5 of the module docstring)."""
    mask, ox, oy = _mask_of(out, chosen, window)
    blurred = out.blurred
    shift = np.array([window.x0, window.y0], dtype=np.int32)
    contours = tuple(out.contours[i] + shift for i in chosen)
    rows = np.flatnonzero(mask.any(axis=1))
    sub = mask[rows]
    left = sub.argmax(axis=1) + ox
    right = mask.shape[1] - 1 - sub[:, ::-1].argmax(axis=1) + ox
    span = (right - left).astype(np.float64)
    inside = (left > window.x0) & (right < window.x1 - 1)
    # An obstacle wider than the window: every row runs out; keep them and call it clipped.
    wider = not inside.any()
    keep = np.ones_like(inside) if wider else inside
    # Only a row with a gap between its outline pixels shows both sides of the obstacle.
    both = keep & (span + 1 > sub.sum(axis=1))
    use = both if both.any() else keep
    wrow = rows[use] + oy - window.y0
    lsub = _subpixel(blurred, wrow, left[use] - window.x0) + window.x0
    rsub = _subpixel(blurred, wrow, right[use] - window.x0) + window.x0
    width_row = max(1.0, float(np.median(rsub - lsub)))  # Canny resolves no thinner step pair
    ys = (rows + oy).astype(np.float64)
    b = _lean(ys[keep], left[keep].astype(np.float64), right[keep].astype(np.float64),
              _LEAN_TOL_PX)
    a = float(np.median((lsub + rsub) / 2.0 - b * ys[use]))
    # Rows with outline pixels in the band along the axis give the height.
    vs = (np.arange(mask.shape[0]) + oy).astype(np.float64)
    us = (np.arange(mask.shape[1]) + ox).astype(np.float64)
    # Half a width beyond each side: an axis misplaced by a pole seen from one side only
    # (few rows show both sides) still has that side in the band.
    near = np.abs(us[None, :] - (a + b * vs)[:, None]) <= max(width_row, 2.0) + 2
    in_band = np.flatnonzero((mask & near).any(axis=1))
    if len(in_band) == 0:  # an axis that misses its own outline: fall back to all its rows
        in_band = rows
    # A wire or furrow crossing the band elsewhere is a separate run of rows.
    top, bottom = (r + oy for r in _run_at(in_band, window.anchor[1] - oy, gap_px))
    # Edge-pixel centres are the steps; a box's end is half a pixel past the last pixel inside.
    ends = (a + b * top, a + b * bottom)
    bbox = (_round(min(ends) - width_row / 2 + 0.5), _round(top + 0.5),
            _round(max(ends) + width_row / 2 + 0.5), _round(bottom + 0.5))
    extent = (int(left.min()), int(rows[0]) + oy, int(right.max()) + 1, int(rows[-1]) + oy + 1)
    # Canny marks nothing in the outermost pixels; within _BORDER_PX of an edge is "at" it.
    height, width_img = image_shape[:2]
    at_image = (bbox[0] <= _BORDER_PX or bbox[1] <= _BORDER_PX
                or bbox[2] >= width_img - _BORDER_PX or bbox[3] >= height - _BORDER_PX)
    at_window = ((bbox[1] <= window.y0 + _BORDER_PX and window.y0 > 0)
                 or (bbox[3] >= window.y1 - _BORDER_PX and window.y1 < height))
    return ContourMatch(
        bbox_px=bbox, extent_px=extent, width_px=width_row / math.hypot(1.0, b),
        height_px=float(bottom - top), axis=(a, b), area_px=int(mask.sum()),
        clipped=bool(wider or at_image or at_window), contours=contours,
        two_sided_rows=int(both.sum()), wide_rows=int((~inside).sum()))


def candidates(image_bgr: Image, window: SearchWindow, params: ContourParams
               ) -> list[ContourMatch]:
    """Every outline reaching both bands, measured alone, tallest first."""
    out = _outlines(image_bgr, window, params)
    ok = sorted(out.ok, key=lambda i: -int(out.boxes[i, 3]))
    gap = params.close_kernel_wh[1]
    return [_measure(out, [i], window, image_bgr.shape, gap) for i in ok]


def find_contour(image_bgr: Image, window: SearchWindow, params: ContourParams
                 ) -> ContourMatch | None:
    """The obstacle's outline in ``window`` (step 4 of the module docstring), or ``None``."""
    out = _outlines(image_bgr, window, params)
    if not out.ok:
        return None
    x, y, w, h = (out.boxes[:, i] for i in range(4))
    anchor = window.anchor[0] - window.x0
    best = max(out.ok, key=lambda i: (int(h[i]), -abs(float(x[i] + w[i] / 2) - anchor)))
    chosen = [best]
    for i in out.ok:
        if i == best or h[i] < params.merge_fraction * h[best]:
            continue
        overlap = min(y[best] + h[best], y[i] + h[i]) - max(y[best], y[i])
        gap = max(x[i] - (x[best] + w[best]), x[best] - (x[i] + w[i]), 0)
        if overlap >= params.merge_fraction * h[i] and gap <= window.max_width_px:
            chosen.append(i)
    return _measure(out, chosen, window, image_bgr.shape, params.close_kernel_wh[1])


def _check_image(image_bgr: Image, camera: CameraConfig, reduction: int) -> None:
    if image_bgr.shape[:2] != (camera.height, camera.width):
        what = "the camera is" if reduction == 1 else f"the camera reduced {reduction}x is"
        msg = (f"image is {image_bgr.shape[1]}x{image_bgr.shape[0]} but {what} "
               f"{camera.width}x{camera.height}; scale the camera first "
               "(avoidd.perception.projection.scale_camera)")
        raise ValueError(msg)


def reduction_for(range_m: float, azimuth_rad: float, *, extrinsics: Extrinsics,
                  camera: CameraConfig, params: ContourParams,
                  elevation_rad: float | None = None) -> int:
    """The largest reduction (up to ``params.max_reduction``) at which the thinnest obstacle
    at this radar target still spans ``params.reduced_min_width_px`` pixels; 1 (full
    resolution) for a target behind the camera. Module docstring, "Reduced images"."""
    point = radar_to_cartesian(range_m, azimuth_rad, elevation_rad or 0.0)
    _, depth = project(point, extrinsics, camera)
    z = float(depth[0])
    if not z > 0:
        return 1
    width_px = params.thinnest_obstacle_m * camera.fx / z
    fits = [f for f in REDUCTIONS
            if f <= params.max_reduction and width_px / f >= params.reduced_min_width_px]
    return max(fits, default=1)


def _full_resolution(box: BBox | None, reduction: int, camera: CameraConfig) -> BBox | None:
    """A box (edges, end-exclusive) of the reduced image in the camera's full pixels."""
    if box is None or reduction == 1:
        return box
    r = reduction
    return (box[0] * r, box[1] * r, min(camera.width, box[2] * r),
            min(camera.height, box[3] * r))


def extract(image_bgr: Image, range_m: float, azimuth_rad: float, *, extrinsics: Extrinsics,
            camera: CameraConfig, params: ContourParams | None = None,
            elevation_rad: float | None = None, t: float = 0.0,
            reduction: int = 1) -> Extraction:
    """:func:`extract_obstacle` with the contour and the window it was found in."""
    if not (math.isfinite(range_m) and range_m > 0 and math.isfinite(azimuth_rad)):
        msg = f"radar target must have a positive range and a finite azimuth, got " \
              f"{range_m!r}, {azimuth_rad!r}"
        raise ValueError(msg)
    full = camera
    camera = reduce_camera(full, reduction)
    _check_image(image_bgr, camera, reduction)
    p = (params if params is not None else ContourParams()).reduced(reduction)
    found = _extract(image_bgr, range_m, azimuth_rad, extrinsics, camera, p, elevation_rad, t)
    if reduction == 1:
        return found
    o = found.obstacle
    return Extraction(replace(o, bbox_px=_full_resolution(o.bbox_px, reduction, full)),
                      found.match, found.window, reduction)


def _extract(image_bgr: Image, range_m: float, azimuth_rad: float, extrinsics: Extrinsics,
             camera: CameraConfig, p: ContourParams, elevation_rad: float | None,
             t: float) -> Extraction:
    window = search_window(range_m, azimuth_rad, extrinsics=extrinsics, camera=camera,
                           params=p, elevation_rad=elevation_rad)
    match = find_contour(image_bgr, window, p) if window is not None else None
    elevation = elevation_rad or 0.0
    if window is None or match is None or window.depth_m is None:
        return Extraction(_radar_only(range_m, azimuth_rad, elevation, window, extrinsics,
                                      camera, p, t), None, window)
    z = window.depth_m
    # An outline never seen from both sides has no width: report the fallback's (safe) width.
    width_m = (match.width_px * z / (camera.fx - match.width_px / 2) if match.two_sided_rows
               else _fallback_width(range_m, p))
    height_m = match.height_px * z / camera.fy
    # The bearing of the contour's centre column, at the depth of the obstacle's axis.
    v = window.anchor[1]
    axis = back_project([(match.centre_u(v), v)], z + width_m / 2, extrinsics, camera)[0]
    azimuth = float(math.atan2(axis[0], axis[1]))
    position = extrinsics.radar_to_body(radar_to_cartesian(range_m, azimuth, elevation))[0]
    obstacle = Obstacle(t=t, range_m=range_m, azimuth_rad=azimuth,
                        position_m=(float(position[0]), float(position[1]), float(position[2])),
                        width_m=width_m, height_m=height_m, bbox_px=match.bbox_px,
                        source="fused", area_px=match.area_px, clipped=match.clipped,
                        wide=match.wide_rows >= p.min_height_px,
                        one_sided=not match.two_sided_rows)
    return Extraction(obstacle, match, window)


def _fallback_width(range_m: float, params: ContourParams) -> float:
    return params.fallback_width_m + 2 * params.lateral_error_m(range_m)


def _radar_only(range_m: float, azimuth_rad: float, elevation_rad: float,
                window: SearchWindow | None, extrinsics: Extrinsics,
                camera: CameraConfig | None, params: ContourParams, t: float) -> Obstacle:
    width = _fallback_width(range_m, params)
    height = params.fallback_height_m
    bbox: BBox | None = None
    if camera is not None and window is not None and window.depth_m is not None:
        u, v = window.anchor
        hw = width / 2 * camera.fx / window.depth_m
        hh = height / 2 * camera.fy / window.depth_m
        bbox = (max(0, _round(u - hw)), max(0, _round(v - hh)),
                min(camera.width, _round(u + hw) + 1), min(camera.height, _round(v + hh) + 1))
    position = extrinsics.radar_to_body(radar_to_cartesian(range_m, azimuth_rad,
                                                           elevation_rad))[0]
    return Obstacle(t=t, range_m=range_m, azimuth_rad=azimuth_rad,
                    position_m=(float(position[0]), float(position[1]), float(position[2])),
                    width_m=width, height_m=height, bbox_px=bbox, source="radar_only")


def radar_only_obstacle(range_m: float, azimuth_rad: float, elevation_rad: float | None, *,
                        extrinsics: Extrinsics, params: ContourParams | None = None,
                        t: float = 0.0) -> Obstacle:
    """The obstacle at one radar target with no image (camera silent): the radar's point and
    the fallback size, as :func:`extract` reports when no outline is found (no pixel box)."""
    p = params if params is not None else ContourParams()
    return _radar_only(range_m, azimuth_rad, elevation_rad or 0.0, None, extrinsics, None, p, t)


def extract_obstacle(image_bgr: Image, range_m: float, azimuth_rad: float, *,
                     extrinsics: Extrinsics, camera: CameraConfig,
                     params: ContourParams | None = None, elevation_rad: float | None = None,
                     t: float = 0.0, reduction: int = 1) -> Obstacle:
    """The obstacle at one radar target in one frame, BGR or grey (§2.2–2.3).

    ``image_bgr`` must have the camera's size (see
    :func:`avoidd.perception.projection.scale_camera`), reduced ``reduction`` times per side
    when it is given (:func:`~avoidd.perception.projection.reduce_camera`; module docstring,
    "Reduced images"). ``elevation_rad`` is the radar's elevation when it measures one. Returns
    a ``"fused"`` obstacle when an outline is found at the radar point, else a ``"radar_only"``
    one with the fallback size; ``bbox_px`` is in the camera's full-resolution pixels.
    """
    return extract(image_bgr, range_m, azimuth_rad, extrinsics=extrinsics, camera=camera,
                   params=params, elevation_rad=elevation_rad, t=t,
                   reduction=reduction).obstacle


__all__ = [
    "GRAY_WEIGHTS_BGR",
    "ContourMatch",
    "ContourParams",
    "Extraction",
    "SearchWindow",
    "as_grey",
    "candidates",
    "edge_map",
    "extract",
    "extract_obstacle",
    "find_contour",
    "grayscale",
    "radar_only_obstacle",
    "reduction_for",
    "search_window",
]
