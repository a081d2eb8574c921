"""The error tree of avoidd.

::

    AvoiddError                 every error avoidd raises on purpose
    ├── ConfigError             a config file is unreadable or invalid (file + every problem)
    ├── ConfigDirError          the files of a config directory (every ConfigError in it)
    ├── FieldImportError        a GCS file (.plan, KML, KMZ) cannot become a field (file + where)
    ├── MapFormatError          a grid-map file (MovingAI .map/.scen) is malformed (file + line)
    ├── NoPathError             no safe path: goal unreachable (start, goal, expanded, reason)
    ├── CoverageError           a field cannot be covered by spray rows (reason)
    ├── SensorError             a sensor port could not be used (port + protocol + reason)
    ├── CameraError             a camera source could not be opened or read (source + reason)
    ├── FlightError             a MAVSDK call to the vehicle failed (operation + MAVSDK result)
    └── CalibrationError        camera calibration refused its images (reason)
        └── PatternSizeError    the chessboard size given is not the board's (+ suggestion)

Argument mistakes by the caller (a start cell outside the grid, say) are ``ValueError``s, as
in the standard library; ``AvoiddError`` is for conditions of the world and its inputs.
Low-level errors are translated at the boundary with ``raise ... from err``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any


class AvoiddError(Exception):
    """Root of every error avoidd raises on purpose."""


@dataclass(frozen=True, slots=True)
class ConfigProblem:
    """One problem in a config file: the dotted key path (``""`` for the whole file) and why."""

    key: str
    reason: str

    def __str__(self) -> str:
        return f"{self.key or '<file>'}: {self.reason}"


class ConfigError(AvoiddError):
    """A config file could not be used; carries the file and every problem found in it."""

    def __init__(self, path: Path | str, problems: list[ConfigProblem]) -> None:
        self.path = Path(path)
        self.problems = list(problems)
        lines = "\n".join(f"  {self.path}: {p}" for p in self.problems)
        super().__init__(f"{self.path}: {len(self.problems)} problem(s)\n{lines}")


class FieldImportError(AvoiddError):
    """A field drawn in a ground-control station could not be imported.

    Carries the file and every problem found; a problem's ``key`` says where in *that* file
    (a JSON key path such as ``mission.items[2].polygon``, a KML element with its line, or
    the command-line option that gave the value), ``""`` for the file as a whole.
    """

    def __init__(self, path: Path | str, problems: list[ConfigProblem]) -> None:
        self.path = Path(path)
        self.problems = list(problems)
        super().__init__("\n".join(self.lines()))

    def lines(self) -> list[str]:
        """One ``FILE: WHERE: REASON`` line per problem (``FILE: REASON`` for the whole file)."""
        return [f"{self.path}: {p.key}: {p.reason}" if p.key else f"{self.path}: {p.reason}"
                for p in self.problems]


class ConfigDirError(AvoiddError):
    """A config directory (``avoidd serve --config-dir``) could not be used: every file's
    :class:`ConfigError`, in the order the files were read."""

    def __init__(self, errors: list[ConfigError]) -> None:
        self.errors = list(errors)
        super().__init__("\n".join(str(e) for e in self.errors))


class MapFormatError(AvoiddError):
    """A grid-map or scenario file is malformed."""

    def __init__(self, path: Path | str, line: int, reason: str) -> None:
        self.path = Path(path)
        self.line = line
        self.reason = reason
        super().__init__(f"{self.path}:{line}: {reason}")


class NoPathError(AvoiddError):
    """The search exhausted every reachable cell without reaching the goal."""

    def __init__(
        self, start: tuple[int, int], goal: tuple[int, int], *, method: str, expanded: int,
        reason: str = "",
    ) -> None:
        self.start = start
        self.goal = goal
        self.method = method
        self.expanded = expanded
        self.reason = reason
        detail = f": {reason}" if reason else ""
        super().__init__(
            f"no path from {start} to {goal} ({method}: {expanded} cells expanded){detail}"
        )

    def __reduce__(self) -> tuple[Any, ...]:
        # Pickled by its fields (keyword-only ones included): it crosses from the planning
        # worker's process (avoidd.flight.planning_worker).
        return (_no_path_error, (self.start, self.goal, self.method, self.expanded, self.reason))


def _no_path_error(start: tuple[int, int], goal: tuple[int, int], method: str, expanded: int,
                   reason: str) -> NoPathError:
    return NoPathError(start, goal, method=method, expanded=expanded, reason=reason)


class CoverageError(AvoiddError):
    """A field cannot be covered: nothing inside the margin, swath too wide, take-off too far."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class SensorError(AvoiddError):
    """A sensor's port could not be opened or read; carries the port, the protocol and why."""

    def __init__(self, port: str, protocol: str, reason: str) -> None:
        self.port = port
        self.protocol = protocol
        self.reason = reason
        super().__init__(f"{port} ({protocol}): {reason}")


class CameraError(AvoiddError):
    """A camera source could not be opened or read; carries the source and why."""

    def __init__(self, source: str, reason: str) -> None:
        self.source = source
        self.reason = reason
        super().__init__(f"camera {source!r}: {reason}")


class CalibrationError(AvoiddError):
    """Camera calibration refused its images (none, unreadable, mixed sizes, too few views)."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class PatternSizeError(CalibrationError):
    """The chessboard size given does not match the board in the images.

    ``pattern`` is the (columns, rows) of inner corners asked for; ``suggestion`` the size that
    the images do show, when one was found.
    """

    def __init__(
        self, pattern: tuple[int, int], reason: str, suggestion: tuple[int, int] | None = None
    ) -> None:
        self.pattern = pattern
        self.suggestion = suggestion
        super().__init__(reason)


class FlightError(AvoiddError):
    """A MAVSDK call to the vehicle failed; carries the operation and MAVSDK's result.

    ``result`` is MAVSDK's result enum member (``ActionResult.COMMAND_DENIED``,
    ``OffboardResult.NO_SETPOINT_SET``, ...) or, where avoidd itself gave up, a string such as
    ``"TIMEOUT"``; ``result_name`` is its name either way.
    """

    def __init__(self, operation: str, result: object, reason: str = "") -> None:
        self.operation = operation
        self.result = result
        self.reason = reason
        detail = f" ({reason})" if reason else ""
        super().__init__(f"{operation}: {self.result_name}{detail}")

    @property
    def result_name(self) -> str:
        name = getattr(self.result, "name", None)
        return name if isinstance(name, str) else str(self.result)
