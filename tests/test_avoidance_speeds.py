"""Avoidance at the paper's flight speeds, against the fitted simulator and a real PX4 SITL.

Scenario C of §2.6 (a 0.3 m pole and a 1.5 m tree 9 m apart on a row) on a 60 m strip laid at
the vehicle's home, flown at FPC 1 and 3 (1, 3 m/s; FPC 2 is the closed-loop test's) by
:func:`avoidd.bench.flight.fly_strip` through the real MAVSDK. Against the simulator (default
suite) the simulator's truth must keep the safety radius; the ``px4``-marked copies run FPC 1–3
against a real PX4 SITL
(``AVOIDD_PX4_URL``, speed factor ``AVOIDD_PX4_SPEED``, default 1) where the distance is
avoidd's own from PX4's telemetry. Also: a pole seen late, so that PX4 stops 1.5 m from its
surface — inside the planning inflation — and the run still completes by the way out.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from avoidd.bench.flight import SCENARIO_C, StripResult, fly_strip, place, strip_field
from avoidd.config import VehicleConfig, load_vehicle
from avoidd.flight.avoidance import planning_inflation_m
from avoidd.flight.spray_run import plan_spray_route
from avoidd.planning.raster import inflation_m
from sitl.vehicle.harness import SimVehicle

ROOT = Path(__file__).resolve().parent.parent
HOME = (32.199194, 119.502194, 20.0)
SPEED_FACTOR = 10.0


def vehicle() -> VehicleConfig:
    return load_vehicle(ROOT / "configs" / "vehicle.toml")


def safety_radius(cfg: VehicleConfig) -> float:
    return inflation_m(cfg.airframe.wheelbase_m, cfg.avoidance.safety_margin_m)


def sim_for(speed_mps: float, seed: int = 3) -> SimVehicle:
    """The simulator with the scenario's obstacles where the strip at HOME puts them."""
    route = plan_spray_route(strip_field(HOME[0], HOME[1], speed_mps=speed_mps), vehicle())
    args = [f"--obstacle={o.north},{o.east},{o.width_m / 2}"
            for o in place(route, SCENARIO_C)]
    return SimVehicle(speed_factor=SPEED_FACTOR, seed=seed, home=HOME, extra_args=args)


def check_completed(res: StripResult) -> None:
    """Done; the detour on row 0 flown; any other is row 1's, which passes 4 m from the
    obstacles: inside the 2.5 m safety radius (+ allowance) plus their half width."""
    assert res.state == "done", res.reason
    assert res.detours, res.detours
    assert [d["row"] for d in res.detours] in ([0], [0, 1]), res.detours
    assert all(d["outcome"] == "flown" for d in res.detours), res.detours


@pytest.fixture
def px4_url() -> tuple[str, float]:
    url = os.environ.get("AVOIDD_PX4_URL")
    if not url:
        pytest.skip("AVOIDD_PX4_URL not set (start PX4 SITL and point it at its MAVLink port)")
    return url, float(os.environ.get("AVOIDD_PX4_SPEED", "1"))


@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(120)
@pytest.mark.parametrize("speed", [1.0, 3.0])
async def test_scenario_c_from_motion(speed: float) -> None:
    """FPC 1 and 3: the detour starts from motion, both obstacles keep the safety radius by
    the simulator's truth, the run completes. (FPC 2 is the closed-loop test's flight,
    tests/test_closed_loop.py, with the obstacles found by the sensors; and the px4 copies
    below fly all three.)"""
    cfg = vehicle()
    with sim_for(speed) as sim:
        res = await fly_strip(sim.url, cfg, speed_mps=speed, time_scale=SPEED_FACTOR,
                              connect_timeout_s=20.0)
        truth = sim.state()
    check_completed(res)
    assert res.start == "motion"
    trigger = res.detours[0]["trigger"]
    assert trigger["surface_ahead_m"] > trigger["warning_m"]  # acted before the braking point
    for ob in truth["obstacles"]:
        assert ob["min_distance_m"] >= safety_radius(cfg), truth["obstacles"]


@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(120)
async def test_scenario_c_brake_first() -> None:
    """The paper's way at 2 m/s (``avoid_from_motion=False``): brake at the braking point,
    which covers PX4's measured stop, then plan; the safety radius holds."""
    cfg = vehicle()
    with sim_for(2.0) as sim:
        res = await fly_strip(sim.url, cfg, speed_mps=2.0, time_scale=SPEED_FACTOR,
                              from_motion=False, connect_timeout_s=20.0)
        truth = sim.state()
    check_completed(res)
    assert res.start == "stop"
    assert res.stopped_clearance_m is not None
    assert res.stopped_clearance_m >= planning_inflation_m(cfg)  # stopped short of the grid
    for ob in truth["obstacles"]:
        assert ob["min_distance_m"] >= safety_radius(cfg), truth["obstacles"]


@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(120)
async def test_stopped_inside_the_inflation_finds_the_way_out() -> None:
    """The pole is reported only when the vehicle's stop would end about 1.5 m from its
    surface (inside the planning inflation and the safety radius): no hold — the way out, then
    the detour; the run completes and the rotors never reach the pole."""
    cfg = vehicle()
    with sim_for(2.0) as sim:
        res = await fly_strip(sim.url, cfg, speed_mps=2.0, time_scale=SPEED_FACTOR,
                              late_clearance_m=1.5, connect_timeout_s=20.0)
        truth = sim.state()
    check_completed(res)
    assert res.start == "stop"
    assert res.stopped_clearance_m is not None
    assert cfg.airframe.wheelbase_m / 2 < res.stopped_clearance_m < planning_inflation_m(cfg)
    assert truth["obstacles"][0]["min_distance_m"] >= cfg.airframe.wheelbase_m / 2 + 0.3


@pytest.mark.px4
@pytest.mark.asyncio
@pytest.mark.timeout(900)
@pytest.mark.parametrize("speed", [1.0, 2.0, 3.0])
async def test_scenario_c_against_real_px4(px4_url: tuple[str, float], speed: float) -> None:
    """The same scenario against a real PX4 SITL: completes, keeps the safety radius (avoidd's
    own distance from PX4's telemetry; there is no truth)."""
    url, factor = px4_url
    cfg = vehicle()
    res = await fly_strip(url, cfg, speed_mps=speed, time_scale=factor)
    print(res.as_dict())  # the figures for the note (pytest -s)
    check_completed(res)
    for d in res.min_distance_m:
        assert d >= safety_radius(cfg), res.min_distance_m


@pytest.mark.px4
@pytest.mark.asyncio
@pytest.mark.timeout(900)
async def test_way_out_against_real_px4(px4_url: tuple[str, float]) -> None:
    """Stopped inside the planning inflation on a real PX4: the run still completes."""
    url, factor = px4_url
    cfg = vehicle()
    res = await fly_strip(url, cfg, speed_mps=2.0, time_scale=factor, late_clearance_m=1.5)
    print(res.as_dict())
    check_completed(res)
    assert res.start == "stop"
    assert min(res.min_distance_m) > cfg.airframe.wheelbase_m / 2
