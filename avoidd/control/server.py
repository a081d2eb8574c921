"""The control socket of ``avoidd serve``: JSON lines over a Unix stream socket.

::

    server = ControlServer(controller, path="/run/avoidd/control.sock", socket_group="avoidd",
                           permitted_uids=[], permitted_gids=["avoidd"])
    await server.start()          # listening, mode 0660, group avoidd
    ...
    await server.aclose()         # connections cancelled, subscribers closed, socket removed

The wire format is :mod:`avoidd.control.api`'s. Results: ``status`` replies
``{"status": <Status>}``, ``fields`` ``{"fields": [...]}`` (a reply's result is always an
object), every other command the controller's dict as it is.

Choices
-------
* **One task per connection**, owned by the server's :class:`~avoidd._aio.TaskOwner`
  (``asyncio.start_unix_server`` is given a plain callback that spawns it, so no connection
  task is left to asyncio), cancelled and awaited on :meth:`ControlServer.aclose`. A request is
  served to its end before the next line is read: one request, one reply.
* **Bounded reads.** The stream reader's ``limit`` is :data:`~avoidd.control.api.MAX_LINE_BYTES`:
  a longer line gets a ``too_long`` reply and the connection is dropped (its rest cannot be
  framed), and the transport stops reading while the buffer is full, so a client cannot make
  the daemon buffer without bound. A line cut off by the peer's close is never executed.
* **Idle timeout** (30 s by default) while waiting for a request line: a client that connects
  and sends nothing gets an error and is closed. A subscriber only receives, and is exempt.
* **Writes time out** (10 s): a peer that stops reading its replies is dropped instead of
  holding a connection slot. A subscriber that falls :data:`~avoidd.control.api.SUBSCRIBER_QUEUE`
  events behind is dropped by its :class:`~avoidd.control.api.Subscription` (the daemon never
  waits); it is sent ``{"type": "error", "error": {"code": "busy", "message": "too slow:
  dropped"}}`` when the write still goes through.
* **At most** ``max_clients`` (32) connections, subscribers included: one more is sent a
  ``busy`` error and closed at once.
* **Permissions**: the peer's credentials are read once per connection with ``SO_PEERCRED``
  (pid, effective uid, effective gid at ``connect()``), and its supplementary groups from
  ``/proc/<pid>/status`` (``Groups:``) at accept time. We chose ``/proc`` over
  ``os.getgrouplist``: it is what the peer process actually holds (``newgrp``, ``sg``, a
  unit's ``SupplementaryGroups=``, a login that predates a change to ``/etc/group``) and it
  needs no NSS lookup, which may block on LDAP. The ``Uid:`` line's effective uid must match the
  peer's, otherwise (the pid ended and was reused) only the primary gid counts. A command in
  :data:`~avoidd.control.api.MOVING_COMMANDS` needs the uid in ``permitted_uids`` or one of the
  groups in ``permitted_gids``; nothing is permitted implicitly, root included (the daemon's
  configuration says who may fly). ``pause`` and ``abort`` are never refused.
* **The socket file** is bound, chmod 0660 and chowned to ``socket_group`` (None or ``""``:
  not chowned, the group stays the process's) before ``listen()``,
  so no connection arrives while it is still open to the umask's mode. A file already at the
  path is removed only when it is a socket nobody answers on (a daemon that died); a live one
  or a non-socket file makes :meth:`start` fail with :class:`ControlSocketError`. A chown the
  process may not do is logged (``control.chown_failed``) and the server goes on.
* **A controller bug** (any exception but :class:`~avoidd.control.api.CommandError`) is logged
  with its traceback (``control.internal_error``) and answered ``internal``; the connection
  and the server go on.
"""

from __future__ import annotations

import asyncio
import contextlib
import grp
import itertools
import json
import os
import socket
import stat
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import structlog
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from avoidd._aio import TaskOwner, wait_for
from avoidd.control.api import (
    COMMANDS,
    MAX_LINE_BYTES,
    MOVING_COMMANDS,
    CommandError,
    Controller,
    ErrorCode,
    StartMode,
    Subscription,
)
from avoidd.errors import AvoiddError

log = structlog.get_logger()

#: Connections served at once (subscribers included); one more is refused ``busy``.
MAX_CLIENTS = 32
#: Seconds a connection may wait without sending a request line (subscribers exempt).
IDLE_TIMEOUT_S = 30.0
#: Seconds a reply or event may take to be written before the peer is dropped.
WRITE_TIMEOUT_S = 10.0
#: The final line to a subscriber its Subscription dropped.
TOO_SLOW = {"type": "error",
            "error": {"code": ErrorCode.BUSY.value, "message": "too slow: dropped"}}
#: ``sun_path`` holds 108 bytes, one of them the terminating NUL.
_SUN_PATH_MAX = 107


class ControlSocketError(AvoiddError):
    """The control socket could not be set up at ``path`` (``reason`` says why)."""

    def __init__(self, path: Path | str, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"control socket {self.path}: {reason}")


# -- requests (pure) -------------------------------------------------------------------------


class _Args(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class NoArgs(_Args):
    """Commands without arguments."""


class FieldArgs(_Args):
    """``check``: the field's name."""

    field: str = Field(min_length=1, max_length=256)


class StartArgs(FieldArgs):
    """``start``: the field and whether to resume its interrupted run."""

    mode: StartMode = "auto"


ARGS: dict[str, type[_Args]] = dict.fromkeys(COMMANDS, NoArgs) | {
    "check": FieldArgs, "start": StartArgs}


class _Envelope(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    id: Any = None
    cmd: str
    args: dict[str, Any] = Field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Request:
    """A valid request: its id (echoed in the reply), the command and its arguments."""

    id: Any
    cmd: str
    args: _Args


class RequestError(CommandError):
    """A request line the server refuses before any command runs (carries the id, if known)."""

    def __init__(self, code: ErrorCode, message: str, request_id: Any = None) -> None:
        super().__init__(code, message)
        self.request_id = request_id


def _validation_message(err: ValidationError, prefix: str) -> str:
    parts = []
    for e in err.errors():
        where = prefix + ".".join(str(p) for p in e["loc"])
        text = f"{where}: {e['msg']}"
        if e["type"] not in {"missing", "extra_forbidden"}:
            got = json.dumps(e.get("input"), default=repr)
            text += f" (got {got[:40]})"
        parts.append(text)
    return "; ".join(parts)


def _json_kind(value: Any) -> str:
    names = {list: "an array", str: "a string", bool: "a boolean", int: "a number",
             float: "a number", type(None): "null"}
    return names.get(type(value), type(value).__name__)


def parse_request(line: bytes) -> Request:
    """One request line → :class:`Request`, or :class:`RequestError` saying what is wrong."""
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as err:
        msg = f"request is not valid UTF-8 (byte 0x{line[err.start]:02x} at offset {err.start})"
        raise RequestError(ErrorCode.BAD_REQUEST, msg) from None
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as err:
        msg = f"request is not JSON: {err.msg} at column {err.colno}"
        raise RequestError(ErrorCode.BAD_REQUEST, msg) from None
    except (ValueError, RecursionError) as err:    # a 5000-digit number, [[[[...]]]]
        msg = f"request is not usable JSON: {type(err).__name__}: {str(err)[:80]}"
        raise RequestError(ErrorCode.BAD_REQUEST, msg) from None
    if not isinstance(raw, dict):
        msg = f"request must be a JSON object, got {_json_kind(raw)}"
        raise RequestError(ErrorCode.BAD_REQUEST, msg)
    request_id = raw.get("id")
    try:
        envelope = _Envelope.model_validate(raw)
    except ValidationError as err:
        raise RequestError(ErrorCode.BAD_REQUEST, _validation_message(err, ""),
                           request_id) from None
    if envelope.cmd not in ARGS:
        msg = f"unknown command {envelope.cmd!r}; expected one of {', '.join(COMMANDS)}"
        raise RequestError(ErrorCode.UNKNOWN_COMMAND, msg, request_id)
    try:
        args = ARGS[envelope.cmd].model_validate(envelope.args)
    except ValidationError as err:
        msg = f"{envelope.cmd}: {_validation_message(err, 'args.')}"
        raise RequestError(ErrorCode.BAD_REQUEST, msg, request_id) from None
    return Request(request_id, envelope.cmd, args)


def encode(line: dict[str, Any]) -> bytes:
    """One JSON line (``TypeError``/``ValueError`` if ``line`` is not JSON-encodable).
    ASCII with escapes: a lone surrogate a client sent as ``"\\ud800"`` is echoed intact."""
    return json.dumps(line, separators=(",", ":")).encode("ascii") + b"\n"


def error_reply(request_id: Any, err: CommandError) -> dict[str, Any]:
    return {"id": request_id, "ok": False, "error": err.as_dict()}


# -- peers (pure parts) ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Peer:
    """A connected process: ``SO_PEERCRED`` and its groups (primary included)."""

    pid: int
    uid: int
    gid: int
    groups: frozenset[int]


def parse_proc_status(text: str) -> tuple[int | None, frozenset[int]]:
    """``/proc/<pid>/status`` → (effective uid, supplementary groups)."""
    euid: int | None = None
    groups: frozenset[int] = frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key == "Uid":
            fields = value.split()
            euid = int(fields[1]) if len(fields) > 1 else None
        elif key == "Groups":
            groups = frozenset(int(g) for g in value.split())
    return euid, groups


def peer_groups(pid: int, uid: int, gid: int) -> frozenset[int]:
    """The peer's groups: its primary gid and, when ``/proc`` still shows the same process
    (same effective uid), its supplementary groups (module docstring)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text(encoding="ascii")
        euid, groups = parse_proc_status(text)
    except (OSError, ValueError) as err:
        log.warning("control.peer_groups_unknown", pid=pid, uid=uid, error=str(err))
        return frozenset({gid})
    if euid != uid:
        log.warning("control.peer_groups_unknown", pid=pid, uid=uid, proc_uid=euid)
        return frozenset({gid})
    return groups | {gid}


def read_peer(sock: Any) -> Peer:
    """``SO_PEERCRED`` of a connected Unix socket."""
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, gid = struct.unpack("3i", raw)
    return Peer(pid, uid, gid, peer_groups(pid, uid, gid))


def _gid(group: int | str) -> int:
    if isinstance(group, int):
        return group
    try:
        return grp.getgrnam(group).gr_gid
    except KeyError:
        msg = f"no such group: {group!r}"
        raise ValueError(msg) from None


def _uid(user: int | str) -> int:
    if isinstance(user, int):
        return user
    import pwd

    try:
        return pwd.getpwnam(user).pw_uid
    except KeyError:
        msg = f"no such user: {user!r}"
        raise ValueError(msg) from None


def _group_label(gid: int) -> str:
    try:
        return f"{grp.getgrgid(gid).gr_name} ({gid})"
    except KeyError:
        return str(gid)


# -- the server ------------------------------------------------------------------------------


class ControlServer:
    """The control socket (module docstring). An async context manager; ``aclose`` is safe
    to call twice.

    ``socket_group``/``permitted_uids``/``permitted_gids`` take numbers or names (resolved
    in :meth:`start`). ``max_clients``, ``idle_timeout_s`` and ``write_timeout_s`` exist for
    tests; ``idle_timeout_s=None`` waits for ever.
    """

    def __init__(self, controller: Controller, *, path: Path | str,
                 socket_group: int | str | None = None,
                 permitted_uids: Iterable[int | str] = (),
                 permitted_gids: Iterable[int | str] = (),
                 max_clients: int = MAX_CLIENTS,
                 idle_timeout_s: float | None = IDLE_TIMEOUT_S,
                 write_timeout_s: float = WRITE_TIMEOUT_S) -> None:
        self._controller = controller
        self.path = Path(path)
        self._socket_group = socket_group
        self._permitted_users = tuple(permitted_uids)
        self._permitted_groups = tuple(permitted_gids)
        self._uids: frozenset[int] = frozenset()
        self._gids: frozenset[int] = frozenset()
        self._needs = ""
        self._max_clients = max_clients
        self._idle_timeout = idle_timeout_s
        self._write_timeout = write_timeout_s
        self._tasks = TaskOwner("control")
        self._server: asyncio.AbstractServer | None = None
        self._inode: int | None = None
        self._subs: set[Subscription] = set()
        self._ids = itertools.count(1)
        self._closed = False

    @property
    def connections(self) -> int:
        """Connections being served now."""
        return self._tasks.running

    async def __aenter__(self) -> ControlServer:
        await self.start()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        await self.aclose()

    async def start(self) -> None:
        """Listen at :attr:`path` (:class:`ControlSocketError` if it cannot)."""
        if self._server is not None or self._closed:
            msg = "already started" if self._server is not None else "closed"
            raise ControlSocketError(self.path, msg)
        try:
            self._uids = frozenset(_uid(u) for u in self._permitted_users)
            self._gids = frozenset(_gid(g) for g in self._permitted_groups)
            wanted = self._socket_group
            group = None if wanted is None or wanted == "" else _gid(wanted)
        except ValueError as err:
            raise ControlSocketError(self.path, str(err)) from None
        self._needs = self._describe_permitted()
        if len(os.fsencode(self.path)) > _SUN_PATH_MAX:
            msg = f"path too long for a Unix socket ({len(os.fsencode(self.path))} bytes, " \
                  f"at most {_SUN_PATH_MAX})"
            raise ControlSocketError(self.path, msg)
        await self._clear_path()
        sock = self._bind(group)
        try:
            self._server = await asyncio.start_unix_server(
                self._accept, sock=sock, limit=MAX_LINE_BYTES)
        except BaseException:
            sock.close()
            self._unlink()
            raise
        log.info("control.listening", path=str(self.path), group=self._socket_group,
                 permitted=self._needs)

    async def _clear_path(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as err:
                msg = f"cannot create {self.path.parent}: {err.strerror or err}"
                raise ControlSocketError(self.path, msg) from None
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise ControlSocketError(self.path, "exists and is not a socket; not removing it")
        try:
            _, writer = await wait_for(asyncio.open_unix_connection(self.path), 2.0)
        except ConnectionRefusedError:
            self.path.unlink()
            log.info("control.stale_socket_removed", path=str(self.path))
            return
        except (OSError, asyncio.TimeoutError) as err:
            msg = f"exists and cannot be probed ({err or 'timed out'}); not removing it"
            raise ControlSocketError(self.path, msg) from None
        writer.close()
        raise ControlSocketError(self.path, "another daemon is listening on it")

    def _bind(self, group: int | None) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(str(self.path))
            self._inode = os.stat(self.path).st_ino
            os.chmod(self.path, 0o660)
        except OSError as err:
            sock.close()
            raise ControlSocketError(self.path, f"cannot bind: {err.strerror or err}") from None
        if group is not None:
            try:
                os.chown(self.path, -1, group)
            except OSError as err:
                log.warning("control.chown_failed", path=str(self.path), group=self._socket_group,
                            error=err.strerror or str(err))
        return sock

    def _unlink(self) -> None:
        with contextlib.suppress(OSError):
            if self._inode is not None and os.stat(self.path).st_ino == self._inode:
                self.path.unlink()

    async def aclose(self) -> None:
        """Stop listening, end every connection (subscribers first), remove the socket file."""
        if self._closed:
            return
        self._closed = True
        if self._server is not None:
            self._server.close()
        for sub in list(self._subs):
            sub.close()
        await self._tasks.aclose()
        if self._server is not None:
            await self._server.wait_closed()
        self._unlink()
        log.info("control.closed", path=str(self.path))

    # -- connections --

    def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._closed:
            writer.close()
            return
        if self._tasks.running >= self._max_clients:
            log.warning("control.too_many_clients", limit=self._max_clients)
            err = CommandError(ErrorCode.BUSY,
                               f"too many clients ({self._max_clients}): try again later")
            with contextlib.suppress(OSError):
                writer.write(encode(error_reply(None, err)))
            writer.close()    # flushes what was written first
            return
        n = next(self._ids)
        self._tasks.spawn(self._serve(n, reader, writer), name=f"conn{n}")

    async def _serve(self, n: int, reader: asyncio.StreamReader,
                     writer: asyncio.StreamWriter) -> None:
        try:
            try:
                peer = read_peer(writer.get_extra_info("socket"))
            except OSError as err:
                log.warning("control.no_peer_credentials", conn=n, error=str(err))
                return
            log.debug("control.connected", conn=n, pid=peer.pid, uid=peer.uid)
            while (line := await self._read_request(n, reader, writer)) is not None:
                if not line.strip():
                    continue
                try:
                    request = parse_request(line)
                except RequestError as err:
                    log.info("control.bad_request", conn=n, uid=peer.uid, code=err.code.value,
                             message=err.message)
                    if not await self._send(writer, encode(error_reply(err.request_id, err))):
                        return
                    continue
                if request.cmd == "subscribe":
                    await self._stream(n, request, writer, reader)
                    return
                if not await self._send(writer, await self._execute(n, request, peer)):
                    return
        finally:
            writer.close()
            log.debug("control.disconnected", conn=n)

    async def _read_request(self, n: int, reader: asyncio.StreamReader,
                            writer: asyncio.StreamWriter) -> bytes | None:
        """The next complete line; None when the connection must end (EOF, a line cut off
        by the peer's close, idle, too long: the last two with an error reply)."""
        try:
            line = await wait_for(reader.readline(), self._idle_timeout)
        except asyncio.TimeoutError:
            log.info("control.idle", conn=n, timeout_s=self._idle_timeout)
            err = CommandError(ErrorCode.BAD_REQUEST,
                               f"no request within {self._idle_timeout:g} s: closing")
            await self._send(writer, encode(error_reply(None, err)))
            return None
        except ValueError:      # readline's form of LimitOverrunError
            log.warning("control.line_too_long", conn=n, limit=MAX_LINE_BYTES)
            err = CommandError(ErrorCode.TOO_LONG,
                               f"request line longer than {MAX_LINE_BYTES} bytes: closing")
            await self._send(writer, encode(error_reply(None, err)))
            return None
        except OSError:
            return None
        if line and not line.endswith(b"\n"):
            log.info("control.request_cut_off", conn=n, bytes=len(line))
            return None
        return line or None

    async def _send(self, writer: asyncio.StreamWriter, data: bytes) -> bool:
        """Write one line; False when the peer is gone or does not read it in time."""
        try:
            writer.write(data)
            await wait_for(writer.drain(), self._write_timeout)
        except asyncio.TimeoutError:
            log.info("control.write_timeout", timeout_s=self._write_timeout)
            return False
        except OSError:     # ConnectionResetError, BrokenPipeError: the peer went away
            return False
        return True

    def _authorize(self, cmd: str, peer: Peer) -> None:
        if peer.uid in self._uids or peer.groups & self._gids:
            return
        groups = ", ".join(str(g) for g in sorted(peer.groups))
        msg = (f"{cmd} moves the vehicle: uid {peer.uid} (groups {groups}) is not permitted; "
               f"it needs {self._needs}")
        raise CommandError(ErrorCode.FORBIDDEN, msg)

    def _describe_permitted(self) -> str:
        parts = []
        if self._gids:
            parts.append("membership of group " + " or ".join(
                _group_label(g) for g in sorted(self._gids)))
        if self._uids:
            parts.append("uid " + " or ".join(str(u) for u in sorted(self._uids)))
        return " or ".join(parts) if parts else "a permitted uid or group (none is configured)"

    async def _execute(self, n: int, request: Request, peer: Peer) -> bytes:
        """Run one command; its reply line (``internal`` for a controller bug)."""
        cmd = request.cmd
        moving = cmd in MOVING_COMMANDS or cmd in {"pause", "abort"}
        try:
            if cmd in MOVING_COMMANDS:
                self._authorize(cmd, peer)
            if moving:
                log.info("control.command", conn=n, cmd=cmd, uid=peer.uid, pid=peer.pid)
            result = await self._dispatch(request)
            return encode({"id": request.id, "ok": True, "result": result})
        except CommandError as err:
            log.info("control.refused", conn=n, cmd=cmd, uid=peer.uid, code=err.code.value,
                     message=err.message)
            return encode(error_reply(request.id, err))
        except Exception as err:
            return self._internal(n, request, err)

    def _internal(self, n: int, request: Request, err: Exception) -> bytes:
        """Log a controller bug with its traceback (called in its ``except``); its reply."""
        log.exception("control.internal_error", conn=n, cmd=request.cmd)
        internal = CommandError(ErrorCode.INTERNAL,
                                f"{request.cmd}: internal error ({type(err).__name__}: {err}); "
                                "see the avoidd log")
        return encode(error_reply(request.id, internal))

    async def _dispatch(self, request: Request) -> dict[str, Any]:
        c, args = self._controller, request.args
        if isinstance(args, StartArgs):
            return await c.start(args.field, args.mode)
        if isinstance(args, FieldArgs):
            return await c.check(args.field)
        simple = {"pause": c.pause, "resume": c.resume, "abort": c.abort, "rtl": c.rtl,
                  "land": c.land}
        if request.cmd in simple:
            return await simple[request.cmd]()
        if request.cmd == "status":
            return {"status": await c.status()}
        if request.cmd == "fields":
            return {"fields": await c.fields()}
        msg = f"no dispatch for {request.cmd!r}"     # ARGS and this method disagree: a bug
        raise RuntimeError(msg)

    async def _stream(self, n: int, request: Request, writer: asyncio.StreamWriter,
                      reader: asyncio.StreamReader) -> None:
        """``subscribe``: the current status, then the subscription's lines until the peer
        closes, the subscription is dropped or the server closes. Subscribing comes first,
        so that no event between the status and the stream is lost."""
        try:
            sub = self._controller.subscribe()
        except Exception as err:
            await self._send(writer, self._internal(n, request, err))
            return
        self._subs.add(sub)
        watcher: asyncio.Task[None] | None = None
        try:
            try:
                status = await self._controller.status()
                reply = encode({"id": request.id, "ok": True, "result": {"status": status}})
            except CommandError as err:
                await self._send(writer, encode(error_reply(request.id, err)))
                return
            except Exception as err:
                await self._send(writer, self._internal(n, request, err))
                return
            if not await self._send(writer, reply):
                return
            # Ours: it ends the subscription at the peer's EOF; cancelled and awaited below.
            watcher = asyncio.create_task(_close_on_eof(reader, sub), name=f"control:eof{n}")
            log.info("control.subscribed", conn=n)
            while (line := await sub.get()) is not None and not sub.overflowed:
                try:
                    data = encode(line)
                except (TypeError, ValueError) as err:
                    log.error("control.event_not_json", conn=n, error=str(err))
                    continue
                if not await self._send(writer, data):
                    return
            if sub.overflowed:
                log.warning("control.subscriber_dropped", conn=n, reason="too slow")
                await self._send(writer, encode(TOO_SLOW))
        finally:
            sub.close()
            self._subs.discard(sub)
            if watcher is not None:
                watcher.cancel()
                await asyncio.wait({watcher})


async def _close_on_eof(reader: asyncio.StreamReader, sub: Subscription) -> None:
    """Read and discard what a subscriber sends; close ``sub`` at its EOF."""
    with contextlib.suppress(OSError):
        while await reader.read(4096):
            pass
    sub.close()


__all__ = [
    "IDLE_TIMEOUT_S",
    "MAX_CLIENTS",
    "TOO_SLOW",
    "WRITE_TIMEOUT_S",
    "ControlServer",
    "ControlSocketError",
    "Peer",
    "Request",
    "RequestError",
    "encode",
    "parse_proc_status",
    "parse_request",
    "read_peer",
]
