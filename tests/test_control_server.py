"""The control socket (avoidd.control.server) over real Unix sockets, against the stub
controller of tests/control_stub.py; the client (avoidd.control.client) against the server."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import stat
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
from control_stub import FIELD, StubController, socket_dir
from structlog.testing import capture_logs

from avoidd.control.api import MAX_LINE_BYTES, MOVING_COMMANDS, CommandError, ErrorCode
from avoidd.control.client import ControlClient, ControlConnectionError
from avoidd.control.server import (
    TOO_SLOW,
    ControlServer,
    ControlSocketError,
    RequestError,
    parse_proc_status,
    parse_request,
)

pytestmark = pytest.mark.timeout(60)


@contextlib.asynccontextmanager
async def serving(controller: StubController | None = None,
                  **options: Any) -> AsyncIterator[tuple[ControlServer, StubController, Path]]:
    """A started server in a fresh directory; closed (and checked gone) at the end."""
    controller = controller or StubController()
    options.setdefault("permitted_uids", [os.getuid()])
    with socket_dir() as folder:
        path = folder / "control.sock"
        server = ControlServer(controller, path=path, **options)
        await server.start()
        try:
            yield server, controller, path
        finally:
            await server.aclose()
        assert not path.exists()


class Raw:
    """A bare client: bytes out, JSON lines in."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, path: Path, limit: int = 2**16) -> Raw:
        """Connect; the reader stops taking data from the socket at twice ``limit``."""
        reader, writer = await asyncio.open_unix_connection(path, limit=limit)
        return cls(reader, writer)

    async def send(self, data: bytes) -> None:
        self.writer.write(data)
        await self.writer.drain()

    async def line(self, timeout: float = 5.0) -> dict[str, Any] | None:
        raw = await asyncio.wait_for(self.reader.readline(), timeout)
        return json.loads(raw) if raw else None

    async def ask(self, cmd: str, request_id: Any = 1, **args: Any) -> dict[str, Any]:
        await self.send(json.dumps({"id": request_id, "cmd": cmd, "args": args}).encode()
                        + b"\n")
        reply = await self.line()
        assert reply is not None, f"connection closed instead of a reply to {cmd}"
        return reply

    async def expect_eof(self, timeout: float = 5.0) -> None:
        """Wait for the server to close the connection (TimeoutError if it does not);
        what is left unread is discarded."""
        async def drain() -> None:
            while await self.reader.read(65536):
                pass
        with contextlib.suppress(ConnectionResetError):
            await asyncio.wait_for(drain(), timeout)

    async def close(self) -> None:
        self.writer.close()
        with contextlib.suppress(OSError):
            await self.writer.wait_closed()


def error_of(reply: dict[str, Any] | None) -> tuple[str, str]:
    assert reply is not None
    assert reply["ok"] is False, reply
    return reply["error"]["code"], reply["error"]["message"]


class TestParseRequest:
    def test_valid_request_keeps_id_and_args(self) -> None:
        """A well-formed start gives its id, command and typed arguments."""
        req = parse_request(b'{"id": "a7", "cmd": "start", "args": {"field": "north", '
                            b'"mode": "resume"}}\n')
        assert (req.id, req.cmd, req.args.model_dump()) == (
            "a7", "start", {"field": "north", "mode": "resume"})

    def test_args_may_be_left_out(self) -> None:
        """A command without arguments needs no ``args`` object."""
        assert parse_request(b'{"cmd": "status"}').cmd == "status"

    @pytest.mark.parametrize(("line", "code", "words"), [
        (b"\xff\xfe{}", "bad_request", "not valid UTF-8 (byte 0xff at offset 0)"),
        (b'{"cmd": "status"', "bad_request", "not JSON"),
        (b"[1, 2]", "bad_request", "must be a JSON object, got an array"),
        (b'"status"', "bad_request", "must be a JSON object, got a string"),
        (b"[" * 100_000, "bad_request", "not usable JSON: RecursionError"),
        (b'{"cmd": "status", "id": ' + b"9" * 5000 + b"}", "bad_request",
         "not usable JSON: ValueError: Exceeds the limit"),
        (b'{"cmd": "takeoff"}', "unknown_command", "unknown command 'takeoff'"),
        (b'{"cmd": 7}', "bad_request", "cmd: Input should be a valid string"),
        (b'{"cmd": "status", "argz": {}}', "bad_request", "argz: Extra inputs"),
        (b'{"cmd": "status", "args": []}', "bad_request", "args: Input should be a valid dict"),
        (b'{"cmd": "check"}', "bad_request", "check: args.field: Field required"),
        (b'{"cmd": "check", "args": {"field": 3}}', "bad_request",
         "args.field: Input should be a valid string (got 3)"),
        (b'{"cmd": "check", "args": {"field": ""}}', "bad_request", "args.field: String should"),
        (b'{"cmd": "start", "args": {"field": "f", "mode": "again"}}', "bad_request",
         "args.mode: Input should be 'auto', 'resume' or 'fresh'"),
        (b'{"cmd": "pause", "args": {"now": true}}', "bad_request",
         "pause: args.now: Extra inputs are not permitted"),
    ])
    def test_bad_requests_say_what_is_wrong(self, line: bytes, code: str, words: str) -> None:
        """Each kind of bad line is refused with its code and a message naming the field."""
        with pytest.raises(RequestError) as info:
            parse_request(line)
        assert info.value.code.value == code
        assert words in info.value.message

    def test_the_id_of_a_bad_request_is_kept(self) -> None:
        """An object with an id but a bad command still gets its id back."""
        with pytest.raises(RequestError) as info:
            parse_request(b'{"id": 9, "cmd": "fly"}')
        assert info.value.request_id == 9


class TestProcStatus:
    def test_effective_uid_and_groups(self) -> None:
        """The Uid line's second number is the effective uid; Groups lists the supplementary."""
        text = "Name:\tpython\nUid:\t1000\t1001\t1000\t1000\nGid:\t100\t100\t100\t100\n" \
               "Groups:\t4 24 27 1001 \n"
        assert parse_proc_status(text) == (1001, frozenset({4, 24, 27, 1001}))

    def test_no_groups(self) -> None:
        """An empty Groups line is no group."""
        assert parse_proc_status("Uid:\t5\t5\t5\t5\nGroups:\t\n") == (5, frozenset())


@pytest.mark.asyncio
class TestSocketFile:
    async def test_mode_group_and_removal(self) -> None:
        """The socket is 0660, in the configured group, and removed on close (twice is fine)."""
        with socket_dir() as folder:
            path = folder / "c.sock"
            server = ControlServer(StubController(), path=path, socket_group=os.getgid())
            await server.start()
            st = os.stat(path)
            assert stat.S_ISSOCK(st.st_mode)
            assert stat.S_IMODE(st.st_mode) == 0o660
            assert st.st_gid == os.getgid()
            await server.aclose()
            await server.aclose()
            assert not path.exists()

    async def test_stale_socket_is_replaced(self) -> None:
        """A socket file nobody listens on (a daemon that died) is removed and rebound."""
        with socket_dir() as folder:
            path = folder / "c.sock"
            dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            dead.bind(str(path))
            dead.close()
            assert path.exists()
            with capture_logs() as logs:
                async with ControlServer(StubController(), path=path):
                    client = await ControlClient.connect(path)
                    assert "status" in await client.request("status")
                    await client.aclose()
            assert any(e["event"] == "control.stale_socket_removed" for e in logs)

    async def test_a_live_daemon_is_not_displaced(self) -> None:
        """A second server at the path of a listening one refuses, and the first goes on."""
        async with serving() as (_, _, path):
            second = ControlServer(StubController(), path=path)
            with pytest.raises(ControlSocketError, match="another daemon is listening"):
                await second.start()
            client = await ControlClient.connect(path)
            assert (await client.request("status"))["status"]["daemon"] == "ready"
            await client.aclose()

    async def test_a_regular_file_is_not_removed(self) -> None:
        """A file that is not a socket stays where it is and start() says why."""
        with socket_dir() as folder:
            path = folder / "c.sock"
            path.write_text("notes", encoding="utf-8")
            with pytest.raises(ControlSocketError, match="not a socket"):
                await ControlServer(StubController(), path=path).start()
            assert path.read_text(encoding="utf-8") == "notes"

    async def test_path_too_long(self) -> None:
        """A path longer than sun_path is refused with its length."""
        path = Path("/tmp") / ("x" * 120) / "c.sock"
        with pytest.raises(ControlSocketError, match="path too long"):
            await ControlServer(StubController(), path=path).start()

    async def test_unknown_group(self) -> None:
        """An unknown socket group is a configuration error."""
        with socket_dir() as folder:
            server = ControlServer(StubController(), path=folder / "c.sock",
                                   socket_group="no-such-group-avoidd")
            with pytest.raises(ControlSocketError, match="no such group"):
                await server.start()

    async def test_chown_refused_is_logged(self, monkeypatch: pytest.MonkeyPatch) -> None:
        """A chown the process may not do is logged and the server still listens.

        As root every chown succeeds, so there the refusal is the kernel's EPERM raised by
        a patched os.chown; as another user it is a real chown to group 0."""
        if os.geteuid() == 0:
            def refuse(*_: Any) -> None:
                raise PermissionError(1, "Operation not permitted")
            monkeypatch.setattr(os, "chown", refuse)
        with capture_logs() as logs:
            async with serving(socket_group=0) as (_, _, path):
                client = await ControlClient.connect(path)
                await client.request("status")
                await client.aclose()
        failed = [e for e in logs if e["event"] == "control.chown_failed"]
        assert failed
        assert failed[0]["error"] == "Operation not permitted"


@pytest.mark.asyncio
class TestCommands:
    async def test_status_fields_check(self) -> None:
        """The read-only commands answer with the controller's state, ids echoed."""
        async with serving() as (_, stub, path):
            raw = await Raw.open(path)
            status = await raw.ask("status", request_id="s1")
            assert status["id"] == "s1"
            assert status["ok"] is True
            assert status["result"]["status"]["link"]["connected"] is True
            fields = await raw.ask("fields", request_id=2)
            assert fields["result"]["fields"][0]["rows"] == len(stub.route.rows)
            check = await raw.ask("check", field=FIELD)
            assert check["result"]["ok"] is True
            assert check["result"]["route"]["rows"] == len(stub.route.rows)
            assert error_of(await raw.ask("check", field="nowhere")) == (
                "not_found", f"no field 'nowhere'; known: {FIELD}")
            await raw.close()

    async def test_client_request_and_errors(self) -> None:
        """ControlClient returns results and raises CommandError for an error reply."""
        async with serving() as (_, stub, path), await ControlClient.connect(path) as client:
            result = await client.request("start", field=FIELD, mode="auto")
            assert "started" in result["message"]
            assert stub.run is not None
            assert stub.run["state"] == "mission"
            with pytest.raises(CommandError) as info:
                await client.request("start", field=FIELD, mode="auto")
            assert info.value.code is ErrorCode.BUSY

    async def test_client_errors_name_the_socket(self) -> None:
        """No socket, a refused connection: each says so with the path."""
        with socket_dir() as folder:
            missing = folder / "none.sock"
            with pytest.raises(ControlConnectionError) as info:
                await ControlClient.connect(missing)
            assert str(info.value) == f"is avoidd serve running? socket {missing}: no such socket"
            dead = folder / "dead.sock"
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.bind(str(dead))
            s.close()
            with pytest.raises(ControlConnectionError, match="connection refused"):
                await ControlClient.connect(dead)

    @pytest.mark.skipif(os.geteuid() == 0, reason="root connects whatever the socket's mode")
    async def test_permission_denied_names_the_group(self) -> None:
        """A socket the user may not open: the message says so and names its group."""
        async with serving() as (_, _, path):
            os.chmod(path, 0)
            with pytest.raises(ControlConnectionError, match=r"permission denied .*group"):
                await ControlClient.connect(path)

    async def test_daemon_closing_mid_request(self) -> None:
        """The server closing while a request waits gives ControlConnectionError."""
        stub = StubController()
        stub.delay_s = 5.0
        async with serving(stub) as (server, _, path):
            client = await ControlClient.connect(path)
            pending = asyncio.create_task(client.request("status"))
            await asyncio.sleep(0.2)
            await server.aclose()
            with pytest.raises(ControlConnectionError, match="closed the connection"):
                await pending
            await client.aclose()


@pytest.mark.asyncio
class TestBadInput:
    async def test_every_bad_line_gets_a_reply_and_the_connection_goes_on(self) -> None:
        """Malformed JSON, non-objects, unknown commands, bad args, invalid UTF-8: one reply
        each, in order, then a good request still works on the same connection."""
        async with serving() as (_, stub, path):
            raw = await Raw.open(path)
            lines = [b"{not json", b"[]", b"42", b'{"cmd": "explode"}',
                     b'{"id": 4, "cmd": "check"}', b'{"cmd": "check", "args": {"field": ["a"]}}',
                     b"\xc3\x28\n", b""]
            await raw.send(b"\n".join(lines))
            codes = [error_of(await raw.line())[0] for _ in range(7)]
            assert codes == ["bad_request", "bad_request", "bad_request", "unknown_command",
                             "bad_request", "bad_request", "bad_request"]
            assert (await raw.ask("status", request_id=5))["ok"] is True
            assert stub.calls == [("status",)]
            await raw.close()

    async def test_a_lone_surrogate_id_is_echoed(self) -> None:
        """An id JSON can carry but UTF-8 cannot (a lone surrogate) comes back escaped."""
        async with serving() as (_, _, path):
            raw = await Raw.open(path)
            await raw.send(b'{"id": "\\ud800", "cmd": "nope"}\n')
            reply = await raw.line()
            assert reply is not None
            assert reply["id"] == "\ud800"
            assert error_of(reply)[0] == "unknown_command"
            await raw.close()

    async def test_subscribe_failing_status_ends_the_subscription(self) -> None:
        """A controller bug while subscribing: an ``internal`` reply, the subscription
        closed on the bus, and the connection closed."""
        async with serving() as (_, stub, path):
            raw = await Raw.open(path)
            stub.fail = KeyError("link")
            with capture_logs():
                assert error_of(await raw.ask("subscribe"))[0] == "internal"
            await raw.expect_eof()
            assert stub.bus.subscribers == 0
            await raw.close()

    async def test_an_event_that_is_not_json_is_skipped(self) -> None:
        """A published line JSON cannot encode is logged and skipped; the stream goes on."""
        async with serving() as (_, stub, path):
            raw = await Raw.open(path)
            assert (await raw.ask("subscribe"))["ok"]
            with capture_logs() as logs:
                stub.bus.event("bad", value=object())
                stub.bus.event("good")
                line = await raw.line()
            assert line is not None
            assert line["name"] == "good"
            assert [e["event"] for e in logs if e["log_level"] == "error"] == [
                "control.event_not_json"]
            await raw.close()

    async def test_blank_lines_are_ignored(self) -> None:
        """Empty lines between requests get no reply."""
        async with serving() as (_, _, path):
            raw = await Raw.open(path)
            await raw.send(b"\n\r\n  \n")
            reply = await raw.ask("status", request_id=1)
            assert reply["id"] == 1
            assert reply["ok"]
            await raw.close()

    async def test_oversized_line(self) -> None:
        """A line over MAX_LINE_BYTES gets too_long and is dropped; the server goes on."""
        async with serving() as (server, stub, path):
            raw = await Raw.open(path)
            raw.writer.write(b'{"cmd": "status", "pad": "' + b"x" * (MAX_LINE_BYTES + 10))
            with contextlib.suppress(ConnectionError):
                await raw.writer.drain()
            code, message = error_of(await raw.line())
            assert code == "too_long"
            assert str(MAX_LINE_BYTES) in message
            await raw.expect_eof()
            await raw.close()
            assert stub.calls == []
            # A line of exactly the limit (newline not counted) is still read.
            ok = await Raw.open(path, limit=2**20)
            bare = len(json.dumps({"cmd": "status", "id": ""}))
            padded = json.dumps({"cmd": "status", "id": "x" * (MAX_LINE_BYTES - bare)}).encode()
            assert len(padded) == MAX_LINE_BYTES
            await ok.send(padded + b"\n")
            reply = await ok.line()
            assert reply is not None
            assert reply["ok"] is True
            await ok.close()
            assert server.connections <= 1

    async def test_a_flood_without_newline_is_not_buffered(self) -> None:
        """8 MiB without a newline: the server refuses at the limit instead of reading it all."""
        async with serving() as (_, _, path):
            raw = await Raw.open(path)

            async def flood() -> None:
                with contextlib.suppress(ConnectionError):
                    for _ in range(128):
                        raw.writer.write(b"y" * 65536)
                        await raw.writer.drain()

            writer = asyncio.create_task(flood())
            assert error_of(await raw.line())[0] == "too_long"
            await asyncio.wait_for(writer, 10)
            await raw.close()

    async def test_idle_client_is_closed(self) -> None:
        """A client that connects and sends nothing is told and closed after the idle timeout."""
        async with serving(idle_timeout_s=0.3) as (server, _, path):
            raw = await Raw.open(path)
            started = time.monotonic()
            code, message = error_of(await raw.line())
            assert code == "bad_request"
            assert message == "no request within 0.3 s: closing"
            await raw.expect_eof()
            assert 0.25 < time.monotonic() - started < 3.0
            await raw.close()
            await asyncio.sleep(0.05)
            assert server.connections == 0

    async def test_subscriber_is_not_idle(self) -> None:
        """A subscriber that sends nothing more is kept past the idle timeout."""
        async with serving(idle_timeout_s=0.2) as (_, stub, path):
            raw = await Raw.open(path)
            assert (await raw.ask("subscribe"))["ok"]
            await asyncio.sleep(0.6)
            stub.bus.event("run.test", n=1)
            event = await raw.line()
            assert event is not None
            assert event["name"] == "run.test"
            await raw.close()

    async def test_disconnect_mid_request_runs_nothing(self) -> None:
        """A request cut off by the client's close (no newline) is never carried out."""
        async with serving() as (_, stub, path):
            for cut in (b'{"cmd": "start", "args": {"field": "', f'{{"cmd": "start", "args": '
                        f'{{"field": "{FIELD}"}}}}'.encode()):
                raw = await Raw.open(path)
                await raw.send(cut)
                await raw.close()
            await asyncio.sleep(0.1)
            assert stub.calls == []
            async with await ControlClient.connect(path) as client:
                await client.request("status")
            assert stub.calls == [("status",)]

    async def test_disconnect_mid_reply(self) -> None:
        """A client gone before its reply is written costs nothing; the next one is served."""
        stub = StubController()
        stub.delay_s = 0.2
        with capture_logs() as logs:
            async with serving(stub) as (server, _, path):
                for _ in range(3):
                    raw = await Raw.open(path)
                    await raw.send(b'{"cmd": "status"}\n')
                    await raw.close()
                await asyncio.sleep(0.5)
                assert server.connections == 0
                stub.delay_s = 0.0
                async with await ControlClient.connect(path) as client:
                    await client.request("status")
        assert not [e for e in logs if e["log_level"] in {"error", "critical"}]

    async def test_controller_bug_is_internal_and_logged(self) -> None:
        """A plain exception in the controller: an ``internal`` reply, a logged traceback,
        and the same connection serves the next request."""
        async with serving() as (_, stub, path):
            raw = await Raw.open(path)
            stub.fail = ZeroDivisionError("division by zero")
            with capture_logs() as logs:
                code, message = error_of(await raw.ask("status"))
            assert code == "internal"
            assert "ZeroDivisionError: division by zero" in message
            logged = [e for e in logs if e["event"] == "control.internal_error"]
            assert logged
            assert logged[0]["exc_info"] is True
            assert logged[0]["cmd"] == "status"
            assert (await raw.ask("status"))["ok"] is True
            await raw.close()

    async def test_too_many_clients(self) -> None:
        """Beyond max_clients a connection gets ``busy`` and is closed; a slot freed is
        used again, and the connected clients are unaffected."""
        async with serving(max_clients=32) as (server, _, path):
            clients = [await Raw.open(path) for _ in range(32)]
            await asyncio.sleep(0.1)
            assert server.connections == 32
            extra = await Raw.open(path)
            code, message = error_of(await extra.line())
            assert code == "busy"
            assert "too many clients (32)" in message
            await extra.expect_eof()
            await extra.close()
            with pytest.raises(CommandError) as info:
                async with await ControlClient.connect(path) as client:
                    await client.request("status")
            assert info.value.code is ErrorCode.BUSY
            assert (await clients[5].ask("status"))["ok"]
            await clients.pop().close()
            await asyncio.sleep(0.1)
            again = await Raw.open(path)
            assert (await again.ask("status"))["ok"]
            for c in [*clients, again]:
                await c.close()

    async def test_many_clients_at_once(self) -> None:
        """Twenty clients asking together are all answered."""
        async with serving() as (_, _, path):
            async def one(i: int) -> str:
                async with await ControlClient.connect(path) as client:
                    status = await client.request("status")
                    return str(status["status"]["daemon"]) + str(i)
            results = await asyncio.gather(*(one(i) for i in range(20)))
            assert results == [f"ready{i}" for i in range(20)]


@pytest.mark.asyncio
class TestPermissions:
    @pytest.mark.parametrize("cmd", sorted(MOVING_COMMANDS))
    async def test_moving_command_refused_when_not_permitted(self, cmd: str) -> None:
        """start/resume/rtl/land from a uid and groups not permitted are refused before the
        controller, and the reply names the uid, its groups and what is needed."""
        async with serving(permitted_uids=[], permitted_gids=[54321]) as (_, stub, path):
            raw = await Raw.open(path)
            args = {"field": FIELD} if cmd == "start" else {}
            code, message = error_of(await raw.ask(cmd, **args))
            assert code == "forbidden"
            assert f"uid {os.getuid()} (groups " in message
            assert str(os.getgid()) in message
            assert "needs membership of group 54321" in message
            assert stub.calls == []
            await raw.close()

    async def test_pause_and_abort_never_refused(self) -> None:
        """pause and abort reach the controller even for a peer permitted nothing."""
        stub = StubController()
        async with serving(stub, permitted_uids=[]) as (_, _, path):
            raw = await Raw.open(path)
            # No run yet: the controller's own refusal, not the server's.
            assert error_of(await raw.ask("pause"))[0] == "refused"
            await stub.start(FIELD, "auto")
            assert (await raw.ask("pause"))["result"]["state"] == "paused"
            assert (await raw.ask("abort"))["result"]["state"] == "held"
            assert [c[0] for c in stub.calls] == ["pause", "start", "pause", "abort"]
            await raw.close()

    async def test_read_only_commands_need_no_permission(self) -> None:
        """status, fields, check and subscribe need only access to the socket."""
        async with serving(permitted_uids=[]) as (_, _, path):
            raw = await Raw.open(path)
            for cmd, args in [("status", {}), ("fields", {}), ("check", {"field": FIELD}),
                              ("subscribe", {})]:
                assert (await raw.ask(cmd, **args))["ok"], cmd
            await raw.close()

    @pytest.mark.parametrize("by", ["uid", "gid"])
    async def test_accepted_when_permitted(self, by: str) -> None:
        """The peer's uid, or its group, in the permitted lists lets start through."""
        options = ({"permitted_uids": [os.getuid()]} if by == "uid"
                   else {"permitted_uids": [], "permitted_gids": [os.getgid()]})
        async with serving(**options) as (_, stub, path):
            async with await ControlClient.connect(path) as client:
                await client.request("start", field=FIELD, mode="fresh")
            assert stub.calls[-1] == ("start", FIELD, "fresh")

    @pytest.mark.skipif(os.geteuid() != 0 or not Path("/usr/bin/python3").exists(),
                        reason="needs root (to run a client as another user) and /usr/bin/python3")
    @pytest.mark.parametrize("permitted", [True, False])
    async def test_another_user_by_supplementary_group(self, permitted: bool) -> None:
        """A real client process running as nobody with a supplementary group: start is
        accepted when that group is permitted (read from /proc/<pid>/status), refused when
        not, with nobody's uid and groups in the message."""
        group = 43210
        allowed = [group] if permitted else [group + 1]
        script = ("import socket, sys\ns = socket.socket(socket.AF_UNIX)\ns.connect(sys.argv[1])\n"
                  f"s.sendall(b'{{\"cmd\": \"start\", \"args\": {{\"field\": \"{FIELD}\"}}}}\\n')\n"
                  "print(s.makefile().readline(), end='')\n")
        async with serving(socket_group=group, permitted_uids=[],
                           permitted_gids=allowed) as (_, stub, path):
            proc = await asyncio.create_subprocess_exec(
                "/usr/bin/python3", "-c", script, str(path), user=65534, group=65534,
                extra_groups=[group], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            out, err = await asyncio.wait_for(proc.communicate(), 20)
            assert proc.returncode == 0, err.decode()
            reply = json.loads(out)
            if permitted:
                assert reply["ok"] is True
                assert stub.calls == [("start", FIELD, "auto")]
            else:
                code, message = error_of(reply)
                assert code == "forbidden"
                assert stub.calls == []
                assert "uid 65534 (groups 43210, 65534)" in message


@pytest.mark.asyncio
class TestSubscribe:
    async def test_status_then_events_then_client_close(self) -> None:
        """The reply carries the current status, then the published lines in order; the
        client's close ends the subscription on the daemon's side."""
        async with serving() as (_, stub, path):
            raw = await Raw.open(path)
            reply = await raw.ask("subscribe", request_id="w")
            assert reply["id"] == "w"
            assert reply["result"]["status"]["run"] is None
            assert stub.bus.subscribers == 1
            await stub.start(FIELD, "auto")
            stub.advance(3)
            first = await raw.line()
            assert first is not None
            assert (first["name"], first["state"]) == ("run.state",
                                                                            "mission")
            lines = [await raw.line() for _ in range(2)]
            assert [line and line["type"] for line in lines] == ["status", "status"]
            assert lines[-1] is not None
            assert lines[-1]["status"]["run"]["next_item"] == 3
            await raw.close()
            for _ in range(50):
                if stub.bus.subscribers == 0:
                    break
                await asyncio.sleep(0.02)
            assert stub.bus.subscribers == 0

    async def test_client_subscribe_iterator(self) -> None:
        """ControlClient.subscribe yields the status first, then the lines, and ends when
        the daemon closes."""
        async with serving() as (server, stub, path):
            client = await ControlClient.connect(path)
            lines = client.subscribe()
            first = await anext(lines)
            assert first["type"] == "status"
            assert first["status"]["daemon"] == "ready"
            stub.bus.event("sensing.radar_lost", reason="no frames for 1.0 s")
            event = await anext(lines)
            assert event["name"] == "sensing.radar_lost"
            await server.aclose()
            with pytest.raises(StopAsyncIteration):
                await anext(lines)
            await client.aclose()

    async def test_slow_subscriber_is_dropped_and_told(self) -> None:
        """A subscriber that stops reading overflows its bounded queue: the daemon drops it
        (it publishes on without waiting), and the last line it gets is ``too slow``."""
        stub = StubController(queue=8)
        async with serving(stub, write_timeout_s=5.0) as (_, _, path):
            raw = await Raw.open(path)
            assert (await raw.ask("subscribe"))["ok"]
            # Slow enough for the server to keep up until the socket's buffers are full.
            published = 0
            while stub.bus.subscribers and published < 5000:
                stub.bus.event("bulk", pad="z" * 8192, n=published)
                published += 1
                await asyncio.sleep(0.002)
            assert stub.bus.subscribers == 0, "never dropped"
            assert published > 20, "dropped before the buffers filled"
            lines = []
            while (line := await raw.line()) is not None:
                lines.append(line)
            assert lines[-1] == TOO_SLOW
            assert all(line.get("name") == "bulk" for line in lines[:-1])
            assert len(lines) - 1 < published
            await raw.close()

    async def test_subscriber_that_never_reads_is_closed(self) -> None:
        """A subscriber that reads nothing at all (a bare socket) is dropped from the bus and
        closed after the write timeout, and the server answers others meanwhile."""
        stub = StubController(queue=8)
        loop = asyncio.get_running_loop()
        async with serving(stub, write_timeout_s=0.5) as (server, _, path):
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
                sock.setblocking(False)
                await loop.sock_connect(sock, str(path))
                await loop.sock_sendall(sock, b'{"cmd": "subscribe"}\n')
                await asyncio.sleep(0.1)
                with capture_logs() as logs:
                    for n in range(5000):
                        stub.bus.event("bulk", pad="z" * 8192, n=n)
                        await asyncio.sleep(0.002)
                        if not stub.bus.subscribers:
                            break
                    assert stub.bus.subscribers == 0
                    assert n > 20, "dropped before the buffers filled"
                    async with await ControlClient.connect(path) as client:
                        await client.request("status")
                    for _ in range(100):
                        if server.connections == 0:
                            break
                        await asyncio.sleep(0.05)
                    assert server.connections == 0
                assert "control.write_timeout" in [e["event"] for e in logs]

    async def test_aclose_ends_subscribers_and_connections(self) -> None:
        """Closing the server ends subscriptions and idle connections and removes the file."""
        async with serving() as (server, stub, path):
            sub = await Raw.open(path)
            assert (await sub.ask("subscribe"))["ok"]
            idle = await Raw.open(path)
            await asyncio.sleep(0.05)
            assert server.connections == 2
            await server.aclose()
            assert server.connections == 0
            assert stub.bus.subscribers == 0
            await sub.expect_eof(1.0)
            await idle.expect_eof(1.0)
            assert not path.exists()
            for c in (sub, idle):
                await c.close()


def test_server_module_in_a_fresh_interpreter(tmp_path: Path) -> None:
    """The modules import on their own (no test-only import order hides a cycle)."""
    out = subprocess.run([sys.executable, "-c",
                          "import avoidd.control.server, avoidd.control.client, "
                          "avoidd.cli.operator"], capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent)},
                         check=False, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
