"""``avoidd serve --config-dir DIR``: the long-running daemon (:mod:`avoidd.daemon`).

The config directory (default ``$CONFIGURATION_DIRECTORY``, else ``/etc/avoidd``) holds
``vehicle.toml``, ``avoidd.toml`` (``kind = "service"``) and ``fields/*.toml``. Every file is
checked first: any problem is printed as ``FILE: key: reason`` and the exit status is 2. After
that the daemon does not exit because a device is missing or goes away (it waits, and says
why in its status); it exits 0 on SIGTERM or SIGINT, having put an airborne vehicle in Hold.
SIGHUP re-reads the field files (refused while a run is in progress; the log says so).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
from collections.abc import Callable, Coroutine, Sequence
from pathlib import Path
from typing import Any

import structlog

from avoidd._aio import TaskOwner
from avoidd.config import ConfigDir, load_config_dir
from avoidd.daemon import Daemon, Notify
from avoidd.errors import AvoiddError, ConfigDirError, ConfigError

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
    try:
        return asyncio.run(serve(configs, permitted_gids=permitted_gids))
    except AvoiddError as err:
        print(f"avoidd serve: {err}", file=sys.stderr)
        return 2


async def serve(configs: ConfigDir, *, permitted_gids: tuple[int, ...] = (),
                notify: Notify | None = None, heartbeat: Callable[[], None] | None = None,
                beside: Sequence[Callable[[Daemon], Coroutine[Any, Any, None]]] = ()) -> int:
    """Run the daemon until SIGTERM/SIGINT; SIGHUP reloads the fields. Returns the exit status.

    ``notify`` and ``heartbeat``: see :class:`~avoidd.daemon.Daemon` (systemd's notify socket
    and the watchdog pinger plug in here). ``beside``: coroutines run with the daemon,
    cancelled and awaited before it closes (a test harness that starts a run)."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    reloads: set[asyncio.Task[bool]] = set()
    extras = TaskOwner("serve")

    async with Daemon(configs, notify=notify, heartbeat=heartbeat) as daemon:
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
            # ---- PLUG-IN POINT (lead): the control socket, started here so that `avoidctl
            # status` answers while the daemon is still starting; e.g.
            #     server = ControlServer(daemon, path=configs.socket_path(),
            #                            socket_group=configs.service.service.socket_group,
            #                            permitted_uids=configs.service.service.permitted_uids,
            #                            permitted_gids=permitted_gids)
            #     await server.start()
            #     try: await stop.wait()
            #     finally: await server.aclose()
            await stop.wait()
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
                loop.remove_signal_handler(sig)
            for task in list(reloads):
                task.cancel()
            if reloads:
                await asyncio.wait(reloads)
            await extras.aclose()
        log.info("daemon.signal", action="shutting down")
    return 0
