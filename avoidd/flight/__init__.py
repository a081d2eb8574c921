"""Flight: the PX4 vehicle through MAVSDK 4 (connect, telemetry, missions, offboard).

:class:`Vehicle` is the one entry point (``async with Vehicle.connect(url) as v``); its
state is a :class:`VehicleState`; routes go up as :class:`Waypoint` lists turned into a
:class:`MissionPlan` of MAVLink items (:func:`build_mission`). Failures raise
:class:`avoidd.errors.FlightError`. The simulated vehicle for tests is :mod:`sitl.vehicle`.
"""

from avoidd.flight.mission_items import MissionPlan, RawItem, Waypoint, build_mission
from avoidd.flight.state import (
    Attitude,
    Battery,
    FlightMode,
    GeoPosition,
    Health,
    LandedState,
    MissionProgress,
    PositionNed,
    VehicleState,
    VelocityNed,
)
from avoidd.flight.vehicle import OffboardSession, Vehicle

__all__ = [
    "Attitude",
    "Battery",
    "FlightMode",
    "GeoPosition",
    "Health",
    "LandedState",
    "MissionPlan",
    "MissionProgress",
    "OffboardSession",
    "PositionNed",
    "RawItem",
    "Vehicle",
    "VehicleState",
    "VelocityNed",
    "Waypoint",
    "build_mission",
]
