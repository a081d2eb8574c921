"""The camera emulator (sitl.world.camera) and its MJPEG delivery (sitl.world.camera_server).

Geometry against avoidd's own camera model (§2.2.1 Eq. 1–4, Table 3 scaled to the render size):
a pole's silhouette and foot and the horizon land where avoidd.perception.projection puts them.
avoidd's contour extraction (§2.3) measures the rendered pole. avoidd's real Camera reads the
HTTP stream through OpenCV's FFmpeg backend and notices when it goes silent. No mocks: real
OpenCV, real HTTP on loopback.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from structlog.testing import capture_logs

from avoidd.config import CameraConfig, load_vehicle
from avoidd.perception.contour import ContourParams, extract_obstacle
from avoidd.perception.projection import Extrinsics, project
from avoidd.sensors.camera import Camera
from sitl.world.camera import GROUND, SKY, CameraRenderer, FrameClock, camera_config
from sitl.world.camera_server import CameraFeed, CameraSensor, MjpegServer
from sitl.world.pose import Pose, body_to_ned, sensor_position_ned
from sitl.world.scene import Pole, Scene, Tree

ROOT = Path(__file__).resolve().parent.parent
VEHICLE = load_vehicle(ROOT / "configs" / "vehicle.toml")
MOUNT = VEHICLE.mounting
EXT = Extrinsics.from_config(MOUNT)
PARAMS = ContourParams.for_radar(VEHICLE.radar)
W, H = 480, 270
WEST = -math.pi / 2  # the §2.6 flights head west


def pole_scene(north: float, east: float, diameter: float = 0.3) -> Scene:
    return Scene("test", (Pole("pole", north, east, diameter, 8.0),), ground_down_m=MOUNT.h_u_m)


def to_radar(points_ned: np.ndarray, pose: Pose) -> np.ndarray:
    """NED points → avoidd's radar frame (body axes, origin at T_r; Eq. 4)."""
    body = (np.asarray(points_ned, dtype=float) - pose.position_ned) @ body_to_ned(pose)
    return np.asarray(body - MOUNT.radar_translation_m)


def expected_pixels(points_ned: np.ndarray, pose: Pose, camera: CameraConfig) -> np.ndarray:
    pixels, depth = project(to_radar(points_ned, pose), EXT, camera)
    assert (depth > 0).all()
    return pixels


def silhouette_ned(pole: Pole, pose: Pose, camera_ned: np.ndarray, up: float,
                   ground_down: float) -> np.ndarray:
    """The two points where the camera's lines of sight touch the pole at height ``up``."""
    axis = np.array([pole.north_m, pole.east_m])
    to_cam = camera_ned[:2] - axis
    d = float(np.linalg.norm(to_cam))
    r = pole.diameter_m / 2
    base = math.atan2(to_cam[1], to_cam[0])
    half = math.acos(r / d)  # the tangent points seen from the axis
    return np.array([(axis[0] + r * math.cos(base + s * half),
                      axis[1] + r * math.sin(base + s * half), ground_down - up)
                     for s in (-1, 1)])


POSES = [
    Pose(0.0, 0.0, -2.0, yaw_rad=WEST),
    Pose(1.0, 3.0, -1.0, yaw_rad=WEST + 0.3, pitch_rad=-0.08, roll_rad=0.06),
    Pose(-2.0, -4.0, -3.0, yaw_rad=math.radians(200.0), pitch_rad=0.05, roll_rad=-0.1),
]


class TestGeometry:
    @pytest.mark.parametrize("pose", POSES)
    @pytest.mark.parametrize("distortion", [(0.0,) * 5, (-0.15, 0.04, 0.0, 0.0, 0.0)])
    def test_pole_where_the_camera_model_puts_it(self, pose: Pose,
                                                 distortion: tuple[float, ...]) -> None:
        """A pole 12 m ahead, 2° right: its silhouette edges at two heights and its foot are
        within a pixel of avoidd's projection (Eq. 3, Table 3 at 480×270, and the lens model)
        of the same points, for level and tilted vehicles."""
        heading = pose.yaw_rad + math.radians(2.0)
        north = pose.north_m + 12.0 * math.cos(heading)
        east = pose.east_m + 12.0 * math.sin(heading)
        scene = pole_scene(north, east)
        vehicle_camera = VEHICLE.camera.model_copy(update={"distortion": distortion})
        renderer = CameraRenderer(scene, vehicle_camera, MOUNT, width=W, height=H, seed=3)
        cam = renderer.camera
        layers = renderer.render_layers(pose)
        mask = layers.labels == 2
        assert mask.any()
        camera_ned = sensor_position_ned(pose, MOUNT.camera_translation_m)
        pole = scene.obstacles[0]
        assert isinstance(pole, Pole)
        for up in (1.0, 2.5):
            left, right = expected_pixels(
                silhouette_ned(pole, pose, camera_ned, up, scene.ground_down_m), pose, cam)
            row = round((left[1] + right[1]) / 2)
            cols = np.nonzero(mask[row])[0]
            assert cols.size, f"no pole pixels on row {row}"
            # The mask covers pixel centres inside the silhouette: its first and last columns
            # are within half a pixel inside the true edges.
            lo, hi = sorted((left[0], right[0]))
            assert cols[0] == pytest.approx(lo + 0.5, abs=1.0)
            assert cols[-1] == pytest.approx(hi - 0.5, abs=1.0)
        # The lowest point of the silhouette: the base circle's point nearest the camera.
        toward = camera_ned[:2] - (north, east)
        near = np.array([north, east]) + pole.diameter_m / 2 * toward / np.linalg.norm(toward)
        foot = expected_pixels(np.array([[near[0], near[1], scene.ground_down_m]]), pose,
                               cam)[0]
        rows = np.nonzero(mask[:, round(foot[0])])[0]
        assert rows[-1] == pytest.approx(foot[1] - 0.5, abs=1.5)
        # Everything under the pole's foot is ground, above the horizon sky.
        assert layers.labels[min(H - 1, rows[-1] + 3), round(foot[0])] == GROUND

    @pytest.mark.parametrize("pitch_deg", [-10.0, 0.0, 8.0])
    def test_horizon_row_for_the_pitch(self, pitch_deg: float) -> None:
        """Level roll: the horizon is the row ``c_y + f_y·tan(pitch)`` (nose up lowers it),
        to a pixel, at every column; sky above it is blue and bright, the field below not."""
        renderer = CameraRenderer(pole_scene(100.0, 100.0), VEHICLE.camera, MOUNT, width=W,
                                  height=H, seed=4)
        cam = renderer.camera
        layers = renderer.render_layers(Pose(0.0, 0.0, -2.0, yaw_rad=WEST,
                                             pitch_rad=math.radians(pitch_deg)))
        expected = cam.cy + cam.fy * math.tan(math.radians(pitch_deg))
        first_ground = np.argmax(layers.labels == GROUND, axis=0)
        # The first ground row is the first pixel centre below the horizon line.
        assert np.abs(first_ground - math.ceil(expected)).max() <= 1
        img = layers.image.astype(float)
        sky = img[: max(1, int(expected) - 10)].reshape(-1, 3).mean(axis=0)
        field = img[int(expected) + 40:].reshape(-1, 3).mean(axis=0)
        assert sky[0] > sky[2]  # BGR: blue over red
        assert sky.mean() > field.mean() + 40

    def test_horizon_tilted_with_roll(self) -> None:
        """Rolled and yawed: the horizon passes through the projections (avoidd's Eq. 3) of
        far points level with the camera, within a pixel."""
        pose = Pose(5.0, -3.0, -2.5, yaw_rad=1.0, pitch_rad=0.03, roll_rad=math.radians(9.0))
        renderer = CameraRenderer(pole_scene(300.0, 300.0), VEHICLE.camera, MOUNT, width=W,
                                  height=H, seed=5)
        layers = renderer.render_layers(pose)
        camera_ned = sensor_position_ned(pose, MOUNT.camera_translation_m)
        far = [(camera_ned[0] + 1e5 * math.cos(pose.yaw_rad + a),
                camera_ned[1] + 1e5 * math.sin(pose.yaw_rad + a), camera_ned[2])
               for a in np.radians([-30.0, -15.0, 0.0, 15.0, 30.0])]
        pixels = expected_pixels(np.array(far), pose, renderer.camera)
        checked = 0
        for u, v in pixels:
            col = round(u)
            if not 0 <= col < W:
                continue
            column = layers.labels[:, col]
            first_ground = int(np.argmax(column == GROUND))
            assert first_ground == pytest.approx(v + 0.5, abs=1.0)
            assert (column[:first_ground] == SKY).all()
            checked += 1
        assert checked >= 3


def radar_target(pose: Pose, pole: Pole) -> tuple[float, float]:
    """What the radar measures of a pole: range to its near face and azimuth (its boresight
    plane, Eq. 1 with ε = 0), from the radar's true position."""
    radar = sensor_position_ned(pose, MOUNT.radar_translation_m)
    dn, de = pole.north_m - radar[0], pole.east_m - radar[1]
    return (math.hypot(dn, de) - pole.diameter_m / 2,
            (math.atan2(de, dn) - pose.yaw_rad + math.pi) % (2 * math.pi) - math.pi)


def pole_ahead(pose: Pose, distance: float, bearing_deg: float, seed: int
               ) -> tuple[Pole, CameraRenderer]:
    """A pole whose near face is ``distance`` from the radar at ``bearing_deg`` off the nose,
    and the camera that renders it."""
    radar = sensor_position_ned(pose, MOUNT.radar_translation_m)
    heading = pose.yaw_rad + math.radians(bearing_deg)
    reach = distance + 0.15
    scene = pole_scene(radar[0] + reach * math.cos(heading), radar[1] + reach * math.sin(heading))
    pole = scene.obstacles[0]
    assert isinstance(pole, Pole)
    return pole, CameraRenderer(scene, VEHICLE.camera, MOUNT, width=W, height=H, seed=seed)


class TestContourOnRenderedFrames:
    """avoidd's contour extraction (§2.3) on the emulator's frames, at 480×270.

    The method's accuracy on the bench's 1080p column (tests/test_contour.py): no frame more
    than 1.5 px narrower or 3 px wider than the true silhouette. Here the same bounds in pixels
    of the 480×270 image, where the 0.3 m pole is 24 px wide at 4 m and 8 px at 12 m: so
    −6 % … +13 % at 4 m, −18 % … +36 % at 12 m. Measured over 4–15 m, six bearings each:
    within ±0.75 px (±3 % at 4 m, ±9 % at 12 m).

    Nearer than about 3.5 m at 2 m altitude the 8 m pole fills the view top to bottom; its
    two sides are then separate outlines, each outside the radar's ±2° band once the pole is
    wider than the band, and the method falls back to the radar-only obstacle (or, at 3.5 m,
    matches one side and reports it far too wide): :meth:`test_near_pole_never_undersized`.
    """

    @pytest.mark.parametrize(("distance", "bearing_deg", "seed"),
                             [(4.0, 5.0, 2), (6.0, -6.0, 3), (8.0, 2.0, 4), (12.0, -3.0, 5)])
    def test_pole_found_and_sized(self, distance: float, bearing_deg: float, seed: int) -> None:
        pose = Pose(0.0, 0.0, -2.0, yaw_rad=WEST, pitch_rad=-0.02, roll_rad=0.01)
        pole, renderer = pole_ahead(pose, distance, bearing_deg, seed)
        image = renderer.render(pose)
        range_m, azimuth = radar_target(pose, pole)
        assert range_m == pytest.approx(distance, abs=1e-6)
        o = extract_obstacle(image, range_m, azimuth, extrinsics=EXT, camera=renderer.camera,
                             params=PARAMS)
        assert o.source == "fused"
        camera_ned = sensor_position_ned(pose, MOUNT.camera_translation_m)
        d = math.hypot(pole.north_m - camera_ned[0], pole.east_m - camera_ned[1])
        r = pole.diameter_m / 2
        true_px = 2 * renderer.camera.fx * r / math.sqrt(d * d - r * r)
        error_px = (o.width_m / pole.diameter_m - 1.0) * true_px
        assert -1.5 <= error_px <= 3.0, f"{o.width_m:.3f} m = {error_px:+.2f} px at {distance} m"
        assert math.degrees(o.azimuth_rad) == pytest.approx(math.degrees(azimuth), abs=1.0)

    @pytest.mark.parametrize("distance", [2.5, 3.0, 3.5])
    def test_near_pole_never_undersized(self, distance: float) -> None:
        """A pole filling the view top to bottom is never reported narrower than it is (the
        radar-only fallback or a wider outline): the planner's inflation stays safe."""
        pose = Pose(0.0, 0.0, -2.0, yaw_rad=WEST)
        radar = sensor_position_ned(pose, MOUNT.radar_translation_m)
        scene = pole_scene(radar[0], radar[1] - distance - 0.15)
        pole = scene.obstacles[0]
        assert isinstance(pole, Pole)
        renderer = CameraRenderer(scene, VEHICLE.camera, MOUNT, width=W, height=H, seed=8)
        range_m, azimuth = radar_target(pose, pole)
        o = extract_obstacle(renderer.render(pose), range_m, azimuth, extrinsics=EXT,
                             camera=renderer.camera, params=PARAMS)
        assert o.width_m >= pole.diameter_m

    @pytest.mark.parametrize(("distance", "altitude", "bearing_deg"),
                             [(3.5, 1.0, 10.0), (4.0, 2.0, 20.0), (4.0, 3.0, 10.0)])
    def test_near_pole_seen_from_one_side_says_so(self, distance: float, altitude: float,
                                                 bearing_deg: float) -> None:
        """Nearer than about 4 m, off the axis, the outline in the radar's band is one side of
        the pole: fused, at the stand-in width, and ``one_sided`` (the tracker does not size
        the pole by it)."""
        pose = Pose(0.0, 0.0, -altitude, yaw_rad=WEST)
        pole, renderer = pole_ahead(pose, distance, bearing_deg, seed=1)
        range_m, azimuth = radar_target(pose, pole)
        o = extract_obstacle(renderer.render(pose), range_m, azimuth, extrinsics=EXT,
                             camera=renderer.camera, params=PARAMS)
        assert o.source == "fused"
        assert o.one_sided
        assert o.width_m == pytest.approx(
            PARAMS.fallback_width_m + 2 * PARAMS.lateral_error_m(range_m))

    def test_tree_found_wider_than_its_trunk(self) -> None:
        """A tree 6 m ahead at 2 m (trunk to 2 m under a 1.5 m canopy): a fused obstacle at
        least as wide as the trunk, never wider than the canopy by more than a few pixels."""
        pose = Pose(0.0, 0.0, -2.0, yaw_rad=WEST)
        radar = sensor_position_ned(pose, MOUNT.radar_translation_m)
        tree = Tree("tree", radar[0], radar[1] - 6.15, canopy_diameter_m=1.5)
        scene = Scene("t", (tree,), ground_down_m=MOUNT.h_u_m)
        renderer = CameraRenderer(scene, VEHICLE.camera, MOUNT, width=W, height=H, seed=6)
        o = extract_obstacle(renderer.render(pose), 6.0, 0.0, extrinsics=EXT,
                             camera=renderer.camera, params=PARAMS)
        assert o.source == "fused"
        assert tree.trunk_diameter_m * 0.9 <= o.width_m <= tree.canopy_diameter_m * 1.15


    @pytest.mark.parametrize(("distance", "altitude", "seed"),
                             [(3.0, 1.0, 1), (8.0, 1.0, 2), (12.0, 1.0, 1), (12.0, 3.0, 1),
                              (20.0, 2.0, 3)])
    def test_crown_wider_than_the_window_is_wide(self, distance: float, altitude: float,
                                                 seed: int) -> None:
        """Scenario B's tree (0.3 m trunk to 2 m, 2.5 m crown to 5 m) from the §2.6 heights:
        the contour measures the trunk, and says its outline runs out of the 1 m search
        window (``wide``): the tracker then keeps the conservative width."""
        pose = Pose(0.0, 0.0, -altitude, yaw_rad=WEST)
        radar = sensor_position_ned(pose, MOUNT.radar_translation_m)
        tree = Tree("tree", radar[0], radar[1] - distance - 0.15, trunk_diameter_m=0.3,
                    trunk_height_m=2.0, canopy_diameter_m=2.5, canopy_top_m=5.0)
        renderer = CameraRenderer(Scene("t", (tree,), ground_down_m=MOUNT.h_u_m),
                                  VEHICLE.camera, MOUNT, width=W, height=H, seed=seed)
        o = extract_obstacle(renderer.render(pose), distance, 0.0, extrinsics=EXT,
                             camera=renderer.camera, params=PARAMS)
        assert o.source == "fused"
        assert o.width_m < 1.5  # the trunk: why the flag is needed
        assert o.wide

    @pytest.mark.parametrize(("distance", "altitude", "seed"),
                             [(4.0, 1.0, 1), (10.0, 1.0, 2), (15.0, 2.0, 3), (8.0, 3.0, 1),
                              (20.0, 3.0, 2)])
    def test_pole_is_never_wide(self, distance: float, altitude: float, seed: int) -> None:
        """An 8 m pole against the rendered field and sky is measured, never ``wide``."""
        pose = Pose(0.0, 0.0, -altitude, yaw_rad=WEST)
        radar = sensor_position_ned(pose, MOUNT.radar_translation_m)
        scene = pole_scene(radar[0], radar[1] - distance - 0.15)
        renderer = CameraRenderer(scene, VEHICLE.camera, MOUNT, width=W, height=H, seed=seed)
        o = extract_obstacle(renderer.render(pose), distance, 0.0, extrinsics=EXT,
                             camera=renderer.camera, params=PARAMS)
        assert o.source == "fused"
        assert not o.wide
        assert not o.one_sided
        assert o.width_m == pytest.approx(0.3, abs=0.08)

class TestFrameClock:
    def test_thirty_frames_per_simulated_second(self) -> None:
        """Asked every millisecond of simulated time, 30 frames per second, evenly spaced."""
        clock = FrameClock(30.0)
        due = [k / 1000 for k in range(3000) if clock.due(k / 1000)]
        assert len(due) == 90
        assert np.diff(due) == pytest.approx(1 / 30, abs=0.0011)
        assert clock.skipped == 0

    def test_late_caller_skips_to_the_newest(self) -> None:
        """Asked only every 0.1 s, a frame each time and the missed ones counted, none queued."""
        clock = FrameClock(30.0)
        answers = [clock.due(k * 0.1) for k in range(11)]
        assert all(answers)
        assert clock.frames == 11
        assert clock.skipped == 20  # 31 grid points in 1 s, 11 served
        assert not clock.due(1.0 + 1 / 60)

    def test_rejects_bad_rate(self) -> None:
        with pytest.raises(ValueError, match="fps"):
            FrameClock(0.0)


class SimClock:
    """A stand-in simulator: simulated time runs ``speed`` times the wall clock; the vehicle
    flies west at 2 m/s at 2 m."""

    def __init__(self, speed: float = 2.0) -> None:
        self.t0 = time.monotonic()
        self.speed = speed

    def __call__(self) -> tuple[float, Pose]:
        t = (time.monotonic() - self.t0) * self.speed
        return t, Pose(0.0, -2.0 * t, -2.0, yaw_rad=WEST)


async def drain(cam: Camera) -> None:
    """Take frames until none arrives within 0.4 s (raises TimeoutError then)."""
    while True:
        await cam.next_frame(timeout=0.4)


async def wait_until(predicate: Callable[[], bool], timeout_s: float) -> float:
    """Seconds until ``predicate()`` holds (polled every 20 ms), or ``timeout_s``."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 >= timeout_s:
            break
        await asyncio.sleep(0.02)
    return time.monotonic() - t0


Stream = tuple[MjpegServer, CameraFeed, CameraRenderer]


@pytest.fixture
def stream() -> Iterator[Stream]:
    scene = pole_scene(0.0, -15.0)
    renderer = CameraRenderer(scene, VEHICLE.camera, MOUNT, width=W, height=H, seed=7)
    server = MjpegServer().start()
    feed = CameraFeed(renderer.render, server, SimClock()).start()
    try:
        yield server, feed, renderer
    finally:
        feed.stop()
        server.stop()
    assert feed.error is None


class TestAvoiddCameraReadsTheStream:
    @pytest.mark.asyncio
    async def test_frames_end_to_end(self, stream: Stream) -> None:
        """avoidd's Camera opens the URL unchanged (FFmpeg backend), gets 480×270 BGR frames
        in order, each the emulator's image up to JPEG loss; the config for avoidd is the
        vehicle file's camera scaled, with the URL as its source."""
        server, _, renderer = stream
        config = camera_config(VEHICLE.camera, W, H, server.url)
        assert config.source.startswith("http://127.0.0.1:")
        assert config.fx == pytest.approx(renderer.camera.fx)
        with capture_logs() as logs:
            async with Camera.from_config(config) as cam:
                frames = [await cam.next_frame(timeout=3.0) for _ in range(8)]
        assert [e for e in logs if e["event"] == "camera.size_mismatch"] == []
        opened = [e for e in logs if e["event"] == "camera.opened"]
        assert opened[0]["backend"] == "FFMPEG"
        assert all(f.image.shape == (H, W, 3) for f in frames)
        assert [f.seq for f in frames] == sorted({f.seq for f in frames})
        # The newest frame is a real render: compare with one rendered for a nearby pose.
        reference = renderer.render(SimClock()()[1]).astype(float)
        assert np.abs(frames[-1].image.astype(float).mean(axis=(0, 1))
                      - reference.mean(axis=(0, 1))).max() < 12
        assert server.stats.sent >= 8

    @pytest.mark.asyncio
    async def test_silence_then_resume(self, stream: Stream) -> None:
        """silence(): no new frame (next_frame times out), the connection stays; resume():
        frames again on the same stream, no loss reported (shorter than the 5 s read timeout)."""
        server, _, _ = stream
        async with Camera(server.url, reopen_min_s=0.05, reopen_max_s=0.2) as cam:
            await cam.next_frame(timeout=3.0)
            server.silence()
            await asyncio.sleep(0.1)
            with pytest.raises(TimeoutError):
                await drain(cam)
            server.resume()
            await cam.next_frame(timeout=3.0)
            assert cam.stats.lost == 0

    @pytest.mark.asyncio
    async def test_unplugged_then_replugged(self, stream: Stream) -> None:
        """silence(disconnect=True): the stream ends, avoidd logs camera.lost at once and its
        reopen attempts are refused (503) until resume(); then camera.reopened and frames."""
        server, _, _ = stream
        with capture_logs() as logs:
            async with Camera(server.url, reopen_min_s=0.05, reopen_max_s=0.2) as cam:
                await cam.next_frame(timeout=3.0)
                server.silence(disconnect=True)
                waited = await wait_until(lambda: cam.stats.lost > 0, 3.0)
                assert cam.stats.lost == 1
                assert waited < 1.0
                await asyncio.sleep(0.5)
                assert server.stats.refused >= 1
                server.resume()
                await cam.next_frame(timeout=5.0)
                assert cam.stats.reopened >= 1
        events = [e["event"] for e in logs]
        assert "camera.reopen_failed" in events
        assert events.index("camera.lost") < events.index("camera.reopened")

    @pytest.mark.asyncio
    async def test_long_silence_is_a_loss(self, stream: Stream) -> None:
        """A camera that hangs longer than avoidd's 5 s read timeout: FFmpeg's read gives up,
        avoidd logs camera.lost and reopens; after resume() frames flow again (~6 s)."""
        server, _, _ = stream
        async with Camera(server.url, reopen_min_s=0.05, reopen_max_s=0.2) as cam:
            await cam.next_frame(timeout=3.0)
            server.silence()
            waited = await wait_until(lambda: cam.stats.lost > 0, 8.0)
            assert cam.stats.lost == 1
            assert 4.5 <= waited <= 7.0
            server.resume()
            await cam.next_frame(timeout=6.0)


def test_url_opens_in_plain_opencv() -> None:
    """The URL form alone, in a bare cv2.VideoCapture: FFmpeg's HTTP + mpjpeg demuxer."""
    with MjpegServer() as server:
        image = np.full((H, W, 3), 90, dtype=np.uint8)
        cv2.putText(image, "avoidd", (40, 140), cv2.FONT_HERSHEY_SIMPLEX, 2.0, (255, 255, 255), 3)
        server.publish(image)
        cap = cv2.VideoCapture(server.url, cv2.CAP_FFMPEG,
                               [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, 3000,
                                cv2.CAP_PROP_READ_TIMEOUT_MSEC, 3000])
        try:
            assert cap.isOpened()
            server.publish(image)
            ok, frame = cap.read()
        finally:
            cap.release()
        assert ok
        assert np.abs(frame.astype(float) - image).mean() < 3


class TestCameraSensor:
    @pytest.mark.asyncio
    async def test_stepped_by_simulated_time_with_a_silence(self) -> None:
        """The world-sensor form: stepped every 10 ms of simulated time at 2x real time, it
        serves 30 fps of simulated time to avoidd's Camera configured from ``sensor.config``;
        the scheduled silence (unplugged, 1.0–1.6 s simulated) is a camera.lost, then frames
        come back. Stepping stops: no more frames (frames follow simulated time)."""
        scene = pole_scene(0.0, -15.0)
        events: list[dict[str, object]] = []
        sensor = CameraSensor.create(VEHICLE, scene, seed=9, silences=[(1.0, 1.6)],
                                     events=events.append)
        stepping = True
        t_sim = 0.0

        async def simulator() -> None:  # steps of 10 ms simulated, at 2x the wall clock
            nonlocal t_sim
            t0 = time.monotonic()
            while stepping:
                sensor.step(t_sim, Pose(0.0, -2.0 * t_sim, -2.0, yaw_rad=WEST))
                t_sim += 0.01
                await asyncio.sleep(max(0.0, t0 + t_sim / 2.0 - time.monotonic()))

        sim = asyncio.create_task(simulator())
        try:
            assert sensor.config.width == W
            assert sensor.config.source == sensor.url
            async with Camera.from_config(sensor.config, reopen_min_s=0.05,
                                          reopen_max_s=0.1) as cam:
                first = await cam.next_frame(timeout=3.0)
                assert first.image.shape == (H, W, 3)
                await wait_until(lambda: t_sim >= 1.7 and cam.stats.reopened >= 1, 5.0)
                assert cam.stats.lost >= 1
                assert cam.stats.reopened >= 1
                seq = cam.stats.frames_read
                while (await cam.next_frame(timeout=3.0)).seq <= seq:
                    pass  # the frame left in the slot from before the silence
            # (Closed while frames still flow: a read blocked on a quiet stream would hold the
            # close for FFmpeg's 5 s read timeout.)
            stepping = False
            await sim
            await asyncio.sleep(0.1)
            rendered = sensor.feed.stats.rendered
            await asyncio.sleep(0.3)
            assert sensor.feed.stats.rendered == rendered
        finally:
            stepping = False
            await sim
            sensor.close()
        assert [e["event"] for e in events] == ["camera_silenced", "camera_resumed"]
        stats = sensor.feed.stats
        # 30 fps of simulated time (fewer if rendering fell behind, counted as skipped).
        assert stats.rendered + stats.skipped == pytest.approx(30 * t_sim, abs=3)
        assert sensor.feed.error is None
