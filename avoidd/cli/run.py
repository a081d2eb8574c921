"""``avoidd run`` (the daemon's main job) and ``avoidd sim-run`` (the same against the simulator).

``avoidd run --vehicle V.toml --field F.toml --connect URL [--progress FILE] [--metrics FILE]``
plans the coverage route of the field (§2.6), opens the radar and the camera of the vehicle
file, connects to PX4 through MAVSDK, waits for the sensors to deliver and flies the spray run
(:class:`avoidd.flight.spray_run.SprayRun`): preflight, arm, takeoff, the rows with the pump,
land, avoiding what the radar and the camera find (:func:`avoidd.service.fly_field`, the
composition root: fusion §2.2, contours §2.3, tracker, planner §2.4). A sensor that cannot be
opened or delivers nothing at start refuses the run (exit 2).

``avoidd sim-run --field F.toml [--obstacle N,E,WIDTH ...]`` starts :mod:`sitl.vehicle` at
``--speed-factor`` with the obstacles as ground truth, reports them to the run as if the
sensors had seen them (route frame: metres north/east of the field's take-off point) and
flies; the metrics JSON then carries the simulator's ground-truth closest approach too.

SIGTERM and SIGINT cancel the run, which leaves the vehicle in Hold if airborne (logged as
``run.shutdown``). Exit status: 0 the run completed and landed; 3 the vehicle was handed to
the operator (held in the air: no path, avoidance watchdog, blind for too long; or the link was
lost); 1 stopped by a signal or an error (a refused command also leaves it in Hold); 2 the
configuration, the progress file or the sensors at start were refused.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
from collections.abc import Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import structlog

from avoidd._aio import use_flight_switch_interval
from avoidd.config import FieldConfig, VehicleConfig, load_field, load_vehicle
from avoidd.errors import AvoiddError, CameraError, ConfigError, CoverageError, SensorError
from avoidd.flight.metrics import write_json_atomic
from avoidd.flight.spray_run import (
    RunError,
    RunResult,
    RunState,
    SprayRun,
    plan_spray_route,
)
from avoidd.flight.vehicle import Vehicle
from avoidd.service import SensorsSilentError, fly_field

log = structlog.get_logger()
T = TypeVar("T")

_ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True, slots=True)
class ObstacleArg:
    """An obstacle for ``sim-run``: route-frame metres north/east of the take-off point."""

    north: float
    east: float
    width: float


def parse_obstacle(text: str) -> ObstacleArg:
    try:
        north, east, width = (float(p) for p in text.split(","))
    except ValueError:
        msg = f"expected NORTH,EAST,WIDTH in metres, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not width > 0:
        msg = f"WIDTH must be > 0, got {width}"
        raise argparse.ArgumentTypeError(msg)
    return ObstacleArg(north, east, width)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    run = subparsers.add_parser(
        "run", help="fly the spray run of a field on PX4, avoiding what the sensors see",
        description="Plan the field's spray rows, open the vehicle file's radar and camera, "
                    "connect to PX4 through MAVSDK and fly: preflight, arm, takeoff, rows with "
                    "the pump on, land; obstacles found by the radar-camera fusion are flown "
                    "around; a lost radar holds the vehicle until it is back; progress saved "
                    "after every reached item so a restart resumes.")
    _common(run)
    run.add_argument("--connect", required=True, metavar="URL",
                     help="MAVSDK URL, e.g. serial:///dev/ttyTHS1:921600 or udpin://0.0.0.0:14540")
    run.add_argument("--time-scale", type=float, default=1.0,
                     help="simulated seconds per wall second when flying a simulator (1)")
    run.set_defaults(handler=_run)
    sim = subparsers.add_parser(
        "sim-run", help="fly the spray run against the simulated vehicle, with obstacles",
        description="Start the simulated PX4 vehicle (sitl.vehicle) at the field's take-off "
                    "point, report the given obstacles to the run as the sensors would, and "
                    "fly. The metrics include the simulator's ground-truth closest approach.")
    _common(sim)
    sim.add_argument("--speed-factor", type=float, default=10.0,
                     help="simulated seconds per wall second (10)")
    sim.add_argument("--seed", type=int, default=1, help="simulator random seed (1)")
    sim.add_argument("--obstacle", type=parse_obstacle, action="append", default=[],
                     metavar="N,E,WIDTH", help="an obstacle, metres north/east of the take-off "
                                               "point and wide; repeatable; write "
                                               "--obstacle=-6,-30,0.3 when N is negative")
    sim.set_defaults(handler=_sim_run)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicle", type=Path, default=_ROOT / "configs" / "vehicle.toml",
                   help="vehicle file (default: configs/vehicle.toml of the checkout)")
    p.add_argument("--field", type=Path, required=True, help="field file")
    p.add_argument("--progress", type=Path, help="progress file (resume after a restart)")
    p.add_argument("--metrics", type=Path, help="write the flight metrics JSON here")
    p.add_argument("--fresh", action="store_true",
                   help="ignore a progress file of another route (or a finished one): start over")


def _load(args: argparse.Namespace) -> tuple[VehicleConfig, FieldConfig] | None:
    try:
        return load_vehicle(args.vehicle), load_field(args.field)
    except ConfigError as err:
        print(err, file=sys.stderr)
        return None


def run_cancellable(main: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(main)`` with SIGTERM and SIGINT cancelling it (the run then holds), in an
    interpreter switching threads every :data:`~avoidd._aio.FLIGHT_SWITCH_INTERVAL_S`."""
    use_flight_switch_interval()

    async def wrapper() -> T:
        task = asyncio.create_task(main, name="avoidd:main")
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, task.cancel)
        try:
            return await task
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
    return asyncio.run(wrapper())


async def fly(vehicle_cfg: VehicleConfig, field_cfg: FieldConfig, url: str, *,
              progress: Path | None, metrics: Path | None, fresh: bool, time_scale: float,
              obstacles: list[ObstacleArg]) -> RunResult:
    """``sim-run``: connect, report ``obstacles`` (no sensors), fly the run; the vehicle is
    closed whatever happens."""
    route = plan_spray_route(field_cfg, vehicle_cfg)
    log.info("run.route_planned", field=route.field_name, rows=len(route.rows),
             items=len(route.items), spray_m=round(route.spray_length_m, 1))
    async with Vehicle.connect(url, timeout=60.0) as vehicle:
        run = SprayRun(vehicle, route, vehicle_cfg, field_cfg=field_cfg, progress_path=progress,
                       metrics_path=metrics, fresh=fresh, time_scale=time_scale)
        for ob in obstacles:
            await run.report_obstacle(ob.north, ob.east, ob.width)
        return await run.run()


#: Exit status when the run ended with the vehicle handed to the operator (held: no path,
#: watchdog, refused command; or link lost). The systemd unit does not restart on it: a
#: restarted daemon would resume the route into the situation it just stopped for.
EXIT_OPERATOR = 3


def exit_code(result: RunResult) -> int:
    if result.state is RunState.DONE:
        return 0
    if result.state in (RunState.HELD, RunState.LINK_LOST):
        return EXIT_OPERATOR
    return 1


def _run(args: argparse.Namespace) -> int:
    loaded = _load(args)
    if loaded is None:
        return 2
    vehicle_cfg, field_cfg = loaded
    try:
        result = run_cancellable(fly_field(vehicle_cfg, field_cfg, args.connect,
                                           progress=args.progress, metrics=args.metrics,
                                           fresh=args.fresh, time_scale=args.time_scale))
    except (SensorError, CameraError, SensorsSilentError) as err:
        print(f"avoidd run: sensors: {err}", file=sys.stderr)
        return 2
    except (RunError, CoverageError) as err:
        print(f"avoidd run: {err}", file=sys.stderr)
        return 2
    except asyncio.CancelledError:
        print("avoidd run: stopped by signal; the vehicle was put in Hold if airborne",
              file=sys.stderr)
        return 1
    except AvoiddError as err:
        print(f"avoidd run: {err}", file=sys.stderr)
        return 1
    print(f"run ended: {result.state.value} ({result.reason}); rows completed "
          f"{result.rows_completed}")
    return exit_code(result)


@dataclass
class SimRunOutcome:
    """A sim-run's result and the simulator's ground truth for each obstacle."""

    result: RunResult
    truth: list[dict[str, Any]]
    metrics: dict[str, Any]


async def sim_run(vehicle_cfg: VehicleConfig, field_cfg: FieldConfig, *,
                  obstacles: list[ObstacleArg], speed_factor: float, seed: int,
                  progress: Path | None, metrics: Path | None,
                  fresh: bool = False) -> SimRunOutcome:
    """Start the simulator at the take-off point, fly, stop it; truth goes into the metrics."""
    from sitl.vehicle.harness import SimVehicle  # the simulator ships with the package

    home = (field_cfg.takeoff.lat, field_cfg.takeoff.lon, 20.0)
    extra = [f"--obstacle={o.north},{o.east},{o.width / 2}" for o in obstacles]
    sim = SimVehicle(speed_factor=speed_factor, seed=seed, home=home, extra_args=extra)
    await asyncio.to_thread(sim.start)
    try:
        result = await fly(vehicle_cfg, field_cfg, sim.url, progress=progress, metrics=None,
                           fresh=fresh, time_scale=speed_factor, obstacles=obstacles)
        if result.state is RunState.DONE:
            await sim.wait_for_async(lambda s: not s["armed"], 10.0, "disarmed")
        state = await asyncio.to_thread(sim.state)
        truth = [{"north_m": o["north_m"], "east_m": o["east_m"], "radius_m": o["radius_m"],
                  "min_distance_m": o["min_distance_m"]} for o in state.get("obstacles", [])]
    finally:
        await asyncio.to_thread(sim.cleanup)
    doc = dict(result.metrics)
    doc["simulator_truth"] = {"obstacles": truth, "speed_factor": speed_factor, "seed": seed,
                              "t_sim_s": state.get("t_sim")}
    if metrics is not None:
        await asyncio.to_thread(write_json_atomic, metrics, doc)
    return SimRunOutcome(result, truth, doc)


def _sim_run(args: argparse.Namespace) -> int:
    loaded = _load(args)
    if loaded is None:
        return 2
    vehicle_cfg, field_cfg = loaded
    try:
        outcome = run_cancellable(sim_run(vehicle_cfg, field_cfg, obstacles=args.obstacle,
                                          speed_factor=args.speed_factor, seed=args.seed,
                                          progress=args.progress, metrics=args.metrics,
                                          fresh=args.fresh))
    except (RunError, CoverageError) as err:
        print(f"avoidd sim-run: {err}", file=sys.stderr)
        return 2
    except asyncio.CancelledError:
        print("avoidd sim-run: stopped by signal", file=sys.stderr)
        return 1
    except AvoiddError as err:
        print(f"avoidd sim-run: {err}", file=sys.stderr)
        return 1
    with contextlib.suppress(BrokenPipeError):
        print(format_summary(outcome.metrics))
    return exit_code(outcome.result)


def format_summary(doc: dict[str, Any]) -> str:
    """A few lines: outcome, rows, duration, each obstacle's closest approach, each detour."""
    safety = doc["safety_radius_m"]
    sim = doc.get("simulator_truth", {})
    duration = f"duration: {doc['duration_s']:.1f} s wall"
    if sim.get("t_sim_s") is not None:
        duration += (f" (simulator clock at the end: {sim['t_sim_s']:.0f} s, "
                     f"at {sim['speed_factor']:g}x)")
    lines = [f"field: {doc['field']}",
             f"outcome: {doc['outcome']} ({doc['reason']})",
             f"rows completed: {len(doc['rows_completed'])}/{doc['rows_total']} "
             f"{doc['rows_completed']}",
             duration]
    truth = sim.get("obstacles", [])
    for i, ob in enumerate(doc["obstacles"]):
        own = ob["min_distance_m"]
        line = (f"obstacle {i} ({ob['north_m']:+.1f} N, {ob['east_m']:+.1f} E, "
                f"{ob['width_m']:.2f} m wide): min distance (avoidd) "
                f"{'n/a' if own is None else f'{own:.2f} m'}")
        if i < len(truth) and truth[i]["min_distance_m"] is not None:
            t = truth[i]["min_distance_m"]
            verdict = "OK" if t >= safety else "BELOW"
            line += f", simulator truth {t:.2f} m vs safety radius {safety:.2f} m: {verdict}"
        lines.append(line)
    for d in doc["detours"]:
        lines.append(f"detour on row {d['row']}: {d['outcome']}, planned "
                     f"{d['planned_length_m']} m (clearance {d['planned_min_clearance_m']} m), "
                     f"flown {d['flown_length_m']} m, max offset {d['max_offset_m']} m, "
                     f"{d['duration_s']:.1f} s wall")
    lines.append(f"max offset from the row line while spraying: {doc['max_row_offset_m']} m")
    return "\n".join(lines)
