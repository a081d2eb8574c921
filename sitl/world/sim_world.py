"""The world inside the simulator process (``python -m sitl.vehicle --scene``).

The simulator knows the vehicle's true state at every physics step, so its sensors need no
MAVLink and no extrapolation: :meth:`SimWorld.step` is called right after each
``Autopilot.step`` with the simulated time and the true pose, and steps the sensors of
:func:`sitl.world.runner.build_sensors` (the same ones the external-vehicle runner uses) and the
closest-approach truth (:class:`sitl.world.truth.Approaches`, while airborne).

Cost per 20 ms step: one :class:`Pose`, the radar emulator's frames that fell due (1–2 at
90 Hz) written non-blocking to the pty, one pose handed to the camera's feed thread (which
renders on its own, skipping frames it cannot keep up with), and the distance to each obstacle
part. :meth:`SimWorld.info` is the status file's ``"world"`` entry.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from avoidd.config.loader import load_vehicle
from sitl.world.options import WorldOptions
from sitl.world.pose import Pose
from sitl.world.runner import build_sensors, describe, sensor_stats
from sitl.world.scene import load_scene
from sitl.world.truth import Approaches


class SimWorld:
    """The scene, its sensors and the obstacle truth for one simulator run (started now: the
    pty link exists and the camera serves from construction, so :meth:`info` can go into the
    first status write, before anyone starts avoidd)."""

    def __init__(self, opts: WorldOptions,
                 events: Callable[[dict[str, Any]], None] = lambda _e: None) -> None:
        vehicle = load_vehicle(opts.vehicle_path)
        self.scene = load_scene(opts.scene_path, ground_down_m=vehicle.mounting.h_u_m)
        self.sensors = build_sensors(vehicle, self.scene, opts.radar_link, seed=opts.seed,
                                     radar_outages=opts.radar_outages, camera=opts.camera,
                                     events=events)
        self.approaches = Approaches(self.scene)
        self._describe = describe(self.sensors)  # fixed for the run
        self.t_s = 0.0

    def step(self, t_s: float, pose: Pose, *, airborne: bool) -> None:
        """One physics step: the sensors see ``pose`` at ``t_s``; the truth counts it when
        ``airborne``."""
        self.t_s = t_s
        for sensor in self.sensors:
            sensor.step(t_s, pose)
        if airborne:
            self.approaches.update(t_s, pose.north_m, pose.east_m, pose.down_m)

    def info(self) -> dict[str, Any]:
        """The status file's ``"world"`` entry (see ``sitl/README.md``, "The world")."""
        return {**self._describe, "scene": self.scene.name,
                "obstacles": self.approaches.as_json(), **sensor_stats(self.sensors, self.t_s)}

    def close(self) -> None:
        for sensor in self.sensors:
            sensor.close()
