"""The closed-loop assessment's per-obstacle measures against a hand-worked track."""

from __future__ import annotations

import pytest

from sitl.report import ObstacleReport


def _report(track: dict[str, float] | None) -> ObstacleReport:
    return ObstacleReport(name="tree", kind="tree", north_m=-2.0, east_m=-34.0, width_m=1.5,
                          min_distance_m=3.1, track=track)


def test_a_crown_sized_by_the_stand_in_is_covered_with_its_centre_behind() -> None:
    """A 1.5 m crown met from the west, its near face at -34.75 m east: sized 2.5 m, its centre
    is put 1.25 m beyond the face, 0.5 m beyond the truth; the disc still covers the crown."""
    r = _report({"north_m": -2.0, "east_m": -34.75 + 1.25, "width_m": 2.5})
    assert r.position_error_m == pytest.approx(0.5)
    assert r.width_error_m == pytest.approx(1.0)
    assert r.uncovered_m == pytest.approx(0.5 + 0.75 - 1.25)


def test_a_disc_that_misses_part_of_the_obstacle_says_by_how_much() -> None:
    r = _report({"north_m": -2.0, "east_m": -33.0, "width_m": 1.5})  # 1 m off, right size
    assert r.uncovered_m == pytest.approx(1.0)


def test_no_track_no_measures() -> None:
    r = _report(None)
    assert (r.position_error_m, r.width_error_m, r.uncovered_m) == (None, None, None)
