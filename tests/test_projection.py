"""Tests for avoidd.perception.projection: Eq. 1–4 with the paper's numbers (§3.1, Table 3)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from avoidd.config import CameraConfig, load_vehicle
from avoidd.perception.projection import (
    Extrinsics,
    back_project,
    bearing_to_pixel,
    ground_point,
    metric_size,
    pixel_size,
    pixel_to_bearing,
    project,
    radar_to_cartesian,
    reduce_camera,
    scale_camera,
)

ROOT = Path(__file__).resolve().parent.parent
VEHICLE = load_vehicle(ROOT / "configs" / "vehicle.toml")
CAMERA = VEHICLE.camera

# The paper's numbers, written out: Table 3 M1 and §3.1's T = T_r − T_c = [0, 130, −280] mm.
FX, FY, CX, CY = 1353.4, 1354.5, 987.9, 556.8
T_PAPER = (0.0, 0.13, -0.28)
H_R = 0.18  # §3.1: radar 180 mm above the ground


def paper_extrinsics(**rotation: float) -> Extrinsics:
    return Extrinsics.from_geometry(T_PAPER, **rotation)


def distorted_camera() -> CameraConfig:
    return CAMERA.model_copy(update={"distortion": (-0.12, 0.05, 0.001, -0.0005, -0.01)})


class TestPaperGeometry:
    def test_config_is_the_paper(self) -> None:
        """The shipped vehicle file holds Table 3's M1 and §3.1's T."""
        m1 = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
        np.testing.assert_allclose(CAMERA.camera_matrix, m1)
        np.testing.assert_allclose(VEHICLE.mounting.radar_to_camera_m, T_PAPER, atol=1e-12)

    def test_extrinsics_of_an_unrotated_camera(self) -> None:
        """M2 is the axis change only: body (right, forward, up) → OpenCV (right, down, fwd)."""
        ext = Extrinsics.from_config(VEHICLE.mounting)
        np.testing.assert_allclose(ext.rotation, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
        # T in the camera frame: 0 right, 0.28 m *down* (the radar is below), 0.13 m ahead.
        np.testing.assert_allclose(ext.translation, [0.0, 0.28, 0.13], atol=1e-12)

    @pytest.mark.parametrize("r", [3.0, 4.0, 5.0])
    def test_boresight_target(self, r: float) -> None:
        """A target dead ahead at R lands on the principal column, 0.28 m·f_y/(R + 0.13) below.

        The radar point (0, R, 0) is 0.13 m further from the camera than from the radar and
        0.28 m below the camera: u = c_x, v = c_y + f_y·0.28/(R + 0.13), Z_c = R + 0.13.
        """
        pixels, depth = project(radar_to_cartesian(r, 0.0), Extrinsics.from_config(
            VEHICLE.mounting), CAMERA)
        assert pixels[0, 0] == pytest.approx(CX, abs=1e-9)
        assert pixels[0, 1] == pytest.approx(CY + FY * 0.28 / (r + 0.13), abs=1e-9)
        assert depth[0] == pytest.approx(r + 0.13)

    def test_boresight_pixels_by_hand(self) -> None:
        """The same three pixels as numbers: v = 677.97, 648.63, 630.73 for 3, 4, 5 m."""
        pixels, _ = project(radar_to_cartesian([3.0, 4.0, 5.0], 0.0), paper_extrinsics(), CAMERA)
        np.testing.assert_allclose(pixels[:, 1], [677.97, 648.63, 630.73], atol=0.01)

    @pytest.mark.parametrize("r", [3.0, 4.0, 5.0])
    def test_eq1_ground_point_is_the_obstacles_foot(self, r: float) -> None:
        """Eq. 1 literally, z = −H_r: the foot is H_c = 0.46 m below the camera."""
        pixels, _ = project(ground_point(r, 0.0, H_R), paper_extrinsics(), CAMERA)
        assert pixels[0, 1] == pytest.approx(CY + FY * (0.28 + H_R) / (r + 0.13), abs=1e-9)
        assert ground_point(r, 0.0, H_R)[0].tolist() == pytest.approx([0.0, r, -H_R])

    @pytest.mark.parametrize("deg", [-20.0, -5.0, 5.0, 20.0])
    def test_azimuth_to_the_right_is_right_in_the_image(self, deg: float) -> None:
        """α > 0 (right) gives u > c_x; exactly u = c_x + f_x·R sin α / (R cos α + 0.13)."""
        r, a = 4.0, math.radians(deg)
        pixels, _ = project(radar_to_cartesian(r, a), paper_extrinsics(), CAMERA)
        assert (pixels[0, 0] > CX) == (deg > 0)
        assert pixels[0, 0] == pytest.approx(CX + FX * r * math.sin(a) / (r * math.cos(a) + 0.13))

    def test_elevation_moves_the_point_up(self) -> None:
        """A target above the radar's boresight plane is higher in the image (smaller v)."""
        ext = paper_extrinsics()
        flat, _ = project(radar_to_cartesian(4.0, 0.0, 0.0), ext, CAMERA)
        up, _ = project(radar_to_cartesian(4.0, 0.0, math.radians(5)), ext, CAMERA)
        assert up[0, 1] < flat[0, 1]

    def test_behind_the_camera_is_nan(self) -> None:
        """Points at or behind the camera plane have no pixel."""
        pixels, depth = project([[0.0, -1.0, 0.0], [0.0, 2.0, 0.0]], paper_extrinsics(), CAMERA)
        assert np.isnan(pixels[0]).all()
        assert depth[0] < 0
        assert np.isfinite(pixels[1]).all()


class TestMountingRotation:
    @pytest.mark.parametrize("yaw", [-15.0, 10.0])
    def test_yaw_turns_the_view_right(self, yaw: float) -> None:
        """Yawed by ψ, a target at bearing ψ is near the centre; by hand (module docstring):
        u = c_x − f_x·0.13 sin ψ / (R + 0.13 cos ψ), v = c_y + f_y·0.28/(R + 0.13 cos ψ)."""
        r, psi = 4.0, math.radians(yaw)
        ext = paper_extrinsics(yaw_deg=yaw)
        pixels, _ = project(radar_to_cartesian(r, psi), ext, CAMERA)
        den = r + 0.13 * math.cos(psi)
        assert pixels[0, 0] == pytest.approx(CX - FX * 0.13 * math.sin(psi) / den)
        assert pixels[0, 1] == pytest.approx(CY + FY * 0.28 / den)
        # What was straight ahead is now on the other side.
        ahead, _ = project(radar_to_cartesian(r, 0.0), ext, CAMERA)
        assert (ahead[0, 0] < CX) == (yaw > 0)

    def test_pitch_up_moves_the_horizon_down(self) -> None:
        """Pitched up by θ, a far target on the horizon is f_y·tan θ below the centre."""
        ext = paper_extrinsics(pitch_deg=5.0)
        pixels, _ = project(radar_to_cartesian(1e6, 0.0), ext, CAMERA)
        assert pixels[0, 1] == pytest.approx(CY + FY * math.tan(math.radians(5.0)), abs=1e-3)

    def test_roll_lowers_the_right_side(self) -> None:
        """Rolled 90° right side down, the body's right is the image's up."""
        ext = paper_extrinsics(roll_deg=90.0)
        a = math.radians(10)
        pixels, _ = project(radar_to_cartesian(1e6, a), ext, CAMERA)
        assert pixels[0, 0] == pytest.approx(CX, abs=1e-3)
        assert pixels[0, 1] == pytest.approx(CY - FY * math.tan(a), abs=1e-3)

    def test_matches_opencv_projectpoints(self) -> None:
        """With a rotated, distorting camera, project() equals cv2.projectPoints with M2."""
        cam = distorted_camera()
        ext = paper_extrinsics(roll_deg=3.0, pitch_deg=-4.0, yaw_deg=7.0)
        rng = np.random.default_rng(1)
        pts = radar_to_cartesian(rng.uniform(2, 20, 50), rng.uniform(-0.4, 0.4, 50),
                                 rng.uniform(-0.2, 0.2, 50))
        rvec, _ = cv2.Rodrigues(ext.rotation)
        expected, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, ext.translation,
                                        cam.camera_matrix, cam.dist_coeffs)
        pixels, _ = project(pts, ext, cam)
        np.testing.assert_allclose(pixels, expected.reshape(-1, 2), atol=1e-6)


class TestInverse:
    @pytest.mark.parametrize("camera", [CAMERA, distorted_camera()], ids=["pinhole", "distorted"])
    def test_pixel_bearing_pixel(self, camera: CameraConfig) -> None:
        """pixel → bearing → pixel is the identity over the image."""
        ext = paper_extrinsics(pitch_deg=2.0, yaw_deg=-3.0)
        rng = np.random.default_rng(2)
        px = np.stack([rng.uniform(0, camera.width, 200), rng.uniform(0, camera.height, 200)],
                      axis=-1)
        az, el = pixel_to_bearing(px, ext, camera)
        np.testing.assert_allclose(bearing_to_pixel(az, el, ext, camera), px, atol=1e-3)

    def test_centre_column_bearing(self) -> None:
        """The principal point looks straight ahead; a column to the right has positive azimuth."""
        az, el = pixel_to_bearing([[CX, CY], [CX + FX, CY]], paper_extrinsics(), CAMERA)
        assert az[0] == pytest.approx(0.0, abs=1e-12)
        assert el[0] == pytest.approx(0.0, abs=1e-12)
        assert az[1] == pytest.approx(math.pi / 4)

    @settings(max_examples=200, deadline=None)
    @given(x=st.floats(-1.0, 1.0), y=st.floats(-0.6, 0.6), z=st.floats(0.2, 60.0),
           roll=st.floats(-30, 30), pitch=st.floats(-30, 30), yaw=st.floats(-45, 45))
    def test_project_then_back_project(self, x: float, y: float, z: float, roll: float,
                                       pitch: float, yaw: float) -> None:
        """Projecting a point in front of the camera and back-projecting it at its depth
        gives the point back."""
        ext = paper_extrinsics(roll_deg=roll, pitch_deg=pitch, yaw_deg=yaw)
        point = ext.camera_to_radar([x * z, y * z, z])
        pixels, depth = project(point, ext, CAMERA)
        assert depth[0] == pytest.approx(z)
        np.testing.assert_allclose(back_project(pixels, depth, ext, CAMERA), point,
                                   atol=1e-9 * max(1.0, z))

    def test_back_project_with_distortion(self) -> None:
        """The iterative undistortion recovers points to a micrometre at 5 m."""
        cam, ext = distorted_camera(), paper_extrinsics(pitch_deg=3.0)
        rng = np.random.default_rng(3)
        cam_pts = np.stack([rng.uniform(-0.5, 0.5, 100), rng.uniform(-0.3, 0.3, 100),
                            np.ones(100)], axis=-1) * 5.0
        points = ext.camera_to_radar(cam_pts)
        pixels, depth = project(points, ext, cam)
        np.testing.assert_allclose(back_project(pixels, depth, ext, cam), points, atol=1e-4)

    def test_metric_size(self) -> None:
        """§2.3: 47 px wide and 890 px tall at Z = 3.185 m is w·Z/f_x by h·Z/f_y."""
        w, h = metric_size(47.0, 890.0, 3.185, CAMERA)
        assert float(w) == pytest.approx(47.0 * 3.185 / FX)
        assert float(h) == pytest.approx(890.0 * 3.185 / FY)
        back = pixel_size(w, h, 3.185, CAMERA)
        assert [float(v) for v in back] == pytest.approx([47.0, 890.0])


class TestScaleCamera:
    def test_half_size_stream(self) -> None:
        """Half the image: half the focal lengths, the principal point about the corner."""
        half = scale_camera(CAMERA, 960, 540)
        assert (half.fx, half.fy) == pytest.approx((FX / 2, FY / 2))
        assert (half.cx, half.cy) == pytest.approx(((CX + 0.5) / 2 - 0.5, (CY + 0.5) / 2 - 0.5))
        point = radar_to_cartesian(4.0, math.radians(6.0))
        full, _ = project(point, paper_extrinsics(), CAMERA)
        small, _ = project(point, paper_extrinsics(), half)
        np.testing.assert_allclose(small, (full + 0.5) / 2 - 0.5, atol=1e-9)

    def test_crop_is_refused(self) -> None:
        """Another aspect ratio is a crop: ValueError naming both sizes."""
        with pytest.raises(ValueError, match=r"612x816.*1920x1080"):
            scale_camera(CAMERA, 612, 816)


class TestReduceCamera:
    @pytest.mark.parametrize("factor", [2, 4, 8])
    def test_exact_scale_about_the_corner(self, factor: int) -> None:
        """A DCT-scaled decode: a point lands at (u + ½)/f − ½, whatever the size rounding."""
        odd = CAMERA.model_copy(update={"width": 1921, "height": 1081})
        small = reduce_camera(odd, factor)
        assert (small.width, small.height) == (-(-1921 // factor), -(-1081 // factor))
        assert (small.fx, small.fy) == pytest.approx((FX / factor, FY / factor))
        point = radar_to_cartesian(4.0, math.radians(-9.0), math.radians(2.0))
        full, _ = project(point, paper_extrinsics(), odd)
        reduced, _ = project(point, paper_extrinsics(), small)
        np.testing.assert_allclose(reduced, (full + 0.5) / factor - 0.5, atol=1e-9)

    def test_one_is_the_camera_and_others_refused(self) -> None:
        """Factor 1 is the camera itself; 3 is not a JPEG reduction: ValueError naming it."""
        assert reduce_camera(CAMERA, 1) is CAMERA
        with pytest.raises(ValueError, match=r"reduction must be one of .* got 3"):
            reduce_camera(CAMERA, 3)
