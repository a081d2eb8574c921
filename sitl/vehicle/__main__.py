"""``python -m sitl.vehicle``: run the simulated PX4 vehicle as its own process.

Example (what the test harness does)::

    python -m sitl.vehicle --port 0 --speed-factor 10 --seed 1 \\
        --home 32.199194,119.502194,20 --status /tmp/sim.json --exit-on-stdin-eof

then connect MAVSDK to ``udpout://127.0.0.1:PORT`` (PORT is printed as
``{"event": "listening", "port": PORT}`` and written to the status file).

With the world's sensors in the process (radar on a pty, camera as MJPEG over HTTP)::

    python -m sitl.vehicle --vehicle configs/vehicle.toml \
        --scene sitl/world/scenes/scenario_c.toml --status /tmp/sim/status.json \
        [--radar-link /tmp/sim/radar] [--no-camera] [--camera-size 480x270] \
        [--radar-outage 20:23] [--camera-outage 30:33] [--track /tmp/sim/track.csv]

then give avoidd the status file's ``world.radar_link`` as ``[radar] port`` and its
``world.camera`` as ``[camera]`` (also printed as ``{"event": "world", ...}``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from sitl.vehicle.autopilot import DEFAULT_HOME, DEFAULT_READY_AFTER_S, SimConfig
from sitl.vehicle.dynamics import DEFAULT_TURBULENCE_STD_MPS2, Limits, Weather
from sitl.vehicle.geo import Projection
from sitl.vehicle.obstacles import Obstacle, load_obstacles, parse_obstacle_arg
from sitl.vehicle.px4 import PARAMS
from sitl.vehicle.server import RunOptions, run
from sitl.world.options import WorldOptions, add_sensor_arguments, camera_options


def _floats(text: str, count: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(p) for p in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        msg = f"{what}: expected {count} comma-separated numbers, got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return values


def _param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or name not in PARAMS:
        known = ", ".join(sorted(PARAMS))
        msg = f"--param {text!r}: expected NAME=VALUE with NAME one of {known}"
        raise argparse.ArgumentTypeError(msg)
    return name, float(value)


def _remote(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit():
        msg = f"--remote {text!r}: expected HOST:PORT"
        raise argparse.ArgumentTypeError(msg)
    return host, int(port)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m sitl.vehicle", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", type=int, default=14580,
                   help="UDP port to listen on; 0 picks a free one (default 14580)")
    p.add_argument("--bind", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--remote", type=_remote, action="append", default=[],
                   help="HOST:PORT to stream to from the start, for udpin:// clients "
                        "(PX4's partner port, e.g. 127.0.0.1:14540); repeatable")
    p.add_argument("--speed-factor", type=float, default=1.0,
                   help="simulated seconds per wall second (default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--home", type=lambda t: _floats(t, 3, "--home"),
                   default=DEFAULT_HOME,
                   help="boot position LAT,LON,ALT (deg, deg, m AMSL); default: the paper's "
                        "field at Jiangsu University")
    p.add_argument("--vehicle", type=Path,
                   help="avoidd vehicle file (configs/vehicle.toml): the sensors' mounting and "
                        "models for --scene (the physics stay PX4 SIH's)")
    p.add_argument("--wind", type=lambda t: _floats(t, 2, "--wind"), default=(0.0, 0.0),
                   help="mean wind NORTH,EAST in m/s (default 0,0)")
    p.add_argument("--gust-std", type=float, default=0.0, help="gust std, m/s (default 0)")
    p.add_argument("--turbulence-std", type=float, default=DEFAULT_TURBULENCE_STD_MPS2,
                   help="turbulence std, m/s² (default %(default)s: ±0.2–0.3 m hover wander)")
    p.add_argument("--param", type=_param, action="append", default=[],
                   help="override a PX4 parameter, NAME=VALUE; repeatable")
    p.add_argument("--obstacles", type=Path, help="JSON file of obstacles (see obstacles.py)")
    p.add_argument("--obstacle", action="append", default=[],
                   help="an obstacle NORTH,EAST,RADIUS[,HEIGHT] in metres; repeatable")
    p.add_argument("--status", type=Path, help="JSON status file, rewritten ~10x/s and at exit")
    p.add_argument("--max-stream-hz", type=float, default=50.0,
                   help="cap per telemetry stream in wall-clock Hz (default 50)")
    p.add_argument("--ready-after", type=float, default=DEFAULT_READY_AFTER_S,
                   help="simulated seconds until the position is valid (default 4)")
    p.add_argument("--exit-on-stdin-eof", action="store_true",
                   help="exit when stdin closes (so a crashed parent leaves no orphan)")
    p.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    p.add_argument("--scene", type=Path,
                   help="scene file (sitl/world/scenes/*.toml): emulate the radar and camera "
                        "of --vehicle in it from the true pose at every physics step")
    p.add_argument("--radar-link", type=Path,
                   help="symlink to the radar's pty (default: 'radar' beside --status, else "
                        "in the temp directory)")
    add_sensor_arguments(p)
    p.add_argument("--track", type=Path,
                   help="CSV of the true trajectory (t_sim,north_m,east_m,down_m,yaw_deg) at "
                        "10 Hz of simulated time")
    return p


def _world_options(args: argparse.Namespace, parser: argparse.ArgumentParser
                   ) -> WorldOptions | None:
    if args.scene is None:
        if args.radar_link or args.radar_outage or args.camera_outage or args.no_camera:
            parser.error("--radar-link, --radar-outage, --camera-outage and --no-camera "
                         "need --scene")
        return None
    if args.vehicle is None:
        parser.error("--scene needs --vehicle (the radar, camera and mounting come from it)")
    link = args.radar_link
    if link is None:
        link = (args.status.parent / "radar" if args.status is not None
                else Path(tempfile.gettempdir()) / f"avoidd-radar-{os.getpid()}")
    return WorldOptions(vehicle_path=args.vehicle, scene_path=args.scene, radar_link=link,
                        seed=args.seed, radar_outages=tuple(args.radar_outage),
                        camera=camera_options(args))


def options_from_args(argv: Sequence[str] | None = None) -> RunOptions:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.speed_factor <= 0:
        parser.error("--speed-factor must be > 0")
    world = _world_options(args, parser)
    # The physics are PX4 SIH's (fitted to ../shared/data/px4-sih), never the vehicle file's
    # airframe numbers: those are avoidd's planning limits (a gentle 2 m/s² for a full tank),
    # and as the body's tilt limit against SIH's drag they held every flight below 2.2 m/s.
    limits = Limits()
    lat, lon, alt = args.home
    obstacles: list[Obstacle] = []
    if args.obstacles is not None:
        obstacles += load_obstacles(args.obstacles, Projection(lat, lon))
    obstacles += [parse_obstacle_arg(text, len(obstacles) + i)
                  for i, text in enumerate(args.obstacle)]
    weather = Weather(wind_ne_mps=args.wind, gust_std_mps=args.gust_std,
                      turbulence_std_mps2=args.turbulence_std)
    sim = SimConfig(home_lat_deg=lat, home_lon_deg=lon, home_alt_m=alt, seed=args.seed,
                    limits=limits, weather=weather, params=tuple(args.param),
                    obstacles=tuple(obstacles), ready_after_s=args.ready_after,
                    gps_fix_after_s=min(2.0, args.ready_after))
    return RunOptions(sim=sim, port=args.port, bind=args.bind, remotes=tuple(args.remote),
                      speed_factor=args.speed_factor, max_stream_hz=args.max_stream_hz,
                      status_path=args.status, exit_on_stdin_eof=args.exit_on_stdin_eof,
                      duration_s=args.duration, world=world, track_path=args.track)


def main(argv: Sequence[str] | None = None) -> int:
    return run(options_from_args(argv))


if __name__ == "__main__":
    sys.exit(main())
