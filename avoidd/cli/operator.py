"""``avoidctl`` operator commands: talk to ``avoidd serve`` over its control socket.

::

    avoidctl status [--json]          avoidctl pause | resume | abort | rtl | land
    avoidctl fields                   avoidctl watch [--json]
    avoidctl check FIELD
    avoidctl start FIELD [--resume | --fresh] [--yes]

Every command takes ``--socket PATH`` (default ``$AVOIDD_SOCKET``, else
``/run/avoidd/control.sock``).

Exit status: 0 done (``start``: the run was started; ``check``: the field is ready), 1 the
daemon refused (or the operator declined, or ``check`` found problems), 2 usage or the daemon
cannot be reached. ``watch``: 0 stopped with Ctrl-C, 1 the daemon closed or dropped the
stream, 2 it cannot be reached.

Choices
-------
* ``start`` shows the preflight and the route summary first and asks ``Start spraying FIELD?
  [y/N]`` on a terminal; without a terminal it refuses unless ``--yes``: a script must say
  so explicitly, and a stray pipe must never start a run.
* The prompt is read outside the event loop, between two connections (check, then start),
  so the daemon is never held by a connection waiting for a person.
* ``watch`` on a terminal redraws the whole screen with ANSI (home, clear to end of line, clear
  below; the cursor hidden meanwhile) from :func:`avoidd.control.view.render`; no curses.
  Into a pipe it prints one line per event (a status line only when its summary changes);
  ``--json`` prints the lines as they arrive.
* ``--socket`` is an option of each operator command rather than of ``avoidctl`` itself, so
  the bring-up tools' parser stays as it is.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import os
import shutil
import signal
import sys
from collections.abc import Coroutine
from typing import Any, TextIO

from avoidd.control.api import CommandError, Status
from avoidd.control.client import ControlClient, ControlConnectionError
from avoidd.control.view import event_line, render, status_summary

EXIT_OK = 0
EXIT_REFUSED = 1
EXIT_USAGE = 2
DEFAULT_SOCKET = "/run/avoidd/control.sock"
#: Events ``watch`` keeps for its screen.
_EVENTS_KEPT = 50

_CLEAR_BELOW, _CLEAR_EOL, _HOME = "\x1b[J", "\x1b[K", "\x1b[H"
_HIDE_CURSOR, _SHOW_CURSOR = "\x1b[?25l", "\x1b[?25h"


def default_socket() -> str:
    return os.environ.get("AVOIDD_SOCKET") or DEFAULT_SOCKET


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the operator subcommands."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--socket", default=default_socket(), metavar="PATH",
                        help="the daemon's control socket (default: $AVOIDD_SOCKET or "
                             f"{DEFAULT_SOCKET}; now {default_socket()})")

    def add(name: str, help_text: str) -> argparse.ArgumentParser:
        return subparsers.add_parser(name, parents=[common], help=help_text,
                                     description=help_text)

    p = add("status", "show the daemon's state, the vehicle link, the sensors and the run")
    p.add_argument("--json", action="store_true", help="print the status as JSON")
    p.set_defaults(handler=run_status)
    add("fields", "list the field files the daemon knows and their progress").set_defaults(
        handler=run_fields)
    p = add("check", "preflight a field without flying: config, route, vehicle, sensors")
    p.add_argument("field", metavar="FIELD")
    p.set_defaults(handler=run_check)
    p = add("start", "check FIELD, show its route and start spraying it (asks first)")
    p.add_argument("field", metavar="FIELD")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_const", const="resume", dest="mode",
                      help="continue the field's interrupted run (refused when there is none)")
    mode.add_argument("--fresh", action="store_const", const="fresh", dest="mode",
                      help="start from the first row even if an interrupted run exists")
    p.add_argument("--yes", action="store_true", help="do not ask for confirmation")
    p.set_defaults(handler=run_start, mode="auto")
    for name, text in [("pause", "hold where the vehicle is (the run can resume)"),
                       ("resume", "continue a paused run"),
                       ("abort", "stop the run: the vehicle holds"),
                       ("rtl", "stop the run and return to the take-off point"),
                       ("land", "stop the run and land where the vehicle is")]:
        add(name, text).set_defaults(handler=run_simple, command_name=name)
    p = add("watch", "live progress of the run (a line per event when not on a terminal)")
    p.add_argument("--json", action="store_true", help="print the raw JSON lines")
    p.set_defaults(handler=run_watch)


# -- one request ----------------------------------------------------------------------------


async def _request(path: str, cmd: str, **args: Any) -> dict[str, Any]:
    async with await ControlClient.connect(path) as client:
        return await client.request(cmd, **args)


def _call(args: argparse.Namespace, cmd: str, **kwargs: Any) -> tuple[int, dict[str, Any]]:
    """Run one request; (exit status, result), the error printed on stderr."""
    try:
        return EXIT_OK, asyncio.run(_request(args.socket, cmd, **kwargs))
    except ControlConnectionError as err:
        print(f"avoidctl {cmd}: {err}", file=sys.stderr)
        return EXIT_USAGE, {}
    except CommandError as err:
        print(f"avoidctl {cmd}: refused ({err.code.value}): {err.message}", file=sys.stderr)
        return EXIT_REFUSED, {}


def _width() -> int:
    return shutil.get_terminal_size((100, 24)).columns if sys.stdout.isatty() else 100


def run_status(args: argparse.Namespace) -> int:
    code, result = _call(args, "status")
    if code == EXIT_OK:
        if args.json:
            print(json.dumps(result["status"], indent=2))
        else:
            print("\n".join(render(result["status"], [], _width())))
    return code


def run_fields(args: argparse.Namespace) -> int:
    code, result = _call(args, "fields")
    if code != EXIT_OK:
        return code
    fields: list[dict[str, Any]] = result["fields"]
    if not fields:
        print("no field files")
        return EXIT_OK
    name_width = max(len(str(f.get("name", ""))) for f in fields)
    for f in fields:
        area = f.get("area_m2")
        area_text = f"{area / 10_000:6.2f} ha" if isinstance(area, (int, float)) else "     -"
        print(f"{f.get('name', '?')!s:<{name_width}}  {f.get('rows', '?')!s:>3} rows  "
              f"{area_text}  {progress_text(f.get('progress'))}")
    return EXIT_OK


def progress_text(progress: Any) -> str:
    """A field's progress as the daemon reports it: None, "done", or an interrupted run."""
    if progress is None:
        return "not started"
    if isinstance(progress, dict):
        if "summary" in progress:
            return str(progress["summary"])
        if progress.get("done"):
            return "done"
        return json.dumps(progress, separators=(",", ":"))
    return str(progress)


def _duration(seconds: float) -> str:
    minutes, secs = divmod(round(seconds), 60)
    return f"{minutes} min {secs:02d} s" if minutes else f"{secs} s"


def _count(value: Any) -> int | str:
    if isinstance(value, list):
        return len(value)
    return value if isinstance(value, int) else "?"


def check_lines(field: str, check: dict[str, Any]) -> list[str]:
    """The preflight and the route summary of ``check`` (the shape of Controller.check)."""
    ok = bool(check.get("ok"))
    lines = [f"field {field}: {'ready to fly' if ok else 'NOT ready'}"]
    lines += [f"  problem: {p}" for p in check.get("problems", [])]
    route = check.get("route")
    if isinstance(route, dict):
        area = route.get("area_m2")
        area_text = (f"{area:.0f} m2 ({area / 10_000:.2f} ha)"
                     if isinstance(area, (int, float)) else "?")
        length = route.get("spray_length_m")
        expected = route.get("expected_time_s")
        lines += [
            f"route: {route.get('rows', '?')} rows, spray length "
            + (f"{length:.0f} m" if isinstance(length, (int, float)) else "?")
            + f", area {area_text}, expected time "
            + (_duration(expected) if isinstance(expected, (int, float)) else "?"),
            f"known obstacles (exclusion zones): {_count(route.get('exclusion_zones'))}",
        ]
    lines.append(f"progress: {progress_text(check.get('progress'))}")
    return lines


def run_check(args: argparse.Namespace) -> int:
    code, result = _call(args, "check", field=args.field)
    if code != EXIT_OK:
        return code
    print("\n".join(check_lines(args.field, result)))
    return EXIT_OK if result.get("ok") else EXIT_REFUSED


_MODE_TEXT = {"resume": "resume the interrupted run where it stopped",
              "fresh": "start from the first row (any saved progress is discarded)",
              "auto": "start from the first row, or resume if the field was interrupted"}


def _confirm(field: str, stdin: TextIO) -> bool:
    print(f"Start spraying {field}? [y/N] ", end="", flush=True)
    try:
        answer = stdin.readline()
    except KeyboardInterrupt:
        print()
        return False
    return answer.strip().lower() in {"y", "yes"}


def run_start(args: argparse.Namespace) -> int:
    code, check = _call(args, "check", field=args.field)
    if code != EXIT_OK:
        return code
    print("\n".join(check_lines(args.field, check)))
    if not check.get("ok"):
        print(f"avoidctl start: not starting {args.field}: the preflight found problems",
              file=sys.stderr)
        return EXIT_REFUSED
    print(f"will {_MODE_TEXT[args.mode]}")
    if not args.yes:
        if not sys.stdin.isatty():
            print("avoidctl start: refusing to start without confirmation: stdin is not a "
                  "terminal (pass --yes)", file=sys.stderr)
            return EXIT_REFUSED
        if not _confirm(args.field, sys.stdin):
            print("not started")
            return EXIT_REFUSED
    code, result = _call(args, "start", field=args.field, mode=args.mode)
    if code == EXIT_OK:
        detail = result.get("message") or result.get("summary") or ""
        print(f"started {args.field}" + (f": {detail}" if detail else ""))
    return code


def run_simple(args: argparse.Namespace) -> int:
    name: str = args.command_name
    code, result = _call(args, name)
    if code == EXIT_OK:
        # The daemon's reply: what it did ("holding", "aborted by the operator", "pump off,
        # PX4 Return") and the run's state when it replied (a pause takes effect a moment later).
        detail = result.get("message") or result.get("action") or "ok"
        state = result.get("state")
        print(f"{name}: {detail}" + (f" (run {state})" if state else ""))
    return code


# -- watch ----------------------------------------------------------------------------------


class Screen:
    """Redraws the terminal from the latest status and the recent events."""

    def __init__(self, out: TextIO) -> None:
        self._out = out
        self.status: Status | None = None
        self.updated: float | None = None
        self.events: collections.deque[dict[str, Any]] = collections.deque(maxlen=_EVENTS_KEPT)

    def feed(self, line: dict[str, Any]) -> None:
        if line.get("type") == "status":
            self.status = line["status"]
            self.updated = line.get("t")
        elif line.get("type") == "event":
            self.events.append(line)
        self.draw()

    def draw(self) -> None:
        if self.status is None:
            return
        size = shutil.get_terminal_size()
        # One row fewer than the terminal: a full last line would scroll it on some terminals.
        lines = render(self.status, list(self.events), size.columns, height=size.lines - 1,
                       updated=self.updated)
        self._out.write(_HOME + "".join(line + _CLEAR_EOL + "\n" for line in lines)
                        + _CLEAR_BELOW)
        self._out.flush()

    def __enter__(self) -> Screen:
        self._out.write(_HIDE_CURSOR + _HOME + _CLEAR_BELOW)
        return self

    def __exit__(self, *exc: object) -> None:
        self._out.write(_SHOW_CURSOR)
        self._out.flush()


class LinePrinter:
    """One plain line per event; a status line only when its summary changes."""

    def __init__(self, out: TextIO, raw: bool) -> None:
        self._out = out
        self._raw = raw
        self._last_summary: str | None = None

    def feed(self, line: dict[str, Any]) -> None:
        if self._raw:
            text = json.dumps(line, separators=(",", ":"))
        elif line.get("type") == "status":
            summary = status_summary(line["status"])
            if summary == self._last_summary:
                return
            self._last_summary = summary
            text = event_line(line)
        else:
            text = event_line(line)
        print(text, file=self._out, flush=True)


async def watch(path: str, sink: Screen | LinePrinter) -> int:
    """Feed ``sink`` until the daemon closes the stream; the exit status."""
    try:
        async with await ControlClient.connect(path) as client:
            async for line in client.subscribe():
                sink.feed(line)
    except ControlConnectionError as err:
        print(f"avoidctl watch: {err}", file=sys.stderr)
        return EXIT_USAGE
    except CommandError as err:
        print(f"avoidctl watch: avoidd dropped this watch ({err.code.value}): {err.message}",
              file=sys.stderr)
        return EXIT_REFUSED
    print(f"avoidctl watch: avoidd closed the connection (socket {path})", file=sys.stderr)
    return EXIT_REFUSED


def run_until_interrupted(main: Coroutine[Any, Any, int]) -> int | None:
    """``asyncio.run(main)``; None when SIGINT or SIGTERM stopped it (it is cancelled)."""
    interrupted = False

    async def wrapper() -> int | None:
        nonlocal interrupted
        task = asyncio.create_task(main, name="avoidctl:watch")
        loop = asyncio.get_running_loop()

        def stop() -> None:
            nonlocal interrupted
            interrupted = True
            task.cancel()

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop)
        try:
            return await task
        except asyncio.CancelledError:
            if interrupted and task.cancelled():
                return None
            raise
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    return asyncio.run(wrapper())


def run_watch(args: argparse.Namespace) -> int:
    if sys.stdout.isatty() and not args.json:
        with Screen(sys.stdout) as screen:
            code = run_until_interrupted(watch(args.socket, screen))
    else:
        code = run_until_interrupted(watch(args.socket, LinePrinter(sys.stdout, args.json)))
    if code is None:
        print("avoidctl watch: stopped", file=sys.stderr)
        return EXIT_OK
    return code
