"""The vehicle's telemetry state, as plain frozen values (no MAVSDK types leak out).

:class:`VehicleState` is replaced, never mutated, on every telemetry update, so a reference
taken by a caller stays consistent. Fields are ``None`` until the first message that sets them
has arrived. Frames and units are MAVSDK's (and PX4's):

* ``position_ned``/``velocity_ned``: PX4's local NED frame (LOCAL_POSITION_NED), whose origin
  is where the vehicle's estimator started — usually the boot position, **not** home and not
  where the vehicle stands now. On the ground ``down`` is not 0 (PX4 SIH drifts 0.2–0.8 m), so
  judge "landed" by :attr:`VehicleState.in_air`, never by ``down``.
* ``position``: WGS-84 latitude/longitude, altitude AMSL and relative to home
  (GLOBAL_POSITION_INT); ``home``: HOME_POSITION, set by PX4 at every arming.
* ``position_t_s``/``position_ned_t_s``: ``time.monotonic()`` when the last GLOBAL_POSITION /
  LOCAL_POSITION_NED update was applied (on the event loop, a queue hop after MAVSDK's callback:
  typically well under a millisecond, longer only when the loop is busy). It is the clock of the
  sensors' ``t_rx`` and of the fusion loop's obstacles, so a pose can be looked up at an
  obstacle's timestamp (:mod:`avoidd.perception.pose_history`). Arrival time, not PX4's
  estimate time: both streams lag the world by the link and estimator delay, which is not known
  here (``updated_s`` is the stamp of *any* field's update).
* ``attitude``: roll and pitch in degrees (ATTITUDE, MAVSDK's ``attitude_euler``; roll
  positive right wing down, pitch positive nose up), for placing what the body-fixed radar
  sees (:mod:`avoidd.perception.pose_history`): a multicopter pitches 10–15° to accelerate.
* ``mission``: MAVSDK MissionRaw progress in raw item indices; ``total`` is only known to the
  MAVSDK instance that uploaded or downloaded the mission (MAVSDK keeps it per plugin).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class FlightMode(enum.Enum):
    """MAVSDK's flight modes (``mavsdk.plugins.telemetry.FlightMode``) as decoded for PX4."""

    UNKNOWN = "UNKNOWN"
    READY = "READY"
    TAKEOFF = "TAKEOFF"
    HOLD = "HOLD"
    MISSION = "MISSION"
    RETURN_TO_LAUNCH = "RETURN_TO_LAUNCH"
    LAND = "LAND"
    OFFBOARD = "OFFBOARD"
    FOLLOW_ME = "FOLLOW_ME"
    MANUAL = "MANUAL"
    ALTCTL = "ALTCTL"
    POSCTL = "POSCTL"
    ACRO = "ACRO"
    STABILIZED = "STABILIZED"
    RATTITUDE = "RATTITUDE"

    @classmethod
    def from_name(cls, name: str) -> FlightMode:
        """The mode of a MAVSDK enum member name; UNKNOWN for names added after this list."""
        member = cls.__members__.get(name)
        return member if member is not None else cls.UNKNOWN


class LandedState(enum.Enum):
    """EXTENDED_SYS_STATE ``landed_state`` as MAVSDK reports it."""

    UNKNOWN = "UNKNOWN"
    ON_GROUND = "ON_GROUND"
    IN_AIR = "IN_AIR"
    TAKING_OFF = "TAKING_OFF"
    LANDING = "LANDING"

    @classmethod
    def from_name(cls, name: str) -> LandedState:
        member = cls.__members__.get(name)
        return member if member is not None else cls.UNKNOWN


@dataclass(frozen=True, slots=True)
class PositionNed:
    """A point in PX4's local NED frame, metres."""

    north_m: float
    east_m: float
    down_m: float

    def distance_to(self, other: PositionNed) -> float:
        return math.dist((self.north_m, self.east_m, self.down_m),
                         (other.north_m, other.east_m, other.down_m))

    def horizontal_distance_to(self, other: PositionNed) -> float:
        return math.hypot(self.north_m - other.north_m, self.east_m - other.east_m)


@dataclass(frozen=True, slots=True)
class VelocityNed:
    """A velocity in the local NED frame, m/s."""

    north_mps: float
    east_mps: float
    down_mps: float

    @property
    def ground_speed_mps(self) -> float:
        return math.hypot(self.north_mps, self.east_mps)


@dataclass(frozen=True, slots=True)
class GeoPosition:
    """WGS-84 position; ``rel_alt_m`` is above home (NaN where it has no meaning)."""

    lat_deg: float
    lon_deg: float
    abs_alt_m: float
    rel_alt_m: float = math.nan


@dataclass(frozen=True, slots=True)
class Health:
    """MAVSDK's health flags (from SYS_STATUS and HOME_POSITION)."""

    global_position_ok: bool
    home_position_ok: bool
    local_position_ok: bool
    armable: bool


@dataclass(frozen=True, slots=True)
class Battery:
    """Battery as MAVSDK reports it: remaining 0–100 %, total voltage."""

    remaining_percent: float
    voltage_v: float


@dataclass(frozen=True, slots=True)
class MissionProgress:
    """MissionRaw progress: the raw item being flown to and the item count."""

    current: int
    total: int

    @property
    def finished(self) -> bool:
        """Every item reached (MAVSDK sets ``current = last reached + 1``)."""
        return self.total > 0 and self.current >= self.total


@dataclass(frozen=True, slots=True)
class Attitude:
    """Roll and pitch in degrees (3-2-1 Tait–Bryan, as MAVSDK's ``EulerAngle``)."""

    roll_deg: float
    pitch_deg: float


@dataclass(frozen=True, slots=True)
class VehicleState:
    """One consistent snapshot of everything the vehicle reported."""

    connected: bool = False
    armed: bool | None = None
    in_air: bool | None = None
    landed_state: LandedState = LandedState.UNKNOWN
    flight_mode: FlightMode = FlightMode.UNKNOWN
    position_ned: PositionNed | None = None
    velocity_ned: VelocityNed | None = None
    position: GeoPosition | None = None
    home: GeoPosition | None = None
    home_ned: PositionNed | None = None
    heading_deg: float | None = None
    attitude: Attitude | None = None
    mission: MissionProgress | None = None
    battery: Battery | None = None
    health: Health | None = None
    updated_s: float = 0.0
    position_t_s: float | None = None
    position_ned_t_s: float | None = None
