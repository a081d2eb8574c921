"""avoidd.daemon (``avoidd serve``) and SprayRun's operator commands, against the simulated
world (its radar on a pty, its camera over MJPEG, the vehicle over MAVLink with the real MAVSDK).

Pure parts first (the config directory, the status numbers), then flights on a two-row strip at
3× with the Daemon's Controller methods called in-process (there is no socket on this branch),
then ``avoidd serve`` as a process for SIGKILL, SIGTERM and SIGHUP. The truth (modes, the
track, items reached) is the simulator's status file.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio

from avoidd.bench.flight import place, strip_field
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
from sitl.vehicle.harness import SimVehicle
from tests.conftest import ROOT, field_toml, world_sim

SPEED = 3.0
HOME = (32.1991944, 119.5026717)
VEHICLE = load_vehicle(ROOT / "configs" / "vehicle.toml")
#: Two 36 m rows at 2 m/s (≈ 35 s of wall time at 3× from take-off to landing).
STRIP = strip_field(*HOME, speed_mps=2.0, length_m=36.0, name="daemon strip")
#: The closed-loop tests' 60 m strip, for the pole on row 0 (detour ≈ 13 s of wall time in).
POLE_STRIP = strip_field(*HOME, speed_mps=2.0, length_m=60.0, name="pole strip")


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


@pytest_asyncio.fixture
async def ready_daemon(tmp_path: Path) -> AsyncIterator[tuple[Daemon, SimVehicle, Collector]]:
    """A ready daemon on the world (nothing in the way) with the strip as field ``strip``."""
    with world_sim(tmp_path, speed_factor=SPEED, seed=5, home=(*HOME, 20.0)) as (sim, vf):
        etc = write_config_dir(tmp_path, vf, sim.url, {"strip": STRIP})
        daemon = Daemon(load_config_dir(etc))
        events = Collector(daemon)
        async with daemon:
            await wait_until(lambda: daemon.phase() is Phase.READY, 40.0, "ready")
            yield daemon, sim, events
        await events.aclose()


async def finished(daemon: Daemon, timeout: float = 80.0) -> None:
    active = daemon.active
    assert active is not None
    assert active.task is not None
    await asyncio.wait_for(asyncio.wait({active.task}), timeout)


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

    async def test_start_flies_to_completion(
            self, ready_daemon: tuple[Daemon, SimVehicle, Collector]) -> None:
        """Start order logged; check; start → the run flies, a second start is refused (busy),
        an unknown field not found; done, both rows, landed; status and fields say so."""
        daemon, sim, events = ready_daemon
        names = events.names()
        order = ["daemon.configs_valid", "daemon.sensors_opened", "daemon.vehicle_connected",
                 "daemon.sensors_delivering", "daemon.ready"]
        assert [n for n in names if n in order] == order
        check = await daemon.check("strip")
        assert check["ok"], check["problems"]
        assert check["route"]["rows"] == 2
        assert check["vehicle"]["takeoff_distance_m"] < 2.0
        reply = await daemon.start("strip", "auto")
        assert reply["state"] != "preflight"
        with pytest.raises(CommandError) as busy:
            await daemon.start("strip", "fresh")
        assert busy.value.code is ErrorCode.BUSY
        with pytest.raises(CommandError) as missing:
            await daemon.start("nowhere", "auto")
        assert missing.value.code is ErrorCode.NOT_FOUND
        await wait_until(lambda: (daemon.status_now()["run"] or {}).get("row") == 0, 30.0,
                         "spraying row 0")
        status = await daemon.status()
        run = status["run"]
        assert run is not None
        assert run["speed_mps"] is not None
        assert run["alt_m"] is not None
        await finished(daemon)
        status = await daemon.status()
        run = status["run"]
        assert run is not None
        assert (run["state"], run["rows_completed"]) == ("done", [0, 1])
        assert run["sprayed_m2"] == pytest.approx(run["area_m2"], rel=0.01)
        assert status["interrupted"] == []
        (entry,) = await daemon.fields()
        assert entry["progress"] == "done"
        await sim.wait_for_async(lambda s: not s["armed"], 10.0, "disarmed")
        states = [e["state"] for e in events.events("run.state")]
        assert states[-2:] == ["landing", "done"]
        assert events.events("run.row_completed")
        assert any(line["type"] == "status" for line in events.lines)

    async def test_pause_holds_and_resume_completes(
            self, ready_daemon: tuple[Daemon, SimVehicle, Collector]) -> None:
        """Pause on row 0: PX4 Hold, hovering, pump off, status paused; resume: the mission
        goes on at the next item and the run completes both rows."""
        daemon, sim, events = ready_daemon
        await daemon.start("strip", "auto")
        await wait_until(lambda: (daemon.status_now()["run"] or {}).get("row") == 0, 30.0,
                         "spraying row 0")
        await asyncio.sleep(1.0)
        reply = await daemon.pause()
        assert reply["action"] == "holding"
        state = await sim.wait_for_async(lambda s: s["nav_state"] == "AUTO_LOITER", 2.0, "hold")
        assert state["landed_state"] == "IN_AIR"
        await asyncio.sleep(2.5)  # 7.5 s simulated: braked to a stop (PX4's slow tail)
        first = sim.state()["position_ned"]
        await asyncio.sleep(1.0)
        later = sim.state()
        assert math.dist(first[:2], later["position_ned"][:2]) < 0.6  # hovering
        assert later["nav_state"] == "AUTO_LOITER"
        assert later["actuators"][0] == -1.0  # pump off
        assert daemon.status_now()["run"]["state"] == "paused"  # type: ignore[index]
        with pytest.raises(CommandError):
            await daemon.start("strip", "fresh")
        reply = await daemon.resume()
        assert reply["action"] == "resuming the mission"
        await sim.wait_for_async(lambda s: s["nav_state"] == "AUTO_MISSION", 2.0, "mission")
        await finished(daemon)
        active = daemon.active
        assert active is not None
        assert active.result is not None
        assert active.result.state is RunState.DONE
        assert active.result.rows_completed == [0, 1]
        assert len(active.result.metrics["pauses"]) == 1
        states = [e["state"] for e in events.events("run.state")]
        assert states[states.index("paused") + 1] == "mission"

    async def test_abort_during_a_detour_holds_at_once(self, tmp_path: Path) -> None:
        """A pole on row 0, found by the sensors: during the detour (offboard) abort → PX4 Hold
        within a second of wall time, the run ends held "aborted by the operator", the
        progress kept (status: interrupted); then land, without a run, lands it."""
        route = plan_spray_route(POLE_STRIP, VEHICLE)
        (pole,) = place(route, ((25.0, 0.0, 0.3),))
        scene = ('kind = "scene"\nname = "pole"\n[[pole]]\nname = "pole"\n'
                 f"north_m = {pole.north}\neast_m = {pole.east}\ndiameter_m = 0.3\n")
        with world_sim(tmp_path, scene_text=scene, speed_factor=SPEED, seed=3,
                       home=(*HOME, 20.0)) as (sim, vf):
            etc = write_config_dir(tmp_path, vf, sim.url, {"poles": POLE_STRIP})
            async with Daemon(load_config_dir(etc)) as daemon:
                await wait_until(lambda: daemon.phase() is Phase.READY, 40.0, "ready")
                await daemon.start("poles", "auto")
                await wait_until(lambda: daemon.status_now()["run"]["detour"] is not None  # type: ignore[index]
                                 and sim.state()["nav_state"] == "OFFBOARD", 60.0,
                                 "the detour in offboard")
                status = daemon.status_now()
                assert status["run"] is not None
                assert status["run"]["obstacles"]
                loop = asyncio.get_running_loop()
                t0 = loop.time()
                reply = await daemon.abort()
                await sim.wait_for_async(lambda s: s["nav_state"] == "AUTO_LOITER", 1.0, "hold")
                assert loop.time() - t0 < 1.0 + 0.2  # the status file trails by ≤ 0.1 s
                assert reply["state"] == "held"
                assert reply["action"] == "aborted by the operator"
                active = daemon.active
                assert active is not None
                assert active.result is not None
                assert active.result.state is RunState.HELD
                status = await daemon.status()
                (interrupted,) = status["interrupted"]
                assert interrupted["summary"] == "field poles: interrupted at row 1 of 2"
                saved = load_progress(daemon.progress_path("poles"))
                assert saved is not None
                assert 0 < saved.next_item < saved.items_total
                await asyncio.sleep(0.5)  # 1.5 s simulated: no offboard failsafe, still Hold
                assert sim.state()["nav_state"] == "AUTO_LOITER"
                assert not [e for e in sim.events("failsafe") if e["reason"] == "offboard_loss"]
                landing = await daemon.land()
                assert landing["action"] == "pump off, PX4 Land"
                await sim.wait_for_async(lambda s: s["landed"], 30.0, "landed")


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


async def _serve_process(etc: Path, field: str, mode: str, log_path: Path
                         ) -> asyncio.subprocess.Process:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with log_path.open("wb") as out:
        return await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tests.daemon_harness", str(etc), field, mode, cwd=ROOT,
            env=env, stdout=out, stderr=out)


@pytest.mark.flight
@pytest.mark.asyncio
@pytest.mark.timeout(170)
class TestServeProcess:
    async def test_sigkill_mid_run_then_resume_only_when_told(self, tmp_path: Path) -> None:
        """SIGKILL after row 0: a new daemon reports "interrupted at row 2 of 2", refuses a
        plain start, and ``start resume`` sprays row 1 only, from the air (no take-off)."""
        route = plan_spray_route(STRIP, VEHICLE)
        row0_end = route.items_on_row(0).stop - 1
        with world_sim(tmp_path, speed_factor=SPEED, seed=5, home=(*HOME, 20.0)) as (sim, vf):
            etc = write_config_dir(tmp_path, vf, sim.url, {"strip": STRIP})
            progress = tmp_path / "state" / "progress" / "strip.json"
            proc = await _serve_process(etc, "strip", "auto", tmp_path / "serve.log")
            try:
                loop = asyncio.get_running_loop()
                deadline = loop.time() + 60.0
                while True:
                    saved = load_progress(progress) if progress.exists() else None
                    if saved is not None and saved.next_item > row0_end + 1:
                        break
                    assert proc.returncode is None, (tmp_path / "serve.log").read_text()[-3000:]
                    assert loop.time() < deadline, "row 0 not completed"
                    await asyncio.sleep(0.05)
                proc.kill()
                await proc.wait()
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            assert sim.state()["landed_state"] == "IN_AIR"
            daemon = Daemon(load_config_dir(etc))
            events = Collector(daemon)
            async with daemon:
                status = await daemon.status()
                (interrupted,) = status["interrupted"]
                assert interrupted["summary"] == "field strip: interrupted at row 2 of 2"
                await wait_until(lambda: daemon.phase() is Phase.READY, 40.0, "ready")
                with pytest.raises(CommandError) as refused:
                    await daemon.start("strip", "auto")
                assert refused.value.code is ErrorCode.REFUSED
                assert "--resume" in refused.value.message
                assert "interrupted at row 2 of 2" in refused.value.message
                reply = await daemon.start("strip", "resume")
                assert reply["rows_completed"] == [0]
                await finished(daemon)
                active = daemon.active
                assert active is not None
                assert active.result is not None
                assert active.result.state is RunState.DONE, active.result.reason
                assert active.result.rows_completed == [0, 1]
                assert (await daemon.status())["interrupted"] == []
            await events.aclose()
            states = [e["state"] for e in events.events("run.state")]
            assert "takeoff" not in states  # resumed in the air
            assert events.events("run.progress_resumed")

    async def test_sighup_refused_during_a_run_and_sigterm_holds(self, tmp_path: Path) -> None:
        """SIGHUP mid-run: refused and logged; SIGTERM: Hold in the air, pump off, exit 0.
        SIGHUP with no run: the field files are re-read and a new one is reported."""
        with world_sim(tmp_path, speed_factor=SPEED, seed=5, home=(*HOME, 20.0)) as (sim, vf):
            etc = write_config_dir(tmp_path, vf, sim.url, {"strip": STRIP})
            log_path = tmp_path / "serve.log"
            proc = await _serve_process(etc, "strip", "auto", log_path)
            try:
                await wait_until(lambda: bool(_log_events(log_path, "harness.started")), 60.0,
                                 "the run started")
                await wait_until(lambda: sim.state()["nav_state"] == "AUTO_MISSION", 30.0,
                                 "mission")
                proc.send_signal(signal.SIGHUP)
                await wait_until(lambda: bool(_log_events(log_path, "daemon.reload_refused")),
                                 5.0, "reload refused")
                proc.terminate()
                code = await asyncio.wait_for(proc.wait(), 30.0)
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            assert code == 0, log_path.read_text()[-3000:]
            (shutdown,) = _log_events(log_path, "run.shutdown")
            assert shutdown["action"] == "hold"
            state = await sim.wait_for_async(lambda s: s["nav_state"] == "AUTO_LOITER", 2.0,
                                             "hold")
            assert state["landed_state"] == "IN_AIR"
            assert state["actuators"][0] == -1.0
            assert _log_events(log_path, "daemon.stopped")

            # No run: SIGHUP re-reads the fields (a new file appears), SIGTERM holds too.
            log2 = tmp_path / "serve2.log"
            proc = await _serve_process(etc, "nowhere", "auto", log2)
            try:
                await wait_until(lambda: bool(_log_events(log2, "harness.refused")), 60.0,
                                 "ready (the harness' start refused)")
                (etc / "fields" / "second.toml").write_text(
                    to_toml(STRIP.model_copy(update={"name": "second"})), encoding="utf-8")
                proc.send_signal(signal.SIGHUP)
                await wait_until(lambda: bool(_log_events(log2, "daemon.fields_reloaded")), 5.0,
                                 "reloaded")
                proc.terminate()
                code = await asyncio.wait_for(proc.wait(), 30.0)
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
            assert code == 0
            (reloaded,) = _log_events(log2, "daemon.fields_reloaded")
            assert reloaded["added"] == ["second"]
            (held,) = _log_events(log2, "daemon.hold")
            assert held["reason"] == "shutdown"
