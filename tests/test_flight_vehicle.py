"""avoidd.flight: mission items (pure), and the Vehicle over real MAVSDK against the simulator.

The ``flight`` tests start :mod:`sitl.vehicle` at 10× on loopback and connect the real
``mavsdk`` 4 library to it; ground truth (actuators, events, true position) comes from the
simulator's status file. The ``px4`` test runs the same calls against a real PX4 SITL when
``AVOIDD_PX4_URL`` is set (e.g. ``udpin://0.0.0.0:14540``).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import os
import threading
from collections.abc import Iterator
from types import SimpleNamespace

import pytest
from mavsdk.plugins.action import ActionResult
from mavsdk.plugins.offboard import OffboardResult
from structlog.testing import capture_logs

from avoidd.errors import FlightError
from avoidd.flight import (
    FlightMode,
    LandedState,
    MissionPlan,
    PositionNed,
    RawItem,
    Vehicle,
    VehicleState,
    Waypoint,
    build_mission,
)
from sitl.vehicle.geo import Projection
from sitl.vehicle.harness import SimVehicle

SPEED = 10.0
HOME = (32.199194, 119.502194, 20.0)
PROJ = Projection(HOME[0], HOME[1])
NAN = math.nan


def _same(a: tuple[RawItem, ...], b: tuple[RawItem, ...]) -> bool:
    """Item lists equal field by field, NaN equal to NaN (MAVLink's "unset")."""
    def key(item: RawItem) -> tuple[object, ...]:
        return tuple("nan" if isinstance(v, float) and math.isnan(v) else v
                     for v in dataclasses.astuple(item))
    return [key(i) for i in a] == [key(i) for i in b]


def _at(north: float, east: float, alt: float, **kwargs: object) -> Waypoint:
    lat, lon = PROJ.reproject(north, east)
    return Waypoint(lat, lon, alt, **kwargs)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# Mission items, pure
# ---------------------------------------------------------------------------------------------


class TestBuildMission:
    def test_layout_waypoint_then_speed_and_actuator(self) -> None:
        """Speed and pump after their waypoint: they hold for the leg leaving it; pump on 2."""
        plan = build_mission([_at(10, 0, 3, speed_mps=2.0, actuator=1.0),
                              _at(10, 10, 3, actuator=0.0),
                              _at(0, 0, 3, fly_through=False)], actuator_index=2)
        commands = [i.command for i in plan.items]
        assert commands == [16, 178, 187, 16, 187, 16]
        assert [i.seq for i in plan.items] == list(range(6))
        assert [i.current for i in plan.items] == [1, 0, 0, 0, 0, 0]
        assert plan.waypoint_seq == (0, 3, 5)
        wp, speed, pump = plan.items[0], plan.items[1], plan.items[2]
        assert (speed.frame, speed.param1, speed.param2, speed.param3) == (2, 1.0, 2.0, -1.0)
        assert wp.frame == 6
        assert (wp.param1, wp.param2, wp.param3) == (0.0, 1.0, 0.0)
        assert math.isnan(wp.param4)
        lat, lon = PROJ.reproject(10, 0)
        assert (wp.x, wp.y, wp.z) == (round(lat * 1e7), round(lon * 1e7), 3.0)
        assert math.isnan(pump.param1)
        assert pump.param2 == 1.0
        assert math.isnan(pump.param3)
        assert (pump.x, pump.y, pump.z) == (0, 0, 0.0)
        assert plan.items[5].param1 == 0.5  # a stop: PX4 needs a hold time to stop

    def test_resume_and_pump_state(self) -> None:
        """Resuming the leg into waypoint k re-runs waypoint k−1's pump action first."""
        plan = build_mission([_at(0, 0, 3, actuator=1.0), _at(10, 0, 3),
                              _at(20, 0, 3, speed_mps=3.0, actuator=0.0), _at(30, 0, 3)])
        assert [i.command for i in plan.items] == [16, 187, 16, 16, 178, 187, 16]
        assert plan.waypoint_seq == (0, 2, 3, 6)
        assert [plan.resume_seq(k) for k in range(4)] == [0, 1, 3, 4]
        assert [plan.actuator_before(k) for k in range(4)] == [None, 1.0, 1.0, 0.0]
        assert [plan.speed_before(k) for k in range(4)] == [None, None, None, 3.0]
        assert [plan.waypoint_index(s) for s in range(8)] == [0, 1, 1, 2, 3, 3, 3, 4]
        with pytest.raises(ValueError, match="waypoint index 4"):
            plan.resume_seq(4)

    @pytest.mark.parametrize(("kwargs", "message"), [
        ({"lat_deg": 91.0}, "lat_deg"), ({"lon_deg": math.inf}, "lon_deg"),
        ({"rel_alt_m": NAN}, "rel_alt_m"), ({"speed_mps": 0.0}, "speed_mps"),
        ({"acceptance_radius_m": -1.0}, "acceptance_radius_m"), ({"hold_s": 2.0}, "hold_s"),
        ({"actuator": 1.5}, "actuator"),
    ])
    def test_invalid_waypoints_are_refused(self, kwargs: dict[str, float],
                                           message: str) -> None:
        fields: dict[str, float] = {"lat_deg": 32.0, "lon_deg": 119.0, "rel_alt_m": 3.0}
        fields.update(kwargs)
        with pytest.raises(ValueError, match=message):
            Waypoint(**fields)  # type: ignore[arg-type]

    def test_actuator_index_must_fit_mission_item_int(self) -> None:
        """Actuators 5 and 6 travel as integers in MISSION_ITEM_INT: refused."""
        with pytest.raises(ValueError, match=r"1\.\.4"):
            build_mission([_at(0, 0, 3)], actuator_index=5)  # "1..4" in the message
        with pytest.raises(ValueError, match="at least one"):
            build_mission([])

    def test_an_estimate_that_is_no_number_is_not_taken(self) -> None:
        """PX4 reports NaN for an invalid estimate: neither a NaN position/velocity nor a NaN
        attitude replaces the last good one (the detour tracker would turn it into a
        setpoint); a good one is taken."""
        v = Vehicle("udpin://0.0.0.0:1")  # not connected: the telemetry handlers alone
        ned = SimpleNamespace(position=SimpleNamespace(north_m=1.0, east_m=2.0, down_m=-3.0),
                              velocity=SimpleNamespace(north_m_s=0.5, east_m_s=0.0,
                                                       down_m_s=0.0))
        v._apply_ned(ned)
        good = v.state
        assert good.position_ned is not None
        assert good.position_ned.east_m == 2.0
        ned.position.east_m = NAN
        v._apply_ned(ned)
        ned.position.east_m, ned.velocity.north_m_s = 2.5, math.inf
        v._apply_ned(ned)
        assert v.state.position_ned == good.position_ned
        assert v.state.position_ned_t_s == good.position_ned_t_s
        v._apply_attitude(SimpleNamespace(roll_deg=NAN, pitch_deg=1.0, yaw_deg=0.0))
        assert v.state.attitude == good.attitude

    def test_flight_error_names_operation_and_result(self) -> None:
        err = FlightError("arm", ActionResult.COMMAND_DENIED, "not ready")
        assert str(err) == "arm: COMMAND_DENIED (not ready)"
        assert err.result is ActionResult.COMMAND_DENIED
        assert FlightError("wait", "TIMEOUT").result_name == "TIMEOUT"


# ---------------------------------------------------------------------------------------------
# Over MAVSDK against the simulator
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def sim() -> Iterator[SimVehicle]:
    with SimVehicle(speed_factor=SPEED, seed=21, home=HOME) as vehicle:
        yield vehicle


def _mavsdk_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("avoidd-mavsdk")]


async def _airborne(v: Vehicle, alt: float = 3.0) -> None:
    await v.arm()
    await v.takeoff(alt, timeout=20.0)


@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(90)
class TestVehicle:
    async def test_mavsdk_logs_go_through_structlog(self, sim: SimVehicle) -> None:
        """MAVSDK's own log lines arrive as structlog ``mavsdk.log`` events (journald JSON)."""
        with capture_logs() as logs:
            async with Vehicle.connect(sim.url, timeout=20.0):
                pass
        lines = [e for e in logs if e["event"] == "mavsdk.log"]
        assert any("MAVSDK version" in e["message"] for e in lines)
        assert {e["log_level"] for e in lines} <= {"debug", "info", "warning", "error"}

    async def test_connect_arm_takeoff_land(self, sim: SimVehicle) -> None:
        """Healthy on connect; take off to 3 m, Hold; land by in-air state; auto-disarm."""
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            s = v.state
            assert s.connected
            assert s.health is not None
            assert s.health.global_position_ok
            assert s.health.home_position_ok
            assert s.armed is False
            assert s.in_air is False
            assert s.flight_mode is FlightMode.POSCTL
            assert s.position is not None
            assert s.position.lat_deg == pytest.approx(HOME[0], abs=1e-5)
            origin = await v.gps_global_origin()
            assert (origin.lat_deg, origin.lon_deg) == pytest.approx(HOME[:2], abs=1e-7)
            await v.arm()
            await v.takeoff(3.0, timeout=20.0)
            s = v.state
            assert s.in_air
            assert s.flight_mode is FlightMode.HOLD
            assert s.position is not None
            assert s.position.rel_alt_m == pytest.approx(3.0, abs=0.5)
            # The status file is up to 0.1 s (wall) behind MAVLink: wait rather than read.
            await sim.wait_for_async(lambda st: st["landed_state"] == "IN_AIR", 2.0, "in air")
            await v.land(timeout=30.0)
            assert v.state.landed_state is LandedState.ON_GROUND
            await v.wait_for(lambda st: st.armed is False, timeout=5.0, what="auto-disarm")
        disarmed = await sim.events_async("disarmed")
        assert [e["reason"] for e in disarmed] == ["landing"]
        assert disarmed[0]["t"] - sim.events("landed")[-1]["t"] == pytest.approx(2.0, abs=0.05)

    async def test_the_velocity_bias_is_read_from_telemetry(self, sim: SimVehicle) -> None:
        """Hovering, the simulated EKF's velocity reads its bias while the position stands
        still: :meth:`Vehicle.velocity_bias` (in vehicle m/s at the simulator's 10×) finds
        it within 0.08 m/s of the truth."""
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            await _airborne(v)
            await asyncio.sleep(8.0 / SPEED)  # settled in Hold, the window full
            got = v.velocity_bias(SPEED)
            truth = (await asyncio.to_thread(sim.state))["velocity_bias_ne"]
            assert got is not None
            assert math.dist(got, truth) < 0.08, (got, truth)
            assert math.hypot(*truth) > 0.1  # seed 21: a bias worth finding
            await v.land(timeout=30.0)

    async def test_small_mission_flown_to_completion(self, sim: SimVehicle) -> None:
        """From the ground: mission takeoff, then 3 m/s with the pump on, pump off, all reached."""
        waypoints = [_at(15, 0, 3, speed_mps=3.0, actuator=1.0), _at(15, 15, 3, actuator=0.0),
                     _at(0, 0, 3, fly_through=False)]
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            plan = await v.upload_mission(waypoints)
            assert isinstance(plan, MissionPlan)
            assert _same(await v.download_mission(), plan.items)
            await v.arm()
            await v.start_mission()
            top_speed = 0.0

            def done(st: VehicleState) -> bool:
                nonlocal top_speed
                # The first leg is flown at MPC_XY_CRUISE; 3 m/s holds after waypoint 0.
                if st.velocity_ned is not None and st.mission is not None and (
                        st.mission.current > plan.waypoint_seq[0] + 2):
                    top_speed = max(top_speed, st.velocity_ned.ground_speed_mps)
                return st.mission is not None and st.mission.finished

            s = await v.wait_for(done, timeout=40.0, what="mission finished")
            assert s.mission is not None
            assert (s.mission.current, s.mission.total) == (len(plan.items), len(plan.items))
            assert s.flight_mode is FlightMode.MISSION
            assert s.position_ned is not None
            assert s.position_ned.horizontal_distance_to(PositionNed(0, 0, 0)) < 1.5
            assert 2.5 < top_speed < 3.6
            await v.land(timeout=30.0)
        reached = [e["seq"] for e in await sim.events_async("item_reached",
                                                           at_least=len(plan.items))]
        assert reached == list(range(len(plan.items)))
        pump = [e["values"][0] for e in sim.events("actuators")]
        assert pump == [1.0, 0.0]

    async def test_pause_resume_and_set_current_item(self, sim: SimVehicle) -> None:
        """Pause holds and keeps the item; set current skips ahead; resume finishes the rest."""
        waypoints = [_at(10, 0, 3, speed_mps=4.0), _at(20, 0, 3), _at(30, 0, 3), _at(40, 0, 3)]
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            await _airborne(v)
            plan = await v.upload_mission(waypoints)
            await v.start_mission()
            await v.wait_for(lambda s: s.mission is not None and s.mission.current >= 2,
                             timeout=30.0, what="past the first waypoint")
            await v.pause_mission()
            paused = await v.wait_for(lambda s: s.flight_mode is FlightMode.HOLD,
                                      timeout=5.0, what="hold")
            assert paused.mission is not None
            await asyncio.sleep(0.5)  # 5 s simulated: a paused mission does not advance
            assert v.state.mission == paused.mission
            await v.set_current_mission_item(plan.waypoint_seq[3])
            await v.wait_for(lambda s: s.mission is not None
                             and s.mission.current == plan.waypoint_seq[3], timeout=5.0,
                             what="current item set")
            await v.start_mission()
            await v.wait_for(lambda s: s.mission is not None and s.mission.finished,
                             timeout=30.0, what="mission finished")
            await v.land(timeout=30.0)
        reached = [e["seq"] for e in await sim.events_async("item_reached", at_least=3)]
        assert reached == [0, 1, plan.waypoint_seq[3]]  # waypoint 2 was skipped

    async def test_offboard_refused_without_a_setpoint(self, sim: SimVehicle) -> None:
        """MAVSDK refuses offboard.start() before any setpoint; the vehicle stays in Hold."""
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            await _airborne(v)
            with pytest.raises(FlightError) as info:
                await v.start_offboard()
            assert info.value.operation == "offboard.start"
            assert info.value.result is OffboardResult.NO_SETPOINT_SET
            await asyncio.sleep(0.3)
            assert v.state.flight_mode is FlightMode.HOLD
            assert sim.state()["nav_state"] == "AUTO_LOITER"
            assert not sim.events("mode_rejected")  # MAVSDK refused; nothing reached PX4

    async def test_offboard_loss_falls_back_to_hold(self, sim: SimVehicle) -> None:
        """Setpoints stop (avoidd gone): PX4 holds COM_OF_LOSS_T = 1 s (simulated) later."""
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            await _airborne(v)
            await v.set_position_ned(PositionNed(4.0, 0.0, -4.0))
            await v.start_offboard()
            await v.wait_for(lambda s: s.flight_mode is FlightMode.OFFBOARD, timeout=5.0,
                             what="offboard")
            await v.wait_for(lambda s: s.position_ned is not None and s.position_ned
                             .horizontal_distance_to(PositionNed(4.0, 0.0, 0.0)) < 0.8,
                             timeout=10.0, what="at the setpoint")
        # Closing the connection stops MAVSDK's 20 Hz setpoint stream.
        state = await sim.wait_for_async(lambda s: s["failsafe"] == "offboard_loss", 3.0,
                                         "offboard loss failsafe")
        assert state["nav_state"] == "AUTO_LOITER"
        event = next(e for e in await sim.events_async("failsafe")
                     if e["reason"] == "offboard_loss")
        assert event["t"] - event["last_setpoint_t"] == pytest.approx(1.0, abs=0.05)
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            assert v.state.flight_mode is FlightMode.HOLD
            assert v.state.in_air
            await v.land(timeout=30.0)

    async def test_offboard_session_and_its_watchdog(self, sim: SimVehicle) -> None:
        """A session flies its setpoints; a stale one is stopped by avoidd's watchdog (Hold)."""
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            await _airborne(v)
            async with v.offboard(PositionNed(0.0, 3.0, -4.0)) as ob:
                await v.wait_for(lambda s: s.flight_mode is FlightMode.OFFBOARD, timeout=5.0,
                                 what="offboard")
                await ob.set(PositionNed(0.0, 6.0, -4.0))
                await v.wait_for(lambda s: s.position_ned is not None and abs(
                    s.position_ned.east_m - 6.0) < 0.8, timeout=10.0, what="6 m east")
            await v.wait_for(lambda s: s.flight_mode is FlightMode.HOLD, timeout=5.0,
                             what="hold after the session")
            async with v.offboard(PositionNed(0.0, 6.0, -4.0), watchdog_s=0.4) as ob:
                await v.wait_for(lambda s: s.flight_mode is FlightMode.HOLD and ob.expired,
                                 timeout=5.0, what="watchdog hold")
                with pytest.raises(FlightError) as info:
                    await ob.set(PositionNed(0.0, 0.0, -4.0))
                assert info.value.result == "WATCHDOG_EXPIRED"
            await v.land(timeout=30.0)
        await sim.events_async("landed")
        modes = [(e["mode"], e["cause"]) for e in sim.events("mode")]
        assert ("AUTO_LOITER", "command") in modes[-3:]
        assert not [e for e in sim.events("failsafe") if e["reason"] == "offboard_loss"]

    async def test_pump_actuator_acknowledged_and_applied(self, sim: SimVehicle) -> None:
        """DO_SET_ACTUATOR is acked; the simulator's output 1 follows, the others are off."""
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            await v.set_actuator(1, 1.0)
            state = await sim.wait_for_async(lambda s: s["actuators"][0] == 1.0, 2.0, "pump on")
            assert state["actuators"][1:] == [None] * 5
            await v.set_actuator(1, -1.0)
            await sim.wait_for_async(lambda s: s["actuators"][0] == -1.0, 2.0, "pump off")
            with pytest.raises(ValueError, match="index"):
                await v.set_actuator(7, 0.0)

    async def test_refused_commands_raise_flight_error(self, sim: SimVehicle) -> None:
        """PX4 refuses to disarm in the air: MAVSDK's COMMAND_DENIED becomes a FlightError."""
        async with Vehicle.connect(sim.url, timeout=20.0) as v:
            await _airborne(v)
            with pytest.raises(FlightError) as info:
                await v.disarm()
            assert info.value.operation == "disarm"
            assert info.value.result is ActionResult.COMMAND_DENIED
            assert v.state.armed
            with pytest.raises(FlightError) as timeout:
                await v.wait_for(lambda s: False, timeout=0.2, what="never")
            assert timeout.value.result == "TIMEOUT"
            await v.land(timeout=30.0)

    async def test_close_is_idempotent_and_leaves_nothing_running(self, sim: SimVehicle) -> None:
        v = Vehicle.connect(sim.url, timeout=20.0)
        async with v:
            assert _mavsdk_threads()
            tasks = [t for t in asyncio.all_tasks() if t.get_name().startswith("vehicle:")]
            assert len(tasks) >= 10
        await v.aclose()
        assert all(t.done() for t in tasks)
        assert not _mavsdk_threads()
        with pytest.raises(FlightError) as info:
            await v.arm()
        assert info.value.result == "CLOSED"

    async def test_connect_times_out_without_a_vehicle(self, sim: SimVehicle) -> None:
        sim.stop()
        with pytest.raises(FlightError) as info:
            async with Vehicle.connect(sim.url, timeout=1.5):
                pass
        assert info.value.operation == "connect"
        assert info.value.result == "TIMEOUT"
        assert not [t for t in asyncio.all_tasks() if t.get_name().startswith("vehicle:")]
        assert not _mavsdk_threads()


@pytest.mark.px4
@pytest.mark.asyncio
@pytest.mark.timeout(180)
async def test_against_real_px4_sitl() -> None:
    """The same calls against PX4 SITL (``AVOIDD_PX4_URL``, e.g. udpin://0.0.0.0:14540)."""
    url = os.environ.get("AVOIDD_PX4_URL")
    if not url:
        pytest.skip("AVOIDD_PX4_URL not set (start PX4 SITL and point it at its MAVLink port)")
    async with Vehicle.connect(url, timeout=60.0) as v:
        assert v.state.health is not None
        await v.set_actuator(1, 0.0)
        await v.arm()
        await v.takeoff(3.0, timeout=60.0)
        home = v.state.home_ned or PositionNed(0.0, 0.0, 0.0)
        async with v.offboard(PositionNed(home.north_m + 2.0, home.east_m, home.down_m - 3.0)):
            await v.wait_for(lambda s: s.flight_mode is FlightMode.OFFBOARD, timeout=10.0,
                             what="offboard")
        home_geo = v.state.home
        assert home_geo is not None
        plan = await v.upload_mission([Waypoint(home_geo.lat_deg, home_geo.lon_deg, 3.0)])
        assert _same(await v.download_mission(), plan.items)
        await v.land(timeout=120.0)
