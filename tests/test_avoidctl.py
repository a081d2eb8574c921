"""``avoidctl`` operator commands (avoidd.cli.operator) end to end through
``avoidd.cli.ctl.main`` against a real control socket served by the stub controller of
tests/control_stub.py, and the watch screen (avoidd.control.view.render)."""

from __future__ import annotations

import asyncio
import io
import json
import os
import re
import shutil
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from control_stub import FIELD, ServerThread, StubController, socket_dir, until_subscribed
from structlog.testing import capture_logs
from tmux_pane import Pane, pane_env

from avoidd.cli.ctl import main
from avoidd.cli.operator import DEFAULT_SOCKET, LinePrinter
from avoidd.control.api import Status
from avoidd.control.view import bar, event_line, event_text, fit, render, status_summary

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def daemon() -> Iterator[ServerThread]:
    """The socket served from a thread; logs captured (not on avoidctl's stdout)."""
    with capture_logs(), socket_dir() as folder, ServerThread(
            folder / "control.sock", permitted_uids=[os.getuid()]) as served:
        yield served


def ctl(daemon: ServerThread, *argv: str) -> int:
    return main([*argv, "--socket", str(daemon.path)])


class TtyInput(io.StringIO):
    """Typed answers on a terminal: only ``isatty`` differs from a StringIO."""

    def isatty(self) -> bool:
        return True


class TestCommands:
    def test_status_text_and_json(self, daemon: ServerThread,
                                  capsys: pytest.CaptureFixture[str]) -> None:
        """status prints the panel; --json the Status object itself."""
        assert ctl(daemon, "status") == 0
        out = capsys.readouterr().out
        assert out.startswith("avoidd READY\n")
        assert "Sensors   radar OK, camera OK" in out
        assert ctl(daemon, "status", "--json") == 0
        status = json.loads(capsys.readouterr().out)
        assert status == daemon.call(daemon.stub.snapshot)

    def test_fields(self, daemon: ServerThread, capsys: pytest.CaptureFixture[str]) -> None:
        """fields lists each field with its rows, area and progress."""
        assert ctl(daemon, "fields") == 0
        assert capsys.readouterr().out.split() == [FIELD, "4", "rows", "0.15", "ha", "not",
                                                   "started"]

    def test_check(self, daemon: ServerThread, capsys: pytest.CaptureFixture[str]) -> None:
        """check prints the route summary; exit 1 and the problems when not ready."""
        route = daemon.stub.route
        assert ctl(daemon, "check", FIELD) == 0
        out = capsys.readouterr().out
        assert f"field {FIELD}: ready to fly" in out
        assert (f"route: 4 rows, spray length {route.spray_length_m:.0f} m, area "
                f"{route.area_covered_m2:.0f} m2 (0.15 ha), expected time 3 min 24 s") in out
        daemon.call(lambda: daemon.stub.sensors.update(radar_ok=False))
        assert ctl(daemon, "check", FIELD) == 1
        assert "problem: sensors: radar not delivering" in capsys.readouterr().out

    def test_unknown_field(self, daemon: ServerThread,
                           capsys: pytest.CaptureFixture[str]) -> None:
        """The daemon's refusal is printed with its code; exit 1."""
        assert ctl(daemon, "check", "meadow") == 1
        assert capsys.readouterr().err.strip() == (
            f"avoidctl check: refused (not_found): no field 'meadow'; known: {FIELD}")

    def test_start_with_yes(self, daemon: ServerThread,
                            capsys: pytest.CaptureFixture[str]) -> None:
        """start --yes checks, shows the summary and starts; exit 0."""
        assert ctl(daemon, "start", FIELD, "--yes") == 0
        out = capsys.readouterr().out
        assert "route: 4 rows" in out
        assert f"started {FIELD}" in out
        assert daemon.stub.calls[-2:] == [("check", FIELD), ("start", FIELD, "auto")]

    def test_start_without_tty_refuses(self, daemon: ServerThread,
                                       capsys: pytest.CaptureFixture[str],
                                       monkeypatch: pytest.MonkeyPatch) -> None:
        """Without a terminal and without --yes nothing is started; exit 1."""
        monkeypatch.setattr(sys, "stdin", io.StringIO("y\n"))
        assert ctl(daemon, "start", FIELD) == 1
        assert "stdin is not a terminal (pass --yes)" in capsys.readouterr().err
        assert ("start", FIELD, "auto") not in daemon.stub.calls

    @pytest.mark.parametrize(("answer", "started"), [("y\n", True), ("yes\n", True),
                                                     ("n\n", False), ("\n", False), ("", False)])
    def test_start_asks_on_a_tty(self, daemon: ServerThread, capsys: pytest.CaptureFixture[str],
                                 monkeypatch: pytest.MonkeyPatch, answer: str,
                                 started: bool) -> None:
        """On a terminal start asks; only y/yes starts (empty, n, EOF decline: exit 1)."""
        monkeypatch.setattr(sys, "stdin", TtyInput(answer))
        assert ctl(daemon, "start", FIELD, "--fresh") == (0 if started else 1)
        out = capsys.readouterr().out
        assert f"Start spraying {FIELD}? [y/N] " in out
        assert (("start", FIELD, "fresh") in daemon.stub.calls) is started
        assert out.endswith("not started\n") is not started

    def test_start_resume_shows_the_resume_point(self, daemon: ServerThread,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
        """An interrupted field shows where it stopped; --resume continues from there."""
        interrupted = {"field": FIELD, "next_item": 9, "items_total": 30,
                       "rows_completed": [0], "rows_total": 4,
                       "summary": f"field {FIELD}: interrupted at row 2 of 4"}
        daemon.call(lambda: daemon.stub.interrupted.append(interrupted))  # type: ignore[arg-type]
        assert ctl(daemon, "start", FIELD, "--resume", "--yes") == 0
        out = capsys.readouterr().out
        assert f"progress: field {FIELD}: interrupted at row 2 of 4" in out
        assert "will resume the interrupted run where it stopped" in out
        assert daemon.call(lambda: daemon.stub.run and daemon.stub.run["next_item"]) == 9

    def test_start_refused_by_preflight(self, daemon: ServerThread,
                                        capsys: pytest.CaptureFixture[str]) -> None:
        """A failed check stops start before it asks or starts anything."""
        daemon.call(lambda: daemon.stub.link.update(connected=False))
        assert ctl(daemon, "start", FIELD, "--yes") == 1
        captured = capsys.readouterr()
        assert "problem: vehicle: not connected" in captured.out
        assert "the preflight found problems" in captured.err
        assert [c[0] for c in daemon.stub.calls] == ["check"]

    def test_resume_and_fresh_are_exclusive(self, daemon: ServerThread,
                                            capsys: pytest.CaptureFixture[str]) -> None:
        """--resume with --fresh is a usage error (exit 2)."""
        with pytest.raises(SystemExit) as info:
            ctl(daemon, "start", FIELD, "--resume", "--fresh")
        assert info.value.code == 2
        assert "not allowed with argument" in capsys.readouterr().err

    def test_pause_resume_abort_rtl_land(self, daemon: ServerThread,
                                         capsys: pytest.CaptureFixture[str]) -> None:
        """The flight commands reach the daemon in order; a refused one exits 1."""
        assert ctl(daemon, "pause") == 1
        assert "refused (refused): no run in progress" in capsys.readouterr().err
        assert ctl(daemon, "start", FIELD, "--yes") == 0
        for cmd, state in [("pause", "paused"), ("resume", "mission"), ("abort", "held")]:
            assert ctl(daemon, cmd) == 0
            assert capsys.readouterr().out.strip().endswith(f"{cmd}: ok (run {state})")
        assert ctl(daemon, "resume") == 1
        assert ctl(daemon, "start", FIELD, "--yes") == 0
        assert ctl(daemon, "rtl") == 0
        assert daemon.call(lambda: daemon.stub.link["mode"]) == "RETURN_TO_LAUNCH"
        assert ctl(daemon, "start", FIELD, "--yes") == 0
        assert ctl(daemon, "land") == 0
        assert daemon.call(lambda: daemon.stub.link["mode"]) == "LAND"

    def test_forbidden_start(self, capsys: pytest.CaptureFixture[str]) -> None:
        """A user the daemon does not permit is refused start with the reason; exit 1."""
        with capture_logs(), socket_dir() as folder, ServerThread(
                folder / "c.sock", permitted_uids=[], permitted_gids=[54321]) as served:
            assert ctl(served, "start", FIELD, "--yes") == 1
            err = capsys.readouterr().err
            assert f"refused (forbidden): start moves the vehicle: uid {os.getuid()}" in err
            assert ctl(served, "abort") == 1     # reaches the controller: no run
            assert "no run in progress" in capsys.readouterr().err

    def test_no_daemon(self, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
        """No socket: exit 2 and the question whether avoidd serve runs."""
        path = tmp_path / "none.sock"
        assert main(["status", "--socket", str(path)]) == 2
        assert capsys.readouterr().err.strip() == (
            f"avoidctl status: is avoidd serve running? socket {path}: no such socket")

    def test_socket_default(self, monkeypatch: pytest.MonkeyPatch,
                            capsys: pytest.CaptureFixture[str]) -> None:
        """--socket defaults to $AVOIDD_SOCKET, else /run/avoidd/control.sock."""
        monkeypatch.setenv("AVOIDD_SOCKET", "/nonexistent/avoidd.sock")
        assert main(["fields"]) == 2
        assert "socket /nonexistent/avoidd.sock:" in capsys.readouterr().err
        monkeypatch.delenv("AVOIDD_SOCKET")
        if not Path(DEFAULT_SOCKET).exists():
            assert main(["fields"]) == 2
            assert f"socket {DEFAULT_SOCKET}:" in capsys.readouterr().err


def _story(served: ServerThread, *, close: bool = True) -> Any:
    """A run as the daemon would publish it, once a watch has subscribed."""
    async def story() -> None:
        stub = served.stub
        await until_subscribed(stub)
        await stub.start(FIELD, "auto")
        stub.advance(4)
        stub.obstacle(north=20.0, east=-3.0)
        stub.detour([0])
        stub.rejoin()
        stub.lose_camera()
        stub.advance(2)
        await asyncio.sleep(0.2)
        if close:
            await served.server.aclose()
    return served.later(story())


class TestWatchLines:
    def test_plain_lines(self, daemon: ServerThread,
                         capsys: pytest.CaptureFixture[str]) -> None:
        """Not on a terminal: one line per event with time, name and fields, status lines
        only when the summary changes, and the daemon's close said on stderr (exit 1)."""
        done = _story(daemon)
        assert ctl(daemon, "watch") == 1
        done.result(5)
        captured = capsys.readouterr()
        lines = captured.out.splitlines()
        stamp = r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d"
        assert re.fullmatch(stamp + r" status daemon=ready link=ok armed=no mode=HOLD "
                            r"radar=OK camera=OK", lines[0])
        names = [line.split()[1] for line in lines]
        assert names[1:3] == ["run.state", "status"]
        assert "avoid.planned" in names
        assert "sensing.camera_lost" in names
        assert re.fullmatch(stamp + r" run.state state=mission previous=preflight", lines[1])
        assert any(re.fullmatch(stamp + r" run.obstacle_reported index=0 north=20 east=-3 "
                                r"width=0.4", line) for line in lines)
        assert any("status " in line and "detour=0" in line for line in lines)
        assert "avoidd closed the connection" in captured.err
        statuses = [line for line in lines if line.split()[1] == "status"]
        assert len(statuses) == len({s.split(" ", 1)[1] for s in statuses})

    def test_json_lines(self, daemon: ServerThread, capsys: pytest.CaptureFixture[str]) -> None:
        """--json prints every line as it came, each a JSON object."""
        done = _story(daemon)
        assert ctl(daemon, "watch", "--json") == 1
        done.result(5)
        lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
        assert lines[0]["type"] == "status"
        events = [line["name"] for line in lines
                  if line["type"] == "event" and line["name"] != "run.row_completed"]
        assert events == ["run.state", "run.obstacle_reported", "run.obstacle_ahead",
                          "avoid.planned", "run.state", "avoid.rejoined", "run.state",
                          "sensing.camera_lost"]
        # The subscribe reply's, start, advance, detour, rejoin, camera lost, advance.
        assert sum(line["type"] == "status" for line in lines) == 7

    def test_ctrl_c(self, daemon: ServerThread, capsys: pytest.CaptureFixture[str]) -> None:
        """SIGINT while watching ends it cleanly (exit 0, "stopped")."""
        async def interrupt() -> None:
            await until_subscribed(daemon.stub)
            os.kill(os.getpid(), signal.SIGINT)
        sent = daemon.later(interrupt())
        assert ctl(daemon, "watch") == 0
        sent.result(5)
        assert capsys.readouterr().err.strip() == "avoidctl watch: stopped"

    def test_dropped_as_too_slow(self, daemon: ServerThread,
                                 capsys: pytest.CaptureFixture[str]) -> None:
        """The daemon's 'too slow' line ends watch with exit 1 and the reason."""
        daemon.call(lambda: setattr(daemon.stub, "queue", 1))

        async def flood() -> None:
            await until_subscribed(daemon.stub)
            daemon.stub.bus.event("one")
            daemon.stub.bus.event("two")        # before the server could take the first

        sent = daemon.later(flood())
        assert ctl(daemon, "watch") == 1
        sent.result(5)
        assert capsys.readouterr().err.strip() == (
            "avoidctl watch: avoidd dropped this watch (busy): too slow: dropped")

    def test_status_lines_only_on_change(self) -> None:
        """Two snapshots with the same summary print one line."""
        out = io.StringIO()
        printer = LinePrinter(out, raw=False)
        printer.feed({"type": "status", "t": 0.0, "status": _status()})
        printer.feed({"type": "status", "t": 1.0, "status": _status(sprayed_m2=1.0)})
        printer.feed({"type": "status", "t": 2.0, "status": _status(state="held")})
        assert [line.split()[1] for line in out.getvalue().splitlines()] == ["status", "status"]
        assert "state=held" in out.getvalue().splitlines()[1]


def _status(**run: Any) -> Status:
    """A real Status from the stub: a run on row 2 of 4, an obstacle, a detour in progress,
    the camera lost; ``run`` overrides fields of the run."""
    stub = StubController()
    asyncio.run(stub.start(FIELD, "auto"))
    stub.advance(len(stub.route.items) // 2)
    stub.obstacle(north=20.0, east=-3.0)
    stub.obstacle(north=41.5, east=-7.25)
    stub.detour([1])
    stub.lose_camera("camera: no frame for 2.0 s")
    status = stub.snapshot()
    assert status["run"] is not None
    status["run"].update(run)  # type: ignore[typeddict-item]
    return status


EVENTS: list[dict[str, Any]] = [
    {"type": "event", "name": "run.state", "t": 1_700_000_000.0, "state": "avoiding",
     "previous": "mission"},
    {"type": "event", "name": "run.obstacle_ahead", "t": 1_700_000_001.0, "obstacle": 1,
     "row": 1, "surface_ahead_m": 7.84},
    {"type": "event", "name": "sensing.camera_lost", "t": 1_700_000_002.0,
     "reason": "camera: no frame for 2.0 s"},
]


class TestRender:
    def test_at_80_columns(self) -> None:
        """Every item the operator needs is on the 80-column screen, no line is longer."""
        status = _status()
        lines = render(status, EVENTS, 80, updated=1_700_000_002.0)
        assert all(len(line) <= 80 for line in lines)
        text = "\n".join(lines)
        run = status["run"]
        assert run is not None
        assert lines[0].startswith("avoidd READY")
        assert lines[0].endswith(
            "updated " + time.strftime("%H:%M:%S", time.localtime(1_700_000_002.0)))
        assert "Link      OK, armed, in air, mode MISSION, battery 96%" in lines
        assert "Sensors   radar OK, camera LOST; BLIND: camera: no frame for 2.0 s" in lines
        assert f"Field     {FIELD}  [AVOIDING]" in lines
        progress = next(line for line in lines if line.startswith("Progress"))
        assert progress.startswith(f"Progress  row {run['row'] + 1} of 4 [")
        assert progress.endswith("]  50%")
        assert len(progress) == 80
        assert f"Sprayed   {run['sprayed_m2']:.0f} m2 of {run['area_m2']:.0f} m2" in text
        assert "Flight    2.0 m/s at 2.0 m" in lines
        assert ("Obstacles 2 seen, nearest #1 7.8 m ahead: #0 N20.0 E-3.0 #1 N41.5 E-7.2"
                in lines)
        assert "Avoided   0 detours flown" in lines
        assert "Detour    IN PROGRESS around #1 (from motion)" in lines
        assert lines[-4:] == ["Events"] + [
            "  " + time.strftime("%H:%M:%S", time.localtime(e["t"])) + " " + rest for e, rest in
            zip(EVENTS, ["run.state mission->avoiding",
                         "run.obstacle_ahead obstacle=1 row=1 surface_ahead_m=7.84",
                         'sensing.camera_lost reason="camera: no frame for 2.0 s"'], strict=True)]

    def test_screen_leaves_out_item_by_item_events(self) -> None:
        """Items reached or passed and obstacle refinements (dozens a row in a real run) are
        not listed on the screen, so the state change stays in view; a pipe gets them all."""
        noisy = [{"type": "event", "name": name, "t": 1_700_000_003.0 + i, "item": i}
                 for i, name in enumerate(["run.item_reached", "run.item_passed",
                                           "run.obstacle_updated"] * 3)]
        lines = render(_status(), EVENTS[:1] + noisy, 80)
        events = lines[lines.index("Events") + 1:]
        assert [line.split()[1:3] for line in events] == [["run.state", "mission->avoiding"]]
        assert event_line(noisy[0]).split()[1:] == ["run.item_reached", "item=0"]

    def test_at_60_columns(self) -> None:
        """At 60 columns the layout stays (same lines), the bar shrinks, long lines are cut."""
        status = _status()
        wide, narrow = render(status, EVENTS, 80), render(status, EVENTS, 60)
        assert len(narrow) == len(wide)
        assert all(len(line) <= 60 for line in narrow)
        assert [line.split()[0] for line in narrow] == [line.split()[0] for line in wide]
        progress = next(line for line in narrow if line.startswith("Progress"))
        assert len(progress) == 60
        assert progress.endswith("]  50%")
        cut = next(line for line in narrow if line.startswith("Sensors"))
        assert cut.endswith("~")
        assert len(cut) == 60

    def test_very_narrow_and_height(self) -> None:
        """At 30 columns lines are cut, not wrapped; a height drops events first."""
        lines = render(_status(), EVENTS, 30, height=12)
        assert all(len(line) <= 30 for line in lines)
        assert len(lines) == 12
        assert lines[-2:] == ["Events", fit("  " + event_text(EVENTS[-1], compact=True), 30)]

    def test_bar_moves(self) -> None:
        """The bar fills as the run advances."""
        def filled(status: Status) -> int:
            progress = next(line for line in render(status, [], 80)
                            if line.startswith("Progress"))
            return progress.count("#")
        quarter, half = _status(next_item=10, items_total=40), _status(next_item=20,
                                                                       items_total=40)
        assert 0 < filled(quarter) < filled(half)
        full = next(line for line in render(_status(next_item=40, items_total=40), [], 80)
                    if line.startswith("Progress"))
        assert "." not in full[full.index("["):full.index("]")]
        assert bar(0.5, 12) == "[#####.....]"

    def test_no_run_and_interrupted(self) -> None:
        """Without a run the screen shows the interrupted fields."""
        status = StubController().snapshot()
        status["interrupted"] = [{"field": FIELD, "next_item": 9, "items_total": 30,
                                  "rows_completed": [0], "rows_total": 4,
                                  "summary": f"field {FIELD}: interrupted at row 2 of 4"}]
        lines = render(status, [], 80)
        assert lines[-2:] == ["Field     no run",
                              f"          field {FIELD}: interrupted at row 2 of 4"]

    def test_degraded_daemon_and_lost_link(self) -> None:
        """Problems get a line each; a lost link and unknown quantities say so."""
        status = _status(speed_mps=None, alt_m=None)
        status["daemon"] = "degraded"
        status["problems"] = ["vehicle link lost 3.2 s ago", "radar: no frames"]
        status["link"]["connected"] = False
        lines = render(status, [], 80)
        assert lines[0] == "avoidd DEGRADED"
        assert lines[1] == "Link      LOST (no vehicle link)"
        assert lines[3:5] == ["Problem   vehicle link lost 3.2 s ago", "Problem   radar: no frames"]
        assert "Flight    -- at --" in lines

    def test_ended_run_shows_reason(self) -> None:
        """A held run shows why."""
        lines = render(_status(state="held", reason="no path around obstacle 1", detour=None),
                       [], 80)
        assert f"Field     {FIELD}  [HELD: no path around obstacle 1]" in lines
        assert "Detour    none" in lines

    def test_status_summary_ignores_moving_quantities(self) -> None:
        """The one-line summary changes with the state, not with area or speed."""
        a, b = _status(), _status(sprayed_m2=999.0, speed_mps=3.3)
        assert status_summary(a) == status_summary(b)
        assert status_summary(a) != status_summary(_status(state="held"))
        assert event_line({"type": "status", "t": 0.0, "status": a}).split(" ", 2)[1] == "status"


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
@pytest.mark.parametrize("columns", [80, 60])
def test_watch_in_a_real_terminal(columns: int) -> None:
    """avoidctl watch in tmux (80 and 60 columns, 24 rows) while the run advances: the bar
    moves, the detour and the lost camera show, nothing wraps, and Ctrl-C ends it with
    "stopped"."""
    with capture_logs(), socket_dir() as folder, ServerThread(
            folder / "c.sock", permitted_uids=[os.getuid()]) as served:
        command = (f"{sys.executable} -c 'import sys; from avoidd.cli.ctl import main; "
                   f"sys.exit(main())' watch --socket {served.path}")
        pane = Pane(folder, command, columns=columns, rows=24,
                    env=pane_env(PYTHONPATH=str(ROOT)))
        try:
            pane.run("set-option", "-t", "watch", "remain-on-exit", "on")
            screens = _tmux_story(served, pane)
        finally:
            pane.close()
    start, moved, detour, camera, final = screens
    for screen, joined in screens:
        assert screen == joined, "a line wrapped"
        assert all(len(line) <= columns for line in screen)
    assert _bar_fill(moved[0]) > _bar_fill(start[0]) > 0
    assert any(line.startswith("Detour    IN PROGRESS around #0") for line in detour[0])
    assert any("camera LOST" in line for line in camera[0])
    assert "avoidctl watch: stopped" in "\n".join(final[0])


def _wait_screen(pane: Pane, want: str, timeout: float = 15.0) -> tuple[list[str], list[str]]:
    deadline = time.monotonic() + timeout
    while True:
        screen = pane.capture()
        if want in "\n".join(screen[0]):
            return screen
        if time.monotonic() > deadline:
            shown = "\n".join(screen[0])
            raise AssertionError(f"{want!r} not on the screen:\n{shown}")
        time.sleep(0.1)


def _bar_fill(screen: list[str]) -> int:
    progress = next(line for line in screen if line.startswith("Progress"))
    return progress.count("#")


def _tmux_story(served: ServerThread, pane: Pane) -> list[tuple[list[str], list[str]]]:
    stub = served.stub
    deadline = time.monotonic() + 15
    while served.call(lambda: stub.bus.subscribers) == 0:
        assert time.monotonic() < deadline, "watch never subscribed:\n" + "\n".join(
            pane.capture()[0])
        time.sleep(0.05)
    served.run(stub.start(FIELD, "auto"))
    served.call(lambda: stub.advance(6))
    start = _wait_screen(pane, "[MISSION]")
    served.call(lambda: stub.advance(8))
    moved = _wait_screen(pane, f"{100 * 14 / len(stub.route.items):.0f}%")
    served.call(lambda: stub.obstacle(north=20.0, east=-3.0))
    served.call(lambda: stub.detour([0]))
    detour = _wait_screen(pane, "IN PROGRESS")
    served.call(stub.rejoin)
    served.call(stub.lose_camera)
    camera = _wait_screen(pane, "camera LOST")
    pane.run("send-keys", "-t", "watch", "C-c")
    final = _wait_screen(pane, "avoidctl watch: stopped")
    return [start, moved, detour, camera, final]
