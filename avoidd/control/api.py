"""The operator's interface to the running daemon (``avoidd serve``): the commands the control
socket carries, the controller that carries them out, and the events it streams.

Three sides meet here and nowhere else:

* the **control socket** (:mod:`avoidd.control.server`) parses JSON lines, checks the peer's
  credentials and calls a :class:`Controller`;
* the **daemon** (:mod:`avoidd.daemon`) is the :class:`Controller`: it owns the vehicle link,
  the sensors and at most one spray run, and publishes on an :class:`EventBus`;
* **avoidctl** (:mod:`avoidd.control.client`, :mod:`avoidd.cli.operator`) sends requests and
  renders replies and events.

Wire format (one JSON object per line, UTF-8, ``\\n``-terminated, at most
:data:`MAX_LINE_BYTES`):

* request ``{"id": <any JSON, optional>, "cmd": "<name>", "args": {...}}``;
* reply ``{"id": <same>, "ok": true, "result": {...}}`` or
  ``{"id": <same>, "ok": false, "error": {"code": "<ErrorCode>", "message": "..."}}``;
* ``subscribe``: the reply ``{"ok": true, "result": {"status": <Status>}}``, then one line per
  event, ``{"type": "event", "name": "run.state", "t": <unix s>, ...fields}`` or
  ``{"type": "status", "t": <unix s>, "status": <Status>}`` (a snapshot, at most
  :data:`STATUS_RATE_HZ` a second and on every change), until either side closes.

Permissions (our choice; the socket itself is mode 0660 to the configured group): the commands
in :data:`MOVING_COMMANDS` start or redirect the vehicle and need the peer's uid or gid to be
permitted (``SO_PEERCRED``); ``pause`` and ``abort`` only ever make an airborne vehicle hold,
and are never refused to a peer that can reach the socket, because stopping must not wait for
the right login.
"""

from __future__ import annotations

import asyncio
import enum
import time
from collections.abc import AsyncIterator
from typing import Any, Literal, Protocol, TypedDict

from avoidd.errors import AvoiddError

#: Longest request line the server reads, bytes (a longer one is refused and the peer dropped).
MAX_LINE_BYTES = 64 * 1024
#: Status snapshots on a subscription, at most this many a second.
STATUS_RATE_HZ = 2.0
#: Events a subscriber may fall behind before it is dropped (the daemon never waits for one).
SUBSCRIBER_QUEUE = 256

COMMANDS = ("status", "fields", "check", "start", "pause", "resume", "abort", "rtl", "land",
            "subscribe")
#: Commands that start or redirect the vehicle: the peer must be permitted (module docstring).
MOVING_COMMANDS = frozenset({"start", "resume", "rtl", "land"})

StartMode = Literal["auto", "resume", "fresh"]


class ErrorCode(enum.Enum):
    BAD_REQUEST = "bad_request"      # not JSON, not an object, missing/wrong-typed field
    UNKNOWN_COMMAND = "unknown_command"
    TOO_LONG = "too_long"            # a line over MAX_LINE_BYTES
    FORBIDDEN = "forbidden"          # SO_PEERCRED not permitted for a moving command
    NOT_FOUND = "not_found"          # no such field
    BUSY = "busy"                    # a run is in progress / too many clients
    REFUSED = "refused"              # the daemon will not do it now (preflight, state, link)
    INTERNAL = "internal"            # a bug: logged with its traceback, the daemon goes on


class CommandError(AvoiddError):
    """A request the controller or the server refuses: ``code`` and a message for the operator."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message

    def as_dict(self) -> dict[str, str]:
        return {"code": self.code.value, "message": self.message}


class LinkStatus(TypedDict):
    connected: bool
    armed: bool
    in_air: bool
    mode: str                    # FlightMode value
    battery_percent: float | None


class SensorStatus(TypedDict):
    radar_ok: bool
    camera_ok: bool
    blind: str | None            # why the run cannot see, None when it can


class ObstacleStatus(TypedDict):
    index: int
    north: float                 # route frame, metres from the field's take-off point
    east: float
    width_m: float


class DetourStatus(TypedDict):
    obstacles: list[int]
    start: str                   # "motion" | "brake"


class RunStatus(TypedDict):
    field: str
    state: str                   # RunState value, or "paused"
    row: int | None              # 0-based row being flown, None in transits
    rows_total: int
    rows_completed: list[int]
    next_item: int
    items_total: int
    sprayed_m2: float
    area_m2: float
    speed_mps: float | None
    alt_m: float | None
    obstacles: list[ObstacleStatus]
    detour: DetourStatus | None
    detours_flown: int
    reason: str                  # why it ended, "" while running


class InterruptedRun(TypedDict):
    field: str
    next_item: int
    items_total: int
    rows_completed: list[int]
    rows_total: int
    summary: str                 # "field X: interrupted at row 3 of 5"


class Status(TypedDict):
    daemon: str                  # "starting" | "ready" | "degraded" | "stopping"
    problems: list[str]          # why not ready / degraded, "" when ready
    link: LinkStatus
    sensors: SensorStatus
    run: RunStatus | None
    interrupted: list[InterruptedRun]


class Controller(Protocol):
    """What the control socket asks of the daemon. Every method raises :class:`CommandError`
    to refuse; anything else is a bug (the server replies ``internal`` and goes on)."""

    async def status(self) -> Status: ...

    async def fields(self) -> list[dict[str, Any]]:
        """Each field file: name, file, rows, area_m2, and its progress (None, or done, or
        an :class:`InterruptedRun`)."""
        ...

    async def check(self, field: str) -> dict[str, Any]:
        """Preflight without flying: ``{"ok": bool, "problems": [str], "route": {rows,
        spray_length_m, area_m2, expected_time_s, exclusion_zones}, "progress": ...}``."""
        ...

    async def start(self, field: str, mode: StartMode) -> dict[str, Any]: ...
    async def pause(self) -> dict[str, Any]: ...
    async def resume(self) -> dict[str, Any]: ...
    async def abort(self) -> dict[str, Any]: ...
    async def rtl(self) -> dict[str, Any]: ...
    async def land(self) -> dict[str, Any]: ...

    def subscribe(self) -> Subscription: ...


class Subscription:
    """One subscriber's bounded queue of event lines (dicts). The publisher never waits: a
    subscriber more than :data:`SUBSCRIBER_QUEUE` behind is marked ``overflowed`` and gets no
    more (its connection is closed with a reason)."""

    def __init__(self, bus: EventBus, maxsize: int = SUBSCRIBER_QUEUE) -> None:
        self._bus = bus
        self._queue: asyncio.Queue[dict[str, Any] | None] = asyncio.Queue(maxsize)
        self.overflowed = False
        self.closed = False

    def put(self, event: dict[str, Any]) -> None:
        if self.closed or self.overflowed:
            return
        try:
            self._queue.put_nowait(event)
        except asyncio.QueueFull:
            self.overflowed = True
            self._bus.unsubscribe(self)
            # Make room for the end marker so a reader blocked in get() wakes up.
            self._queue.get_nowait()
            self._queue.put_nowait(None)

    async def get(self) -> dict[str, Any] | None:
        """The next event; None once closed or overflowed."""
        if self.closed:
            return None
        return await self._queue.get()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._bus.unsubscribe(self)
        if self._queue.full():
            self._queue.get_nowait()
        self._queue.put_nowait(None)

    async def __aiter__(self) -> AsyncIterator[dict[str, Any]]:
        while (event := await self.get()) is not None:
            yield event


class EventBus:
    """Fan-out of the daemon's events to the subscribers (in the event loop's thread)."""

    def __init__(self) -> None:
        self._subs: set[Subscription] = set()

    def subscribe(self, maxsize: int = SUBSCRIBER_QUEUE) -> Subscription:
        sub = Subscription(self, maxsize)
        self._subs.add(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        self._subs.discard(sub)

    @property
    def subscribers(self) -> int:
        return len(self._subs)

    def event(self, name: str, **fields: Any) -> None:
        """A discrete event (``run.state``, ``run.obstacle_reported``, ``sensing.radar_lost``…)."""
        self.publish({"type": "event", "name": name, "t": time.time(), **fields})

    def status(self, status: Status) -> None:
        self.publish({"type": "status", "t": time.time(), "status": dict(status)})

    def publish(self, line: dict[str, Any]) -> None:
        for sub in list(self._subs):
            sub.put(line)


__all__ = [
    "COMMANDS",
    "MAX_LINE_BYTES",
    "MOVING_COMMANDS",
    "STATUS_RATE_HZ",
    "SUBSCRIBER_QUEUE",
    "CommandError",
    "Controller",
    "DetourStatus",
    "ErrorCode",
    "EventBus",
    "InterruptedRun",
    "LinkStatus",
    "ObstacleStatus",
    "RunStatus",
    "SensorStatus",
    "StartMode",
    "Status",
    "Subscription",
]
