"""The closed loop end to end: the world's radar bytes on a pty → ``RadarReader`` → the world's
camera through ``cv2.VideoCapture`` → ``FusionLoop`` → tracker → planner → MAVSDK → the
simulated vehicle, with ``avoidd run`` as its own process (:mod:`sitl.closed_loop`). The
obstacles are known to the simulated world only; what is checked against them is the
simulator's truth.

Two flights on a two-row strip at 3× (about 45 s of wall time each):

* a clean one with Scenario C (a pole and a tree 9 m apart on row 0);
* a faulted one, with one pole on row 0: the camera unplugged from before row 0 until after
  the pole (the run goes on radar-only and avoids the pole with the conservative width), and
  the radar unplugged on row 1 (the vehicle holds, and resumes when it is back).
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from avoidd.bench.flight import place, strip_field
from avoidd.config import load_vehicle
from avoidd.flight.spray_run import plan_spray_route
from sitl.closed_loop import ClosedLoop, Outcome, fly, scene_toml
from sitl.report import Assessment, assess
from sitl.world.scene import Pole, Tree
from tests.conftest import ROOT

pytestmark = [pytest.mark.flight, pytest.mark.timeout(240)]

SPEED_FACTOR = 3.0
VEHICLE = load_vehicle(ROOT / "configs" / "vehicle.toml")
HOME = (32.1991944, 119.5026717)
FIELD = strip_field(*HOME, speed_mps=2.0, length_m=60.0, name="closed-loop strip")
ROUTE = plan_spray_route(FIELD, VEHICLE)
SAFETY_RADIUS_M = VEHICLE.airframe.wheelbase_m / 2 + VEHICLE.avoidance.safety_margin_m
#: Faults, in simulated seconds (take-off ≈ 15 s, row 0 from ≈ 25 s, the pole's detour
#: ≈ 38–55 s, row 1 from ≈ 78 s, its pole abeam ≈ 94 s: measured on this strip). The radar
#: goes out early in row 1: row 1 passes 3.9 m from the pole, so a track still at the
#: radar-only width (the camera has not measured it since its outage) sets off a second
#: detour at ≈ 88 s, and an unplug during a detour holds only at its rejoin (SprayRun,
#: "Blind is not clear"), which is not what this test pins.
CAMERA_OUT_S = (22.0, 60.0)
RADAR_OUT_S = (81.0, 86.0)


def _flight(folder: Path, obstacles: list[Pole | Tree], **options: object) -> Outcome:
    scene = folder / "scene.toml"
    scene.write_text(scene_toml("test", obstacles), encoding="utf-8")
    return fly(ClosedLoop(field=FIELD, scene=scene, workdir=folder,
                          speed_factor=SPEED_FACTOR, seed=3, **options))  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Assessment:
    pole, tree = place(ROUTE, ((25.0, 0.0, 0.3), (34.0, 0.0, 1.5)))
    obstacles: list[Pole | Tree] = [Pole("pole", pole.north, pole.east, diameter_m=0.3),
                                    Tree("tree", tree.north, tree.east, canopy_diameter_m=1.5)]
    return assess(_flight(tmp_path_factory.mktemp("clean"), obstacles), SPEED_FACTOR)


@pytest.fixture(scope="module")
def faulted(tmp_path_factory: pytest.TempPathFactory) -> Assessment:
    (pole,) = place(ROUTE, ((25.0, 0.0, 0.3),))
    return assess(_flight(tmp_path_factory.mktemp("faulted"),
                         [Pole("pole", pole.north, pole.east, diameter_m=0.3)],
                         camera_outages=(CAMERA_OUT_S,), radar_outages=(RADAR_OUT_S,)),
                 SPEED_FACTOR)


def test_obstacles_found_by_the_sensors_and_avoided(clean: Assessment) -> None:
    """Both obstacles detected and confirmed from the sensors (never injected: every obstacle
    the run was given came from a confirmed track), placed within 0.5 m and sized no smaller
    than they are; the truth shows the safety radius kept; both rows sprayed; landed.

    A track sized wider than its obstacle has its centre half the excess behind the near face
    the radar measures (the tracker's "Centre": face plus half the width it carries): the
    1.5 m crown, sized by the 2.5 m stand-in (its outline is wider than the contour window),
    sits 0.5 m beyond its true centre by construction (0.33–0.58 m over a full flight bench).
    So the centre is pinned within 0.5 m plus half the excess (the near face within 0.5 m
    along the bearing), and the true outline inside the track's disc to within one 0.25 m
    planning cell."""
    o = clean.outcome
    assert o.returncode == 0, o.workdir
    assert o.metrics["outcome"] == "done"
    assert o.metrics["rows_completed"] == [0, 1]
    reported = o.log_events("run.obstacle_reported")
    confirmed = o.log_events("perception.confirmed")
    assert len(reported) == len(confirmed) >= 2
    for report in clean.obstacles:
        assert report.track is not None, f"{report.name} not detected"
        assert report.position_error_m is not None
        excess = max(0.0, report.track["width_m"] - report.width_m)
        assert report.position_error_m < 0.5 + excess / 2, report
        assert report.uncovered_m is not None
        assert report.uncovered_m <= 0.25, report
        assert report.track["width_m"] >= report.width_m * 0.9, report  # never much narrower
        assert report.track["confirmed_range_m"] > 15.0, report  # confirmed far ahead
        assert report.min_distance_m is not None
        assert report.min_distance_m >= SAFETY_RADIUS_M, report
    assert clean.false_tracks == []
    # Planned from motion; row 1 passes 4 m from them, inside the safety radius plus their
    # half width: a second, smaller detour there.
    assert {d["start"] for d in o.metrics["detours"]} == {"motion"}
    assert o.metrics["detours"][0]["row"] == 0
    # Row 0's detour was planned ahead while the pole was still beyond the horizon (SprayRun
    # "Prepared detours"): at the trigger it was checked against the obstacles then, and flown.
    assert o.metrics["detours"][0]["prepared"] is True
    assert o.log_events("avoid.prepared_used")
    assert o.sim_event_kinds()[-1] in ("disarmed", "landed")
    latencies = o.metrics["perception"]["latencies"]
    assert latencies
    assert all(x["sense_to_setpoint_s"] is not None for x in latencies)
    # The first setpoint goes out before offboard runs on it (the mode change's round trip).
    assert all(0 <= x["sense_to_first_setpoint_s"] <= x["sense_to_setpoint_s"]
               for x in latencies)
    # Set off by a detection that moved an estimate inside the horizon, or by the vehicle's
    # motion towards an obstacle known already (from the position that did); row 0's pole was
    # in view then, so its newest detection is measured beside.
    assert {x["basis"] for x in latencies} <= {"detection", "motion", "map"}
    assert latencies[0]["detection_to_first_setpoint_s"] is not None


def test_camera_lost_the_run_goes_on_radar_only(faulted: Assessment) -> None:
    """Camera unplugged before row 0 until past the pole: the loss is logged with its action,
    the pole is tracked radar-only at the conservative width and flown around with the safety
    radius kept (truth), and the camera's return is logged."""
    o = faulted.outcome
    assert o.returncode == 0, o.workdir
    lost = o.log_events("sensing.camera_lost")
    assert lost
    assert lost[0]["action"] == "radar_only"
    assert o.log_events("sensing.camera_back")
    assert o.log_events("fusion.camera_silent")
    (pole,) = faulted.obstacles
    assert pole.track is not None
    assert pole.track["source_at_confirmation"] == "radar_only"
    assert o.metrics["perception"]["fusion"]["radar_only"] > 0
    assert pole.min_distance_m is not None
    assert pole.min_distance_m >= SAFETY_RADIUS_M
    # The detour was planned against the radar-only width (the camera was still out).
    first = o.metrics["detours"][0]
    assert max(w for _n, _e, w in first["obstacles"]) == pytest.approx(
        VEHICLE.tracker.radar_only_width_m)


def test_radar_unplugged_the_vehicle_holds_and_resumes(faulted: Assessment) -> None:
    """Radar unplugged mid-row 1: avoidd sees it lost, the run enters ``blind`` (PX4 Hold: the
    simulator's truth has the vehicle stop) and resumes once the radar has been back for
    ``sensing.resume_after_s``; the row is finished."""
    o = faulted.outcome
    assert [e["event"] for e in o.log_events("sensing.radar_lost")] == ["sensing.radar_lost"]
    assert o.log_events("sensing.radar_back")
    states = [e["state"] for e in o.log_events("run.state")]
    assert "blind" in states
    assert states[states.index("blind") + 1] == "mission"
    (hold,) = o.metrics["blind_holds"]
    assert hold["outcome"] == "resumed"
    assert hold["blind_s"] >= VEHICLE.sensing.resume_after_s
    # Truth: Hold (AUTO_LOITER) commanded after the unplug, the vehicle at a stop during the
    # outage, the mission resumed after the plug.
    unplug = next(e["t"] for e in o.sim_events if e["kind"] == "radar_unplugged")
    plug = next(e["t"] for e in o.sim_events if e["kind"] == "radar_plugged")
    modes = [(e["t"], e["mode"]) for e in o.sim_events if e["kind"] == "mode"]
    held = [t for t, mode in modes if mode == "AUTO_LOITER" and unplug <= t <= plug]
    assert held, modes
    resumed = [t for t, mode in modes if mode == "AUTO_MISSION" and t > plug]
    assert resumed, modes
    hold_t = held[0]
    stopped = [(t, n, e) for t, n, e, _d in o.track if hold_t + 3.0 <= t <= plug]
    assert stopped
    spread = max(math.dist(stopped[0][1:], p[1:]) for p in stopped)
    assert spread < 0.6  # hovering where it stopped, not flying on blind
    assert o.metrics["rows_completed"] == [0, 1]
