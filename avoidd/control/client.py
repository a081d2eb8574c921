"""An asyncio client of the control socket, for ``avoidctl`` and the tests.

::

    async with await ControlClient.connect("/run/avoidd/control.sock") as client:
        status = (await client.request("status"))["status"]
        await client.request("start", field="north", mode="resume")   # CommandError if refused

    async with await ControlClient.connect(path) as client:
        async for line in client.subscribe():       # {"type": "status"|"event", ...}
            ...

Choices
-------
* One request at a time per client, matched to its reply by ``id``.
* Replies and events are read with a 16 MiB line limit: the server caps what it reads
  (:data:`~avoidd.control.api.MAX_LINE_BYTES`), not what it writes, and a long field list
  or status is legitimate.
* :meth:`ControlClient.subscribe` first yields the subscribe reply's status as an ordinary
  ``{"type": "status"}`` line, so a consumer handles one kind of line; an ``{"type":
  "error"}`` line (the daemon dropped a slow subscriber) raises :class:`CommandError`; the
  daemon closing the connection ends the iteration.
* Every failure to reach or keep the daemon is a :class:`ControlConnectionError` whose
  message names the socket and asks whether ``avoidd serve`` runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import grp
import itertools
import json
import os
import time
from collections.abc import AsyncIterator
from pathlib import Path
from types import TracebackType
from typing import Any

from avoidd._aio import wait_for
from avoidd.control.api import CommandError, ErrorCode
from avoidd.errors import AvoiddError

#: Longest reply or event line read, bytes.
REPLY_LIMIT = 16 * 1024 * 1024
CONNECT_TIMEOUT_S = 5.0
#: ``check`` and ``start`` may take a while (preflight); a wedged daemon must not hang avoidctl.
REPLY_TIMEOUT_S = 60.0


class ControlConnectionError(AvoiddError):
    """The daemon could not be reached at ``path``, or closed the connection."""

    def __init__(self, path: Path | str, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"is avoidd serve running? socket {self.path}: {reason}")


def _socket_group(path: Path) -> str:
    try:
        gid = os.stat(path).st_gid
    except OSError:
        return "its group"
    try:
        return f"group {grp.getgrgid(gid).gr_name}"
    except KeyError:
        return f"group {gid}"


class ControlClient:
    """A connection to the control socket (module docstring)."""

    def __init__(self, path: Path, reader: asyncio.StreamReader,
                 writer: asyncio.StreamWriter, reply_timeout_s: float | None) -> None:
        self.path = path
        self._reader = reader
        self._writer = writer
        self._timeout = reply_timeout_s
        self._ids = itertools.count(1)

    @classmethod
    async def connect(cls, path: Path | str, *, timeout_s: float = CONNECT_TIMEOUT_S,
                      reply_timeout_s: float | None = REPLY_TIMEOUT_S) -> ControlClient:
        path = Path(path)
        try:
            reader, writer = await wait_for(
                asyncio.open_unix_connection(path, limit=REPLY_LIMIT), timeout_s)
        except FileNotFoundError:
            raise ControlConnectionError(path, "no such socket") from None
        except PermissionError:
            reason = (f"permission denied (the socket is for {_socket_group(path)}: "
                      "add your user to it and log in again)")
            raise ControlConnectionError(path, reason) from None
        except ConnectionRefusedError:
            raise ControlConnectionError(path, "connection refused (stale socket)") from None
        except asyncio.TimeoutError:
            raise ControlConnectionError(path, f"no answer within {timeout_s:g} s") from None
        except OSError as err:
            reason = err.strerror or errno.errorcode.get(err.errno or 0, str(err))
            raise ControlConnectionError(path, reason) from None
        return cls(path, reader, writer, reply_timeout_s)

    async def __aenter__(self) -> ControlClient:
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the connection. Safe to call twice."""
        if self._writer.is_closing():
            return
        self._writer.close()
        with contextlib.suppress(OSError):
            await self._writer.wait_closed()

    async def request(self, cmd: str, **args: Any) -> dict[str, Any]:
        """Send one request; its result, or :class:`CommandError` for an error reply."""
        request_id = next(self._ids)
        await self._send({"id": request_id, "cmd": cmd, "args": args})
        reply = await self._read_line(self._timeout)
        if reply is None:
            raise ControlConnectionError(self.path, f"avoidd closed the connection ({cmd})")
        return _result(reply, request_id)

    async def subscribe(self) -> AsyncIterator[dict[str, Any]]:
        """The current status (as a ``status`` line), then every event and status line
        until the daemon closes the connection (module docstring)."""
        request_id = next(self._ids)
        await self._send({"id": request_id, "cmd": "subscribe", "args": {}})
        reply = await self._read_line(self._timeout)
        if reply is None:
            raise ControlConnectionError(self.path, "avoidd closed the connection (subscribe)")
        result = _result(reply, request_id)
        yield {"type": "status", "t": time.time(), "status": result["status"]}
        while (line := await self._read_line(None)) is not None:
            if line.get("type") == "error":
                raise _command_error(line.get("error"))
            yield line

    async def _send(self, obj: dict[str, Any]) -> None:
        data = json.dumps(obj, separators=(",", ":")).encode("utf-8") + b"\n"
        try:
            self._writer.write(data)
            await self._writer.drain()
        except OSError as err:
            raise ControlConnectionError(self.path, f"cannot send: {err}") from None

    async def _read_line(self, timeout_s: float | None) -> dict[str, Any] | None:
        """The next line as an object; None at the daemon's close."""
        try:
            raw = await wait_for(self._reader.readline(), timeout_s)
        except asyncio.TimeoutError:
            reason = f"no reply within {timeout_s:g} s"
            raise ControlConnectionError(self.path, reason) from None
        except ValueError:
            raise ControlConnectionError(
                self.path, f"a reply line longer than {REPLY_LIMIT} bytes") from None
        except OSError as err:
            raise ControlConnectionError(self.path, f"connection lost: {err}") from None
        if not raw.endswith(b"\n"):
            return None         # EOF, or a line cut off by the daemon's close
        try:
            line = json.loads(raw)
        except ValueError as err:
            raise ControlConnectionError(self.path, f"not a JSON line from avoidd: {err}") from None
        if not isinstance(line, dict):
            raise ControlConnectionError(self.path, "not a JSON object from avoidd")
        return line


def _command_error(error: Any) -> CommandError:
    if not isinstance(error, dict):
        return CommandError(ErrorCode.INTERNAL, f"malformed error from avoidd: {error!r}")
    try:
        code = ErrorCode(error.get("code"))
    except ValueError:
        code = ErrorCode.INTERNAL
    return CommandError(code, str(error.get("message", "")))


def _result(reply: dict[str, Any], request_id: int) -> dict[str, Any]:
    """The result of the reply to ``request_id``; an error reply without an id (the server
    refused the connection or the line before reading it: busy, idle) counts as its reply."""
    if reply.get("id") not in (request_id, None):
        msg = f"a reply to request {reply.get('id')!r} where {request_id} was expected"
        raise CommandError(ErrorCode.INTERNAL, msg)
    if reply.get("ok") is True:
        result = reply.get("result")
        return result if isinstance(result, dict) else {"value": result}
    raise _command_error(reply.get("error"))


__all__ = ["ControlClient", "ControlConnectionError"]
