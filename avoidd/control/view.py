"""What the operator reads: the daemon's status and events as text, pure functions.

:func:`render` draws ``avoidctl watch``'s screen (and ``avoidctl status``) from the latest
:class:`~avoidd.control.api.Status` and the recent events; :func:`event_line` and
:func:`status_summary` are the one-line forms for a pipe or a log.

Choices
-------
* **Plain ASCII** (``#``/``.`` bar, ``m2``): the screen is read over SSH from terminals of
  any locale; nothing here depends on the terminal's encoding or its idea of wide characters.
* **Never wraps**: every line is cut to ``width`` (the last kept character becomes ``~``),
  so a narrow terminal loses the ends of lines, not the layout. The bar shrinks with the width.
* **Events** are shown generically (time, name, every other field as ``key=value``), so a new
  event the daemon publishes shows without a change here. The screen leaves out the ones that
  come by the dozen and say nothing the panel does not (:data:`SCREEN_QUIET`: each item
  reached or passed, each refinement of an obstacle's estimate) — watched in a real run, they
  pushed the detour and the state changes off the 24-line screen within seconds — and writes a
  state change as ``run.state mission->avoiding ...``; the line mode prints every event as
  it came (``key=value``, for grep). The panel itself comes from the
  status snapshot, except "nearest": the status has no vehicle position, so the latest
  ``run.obstacle_ahead`` event (``obstacle``: its index, ``surface_ahead_m``) gives the
  nearest obstacle ahead on the row; without one the panel lists the obstacles' positions.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from typing import Any

from avoidd.control.api import RunStatus, Status

#: Events the screen lists when no height is given.
EVENTS_SHOWN = 6
#: Events the screen does not list (module docstring); the line mode prints them.
SCREEN_QUIET = frozenset({"run.item_reached", "run.item_passed", "run.obstacle_updated"})
_LABEL = 9          # width of the left column ("Obstacles")
_ENDED = {"done", "held", "stopped", "link_lost"}


def fit(line: str, width: int) -> str:
    """``line`` cut to ``width`` characters (``~`` marks a cut)."""
    if width <= 0:
        return ""
    if len(line) <= width:
        return line
    return line[: width - 1] + "~"


def bar(fraction: float, width: int) -> str:
    """``[####....]`` of ``width`` characters in all."""
    inner = max(width - 2, 1)
    filled = round(min(max(fraction, 0.0), 1.0) * inner)
    return "[" + "#" * filled + "." * (inner - filled) + "]"


def clock(t: float) -> str:
    return time.strftime("%H:%M:%S", time.localtime(t))


def _num(value: float | None, unit: str, digits: int = 1) -> str:
    return "--" if value is None else f"{value:.{digits}f} {unit}"


def _ok(flag: bool) -> str:
    return "OK" if flag else "LOST"


def _row(label: str, text: str) -> str:
    return f"{label:<{_LABEL}} {text}"


def _link(status: Status) -> str:
    link = status["link"]
    if not link["connected"]:
        return "LOST (no vehicle link)"
    battery = link["battery_percent"]
    parts = ["OK", "armed" if link["armed"] else "disarmed",
             "in air" if link["in_air"] else "on ground", f"mode {link['mode']}",
             "battery --" if battery is None else f"battery {battery:.0f}%"]
    return ", ".join(parts)


def _sensors(status: Status) -> str:
    sensors = status["sensors"]
    text = f"radar {_ok(sensors['radar_ok'])}, camera {_ok(sensors['camera_ok'])}"
    if sensors["blind"]:
        text += f"; BLIND: {sensors['blind']}"
    return text


def _progress(run: RunStatus) -> float:
    total = run["items_total"]
    return min(run["next_item"] / total, 1.0) if total > 0 else 0.0


def _row_text(run: RunStatus) -> str:
    done, total = len(run["rows_completed"]), run["rows_total"]
    if run["row"] is not None:
        return f"row {run['row'] + 1} of {total}"
    if run["state"] == "done":
        return f"all {total} rows"
    return f"{done} of {total} rows done"


def _area(run: RunStatus) -> str:
    sprayed, area = run["sprayed_m2"], run["area_m2"]
    percent = f", {100.0 * sprayed / area:.0f}%" if area > 0 else ""
    return (f"{sprayed:.0f} m2 of {area:.0f} m2 "
            f"({sprayed / 10_000:.2f} of {area / 10_000:.2f} ha{percent})")


def _nearest(events: Sequence[Mapping[str, Any]]) -> str | None:
    for event in reversed(events):
        if event.get("name") == "run.obstacle_ahead":
            ahead = event.get("surface_ahead_m")
            if isinstance(ahead, (int, float)):
                return f"nearest #{event.get('obstacle', '?')} {ahead:.1f} m ahead"
    return None


def _obstacles(run: RunStatus, events: Sequence[Mapping[str, Any]]) -> str:
    seen = run["obstacles"]
    if not seen:
        return "none seen"
    text = f"{len(seen)} seen"
    nearest = _nearest(events)
    if nearest:
        text += f", {nearest}"
    listed = " ".join(f"#{o['index']} N{o['north']:.1f} E{o['east']:.1f}" for o in seen[-4:])
    return f"{text}: {listed}"


def _avoided(run: RunStatus) -> str:
    flown = run["detours_flown"]
    return f"{flown} detour{'s' if flown != 1 else ''} flown"


def _detour(run: RunStatus) -> str:
    detour = run["detour"]
    if detour is None:
        return "none"
    around = ",".join(f"#{i}" for i in detour["obstacles"]) or "?"
    start = "braked first" if detour["start"] == "brake" else "from motion"
    return f"IN PROGRESS around {around} ({start})"


def _run_lines(run: RunStatus | None, status: Status, width: int,
               events: Sequence[Mapping[str, Any]]) -> list[str]:
    if run is None:
        lines = [_row("Field", "no run")]
        lines += [_row("", i["summary"]) for i in status["interrupted"]]
        return lines
    state = run["state"].upper()
    if run["state"] in _ENDED and run["reason"]:
        state += f": {run['reason']}"
    fraction = _progress(run)
    row = _row_text(run)
    suffix = f" {100.0 * fraction:3.0f}%"
    bar_width = max(width - _LABEL - 1 - len(row) - 1 - len(suffix), 12)
    return [
        _row("Field", f"{run['field']}  [{state}]"),
        _row("Progress", f"{row} {bar(fraction, bar_width)}{suffix}"),
        _row("Sprayed", _area(run)),
        _row("Flight", f"{_num(run['speed_mps'], 'm/s')} at {_num(run['alt_m'], 'm')}"),
        _row("Obstacles", _obstacles(run, events)),
        _row("Avoided", _avoided(run)),
        _row("Detour", _detour(run)),
    ]


def render(status: Status, events: Sequence[Mapping[str, Any]], width: int, *,
           height: int | None = None, updated: float | None = None) -> list[str]:
    """The watch screen: the status panel, then the latest events (as many as ``height``
    leaves room for, else :data:`EVENTS_SHOWN`); no line longer than ``width``."""
    head = f"avoidd {status['daemon'].upper()}"
    if updated is not None:
        stamp = f"updated {clock(updated)}"
        head += " " * max(width - len(head) - len(stamp), 2) + stamp
    lines = [head,
             _row("Link", _link(status)),
             _row("Sensors", _sensors(status))]
    lines += [_row("Problem", p) for p in status["problems"] if p]
    lines += _run_lines(status["run"], status, width, events)
    room = EVENTS_SHOWN if height is None else max(height - len(lines) - 1, 0)
    listed = [e for e in events
              if e.get("type", "event") == "event" and e.get("name") not in SCREEN_QUIET]
    shown = listed[-room:] if room else []
    if shown:
        lines.append("Events")
        lines += ["  " + event_text(e, stamp=clock, compact=True) for e in shown]
    if height is not None:
        lines = lines[:height]
    return [fit(line, width) for line in lines]


def _value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.2f}".rstrip("0").rstrip(".") if value == value else "nan"
    if isinstance(value, str):
        return value if value and " " not in value else json.dumps(value)
    return json.dumps(value, separators=(",", ":"), default=str)


def event_text(event: Mapping[str, Any], *, stamp: Any = clock, compact: bool = False) -> str:
    """``TIME NAME key=value ...`` for an event line; ``compact`` (the screen) writes a
    ``run.state`` as ``PREVIOUS->STATE key=value ...``."""
    t = event.get("t")
    when = stamp(t) if isinstance(t, (int, float)) else "--:--:--"
    skip = {"type", "name", "t"}
    head = ""
    if compact and event.get("name") == "run.state" and "state" in event:
        previous = event.get("previous")
        head = f"{previous}->{event['state']} " if previous else f"{event['state']} "
        skip |= {"state", "previous"}
    fields = " ".join(f"{k}={_value(v)}" for k, v in event.items() if k not in skip)
    return f"{when} {event.get('name', '?')} {head}{fields}".rstrip()


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(t))


def status_summary(status: Status) -> str:
    """The status in one line, without the quantities that change all the time (area,
    speed, altitude), so that a new summary means something happened."""
    parts = [f"daemon={status['daemon']}",
             f"link={'ok' if status['link']['connected'] else 'lost'}",
             f"armed={'yes' if status['link']['armed'] else 'no'}",
             f"mode={status['link']['mode']}",
             f"radar={_ok(status['sensors']['radar_ok'])}",
             f"camera={_ok(status['sensors']['camera_ok'])}"]
    if status["sensors"]["blind"]:
        parts.append(f"blind={_value(status['sensors']['blind'])}")
    run = status["run"]
    if run is not None:
        parts += [f"field={_value(run['field'])}", f"state={run['state']}",
                  f"rows_done={len(run['rows_completed'])}/{run['rows_total']}",
                  f"obstacles={len(run['obstacles'])}", f"detours={run['detours_flown']}"]
        if run["row"] is not None:
            parts.append(f"row={run['row'] + 1}")
        if run["detour"] is not None:
            parts.append("detour=" + ",".join(str(i) for i in run["detour"]["obstacles"]))
        if run["reason"]:
            parts.append(f"reason={_value(run['reason'])}")
    return " ".join(parts)


def event_line(line: Mapping[str, Any]) -> str:
    """One plain line for ``avoidctl watch`` into a pipe: an event, or a status summary."""
    if line.get("type") == "status":
        t = line.get("t")
        when = _iso(t) if isinstance(t, (int, float)) else "-"
        return f"{when} status {status_summary(line['status'])}"
    return event_text(line, stamp=_iso)


__all__ = ["SCREEN_QUIET", "bar", "event_line", "event_text", "fit", "render",
           "status_summary"]
