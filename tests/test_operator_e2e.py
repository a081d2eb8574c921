"""The operator's avoidd end to end: ``avoidd serve`` as a process on the simulated world (its
radar on a pty, its camera over MJPEG, the vehicle over MAVLink with the real MAVSDK, a pole on
row 0 of a two-row strip: :mod:`sitl.operator`), driven by ``avoidctl`` processes over the
control socket, under a real ``NOTIFY_SOCKET``. The truth (PX4 modes, position, pump) is the
simulator's status file.

Two flights, each carrying as many checks as it honestly can (the suite's wall time):

* :class:`TestOperatorFlight`: READY after the start order, ``avoidctl start`` → the run flies
  (``avoidctl watch`` in line mode and, with tmux, on an 80-column screen) → bad input and a
  refused user while it flies → the detour round the pole → ``pause`` (PX4 Hold) → ``resume``
  → done; STATUS= and WATCHDOG= all along; SIGHUP (RELOADING, READY); the process stopped
  (SIGSTOP: to systemd exactly a wedged event loop) → no pings; SIGTERM → STOPPING, exit 0.
* :class:`TestAbortKillResume`: ``abort`` in the detour → Hold; ``start --resume`` from the
  air; SIGKILL mid-run on row 1; a new daemon reports "interrupted at row 2 of 2", ``abort``
  holds the vehicle it finds flying, ``start`` is refused, ``start --resume`` completes.

Commands whose moment matters (pause, abort) are run by a *primed* avoidctl: a process that
has imported :func:`avoidd.cli.ctl.main` and runs it when the test writes a line to its stdin,
so the 1–2 s of interpreter start-up on this machine do not fall inside a 4 s detour.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from avoidd.control.api import MAX_LINE_BYTES
from avoidd.control.client import ControlClient
from sitl.operator import FIELD_STEM, pole_field, pole_world, serve_command, write_service_dir
from tests.conftest import ROOT
from tests.control_stub import socket_dir
from tests.notify_socket import NotifyReceiver
from tests.tmux_pane import Pane, pane_env

TIME_SCALE = 3.0
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
CTL = [sys.executable, "-m", "avoidd.cli.ctl"]
#: avoidctl as another user: root's interpreter is not theirs to run (/root is 0700), so the
#: system one with the project's virtualenv on the path (the same 3.11 ABI).
SITE = Path(sys.prefix) / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" \
    / "site-packages"
NOBODY = 65534
WATCHDOG_USEC = 2_000_000


def wait_until(predicate: Callable[[], Any], timeout: float, what: str,
               period: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout
    while not (value := predicate()):
        assert time.monotonic() < deadline, f"timed out ({timeout:g} s) waiting for {what}"
        time.sleep(period)
    return value


def ctl(socket: Path, *args: str, timeout: float = 90.0) -> subprocess.CompletedProcess[str]:
    """``avoidctl ARGS --socket SOCKET`` as a process."""
    return subprocess.run([*CTL, *args, "--socket", str(socket)], capture_output=True,
                          text=True, env=ENV, timeout=timeout, check=False)


class Primed:
    """An avoidctl process that has imported its main and runs ``ARGS`` on :meth:`go`."""

    def __init__(self, socket: Path, *args: str) -> None:
        code = ("import sys; from avoidd.cli.ctl import main; print('primed', flush=True); "
                "sys.stdin.readline(); sys.exit(main(sys.argv[1:]))")
        self.proc = subprocess.Popen([sys.executable, "-c", code, *args, "--socket", str(socket)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=ENV)
        assert self.proc.stdout is not None
        assert self.proc.stdout.readline().strip() == "primed"

    def go(self, timeout: float = 30.0) -> tuple[int, str, str]:
        out, err = self.proc.communicate("\n", timeout=timeout)
        return self.proc.returncode, out, err


def status(socket: Path) -> dict[str, Any]:
    """The daemon's status over the control socket (for polling; avoidctl is for commands)."""
    async def ask() -> dict[str, Any]:
        async with await ControlClient.connect(socket) as client:
            return (await client.request("status"))["status"]  # type: ignore[no-any-return]
    return asyncio.run(ask())


def request(socket: Path, cmd: str, **args: Any) -> dict[str, Any]:
    async def ask() -> dict[str, Any]:
        async with await ControlClient.connect(socket) as client:
            return await client.request(cmd, **args)
    return asyncio.run(ask())


def run_of(socket: Path) -> dict[str, Any]:
    return status(socket)["run"] or {}


def raw_exchange(socket: Path, data: bytes, *, read: bool = True) -> list[dict[str, Any]]:
    """Send ``data`` on a new connection; the first reply line (or none: the daemon closed, or
    3 s passed). ``read=False``: close at once after sending."""
    import socket as sockets

    with sockets.socket(sockets.AF_UNIX, sockets.SOCK_STREAM) as s:
        s.connect(str(socket))
        s.sendall(data)
        if not read:
            return []
        s.settimeout(3.0)
        buf = b""
        try:
            while b"\n" not in buf and (chunk := s.recv(65536)):
                buf += chunk
        except (TimeoutError, ConnectionResetError):
            pass
    return [json.loads(line) for line in buf.splitlines()[:1] if line.strip()]


def log_events(path: Path, name: str) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        if line.startswith("{"):
            event = json.loads(line)
            if event.get("event") == name:
                out.append(event)
    return out


class Serve:
    """``avoidd serve --config-dir ETC`` as a process, its JSON log in ``log``."""

    def __init__(self, etc: Path, log: Path, env: dict[str, str] | None = None) -> None:
        self.log = log
        with log.open("ab") as out:
            self.proc = subprocess.Popen(serve_command(etc), env={**ENV, **(env or {})},
                                         stdout=out, stderr=out, cwd=ROOT)

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-4000:]

    def wait_ready(self, socket: Path, timeout: float = 60.0) -> None:
        def ready() -> bool:
            assert self.proc.poll() is None, self.tail()
            try:
                return status(socket)["daemon"] == "ready"
            except Exception:   # the socket is not there yet
                return False
        wait_until(ready, timeout, "the daemon ready", period=0.2)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        return self.proc.wait(timeout)

    def __enter__(self) -> Serve:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def hovering(sim: Any) -> dict[str, Any]:
    """Hold (PX4 AUTO_LOITER) and braked: two reads 1 s apart within 0.6 m, pump off."""
    state = sim.wait_for(lambda s: s["nav_state"] == "AUTO_LOITER", 3.0, "PX4 Hold")
    assert state["landed_state"] == "IN_AIR"
    time.sleep(2.5)          # 7.5 s simulated: braked (PX4's slow tail)
    first = sim.state()["position_ned"]
    time.sleep(1.0)
    later = sim.state()
    assert later["nav_state"] == "AUTO_LOITER"
    assert math.dist(first[:2], later["position_ned"][:2]) < 0.6
    assert later["actuators"][0] == -1.0     # pump off
    return later


# ---------------------------------------------------------------------------------------------
# avoidctl watch in a real terminal (tmux), beside the first flight
# ---------------------------------------------------------------------------------------------


class Terminal:
    """``avoidctl watch`` in an 80 × 24 tmux pane; :meth:`capture` keeps each screen."""

    def __init__(self, folder: Path, socket: Path) -> None:
        self.pane = Pane(folder, f"{' '.join(CTL)} watch --socket {socket}", columns=80,
                         rows=24, env=pane_env(PYTHONPATH=str(ROOT)))
        self.screens: list[list[str]] = []

    def capture(self, want: str, timeout: float = 20.0) -> list[str]:
        """The screen once ``want`` is on it; asserts nothing wrapped (``-J`` joins nothing)."""
        deadline = time.monotonic() + timeout
        while want not in "\n".join((screen := self.pane.capture())[0]):
            assert time.monotonic() < deadline, f"{want!r} not on screen:\n" + "\n".join(
                screen[0])
            time.sleep(0.1)
        shown, joined = screen
        assert shown == joined, "a line wrapped"
        assert all(len(line) <= 80 for line in shown)
        self.screens.append(shown)
        print("\n".join(["-" * 80, *shown]), flush=True)
        return shown

    def close(self) -> None:
        self.pane.close()


def bar_fill(screen: list[str]) -> int:
    return next(line for line in screen if line.startswith("Progress")).count("#")


@pytest.fixture
def world(tmp_path: Path) -> Iterator[tuple[Any, Path, Path, Path]]:
    """The pole world, and a config dir whose socket nobody's group may reach (``nogroup``:
    so that a refused user gets as far as the daemon) and only this uid may move."""
    with socket_dir() as sdir, pole_world(tmp_path, time_scale=TIME_SCALE) as (sim, vf):
        socket = sdir / "c.sock"
        etc = write_service_dir(tmp_path, vf, sim.url, {FIELD_STEM: pole_field()},
                                socket=socket, time_scale=TIME_SCALE, socket_group="nogroup",
                                permitted_uids=[os.getuid()])
        yield sim, etc, socket, sdir


# ---------------------------------------------------------------------------------------------
# The flights
# ---------------------------------------------------------------------------------------------


@pytest.mark.flight
@pytest.mark.timeout(240)
class TestOperatorFlight:
    def test_start_watch_pause_resume_complete_under_systemd_notify(
            self, world: tuple[Any, Path, Path, Path], tmp_path: Path) -> None:
        """One flight: READY after the start order, STATUS and WATCHDOG all along, start →
        watch → bad input and a refused user mid-run → detour → pause (Hold) → resume → done;
        SIGHUP, SIGSTOP (no pings), SIGTERM (STOPPING, exit 0)."""
        sim, etc, socket, sdir = world
        log = tmp_path / "serve.log"
        watch_out = tmp_path / "watch.txt"
        terminal: Terminal | None = None
        with NotifyReceiver(sdir / "notify.sock") as rx, Serve(
                etc, log, {"NOTIFY_SOCKET": rx.notify_socket,
                           "WATCHDOG_USEC": str(WATCHDOG_USEC)}) as serve:
            ready = rx.wait_for("READY=1", 60.0)
            assert ready.pid == serve.proc.pid
            names = [e["event"] for e in map(json.loads, filter(
                lambda ln: ln.startswith("{"), log.read_text().splitlines()))]
            order = ["daemon.configs_valid", "daemon.sensors_opened",
                     "daemon.vehicle_connected", "daemon.sensors_delivering", "daemon.ready"]
            assert [n for n in names if n in order] == order
            before = [m for m in rx.messages if m.t <= ready.t]
            assert any("WATCHDOG" in m.fields for m in before), "the pinger starts first"
            assert any(m.fields.get("STATUS", "").startswith("starting: waiting for")
                       for m in before)
            assert status(socket)["daemon"] == "ready"
            self._refused_user(socket)

            with watch_out.open("w") as out:
                watch = subprocess.Popen([*CTL, "watch", "--socket", str(socket)], stdout=out,
                                         stderr=subprocess.STDOUT, text=True, env=ENV)
            if shutil.which("tmux"):
                terminal = Terminal(sdir, socket)
            try:
                self._fly(sim, socket, serve, rx, terminal, tmp_path)
            finally:
                if terminal is not None:
                    terminal.close()

            # SIGHUP with no run: a new field file read; RELOADING=1, then READY=1 again.
            (etc / "fields" / "second.toml").write_text(
                (etc / "fields" / f"{FIELD_STEM}.toml").read_text(), encoding="utf-8")
            n = len(rx.messages)
            serve.proc.send_signal(signal.SIGHUP)
            reloading = wait_until(lambda: [m for m in rx.messages[n:]
                                            if "RELOADING" in m.fields], 10.0, "RELOADING")
            wait_until(lambda: [m for m in rx.messages[n:] if m.fields.get("READY") == "1"
                                and m.t >= reloading[0].t], 10.0, "READY after the reload")
            (reloaded,) = log_events(log, "daemon.fields_reloaded")
            assert reloaded["added"] == ["second"]

            # Wedged (SIGSTOP: the event loop does not turn): the pings stop; back: they resume.
            wait_until(lambda: rx.having("WATCHDOG")[-1].t > time.monotonic() - 1.5, 5.0,
                       "pinging")
            serve.proc.send_signal(signal.SIGSTOP)
            stopped = time.monotonic()
            time.sleep(3 * WATCHDOG_USEC / 1e6 / 2)
            serve.proc.send_signal(signal.SIGCONT)
            pings = [m.t for m in rx.having("WATCHDOG")]
            assert not [t for t in pings if stopped + 0.2 < t < stopped + 3.0]
            resumed = wait_until(lambda: [m for m in rx.having("WATCHDOG")
                                          if m.t > stopped + 3.0], 5.0, "pings again")
            assert resumed

            n = len(rx.messages)
            assert serve.stop(signal.SIGTERM) == 0, serve.tail()
            assert any(m.fields.get("STOPPING") == "1" for m in rx.messages[n:])
        assert watch.wait(20) == 1      # the daemon closed the stream
        self._check_watch_lines(watch_out.read_text())
        if terminal is not None:
            start, detour, row1, done = terminal.screens
            assert bar_fill(start) < bar_fill(detour) < bar_fill(row1) < bar_fill(done)

    def _fly(self, sim: Any, socket: Path, serve: Serve, rx: NotifyReceiver,
             terminal: Terminal | None, tmp_path: Path) -> None:
        check = request(socket, "check", field=FIELD_STEM)
        assert check["ok"], check["problems"]
        assert check["vehicle"]["takeoff_distance_m"] < 2.0
        started = ctl(socket, "start", FIELD_STEM, "--yes")
        assert started.returncode == 0, started.stderr
        assert "route: 2 rows" in started.stdout
        assert f"started {FIELD_STEM}" in started.stdout
        if terminal is not None:
            terminal.capture("[MISSION]")

        # While it flies: a second start, an unknown field, the bad-input list, a SIGHUP:
        # each refused or dropped, the run goes on.
        busy = ctl(socket, "start", FIELD_STEM, "--fresh", "--yes")
        assert busy.returncode == 1
        assert "a run is in progress" in busy.stdout + busy.stderr
        missing = ctl(socket, "start", "nowhere", "--yes")
        assert missing.returncode == 1
        assert "no field 'nowhere'" in missing.stderr
        self._bad_input(socket)
        serve.proc.send_signal(signal.SIGHUP)
        wait_until(lambda: log_events(serve.log, "daemon.reload_refused"), 5.0, "refused")
        assert not rx.having("RELOADING")

        detour = wait_until(lambda: run_of(socket).get("detour"), 60.0, "the detour")
        assert detour["obstacles"] == [0]
        if terminal is not None:
            screen = terminal.capture("IN PROGRESS")
            assert "Sensors   radar OK, camera OK" in screen
            assert any(line.startswith("Detour    IN PROGRESS around #0") for line in screen)

        pause = Primed(socket, "pause")
        row1 = wait_until(lambda: (r := run_of(socket)).get("row") == 1 and r, 60.0, "row 1")
        assert row1["speed_mps"] is not None
        assert row1["alt_m"] is not None
        if terminal is not None:
            terminal.capture("row 2 of 2")
        code, out, err = pause.go()
        assert code == 0, err
        assert out.startswith("pause: holding")
        hovering(sim)
        assert run_of(socket)["state"] == "paused"
        resumed = ctl(socket, "resume")
        assert resumed.returncode == 0, resumed.stderr
        sim.wait_for(lambda s: s["nav_state"] == "AUTO_MISSION", 3.0, "mission again")

        wait_until(lambda: run_of(socket).get("state") == "done", 90.0, "done", period=0.3)
        final = ctl(socket, "status", "--json")
        assert final.returncode == 0
        run = json.loads(final.stdout)["run"]
        assert (run["state"], run["rows_completed"]) == ("done", [0, 1])
        assert run["detours_flown"] >= 1
        assert run["sprayed_m2"] == pytest.approx(run["area_m2"], rel=0.01)
        assert "done" in ctl(socket, "fields").stdout
        sim.wait_for(lambda s: not s["armed"], 15.0, "disarmed")
        metrics = json.loads((tmp_path / "state" / "progress" /
                              f"{FIELD_STEM}.metrics.json").read_text())
        assert len(metrics["pauses"]) == 1
        if terminal is not None:
            terminal.capture("[DONE")

        texts = [m.fields["STATUS"] for m in rx.having("STATUS")]
        for want in (f"ready; run {FIELD_STEM}: mission row 1/2",
                     f"ready; run {FIELD_STEM}: avoiding row 1/2",
                     f"ready; run {FIELD_STEM}: paused row 2/2"):
            assert want in texts, texts
        assert texts[-1] == "ready"
        pings = [m.t for m in rx.having("WATCHDOG")]
        gaps = [b - a for a, b in itertools.pairwise(pings)]
        assert max(gaps) < WATCHDOG_USEC / 1e6, f"a gap of {max(gaps):.2f} s in the pings"

    def _bad_input(self, socket: Path) -> None:
        """Malformed JSON, an unknown command, an oversized line, a client that disconnects
        mid-request and one that sends nothing: errors or dropped, the daemon answers on."""
        (reply,) = raw_exchange(socket, b'{"cmd": "status"\n')
        assert reply["error"]["code"] == "bad_request"
        assert "not JSON" in reply["error"]["message"]
        (reply,) = raw_exchange(socket, b'{"id": 7, "cmd": "take_off_now"}\n')
        assert (reply["id"], reply["error"]["code"]) == (7, "unknown_command")
        (reply,) = raw_exchange(socket, b'{"cmd": "status", "pad": "' +
                                b"x" * (MAX_LINE_BYTES + 10) + b'"}\n')
        assert reply["error"]["code"] == "too_long"
        raw_exchange(socket, b'{"cmd": "abort"', read=False)        # cut off: never executed
        raw_exchange(socket, b"", read=False)                         # nothing at all
        assert run_of(socket)["state"] in {"takeoff", "mission", "avoiding"}

    def _refused_user(self, socket: Path) -> None:
        """avoidctl start as nobody (in the socket's group, not permitted) on the idle daemon:
        its check is answered (reading needs only the socket), its start refused, and the
        message says why (its uid and groups, what it needs)."""
        if os.geteuid() != 0:
            pytest.skip("needs root to run avoidctl as another user")
        if not Path("/usr/bin/python3").exists():
            pytest.skip("needs /usr/bin/python3 for avoidctl as another user")
        env = {"PYTHONPATH": f"{ROOT}:{SITE}", "PATH": "/usr/bin:/bin", "HOME": "/tmp"}
        refused = subprocess.run(["/usr/bin/python3", "-m", "avoidd.cli.ctl", "start",
                                  FIELD_STEM, "--fresh", "--yes", "--socket", str(socket)],
                                 capture_output=True, text=True, env=env, timeout=60,
                                 user=NOBODY, group=NOBODY, extra_groups=[], cwd="/tmp",
                                 check=False)
        assert refused.returncode == 1, refused.stderr
        assert "refused (forbidden): start moves the vehicle: uid 65534" in refused.stderr
        assert f"it needs uid {os.getuid()}" in refused.stderr

    @staticmethod
    def _check_watch_lines(text: str) -> None:
        lines = text.splitlines()
        # The run's states as events, and as the status snapshots show them: a loaded machine
        # may start the watch (1-2 s of interpreter start) after the take-off event went out.
        states = [ln.split("state=")[1].split()[0] for ln in lines
                  if (" run.state " in ln or " status " in ln) and "state=" in ln]
        for state in ("takeoff", "mission", "avoiding", "paused", "landing", "done"):
            assert state in states, states
        assert any(" run.row_completed row=0" in ln for ln in lines)
        assert any(" avoid.planned " in ln for ln in lines)
        assert any(" avoid.rejoined outcome=flown" in ln for ln in lines)
        assert any(" status daemon=ready" in ln for ln in lines)
        assert lines[-1].startswith("avoidctl watch: avoidd closed the connection")


@pytest.mark.flight
@pytest.mark.timeout(240)
class TestAbortKillResume:
    def test_abort_in_detour_then_sigkill_then_resume(
            self, world: tuple[Any, Path, Path, Path], tmp_path: Path) -> None:
        """abort in the detour → Hold within a second; start --resume from the air; SIGKILL on
        row 1; the new daemon: interrupted at row 2 of 2, abort holds, start refused, start
        --resume completes."""
        sim, etc, socket, _ = world
        with Serve(etc, tmp_path / "serve1.log") as first:
            first.wait_ready(socket)
            started = ctl(socket, "start", FIELD_STEM, "--yes")
            assert started.returncode == 0, started.stderr
            abort = Primed(socket, "abort")
            wait_until(lambda: run_of(socket).get("detour")
                       and sim.state()["nav_state"] == "OFFBOARD", 60.0, "the detour")
            t0 = time.monotonic()
            code, out, err = abort.go()
            sim.wait_for(lambda s: s["nav_state"] == "AUTO_LOITER", 2.0, "Hold")
            assert time.monotonic() - t0 < 1.5
            assert code == 0, err
            assert out.strip() == "abort: aborted by the operator (run held)"
            hovering(sim)
            assert not [e for e in sim.events("failsafe") if e["reason"] == "offboard_loss"]
            st = status(socket)
            assert st["run"]["state"] == "held"
            (interrupted,) = st["interrupted"]
            assert interrupted["summary"] == f"field {FIELD_STEM}: interrupted at row 1 of 2"

            again = ctl(socket, "start", FIELD_STEM, "--resume", "--yes")
            assert again.returncode == 0, again.stderr
            assert "will resume the interrupted run" in again.stdout
            wait_until(lambda: run_of(socket).get("row") == 1, 90.0, "spraying row 1")
            time.sleep(1.0)
            first.stop(signal.SIGKILL)
        assert sim.state()["landed_state"] == "IN_AIR"

        with Serve(etc, tmp_path / "serve2.log") as second:
            shown = wait_until(lambda: _status_text(socket), 30.0, "avoidctl status")
            assert f"field {FIELD_STEM}: interrupted at row 2 of 2" in shown
            second.wait_ready(socket)
            held = ctl(socket, "abort")              # no run: hold the vehicle it finds flying
            assert held.returncode == 0, held.stderr
            assert held.stdout.strip() == "abort: hold, pump off"
            sim.wait_for(lambda s: s["nav_state"] == "AUTO_LOITER", 3.0, "Hold")
            refused = ctl(socket, "start", FIELD_STEM, "--yes")
            assert refused.returncode == 1
            assert "interrupted at row 2 of 2; start with --resume" in refused.stderr
            resumed = ctl(socket, "start", FIELD_STEM, "--resume", "--yes")
            assert resumed.returncode == 0, resumed.stderr
            wait_until(lambda: run_of(socket).get("state") == "done", 90.0, "done", period=0.3)
            final = json.loads(ctl(socket, "status", "--json").stdout)
            assert final["run"]["rows_completed"] == [0, 1]
            assert final["interrupted"] == []
            assert log_events(second.log, "run.progress_resumed")
            states = [e["state"] for e in log_events(second.log, "run.state")]
            assert "takeoff" not in states      # resumed in the air
            assert second.stop() == 0, second.tail()


def _status_text(socket: Path) -> str:
    result = ctl(socket, "status")
    return result.stdout if result.returncode == 0 else ""
