"""``avoidd serve`` as a process for tests/test_daemon.py, with a run started once it is ready
(there is no control socket on this branch to send ``start`` through).

    python -m tests.daemon_harness CONFIG_DIR FIELD MODE

Runs :func:`avoidd.cli.serve.serve` exactly as ``avoidd serve`` does (signals included) and,
beside it, waits for ``ready`` and calls ``Daemon.start(FIELD, MODE)``; the reply (or the
refusal) is logged as ``harness.started`` / ``harness.refused``. Logs: JSON lines on stderr.
"""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import structlog

from avoidd import log as avoidd_log
from avoidd.cli.serve import serve
from avoidd.config import load_config_dir
from avoidd.control.api import CommandError
from avoidd.daemon import Daemon

log = structlog.get_logger()


def main(argv: list[str]) -> int:
    config_dir, field, mode = argv
    avoidd_log.configure("info", json=True, stream=sys.stderr)
    configs = load_config_dir(Path(config_dir))

    async def start_when_ready(daemon: Daemon) -> None:
        await daemon.wait_up()
        try:
            reply = await daemon.start(field, mode)  # type: ignore[arg-type]
        except CommandError as err:
            log.error("harness.refused", **err.as_dict())
            return
        log.info("harness.started", **reply)

    return asyncio.run(serve(configs, beside=[start_when_ready]))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
