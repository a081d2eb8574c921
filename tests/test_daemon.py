"""avoidd.daemon (``avoidd serve``) and SprayRun's operator commands, against the simulated
world (its radar on a pty, its camera over MJPEG, the vehicle over MAVLink with the real MAVSDK).

Pure parts first (the config directory, the status numbers), then the Daemon in-process for
what the operator flights do not reach (a missing vehicle, the radar unplugged), SprayRun's rtl
and land at 10×, and ``avoidd serve`` as a process for SIGTERM during a run. The operator's
flights through the socket with ``avoidctl`` (start, watch, pause, resume, abort in a detour,
SIGKILL and resume, SIGHUP, systemd notify) are tests/test_operator_e2e.py. The truth (modes,
the track, items reached) is the simulator's status file.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from avoidd.bench.flight import strip_field
from avoidd.config import FieldConfig, load_config_dir, load_vehicle
from avoidd.config.writer import to_toml
from avoidd.control.api import CommandError, ErrorCode
from avoidd.daemon import (
    Daemon,
    Phase,
    current_row,
    expected_time_s,
    interrupted_summary,
    sprayed_area_m2,
)
from avoidd.errors import ConfigDirError, ConfigError
from avoidd.flight import Vehicle
from avoidd.flight.spray_run import (
    Progress,
    RunState,
    SprayRun,
    load_progress,
    plan_spray_route,
    route_fingerprint,
)
from sitl.operator import serve_command, write_service_dir
from sitl.vehicle.harness import SimVehicle
from tests.conftest import ROOT, field_toml, world_sim
from tests.control_stub import socket_dir

SPEED = 3.0
HOME = (32.1991944, 119.5026717)
VEHICLE = load_vehicle(ROOT / "configs" / "vehicle.toml")
#: Two 36 m rows at 2 m/s (≈ 35 s of wall time at 3× from take-off to landing).
STRIP = strip_field(*HOME, speed_mps=2.0, length_m=36.0, name="daemon strip")


def write_config_dir(folder: Path, vehicle_file: Path, url: str,
                     fields: dict[str, FieldConfig], *, time_scale: float = SPEED,
                     extra: str = "") -> Path:
    """An ``avoidd serve`` config directory for the simulator at ``url``."""
    etc = folder / "etc"
    (etc / "fields").mkdir(parents=True, exist_ok=True)
    shutil.copy(vehicle_file, etc / "vehicle.toml")
    (etc / "avoidd.toml").write_text(
        'kind = "service"\n[service]\n'
        f'connect = "{url}"\nstate_dir = "{folder / "state"}"\n'
        'socket_group = ""\npermitted_groups = []\nretry_s = 0.5\nconnect_timeout_s = 20.0\n'
        f"{extra}\n[simulator]\ntime_scale = {time_scale}\n", encoding="utf-8")
    for stem, f in fields.items():
        (etc / "fields" / f"{stem}.toml").write_text(field_toml(f), encoding="utf-8")
    return etc


async def wait_until(predicate: Callable[[], bool], timeout: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not predicate():
        assert loop.time() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.05)


class Collector:
    """Every line the daemon's bus delivers to one subscriber, drained as they come."""

    def __init__(self, daemon: Daemon) -> None:
        self.lines: list[dict[str, Any]] = []
        self._sub = daemon.subscribe()
        self._task = asyncio.create_task(self._drain())

    async def _drain(self) -> None:
        async for line in self._sub:
            self.lines.append(line)

    def names(self) -> list[str]:
        return [str(line["name"]) for line in self.lines if line["type"] == "event"]

    def events(self, name: str) -> list[dict[str, Any]]:
        return [line for line in self.lines if line.get("name") == name]

    async def aclose(self) -> None:
        self._sub.close()
        await self._task
        assert not self._sub.overflowed


# ---------------------------------------------------------------------------------------------
# Pure
# ---------------------------------------------------------------------------------------------


class TestConfigDir:
    def test_loads_the_three_kinds(self, tmp_path: Path) -> None:
        """vehicle.toml, avoidd.toml and fields/*.toml are read; defaults resolved."""
        etc = write_config_dir(tmp_path, ROOT / "configs" / "vehicle.toml", "udpout://x:1",
                               {"strip": STRIP})
        cfg = load_config_dir(etc)
        assert list(cfg.fields) == ["strip"]
        assert cfg.service.time_scale == SPEED
        assert cfg.state_dir == tmp_path / "state"
        assert cfg.socket_path({"RUNTIME_DIRECTORY": "/run/a:/run/b"}) == Path(
            "/run/a/control.sock")
        assert cfg.socket_path({}) == Path("/run/avoidd/control.sock")
        assert cfg.permitted_gids() == ()

    def test_every_broken_file_is_named_with_its_key(self, tmp_path: Path) -> None:
        """A wrong key in avoidd.toml and a bad value in a field file: both reported."""
        etc = write_config_dir(tmp_path, ROOT / "configs" / "vehicle.toml", "udpout://x:1",
                               {"strip": STRIP}, extra="retry_sec = 1")
        bad = etc / "fields" / "bad.toml"
        bad.write_text(field_toml(STRIP).replace("speed_mps = 2.0", 'speed_mps = "fast"'),
                       encoding="utf-8")
        with pytest.raises(ConfigDirError) as info:
            load_config_dir(etc)
        text = str(info.value)
        assert f"{etc / 'avoidd.toml'}: service.retry_sec: unknown key" in text
        assert f"{bad}: speed_mps: must be a valid number" in text

    def test_unknown_permitted_group(self, tmp_path: Path) -> None:
        """A group that does not exist is a config problem naming the key."""
        etc = write_config_dir(tmp_path, ROOT / "configs" / "vehicle.toml", "udpout://x:1",
                               {}, extra='permitted_groups = ["no-such-group-here"]')
        text = (etc / "avoidd.toml").read_text().replace("permitted_groups = []\n", "")
        (etc / "avoidd.toml").write_text(text)
        with pytest.raises(ConfigError, match=r"service\.permitted_groups\[0\]: no such group"):
            load_config_dir(etc).permitted_gids()

    def test_serve_exits_2_naming_file_and_key(self, tmp_path: Path) -> None:
        """``avoidd serve`` on a broken config directory: exit 2, the file and key on stderr."""
        etc = write_config_dir(tmp_path, ROOT / "configs" / "vehicle.toml", "udpout://x:1",
                               {"strip": STRIP})
        vehicle = etc / "vehicle.toml"
        vehicle.write_text(vehicle.read_text().replace("[radar]", "[radar]\nbaud_rate = 1", 1))
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.run([sys.executable, "-m", "avoidd", "serve", "--config-dir", str(etc)],
                              capture_output=True, text=True, env=env, timeout=60, check=False)
        assert proc.returncode == 2, proc.stderr
        assert f"{vehicle}: radar.baud_rate: unknown key" in proc.stderr


class TestStatusNumbers:
    route = plan_spray_route(STRIP, VEHICLE)

    def test_expected_time_counts_legs_stops_and_the_climb(self) -> None:
        """Longer than the distance at the field speed (stops, climb), but not by much."""
        r = self.route
        flat = (r.spray_length_m + r.transit_length_m) / STRIP.speed_mps
        t = expected_time_s(r, VEHICLE)
        assert flat < t < flat + 60.0

    def test_sprayed_area_grows_along_the_row(self) -> None:
        """Nothing before row 0; on it, the distance along × swath; after it, the whole row."""
        r = self.route
        items = r.items_on_row(0)
        row = r.rows[0]
        assert sprayed_area_m2(r, items.start, None) == 0.0
        mid = (row.start_ned[0] + 10 * row.direction[0], row.start_ned[1] + 10 * row.direction[1])
        assert current_row(r, items.start + 1) == 0
        assert sprayed_area_m2(r, items.start + 1, mid) == pytest.approx(10 * r.swath_width_m)
        assert sprayed_area_m2(r, items.stop, None) == pytest.approx(
            row.length_m * r.swath_width_m)
        assert current_row(r, 0) is None

    def test_interrupted_summary_is_one_based(self) -> None:
        """Row 0 done: "interrupted at row 2 of 2"; another route says --fresh."""
        r = self.route
        p = Progress(r.field_name, route_fingerprint(r), r.items_on_row(1).start, len(r.items),
                     (0,))
        s = interrupted_summary("strip", p, r)
        assert s["summary"] == "field strip: interrupted at row 2 of 2"
        other = Progress(r.field_name, "x" * 64, 3, len(r.items), ())
        assert "--fresh" in interrupted_summary("strip", other, r)["summary"]


# ---------------------------------------------------------------------------------------------
# In-process flights (the Controller methods)
# ---------------------------------------------------------------------------------------------


@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(150)
class TestDaemonFlights:
    async def test_waits_for_a_missing_vehicle(self, tmp_path: Path) -> None:
        """Sensors up, no vehicle at the URL: the daemon stays starting and says why."""
        with world_sim(tmp_path, speed_factor=SPEED, seed=5, home=(*HOME, 20.0)) as (_sim, vf):
            etc = write_config_dir(tmp_path, vf, "udpout://127.0.0.1:9", {"strip": STRIP},
                                   extra="")
            text = (etc / "avoidd.toml").read_text().replace("connect_timeout_s = 20.0",
                                                             "connect_timeout_s = 1.0")
            (etc / "avoidd.toml").write_text(text)
            async with Daemon(load_config_dir(etc)) as daemon:
                await wait_until(lambda: any("waiting for the vehicle at udpout://127.0.0.1:9"
                                             in p for p in daemon.status_now()["problems"]),
                                 20.0, "waiting for the vehicle")
                await asyncio.sleep(2.5)  # more than one attempt: still there, still waiting
                status = await daemon.status()
                assert status["daemon"] == "starting"
                with pytest.raises(CommandError) as refused:
                    await daemon.start("strip", "auto")
                assert refused.value.code is ErrorCode.REFUSED
                assert "starting" in refused.value.message

    async def test_radar_unplugged_degrades_and_recovers(self, tmp_path: Path) -> None:
        """The world's radar unplugged while idle: degraded (the problem says radar lost, start
        refused), logged and published; plugged back: ready again. The daemon never exits."""
        from sitl.closed_loop import avoidd_vehicle
        from sitl.vehicle.harness import WorldArgs

        base = ROOT / "configs" / "vehicle.toml"
        scene = tmp_path / "scene.toml"
        scene.write_text('kind = "scene"\nname = "empty"\n[[pole]]\nname = "far"\n'
                         "north_m = 200.0\neast_m = 0.0\n", encoding="utf-8")
        world = WorldArgs(vehicle=base, scene=scene, radar_outages=((24.0, 34.0),))
        with SimVehicle(world=world, speed_factor=SPEED, seed=5, home=(*HOME, 20.0)) as sim:
            vf = tmp_path / "vehicle.toml"
            vf.write_text(to_toml(avoidd_vehicle(load_vehicle(base), sim.world())),
                          encoding="utf-8")
            etc = write_config_dir(tmp_path, vf, sim.url, {"strip": STRIP})
            daemon = Daemon(load_config_dir(etc))
            events = Collector(daemon)
            async with daemon:
                await daemon.wait_up()
                assert sim.state()["t_sim"] < 24.0, "too slow to start before the outage"
                await wait_until(lambda: daemon.phase() is Phase.DEGRADED, 20.0, "degraded")
                status = await daemon.status()
                assert any(p.startswith("radar lost") for p in status["problems"]), status
                assert status["sensors"]["radar_ok"] is False
                with pytest.raises(CommandError) as refused:
                    await daemon.start("strip", "auto")
                assert "radar" in refused.value.message
                await wait_until(lambda: daemon.phase() is Phase.READY, 20.0, "ready again")
            await events.aclose()
            names = events.names()
            assert "daemon.sensor_lost" in names
            assert "daemon.degraded" in names
            assert names.index("daemon.sensor_back") > names.index("daemon.sensor_lost")

# ---------------------------------------------------------------------------------------------
# SprayRun's rtl and land against the simulated vehicle (no sensors: 10×)
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def sim10() -> Iterator[SimVehicle]:
    with SimVehicle(speed_factor=10.0, seed=7, home=(*HOME, 20.0),
                    params={"RTL_RETURN_ALT": 8.0, "RTL_DESCEND_ALT": 4.0}) as vehicle:
        yield vehicle


@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(90)
class TestOperatorEndings:
    async def _on_row_1(self, v: Vehicle, tmp_path: Path) -> tuple[SprayRun, asyncio.Task[Any]]:
        route = plan_spray_route(STRIP, VEHICLE)
        run = SprayRun(v, route, VEHICLE, field_cfg=STRIP, progress_path=tmp_path / "p.json",
                       time_scale=10.0)
        task = asyncio.create_task(run.run())
        start1 = route.items_on_row(1).start
        await wait_until(lambda: run.next_item > start1 + 1 or task.done(), 40.0, "row 1")
        assert not task.done()
        return run, task

    async def test_rtl_climbs_returns_and_lands(self, sim10: SimVehicle, tmp_path: Path) -> None:
        """rtl on row 1: the run ends ``rtl``, PX4 Return climbs to RTL_RETURN_ALT, flies home,
        lands and disarms (the simulator, as PX4's RtlDirect); the progress keeps row 0 done."""
        async with Vehicle.connect(sim10.url, timeout=20.0) as v:
            run, task = await self._on_row_1(v, tmp_path)
            run.rtl()
            result = await asyncio.wait_for(task, 10.0)
            assert result.state is RunState.RTL
            assert "rtl" in result.reason
            await sim10.wait_for_async(lambda s: s["nav_state"] == "AUTO_RTL", 2.0, "return")
            state = await sim10.wait_for_async(lambda s: -s["position_ned"][2] > 7.0, 20.0,
                                               "climbed to RTL_RETURN_ALT")
            assert state["actuators"][0] == -1.0
            state = await sim10.wait_for_async(lambda s: not s["armed"], 60.0, "disarmed")
            assert state["landed"]
            assert math.hypot(*state["position_ned"][:2]) < 2.5  # home
            saved = load_progress(tmp_path / "p.json")
            assert saved is not None
            assert saved.rows_completed == (0,)

    async def test_land_lands_where_it_is(self, sim10: SimVehicle, tmp_path: Path) -> None:
        """land on row 1: the run ends ``land``, PX4 lands there (not at home), pump off."""
        async with Vehicle.connect(sim10.url, timeout=20.0) as v:
            run, task = await self._on_row_1(v, tmp_path)
            where = sim10.state()["position_ned"]
            run.land()
            result = await asyncio.wait_for(task, 10.0)
            assert result.state is RunState.LAND
            state = await sim10.wait_for_async(lambda s: s["landed"], 40.0, "landed")
            assert state["nav_state"] == "AUTO_LAND"
            assert math.dist(where[:2], state["position_ned"][:2]) < 4.0
            assert state["actuators"][0] == -1.0
            with pytest.raises(Exception, match="not flying"):
                run.abort()


# ---------------------------------------------------------------------------------------------
# avoidd serve as a process
# ---------------------------------------------------------------------------------------------


def _log_events(path: Path, name: str) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        if line.startswith("{"):
            with_name = json.loads(line)
            if with_name.get("event") == name:
                out.append(with_name)
    return out


@pytest.mark.flight
@pytest.mark.timeout(120)
class TestServeProcess:
    def test_sigterm_mid_run_holds_and_exits_0(self, tmp_path: Path) -> None:
        """``avoidd serve`` with a run flying (started with ``avoidctl start``): SIGTERM →
        the run holds in the air, pump off, exit 0. (The operator flights, SIGKILL and
        SIGHUP: tests/test_operator_e2e.py.)"""
        with socket_dir() as sdir, world_sim(tmp_path, speed_factor=SPEED, seed=5,
                                             home=(*HOME, 20.0)) as (sim, vf):
            socket = sdir / "c.sock"
            etc = write_service_dir(tmp_path, vf, sim.url, {"strip": STRIP}, socket=socket,
                                    time_scale=SPEED, permitted_uids=[os.getuid()])
            log_path = tmp_path / "serve.log"
            env = {**os.environ, "PYTHONPATH": str(ROOT)}
            with log_path.open("wb") as out:
                proc = subprocess.Popen(serve_command(etc), env=env, stdout=out, stderr=out)
            try:
                ctl = [sys.executable, "-m", "avoidd.cli.ctl", "start", "strip", "--yes",
                       "--socket", str(socket)]
                deadline = time.monotonic() + 60.0
                while not log_events_ready(log_path):
                    assert proc.poll() is None, log_path.read_text()[-3000:]
                    assert time.monotonic() < deadline, "not ready"
                    time.sleep(0.2)
                started = subprocess.run(ctl, capture_output=True, text=True, env=env,
                                         timeout=60, check=False)
                assert started.returncode == 0, started.stderr
                sim.wait_for(lambda s: s["nav_state"] == "AUTO_MISSION", 30.0, "mission")
                proc.terminate()
                code = proc.wait(30)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            assert code == 0, log_path.read_text()[-3000:]
            (shutdown,) = _log_events(log_path, "run.shutdown")
            assert shutdown["action"] == "hold"
            state = sim.wait_for(lambda s: s["nav_state"] == "AUTO_LOITER", 2.0, "hold")
            assert state["landed_state"] == "IN_AIR"
            assert state["actuators"][0] == -1.0
            assert _log_events(log_path, "daemon.stopped")


def log_events_ready(path: Path) -> bool:
    return path.exists() and bool(_log_events(path, "daemon.ready"))
