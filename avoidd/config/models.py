"""The configuration models: one vehicle file and one file per field, validated with pydantic.

Every model is frozen, strict (a TOML string is never coerced into a number) and forbids unknown
keys. Units are in the key names (``_m``, ``_mps``, ``_mps2``, ``_deg``, ``_s``, ``_hz``).

Checks that involve two keys raise :class:`CrossFieldError`, which carries one ``(key, reason)``
per problem so the loader reports each under its own dotted key; each reason names both keys.

Where the values come from (Remote Sens. 2021, 13, 3364): the airframe envelope, camera and
radar performance from Table 1 (§2.1); the sensor mounting and its translation T from §2.2.1
Eq. 4 with the §3.1 measurements; the intrinsic matrix M1 from Table 3; the warning distance and
the spraying speed/altitude from §2.6; the planner variants from §2.4 and Table 5. The values
themselves live in ``configs/vehicle.toml`` with their sources; the only defaults here are ones
that do not describe a particular vehicle (camera source, zero distortion and rotation, planner).
"""

from __future__ import annotations

import math
from typing import Annotated, ClassVar, Literal, get_args

import numpy as np
import numpy.typing as npt
from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, model_validator

from avoidd.config import _geometry as geo
from avoidd.errors import ConfigProblem

RadarProtocol = Literal["ti-mmwave", "nra24", "ld2451"]
PlannerMethod = Literal["traditional", "dynamic", "search_point", "improved", "smooth"]
RADAR_PROTOCOLS: tuple[str, ...] = get_args(RadarProtocol)
PLANNER_METHODS: tuple[str, ...] = get_args(PlannerMethod)

STANDARD_BAUDS: tuple[int, ...] = (
    1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 256000, 460800, 500000, 576000,
    921600, 1000000, 1152000, 1500000, 2000000, 2500000, 3000000, 3500000, 4000000,
)
# OpenCV's distortion models: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]].
DISTORTION_LENGTHS: tuple[int, ...] = (4, 5, 8, 12, 14)
# Beyond this the planner cannot replan at the camera rate (the paper's grids are 30² to 50²).
MAX_GRID_CELLS = 1_000_000


class CrossFieldError(ValueError):
    """One or more problems spanning several keys; keys are relative to the failing model."""

    def __init__(self, problems: list[tuple[str, str]]) -> None:
        self.problems = problems
        super().__init__("; ".join(f"{key}: {reason}" for key, reason in problems))


def _raise_if(problems: list[tuple[str, str]]) -> None:
    if problems:
        raise CrossFieldError(problems)


def _as_tuple(value: object) -> object:
    """TOML arrays arrive as lists; strict mode only accepts tuples for tuple fields."""
    return tuple(value) if isinstance(value, list) else value


def _int_as_str(value: object) -> object:
    """A camera given as a bare device index (``source = 0``) means the string ``"0"``."""
    if isinstance(value, int) and not isinstance(value, bool):
        return str(value)
    return value


def _check_baud(value: int) -> int:
    if value not in STANDARD_BAUDS:
        msg = (f"{value} is not a standard baud rate; expected one of "
               f"{', '.join(map(str, STANDARD_BAUDS))}")
        raise ValueError(msg)
    return value


def _check_distortion(value: tuple[float, ...]) -> tuple[float, ...]:
    if len(value) not in DISTORTION_LENGTHS:
        msg = (f"must have 4, 5, 8, 12 or 14 coefficients (OpenCV: k1 k2 p1 p2 [k3 [k4 k5 k6 "
               f"[s1 s2 s3 s4 [tx ty]]]]), got {len(value)}")
        raise ValueError(msg)
    return value


def _check_not_blank(value: str) -> str:
    if not value.strip():
        msg = "must not be blank"
        raise ValueError(msg)
    return value


def _check_lat(value: float) -> float:
    if not -90.0 <= value <= 90.0:
        msg = f"latitude must be within [-90, 90] degrees, got {value!r}"
        raise ValueError(msg)
    return value


def _check_lon(value: float) -> float:
    if not -180.0 <= value <= 180.0:
        msg = f"longitude must be within [-180, 180] degrees, got {value!r}"
        raise ValueError(msg)
    return value


Latitude = Annotated[float, AfterValidator(_check_lat)]
Longitude = Annotated[float, AfterValidator(_check_lon)]
LatLonPair = Annotated[tuple[Latitude, Longitude], BeforeValidator(_as_tuple)]


def _check_polygon(value: tuple[tuple[float, float], ...]) -> tuple[tuple[float, float], ...]:
    """≥ 3 distinct vertices, non-zero area, simple; a closing repeat of vertex 0 is dropped."""
    vertices = value[:-1] if len(value) > 1 and value[-1] == value[0] else value
    seen: dict[tuple[float, float], int] = {}
    for i, vertex in enumerate(vertices):
        if vertex in seen:
            msg = f"vertex {i} repeats vertex {seen[vertex]} ({list(vertex)})"
            raise ValueError(msg)
        seen[vertex] = i
    if len(vertices) < 3:
        msg = f"a polygon needs at least 3 distinct [lat, lon] vertices, got {len(vertices)}"
        raise ValueError(msg)
    defect = geo.polygon_defect(geo.project(vertices, vertices[0]))
    if defect is not None:
        raise ValueError(defect)
    return vertices


Polygon = Annotated[tuple[LatLonPair, ...], BeforeValidator(_as_tuple),
                    AfterValidator(_check_polygon)]


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)


class _Section(_Model):
    """A ``[section]`` of the vehicle file; ``SECTION`` names it in cross-field messages."""

    SECTION: ClassVar[str] = ""

    def _k(self, key: str) -> str:
        return f"{self.SECTION}.{key}"


# --------------------------------------------------------------------------------------------
# Vehicle
# --------------------------------------------------------------------------------------------


class AirframeConfig(_Section):
    """The multicopter and its flight envelope (Table 1)."""

    SECTION: ClassVar[str] = "airframe"

    wheelbase_m: float = Field(gt=0, le=10, description="Motor-to-motor diagonal, metres.")
    min_speed_mps: float = Field(ge=0, le=30, description="Slowest commanded cruise speed.")
    max_speed_mps: float = Field(gt=0, le=30, description="Fastest commanded cruise speed.")
    max_accel_mps2: float = Field(gt=0, le=20, description="Horizontal acceleration limit.")
    max_brake_mps2: float = Field(
        gt=0, le=20, description="Deceleration limit of the airframe (the simulator's envelope; "
        "the warning distance uses the measured [braking] table).")
    max_altitude_m: float = Field(gt=0, le=120, description="Highest allowed flight altitude.")

    @model_validator(mode="after")
    def _check(self) -> AirframeConfig:
        problems: list[tuple[str, str]] = []
        if self.min_speed_mps > self.max_speed_mps:
            problems.append(("min_speed_mps", f"must not exceed {self._k('max_speed_mps')} "
                             f"({self.max_speed_mps}), got {self.min_speed_mps}"))
        _raise_if(problems)
        return self


class BrakingConfig(_Section):
    """How far the vehicle really travels after PX4 is told to stop (Hold), by speed.

    ``stop_distance_m[i]`` is the distance flown from the moment the stop command (MAVLink
    DO_SET_MODE → Hold, what ``pause_mission`` sends) is sent at ground speed
    ``speeds_mps[i]`` until the vehicle stops moving forward (the farthest point it reaches).
    PX4's stop is a jerk-limited trajectory with a slow tail, not a constant deceleration, so
    the distance is measured, not computed: by ``avoidctl brake-test`` on the vehicle itself,
    or, in the shipped file, from PX4 v1.16 SIH traces. Between the measured speeds the
    distance is interpolated linearly (it is convex in v, so this errs long); below the first
    it falls linearly to 0 at rest; above the last it grows as Δ(v²)/2a with the marginal
    deceleration a of the last two points, the smallest the measurements support.
    """

    SECTION: ClassVar[str] = "braking"

    speeds_mps: Annotated[tuple[Annotated[float, Field(gt=0, le=30)], ...],
                          BeforeValidator(_as_tuple)] = Field(
        description="Ground speeds at the stop command, increasing.")
    stop_distance_m: Annotated[tuple[Annotated[float, Field(gt=0, le=200)], ...],
                               BeforeValidator(_as_tuple)] = Field(
        description="Distance flown after the stop command at each speed.")
    source: str = Field(min_length=1, description="Where the figures come from.")

    @model_validator(mode="after")
    def _check(self) -> BrakingConfig:
        problems: list[tuple[str, str]] = []
        v, d = self.speeds_mps, self.stop_distance_m
        if len(v) != len(d):
            problems.append(("stop_distance_m", f"must have one entry per "
                             f"{self._k('speeds_mps')} ({len(v)}), got {len(d)}"))
        elif len(v) < 2:
            problems.append(("speeds_mps", f"needs at least 2 measured speeds, got {len(v)}"))
        else:
            for i in range(1, len(v)):
                if v[i] <= v[i - 1]:
                    problems.append((f"speeds_mps[{i}]", f"must be greater than "
                                     f"speeds_mps[{i - 1}] ({v[i - 1]}), got {v[i]}"))
                elif d[i] <= d[i - 1]:
                    problems.append((f"stop_distance_m[{i}]", f"must be greater than "
                                     f"stop_distance_m[{i - 1}] ({d[i - 1]}): a faster vehicle "
                                     f"does not stop shorter, got {d[i]}"))
        _raise_if(problems)
        return self

    def stop_distance_at(self, speed_mps: float) -> float:
        """Distance flown after the stop command at ``speed_mps`` (see the class docstring)."""
        v, d = self.speeds_mps, self.stop_distance_m
        s = max(0.0, speed_mps)
        if s <= v[0]:
            return d[0] * s / v[0]
        for i in range(1, len(v)):
            if s <= v[i]:
                u = (s - v[i - 1]) / (v[i] - v[i - 1])
                return d[i - 1] + u * (d[i] - d[i - 1])
        a = (v[-1] ** 2 - v[-2] ** 2) / (2.0 * (d[-1] - d[-2]))
        return d[-1] + (s * s - v[-1] ** 2) / (2.0 * a)


class MountingConfig(_Section):
    """Sensor positions on the airframe (§2.2.1 Eq. 4, values in §3.1).

    Body frame: origin at the flight-controller mount, Y towards the nose, Z up. Heights are
    above the ground with the vehicle standing level; horizontal distances are along Y.
    """

    SECTION: ClassVar[str] = "mounting"

    h_u_m: float = Field(gt=0, le=5, description="H_u: height of the body-frame origin.")
    h_r_m: float = Field(gt=0, le=5, description="H_r: height of the radar origin.")
    l_r_m: float = Field(ge=-5, le=5, description="L_r: radar origin forward of the body origin.")
    h_c_m: float = Field(gt=0, le=5, description="H_c: height of the camera origin.")
    l_c_m: float = Field(ge=-5, le=5, description="L_c: camera origin forward of the body origin.")
    camera_roll_deg: float = Field(0.0, ge=-180, le=180, description="Camera roll vs. the body.")
    camera_pitch_deg: float = Field(0.0, ge=-90, le=90, description="Camera pitch vs. the body.")
    camera_yaw_deg: float = Field(0.0, ge=-180, le=180, description="Camera yaw vs. the body.")

    @property
    def radar_translation_m(self) -> npt.NDArray[np.float64]:
        """T_r = [0, L_r, H_r − H_u]: the radar relative to the body frame (Eq. 4)."""
        return np.array([0.0, self.l_r_m, self.h_r_m - self.h_u_m])

    @property
    def camera_translation_m(self) -> npt.NDArray[np.float64]:
        """T_c = [0, L_c, H_c − H_u]: the camera relative to the body frame (Eq. 4)."""
        return np.array([0.0, self.l_c_m, self.h_c_m - self.h_u_m])

    @property
    def radar_to_camera_m(self) -> npt.NDArray[np.float64]:
        """T = T_r − T_c = [0, L_r − L_c, H_r − H_c] in metres (Eq. 4; §3.1: [0, 130, −280] mm)."""
        return np.array([0.0, self.l_r_m - self.l_c_m, self.h_r_m - self.h_c_m])


class CameraConfig(_Section):
    """The monocular camera: where frames come from and its intrinsics (Table 1, Table 3)."""

    SECTION: ClassVar[str] = "camera"

    source: Annotated[str, BeforeValidator(_int_as_str), AfterValidator(_check_not_blank)] = Field(
        "0", description="Device index, device path, file, URL or GStreamer pipeline.")
    width: int = Field(gt=0, le=16384, description="Image width, pixels.")
    height: int = Field(gt=0, le=16384, description="Image height, pixels.")
    fps: float = Field(gt=0, le=1000, description="Frame rate, frames per second.")
    fx: float = Field(gt=0, description="Focal length along x, pixels (M1[0,0]).")
    fy: float = Field(gt=0, description="Focal length along y, pixels (M1[1,1]).")
    cx: float = Field(description="Principal point x, pixels (M1[0,2]).")
    cy: float = Field(description="Principal point y, pixels (M1[1,2]).")
    distortion: Annotated[tuple[float, ...], BeforeValidator(_as_tuple),
                          AfterValidator(_check_distortion)] = Field(
        (0.0, 0.0, 0.0, 0.0, 0.0), description="OpenCV distortion coefficients (4/5/8/12/14).")

    @model_validator(mode="after")
    def _check(self) -> CameraConfig:
        problems: list[tuple[str, str]] = []
        if not 0 < self.cx < self.width:
            problems.append(("cx", f"principal point must lie inside the image, 0 < cx < "
                             f"{self._k('width')} ({self.width}), got {self.cx}"))
        if not 0 < self.cy < self.height:
            problems.append(("cy", f"principal point must lie inside the image, 0 < cy < "
                             f"{self._k('height')} ({self.height}), got {self.cy}"))
        _raise_if(problems)
        return self

    @property
    def camera_matrix(self) -> npt.NDArray[np.float64]:
        """M1, the 3×3 intrinsic matrix of Eq. 3 / Table 3."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> npt.NDArray[np.float64]:
        """The distortion coefficients as the 1-D array OpenCV expects."""
        return np.array(self.distortion, dtype=np.float64)

    @property
    def half_fov_deg(self) -> tuple[float, float]:
        """Smallest horizontal and vertical half field of view, from the principal point out."""
        h = min(math.atan(self.cx / self.fx), math.atan((self.width - self.cx) / self.fx))
        v = min(math.atan(self.cy / self.fy), math.atan((self.height - self.cy) / self.fy))
        return (math.degrees(h), math.degrees(v))


class RadarConfig(_Section):
    """The millimetre-wave radar: link and performance (Table 1)."""

    SECTION: ClassVar[str] = "radar"

    protocol: RadarProtocol = Field(description="Decoder name: ti-mmwave, nra24 or ld2451.")
    port: str = Field(min_length=1, description="Serial device, e.g. /dev/ttyTHS1.")
    baud: Annotated[int, AfterValidator(_check_baud)] = Field(description="UART baud rate.")
    fov_azimuth_deg: float = Field(gt=0, lt=90, description="Horizontal half-angle (±).")
    fov_elevation_deg: float = Field(gt=0, lt=90, description="Vertical half-angle (±).")
    min_range_m: float = Field(ge=0, description="Nearest detectable range (blind zone edge).")
    max_range_m: float = Field(gt=0, le=500, description="Farthest detectable range.")
    rate_hz: float = Field(gt=0, le=1000, description="Frame (sampling) rate.")
    range_accuracy_m: float = Field(gt=0, le=10, description="Range measurement accuracy.")
    stale_after_s: float = Field(gt=0, le=10, description="Radar data older than this is stale.")

    @model_validator(mode="after")
    def _check(self) -> RadarConfig:
        problems: list[tuple[str, str]] = []
        if self.min_range_m >= self.max_range_m:
            problems.append(("min_range_m", f"must be less than {self._k('max_range_m')} "
                             f"({self.max_range_m}), got {self.min_range_m}"))
        if self.stale_after_s < 1.0 / self.rate_hz:
            problems.append(("stale_after_s", f"must be at least one frame period, 1/"
                             f"{self._k('rate_hz')} = {1.0 / self.rate_hz:.4g} s, got "
                             f"{self.stale_after_s}; every frame would be stale on arrival"))
        _raise_if(problems)
        return self


class AvoidanceConfig(_Section):
    """Warning distance, local planning grid and planner (§2.4, §2.6).

    ``grid_extent_m`` is ``[ahead, across]``: the grid reaches ``ahead`` metres along the flight
    direction from the vehicle and spans ``across`` metres centred on the track (±across/2).
    """

    SECTION: ClassVar[str] = "avoidance"

    warning_distance_m: float = Field(gt=0, description="Obstacle range that starts avoidance.")
    min_warning_distance_m: float = Field(
        gt=0, description="Floor for the speed-dependent warning distance v·t + v²/2a + r.")
    latency_s: float = Field(gt=0, le=5, description="Sensing + planning latency t in v·t.")
    safety_margin_m: float = Field(ge=0, le=20, description="Clearance r kept from obstacles.")
    grid_resolution_m: float = Field(gt=0, le=5, description="Side of one planning-grid cell.")
    grid_extent_m: Annotated[tuple[Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)]],
                             BeforeValidator(_as_tuple)] = Field(
        description="[ahead, across] size of the local planning grid.")
    planner_method: PlannerMethod = Field("improved", description="A* variant (§2.4, Table 5).")
    planning_horizon_s: float = Field(
        3.0, ge=0, le=30, description="Plan the detour from motion this many seconds of "
        "flight before the braking point.")
    acceptance_radius_m: float = Field(gt=0, description="A waypoint this close counts as reached.")
    setpoint_timeout_s: float = Field(
        gt=0, le=10, description="Watchdog: hold position if no new setpoint for this long.")

    @property
    def grid_shape_cells(self) -> tuple[int, int]:
        """``(ahead, across)`` size of the planning grid in cells."""
        ahead, across = self.grid_extent_m
        return (round(ahead / self.grid_resolution_m), round(across / self.grid_resolution_m))

    @model_validator(mode="after")
    def _check(self) -> AvoidanceConfig:
        problems: list[tuple[str, str]] = []
        if self.min_warning_distance_m > self.warning_distance_m:
            problems.append(("min_warning_distance_m", f"must not exceed "
                             f"{self._k('warning_distance_m')} ({self.warning_distance_m}), "
                             f"got {self.min_warning_distance_m}"))
        res = self.grid_resolution_m
        for i, extent in enumerate(self.grid_extent_m):
            cells = extent / res
            if abs(cells - round(cells)) > 1e-6 * max(1.0, cells):
                problems.append((f"grid_extent_m[{i}]", f"must be a whole number of "
                                 f"{self._k('grid_resolution_m')} ({res}) cells, got {extent}"))
        if self.grid_extent_m[0] <= self.warning_distance_m:
            problems.append(("grid_extent_m[0]", f"the grid must reach beyond "
                             f"{self._k('warning_distance_m')} ({self.warning_distance_m}) "
                             f"ahead, got {self.grid_extent_m[0]}"))
        rows, cols = self.grid_shape_cells
        if rows * cols > MAX_GRID_CELLS:
            problems.append(("grid_resolution_m", f"{self._k('grid_extent_m')} at {res} m gives "
                             f"{rows}x{cols} = {rows * cols} cells; at most {MAX_GRID_CELLS}"))
        if self.acceptance_radius_m >= self.warning_distance_m:
            problems.append(("acceptance_radius_m", f"must be less than "
                             f"{self._k('warning_distance_m')} ({self.warning_distance_m}), "
                             f"got {self.acceptance_radius_m}"))
        if self.latency_s >= self.setpoint_timeout_s:
            problems.append(("latency_s", f"must be less than {self._k('setpoint_timeout_s')} "
                             f"({self.setpoint_timeout_s}), got {self.latency_s}; the watchdog "
                             "would trip while a plan is still being computed"))
        _raise_if(problems)
        return self


class TrackerConfig(_Section):
    """The obstacle tracker (:mod:`avoidd.perception.tracker`): gate, confirmation, refinement.

    The paper passes each fused frame to the planner (§2.2.2) and has no tracker; every value
    is ours, justified in ``configs/vehicle.toml`` and the tracker's module docstring.
    """

    SECTION: ClassVar[str] = "tracker"

    azimuth_sigma_deg: float = Field(
        gt=0, le=20, description="Bearing error of one detection (sigma); the radar's datasheet "
        "(Table 1) gives none.")
    pose_sigma_m: float = Field(
        ge=0, le=10, description="Error of the vehicle's own position at a detection (sigma).")
    gate_sigma: float = Field(
        gt=0, le=10, description="Association gate: this many sigmas of a detection, plus half "
        "the obstacle's width.")
    max_gate_m: float = Field(gt=0, le=50, description="Largest association gate radius.")
    confirm_n: int = Field(ge=2, le=1000, description="Detections needed to confirm a track…")
    confirm_m: int = Field(ge=2, le=1000, description="…within the last this many camera frames.")
    radar_only_width_m: float = Field(
        gt=0, le=20, description="Width of an obstacle the camera has not measured.")
    fused_width_n: int = Field(
        ge=1, le=1000, description="Fused detections before the camera's width replaces "
        "radar_only_width_m.")
    outlier_sigma: float = Field(
        gt=0, le=20, description="A detection this many sigmas from the estimate is left out of "
        "it (still counted as a hit).")
    update_m: float = Field(
        gt=0, le=10, description="Report an update when the centre moves or the width changes "
        "by more than this.")
    stale_after_s: float = Field(
        gt=0, le=600, description="A track not detected for this long is marked stale (kept).")
    max_tracks: int = Field(ge=1, le=100_000, description="Most tracks held at once.")
    min_height_m: float = Field(
        ge=0, le=10, description="A radar return from lower than this above the ground is the "
        "ground (or the crop), not an obstacle.")

    @model_validator(mode="after")
    def _check(self) -> TrackerConfig:
        problems: list[tuple[str, str]] = []
        if self.confirm_n > self.confirm_m:
            problems.append(("confirm_n", f"must not exceed {self._k('confirm_m')} "
                             f"({self.confirm_m}), got {self.confirm_n}"))
        _raise_if(problems)
        return self


SensorLostPolicy = Literal["hold", "hold_for_operator"]
CameraLostPolicy = Literal["radar_only", "hold", "hold_for_operator"]


class SensingConfig(_Section):
    """What the run does when a sensor goes away ("blind is not clear"), and how far ahead the
    fusion works (:mod:`avoidd.service`). The paper flies with both sensors up; all ours."""

    SECTION: ClassVar[str] = "sensing"

    radar_lost: SensorLostPolicy = Field(
        description='Radar stale while flying the route: "hold" stops (PX4 Hold) and resumes '
        'when it is back; "hold_for_operator" stops and ends the run held.')
    camera_lost: CameraLostPolicy = Field(
        description='Camera silent: "radar_only" flies on with radar-only obstacles of '
        'tracker.radar_only_width_m; "hold" / "hold_for_operator" as for the radar.')
    camera_timeout_s: float = Field(
        gt=0, le=10, description="No camera frame for this long: the camera is lost.")
    radar_lost_after_s: float = Field(
        ge=0, le=5, description="Radar stale (radar.stale_after_s) this much longer: the radar "
        "is lost and the run goes blind.")
    resume_after_s: float = Field(
        gt=0, le=60, description="A lost sensor must deliver again for this long before the "
        "run goes on.")
    max_blind_s: float = Field(
        gt=0, le=3600, description="Held blind longer than this: the run ends held and the "
        "operator takes over.")
    lead_s: float = Field(
        gt=0, le=30, description="Extract contours from this many seconds of flight before the "
        "planning horizon, so that a track is confirmed when the run needs it.")

    @model_validator(mode="after")
    def _check(self) -> SensingConfig:
        problems: list[tuple[str, str]] = []
        if self.resume_after_s >= self.max_blind_s:
            problems.append(("resume_after_s", f"must be less than {self._k('max_blind_s')} "
                             f"({self.max_blind_s}), got {self.resume_after_s}; the run could "
                             "never resume"))
        _raise_if(problems)
        return self


class VehicleConfig(_Model):
    """One vehicle: airframe, sensor mounting, camera, radar and avoidance settings."""

    kind: Literal["vehicle"] = Field(description='File type marker; must be "vehicle".')
    airframe: AirframeConfig = Field(description="Airframe and flight envelope.")
    mounting: MountingConfig = Field(description="Radar and camera positions on the airframe.")
    camera: CameraConfig = Field(description="Monocular camera.")
    radar: RadarConfig = Field(description="Millimetre-wave radar.")
    avoidance: AvoidanceConfig = Field(description="Obstacle avoidance and planning.")
    braking: BrakingConfig = Field(description="Measured stopping distances (brake-test).")
    tracker: TrackerConfig = Field(description="Obstacle tracker (association, confirmation).")
    sensing: SensingConfig = Field(description="Sensor loss policy and the fusion's reach.")

    def stopping_distance_m(self, speed_mps: float) -> float:
        """v·t + d_stop(v) + r: distance flown during the latency, PX4's measured stop
        (:meth:`BrakingConfig.stop_distance_at`), plus the safety margin."""
        a = self.avoidance
        return (speed_mps * a.latency_s + self.braking.stop_distance_at(speed_mps)
                + a.safety_margin_m)

    @model_validator(mode="after")
    def _check(self) -> VehicleConfig:
        af, mnt, cam = self.airframe, self.mounting, self.camera
        rad, av = self.radar, self.avoidance
        problems: list[tuple[str, str]] = []
        if av.min_warning_distance_m < rad.min_range_m:
            problems.append(("avoidance.min_warning_distance_m", f"must be at least "
                             f"radar.min_range_m ({rad.min_range_m}), got "
                             f"{av.min_warning_distance_m}; nearer obstacles are in the radar's "
                             "blind zone"))
        if av.warning_distance_m > rad.max_range_m:
            problems.append(("avoidance.warning_distance_m", f"must be within the radar's range, "
                             f"at most radar.max_range_m ({rad.max_range_m}), got "
                             f"{av.warning_distance_m}"))
        stop = self.stopping_distance_m(af.max_speed_mps)
        if stop > rad.max_range_m:
            problems.append(("airframe.max_speed_mps", f"at {af.max_speed_mps} m/s the stopping "
                             f"distance v·t + d_stop(v) + r = {stop:.2f} m (avoidance.latency_s, "
                             "the braking table, avoidance.safety_margin_m) exceeds "
                             f"radar.max_range_m ({rad.max_range_m})"))
        if stop > av.grid_extent_m[0]:
            problems.append(("avoidance.grid_extent_m[0]", f"must cover the stopping distance "
                             f"at airframe.max_speed_mps ({stop:.2f} m), got "
                             f"{av.grid_extent_m[0]}"))
        for key, value in (("l_r_m", mnt.l_r_m), ("l_c_m", mnt.l_c_m)):
            if abs(value) > af.wheelbase_m:
                problems.append((f"mounting.{key}", f"must be within airframe.wheelbase_m "
                                 f"({af.wheelbase_m}) of the body origin, got {value} "
                                 "(metres, not millimetres)"))
        if av.latency_s < 1.0 / cam.fps:
            problems.append(("avoidance.latency_s", f"must be at least one camera frame, "
                             f"1/camera.fps = {1.0 / cam.fps:.4g} s, got {av.latency_s}; "
                             "fusion runs at the camera rate (§2.2.2)"))
        half_h, half_v = cam.half_fov_deg
        view_h = half_h - abs(mnt.camera_yaw_deg)
        view_v = half_v - abs(mnt.camera_pitch_deg)
        if rad.fov_azimuth_deg > view_h:
            problems.append(("radar.fov_azimuth_deg", f"±{rad.fov_azimuth_deg}° exceeds the "
                             f"camera's horizontal half field of view ±{view_h:.1f}° (from "
                             "camera.width, camera.fx, camera.cx, mounting.camera_yaw_deg); "
                             "radar targets would fall outside the image"))
        if rad.fov_elevation_deg > view_v:
            problems.append(("radar.fov_elevation_deg", f"±{rad.fov_elevation_deg}° exceeds the "
                             f"camera's vertical half field of view ±{view_v:.1f}° (from "
                             "camera.height, camera.fy, camera.cy, mounting.camera_pitch_deg); "
                             "radar targets would fall outside the image"))
        _raise_if(problems)
        return self


# --------------------------------------------------------------------------------------------
# Field
# --------------------------------------------------------------------------------------------


class GeoPoint(_Model):
    """A WGS-84 position."""

    lat: Latitude = Field(description="Latitude, degrees north.")
    lon: Longitude = Field(description="Longitude, degrees east.")


class FieldConfig(_Model):
    """One field to spray: its outline, no-fly zones inside it and the spraying pattern (§2.6).

    Polygons are lists of ``[lat, lon]`` pairs (degrees, WGS-84), in either winding order; a
    closing repeat of the first vertex is accepted and dropped.
    """

    kind: Literal["field"] = Field(description='File type marker; must be "field".')
    name: Annotated[str, AfterValidator(_check_not_blank)] = Field(description="Field name.")
    boundary: Polygon = Field(description="Field outline, [lat, lon] vertices.")
    exclusion_zones: Annotated[tuple[Polygon, ...], BeforeValidator(_as_tuple)] = Field(
        (), description="Areas inside the field never to be overflown (trees, poles, ponds).")
    spray_altitude_m: float = Field(gt=0, le=120, description="Spraying height above ground.")
    speed_mps: float = Field(gt=0, le=30, description="Spraying ground speed.")
    swath_width_m: float = Field(gt=0, le=50, description="Width sprayed by one pass.")
    row_heading_deg: float = Field(
        ge=0, lt=360, description="Direction the rows are flown, degrees clockwise from north.")
    headland_margin_m: float = Field(
        0.0, ge=0, le=100, description="Unsprayed strip kept inside the boundary.")
    takeoff: GeoPoint = Field(description="Take-off and landing point.")

    @model_validator(mode="after")
    def _check(self) -> FieldConfig:
        origin = self.boundary[0]
        outline = geo.project(self.boundary, origin)
        zones = [geo.project(zone, origin) for zone in self.exclusion_zones]
        problems: list[tuple[str, str]] = []
        for i, zone in enumerate(zones):
            if not geo.polygons_overlap(zone, outline):
                problems.append((f"exclusion_zones[{i}]", "lies entirely outside the boundary"))
        (takeoff,) = geo.project([(self.takeoff.lat, self.takeoff.lon)], origin)
        if not geo.point_in_polygon(takeoff, outline):
            problems.append(("takeoff", "must be inside the boundary"))
        for i, zone in enumerate(zones):
            if geo.point_in_polygon(takeoff, zone):
                problems.append(("takeoff", f"is inside exclusion_zones[{i}]"))
        width = geo.min_width(outline)
        if 2 * self.headland_margin_m >= width:
            problems.append(("headland_margin_m", f"{self.headland_margin_m} m on each side "
                             f"leaves nothing to spray: the boundary is {width:.1f} m across at "
                             "its narrowest"))
        _raise_if(problems)
        return self


def check_field_against_vehicle(field: FieldConfig, vehicle: VehicleConfig) -> list[ConfigProblem]:
    """Problems flying ``field`` with ``vehicle``; keys are the field file's."""
    af = vehicle.airframe
    problems: list[ConfigProblem] = []
    if not af.min_speed_mps <= field.speed_mps <= af.max_speed_mps:
        problems.append(ConfigProblem("speed_mps", f"must be within the vehicle's "
                                      f"airframe.min_speed_mps..airframe.max_speed_mps "
                                      f"({af.min_speed_mps}..{af.max_speed_mps}), "
                                      f"got {field.speed_mps}"))
    if field.spray_altitude_m > af.max_altitude_m:
        problems.append(ConfigProblem("spray_altitude_m", f"must not exceed the vehicle's "
                                      f"airframe.max_altitude_m ({af.max_altitude_m}), "
                                      f"got {field.spray_altitude_m}"))
    return problems


# --------------------------------------------------------------------------------------------
# Service (avoidd serve)
# --------------------------------------------------------------------------------------------


#: The control socket when neither ``[service] socket`` nor ``$RUNTIME_DIRECTORY`` says.
DEFAULT_RUNTIME_DIR = "/run/avoidd"
DEFAULT_STATE_DIR = "/var/lib/avoidd"


class ServiceSection(_Section):
    """``[service]`` of ``avoidd.toml``: how the long-running daemon reaches PX4 and where it
    keeps its socket and its state (:mod:`avoidd.daemon`)."""

    SECTION: ClassVar[str] = "service"

    connect: Annotated[str, AfterValidator(_check_not_blank)] = Field(
        description="MAVSDK URL of the flight controller, e.g. serial:///dev/ttyTHS1:921600.")
    socket: str = Field(
        "", description="Control socket path; empty: $RUNTIME_DIRECTORY/control.sock, else "
        f"{DEFAULT_RUNTIME_DIR}/control.sock.")
    socket_group: str = Field("avoidd", description="Group that owns the socket (mode 0660).")
    permitted_uids: Annotated[tuple[Annotated[int, Field(ge=0)], ...],
                              BeforeValidator(_as_tuple)] = Field(
        (), description="Users allowed the moving commands (start, resume, rtl, land).")
    permitted_groups: Annotated[tuple[Annotated[str, AfterValidator(_check_not_blank)], ...],
                                BeforeValidator(_as_tuple)] = Field(
        ("avoidd",), description="Groups allowed the moving commands, by name.")
    state_dir: str = Field(DEFAULT_STATE_DIR, description="Progress and metrics per field; "
                           "a relative path is relative to the config directory.")
    connect_timeout_s: float = Field(
        30.0, gt=0, le=600, description="One attempt to find the vehicle and its position.")
    retry_s: float = Field(
        5.0, gt=0, le=600, description="Wait between attempts while a device is missing.")


class SimulatorSection(_Section):
    """``[simulator]``: only for flying against a simulator that runs faster than real time
    (the tests, ``sitl``); a product file has no such table."""

    SECTION: ClassVar[str] = "simulator"

    time_scale: float = Field(
        1.0, gt=0, le=100, description="Simulated seconds per wall second (SprayRun, sensing).")


class ServiceConfig(_Model):
    """``avoidd.toml``: the service file of ``avoidd serve``."""

    kind: Literal["service"] = Field(description='File type marker; must be "service".')
    service: ServiceSection = Field(description="The daemon: vehicle link, socket, state.")
    simulator: SimulatorSection | None = Field(
        None, description="Simulator-only settings (time scale); absent on a vehicle.")

    @property
    def time_scale(self) -> float:
        return 1.0 if self.simulator is None else self.simulator.time_scale
