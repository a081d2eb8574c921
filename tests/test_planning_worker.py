"""The detours' planning process (avoidd.flight.planning_worker): a real spawned process, real
pickling across it, a real kill of the worker mid-run."""

from __future__ import annotations

import contextlib
import os
import pickle
import signal

import pytest
from structlog.testing import capture_logs

from avoidd.errors import NoPathError
from avoidd.flight.planning_worker import PlanningWorker
from avoidd.planning import Circle, Row
from avoidd.planning.detour import Detour, plan_detour

ROW = Row(index=0, line=0, start_ned=(0.0, 0.0), end_ned=(0.0, -60.0))
ARGS = {"resolution_m": 0.25, "extent_m": (30.0, 20.0), "inflation_m": 3.0,
        "rejoin_angle_deg": 20.0}
POLE = [Circle(0.0, -25.0, 0.15)]


def same(a: Detour, b: Detour) -> None:
    """The same detour: waypoints, length, clearance."""
    assert a.waypoints_ne == b.waypoints_ne
    assert a.length_m == b.length_m
    assert a.min_clearance_m == b.min_clearance_m


def test_no_path_error_pickles_with_its_fields() -> None:
    err = NoPathError((1, 2), (3, 4), method="detour", expanded=7, reason="boxed in")
    back = pickle.loads(pickle.dumps(err))
    assert isinstance(back, NoPathError)
    assert (back.start, back.goal, back.method, back.expanded, back.reason) == (
        (1, 2), (3, 4), "detour", 7, "boxed in")
    assert str(back) == str(err)


@pytest.mark.asyncio
async def test_plans_in_its_own_process_what_the_planner_plans_here() -> None:
    async with PlanningWorker() as worker:
        assert worker.in_process
        pid = worker._pid()
        assert pid is not None
        assert pid != os.getpid()
        got = await worker.plan((0.0, -10.0), ROW, POLE, **ARGS)
    same(got, plan_detour((0.0, -10.0), ROW, POLE, **ARGS))
    assert not worker.in_process  # closed


@pytest.mark.asyncio
async def test_the_planners_own_error_comes_back_as_raised() -> None:
    """A start inside the inflation (no ``reach_m``) is NoPathError in the worker and here;
    the worker goes on planning."""
    async with PlanningWorker() as worker:
        with pytest.raises(NoPathError, match="no path") as raised:
            await worker.plan((0.0, -24.0), ROW, POLE, **ARGS)
        assert raised.value.method
        assert worker.in_process
        assert (await worker.plan((0.0, -10.0), ROW, POLE, **ARGS)).waypoints_ne


@pytest.mark.asyncio
async def test_a_killed_worker_is_replaced_by_threads_and_said() -> None:
    async with PlanningWorker() as worker:
        pid = worker._pid()
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        with capture_logs() as logs:
            got = await worker.plan((0.0, -10.0), ROW, POLE, **ARGS)
        same(got, plan_detour((0.0, -10.0), ROW, POLE, **ARGS))
        assert not worker.in_process
        (failed,) = [e for e in logs if e["event"] == "planning.worker_failed"]
        assert failed["log_level"] == "error"
        assert "thread" in failed["action"]
        # Every later plan too, without another error.
        with capture_logs() as later:
            assert (await worker.plan((0.0, -10.0), ROW, POLE, **ARGS)).waypoints_ne
        assert not [e for e in later if e["event"] == "planning.worker_failed"]


@pytest.mark.asyncio
async def test_closing_twice_and_planning_unstarted() -> None:
    """Never started: plans in a thread; closing is safe however often."""
    worker = PlanningWorker()
    assert not worker.in_process
    assert (await worker.plan((0.0, -10.0), ROW, POLE, **ARGS)).waypoints_ne
    await worker.aclose()
    await worker.start()
    assert worker.in_process
    await worker.aclose()
    await worker.aclose()


@pytest.mark.asyncio
async def test_a_cancelled_plan_is_dropped_and_the_next_gets_its_own() -> None:
    """A preparation overtaken by the trigger is cancelled here; its reply, when it comes, is
    dropped, and the next plan gets its own detour, not that one."""
    import asyncio

    async with PlanningWorker() as worker:
        first = asyncio.ensure_future(worker.plan((0.0, -5.0), ROW, POLE, **ARGS))
        await asyncio.sleep(0)
        first.cancel()
        got = await worker.plan((0.0, -12.0), ROW, POLE, **ARGS)
        assert first.cancelled()
        assert worker.in_process
    same(got, plan_detour((0.0, -12.0), ROW, POLE, **ARGS))


@pytest.mark.asyncio
async def test_a_stopped_worker_is_killed_and_the_plan_made_here() -> None:
    """SIGSTOP (to the daemon, exactly a wedged process): the plan does not wait on it for
    more than PLAN_TIMEOUT_S; the worker is killed, said, and threads plan from then on."""
    import time

    from avoidd.flight.planning_worker import PLAN_TIMEOUT_S

    async with PlanningWorker() as worker:
        pid = worker._pid()
        assert pid is not None
        os.kill(pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            with capture_logs() as logs:
                got = await worker.plan((0.0, -10.0), ROW, POLE, **ARGS)
            assert time.monotonic() - t0 < PLAN_TIMEOUT_S + 2.0
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
        same(got, plan_detour((0.0, -10.0), ROW, POLE, **ARGS))
        assert not worker.in_process
        (failed,) = [e for e in logs if e["event"] == "planning.worker_failed"]
        assert "no plan back" in failed["error"]
