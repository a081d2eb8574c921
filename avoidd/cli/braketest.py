"""``avoidctl brake-test``: measure the vehicle's stopping distance and write ``[braking]``.

::

    avoidctl brake-test --vehicle FILE --connect URL --speeds 1 2 3 4 [--altitude 5]
                        [--heading-deg H] [--repeats 1] [--write] [--yes] [--json]
                        [--time-scale 1] [--connect-timeout 60]

The bring-up tool an integrator runs once on the real vehicle, in a safe open field: the real
airframe, payload and wind are not the SITL's. It connects, prints the plan and asks for
confirmation (``--yes``, or typing ``yes`` on a terminal) before arming; then takes off to
``--altitude``, and for each speed (ascending, ``--repeats`` times each) flies a straight
mission line from where it is, along ``--heading-deg`` (default: the current heading) and
back the other way on the next line, so that it stays near its start. Each line is
L = max(80 m, 40 s × v) long, as in the PX4 recordings (``../shared/data/px4-sih``). Once
the speed is steady (the 1 s mean within ±5 % of its mean for 3 s) — at the latest a reserve
before the line's end, so that PX4 never starts its own stop at the last waypoint —
``pause_mission`` (PX4 Hold) is sent and the telemetry recorded for 12 s (up to 25 s while the
vehicle is still moving). At the end it flies back over the start and lands.

The measurement (:mod:`avoidd.flight.braketest`): speed at the command (1 s mean from the
positions; the estimated velocity too), farthest along-track distance after it (the figure
the table holds), distance and time to 0.3 m/s, time to stop (< 0.1 m/s smoothed). The table
takes the largest distance and the smallest speed of the repeats per speed and must increase
in both; a faster run that did not stop longer is refused, naming the pair.

``--write`` rewrites only the vehicle file's ``[braking]`` section (every other byte kept;
appended if absent), checks that the result loads (:func:`avoidd.config.load_vehicle`), keeps
the old file as ``FILE.bak`` and replaces the file atomically. Without ``--write`` the section
is printed.

Safety: speeds above ``airframe.max_speed_mps`` and altitudes above
``airframe.max_altitude_m`` are refused before connecting; the vehicle must be on the ground;
the vehicle never leaves the lines' envelope printed in the plan (PX4 stops at a mission's last
waypoint) and is held if it strays more than 10 m from its line. On any error, Ctrl-C or
SIGTERM it is put in Hold where it is (never left flying a mission), the runs so far are
reported and nothing is written; the pilot takes over.

``--time-scale``: simulated seconds per wall second when flying a simulator (``sitl.vehicle
--speed-factor``). It scales the tool's wall-clock waits and its telemetry clock (sample time =
wall clock × time scale), nothing else. Against a real vehicle or PX4 SITL leave it at 1:
sample times are then this computer's clock, which is PX4's to within the link's jitter.

Exit codes: 0 measured (and written with ``--write``); 2 bad arguments or vehicle file; 1 a
failure: not confirmed, the vehicle not ready, a flight error, stopped by a signal, the table
refused, or the write refused.
"""

from __future__ import annotations

import argparse
import asyncio
import datetime as dt
import json
import math
import os
import sys
import tempfile
import threading
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import structlog

from avoidd._aio import wait_for
from avoidd.cli._common import positive_float, positive_int
from avoidd.config import VehicleConfig, load_vehicle
from avoidd.errors import AvoiddError, ConfigError, FlightError
from avoidd.flight.braketest import (
    LINE_S,
    MIN_LINE_M,
    BrakeRun,
    BrakeTableError,
    Leg,
    Sample,
    SteadyDetector,
    TableRow,
    braking_section,
    braking_table,
    check_rewrite,
    mean_speed_of,
    measure_brake,
    plan_extent,
    plan_legs,
    replace_braking_section,
    source_text,
)
from avoidd.flight.mission_items import Waypoint
from avoidd.flight.state import FlightMode, VehicleState
from avoidd.flight.vehicle import Vehicle
from avoidd.planning.geo import LocalFrame

log = structlog.get_logger()

PROG = "avoidctl brake-test"
#: Recording after the pause, vehicle seconds: at least RECORD_S, up to RECORD_MAX_S while the
#: vehicle has not stopped (< 0.1 m/s smoothed).
RECORD_S = 12.0
RECORD_MAX_S = 25.0
#: Hold and fail when the vehicle is this far from its line, metres.
MAX_CROSS_TRACK_M = 10.0
#: The speed back to the start, m/s (capped by airframe.max_speed_mps).
RETURN_SPEED_MPS = 2.0
#: The line's waypoints' acceptance radius, metres (PX4's NAV_ACC_RAD default).
ACCEPTANCE_M = 2.0
#: The monitor's period while flying a line, wall seconds.
MONITOR_PERIOD_S = 0.02
#: No LOCAL_POSITION_NED for this long (wall seconds) fails the test.
TELEMETRY_TIMEOUT_S = 5.0
HOLD_TIMEOUT_S = 10.0


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "brake-test", help="fly straight lines, pause, measure PX4's stopping distance",
        description="Bring-up on the real vehicle in a safe open field: fly a straight mission "
                    "line at each speed, pause (PX4 Hold) at steady speed, measure the distance "
                    "flown from telemetry, and write the vehicle file's [braking] section "
                    "(which the warning distance uses). Prints the plan and asks before arming.")
    p.add_argument("--vehicle", type=Path, required=True, help="vehicle file (its [braking] "
                   "section is rewritten with --write)")
    p.add_argument("--connect", required=True, metavar="URL",
                   help="MAVSDK URL, e.g. serial:///dev/ttyTHS1:921600 or udpin://0.0.0.0:14540")
    p.add_argument("--speeds", type=positive_float, nargs="+", required=True, metavar="V",
                   help="commanded ground speeds, m/s (at least 2, at most "
                        "airframe.max_speed_mps); flown slowest first")
    p.add_argument("--altitude", type=positive_float, default=5.0, metavar="M",
                   help="flight altitude above home, m (5)")
    p.add_argument("--heading-deg", type=float, metavar="H",
                   help="direction of the first line, degrees from north (default: the "
                        "current heading); the lines alternate H and H + 180")
    p.add_argument("--repeats", type=positive_int, default=1, metavar="N",
                   help="lines per speed (1); the table keeps the largest distance")
    p.add_argument("--write", action="store_true",
                   help="rewrite the vehicle file's [braking] section (backup FILE.bak)")
    p.add_argument("--yes", action="store_true", help="do not ask before arming")
    p.add_argument("--json", action="store_true",
                   help="one JSON document on stdout (the plan and progress go to stderr)")
    p.add_argument("--time-scale", type=positive_float, default=1.0, metavar="X",
                   help="simulated seconds per wall second when flying a simulator; scales "
                        "the wall-clock waits and the telemetry clock only (1)")
    p.add_argument("--connect-timeout", type=positive_float, default=60.0, metavar="S",
                   help="wait this long for the vehicle's position and home, s (60)")
    p.set_defaults(handler=run)


# -- options and results ---------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Options:
    speeds_mps: tuple[float, ...]
    altitude_m: float
    heading_deg: float | None
    repeats: int
    time_scale: float = 1.0
    connect_timeout_s: float = 60.0


@dataclass
class Outcome:
    """Everything the run found out, filled in as it goes (reported even after a failure)."""

    plan: dict[str, Any] = field(default_factory=dict)
    runs: list[BrakeRun] = field(default_factory=list)
    directions_deg: list[float] = field(default_factory=list)
    start_geo: tuple[float, float] | None = None
    heading_deg: float | None = None
    state: str = "not started"
    action: str = ""
    error: str = ""
    landed: bool = False


class BrakeTestError(AvoiddError):
    """The vehicle is not ready, strayed, or did not do what it was told."""


class NotConfirmedError(BrakeTestError):
    """The operator did not type yes."""


def pause_reserve_m(speed_mps: float, cfg: VehicleConfig, length_m: float) -> float:
    """Pause at the latest this far before the line's end: three times the current table's
    stop distance (at least 20 m) plus one second of flight, so that the stop measured is
    the pause's and not PX4 braking for the last waypoint; at most half the line."""
    reserve = max(20.0, 3.0 * cfg.braking.stop_distance_at(speed_mps)) + speed_mps * 1.0
    return min(reserve, length_m / 2.0)


def validate_args(args: argparse.Namespace, cfg: VehicleConfig) -> list[str]:
    """Argument problems (exit 2) found before connecting."""
    problems: list[str] = []
    af = cfg.airframe
    speeds = list(args.speeds)
    too_fast = [v for v in speeds if v > af.max_speed_mps]
    if too_fast:
        problems.append(f"--speeds {' '.join(f'{v:g}' for v in too_fast)} above "
                        f"airframe.max_speed_mps ({af.max_speed_mps:g} m/s) of {args.vehicle}")
    if len(set(speeds)) != len(speeds):
        problems.append("--speeds must not repeat a speed (use --repeats)")
    if len(set(speeds)) < 2:
        problems.append("--speeds needs at least 2 different speeds (the [braking] table has "
                        "at least 2 entries)")
    if args.altitude > af.max_altitude_m:
        problems.append(f"--altitude {args.altitude:g} above airframe.max_altitude_m "
                        f"({af.max_altitude_m:g} m)")
    if args.heading_deg is not None and not math.isfinite(args.heading_deg):
        problems.append(f"--heading-deg must be finite, got {args.heading_deg}")
    return problems


# -- the flight ------------------------------------------------------------------------------


Confirm = Callable[[str], Awaitable[bool]]
Say = Callable[[str], None]


class BrakeTest:
    """One brake test on a connected vehicle (see the module docstring)."""

    def __init__(self, v: Vehicle, cfg: VehicleConfig, opts: Options, outcome: Outcome, *,
                 say: Say, confirm: Confirm) -> None:
        self.v = v
        self.cfg = cfg
        self.opts = opts
        self.out = outcome
        self.say = say
        self.confirm = confirm
        self.samples: list[Sample] = []
        self.t0 = time.monotonic()
        self.legs = plan_legs(opts.speeds_mps, opts.repeats)
        self._frame: LocalFrame | None = None
        self._start_ne = (0.0, 0.0)
        self._sampler: asyncio.Task[None] | None = None

    # time: vehicle seconds = wall seconds × time scale

    def now(self) -> float:
        return (time.monotonic() - self.t0) * self.opts.time_scale

    def wall(self, vehicle_s: float, floor: float = 5.0) -> float:
        return max(floor, vehicle_s / self.opts.time_scale)

    async def run(self) -> Outcome:
        try:
            await self._preflight()
            self.out.state = "confirming"
            if not await self.confirm("Type yes to arm and fly this plan: "):
                msg = "not confirmed; nothing was flown"
                raise NotConfirmedError(msg)
            self._sampler = asyncio.create_task(self._sample(), name="brake-test:sampler")
            self.out.state = "takeoff"
            self.say(f"arming and taking off to {self.opts.altitude_m:g} m")
            await self.v.arm()
            await self.v.takeoff(self.opts.altitude_m, timeout=self.wall(90.0, 30.0))
            for leg in self.legs:
                self.out.state = f"line {leg.index + 1}/{len(self.legs)}"
                run = await self._fly_leg(leg)
                self.out.runs.append(run)
                self.say(_run_line(leg, run, self.out.directions_deg[-1]))
            self.out.state = "returning"
            await self._return_and_land()
            self.out.state = "done"
            self.out.landed = True
        except asyncio.CancelledError:
            self.out.error = "stopped by a signal"
            await self._safe_stop()
            raise
        except Exception as err:
            self.out.error = str(err) or type(err).__name__
            if not isinstance(err, NotConfirmedError):
                await self._safe_stop()
            raise
        finally:
            if self._sampler is not None:
                self._sampler.cancel()
                await asyncio.wait({self._sampler})
        return self.out

    async def _preflight(self) -> None:
        s = self.v.state
        if s.in_air or s.armed:
            msg = (f"the vehicle is {'in the air' if s.in_air else 'armed'}: start brake-test "
                   "disarmed on the ground")
            raise BrakeTestError(msg)
        if s.health is not None and not s.health.armable:
            msg = "PX4 reports the vehicle not armable"
            raise BrakeTestError(msg)
        if s.position is None or s.position_ned is None:
            msg = "no position telemetry yet"
            raise BrakeTestError(msg)
        heading = self.opts.heading_deg
        if heading is None:
            if s.heading_deg is None:
                msg = "no heading telemetry; give --heading-deg"
                raise BrakeTestError(msg)
            heading = s.heading_deg
        self.out.heading_deg = heading % 360.0
        origin = await self.v.gps_global_origin()
        self._frame = LocalFrame(origin.lat_deg, origin.lon_deg, origin.abs_alt_m)
        self._start_ne = (s.position_ned.north_m, s.position_ned.east_m)
        self.out.start_geo = (s.position.lat_deg, s.position.lon_deg)
        self.out.plan = self._plan_doc(heading_given=self.opts.heading_deg is not None)
        self.say(plan_text(self.out.plan))

    def _plan_doc(self, *, heading_given: bool) -> dict[str, Any]:
        h = self.out.heading_deg
        assert h is not None
        assert self.out.start_geo is not None
        behind, ahead = plan_extent(self.legs)
        return {
            "start": {"lat_deg": round(self.out.start_geo[0], 7),
                      "lon_deg": round(self.out.start_geo[1], 7)},
            "altitude_m": self.opts.altitude_m,
            "heading_deg": round(h, 1),
            "heading_source": "--heading-deg" if heading_given else "the current heading",
            "line_rule": f"L = max({MIN_LINE_M:g} m, {LINE_S:g} s x v)",
            "lines": [{"line": leg.index + 1, "speed_mps": leg.speed_mps,
                       "heading_deg": round(self._direction_deg(leg), 1),
                       "length_m": round(leg.length_m, 1),
                       "pause_reserve_m": round(pause_reserve_m(leg.speed_mps, self.cfg,
                                                                leg.length_m), 1)}
                      for leg in self.legs],
            "extent_m": {"ahead": round(ahead, 1), "behind": round(behind, 1),
                         "total": round(ahead + behind, 1), "side": MAX_CROSS_TRACK_M},
            "record_s": RECORD_S,
            "return_speed_mps": self._return_speed(),
        }

    def _direction_deg(self, leg: Leg) -> float:
        assert self.out.heading_deg is not None
        return (self.out.heading_deg + (0.0 if leg.sign > 0 else 180.0)) % 360.0

    def _return_speed(self) -> float:
        return min(RETURN_SPEED_MPS, self.cfg.airframe.max_speed_mps)

    def _geo(self, north: float, east: float) -> tuple[float, float]:
        assert self._frame is not None
        lat, lon, _ = self._frame.to_geodetic(north, east)
        return lat, lon

    async def _sample(self) -> None:
        """Every LOCAL_POSITION_NED as (vehicle time, n, e, vn, ve)."""
        last: list[object] = [None]
        scale = self.opts.time_scale

        def fresh(s: VehicleState) -> bool:
            return (s.position_ned is not None and s.velocity_ned is not None
                    and s.position_ned is not last[0])

        while True:
            s = await self.v.wait_for(fresh, timeout=TELEMETRY_TIMEOUT_S,
                                      what="local position telemetry")
            last[0] = s.position_ned
            p, vel = s.position_ned, s.velocity_ned
            assert p is not None
            assert vel is not None
            t = (s.updated_s - self.t0) * scale
            if self.samples and t <= self.samples[-1][0]:
                t = self.samples[-1][0] + 1e-6
            self.samples.append((t, p.north_m, p.east_m, vel.north_mps, vel.east_mps))

    def _check_alive(self, s: VehicleState) -> None:
        if self._sampler is not None and self._sampler.done():
            exc = None if self._sampler.cancelled() else self._sampler.exception()
            msg = f"telemetry stopped: {exc!r}"
            raise BrakeTestError(msg)
        if not s.connected:
            msg = "MAVSDK reports the vehicle disconnected"
            raise BrakeTestError(msg)

    async def _fly_leg(self, leg: Leg) -> BrakeRun:
        s = self.v.state
        assert s.position_ned is not None
        direction = self._direction_deg(leg)
        self.out.directions_deg.append(direction)
        un, ue = math.cos(math.radians(direction)), math.sin(math.radians(direction))
        n0, e0 = s.position_ned.north_m, s.position_ned.east_m
        end = (n0 + leg.length_m * un, e0 + leg.length_m * ue)
        alt = self.opts.altitude_m
        wps = [Waypoint(*self._geo(n0, e0), alt, speed_mps=leg.speed_mps,
                        acceptance_radius_m=ACCEPTANCE_M),
               Waypoint(*self._geo(*end), alt, speed_mps=leg.speed_mps,
                        acceptance_radius_m=ACCEPTANCE_M)]
        reserve = pause_reserve_m(leg.speed_mps, self.cfg, leg.length_m)
        self.say(f"line {leg.index + 1}/{len(self.legs)}: {leg.speed_mps:g} m/s towards "
                 f"{direction:.0f} deg, {leg.length_m:.0f} m")
        await self.v.upload_mission(wps)
        await self.v.start_mission()
        detector = SteadyDetector(leg.speed_mps)
        deadline = self.now() + leg.length_m / leg.speed_mps * 2.0 + 30.0
        seen = len(self.samples)
        steady = False
        while True:
            s = self.v.state
            self._check_alive(s)
            if len(self.samples) > seen:
                seen = len(self.samples)
                t, n, e, _, _ = self.samples[-1]
                along = (n - n0) * un + (e - e0) * ue
                cross = -(n - n0) * ue + (e - e0) * un
                if abs(cross) > MAX_CROSS_TRACK_M:
                    msg = (f"{abs(cross):.1f} m off line {leg.index + 1} (limit "
                           f"{MAX_CROSS_TRACK_M:g} m)")
                    raise BrakeTestError(msg)
                if detector.update(t, mean_speed_of(self.samples[-200:], t)):
                    steady = True
                    break
                if along >= leg.length_m - reserve:
                    log.warning("brake_test.not_steady", line=leg.index + 1,
                                speed_mps=leg.speed_mps, along_m=round(along, 1))
                    break
            if self.now() > deadline:
                msg = (f"line {leg.index + 1}: no steady {leg.speed_mps:g} m/s and no pause "
                       f"point within {deadline:.0f} s (mode {s.flight_mode.value})")
                raise BrakeTestError(msg)
            await asyncio.sleep(MONITOR_PERIOD_S)
        t_cmd = self.now()
        await self.v.pause_mission()
        log.info("brake_test.paused", line=leg.index + 1, t_cmd=round(t_cmd, 3), steady=steady)
        first = len(self.samples)
        await asyncio.sleep(self.wall(RECORD_S, 0.0))
        m = measure_brake(self.samples[self._index_before(t_cmd - 2.0):], t_cmd, (un, ue))
        while m.time_to_stop_s is None and self.now() - t_cmd < RECORD_MAX_S:
            self._check_alive(self.v.state)
            await asyncio.sleep(self.wall(1.0, 0.0))
            m = measure_brake(self.samples[self._index_before(t_cmd - 2.0):], t_cmd, (un, ue))
        if len(self.samples) == first:
            msg = f"line {leg.index + 1}: no telemetry after the pause"
            raise BrakeTestError(msg)
        log.info("brake_test.measured", line=leg.index + 1, **m.as_dict())
        return BrakeRun(leg.speed_mps, m, steady)

    def _index_before(self, t: float) -> int:
        for i in range(len(self.samples) - 1, -1, -1):
            if self.samples[i][0] < t:
                return i
        return 0

    async def _return_and_land(self) -> None:
        s = self.v.state
        assert s.position_ned is not None
        n, e = s.position_ned.north_m, s.position_ned.east_m
        speed = self._return_speed()
        distance = math.hypot(n - self._start_ne[0], e - self._start_ne[1])
        self.say(f"returning {distance:.0f} m to the start at {speed:g} m/s, then landing")
        alt = self.opts.altitude_m
        plan = await self.v.upload_mission([
            Waypoint(*self._geo(n, e), alt, speed_mps=speed, acceptance_radius_m=ACCEPTANCE_M),
            Waypoint(*self._geo(*self._start_ne), alt, acceptance_radius_m=1.0,
                     fly_through=False, hold_s=1.0)])
        await self.v.start_mission()
        total = len(plan.items)
        await self.v.wait_for(
            lambda s: s.flight_mode is FlightMode.MISSION or (
                s.mission is not None and s.mission.total == total and s.mission.finished),
            timeout=self.wall(10.0), what="mission mode for the return")
        await self.v.wait_for(
            lambda s: s.mission is not None and s.mission.total == total and s.mission.finished,
            timeout=self.wall(distance / speed * 2.0 + 60.0), what="back over the start")
        self.out.state = "landing"
        await self.v.land(wait=True, wait_disarmed=True, timeout=self.wall(180.0, 30.0))

    async def _safe_stop(self) -> None:
        """Hold if airborne and connected; records what was done. Never raises."""
        s = self.v.state
        if not s.connected:
            self.out.action = "none: link lost, PX4's failsafes act"
        elif not s.in_air:
            self.out.action = "none: on the ground"
        else:
            try:
                await wait_for(self.v.hold(), HOLD_TIMEOUT_S)
                self.out.action = "Hold: the vehicle hovers where it is; the pilot takes over"
            except (FlightError, asyncio.TimeoutError) as err:
                self.out.action = f"Hold failed ({err}); PX4's failsafes are the backstop"
        log.warning("brake_test.stopped", state=self.out.state, error=self.out.error,
                    action=self.out.action)


# -- text ------------------------------------------------------------------------------------


def plan_text(plan: dict[str, Any]) -> str:
    ext = plan["extent_m"]
    h = plan["heading_deg"]
    lines = [
        f"{PROG} plan",
        f"  start: here, {plan['start']['lat_deg']:.7f},{plan['start']['lon_deg']:.7f}; "
        f"take off to {plan['altitude_m']:g} m above home",
        f"  heading {h:.1f} deg ({plan['heading_source']}); the lines alternate {h:.0f} and "
        f"{(h + 180) % 360:.0f} deg, each starting where the last one stopped",
        f"  line length per speed: {plan['line_rule']}",
    ]
    for ln in plan["lines"]:
        lines.append(f"    {ln['line']:2d}  {ln['speed_mps']:5.2f} m/s  towards "
                     f"{ln['heading_deg']:5.1f} deg  L = {ln['length_m']:5.1f} m  (pause at "
                     f"the latest {ln['pause_reserve_m']:.0f} m before its end)")
    lines += [
        "  on each line: accelerate to v; pause_mission (PX4 Hold) once the speed is steady "
        f"(±5 % for 3 s); record {plan['record_s']:g} s",
        f"  extent (worst case, every line flown to its end): {ext['ahead']:.0f} m towards "
        f"{h:.0f} deg and {ext['behind']:.0f} m towards {(h + 180) % 360:.0f} deg of the "
        f"start, total {ext['total']:.0f} m, at most {ext['side']:g} m to either side "
        "(held beyond)",
        f"  at the end: back over the start at {plan['return_speed_mps']:g} m/s, land",
        "  on an error, Ctrl-C or SIGTERM: Hold where it is; the pilot takes over",
    ]
    return "\n".join(lines)


def _run_line(leg: Leg, run: BrakeRun, direction: float) -> str:
    m = run.measurement

    def f(x: float | None, unit: str, nd: int = 2) -> str:
        return "-" if x is None else f"{x:.{nd}f} {unit}"

    return (f"  line {leg.index + 1}: {run.commanded_mps:g} m/s towards {direction:.0f} deg: "
            f"speed at the pause {m.speed_mps:.2f} m/s (estimated velocity "
            f"{m.speed_estimated_mps:.2f}), farthest {m.distance_m:.2f} m, to 0.3 m/s "
            f"{f(m.distance_to_0p3_m, 'm')} in {f(m.time_to_0p3_s, 's', 1)}, stopped after "
            f"{f(m.time_to_stop_s, 's', 1)}" + ("" if run.steady else
                                                 " (speed not steady: paused at the reserve)"))


def runs_doc(out: Outcome) -> list[dict[str, Any]]:
    return [{"commanded_mps": r.commanded_mps, "heading_deg": round(d, 1), "steady": r.steady,
             **r.measurement.as_dict()} for r, d in zip(out.runs, out.directions_deg, strict=False)]


def table_text(rows: Sequence[TableRow]) -> str:
    lines = ["  commanded m/s   speed m/s   stop distance m   runs"]
    lines += [f"  {r.commanded_mps:13g}   {r.speed_mps:9.2f}   {r.distance_m:15.1f}   {r.runs:4d}"
              for r in rows]
    return "\n".join(lines)


# -- the file --------------------------------------------------------------------------------


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_temp(directory: Path, name: str, data: bytes) -> Path:
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(tmp)


def write_braking(path: Path, rows: Sequence[TableRow], source: str) -> Path:
    """Rewrite ``path``'s [braking] section (checked, atomic, backup); returns the backup.

    ValueError/ConfigError (file untouched) when the result would not load or would change
    anything else.
    """
    raw = path.read_bytes()
    bom = b"\xef\xbb\xbf" if raw.startswith(b"\xef\xbb\xbf") else b""
    text = raw[len(bom):].decode("utf-8")
    new = replace_braking_section(text, braking_section(rows, source))
    check_rewrite(text, new, rows)
    tmp = _write_temp(path.parent, path.name, bom + new.encode("utf-8"))
    try:
        load_vehicle(tmp)
        backup = path.with_name(path.name + ".bak")
        tmp_bak = _write_temp(path.parent, backup.name, raw)
        os.replace(tmp_bak, backup)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return backup


# -- the command -----------------------------------------------------------------------------


async def _ask(prompt: str, stream: TextIO) -> bool:
    """``input`` on a daemon thread, so a Ctrl-C meanwhile does not wait for Enter."""
    loop = asyncio.get_running_loop()
    answer: asyncio.Future[str] = loop.create_future()

    def settle(line: str | None, err: BaseException | None) -> None:
        if answer.done():
            return
        if err is not None:
            answer.set_exception(err)
        else:
            answer.set_result(line or "")

    def read() -> None:
        try:
            print(prompt, end="", file=stream, flush=True)
            line = sys.stdin.readline()
        except (OSError, ValueError) as err:
            loop.call_soon_threadsafe(settle, None, err)
            return
        loop.call_soon_threadsafe(settle, line, None)

    threading.Thread(target=read, name="brake-test:confirm", daemon=True).start()
    return (await answer).strip().lower() == "yes"


async def fly(cfg: VehicleConfig, url: str, opts: Options, outcome: Outcome, *, say: Say,
              confirm: Confirm) -> Outcome:
    """Connect and run the brake test; the vehicle is closed whatever happens."""
    async with Vehicle.connect(url, timeout=opts.connect_timeout_s) as v:
        return await BrakeTest(v, cfg, opts, outcome, say=say, confirm=confirm).run()


def run(args: argparse.Namespace) -> int:
    from avoidd.cli.run import run_cancellable

    info = sys.stderr if args.json else sys.stdout

    def say(text: str) -> None:
        print(text, file=info, flush=True)

    try:
        cfg = load_vehicle(args.vehicle)
    except ConfigError as err:
        print(err, file=sys.stderr)
        return 2
    problems = validate_args(args, cfg)
    if not args.yes and not sys.stdin.isatty():
        problems.append("stdin is not a terminal: give --yes to fly without asking")
    if problems:
        for p in problems:
            print(f"{PROG}: {p}", file=sys.stderr)
        return 2
    opts = Options(tuple(sorted(args.speeds)), args.altitude, args.heading_deg, args.repeats,
                   args.time_scale, args.connect_timeout)

    async def confirm(prompt: str) -> bool:
        if args.yes:
            say("--yes given: flying without asking")
            return True
        return await _ask(prompt, info)

    outcome = Outcome()
    code = 0
    try:
        run_cancellable(fly(cfg, args.connect, opts, outcome, say=say, confirm=confirm))
    except asyncio.CancelledError:
        code = 1
    except (AvoiddError, ValueError) as err:
        outcome.error = outcome.error or str(err)
        code = 1
    doc: dict[str, Any] = {"plan": outcome.plan, "runs": runs_doc(outcome),
                           "state": outcome.state, "landed": outcome.landed,
                           "error": outcome.error or None, "action": outcome.action or None,
                           "table": None, "problems": [], "section": None, "written": None,
                           "backup": None}
    if code == 0:
        code = _finish(args, cfg, opts, outcome, doc, say)
    else:
        say(f"{PROG}: {outcome.error} (during {outcome.state}); vehicle: "
            f"{outcome.action or 'nothing sent'}; nothing written")
        if outcome.runs:
            pairs = zip(outcome.runs, outcome.directions_deg, strict=False)
            say("runs measured before it stopped:\n" + "\n".join(
                _run_line(Leg(i, r.commanded_mps, 1, 0.0), r, d)
                for i, (r, d) in enumerate(pairs)))
    if args.json:
        print(json.dumps(doc, indent=2, allow_nan=False))
    return code


def _finish(args: argparse.Namespace, cfg: VehicleConfig, opts: Options, outcome: Outcome,
            doc: dict[str, Any], say: Say) -> int:
    try:
        rows = braking_table(outcome.runs)
    except BrakeTableError as err:
        doc["table"] = [vars_row(r) for r in err.rows]
        doc["problems"] = err.problems
        say(f"{PROG}: measured table refused, nothing written:")
        say(table_text(err.rows))
        for p in err.problems:
            say(f"  {p}")
        return 1
    doc["table"] = [vars_row(r) for r in rows]
    assert outcome.start_geo is not None
    assert outcome.heading_deg is not None
    date = dt.datetime.now(dt.timezone.utc).replace(microsecond=0).isoformat().replace(
        "+00:00", "Z")
    source = source_text(date_iso=date, lat_deg=outcome.start_geo[0],
                         lon_deg=outcome.start_geo[1], commanded_mps=opts.speeds_mps,
                         repeats=opts.repeats, altitude_m=opts.altitude_m,
                         heading_deg=outcome.heading_deg)
    section = braking_section(rows, source)
    doc["section"] = section
    say("measured [braking] table:\n" + table_text(rows))
    if not args.write:
        say(f"would write into {args.vehicle} (run with --write):\n{section}")
        return 0
    try:
        backup = write_braking(args.vehicle, rows, source)
    except (ConfigError, ValueError, OSError) as err:
        say(f"{PROG}: not written, {args.vehicle} unchanged: {err}")
        if isinstance(err, ConfigError) and max(opts.speeds_mps) < cfg.airframe.max_speed_mps:
            say(f"  note: above {max(opts.speeds_mps):g} m/s the table is extrapolated up to "
                f"airframe.max_speed_mps ({cfg.airframe.max_speed_mps:g} m/s); measure up to "
                "that speed, or lower airframe.max_speed_mps to what was measured")
        doc["error"] = str(err)
        return 1
    doc["written"], doc["backup"] = str(args.vehicle), str(backup)
    say(f"wrote [braking] into {args.vehicle} (previous file: {backup}):\n{section}")
    log.info("brake_test.written", path=str(args.vehicle), backup=str(backup))
    return 0


def vars_row(r: TableRow) -> dict[str, Any]:
    return {"commanded_mps": r.commanded_mps, "speed_mps": r.speed_mps,
            "distance_m": r.distance_m, "runs": r.runs}
