"""The detour tracker on the pure simulated autopilot (sitl.tracking_lab): PX4's model, no sockets.

The flight bench measures the offset of flown detours from planned ones through the whole
closed loop; these pin the tracker's part of it in a few seconds, on a path shaped like the
bench's detours (off the row by 17°, 3.3 m along the far side, back at the 20° rejoin angle).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from avoidd.flight.avoidance import TRACKING_ALLOWANCE_M
from sitl.tracking_lab import Link, fly, main, recorded_paths

#: A Scenario A detour at 3 m/s as the bench planned it, relative to its start (west is −east).
SIDESTEP = [(0.0, 0.0), (0.0, -2.66), (5.0, -18.66), (5.0, -21.91), (0.5, -34.27)]


@pytest.mark.parametrize("seed", [1, 2])
def test_detour_at_3_mps_stays_inside_the_tracking_allowance(seed: int) -> None:
    """With the vehicle's velocity fed back the flown track keeps within the tracking
    allowance the planner leaves for it; without the feedback PX4's slow velocity integrator
    took it wider (0.6–0.75 m on the bench's recorded detours)."""
    with_feedback = fly(SIDESTEP, seed, speed_mps=3.0)
    without = fly(SIDESTEP, seed, speed_mps=3.0, feedback=False)
    assert with_feedback < TRACKING_ALLOWANCE_M
    assert with_feedback < without


def test_a_late_link_does_not_make_it_oscillate() -> None:
    """0.35 s of telemetry delay (a loaded link): the feedback still holds the track within
    the allowance, not a growing oscillation."""
    late = fly(SIDESTEP, 1, speed_mps=3.0, link=Link(delay_s=0.35))
    assert late < TRACKING_ALLOWANCE_M


def test_recorded_paths_and_the_command_line(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """Detours are read from a bench's metrics files, turned to fly west from their start."""
    run = tmp_path / "C-fpc3-seed1"
    run.mkdir()
    east = [[2.0, -60.0], [2.5, -57.5], [2.0, -45.0]]  # a row-1 detour, flown east
    (run / "metrics.json").write_text(json.dumps({"detours": [
        {"row": 1, "planned_ne": east}, {"row": 0, "planned_ne": [[0.0, 0.0]]}]}))
    ((name, path),) = recorded_paths(tmp_path)
    assert name == "C-fpc3-seed1/row1"
    assert path == [(0.0, 0.0), pytest.approx((-0.5, -2.5)), pytest.approx((0.0, -15.0))]
    assert main([str(tmp_path), "--seeds", "1"]) == 0
    assert "1 detour flights at 3 m/s: largest offset" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([str(tmp_path), "--only", "fpc9"])
