"""Ground truth about a flight in a scene: how close the vehicle came to each obstacle, and
its flown track.

:func:`surface_distances` is the pure geometry (what a test of avoidance outcomes checks:
"the vehicle never came within X of the pole"); :class:`Approaches` keeps the running minima
while airborne, a few float operations per obstacle part and step, so the simulator's loop can
afford it at every 20 ms physics step; :class:`TrackRecorder` writes the true trajectory as CSV
for plotting flown paths.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from sitl.world.scene import Cylinder, Scene


def surface_distances(parts: Sequence[Cylinder], north: float, east: float,
                      up: float) -> tuple[float, float | None]:
    """From the point (``north``, ``east`` NED metres, ``up`` metres above the ground) to the
    surface of an obstacle made of ``parts`` (``Pole.parts()``, ``Tree.parts()``): the 3-D
    distance to its nearest point over all parts (0 inside), and the horizontal distance to
    the parts whose height range contains ``up`` (None when no part spans that height: the
    point is above or below the obstacle)."""
    nearest = math.inf
    horizontal: float | None = None
    for part in parts:
        pn, pe, pu = part.nearest_point(north, east, up)
        nearest = min(nearest, math.dist((pn, pe, pu), (north, east, up)))
        if part.bottom_up <= up <= part.top_up:
            h = max(0.0, math.hypot(north - part.north, east - part.east) - part.radius)
            horizontal = h if horizontal is None else min(horizontal, h)
    return nearest, horizontal


class Approaches:
    """The closest approach of the vehicle's body origin to each obstacle of ``scene``."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        n = len(scene.obstacles)
        self.min_distance_m: list[float | None] = [None] * n
        self.min_horizontal_m: list[float | None] = [None] * n
        self.at_t_s: list[float | None] = [None] * n
        self._parts = [o.parts() for o in scene.obstacles]  # made once, not every step

    def update(self, t_s: float, north: float, east: float, down: float) -> None:
        """One airborne pose (NED ``down`` of the body origin, the scene's frame)."""
        up = self.scene.up(down)
        for i, parts in enumerate(self._parts):
            d, h = surface_distances(parts, north, east, up)
            best = self.min_distance_m[i]
            if best is None or d < best:
                self.min_distance_m[i] = d
                self.at_t_s[i] = t_s
            hbest = self.min_horizontal_m[i]
            if h is not None and (hbest is None or h < hbest):
                self.min_horizontal_m[i] = h

    def as_json(self) -> list[dict[str, Any]]:
        return [{"name": o.name, "kind": o.kind, "north_m": o.north_m, "east_m": o.east_m,
                 "width_m": o.width_m, "min_distance_m": _round(self.min_distance_m[i]),
                 "min_horizontal_m": _round(self.min_horizontal_m[i]),
                 "at_t_s": _round(self.at_t_s[i])}
                for i, o in enumerate(self.scene.obstacles)]


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 3)


class TrackRecorder:
    """The true trajectory as CSV (``t_sim,north_m,east_m,down_m,yaw_deg``) every
    ``period_s`` of simulated time; buffered (one ``write`` of a short line per sample),
    flushed on :meth:`close`."""

    HEADER = "t_sim,north_m,east_m,down_m,yaw_deg\n"

    def __init__(self, path: Path, period_s: float = 0.1) -> None:
        self.path = path
        self.period_s = period_s
        self._next_t = period_s  # samples at k·period_s of simulated time
        self._file: IO[str] | None = path.open("w", encoding="utf-8", buffering=1 << 16)
        self._file.write(self.HEADER)
        self.rows = 0

    def sample(self, t_s: float, north: float, east: float, down: float,
               yaw_rad: float) -> None:
        """Record the pose if a sample is due at ``t_s`` (cheap when not)."""
        if t_s + 1e-9 < self._next_t or self._file is None:
            return
        self._next_t = (math.floor(t_s / self.period_s + 1e-6) + 1) * self.period_s
        self._file.write(f"{t_s:.3f},{north:.3f},{east:.3f},{down:.3f},"
                         f"{math.degrees(yaw_rad):.2f}\n")
        self.rows += 1

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> TrackRecorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
