"""A real terminal for ``avoidctl watch``: a detached tmux session on its own server socket,
read back with ``capture-pane``."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path


def pane_env(**extra: str) -> dict[str, str]:
    """This process's environment for the pane, less COLUMNS and LINES: they would override
    the pane's size (``shutil.get_terminal_size`` reads them first; pytest-xdist's workers set
    them to 80x24)."""
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    return {**env, "TERM": "xterm", **extra}


class Pane:
    """``command`` in a ``columns`` × ``rows`` tmux pane, its server on ``folder``/tmux.sock."""

    def __init__(self, folder: Path, command: str, *, columns: int, rows: int,
                 env: dict[str, str]) -> None:
        self.tmux = ["tmux", "-S", str(folder / "tmux.sock")]
        subprocess.run([*self.tmux, "-f", "/dev/null", "new-session", "-d", "-s", "watch",
                        "-x", str(columns), "-y", str(rows), command],
                       check=True, env=env, timeout=10)

    def run(self, *args: str) -> None:
        subprocess.run([*self.tmux, *args], check=True, timeout=10)

    def _lines(self, *flags: str) -> list[str]:
        out = subprocess.run([*self.tmux, "capture-pane", "-p", *flags, "-t", "watch"],
                             check=True, capture_output=True, text=True, timeout=10).stdout
        return [line.rstrip() for line in out.splitlines()]

    def capture(self) -> tuple[list[str], list[str]]:
        """The pane as shown, and with wrapped lines joined (-J): equal when nothing wrapped.
        Taken until two rounds of both agree, so that a redraw under way (the header's clock
        redraws every second, a line at a time) is not a "wrap"."""
        last: tuple[list[str], list[str]] | None = None
        for _ in range(40):
            now = (self._lines(), self._lines("-J"))
            if now == last:
                break
            last = now
        return now

    def close(self) -> None:
        subprocess.run([*self.tmux, "kill-server"], check=False, timeout=10)
