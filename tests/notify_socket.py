"""A service manager's end of the notify protocol, for tests: a real ``AF_UNIX`` datagram socket
the test owns, read by a thread that stamps each message on arrival.

A thread (not the test's event loop) reads it so that arrival times stay true while the code
under test wedges its loop. ``SO_PASSCRED`` is set, as systemd sets it, so each message carries
the sender's pid (what ``NotifyAccess=main`` checks). Use it for the daemon too::

    with NotifyReceiver(tmp_path / "notify.sock") as rx:
        env = {**os.environ, "NOTIFY_SOCKET": rx.notify_socket, "WATCHDOG_USEC": "2000000"}
        ...  # start the daemon with env
        rx.wait_for("READY=1", timeout=30)
"""

from __future__ import annotations

import socket
import struct
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

_UCRED = struct.Struct("3i")


@dataclass(frozen=True)
class Message:
    """One datagram: its arrival (``time.monotonic()``), the sender's pid, its assignments."""

    t: float
    pid: int | None
    fields: dict[str, str] = field(default_factory=dict)
    raw: bytes = b""


class NotifyReceiver:
    """Binds ``path`` (or an abstract name when None) and records every message."""

    def __init__(self, path: Path | None = None) -> None:
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if path is None:
            name = f"avoidd-test-{uuid.uuid4().hex}"
            self._sock.bind("\0" + name)
            self.notify_socket = "@" + name
        else:
            self._sock.bind(str(path))
            self.notify_socket = str(path)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
        self._sock.settimeout(0.05)
        self._lock = threading.Condition()
        self._messages: list[Message] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="notify-receiver", daemon=True)

    def __enter__(self) -> NotifyReceiver:
        self._thread.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sock.close()

    def _read(self) -> None:
        cmsg_space = socket.CMSG_SPACE(_UCRED.size)
        while not self._stop.is_set():
            try:
                data, ancillary, _, _ = self._sock.recvmsg(65536, cmsg_space)
            except TimeoutError:
                continue
            except OSError:
                return
            t = time.monotonic()
            pid = None
            for level, kind, payload in ancillary:
                if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                    pid = _UCRED.unpack(payload[:_UCRED.size])[0]
            fields = dict(line.split("=", 1) for line in data.decode().split("\n") if "=" in line)
            with self._lock:
                self._messages.append(Message(t, pid, fields, data))
                self._lock.notify_all()

    @property
    def messages(self) -> list[Message]:
        with self._lock:
            return list(self._messages)

    def having(self, key: str) -> list[Message]:
        """The messages that assign ``key`` (e.g. ``"WATCHDOG"``)."""
        return [m for m in self.messages if key in m.fields]

    def wait_for(self, assignment: str, timeout: float) -> Message:
        """The first message with ``KEY=VALUE`` ``assignment`` (or ``KEY`` alone: any value),
        waiting up to ``timeout`` seconds; AssertionError with what arrived otherwise."""
        key, _, value = assignment.partition("=")
        deadline = time.monotonic() + timeout
        with self._lock:
            while True:
                for m in self._messages:
                    if key in m.fields and (not value or m.fields[key] == value):
                        return m
                left = deadline - time.monotonic()
                if left <= 0:
                    got = [m.raw for m in self._messages]
                    msg = f"no {assignment!r} within {timeout} s; received {got}"
                    raise AssertionError(msg)
                self._lock.wait(left)
