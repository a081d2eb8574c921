"""Configuration: the vehicle file and per-field files (TOML), validated into frozen models.

``load_vehicle``, ``load_field``, ``load_service`` and ``load_any`` return models or raise
:class:`avoidd.errors.ConfigError` listing every problem, keyed by dotted path
(``radar.baud``, ``boundary[2][0]``). Values for the paper's platform are in
``configs/vehicle.toml``; the models are in :mod:`avoidd.config.models`.
"""

from avoidd.config.loader import (
    ConfigDir,
    load_any,
    load_config_dir,
    load_field,
    load_fields,
    load_service,
    load_vehicle,
)
from avoidd.config.models import (
    PLANNER_METHODS,
    RADAR_PROTOCOLS,
    AirframeConfig,
    AvoidanceConfig,
    BrakingConfig,
    CameraConfig,
    FieldConfig,
    GeoPoint,
    MountingConfig,
    PlannerMethod,
    RadarConfig,
    RadarProtocol,
    SensingConfig,
    ServiceConfig,
    TrackerConfig,
    VehicleConfig,
    check_field_against_vehicle,
)

__all__ = [
    "PLANNER_METHODS",
    "RADAR_PROTOCOLS",
    "AirframeConfig",
    "AvoidanceConfig",
    "BrakingConfig",
    "CameraConfig",
    "ConfigDir",
    "FieldConfig",
    "GeoPoint",
    "MountingConfig",
    "PlannerMethod",
    "RadarConfig",
    "RadarProtocol",
    "SensingConfig",
    "ServiceConfig",
    "TrackerConfig",
    "VehicleConfig",
    "check_field_against_vehicle",
    "load_any",
    "load_config_dir",
    "load_field",
    "load_fields",
    "load_service",
    "load_vehicle",
]
