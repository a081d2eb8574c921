"""Safety behaviour pinned with the real parts: avoidd's offboard watchdog and SIGINT shutdown.

Real ``mavsdk`` 4 against :mod:`sitl.vehicle` at 10× on loopback (as ``test_flight_vehicle`` and
``test_spray_run``), ground truth from the simulator's event log. The assertions are about what
avoidd does — when its watchdog stops offboard, how it leaves on SIGINT — with margins for what
lies between avoidd and the simulator, so that a refitted simulator with other dynamics or
stream rates does not move them.
"""

from __future__ import annotations

import asyncio
import json
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from structlog.testing import capture_logs

from avoidd.config import FieldConfig, GeoPoint, load_vehicle
from avoidd.flight import FlightMode, PositionNed, Vehicle, VehicleState
from avoidd.flight.spray_run import load_progress, plan_spray_route
from avoidd.planning.geo import LocalFrame
from sitl.vehicle.harness import SimVehicle
from tests.conftest import field_toml, world_sim

ROOT = Path(__file__).resolve().parent.parent
SPEED = 10.0
HOME = (32.199194, 119.502194, 20.0)
VEHICLE = load_vehicle(ROOT / "configs" / "vehicle.toml")

#: The daemon's own watchdog limit (``avoidance.setpoint_timeout_s``, 0.5 s wall-clock).
LIMIT_S = VEHICLE.avoidance.setpoint_timeout_s
#: How late the watchdog may notice staleness. It sleeps exactly until the deadline
#: (``asyncio.sleep(limit − stale)``: no polling period to add), so lateness is event-loop
#: latency: ~1 ms idle, but on a loaded 2-core machine (the simulator process, MAVSDK's threads,
#: other test runs) a wake-up can slip by tens of ms; 0.15 s is several times the worst seen
#: (10–15 ms, including the test's own 5 ms polling of ``expired``).
WAKE_MARGIN_S = 0.15
#: One MAVSDK command round trip (executor thread → libmavsdk → UDP loopback → the simulator's
#: next 20 ms step, 2 ms wall at 10× → COMMAND_ACK back): ~10 ms measured here; 0.15 s allows for
#: the same load. (MAVSDK retries a lost command after 0.5 s; loopback loses none.)
COMMAND_RTT_S = 0.15
#: avoidd learns the mode from HEARTBEAT, 1 Hz simulated (PX4's rate): 1/SPEED s wall.
HEARTBEAT_S = 1.0 / SPEED


#: PX4's own setpoint-loss timeout, simulated seconds. Its default of 1 s is 0.1 s of wall time
#: at 10×: a busy machine can stall MAVSDK's 20 Hz re-send thread that long and trip PX4's
#: failsafe, which is not what these tests are about. 5 s (0.5 s wall) keeps it a backstop.
LOSS_T_S = 5.0


@pytest.fixture
def sim() -> Iterator[SimVehicle]:
    with SimVehicle(speed_factor=SPEED, seed=31, home=HOME,
                    params={"COM_OF_LOSS_T": LOSS_T_S}) as vehicle:
        yield vehicle


async def _airborne(v: Vehicle) -> None:
    await v.arm()
    await v.takeoff(3.0, timeout=20.0)


@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(90)
async def test_watchdog_stops_offboard_within_its_limit(sim: SimVehicle) -> None:
    """From the last fresh setpoint to offboard stopped: the limit plus a stated margin, in wall
    time (avoidd, monotonic) and in simulated time (the simulator's mode events).

    Session 1 refreshes its setpoint at 10 Hz for three limits (the watchdog must stay quiet),
    then stops: the watchdog must fire within ``[limit, limit + WAKE_MARGIN_S]`` of the last
    ``set()`` and avoidd must see Hold within one more command round trip and heartbeat.
    Session 2 never refreshes: its last fresh setpoint is the one it entered offboard with, so
    the simulator's OFFBOARD → AUTO_LOITER events bracket the watchdog in simulated time.
    Session 3 sends one setpoint just after entry, so that the watchdog's first wake-up finds
    it almost a limit old (the phase where a wrong sleep shows most). The
    simulator may fall behind its speed factor under load but never runs ahead of it, so the
    simulated span is at most ``SPEED ×`` the wall-clock budget.
    """
    limit = LIMIT_S
    async with Vehicle.connect(sim.url, timeout=20.0) as v:
        await _airborne(v)
        assert v.state.position_ned is not None
        here = v.state.position_ned

        # -- session 1: fresh setpoints, then none ------------------------------------------
        async with v.offboard(here, watchdog_s=limit) as ob:
            await v.wait_for(lambda s: s.flight_mode is FlightMode.OFFBOARD, timeout=5.0,
                             what="offboard")
            t_last = time.monotonic()
            for k in range(round(3 * limit / 0.1)):
                await ob.set(PositionNed(here.north_m + 0.02 * (k % 2), here.east_m,
                                         here.down_m))
                t_last = time.monotonic()
                assert not ob.expired, "watchdog fired although setpoints were fresh"
                await asyncio.sleep(0.1)
            await ob.set(here)
            t_last = time.monotonic()
            seen: dict[str, float] = {}

            async def watch_flag() -> None:  # 5 ms polling: independent of telemetry rates
                while not ob.expired:  # noqa: ASYNC110  (a flag of avoidd's: no event to await)
                    await asyncio.sleep(0.005)
                seen["fired"] = time.monotonic()

            def held(s: VehicleState) -> bool:
                if s.flight_mode is FlightMode.HOLD:
                    seen.setdefault("hold", time.monotonic())
                return "hold" in seen

            with capture_logs() as logs:
                poller = asyncio.create_task(watch_flag())
                await v.wait_for(held, timeout=20 * limit, what="watchdog hold")
                await asyncio.wait_for(poller, 20 * limit)
        fired_s, hold_s = seen["fired"] - t_last, seen["hold"] - t_last
        assert limit <= fired_s <= limit + WAKE_MARGIN_S, f"fired {fired_s:.3f} s after"
        assert hold_s <= limit + WAKE_MARGIN_S + COMMAND_RTT_S + HEARTBEAT_S, \
            f"Hold seen {hold_s:.3f} s after the last fresh setpoint"
        (event,) = [e for e in logs if e["event"] == "flight.offboard_watchdog"]
        assert limit <= event["stale_s"] <= limit + WAKE_MARGIN_S

        # -- session 2: the entry setpoint is the last fresh one -----------------------------
        async with v.offboard(here, watchdog_s=limit) as ob2:
            t_entered = time.monotonic()
            await v.wait_for(lambda s: ob2.expired and s.flight_mode is FlightMode.HOLD,
                             timeout=20 * limit, what="watchdog hold")
            wall_s = time.monotonic() - t_entered
        assert wall_s <= limit + WAKE_MARGIN_S + COMMAND_RTT_S + HEARTBEAT_S + 0.05

        # -- session 3: one fresh setpoint just after entry --------------------------------
        # The watchdog then wakes at its first deadline with the setpoint almost a limit old
        # and must sleep only the remainder: the worst phase for a mis-computed sleep.
        async with v.offboard(here, watchdog_s=limit) as ob3:
            await asyncio.sleep(0.1 * limit)
            await ob3.set(here)
            t_fresh = time.monotonic()
            while not ob3.expired:  # noqa: ASYNC110  (a flag of avoidd's: no event to await)
                await asyncio.sleep(0.005)
            fired3_s = time.monotonic() - t_fresh
            await v.wait_for(lambda s: s.flight_mode is FlightMode.HOLD, timeout=20 * limit,
                             what="watchdog hold")
        assert limit <= fired3_s <= limit + WAKE_MARGIN_S, f"fired {fired3_s:.3f} s after"
        await v.land(timeout=30.0)

    await sim.events_async("landed")
    modes = [(e["t"], e["mode"], e["cause"]) for e in sim.events("mode")]
    on = [t for t, mode, cause in modes if mode == "OFFBOARD" and cause == "command"]
    assert len(on) == 3, modes
    # The Hold after each session was avoidd's command, not PX4's offboard-loss failsafe.
    offs = [next((t, cause) for t, mode, cause in modes if t > t_on and mode != "OFFBOARD")
            for t_on in on]
    assert [cause for _, cause in offs] == ["command"] * 3, modes
    assert not [e for e in sim.events("failsafe") if e["reason"] == "offboard_loss"], modes
    # Simulated: entry (offboard accepted, before its ACK reached avoidd) to Hold commanded.
    sim_span = offs[1][0] - on[1]
    budget = SPEED * (limit + WAKE_MARGIN_S + 2 * COMMAND_RTT_S)
    assert sim_span <= budget, f"{sim_span:.2f} s simulated > {budget:.2f} s"
    # And session 1 lasted its fresh period plus the watchdog: not cut short while fresh.
    assert offs[0][0] - on[0] >= SPEED * limit


def small_field(frame: LocalFrame, length_m: float = 36.0) -> FieldConfig:
    """12 m × ``length_m`` east–west, take-off 2 m inside the east edge: two rows westwards
    (``test_spray_run``'s strip)."""
    corners = [(-6.0, -length_m + 2.0), (-6.0, 2.0), (6.0, 2.0), (6.0, -length_m + 2.0)]
    boundary = [frame.to_geodetic(n, e)[:2] for n, e in corners]
    return FieldConfig(kind="field", name="sigint strip", boundary=tuple(boundary),
                       exclusion_zones=(), spray_altitude_m=2.0, speed_mps=2.0,
                       swath_width_m=4.0, row_heading_deg=270.0, headland_margin_m=2.0,
                       takeoff=GeoPoint(lat=HOME[0], lon=HOME[1]))




@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(60)
async def test_cli_sigint_holds_and_exits_as_for_sigterm(tmp_path: Path) -> None:
    """``avoidd run`` as a process (the world's radar and camera, nothing in the way): SIGINT
    (Ctrl-C) mid-row → Hold in the air, the shutdown logged, progress kept, exit 1 — as SIGTERM
    does (``test_spray_run``)."""
    with world_sim(tmp_path, speed_factor=SPEED, seed=31, home=HOME,
                   params={"COM_OF_LOSS_T": LOSS_T_S}) as (sim, vehicle_file):
        await _sigint(sim, vehicle_file, tmp_path)


async def _sigint(sim: SimVehicle, vehicle_file: Path, tmp_path: Path) -> None:
    field = small_field(LocalFrame(HOME[0], HOME[1]))
    route = plan_spray_route(field, VEHICLE)
    field_file, progress = tmp_path / "field.toml", tmp_path / "progress.json"
    field_file.write_text(field_toml(field), encoding="utf-8")
    cmd = [sys.executable, "-m", "avoidd", "--log-level", "info", "run",
           "--vehicle", str(vehicle_file), "--field", str(field_file), "--connect", sim.url,
           "--time-scale", str(SPEED), "--progress", str(progress)]
    proc = await asyncio.create_subprocess_exec(*cmd, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE)
    try:
        first_row = route.items_on_row(0)
        deadline = asyncio.get_running_loop().time() + 30.0
        while True:  # spraying row 0: past its first item, before its end
            saved = load_progress(progress) if progress.exists() else None
            if saved is not None and saved.next_item > first_row.start + 1:
                break
            assert proc.returncode is None, "avoidd run exited early"
            assert asyncio.get_running_loop().time() < deadline, "row 0 not reached"
            await asyncio.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        _out, err = await asyncio.wait_for(proc.communicate(), 20.0)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert proc.returncode == 1, err[-2000:]
    assert b"stopped by signal" in err
    assert b"Traceback" not in err  # cancelled cleanly, not a KeyboardInterrupt
    shutdown = [json.loads(line) for line in err.splitlines()
                if line.startswith(b"{") and b'"run.shutdown"' in line]
    assert shutdown[0]["action"] == "hold"
    state = await sim.wait_for_async(lambda s: s["nav_state"] == "AUTO_LOITER", 2.0, "hold")
    assert state["landed_state"] == "IN_AIR"
    assert state["actuators"][0] != 1.0  # the pump is not left on
    saved = load_progress(progress)
    assert saved is not None
    assert saved.next_item > first_row.start


@pytest.mark.parametrize("side", [1.0, -1.0])  # the zone north, then south of the row
def test_detour_keeps_out_of_exclusion_zones(side: float) -> None:
    """A no-fly zone beside the obstacle (a house, a pond: the field config's exclusion zones)
    is blocked like an obstacle: the detour goes round the other side and no point of it comes
    nearer the zone than the inflation (the safety radius) — pure planning, no flight."""
    from avoidd.planning import Circle, Row
    from avoidd.planning import inflation_m as inflation
    from avoidd.planning.detour import plan_detour
    from avoidd.planning.raster import Polygon, distance_to

    inflate = inflation(1.2, 1.0)  # the paper's 1.2 m wheelbase, 1 m margin: 1.6 m
    row = Row(index=0, line=0, start_ned=(0.0, 0.0), end_ned=(0.0, 100.0))
    field = [(-12.0, -5.0), (-12.0, 105.0), (12.0, 105.0), (12.0, -5.0)]
    zone = [(side * 1.0, 22.0), (side * 1.0, 30.0), (side * 8.0, 30.0), (side * 8.0, 22.0)]
    d = plan_detour((0.0, 18.0), row, [Circle(0.0, 25.0, 0.3)], resolution_m=0.25,
                    extent_m=(30.0, 20.0), inflation_m=inflate, field_ne=field,
                    zones_ne=[zone])
    points = np.concatenate([np.linspace(a, b, 50) for a, b in
                             zip(d.waypoints_ne[:-1], d.waypoints_ne[1:], strict=True)])
    nearest = float(np.min(distance_to(Polygon(tuple(zone)), points[:, 0], points[:, 1])))
    assert nearest >= inflate, f"{nearest:.2f} m from the zone"
    # Round the far side: the detour's widest point is on the side away from the zone.
    assert max(-side * n for n, _ in d.waypoints_ne) > 1.0
    assert d.min_clearance_m > inflate
