"""``make demo``: Scenario C (§2.6) flown end to end, avoidd finding the obstacles itself.

The paper's field at Jiangsu University (``configs/fields/jiangsu-test-field.toml``: 100 m ×
20 m, four 96 m rows flown east to west at 2 m/s and 2 m, FPC 2) with Scenario C on the first
row: a wire pole 30 m from the take-off point (0.3 m wide, 8 m tall) and a tree 9 m beyond it
(0.3 m trunk, 1.5 m crown from 2 to 5 m; the paper gives neither size, these are our choice).
Only the simulated world knows them.

:mod:`sitl.closed_loop` starts the simulator with the world's radar (a pty) and camera (MJPEG
on loopback) at 3× real time and ``avoidd run`` as its own process on a vehicle file in
``--out`` pointing at them; avoidd reads the radar and the camera, fuses them, tracks, plans
and flies around what it finds. Then this prints the summary (each obstacle: when and at what
range it was detected and confirmed, avoidd's estimate against the truth, the closest approach
against the safety radius; each detour with its latency; rows; duration) and writes
``trajectory.png`` (Fig. 11: planned and flown paths with the obstacles), ``metrics.json``,
``avoidd.log`` and the simulator's ``track.csv`` into ``--out``. About two minutes.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from avoidd import log
from avoidd.config import load_field, load_vehicle
from avoidd.flight.spray_run import plan_spray_route
from avoidd.planning.coverage import Route
from sitl.closed_loop import ClosedLoop, fly, scene_toml
from sitl.report import assess, figure, summary
from sitl.world.scene import Pole, Tree

ROOT = Path(__file__).resolve().parents[1]
POLE_ALONG_M = 32.5  # along row 0 from its start: 30 m from the take-off point (§2.6)
SCENARIO_C_SPACING_M = 9.0  # §2.6: "the distance between wire poles and trees was 9 m"


def on_row(route: Route, row: int, along_m: float) -> tuple[float, float]:
    """The route-frame point ``along_m`` down row ``row`` from its start."""
    r = route.rows[row]
    dn, de = r.direction
    return (r.start_ned[0] + along_m * dn, r.start_ned[1] + along_m * de)


def scenario_c(route: Route) -> tuple[Pole, Tree]:
    pole = on_row(route, 0, POLE_ALONG_M)
    tree = on_row(route, 0, POLE_ALONG_M + SCENARIO_C_SPACING_M)
    return (Pole("pole", *pole, diameter_m=0.3, height_m=8.0),
            Tree("tree", *tree, trunk_diameter_m=0.3, trunk_height_m=2.0,
                 canopy_diameter_m=1.5, canopy_top_m=5.0))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sitl.demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--vehicle", type=Path, default=ROOT / "configs" / "vehicle.toml")
    p.add_argument("--field", type=Path,
                   default=ROOT / "configs" / "fields" / "jiangsu-test-field.toml")
    p.add_argument("--speed-factor", type=float, default=3.0,
                   help="simulated seconds per wall second (3: what the camera keeps up with)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, default=Path("build/demo"))
    p.add_argument("--log-level", default="warning",
                   choices=["debug", "info", "warning", "error"])
    args = p.parse_args(argv)
    log.configure(args.log_level, stream=sys.stderr)
    field_cfg = load_field(args.field)
    route = plan_spray_route(field_cfg, load_vehicle(args.vehicle))
    obstacles = scenario_c(route)
    args.out.mkdir(parents=True, exist_ok=True)
    scene = args.out / "scene.toml"
    scene.write_text(scene_toml("C", obstacles, "Scenario C (§2.6) on row 0 of the field"),
                     encoding="utf-8")
    title = (f"Scenario C (§2.6) on {field_cfg.name}, FPC 2 ({field_cfg.speed_mps:g} m/s at "
             f"{field_cfg.spray_altitude_m:g} m), simulator at {args.speed_factor:g}x, "
             f"seed {args.seed}")
    print(f"{title}: {len(route.rows)} rows; obstacles known to the simulated world only; "
          f"flying (about two minutes) ...", flush=True)
    outcome = fly(ClosedLoop(field=field_cfg, scene=scene, workdir=args.out,
                             vehicle_file=args.vehicle, speed_factor=args.speed_factor,
                             seed=args.seed))
    a = assess(outcome, args.speed_factor)
    print(summary(a, title="result:"))
    png = figure(a, route, args.out / "trajectory.png", title=title)
    print(f"figure: {png}  metrics: {args.out / 'metrics.json'}  log: {args.out / 'avoidd.log'}")
    ok = (outcome.returncode == 0 and all(r.track is not None for r in a.obstacles)
          and a.min_distance_m is not None and a.min_distance_m >= a.safety_radius_m)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
