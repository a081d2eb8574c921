"""avoidd._aio.wait_for: asyncio.wait_for without Python < 3.12's lost cancellation."""

from __future__ import annotations

import asyncio

import pytest

from avoidd._aio import wait_for


@pytest.mark.asyncio
async def test_cancellation_is_kept_when_the_inner_completes_at_once() -> None:
    """The race of CPython gh-86296: the inner awaitable completes and the caller is cancelled
    in the same loop iteration. ``asyncio.wait_for`` (3.11) returns the result and the
    cancellation is lost; ours raises CancelledError."""
    loop = asyncio.get_running_loop()
    inner: asyncio.Future[int] = loop.create_future()
    outer = asyncio.ensure_future(wait_for(inner, 10.0))
    await asyncio.sleep(0)
    inner.set_result(1)
    outer.cancel()
    with pytest.raises(asyncio.CancelledError):
        await outer


@pytest.mark.asyncio
async def test_a_loop_around_it_stops_when_cancelled() -> None:
    """A monitor loop waiting on an event that is set all the time ends on cancel()."""
    event = asyncio.Event()
    turns = 0

    async def monitor() -> None:
        nonlocal turns
        while True:
            event.clear()
            asyncio.get_running_loop().call_soon(event.set)
            await wait_for(event.wait(), 1.0)
            turns += 1

    task = asyncio.create_task(monitor())
    await asyncio.sleep(0.05)
    for _ in range(20):  # cancel at many different points of the loop
        task.cancel()
        await asyncio.sleep(0)
        if task.done():
            break
    assert task.cancelled()
    assert turns > 0


@pytest.mark.asyncio
async def test_result_timeout_and_exception() -> None:
    assert await wait_for(asyncio.sleep(0, result="x"), 1.0) == "x"
    with pytest.raises(TimeoutError):
        await wait_for(asyncio.sleep(10), 0.01)

    async def fail() -> None:
        raise ValueError("inner")

    with pytest.raises(ValueError, match="inner"):
        await wait_for(fail(), 1.0)


@pytest.mark.asyncio
async def test_timeout_cancels_the_inner_task() -> None:
    started = asyncio.Event()
    cancelled = asyncio.Event()

    async def slow() -> None:
        started.set()
        try:
            await asyncio.sleep(10)
        except asyncio.CancelledError:
            cancelled.set()
            raise

    with pytest.raises(TimeoutError):
        await wait_for(slow(), 0.05)
    await asyncio.wait_for(cancelled.wait(), 1.0)
    assert started.is_set()


def test_flight_processes_switch_threads_every_millisecond() -> None:
    """``avoidd run`` (and the simulated runs, the brake test) run their loop in an interpreter
    that hands the lock over every FLIGHT_SWITCH_INTERVAL_S, not CPython's 5 ms."""
    import sys

    from avoidd._aio import FLIGHT_SWITCH_INTERVAL_S
    from avoidd.cli.run import run_cancellable

    async def inside() -> float:
        return sys.getswitchinterval()

    before = sys.getswitchinterval()
    try:
        assert run_cancellable(inside()) == pytest.approx(FLIGHT_SWITCH_INTERVAL_S)
    finally:
        sys.setswitchinterval(before)
    assert FLIGHT_SWITCH_INTERVAL_S < 0.005
