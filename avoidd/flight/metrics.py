"""Flight metrics of one spray run, written as JSON (§2.6, Table 6).

The numbers the paper reports for its avoidance flights — the minimum distance between the
UAV and each obstacle (Table 6) and the offset between the planned and the flown trajectory
(§3.4) — plus what a spraying operator needs: rows completed, detour lengths, duration.

Every distance here is avoidd's *own belief*: computed from the vehicle's reported global
position against the obstacle as reported to avoidd (route frame, metres, to the obstacle's
surface). Against the simulator, tests and the demo compare it with the ground truth of the
simulator's status file, which is the number that counts.

:func:`write_json_atomic` is the one writer (temp file in the same directory, fsync,
``os.replace``, fsync of the directory), also used for the progress file.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from avoidd.flight.avoidance import DetourRecord

NE = tuple[float, float]


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as JSON so a reader sees the old file or the new one, never a torn one.

    Blocking (fsync): call it through ``asyncio.to_thread`` from the event loop.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as out:
            json.dump(data, out, indent=2, allow_nan=False)
            out.write("\n")
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


@dataclass
class ObstacleTrack:
    """One reported obstacle and the closest the vehicle came to its surface (avoidd's view)."""

    north: float
    east: float
    width_m: float
    min_distance_m: float = math.inf

    def update(self, ne: NE) -> None:
        d = max(0.0, math.hypot(ne[0] - self.north, ne[1] - self.east) - self.width_m / 2)
        self.min_distance_m = min(self.min_distance_m, d)


@dataclass
class FlightMetrics:
    """Accumulated during a run; :meth:`as_dict` is the JSON document."""

    field_name: str
    rows_total: int
    safety_radius_m: float
    obstacles: list[ObstacleTrack] = field(default_factory=list)
    detours: list[DetourRecord] = field(default_factory=list)
    rows_completed: list[int] = field(default_factory=list)
    max_row_offset_m: float = 0.0
    #: Each stop for a lost sensor (SprayRun's "blind is not clear").
    blind_holds: list[dict[str, Any]] = field(default_factory=list)
    #: Each hold for the operator (SprayRun.pause/resume).
    pauses: list[dict[str, Any]] = field(default_factory=list)
    #: What the sensing side adds (avoidd.service: tracks, detection ranges, latencies).
    perception: dict[str, Any] = field(default_factory=dict)
    #: Called by :meth:`as_dict` first, to bring ``perception`` up to date.
    collectors: list[Callable[[], None]] = field(default_factory=list, repr=False)
    duration_s: float = 0.0
    outcome: str = "running"
    reason: str = ""

    def as_dict(self) -> dict[str, Any]:
        for collect in self.collectors:
            collect()
        detour_offsets = [d.max_offset_m for d in self.detours if math.isfinite(d.max_offset_m)]
        return {
            "field": self.field_name,
            "outcome": self.outcome,
            "reason": self.reason,
            "duration_s": round(self.duration_s, 3),
            "rows_total": self.rows_total,
            "rows_completed": sorted(self.rows_completed),
            "safety_radius_m": self.safety_radius_m,
            "obstacles": [{"north_m": o.north, "east_m": o.east, "width_m": o.width_m,
                           "min_distance_m": _num(o.min_distance_m)} for o in self.obstacles],
            "detours": [d.as_dict() for d in self.detours],
            "detour_length_m": round(sum(d.flown_length_m for d in self.detours), 3),
            "max_detour_offset_m": _num(max(detour_offsets, default=math.nan)),
            "max_row_offset_m": round(self.max_row_offset_m, 3),
            "blind_holds": list(self.blind_holds),
            "pauses": list(self.pauses),
            "perception": dict(self.perception),
            "distances": "avoidd's own estimate from the reported global position, metres to "
                         "the obstacle surface; the simulator's status file has the truth",
        }


def _num(x: float) -> float | None:
    return None if not math.isfinite(x) else round(x, 3)
