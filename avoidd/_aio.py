"""Small asyncio pieces shared by the sensor readers, the fusion loop and the flight layer."""

from __future__ import annotations

import asyncio
import sys
from collections import deque
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, Generic, TypeVar

import structlog

log = structlog.get_logger()

T = TypeVar("T")

#: The interpreter's thread switch interval in the flight processes, seconds (CPython's
#: default is 5 ms). A thread that wants the interpreter lock waits up to this long for a
#: busy one to drop it, and the event loop is such a thread each time it wakes from select:
#: beside one busy Python thread (the fusion loop's bookkeeping) a 2 ms plan in the planning
#: process came back after 14 ms (median of 30, this machine) at 5 ms, after 5.7 ms at 1 ms.
FLIGHT_SWITCH_INTERVAL_S = 0.001


def use_flight_switch_interval() -> None:
    """Set :data:`FLIGHT_SWITCH_INTERVAL_S` for this process (``avoidd run``, ``serve``, the
    simulated runs): the loop that streams setpoints and takes decisions answers sooner, for
    a few more lock hand-offs a second."""
    sys.setswitchinterval(FLIGHT_SWITCH_INTERVAL_S)


async def wait_for(aw: Awaitable[T], timeout: float | None) -> T:
    """``asyncio.wait_for`` that never loses a cancellation.

    Before Python 3.12, ``asyncio.wait_for`` returns the inner result when the caller is
    cancelled at the moment the inner awaitable completes (CPython gh-86296): a ``while True``
    loop around ``wait_for(event.wait(), t)`` with an event set 50 times a second then ignores
    ``cancel()``, and whoever awaits it — a shutdown on SIGTERM — waits forever (seen: a closed
    loop run's perception task outlived its run by 8 minutes). Here the cancellation always
    propagates (the inner task is cancelled and its outcome retrieved); a timeout raises
    ``TimeoutError`` (which is ``asyncio.TimeoutError`` from 3.11) after cancelling it.
    """
    task = asyncio.ensure_future(aw)
    task.add_done_callback(_retrieve)
    try:
        done, _ = await asyncio.wait({task}, timeout=timeout)
    except asyncio.CancelledError:
        task.cancel()
        raise
    if not done:
        task.cancel()
        raise asyncio.TimeoutError
    return task.result()


def _retrieve(task: asyncio.Future[Any]) -> None:
    """Mark a finished task's exception as retrieved (it is re-raised or deliberately
    dropped by :func:`wait_for`), so asyncio does not log it as never retrieved."""
    if not task.cancelled():
        task.exception()


class TaskOwner:
    """Owns an object's long-lived tasks from ``open()`` to ``aclose()``, on Python 3.10 too.

    ``asyncio.TaskGroup`` (3.11) fits a block of code; this fits an object: it keeps a reference
    to every task (so none is collected mid-flight), logs and records the first failure and calls
    ``on_failure`` so the owner can react, and on close cancels and awaits them all.
    ``CancelledError`` is never swallowed: a cancelled task ends cancelled, and a close that is
    itself cancelled propagates it.
    """

    def __init__(self, name: str,
                 on_failure: Callable[[BaseException], None] | None = None) -> None:
        self._name = name
        self._on_failure = on_failure
        self._tasks: set[asyncio.Task[Any]] = set()
        self._closed = False
        self.failure: BaseException | None = None

    @property
    def running(self) -> int:
        """Tasks not yet finished."""
        return len(self._tasks)

    def spawn(self, coro: Coroutine[Any, Any, Any], name: str) -> asyncio.Task[Any]:
        if self._closed:
            coro.close()
            msg = f"{self._name}: closed, cannot start {name}"
            raise RuntimeError(msg)
        task = asyncio.create_task(coro, name=f"{self._name}:{name}")
        self._tasks.add(task)
        task.add_done_callback(self._done)
        return task

    def _done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if task.cancelled():
            return
        exc = task.exception()
        if exc is not None:
            log.error("task.failed", task=task.get_name(), error=repr(exc))
            if self.failure is None:
                self.failure = exc
            if self._on_failure is not None:
                self._on_failure(exc)

    async def aclose(self) -> None:
        """Cancel every task and wait for them to finish. Safe to call twice."""
        self._closed = True
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.wait(tasks)


class DropOldestQueue(Generic[T]):
    """A bounded FIFO between tasks that drops its oldest item when full (a stale sensor frame
    is worse than none); can be closed to end its consumers. Single event loop only."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            msg = f"maxsize must be at least 1, got {maxsize}"
            raise ValueError(msg)
        self._items: deque[T] = deque(maxlen=maxsize)
        self._ready = asyncio.Event()
        self._closed = False
        self.dropped = 0

    def __len__(self) -> int:
        return len(self._items)

    def put_nowait(self, item: T) -> None:
        if len(self._items) == self._items.maxlen:
            self.dropped += 1
        self._items.append(item)
        self._ready.set()

    def close(self) -> None:
        self._closed = True
        self._ready.set()

    async def get(self) -> T | None:
        """The oldest item, waiting for one; None once closed and empty."""
        while not self._items:
            if self._closed:
                return None
            self._ready.clear()
            await self._ready.wait()
        return self._items.popleft()
