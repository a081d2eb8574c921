"""``avoidctl import``: a field drawn in QGroundControl or Google Earth/QGIS → a field file.

::

    avoidctl import FILE --name NAME [--out fields/SLUG.toml] [--force]
                    [--takeoff LAT,LON] [--placemark NAME] [--survey INDEX]
                    [--spray-altitude-m M] [--speed-mps V] [--swath-width-m W]
                    [--row-heading-deg DEG] [--headland-margin-m M]

FILE is a QGroundControl ``.plan``, a ``.kml`` or a ``.kmz`` (told apart by content); what is
read from each and why is in :mod:`avoidd.fieldimport`. The other field-file values come from
the options, named after the field-file keys; defaults: 2 m, 2 m/s, 4 m swath, 2 m headland
(the paper's test field, FPC 2), rows along the boundary's longest edge. ``--takeoff`` is
required for KML/KMZ (they have no take-off point) and overrides a plan's planned home; write
it ``--takeoff=LAT,LON`` when LAT is negative.

The file is written with :func:`avoidd.config.writer.to_toml` to a temporary file beside
``--out``, loaded back with :func:`avoidd.config.load_field` (what ``avoidctl validate``
runs) and compared with the imported field, then moved into place: an existing file is
never replaced without ``--force``, and no half-written or invalid file is left. The default
``--out`` is ``fields/SLUG.toml`` under the current folder (SLUG from NAME), which must exist.

Prints what was imported from where, the notes (fences and Placemarks not imported) and the
spray route it gives (a warning, not a failure, when no route fits: the swath or headland
may be changed in the file).

Exit codes: 0 written; 2 usage, or FILE cannot become a valid field (one
``FILE: WHERE: REASON`` line per problem on stderr); 1 FILE cannot be read, or the output
exists (without ``--force``) or cannot be written.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import re
import sys
from pathlib import Path

from avoidd.cli._common import positive_float
from avoidd.config import FieldConfig, load_field
from avoidd.config.writer import to_toml
from avoidd.errors import ConfigError, CoverageError, FieldImportError
from avoidd.fieldimport import (
    MAX_INPUT_BYTES,
    FieldDraft,
    FieldSettings,
    LatLon,
    area_m2,
    parse,
    to_field,
)
from avoidd.planning.coverage import plan_route

EXIT_OK = 0
EXIT_IO = 1
EXIT_BAD_INPUT = 2
_DEFAULTS = FieldSettings()
# Rows do not depend on the acceptance radius; the spray run's own row-end radius (0.5 m).
_SUMMARY_ACCEPTANCE_M = 0.5


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``import`` subcommand."""
    parser = subparsers.add_parser(
        "import", help="make a field file from a QGroundControl plan or a KML/KMZ polygon",
        description="Convert a field drawn in QGroundControl (.plan) or Google Earth/QGIS "
                    "(.kml, .kmz) into an avoidd field file that avoidctl validate accepts.")
    parser.add_argument("file", type=Path, metavar="FILE", help="a .plan, .kml or .kmz file")
    parser.add_argument("--name", required=True, help="the field's name")
    parser.add_argument("--out", type=Path, metavar="TOML",
                        help="field file to write (default: fields/SLUG.toml, SLUG from NAME)")
    parser.add_argument("--force", action="store_true", help="replace an existing field file")
    parser.add_argument("--takeoff", type=_lat_lon, metavar="LAT,LON",
                        help="take-off point, degrees (required for KML/KMZ; overrides a "
                             "plan's planned home); --takeoff=LAT,LON if LAT is negative")
    parser.add_argument("--placemark", metavar="NAME",
                        help="KML/KMZ: the Placemark to import when several have a Polygon")
    parser.add_argument("--survey", type=int, metavar="INDEX",
                        help="plan: the survey to import (its index in mission.items) when "
                             "there are several")
    parser.add_argument("--spray-altitude-m", type=positive_float, metavar="M",
                        default=_DEFAULTS.spray_altitude_m,
                        help=f"spraying height (default: {_DEFAULTS.spray_altitude_m:g})")
    parser.add_argument("--speed-mps", type=positive_float, metavar="V",
                        default=_DEFAULTS.speed_mps,
                        help=f"spraying ground speed (default: {_DEFAULTS.speed_mps:g})")
    parser.add_argument("--swath-width-m", type=positive_float, metavar="W",
                        default=_DEFAULTS.swath_width_m,
                        help=f"width sprayed by one pass (default: {_DEFAULTS.swath_width_m:g})")
    parser.add_argument("--row-heading-deg", type=_heading, metavar="DEG",
                        help="direction of the rows, clockwise from north (default: along "
                             "the boundary's longest edge)")
    parser.add_argument("--headland-margin-m", type=_non_negative, metavar="M",
                        default=_DEFAULTS.headland_margin_m,
                        help="unsprayed strip inside the boundary "
                             f"(default: {_DEFAULTS.headland_margin_m:g})")
    parser.set_defaults(handler=run)


def _lat_lon(text: str) -> LatLon:
    parts = text.split(",")
    try:
        lat, lon = (float(p) for p in parts)
    except ValueError:
        msg = f"expected LAT,LON in degrees, e.g. 32.19919,119.50267, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        msg = f"latitude must be within [-90, 90] and longitude within [-180, 180]: {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return (lat, lon)


def _heading(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        msg = f"must be a finite number of degrees: {text}"
        raise argparse.ArgumentTypeError(msg)
    return value % 360.0


def _non_negative(text: str) -> float:
    value = float(text)
    if not value >= 0 or not math.isfinite(value):
        msg = f"must be zero or more: {text}"
        raise argparse.ArgumentTypeError(msg)
    return value


def slug(name: str) -> str:
    """``"North block 3"`` → ``"north-block-3"``; letters of any script are kept."""
    return re.sub(r"[\W_]+", "-", name.strip().lower()).strip("-")


def _error(message: str) -> None:
    print(f"avoidctl import: {message}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Import ``args.file``, write the field file, print the summary; the exit status."""
    source: Path = args.file
    out = _output_path(args)
    if out is None:
        return EXIT_IO
    data = _read(source)
    if data is None:
        return EXIT_IO
    settings = FieldSettings(
        spray_altitude_m=args.spray_altitude_m, speed_mps=args.speed_mps,
        swath_width_m=args.swath_width_m, row_heading_deg=args.row_heading_deg,
        headland_margin_m=args.headland_margin_m)
    try:
        draft = parse(data, str(source), placemark=args.placemark, survey=args.survey)
        field = to_field(draft, args.name, settings, takeoff=args.takeoff)
    except FieldImportError as err:
        for line in err.lines():
            print(line, file=sys.stderr)
        return EXIT_BAD_INPUT
    text = to_toml(field, header=_header(draft, source, args))
    if not _write(out, text, field, force=args.force):
        return EXIT_IO
    _print_summary(draft, field, args, out)
    return EXIT_OK


def _output_path(args: argparse.Namespace) -> Path | None:
    out: Path | None = args.out
    if out is None:
        name = slug(args.name)
        if not name:
            _error(f"cannot make a file name from --name {args.name!r}; give --out FILE")
            return None
        out = Path("fields") / f"{name}.toml"
    if not out.parent.is_dir():
        _error(f"{out.parent}: no such folder (for {out}); create it or give --out FILE")
        return None
    if out.exists() and not args.force:
        _error(f"{out} exists; give --force to replace it")
        return None
    return out


def _read(source: Path) -> bytes | None:
    try:
        size = source.stat().st_size
        if size > MAX_INPUT_BYTES:
            _error(f"{source}: {size} bytes, more than the {MAX_INPUT_BYTES} a field file "
                   "import reads")
            return None
        return source.read_bytes()
    except OSError as err:
        _error(f"cannot read {source}: {err.strerror or err}")
        return None


def _write(out: Path, text: str, field: FieldConfig, *, force: bool) -> bool:
    """Write ``text`` beside ``out``, prove it loads back as ``field``, move it into place."""
    temporary = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        temporary.write_text(text, encoding="utf-8")
        try:
            loaded = load_field(temporary)
        except ConfigError as err:  # a writer/loader mismatch, not the user's input
            _error(f"the written field does not load back, nothing written:\n{err}")
            return False
        if loaded != field:
            _error("the written field loads back different from the import, nothing written")
            return False
        if force:
            os.replace(temporary, out)
        else:
            os.link(temporary, out)  # never replaces: FileExistsError if it appeared since
    except FileExistsError:
        _error(f"{out} exists; give --force to replace it")
        return False
    except OSError as err:
        _error(f"cannot write {out}: {err.strerror or err}")
        return False
    finally:
        temporary.unlink(missing_ok=True)
    return True


def _takeoff_source(draft: FieldDraft, args: argparse.Namespace) -> str:
    if args.takeoff is not None or draft.takeoff is None:
        return "--takeoff"
    return draft.takeoff.where


def _header(draft: FieldDraft, source: Path, args: argparse.Namespace) -> str:
    today = datetime.date.today().isoformat()
    lines = [
        f"avoidd field file written by `avoidctl import` on {today} from {source.name} "
        f"({draft.format_name}).",
        f"boundary: {draft.boundary.where}",
        *(f"exclusion_zones[{i}]: {z.where}" + (f" ({z.drawn_as})" if z.drawn_as else "")
          for i, z in enumerate(draft.exclusion_zones)),
        f"takeoff: {_takeoff_source(draft, args)}",
        "spray_altitude_m, speed_mps, swath_width_m, headland_margin_m: avoidctl import "
        "options (or their defaults)",
        "row_heading_deg: " + ("--row-heading-deg" if args.row_heading_deg is not None
                               else "along the boundary's longest edge"),
    ]
    return "\n".join(lines)


def _print_summary(draft: FieldDraft, field: FieldConfig, args: argparse.Namespace,
                   out: Path) -> None:
    print(f'imported field "{field.name}" from {args.file} ({draft.format_name})')
    print(f"  boundary: {len(field.boundary)} vertices, {area_m2(field.boundary):.0f} m² "
          f"({draft.boundary.where})")
    for i, zone in enumerate(draft.exclusion_zones):
        drawn = f", {zone.drawn_as}" if zone.drawn_as else ""
        print(f"  exclusion zone {i}: {len(zone.points)} vertices, "
              f"{area_m2(zone.points):.1f} m² ({zone.where}{drawn})")
    print(f"  take-off: {field.takeoff.lat:.7f}, {field.takeoff.lon:.7f} "
          f"({_takeoff_source(draft, args)})")
    heading = "" if args.row_heading_deg is not None else " (along the longest edge)"
    print(f"  rows: heading {field.row_heading_deg:g}°{heading}, swath {field.swath_width_m:g} m, "
          f"headland {field.headland_margin_m:g} m, {field.spray_altitude_m:g} m at "
          f"{field.speed_mps:g} m/s")
    for note in draft.notes:
        print(f"  note: {note}")
    try:
        route = plan_route(field, acceptance_radius_m=_SUMMARY_ACCEPTANCE_M)
    except (CoverageError, ValueError) as err:
        print(f"avoidctl import: warning: no spray route fits this field: {err}",
              file=sys.stderr)
    else:
        print(f"  route: {len(route.rows)} rows, {route.spray_length_m:.0f} m sprayed, "
              f"{route.area_covered_m2:.0f} m² covered")
    print(f"wrote {out} (loads back as a valid field file)")
