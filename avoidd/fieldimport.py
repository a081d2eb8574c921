"""Fields drawn in a ground-control station → a :class:`FieldDraft` → a validated field.

Pure: bytes in, a draft (:func:`parse`) or a :class:`~avoidd.config.FieldConfig`
(:func:`to_field`) out; nothing is read, written or logged here. ``avoidctl import``
(:mod:`avoidd.cli.importer`) does the files.

Formats
-------
**QGroundControl plan** (``.plan``: JSON, ``"fileType": "Plan"``, ``"version": 1``; the keys
are those QGC's ``MissionController``, ``SurveyComplexItem``, ``GeoFenceController``,
``QGCFencePolygon`` and ``QGCFenceCircle`` write, as in its developer guide's "Plan File
Format"). Coordinates are ``[lat, lon]`` or ``[lat, lon, alt]`` arrays.

* boundary: the ``polygon`` of the survey, the ``mission.items[i]`` with ``"type":
  "ComplexItem"`` and ``"complexItemType": "survey"``;
* exclusion zones: each ``geoFence.polygons[j]`` with ``"inclusion": false``, and each
  ``geoFence.circles[j]`` with ``"inclusion": false`` (``circle: {center, radius}``) as a
  polygon (see Choices);
* take-off: ``mission.plannedHomePosition`` (``[lat, lon, alt]``; the altitude is dropped).

**KML 2.2** (``.kml``, or ``.kmz``: a zip whose main file is ``doc.kml``) as Google Earth and
QGIS (GDAL's KML driver) write it: the Placemark that has a ``Polygon`` (at any depth of
``Document``/``Folder`` nesting, directly or in a ``MultiGeometry``) gives the boundary from
``outerBoundaryIs/LinearRing/coordinates`` and one exclusion zone per ``innerBoundaryIs``
``LinearRing``. Coordinates are whitespace-separated ``lon,lat[,alt]`` tuples.

Choices
-------
* **Several candidates are refused, never guessed.** A plan with several surveys needs
  ``survey=`` (its index in ``mission.items``); a KML file with several polygon Placemarks
  needs ``placemark=`` (its ``name``); a Placemark whose ``MultiGeometry`` holds several
  polygons is refused (a field has one outline). The message lists the candidates.
* **Inclusion geofences.** With a survey, inclusion polygons and circles are fences around the
  field for PX4 to enforce; they are not imported (a note says so). Without a survey, a single
  inclusion polygon is the boundary (a plan drawn only as a fence); several are refused.
  Home-centred circles (QGC's version-2 circles) are always inclusion fences.
* **Exclusion circles become circumscribed polygons**: ``n`` vertices at ``r / cos(π/n)``, so
  the polygon contains the whole circle and exceeds it by at most :data:`CIRCLE_TOLERANCE_M`
  (``n`` from 16 to 256); the field file has polygons only.
* **No take-off point is invented.** KML has none, and a plan's planned home is where QGC
  put it: :func:`to_field` takes ``takeoff=`` (it overrides the plan's), and refuses without
  one. The loader's checks (inside the boundary, outside every zone) apply, reported at the
  source of the point.
* **Checks are the field file's.** The draft is validated by the same model as a field file
  (:func:`avoidd.config.loader.validate_field`: at least 3 distinct vertices, simple polygons
  with area, zones overlapping the boundary, take-off inside), and each problem is reported at
  the element or JSON key it came from. The parsers check only what they must to build the
  draft (types, number syntax, coordinate ranges, at least 3 points), with the same vertex
  numbering (from 0, after dropping a closing repeat) as the loader's messages.
* **Versions.** Plan ``version`` 1, ``mission.version`` 2 and ``geoFence.version`` 2 (what
  QGC 3.2 and later write) are read; a version-1 geofence (older QGC: one inclusion polygon)
  is ignored with a note, as QGC itself ignores it. Other versions are refused.
* **Hostile input.** KML is parsed by expat with any DOCTYPE refused (KML never has one), so
  no entity is expanded or fetched; a KMZ's main file is read only up to
  :data:`MAX_INPUT_BYTES` whatever its zip header claims. JSON ``NaN``/``Infinity`` are
  refused. Element line numbers come from expat's positions as the tree is built.
* **Row heading.** Left unset, the rows run along the boundary's longest edge (fewest turns
  for a field drawn as a rectangle-like outline), in ``[0, 180)`` degrees.
"""

from __future__ import annotations

import io
import json
import math
import re
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, NoReturn
from xml.etree.ElementTree import Element, TreeBuilder
from xml.parsers import expat

from avoidd.config import FieldConfig
from avoidd.config import _geometry as geo
from avoidd.config.loader import validate_field
from avoidd.errors import ConfigError, ConfigProblem, FieldImportError

LatLon = tuple[float, float]
Format = Literal["plan", "kml", "kmz"]

#: Largest input (and KMZ member) read, in bytes; a field outline is a few kilobytes.
MAX_INPUT_BYTES = 32 * 1024 * 1024
#: How far an exclusion circle's polygon may reach outside the circle, metres.
CIRCLE_TOLERANCE_M = 0.1

FORMAT_NAMES: dict[Format, str] = {"plan": "QGroundControl plan", "kml": "KML", "kmz": "KMZ"}
#: The command-line option that sets each field-file key ``avoidctl import`` takes from it.
OPTION_NAMES = {
    "name": "--name", "spray_altitude_m": "--spray-altitude-m", "speed_mps": "--speed-mps",
    "swath_width_m": "--swath-width-m", "row_heading_deg": "--row-heading-deg",
    "headland_margin_m": "--headland-margin-m",
}
_KML_NAMESPACES = ("http://www.opengis.net/kml/2.2", "http://earth.google.com/kml/2.2",
                   "http://earth.google.com/kml/2.1", "http://earth.google.com/kml/2.0", "")
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\Z")
_COMMA = re.compile(r"\s*,\s*")
_ZONE_KEY = re.compile(r"exclusion_zones\[(\d+)\]")


@dataclass(frozen=True, slots=True)
class Ring:
    """A polygon read from the source: ``(lat, lon)`` vertices without a closing repeat,
    ``where`` it came from, and what it was drawn as (``""``, or e.g. a circle)."""

    points: tuple[LatLon, ...]
    where: str
    drawn_as: str = ""


@dataclass(frozen=True, slots=True)
class SourcePoint:
    """A position read from the source and ``where`` it came from."""

    lat: float
    lon: float
    where: str


@dataclass(frozen=True, slots=True)
class FieldDraft:
    """What a GCS file says about a field, before the values only the operator knows.

    ``source`` names the file in messages; ``format`` is a key of :data:`FORMAT_NAMES`;
    ``notes`` say what was read but not imported (inclusion fences, other items).
    """

    source: str
    format: Format
    boundary: Ring
    exclusion_zones: tuple[Ring, ...]
    takeoff: SourcePoint | None
    notes: tuple[str, ...] = ()

    @property
    def format_name(self) -> str:
        return FORMAT_NAMES[self.format]


@dataclass(frozen=True, slots=True)
class FieldSettings:
    """The field-file values a GCS drawing does not carry (``configs/fields/`` names).

    The defaults are those of the paper's test field (FPC 2: 2 m at 2 m/s, a 4 m swath, 2 m
    headland; ``configs/fields/jiangsu-test-field.toml``); ``row_heading_deg=None`` runs the
    rows along the boundary's longest edge.
    """

    spray_altitude_m: float = 2.0
    speed_mps: float = 2.0
    swath_width_m: float = 4.0
    row_heading_deg: float | None = None
    headland_margin_m: float = 2.0


class _Problem(Exception):
    """One problem found while parsing; the public functions turn it into a FieldImportError."""

    def __init__(self, where: str, reason: str) -> None:
        super().__init__(f"{where}: {reason}")
        self.where = where
        self.reason = reason


def _fail(where: str, reason: str) -> NoReturn:
    raise _Problem(where, reason)


# --------------------------------------------------------------------------------------------
# Entry points
# --------------------------------------------------------------------------------------------


def detect_format(data: bytes) -> Format | None:
    """The format of ``data`` by its content (a zip, a JSON object or XML), or ``None``."""
    if data.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        return "kmz"
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        return "kml"  # UTF-16 with a byte-order mark: XML (JSON files are UTF-8)
    head = data.removeprefix(b"\xef\xbb\xbf").lstrip()
    if head.startswith(b"{"):
        return "plan"
    if head.startswith(b"<"):
        return "kml"
    return None


def parse(data: bytes, source: str, *, placemark: str | None = None,
          survey: int | None = None) -> FieldDraft:
    """Read a QGroundControl plan, KML or KMZ file's ``data`` (told apart by content).

    ``placemark`` (KML/KMZ) and ``survey`` (plan) choose among several candidates; each is
    refused for the other format. Raises :class:`FieldImportError` naming ``source``.
    """
    fmt = detect_format(data)
    if fmt is None:
        raise FieldImportError(source, [ConfigProblem("", (
            "not a QGroundControl plan (JSON), KML or KMZ file: it starts with "
            f"{data[:16]!r}"))])
    if fmt == "plan" and placemark is not None:
        raise FieldImportError(source, [ConfigProblem("", (
            "--placemark chooses a KML Placemark, but this is a QGroundControl plan "
            "(use --survey INDEX to choose a survey)"))])
    if fmt != "plan" and survey is not None:
        raise FieldImportError(source, [ConfigProblem("", (
            f"--survey chooses a QGroundControl survey, but this is a {FORMAT_NAMES[fmt]} "
            "file (use --placemark NAME to choose a Placemark)"))])
    if fmt == "plan":
        return parse_plan(data, source, survey=survey)
    if fmt == "kmz":
        return parse_kmz(data, source, placemark=placemark)
    return parse_kml(data, source, placemark=placemark)


def parse_plan(data: bytes, source: str, *, survey: int | None = None) -> FieldDraft:
    """Read a QGroundControl ``.plan``; ``survey`` is the index in ``mission.items`` of the
    survey to import when there are several."""
    try:
        return _plan(_load_json(data), source, survey)
    except _Problem as problem:
        raise FieldImportError(source, [ConfigProblem(problem.where, problem.reason)]) from None


def parse_kml(data: bytes, source: str, *, placemark: str | None = None) -> FieldDraft:
    """Read a KML document; ``placemark`` is the name of the Placemark to import when several
    have a Polygon."""
    try:
        return _kml(data, source, "kml", placemark, member="")
    except _Problem as problem:
        raise FieldImportError(source, [ConfigProblem(problem.where, problem.reason)]) from None


def parse_kmz(data: bytes, source: str, *, placemark: str | None = None) -> FieldDraft:
    """Read a KMZ archive: its ``doc.kml``, or else its first ``.kml`` file (Google's rule)."""
    try:
        member, text = _kmz_member(data)
        return _kml(text, source, "kmz", placemark, member=member)
    except _Problem as problem:
        raise FieldImportError(source, [ConfigProblem(problem.where, problem.reason)]) from None


def to_field(draft: FieldDraft, name: str, settings: FieldSettings | None = None, *,
             takeoff: LatLon | None = None) -> FieldConfig:
    """The validated field of ``draft`` named ``name``, with ``settings`` and, if given, the
    take-off point ``takeoff`` (``(lat, lon)``, overriding the draft's).

    Raises :class:`FieldImportError` with every problem the field-file checks find, each at
    its source: the draft's JSON key or KML element, or the command-line option.
    """
    settings = settings or FieldSettings()
    if takeoff is not None:
        point, takeoff_where = takeoff, "--takeoff"
    elif draft.takeoff is not None:
        point, takeoff_where = (draft.takeoff.lat, draft.takeoff.lon), draft.takeoff.where
    else:
        raise FieldImportError(draft.source, [ConfigProblem("", (
            f"no take-off point: a {draft.format_name} file has none; give it with "
            "--takeoff LAT,LON (inside the boundary, clear of the exclusion zones)"))])
    heading = (settings.row_heading_deg if settings.row_heading_deg is not None
               else longest_edge_heading(draft.boundary.points))
    data: dict[str, Any] = {
        "name": name,
        "boundary": [list(p) for p in draft.boundary.points],
        "exclusion_zones": [[list(p) for p in zone.points] for zone in draft.exclusion_zones],
        "spray_altitude_m": settings.spray_altitude_m,
        "speed_mps": settings.speed_mps,
        "swath_width_m": settings.swath_width_m,
        "row_heading_deg": heading,
        "headland_margin_m": settings.headland_margin_m,
        "takeoff": {"lat": point[0], "lon": point[1]},
    }
    try:
        return validate_field(data, draft.source)
    except ConfigError as err:
        problems = [_at_source(p, draft, takeoff_where) for p in err.problems]
        raise FieldImportError(draft.source, problems) from err


def _at_source(problem: ConfigProblem, draft: FieldDraft, takeoff_where: str) -> ConfigProblem:
    """``problem`` (keyed as in a field file) keyed by where its value came from instead."""
    key, reason = problem.key, problem.reason
    zone = _ZONE_KEY.match(key)
    if key == "boundary" or key.startswith("boundary["):
        where, rest = draft.boundary.where, key[len("boundary"):]
    elif zone is not None and int(zone.group(1)) < len(draft.exclusion_zones):
        where, rest = draft.exclusion_zones[int(zone.group(1))].where, key[zone.end():]
    elif key == "takeoff" or key.startswith("takeoff."):
        where, rest = takeoff_where, key[len("takeoff"):].lstrip(".")
        if takeoff_where != "--takeoff":
            reason += "; give the take-off point with --takeoff LAT,LON"
    elif key in OPTION_NAMES:
        where, rest = OPTION_NAMES[key], ""
    else:
        where, rest = key, ""
    return ConfigProblem(where, f"{rest}: {reason}" if rest else reason)


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


def longest_edge_heading(points: Sequence[LatLon]) -> float:
    """Direction of the polygon's longest edge, degrees clockwise from north in ``[0, 180)``,
    rounded to 0.01°."""
    xy = geo.project(points, points[0])
    best, heading = -1.0, 0.0
    for (x0, y0), (x1, y1) in zip(xy, xy[1:] + xy[:1], strict=True):
        length = math.hypot(x1 - x0, y1 - y0)
        if length > best:
            best, heading = length, math.degrees(math.atan2(x1 - x0, y1 - y0)) % 180.0
    return round(heading, 2) % 180.0


def area_m2(points: Sequence[LatLon]) -> float:
    """Area of the polygon, square metres (the field checks' local projection)."""
    return abs(geo.signed_area(geo.project(points, points[0])))


def circle_polygon(lat: float, lon: float, radius_m: float,
                   tolerance_m: float = CIRCLE_TOLERANCE_M) -> tuple[LatLon, ...]:
    """A regular polygon containing the circle, at most ``tolerance_m`` outside it.

    ``n`` (16..256) vertices at ``radius_m / cos(π/n)``, the first due north, clockwise; the
    offsets use the WGS-84 metres per degree at ``lat`` (the field checks' projection).
    """
    n = 16
    while n < 256 and radius_m * (1.0 / math.cos(math.pi / n) - 1.0) > tolerance_m:
        n += 4
    outer = radius_m / math.cos(math.pi / n)
    per_lat, per_lon = geo.metres_per_degree(lat)
    out: list[LatLon] = []
    for k in range(n):
        theta = 2.0 * math.pi * k / n
        east, north = outer * math.sin(theta), outer * math.cos(theta)
        out.append((lat + north / per_lat,
                    (lon + east / per_lon + 180.0) % 360.0 - 180.0))
    return tuple(out)


def _ring(points: list[LatLon], where: str, unit: str, drawn_as: str = "") -> Ring:
    if len(points) > 1 and points[-1] == points[0]:
        points = points[:-1]
    if len(points) < 3:
        _fail(where, f"expected at least 3 {unit} points, got {len(points)}")
    return Ring(tuple(points), where, drawn_as)


def _check_range(lat: float, lon: float, where: str, hint: str = "") -> None:
    if not -90.0 <= lat <= 90.0:
        _fail(where, f"latitude {lat:g} is outside [-90, 90]{hint}")
    if not -180.0 <= lon <= 180.0:
        _fail(where, f"longitude {lon:g} is outside [-180, 180]{hint}")


# --------------------------------------------------------------------------------------------
# QGroundControl .plan
# --------------------------------------------------------------------------------------------


def _load_json(data: bytes) -> Any:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        _fail("", f"not UTF-8 text (bad byte at offset {err.start})")
    try:
        return json.loads(text, parse_constant=_json_constant)
    except json.JSONDecodeError as err:
        _fail("", f"not valid JSON: line {err.lineno}, column {err.colno}: {err.msg}")


def _json_constant(name: str) -> NoReturn:
    _fail("", f"{name} is not a JSON number (a coordinate or radius must be finite)")


def _kind(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, (int, float)):
        return f"the number {value!r}"
    if isinstance(value, str):
        return f"the string {json.dumps(value)[:40]}"
    return "an object" if isinstance(value, dict) else "an array"


def _key(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _member(obj: dict[str, Any], key: str, where: str) -> Any:
    if key not in obj:
        _fail(_key(where, key), "missing")
    return obj[key]


def _object(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        _fail(where, f"expected an object, got {_kind(value)}")
    return value


def _array(value: Any, where: str) -> list[Any]:
    if not isinstance(value, list):
        _fail(where, f"expected an array, got {_kind(value)}")
    return value


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(where, f"expected a number, got {_kind(value)}")
    return float(value)


def _bool(value: Any, where: str) -> bool:
    if not isinstance(value, bool):
        _fail(where, f"expected true or false, got {_kind(value)}")
    return value


def _plan_point(value: Any, where: str) -> LatLon:
    """QGC's coordinate: ``[lat, lon]`` or ``[lat, lon, alt]``."""
    items = _array(value, where)
    if len(items) not in (2, 3):
        _fail(where, f"expected [lat, lon] or [lat, lon, alt], got an array of {len(items)}")
    lat, lon = (_number(v, f"{where}[{k}]") for k, v in enumerate(items[:2]))
    if len(items) == 3 and items[2] is not None:  # QGC writes null for an unknown altitude
        _number(items[2], f"{where}[2]")
    _check_range(lat, lon, where)
    return (lat, lon)


def _plan_ring(value: Any, where: str, drawn_as: str = "") -> Ring:
    vertices = _array(value, where)
    points = [_plan_point(v, f"{where}[{k}]") for k, v in enumerate(vertices)]
    return _ring(points, where, "[lat, lon]", drawn_as)


def _plan(doc: Any, source: str, survey: int | None) -> FieldDraft:
    if not isinstance(doc, dict):
        _fail("", f"expected a JSON object (a QGroundControl plan), got {_kind(doc)}")
    file_type = doc.get("fileType")
    if file_type != "Plan":
        got = "it is missing" if file_type is None else f"got {_kind(file_type)}"
        _fail("fileType", f'must be "Plan" (a QGroundControl plan file), {got}')
    if doc.get("version") != 1:
        _fail("version", f"plan file version {_kind(doc.get('version'))} is not supported; "
              "QGroundControl writes version 1")
    mission = _object(_member(doc, "mission", ""), "mission")
    if mission.get("version") != 2:
        _fail("mission.version", f"{_kind(mission.get('version'))} is not supported; "
              "QGroundControl 3.2 and later write version 2")
    items = _array(_member(mission, "items", "mission"), "mission.items")
    surveys: list[int] = []
    notes: list[str] = []
    for i, raw in enumerate(items):
        item = _object(raw, f"mission.items[{i}]")
        if item.get("type") == "ComplexItem":
            kind = item.get("complexItemType")
            if kind == "survey":
                surveys.append(i)
            else:
                notes.append(f"mission.items[{i}]: a {kind} complex item, not a field; "
                             "not imported")
    inclusions, exclusions = _fence(doc.get("geoFence"), notes)
    chosen = _choose_survey(surveys, survey, len(items))
    if chosen is not None:
        where = f"mission.items[{chosen}]"
        boundary = _plan_ring(_member(items[chosen], "polygon", where), f"{where}.polygon")
        notes += [f"{ring.where}: an inclusion geofence, not imported (the survey's polygon "
                  "is the boundary)" for ring in inclusions]
    elif len(inclusions) == 1:
        boundary = inclusions[0]
        notes.append(f"{boundary.where}: the plan has no survey; this inclusion geofence is "
                     "the boundary")
    elif inclusions:
        _fail("geoFence.polygons", (
            f"the plan has no survey and {len(inclusions)} inclusion polygons ("
            + ", ".join(r.where for r in inclusions) + "); a field has one boundary: add a "
            "survey over the field, or keep one inclusion polygon"))
    else:
        _fail("mission.items", 'no survey (a ComplexItem with "complexItemType": "survey") '
              "and no inclusion geofence polygon: nothing gives the field's boundary")
    takeoff = None
    if "plannedHomePosition" in mission:
        lat, lon = _plan_point(mission["plannedHomePosition"], "mission.plannedHomePosition")
        takeoff = SourcePoint(lat, lon, "mission.plannedHomePosition")
    return FieldDraft(source, "plan", boundary, tuple(exclusions), takeoff, tuple(notes))


def _choose_survey(surveys: list[int], survey: int | None, count: int) -> int | None:
    if survey is not None:
        if survey in surveys:
            return survey
        if not 0 <= survey < count:
            _fail("mission.items", f"--survey {survey}: no such item (the mission has "
                  f"{count} items, 0 to {count - 1})")
        listed = ", ".join(map(str, surveys)) or "none"
        _fail(f"mission.items[{survey}]", f"--survey {survey}: not a survey (surveys: {listed})")
    if len(surveys) > 1:
        _fail("mission.items", f"{len(surveys)} surveys (items "
              + ", ".join(map(str, surveys)) + "); choose one with --survey INDEX")
    return surveys[0] if surveys else None


def _fence(value: Any, notes: list[str]) -> tuple[list[Ring], list[Ring]]:
    """The inclusion and the exclusion polygons of ``geoFence`` (circles as polygons)."""
    if value is None:
        return [], []
    fence = _object(value, "geoFence")
    version = fence.get("version")
    if version is None or version == 1:
        notes.append("geoFence: version 1 (QGroundControl before 3.2) is ignored, as "
                     "QGroundControl ignores it")
        return [], []
    if version != 2:
        _fail("geoFence.version", f"{_kind(version)} is not supported; QGroundControl writes "
              "version 2")
    inclusions: list[Ring] = []
    exclusions: list[Ring] = []
    polygons = _array(_member(fence, "polygons", "geoFence"), "geoFence.polygons")
    for j, raw in enumerate(polygons):
        where = f"geoFence.polygons[{j}]"
        polygon = _object(raw, where)
        inclusion = _bool(_member(polygon, "inclusion", where), f"{where}.inclusion")
        ring = _plan_ring(_member(polygon, "polygon", where), f"{where}.polygon")
        (inclusions if inclusion else exclusions).append(ring)
    circles = _array(_member(fence, "circles", "geoFence"), "geoFence.circles")
    for j, raw in enumerate(circles):
        where = f"geoFence.circles[{j}]"
        circle = _object(raw, where)
        if _bool(_member(circle, "inclusion", where), f"{where}.inclusion") or \
                circle.get("homeCentered") is True:
            notes.append(f"{where}: an inclusion circle, not imported")
            continue
        shape = _object(_member(circle, "circle", where), f"{where}.circle")
        lat, lon = _plan_point(_member(shape, "center", f"{where}.circle"),
                               f"{where}.circle.center")
        radius = _number(_member(shape, "radius", f"{where}.circle"), f"{where}.circle.radius")
        if radius <= 0.0:
            _fail(f"{where}.circle.radius", f"must be more than 0 m, got {radius:g}")
        points = circle_polygon(lat, lon, radius)
        exclusions.append(Ring(points, where,
                               f"circle r = {radius:g} m as a {len(points)}-gon around it"))
    return inclusions, exclusions


# --------------------------------------------------------------------------------------------
# KML / KMZ
# --------------------------------------------------------------------------------------------


def _kmz_member(data: bytes) -> tuple[str, bytes]:
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, OSError) as err:
        _fail("", f"not a KMZ (zip) archive: {err}")
    with archive:
        kmls = [i for i in archive.infolist()
                if not i.is_dir() and i.filename.lower().endswith(".kml")]
        if not kmls:
            names = ", ".join(i.filename for i in archive.infolist()[:8]) or "nothing"
            _fail("", f"a KMZ archive needs a doc.kml; this one holds {names}")
        main = next((i for i in kmls if i.filename.lower() == "doc.kml"), kmls[0])
        if main.file_size > MAX_INPUT_BYTES:
            _fail(main.filename, f"{main.file_size} bytes uncompressed, more than the "
                  f"{MAX_INPUT_BYTES} read")
        try:
            with archive.open(main) as member:
                text = member.read(MAX_INPUT_BYTES + 1)
        except (zipfile.BadZipFile, RuntimeError, NotImplementedError, OSError, EOFError,
                zlib.error) as err:
            _fail(main.filename, f"cannot be read from the archive: {err}")
    if len(text) > MAX_INPUT_BYTES:
        _fail(main.filename, f"more than the {MAX_INPUT_BYTES} bytes read once uncompressed")
    return main.filename, text


def _parse_xml(data: bytes, context: str) -> tuple[Element, dict[Element, int]]:
    """The element tree of ``data`` and each element's line, by expat; no DOCTYPE allowed."""
    builder = TreeBuilder()
    lines: dict[Element, int] = {}
    parser = expat.ParserCreate(namespace_separator="}")
    parser.buffer_text = True

    def tag(name: str) -> str:
        return "{" + name if "}" in name else name

    def start(name: str, attrs: dict[str, str]) -> None:
        element = builder.start(tag(name), {tag(k): v for k, v in attrs.items()})
        lines[element] = parser.CurrentLineNumber

    def end(name: str) -> None:
        builder.end(tag(name))

    def doctype(*_: object) -> None:
        _fail(context, f"line {parser.CurrentLineNumber}: a DOCTYPE declaration; KML has "
              "none, and this reader expands no entities")

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.CharacterDataHandler = builder.data
    parser.StartDoctypeDeclHandler = doctype
    try:
        parser.Parse(data, True)
    except expat.ExpatError as err:
        _fail(context, f"not well-formed XML: line {err.lineno}, column {err.offset + 1}: "
              f"{expat.ErrorString(err.code)}")
    return builder.close(), lines


class _Kml:
    """Element lookup in one KML document: its namespace and element lines."""

    def __init__(self, root: Element, lines: dict[Element, int], member: str) -> None:
        self.root = root
        self.lines = lines
        self.prefix = f"{member}: " if member else ""
        ns, _, local = root.tag.removeprefix("{").rpartition("}")
        if local != "kml" or ns not in _KML_NAMESPACES:
            shown = f"{{{ns}}}{local}" if ns else local
            _fail(member, f"the root element is <{shown}>, not KML's <kml> "
                  f"(namespace {_KML_NAMESPACES[0]})")
        self.ns = ns

    def q(self, local: str) -> str:
        return f"{{{self.ns}}}{local}" if self.ns else local

    def line(self, element: Element) -> int:
        return self.lines[element]

    def label(self, placemark: Element) -> str:
        name = self.name(placemark)
        line = self.line(placemark)
        shown = f"Placemark {name!r} (line {line})" if name else \
            f"Placemark (unnamed, line {line})"
        return self.prefix + shown

    def name(self, placemark: Element) -> str:
        element = placemark.find(self.q("name"))
        return (element.text or "").strip() if element is not None else ""


def _kml(data: bytes, source: str, fmt: Format, placemark: str | None,
         member: str) -> FieldDraft:
    root, lines = _parse_xml(data, member)
    kml = _Kml(root, lines, member)
    candidates = [(pm, list(pm.iter(kml.q("Polygon")))) for pm in root.iter(kml.q("Placemark"))]
    candidates = [(pm, polygons) for pm, polygons in candidates if polygons]
    chosen, polygons = _choose_placemark(kml, candidates, placemark, member)
    label = kml.label(chosen)
    if len(polygons) > 1:
        at = ", ".join(str(kml.line(p)) for p in polygons)
        _fail(label, f"has {len(polygons)} Polygons (lines {at}) in a MultiGeometry; a field "
              "has one boundary: make one Placemark per polygon")
    polygon = polygons[0]
    outers = polygon.findall(kml.q("outerBoundaryIs"))
    if len(outers) != 1:
        _fail(label, f"its Polygon (line {kml.line(polygon)}) has {len(outers)} "
              "outerBoundaryIs; expected one")
    boundaries = _kml_rings(kml, outers[0], label)
    if len(boundaries) != 1:
        _fail(f"{label}: outerBoundaryIs (line {kml.line(outers[0])})",
              f"has {len(boundaries)} LinearRings; expected one")
    zones: list[Ring] = []
    for inner in polygon.findall(kml.q("innerBoundaryIs")):
        zones += _kml_rings(kml, inner, label)
    notes = [f"{kml.label(pm)}: another Polygon Placemark, not imported"
             for pm, _ in candidates if pm is not chosen]
    return FieldDraft(source, fmt, boundaries[0], tuple(zones), None, tuple(notes))


def _choose_placemark(kml: _Kml, candidates: list[tuple[Element, list[Element]]],
                      wanted: str | None, member: str) -> tuple[Element, list[Element]]:
    listed = ", ".join(kml.label(pm).removeprefix(kml.prefix) for pm, _ in candidates)
    if not candidates:
        count = sum(1 for _ in kml.root.iter(kml.q("Placemark")))
        _fail(member, f"no Placemark with a Polygon ({count} Placemarks, none a polygon): "
              "draw the field as a polygon")
    if wanted is not None:
        matches = [c for c in candidates if kml.name(c[0]) == wanted.strip()]
        if not matches:
            _fail(member, f"--placemark {wanted!r}: no Polygon Placemark has that name "
                  f"(there are: {listed})")
        if len(matches) > 1:
            at = ", ".join(str(kml.line(pm)) for pm, _ in matches)
            _fail(member, f"--placemark {wanted!r}: {len(matches)} Polygon Placemarks have "
                  f"that name (lines {at}); rename one")
        return matches[0]
    if len(candidates) > 1:
        _fail(member, f"{len(candidates)} Placemarks with a Polygon: {listed}; choose one "
              "with --placemark NAME")
    return candidates[0]


def _kml_rings(kml: _Kml, boundary: Element, label: str) -> list[Ring]:
    """The rings of an ``outerBoundaryIs`` or ``innerBoundaryIs`` (KML 2.2 has one in each;
    older writers put several LinearRings in one ``innerBoundaryIs``)."""
    kind = boundary.tag.rpartition("}")[2]
    rings = boundary.findall(kml.q("LinearRing"))
    if not rings:
        _fail(f"{label}: {kind} (line {kml.line(boundary)})", "has no LinearRing")
    out = []
    for ring in rings:
        coordinates = ring.find(kml.q("coordinates"))
        if coordinates is None:
            _fail(f"{label}: {kind} (line {kml.line(boundary)})",
                  f"its LinearRing (line {kml.line(ring)}) has no coordinates")
        at = f"{label}: {kind} coordinates (line {kml.line(coordinates)})"
        out.append(_ring(_kml_coordinates(coordinates.text or "", at), at, "lon,lat"))
    return out


def _kml_coordinates(text: str, where: str) -> list[LatLon]:
    """KML's ``lon,lat[,alt]`` tuples separated by whitespace → ``(lat, lon)`` pairs."""
    points: list[LatLon] = []
    for k, token in enumerate(_COMMA.sub(",", text.strip()).split()):
        parts = token.split(",")
        if len(parts) not in (2, 3) or not all(_NUMBER.match(p) for p in parts):
            _fail(where, f"vertex {k}: {token!r} is not lon,lat[,alt]")
        lon, lat = float(parts[0]), float(parts[1])
        _check_range(lat, lon, f"{where}: vertex {k}",
                     f" in {token!r} (KML writes lon,lat: are they swapped?)")
        points.append((lat, lon))
    return points


__all__ = [
    "CIRCLE_TOLERANCE_M",
    "FORMAT_NAMES",
    "MAX_INPUT_BYTES",
    "OPTION_NAMES",
    "FieldDraft",
    "FieldSettings",
    "Format",
    "Ring",
    "SourcePoint",
    "area_m2",
    "circle_polygon",
    "detect_format",
    "longest_edge_heading",
    "parse",
    "parse_kml",
    "parse_kmz",
    "parse_plan",
    "to_field",
]
