"""The systemd watchdog for an asyncio daemon: ``WATCHDOG=1`` only while every loop that must
be alive has shown it recently.

Each loop that matters (the fusion loop, the flight loop while a run is in progress) registers a
:class:`Heartbeat` with a maximum age and calls :meth:`Heartbeat.beat` on every iteration. The
:class:`WatchdogPinger` task wakes every half watchdog interval and sends ``WATCHDOG=1`` if no
heartbeat is older than its maximum age. If one is, it stops pinging and logs which one
(``watchdog.stale``, once, until they are all fresh again: ``watchdog.fresh``); systemd then
kills the service after ``WatchdogSec=`` and ``Restart=`` brings it back. A wedged event loop
(a blocking call in a coroutine) stops the pinger itself, since it is a task on that loop —
that is the point: a daemon that cannot run its loop cannot steer the vehicle either, and the
vehicle's own offboard-loss failsafe covers the gap until the restart.

Choices:

* **Half the interval**, as ``sd_watchdog_enabled(3)`` recommends: one late or dropped ping
  does not get the service killed.
* **Pinging resumes** when every heartbeat is fresh again before systemd acts (a stall shorter
  than ``WatchdogSec=`` is survived); the log keeps the stall.
* **A heartbeat starts fresh** when registered (its loop gets ``max_age_s`` to beat first), and
  a loop that ends on purpose unregisters it (``with pinger.heartbeat(...)``), so a finished run's
  flight loop does not get the service restarted.
* **Without a watchdog** (``$WATCHDOG_USEC`` unset) the pinger still checks every second and
  logs stale heartbeats, for diagnosis, but sends nothing.
* The staleness decision (:func:`stale`) is pure: heartbeats and a time in, names and ages out.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Iterable
from types import TracebackType

import structlog

from avoidd.sdnotify import Notifier

log = structlog.get_logger()

#: Check period without a systemd watchdog (log only), seconds.
UNWATCHED_PERIOD_S = 1.0

Clock = Callable[[], float]


class Heartbeat:
    """A loop's proof of life: :meth:`beat` each iteration, stale after ``max_age_s`` without.

    Also a context manager that unregisters it from its pinger on exit.
    """

    def __init__(self, name: str, max_age_s: float, *, clock: Clock = time.monotonic,
                 pinger: WatchdogPinger | None = None) -> None:
        if not max_age_s > 0:
            msg = f"heartbeat {name!r}: max_age_s must be positive, got {max_age_s}"
            raise ValueError(msg)
        self.name = name
        self.max_age_s = max_age_s
        self._clock = clock
        self._pinger = pinger
        self.last = clock()

    def beat(self) -> None:
        self.last = self._clock()

    def age(self, now: float) -> float:
        return now - self.last

    def __enter__(self) -> Heartbeat:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._pinger is not None:
            self._pinger.unregister(self)


def stale(heartbeats: Iterable[Heartbeat], now: float) -> list[tuple[str, float]]:
    """The heartbeats older than their maximum age at ``now``: (name, age in seconds)."""
    return [(hb.name, hb.age(now)) for hb in heartbeats if hb.age(now) > hb.max_age_s]


class WatchdogPinger:
    """Sends ``WATCHDOG=1`` every ``interval_s / 2`` while all registered heartbeats are fresh.

    ``interval_s`` defaults to the notifier's :meth:`Notifier.watchdog_interval` (None: no
    watchdog, check and log only). Run :meth:`run` as a task owned by the daemon.
    """

    def __init__(self, notifier: Notifier, interval_s: float | None = None, *,
                 clock: Clock = time.monotonic) -> None:
        self._notifier = notifier
        self.interval_s = notifier.watchdog_interval() if interval_s is None else interval_s
        self._clock = clock
        self._heartbeats: list[Heartbeat] = []
        self._stale_names: tuple[str, ...] = ()
        self.pings = 0

    @property
    def period_s(self) -> float:
        """Time between checks: half the watchdog interval, or :data:`UNWATCHED_PERIOD_S`."""
        return self.interval_s / 2 if self.interval_s is not None else UNWATCHED_PERIOD_S

    def heartbeat(self, name: str, max_age_s: float) -> Heartbeat:
        """Register a heartbeat for a loop (unregistered by :meth:`unregister` or ``with``)."""
        hb = Heartbeat(name, max_age_s, clock=self._clock, pinger=self)
        self._heartbeats.append(hb)
        return hb

    def register(self, hb: Heartbeat) -> None:
        """Watch ``hb`` (made without a pinger, e.g. before its loop could start) from now:
        it starts fresh, and :meth:`Heartbeat.__exit__` unregisters it."""
        hb.beat()
        hb._pinger = self
        if hb not in self._heartbeats:
            self._heartbeats.append(hb)

    def unregister(self, hb: Heartbeat) -> None:
        """Stop watching ``hb`` (safe to call twice)."""
        if hb in self._heartbeats:
            self._heartbeats.remove(hb)

    @property
    def heartbeats(self) -> tuple[Heartbeat, ...]:
        return tuple(self._heartbeats)

    def check(self, now: float | None = None) -> bool:
        """Whether every heartbeat is fresh at ``now``; logs the transitions (stale, fresh)."""
        t = self._clock() if now is None else now
        late = stale(self._heartbeats, t)
        names = tuple(name for name, _ in late)
        if names and names != self._stale_names:
            log.error("watchdog.stale", heartbeats={name: round(age, 3) for name, age in late},
                      action="not pinging" if self.interval_s is not None else "log only")
        elif not names and self._stale_names:
            log.info("watchdog.fresh", heartbeats=list(self._stale_names))
        self._stale_names = names
        return not names

    def tick(self) -> bool:
        """One check, and ``WATCHDOG=1`` if all is fresh and a watchdog is set; whether sent."""
        if not self.check() or self.interval_s is None:
            return False
        sent = self._notifier.watchdog()
        self.pings += sent
        return sent

    async def run(self) -> None:
        """Tick at once, then every :attr:`period_s`, until cancelled."""
        log.info("watchdog.start", interval_s=self.interval_s, period_s=self.period_s)
        while True:
            self.tick()
            await asyncio.sleep(self.period_s)
