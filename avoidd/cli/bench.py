"""``avoidd bench ...``: benchmarks that print their numbers."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog

from avoidd.bench import experiments, figure
from avoidd.bench import flight as flight_bench
from avoidd.bench import fusion as fusion_bench
from avoidd.bench import planner as planner_bench
from avoidd.bench.maps import PAPER_ENVS, random_maps
from avoidd.config import VehicleConfig, load_vehicle
from avoidd.errors import ConfigError

log = structlog.get_logger()

# The development checkout keeps real benchmark data beside the project.
_DEFAULT_MOVINGAI = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "movingai"
_DEFAULT_OBSTACLES = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "obstacles"
_DEFAULT_VEHICLE = Path(__file__).resolve().parents[2] / "configs" / "vehicle.toml"


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    bench = subparsers.add_parser("bench", help="run a benchmark and print its numbers")
    which = bench.add_subparsers(dest="bench", required=True, metavar="BENCHMARK")
    p = which.add_parser(
        "planner", help="Table 5 of the paper, scaling and MovingAI maps; writes JSON and PNGs",
        description="Reproduce Table 5 (Env1–3) for every planner method, with scaling to "
                    "1000×1000 and the MovingAI benchmark maps.")
    p.add_argument("--seeds", type=int, default=20, help="solvable maps per environment (20)")
    p.add_argument("--repeats", type=int, default=5, help="runs per map; the best counts (5)")
    p.add_argument("--no-scaling", action="store_true", help="skip the 100…1000 scaling runs")
    p.add_argument("--movingai", type=Path, default=_DEFAULT_MOVINGAI,
                   help="folder of MovingAI .map/.scen files (default: ../shared/data/movingai)")
    p.add_argument("--no-movingai", action="store_true", help="skip the MovingAI maps")
    p.add_argument("--movingai-sample", type=int, default=8, help="problems per map (8)")
    p.add_argument("--out", type=Path, default=Path("build/bench"),
                   help="folder for planner-bench.json and the figures (build/bench)")
    p.add_argument("--json", action="store_true",
                   help="print the JSON document instead of the table")
    p.add_argument("--check", action="store_true", help="exit 1 when a target is missed")
    p.set_defaults(handler=_planner)
    f = which.add_parser(
        "fusion", help="Table 4 of the paper on rendered scenes, real pole photos, speed; JSON",
        description="Reproduce Table 4 (distance, height and diameter of the 110 mm × 2100 mm "
                    "column at 3, 4, 5 m) on rendered scenes, run contour extraction on the real "
                    "pole photos, and time one 1920×1080 frame.")
    f.add_argument("--seeds", type=int, default=10, help="rendered scenes per distance (10)")
    f.add_argument("--no-standing", action="store_true",
                   help="skip the standing-pose (§3.1) runs")
    f.add_argument("--config", type=Path, default=_DEFAULT_VEHICLE,
                   help="vehicle file (default: configs/vehicle.toml of the checkout)")
    f.add_argument("--obstacles", type=Path, default=_DEFAULT_OBSTACLES,
                   help="folder with annotations.json and poles/small "
                        "(default: ../shared/data/obstacles)")
    f.add_argument("--no-photos", action="store_true", help="skip the real pole photos")
    f.add_argument("--timing-frames", type=int, default=200,
                   help="frames in the timing loop (200)")
    f.add_argument("--loop-seconds", type=float, default=5.0,
                   help="seconds to run the fusion loop on real sensors (5; 0 skips it)")
    _output_arguments(f, "fusion-bench.json")
    f.set_defaults(handler=_fusion)
    g = which.add_parser(
        "flight", help="the paper's flight experiments closed-loop (Table 6: scenarios A-C x "
                       "FPC 1-3, then 4-6 m/s); --injected: the speed sweep with reported "
                       "obstacles; JSON",
        description="Fly §2.6's scenarios against the simulated world and vehicle with avoidd "
                    "run finding the obstacles with its own radar and camera, and print Table 6 "
                    "(minimum distance, trajectory offset) beside the paper's, detection ranges, "
                    "estimate errors and latencies, with the targets. --injected flies "
                    "Scenario C at --speeds with the obstacles reported at take-off instead "
                    "(stopping, trigger and passing distances, from motion and braking first).")
    g.add_argument("--scenarios", nargs="+", default=["A", "B", "C"], choices=["A", "B", "C"],
                   help="scenarios of §2.6 (A B C)")
    g.add_argument("--fpc", type=int, nargs="+", default=[1, 2, 3], choices=[1, 2, 3],
                   help="flight parameter combinations (1 2 3)")
    g.add_argument("--repeats", type=int, default=3, help="seeds per scenario and FPC (3)")
    g.add_argument("--fast", type=float, nargs="*", default=[4.0, 5.0, 6.0],
                   help="then Scenario C at these speeds, m/s (4 5 6; none to skip)")
    g.add_argument("--injected", action="store_true",
                   help="the speed sweep with obstacles reported at take-off (no sensors)")
    g.add_argument("--speeds", type=float, nargs="+", default=[1, 2, 3, 4, 5, 6],
                   help="--injected: ground speeds, m/s (1 2 3 4 5 6)")
    g.add_argument("--speed-factor", type=float, default=None,
                   help="simulated seconds per wall second (3 closed-loop: the camera's limit; "
                        "5 with --injected)")
    g.add_argument("--seed", type=int, default=1, help="--injected: simulator seed (1)")
    g.add_argument("--config", type=Path, default=_DEFAULT_VEHICLE,
                   help="vehicle file (default: configs/vehicle.toml of the checkout)")
    _output_arguments(g, "flight-bench.json")
    g.set_defaults(handler=_flight)


def _output_arguments(p: argparse.ArgumentParser, report: str) -> None:
    """--out, --json and --check, as every benchmark has them."""
    p.add_argument("--out", type=Path, default=Path("build/bench"),
                   help=f"folder for {report} (build/bench)")
    p.add_argument("--json", action="store_true",
                   help="print the JSON document instead of the table")
    p.add_argument("--check", action="store_true", help="exit 1 when a target is missed")


def _planner(args: argparse.Namespace) -> int:
    if args.seeds < 1 or args.repeats < 1:
        print("avoidd bench planner: --seeds and --repeats must be at least 1", file=sys.stderr)
        return 2
    doc = planner_bench.run(
        seeds=args.seeds, repeats=args.repeats, with_scaling=not args.no_scaling,
        movingai_dir=None if args.no_movingai else args.movingai,
        movingai_sample=args.movingai_sample)
    out: Path = args.out
    figures = []
    for env, n in PAPER_ENVS.items():
        first = next(random_maps(n, 1))
        figures.append(str(figure.write(first, out / f"fig10-{env.lower()}.png")))
    doc["figures"] = figures
    return _publish(doc, args, out / "planner-bench.json", planner_bench.format_report)


def _fusion(args: argparse.Namespace) -> int:
    if args.seeds < 1 or args.timing_frames < 1:
        print("avoidd bench fusion: --seeds and --timing-frames must be at least 1",
              file=sys.stderr)
        return 2
    vehicle = _vehicle(args, "fusion")
    if vehicle is None:
        return 2
    doc = fusion_bench.run(vehicle, seeds=args.seeds, with_standing=not args.no_standing,
                           photos_dir=None if args.no_photos else args.obstacles,
                           timing_frames=args.timing_frames, loop_seconds=args.loop_seconds)
    out: Path = args.out
    return _publish(doc, args, out / "fusion-bench.json", fusion_bench.format_report)


def _flight(args: argparse.Namespace) -> int:
    factor = args.speed_factor if args.speed_factor is not None else (
        5.0 if args.injected else 3.0)
    if not factor > 0 or any(not v > 0 for v in [*args.speeds, *args.fast]) \
            or args.repeats < 1:
        print("avoidd bench flight: speeds and --speed-factor must be > 0, --repeats >= 1",
              file=sys.stderr)
        return 2
    vehicle = _vehicle(args, "flight")
    if vehicle is None:
        return 2
    out: Path = args.out
    if args.injected:
        doc = flight_bench.run(vehicle, speeds=args.speeds, speed_factor=factor,
                               seed=args.seed)
        return _publish(doc, args, out / "flight-bench.json", flight_bench.format_report)
    runs = experiments.plan(scenarios=args.scenarios, fpcs=args.fpc, repeats=args.repeats,
                            fast=args.fast)
    doc = experiments.run(vehicle, args.config, runs=runs, speed_factor=factor, out=out)
    return _publish(doc, args, out / "flight-bench.json", experiments.format_report)


def _vehicle(args: argparse.Namespace, bench: str) -> VehicleConfig | None:
    """The vehicle file of ``--config``, or None after printing why it was refused."""
    try:
        return load_vehicle(args.config)
    except ConfigError as err:
        print(f"avoidd bench {bench}: {err}", file=sys.stderr)
        return None


def _publish(doc: dict[str, Any], args: argparse.Namespace, report: Path,
             format_report: Callable[[dict[str, Any]], str]) -> int:
    """Write the JSON document, print it (--json) or its table, and give the exit code."""
    report.parent.mkdir(parents=True, exist_ok=True)
    report.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    log.info("bench.written", json=str(report), figures=doc.get("figures", []))
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(format_report(doc))
        print(f"\nJSON: {report}")
    missed = [t for t in doc["targets"] if not t["ok"]]
    return 1 if args.check and missed else 0
