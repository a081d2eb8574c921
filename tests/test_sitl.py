"""The simulated vehicle (sitl.vehicle): its model in-process, its MAVLink with pymavlink.

The in-process tests drive :class:`~sitl.vehicle.autopilot.Autopilot` step by step (fast,
exact simulated time). The ``flight`` tests start the simulator process with the harness and
talk MAVLink 2 to it over loopback with pymavlink as the ground station, so they check the
wire, not the Python objects.
"""

from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink  # type: ignore[import-untyped]

from avoidd.planning.geo import LocalFrame
from sitl.vehicle.autopilot import (
    ACCEPTED,
    TEMPORARILY_REJECTED,
    Autopilot,
    MissionItem,
    SimConfig,
)
from sitl.vehicle.dynamics import Weather
from sitl.vehicle.geo import EARTH_RADIUS_M, Projection
from sitl.vehicle.harness import SimVehicle
from sitl.vehicle.obstacles import Obstacle
from sitl.vehicle.px4 import NavState, nav_state_from_set_mode

NAN = math.nan
STEP = 0.02
SPEED = 5.0


def _run(ap: Autopilot, seconds: float) -> None:
    for _ in range(round(seconds / STEP)):
        ap.step(STEP)


def _cmd(ap: Autopilot, command: int, *params: float) -> int:
    p = (*params, *([NAN] * (7 - len(params))))
    return ap.command(command, p)


def _ready_autopilot(**kwargs: Any) -> Autopilot:
    ap = Autopilot(SimConfig(**kwargs))
    _run(ap, 4.1)
    assert ap.ready
    return ap


def _airborne(ap: Autopilot, alt: float = 3.0) -> None:
    ap.params["MIS_TAKEOFF_ALT"] = alt
    assert _cmd(ap, 400, 1) == ACCEPTED
    assert _cmd(ap, 22) == ACCEPTED
    _run(ap, 15.0)  # PX4 takes ~10 s to 2 m (spool-up, MPC_TKO_RAMP_T, jerk limit)
    assert ap.nav_state is NavState.AUTO_LOITER
    assert not ap.landed


def _waypoint(ap: Autopilot, seq: int, north: float, east: float, alt: float, *,
              hold: float = 0.0, radius: float = 1.0) -> MissionItem:
    lat, lon = ap.proj.reproject(north, east)
    return MissionItem(seq, 6, 16, 0, 1, hold, radius, 0.0, NAN, round(lat * 1e7),
                       round(lon * 1e7), alt)


# ---------------------------------------------------------------------------------------------
# PX4 facts, pure
# ---------------------------------------------------------------------------------------------


class TestModeEncoding:
    def test_custom_mode_is_main_mode_in_bits_16_and_sub_mode_in_bits_24(self) -> None:
        """HEARTBEAT custom_mode as px4_custom_mode.h lays it out."""
        assert NavState.OFFBOARD.custom_mode == 6 << 16 == 393216
        assert NavState.POSCTL.custom_mode == 3 << 16
        assert NavState.AUTO_MISSION.custom_mode == (4 << 16) | (4 << 24)
        assert NavState.AUTO_LOITER.custom_mode == (4 << 16) | (3 << 24)
        assert NavState.AUTO_RTL.custom_mode == (4 << 16) | (5 << 24)
        assert NavState.AUTO_LAND.custom_mode == (4 << 16) | (6 << 24)
        assert NavState.AUTO_TAKEOFF.custom_mode == (4 << 16) | (2 << 24)

    def test_do_set_mode_decodes_each_state_back(self) -> None:
        """MAV_CMD_DO_SET_MODE (custom flag, main, sub) maps to the state that encodes them."""
        for nav in NavState:
            main, sub = (nav.custom_mode >> 16) & 0xFF, nav.custom_mode >> 24
            assert nav_state_from_set_mode(1, main, sub) is nav
        assert nav_state_from_set_mode(1, 4, 0) is NavState.AUTO_MISSION  # AUTO, no sub mode
        assert nav_state_from_set_mode(0, 6, 0) is None  # without MAV_MODE_FLAG_CUSTOM_MODE
        assert nav_state_from_set_mode(1, 1, 0) is None  # MANUAL needs sticks: not simulated

    def test_base_mode_flags(self) -> None:
        """Auto and offboard states add AUTO|GUIDED|STABILIZE; position mode MANUAL_INPUT."""
        assert NavState.AUTO_LOITER.base_mode_flags == 1 | 4 | 8 | 16
        assert NavState.OFFBOARD.base_mode_flags == 1 | 4 | 8 | 16
        assert NavState.POSCTL.base_mode_flags == 1 | 8 | 16 | 64


class TestProjection:
    def test_distance_and_bearing_from_the_reference_are_kept(self) -> None:
        """Azimuthal equidistant: |(n, e)| is the great-circle range (haversine, same sphere)."""
        proj = Projection(32.199194, 119.502194)
        for north, east in ((100.0, 0.0), (0.0, -250.0), (700.0, 900.0), (-3000.0, 4000.0)):
            lat, lon = proj.reproject(north, east)
            p1, p2 = math.radians(32.199194), math.radians(lat)
            dl = math.radians(lon - 119.502194)
            h = (math.sin((p2 - p1) / 2) ** 2
                 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2)
            rng = 2 * EARTH_RADIUS_M * math.asin(math.sqrt(h))
            assert rng == pytest.approx(math.hypot(north, east), abs=1e-6)
            assert proj.project(lat, lon) == pytest.approx((north, east), abs=1e-6)

    def test_agrees_with_avoidds_local_frame(self) -> None:
        """Two independent readings of PX4's MapProjection: the simulator's and avoidd's."""
        proj = Projection(32.199194, 119.502194)
        frame = LocalFrame(32.199194, 119.502194, 20.0)
        for north, east in ((0.01, 0.0), (35.0, -12.5), (-800.0, 650.0), (4000.0, 3000.0)):
            lat, lon = proj.reproject(north, east)
            n, e, d = frame.to_ned(lat, lon, 17.5)
            assert (n, e, d) == pytest.approx((north, east, 2.5), abs=1e-6)


# ---------------------------------------------------------------------------------------------
# The model, in process
# ---------------------------------------------------------------------------------------------


class TestStartUpAndArming:
    def test_arming_is_refused_until_the_position_is_valid(self) -> None:
        """PX4 refuses to arm before the EKF has a global position (4 s simulated)."""
        ap = Autopilot(SimConfig())
        _run(ap, 3.0)
        assert _cmd(ap, 400, 1) == TEMPORARILY_REJECTED
        assert any("Arming denied" in n.text for n in ap.notices)
        _run(ap, 1.1)
        assert _cmd(ap, 400, 1) == ACCEPTED
        assert ap.armed

    def test_position_mode_falls_back_to_hold_once_armed(self) -> None:
        """Booted in Position mode with no RC: PX4 holds instead (mode fallback)."""
        ap = _ready_autopilot()
        booted_in = ap.nav_state
        _cmd(ap, 400, 1)
        assert booted_in is NavState.POSCTL
        assert ap.nav_state is NavState.AUTO_LOITER
        assert ap.failsafe == "no_manual_control"

    def test_preflight_auto_disarm_after_10_s(self) -> None:
        """COM_DISARM_PRFLT: armed 10 s without taking off → disarmed."""
        ap = _ready_autopilot()
        _cmd(ap, 400, 1)
        _run(ap, 9.9)
        assert ap.armed
        _run(ap, 0.2)
        assert not ap.armed
        disarmed = [e for e in ap.events if e["kind"] == "disarmed"]
        assert [e["reason"] for e in disarmed] == ["auto preflight disarming"]

    def test_disarm_in_the_air_is_refused(self) -> None:
        ap = _ready_autopilot()
        _airborne(ap)
        assert _cmd(ap, 400, 0) == TEMPORARILY_REJECTED
        assert ap.armed


class TestFlight:
    def test_takeoff_hold_land_and_disarm_2_s_after_landing(self) -> None:
        """Takeoff to MIS_TAKEOFF_ALT then Hold; Land; COM_DISARM_LAND = 2 s after landing."""
        ap = _ready_autopilot()
        _airborne(ap, 3.0)
        home_d = ap.home["d"] if ap.home else math.nan
        assert ap.est_pos[2] == pytest.approx(home_d - 3.0, abs=0.2)
        assert _cmd(ap, 21) == ACCEPTED
        for _ in range(2000):
            ap.step(STEP)
            if ap.landed:
                break
        landed_at = ap.t
        assert ap.landed
        assert ap.armed
        _run(ap, 1.9)
        assert ap.armed
        _run(ap, 0.2)
        assert not ap.armed
        assert ap.t - landed_at == pytest.approx(2.0, abs=0.1)

    @pytest.mark.parametrize("seed", [0, 1, 2, 3])
    def test_takeoff_to_1_m_leaves_the_ground(self, seed: int) -> None:
        """FPC 1 (1 m): PX4 accepts a takeoff within half its altitude when that is below
        NAV_MC_ALT_RAD, and never while landed (MissionBlock::is_mission_item_reached); the
        estimator's 0.2–0.8 m error on the ground must not end the takeoff there."""
        ap = _ready_autopilot(seed=seed)
        ap.params["MIS_TAKEOFF_ALT"] = 1.0
        assert _cmd(ap, 400, 1) == ACCEPTED
        assert _cmd(ap, 22) == ACCEPTED
        events: list[str] = []
        for _ in range(round(15.0 / STEP)):
            ap.step(STEP)
            if ap.nav_state is NavState.AUTO_LOITER and not events:
                events.append(f"loiter at {-ap.body.pos[2]:.2f} m, landed={ap.landed}")
        assert events
        assert "landed=False" in events[0]
        assert ap.armed
        assert not ap.landed
        assert -ap.body.pos[2] == pytest.approx(1.0, abs=0.3)

    def test_hold_wobbles_about_half_a_metre(self) -> None:
        """Turbulence makes hold wander like PX4 SIH: tenths of a metre, not centimetres."""
        for seed in (1, 2):
            ap = _ready_autopilot(seed=seed)
            _airborne(ap)
            start = ap.est_pos
            worst = 0.0
            for _ in range(1500):
                ap.step(STEP)
                worst = max(worst, math.hypot(ap.est_pos[0] - start[0],
                                              ap.est_pos[1] - start[1]))
            assert 0.2 < worst < 1.2

    def test_local_down_drifts_on_the_ground(self) -> None:
        """On the ground LOCAL_POSITION_NED down is 0.2–0.8 m off, and it moves."""
        ap = _ready_autopilot(seed=3)
        downs = []
        for _ in range(60):
            _run(ap, 1.0)
            downs.append(ap.est_pos[2])
        assert all(0.2 <= abs(d) <= 0.8 for d in downs)
        assert max(downs) - min(downs) > 0.02
        assert ap.body.pos[2] == 0.0

    def test_ned_origin_stays_at_boot_and_home_moves_at_arming(self) -> None:
        """Fly 20 m north, land, re-arm: home follows, the local origin does not."""
        ap = _ready_autopilot()
        _airborne(ap)
        ap.position_target(1, 0b1111_1111_1000, (20.0, 0.0, -3.0), (0.0, 0.0, 0.0), 0.0)
        assert ap.request_mode(NavState.OFFBOARD, "test")
        for _ in range(30 * 50):
            ap.position_target(1, 0b1111_1111_1000, (20.0, 0.0, -3.0), (0.0, 0.0, 0.0), 0.0)
            ap.step(STEP)
        assert ap.est_pos[0] == pytest.approx(20.0, abs=1.0)
        _cmd(ap, 21)
        _run(ap, 15.0)
        assert not ap.armed
        assert _cmd(ap, 400, 1) == ACCEPTED
        assert ap.home is not None
        assert ap.home["n"] == pytest.approx(20.0, abs=1.0)
        assert ap.est_pos[0] == pytest.approx(20.0, abs=1.0)

    def test_speed_and_acceleration_limits(self) -> None:
        """A far setpoint: speed capped at the airframe limit, reached no faster than a_max."""
        ap = _ready_autopilot(seed=4)
        _airborne(ap)
        start_t = None
        top = 0.0
        for _ in range(20 * 50):
            ap.position_target(1, 0b1111_1111_1000, (500.0, 0.0, -3.0), (0, 0, 0), 0.0)
            if ap.nav_state is not NavState.OFFBOARD:
                assert ap.request_mode(NavState.OFFBOARD, "test")
            ap.step(STEP)
            speed = math.hypot(ap.body.vel[0], ap.body.vel[1])
            top = max(top, speed)
            if start_t is None and speed > 0.2:
                start_t = ap.t
            if start_t is not None and speed >= 7.0:
                break
        assert start_t is not None
        assert ap.t - start_t >= (7.0 - 0.2) / ap.cfg.limits.max_accel_mps2 * 0.9
        assert top <= ap.cfg.limits.max_speed_mps + 0.5

    def test_same_seed_same_trajectory(self) -> None:
        """Deterministic: one seed and one command sequence give one trajectory."""
        def fly(seed: int) -> list[float]:
            ap = _ready_autopilot(seed=seed)
            _airborne(ap)
            _run(ap, 10.0)
            return [*ap.body.pos, *ap.est_pos]
        assert fly(7) == fly(7)
        assert fly(7) != fly(8)


class TestOffboardRules:
    def test_refused_without_a_setpoint_then_accepted_with_one(self) -> None:
        """Armed, PX4 will not switch to offboard unless a setpoint came in COM_OF_LOSS_T."""
        ap = _ready_autopilot()
        _airborne(ap)
        assert not ap.request_mode(NavState.OFFBOARD, "test")
        ap.position_target(1, 0b1111_1111_1000, (0.0, 0.0, -3.0), (0, 0, 0), 0.0)
        _run(ap, 1.1)  # the setpoint is now too old
        assert not ap.request_mode(NavState.OFFBOARD, "test")
        ap.position_target(1, 0b1111_1111_1000, (0.0, 0.0, -3.0), (0, 0, 0), 0.0)
        assert ap.request_mode(NavState.OFFBOARD, "test")
        assert ap.nav_state is NavState.OFFBOARD

    def test_loss_holds_after_com_of_loss_t_and_resumes_when_setpoints_return(self) -> None:
        """Setpoints stop: Hold after 1 s (COM_OBL_RC_ACT 0 without RC); back when they return."""
        ap = _ready_autopilot()
        _airborne(ap)
        ap.position_target(1, 0b1111_1111_1000, (2.0, 0.0, -3.0), (0, 0, 0), 0.0)
        ap.request_mode(NavState.OFFBOARD, "test")
        last = ap.t
        _run(ap, 0.98)
        still = ap.nav_state
        _run(ap, 0.06)
        lost = (ap.nav_state, ap.failsafe)
        ap.position_target(1, 0b1111_1111_1000, (2.0, 0.0, -3.0), (0, 0, 0), 0.0)
        assert still is NavState.OFFBOARD
        assert lost == (NavState.AUTO_LOITER, "offboard_loss")
        failsafe = next(e for e in ap.events if e["kind"] == "failsafe"
                        and e["reason"] == "offboard_loss")
        assert failsafe["t"] - last == pytest.approx(1.0, abs=STEP + 1e-9)
        assert ap.nav_state is NavState.OFFBOARD  # setpoints back: the fallback clears
        assert ap.failsafe is None

    def test_loss_action_follows_com_obl_rc_act(self) -> None:
        ap = _ready_autopilot(params=(("COM_OBL_RC_ACT", 4.0),))
        _airborne(ap)
        ap.position_target(1, 0b1111_1111_1000, (0.0, 0.0, -3.0), (0, 0, 0), 0.0)
        ap.request_mode(NavState.OFFBOARD, "test")
        _run(ap, 1.1)
        assert ap.nav_state is NavState.AUTO_LAND


class TestMissionModel:
    def test_mission_from_the_ground_with_pump_and_speed(self) -> None:
        """Climb first, fly the legs at the DO_CHANGE_SPEED speed, set the actuators in order."""
        ap = _ready_autopilot(seed=5)
        items = [
            MissionItem(0, 2, 178, 1, 1, 1.0, 2.0, -1.0, 0.0, 0, 0, 0.0),
            _waypoint(ap, 1, 20.0, 0.0, 3.0),
            MissionItem(2, 2, 187, 0, 1, 1.0, NAN, NAN, NAN, 0, 0, 0.0),
            _waypoint(ap, 3, 20.0, 20.0, 3.0),
            MissionItem(4, 2, 187, 0, 1, -1.0, NAN, NAN, NAN, 0, 0, 0.0),
            _waypoint(ap, 5, 0.0, 20.0, 3.0, hold=2.0),
        ]
        ap.replace_items(0, items)
        assert ap.request_mode(NavState.AUTO_MISSION, "test")
        assert _cmd(ap, 400, 1) == ACCEPTED
        top = 0.0
        for _ in range(120 * 50):
            ap.step(STEP)
            top = max(top, math.hypot(ap.body.vel[0], ap.body.vel[1]))
            if ap.mission_current >= len(items):
                break
        assert ap.mission_current == len(items)
        reached = [e["seq"] for e in ap.events if e["kind"] == "item_reached"]
        assert reached == list(range(len(items)))
        pumps = [e["values"][0] for e in ap.events if e["kind"] == "actuators"]
        assert pumps == [1.0, -1.0]
        assert 1.7 < top < 2.6
        assert math.hypot(ap.est_pos[0] - 0.0, ap.est_pos[1] - 20.0) < 1.0

    def test_obstacle_closest_approach_is_recorded(self) -> None:
        """A pole 10 m north, 3 m east of a still-air track: closest approach 3 − r."""
        ap = _ready_autopilot(obstacles=(Obstacle("pole", 10.0, 3.0, 0.5, 8.0),),
                              weather=Weather(turbulence_std_mps2=0.0))
        _airborne(ap)
        flown = math.inf
        for _ in range(15 * 50):
            ap.position_target(1, 0b1111_1111_1000, (20.0, 0.0, -3.0), (0, 0, 0), 0.0)
            if ap.nav_state is not NavState.OFFBOARD:
                ap.request_mode(NavState.OFFBOARD, "test")
            ap.step(STEP)
            flown = min(flown, math.hypot(ap.body.pos[0] - 10.0, ap.body.pos[1] - 3.0))
        closest = ap.approaches[0]
        # The estimator's velocity bias (as on PX4 SIH) offsets the track by a few tenths of
        # a metre even in still air, so compare with the true track actually flown.
        assert 1.5 < closest.min_distance_m < 3.5
        assert closest.min_distance_m == pytest.approx(flown - 0.5, abs=0.05)
        assert closest.at_t_s is not None
        assert closest.as_json()["name"] == "pole"


# ---------------------------------------------------------------------------------------------
# Over MAVLink, with pymavlink as the ground station
# ---------------------------------------------------------------------------------------------


class GroundStation:
    """A minimal MAVLink 2 ground station on a UDP socket (system 255, component 190).

    Everything received goes to an inbox; :meth:`expect` takes the first match from it and
    leaves the rest, so a message that arrives next to a COMMAND_ACK is not lost.
    """

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True
        self._inbox: list[Any] = []

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                            0, 0, 0, 3))

    def receive(self, timeout: float) -> list[Any]:
        """Everything that arrives within ``timeout`` seconds (bypassing the inbox)."""
        out: list[Any] = []
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                break
            out += [m for m in self.mav.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]
        return out

    def clear(self) -> None:
        """Forget what is in the inbox (to wait for fresh messages only)."""
        self._inbox.clear()

    def drain(self) -> None:
        """Discard what waits in the socket and the inbox. After a long wait that read no
        datagrams (e.g. ``sim.wait_for`` on the status file) the kernel's buffer is full of
        telemetry and would drop the next COMMAND_ACK."""
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recv(65535)
        except BlockingIOError:
            pass
        finally:
            self.sock.setblocking(True)
        self._inbox.clear()

    def expect(self, kind: str, timeout: float = 2.0, **fields: Any) -> Any:
        """The first ``kind`` message (oldest first) whose fields match, within ``timeout``."""
        deadline = time.monotonic() + timeout
        while True:
            for i, msg in enumerate(self._inbox):
                if msg.get_type() == kind and all(getattr(msg, k) == v
                                                  for k, v in fields.items()):
                    del self._inbox[i]
                    return msg
            if time.monotonic() >= deadline:
                raise AssertionError(f"no {kind} {fields} within {timeout} s")
            self._inbox += [m for m in self.receive(0.05) if m.get_type() != "BAD_DATA"]
            del self._inbox[:-2000]

    def command(self, command: int, *params: float, timeout: float = 2.0) -> int:
        """COMMAND_LONG to the autopilot; returns the MAV_RESULT of its COMMAND_ACK."""
        p = (*params, *([0.0] * (7 - len(params))))
        self.send(self.mav.command_long_encode(1, 1, command, 0, *p))
        return int(self.expect("COMMAND_ACK", timeout, command=command).result)

    def set_mode(self, nav: NavState) -> int:
        mode = nav.custom_mode
        return self.command(176, 1, (mode >> 16) & 0xFF, mode >> 24)

    def setpoint(self, north: float, east: float, down: float) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(
            0, 1, 1, 1, 0b1111_1111_1000, north, east, down, 0, 0, 0, 0, 0, 0, 0, 0))


@pytest.fixture
def sim() -> Iterator[SimVehicle]:
    with SimVehicle(speed_factor=SPEED, seed=11) as vehicle:
        yield vehicle


@pytest.fixture
def gcs(sim: SimVehicle) -> Iterator[GroundStation]:
    station = GroundStation(sim.port)
    station.heartbeat()
    station.receive(0.2)
    try:
        yield station
    finally:
        station.close()


def _mode_of(msg: Any) -> NavState:
    return next(n for n in NavState if n.custom_mode == msg.custom_mode)


@pytest.mark.flight
@pytest.mark.timeout(60)
class TestWire:
    def test_heartbeat_is_px4_quadrotor_in_position_mode(self, gcs: GroundStation) -> None:
        hb = gcs.expect("HEARTBEAT")
        assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert hb.mavlink_version == 3
        assert hb.get_msgbuf()[0] == 0xFD
        assert _mode_of(hb) is NavState.POSCTL
        assert hb.base_mode & 1
        assert not hb.base_mode & 128
        assert hb.system_status == mavlink.MAV_STATE_STANDBY

    def test_stream_rates_scale_with_the_speed_factor_up_to_the_cap(
            self, gcs: GroundStation) -> None:
        """PX4 onboard rates × speed factor in wall time, each stream capped at 50 Hz."""
        window = 3.0
        counts: dict[str, int] = {}
        for msg in gcs.receive(window):
            counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1
        expected = {"HEARTBEAT": 1 * SPEED, "SYS_STATUS": 5 * SPEED,
                    "EXTENDED_SYS_STATE": 5 * SPEED, "GLOBAL_POSITION_INT": 50.0,
                    "LOCAL_POSITION_NED": 50.0, "ATTITUDE": 50.0, "HOME_POSITION": 0.5 * SPEED,
                    "BATTERY_STATUS": 0.5 * SPEED}
        for kind, hz in expected.items():
            assert counts.get(kind, 0) == pytest.approx(hz * window, rel=0.35), kind

    def test_sensor_health_and_prearm_bits(self, gcs: GroundStation) -> None:
        """SYS_STATUS GPS healthy and PREARM_CHECK set once ready: MAVSDK's "armable"."""
        status = gcs.expect("SYS_STATUS")
        gps, prearm = mavlink.MAV_SYS_STATUS_SENSOR_GPS, mavlink.MAV_SYS_STATUS_PREARM_CHECK
        assert status.onboard_control_sensors_present & gps
        assert status.onboard_control_sensors_health & gps
        assert status.onboard_control_sensors_health & prearm
        home = gcs.expect("HOME_POSITION")
        assert home.latitude == round(32.199194 * 1e7)

    def test_autopilot_version_and_declined_protocol_version(self, gcs: GroundStation) -> None:
        assert gcs.command(512, 148) == ACCEPTED  # REQUEST_MESSAGE AUTOPILOT_VERSION
        version = gcs.expect("AUTOPILOT_VERSION")
        assert version.flight_sw_version >> 8 == (1 << 16) | (16 << 8)
        assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
        assert not version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_FTP
        assert gcs.command(519) == mavlink.MAV_RESULT_UNSUPPORTED
        assert gcs.command(31999) == mavlink.MAV_RESULT_UNSUPPORTED

    def test_parameters_list_read_and_set(self, gcs: GroundStation) -> None:
        gcs.send(gcs.mav.param_request_list_encode(1, 1))
        values = [m for m in gcs.receive(1.0) if m.get_type() == "PARAM_VALUE"]
        names = {m.param_id for m in values}
        assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_DISARM_PRFLT"} <= names
        assert {m.param_count for m in values} == {len(names)}
        gcs.send(gcs.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 4.5,
                                          mavlink.MAV_PARAM_TYPE_REAL32))
        echo = gcs.expect("PARAM_VALUE", param_id="MIS_TAKEOFF_ALT")
        assert echo.param_value == pytest.approx(4.5)
        gcs.send(gcs.mav.param_request_read_encode(1, 1, b"COM_OBL_RC_ACT", -1))
        act = gcs.expect("PARAM_VALUE", param_id="COM_OBL_RC_ACT")
        assert act.param_type == mavlink.MAV_PARAM_TYPE_INT32
        assert act.param_value == 0.0

    def test_mission_upload_download_clear_handshake(self, gcs: GroundStation) -> None:
        """COUNT → REQUEST_INT n → ITEM_INT n … → ACK; a duplicate is answered by a re-request."""
        lat, lon = round(32.1993 * 1e7), round(119.5023 * 1e7)

        def item(seq: int, command: int = 16, frame: int = 6) -> Any:
            return gcs.mav.mission_item_int_encode(1, 1, seq, frame, command, 0, 1, 0.0, 1.0, 0.0,
                                                   NAN, lat + seq * 100, lon, 3.0)

        gcs.send(gcs.mav.mission_count_encode(1, 1, 3, 0))
        gcs.expect("MISSION_REQUEST_INT", seq=0)
        gcs.send(item(0))
        gcs.expect("MISSION_REQUEST_INT", seq=1)
        gcs.send(item(0))  # duplicate
        gcs.expect("MISSION_REQUEST_INT", seq=1)
        gcs.send(item(1))
        gcs.expect("MISSION_REQUEST_INT", seq=2)
        gcs.send(item(2))
        assert gcs.expect("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED

        gcs.send(gcs.mav.mission_request_list_encode(1, 1, 0))
        assert gcs.expect("MISSION_COUNT").count == 3
        for seq in range(3):
            gcs.send(gcs.mav.mission_request_int_encode(1, 1, seq, 0))
            got = gcs.expect("MISSION_ITEM_INT", seq=seq)
            assert (got.command, got.frame, got.x, got.y) == (16, 6, lat + seq * 100, lon)
        gcs.send(gcs.mav.mission_ack_encode(1, 1, 0, 0))
        assert gcs.expect("MISSION_CURRENT", total=3).seq == 0

        gcs.send(gcs.mav.mission_clear_all_encode(1, 1, 0))
        assert gcs.expect("MISSION_ACK").type == mavlink.MAV_MISSION_ACCEPTED
        gcs.send(gcs.mav.mission_request_list_encode(1, 1, 0))
        assert gcs.expect("MISSION_COUNT").count == 0

        gcs.send(gcs.mav.mission_count_encode(1, 1, 1, 0))
        gcs.expect("MISSION_REQUEST_INT", seq=0)
        gcs.send(item(0, command=31000))  # not a command PX4 runs in missions
        assert gcs.expect("MISSION_ACK").type == mavlink.MAV_MISSION_UNSUPPORTED

    def test_offboard_needs_setpoints_and_loss_falls_back_to_hold(
            self, gcs: GroundStation, sim: SimVehicle) -> None:
        """Armed: refused without setpoints; with a stream accepted; Hold 1 s after it stops."""
        assert gcs.command(400, 1) == ACCEPTED
        assert gcs.command(22, *[NAN] * 7) == ACCEPTED  # to MIS_TAKEOFF_ALT, then Hold
        sim.wait_for(lambda s: s["nav_state"] == "AUTO_LOITER" and not s["landed"], 10,
                     "takeoff complete")
        gcs.drain()
        assert gcs.set_mode(NavState.OFFBOARD) == TEMPORARILY_REJECTED
        for _ in range(5):
            gcs.setpoint(2.0, 0.0, -3.0)
            time.sleep(0.02)
        assert gcs.set_mode(NavState.OFFBOARD) == ACCEPTED
        t_end = time.monotonic() + 1.0
        beats: list[NavState] = []
        while time.monotonic() < t_end:  # stream at 50 Hz wall (10 Hz simulated)
            gcs.setpoint(2.0, 0.0, -3.0)
            beats += [_mode_of(m) for m in gcs.receive(0.02) if m.get_type() == "HEARTBEAT"]
        # The mode is read from the heartbeats that came *while* streaming: one awaited after
        # the stream stopped may already be the fallback (COM_OF_LOSS_T is 0.2 s of wall time).
        assert beats
        assert beats[-1] is NavState.OFFBOARD
        gcs.clear()
        stopped = time.monotonic()
        hb = gcs.expect("HEARTBEAT", timeout=3.0, custom_mode=NavState.AUTO_LOITER.custom_mode)
        took = time.monotonic() - stopped
        assert hb.system_status == mavlink.MAV_STATE_CRITICAL  # in failsafe
        assert 0.5 / SPEED < took < 1.0 / SPEED + 0.6
        event = next(e for e in sim.events("failsafe") if e["reason"] == "offboard_loss")
        assert event["t"] - event["last_setpoint_t"] == pytest.approx(1.0, abs=0.05)

    def test_disarmed_mode_change_is_always_accepted(self, gcs: GroundStation) -> None:
        """PX4 accepts any mode while disarmed — offboard included; then arming is refused."""
        assert gcs.set_mode(NavState.OFFBOARD) == ACCEPTED
        assert gcs.command(400, 1) == TEMPORARILY_REJECTED
        text = gcs.expect("STATUSTEXT", severity=mavlink.MAV_SEVERITY_CRITICAL)
        assert text.text.startswith("Arming denied")
        assert "offboard" in text.text

    def test_preflight_auto_disarm_scales_with_the_speed_factor(
            self, gcs: GroundStation, sim: SimVehicle) -> None:
        """COM_DISARM_PRFLT 10 s simulated = 2 s wall at 5×."""
        assert gcs.command(400, 1) == ACCEPTED
        armed_at = time.monotonic()
        gcs.expect("HEARTBEAT", timeout=2.0, base_mode=NavState.AUTO_LOITER.base_mode_flags | 128)
        gcs.clear()
        # Disarmed, the vehicle shows its user intention again: Position mode, not armed.
        gcs.expect("HEARTBEAT", timeout=5.0, base_mode=NavState.POSCTL.base_mode_flags)
        took = time.monotonic() - armed_at
        assert 10.0 / SPEED - 0.3 < took < 10.0 / SPEED + 0.8
        armed, disarmed = sim.events("armed")[-1], sim.events("disarmed")[-1]
        assert disarmed["t"] - armed["t"] == pytest.approx(10.0, abs=0.03)
        assert disarmed["reason"] == "auto preflight disarming"

    def test_do_set_actuator_acked_and_applied(self, gcs: GroundStation, sim: SimVehicle) -> None:
        """PX4 acks DO_SET_ACTUATOR and sets all six outputs of set 0, NaN meaning off."""
        assert gcs.command(187, 0.25, NAN, NAN, NAN, NAN, NAN, 0) == ACCEPTED
        state = sim.wait_for(lambda s: s["actuators"][0] == 0.25, 2.0, "actuator 1 at 0.25")
        assert state["actuators"][1:] == [None] * 5


@pytest.mark.flight
@pytest.mark.timeout(60)
def test_harness_leaves_no_process_behind() -> None:
    """stop() ends the child; a second stop() is a no-op; the status is final."""
    sim = SimVehicle(speed_factor=SPEED, ready_timeout=20.0)
    with sim:
        pid = sim.pid
        assert sim.state()["ready"]
    assert sim.returncode == 0
    assert sim.stop() == 0
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


@pytest.mark.flight
@pytest.mark.timeout(60)
def test_ready_after_about_4_simulated_seconds() -> None:
    """Position (and arming) valid 4 s after start, at any speed factor."""
    with SimVehicle(speed_factor=2.0, wait_ready=False) as sim:
        early = sim.state()
        assert not early["ready"]
        ready = sim.wait_for(lambda s: s["ready"], 10.0, "ready")
        assert next(e for e in ready["events"] if e["kind"] == "ready")["t"] == pytest.approx(
            4.0, abs=0.03)
