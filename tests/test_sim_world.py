"""The world inside the simulator process (``python -m sitl.vehicle --scene``).

Pure parts in-process: the obstacle truth (sitl/world/truth.py), the track CSV, the CLI's
world options, the shared sensor builder and the camera's culling of parts it cannot see. The
``flight`` tests start the simulator with a scene and read its sensors with avoidd's own
RadarReader and Camera, configured from the status file's ``"world"`` entry as a user would
configure avoidd's vehicle file.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink  # type: ignore[import-untyped]

from avoidd.config import CameraConfig, load_vehicle
from avoidd.sensors.camera import Camera
from avoidd.sensors.radar import RadarReader
from sitl.vehicle.__main__ import options_from_args
from sitl.vehicle.dynamics import Limits
from sitl.vehicle.harness import SimVehicle, WorldArgs
from sitl.world.camera import CameraRenderer
from sitl.world.camera_server import CameraSensor
from sitl.world.options import CameraOptions, Outage
from sitl.world.pose import Pose
from sitl.world.runner import build_sensors, describe, sensor_stats
from sitl.world.scene import Pole, Scene, Tree
from sitl.world.truth import Approaches, TrackRecorder, surface_distances

ROOT = Path(__file__).resolve().parents[1]
VEHICLE_PATH = ROOT / "configs" / "vehicle.toml"
VEHICLE = load_vehicle(VEHICLE_PATH)
H_U = VEHICLE.mounting.h_u_m
POLE = Pole("pole", 10.0, 0.0)  # 10 m ahead of a vehicle standing at the home facing north
TREE = Tree("tree", 20.0, 3.0, canopy_diameter_m=2.5)
SCENE_TOML = """kind = "scene"
name = "ahead"
[[pole]]
name = "pole"
north_m = 10.0
east_m = 0.0
[[tree]]
name = "tree"
north_m = 20.0
east_m = 3.0
canopy_diameter_m = 2.5
"""


# -- the obstacle truth (pure) -------------------------------------------------------------------


class TestSurfaceDistances:
    def test_beside_a_pole_is_horizontal(self) -> None:
        d, h = surface_distances(POLE.parts(), 10.0, -2.15, 3.0)
        assert d == pytest.approx(2.0)
        assert h == pytest.approx(2.0)

    def test_above_a_pole_is_vertical_with_no_horizontal(self) -> None:
        d, h = surface_distances(POLE.parts(), 10.0, 0.0, 9.5)
        assert d == pytest.approx(1.5)
        assert h is None

    def test_diagonal_above_the_top_rim(self) -> None:
        d, _ = surface_distances(POLE.parts(), 10.0, 3.15, 12.0)
        assert d == pytest.approx(5.0)  # 3 across, 4 up from the rim

    def test_inside_is_zero(self) -> None:
        assert surface_distances(POLE.parts(), 10.05, 0.0, 1.0) == (0.0, 0.0)

    def test_tree_at_trunk_height_the_canopy_overhead_is_nearer_in_3d(self) -> None:
        """1 m up, 1.5 m from the axis: the trunk (r 0.15) is 1.35 m away horizontally, the
        canopy's underside (r 1.25, from 2 m) 1.03 m diagonally; only the trunk spans 1 m."""
        d, h = surface_distances(TREE.parts(), 21.5, 3.0, 1.0)
        assert h == pytest.approx(1.35)
        assert d == pytest.approx(math.hypot(0.25, 1.0))

    def test_tree_at_canopy_height_uses_the_canopy(self) -> None:
        d, h = surface_distances(TREE.parts(), 20.0, 7.0, 3.0)
        assert h == pytest.approx(4.0 - 1.25)
        assert d == pytest.approx(4.0 - 1.25)


def test_approaches_keep_the_minimum_in_the_scene_frame() -> None:
    """NED down of the body origin → height above a ground ``h_u`` below down = 0."""
    approaches = Approaches(Scene("t", (POLE, TREE), ground_down_m=H_U))
    assert [o["min_distance_m"] for o in approaches.as_json()] == [None, None]
    approaches.update(1.0, 5.0, 0.0, -2.0)
    approaches.update(2.0, 8.0, 1.0, -2.0)
    approaches.update(3.0, 6.0, 0.0, -2.0)
    pole, tree = approaches.as_json()
    assert pole["min_distance_m"] == pytest.approx(math.hypot(2.0, 1.0) - 0.15, abs=1e-3)
    assert pole["min_horizontal_m"] == pole["min_distance_m"]
    assert pole["at_t_s"] == 2.0
    assert pole["width_m"] == 0.3
    assert tree["kind"] == "tree"
    assert tree["width_m"] == 2.5
    # 2 m + h_u up is the canopy's height: the canopy is what is nearest, horizontally too.
    assert tree["min_horizontal_m"] == pytest.approx(math.hypot(12.0, 2.0) - 1.25, abs=1e-3)


def test_track_is_10_hz_of_simulated_time(tmp_path: Path) -> None:
    path = tmp_path / "track.csv"
    with TrackRecorder(path) as track:
        for k in range(1, 51):  # 1 s of 20 ms steps
            t = k * 0.02
            track.sample(t, t, -2.0 * t, -1.0, math.pi / 2)
    lines = path.read_text().splitlines()
    assert lines[0] == "t_sim,north_m,east_m,down_m,yaw_deg"
    rows = [[float(v) for v in line.split(",")] for line in lines[1:]]
    assert [r[0] for r in rows] == pytest.approx([0.1 * k for k in range(1, 11)])
    assert rows[-1] == pytest.approx([1.0, 1.0, -2.0, -1.0, 90.0])


# -- options and the shared sensor builder -------------------------------------------------------


class TestCommandLine:
    def test_world_options_and_the_default_link_beside_the_status(self, tmp_path: Path) -> None:
        opts = options_from_args([
            "--vehicle", str(VEHICLE_PATH), "--scene", "s.toml", "--seed", "7",
            "--status", str(tmp_path / "status.json"), "--camera-size", "320x180",
            "--radar-outage", "2:3", "--radar-outage", "5:6", "--camera-outage", "4:4.5",
            "--track", str(tmp_path / "t.csv")])
        world = opts.world
        assert world is not None
        assert world.radar_link == tmp_path / "radar"
        assert world.seed == 7
        assert world.radar_outages == (Outage(2.0, 3.0), Outage(5.0, 6.0))
        assert world.camera == CameraOptions(320, 180, 0, (Outage(4.0, 4.5),))
        assert opts.track_path == tmp_path / "t.csv"

    def test_radar_only_and_no_world_without_a_scene(self) -> None:
        opts = options_from_args(["--vehicle", str(VEHICLE_PATH), "--scene", "s.toml",
                                  "--no-camera", "--radar-link", "/tmp/x"])
        assert opts.world is not None
        assert opts.world.camera is None
        assert opts.world.radar_link == Path("/tmp/x")
        assert options_from_args([]).world is None

    def test_the_vehicle_file_does_not_change_the_physics(self) -> None:
        """The world's vehicle flies like PX4 SIH: the vehicle file's airframe numbers are
        avoidd's planning limits (2 m/s² gentle acceleration), and taken as the body's limits
        they capped every closed-loop flight at 2.2 m/s whatever the field's speed."""
        opts = options_from_args(["--vehicle", str(VEHICLE_PATH), "--scene", "s.toml"])
        assert opts.sim.limits == Limits()
        assert Limits().max_accel_mps2 > 9.0  # SIH's 45° tilt, not the 2 m/s² of the file

    @pytest.mark.parametrize("argv", [
        ["--scene", "s.toml"],                       # no --vehicle to take the sensors from
        ["--radar-outage", "1:2"],                   # a fault with no world
        ["--vehicle", str(VEHICLE_PATH), "--scene", "s.toml", "--camera-outage", "3:2"],
        ["--vehicle", str(VEHICLE_PATH), "--scene", "s.toml", "--camera-size", "480"],
    ])
    def test_rejected(self, argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
        with pytest.raises(SystemExit):
            options_from_args(argv)
        assert "error" in capsys.readouterr().err


def test_build_sensors_radar_and_camera_with_its_outage(tmp_path: Path) -> None:
    """The one builder both world modes use: radar on the link, camera at the asked size with
    the vehicle file's intrinsics scaled, its outage a disconnect; describe() is what avoidd's
    vehicle file needs."""
    events: list[dict[str, Any]] = []
    scene = Scene("t", (POLE,), ground_down_m=H_U)
    sensors = build_sensors(VEHICLE, scene, tmp_path / "radar", seed=3,
                            camera=CameraOptions(320, 180, outages=(Outage(0.1, 0.2),)),
                            events=events.append)
    try:
        info = describe(sensors)
        assert info["radar_link"] == str(tmp_path / "radar")
        assert (tmp_path / "radar").is_symlink()
        assert info["camera_url"].startswith("http://127.0.0.1:")
        cam = CameraConfig.model_validate(info["camera"])
        assert (cam.width, cam.height, cam.source) == (320, 180, info["camera_url"])
        assert cam.fx == pytest.approx(VEHICLE.camera.fx / 6)
        camera = sensors[1]
        assert isinstance(camera, CameraSensor)
        for k in range(1, 16):
            for sensor in sensors:
                sensor.step(k * 0.02, Pose(0.0, 0.0, 0.0))
            assert camera.server.silenced == (5 <= k < 10)
        stats = sensor_stats(sensors, 0.3)
        assert stats["radar"]["emulator"]["due"] == 26  # 90 Hz over 0.28 s, frame 0 at 0.02
        assert stats["camera_stats"]["error"] is None
    finally:
        for sensor in sensors:
            sensor.close()
    assert [e["event"] for e in events] == ["camera_silenced", "camera_resumed"]
    assert not (tmp_path / "radar").exists()
    radar_only = build_sensors(VEHICLE, scene, tmp_path / "r2", camera=None)
    try:
        assert describe(radar_only)["camera"] is None
        assert len(radar_only) == 1
    finally:
        radar_only[0].close()


class TestCameraCulling:
    """Parts wholly outside the cone of pixel rays are not ray-tested: the image must be the
    same as with every part tested, whether the part is in view, at the edge, beside or
    behind the camera."""

    @pytest.mark.parametrize("yaw_deg", [0.0, 30.0, 34.0, 37.0, 60.0, 90.0, 180.0, -35.0])
    def test_same_image_as_without_culling(self, yaw_deg: float,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
        scene = Scene("t", (POLE, TREE), ground_down_m=H_U)
        pose = Pose(0.0, 0.0, -1.0, yaw_rad=math.radians(yaw_deg), pitch_rad=0.05)
        culled = CameraRenderer(scene, VEHICLE.camera, VEHICLE.mounting, width=240, height=135,
                                seed=1).render_layers(pose)
        monkeypatch.setattr(CameraRenderer, "_may_see", lambda self, corners: True)
        full = CameraRenderer(scene, VEHICLE.camera, VEHICLE.mounting, width=240, height=135,
                              seed=1).render_layers(pose)
        assert np.array_equal(culled.labels, full.labels)
        assert np.array_equal(culled.image, full.image)

    def test_a_part_beside_the_camera_is_culled_and_one_ahead_is_not(self) -> None:
        renderer = CameraRenderer(Scene("t", (POLE,), ground_down_m=H_U), VEHICLE.camera,
                                  VEHICLE.mounting, width=240, height=135)
        corners = np.array([(x, y, z) for x in (-0.2, 0.2) for y in (-4.0, 4.0)
                            for z in (-0.2, 0.2)])  # straddles the camera plane, at the side
        assert not renderer._may_see(corners + np.array([5.0, 0.0, 0.0]))
        assert renderer._may_see(corners + np.array([0.0, 0.0, 10.0]))


# -- the simulator process with a world ----------------------------------------------------------


def _scene_file(tmp: Path) -> Path:
    path = tmp / "scene.toml"
    path.write_text(SCENE_TOML, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def standing(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimVehicle]:
    """A simulator at 2× with the scene 10 m and 20 m ahead, camera at 320×180; not flown."""
    scene = _scene_file(tmp_path_factory.mktemp("world"))
    world = WorldArgs(VEHICLE_PATH, scene, camera_size=(320, 180))
    with SimVehicle(speed_factor=2.0, seed=5, world=world, wait_ready=False) as sim:
        yield sim


async def _until(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)


@pytest.mark.flight
@pytest.mark.timeout(60)
class TestStandingVehicle:
    def test_world_entry_is_in_the_first_status(self, standing: SimVehicle) -> None:
        world = standing.world()
        assert Path(world["radar_link"]) == standing.status_path.parent / "radar"
        assert Path(world["radar_link"]).is_symlink()
        assert world["scene"] == "ahead"
        assert world["camera"]["source"] == world["camera_url"]
        assert (world["camera"]["width"], world["camera"]["height"]) == (320, 180)
        assert [o["name"] for o in world["obstacles"]] == ["pole", "tree"]
        assert all(o["min_distance_m"] is None for o in world["obstacles"])  # not airborne

    @pytest.mark.asyncio
    async def test_radar_reader_sees_the_pole_at_its_true_range(
            self, standing: SimVehicle) -> None:
        world = standing.world()
        async with RadarReader(world["radar_link"], "ti-mmwave", stale_after_s=0.5) as reader:
            frames = [await asyncio.wait_for(reader.get(), 3.0) for _ in range(45)]
        state = standing.state()
        n, e, _ = state["position_ned"]
        yaw = math.radians(state["yaw_deg"])
        l_r = VEHICLE.mounting.l_r_m  # the radar is l_r ahead of the body origin
        truth = math.hypot(POLE.north_m - (n + l_r * math.cos(yaw)),
                           POLE.east_m - (e + l_r * math.sin(yaw))) - POLE.diameter_m / 2
        assert truth == pytest.approx(9.6, abs=0.05)  # standing still at the home
        nearest = sorted(min(t.range_m for t in f.targets) for f in frames if f.targets)
        # Ground clutter (radar 0.5 m up: 30 % of frames, ~1.9 m) is nearer in some frames.
        on_pole = [r for r in nearest if abs(r - truth) < 0.3]
        assert len(on_pole) >= 0.5 * len(frames)
        assert float(np.median(on_pole)) == pytest.approx(truth, abs=0.1)
        radar = standing.world()["radar"]
        assert radar["sent_per_s"] == pytest.approx(90.0 * 0.99, abs=3.0)  # 1 % dropouts

    @pytest.mark.asyncio
    async def test_camera_frames_of_the_configured_size(self, standing: SimVehicle) -> None:
        config = CameraConfig.model_validate(standing.world()["camera"])
        async with Camera.from_config(config) as cam:
            frames = [await cam.next_frame(timeout=3.0) for _ in range(10)]
        assert all(f.image.shape == (180, 320, 3) for f in frames)
        assert cam.stats.lost == 0
        state = standing.wait_for(lambda s: s["world"]["camera_stats"]["sent"] >= 10, 2.0,
                                  "the status to count the frames sent")  # it trails 0.1 s
        assert state["world"]["camera_stats"]["error"] is None


class _Gcs:
    """Just enough of a ground station to arm and take off (commands, no acks awaited)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.addr = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def command(self, command: int, *params: float) -> None:
        p = (*params, *([0.0] * (7 - len(params))))
        msg = self.mav.command_long_encode(1, 1, command, 0, *p)
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def close(self) -> None:
        self.sock.close()


@pytest.mark.flight
@pytest.mark.timeout(60)
@pytest.mark.asyncio
async def test_outages_then_take_off_with_the_obstacle_truth(tmp_path: Path) -> None:
    """Radar unplugged 4–6 s and camera 4–6.5 s of simulated time (2–3.25 s of wall time at
    2×): avoidd's reader sees the port lost and reopened, its camera the stream lost and back;
    the events are in the status file. Then a take-off at the home: the truth gets a finite
    closest approach, the pole's 10 m less its radius."""
    world_args = WorldArgs(VEHICLE_PATH, _scene_file(tmp_path), camera_size=(320, 180),
                           radar_outages=((4.0, 6.0),), camera_outages=((4.0, 6.5),),
                           track=tmp_path / "track.csv")
    with SimVehicle(speed_factor=2.0, seed=6, world=world_args, wait_ready=False) as sim:
        world = sim.world()
        config = CameraConfig.model_validate(world["camera"])
        async with (RadarReader(world["radar_link"], "ti-mmwave", stale_after_s=0.2,
                                reopen_min_s=0.05, reopen_max_s=0.2) as reader,
                    Camera.from_config(config, reopen_min_s=0.05, reopen_max_s=0.2) as cam):
            await cam.next_frame(timeout=3.0)
            assert sim.state()["t_sim"] < 4.0, "the outage began before the readers opened"

            async def pump_camera() -> None:
                while True:
                    await cam.next_frame(timeout=None)

            async def pump_radar() -> None:
                async for _ in reader:
                    pass

            pumps = [asyncio.create_task(pump_camera()), asyncio.create_task(pump_radar())]
            try:
                await _until(lambda: reader.stats.port_lost >= 1 and cam.stats.lost >= 1,
                             6.0, "radar port lost and camera lost")
                await _until(lambda: reader.stats.reopened >= 1 and cam.stats.reopened >= 1,
                             6.0, "radar and camera back")
                await _until(lambda: not reader.stale, 2.0, "fresh radar frames")
            finally:
                for task in pumps:
                    task.cancel()
                await asyncio.gather(*pumps, return_exceptions=True)
            frames_after = cam.stats.frames_read
            # The first may have been read before the count (it waited in the slot); the
            # second is read after it.
            await cam.next_frame(timeout=3.0)
            await cam.next_frame(timeout=3.0)
            assert cam.stats.frames_read > frames_after
        await sim.events_async("camera_resumed")  # the status file trails by 0.1 s
        kinds = [e["kind"] for e in sim.events()
                 if e["kind"].startswith(("radar_", "camera_"))]
        assert kinds == ["radar_unplugged", "camera_silenced", "radar_plugged", "camera_resumed"]

        gcs = _Gcs(sim.port)
        try:
            await sim.wait_for_async(lambda s: bool(s["ready"]), 10.0, "ready")
            gcs.command(400, 1.0)  # arm
            await sim.wait_for_async(lambda s: bool(s["armed"]), 5.0, "armed")
            gcs.command(22)  # take off (MIS_TAKEOFF_ALT)
            state = await sim.wait_for_async(
                lambda s: s["world"]["obstacles"][0]["min_distance_m"] is not None
                and -s["position_ned"][2] > 1.0, 10.0, "airborne with a closest approach")
        finally:
            gcs.close()
    pole, tree = state["world"]["obstacles"]
    assert pole["min_distance_m"] == pytest.approx(10.0 - 0.15, abs=0.3)  # hover wander
    assert pole["min_horizontal_m"] == pytest.approx(pole["min_distance_m"], abs=0.05)
    assert math.isfinite(tree["min_distance_m"])
    assert tree["min_distance_m"] > pole["min_distance_m"]
    rows = (tmp_path / "track.csv").read_text().splitlines()
    assert len(rows) - 1 >= int(10 * state["t_sim"]) - 1  # 10 Hz simulated, flushed at exit
