"""The world's sensor options, shared by both CLIs (``python -m sitl.world`` and
``python -m sitl.vehicle --scene``) and by :func:`sitl.world.runner.build_sensors`.

Stdlib only, so that the simulator's argument parser can use it without importing numpy,
OpenCV or avoidd when no world is asked for.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True, slots=True)
class Outage:
    """A sensor unplugged from ``start_s`` to ``end_s`` of simulated time (fault tests)."""

    start_s: float
    end_s: float

    @classmethod
    def parse(cls, text: str) -> Outage:
        """``START:END`` seconds, e.g. ``20:23``."""
        try:
            start, end = (float(p) for p in text.split(":"))
        except ValueError as err:
            msg = f"outage {text!r}: expected START:END in seconds"
            raise ValueError(msg) from err
        if not 0.0 <= start < end:
            msg = f"outage {text!r}: need 0 <= START < END"
            raise ValueError(msg)
        return cls(start, end)

    def covers(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s


@dataclass(frozen=True, slots=True)
class CameraOptions:
    """The emulated camera: render size, HTTP port (0: the kernel picks one) and the
    outages during which its MJPEG stream is unplugged (streams end, requests get 503)."""

    width: int = 480
    height: int = 270
    port: int = 0
    outages: tuple[Outage, ...] = ()


#: The camera on, 480×270, any free port, no outages.
DEFAULT_CAMERA = CameraOptions()


@dataclass(frozen=True, slots=True)
class WorldOptions:
    """The world inside the simulator process: the avoidd vehicle file (radar, camera,
    mounting), the scene file, where the radar's pty link goes, the seed and the faults."""

    vehicle_path: Path
    scene_path: Path
    radar_link: Path
    seed: int = 0
    radar_outages: tuple[Outage, ...] = ()
    camera: CameraOptions | None = DEFAULT_CAMERA


def _outage(text: str) -> Outage:
    try:
        return Outage.parse(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def _size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not (sep and w.isdigit() and h.isdigit() and int(w) >= 16 and int(h) >= 16):
        msg = f"camera size {text!r}: expected WxH, e.g. 480x270"
        raise argparse.ArgumentTypeError(msg)
    return int(w), int(h)


def add_sensor_arguments(parser: argparse.ArgumentParser) -> None:
    """``--radar-outage``, ``--camera-outage``, ``--no-camera``, ``--camera-size``,
    ``--camera-port``: the same options, meaning the same, in both CLIs."""
    parser.add_argument("--radar-outage", type=_outage, action="append", default=[],
                        metavar="START:END", help="unplug the radar's pty over this interval "
                        "of simulated seconds (repeatable)")
    parser.add_argument("--camera-outage", type=_outage, action="append", default=[],
                        metavar="START:END", help="unplug the camera's MJPEG stream over this "
                        "interval of simulated seconds (repeatable)")
    parser.add_argument("--no-camera", action="store_true", help="radar only")
    parser.add_argument("--camera-size", type=_size, default=(480, 270), metavar="WxH",
                        help="camera render size (default 480x270; avoidd gets the vehicle "
                             "file's intrinsics scaled to it)")
    parser.add_argument("--camera-port", type=int, default=0,
                        help="HTTP port of the MJPEG stream (default 0: any free port)")


def camera_options(args: argparse.Namespace) -> CameraOptions | None:
    """The :class:`CameraOptions` of parsed :func:`add_sensor_arguments` (None: no camera)."""
    if args.no_camera:
        return None
    width, height = args.camera_size
    return CameraOptions(width, height, args.camera_port, tuple(args.camera_outage))
