"""Logging, configured in one place.

Every module gets its logger with ``structlog.get_logger()`` and logs events as a short dotted
name plus key/value pairs (``log.info("config.loaded", path=...)``). ``configure()`` is called once
by each entry point: JSON lines when stdout is not a terminal (journald under systemd keeps them
as structured records), a readable console rendering on a terminal. Tests assert on events with
``structlog.testing.capture_logs()`` rather than parsing text.

**Sinks.** ``avoidd serve`` streams the run's events to its subscribers (the control socket's
``subscribe``); the run, the perception and the daemon already log every one of them, so the
events are taken from the log rather than published a second time: :func:`add_sink` registers
a callable that :func:`forward_to_sinks`, the first processor, hands every event of level
info and above, whatever level is written out (the level filter is a later processor when the
configured level is above info). :func:`install_forwarder` puts the processor in front of a
configuration made elsewhere (a test's defaults, ``capture_logs``). A sink is called in the
thread that logs and must not raise or block.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable, MutableMapping
from typing import Any, TextIO

import structlog

_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING,
           "error": logging.ERROR, "critical": logging.CRITICAL}


def configure(
    level: str = "info", *, json: bool | None = None, stream: TextIO | None = None
) -> None:
    """Configure structlog for the whole process.

    ``json=None`` chooses by the stream: JSON when it is not a terminal. ``stream`` defaults to
    stdout, which systemd hands to journald.
    """
    try:
        numeric = _LEVELS[level.lower()]
    except KeyError:
        msg = f"unknown log level {level!r}; expected one of {', '.join(_LEVELS)}"
        raise ValueError(msg) from None
    out = stream if stream is not None else sys.stdout
    # Events of info and above reach the sinks whatever is written out (module docstring).
    gate = min(numeric, logging.INFO)
    use_json = not out.isatty() if json is None else json
    renderer: structlog.typing.Processor = (
        structlog.processors.JSONRenderer() if use_json else structlog.dev.ConsoleRenderer()
    )
    structlog.configure(
        processors=[
            forward_to_sinks,
            *([_DropBelow(numeric)] if numeric > gate else []),
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.StackInfoRenderer(),
            structlog.processors.format_exc_info if use_json else structlog.dev.set_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(gate),
        logger_factory=structlog.WriteLoggerFactory(file=out),
        cache_logger_on_first_use=False,
    )


Sink = Callable[[str, dict[str, Any]], None]
_sinks: list[Sink] = []
_METHOD_LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "msg": logging.INFO,
                  "warning": logging.WARNING, "warn": logging.WARNING, "error": logging.ERROR,
                  "exception": logging.ERROR, "critical": logging.CRITICAL,
                  "fatal": logging.CRITICAL}


def add_sink(sink: Sink) -> None:
    """Call ``sink(event_name, fields)`` for every event of level info and above."""
    _sinks.append(sink)


def remove_sink(sink: Sink) -> None:
    """Stop calling ``sink``; nothing happens if it is not registered."""
    if sink in _sinks:
        _sinks.remove(sink)


def forward_to_sinks(_logger: Any, method_name: str,
                     event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
    """The structlog processor that feeds the sinks (module docstring)."""
    if _sinks and _METHOD_LEVELS.get(method_name, logging.INFO) >= logging.INFO:
        name = str(event_dict.get("event", ""))
        fields = {k: v for k, v in event_dict.items() if k != "event"}
        for sink in list(_sinks):
            sink(name, fields)
    return event_dict


def install_forwarder() -> None:
    """Put :func:`forward_to_sinks` first in the current structlog configuration, if it is not
    there yet (a configuration :func:`configure` did not make)."""
    processors = list(structlog.get_config()["processors"])
    if forward_to_sinks not in processors:
        structlog.configure(processors=[forward_to_sinks, *processors])


class _DropBelow:
    """Drop events below ``level`` (after the sinks have seen them)."""

    def __init__(self, level: int) -> None:
        self.level = level

    def __call__(self, _logger: Any, method_name: str,
                 event_dict: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
        if _METHOD_LEVELS.get(method_name, logging.INFO) < self.level:
            raise structlog.DropEvent
        return event_dict
