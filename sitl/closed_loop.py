"""A closed-loop flight: the simulated world and vehicle in one process, ``avoidd run`` in another.

What ``make demo``, ``avoidd bench flight --scenarios`` and the end-to-end tests fly::

    outcome = fly(ClosedLoop(field=field_cfg, scene=scene_path, workdir=tmp))
    outcome.returncode, outcome.metrics, outcome.truth, outcome.track

1. The simulator (:mod:`sitl.vehicle`) starts at the field's take-off point with the world's
   sensors (``--scene``): the radar emulator writes to a pty, the camera emulator serves MJPEG
   on loopback, both stepped from the physics loop with the vehicle's true pose.
2. avoidd's vehicle file is written into ``workdir``: the given one with ``[radar] port`` set to
   the pty and ``[camera]`` to the world's stream (its resolution and scaled intrinsics); the
   field file beside it.
3. ``avoidd run`` runs as its own process on those files, against the simulator's MAVLink port,
   with ``--time-scale`` the speed factor, its JSON log in ``workdir/avoidd.log`` and its
   metrics in ``workdir/metrics.json``. Nothing tells it where the obstacles are.
4. When it exits, the simulator's truth (closest approach to each obstacle's surface, the
   sensors' counters, the true track) is read and the simulator stopped.

The speed factor is limited by the camera: the emulator renders 30 frames per simulated second,
``30·S`` per wall second, and avoidd decodes and extracts them; 3× is what two cores keep up
with (``sitl/README.md``, "The world"). The scene is in NED metres about the take-off point,
the simulator's home and the route frame's origin.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from avoidd.config import FieldConfig, VehicleConfig, load_vehicle
from avoidd.config.models import CameraConfig
from avoidd.config.writer import to_toml, toml_value
from sitl.vehicle.harness import REPO_ROOT, SimVehicle, WorldArgs
from sitl.world.scene import Obstacle

DEFAULT_VEHICLE = REPO_ROOT / "configs" / "vehicle.toml"
#: The simulator's home altitude (AMSL, metres): the paper's field is at about 20 m.
HOME_ALT_M = 20.0


@dataclass(frozen=True, slots=True)
class ClosedLoop:
    """One closed-loop flight (module docstring). Outages are ``(start_s, end_s)`` of simulated
    time; ``timeout_s`` bounds ``avoidd run`` in wall time."""

    field: FieldConfig
    scene: Path
    workdir: Path
    vehicle_file: Path = DEFAULT_VEHICLE
    speed_factor: float = 3.0
    seed: int = 1
    radar_outages: Sequence[tuple[float, float]] = ()
    camera_outages: Sequence[tuple[float, float]] = ()
    camera: bool = True
    timeout_s: float = 600.0
    avoidd_args: Sequence[str] = ()
    log_level: str = "info"


@dataclass
class Outcome:
    """What a closed-loop flight did: avoidd's exit status and metrics, the simulator's truth
    (the status file's ``world`` entry and its clock), the true track ``(t, n, e, d)``,
    avoidd's log events, and the wall time."""

    returncode: int
    metrics: dict[str, Any]
    truth: dict[str, Any]
    t_sim_s: float
    track: list[tuple[float, float, float, float]]
    events: list[dict[str, Any]]
    wall_s: float
    workdir: Path
    sim_events: list[dict[str, Any]] = field(default_factory=list)

    def log_events(self, name: str) -> list[dict[str, Any]]:
        """avoidd's log events called ``name``, in order."""
        return [e for e in self.events if e.get("event") == name]

    def sim_event_kinds(self) -> list[str]:
        return [str(e.get("kind")) for e in self.sim_events]


def avoidd_vehicle(base: VehicleConfig, world: dict[str, Any]) -> VehicleConfig:
    """``base`` with the world's radar link and camera stream (the world's ``[camera]``)."""
    radar = base.radar.model_copy(update={"port": str(world["radar_link"])})
    update: dict[str, Any] = {"radar": radar}
    if world.get("camera") is not None:
        update["camera"] = CameraConfig.model_validate(world["camera"])
    return VehicleConfig.model_validate(base.model_copy(update=update).model_dump())


def write_configs(spec: ClosedLoop, world: dict[str, Any]) -> tuple[Path, Path]:
    """avoidd's vehicle and field files for this world, in ``spec.workdir``."""
    vehicle = avoidd_vehicle(load_vehicle(spec.vehicle_file), world)
    vehicle_path = spec.workdir / "vehicle.toml"
    vehicle_path.write_text(to_toml(vehicle, header=(
        f"{spec.vehicle_file} with the simulated world's radar pty and camera stream "
        "(sitl.closed_loop)")), encoding="utf-8")
    field_path = spec.workdir / "field.toml"
    field_path.write_text(to_toml(spec.field), encoding="utf-8")
    return vehicle_path, field_path


def scene_toml(name: str, obstacles: Sequence[Obstacle], description: str = "") -> str:
    """A scene file (``sitl/world/scene.py``) for ``obstacles`` placed about the take-off."""
    lines = ['kind = "scene"', f"name = {toml_value(name)}",
             f"description = {toml_value(description)}"]
    for ob in obstacles:
        lines += ["", f"[[{ob.kind}]]"]
        lines += [f"{k} = {toml_value(v)}" for k, v in asdict(ob).items() if k != "kind"]
    return "\n".join(lines) + "\n"


def fly(spec: ClosedLoop) -> Outcome:
    """Fly ``spec`` (module docstring); blocking. The simulator is stopped whatever happens."""
    spec.workdir.mkdir(parents=True, exist_ok=True)
    track_path = spec.workdir / "track.csv"
    world_args = WorldArgs(vehicle=spec.vehicle_file, scene=spec.scene, camera=spec.camera,
                           radar_outages=tuple(spec.radar_outages),
                           camera_outages=tuple(spec.camera_outages), track=track_path)
    home = (spec.field.takeoff.lat, spec.field.takeoff.lon, HOME_ALT_M)
    sim = SimVehicle(speed_factor=spec.speed_factor, seed=spec.seed, home=home, world=world_args)
    t0 = time.monotonic()
    sim.start()
    try:
        vehicle_path, field_path = write_configs(spec, sim.world())
        metrics_path = spec.workdir / "metrics.json"
        log_path = spec.workdir / "avoidd.log"
        cmd = [sys.executable, "-m", "avoidd", "--log-level", spec.log_level, "run",
               "--vehicle", str(vehicle_path), "--field", str(field_path),
               "--connect", sim.url, "--metrics", str(metrics_path),
               "--time-scale", str(spec.speed_factor), *spec.avoidd_args]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT),
                                                          env.get("PYTHONPATH")]))
        with log_path.open("wb") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO_ROOT,
                                    env=env)
            try:
                returncode = proc.wait(timeout=spec.timeout_s)
            except subprocess.TimeoutExpired:
                proc.terminate()  # SIGTERM: avoidd holds the vehicle and exits
                returncode = proc.wait(timeout=30.0)
        if returncode == 0:
            sim.wait_for(lambda s: not s["armed"], 10.0, "disarmed after landing")
        state = sim.state()
    finally:
        sim.cleanup()
    metrics = (json.loads(metrics_path.read_text(encoding="utf-8"))
               if metrics_path.exists() else {})
    return Outcome(returncode=returncode, metrics=metrics, truth=state.get("world", {}),
                   t_sim_s=float(state.get("t_sim", math.nan)), track=read_track(track_path),
                   events=read_log(log_path), wall_s=time.monotonic() - t0,
                   workdir=spec.workdir, sim_events=list(state.get("events", [])))


def read_log(path: Path) -> list[dict[str, Any]]:
    """avoidd's JSON log lines (lines that are not JSON, e.g. a final print, are skipped)."""
    out: list[dict[str, Any]] = []
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        if line.startswith("{"):
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def read_track(path: Path) -> list[tuple[float, float, float, float]]:
    """The simulator's true track CSV as ``(t_sim, north, east, down)`` rows."""
    if not path.exists():
        return []
    with path.open(encoding="utf-8", newline="") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].startswith("t")]
    return [(float(r[0]), float(r[1]), float(r[2]), float(r[3])) for r in rows]
