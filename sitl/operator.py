"""Try ``avoidd serve`` and ``avoidctl`` against the simulated world, on this machine::

    .venv/bin/python -m sitl.operator                 # Ctrl-C stops the daemon and the simulator
    .venv/bin/python -m sitl.operator --dir /tmp/avoidd-try --time-scale 3

It starts the simulator with the world's radar and camera (``sitl.vehicle --scene``: a wire
pole on the first row of a two-row 60 m strip, :func:`pole_field`), writes a config directory
for ``avoidd serve`` that points at them (:func:`write_service_dir`: ``vehicle.toml``,
``avoidd.toml`` with the control socket in ``DIR``, ``fields/pole-strip.toml``), and runs
``avoidd serve`` on it in the foreground, its log on stderr. From another terminal::

    export AVOIDD_SOCKET=DIR/control.sock
    .venv/bin/avoidctl status
    .venv/bin/avoidctl start pole-strip --yes
    .venv/bin/avoidctl watch                          # and pause / resume / abort / rtl / land

The tests (``tests/test_operator_e2e.py``) build their worlds with the same functions.

Choices
-------
* The permitted user is the one running this (``permitted_uids``), no group: the socket stays
  the process's group (``socket_group = ""``), so nothing needs root.
* ``[simulator] time_scale`` (default 3, the world camera's limit on two cores) makes the
  daemon's waits and the run's latency allowance match the simulator's speed.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

from avoidd.bench.flight import place, strip_field
from avoidd.config import FieldConfig, VehicleConfig, load_vehicle
from avoidd.config.writer import to_toml
from avoidd.flight.spray_run import plan_spray_route
from sitl.closed_loop import avoidd_vehicle
from sitl.vehicle.harness import REPO_ROOT, SimVehicle, WorldArgs

#: The simulator's home (the paper's Jiangsu test field).
HOME = (32.1991944, 119.5026717, 20.0)
#: The pole on row 0: this far along the row, metres (the detour starts ≈ 13 s of wall time
#: into the row at 3×), and its diameter.
POLE_ALONG_M = 25.0
POLE_DIAMETER_M = 0.3
FIELD_STEM = "pole-strip"
BASE_VEHICLE = REPO_ROOT / "configs" / "vehicle.toml"


def pole_field(*, length_m: float = 60.0, speed_mps: float = 2.0) -> FieldConfig:
    """A two-row east–west strip ending at :data:`HOME`."""
    return strip_field(HOME[0], HOME[1], speed_mps=speed_mps, length_m=length_m,
                       name="pole strip")


def pole_scene(field: FieldConfig, vehicle: VehicleConfig, *,
               along_m: float = POLE_ALONG_M) -> str:
    """The world's scene file: one pole on row 0 of ``field``, ``along_m`` into the row."""
    route = plan_spray_route(field, vehicle)
    (pole,) = place(route, ((along_m, 0.0, POLE_DIAMETER_M),))
    return ('kind = "scene"\nname = "pole on row 0"\n[[pole]]\nname = "pole"\n'
            f"north_m = {pole.north}\neast_m = {pole.east}\ndiameter_m = {POLE_DIAMETER_M}\n")


def write_service_dir(folder: Path, vehicle_file: Path, url: str,
                      fields: Mapping[str, FieldConfig], *, socket: Path,
                      time_scale: float = 3.0, socket_group: str = "",
                      permitted_uids: Sequence[int] = (),
                      permitted_groups: Sequence[str] = ()) -> Path:
    """``folder/etc``: an ``avoidd serve`` config directory for the simulator at ``url``,
    state in ``folder/state``."""
    etc = folder / "etc"
    (etc / "fields").mkdir(parents=True, exist_ok=True)
    (etc / "vehicle.toml").write_bytes(vehicle_file.read_bytes())
    uids = ", ".join(str(u) for u in permitted_uids)
    groups = ", ".join(f'"{g}"' for g in permitted_groups)
    (etc / "avoidd.toml").write_text(
        'kind = "service"\n[service]\n'
        f'connect = "{url}"\nsocket = "{socket}"\nsocket_group = "{socket_group}"\n'
        f"permitted_uids = [{uids}]\npermitted_groups = [{groups}]\n"
        f'state_dir = "{folder / "state"}"\nretry_s = 0.5\nconnect_timeout_s = 20.0\n'
        f"[simulator]\ntime_scale = {time_scale}\n", encoding="utf-8")
    for stem, f in fields.items():
        (etc / "fields" / f"{stem}.toml").write_text(to_toml(f), encoding="utf-8")
    return etc


@contextlib.contextmanager
def pole_world(folder: Path, *, time_scale: float = 3.0, seed: int = 3,
               world_options: Mapping[str, object] | None = None,
               ) -> Iterator[tuple[SimVehicle, Path]]:
    """The simulator with the world's sensors and the pole of :func:`pole_scene`, and the
    vehicle file avoidd must be given for them (``folder/vehicle.toml``)."""
    base = load_vehicle(BASE_VEHICLE)
    scene = folder / "scene.toml"
    scene.write_text(pole_scene(pole_field(), base), encoding="utf-8")
    world = WorldArgs(vehicle=BASE_VEHICLE, scene=scene, **dict(world_options or {}))  # type: ignore[arg-type]
    with SimVehicle(world=world, speed_factor=time_scale, seed=seed, home=HOME) as sim:
        vehicle_file = folder / "vehicle.toml"
        vehicle_file.write_text(to_toml(avoidd_vehicle(base, sim.world())), encoding="utf-8")
        yield sim, vehicle_file


def serve_command(etc: Path) -> list[str]:
    """``avoidd serve`` on ``etc`` with this interpreter, JSON log lines."""
    return [sys.executable, "-m", "avoidd", "--log-level", "info", "serve",
            "--config-dir", str(etc)]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sitl.operator", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dir", type=Path, help="where the config, state and socket go "
                        "(default: a new directory under /tmp)")
    parser.add_argument("--time-scale", type=float, default=3.0,
                        help="simulated seconds per wall second (default 3)")
    args = parser.parse_args(argv)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # like Ctrl-C: stop the daemon
    folder = args.dir or Path(tempfile.mkdtemp(prefix="avoidd-try-", dir="/tmp"))
    folder.mkdir(parents=True, exist_ok=True)
    socket = folder / "control.sock"
    with pole_world(folder, time_scale=args.time_scale) as (sim, vehicle_file):
        etc = write_service_dir(folder, vehicle_file, sim.url, {FIELD_STEM: pole_field()},
                                socket=socket, time_scale=args.time_scale,
                                permitted_uids=[os.getuid()])
        print(f"simulator at {sim.url}, config {etc}\n"
              f"in another terminal:\n  export AVOIDD_SOCKET={socket}\n"
              f"  avoidctl status; avoidctl start {FIELD_STEM} --yes; avoidctl watch\n"
              "Ctrl-C here stops the daemon and the simulator.", file=sys.stderr, flush=True)
        env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
        proc = subprocess.Popen(serve_command(etc), env=env)
        try:
            return proc.wait()
        except KeyboardInterrupt:
            proc.send_signal(signal.SIGINT)
            return proc.wait(30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


if __name__ == "__main__":
    sys.exit(main())
