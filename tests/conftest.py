"""Shared fixtures.

``shared_data`` is the real public test data beside the checkout (``../shared/data``); a user's
clone has none, so tests that need it skip with the reason.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"


def field_toml(field: Any) -> str:
    """A field file's text for ``field`` (a :class:`avoidd.config.FieldConfig`), for tests that
    run ``avoidd run`` as a process."""
    from avoidd.config.writer import to_toml

    return to_toml(field)


def shared_path(*parts: str) -> Path:
    """A path under ../shared/data, or skip the calling test when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real test data not present: {path.relative_to(ROOT.parent)} "
                    "(only the development checkout has ../shared/data)")
    return path


@pytest.fixture
def shared_data() -> Path:
    return shared_path()


@pytest.fixture(autouse=True)
def _reset_structlog() -> Iterator[None]:
    """Each test starts and ends with structlog's defaults, so capture_logs() sees every event."""
    structlog.reset_defaults()
    yield
    structlog.reset_defaults()


def _allow_repeated_hypothesis_runs() -> None:
    """Under ``make mutate`` only: mutmut runs every test several times in one process (its
    stats run, the clean run, then forked per mutant), so a Hypothesis test method meets a new
    ``self`` each time and Hypothesis' ``differing_executors`` check would fail it — a false
    alarm that would "kill" mutants. That one check is switched off there; nothing else is."""
    import hypothesis.core
    from hypothesis import HealthCheck

    check = hypothesis.core.fail_health_check

    def fail_health_check(settings: Any, message: str, label: HealthCheck) -> None:
        if label is not HealthCheck.differing_executors:
            check(settings, message, label)

    hypothesis.core.fail_health_check = fail_health_check  # type: ignore[assignment]


if "mutmut" in sys.modules:
    _allow_repeated_hypothesis_runs()
