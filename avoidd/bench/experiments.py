"""The paper's flight experiments (§2.6, §3.4, Table 6), flown closed-loop: ``avoidd bench flight``.

Scenarios A (a wire pole), B (a tree) and C (a pole and a tree 9 m apart) × FPC 1–3 (1 m/s at
1 m, 2 m/s at 2 m, 3 m/s at 3 m) × ``repeats`` seeds, then Scenario C at 4, 5 and 6 m/s (at
3 m): every run is :func:`sitl.closed_loop.fly` — the simulated world's radar and camera,
``avoidd run`` as its own process finding the obstacles with its own sensors — on a two-row
strip whose first row carries the obstacles where the vehicle has reached its speed
(:func:`~avoidd.bench.flight.strip_for`). Per run: the minimum distance from the vehicle to
each obstacle's surface (the simulator's truth), the largest offset of the flown track from
the planned detour, each obstacle's range at confirmation and avoidd's position and width
error, the latency of each detour: wall time from the sensing that made the run act (the
detection that put the obstacle inside the planning horizon, or, when the vehicle's motion
brought a known obstacle inside, the position that did: :meth:`avoidd.service.Perception.
on_avoid_start`) to the first avoidance setpoint handed to MAVSDK (the issue's measure; the
target), and, printed beside, to offboard running on it (PX4's acknowledgement of the mode
change included) and from the newest detection whatever set the manoeuvre off.
Printed beside Table 6 with the targets (PASS/MISS).

Where the simulator makes a number easier than real flight would: no wind, no GNSS
multipath (the estimator error is modelled, not PX4's EKF), obstacles are ideal cylinders the
radar sees without occlusion, and the rendered camera has no blur or glare; the latency is
measured on the companion computer's clock (wall time) while the vehicle flies 3× faster than
real time, which makes the *distance* flown during it 3× larger (harder, not easier).

Sizes (the paper gives none): pole 0.3 m × 8 m; Scenario B's tree a 2.5 m crown from 2 to
5 m on a 0.3 m trunk; Scenario C's tree a 1.5 m crown (as ``sitl/world/scenes``).
"""

from __future__ import annotations

import math
import statistics
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from avoidd.bench.flight import place, strip_field, strip_for
from avoidd.config import VehicleConfig
from avoidd.flight.spray_run import plan_spray_route

HOME = (32.1991944, 119.5026717)  # the Jiangsu field's take-off point (§2.6)
#: FPC k → (speed m/s, altitude m), §2.6.
FPC: dict[int, tuple[float, float]] = {1: (1.0, 1.0), 2: (2.0, 2.0), 3: (3.0, 3.0)}
#: Table 6: minimum distance (m) per scenario and FPC 1, 2, 3.
PAPER_TABLE6: dict[str, tuple[float, float, float]] = {
    "A": (2.8, 2.5, 1.9), "B": (2.9, 2.2, 1.6), "C": (3.1, 2.3, 1.8)}
#: §3.4: the largest trajectory offset was 0.1 m at 1 m/s and 1.4 m at 3 m/s.
PAPER_OFFSET_M = {1.0: 0.1, 3.0: 1.4}
MIN_DISTANCE_TARGET_M = 2.5
OFFSET_TARGET_M = 0.3
LATENCY_P99_TARGET_S = 0.050


@dataclass(frozen=True, slots=True)
class Spec:
    """One run: scenario, speed, altitude, seed; ``fpc`` None for the faster runs."""

    scenario: str
    speed_mps: float
    altitude_m: float
    seed: int
    fpc: int | None


def plan(*, scenarios: Sequence[str] = ("A", "B", "C"), fpcs: Sequence[int] = (1, 2, 3),
         repeats: int = 3, fast: Sequence[float] = (4.0, 5.0, 6.0), fast_repeats: int = 1
         ) -> list[Spec]:
    """The runs of the benchmark, in order."""
    runs = [Spec(s, *FPC[k], seed=1 + r, fpc=k) for s in scenarios for k in fpcs
            for r in range(repeats)]
    runs += [Spec("C", v, 3.0, seed=1 + r, fpc=None) for v in fast for r in range(fast_repeats)]
    return runs


def scene_obstacles(scenario: str, speed_mps: float) -> list[tuple[str, float, float]]:
    """``(kind, along row 0, size)`` of a scenario: the pole at ``strip_for``'s place."""
    _, placed = strip_for(speed_mps)
    pole_along = placed[0][0]
    if scenario == "A":
        return [("pole", pole_along, 0.3)]
    if scenario == "B":
        return [("tree", pole_along, 2.5)]
    if scenario == "C":
        return [("pole", pole_along, 0.3), ("tree", pole_along + 9.0, 1.5)]
    msg = f"unknown scenario {scenario!r}: A, B or C (§2.6)"
    raise ValueError(msg)


def fly_one(spec: Spec, vehicle_file: Path, vehicle: VehicleConfig, workdir: Path,
            *, speed_factor: float) -> dict[str, Any]:
    """Fly one run closed-loop; its row of the document."""
    from sitl.closed_loop import ClosedLoop, fly, scene_toml
    from sitl.report import assess
    from sitl.world.scene import Pole, Tree

    length, _ = strip_for(spec.speed_mps)
    field = strip_field(*HOME, speed_mps=spec.speed_mps, length_m=length,
                        altitude_m=spec.altitude_m, name=f"scenario {spec.scenario}")
    route = plan_spray_route(field, vehicle)
    wanted = scene_obstacles(spec.scenario, spec.speed_mps)
    placed = place(route, [(along, 0.0, size) for _kind, along, size in wanted])
    obstacles: list[Pole | Tree] = [
        Pole(kind, p.north, p.east, diameter_m=size) if kind == "pole"
        else Tree(kind, p.north, p.east, canopy_diameter_m=size,
                  canopy_top_m=max(5.0, spec.altitude_m + 2.0))
        for (kind, _along, size), p in zip(wanted, placed, strict=True)]
    workdir.mkdir(parents=True, exist_ok=True)
    scene = workdir / "scene.toml"
    scene.write_text(scene_toml(spec.scenario, obstacles), encoding="utf-8")
    outcome = fly(ClosedLoop(field=field, scene=scene, workdir=workdir,
                             vehicle_file=vehicle_file, speed_factor=speed_factor,
                             seed=spec.seed))
    a = assess(outcome, speed_factor)
    m = outcome.metrics
    return {
        "scenario": spec.scenario, "fpc": spec.fpc, "speed_mps": spec.speed_mps,
        "altitude_m": spec.altitude_m, "seed": spec.seed, "returncode": outcome.returncode,
        "outcome": m.get("outcome"), "reason": m.get("reason"),
        "min_distance_m": a.min_distance_m,
        "max_offset_m": a.max_detour_offset_m,
        "latencies_s": a.latencies_s,
        "offboard_latencies_s": a.offboard_latencies_s,
        "detection_latencies_s": a.detection_latencies_s,
        "obstacles": [{
            "name": r.name, "width_m": r.width_m, "min_distance_m": r.min_distance_m,
            "detected": r.track is not None,
            "confirmed_range_m": None if r.track is None else r.track["confirmed_range_m"],
            "position_error_m": r.position_error_m, "width_error_m": r.width_error_m,
            "width_source": None if r.track is None else r.track.get("width_source"),
            **{k: None if r.track is None else r.track.get(k)
               for k in ("fused_hits", "measured_hits", "wide_hits", "wide")}}
            for r in a.obstacles],
        "false_tracks": len(a.false_tracks),
        "detours": [{"row": d["row"], "start": d["start"], "outcome": d["outcome"],
                     "max_offset_m": d["max_offset_m"],
                     "planned_min_clearance_m": d["planned_min_clearance_m"]}
                    for d in m.get("detours", [])],
        "blind_holds": len(m.get("blind_holds", [])),
        "wall_s": round(outcome.wall_s, 1), "sim_s": round(outcome.t_sim_s, 1),
        "workdir": str(workdir),
    }


def run(vehicle: VehicleConfig, vehicle_file: Path, *, runs: Sequence[Spec],
        speed_factor: float = 3.0, out: Path | None = None) -> dict[str, Any]:
    """Fly ``runs``; the JSON document (each run's files under ``out``/flight-runs)."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="avoidd-bench-flight-") as tmp:
        base = (out / "flight-runs") if out is not None else Path(tmp)
        for spec in runs:
            name = (f"{spec.scenario}-fpc{spec.fpc}" if spec.fpc is not None
                    else f"{spec.scenario}-{spec.speed_mps:g}mps") + f"-seed{spec.seed}"
            rows.append(fly_one(spec, vehicle_file, vehicle, base / name,
                                speed_factor=speed_factor))
    return {"benchmark": "flight", "mode": "closed loop (world sensors, avoidd run)",
            "speed_factor": speed_factor,
            "safety_radius_m": vehicle.airframe.wheelbase_m / 2
            + vehicle.avoidance.safety_margin_m,
            "runs": rows, "table6": table6(rows), "targets": targets(rows)}


def _p99(values: Sequence[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(0.99 * len(ordered)) - 1)]


def table6(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per scenario and speed: the worst and mean minimum distance over the repeats, the
    largest offset, beside the paper's."""
    out = []
    keys = sorted({(r["scenario"], r["speed_mps"]) for r in rows})
    for scenario, v in keys:
        mine = [r for r in rows if r["scenario"] == scenario and r["speed_mps"] == v]
        dists = [r["min_distance_m"] for r in mine if r["min_distance_m"] is not None]
        offsets = [r["max_offset_m"] for r in mine if r["max_offset_m"] is not None]
        fpc = mine[0]["fpc"]
        paper = PAPER_TABLE6.get(scenario)
        out.append({"scenario": scenario, "speed_mps": v, "fpc": fpc, "runs": len(mine),
                    "min_distance_m": min(dists) if dists else None,
                    "mean_min_distance_m": statistics.fmean(dists) if dists else None,
                    "paper_min_distance_m": paper[fpc - 1] if paper and fpc else None,
                    "max_offset_m": max(offsets) if offsets else None,
                    "paper_offset_m": PAPER_OFFSET_M.get(v),
                    "completed": sum(r["outcome"] == "done" for r in mine)})
    return out


def targets(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The issue's targets, each with its value and PASS/MISS."""
    dists = [r["min_distance_m"] for r in rows]
    worst = min((d for d in dists if d is not None), default=math.nan)
    all_seen = all(o["detected"] for r in rows for o in r["obstacles"])
    done = all(r["outcome"] == "done" for r in rows)
    at3 = [r["max_offset_m"] for r in rows if r["speed_mps"] == 3.0 and r["max_offset_m"]]
    lat = [x for r in rows for x in r["latencies_s"]]
    p99 = _p99(lat) if lat else math.nan
    return [
        {"name": "every run completed and landed", "value": float(done), "unit": "",
         "limit": 1.0, "ok": done},
        {"name": "every obstacle detected by the sensors", "value": float(all_seen),
         "unit": "", "limit": 1.0, "ok": all_seen},
        {"name": "minimum distance to an obstacle, worst run (truth)", "value": worst,
         "unit": "m", "limit": MIN_DISTANCE_TARGET_M,
         "ok": all(d is not None for d in dists) and worst >= MIN_DISTANCE_TARGET_M},
        {"name": "largest trajectory offset at 3 m/s", "value": max(at3, default=math.nan),
         "unit": "m", "limit": OFFSET_TARGET_M,
         "ok": bool(at3) and max(at3) <= OFFSET_TARGET_M},
        {"name": "sense-to-first-avoidance-setpoint latency p99 (wall)", "value": p99,
         "unit": "s", "limit": LATENCY_P99_TARGET_S,
         "ok": bool(lat) and p99 <= LATENCY_P99_TARGET_S},
    ]


def offboard_latency(rows: Sequence[dict[str, Any]], key: str = "offboard_latencies_s"
                     ) -> dict[str, float]:
    """Sense to offboard *running* (PX4 acknowledged the mode change), or another of the
    runs' latency lists (``key``), for the report beside the target: median, p99, count."""
    lat = [x for r in rows for x in r.get(key, [])]
    if not lat:
        return {}
    return {"median_s": statistics.median(lat), "p99_s": _p99(lat), "n": float(len(lat))}


def _f(x: object, digits: int = 2) -> str:
    return f"{x:.{digits}f}" if isinstance(x, (int, float)) and math.isfinite(x) else "-"


def format_report(doc: dict[str, Any]) -> str:
    lines = [f"Flight experiments (§2.6, Table 6), {doc['mode']}; simulator at "
             f"{doc['speed_factor']:g}x; safety radius {doc['safety_radius_m']:.2f} m; "
             "distances to the obstacle surface (the simulator's truth)",
             "  scenario  v m/s  FPC  runs  min dist m (worst / mean)  paper m  "
             "max offset m  paper m  completed"]
    for t in doc["table6"]:
        lines.append(
            f"  {t['scenario']:8s}  {t['speed_mps']:5.1f}  {t['fpc'] or '-':>3}  {t['runs']:4d}"
            f"  {_f(t['min_distance_m']):>10s} / {_f(t['mean_min_distance_m']):<12s}"
            f"  {_f(t['paper_min_distance_m']):>7s}  {_f(t['max_offset_m']):>12s}"
            f"  {_f(t['paper_offset_m']):>7s}  {t['completed']}/{t['runs']}")
    lines.append("  per run: scenario v seed | min dist m | offset m | confirmed at m "
                 "| position / width error m | latency ms | outcome")
    for r in doc["runs"]:
        obs = "; ".join(
            f"{o['name']} {_f(o['confirmed_range_m'], 1)}" for o in r["obstacles"])
        err = "; ".join(f"{_f(o['position_error_m'])}/{_f(o['width_error_m'])}"
                        for o in r["obstacles"])
        lat = ",".join(f"{x * 1e3:.0f}" for x in r["latencies_s"]) or "-"
        lines.append(f"  {r['scenario']} {r['speed_mps']:g} {r['seed']} | "
                     f"{_f(r['min_distance_m'])} | {_f(r['max_offset_m'])} | {obs} | {err} | "
                     f"{lat} | {r['outcome']}")
    lines.append("Targets")
    for t in doc["targets"]:
        lines.append(f"  {'PASS' if t['ok'] else 'MISS'}  {t['name']}: {_f(t['value'], 3)} "
                     f"{t['unit']} (limit {t['limit']})")
    off = offboard_latency(doc["runs"])
    if off:
        lines.append(f"  info  sense to offboard running (PX4's mode-change ack included): "
                     f"median {_f(off['median_s'], 3)} s, p99 {_f(off['p99_s'], 3)} s "
                     f"({off['n']:.0f} manoeuvres from motion)")
    seen = offboard_latency(doc["runs"], "detection_latencies_s")
    if seen:
        lines.append(f"  info  newest detection to first setpoint, whatever set it off (a "
                     f"motion trigger's origin is its position): median "
                     f"{_f(seen['median_s'], 3)} s, p99 {_f(seen['p99_s'], 3)} s "
                     f"({seen['n']:.0f} manoeuvres)")
    lines.append("Easier than real flight here: no wind, modelled estimator error, ideal "
                 "cylinders without occlusion, a clean rendered camera (module docstring).")
    return "\n".join(lines)
