"""avoidd.flight.spray_run: the spray run over real MAVSDK against the simulated vehicle.

Pure parts first (fingerprint, progress file, mission layout), then flights: a small field
(36 m × 12 m, two 32 m rows at 2 m/s) flown at 10× in the simulator. Ground truth (items
reached, actuators, modes) comes from the simulator's status file, not from avoidd.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from structlog.testing import capture_logs

from avoidd.config import FieldConfig, GeoPoint, VehicleConfig, load_vehicle
from avoidd.flight import Vehicle, build_mission
from avoidd.flight.avoidance import REJOIN_ANGLE_DEG, Frames, planning_inflation_m
from avoidd.flight.metrics import write_json_atomic
from avoidd.flight.spray_run import (
    PREPARE_ACROSS_JITTER_M,
    PREPARED_WAIT_S,
    PUMP_OFF,
    PUMP_ON,
    ProgressMismatchError,
    RunError,
    RunState,
    SprayRun,
    _Prepared,
    _RowAhead,
    load_progress,
    mission_waypoints,
    plan_spray_route,
    route_fingerprint,
    rows_completed,
)
from avoidd.flight.state import VelocityNed
from avoidd.planning.coverage import Route
from avoidd.planning.detour import plan_detour
from avoidd.planning.geo import LocalFrame
from avoidd.planning.raster import Circle
from sitl.vehicle.harness import SimVehicle
from tests.conftest import field_toml, world_sim

ROOT = Path(__file__).resolve().parent.parent
SPEED = 10.0
HOME = (32.199194, 119.502194, 20.0)
FRAME = LocalFrame(HOME[0], HOME[1])


def small_field(name: str = "test strip", length_m: float = 36.0) -> FieldConfig:
    """12 m × ``length_m`` east–west, take-off 2 m inside the east edge: two rows westwards."""
    corners = [(-6.0, -length_m + 2.0), (-6.0, 2.0), (6.0, 2.0), (6.0, -length_m + 2.0)]
    boundary = [FRAME.to_geodetic(n, e)[:2] for n, e in corners]
    return FieldConfig(kind="field", name=name, boundary=tuple(boundary), exclusion_zones=(),
                       spray_altitude_m=2.0, speed_mps=2.0, swath_width_m=4.0,
                       row_heading_deg=270.0, headland_margin_m=2.0,
                       takeoff=GeoPoint(lat=HOME[0], lon=HOME[1]))


def vehicle_cfg() -> VehicleConfig:
    return load_vehicle(ROOT / "configs" / "vehicle.toml")


def route_of(field: FieldConfig, cfg: VehicleConfig) -> Route:
    return plan_spray_route(field, cfg)


def row_point(route: Route, row: int, along_m: float) -> tuple[float, float]:
    r = route.rows[row]
    dn, de = r.direction
    return (r.start_ned[0] + along_m * dn, r.start_ned[1] + along_m * de)


# ---------------------------------------------------------------------------------------------
# Pure
# ---------------------------------------------------------------------------------------------


class TestProgressAndMission:
    def test_fingerprint_changes_with_the_route(self) -> None:
        """Same field → same fingerprint; another length → another one."""
        cfg = vehicle_cfg()
        a = route_fingerprint(route_of(small_field(), cfg))
        assert a == route_fingerprint(route_of(small_field(), cfg))
        assert a != route_fingerprint(route_of(small_field(length_m=40.0), cfg))

    def test_every_waypoint_sets_the_pump(self) -> None:
        """On for the legs along rows, off for the others, on every waypoint (resumable)."""
        route = route_of(small_field(), vehicle_cfg())
        wps = mission_waypoints(route)
        assert [w.actuator for w in wps] == [PUMP_ON if i.spray_on else PUMP_OFF
                                             for i in route.items]
        assert PUMP_ON in [w.actuator for w in wps]

    def test_rows_completed_counts_row_ends(self) -> None:
        """A row counts as completed once the item after its end is current."""
        route = route_of(small_field(), vehicle_cfg())
        end0 = route.items_on_row(0).stop - 1
        assert rows_completed(route, end0) == []
        assert rows_completed(route, end0 + 1) == [0]
        assert rows_completed(route, len(route.items)) == [0, 1]

    def test_atomic_write_and_load(self, tmp_path: Path) -> None:
        """The written file loads back; no temp file is left; garbage is refused clearly."""
        path = tmp_path / "p.json"
        write_json_atomic(path, {"field_name": "f", "fingerprint": "x", "next_item": 3,
                                 "items_total": 9, "rows_completed": [0], "version": 1})
        progress = load_progress(path)
        assert progress is not None
        assert (progress.next_item, progress.rows_completed) == (3, (0,))
        assert [p.name for p in tmp_path.iterdir()] == ["p.json"]
        path.write_text("{not json", encoding="utf-8")
        with pytest.raises(RunError, match="unreadable progress file"):
            load_progress(path)
        assert load_progress(tmp_path / "absent.json") is None

    def test_cli_exit_codes(self) -> None:
        """``avoidd run``: 0 done; 3 held or link lost; 1 stopped. (The unit runs ``avoidd
        serve`` now, whose only start failure is exit 2: tests/test_systemd_unit.py.)"""
        from avoidd.cli.run import EXIT_OPERATOR, exit_code
        from avoidd.flight.spray_run import RunResult
        codes = {state: exit_code(RunResult(state, "", [])) for state in
                 (RunState.DONE, RunState.HELD, RunState.LINK_LOST, RunState.STOPPED)}
        assert codes == {RunState.DONE: 0, RunState.HELD: EXIT_OPERATOR,
                         RunState.LINK_LOST: EXIT_OPERATOR, RunState.STOPPED: 1}

    def test_warning_distance_grows_with_speed(self) -> None:
        """v·t + d_stop(v) + r, floored at the configured minimum; t scaled by the sim factor.
        d_stop is the vehicle file's measured table, not v²/2a."""
        cfg = vehicle_cfg()
        route = route_of(small_field(), cfg)
        run = SprayRun(None, route, cfg)  # type: ignore[arg-type]  # no flight: pure maths
        # safety radius (half the wheelbase + the margin) + tracking allowance + two grid cells
        r = 0.6 + cfg.avoidance.safety_margin_m + 0.5 + 0.5
        stop = cfg.braking.stop_distance_at
        assert run.warning_distance(0.0) == pytest.approx(max(2.0, r))
        assert run.warning_distance(3.0) == pytest.approx(3 * 0.2 + stop(3.0) + r)
        fast = SprayRun(None, route, cfg, time_scale=10.0)  # type: ignore[arg-type]
        assert fast.warning_distance(2.0) == pytest.approx(2 * 2.0 + stop(2.0) + r)
        # The real PX4 case of the issue: 1.97 m/s, PX4 stopped 2.1 m after the command.
        assert run.warning_distance(1.97) - 1.97 * 0.2 - r >= 2.1

    def test_planning_horizon(self) -> None:
        """The detour is planned from motion ``planning_horizon_s`` of flight before the
        braking point, capped so the inflated obstacle fits in the grid ahead."""
        cfg = vehicle_cfg()
        run = SprayRun(None, route_of(small_field(), cfg), cfg)  # type: ignore[arg-type]
        assert run.planning_horizon(2.0) == pytest.approx(run.warning_distance(2.0) + 6.0)
        cap = cfg.avoidance.grid_extent_m[0] - 2 * (0.6 + cfg.avoidance.safety_margin_m + 0.5) - 0.5
        assert run.planning_horizon(6.0) == pytest.approx(cap)
        assert run.planning_horizon(0.0) == run.warning_distance(0.0)


    @pytest.mark.asyncio
    async def test_preparation_is_made_again_only_when_something_changed(self) -> None:
        """One preparation per start and obstacle set: centimetres of jitter in the surface
        estimate (tick to tick) plan nothing again — a plan that found no path would find
        none again — but a start moved on by more than a grid cell (PREPARE_JITTER_M), or a
        changed obstacle list, or a trigger point drifted across the row by more than
        PREPARE_ACROSS_JITTER_M since (the trigger would find that start too far across), do:
        the trigger point is the vehicle ``latency_s`` on at its velocity, as the trigger
        judges it (a vehicle on the row line moving across it counts as where it goes)."""
        cfg = vehicle_cfg()
        route = route_of(small_field(), cfg)
        run = SprayRun(None, route, cfg)  # type: ignore[arg-type]  # no flight: the policy
        run._frames = Frames(route.frame, route.frame)
        run._obstacles = [Circle(*row_point(route, 0, 30.0), 0.3)]
        starts: list[tuple[float, float]] = []

        class Planner:
            async def prepare(self, start: tuple[float, float], _row: int,
                              _obstacles: object) -> None:
                starts.append(start)  # "no path": nothing becomes ready

        run._executor = Planner  # type: ignore[assignment,method-assign]
        speed = 2.0
        warning, horizon = run.warning_distance(speed), run.planning_horizon(speed)

        row = route.rows[0]
        dn, de = row.direction

        async def tick(surface_beyond_horizon_m: float, across_m: float = 0.0,
                       across_mps: float = 0.0) -> None:
            r = _RowAhead(0, 10.0, across_m, speed, warning, horizon,
                          [(0, horizon + surface_beyond_horizon_m)])
            run._row_ahead = lambda _s: r  # type: ignore[method-assign]
            # along the row at ``speed``, across it (to the right) at ``across_mps``
            v = VelocityNed(speed * dn - across_mps * de, speed * de + across_mps * dn, 0.0)
            run._prepare(SimpleNamespace(velocity_ned=v))  # type: ignore[arg-type]
            for _ in range(3):  # the preparation task runs to its end
                await asyncio.sleep(0)

        await tick(1.0)
        assert len(starts) == 1
        for jitter in (0.01, -0.02, 0.03, 0.2, 0.0):
            await tick(1.0 + jitter)
        assert len(starts) == 1
        await tick(1.5)  # the surface estimate 0.5 m further: the start is 0.5 m on
        assert len(starts) == 2
        assert math.dist(starts[1], starts[0]) == pytest.approx(0.5)
        run._obstacles = [*run._obstacles, Circle(*row_point(route, 0, 34.0), 0.3)]
        await tick(1.5)
        assert len(starts) == 3
        await tick(1.5, across_m=PREPARE_ACROSS_JITTER_M - 0.01)  # within the jitter
        assert len(starts) == 3
        await tick(1.5, across_m=PREPARE_ACROSS_JITTER_M + 0.01)
        assert len(starts) == 4
        assert row.along_across(*starts[3])[1] == pytest.approx(
            row.along_across(*starts[2])[1] + PREPARE_ACROSS_JITTER_M + 0.01)
        await tick(1.5, across_m=0.05)  # back near the line: 0.21 m from the last start
        assert len(starts) == 4
        # On the line, but moving back across it: where it will be latency_s on is what counts.
        lead_s = cfg.avoidance.latency_s
        await tick(1.5, across_m=0.0, across_mps=0.1 / lead_s)  # 0.1 m on: the same start
        assert len(starts) == 4
        await tick(1.5, across_m=0.0, across_mps=-0.02 / lead_s)  # 0.28 m from the last start
        assert len(starts) == 5
        assert row.along_across(*starts[4])[1] == pytest.approx(-0.02)


    @pytest.mark.asyncio
    async def test_a_trigger_by_motion_alone_names_its_position(self) -> None:
        """trigger_pose_time: the receipt of the position that brought an obstacle inside the
        horizon when the estimates are those of an evaluation that found nothing inside; None
        when a report or an update came in between (a detection may have put it inside)."""
        cfg = vehicle_cfg()
        route = route_of(small_field(), cfg)
        run = SprayRun(None, route, cfg)  # type: ignore[arg-type]  # no flight: the policy
        await run.report_obstacle(*row_point(route, 0, 30.0), 0.3)
        speed = 2.0
        warning, horizon = run.warning_distance(speed), run.planning_horizon(speed)

        def evaluate(surface_ahead_m: float, t: float, on: SprayRun = run) -> bool:
            r = _RowAhead(0, 10.0, 0.0, speed, warning, horizon, [(0, surface_ahead_m)])
            on._row_ahead = lambda _s: r  # type: ignore[method-assign]
            state: Any = SimpleNamespace(position_t_s=t)
            return on._obstacle_ahead(state) is not None

        assert not evaluate(horizon + 0.1, 1.0)
        assert evaluate(horizon - 0.1, 2.0)
        assert run.trigger_pose_time == 2.0  # nothing changed but the position
        assert not evaluate(horizon + 0.1, 3.0)
        await run.update_obstacle(0, *row_point(route, 0, 29.0), 0.3)
        assert evaluate(horizon - 0.1, 4.0)
        assert run.trigger_pose_time is None  # an estimate moved since: a detection's doing
        fresh = SprayRun(None, route, cfg)  # type: ignore[arg-type]
        await fresh.report_obstacle(*row_point(route, 0, 30.0), 0.3)
        assert evaluate(horizon - 0.1, 5.0, fresh)  # no evaluation before it: not by motion
        assert fresh.trigger_pose_time is None


    @pytest.mark.asyncio
    async def test_a_preparation_running_at_the_trigger_is_awaited(self) -> None:
        """Its plan is already in the planning process (a cancel would not stop it), so the
        trigger waits for it up to PREPARED_WAIT_S; one for another row, or still running
        after that, or any when the vehicle must brake first, is cancelled and no prepared
        detour is taken."""
        cfg = vehicle_cfg()
        route = route_of(small_field(), cfg)
        run = SprayRun(None, route, cfg)  # type: ignore[arg-type]  # no flight: the policy
        ready = object()

        async def plan(after_s: float) -> Any:
            await asyncio.sleep(after_s)
            return ready

        def running(row: int, after_s: float) -> asyncio.Task[Any]:
            task = asyncio.create_task(plan(after_s))
            run._prepared = _Prepared(row, 10.0, 0.0, (), task)
            return task

        running(0, PREPARED_WAIT_S / 5)
        assert await run._take_prepared(0, wait=True) is ready
        late = running(0, 10 * PREPARED_WAIT_S)
        assert await run._take_prepared(0, wait=True) is None
        assert late.cancelled()
        other = running(1, 0.0)
        assert await run._take_prepared(0, wait=True) is None
        assert other.cancelled()
        braking = running(0, PREPARED_WAIT_S / 5)  # inside the braking point: no wait
        assert await run._take_prepared(0, wait=False) is None
        assert braking.cancelled()
        assert run._prepared is None


# ---------------------------------------------------------------------------------------------
# Flights
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def sim() -> Iterator[SimVehicle]:
    with SimVehicle(speed_factor=SPEED, seed=7, home=HOME) as vehicle:
        yield vehicle


def _reached_waypoints(sim: SimVehicle, waypoint_seq: tuple[int, ...], after_upload: int = 1
                       ) -> list[int]:
    """Waypoint indices reached (simulator truth) after the ``after_upload``-th upload."""
    events = sim.events()
    uploads = [e["t"] for e in events if e["kind"] == "mission_uploaded"]
    t0 = uploads[after_upload - 1]
    index = {seq: k for k, seq in enumerate(waypoint_seq)}
    return [index[e["seq"]] for e in events
            if e["kind"] == "item_reached" and e["t"] >= t0 and e["seq"] in index]


@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(60)
class TestSprayRun:
    async def test_small_field_flown_to_completion(self, sim: SimVehicle,
                                                   tmp_path: Path) -> None:
        """Every item reached in order, the pump on along rows only, landed and disarmed."""
        cfg, field = vehicle_cfg(), small_field()
        route = route_of(field, cfg)
        progress, metrics = tmp_path / "progress.json", tmp_path / "metrics.json"
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            run = SprayRun(v, route, cfg, field_cfg=field, progress_path=progress,
                           metrics_path=metrics, time_scale=SPEED)
            with capture_logs() as logs:
                result = await run.run()
        assert result.state is RunState.DONE
        assert result.rows_completed == [0, 1]
        states = [e["state"] for e in logs if e["event"] == "run.state"]
        assert states == ["preflight", "arming", "takeoff", "mission", "landing", "done"]
        state = await sim.wait_for_async(lambda s: not s["armed"], 5.0, "disarmed")
        assert state["landed"]
        plan_seq = tuple(run._plan.waypoint_seq) if run._plan else ()
        assert _reached_waypoints(sim, plan_seq) == list(range(len(route.items)))
        pump = [e["values"][0] for e in sim.events("actuators")]
        assert PUMP_ON in pump
        assert pump[-1] == PUMP_OFF
        saved = load_progress(progress)
        assert saved is not None
        assert saved.next_item == len(route.items)
        doc = json.loads(metrics.read_text())
        assert doc["outcome"] == "done"
        assert doc["rows_completed"] == [0, 1]
        assert doc["detours"] == []
        # PX4 SIH flying rows through mission waypoints keeps within 0.64–0.78 m of the line
        # (px4-sih rows_* traces); 1.0 m allows the seed-to-seed spread of the fitted
        # simulator. A quarter of the 4 m swath: beyond it the next pass no longer overlaps.
        assert doc["max_row_offset_m"] <= 1.0

    async def test_obstacle_on_a_row_is_avoided(self, tmp_path: Path) -> None:
        """A tree on row 0: detour flown, truth clearance ≥ the safety radius, back on the row,
        every row completed, landed."""
        cfg, field = vehicle_cfg(), small_field()
        route = route_of(field, cfg)
        north, east = row_point(route, 0, 16.0)
        width = 1.0
        # "--obstacle=…" in one argument: a negative north would read as an option.
        sim_ob = SimVehicle(speed_factor=SPEED, seed=7, home=HOME,
                            extra_args=[f"--obstacle={north},{east},{width / 2}"])
        with sim_ob:
            async with Vehicle.connect(sim_ob.url, timeout=20.0) as v:
                run = SprayRun(v, route, cfg, field_cfg=field, time_scale=SPEED,
                               metrics_path=tmp_path / "m.json")
                await run.report_obstacle(north, east, width)
                with capture_logs() as logs:
                    result = await run.run()
            truth = (await sim_ob.wait_for_async(lambda s: not s["armed"], 5.0, "disarmed"))
            assert result.state is RunState.DONE, result.reason
            assert result.rows_completed == [0, 1]
            (detour,) = result.detours
            assert detour.outcome == "flown"
            safety = run.metrics.safety_radius_m
            assert truth["obstacles"][0]["min_distance_m"] >= safety
            assert detour.rejoin_ne is not None
            assert abs(detour.rejoin_ne[0] - route.rows[0].start_ned[0]) <= 0.3
            states = [e["state"] for e in logs if e["event"] == "run.state"]
            assert states[3:7] == ["mission", "avoiding", "mission", "landing"]
            modes = [e["mode"] for e in sim_ob.events("mode")]
            assert "OFFBOARD" in modes
            # The pump goes off right after the first offboard setpoint (from motion every
            # millisecond before the turn counts; the pump's round trip comes after it), stays
            # off through the detour and is on again on the row afterwards.
            pump = [(e["t"], e["values"][0]) for e in sim_ob.events("actuators")]
            t_off = next(e["t"] for e in sim_ob.events("mode") if e["mode"] == "OFFBOARD")
            t_rejoin = next(e["t"] for e in sim_ob.events("mode")
                            if e["mode"] == "AUTO_MISSION" and e["t"] > t_off)
            t_pump_off = next(t for t, p in pump if t >= t_off - 0.1 and p == PUMP_OFF)
            # One MAVSDK round trip: tens of wall milliseconds, ×10 in simulated time.
            assert t_pump_off - t_off < 1.0
            # The rejoin turns the pump on, then the mission on (one round trip apart).
            assert all(p == PUMP_OFF for t, p in pump if t_pump_off <= t < t_rejoin - 1.0)
            assert PUMP_ON in [p for t, p in pump if t >= t_rejoin - 1.0]
            reached = _reached_waypoints(sim_ob, run._plan.waypoint_seq if run._plan else ())
            # Back on the row: its remaining items, and its end, reached after the detour.
            t_back = next(e["t"] for e in reversed(sim_ob.events("mode"))
                          if e["mode"] == "AUTO_MISSION")
            index = {seq: k for k, seq in enumerate(run._plan.waypoint_seq if run._plan else ())}
            after_detour = [index[e["seq"]] for e in sim_ob.events("item_reached")
                            if e["t"] >= t_back and e["seq"] in index]
            assert route.items_on_row(0).stop - 1 in after_detour
            row1 = list(route.items_on_row(1))
            assert all(k in reached for k in row1)
            assert reached[-1] == len(route.items) - 1
            doc = json.loads((tmp_path / "m.json").read_text())
            assert doc["detours"][0]["planned_min_clearance_m"] >= safety
            assert doc["obstacles"][0]["min_distance_m"] == pytest.approx(
                truth["obstacles"][0]["min_distance_m"], abs=0.3)

    @pytest.mark.parametrize("speed_mps", [3.0])  # 2 m/s passes too; 3 m/s has less room
    async def test_obstacle_confirmed_mid_detour_is_replanned(self, tmp_path: Path,
                                                              speed_mps: float) -> None:
        """Scenario C's failure in the closed loop: the detour round the pole is flying when
        a tree is reported 3 m past its rejoin point (the tracker confirms it only once the
        radar reaches it). The detour is replanned round both, in flight, without a stop;
        the simulator's truth keeps the safety radius from both; the run completes."""
        cfg = vehicle_cfg()
        field = small_field(length_m=70.0).model_copy(update={"speed_mps": speed_mps})
        route = route_of(field, cfg)
        pole = (*row_point(route, 0, 24.0), 0.3)
        # Where the detour round the pole alone rejoins (the same planner, the same grid):
        # the tree goes 3 m past it, known to the simulator's truth from the start and to the
        # run only once the detour is under way.
        executor_inflation = planning_inflation_m(cfg)
        alone = plan_detour(row_point(route, 0, 10.0), route.rows[0], [Circle(*pole[:2], 0.15)],
                            resolution_m=cfg.avoidance.grid_resolution_m,
                            extent_m=cfg.avoidance.grid_extent_m, inflation_m=executor_inflation,
                            rejoin_angle_deg=REJOIN_ANGLE_DEG)
        tree = (*row_point(route, 0, alone.rejoin_along_m + 3.0 + 1.25), 2.5)
        sim = SimVehicle(speed_factor=5.0, seed=5, home=HOME,
                         extra_args=[f"--obstacle={pole[0]},{pole[1]},{pole[2] / 2}",
                                     f"--obstacle={tree[0]},{tree[1]},{tree[2] / 2}"])
        with sim:
            async with Vehicle.connect(sim.url, timeout=20.0) as v:
                avoiding = asyncio.Event()
                run = SprayRun(v, route, cfg, field_cfg=field, time_scale=sim.speed_factor,
                               on_avoid_start=lambda _obstacles, _start: avoiding.set())
                await run.report_obstacle(*pole)
                with capture_logs() as logs:
                    task = asyncio.create_task(run.run())
                    await avoiding.wait()
                    await asyncio.sleep(0.3)  # flying the detour (1.5 s of vehicle time)
                    await run.report_obstacle(*tree)
                    result = await task
            truth = await sim.wait_for_async(lambda s: not s["armed"], 5.0, "disarmed")
        assert result.state is RunState.DONE, result.reason
        assert result.rows_completed == [0, 1]
        first = result.detours[0]
        assert first.start == "motion"
        assert [r["outcome"] for r in first.replans][-1] == "replanned"
        assert len(first.obstacles) == 2
        # One detour on row 0, past both: no brake-first manoeuvre followed at the rejoin.
        assert [d.row_index for d in result.detours].count(0) == 1
        assert all(d.start == "motion" for d in result.detours)
        safety = run.metrics.safety_radius_m
        assert [o["min_distance_m"] >= safety for o in truth["obstacles"]] == [True, True], \
            truth["obstacles"]
        assert any(e["event"] == "avoid.replanned" for e in logs)

    async def test_sensor_lost_mid_detour_is_held_at_the_rejoin(self, tmp_path: Path) -> None:
        """Blind is not clear, during a detour: the radar is lost as the detour round a tree
        starts. The detour is finished (it flies round an obstacle already known; stopping in
        it leaves the vehicle beside the tree), the hold follows at the rejoin, the log says
        so (``run.sensors``: hold "after the detour"), and once the radar is back the row goes
        on. The simulator's truth: PX4 Hold only after offboard has ended, the safety radius
        kept."""
        cfg, field = vehicle_cfg(), small_field()
        route = route_of(field, cfg)
        north, east = row_point(route, 0, 16.0)
        sim_ob = SimVehicle(speed_factor=SPEED, seed=7, home=HOME,
                            extra_args=[f"--obstacle={north},{east},0.5"])
        with sim_ob:
            async with Vehicle.connect(sim_ob.url, timeout=20.0) as v:
                avoiding = asyncio.Event()
                run = SprayRun(v, route, cfg, field_cfg=field, time_scale=SPEED,
                               on_avoid_start=lambda _obstacles, _start: avoiding.set())
                await run.report_obstacle(north, east, 1.0)
                with capture_logs() as logs:
                    task = asyncio.create_task(run.run())
                    async with asyncio.timeout(60.0):
                        await avoiding.wait()
                        run.set_blind("radar lost")
                        # The run has no state-change event to wait on: polled.
                        while run.state is not RunState.BLIND:  # noqa: ASYNC110
                            await asyncio.sleep(0.02)
                    await asyncio.sleep(0.4)  # 4 s of vehicle time held
                    run.set_blind(None)
                    result = await task
            truth = await sim_ob.wait_for_async(lambda s: not s["armed"], 5.0, "disarmed")
            modes = [(e["t"], e["mode"]) for e in sim_ob.events("mode")]
        assert result.state is RunState.DONE, result.reason
        assert result.rows_completed == [0, 1]
        (detour,) = result.detours
        assert detour.outcome == "flown"
        (told,) = [e for e in logs if e["event"] == "run.sensors" and e["blind"]]
        assert (told["state"], told["hold"]) == ("avoiding", "after the detour")
        states = [e["state"] for e in logs if e["event"] == "run.state"]
        k = states.index("avoiding")
        assert states[k:k + 4] == ["avoiding", "mission", "blind", "mission"]
        (hold,) = run.metrics.blind_holds
        assert hold["outcome"] == "resumed"
        t_off = next(t for t, m in modes if m == "OFFBOARD")
        t_out = next(t for t, m in modes if t > t_off and m != "OFFBOARD")
        t_hold = next(t for t, m in modes if m == "AUTO_LOITER" and t > t_off)
        assert t_hold >= t_out  # offboard left (the rejoin) before the hold
        assert truth["obstacles"][0]["min_distance_m"] >= run.metrics.safety_radius_m

    async def test_no_path_holds_and_reports(self, sim: SimVehicle) -> None:
        """An obstacle across the whole field: no detour exists → Hold in the air, reported."""
        cfg, field = vehicle_cfg(), small_field()
        route = route_of(field, cfg)
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            run = SprayRun(v, route, cfg, field_cfg=field, time_scale=SPEED)
            await run.report_obstacle(0.0, -16.0, 14.0)
            with capture_logs() as logs:
                result = await run.run()
            assert result.state is RunState.HELD
            assert "no_path" in result.reason
            assert any(e["event"] == "avoid.no_path" for e in logs)
            state = await sim.wait_for_async(lambda s: s["nav_state"] == "AUTO_LOITER", 2.0,
                                             "hold")
            assert state["landed_state"] == "IN_AIR"
            assert "OFFBOARD" not in [e["mode"] for e in sim.events("mode")]  # never left Hold
            await v.land(timeout=30.0)

    async def test_stalled_setpoint_producer_trips_the_watchdog(self, sim: SimVehicle) -> None:
        """The producer stops mid-detour (MAVSDK keeps re-sending): avoidd's watchdog holds."""
        cfg, field = vehicle_cfg(), small_field()
        route = route_of(field, cfg)
        stalled = asyncio.Event()
        never = asyncio.Event()

        async def stall(index: int, _target: object) -> None:
            if index >= 1:
                stalled.set()
                await never.wait()

        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            run = SprayRun(v, route, cfg, field_cfg=field, time_scale=SPEED,
                           before_setpoint=stall)
            await run.report_obstacle(*row_point(route, 0, 16.0), 1.0)
            with capture_logs() as logs:
                result = await run.run()
            assert stalled.is_set()
            assert result.state is RunState.HELD
            assert "watchdog" in result.reason
            assert any(e["event"] == "flight.offboard_watchdog" for e in logs)
            state = await sim.wait_for_async(lambda s: s["nav_state"] == "AUTO_LOITER", 2.0,
                                             "hold")
            assert state["landed_state"] == "IN_AIR"
            # avoidd's watchdog acted, not PX4's offboard-loss failsafe.
            assert not [e for e in sim.events("failsafe") if e["reason"] == "offboard_loss"]
            await v.land(timeout=30.0)

    async def test_resume_after_restart(self, sim: SimVehicle, tmp_path: Path) -> None:
        """Killed after row 0: a new daemon with the same progress file sprays row 1 only."""
        cfg, field = vehicle_cfg(), small_field()
        route = route_of(field, cfg)
        progress = tmp_path / "progress.json"
        row0_end = route.items_on_row(0).stop - 1
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            run = SprayRun(v, route, cfg, field_cfg=field, progress_path=progress,
                           time_scale=SPEED)
            task = asyncio.create_task(run.run())
            deadline = asyncio.get_running_loop().time() + 30.0
            while run.next_item <= row0_end + 1:
                assert not task.done(), task
                assert asyncio.get_running_loop().time() < deadline, "row 0 not completed"
                await asyncio.sleep(0.02)
            with capture_logs() as logs:
                task.cancel()
                with pytest.raises(asyncio.CancelledError):
                    await task
            shutdown = [e for e in logs if e["event"] == "run.shutdown"]
            assert shutdown[0]["action"] == "hold"
            assert run.state is RunState.STOPPED
        saved = load_progress(progress)
        assert saved is not None
        assert saved.rows_completed == (0,)
        resume_at = saved.next_item
        await sim.wait_for_async(lambda s: s["nav_state"] == "AUTO_LOITER", 2.0, "hold")

        # A different route is refused with the file named.
        other = route_of(small_field(length_m=40.0), cfg)
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            with pytest.raises(ProgressMismatchError, match="refusing to resume"):
                await SprayRun(v, other, cfg, progress_path=progress,
                               time_scale=SPEED).run()
            run2 = SprayRun(v, route, cfg, field_cfg=field, progress_path=progress,
                            time_scale=SPEED)
            with capture_logs() as logs:
                result = await run2.run()
        assert result.state is RunState.DONE
        assert result.rows_completed == [0, 1]
        states = [e["state"] for e in logs if e["event"] == "run.state"]
        assert "takeoff" not in states  # still airborne: resumed in the air
        plan_seq = run2._plan.waypoint_seq if run2._plan else ()
        reached = _reached_waypoints(sim, plan_seq, after_upload=2)
        row0 = set(route.items_on_row(0))
        assert not row0 & set(reached), (reached, row0)
        assert reached[0] >= resume_at - 1
        assert set(route.items_on_row(1)) <= set(reached)
        assert math.isfinite(result.metrics["duration_s"])

    async def test_link_lost_stops_commanding(self, sim: SimVehicle) -> None:
        """The vehicle goes silent mid-run: logged, the run ends, nothing more is sent."""
        cfg, field = vehicle_cfg(), small_field()
        route = route_of(field, cfg)
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            run = SprayRun(v, route, cfg, field_cfg=field, time_scale=SPEED)
            task = asyncio.create_task(run.run())
            try:
                await v.wait_for(lambda s: run.state is RunState.MISSION and run.next_item >= 3,
                                 timeout=20.0, what="spraying")
                with capture_logs() as logs:
                    os.kill(sim.pid, signal.SIGSTOP)  # the link goes silent
                    result = await asyncio.wait_for(task, 20.0)
            finally:
                os.kill(sim.pid, signal.SIGCONT)
            assert result.state is RunState.LINK_LOST
            events = [e["event"] for e in logs]
            lost = events.index("run.link_lost")
            assert "flight.call" not in events[lost:]  # no command after the link was lost
            assert "run.shutdown" not in events
            await v.wait_for(lambda s: s.connected, timeout=10.0, what="link back")
            await v.land(timeout=60.0)

    async def test_cancel_during_the_detour_leaves_hold_not_offboard(self, sim: SimVehicle
                                                                     ) -> None:
        """SIGTERM (cancellation) mid-detour: offboard stopped, Hold, logged; not PX4's loss
        failsafe."""
        cfg, field = vehicle_cfg(), small_field()
        route = route_of(field, cfg)
        flying = asyncio.Event()

        async def seen(index: int, _target: object) -> None:
            flying.set()

        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            run = SprayRun(v, route, cfg, field_cfg=field, time_scale=SPEED,
                           before_setpoint=seen)
            await run.report_obstacle(*row_point(route, 0, 16.0), 1.0)
            task = asyncio.create_task(run.run())
            await asyncio.wait_for(flying.wait(), 30.0)
            await sim.wait_for_async(lambda s: s["nav_state"] == "OFFBOARD", 3.0, "offboard")
            with capture_logs() as logs:
                task.cancel()
                with pytest.raises(asyncio.CancelledError):
                    await task
            (shutdown,) = [e for e in logs if e["event"] == "run.shutdown"]
            assert shutdown["action"] == "hold"
            assert run.state is RunState.STOPPED
            state = await sim.wait_for_async(lambda s: s["nav_state"] == "AUTO_LOITER", 2.0,
                                             "hold")
            assert state["landed_state"] == "IN_AIR"
            assert state["actuators"][0] == PUMP_OFF
            await asyncio.sleep(0.3)  # 3 s simulated: a forgotten setpoint stream would show
            assert not [e for e in sim.events("failsafe") if e["reason"] == "offboard_loss"]
            assert sim.state()["nav_state"] == "AUTO_LOITER"
            await v.land(timeout=30.0)




@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(60)
async def test_cli_sigterm_holds_and_a_restart_resumes(tmp_path: Path) -> None:
    """``avoidd run`` as a process, with the world's radar and camera (nothing in the way):
    SIGTERM mid-run → Hold, exit 1; run again → row 1 only."""
    with world_sim(tmp_path, speed_factor=SPEED, seed=7, home=HOME) as (sim, vehicle_file):
        await _sigterm_and_resume(sim, vehicle_file, tmp_path)


async def _sigterm_and_resume(sim: SimVehicle, vehicle_file: Path, tmp_path: Path) -> None:
    cfg, field = vehicle_cfg(), small_field()
    route = route_of(field, cfg)
    field_file, progress = tmp_path / "field.toml", tmp_path / "progress.json"
    field_file.write_text(field_toml(field), encoding="utf-8")
    cmd = [sys.executable, "-m", "avoidd", "--log-level", "info", "run",
           "--vehicle", str(vehicle_file), "--field", str(field_file), "--connect", sim.url,
           "--time-scale", str(SPEED), "--progress", str(progress)]
    proc = await asyncio.create_subprocess_exec(*cmd, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE)
    try:
        row0_end = route.items_on_row(0).stop - 1
        deadline = asyncio.get_running_loop().time() + 30.0
        while True:
            saved = load_progress(progress) if progress.exists() else None
            if saved is not None and saved.next_item > row0_end + 1:
                break
            assert proc.returncode is None, "avoidd run exited early"
            assert asyncio.get_running_loop().time() < deadline, "row 0 not completed"
            await asyncio.sleep(0.02)
        proc.terminate()
        _out, err = await asyncio.wait_for(proc.communicate(), 20.0)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert proc.returncode == 1, err[-2000:]
    assert b'"perception.start"' in err  # the sensors were wired in
    shutdown = [json.loads(line) for line in err.splitlines()
                if line.startswith(b"{") and b'"run.shutdown"' in line]
    assert shutdown[0]["action"] == "hold"
    await sim.wait_for_async(lambda s: s["nav_state"] == "AUTO_LOITER", 2.0, "hold")

    proc = await asyncio.create_subprocess_exec(*cmd, stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(proc.communicate(), 40.0)
    assert proc.returncode == 0, err[-2000:]
    assert b"rows completed [0, 1]" in out
    plan_seq = build_mission(mission_waypoints(route)).waypoint_seq  # what the CLI uploads
    reached = _reached_waypoints(sim, plan_seq, after_upload=2)
    assert not set(route.items_on_row(0)) & set(reached)
    assert set(route.items_on_row(1)) <= set(reached)


@pytest.mark.px4
@pytest.mark.asyncio
@pytest.mark.timeout(600)
async def test_spray_run_with_obstacle_against_real_px4(tmp_path: Path) -> None:
    """The spray run and the avoidance manoeuvre against a real PX4 SITL (``AVOIDD_PX4_URL``;
    ``AVOIDD_PX4_SPEED`` is its speed factor, default 1): a strip laid at the vehicle's own home,
    a pole on row 0, the detour flown with avoidd's measured clearance ≥ the safety radius,
    both rows completed, landed. There is no simulator truth here; the clearance is avoidd's
    own, from PX4's telemetry."""
    url = os.environ.get("AVOIDD_PX4_URL")
    if not url:
        pytest.skip("AVOIDD_PX4_URL not set (start PX4 SITL and point it at its MAVLink port)")
    speed = float(os.environ.get("AVOIDD_PX4_SPEED", "1"))
    cfg = vehicle_cfg()
    async with Vehicle.connect(url, timeout=60.0) as v:
        await v.wait_for(lambda s: s.home is not None, timeout=30.0, what="home position")
        home = v.state.home
        assert home is not None
        frame = LocalFrame(home.lat_deg, home.lon_deg)
        corners = [(-6.0, -34.0), (-6.0, 2.0), (6.0, 2.0), (6.0, -34.0)]
        field = FieldConfig(
            kind="field", name="px4 strip",
            boundary=tuple(frame.to_geodetic(n, e)[:2] for n, e in corners),
            exclusion_zones=(), spray_altitude_m=2.0, speed_mps=2.0, swath_width_m=4.0,
            row_heading_deg=270.0, headland_margin_m=2.0,
            takeoff=GeoPoint(lat=home.lat_deg, lon=home.lon_deg))
        route = route_of(field, cfg)
        north, east = row_point(route, 0, 16.0)
        run = SprayRun(v, route, cfg, field_cfg=field, time_scale=speed,
                       metrics_path=tmp_path / "m.json")
        await run.report_obstacle(north, east, 0.5)
        result = await run.run()
    assert result.state is RunState.DONE, result.reason
    assert result.rows_completed == [0, 1]
    (detour,) = result.detours
    assert detour.outcome == "flown"
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["obstacles"][0]["min_distance_m"] >= run.metrics.safety_radius_m
