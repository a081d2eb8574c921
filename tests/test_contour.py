"""Tests for avoidd.perception.contour (§2.3, Eq. 5) and ``avoidctl detect``."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from avoidd.bench.scene import Column, Scene, radar_height, render
from avoidd.cli.ctl import main as ctl
from avoidd.config import CameraConfig, load_vehicle
from avoidd.perception.contour import (
    ContourParams,
    SearchWindow,
    candidates,
    extract,
    extract_obstacle,
    find_contour,
    grayscale,
    reduction_for,
)
from avoidd.perception.projection import (
    Extrinsics,
    project,
    radar_to_cartesian,
    reduce_camera,
    scale_camera,
)
from avoidd.sensors.camera import CameraFrame
from tests.conftest import shared_path

ROOT = Path(__file__).resolve().parent.parent
VEHICLE = load_vehicle(ROOT / "configs" / "vehicle.toml")
CAMERA = VEHICLE.camera
EXT = Extrinsics.from_config(VEHICLE.mounting)
PARAMS = ContourParams.for_radar(VEHICLE.radar)
HOVER = radar_height(VEHICLE.mounting, 1.0)   # body origin 1 m up: the whole column in view


_RENDERED: dict[tuple[object, ...], Scene] = {}


def distorted_camera() -> CameraConfig:
    """The camera at half size behind a barrel-distorting lens."""
    return scale_camera(CAMERA, 960, 540).model_copy(
        update={"distortion": (-0.15, 0.04, 0.0, 0.0, 0.0)})


def rendered(column: Column | None, *, camera: CameraConfig = CAMERA, radar_height_m: float = HOVER,
             seed: int) -> Scene:
    """:func:`render` once per set of arguments in this process (frames are only read)."""
    key = (column, camera.model_dump_json(), radar_height_m, seed)
    if key not in _RENDERED:
        _RENDERED[key] = render(column, camera=camera, extrinsics=EXT,
                                radar_height_m=radar_height_m, seed=seed)
    return _RENDERED[key]


def scene(distance: float, azimuth_deg: float = 0.0, *, seed: int = 0,
          camera: CameraConfig = CAMERA) -> Scene:
    return rendered(Column(distance, math.radians(azimuth_deg)), camera=camera, seed=seed)


class TestRobustness:
    def test_arbitrary_frames(self) -> None:
        """Noise, flat frames, random rectangles and blur at any range and bearing: always an
        obstacle with finite, positive size, never an exception (or a numpy warning)."""
        cam = scale_camera(CAMERA, 480, 270)
        rng = np.random.default_rng(0)
        for i in range(60):
            if i % 3 == 0:
                image = rng.integers(0, 256, (270, 480, 3), dtype=np.uint8)
            elif i % 3 == 1:
                image = np.full((270, 480, 3), int(rng.integers(0, 256)), dtype=np.uint8)
            else:
                image = np.full((270, 480, 3), 128, dtype=np.uint8)
                for _ in range(int(rng.integers(1, 8))):
                    x, y = int(rng.integers(0, 480)), int(rng.integers(0, 270))
                    cv2.rectangle(image, (x, y), (x + int(rng.integers(1, 100)),
                                                  y + int(rng.integers(1, 200))),
                                  tuple(int(c) for c in rng.integers(0, 256, 3)), -1)
            elevation = float(rng.uniform(-0.3, 0.3)) if i % 2 else None
            o = extract_obstacle(image, float(rng.uniform(0.5, 30)), float(rng.uniform(-0.7, 0.7)),
                                 extrinsics=EXT, camera=cam, params=PARAMS,
                                 elevation_rad=elevation)
            assert math.isfinite(o.width_m)
            assert o.width_m > 0
            assert math.isfinite(o.height_m)
            assert o.height_m >= 0


def width_px(width_m: float, distance: float) -> float:
    """The image width of a round obstacle ``width_m`` across whose near face is ``distance``
    from the radar straight ahead: its silhouette, tangent to the disc, ``2·f_x·r/√(d² − r²)``
    with ``d`` the camera's distance to the axis (the camera is ``L_r − L_c`` behind the radar)."""
    r = width_m / 2
    d = distance + VEHICLE.mounting.l_r_m - VEHICLE.mounting.l_c_m + r
    return 2 * CAMERA.fx * r / math.sqrt(d * d - r * r)


def width_error_px(measured_m: float, distance: float, true_m: float = 0.11) -> float:
    """The width error in pixels of the obstacle's image: positive wider, negative narrower."""
    return (measured_m / true_m - 1.0) * width_px(true_m, distance)


def box_error(a: tuple[int, ...] | list[int] | None, b: tuple[int, ...] | None) -> int:
    assert a is not None
    assert b is not None
    return max(abs(x - y) for x, y in zip(a, b, strict=True))


class TestGrayscale:
    def test_eq5_on_random_pixels(self) -> None:
        """Each grey level is 0.299 R + 0.587 G + 0.114 B rounded (BGR input)."""
        rng = np.random.default_rng(0)
        bgr = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
        b, g, r = (bgr[..., i].astype(np.float64) for i in range(3))
        exact = 0.299 * r + 0.587 * g + 0.114 * b
        assert np.abs(grayscale(bgr) - exact).max() <= 0.5 + 1e-3

    @pytest.mark.parametrize(("bgr", "grey"), [((0, 0, 255), 76), ((0, 255, 0), 150),
                                               ((255, 0, 0), 29)])
    def test_channel_order(self, bgr: tuple[int, int, int], grey: int) -> None:
        """Pure red, green and blue (OpenCV's BGR order) weigh 0.299, 0.587 and 0.114."""
        image = np.full((2, 2, 3), bgr, dtype=np.uint8)
        assert (grayscale(image) == grey).all()

    def test_rejects_grey_input(self) -> None:
        """A single-channel image is a ValueError, not a silent misreading."""
        with pytest.raises(ValueError, match="BGR uint8"):
            grayscale(np.zeros((4, 4), dtype=np.uint8))

    def test_extraction_takes_the_grey(self) -> None:
        """Extraction of the Eq. 5 grey (a JPEG's luma) is extraction of the colour image;
        other shapes and types are refused."""
        sc = scene(4.0, seed=3)
        colour = extract_obstacle(sc.image, 4.0, 0.0, extrinsics=EXT, camera=CAMERA,
                                  params=PARAMS)
        grey = extract_obstacle(grayscale(sc.image), 4.0, 0.0, extrinsics=EXT, camera=CAMERA,
                                params=PARAMS)
        assert grey == colour
        with pytest.raises(ValueError, match=r"BGR \(H, W, 3\) or grey \(H, W\) uint8"):
            extract_obstacle(np.zeros((CAMERA.height, CAMERA.width, 4), np.uint8), 4.0, 0.0,
                             extrinsics=EXT, camera=CAMERA, params=PARAMS)


class TestReduced:
    def test_params_scaled(self) -> None:
        """Half size: the kernels to the nearest odd size, the minimum height rounded up; grey
        levels, metres and angles kept; 1 is the parameters themselves."""
        half = PARAMS.reduced(2)
        assert half.blur_ksize == 3
        assert half.close_kernel_wh == (1, 7)
        assert half.min_height_px == 5
        assert (half.canny_low, half.canny_high) == (PARAMS.canny_low, PARAMS.canny_high)
        assert half.max_obstacle_width_m == PARAMS.max_obstacle_width_m
        assert half.azimuth_error_deg == PARAMS.azimuth_error_deg
        quarter = PARAMS.reduced(4)
        assert (quarter.blur_ksize, quarter.close_kernel_wh, quarter.min_height_px) == (
            1, (1, 3), 3)
        assert PARAMS.reduced(1) is PARAMS
        with pytest.raises(ValueError, match="got 3"):
            PARAMS.reduced(3)

    @pytest.mark.parametrize(("range_m", "expected"), [(2.0, 2), (4.3, 2), (4.8, 1), (8.0, 1),
                                                       (25.0, 1)])
    def test_reduction_by_range(self, range_m: float, expected: int) -> None:
        """Half resolution while Table 4's 0.11 m column spans 16 half-size pixels (to about
        4.5 m with the paper's camera), full beyond; never more than max_reduction."""
        assert reduction_for(range_m, 0.0, extrinsics=EXT, camera=CAMERA,
                             params=PARAMS) == expected
        never = ContourParams(max_reduction=1)
        assert reduction_for(range_m, 0.0, extrinsics=EXT, camera=CAMERA, params=never) == 1
        # The rule itself: the column's pixels at the target's depth, halved.
        z = float(project(radar_to_cartesian(range_m, 0.0), EXT, CAMERA)[1][0])
        assert (0.11 * CAMERA.fx / z / 2 >= 16.0) == (expected == 2)

    @pytest.mark.parametrize(("distance", "azimuth", "seed"),
                             [(3.0, 0.0, 1), (4.0, -7.0, 5), (4.3, 6.0, 2)])
    def test_half_size_measures_as_full_size(self, distance: float, azimuth: float,
                                             seed: int) -> None:
        """The rendered column through the loop's path (JPEG, luma decoded at full and at half
        size): the half-size search finds it with the full-size width, height, bearing and
        box, in full-resolution pixels."""
        sc = scene(distance, azimuth, seed=seed)
        ok, buf = cv2.imencode(".jpg", sc.image, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        frame = CameraFrame(0.0, 1, jpeg=buf.reshape(-1))
        r = reduction_for(distance, math.radians(azimuth), extrinsics=EXT, camera=CAMERA,
                          params=PARAMS)
        assert r == 2
        kwargs: dict[str, Any] = {"extrinsics": EXT, "camera": CAMERA, "params": PARAMS}
        full = extract(frame.contour_image(1), distance, math.radians(azimuth), **kwargs)
        half = extract(frame.contour_image(2), distance, math.radians(azimuth), reduction=2,
                       **kwargs)
        assert half.reduction == 2
        assert half.match is not None
        assert half.window is not None
        assert half.window.x1 <= CAMERA.width // 2 + 1
        assert half.window.y1 <= CAMERA.height // 2
        f, h = full.obstacle, half.obstacle
        assert f.source == h.source == "fused"
        assert h.width_m == pytest.approx(f.width_m, abs=0.004)  # under 4 % of 0.11 m
        assert -1.5 <= width_error_px(h.width_m, distance) <= 3.0
        assert h.height_m == pytest.approx(f.height_m, rel=0.03)
        assert math.degrees(h.azimuth_rad) == pytest.approx(math.degrees(f.azimuth_rad),
                                                            abs=0.1)
        assert box_error(h.bbox_px, sc.bbox_px) <= 4
        assert h.clipped == f.clipped

    def test_radar_only_box_in_full_pixels(self) -> None:
        """No outline at half size: the fallback box is given in the camera's full pixels."""
        blank = np.full((CAMERA.height // 2, CAMERA.width // 2), 128, dtype=np.uint8)
        full = extract_obstacle(np.full((CAMERA.height, CAMERA.width), 128, dtype=np.uint8),
                                4.0, 0.0, extrinsics=EXT, camera=CAMERA, params=PARAMS)
        half = extract_obstacle(blank, 4.0, 0.0, extrinsics=EXT, camera=CAMERA, params=PARAMS,
                                reduction=2)
        assert full.source == half.source == "radar_only"
        assert half.width_m == full.width_m
        assert box_error(half.bbox_px, full.bbox_px) <= 2

    def test_wrong_size_names_the_reduction(self) -> None:
        """A full-size image said to be reduced is refused, naming the reduced size."""
        small = reduce_camera(CAMERA, 2)
        with pytest.raises(ValueError, match=rf"camera reduced 2x is {small.width}x"):
            extract(np.zeros((CAMERA.height, CAMERA.width), np.uint8), 4.0, 0.0,
                    extrinsics=EXT, camera=CAMERA, params=PARAMS, reduction=2)


class TestRenderedColumn:
    @pytest.mark.parametrize(("distance", "azimuth", "seed"), [(3.0, 0.0, 1), (5.0, 6.0, 2)])
    def test_column_found_and_sized(self, distance: float, azimuth: float, seed: int) -> None:
        """The 0.11 m × 2.1 m column is found at the radar point with its size and box."""
        sc = scene(distance, azimuth, seed=seed)
        # The radar reads 3 cm long and 1° to the right: the window must still hold the column.
        ex = extract(sc.image, distance + 0.03, math.radians(azimuth + 1.0), extrinsics=EXT,
                     camera=CAMERA, params=PARAMS, t=12.5)
        o = ex.obstacle
        assert o.source == "fused"
        assert o.t == 12.5
        # Asymmetric (TestWidthAccuracy): at most 1.5 px narrower, at most 3 px wider.
        assert -1.5 <= width_error_px(o.width_m, distance) <= 3.0
        assert o.height_m == pytest.approx(2.1, rel=0.05)
        assert box_error(o.bbox_px, sc.bbox_px) <= 3
        assert not o.clipped
        # The bearing comes from the image: far closer to the truth than the radar's 1° error.
        assert math.degrees(o.azimuth_rad) == pytest.approx(azimuth, abs=0.2)

    def test_with_lens_distortion(self) -> None:
        """A barrel-distorting lens: drawn through the distortion, found and sized through it."""
        cam = distorted_camera()
        sc = rendered(Column(4.0, math.radians(12.0)), camera=cam, seed=9)
        o = extract_obstacle(sc.image, 4.0, math.radians(12.0), extrinsics=EXT, camera=cam,
                             params=PARAMS)
        assert o.source == "fused"
        assert box_error(o.bbox_px, sc.bbox_px) <= 3
        assert o.height_m == pytest.approx(2.1, rel=0.05)
        assert math.degrees(o.azimuth_rad) == pytest.approx(12.0, abs=0.3)

    def test_body_position(self) -> None:
        """The reported point is the radar's reflecting point in the body frame (T_r added)."""
        sc = scene(4.0, seed=3)
        o = extract_obstacle(sc.image, 4.0, 0.0, extrinsics=EXT, camera=CAMERA, params=PARAMS)
        m = VEHICLE.mounting
        assert o.position_m == pytest.approx((0.0, 4.0 + m.l_r_m, m.h_r_m - m.h_u_m), abs=0.01)
        assert o.centre_m[1] == pytest.approx(o.position_m[1] + o.width_m / 2)

    def test_standing_at_3m_is_clipped(self) -> None:
        """Standing (§3.1), the column's top is out of view at 3 m: a lower bound, flagged."""
        sc = rendered(Column(3.0), radar_height_m=VEHICLE.mounting.h_r_m, seed=4)
        o = extract_obstacle(sc.image, 3.0, 0.0, extrinsics=EXT, camera=CAMERA, params=PARAMS)
        assert o.source == "fused"
        assert o.clipped
        assert o.bbox_px is not None
        assert o.bbox_px[1] <= 2
        assert o.height_m < 2.1 * 0.9


@pytest.fixture(scope="module")
def width_errors() -> dict[float, list[float]]:
    """Width errors (fractions) of five rendered scenes per distance, bearings −8° … +8°."""
    out: dict[float, list[float]] = {}
    for distance in (2.0, 3.0):
        out[distance] = []
        for k in range(5):
            azimuth = -8.0 + 4.0 * k
            sc = scene(distance, azimuth, seed=100 + k)
            o = extract_obstacle(sc.image, distance, math.radians(azimuth), extrinsics=EXT,
                                 camera=CAMERA, params=PARAMS)
            assert o.source == "fused"
            out[distance].append(o.width_m / 0.11 - 1.0)
    return out


class TestWidthAccuracy:
    """The width is what the planner inflates: an undersized obstacle is flown closer than the
    safety radius, an oversized one only costs a wider detour. So the bounds are asymmetric.

    The method's accuracy on the rendered column (``avoidd bench fusion``: 1–2 % mean): each
    side is placed at the gradient peak to a fraction of a pixel, but which side is lit moves
    the step by up to about a pixel, so single scenes scatter by ±1.2 px (−2.5 … +3.8 % over
    3–5 m and many seeds) while the mean over scenes stays within ±0.8 %. Hence: no scene more
    than 1.5 px narrower (3 px wider); the mean over five scenes at 2 m and at 3 m no more than
    1 % narrower (2 % wider). Dropping the silhouette term ``w/2`` of ``w·Z/(f_x − w/2)`` makes
    the width 2.5 % (2 m) and 1.8 % (3 m) short; a 0.92 factor 8 %: both fail.
    """

    @pytest.mark.parametrize("distance", [2.0, 3.0])
    def test_no_scene_much_narrower(self, width_errors: dict[float, list[float]],
                                    distance: float) -> None:
        for e in width_errors[distance]:
            px = e * width_px(0.11, distance)
            assert -1.5 <= px <= 3.0, f"{100 * e:+.2f} % = {px:+.2f} px at {distance} m"

    @pytest.mark.parametrize("distance", [2.0, 3.0])
    def test_no_bias_towards_narrow(self, width_errors: dict[float, list[float]],
                                    distance: float) -> None:
        mean = sum(width_errors[distance]) / len(width_errors[distance])
        assert -0.01 <= mean <= 0.02, f"mean width error {100 * mean:+.2f} % at {distance} m"


#: The widest obstacle a field may hold that the camera is asked to measure: the trunks and wire
#: poles of §2.6 (a concrete distribution pole is 0.2–0.4 m at its foot, field trees' trunks
#: well under 1 m; shelter belts and pylons are the paper's "large obstacles", §2.2).
WIDEST_FIELD_OBSTACLE_M = 1.0
#: The tallest: a wire pole of a rural distribution line, up to 12 m (trees in the field are
#: lower or are the paper's "large obstacles"); four times the highest spraying altitude (3 m).
TALLEST_FIELD_OBSTACLE_M = 12.0


class TestFallbackBounds:
    """An obstacle that cannot be measured must be assumed at least as large as the field's
    obstacles can be: never narrower than the widest, never lower than the tallest."""

    @pytest.mark.parametrize("range_m", [1.0, 4.0, 10.0, 30.0])  # the radar's 1–30 m (Table 1)
    def test_radar_only_size_bounds_every_field_obstacle(self, range_m: float) -> None:
        """No outline at all: at least the widest and tallest obstacle, and wider still by at
        least the radar's own ±1σ bearing noise (1°, the bench's) on each side."""
        flat = np.full((CAMERA.height, CAMERA.width, 3), 120, dtype=np.uint8)
        o = extract_obstacle(flat, range_m, 0.0, extrinsics=EXT, camera=CAMERA, params=PARAMS)
        assert o.source == "radar_only"
        assert o.height_m >= TALLEST_FIELD_OBSTACLE_M
        assert o.width_m >= WIDEST_FIELD_OBSTACLE_M + 2 * range_m * math.tan(math.radians(1.0))

    def test_radar_only_obstacle_is_at_the_radar_point(self) -> None:
        """Without an outline the obstacle is placed where the radar saw it: its reflecting point
        in the body frame (the radar ``L_r`` ahead of and ``H_r − H_u`` below the body origin),
        at the radar's bearing, with the caller's timestamp — this is what the planner avoids."""
        flat = np.full((CAMERA.height, CAMERA.width, 3), 120, dtype=np.uint8)
        r, az, el = 5.0, math.radians(10.0), 0.05
        o = extract_obstacle(flat, r, az, extrinsics=EXT, camera=CAMERA, params=PARAMS,
                             elevation_rad=el, t=7.25)
        assert o.source == "radar_only"
        m = VEHICLE.mounting
        flat_r = r * math.cos(el)
        assert o.position_m == pytest.approx((flat_r * math.sin(az),
                                              flat_r * math.cos(az) + m.l_r_m,
                                              r * math.sin(el) + m.h_r_m - m.h_u_m), abs=1e-9)
        assert (o.range_m, o.azimuth_rad, o.t) == (r, az, 7.25)

    def test_default_params_bound_the_field(self) -> None:
        """The defaults themselves (what the daemon runs with), read without a radar config."""
        p = ContourParams()
        assert p.fallback_width_m >= WIDEST_FIELD_OBSTACLE_M
        assert p.fallback_height_m >= TALLEST_FIELD_OBSTACLE_M

    def test_one_sided_outline_is_at_least_the_widest(self) -> None:
        """An outline that never shows both sides is given a width that bounds the field's."""
        cam = scale_camera(CAMERA, 480, 270)
        (u, v), = project(radar_to_cartesian(4.0, 0.0), EXT, cam)[0]
        image = np.full((270, 480, 3), 200, dtype=np.uint8)
        image[int(v) - 80:int(v) + 41, int(u):] = 60
        blurred = np.asarray(cv2.GaussianBlur(image, (0, 0), 1.0), dtype=np.uint8)
        o = extract_obstacle(blurred, 4.0, 0.0, extrinsics=EXT, camera=cam, params=PARAMS)
        assert o.source == "fused"
        assert o.width_m >= WIDEST_FIELD_OBSTACLE_M + 2 * 4.0 * math.tan(math.radians(1.0))


class TestFallback:
    def test_empty_field_is_radar_only(self) -> None:
        """No column: the radar's target with the documented conservative size."""
        empty = rendered(None, seed=5)
        r = 4.0
        o = extract_obstacle(empty.image, r, 0.0, extrinsics=EXT, camera=CAMERA, params=PARAMS)
        assert o.source == "radar_only"
        lateral = r * math.tan(math.radians(PARAMS.azimuth_error_deg))
        assert o.width_m == pytest.approx(PARAMS.fallback_width_m + 2 * lateral)
        assert o.height_m == PARAMS.fallback_height_m
        assert o.area_px == 0
        # The box is that size around the projected radar point, cut at the image's edges.
        (u, v), = project(radar_to_cartesian(r, 0.0), EXT, CAMERA)[0]
        half_w = o.width_m / 2 * CAMERA.fx / (r + 0.13)
        half_h = o.height_m / 2 * CAMERA.fy / (r + 0.13)
        assert o.bbox_px is not None
        expected = (u - half_w, max(0.0, v - half_h), u + half_w, min(CAMERA.height, v + half_h))
        assert o.bbox_px == pytest.approx(expected, abs=1.5)

    def test_outside_the_view_has_no_box(self) -> None:
        """A target at 40° is outside the camera's ±35° view: radar_only without a box."""
        image = np.zeros((CAMERA.height, CAMERA.width, 3), dtype=np.uint8)
        o = extract_obstacle(image, 5.0, math.radians(40), extrinsics=EXT, camera=CAMERA)
        assert o.source == "radar_only"
        assert o.bbox_px is None

    def test_wrong_image_size(self) -> None:
        """An image of another size than the camera's is a ValueError (scale the camera)."""
        with pytest.raises(ValueError, match="scale the camera"):
            extract_obstacle(np.zeros((10, 10, 3), dtype=np.uint8), 3.0, 0.0, extrinsics=EXT,
                             camera=CAMERA)


class TestDrawnShapes:
    def test_leaning_bar(self) -> None:
        """A dark bar leaning 8° on a grey card: slope, width across the axis, box."""
        image = np.full((600, 400, 3), 190, dtype=np.uint8)
        lean, width, top, bottom, x_mid = math.radians(8), 24.0, 80, 540, 200.0
        b = math.tan(lean)
        half = width / 2 / math.cos(lean)  # horizontal half-span of a bar `width` across
        xs = [x_mid + b * (y - 310) for y in (top, bottom)]
        poly = np.array([[xs[0] - half, top], [xs[0] + half, top], [xs[1] + half, bottom],
                         [xs[1] - half, bottom]])
        cv2.fillConvexPoly(image, np.round(poly * 16).astype(np.int32), (60, 60, 60),
                           cv2.LINE_8, shift=4)
        # What was drawn (OpenCV fills both end pixels): the truth to measure against.
        dark = image[..., 0] < 125
        span = float(dark[310].sum())
        rows = np.flatnonzero(dark.any(axis=1))
        blurred = np.asarray(cv2.GaussianBlur(image, (0, 0), 1.0), dtype=np.uint8)
        m = find_contour(blurred, SearchWindow.pixels(blurred.shape, (0, 0, 400, 600)),
                         ContourParams())
        assert m is not None
        assert m.axis[1] == pytest.approx(b, abs=0.01)
        assert m.width_px == pytest.approx(span * math.cos(lean), abs=0.5)
        assert m.height_px == pytest.approx(rows[-1] - rows[0] + 1, abs=1.5)
        assert m.centre_u(310) == pytest.approx(x_mid, abs=1.0)

    def test_one_sided_outline_gets_the_fallback_width(self) -> None:
        """An edge seen from one side only (a dark slab running out of the picture to the
        right) has no measurable width: the fallback width, with the measured height."""
        cam = scale_camera(CAMERA, 480, 270)
        (u, v), = project(radar_to_cartesian(4.0, 0.0), EXT, cam)[0]
        image = np.full((270, 480, 3), 200, dtype=np.uint8)
        top, bottom = int(v) - 80, int(v) + 40
        image[top:bottom + 1, int(u):] = 60
        blurred = np.asarray(cv2.GaussianBlur(image, (0, 0), 1.0), dtype=np.uint8)
        ex = extract(blurred, 4.0, 0.0, extrinsics=EXT, camera=cam, params=PARAMS)
        assert ex.match is not None
        assert ex.match.two_sided_rows == 0
        o = ex.obstacle
        assert o.source == "fused"
        lateral = 4.0 * math.tan(math.radians(PARAMS.azimuth_error_deg))
        assert o.width_m == pytest.approx(PARAMS.fallback_width_m + 2 * lateral)
        assert o.height_m == pytest.approx((bottom - top + 1) * 4.13 / cam.fy, rel=0.03)

    @pytest.mark.parametrize(("crown_rows", "wide"), [(40, True), (0, False)])
    def test_a_crown_on_the_trunk_makes_it_wide(self, crown_rows: int, wide: bool) -> None:
        """A dark trunk at the radar point under a textured crown wider than the search
        window: the trunk's width is measured, and the outline's rows that run out of the
        window (the crown) make the obstacle ``wide``; a one-pixel line across the trunk (a
        horizon, a wire) does not."""
        cam = scale_camera(CAMERA, 480, 270)
        (u, v), = project(radar_to_cartesian(6.0, 0.0), EXT, cam)[0]
        image = np.full((270, 480, 3), 200, dtype=np.uint8)
        x0, top = int(u) - 8, int(v) - 40
        image[top:int(v) + 60, x0:x0 + 17] = 60  # the trunk, 17 px: 0.3 m at 6 m
        image[int(v) + 20, :] = 120             # a line across it
        if crown_rows:
            cells = (np.indices((crown_rows, 480)) // 6).sum(axis=0) % 2
            image[top - crown_rows:top] = np.where(cells[..., None], 60, 170).astype(np.uint8)
        blurred = np.asarray(cv2.GaussianBlur(image, (0, 0), 1.0), dtype=np.uint8)
        ex = extract(blurred, 6.0, 0.0, extrinsics=EXT, camera=cam, params=PARAMS)
        assert ex.match is not None
        assert ex.obstacle.source == "fused"
        assert ex.obstacle.width_m == pytest.approx(0.3, rel=0.25)
        assert ex.obstacle.wide is wide
        assert (ex.match.wide_rows >= crown_rows) if wide else (
            0 < ex.match.wide_rows < PARAMS.min_height_px)
        assert ex.obstacle.as_dict()["wide"] is wide

    def test_two_bars_the_one_at_the_radar(self) -> None:
        """Of two equal bars, the one the radar band reaches is chosen."""
        image = np.full((300, 400, 3), 200, dtype=np.uint8)
        cv2.rectangle(image, (80, 40), (100, 260), (50, 50, 50), -1)
        cv2.rectangle(image, (280, 40), (300, 260), (50, 50, 50), -1)
        window = SearchWindow.pixels(image.shape, (0, 0, 400, 300), band_u=(270.0, 310.0))
        m = find_contour(image, window, ContourParams())
        assert m is not None
        assert 278 <= m.bbox_px[0] <= 282
        assert 299 <= m.bbox_px[2] <= 303


POLES = ["leaning_pole_07.jpg", "leaning_pole_08.jpg", "leaning_pole_11.jpg",
         "leaning_pole_13.jpg", "leaning_pole_14.jpg", "leaning_pole_16.jpg"]
KNOWN_MISSES = {
    "leaning_pole_07.jpg": "the wires leaving the pole top join its outline and pull its axis",
    "leaning_pole_14.jpg": "the ditch's texture joins the pole's base and runs to the bottom",
}


def pole_image(name: str) -> tuple[Any, list[float]]:
    """The small/ photo and its first (main pole) box ÷ 4; skips without ../shared/data."""
    folder = shared_path("obstacles")
    notes = json.loads((folder / "annotations.json").read_text(encoding="utf-8"))
    image = cv2.imread(str(folder / "poles" / "small" / name))
    assert image is not None, name
    return image, [c / 4 for c in notes[f"obstacles/poles/{name}"]["objects"][0]["bbox"]]


def aimed_window(image: Any, box: list[float]) -> SearchWindow:
    """A radar bearing at the pole's centre column: the bench's ``aimed`` search."""
    cx, bw = (box[0] + box[2]) / 2, box[2] - box[0]
    return SearchWindow.pixels(image.shape, (cx - bw, 0, cx + bw, image.shape[0]),
                               band_u=(cx - bw / 4, cx + bw / 4))


@pytest.mark.data
class TestRealPoles:
    @pytest.mark.parametrize("name", [
        pytest.param(n, marks=pytest.mark.xfail(reason=KNOWN_MISSES[n], strict=True))
        if n in KNOWN_MISSES else n for n in POLES])
    def test_obstacle_in_the_pole_box(self, name: str) -> None:
        """Searched at the pole's column, the obstacle lies in the annotated box (±10 px): at
        least 90 % of it inside, at least half the box's height, not starting in the sky above
        the pole's top, taller than 3× its width."""
        image, box = pole_image(name)
        m = find_contour(image, aimed_window(image, box), ContourParams())
        assert m is not None
        x0, y0, x1, y1 = m.bbox_px
        g = (box[0] - 10, box[1] - 10, box[2] + 10, box[3] + 10)
        inside = (max(0.0, min(x1, g[2]) - max(x0, g[0])) * max(0.0, min(y1, g[3]) - max(y0, g[1]))
                  / ((x1 - x0) * (y1 - y0)))
        assert inside >= 0.9
        assert min(y1, box[3]) - max(y0, box[1]) >= 0.5 * (box[3] - box[1])
        assert y0 >= g[1]
        assert m.height_px > 3 * m.width_px

    @pytest.mark.parametrize("name", POLES)
    def test_tallest_outline_overlaps_the_pole(self, name: str) -> None:
        """Over the whole image the tallest outline overlaps the pole's box (the README's
        check, with this pipeline's edge map)."""
        image, box = pole_image(name)
        h, w = image.shape[:2]
        tallest = candidates(image, SearchWindow.pixels(image.shape, (0, 0, w, h)),
                             ContourParams())[0]
        x0, y0, x1, y1 = tallest.extent_px
        assert x0 < box[2]
        assert x1 > box[0]
        assert y0 < box[3]
        assert y1 > box[1]


class TestDetectCommand:
    def test_json_on_a_rendered_frame(self, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
        """``avoidctl detect IMAGE --range 4 --json`` finds the column (default config)."""
        sc = scene(4.0, 3.0, seed=6)
        path = tmp_path / "frame.png"
        assert cv2.imwrite(str(path), sc.image)
        annotated = tmp_path / "out" / "annotated.png"
        status = ctl(["detect", str(path), "--range", "4.02", "--azimuth", "3.5", "--json",
                      "--annotate", str(annotated)])
        assert status == 0
        doc = json.loads(capsys.readouterr().out)
        assert set(doc) >= {"range_m", "azimuth_deg", "width_m", "height_m", "bbox_px", "source"}
        assert doc["source"] == "fused"
        assert doc["range_m"] == 4.02
        assert -1.5 <= width_error_px(doc["width_m"], 4.0) <= 3.0  # TestWidthAccuracy
        assert doc["height_m"] == pytest.approx(2.1, rel=0.05)
        assert box_error(doc["bbox_px"], sc.bbox_px) <= 3
        drawn = cv2.imread(str(annotated))
        assert drawn is not None
        assert drawn.shape == sc.image.shape

    def test_resized_stream_scales_the_intrinsics(self, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
        """A half-size frame of the same camera is measured with halved intrinsics."""
        half = scale_camera(CAMERA, 960, 540)
        sc = scene(3.0, seed=7, camera=half)
        path = tmp_path / "half.png"
        assert cv2.imwrite(str(path), sc.image)
        assert ctl(["detect", str(path), "--range", "3", "--json"]) == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc["source"] == "fused"
        assert doc["height_m"] == pytest.approx(2.1, rel=0.05)
        assert box_error(doc["bbox_px"], sc.bbox_px) <= 3

    def test_crop_and_missing_file(self, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
        """Another aspect ratio exits 2 with the reason; an unreadable image exits 1."""
        crop = tmp_path / "crop.png"
        assert cv2.imwrite(str(crop), np.zeros((100, 100, 3), dtype=np.uint8))
        assert ctl(["detect", str(crop), "--range", "3"]) == 2
        assert "aspect ratio" in capsys.readouterr().err
        assert ctl(["detect", str(tmp_path / "none.png"), "--range", "3"]) == 1
        assert "cannot read image" in capsys.readouterr().err

    def test_text_output_and_bad_range(self, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
        """Without --json one line; a non-positive range is a usage error."""
        empty = render(None, camera=scale_camera(CAMERA, 480, 270), extrinsics=EXT,
                       radar_height_m=HOVER, seed=8)
        path = tmp_path / "empty.png"
        assert cv2.imwrite(str(path), empty.image)
        assert ctl(["detect", str(path), "--range", "5"]) == 0
        assert capsys.readouterr().out.startswith("radar_only: range 5.00 m")
        with pytest.raises(SystemExit) as exc:
            ctl(["detect", str(path), "--range", "-1"])
        assert exc.value.code == 2


def _prerender() -> None:
    """Under ``make mutate`` only: render the frames these tests use once, while mutmut's fork
    server collects them, so that each forked mutant run reads them instead of drawing them
    again (~0.5 s each). They are drawn before any mutant is active, with the unmutated
    projection: the scene stays the truth a mutant's measurement is checked against."""
    for distance, azimuth, seed in ((3.0, 0.0, 1), (5.0, 6.0, 2), (4.0, 0.0, 3)):
        scene(distance, azimuth, seed=seed)
    for distance in (2.0, 3.0):
        for k in range(5):
            scene(distance, -8.0 + 4.0 * k, seed=100 + k)
    rendered(Column(4.0, math.radians(12.0)), camera=distorted_camera(), seed=9)
    rendered(Column(3.0), radar_height_m=VEHICLE.mounting.h_r_m, seed=4)
    rendered(None, seed=5)


if "mutmut" in sys.modules:
    _prerender()
