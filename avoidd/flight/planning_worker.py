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

**Failure is never a crash in flight.** A worker process that dies (killed, out of memory) or
cannot start is logged (``planning.worker_failed``) and replaced by planning in a thread, as
before, for the rest of its life: slower, never absent. A worker never started plans in
threads too (the executor's default when the run has none). A plan's own errors (``NoPathError``,
``ValueError``) come back as they are raised (:class:`~avoidd.errors.NoPathError` pickles).

**Cancellation.** A cancelled :meth:`plan` (a preparation overtaken by the trigger) returns at
once; the worker finishes that plan (milliseconds) and its result is dropped.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import signal
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING, Any

import structlog

from avoidd.planning import Row
from avoidd.planning.detour import plan_detour
from avoidd.planning.raster import Circle

if TYPE_CHECKING:
    from types import TracebackType

    from avoidd.planning.detour import Detour

log = structlog.get_logger(__name__)

#: How long the worker may take to start and plan its first (warm-up) detour, seconds.
START_TIMEOUT_S = 30.0
#: How long :meth:`PlanningWorker.aclose` lets a running plan finish before killing it, s.
STOP_TIMEOUT_S = 5.0


def _ignore_interrupts() -> None:
    """In the worker: Ctrl-C in a terminal reaches the whole process group, and the daemon
    stops the worker itself (a traceback from the worker would only hide the daemon's log)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _kill(pool: ProcessPoolExecutor) -> None:
    # The standard library has no public way to end a pool's processes before 3.14.
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.kill()


def _warm_up() -> None:
    """A small detour, planned in the worker: its imports and first-call costs paid."""
    row = Row(index=0, line=0, start_ned=(0.0, 0.0), end_ned=(0.0, -40.0))
    plan_detour((0.0, -5.0), row, [Circle(0.0, -15.0, 0.5)], resolution_m=0.25,
                extent_m=(30.0, 20.0), inflation_m=3.0)


class PlanningWorker:
    """One planning process for a run (module docstring); ``async with`` starts and stops it."""

    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None
        self._failed = False

    @property
    def in_process(self) -> bool:
        """Whether plans run in the worker process (False: in a thread, after a failure)."""
        return self._pool is not None and not self._failed

    async def __aenter__(self) -> PlanningWorker:
        await self.start()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.aclose()

    async def start(self) -> None:
        """Start the process and plan one small detour in it; on failure plan in threads."""
        if self._pool is not None:
            return
        loop = asyncio.get_running_loop()
        self._pool = ProcessPoolExecutor(max_workers=1,
                                         mp_context=multiprocessing.get_context("spawn"),
                                         initializer=_ignore_interrupts)
        try:
            await asyncio.wait_for(loop.run_in_executor(self._pool, _warm_up), START_TIMEOUT_S)
        except (BrokenProcessPool, OSError, TimeoutError) as err:
            self._fail(err, "starting")
            return
        log.info("planning.worker_started", pid=self._pid())

    async def plan(self, position_ne: tuple[float, float], row: Row,
                   obstacles: list[Circle], **kwargs: Any) -> Detour:
        """:func:`~avoidd.planning.detour.plan_detour` with these arguments, in the worker
        (or a thread after a failure); its errors raised here."""
        if self.in_process:
            assert self._pool is not None
            loop = asyncio.get_running_loop()
            try:
                return await loop.run_in_executor(self._pool, _plan, position_ne, row,
                                                  obstacles, kwargs)
            except BrokenProcessPool as err:
                self._fail(err, "planning")
        return await asyncio.to_thread(plan_detour, position_ne, row, obstacles, **kwargs)

    async def aclose(self) -> None:
        """Stop the worker: the plan it is running may finish (for at most
        :data:`STOP_TIMEOUT_S`), queued ones are dropped; then it is killed."""
        pool, self._pool = self._pool, None
        if pool is None:
            return
        try:
            await asyncio.wait_for(
                asyncio.to_thread(pool.shutdown, wait=True, cancel_futures=True),
                STOP_TIMEOUT_S)
        except TimeoutError:
            _kill(pool)

    def _fail(self, err: BaseException, doing: str) -> None:
        self._failed = True
        log.error("planning.worker_failed", doing=doing, error=repr(err),
                  action="planning in a thread for the rest of the run")
        if self._pool is not None:  # a stuck worker is not left running beside the threads
            _kill(self._pool)
            self._pool.shutdown(wait=False, cancel_futures=True)

    def _pid(self) -> int | None:
        processes = getattr(self._pool, "_processes", None) or {}
        return next(iter(processes), None)


def _plan(position_ne: tuple[float, float], row: Row, obstacles: list[Circle],
          kwargs: dict[str, Any]) -> Detour:
    return plan_detour(position_ne, row, obstacles, **kwargs)


__all__ = ["START_TIMEOUT_S", "STOP_TIMEOUT_S", "PlanningWorker"]
