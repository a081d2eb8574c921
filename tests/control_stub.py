"""A Controller for the control socket's tests (``test_control_server``, ``test_avoidctl``)."""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import copy
import os
import shutil
import tempfile
import threading
from collections.abc import Callable, Coroutine, Iterator
from pathlib import Path
from typing import Any, TypeVar

from avoidd.config import load_field, load_vehicle
from avoidd.control.api import (
    SUBSCRIBER_QUEUE,
    CommandError,
    ErrorCode,
    EventBus,
    InterruptedRun,
    LinkStatus,
    RunStatus,
    SensorStatus,
    StartMode,
    Status,
    Subscription,
)
from avoidd.control.server import ControlServer
from avoidd.flight.spray_run import plan_spray_route

T = TypeVar("T")

ROOT = Path(__file__).resolve().parent.parent
FIELD_FILE = ROOT / "configs" / "fields" / "jiangsu-test-field.toml"
FIELD = FIELD_FILE.stem


@contextlib.contextmanager
def socket_dir() -> Iterator[Path]:
    """A short directory for sockets: ``sun_path`` holds 107 bytes and pytest's tmp_path
    for a long test name is longer."""
    folder = Path(tempfile.mkdtemp(prefix="avs-", dir="/tmp"))
    os.chmod(folder, 0o755)     # tests that connect as another user must reach the socket
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


class StubController:
    """Stands in for the daemon (:mod:`avoidd.daemon`) in the socket-layer tests only.

    It keeps real state: the real Jiangsu field file planned into its real route
    (:func:`plan_spray_route` with ``configs/vehicle.toml``), a run that advances item by item
    when the test calls :meth:`advance`, pause/resume/abort/rtl/land with the daemon's
    refusals (no run, a run in progress, nothing to resume), obstacles and detours; it
    publishes events and status snapshots on a real :class:`EventBus`. It does not fly:
    the daemon's own end-to-end tests against the simulated vehicle come separately.

    ``calls`` records every command that reached it, so a test can tell a refusal by the
    server (never reached) from one by the controller. ``fail`` makes the next call raise
    a plain exception, as a bug would.
    """

    def __init__(self, *, queue: int = SUBSCRIBER_QUEUE) -> None:
        self.bus = EventBus()
        self.queue = queue
        field = load_field(FIELD_FILE)
        self.field = field
        self.route = plan_spray_route(field, load_vehicle(ROOT / "configs" / "vehicle.toml"))
        self.calls: list[tuple[Any, ...]] = []
        self.fail: Exception | None = None
        self.delay_s = 0.0
        self.link = LinkStatus(connected=True, armed=False, in_air=False, mode="HOLD",
                               battery_percent=96.0)
        self.sensors = SensorStatus(radar_ok=True, camera_ok=True, blind=None)
        self.run: RunStatus | None = None
        self.interrupted: list[InterruptedRun] = []

    # -- the Controller protocol --

    def _enter(self, call: tuple[Any, ...]) -> None:
        self.calls.append(call)
        if self.fail is not None:
            err, self.fail = self.fail, None
            raise err

    async def status(self) -> Status:
        self._enter(("status",))
        if self.delay_s:
            await asyncio.sleep(self.delay_s)
        return self.snapshot()

    def snapshot(self) -> Status:
        problems = [] if self.link["connected"] else ["no vehicle link"]
        # A deep copy: the bus holds it until each subscriber's connection writes it.
        return copy.deepcopy(Status(
            daemon="ready" if not problems else "degraded", problems=problems, link=self.link,
            sensors=self.sensors, run=self.run, interrupted=self.interrupted))

    async def fields(self) -> list[dict[str, Any]]:
        self._enter(("fields",))
        progress = self.interrupted[0] if self.interrupted else None
        return [{"name": FIELD, "file": str(FIELD_FILE), "rows": len(self.route.rows),
                 "area_m2": self.route.area_covered_m2, "progress": progress}]

    def _known(self, field: str) -> None:
        if field != FIELD:
            raise CommandError(ErrorCode.NOT_FOUND, f"no field {field!r}; known: {FIELD}")

    async def check(self, field: str) -> dict[str, Any]:
        self._enter(("check", field))
        self._known(field)
        return self._check()

    def _check(self) -> dict[str, Any]:
        problems = []
        if not self.link["connected"]:
            problems.append("vehicle: not connected")
        if not self.sensors["radar_ok"]:
            problems.append("sensors: radar not delivering")
        route = self.route
        return {"ok": not problems, "problems": problems,
                "route": {"rows": len(route.rows), "spray_length_m": route.spray_length_m,
                          "area_m2": route.area_covered_m2,
                          "expected_time_s": (route.spray_length_m + route.transit_length_m)
                          / self.field.speed_mps,
                          "exclusion_zones": len(self.field.exclusion_zones)},
                "progress": self.interrupted[0] if self.interrupted else None}

    def _active(self) -> RunStatus:
        if self.run is None or self.run["state"] in {"done", "held", "stopped"}:
            raise CommandError(ErrorCode.REFUSED, "no run in progress")
        return self.run

    async def start(self, field: str, mode: StartMode) -> dict[str, Any]:
        self._enter(("start", field, mode))
        self._known(field)
        if self.run is not None and self.run["state"] not in {"done", "held", "stopped"}:
            raise CommandError(ErrorCode.BUSY, f"a run of {self.run['field']} is in progress")
        check = self._check()
        if not check["ok"]:
            raise CommandError(ErrorCode.REFUSED, "preflight: " + "; ".join(check["problems"]))
        resume = self.interrupted[0] if self.interrupted and mode != "fresh" else None
        if mode == "resume" and resume is None:
            raise CommandError(ErrorCode.REFUSED, f"field {field}: nothing to resume")
        self.interrupted = []
        self.run = RunStatus(
            field=field, state="mission", row=None, rows_total=len(self.route.rows),
            rows_completed=list(resume["rows_completed"]) if resume else [],
            next_item=resume["next_item"] if resume else 0, items_total=len(self.route.items),
            sprayed_m2=0.0, area_m2=self.route.area_covered_m2, speed_mps=0.0, alt_m=0.0,
            obstacles=[], detour=None, detours_flown=0, reason="")
        self.link["armed"] = self.link["in_air"] = True
        self.link["mode"] = "MISSION"
        self._state("mission", "preflight")
        return {"message": f"run of {field} started at item {self.run['next_item']}"}

    def _state(self, state: str, previous: str, **info: Any) -> None:
        assert self.run is not None
        self.run["state"] = state
        self.bus.event("run.state", state=state, previous=previous, **info)
        self.bus.status(self.snapshot())

    async def pause(self) -> dict[str, Any]:
        self._enter(("pause",))
        run = self._active()
        previous = run["state"]
        self.link["mode"] = "HOLD"
        self._state("paused", previous)
        return {"state": "paused"}

    async def resume(self) -> dict[str, Any]:
        self._enter(("resume",))
        run = self._active()
        if run["state"] != "paused":
            raise CommandError(ErrorCode.REFUSED, f"the run is {run['state']}, not paused")
        self.link["mode"] = "MISSION"
        self._state("mission", "paused")
        return {"state": "mission"}

    async def _end(self, state: str, reason: str, mode: str) -> dict[str, Any]:
        run = self._active()
        run["reason"] = reason
        run["detour"] = None
        self.link["mode"] = mode
        self._state(state, run["state"])
        return {"state": state}

    async def abort(self) -> dict[str, Any]:
        self._enter(("abort",))
        return await self._end("held", "aborted by the operator", "HOLD")

    async def rtl(self) -> dict[str, Any]:
        self._enter(("rtl",))
        return await self._end("stopped", "return to launch by the operator", "RETURN_TO_LAUNCH")

    async def land(self) -> dict[str, Any]:
        self._enter(("land",))
        return await self._end("stopped", "landing by the operator", "LAND")

    def subscribe(self) -> Subscription:
        self.calls.append(("subscribe",))
        return self.bus.subscribe(self.queue)

    # -- what the run would do --

    def advance(self, items: int = 1) -> None:
        """The vehicle reaches the next ``items`` route items (a status snapshot follows)."""
        run = self.run
        assert run is not None
        for _ in range(items):
            if run["next_item"] >= run["items_total"]:
                break
            item = self.route.items[run["next_item"]]
            if run["row"] is not None and item.row_index != run["row"]:
                run["rows_completed"].append(run["row"])
                self.bus.event("run.row_completed", row=run["row"])
            run["row"] = item.row_index
            run["next_item"] += 1
        fraction = run["next_item"] / run["items_total"]
        run["sprayed_m2"] = round(run["area_m2"] * fraction, 1)
        run["speed_mps"], run["alt_m"] = self.field.speed_mps, self.field.spray_altitude_m
        if run["next_item"] >= run["items_total"]:
            run["row"] = None
            self._state("done", run["state"])
        else:
            self.bus.status(self.snapshot())

    def obstacle(self, north: float, east: float, width: float = 0.4) -> int:
        run = self.run
        assert run is not None
        index = len(run["obstacles"])
        run["obstacles"].append({"index": index, "north": north, "east": east, "width_m": width})
        self.bus.event("run.obstacle_reported", index=index, north=north, east=east,
                       width=width)
        self.bus.event("run.obstacle_ahead", obstacle=index, row=run["row"],
                       surface_ahead_m=9.5)
        return index

    def detour(self, obstacles: list[int]) -> None:
        run = self.run
        assert run is not None
        run["detour"] = {"obstacles": obstacles, "start": "motion"}
        self.bus.event("avoid.planned", row=run["row"], waypoints=5, length_m=14.2)
        self._state("avoiding", "mission")

    def rejoin(self) -> None:
        run = self.run
        assert run is not None
        run["detour"] = None
        run["detours_flown"] += 1
        self.bus.event("avoid.rejoined", outcome="flown")
        self._state("mission", "avoiding")

    def lose_camera(self, reason: str = "camera lost") -> None:
        self.sensors["camera_ok"] = False
        self.sensors["blind"] = reason
        self.bus.event("sensing.camera_lost", reason=reason)
        self.bus.status(self.snapshot())


class ServerThread:
    """A :class:`ControlServer` with a :class:`StubController` on an event loop of its own
    thread, for tests that run ``avoidctl`` (which runs its own ``asyncio.run``) in the
    test's thread or in a terminal. :meth:`call` runs a function in the loop's thread."""

    def __init__(self, path: Path, **options: Any) -> None:
        self.path = path
        self.stub: StubController
        self._options = options
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="control-server",
                                        daemon=True)
        self.server: ControlServer

    def __enter__(self) -> ServerThread:
        self._thread.start()
        self.run(self._start())
        return self

    async def _start(self) -> None:
        self.stub = StubController()
        self.server = ControlServer(self.stub, path=self.path, **self._options)
        await self.server.start()

    def run(self, coro: Coroutine[Any, Any, T], timeout: float = 10.0) -> T:
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout)

    def call(self, fn: Callable[[], T]) -> T:
        async def wrapper() -> T:
            return fn()
        return self.run(wrapper())

    def later(self, coro: Coroutine[Any, Any, Any]) -> concurrent.futures.Future[Any]:
        """Run ``coro`` in the loop without waiting for it."""
        return asyncio.run_coroutine_threadsafe(coro, self._loop)

    def __exit__(self, *exc: object) -> None:
        try:
            self.run(self.server.aclose())
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(10)
            self._loop.close()


async def until_subscribed(stub: StubController, timeout: float = 10.0) -> None:
    """Wait (polling) until a client has subscribed to ``stub``'s bus."""
    for _ in range(int(timeout / 0.01)):
        if stub.bus.subscribers:
            return
        await asyncio.sleep(0.01)
    msg = "nobody subscribed"
    raise TimeoutError(msg)
