"""Shared fixtures.

``shared_data`` is the real public test data beside the checkout (``../shared/data``); a user's
clone has none, so tests that need it skip with the reason.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"


def field_toml(field: Any) -> str:
    """A field file's text for ``field`` (a :class:`avoidd.config.FieldConfig`), for tests that
    run ``avoidd run`` as a process."""
    from avoidd.config.writer import to_toml

    return to_toml(field)


#: A scene for flights that must not meet an obstacle: one pole 200 m north of the home.
FAR_POLE_SCENE = ('kind = "scene"\nname = "far pole"\n[[pole]]\nname = "far"\n'
                  "north_m = 200.0\neast_m = 0.0\n")


@contextlib.contextmanager
def world_sim(folder: Path, *, scene_text: str = FAR_POLE_SCENE,
              **sim_options: Any) -> Iterator[tuple[Any, Path]]:
    """The simulator with the world's radar and camera (``sitl.vehicle --scene``) and the
    vehicle file ``avoidd run`` must be given for them (``vehicle.toml`` in ``folder``)."""
    from avoidd.config import load_vehicle
    from avoidd.config.writer import to_toml
    from sitl.closed_loop import avoidd_vehicle
    from sitl.vehicle.harness import SimVehicle, WorldArgs

    base = ROOT / "configs" / "vehicle.toml"
    scene = folder / "scene.toml"
    scene.write_text(scene_text, encoding="utf-8")
    with SimVehicle(world=WorldArgs(vehicle=base, scene=scene), **sim_options) as sim:
        vehicle_file = folder / "vehicle.toml"
        vehicle_file.write_text(to_toml(avoidd_vehicle(load_vehicle(base), sim.world())),
                                encoding="utf-8")
        yield sim, vehicle_file


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data, or skip the calling test when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real test data not present: {path.relative_to(ROOT.parent)} "
                    "(only the development checkout has ../shared/data)")
    return path


@pytest.fixture
def shared_data() -> Path:
    return shared_path()


@pytest.fixture(autouse=True)
def _reset_structlog() -> Iterator[None]:
    """Each test starts and ends with structlog's defaults, so capture_logs() sees every event."""
    structlog.reset_defaults()
    yield
    structlog.reset_defaults()


def _allow_repeated_hypothesis_runs() -> None:
    """Under ``make mutate`` only: mutmut runs every test several times in one process (its
    stats run, the clean run, then forked per mutant), so a Hypothesis test method meets a new
    ``self`` each time and Hypothesis' ``differing_executors`` check would fail it — a false
    alarm that would "kill" mutants. That one check is switched off there; nothing else is."""
    import hypothesis.core
    from hypothesis import HealthCheck

    check = hypothesis.core.fail_health_check

    def fail_health_check(settings: Any, message: str, label: HealthCheck) -> None:
        if label is not HealthCheck.differing_executors:
            check(settings, message, label)

    hypothesis.core.fail_health_check = fail_health_check  # type: ignore[assignment]


if "mutmut" in sys.modules:
    _allow_repeated_hypothesis_runs()


#: Test modules of pure logic and offline computation: no process, socket, pty, sleep or wall
#: clock. Under ``make test`` (pytest-xdist, two workers, ``--dist loadgroup``) each runs whole
#: on one worker at :data:`PURE_NICE`, so that the flights beside them keep their timing.
PURE_MODULES = frozenset({
    "test_bench", "test_bench_fusion", "test_calibration", "test_cli_validate", "test_config",
    "test_contour", "test_coverage", "test_detour", "test_field_import", "test_flown_path",
    "test_geo", "test_log", "test_planning", "test_pose_history", "test_projection",
    "test_radar_captures", "test_radar_decoders", "test_radar_fuzz", "test_radar_nra24_status",
    "test_raster", "test_service", "test_sim_fit", "test_sim_report", "test_timesync",
    "test_tracker", "test_tracking_lab", "test_trajectory", "test_world_scene",
})
#: The modules that run the world's sensors (a camera rendered at 30 fps of simulated time, its
#: contours, the radar's pty): about 1.2 cores for a closed-loop flight at 3x. They run one at a
#: time in the ``world`` group; every other test with a process, socket or clock runs one at a
#: time in the ``vehicle`` group (a simulated-vehicle flight at 5x: about 0.25 of a core), so
#: that at most one of each flies at once on two cores.
WORLD_MODULES = frozenset({
    "test_camera", "test_closed_loop", "test_daemon", "test_fusion_loop", "test_operator_e2e",
    "test_radar_cli", "test_radar_reader", "test_sim_world", "test_world_camera",
    "test_world_radar", "test_world_runner",
})
PURE_NICE = 10


def _is_pure(item: pytest.Item) -> bool:
    return item.path.stem in PURE_MODULES


def _group(item: pytest.Item) -> str:
    stem = item.path.stem
    return stem if stem in PURE_MODULES else "world" if stem in WORLD_MODULES else "vehicle"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_group(item)))


@pytest.fixture(autouse=True)
def _worker_priority(request: pytest.FixtureRequest) -> None:
    """Under xdist, a pure test yields the CPU to a flight (see :data:`PURE_MODULES`). Lowering
    the nice value again needs root: without it a worker that ran a pure test stays at
    :data:`PURE_NICE`, and its flights compete with the pure tests as equals."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    want = PURE_NICE if _is_pure(request.node) else 0
    with contextlib.suppress(PermissionError):
        os.setpriority(os.PRIO_PROCESS, 0, want)
