"""Re-fly detours on the pure simulated autopilot with avoidd's path tracker (no sockets, fast).

``python -m sitl.tracking_lab build/bench/flight-runs`` takes every detour a flight bench run
recorded (``metrics.json`` per run: the planned path), lays it in front of a vehicle that flies
a mission line at ``--speed`` in the pure :class:`sitl.vehicle.autopilot.Autopilot` (the same
PX4 model the bench flies, stepped in-process), switches to offboard at the path's start and
streams :func:`avoidd.flight.avoidance.detour_tracker`'s setpoints to it until the rejoin
point, exactly as :class:`~avoidd.flight.avoidance.AvoidanceExecutor` does: the position the
tracker is given is the one telemetry reported ``--delay`` seconds ago, moved on by its
velocity over one setpoint period; one setpoint every ``--setpoint-period`` seconds (0.15 s:
the executor's 20 Hz of wall time with the simulator at 3×). It prints, over the detours ×
``--seeds``, the largest, 90th-percentile and mean offset of the flown track from the planned
path, measured as :attr:`~avoidd.flight.avoidance.DetourRecord.max_offset_m` measures it.

What for: the tracker's gains and the corner speeds were chosen with it (the constants in
:mod:`avoidd.flight.avoidance` and the figures in :mod:`avoidd.planning.trajectory`), ~10 s per
configuration instead of the flight bench's minutes, with the same paths and seeds each time.
``--no-feedback`` flies the tracker without the velocity it is given (no cross-track or
over-speed feedback), the way it flew before the feedback existed.

The paths are moved so that each starts where the vehicle is (rows flown east are turned
round to fly west); the mission line is due west from the hover point.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

from avoidd.flight.avoidance import (
    REJOIN_RUNOUT_M,
    REJOIN_TOLERANCE_M,
    DetourRecord,
    detour_tracker,
)
from avoidd.planning.trajectory import extend
from avoidd.planning.velocity_bias import VelocityBias
from sitl.vehicle.manoeuvres import (
    DT,
    MISSION_START,
    OFFBOARD,
    SET_MODE,
    _cmd,
    _p7,
    hover,
    upload_mission,
)

NE = tuple[float, float]
#: The airframe limit the bench's vehicle file gives (``[airframe] max_accel_mps2``).
MAX_ACCEL_MPS2 = 2.0
#: Mission flight before the detour starts, simulated seconds: the vehicle at its speed.
CRUISE_S = 20.0
#: How far ahead of the vehicle the path starts, in seconds of flight (the executor plans from
#: where the vehicle will be).
START_AHEAD_S = 0.2
#: Offboard position + velocity + yaw (SET_POSITION_TARGET_LOCAL_NED type mask), as MAVSDK's
#: ``set_position_velocity_ned`` sends it.
POS_VEL_YAW_MASK = 0b0000_1011_1100_0000
#: Longest detour flight before giving up, simulated seconds.
FLIGHT_LIMIT_S = 90.0


#: The telemetry and setpoint timing of the bench: LOCAL_POSITION_NED every 0.06 s of
#: simulated time (the simulator's 50 Hz wall cap at 3×), a delay of as much again, and a
#: setpoint every 0.15 s (20 Hz of wall time at 3×).
DELAY_S = 0.06
TELEMETRY_PERIOD_S = 0.06
SETPOINT_PERIOD_S = 0.15


@dataclass(frozen=True, slots=True)
class Link:
    """The telemetry and setpoint timing of the flight."""

    delay_s: float = DELAY_S
    telemetry_period_s: float = TELEMETRY_PERIOD_S
    setpoint_period_s: float = SETPOINT_PERIOD_S


def recorded_paths(runs: Path) -> list[tuple[str, list[NE]]]:
    """Every recorded detour's planned path (``runs/*/metrics.json``), relative to its start,
    flying west (a row flown east turned round)."""
    out: list[tuple[str, list[NE]]] = []
    for metrics in sorted(runs.glob("*/metrics.json")):
        doc = json.loads(metrics.read_text(encoding="utf-8"))
        for d in doc.get("detours", []):
            pts = [(float(p[0]), float(p[1])) for p in d.get("planned_ne", [])]
            if len(pts) < 2:
                continue
            sign = 1.0 if pts[-1][1] < pts[0][1] else -1.0  # west: as is; east: turned round
            n0, e0 = pts[0]
            out.append((f"{metrics.parent.name}/row{d['row']}",
                        [(sign * (n - n0), sign * (e - e0)) for n, e in pts]))
    return out


def fly(path: Sequence[NE], seed: int, *, speed_mps: float, link: Link = Link(),
        feedback: bool = True, bias: bool = True) -> float:
    """Fly ``path`` (relative to its start) from a mission line at ``speed_mps``; the largest
    offset of the reported track from it (metres, DetourRecord's measure)."""
    f = hover(seed, alt=3.0)
    ap = f.ap
    n0, e0, _ = ap.est_pos
    upload_mission(ap, [(n0, e0), (n0, e0 - 10 * speed_mps * CRUISE_S)], speed_mps, None,
                   alt=3.0)
    _cmd(ap, MISSION_START, _p7(0, 0))
    f.run(CRUISE_S)
    seen: deque[tuple[float, tuple[float, float, float], tuple[float, float, float]]] = deque()
    next_report = ap.t
    estimator = VelocityBias()

    def step() -> None:
        nonlocal next_report
        if ap.t >= next_report - 1e-9:
            seen.append((ap.t, ap.est_pos, ap.est_vel))
            next_report = ap.t + link.telemetry_period_s
        while len(seen) > 1 and seen[1][0] <= ap.t - link.delay_s + 1e-9:
            seen.popleft()
            _, p, v = seen[0]  # delivered now, stamped on arrival
            estimator.add(ap.t, (p[0], p[1]), (v[0], v[1]))
        f.run(DT)

    for _ in range(round(max(link.delay_s, link.telemetry_period_s) / DT) + 2):
        step()
    _, (n, e, down), (vn, ve, _) = seen[0]
    start = (n + vn * START_AHEAD_S, e + ve * START_AHEAD_S)
    planned = [(start[0] + p[0], start[1] + p[1]) for p in path]
    rejoin_s = sum(math.dist(a, b) for a, b in pairwise(planned))
    tracker = detour_tracker(extend(planned, (0.0, -1.0), REJOIN_RUNOUT_M),
                             cruise_mps=speed_mps, start_speed_mps=math.hypot(vn, ve),
                             max_accel_mps2=MAX_ACCEL_MPS2)
    record = DetourRecord(0, start, [], planned_ne=planned)
    t, next_setpoint, started = 0.0, 0.0, False
    while t < FLIGHT_LIMIT_S:
        if t >= next_setpoint - 1e-9:
            next_setpoint += link.setpoint_period_s
            _, p, v = seen[0]
            here = (p[0] + v[0] * link.setpoint_period_s, p[1] + v[1] * link.setpoint_period_s)
            cmd = tracker.command(here, (v[0], v[1]) if feedback else None,
                                  link.setpoint_period_s,
                                  estimator.estimate() if bias else None)
            if started:
                record.flown_ne.append((p[0], p[1]))
            if cmd.progress_m >= rejoin_s - REJOIN_TOLERANCE_M:
                break
            yaw = (math.atan2(cmd.velocity[1], cmd.velocity[0])
                   if math.hypot(*cmd.velocity) > 0.05 else ap.body.yaw)
            ap.position_target(1, POS_VEL_YAW_MASK, (*cmd.position, down),
                               (*cmd.velocity, 0.0), yaw)
            if not started:
                _cmd(ap, SET_MODE, OFFBOARD)
                started = True
        step()
        t += DT
    return record.max_offset_m


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sitl.tracking_lab", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path, help="a flight bench's flight-runs folder")
    parser.add_argument("--speed", type=float, default=3.0, help="mission speed, m/s (3)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--only", default="", help="runs whose name contains this (e.g. fpc3)")
    parser.add_argument("--delay", type=float, default=DELAY_S,
                        help="telemetry delay, simulated s (0.06)")
    parser.add_argument("--setpoint-period", type=float, default=SETPOINT_PERIOD_S,
                        help="simulated s between setpoints (0.15)")
    parser.add_argument("--no-feedback", action="store_true",
                        help="the tracker without the vehicle's velocity")
    parser.add_argument("--no-bias", action="store_true",
                        help="the tracker without the reported velocity's bias")
    args = parser.parse_args(argv)
    paths = [(name, p) for name, p in recorded_paths(args.runs) if args.only in name]
    if not paths:
        parser.error(f"no recorded detours under {args.runs} (*/metrics.json) "
                     f"matching {args.only!r}")
    link = Link(args.delay, TELEMETRY_PERIOD_S, args.setpoint_period)
    results = sorted((fly(p, seed, speed_mps=args.speed, link=link,
                          feedback=not args.no_feedback, bias=not args.no_bias), name, seed)
                     for name, p in paths for seed in args.seeds)
    offsets = [r[0] for r in results]
    print(f"{len(offsets)} detour flights at {args.speed:g} m/s: largest offset "
          f"{offsets[-1]:.3f} m ({results[-1][1]}, seed {results[-1][2]}), "
          f"p90 {offsets[int(0.9 * (len(offsets) - 1))]:.3f} m, "
          f"mean {statistics.mean(offsets):.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
