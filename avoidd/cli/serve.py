"""``avoidd serve --config-dir DIR``: the long-running daemon (:mod:`avoidd.daemon`).

The config directory (default ``$CONFIGURATION_DIRECTORY``, else ``/etc/avoidd``) holds
``vehicle.toml``, ``avoidd.toml`` (``kind = "service"``) and ``fields/*.toml``. Every file is
checked first: any problem is printed as ``FILE: key: reason`` and the exit status is 2. After
that the daemon does not exit because a device is missing or goes away (it waits, and says
why in its status); it exits 0 on SIGTERM or SIGINT, having put an airborne vehicle in Hold.
SIGHUP re-reads the field files (refused while a run is in progress; the log says so).

Wiring (:func:`serve`, in this order): the systemd notifier (``$NOTIFY_SOCKET``, a no-op
without it) and the watchdog pinger (``$WATCHDOG_USEC``), started first so that a start that
wedges stops the pings; the :class:`~avoidd.daemon.Daemon` (its start order runs in the
background); the control socket (:class:`~avoidd.control.server.ControlServer`: ``[service]
socket``, ``socket_group``, ``permitted_uids`` and ``permitted_groups``), started at once so
that ``avoidctl status`` answers while the daemon is still starting. A socket that cannot be
set up (another daemon on it, a bad path) is exit 2 with the reason, like a bad config.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import signal
import sys
from collections.abc import Callable, Coroutine, Sequence
from pathlib import Path
from typing import Any

import structlog

from avoidd._aio import TaskOwner, use_flight_switch_interval
from avoidd.config import ConfigDir, load_config_dir
from avoidd.control.server import ControlServer
from avoidd.daemon import Daemon, Notify
from avoidd.errors import AvoiddError, ConfigDirError, ConfigError
from avoidd.sdnotify import Notifier
from avoidd.watchdog import WatchdogPinger

log = structlog.get_logger()

DEFAULT_CONFIG_DIR = Path("/etc/avoidd")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "serve", help="the long-running service: vehicle link, sensors, runs on command",
        description="Connect to PX4 and the sensors and wait for commands on the control "
                    "socket (start, pause, resume, abort, rtl, land). Configs in --config-dir: "
                    "vehicle.toml, avoidd.toml, fields/*.toml; exit 2 if any is invalid.")
    default = os.environ.get("CONFIGURATION_DIRECTORY", "").split(":")[0]
    p.add_argument("--config-dir", type=Path, default=Path(default) if default
                   else DEFAULT_CONFIG_DIR,
                   help="config directory (default: $CONFIGURATION_DIRECTORY, else /etc/avoidd)")
    p.set_defaults(handler=_serve)


def _serve(args: argparse.Namespace) -> int:
    try:
        configs = load_config_dir(args.config_dir)
        permitted_gids = configs.permitted_gids()
    except (ConfigDirError, ConfigError) as err:
        print(f"avoidd serve: invalid configuration in {args.config_dir}:\n{err}",
              file=sys.stderr)
        return 2
    use_flight_switch_interval()
    try:
        return asyncio.run(serve(configs, permitted_gids=permitted_gids))
    except AvoiddError as err:
        print(f"avoidd serve: {err}", file=sys.stderr)
        return 2


async def serve(configs: ConfigDir, *, permitted_gids: tuple[int, ...] = (),
                notify: Notify | None = None, watchdog: WatchdogPinger | None = None,
                beside: Sequence[Callable[[Daemon], Coroutine[Any, Any, None]]] = ()) -> int:
    """Run the daemon and its control socket until SIGTERM/SIGINT; SIGHUP reloads the fields.
    Returns the exit status; :class:`~avoidd.control.server.ControlSocketError` if the socket
    cannot be set up.

    ``notify`` and ``watchdog`` default to :meth:`Notifier.from_env` and a
    :class:`WatchdogPinger` on it (module docstring). ``beside``: coroutines run with the
    daemon, cancelled and awaited before it closes."""
    with contextlib.ExitStack() as stack:
        if notify is None or watchdog is None:
            notifier = stack.enter_context(Notifier.from_env())
            notify = notifier if notify is None else notify
            watchdog = WatchdogPinger(notifier) if watchdog is None else watchdog
        pinger = TaskOwner("watchdog")
        pinger.spawn(watchdog.run(), "pinger")
        try:
            return await _run(configs, permitted_gids, notify, watchdog, beside)
        finally:
            await pinger.aclose()


async def _run(configs: ConfigDir, permitted_gids: tuple[int, ...], notify: Notify,
               watchdog: WatchdogPinger,
               beside: Sequence[Callable[[Daemon], Coroutine[Any, Any, None]]]) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    reloads: set[asyncio.Task[bool]] = set()
    extras = TaskOwner("serve")
    service = configs.service.service
    async with Daemon(configs, notify=notify, watchdog=watchdog) as daemon:
        server = ControlServer(daemon, path=configs.socket_path(),
                               socket_group=service.socket_group,
                               permitted_uids=service.permitted_uids,
                               permitted_gids=permitted_gids)
        await server.start()        # ControlSocketError: the daemon closes, exit 2
        for i, job in enumerate(beside):
            extras.spawn(job(daemon), f"beside-{i}")

        def on_hup() -> None:
            task = loop.create_task(daemon.reload(), name="daemon:reload")
            reloads.add(task)
            task.add_done_callback(reloads.discard)

        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        loop.add_signal_handler(signal.SIGHUP, on_hup)
        try:
            await stop.wait()
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                loop.remove_signal_handler(sig)
            for task in list(reloads):
                task.cancel()
            if reloads:
                await asyncio.wait(reloads)
            await extras.aclose()
            await server.aclose()
        log.info("daemon.signal", action="shutting down")
    return 0
