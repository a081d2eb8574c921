"""Start the simulator as a subprocess for a test, wait until it is ready, always stop it.

::

    with SimVehicle(speed_factor=10, seed=1) as sim:   # listening and ready on return
        async with Vehicle.connect(sim.url) as v: ...
        assert sim.state()["armed"] is False

* The simulator binds port 0, so the kernel picks a free port and there is no race between
  choosing a port and binding it; the port is read back from the status file.
* No orphans: the child is started with ``--exit-on-stdin-eof`` and a pipe on stdin, so it exits
  on its own when this process dies however it dies (even SIGKILL closes the pipe);
  :meth:`SimVehicle.stop` (also on ``__exit__`` and at interpreter exit) sends SIGTERM, waits,
  and SIGKILLs after ``stop_timeout``.
* Ground truth comes from the status file the simulator rewrites ~10×/s: :meth:`state`,
  :meth:`events`, :meth:`wait_for` / :meth:`wait_for_async` (the latter never blocks the
  event loop) and :meth:`events_async`. The file trails MAVLink by up to 0.1 s of wall time
  (1 s simulated at 10×), so wait for what you expect rather than read it once.
* With ``world=WorldArgs(vehicle=..., scene=...)`` the simulator runs the world's sensors
  (``--scene``): the radar's pty link is ``radar`` in the harness's temporary directory and
  :meth:`SimVehicle.world` returns the status file's ``"world"`` entry (radar link, camera URL
  and ``[camera]`` table for avoidd, obstacle truth, sensor counters)::

      with SimVehicle(speed_factor=3, world=WorldArgs(VEHICLE, SCENE)) as sim:
          world = sim.world()
          reader = RadarReader(world["radar_link"], "ti-mmwave")
"""

from __future__ import annotations

import asyncio
import atexit
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[2]
POLL_S = 0.02

State = dict[str, Any]


class SimulatorError(RuntimeError):
    """The simulator did not start, or a wait on its state timed out."""


@dataclass(frozen=True, slots=True)
class WorldArgs:
    """The world's sensors in the simulator (``python -m sitl.vehicle --scene``): the avoidd
    vehicle file, the scene file, the camera on or off and its size, outages as
    ``(start_s, end_s)`` of simulated time, and an optional track CSV."""

    vehicle: Path
    scene: Path
    camera: bool = True
    camera_size: tuple[int, int] = (480, 270)
    radar_outages: Sequence[tuple[float, float]] = ()
    camera_outages: Sequence[tuple[float, float]] = ()
    track: Path | None = None

    def cli(self) -> list[str]:
        """The simulator's command-line options for this world."""
        args = ["--vehicle", str(self.vehicle), "--scene", str(self.scene)]
        if self.camera:
            args += ["--camera-size", f"{self.camera_size[0]}x{self.camera_size[1]}"]
        else:
            args.append("--no-camera")
        args += [f"--radar-outage={s}:{e}" for s, e in self.radar_outages]
        args += [f"--camera-outage={s}:{e}" for s, e in self.camera_outages]
        if self.track is not None:
            args += ["--track", str(self.track)]
        return args


class SimVehicle:
    """One simulator process (see the module docstring)."""

    def __init__(self, *, speed_factor: float = 1.0, seed: int = 0,
                 home: tuple[float, float, float] | None = None,
                 params: Mapping[str, float] | None = None,
                 obstacles: Iterable[tuple[float, float, float]] = (),
                 extra_args: Sequence[str] = (), world: WorldArgs | None = None,
                 wait_ready: bool = True,
                 ready_timeout: float = 30.0, stop_timeout: float = 5.0) -> None:
        self.speed_factor = speed_factor
        self._args = ["--port", "0", "--speed-factor", str(speed_factor), "--seed", str(seed)]
        if home is not None:
            self._args += ["--home", ",".join(str(v) for v in home)]
        for name, value in (params or {}).items():
            self._args += ["--param", f"{name}={value}"]
        for north, east, radius in obstacles:
            self._args.append(f"--obstacle={north},{east},{radius}")  # "=": north may be negative
        if world is not None:
            self._args += world.cli()
        self._args += list(extra_args)
        self._wait_ready = wait_ready
        self._ready_timeout = ready_timeout
        self._stop_timeout = stop_timeout
        self._dir: tempfile.TemporaryDirectory[str] | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self.port = 0
        self.returncode: int | None = None

    @property
    def url(self) -> str:
        """The MAVSDK connection URL of this simulator."""
        return f"udpout://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int:
        if self._proc is None:
            msg = "simulator not started"
            raise SimulatorError(msg)
        return self._proc.pid

    @property
    def status_path(self) -> Path:
        if self._dir is None:
            msg = "simulator not started"
            raise SimulatorError(msg)
        return Path(self._dir.name) / "status.json"

    # -- lifecycle ----------------------------------------------------------------------------

    def start(self) -> SimVehicle:
        """Start the process; wait until it listens and (``wait_ready``) its position is valid."""
        if self._proc is not None:
            msg = "simulator already started"
            raise SimulatorError(msg)
        self._dir = tempfile.TemporaryDirectory(prefix="avoidd-sim-")
        root = Path(self._dir.name)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT),
                                                          env.get("PYTHONPATH")]))
        cmd = [sys.executable, "-m", "sitl.vehicle", *self._args,
               "--status", str(self.status_path), "--exit-on-stdin-eof"]
        with (root / "stdout.log").open("wb") as out, (root / "stderr.log").open("wb") as err:
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=out, stderr=err,
                                          cwd=REPO_ROOT, env=env)
        atexit.register(self.stop)
        try:
            state = self.wait_for(
                lambda s: bool(s.get("ready")) or (not self._wait_ready and "port" in s),
                self._ready_timeout, "simulator ready" if self._wait_ready else "listening")
        except BaseException:
            self.stop()
            raise
        self.port = int(state["port"])
        return self

    def stop(self) -> int | None:
        """Terminate the process (SIGTERM, then SIGKILL); returns its exit code. Idempotent."""
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(self._stop_timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc is not None:
            self.returncode = proc.returncode
            if proc.stdin is not None:
                proc.stdin.close()
        return self.returncode

    def cleanup(self) -> None:
        """Stop and delete the temporary directory (status file and logs)."""
        self.stop()
        if self._dir is not None:
            self._dir.cleanup()
            self._dir = None

    def __enter__(self) -> SimVehicle:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.cleanup()

    # -- ground truth -------------------------------------------------------------------------

    def state(self) -> State:
        """The latest status written by the simulator; SimulatorError if it has died."""
        try:
            data: State = json.loads(self.status_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            data = {}
        if self._proc is not None and self._proc.poll() is not None and not data.get("final"):
            msg = f"simulator exited with {self._proc.returncode}: {self.log_tail()}"
            raise SimulatorError(msg)
        return data

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        """The simulator's event log (the last 500 events), optionally of one kind."""
        events: list[dict[str, Any]] = self.state().get("events", [])
        return [e for e in events if kind is None or e["kind"] == kind]

    def wait_for(self, predicate: Callable[[State], bool], timeout: float, what: str) -> State:
        """Poll the status until ``predicate`` holds (blocking; for fixtures, not for tests)."""
        deadline = time.monotonic() + timeout
        while True:
            state = self.state()
            if state and predicate(state):
                return state
            if time.monotonic() >= deadline:
                raise SimulatorError(f"timed out after {timeout} s waiting for {what}; "
                                     f"state: {_brief(state)}; {self.log_tail()}")
            time.sleep(POLL_S)

    def world(self, timeout: float = 10.0) -> dict[str, Any]:
        """The status file's ``"world"`` entry (waiting until it is there: it is in the first
        status the simulator writes; SimulatorError when it never comes)."""
        world: dict[str, Any] = self.wait_for(lambda s: "world" in s, timeout,
                                              "the world entry")["world"]
        return world

    async def wait_for_async(self, predicate: Callable[[State], bool], timeout: float,
                             what: str) -> State:
        """:meth:`wait_for` for coroutines: polls with ``asyncio.sleep``."""
        deadline = time.monotonic() + timeout
        while True:
            state = self.state()
            if state and predicate(state):
                return state
            if time.monotonic() >= deadline:
                raise SimulatorError(f"timed out after {timeout} s waiting for {what}; "
                                     f"state: {_brief(state)}")
            await asyncio.sleep(POLL_S)

    async def events_async(self, kind: str, *, at_least: int = 1,
                           timeout: float = 3.0) -> list[dict[str, Any]]:
        """The events of ``kind`` once there are ``at_least`` of them in the status file.

        The status file trails MAVLink by up to 0.1 s of wall time: a test that has just seen
        something over MAVSDK waits here rather than reading :meth:`events` at once.
        """
        state = await self.wait_for_async(
            lambda s: sum(e["kind"] == kind for e in s.get("events", [])) >= at_least,
            timeout, f"{at_least} {kind!r} event(s)")
        return [e for e in state["events"] if e["kind"] == kind]

    def log_tail(self, lines: int = 20) -> str:
        if self._dir is None:
            return ""
        path = Path(self._dir.name) / "stderr.log"
        text = path.read_text(errors="replace") if path.exists() else ""
        return "stderr: " + " | ".join(text.splitlines()[-lines:])


def _brief(state: State) -> str:
    keys = ("t_sim", "ready", "armed", "nav_state", "landed", "position_ned", "failsafe")
    return ", ".join(f"{k}={state.get(k)}" for k in keys)
