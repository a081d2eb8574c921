"""The external-vehicle mode of the world (sitl/world/runner.py): MAVLink pose in, radar out.

A pymavlink sender plays the vehicle (HEARTBEAT, HOME_POSITION, LOCAL_POSITION_NED, ATTITUDE
over real UDP on loopback); the runner emulates the radar on a pty behind a symlink; avoidd's
real RadarReader reads it and must see the scene's pole where the pose puts it.
"""

from __future__ import annotations

import asyncio
import math
import socket
import threading
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil  # type: ignore[import-untyped]
from pymavlink.dialects.v20 import common as mavlink  # type: ignore[import-untyped]

from avoidd.sensors.radar import RadarReader
from sitl.world.mavlink_pose import PoseTracker
from sitl.world.runner import Outage, main, mavlink_url, run_world

ROOT = Path(__file__).resolve().parents[1]
HOME_LOCAL = (5.0, -3.0, 0.2)  # the home in the vehicle's local frame (not its EKF origin)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def messages(local: tuple[float, float, float], yaw: float) -> list[Any]:
    hx, hy, hz = HOME_LOCAL
    return [
        mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
        mavlink.MAVLink_home_position_message(
            round(32.2 * 1e7), round(119.5 * 1e7), 10_000, hx, hy, hz, [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0),
        mavlink.MAVLink_local_position_ned_message(1000, *local, 0.0, -1.0, 0.0),
        mavlink.MAVLink_attitude_message(1000, 0.0, 0.0, yaw, 0.0, 0.0, 0.0),
    ]


def test_pose_is_about_the_home_and_extrapolated() -> None:
    tracker = PoseTracker(max_extrapolate_s=0.1)
    assert tracker.pose(0.0) is None
    for msg in messages((5.0, -13.0, -2.0), -math.pi / 2):
        tracker.feed(msg, 10.0)
    assert tracker.ready
    pose = tracker.pose(10.05)
    assert pose is not None
    assert (pose.north_m, pose.east_m, pose.down_m) == pytest.approx((0.0, -10.05, -2.2))
    assert pose.yaw_rad == pytest.approx(-math.pi / 2)
    later = tracker.pose(20.0)
    assert later is not None
    assert later.east_m == pytest.approx(-10.1)  # extrapolation is capped


def test_url_and_outage_parsing() -> None:
    assert mavlink_url("udpin://127.0.0.1:14550") == "udpin:127.0.0.1:14550"
    assert mavlink_url("udpin:0.0.0.0:14550") == "udpin:0.0.0.0:14550"
    assert Outage.parse("2:3.5") == Outage(2.0, 3.5)
    with pytest.raises(ValueError, match="START < END"):
        Outage.parse("3:2")


def test_bad_scene_is_a_structured_exit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--vehicle", str(tmp_path / "missing.toml"), "--scene", "x.toml",
                 "--duration", "0.1"]) == 2
    assert '"event": "error"' in capsys.readouterr().err


@pytest.mark.asyncio
async def test_external_vehicle_radar_end_to_end(tmp_path: Path) -> None:
    port = free_udp_port()
    scene = tmp_path / "scene.toml"
    # 10 m west of the vehicle (which is 8 m west of home, 2 m north), a pole
    scene.write_text('kind = "scene"\nname = "t"\n[[pole]]\nnorth_m = 2.0\neast_m = -18.25\n')
    link = tmp_path / "radar"
    stop = threading.Event()
    events: list[dict[str, Any]] = []
    world = threading.Thread(target=run_world, kwargs={
        "vehicle_path": ROOT / "configs" / "vehicle.toml", "scene_path": scene,
        "url": f"udpin://127.0.0.1:{port}", "radar_link": link, "stop": stop,
        "events": events.append})
    world.start()
    sender = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1)
    hx, hy, hz = HOME_LOCAL
    local = (hx + 2.0, hy - 8.0, hz - 2.0)  # 2 m above the home's height

    async def send_forever() -> None:
        while True:
            for msg in messages(local, -math.pi / 2):
                sender.mav.send(msg)
            await asyncio.sleep(0.02)

    feeder = asyncio.create_task(send_forever())
    try:
        for _ in range(200):
            if link.is_symlink():
                break
            await asyncio.sleep(0.01)
        reader = RadarReader(str(link), "ti-mmwave", stale_after_s=0.1)
        async with reader:
            frame = await asyncio.wait_for(reader.get(), 3.0)
            frames = [frame] + [await asyncio.wait_for(reader.get(), 1.0) for _ in range(20)]
        nearest = [min(f.targets, key=lambda t: t.range_m) for f in frames if f.targets]
        assert len(nearest) >= 18  # dropouts and clutter are rare at 2 m
        median = sorted(t.range_m for t in nearest)[len(nearest) // 2]
        assert median == pytest.approx(10.0 - 0.15, abs=0.1)
    finally:
        feeder.cancel()
        stop.set()
        await asyncio.to_thread(world.join, 5.0)
        sender.close()
    # "vehicle" on the first heartbeat, "ready" on the home: one read may bring both, in
    # either order.
    first = [e["event"] for e in events][:3]
    assert first[0] == "listening"
    assert sorted(first[1:]) == ["ready", "vehicle"]
    assert not link.exists()


def test_radar_outage_unplugs_and_plugs_on_schedule(tmp_path: Path) -> None:
    from avoidd.config.loader import load_vehicle
    from sitl.world.pose import Pose
    from sitl.world.radar import RadarEmulator
    from sitl.world.radar_port import RadarPort
    from sitl.world.runner import RadarSensor
    from sitl.world.scene import shipped_scene

    vehicle = load_vehicle(ROOT / "configs" / "vehicle.toml")
    events: list[dict[str, Any]] = []
    sensor = RadarSensor(
        RadarEmulator(shipped_scene("C", ground_down_m=0.32), vehicle.radar, vehicle.mounting),
        RadarPort(tmp_path / "radar"), [Outage(0.5, 1.0)], events.append)
    pose = Pose(0.0, -10.0, -2.0, yaw_rad=-math.pi / 2)
    plugged = []
    for i in range(151):
        sensor.step(i / 100, pose)
        plugged.append(sensor.port.plugged)
    sensor.close()
    assert plugged[:50] == [True] * 50
    assert plugged[50:100] == [False] * 50
    assert plugged[100:] == [True] * 51
    assert [e["event"] for e in events] == ["radar_unplugged", "radar_plugged"]
    assert sensor.port.stats.unplugged_frames == pytest.approx(45, abs=2)
