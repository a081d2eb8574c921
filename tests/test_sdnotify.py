"""avoidd.sdnotify and avoidd.watchdog against a real notify socket the test owns."""

from __future__ import annotations

import asyncio
import itertools
import os
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from structlog.testing import capture_logs

from avoidd._aio import TaskOwner
from avoidd.sdnotify import MAX_STATUS_CHARS, Notifier, watchdog_interval
from avoidd.watchdog import Heartbeat, WatchdogPinger, stale
from tests.conftest import ROOT
from tests.notify_socket import NotifyReceiver


@pytest.fixture
def rx(tmp_path: Path) -> Iterator[NotifyReceiver]:
    with NotifyReceiver(tmp_path / "notify.sock") as receiver:
        yield receiver


@pytest.fixture
def notifier(rx: NotifyReceiver) -> Iterator[Notifier]:
    """A notifier for ``rx``, its socket closed at the end."""
    with Notifier(rx.notify_socket) as n:
        yield n


class TestNotifier:
    def test_messages_arrive_on_a_path_socket(self, rx: NotifyReceiver,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
        """READY, STATUS, WATCHDOG, STOPPING each arrive as one datagram from this process."""
        monkeypatch.setenv("NOTIFY_SOCKET", rx.notify_socket)
        n = Notifier.from_env()
        assert n.enabled
        assert n.ready("connected, sensors delivering")
        assert n.status("field jiangsu: row 3 of 5")
        assert n.watchdog()
        assert n.stopping()
        rx.wait_for("STOPPING=1", 5)
        got = [m.fields for m in rx.messages]
        assert got == [{"READY": "1", "STATUS": "connected, sensors delivering"},
                       {"STATUS": "field jiangsu: row 3 of 5"},
                       {"WATCHDOG": "1"},
                       {"STOPPING": "1"}]
        assert {m.pid for m in rx.messages} == {os.getpid()}
        n.close()
        n.close()

    def test_abstract_socket(self) -> None:
        """``@name`` is the abstract namespace."""
        with NotifyReceiver(None) as rx:
            assert rx.notify_socket.startswith("@")
            with Notifier.from_env({"NOTIFY_SOCKET": rx.notify_socket}) as n:
                assert n.ready()
            assert rx.wait_for("READY=1", 5).raw == b"READY=1"

    def test_reloading_carries_monotonic_usec(self, rx: NotifyReceiver,
                                              notifier: Notifier) -> None:
        """RELOADING=1 comes with MONOTONIC_USEC on CLOCK_MONOTONIC, as systemd >= 253 wants."""
        n = notifier
        before = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        assert n.reloading("re-reading fields")
        after = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        m = rx.wait_for("RELOADING=1", 5)
        assert before <= int(m.fields["MONOTONIC_USEC"]) <= after
        assert m.fields["STATUS"] == "re-reading fields"

    def test_status_is_one_line_and_bounded(self, rx: NotifyReceiver,
                                             notifier: Notifier) -> None:
        """A newline in a status cannot smuggle in another assignment; long text is cut."""
        n = notifier
        n.status("field X\nREADY=1")
        n.status("x" * 5000)
        rx.wait_for("STATUS=" + "x" * MAX_STATUS_CHARS, 5)
        first, second = rx.messages
        assert first.fields == {"STATUS": "field X READY=1"}
        assert len(second.fields["STATUS"]) == MAX_STATUS_CHARS

    def test_unset_is_a_no_op(self, monkeypatch: pytest.MonkeyPatch) -> None:
        """No NOTIFY_SOCKET (or an empty one): nothing is sent, nothing fails, no socket."""
        monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
        for n in (Notifier.from_env(), Notifier.from_env({"NOTIFY_SOCKET": ""})):
            with capture_logs() as logs:
                assert not n.enabled
                assert not n.ready()
                assert not n.watchdog()
                assert not n.stopping()
            assert logs == []
            assert n._sock is None

    def test_missing_socket_is_logged_once(self, tmp_path: Path) -> None:
        """A socket that is not there: False, one warning, no exception; recovery is logged."""
        path = tmp_path / "gone.sock"
        with Notifier(str(path)) as n:
            with capture_logs() as logs:
                assert not n.ready()
                assert not n.status("x")
                assert not n.watchdog()
            assert [e["event"] for e in logs] == ["sdnotify.failed"]
            assert logs[0]["notify_socket"] == str(path)
            assert "FileNotFoundError" in logs[0]["error"]
            with NotifyReceiver(path) as rx, capture_logs() as logs:
                assert n.watchdog()
                rx.wait_for("WATCHDOG=1", 5)
        assert [e["event"] for e in logs] == ["sdnotify.recovered"]

    def test_unsupported_address_is_logged_and_ignored(self) -> None:
        """A relative path or vsock: address is not guessed at."""
        with capture_logs() as logs:
            n = Notifier("vsock:2:1234")
            assert not n.enabled
            assert not n.ready()
        assert [e["event"] for e in logs] == ["sdnotify.unsupported_address"]

    def test_a_full_receiver_never_blocks(self, tmp_path: Path) -> None:
        """A manager that does not read: sends are dropped (False) at once, never waited for."""
        sink = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sink.bind(str(tmp_path / "full.sock"))
        try:
            with Notifier(str(tmp_path / "full.sock")) as n, capture_logs() as logs:
                started = time.monotonic()
                results = [n.watchdog() for _ in range(5000)]
                elapsed = time.monotonic() - started
        finally:
            sink.close()
        assert results[0]
        assert not results[-1], "the receive queue never filled"
        assert elapsed < 2.0
        assert [e["event"] for e in logs] == ["sdnotify.failed"]
        assert "BlockingIOError" in logs[0]["error"]


class TestWatchdogInterval:
    def test_from_usec(self) -> None:
        assert watchdog_interval({"WATCHDOG_USEC": "10000000"}) == 10.0

    def test_unset(self) -> None:
        assert watchdog_interval({}) is None

    def test_pid_must_be_ours(self) -> None:
        """WATCHDOG_PID of another process: inherited, not ours to feed."""
        env = {"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())}
        assert watchdog_interval(env) == 4.0
        assert watchdog_interval(env, pid=os.getpid() + 1) is None

    @pytest.mark.parametrize("value", ["0", "-5", "ten", ""])
    def test_bad_values_mean_no_watchdog(self, value: str) -> None:
        with capture_logs() as logs:
            assert watchdog_interval({"WATCHDOG_USEC": value}) is None
        assert [e["event"] for e in logs] == ["sdnotify.bad_watchdog_usec"]

    def test_notifier_without_socket_has_no_interval(self,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
        monkeypatch.setenv("WATCHDOG_USEC", "2000000")
        monkeypatch.delenv("WATCHDOG_PID", raising=False)
        assert Notifier(None).watchdog_interval() is None
        with Notifier("/run/x.sock") as n:
            assert n.watchdog_interval() == 2.0


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class TestStaleness:
    """The pure decision: heartbeats and a time in, which are stale out."""

    def test_fresh_until_max_age(self) -> None:
        clock = FakeClock()
        hb = Heartbeat("fusion", 2.0, clock=clock)
        assert stale([hb], 102.0) == []
        assert stale([hb], 102.5) == [("fusion", 2.5)]
        clock.t = 102.4
        hb.beat()
        assert stale([hb], 104.0) == []

    def test_only_the_stale_one_is_named(self) -> None:
        clock = FakeClock()
        fusion = Heartbeat("fusion", 1.0, clock=clock)
        flight = Heartbeat("flight", 5.0, clock=clock)
        assert stale([fusion, flight], 103.0) == [("fusion", 3.0)]

    def test_max_age_must_be_positive(self) -> None:
        with pytest.raises(ValueError, match="heartbeat 'fusion': max_age_s must be positive"):
            Heartbeat("fusion", 0.0)

    def test_check_logs_transitions_once(self) -> None:
        """Stale is logged once (not every period), and so is the return to fresh."""
        clock = FakeClock()
        pinger = WatchdogPinger(Notifier(None), 4.0, clock=clock)
        hb = pinger.heartbeat("flight", 1.0)
        with capture_logs() as logs:
            assert pinger.check()
            clock.t += 1.5
            assert not pinger.check()
            clock.t += 2.0
            assert not pinger.check()
            hb.beat()
            assert pinger.check()
        assert [e["event"] for e in logs] == ["watchdog.stale", "watchdog.fresh"]
        assert logs[0]["heartbeats"] == {"flight": 1.5}

    def test_unregistered_heartbeats_do_not_count(self) -> None:
        """A loop that ended on purpose (``with``) no longer holds the pings back."""
        clock = FakeClock()
        pinger = WatchdogPinger(Notifier(None), 4.0, clock=clock)
        with pinger.heartbeat("flight", 1.0):
            clock.t += 3.0
            assert not pinger.check()
        assert pinger.heartbeats == ()
        assert pinger.check()

    def test_period_is_half_the_interval(self) -> None:
        assert WatchdogPinger(Notifier(None), 10.0).period_s == 5.0
        assert WatchdogPinger(Notifier(None)).interval_s is None


def _gaps(times: list[float]) -> list[float]:
    return [b - a for a, b in itertools.pairwise(times)]


class TestPinger:
    """The pinger task on a real event loop, pinging a real socket."""

    @pytest.mark.asyncio
    async def test_cadence(self, rx: NotifyReceiver,
                           notifier: Notifier) -> None:
        """WATCHDOG_USEC=400 ms: a ping every 200 ms, never a gap near the interval."""
        pinger = WatchdogPinger(notifier, 0.4)
        owner = TaskOwner("test")
        owner.spawn(pinger.run(), "watchdog")
        await asyncio.sleep(2.0)
        await owner.aclose()
        times = [m.t for m in rx.having("WATCHDOG")]
        assert 8 <= len(times) <= 12
        assert max(_gaps(times)) < 0.4
        assert pinger.pings == len(times)

    @pytest.mark.asyncio
    async def test_stops_when_a_heartbeat_goes_stale(self, rx: NotifyReceiver,
                                                     notifier: Notifier) -> None:
        """A loop that dies (its task ends) stops the pings after its max age, logged once."""
        pinger = WatchdogPinger(notifier, 0.2)
        hb = pinger.heartbeat("fusion", 0.3)

        async def fusion_loop() -> None:
            for _ in range(10):  # 0.5 s of life, then it is gone
                hb.beat()
                await asyncio.sleep(0.05)

        owner = TaskOwner("test")
        with capture_logs() as logs:
            owner.spawn(pinger.run(), "watchdog")
            loop_task = owner.spawn(fusion_loop(), "fusion")
            await loop_task
            died = time.monotonic()
            await asyncio.sleep(1.5)
            await owner.aclose()
        times = [m.t for m in rx.having("WATCHDOG")]
        assert len([t for t in times if t < died]) >= 3
        after = [t for t in times if t > died + 0.3 + 0.05]
        assert after == [], f"pinged {len(after)} times with a stale heartbeat"
        stale_logs = [e for e in logs if e["event"] == "watchdog.stale"]
        assert len(stale_logs) == 1
        assert list(stale_logs[0]["heartbeats"]) == ["fusion"]

    @pytest.mark.asyncio
    async def test_stops_while_the_event_loop_is_wedged(self, rx: NotifyReceiver,
                                                        notifier: Notifier) -> None:
        """A blocking call in a coroutine stops the pinger itself; pings resume after it."""
        pinger = WatchdogPinger(notifier, 0.2)
        hb = pinger.heartbeat("fusion", 0.5)

        async def fusion_loop() -> None:
            while True:
                hb.beat()
                await asyncio.sleep(0.05)

        async def wedge() -> tuple[float, float]:
            start = time.monotonic()
            time.sleep(1.0)  # noqa: ASYNC251 -- the wedged loop under test
            return start, time.monotonic()

        owner = TaskOwner("test")
        owner.spawn(pinger.run(), "watchdog")
        owner.spawn(fusion_loop(), "fusion")
        await asyncio.sleep(0.5)
        start, end = await owner.spawn(wedge(), "wedge")
        await asyncio.sleep(0.6)
        await owner.aclose()
        times = [m.t for m in rx.having("WATCHDOG")]
        during = [t for t in times if start + 0.05 < t < end]
        assert during == [], "pinged while the event loop was blocked"
        assert any(t < start for t in times)
        assert any(end <= t < end + 0.6 for t in times), "pings did not resume"
        assert max(_gaps(times)) > 0.9

    @pytest.mark.asyncio
    async def test_without_watchdog_nothing_is_sent(self, rx: NotifyReceiver,
                                                    notifier: Notifier) -> None:
        """No interval: the pinger checks (and would log) but sends no WATCHDOG=1."""
        pinger = WatchdogPinger(notifier, None)
        assert pinger.interval_s is None
        assert not pinger.tick()
        notifier.ready()
        rx.wait_for("READY=1", 5)
        assert rx.having("WATCHDOG") == []


_CHILD = textwrap.dedent("""
    import asyncio
    from avoidd.sdnotify import Notifier
    from avoidd.watchdog import WatchdogPinger

    async def main() -> None:
        n = Notifier.from_env()
        pinger = WatchdogPinger(n)
        assert pinger.interval_s == 0.2, pinger.interval_s
        task = asyncio.create_task(pinger.run())
        n.ready("child ready")
        await asyncio.sleep(0.5)
        task.cancel()
        try:
            await task
        except asyncio.CancelledError:
            pass
        n.stopping()

    asyncio.run(main())
""")


class TestAcrossProcesses:
    def test_child_process_notifies_through_env(self, rx: NotifyReceiver) -> None:
        """A separate python process finds the socket and the interval in its environment, and
        its messages carry its own pid (what NotifyAccess=main accepts)."""
        env = {**os.environ, "PYTHONPATH": str(ROOT), "NOTIFY_SOCKET": rx.notify_socket,
               "WATCHDOG_USEC": "200000"}
        env.pop("WATCHDOG_PID", None)
        proc = subprocess.Popen([sys.executable, "-c", _CHILD], env=env,
                                stderr=subprocess.PIPE, text=True)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
        rx.wait_for("STOPPING=1", 5)
        msgs = rx.messages
        assert msgs[0].fields == {"READY": "1", "STATUS": "child ready"}
        assert msgs[-1].fields == {"STOPPING": "1"}
        assert 2 <= len(rx.having("WATCHDOG")) <= 5
        assert {m.pid for m in msgs} == {proc.pid}

    def test_child_with_anothers_watchdog_pid_does_not_ping(self,
                                                           rx: NotifyReceiver) -> None:
        """WATCHDOG_PID names the parent: the child's pinger is unwatched and sends nothing."""
        code = ("from avoidd.sdnotify import Notifier\n"
                "n = Notifier.from_env()\n"
                "print(n.watchdog_interval())\n")
        env = {**os.environ, "PYTHONPATH": str(ROOT), "NOTIFY_SOCKET": rx.notify_socket,
               "WATCHDOG_USEC": "200000", "WATCHDOG_PID": str(os.getpid())}
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, timeout=60, check=True)
        assert out.stdout.strip() == "None"
