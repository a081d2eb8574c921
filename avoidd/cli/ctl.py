"""``avoidctl``: operator and bring-up tools."""

from __future__ import annotations

from collections.abc import Sequence

from avoidd.cli import braketest, calibrate, camera, detect, importer, operator, radar, validate
from avoidd.cli._common import run_program


def main(argv: Sequence[str] | None = None) -> int:
    return run_program("avoidctl", "Operator and bring-up tools for avoidd.",
                       [operator, validate, importer, radar, camera, calibrate, detect,
                        braketest], argv)


if __name__ == "__main__":      # python -m avoidd.cli.ctl, as the tests run it
    import sys

    sys.exit(main())
