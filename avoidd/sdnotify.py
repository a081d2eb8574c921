"""The systemd notify protocol (``sd_notify(3)``): telling the service manager that the daemon is
ready, what it is doing, that it is alive and that it is stopping.

The protocol is one Unix datagram per message to the socket named by ``$NOTIFY_SOCKET``: an
absolute path, or ``@name`` for a socket in the abstract namespace. A message is newline-separated
``KEY=VALUE`` assignments (``READY=1``, ``STATUS=...``, ``WATCHDOG=1``, ``STOPPING=1``,
``RELOADING=1``). systemd identifies the sender by the credentials the kernel attaches, so with
``NotifyAccess=main`` only the daemon's main process may send: call it from that process, never
from a worker process it spawns.

Choices:

* **Our own implementation, not a package.** ``systemd-python`` wraps libsystemd (a C build
  against the libsystemd headers, a burden on a Jetson image for a single ``sendto``);
  ``cysystemd`` is Cython over the same library; ``sdnotify`` (pure Python, last released 2017)
  sends on a *blocking* socket, so a full receive queue would block the event loop, and it
  swallows every error silently. The protocol is a few lines; this module is them, tested
  against a real datagram socket (``tests/test_sdnotify.py``).
* **Never blocks, never raises.** The socket is non-blocking: a send the kernel cannot take at
  once (the manager's queue is full) is dropped, not waited for — a late ``WATCHDOG=1`` is no use
  anyway, the next one follows within half the interval. Any ``OSError`` (socket gone, refused,
  permission) is logged once as ``sdnotify.failed`` and the method returns False; the next
  failures are quiet until a send succeeds again (``sdnotify.recovered``). The daemon must not
  stop flying because systemd went away.
* **No-op when ``$NOTIFY_SOCKET`` is unset** (run from a terminal, under tests, under another
  manager): every method returns False and does nothing. An address that is neither an absolute
  path nor ``@name`` (e.g. systemd ≥ 254's ``vsock:``, unused on a Jetson) is logged and treated
  as unset.
* **The address is resolved on each send** (``sendto``, not ``connect``), so a restarted service
  manager's new socket is found without a restart of the daemon.
* ``STATUS=`` text is one line: newlines become spaces (a newline would start a new assignment,
  e.g. a field name could say ``READY=1``), and it is cut at :data:`MAX_STATUS_CHARS`.
* ``reloading()`` sends ``MONOTONIC_USEC=`` with ``RELOADING=1``, as ``Type=notify-reload``
  (systemd ≥ 253) requires; older managers ignore the extra field.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping
from types import TracebackType

import structlog

log = structlog.get_logger()

#: ``STATUS=`` text longer than this is cut (systemd's notify buffer is a few KiB).
MAX_STATUS_CHARS = 1024


def _address(value: str) -> str | None:
    """The ``sendto`` address for a ``$NOTIFY_SOCKET`` value, or None if unsupported."""
    if value.startswith("/"):
        return value
    if value.startswith("@") and len(value) > 1:
        return "\0" + value[1:]
    return None


def watchdog_interval(environ: Mapping[str, str] | None = None,
                      pid: int | None = None) -> float | None:
    """The service's watchdog interval in seconds from ``$WATCHDOG_USEC``, or None when the
    watchdog is off, the value is not a positive integer, or ``$WATCHDOG_PID`` names another
    process (the variables were inherited from a parent that is the watched one)."""
    env = os.environ if environ is None else environ
    raw = env.get("WATCHDOG_USEC")
    if raw is None:
        return None
    owner = env.get("WATCHDOG_PID")
    if owner is not None and owner.strip() != str(os.getpid() if pid is None else pid):
        return None
    try:
        usec = int(raw)
    except ValueError:
        usec = 0
    if usec <= 0:
        log.warning("sdnotify.bad_watchdog_usec", value=raw)
        return None
    return usec / 1e6


class Notifier:
    """Sends notify messages to one socket address; a no-op without one.

    ``address`` is a ``$NOTIFY_SOCKET`` value (``/path`` or ``@abstract``) or None. Every method
    returns whether the datagram was handed to the kernel. A context manager that closes its
    socket on exit (:meth:`close`).
    """

    def __init__(self, address: str | None) -> None:
        self._target = None if address is None else _address(address)
        if address is not None and self._target is None:
            log.warning("sdnotify.unsupported_address", notify_socket=address)
        self._sock: socket.socket | None = None
        self._failing = False
        self.address = address if self._target is not None else None

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> Notifier:
        """A notifier for ``$NOTIFY_SOCKET`` (a no-op one when it is unset or empty)."""
        env = os.environ if environ is None else environ
        return cls(env.get("NOTIFY_SOCKET") or None)

    @property
    def enabled(self) -> bool:
        """Whether messages go anywhere."""
        return self._target is not None

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` assignments as one datagram."""
        if self._target is None:
            return False
        data = "\n".join(assignments).encode("utf-8", "replace")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sock.setblocking(False)
            self._sock.sendto(data, self._target)
        except OSError as err:  # includes BlockingIOError: dropped, never waited for
            if not self._failing:
                self._failing = True
                log.warning("sdnotify.failed", notify_socket=self.address, error=repr(err),
                            message=assignments[0] if assignments else "")
            return False
        if self._failing:
            self._failing = False
            log.info("sdnotify.recovered", notify_socket=self.address)
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1``: start-up is complete (``Type=notify`` then counts the service started)."""
        return self.notify("READY=1", *_status(status))

    def status(self, text: str) -> bool:
        """``STATUS=text``: one line shown by ``systemctl status``."""
        return self.notify(*_status(text))

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: the keep-alive ping (see :mod:`avoidd.watchdog` for when to send it)."""
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutting down."""
        return self.notify("STOPPING=1", *_status(status))

    def reloading(self, status: str | None = None) -> bool:
        """``RELOADING=1`` with ``MONOTONIC_USEC``; send :meth:`ready` when the reload is done."""
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={usec}", *_status(status))

    def watchdog_interval(self) -> float | None:
        """:func:`watchdog_interval` from this process's environment, None when not notifying."""
        return watchdog_interval() if self.enabled else None

    def close(self) -> None:
        """Close the socket (safe to call twice; a later send opens a new one)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _status(text: str | None) -> tuple[str, ...]:
    if text is None:
        return ()
    line = " ".join(text.splitlines())[:MAX_STATUS_CHARS]
    return (f"STATUS={line}",)
