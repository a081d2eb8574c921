"""Detours planned in a process of their own: the planner never shares the interpreter lock.

The improved A* (§2.4, :func:`avoidd.planning.detour.plan_detour`) is pure Python and numpy.
Run in a worker thread, as it was, it shares CPython's interpreter lock with the event loop,
which runs the fusion loop's bookkeeping, the tracker, MAVSDK's telemetry and the setpoint
streams: each time the planner hands the lock over (every numpy call releases it) it waits up
to the switch interval (5 ms) to get it back. On this 2-core machine, with the simulator
beside it, a detour the planner finds in 2.5 ms alone took 12–29 ms with one busy thread beside
it and 70 ms in a 6 m/s closed-loop flight (the detour planned at the trigger: the latency to
the first avoidance setpoint), and the preparations planned ahead of every trigger slowed the
event loop's handling of detections in turn (one decision came 65 ms after the newest
detection).

:class:`PlanningWorker` owns one worker process (``spawn``: a fresh interpreter, never a fork
of a process that runs MAVSDK's and the camera's threads), started and warmed up with one small
plan before the vehicle flies (:meth:`start`: the interpreter start and the imports,
0.34–0.40 s here, are paid then), and shut down by :meth:`aclose`. One process: a plan asked
for while another runs (a preparation overtaken by the trigger) waits the milliseconds it
has left.

**Failure is never a crash in flight.** A worker process that dies (killed, out of memory),
does not answer a plan within :data:`PLAN_TIMEOUT_S` (stopped, wedged: it is killed) or
cannot start is logged (``planning.worker_failed``) and replaced by planning in a thread, as
before, for the rest of its life: slower, never absent. A worker never started plans in
threads too (the executor's default when the run has none). A plan's own errors (``NoPathError``,
``ValueError``) come back as they are raised (:class:`~avoidd.errors.NoPathError` pickles).

**One pipe, read by the event loop.** Requests go down a ``multiprocessing`` pipe from the
event loop's own thread and replies are read by the loop (``add_reader`` on the pipe): no
thread of this process stands between the loop and the worker. A ``ProcessPoolExecutor``, as
the first version used, hands each call and each result through two threads of its own
(the queue's feeder and the pool's manager), and each of them waits for the interpreter lock.
A plan the worker makes in 2 ms, median of 30 on this machine: through the pool 3.5 ms alone
and 27.5 ms beside one busy Python thread (the fusion loop's bookkeeping); through the
pipe 14 ms beside that thread, 5.7 ms with the flight processes' 1 ms switch interval
(:data:`avoidd._aio.FLIGHT_SWITCH_INTERVAL_S`: the loop itself waits for the lock each time
it wakes).

**Cancellation.** A cancelled :meth:`plan` (a preparation overtaken by the trigger) returns at
once; the worker finishes that plan (milliseconds) and its result is dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import multiprocessing
import signal
from typing import TYPE_CHECKING, Any

import structlog

from avoidd._aio import wait_for
from avoidd.planning import Row
from avoidd.planning.detour import plan_detour
from avoidd.planning.raster import Circle

if TYPE_CHECKING:
    from multiprocessing.connection import Connection
    from multiprocessing.process import BaseProcess
    from types import TracebackType

    from avoidd.planning.detour import Detour

log = structlog.get_logger(__name__)

#: How long the worker may take to start and plan its first (warm-up) detour, seconds.
START_TIMEOUT_S = 30.0
#: How long :meth:`PlanningWorker.aclose` lets a running plan finish before killing it, s.
STOP_TIMEOUT_S = 5.0
#: A plan not back from the worker in this long is a wedged worker (stopped, swapping): it is
#: killed and the plan made in a thread, s. Plans take 1–10 ms there; the run waits on them.
PLAN_TIMEOUT_S = 1.0


class WorkerLostError(RuntimeError):
    """The planning process is gone (killed, crashed, closed): plan in a thread instead."""


def _warm_up() -> None:
    """A small detour, planned in the worker: its imports and first-call costs paid."""
    row = Row(index=0, line=0, start_ned=(0.0, 0.0), end_ned=(0.0, -40.0))
    plan_detour((0.0, -5.0), row, [Circle(0.0, -15.0, 0.5)], resolution_m=0.25,
                extent_m=(30.0, 20.0), inflation_m=3.0)


def _serve(conn: Connection) -> None:
    """The worker process: ``(id, request)`` in, ``(id, ok, result or error)`` out, until
    ``None`` or the end of the pipe. Ctrl-C in a terminal reaches the whole process group;
    the daemon stops the worker itself (a traceback from here would only hide its log)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            message = conn.recv()
        except EOFError:
            return
        if message is None:
            return
        ident, request = message
        try:
            if request is None:
                _warm_up()
                reply: tuple[int, bool, Any] = (ident, True, None)
            else:
                position_ne, row, obstacles, kwargs = request
                reply = (ident, True, plan_detour(position_ne, row, obstacles, **kwargs))
        except Exception as err:  # the planner's own errors go back as raised
            reply = (ident, False, err)
        try:
            conn.send(reply)
        except (TypeError, AttributeError, ValueError) as err:  # an error that does not pickle
            conn.send((ident, False, RuntimeError(f"{reply[2]!r} (unpicklable: {err})")))


class PlanningWorker:
    """One planning process for a run (module docstring); ``async with`` starts and stops it."""

    def __init__(self) -> None:
        self._process: BaseProcess | None = None
        self._conn: Connection | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pending: dict[int, asyncio.Future[Any]] = {}
        self._ids = itertools.count()
        self._failed = False

    @property
    def in_process(self) -> bool:
        """Whether plans run in the worker process (False: in a thread, after a failure)."""
        return self._process is not None and not self._failed

    async def __aenter__(self) -> PlanningWorker:
        await self.start()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.aclose()

    async def start(self) -> None:
        """Start the process and plan one small detour in it; on failure plan in threads."""
        if self._process is not None:
            return
        ctx = multiprocessing.get_context("spawn")
        conn, child = ctx.Pipe()
        process = ctx.Process(target=_serve, args=(child,), name="avoidd-planner", daemon=True)
        self._process, self._conn = process, conn
        self._loop = asyncio.get_running_loop()
        try:
            try:
                await asyncio.to_thread(process.start)  # a new interpreter: not on the loop
            finally:
                child.close()
            self._loop.add_reader(conn.fileno(), self._readable)
            await wait_for(self._request(None), START_TIMEOUT_S)
        except (WorkerLostError, OSError, TimeoutError) as err:
            self._fail(err, "starting")
            return
        log.info("planning.worker_started", pid=process.pid)

    async def plan(self, position_ne: tuple[float, float], row: Row,
                   obstacles: list[Circle], **kwargs: Any) -> Detour:
        """:func:`~avoidd.planning.detour.plan_detour` with these arguments, in the worker
        (or a thread after a failure); its errors raised here."""
        if self.in_process:
            try:
                detour: Detour = await wait_for(
                    self._request((position_ne, row, obstacles, kwargs)), PLAN_TIMEOUT_S)
            except WorkerLostError:
                pass  # said by _fail; planned here instead
            except TimeoutError:
                self._fail(TimeoutError(f"no plan back in {PLAN_TIMEOUT_S} s"), "planning")
            else:
                return detour
        return await asyncio.to_thread(plan_detour, position_ne, row, obstacles, **kwargs)

    async def aclose(self) -> None:
        """Stop the worker: the plan it is running may finish (for at most
        :data:`STOP_TIMEOUT_S`), queued ones are dropped; then it is killed."""
        process, self._process = self._process, None
        if process is None:
            return
        self._detach(WorkerLostError("the planning process was closed"), stop=True)
        if process.pid is None:  # never started
            return
        await asyncio.to_thread(process.join, STOP_TIMEOUT_S)
        if process.is_alive():
            process.kill()
            await asyncio.to_thread(process.join, STOP_TIMEOUT_S)

    def _request(self, request: object) -> asyncio.Future[Any]:
        """Send one request; the future is settled by :meth:`_readable` (or :meth:`_fail`)."""
        assert self._conn is not None
        assert self._loop is not None
        future = self._loop.create_future()
        ident = next(self._ids)
        self._pending[ident] = future
        try:
            # A few kB into a pipe that holds 64: written at once, from the loop's thread.
            self._conn.send((ident, request))
        except OSError as err:
            self._fail(err, "planning")
        return future

    def _readable(self) -> None:
        """The loop's reader: every reply waiting in the pipe settles its future (one that
        was cancelled meanwhile is dropped); the end of the pipe is the worker's death."""
        conn = self._conn
        try:
            while conn is not None and conn.poll():
                ident, ok, value = conn.recv()
                future = self._pending.pop(ident, None)
                if future is None or future.done():
                    continue
                if ok:
                    future.set_result(value)
                else:
                    future.set_exception(value)
        except Exception as err:  # the end of the pipe, or a reply that does not unpickle
            self._fail(err, "planning")

    def _fail(self, err: BaseException, doing: str) -> None:
        if self._failed:
            return
        self._failed = True
        log.error("planning.worker_failed", doing=doing, error=repr(err),
                  action="planning in a thread for the rest of the run")
        self._detach(WorkerLostError(repr(err)), stop=False)
        if self._process is not None and self._process.pid is not None:
            self._process.kill()  # a stuck worker is not left running beside the threads

    def _detach(self, err: WorkerLostError, *, stop: bool) -> None:
        """Stop reading the pipe (asking the worker to end first, with ``stop``), close it and
        settle what is still pending with ``err`` (the callers plan in threads)."""
        conn, self._conn = self._conn, None
        if conn is not None:
            if self._loop is not None:
                self._loop.remove_reader(conn.fileno())
            if stop:
                with contextlib.suppress(OSError):  # gone already
                    conn.send(None)
            conn.close()
        pending, self._pending = self._pending, {}
        for future in pending.values():
            if not future.done():
                future.set_exception(err)

    def _pid(self) -> int | None:
        return None if self._process is None else self._process.pid


__all__ = ["PLAN_TIMEOUT_S", "START_TIMEOUT_S", "STOP_TIMEOUT_S", "PlanningWorker",
           "WorkerLostError"]
