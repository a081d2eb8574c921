"""Avoidance flights on a strip at 1–6 m/s: where the vehicle stops, triggers and passes.

``avoidd bench flight`` flies one scenario per speed — a strip of two east–west rows laid at
the vehicle's home (take-off point), a pole and a tree 9 m apart on the first row (Scenario C
of §2.6) — against the simulated vehicle (:mod:`sitl.vehicle`, fitted to PX4 v1.16 SIH
traces), once avoiding from motion and once braking first (the paper's way), and prints per
speed:

* the stopping distance after a stop command: the vehicle file's measured table (the model
  the warning distance uses) and the simulator's own (:func:`sitl.vehicle.manoeuvres.
  stopping_distance`, the same manoeuvre as the PX4 traces);
* the braking point and the planning horizon at that speed, and the range at which the run
  acted;
* whether the detour started from motion or from a stop, the minimum distance to each
  obstacle's surface (the simulator's truth), the largest offset of the flown track from the
  planned path, the detour's length and duration (simulated seconds).

:func:`fly_strip` is the one scenario runner; the flight tests call it too, against the
simulator and against a real PX4 SITL (``AVOIDD_PX4_URL``). Against PX4 there is no truth:
the distances are avoidd's own, from PX4's telemetry.

Where the simulator flatters: it has no wind unless asked, its estimator error is modelled
(not PX4's EKF), and it runs faster than real time, so avoidd's wall-clock latency is scaled
up by the speed factor (that makes the simulated runs *harder* on latency, not easier).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from avoidd.config import FieldConfig, GeoPoint, VehicleConfig
from avoidd.flight import Vehicle
from avoidd.flight.spray_run import RunState, SprayRun, plan_spray_route
from avoidd.planning.coverage import Route
from avoidd.planning.geo import LocalFrame

#: The strip: two rows 4 m apart, flown west first, ``length_m`` long (east edge 2 m east of
#: the take-off point).
STRIP_WIDTH_M = 12.0
#: Scenario C (§2.6): a pole (0.3 m) and a tree (1.5 m canopy) 9 m apart on row 0.
SCENARIO_C = ((30.0, 0.0, 0.3), (39.0, 0.0, 1.5))


@dataclass(frozen=True, slots=True)
class Placed:
    """An obstacle in the route frame (north, east, width) and where it is along row 0."""

    north: float
    east: float
    width_m: float
    along_m: float


@dataclass
class StripResult:
    """What one flight did (route-frame metres; simulated seconds where it says so)."""

    speed_mps: float
    from_motion: bool
    state: str
    reason: str
    obstacles: list[Placed]
    min_distance_m: list[float]  # avoidd's own, from telemetry
    truth_min_distance_m: list[float] | None = None  # the simulator's, when there is one
    detours: list[dict[str, Any]] = field(default_factory=list)
    trigger: dict[str, Any] | None = None
    stopped_clearance_m: float | None = None
    max_row_offset_m: float = math.nan
    wall_s: float = 0.0

    @property
    def start(self) -> str:
        return str(self.detours[0]["start"]) if self.detours else "-"

    def as_dict(self) -> dict[str, Any]:
        return {
            "speed_mps": self.speed_mps, "from_motion": self.from_motion, "state": self.state,
            "reason": self.reason, "start": self.start,
            "obstacles": [[o.north, o.east, o.width_m] for o in self.obstacles],
            "min_distance_m": [_round(d) for d in self.min_distance_m],
            "truth_min_distance_m": None if self.truth_min_distance_m is None else [
                _round(d) for d in self.truth_min_distance_m],
            "detours": self.detours, "trigger": self.trigger,
            "stopped_clearance_m": _round(self.stopped_clearance_m),
            "max_row_offset_m": _round(self.max_row_offset_m), "wall_s": round(self.wall_s, 2),
        }


def strip_field(home_lat: float, home_lon: float, *, speed_mps: float,
                length_m: float = 60.0, name: str = "avoidance strip",
                altitude_m: float = 2.0) -> FieldConfig:
    """A ``STRIP_WIDTH_M`` × ``length_m`` east–west field whose east end is at the home,
    sprayed at ``altitude_m``."""
    frame = LocalFrame(home_lat, home_lon)
    half = STRIP_WIDTH_M / 2
    corners = [(-half, -length_m + 2.0), (-half, 2.0), (half, 2.0), (half, -length_m + 2.0)]
    return FieldConfig(
        kind="field", name=name,
        boundary=tuple(frame.to_geodetic(n, e)[:2] for n, e in corners),
        exclusion_zones=(), spray_altitude_m=altitude_m, speed_mps=speed_mps, swath_width_m=4.0,
        row_heading_deg=270.0, headland_margin_m=2.0,
        takeoff=GeoPoint(lat=home_lat, lon=home_lon))


def strip_for(speed_mps: float) -> tuple[float, tuple[tuple[float, float, float], ...]]:
    """Strip length and Scenario C placed for ``speed_mps``: PX4 (and the simulator) needs
    about 15–20 s to reach its cruise speed, so the pole stands ``20 + 10·v`` m along the row
    (30 m at 1 m/s, as :data:`SCENARIO_C`), the tree 9 m further, and the row runs on
    ``20 + 4·v`` m past it to leave room for the detour's rejoin and runout."""
    pole = 20.0 + 10.0 * speed_mps
    length = max(60.0, pole + 9.0 + 20.0 + 4.0 * speed_mps)
    return length, ((pole, 0.0, 0.3), (pole + 9.0, 0.0, 1.5))


def place(route: Route, obstacles: Sequence[tuple[float, float, float]]) -> list[Placed]:
    """``(along row 0, left of it, width)`` → route-frame obstacles."""
    row = route.rows[0]
    dn, de = row.direction
    out = []
    for along, left, width in obstacles:
        n = row.start_ned[0] + along * dn - left * de
        e = row.start_ned[1] + along * de + left * dn
        out.append(Placed(n, e, width, along))
    return out


async def fly_strip(url: str, vehicle: VehicleConfig, *, speed_mps: float,
                    obstacles: Sequence[tuple[float, float, float]] = SCENARIO_C,
                    time_scale: float = 1.0, from_motion: bool = True,
                    late_clearance_m: float | None = None, length_m: float = 60.0,
                    connect_timeout_s: float = 60.0) -> StripResult:
    """Fly the strip at ``url`` with ``obstacles`` on row 0; returns what happened.

    The obstacles are reported to the run before take-off, or — with ``late_clearance_m`` —
    only when the vehicle, braking from its current speed (the vehicle file's table), would
    stop that far from the first one's surface (an obstacle seen late). The vehicle must be on
    the ground at its home.
    """
    t0 = time.monotonic()
    async with Vehicle.connect(url, timeout=connect_timeout_s) as v:
        await v.wait_for(lambda s: s.home is not None, timeout=30.0, what="home position")
        home = v.state.home
        assert home is not None
        fld = strip_field(home.lat_deg, home.lon_deg, speed_mps=speed_mps, length_m=length_m)
        route = plan_spray_route(fld, vehicle)
        placed = place(route, obstacles)
        run = SprayRun(v, route, vehicle, field_cfg=fld, time_scale=time_scale,
                       avoid_from_motion=from_motion)
        reporter: asyncio.Task[None] | None = None
        if late_clearance_m is None:
            for o in placed:
                await run.report_obstacle(o.north, o.east, o.width_m)
        else:
            reporter = asyncio.create_task(
                _report_late(v, run, route, placed, vehicle, late_clearance_m),
                name="bench:late-report")
        try:
            result = await run.run()
        finally:
            if reporter is not None:
                reporter.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await reporter
    first = result.detours[0] if result.detours else None
    return StripResult(
        speed_mps=speed_mps, from_motion=from_motion, state=result.state.value,
        reason=result.reason, obstacles=placed,
        min_distance_m=[t.min_distance_m for t in run.metrics.obstacles],
        detours=[d.as_dict() for d in result.detours],
        trigger=None if first is None else first.trigger,
        stopped_clearance_m=None if first is None else first.stopped_clearance_m,
        max_row_offset_m=run.metrics.max_row_offset_m, wall_s=time.monotonic() - t0)


async def _report_late(v: Vehicle, run: SprayRun, route: Route, placed: list[Placed],
                       vehicle: VehicleConfig, clearance_m: float) -> None:
    row = route.rows[0]
    dn, de = row.direction
    first = placed[0]
    frame = route.frame
    while True:
        s = v.state
        if s.position is not None and run.state is RunState.MISSION:
            n, e, _ = frame.to_ned(s.position.lat_deg, s.position.lon_deg)
            along = (n - row.start_ned[0]) * dn + (e - row.start_ned[1]) * de
            speed = 0.0 if s.velocity_ned is None else s.velocity_ned.ground_speed_mps
            at_m = clearance_m + vehicle.braking.stop_distance_at(speed)
            if speed > 0.5 and 0.0 < first.along_m - first.width_m / 2 - along <= at_m:
                for o in placed:
                    await run.report_obstacle(o.north, o.east, o.width_m)
                return
        await asyncio.sleep(0.01)


def _round(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, 3)


# -- the benchmark ---------------------------------------------------------------------------

def run(vehicle: VehicleConfig, *, speeds: Sequence[float] = (1, 2, 3, 4, 5, 6),
        speed_factor: float = 5.0, seed: int = 1) -> dict[str, Any]:
    """Fly every speed both ways against the simulator; the JSON document."""
    from sitl.vehicle.harness import SimVehicle  # the benchmark's world, not the product's
    from sitl.vehicle.manoeuvres import stopping_distance

    rows: list[dict[str, Any]] = []
    home = (32.199194, 119.502194, 20.0)
    for v in speeds:
        length, obstacles = strip_for(float(v))
        fld = strip_field(home[0], home[1], speed_mps=float(v), length_m=length)
        route = plan_spray_route(fld, vehicle)
        placed = place(route, obstacles)
        sim_args = [f"--obstacle={o.north},{o.east},{o.width_m / 2}" for o in placed]
        _, sim_stop = stopping_distance(float(v), seed=seed)
        for motion in (True, False):
            with SimVehicle(speed_factor=speed_factor, seed=seed, home=home,
                            extra_args=sim_args) as sim:
                res = asyncio.run(fly_strip(sim.url, vehicle, speed_mps=float(v),
                                            obstacles=obstacles, length_m=length,
                                            time_scale=speed_factor, from_motion=motion))
                truth = sim.state()
            res.truth_min_distance_m = [o["min_distance_m"] for o in truth["obstacles"]]
            rows.append({**res.as_dict(), "stop_model_m": round(
                vehicle.braking.stop_distance_at(float(v)), 3),
                "stop_sim_m": round(sim_stop, 3)})
    targets = _targets(rows, vehicle)
    return {"benchmark": "flight", "speed_factor": speed_factor, "seed": seed,
            "scenario": "C: a 0.3 m pole and a 1.5 m tree 9 m apart on row 0, placed where "
                        "the vehicle has reached its speed (strip_for)",
            "safety_radius_m": vehicle.airframe.wheelbase_m / 2
            + vehicle.avoidance.safety_margin_m,
            "runs": rows, "targets": targets}


def _targets(rows: list[dict[str, Any]], vehicle: VehicleConfig) -> list[dict[str, Any]]:
    safety = vehicle.airframe.wheelbase_m / 2 + vehicle.avoidance.safety_margin_m
    out = []
    for motion in (True, False):
        mine = [r for r in rows if r["from_motion"] is motion]
        worst = min((min(r["truth_min_distance_m"]) for r in mine), default=math.nan)
        done = all(r["state"] == RunState.DONE.value for r in mine)
        how = "from motion" if motion else "brake first"
        out.append({"name": f"{how}: every run completed", "value": float(done), "unit": "",
                    "limit": 1.0, "ok": done})
        out.append({"name": f"{how}: min distance to an obstacle, worst run (truth)",
                    "value": round(worst, 3), "unit": "m", "limit": safety,
                    "ok": worst >= safety})
    return out


def format_report(doc: dict[str, Any]) -> str:
    lines = [f"Avoidance flights, {doc['scenario']}; simulator at {doc['speed_factor']}×, "
             f"seed {doc['seed']}; safety radius {doc['safety_radius_m']:.2f} m",
             "  v m/s  stop model/sim m  brake pt / horizon m  acted at m  mode    start   "
             "min dist m (truth)  offset m  detour m  time s (vehicle)  outcome",
             "  (v: commanded; the braking point and horizon are for the speed flown then)"]
    for r in doc["runs"]:
        trig = r["trigger"] or {}
        d = r["detours"][0] if r["detours"] else {}
        dist = "/".join(f"{x:.2f}" for x in r["truth_min_distance_m"] or [])
        lines.append(
            f"  {r['speed_mps']:5.1f}  {r['stop_model_m']:6.2f} / {r['stop_sim_m']:5.2f}"
            f"     {trig.get('warning_m', math.nan):6.2f} / {trig.get('horizon_m', math.nan):5.2f}"
            f"   {trig.get('surface_ahead_m', math.nan):8.2f}  "
            f"{'motion' if r['from_motion'] else 'brake':6s}  {r['start']:6s}  {dist:>17s}  "
            f"{_f(d.get('max_offset_m'))}  {_f(d.get('flown_length_m'))}  "
            f"{_f(_scaled(d.get('duration_s'), doc['speed_factor']))}  {r['state']}")
    lines.append("Targets")
    for t in doc["targets"]:
        lines.append(f"  {'PASS' if t['ok'] else 'MISS'}  {t['name']}: {t['value']} {t['unit']} "
                     f"(limit {t['limit']})")
    by_mode = {m: [r for r in doc["runs"] if r["from_motion"] is m] for m in (True, False)}
    for m, rs in by_mode.items():
        ds = [min(r["truth_min_distance_m"]) for r in rs if r["truth_min_distance_m"]]
        if ds:
            lines.append(f"  {'from motion' if m else 'brake first'}: mean min distance "
                         f"{statistics.fmean(ds):.2f} m")
    return "\n".join(lines)


def _scaled(wall_s: object, factor: float) -> float | None:
    """Wall seconds of a run at ``factor`` × real time → vehicle seconds."""
    return wall_s * factor if isinstance(wall_s, (int, float)) else None


def _f(x: object) -> str:
    return f"{x:8.2f}" if isinstance(x, (int, float)) else f"{'-':>8s}"
