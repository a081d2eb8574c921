"""Tests for avoidd.config: the shipped files, the models' checks and the loader's error reports."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError
from structlog.testing import capture_logs

from avoidd.config import (
    RADAR_PROTOCOLS,
    FieldConfig,
    VehicleConfig,
    check_field_against_vehicle,
    load_any,
    load_field,
    load_vehicle,
)
from avoidd.config.loader import key_path
from avoidd.errors import ConfigError, ConfigProblem

ROOT = Path(__file__).resolve().parent.parent
VEHICLE = ROOT / "configs" / "vehicle.toml"
FIELD = ROOT / "configs" / "fields" / "jiangsu-test-field.toml"
VEHICLE_TEXT = VEHICLE.read_text(encoding="utf-8")

# A 100 m x 100 m square near the equator, with a small exclusion zone in the middle.
FIELD_TEXT = """\
kind = "field"
name = "square"
boundary = [[0.0, 0.0], [0.0, 0.0009], [0.0009, 0.0009], [0.0009, 0.0]]
exclusion_zones = [[[0.0004, 0.0004], [0.0004, 0.0005], [0.0005, 0.0005]]]
spray_altitude_m = 2.0
speed_mps = 2.0
swath_width_m = 4.0
row_heading_deg = 90.0
headland_margin_m = 2.0

[takeoff]
lat = 0.0001
lon = 0.0001
"""


def edit(text: str, old: str, new: str) -> str:
    """``text`` with the one occurrence of ``old`` replaced by ``new``."""
    assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times"
    return text.replace(old, new)


def write(tmp_path: Path, text: str, name: str = "config.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def problems_of(path: Path, loader: Callable[[Path], object] = load_any) -> dict[str, str]:
    """The problems ``loader`` reports for ``path``, as ``{key: reason}``."""
    with pytest.raises(ConfigError) as info:
        loader(path)
    assert info.value.path == path
    result = {p.key: p.reason for p in info.value.problems}
    assert len(result) == len(info.value.problems), "a key was reported twice"
    return result


def haversine_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Great-circle distance on the mean-radius sphere: an independent check of the corners."""
    lat1, lon1, lat2, lon2 = map(math.radians, (*a, *b))
    h = (math.sin((lat2 - lat1) / 2) ** 2
         + math.cos(lat1) * math.cos(lat2) * math.sin((lon2 - lon1) / 2) ** 2)
    return 2 * 6371008.8 * math.asin(math.sqrt(h))


class TestShippedVehicle:
    def test_loads(self) -> None:
        """configs/vehicle.toml loads as a VehicleConfig."""
        assert isinstance(load_vehicle(VEHICLE), VehicleConfig)

    def test_radar_to_camera_translation(self) -> None:
        """T = [0, L_r − L_c, H_r − H_c] is the paper's [0, 130, −280] mm (§3.1)."""
        t = load_vehicle(VEHICLE).mounting.radar_to_camera_m
        np.testing.assert_allclose(t, [0.0, 0.13, -0.28], atol=1e-12)

    def test_translation_is_difference_of_sensor_offsets(self) -> None:
        """T equals T_r − T_c as in Eq. 4."""
        m = load_vehicle(VEHICLE).mounting
        np.testing.assert_allclose(m.radar_translation_m - m.camera_translation_m,
                                   m.radar_to_camera_m, atol=1e-12)

    def test_camera_matrix_is_table_3(self) -> None:
        """The camera matrix equals M1 of Table 3."""
        m1 = load_vehicle(VEHICLE).camera.camera_matrix
        expected = [[1353.4, 0.0, 987.9], [0.0, 1354.5, 556.8], [0.0, 0.0, 1.0]]
        assert m1.shape == (3, 3)
        np.testing.assert_array_equal(m1, expected)

    def test_table_1_values(self) -> None:
        """Airframe and radar values match Table 1 and the warning distance matches §2.6."""
        v = load_vehicle(VEHICLE)
        assert v.airframe.wheelbase_m == 1.2
        assert (v.airframe.min_speed_mps, v.airframe.max_speed_mps) == (1.0, 8.0)
        assert v.airframe.max_altitude_m == 20.0
        assert (v.radar.min_range_m, v.radar.max_range_m) == (1.0, 30.0)
        assert (v.radar.fov_azimuth_deg, v.radar.fov_elevation_deg) == (25.0, 15.0)
        assert (v.radar.rate_hz, v.radar.range_accuracy_m) == (90.0, 0.05)
        assert (v.camera.width, v.camera.height, v.camera.fps) == (1920, 1080, 30.0)
        assert v.avoidance.warning_distance_m == 3.0
        assert v.avoidance.planner_method == "improved"
        assert v.radar.protocol in RADAR_PROTOCOLS

    def test_camera_field_of_view_matches_table_1(self) -> None:
        """M1 gives about the L515's 70° x 43° field of view (Table 1), within its tolerance."""
        half_h, half_v = load_vehicle(VEHICLE).camera.half_fov_deg
        assert 2 * half_h == pytest.approx(70, abs=3 + 2)  # ±3° nominal, ±2° from cx ≠ width/2
        assert 2 * half_v == pytest.approx(43, abs=2 + 1)

    def test_grid_shape(self) -> None:
        """The 30 m x 20 m grid at 0.25 m is 120 x 80 cells."""
        assert load_vehicle(VEHICLE).avoidance.grid_shape_cells == (120, 80)

    def test_stopping_distance_at_fpc_3(self) -> None:
        """At FPC 3 (3 m/s) v·t + d_stop(v) + r uses PX4's measured stop, not v²/2a: the
        table's 2.77 → 4.3 m and 3.64 → 6.1 m points interpolated at 3 m/s give 4.78 m."""
        v = load_vehicle(VEHICLE)
        assert v.braking.stop_distance_at(3.0) == pytest.approx(4.3 + 0.23 / 0.87 * 1.8)
        assert v.stopping_distance_m(3.0) == pytest.approx(0.6 + v.braking.stop_distance_at(3.0)
                                                           + v.avoidance.safety_margin_m)


class TestBraking:
    def test_table_interpolation_and_extrapolation(self, tmp_path: Path) -> None:
        """Linear between points, linear to 0 below the first, Δ(v²)/2a with the last two
        points' marginal deceleration above the last."""
        b = load_vehicle(VEHICLE).braking
        v, d = b.speeds_mps, b.stop_distance_m
        assert b.stop_distance_at(0.0) == 0.0
        assert b.stop_distance_at(v[0] / 2) == pytest.approx(d[0] / 2)
        for vi, di in zip(v, d, strict=True):
            assert b.stop_distance_at(vi) == pytest.approx(di)
        a = (v[-1] ** 2 - v[-2] ** 2) / (2 * (d[-1] - d[-2]))
        assert b.stop_distance_at(8.0) == pytest.approx(d[-1] + (64 - v[-1] ** 2) / (2 * a))
        speeds = [0.1 * k for k in range(100)]
        dist = [b.stop_distance_at(x) for x in speeds]
        assert all(y2 > y1 for y1, y2 in itertools.pairwise(dist))

    def test_matches_the_px4_traces(self) -> None:
        """The shipped table is PX4 v1.16 SIH's stop: 2.4 m from 2 m/s, not v²/2a = 0.7 m."""
        b = load_vehicle(VEHICLE).braking
        assert 2.3 <= b.stop_distance_at(2.0) <= 2.6
        assert 10.0 <= b.stop_distance_at(5.5) <= 10.6

    @pytest.mark.parametrize(("old", "new", "key"), [
        ("stop_distance_m = [1.3, 2.3,", "stop_distance_m = [1.3, 1.2,",
         "braking.stop_distance_m[1]"),
        ("speeds_mps = [0.90, 1.70,", "speeds_mps = [0.90, 0.80,", "braking.speeds_mps[1]"),
        ("stop_distance_m = [1.3, 2.3,", "stop_distance_m = [2.3,", "braking.stop_distance_m"),
    ])
    def test_bad_tables_name_the_key(self, tmp_path: Path, old: str, new: str, key: str) -> None:
        """A table that is not increasing or has mismatched lengths names the key."""
        problems = problems_of(write(tmp_path, edit(VEHICLE_TEXT, old, new)), load_vehicle)
        assert key in problems, problems

    def test_models_are_frozen(self) -> None:
        """Assigning to a loaded config is an error."""
        v = load_vehicle(VEHICLE)
        with pytest.raises(ValidationError):
            v.radar.baud = 115200  # type: ignore[misc]


class TestShippedField:
    def test_loads(self) -> None:
        """configs/fields/jiangsu-test-field.toml loads as a FieldConfig."""
        f = load_field(FIELD)
        assert isinstance(f, FieldConfig)
        assert (f.spray_altitude_m, f.speed_mps, f.row_heading_deg) == (2.0, 2.0, 270.0)

    def test_rectangle_is_100_by_20_m(self) -> None:
        """The corners are 100 m apart east–west and 20 m apart north–south."""
        sw, se, ne, nw = load_field(FIELD).boundary
        # The south and north edges run east–west.
        assert sw[0] == se[0]
        assert ne[0] == nw[0]
        for a, b in ((sw, se), (nw, ne)):
            assert haversine_m(a, b) == pytest.approx(100.0, abs=0.5)
        for a, b in ((sw, nw), (se, ne)):
            assert haversine_m(a, b) == pytest.approx(20.0, abs=0.1)

    def test_centred_on_the_paper_site(self) -> None:
        """The rectangle is centred on 32°11′57.1″N 119°30′07.9″E (§2.6)."""
        corners = load_field(FIELD).boundary
        lat = sum(c[0] for c in corners) / 4
        lon = sum(c[1] for c in corners) / 4
        site = (32 + 11 / 60 + 57.1 / 3600, 119 + 30 / 60 + 7.9 / 3600)
        assert haversine_m((lat, lon), site) < 0.05

    def test_takeoff_at_east_end(self) -> None:
        """The take-off point is in the eastern tenth of the field, as flights ran east to west."""
        f = load_field(FIELD)
        west = min(c[1] for c in f.boundary)
        east = max(c[1] for c in f.boundary)
        assert west < f.takeoff.lon < east
        assert (f.takeoff.lon - west) / (east - west) > 0.9

    def test_fits_the_shipped_vehicle(self) -> None:
        """The field's speed and altitude are within the shipped vehicle's envelope."""
        assert check_field_against_vehicle(load_field(FIELD), load_vehicle(VEHICLE)) == []

    def test_load_any_chooses_by_kind(self) -> None:
        """load_any returns the model named by each file's kind."""
        assert isinstance(load_any(VEHICLE), VehicleConfig)
        assert isinstance(load_any(FIELD), FieldConfig)


class TestLogging:
    def test_loaded_event(self) -> None:
        """A successful load logs config.loaded with the path and kind."""
        with capture_logs() as logs:
            load_vehicle(VEHICLE)
            load_field(FIELD)
        assert [(e["event"], e["path"], e["kind"]) for e in logs] == [
            ("config.loaded", str(VEHICLE), "vehicle"),
            ("config.loaded", str(FIELD), "field"),
        ]
        assert logs[1]["name"] == "Jiangsu University test field"
        assert logs[0]["log_level"] == "info"

    def test_failure_logs_nothing(self, tmp_path: Path) -> None:
        """A failed load raises and does not log config.loaded."""
        path = write(tmp_path, 'kind = "vehicle"\n')
        with capture_logs() as logs, pytest.raises(ConfigError):
            load_vehicle(path)
        assert logs == []


class TestVehicleProblems:
    def test_unknown_nested_key(self, tmp_path: Path) -> None:
        """A misspelt key inside a section is an unknown key at its dotted path, with a hint."""
        path = write(tmp_path, edit(VEHICLE_TEXT, "max_range_m = 30.0", "max_rnge_m = 30.0"))
        problems = problems_of(path)
        assert problems["radar.max_rnge_m"] == 'unknown key; did you mean "max_range_m"?'
        assert problems["radar.max_range_m"].startswith("missing required key")

    def test_unknown_section(self, tmp_path: Path) -> None:
        """An unknown table is reported as an unknown key."""
        path = write(tmp_path, VEHICLE_TEXT + "\n[gimbal]\npitch_deg = 3\n")
        assert problems_of(path) == {"gimbal": "unknown key"}

    def test_wrong_type(self, tmp_path: Path) -> None:
        """A quoted number is a type error, not silently converted."""
        path = write(tmp_path, edit(VEHICLE_TEXT, "baud = 921600", 'baud = "921600"'))
        assert problems_of(path) == {"radar.baud": 'must be a valid integer, got "921600"'}

    @pytest.mark.parametrize(("old", "new"), [("width = 1920", "width = 1920.0"),
                                              ("width = 1920", "width = true")])
    def test_no_coercion_to_int(self, tmp_path: Path, old: str, new: str) -> None:
        """Floats and booleans are not accepted where an integer is required."""
        path = write(tmp_path, edit(VEHICLE_TEXT, old, new))
        assert problems_of(path)["camera.width"].startswith("must be a valid integer")

    def test_section_must_be_a_table(self, tmp_path: Path) -> None:
        """A scalar where a section belongs is reported as needing a table."""
        text = VEHICLE_TEXT.replace("[mounting]", "[mounting_old]")
        path = write(tmp_path, 'mounting = 5\n' + text)
        problems = problems_of(path)
        assert problems["mounting"] == "must be a table, got 5"

    def test_out_of_range(self, tmp_path: Path) -> None:
        """A half-angle of 95° is out of range and the value is shown."""
        text = edit(VEHICLE_TEXT, "fov_azimuth_deg = 25.0", "fov_azimuth_deg = 95.0")
        path = write(tmp_path, text)
        assert problems_of(path) == {"radar.fov_azimuth_deg": "must be less than 90, got 95.0"}

    def test_non_finite(self, tmp_path: Path) -> None:
        """TOML's inf is not a valid range."""
        path = write(tmp_path, edit(VEHICLE_TEXT, "max_range_m = 30.0", "max_range_m = inf"))
        assert problems_of(path) == {"radar.max_range_m": "must be a finite number, got inf"}

    def test_missing_required_key(self, tmp_path: Path) -> None:
        """Removing the radar port reports radar.port as missing."""
        path = write(tmp_path, edit(VEHICLE_TEXT, 'port = "/dev/ttyTHS1"', ""))
        problems = problems_of(path)
        assert list(problems) == ["radar.port"]
        assert problems["radar.port"].startswith("missing required key")

    def test_missing_section(self, tmp_path: Path) -> None:
        """A file with only a kind reports every section as missing."""
        path = write(tmp_path, 'kind = "vehicle"\n')
        assert set(problems_of(path)) == {"airframe", "mounting", "camera", "radar", "avoidance",
                                          "braking", "tracker", "sensing"}

    def test_sensing_policy_choices(self, tmp_path: Path) -> None:
        """A sensor-loss policy outside the choices is named with them."""
        path = write(tmp_path, edit(VEHICLE_TEXT, 'radar_lost = "hold"', 'radar_lost = "ignore"'))
        problems = problems_of(path)
        assert list(problems) == ["sensing.radar_lost"]
        assert '"hold" or "hold_for_operator"' in problems["sensing.radar_lost"]

    def test_sensing_resume_before_blind_limit(self, tmp_path: Path) -> None:
        """A run that must stay blind-free longer than it may be held could never resume."""
        path = write(tmp_path, edit(VEHICLE_TEXT, "max_blind_s = 120.0", "max_blind_s = 0.5"))
        problems = problems_of(path)
        assert list(problems) == ["sensing.resume_after_s"]
        assert "sensing.max_blind_s" in problems["sensing.resume_after_s"]

    def test_unknown_protocol(self, tmp_path: Path) -> None:
        """A radar protocol outside the decoder names is rejected with the choices."""
        path = write(tmp_path, edit(VEHICLE_TEXT, 'protocol = "ti-mmwave"', 'protocol = "iwr"'))
        assert problems_of(path) == {
            "radar.protocol": 'must be "ti-mmwave", "nra24" or "ld2451", got "iwr"'}

    def test_non_standard_baud(self, tmp_path: Path) -> None:
        """A baud rate no UART uses is rejected."""
        path = write(tmp_path, edit(VEHICLE_TEXT, "baud = 921600", "baud = 921601"))
        assert problems_of(path)["radar.baud"].startswith("921601 is not a standard baud rate")

    def test_distortion_length(self, tmp_path: Path) -> None:
        """Three distortion coefficients is not an OpenCV model."""
        path = write(tmp_path, edit(VEHICLE_TEXT, "distortion = [0.0, 0.0, 0.0, 0.0, 0.0]",
                                    "distortion = [0.1, 0.0, 0.0]"))
        assert problems_of(path)["camera.distortion"].endswith("got 3")

    def test_integer_camera_source(self, tmp_path: Path) -> None:
        """A bare device index is accepted as the string source."""
        path = write(tmp_path, edit(VEHICLE_TEXT, 'source = "0"', "source = 2"))
        assert load_vehicle(path).camera.source == "2"

    def test_principal_point_outside_image(self, tmp_path: Path) -> None:
        """cx beyond the image width is reported naming camera.width."""
        path = write(tmp_path, edit(VEHICLE_TEXT, "cx = 987.9", "cx = 1987.9"))
        problems = problems_of(path)
        assert list(problems) == ["camera.cx"]
        assert "camera.width (1920)" in problems["camera.cx"]

    @pytest.mark.parametrize(("old", "new", "key", "other"), [
        ("min_range_m = 1.0", "min_range_m = 40.0", "radar.min_range_m", "radar.max_range_m"),
        ("min_speed_mps = 1.0", "min_speed_mps = 9.0",
         "airframe.min_speed_mps", "airframe.max_speed_mps"),
        ("min_warning_distance_m = 2.0", "min_warning_distance_m = 3.5",
         "avoidance.min_warning_distance_m", "avoidance.warning_distance_m"),
        ("min_warning_distance_m = 2.0", "min_warning_distance_m = 0.5",
         "avoidance.min_warning_distance_m", "radar.min_range_m"),
        ("stale_after_s = 0.1", "stale_after_s = 0.005", "radar.stale_after_s", "radar.rate_hz"),
        ("latency_s = 0.2 ", "latency_s = 0.6 ", "avoidance.latency_s",
         "avoidance.setpoint_timeout_s"),
        ("latency_s = 0.2 ", "latency_s = 0.01 ", "avoidance.latency_s", "camera.fps"),
        ("acceptance_radius_m = 0.5", "acceptance_radius_m = 3.0",
         "avoidance.acceptance_radius_m", "avoidance.warning_distance_m"),
        ("grid_extent_m = [30.0, 20.0]", "grid_extent_m = [30.0, 20.1]",
         "avoidance.grid_extent_m[1]", "avoidance.grid_resolution_m"),
        ("l_r_m = 0.25", "l_r_m = 2.5", "mounting.l_r_m", "airframe.wheelbase_m"),
        ("fx = 1353.4", "fx = 2500.0", "radar.fov_azimuth_deg", "camera.fx"),
        ("camera_pitch_deg = 0.0", "camera_pitch_deg = 10.0",
         "radar.fov_elevation_deg", "mounting.camera_pitch_deg"),
    ])
    def test_cross_field(self, tmp_path: Path, old: str, new: str, key: str, other: str) -> None:
        """Each cross-field problem is reported under one key with a reason naming the other."""
        problems = problems_of(write(tmp_path, edit(VEHICLE_TEXT, old, new)))
        assert list(problems) == [key]
        assert other in problems[key]

    def test_warning_distance_beyond_radar(self, tmp_path: Path) -> None:
        """A warning distance beyond the radar range is rejected even when the grid covers it."""
        text = edit(VEHICLE_TEXT, "warning_distance_m = 3.0", "warning_distance_m = 35.0")
        problems = problems_of(write(tmp_path, text))
        assert list(problems) == ["avoidance.grid_extent_m[0]"]  # the section's own check first
        text = edit(text, "grid_extent_m = [30.0, 20.0]", "grid_extent_m = [40.0, 20.0]")
        problems = problems_of(write(tmp_path, text))
        assert list(problems) == ["avoidance.warning_distance_m"]
        assert "radar.max_range_m (30.0)" in problems["avoidance.warning_distance_m"]

    def test_cannot_stop_within_radar_range(self, tmp_path: Path) -> None:
        """A measured stop too long to come to rest from top speed within the radar's reach is
        rejected: the last point 10 m longer makes the marginal deceleration
        (5.59² − 4.84²)/(2·12.3) = 0.318 m/s², so 8 m/s needs 20.5 + (64 − 31.25)/0.636."""
        path = write(tmp_path, edit(VEHICLE_TEXT, "6.1, 8.2, 10.5]", "6.1, 8.2, 20.5]"))
        problems = problems_of(path)
        assert set(problems) == {"airframe.max_speed_mps", "avoidance.grid_extent_m[0]"}
        a = (5.59**2 - 4.84**2) / (2 * 12.3)
        margin = load_vehicle(VEHICLE).avoidance.safety_margin_m
        stop = 8 * 0.2 + 20.5 + (64 - 5.59**2) / (2 * a) + margin
        assert f"{stop:.2f} m" in problems["airframe.max_speed_mps"]
        assert "radar.max_range_m" in problems["airframe.max_speed_mps"]

    def test_every_problem_reported(self, tmp_path: Path) -> None:
        """Problems in several sections, and several cross-field ones, all come back at once."""
        text = VEHICLE_TEXT
        for old, new in [("wheelbase_m = 1.2", "wheelbase_m = -1.2"),
                         ("baud = 921600", 'baud = "fast"'),
                         ("fy = 1354.5", "fy = 1354.5\nskew = 0.0"),
                         ("min_range_m = 1.0", "min_range_m = 31.0"),
                         ("stale_after_s = 0.1", "stale_after_s = 0.001"),
                         ("acceptance_radius_m = 0.5", "acceptance_radius_m = 4.0"),
                         ("planner_method = \"improved\"", "planner_method = \"fastest\""),
                         ('kind = "vehicle"', "")]:
            text = edit(text, old, new)
        problems = problems_of(write(tmp_path, text), load_vehicle)
        assert set(problems) == {"kind", "airframe.wheelbase_m", "radar.baud", "camera.skew",
                                 "avoidance.planner_method"}
        # With planner_method valid the avoidance section's own cross-field check shows too.
        text = edit(text, 'planner_method = "fastest"', 'planner_method = "smooth"')
        problems = problems_of(write(tmp_path, text), load_vehicle)
        assert set(problems) == {"kind", "airframe.wheelbase_m", "radar.baud", "camera.skew",
                                 "avoidance.acceptance_radius_m"}
        text = edit(text, 'baud = "fast"', "baud = 921600")
        problems = problems_of(write(tmp_path, text), load_vehicle)
        assert {"radar.min_range_m", "radar.stale_after_s"} <= set(problems)


class TestKind:
    def test_bad_kind(self, tmp_path: Path) -> None:
        """load_any rejects an unknown kind and lists the valid ones."""
        path = write(tmp_path, edit(VEHICLE_TEXT, 'kind = "vehicle"', 'kind = "vehicel"'))
        assert problems_of(path) == {"kind": 'must be "vehicle" or "field", got "vehicel"'}

    def test_missing_kind(self, tmp_path: Path) -> None:
        """load_any needs a kind to choose a model."""
        path = write(tmp_path, edit(VEHICLE_TEXT, 'kind = "vehicle"', ""))
        assert problems_of(path) == {"kind": 'missing required key; must be "vehicle" or "field"'}

    def test_non_string_kind(self, tmp_path: Path) -> None:
        """A kind that is a list is reported, not a crash."""
        path = write(tmp_path, edit(VEHICLE_TEXT, 'kind = "vehicle"', "kind = [1]"))
        assert problems_of(path) == {"kind": 'must be "vehicle" or "field", got [1]'}

    def test_field_file_given_as_vehicle(self) -> None:
        """load_vehicle on a field file reports only the kind."""
        assert problems_of(FIELD, load_vehicle) == {"kind": 'must be "vehicle", got "field"'}

    def test_vehicle_file_given_as_field(self) -> None:
        """load_field on a vehicle file reports only the kind."""
        assert problems_of(VEHICLE, load_field) == {"kind": 'must be "field", got "vehicle"'}


class TestFileProblems:
    def test_toml_syntax_error(self, tmp_path: Path) -> None:
        """A TOML syntax error is a whole-file problem giving the line and column."""
        path = write(tmp_path, 'kind = "vehicle"\n[radar\nport = 1\n')
        problems = problems_of(path)
        assert list(problems) == [""]
        assert problems[""].startswith("TOML syntax error at line 2, column 7: ")

    def test_duplicate_key_is_syntax_error(self, tmp_path: Path) -> None:
        """A key given twice is a TOML error, not a silent override."""
        path = write(tmp_path, edit(VEHICLE_TEXT, "fx = 1353.4", "fx = 1353.4\nfx = 1.0"))
        assert problems_of(path)[""].startswith("TOML syntax error at line")

    def test_missing_file(self, tmp_path: Path) -> None:
        """A file that does not exist is reported, with the path in the error."""
        path = tmp_path / "absent.toml"
        problems = problems_of(path)
        assert problems == {"": "cannot read file: No such file or directory"}

    def test_directory(self, tmp_path: Path) -> None:
        """A directory is an unreadable file."""
        assert problems_of(tmp_path)[""].startswith("cannot read file: ")

    def test_not_utf8(self, tmp_path: Path) -> None:
        """Bytes that are not UTF-8 are reported as such."""
        path = tmp_path / "latin1.toml"
        path.write_bytes('kind = "vehicle"\nname = "Feld Müller"\n'.encode("latin-1"))
        assert problems_of(path)[""].startswith("not UTF-8 text")

    def test_error_message_lists_every_problem(self, tmp_path: Path) -> None:
        """str(ConfigError) names the file and one line per problem."""
        path = write(tmp_path, 'kind = "vehicle"\n')
        with pytest.raises(ConfigError) as info:
            load_vehicle(path)
        assert str(info.value).splitlines()[0] == f"{path}: 8 problem(s)"
        assert f"  {path}: radar: missing required key" in str(info.value)


class TestFieldProblems:
    def test_valid_square(self, tmp_path: Path) -> None:
        """The reference square with an exclusion zone loads."""
        f = load_field(write(tmp_path, FIELD_TEXT))
        assert len(f.boundary) == 4
        assert len(f.exclusion_zones) == 1

    def test_closing_vertex_dropped(self, tmp_path: Path) -> None:
        """A polygon that repeats its first vertex at the end is accepted without it."""
        text = edit(FIELD_TEXT, "[0.0009, 0.0]]", "[0.0009, 0.0], [0.0, 0.0]]")
        assert len(load_field(write(tmp_path, text)).boundary) == 4

    @pytest.mark.parametrize(("boundary", "key", "reason"), [
        ("[[0.0, 0.0], [0.0, 0.0009]]", "boundary", "at least 3 distinct"),
        ("[[0.0, 0.0], [0.0, 0.0009], [0.0, 0.0009], [0.0009, 0.0]]", "boundary",
         "vertex 2 repeats vertex 1"),
        ("[[0.0, 0.0], [0.0, 0.0009], [0.0009, 0.0], [0.0009, 0.0009]]", "boundary",
         "self-intersecting"),
        ("[[0.0, 0.0], [0.0, 0.0009], [0.0, 0.0003]]", "boundary", "zero area"),
        ("[[0.0, 0.0], [95.0, 0.0009], [0.0009, 0.0009]]", "boundary[1][0]",
         "latitude must be within [-90, 90]"),
        ("[[0.0, 0.0], [0.0, 190.0], [0.0009, 0.0009]]", "boundary[1][1]",
         "longitude must be within [-180, 180]"),
        ("[[0.0, 0.0], [0.0, 0.0009, 3.0], [0.0009, 0.0009]]", "boundary[1]",
         "must have at most 2 items"),
        ('[[0.0, 0.0], [0.0, "E"], [0.0009, 0.0009]]', "boundary[1][1]",
         'must be a valid number, got "E"'),
    ])
    def test_bad_boundary(self, tmp_path: Path, boundary: str, key: str, reason: str) -> None:
        """Each kind of bad polygon is reported at its key path."""
        text = edit(FIELD_TEXT, "boundary = [[0.0, 0.0], [0.0, 0.0009], [0.0009, 0.0009], "
                    "[0.0009, 0.0]]", f"boundary = {boundary}")
        problems = problems_of(write(tmp_path, text))
        assert list(problems) == [key]
        assert reason in problems[key]

    def test_bad_exclusion_zone_index(self, tmp_path: Path) -> None:
        """A bad exclusion zone is reported with its index."""
        text = edit(FIELD_TEXT, "exclusion_zones = [[", "exclusion_zones = [[[0.0, 0.0]], [")
        assert list(problems_of(write(tmp_path, text))) == ["exclusion_zones[0]"]

    def test_zone_outside_boundary(self, tmp_path: Path) -> None:
        """An exclusion zone entirely outside the field is rejected."""
        text = edit(FIELD_TEXT, "[[[0.0004, 0.0004], [0.0004, 0.0005], [0.0005, 0.0005]]]",
                    "[[[0.0004, 0.0004], [0.0004, 0.0005], [0.0005, 0.0005]], "
                    "[[0.01, 0.01], [0.01, 0.011], [0.011, 0.011]]]")
        assert problems_of(write(tmp_path, text)) == {
            "exclusion_zones[1]": "lies entirely outside the boundary"}

    def test_takeoff_outside_boundary(self, tmp_path: Path) -> None:
        """A take-off point outside the field is rejected."""
        text = edit(FIELD_TEXT, "lat = 0.0001", "lat = -0.0001")
        assert problems_of(write(tmp_path, text)) == {"takeoff": "must be inside the boundary"}

    def test_takeoff_in_exclusion_zone(self, tmp_path: Path) -> None:
        """A take-off point inside an exclusion zone is rejected."""
        text = edit(edit(FIELD_TEXT, "lat = 0.0001", "lat = 0.00045"), "lon = 0.0001",
                    "lon = 0.00049")
        assert problems_of(write(tmp_path, text)) == {"takeoff": "is inside exclusion_zones[0]"}

    def test_headland_leaves_nothing(self, tmp_path: Path) -> None:
        """A headland margin of half the field's width or more is rejected."""
        text = edit(FIELD_TEXT, "headland_margin_m = 2.0", "headland_margin_m = 50.5")
        problems = problems_of(write(tmp_path, text))
        assert list(problems) == ["headland_margin_m"]
        assert "99.5 m across" in problems["headland_margin_m"]  # 0.0009° of latitude

    def test_several_field_problems(self, tmp_path: Path) -> None:
        """Problems in many keys of a field file are all reported."""
        text = FIELD_TEXT
        for old, new in [('name = "square"', 'name = "  "'), ("row_heading_deg = 90.0",
                          "row_heading_deg = 360.0"), ("speed_mps = 2.0", "speed_mps = -2.0"),
                         ("lat = 0.0001", "lat = 91.0"), ("swath_width_m = 4.0", "")]:
            text = edit(text, old, new)
        problems = problems_of(write(tmp_path, text), load_field)
        assert problems == {
            "name": "must not be blank",
            "speed_mps": "must be greater than 0, got -2.0",
            "swath_width_m": "missing required key (Width sprayed by one pass)",
            "row_heading_deg": "must be less than 360, got 360.0",
            "takeoff.lat": "latitude must be within [-90, 90] degrees, got 91.0",
        }


def star_polygon(lat0: float, lon0: float, radii: list[float], jitter: list[float],
                 turn: float) -> list[list[float]]:
    """Vertices at increasing angles around (lat0, lon0), gaps under 180°: star-shaped, simple."""
    n = len(radii)
    out = []
    for k, (r, j) in enumerate(zip(radii, jitter, strict=True)):
        angle = turn + 2 * math.pi * (k + j) / n
        out.append([lat0 + r * math.sin(angle) / 110_574.0,
                    lon0 + r * math.cos(angle) / (111_320.0 * math.cos(math.radians(lat0)))])
    return out


def field_data(boundary: list[list[float]], takeoff: list[float]) -> dict[str, object]:
    return {"kind": "field", "name": "generated", "boundary": boundary, "spray_altitude_m": 2.0,
            "speed_mps": 2.0, "swath_width_m": 4.0, "row_heading_deg": 0.0,
            "takeoff": {"lat": takeoff[0], "lon": takeoff[1]}}


polygons = st.integers(3, 12).flatmap(lambda n: st.tuples(
    st.floats(-60, 60), st.floats(-179, 179),
    st.lists(st.floats(20, 500), min_size=n, max_size=n),
    st.lists(st.floats(0, 0.4), min_size=n, max_size=n),  # angular gaps stay below 180°
    st.floats(0, 2 * math.pi)))


class TestPolygonProperties:
    @given(polygons)
    def test_star_shaped_polygons_accepted(
            self, args: tuple[float, float, list[float], list[float], float]) -> None:
        """Any star-shaped outline, in either winding order, is a valid boundary."""
        lat0, lon0, radii, jitter, turn = args
        boundary = star_polygon(lat0, lon0, radii, jitter, turn)
        for vertices in (boundary, boundary[::-1]):
            field = FieldConfig.model_validate(field_data(vertices, [lat0, lon0]))
            assert len(field.boundary) == len(radii)

    @given(polygons)
    def test_swapping_two_vertices_of_a_quad_is_rejected(
            self, args: tuple[float, float, list[float], list[float], float]) -> None:
        """Swapping the middle vertices of a convex quadrilateral makes it self-intersecting."""
        lat0, lon0, _, _, turn = args
        a, b, c, d = star_polygon(lat0, lon0, [100.0] * 4, [0.0] * 4, turn)
        with pytest.raises(ValidationError, match="self-intersecting"):
            FieldConfig.model_validate(field_data([a, c, b, d], [lat0, lon0]))


class TestFieldAgainstVehicle:
    def test_too_fast_and_too_high(self, tmp_path: Path) -> None:
        """A field flown faster or higher than the vehicle allows is reported per key."""
        text = edit(edit(FIELD_TEXT, "speed_mps = 2.0", "speed_mps = 9.0"),
                    "spray_altitude_m = 2.0", "spray_altitude_m = 25.0")
        problems = check_field_against_vehicle(load_field(write(tmp_path, text)),
                                               load_vehicle(VEHICLE))
        assert [p.key for p in problems] == ["speed_mps", "spray_altitude_m"]
        assert "airframe.max_speed_mps" in problems[0].reason
        assert all(isinstance(p, ConfigProblem) for p in problems)


class TestKeyPath:
    @pytest.mark.parametrize(("loc", "expected"), [
        ((), ""), (("radar", "baud"), "radar.baud"), (("boundary", 2, 0), "boundary[2][0]"),
        (("exclusion_zones", 1), "exclusion_zones[1]"), (("takeoff", "lat"), "takeoff.lat"),
    ])
    def test_key_path(self, loc: tuple[int | str, ...], expected: str) -> None:
        """Locations become dotted keys with list indices in brackets."""
        assert key_path(loc) == expected


class TestWriter:
    """Config files written by avoidd (the simulated world's vehicle file, imported fields)."""

    def test_shipped_files_round_trip(self, tmp_path: Path) -> None:
        from avoidd.config.writer import to_toml

        vehicle = load_vehicle(ROOT / "configs" / "vehicle.toml")
        field = load_field(ROOT / "configs" / "fields" / "jiangsu-test-field.toml")
        for name, model, load in (("v.toml", vehicle, load_vehicle), ("f.toml", field, load_field)):
            path = tmp_path / name
            path.write_text(to_toml(model, header="written by a test\nsecond line"),
                            encoding="utf-8")
            assert load(path) == model
            assert path.read_text(encoding="utf-8").startswith("# written by a test\n# second")

    def test_values(self) -> None:
        from avoidd.config.writer import toml_value

        assert toml_value('a "b"\n') == '"a \\"b\\"\\n"'
        assert toml_value([1, 2.5, True]) == "[1, 2.5, true]"
        assert toml_value({"lat": 1.0}) == "{ lat = 1.0 }"
        with pytest.raises(ValueError, match="finite"):
            toml_value(math.inf)
        with pytest.raises(TypeError, match="no TOML form"):
            toml_value(object())
