"""Tests for :mod:`avoidd.fieldimport` and ``avoidctl import``: QGroundControl plans and
KML/KMZ polygons to field files, round trips through the loader, and every refusal's message.

The files under ``tests/data/field-import/`` are laid out the way their tools write them:
``north-block.plan`` as QGroundControl 4.x saves a plan (sorted keys, 4-space indent, a
survey with its TransectStyleComplexItem, a version-2 geofence with an inclusion polygon, an
exclusion polygon and an exclusion circle, rally points); ``north-block.kml`` as Google Earth
Pro saves a placemark (styles, a Folder, LookAt with ``gx:``, ``lon,lat,0`` tuples, a Point
placemark beside the polygon); ``farm-fields-qgis.kml`` as QGIS exports a polygon layer with
GDAL's KML driver (``root_doc``, Schema, ExtendedData, MultiGeometry, two features).
"""

from __future__ import annotations

import copy
import io
import json
import math
import re
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from avoidd.cli.ctl import main
from avoidd.config import FieldConfig, load_field
from avoidd.config.writer import to_toml
from avoidd.errors import FieldImportError
from avoidd.fieldimport import (
    FieldSettings,
    circle_polygon,
    detect_format,
    longest_edge_heading,
    parse,
    parse_kml,
    parse_kmz,
    parse_plan,
    to_field,
)

DATA = Path(__file__).resolve().parent / "data" / "field-import"
PLAN = DATA / "north-block.plan"
GOOGLE_KML = DATA / "north-block.kml"
QGIS_KML = DATA / "farm-fields-qgis.kml"
KML_NS = {"k": "http://www.opengis.net/kml/2.2"}
TOL_DEG = 1e-7
# Inside the north block, clear of the pond and the pole (east 110 m, north 10 m of its SW).
TAKEOFF = (32.2005412791942, 119.51050435093)
# Inside the QGIS file's south block, clear of its tree.
SOUTH_TAKEOFF = (32.2002, 119.5095)


def plan_doc() -> dict[str, Any]:
    """The sample plan as JSON data, to be changed by a test."""
    doc: dict[str, Any] = json.loads(PLAN.read_text(encoding="utf-8"))
    return doc


def plan_bytes(change: Callable[[dict[str, Any]], object] | None = None) -> bytes:
    """The sample plan, changed by ``change`` and written back the way QGC writes JSON."""
    doc = plan_doc()
    if change is not None:
        change(doc)
    return (json.dumps(doc, indent=4, sort_keys=True) + "\n").encode()


def kml_rings(path: Path, placemark: str) -> tuple[list[tuple[float, float]],
                                                   list[list[tuple[float, float]]]]:
    """The outer and inner rings of a KML file's Placemark as (lat, lon), read with plain
    ElementTree (independently of the importer), closing repeat dropped."""
    root = ET.parse(path).getroot()
    for pm in root.iter(f"{{{KML_NS['k']}}}Placemark"):
        if pm.findtext("k:name", namespaces=KML_NS) == placemark:
            def ring(el: ET.Element) -> list[tuple[float, float]]:
                text = el.findtext("k:LinearRing/k:coordinates", namespaces=KML_NS) or ""
                pts = [(float(t.split(",")[1]), float(t.split(",")[0])) for t in text.split()]
                assert pts[0] == pts[-1]
                return pts[:-1]
            outer = pm.find(".//k:outerBoundaryIs", KML_NS)
            assert outer is not None
            return ring(outer), [ring(i) for i in pm.findall(".//k:innerBoundaryIs", KML_NS)]
    raise AssertionError(placemark)


def assert_ring(actual: tuple[tuple[float, float], ...],
                expected: list[tuple[float, float]] | list[list[float]]) -> None:
    assert len(actual) == len(expected)
    for (lat, lon), (elat, elon) in zip(actual, expected, strict=True):
        assert abs(lat - elat) < TOL_DEG
        assert abs(lon - elon) < TOL_DEG


def round_trip(field: FieldConfig, tmp_path: Path) -> FieldConfig:
    """``field`` written as a field file and loaded back with the project's loader."""
    path = tmp_path / "field.toml"
    path.write_text(to_toml(field), encoding="utf-8")
    return load_field(path)


def problems(err: pytest.ExceptionInfo[FieldImportError]) -> list[str]:
    return err.value.lines()


def distance_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Haversine distance on the 6 371 km sphere (independent of the importer's projection)."""
    lat1, lon1, lat2, lon2 = map(math.radians, (*a, *b))
    h = (math.sin((lat2 - lat1) / 2) ** 2
         + math.cos(lat1) * math.cos(lat2) * math.sin((lon2 - lon1) / 2) ** 2)
    return 2 * 6371000.0 * math.asin(math.sqrt(h))


def kmz_bytes(kml: bytes, name: str = "doc.kml") -> bytes:
    """A KMZ as Google Earth saves one: the document as doc.kml, then its resources."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(name, kml)
        archive.writestr("files/ylw-pushpin.png", b"\x89PNG\r\n\x1a\n")
    return buffer.getvalue()


def one_placemark_kml(coordinates: str, inner: str = "") -> bytes:
    """A minimal Google Earth style document; the Placemark is on line 4, the outer
    coordinates on line 10, the inner ones (if any) on line 17."""
    inner_xml = ("\t\t\t<innerBoundaryIs>\n\t\t\t\t<LinearRing>\n\t\t\t\t\t<coordinates>\n"
                 f"\t\t\t\t\t\t{inner}\n\t\t\t\t\t</coordinates>\n\t\t\t\t</LinearRing>\n"
                 "\t\t\t</innerBoundaryIs>\n") if inner else ""
    return ('<?xml version="1.0" encoding="UTF-8"?>\n'
            '<kml xmlns="http://www.opengis.net/kml/2.2" '
            'xmlns:gx="http://www.google.com/kml/ext/2.2">\n'
            "<Document>\n"
            "\t<Placemark>\n"
            "\t\t<name>North block</name>\n"
            "\t\t<Polygon>\n"
            "\t\t\t<tessellate>1</tessellate>\n"
            "\t\t\t<outerBoundaryIs>\n"
            "\t\t\t\t<LinearRing>\n"
            "\t\t\t\t\t<coordinates>\n"
            f"\t\t\t\t\t\t{coordinates}\n"
            "\t\t\t\t\t</coordinates>\n"
            "\t\t\t\t</LinearRing>\n"
            "\t\t\t</outerBoundaryIs>\n"
            f"{inner_xml}"
            "\t\t</Polygon>\n"
            "\t</Placemark>\n"
            "</Document>\n"
            "</kml>\n").encode()


# lon,lat tuples of a 40 m x 40 m square near the sample field, closed, and a hole in it.
SQUARE = ("119.5093377,32.2004511,0 119.5097620,32.2004511,0 119.5097620,32.2008118,0 "
          "119.5093377,32.2008118,0 119.5093377,32.2004511,0")
HOLE = "119.5095,32.2006,0 119.5096,32.2006,0 119.5096,32.2007,0 119.5095,32.2006,0"
SQUARE_TAKEOFF = (32.2005, 119.5094)


# --------------------------------------------------------------------------------------------
# QGroundControl plans
# --------------------------------------------------------------------------------------------


class TestPlan:
    def test_round_trip(self, tmp_path: Path) -> None:
        """Survey polygon → boundary, exclusion fences → zones, planned home → take-off, and
        the field file loads back with the same values to 1e-7°."""
        doc = plan_doc()
        field = round_trip(to_field(parse_plan(PLAN.read_bytes(), "north-block.plan"),
                                    "North block"), tmp_path)
        assert field.name == "North block"
        assert_ring(field.boundary, doc["mission"]["items"][1]["polygon"])
        assert_ring(field.exclusion_zones[0], doc["geoFence"]["polygons"][1]["polygon"])
        home = doc["mission"]["plannedHomePosition"]
        assert abs(field.takeoff.lat - home[0]) < TOL_DEG
        assert abs(field.takeoff.lon - home[1]) < TOL_DEG
        assert len(field.exclusion_zones) == 2

    def test_exclusion_circle_becomes_a_polygon_around_it(self) -> None:
        """The 3 m exclusion circle is a polygon containing the circle, at most 0.1 m outside."""
        doc = plan_doc()
        circle = doc["geoFence"]["circles"][0]["circle"]
        draft = parse_plan(PLAN.read_bytes(), "north-block.plan")
        zone = draft.exclusion_zones[1]
        assert zone.where == "geoFence.circles[0]"
        centre = (circle["center"][0], circle["center"][1])
        n = len(zone.points)
        assert n >= 16
        radius = circle["radius"]
        for k in range(n):
            vertex = distance_m(centre, zone.points[k])
            assert radius < vertex < radius + 0.1 + 0.02  # +2 cm: the sphere vs the ellipsoid
            # The middle of each edge (the polygon's nearest point to the centre) is outside
            # the circle too, so the whole circle is inside the polygon.
            a, b = zone.points[k], zone.points[(k + 1) % n]
            middle = ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)
            assert distance_m(centre, middle) > radius - 0.02

    def test_notes_say_what_was_not_imported(self) -> None:
        """The inclusion fence around the field is reported as not imported."""
        draft = parse_plan(PLAN.read_bytes(), "north-block.plan")
        assert draft.notes == ("geoFence.polygons[0].polygon: an inclusion geofence, not "
                               "imported (the survey's polygon is the boundary)",)
        assert draft.boundary.where == "mission.items[1].polygon"
        assert draft.takeoff is not None
        assert draft.takeoff.where == "mission.plannedHomePosition"

    def test_without_a_survey_one_inclusion_fence_is_the_boundary(self) -> None:
        """A plan drawn only as a geofence: its single inclusion polygon is the boundary."""
        def drop_survey(doc: dict[str, Any]) -> None:
            del doc["mission"]["items"][1]
        draft = parse_plan(plan_bytes(drop_survey), "fence.plan")
        assert_ring(draft.boundary.points, plan_doc()["geoFence"]["polygons"][0]["polygon"])
        assert draft.boundary.where == "geoFence.polygons[0].polygon"
        assert "the plan has no survey" in draft.notes[0]

    def test_several_surveys_need_survey_option(self) -> None:
        """Two surveys are refused unless --survey names one; then that one is imported."""
        def second_survey(doc: dict[str, Any]) -> None:
            survey = copy.deepcopy(doc["mission"]["items"][1])
            survey["polygon"] = survey["polygon"][::-1]
            doc["mission"]["items"].insert(2, survey)
        data = plan_bytes(second_survey)
        with pytest.raises(FieldImportError) as err:
            parse_plan(data, "two.plan")
        assert problems(err) == ["two.plan: mission.items: 2 surveys (items 1, 2); choose one "
                                 "with --survey INDEX"]
        draft = parse_plan(data, "two.plan", survey=2)
        assert draft.boundary.where == "mission.items[2].polygon"
        assert_ring(draft.boundary.points, plan_doc()["mission"]["items"][1]["polygon"][::-1])
        with pytest.raises(FieldImportError) as err:
            parse_plan(data, "two.plan", survey=0)
        assert problems(err) == ["two.plan: mission.items[0]: --survey 0: not a survey "
                                 "(surveys: 1, 2)"]
        with pytest.raises(FieldImportError) as err:
            parse_plan(data, "two.plan", survey=9)
        assert problems(err) == ["two.plan: mission.items: --survey 9: no such item (the "
                                 "mission has 4 items, 0 to 3)"]

    def test_takeoff_option_overrides_planned_home(self) -> None:
        """--takeoff replaces the planned home, and the field says so by its value."""
        draft = parse_plan(PLAN.read_bytes(), "north-block.plan")
        field = to_field(draft, "N", takeoff=(32.2006, 119.5100))
        assert (field.takeoff.lat, field.takeoff.lon) == (32.2006, 119.5100)

    def test_settings_and_default_heading(self) -> None:
        """The options go into the field; unset, the rows follow the longest edge (the 120 m
        south edge, about 87.6° from north)."""
        draft = parse_plan(PLAN.read_bytes(), "north-block.plan")
        field = to_field(draft, "N", FieldSettings(spray_altitude_m=3.0, speed_mps=4.0,
                                                   swath_width_m=5.0, headland_margin_m=1.0))
        assert (field.spray_altitude_m, field.speed_mps, field.swath_width_m,
                field.headland_margin_m) == (3.0, 4.0, 5.0, 1.0)
        assert field.row_heading_deg == longest_edge_heading(field.boundary)
        assert field.row_heading_deg == pytest.approx(90 - math.degrees(math.atan2(5, 120)),
                                                      abs=0.05)
        field = to_field(draft, "N", FieldSettings(row_heading_deg=270.0))
        assert field.row_heading_deg == 270.0


class TestPlanRefusals:
    """Each bad plan is refused with the file, the JSON key path and the reason."""

    @staticmethod
    def refusal(change: Callable[[dict[str, Any]], object], *, takeoff: tuple[float, float]
                | None = None, settings: FieldSettings | None = None) -> list[str]:
        with pytest.raises(FieldImportError) as err:
            to_field(parse_plan(plan_bytes(change), "field.plan"), "N", settings,
                     takeoff=takeoff)
        return problems(err)

    def test_too_few_points(self) -> None:
        def two(doc: dict[str, Any]) -> None:
            doc["mission"]["items"][1]["polygon"] = doc["mission"]["items"][1]["polygon"][:2]
        assert self.refusal(two) == ["field.plan: mission.items[1].polygon: expected at least "
                                     "3 [lat, lon] points, got 2"]

    def test_self_intersecting_survey(self) -> None:
        """The loader's simple-polygon check, reported at the survey's polygon."""
        def bow_tie(doc: dict[str, Any]) -> None:
            p = doc["mission"]["items"][1]["polygon"]
            p[1], p[2] = p[2], p[1]
        assert self.refusal(bow_tie) == ["field.plan: mission.items[1].polygon: polygon is "
                                         "self-intersecting: edge 0->1 crosses edge 2->3"]

    def test_degenerate_survey(self) -> None:
        """Three vertices on one line have no area."""
        def line(doc: dict[str, Any]) -> None:
            doc["mission"]["items"][1]["polygon"] = [[32.2, 119.5], [32.2001, 119.5],
                                                     [32.2002, 119.5]]
        assert self.refusal(line) == ["field.plan: mission.items[1].polygon: polygon has zero "
                                      "area: its vertices lie on one line"]

    def test_repeated_vertex(self) -> None:
        def repeat(doc: dict[str, Any]) -> None:
            p = doc["mission"]["items"][1]["polygon"]
            p.insert(2, p[1])
        assert self.refusal(repeat)[0].startswith(
            "field.plan: mission.items[1].polygon: vertex 2 repeats vertex 1")

    def test_string_coordinate(self) -> None:
        def string(doc: dict[str, Any]) -> None:
            doc["mission"]["items"][1]["polygon"][2][0] = "32.2"
        assert self.refusal(string) == ['field.plan: mission.items[1].polygon[2][0]: expected a '
                                        'number, got the string "32.2"']

    def test_latitude_out_of_range(self) -> None:
        def far(doc: dict[str, Any]) -> None:
            doc["mission"]["items"][1]["polygon"][1] = [95, 119.5]
        assert self.refusal(far) == ["field.plan: mission.items[1].polygon[1]: latitude 95 is "
                                     "outside [-90, 90]"]

    def test_point_not_a_pair(self) -> None:
        def flat(doc: dict[str, Any]) -> None:
            doc["mission"]["items"][1]["polygon"][0] = [32.2]
        assert self.refusal(flat) == ["field.plan: mission.items[1].polygon[0]: expected "
                                      "[lat, lon] or [lat, lon, alt], got an array of 1"]

    def test_not_a_plan(self) -> None:
        def mission_file(doc: dict[str, Any]) -> None:
            doc["fileType"] = "Mission"
        assert self.refusal(mission_file) == ['field.plan: fileType: must be "Plan" (a '
                                              'QGroundControl plan file), got the string '
                                              '"Mission"']

    def test_plan_version(self) -> None:
        def version(doc: dict[str, Any]) -> None:
            doc["version"] = 2
        assert self.refusal(version) == ["field.plan: version: plan file version the number 2 "
                                         "is not supported; QGroundControl writes version 1"]

    def test_geofence_version(self) -> None:
        def version(doc: dict[str, Any]) -> None:
            doc["geoFence"]["version"] = 3
        assert self.refusal(version) == ["field.plan: geoFence.version: the number 3 is not "
                                         "supported; QGroundControl writes version 2"]

    def test_missing_inclusion_flag(self) -> None:
        def no_flag(doc: dict[str, Any]) -> None:
            del doc["geoFence"]["polygons"][1]["inclusion"]
        assert self.refusal(no_flag) == ["field.plan: geoFence.polygons[1].inclusion: missing"]

    def test_circle_radius(self) -> None:
        def zero(doc: dict[str, Any]) -> None:
            doc["geoFence"]["circles"][0]["circle"]["radius"] = 0
        assert self.refusal(zero) == ["field.plan: geoFence.circles[0].circle.radius: must be "
                                      "more than 0 m, got 0"]

    def test_exclusion_outside_boundary(self) -> None:
        """A zone the loader finds outside the field is reported at its fence polygon."""
        def away(doc: dict[str, Any]) -> None:
            doc["geoFence"]["polygons"][1]["polygon"] = [
                [32.3, 119.6], [32.3, 119.6001], [32.3001, 119.6001]]
        assert self.refusal(away) == ["field.plan: geoFence.polygons[1].polygon: lies entirely "
                                      "outside the boundary"]

    def test_planned_home_outside_boundary(self) -> None:
        """A planned home off the field is refused at its key, with the way out."""
        def road(doc: dict[str, Any]) -> None:
            doc["mission"]["plannedHomePosition"] = [32.2003, 119.5093, 6.2]
        assert self.refusal(road) == ["field.plan: mission.plannedHomePosition: must be inside "
                                      "the boundary; give the take-off point with --takeoff "
                                      "LAT,LON"]

    def test_takeoff_in_exclusion_zone(self) -> None:
        """--takeoff on the pole's circle is refused at --takeoff."""
        pole = plan_doc()["geoFence"]["circles"][0]["circle"]["center"]
        assert self.refusal(lambda d: None, takeoff=(pole[0], pole[1])) == [
            "field.plan: --takeoff: is inside exclusion_zones[1]"]

    def test_no_boundary_at_all(self) -> None:
        def bare(doc: dict[str, Any]) -> None:
            del doc["mission"]["items"][1]
            doc["geoFence"]["polygons"] = []
        assert self.refusal(bare) == ['field.plan: mission.items: no survey (a ComplexItem with '
                                      '"complexItemType": "survey") and no inclusion geofence '
                                      "polygon: nothing gives the field's boundary"]

    def test_no_planned_home(self) -> None:
        def homeless(doc: dict[str, Any]) -> None:
            del doc["mission"]["plannedHomePosition"]
        assert self.refusal(homeless) == [
            "field.plan: no take-off point: a QGroundControl plan file has none; give it with "
            "--takeoff LAT,LON (inside the boundary, clear of the exclusion zones)"]

    def test_headland_too_wide(self) -> None:
        """A value from the command line is reported at its option."""
        lines = self.refusal(lambda d: None, settings=FieldSettings(headland_margin_m=40.0))
        assert len(lines) == 1
        assert lines[0].startswith("field.plan: --headland-margin-m: 40.0 m on each side "
                                   "leaves nothing to spray")

    def test_json_syntax(self) -> None:
        data = PLAN.read_bytes().replace(b'"fileType": "Plan",', b'"fileType": "Plan"', 1)
        with pytest.raises(FieldImportError) as err:
            parse_plan(data, "field.plan")
        assert problems(err) == ["field.plan: not valid JSON: line 3, column 5: Expecting ',' "
                                 "delimiter"]

    def test_nan(self) -> None:
        data = plan_bytes().replace(b'"radius": 3', b'"radius": NaN')
        with pytest.raises(FieldImportError) as err:
            parse_plan(data, "field.plan")
        assert problems(err) == ["field.plan: NaN is not a JSON number (a coordinate or radius "
                                 "must be finite)"]

    def test_placemark_option_refused(self) -> None:
        with pytest.raises(FieldImportError) as err:
            parse(PLAN.read_bytes(), "field.plan", placemark="North block")
        assert "--placemark chooses a KML Placemark" in problems(err)[0]


# --------------------------------------------------------------------------------------------
# KML and KMZ
# --------------------------------------------------------------------------------------------


class TestKml:
    def test_google_earth_round_trip(self, tmp_path: Path) -> None:
        """outerBoundaryIs → boundary, innerBoundaryIs → zone, lon,lat swapped to lat, lon,
        closing repeat dropped; the Point placemark is not a candidate."""
        outer, inners = kml_rings(GOOGLE_KML, "North block")
        draft = parse_kml(GOOGLE_KML.read_bytes(), "north-block.kml")
        field = round_trip(to_field(draft, "North block", takeoff=TAKEOFF), tmp_path)
        assert_ring(field.boundary, outer)
        assert len(field.exclusion_zones) == 1
        assert_ring(field.exclusion_zones[0], inners[0])
        assert (field.takeoff.lat, field.takeoff.lon) == TAKEOFF
        assert draft.boundary.where == ("Placemark 'North block' (line 36): outerBoundaryIs "
                                        "coordinates (line 52)")

    def test_same_field_as_the_plan(self) -> None:
        """The Google Earth drawing and the QGC plan of the same field agree (boundary and pond)."""
        kml = parse_kml(GOOGLE_KML.read_bytes(), "north-block.kml")
        plan = parse_plan(PLAN.read_bytes(), "north-block.plan")
        assert_ring(kml.boundary.points, list(plan.boundary.points))
        assert_ring(kml.exclusion_zones[0].points, list(plan.exclusion_zones[0].points))

    def test_kmz_round_trip(self, tmp_path: Path) -> None:
        """A KMZ (zip with doc.kml and an icon) imports like its KML."""
        outer, inners = kml_rings(GOOGLE_KML, "North block")
        data = kmz_bytes(GOOGLE_KML.read_bytes())
        assert detect_format(data) == "kmz"
        draft = parse(data, "north-block.kmz")
        assert draft.format == "kmz"
        field = round_trip(to_field(draft, "North block", takeoff=TAKEOFF), tmp_path)
        assert_ring(field.boundary, outer)
        assert_ring(field.exclusion_zones[0], inners[0])
        assert draft.boundary.where.startswith("doc.kml: Placemark 'North block' (line 36)")

    def test_kmz_without_doc_kml_uses_its_first_kml(self) -> None:
        data = kmz_bytes(GOOGLE_KML.read_bytes(), name="North block.kml")
        draft = parse_kmz(data, "f.kmz")
        assert draft.boundary.where.startswith("North block.kml: Placemark 'North block'")

    def test_qgis_export_needs_a_placemark_name(self, tmp_path: Path) -> None:
        """Two features are refused, listing them; --placemark picks one out of its
        MultiGeometry, and the other is noted."""
        data = QGIS_KML.read_bytes()
        with pytest.raises(FieldImportError) as err:
            parse_kml(data, "farm.kml")
        assert problems(err) == ["farm.kml: 2 Placemarks with a Polygon: Placemark 'North "
                                 "block' (line 9), Placemark 'South block' (line 18); choose one "
                                 "with --placemark NAME"]
        draft = parse_kml(data, "farm.kml", placemark="South block")
        outer, inners = kml_rings(QGIS_KML, "South block")
        field = round_trip(to_field(draft, "South", takeoff=SOUTH_TAKEOFF), tmp_path)
        assert_ring(field.boundary, outer)
        assert_ring(field.exclusion_zones[0], inners[0])
        assert draft.notes == ("Placemark 'North block' (line 9): another Polygon Placemark, "
                               "not imported",)
        with pytest.raises(FieldImportError) as err:
            parse_kml(data, "farm.kml", placemark="West block")
        assert problems(err) == ["farm.kml: --placemark 'West block': no Polygon Placemark has "
                                 "that name (there are: Placemark 'North block' (line 9), "
                                 "Placemark 'South block' (line 18))"]

    @pytest.mark.parametrize("namespace", ['xmlns="http://earth.google.com/kml/2.1"', ""])
    def test_older_and_missing_namespaces(self, namespace: str) -> None:
        """KML 2.1 (Google's namespace) and a namespace-less document read alike."""
        text = one_placemark_kml(SQUARE).decode().replace(
            'xmlns="http://www.opengis.net/kml/2.2"', namespace)
        draft = parse_kml(text.encode(), "old.kml")
        assert len(draft.boundary.points) == 4
        assert draft.boundary.points[1] == (32.2004511, 119.509762)

    def test_spaces_after_commas_and_unclosed_ring(self) -> None:
        """Tolerated: "lon, lat" with a space, and a ring whose last point is not the first."""
        draft = parse_kml(one_placemark_kml(
            "119.5093377, 32.2004511 119.5097620, 32.2004511 119.5097620,32.2008118"),
            "loose.kml")
        assert draft.boundary.points == ((32.2004511, 119.5093377), (32.2004511, 119.509762),
                                         (32.2008118, 119.509762))

    def test_inner_ring_is_an_exclusion_zone(self) -> None:
        draft = parse_kml(one_placemark_kml(SQUARE, HOLE), "hole.kml")
        assert draft.exclusion_zones[0].points == ((32.2006, 119.5095), (32.2006, 119.5096),
                                                   (32.2007, 119.5096))
        assert draft.exclusion_zones[0].where == ("Placemark 'North block' (line 4): "
                                                  "innerBoundaryIs coordinates (line 17)")


class TestKmlRefusals:
    """Each bad KML is refused with the file, the Placemark and element with lines, and why."""

    @staticmethod
    def refusal(data: bytes, *, takeoff: tuple[float, float] | None = SQUARE_TAKEOFF,
                name: str = "field.kml") -> list[str]:
        with pytest.raises(FieldImportError) as err:
            to_field(parse(data, name), "N", takeoff=takeoff)
        return problems(err)

    def test_not_lon_lat(self) -> None:
        coords = SQUARE.replace("119.5097620,32.2004511,0", "119.50")
        assert self.refusal(one_placemark_kml(coords)) == [
            "field.kml: Placemark 'North block' (line 4): outerBoundaryIs coordinates (line 10): "
            "vertex 1: '119.50' is not lon,lat[,alt]"]

    def test_not_a_number(self) -> None:
        coords = SQUARE.replace("119.5097620,32.2004511,0", "119.5097620,32.2004511x,0")
        assert self.refusal(one_placemark_kml(coords))[0].endswith(
            "vertex 1: '119.5097620,32.2004511x,0' is not lon,lat[,alt]")

    def test_swapped_lat_lon(self) -> None:
        """lat,lon written the QGC way round: the latitude is out of range, and the message
        asks whether they are swapped."""
        swapped = " ".join(",".join([t.split(",")[1], t.split(",")[0]]) for t in SQUARE.split())
        assert self.refusal(one_placemark_kml(swapped)) == [
            "field.kml: Placemark 'North block' (line 4): outerBoundaryIs coordinates (line 10): "
            "vertex 0: latitude 119.509 is outside [-90, 90] in '32.2004511,119.5093377' (KML "
            "writes lon,lat: are they swapped?)"]

    def test_two_points(self) -> None:
        coords = "119.5093377,32.2004511,0 119.5097620,32.2004511,0 119.5093377,32.2004511,0"
        assert self.refusal(one_placemark_kml(coords)) == [
            "field.kml: Placemark 'North block' (line 4): outerBoundaryIs coordinates (line 10): "
            "expected at least 3 lon,lat points, got 2"]

    def test_self_intersecting(self) -> None:
        tokens = SQUARE.split()
        tokens[1], tokens[2] = tokens[2], tokens[1]
        assert self.refusal(one_placemark_kml(" ".join(tokens))) == [
            "field.kml: Placemark 'North block' (line 4): outerBoundaryIs coordinates (line 10): "
            "polygon is self-intersecting: edge 0->1 crosses edge 2->3"]

    def test_inner_ring_outside(self) -> None:
        away = "119.6,32.3,0 119.6001,32.3,0 119.6001,32.3001,0 119.6,32.3,0"
        assert self.refusal(one_placemark_kml(SQUARE, away)) == [
            "field.kml: Placemark 'North block' (line 4): innerBoundaryIs coordinates (line 17): "
            "lies entirely outside the boundary"]

    def test_no_takeoff(self) -> None:
        assert self.refusal(one_placemark_kml(SQUARE), takeoff=None) == [
            "field.kml: no take-off point: a KML file has none; give it with --takeoff LAT,LON "
            "(inside the boundary, clear of the exclusion zones)"]

    def test_takeoff_outside(self) -> None:
        assert self.refusal(one_placemark_kml(SQUARE), takeoff=(32.3, 119.6)) == [
            "field.kml: --takeoff: must be inside the boundary"]

    def test_multigeometry_with_two_polygons(self) -> None:
        polygon = re.search(rb"<Polygon>.*?</Polygon>", QGIS_KML.read_bytes(), re.S)
        assert polygon is not None
        data = QGIS_KML.read_bytes().replace(polygon.group(0), polygon.group(0) * 2, 1)
        with pytest.raises(FieldImportError) as err:
            parse_kml(data, "farm.kml", placemark="North block")
        assert problems(err) == ["farm.kml: Placemark 'North block' (line 9): has 2 Polygons "
                                 "(lines 16, 16) in a MultiGeometry; a field has one boundary: "
                                 "make one Placemark per polygon"]

    def test_no_polygon(self) -> None:
        text = re.sub(rb"<Placemark>\s*<name>North block.*?</Placemark>", b"",
                      GOOGLE_KML.read_bytes(), flags=re.S)
        assert self.refusal(text) == ["field.kml: no Placemark with a Polygon (1 Placemarks, "
                                      "none a polygon): draw the field as a polygon"]

    def test_missing_outer_boundary(self) -> None:
        data = one_placemark_kml(SQUARE).replace(b"outerBoundaryIs", b"outerBoundary")
        assert self.refusal(data) == ["field.kml: Placemark 'North block' (line 4): its Polygon "
                                      "(line 6) has 0 outerBoundaryIs; expected one"]

    def test_malformed_xml(self) -> None:
        data = one_placemark_kml(SQUARE).replace(b"</LinearRing>", b"</LinearRings>")
        assert self.refusal(data) == ["field.kml: not well-formed XML: line 13, column 7: "
                                      "mismatched tag"]

    def test_doctype_refused(self) -> None:
        """Entity expansion (billion laughs) never starts: the DOCTYPE itself is refused."""
        bomb = (b'<?xml version="1.0"?>\n<!DOCTYPE kml [<!ENTITY a "aaaaaaaaaa">'
                b'<!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">]>\n'
                b'<kml xmlns="http://www.opengis.net/kml/2.2"><name>&b;</name></kml>\n')
        assert self.refusal(bomb) == ["field.kml: line 2: a DOCTYPE declaration; KML has none, "
                                      "and this reader expands no entities"]

    def test_not_kml(self) -> None:
        gpx = b'<?xml version="1.0"?>\n<gpx xmlns="http://www.topografix.com/GPX/1/1"></gpx>\n'
        assert self.refusal(gpx) == ["field.kml: the root element is "
                                     "<{http://www.topografix.com/GPX/1/1}gpx>, not KML's <kml> "
                                     "(namespace http://www.opengis.net/kml/2.2)"]

    def test_kmz_problems_name_the_member(self) -> None:
        coords = SQUARE.replace("119.5097620,32.2004511,0", "119.50")
        assert self.refusal(kmz_bytes(one_placemark_kml(coords)), name="field.kmz") == [
            "field.kmz: doc.kml: Placemark 'North block' (line 4): outerBoundaryIs coordinates "
            "(line 10): vertex 1: '119.50' is not lon,lat[,alt]"]

    def test_kmz_without_kml(self) -> None:
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w") as archive:
            archive.writestr("files/photo.jpg", b"\xff\xd8")
        assert self.refusal(buffer.getvalue(), name="field.kmz") == [
            "field.kmz: a KMZ archive needs a doc.kml; this one holds files/photo.jpg"]

    def test_broken_zip(self) -> None:
        data = kmz_bytes(GOOGLE_KML.read_bytes())[:200]
        lines = self.refusal(data, name="field.kmz")
        assert len(lines) == 1
        assert lines[0].startswith("field.kmz: not a KMZ (zip) archive: ")

    def test_unknown_content(self) -> None:
        assert self.refusal(b"GIF89a....", name="field.gif") == [
            "field.gif: not a QGroundControl plan (JSON), KML or KMZ file: it starts with "
            "b'GIF89a....'"]


class TestGeometry:
    def test_circle_vertex_count_grows_with_radius(self) -> None:
        """Small circles get 16 vertices; a 100 m circle gets enough to stay within 0.1 m."""
        assert len(circle_polygon(32.2, 119.5, 3.0)) == 16
        big = circle_polygon(32.2, 119.5, 100.0)
        n = len(big)
        assert 100.0 * (1 / math.cos(math.pi / n) - 1) <= 0.1
        assert 100.0 * (1 / math.cos(math.pi / (n - 4)) - 1) > 0.1

    def test_heading_is_in_half_circle(self) -> None:
        """A north-south long edge is 0°, whichever way round the polygon goes."""
        tall = [(32.2, 119.5), (32.2, 119.5001), (32.201, 119.5001), (32.201, 119.5)]
        assert longest_edge_heading(tall) == 0.0
        assert longest_edge_heading(tall[::-1]) == 0.0


# --------------------------------------------------------------------------------------------
# avoidctl import, end to end
# --------------------------------------------------------------------------------------------


@pytest.fixture
def workdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder with a fields/ subfolder, made the current directory."""
    (tmp_path / "fields").mkdir()
    monkeypatch.chdir(tmp_path)
    return tmp_path


class TestCommand:
    def test_plan_to_default_path_then_validate(self, workdir: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
        """The plan becomes fields/north-block.toml, which avoidctl validate accepts."""
        assert main(["import", str(PLAN), "--name", "North block"]) == 0
        out = capsys.readouterr().out.splitlines()
        path = workdir / "fields" / "north-block.toml"
        assert out[0] == f'imported field "North block" from {PLAN} (QGroundControl plan)'
        assert "  boundary: 4 vertices, 7225 m² (mission.items[1].polygon)" in out
        assert any(line.startswith("  exclusion zone 1: 16 vertices") for line in out)
        assert "  take-off: 32.2005413, 119.5105044 (mission.plannedHomePosition)" in out
        assert any(line.startswith("  route: ") and " rows, " in line for line in out)
        assert out[-1] == "wrote fields/north-block.toml (loads back as a valid field file)"
        text = path.read_text(encoding="utf-8")
        assert text.startswith("# avoidd field file written by `avoidctl import` on ")
        assert "# boundary: mission.items[1].polygon\n" in text
        assert main(["validate", str(path)]) == 0
        assert capsys.readouterr().out == f'{path}: ok (field "North block")\n'
        assert [p.name for p in (workdir / "fields").iterdir()] == ["north-block.toml"]

    def test_kmz_with_options(self, workdir: Path, capsys: pytest.CaptureFixture[str]) -> None:
        """KMZ with --takeoff and every field option, to --out; the file holds them."""
        kmz = workdir / "north.kmz"
        kmz.write_bytes(kmz_bytes(GOOGLE_KML.read_bytes()))
        out = workdir / "north.toml"
        assert main(["import", str(kmz), "--name", "North", "--out", str(out),
                     f"--takeoff={TAKEOFF[0]},{TAKEOFF[1]}", "--spray-altitude-m", "3",
                     "--speed-mps", "2.5", "--swath-width-m", "5", "--row-heading-deg", "-90",
                     "--headland-margin-m", "1.5"]) == 0
        field = load_field(out)
        assert (field.spray_altitude_m, field.speed_mps, field.swath_width_m,
                field.row_heading_deg, field.headland_margin_m) == (3.0, 2.5, 5.0, 270.0, 1.5)
        assert (field.takeoff.lat, field.takeoff.lon) == TAKEOFF
        assert_ring(field.boundary, kml_rings(GOOGLE_KML, "North block")[0])
        assert main(["validate", str(out)]) == 0
        assert "(KMZ)" in capsys.readouterr().out

    def test_existing_file_needs_force(self, workdir: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
        """An existing field file is left alone (exit 1) unless --force."""
        path = workdir / "fields" / "north-block.toml"
        path.write_text("# mine\n", encoding="utf-8")
        assert main(["import", str(PLAN), "--name", "North block"]) == 1
        assert capsys.readouterr().err == ("avoidctl import: fields/north-block.toml exists; "
                                           "give --force to replace it\n")
        assert path.read_text(encoding="utf-8") == "# mine\n"
        assert main(["import", str(PLAN), "--name", "North block", "--force"]) == 0
        assert load_field(path).name == "North block"
        assert sorted(p.name for p in (workdir / "fields").iterdir()) == ["north-block.toml"]

    def test_bad_input_writes_nothing(self, workdir: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
        """A refused file: exit 2, the FILE: WHERE: REASON line on stderr, no file left."""
        plan = workdir / "field.plan"
        plan.write_bytes(plan_bytes(lambda d: d["mission"]["items"][1].update(
            polygon=d["mission"]["items"][1]["polygon"][:2])))
        assert main(["import", str(plan), "--name", "N"]) == 2
        captured = capsys.readouterr()
        assert captured.err == (f"{plan}: mission.items[1].polygon: expected at least 3 "
                                "[lat, lon] points, got 2\n")
        assert captured.out == ""
        assert list((workdir / "fields").iterdir()) == []

    def test_kml_needs_takeoff(self, workdir: Path, capsys: pytest.CaptureFixture[str]) -> None:
        assert main(["import", str(GOOGLE_KML), "--name", "N"]) == 2
        assert "no take-off point: a KML file has none; give it with --takeoff" in \
            capsys.readouterr().err
        assert list((workdir / "fields").iterdir()) == []

    def test_no_route_is_a_warning(self, workdir: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
        """A valid field that no spray route fits is written, with a warning on stderr."""
        assert main(["import", str(PLAN), "--name", "N", "--swath-width-m", "50",
                     "--headland-margin-m", "20"]) == 0
        captured = capsys.readouterr()
        assert "avoidctl import: warning: no spray route fits this field: " in captured.err
        assert load_field(workdir / "fields" / "n.toml").swath_width_m == 50.0

    def test_missing_folder_and_file(self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture[str]) -> None:
        """No fields/ folder here, or an unreadable FILE: exit 1 with the reason."""
        monkeypatch.chdir(tmp_path)
        assert main(["import", str(PLAN), "--name", "N"]) == 1
        assert capsys.readouterr().err == ("avoidctl import: fields: no such folder (for "
                                           "fields/n.toml); create it or give --out FILE\n")
        assert main(["import", str(tmp_path / "none.plan"), "--name", "N",
                     "--out", str(tmp_path / "n.toml")]) == 1
        assert capsys.readouterr().err == (f"avoidctl import: cannot read {tmp_path}/none.plan: "
                                           "No such file or directory\n")

    def test_bad_takeoff_option(self, workdir: Path, capsys: pytest.CaptureFixture[str]) -> None:
        with pytest.raises(SystemExit) as err:
            main(["import", str(PLAN), "--name", "N", "--takeoff", "32.2"])
        assert err.value.code == 2
        assert "expected LAT,LON in degrees" in capsys.readouterr().err

    def test_unicode_name_slug(self, workdir: Path) -> None:
        """A field named in Chinese keeps its name and gets a file name from it."""
        assert main(["import", str(PLAN), "--name", "江苏 北块"]) == 0
        assert load_field(workdir / "fields" / "江苏-北块.toml").name == "江苏 北块"
