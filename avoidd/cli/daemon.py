"""``avoidd``: the mission daemon and its benchmarks."""

from __future__ import annotations

from collections.abc import Sequence

from avoidd.cli import bench, run, serve
from avoidd.cli._common import run_program


def main(argv: Sequence[str] | None = None) -> int:
    return run_program("avoidd", "Obstacle-avoidance mission daemon for PX4 spray drones.",
                       [bench, run, serve], argv)
