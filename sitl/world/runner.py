"""The world beside a vehicle it does not simulate: sensors for an external PX4 over MAVLink.

``python -m sitl.world`` (see :mod:`sitl.world.__main__` and "The world" in ``sitl/README.md``)
listens on the vehicle's second MAVLink UDP port (PX4 SITL sends its GCS stream to
``127.0.0.1:14550``), asks for ``LOCAL_POSITION_NED`` and ``ATTITUDE`` at 50 Hz and for
``HOME_POSITION`` until it has one, assembles the pose about the home
(:class:`~sitl.world.mavlink_pose.PoseTracker`) and steps every :class:`WorldSensor` with it
in real time: the simulated time given to the sensors is the wall time since start.

The sensors are a list of :class:`WorldSensor` made by :func:`build_sensors`:
:class:`RadarSensor` (the emulator and its pty) and, unless disabled,
:class:`~sitl.world.camera_server.CameraSensor` (the renderer behind an MJPEG stream). The
simulator's own process (``python -m sitl.vehicle --scene``, :mod:`sitl.world.sim_world`)
builds the same list with the same function and steps it from its physics loop with its
simulated time and true pose instead of this MAVLink loop.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

from avoidd.config.loader import load_vehicle
from avoidd.config.models import VehicleConfig
from avoidd.errors import AvoiddError
from sitl.world.camera_server import CameraSensor
from sitl.world.mavlink_pose import PoseTracker
from sitl.world.options import (
    DEFAULT_CAMERA,
    CameraOptions,
    Outage,
    add_sensor_arguments,
    camera_options,
)
from sitl.world.pose import Pose
from sitl.world.radar import RadarEmulator, RadarRealism
from sitl.world.radar_port import RadarPort
from sitl.world.scene import Scene, load_scene

__all__ = ["CameraOptions", "Outage", "RadarSensor", "WorldSensor", "build_sensors",
           "describe", "main", "mavlink_url", "run_world", "sensor_stats"]

#: MAVLink ids and commands used (common dialect).
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_HOME_POSITION = 242
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
STREAM_HZ = 50.0


class WorldSensor(Protocol):
    """A sensor of the world: stepped with simulated time and the vehicle's true pose."""

    def step(self, t_s: float, pose: Pose) -> None: ...

    def close(self) -> None: ...


@dataclass
class RadarSensor:
    """The radar emulator writing to its pty; unplugged during each :class:`Outage`."""

    emulator: RadarEmulator
    port: RadarPort
    outages: Sequence[Outage] = ()
    events: Callable[[dict[str, Any]], None] = field(default=lambda _e: None)

    def step(self, t_s: float, pose: Pose) -> None:
        out = any(o.covers(t_s) for o in self.outages)
        if out and self.port.plugged:
            self.port.unplug()
            self.events({"event": "radar_unplugged", "t_s": round(t_s, 3)})
        elif not out and not self.port.plugged:
            self.port.plug()
            self.events({"event": "radar_plugged", "t_s": round(t_s, 3),
                         "slave": self.port.slave_name})
        for frame in self.emulator.step(t_s, pose):
            self.port.write(frame.data)

    def close(self) -> None:
        self.port.close()


def build_sensors(
    vehicle: VehicleConfig, scene: Scene, radar_link: Path, *, seed: int = 0,
    radar_outages: Sequence[Outage] = (), realism: RadarRealism | None = None,
    camera: CameraOptions | None = DEFAULT_CAMERA,
    events: Callable[[dict[str, Any]], None] = lambda _e: None,
) -> list[WorldSensor]:
    """The world's sensors for ``vehicle`` in ``scene``: the radar on its pty and, unless
    ``camera`` is None, the camera's MJPEG stream (started, on ``camera.port``). The one
    place both the external-vehicle runner and the simulator's own world build them."""
    sensors: list[WorldSensor] = [
        RadarSensor(RadarEmulator(scene, vehicle.radar, vehicle.mounting, seed=seed,
                                  realism=realism),
                    RadarPort(radar_link), radar_outages, events)]
    if camera is not None:
        try:
            sensors.append(CameraSensor.create(
                vehicle, scene, width=camera.width, height=camera.height, seed=seed,
                port=camera.port, silences=[(o.start_s, o.end_s) for o in camera.outages],
                disconnect=True, events=events))
        except BaseException:
            sensors[0].close()  # no pty link left behind by a camera that could not start
            raise
    return sensors


def describe(sensors: Sequence[WorldSensor]) -> dict[str, Any]:
    """What avoidd's vehicle file needs: ``radar_link`` (its ``[radar] port``), and
    ``camera_url`` and ``camera`` (the whole ``[camera]`` table, JSON) or None without one."""
    radar = next((s for s in sensors if isinstance(s, RadarSensor)), None)
    cam = next((s for s in sensors if isinstance(s, CameraSensor)), None)
    return {"radar_link": None if radar is None else str(radar.port.link),
            "camera_url": None if cam is None else cam.url,
            "camera": None if cam is None else cam.config.model_dump(mode="json")}


def sensor_stats(sensors: Sequence[WorldSensor], t_s: float) -> dict[str, Any]:
    """The counters of the sensors at simulated time ``t_s``: ``radar`` (emulator and port,
    ``plugged``, ``sent_per_s`` = frames sent per simulated second) and ``camera_stats``
    (feed: ``rendered``, ``skipped``, ``render_ms``; server: ``published``, ``suppressed``,
    ``sent``, ``clients``, ``connections``, ``refused``; ``error``), or None."""
    out: dict[str, Any] = {"radar": None, "camera_stats": None}
    for sensor in sensors:
        if isinstance(sensor, RadarSensor):
            em = sensor.emulator
            # Frame 0 is due at the first step: k frames are due over (k - 1) periods.
            span = (t_s - em.t_start + em.period_s) if em.t_start is not None else 0.0
            out["radar"] = {"emulator": asdict(em.stats), "port": asdict(sensor.port.stats),
                            "plugged": sensor.port.plugged,
                            "sent_per_s": round(em.stats.sent / span, 2) if span > 0 else None}
        elif isinstance(sensor, CameraSensor):
            feed = sensor.feed.stats
            out["camera_stats"] = {
                "rendered": feed.rendered, "skipped": feed.skipped,
                "render_ms": None if feed.render_s is None else round(feed.render_s * 1e3, 2),
                **asdict(sensor.server.stats),
                "error": None if sensor.feed.error is None else repr(sensor.feed.error)}
    return out


def mavlink_url(url: str) -> str:
    """``udpin://HOST:PORT`` (MAVSDK style, as avoidd's config) → pymavlink's ``udpin:HOST:PORT``;
    pymavlink forms pass through."""
    for scheme in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        if url.startswith(f"{scheme}://"):
            return f"{scheme}:{url[len(scheme) + 3:]}"
    return url


def json_events(line: dict[str, Any]) -> None:
    print(json.dumps(line), flush=True)


def run_world(
    vehicle_path: Path, scene_path: Path, url: str, radar_link: Path, *, seed: int = 0,
    outages: Sequence[Outage] = (), camera: CameraOptions | None = DEFAULT_CAMERA,
    stop: threading.Event | None = None,
    duration_s: float | None = None, events: Callable[[dict[str, Any]], None] = json_events,
) -> int:
    """Run until ``stop`` is set, ``duration_s`` passed, or Ctrl-C; returns an exit status.

    The sensors are made once the home is known (the scene may place obstacles by lat/lon);
    the ``ready`` event then gives the radar link and the camera's URL and ``[camera]`` table
    for avoidd's vehicle file. Frames are emitted only once the pose is known too: until then
    the radar link does not exist or is silent (avoidd's reader sees it stale).
    """
    from pymavlink import mavutil  # type: ignore[import-untyped]

    vehicle = load_vehicle(vehicle_path)
    conn = mavutil.mavlink_connection(mavlink_url(url), source_system=250, source_component=158)
    tracker = PoseTracker()
    sensors: list[WorldSensor] | None = None
    stop = stop or threading.Event()
    t0 = time.monotonic()
    target: tuple[int, int] | None = None
    next_request = 0.0
    period = 0.5 / vehicle.radar.rate_hz
    events({"event": "listening", "mavlink": url, "radar_link": str(radar_link)})
    try:
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - t0 >= duration_s:
                break
            while (msg := conn.recv_match(blocking=False)) is not None:
                if msg.get_type() == "HEARTBEAT" and target is None and msg.type != 6:
                    target = (msg.get_srcSystem(), msg.get_srcComponent())
                    events({"event": "vehicle", "system": target[0]})
                if tracker.feed(msg, now) and msg.get_type() == "HOME_POSITION" \
                        and sensors is None:
                    home = tracker.home
                    assert home is not None
                    scene = load_scene(scene_path, ground_down_m=vehicle.mounting.h_u_m,
                                       home=(home.lat_deg, home.lon_deg))
                    sensors = build_sensors(vehicle, scene, radar_link, seed=seed,
                                            radar_outages=outages, camera=camera,
                                            events=events)
                    events({"event": "ready", "scene": scene.name,
                            "obstacles": [o.name for o in scene.obstacles],
                            "home": [home.lat_deg, home.lon_deg], **describe(sensors)})
            if target is not None and now >= next_request:
                _request_streams(conn, target, want_home=tracker.home is None)
                next_request = now + (1.0 if tracker.home is None else 5.0)
            pose = tracker.pose(now)
            if sensors is not None and pose is not None:
                t_s = now - t0
                for sensor in sensors:
                    sensor.step(t_s, pose)
            time.sleep(max(0.0, period - (time.monotonic() - now)))
    except KeyboardInterrupt:
        pass
    finally:
        for sensor in sensors or ():
            sensor.close()
        conn.close()
    events({"event": "stopped", "t_s": round(time.monotonic() - t0, 3)})
    return 0


def _request_streams(conn: Any, target: tuple[int, int], *, want_home: bool) -> None:
    interval_us = 1e6 / STREAM_HZ
    for msg_id in (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE):
        conn.mav.command_long_send(*target, CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval_us,
                                   0, 0, 0, 0, 0)
    if want_home:
        conn.mav.command_long_send(*target, CMD_REQUEST_MESSAGE, 0, MSG_HOME_POSITION,
                                   0, 0, 0, 0, 0, 0)


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m sitl.world",
        description="Emulate the radar and the camera of an external vehicle read over "
                    "MAVLink, in the obstacles of a scene file (§2.6). The 'ready' line gives "
                    "the radar link and the camera's URL and [camera] table for avoidd.")
    parser.add_argument("--vehicle", type=Path, required=True, help="vehicle file (TOML)")
    parser.add_argument("--scene", type=Path, required=True,
                        help="scene file (TOML), e.g. sitl/world/scenes/scenario_c.toml")
    parser.add_argument("--mavlink", default="udpin://127.0.0.1:14550",
                        help="where the vehicle's MAVLink stream arrives")
    parser.add_argument("--radar-link", type=Path, default=Path("/tmp/avoidd-radar"),
                        help="symlink to the radar pty; give it as [radar] port to avoidd")
    parser.add_argument("--seed", type=int, default=0)
    add_sensor_arguments(parser)
    parser.add_argument("--duration", type=float, default=None, help="stop after seconds")
    args = parser.parse_args(argv)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        parser.error("--duration must be positive")
    try:
        return run_world(args.vehicle, args.scene, args.mavlink, args.radar_link,
                         seed=args.seed, outages=args.radar_outage,
                         camera=camera_options(args), duration_s=args.duration)
    except (AvoiddError, OSError, ValueError) as err:
        print(json.dumps({"event": "error", "error": type(err).__name__, "reason": str(err)}),
              file=sys.stderr)
        return 2
