"""Reading config files: TOML in, a validated model out, or a :class:`ConfigError` listing every
problem.

Problems are keyed by dotted paths with list indices in brackets (``radar.baud``,
``boundary[2][0]``, ``avoidance.grid_extent_m[0]``); ``""`` means the whole file (unreadable,
TOML syntax). The top-level ``kind`` key (``"vehicle"`` or ``"field"``) says which model a file
is for.
"""

from __future__ import annotations

import difflib
import grp
import json
import os
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, overload

import structlog
from pydantic import BaseModel, ValidationError
from pydantic_core import ErrorDetails

from avoidd.config.models import (
    DEFAULT_RUNTIME_DIR,
    CrossFieldError,
    FieldConfig,
    ServiceConfig,
    VehicleConfig,
)
from avoidd.errors import ConfigDirError, ConfigError, ConfigProblem

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised only on Python 3.10
    import tomli as tomllib  # type: ignore[import-not-found, unused-ignore]

_log = structlog.get_logger()

Model = type[VehicleConfig] | type[FieldConfig] | type[ServiceConfig]
AnyConfig = VehicleConfig | FieldConfig | ServiceConfig

#: What ``load_any`` (``avoidctl validate``) tells apart by ``kind``.
_MODELS: dict[str, type[VehicleConfig] | type[FieldConfig]] = {
    "vehicle": VehicleConfig, "field": FieldConfig,
}
_ALL_MODELS: dict[str, Model] = {**_MODELS, "service": ServiceConfig}
_KIND_CHOICES = " or ".join(f'"{k}"' for k in _MODELS)
_TOML_POSITION = re.compile(r"\s*\(at line (\d+), column (\d+)\)$")
_MAX_SHOWN = 60


def load_vehicle(path: str | os.PathLike[str]) -> VehicleConfig:
    """Load and validate a vehicle file (``kind = "vehicle"``)."""
    return _load_as(Path(path), "vehicle")


def load_field(path: str | os.PathLike[str]) -> FieldConfig:
    """Load and validate a field file (``kind = "field"``)."""
    return _load_as(Path(path), "field")


def load_service(path: str | os.PathLike[str]) -> ServiceConfig:
    """Load and validate a service file (``kind = "service"``, ``avoidd.toml``)."""
    return _load_as(Path(path), "service")


def load_any(path: str | os.PathLike[str]) -> VehicleConfig | FieldConfig:
    """Load a vehicle or field file, choosing the model by its ``kind`` key."""
    path = Path(path)
    data = _read_toml(path)
    kind = data.get("kind")
    if not isinstance(kind, str) or kind not in _MODELS:
        raise ConfigError(path, [_kind_problem(kind, _KIND_CHOICES)])
    config = _validate(path, data, _MODELS[kind], [])
    assert not isinstance(config, ServiceConfig)
    return config


def validate_field(data: dict[str, Any], source: str | os.PathLike[str]) -> FieldConfig:
    """Validate a field that is not a file yet (one imported from a planning tool) exactly as
    :func:`load_field` checks a file; problems are raised as a :class:`ConfigError` keyed as
    in a field file and naming ``source``. Nothing is read or logged."""
    try:
        return FieldConfig.model_validate({**data, "kind": "field"})
    except ValidationError as err:
        raise ConfigError(Path(source), _translate(err, FieldConfig)) from err


@overload
def _load_as(path: Path, expected: Literal["vehicle"]) -> VehicleConfig: ...
@overload
def _load_as(path: Path, expected: Literal["field"]) -> FieldConfig: ...
@overload
def _load_as(path: Path, expected: Literal["service"]) -> ServiceConfig: ...
def _load_as(path: Path, expected: str) -> AnyConfig:
    data = _read_toml(path)
    kind = data.get("kind")
    problems: list[ConfigProblem] = []
    if kind != expected:
        problems.append(_kind_problem(kind, f'"{expected}"'))
        if isinstance(kind, str) and kind in _ALL_MODELS:
            # A file of another kind: its keys would all be "unknown" here, which is noise.
            raise ConfigError(path, problems)
        # Otherwise check the rest against the expected model to report everything at once.
        data = {**data, "kind": expected}
    return _validate(path, data, _ALL_MODELS[expected], problems)


def _validate(path: Path, data: dict[str, Any], model: Model,
              problems: list[ConfigProblem]) -> AnyConfig:
    try:
        config = model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(path, [*problems, *_translate(err, model)]) from err
    if problems:
        raise ConfigError(path, problems)
    fields: dict[str, Any] = {"name": config.name} if isinstance(config, FieldConfig) else {}
    _log.info("config.loaded", path=str(path), kind=config.kind, **fields)
    return config


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        raw = path.read_bytes()
    except OSError as err:
        reason = f"cannot read file: {err.strerror or err}"
        raise ConfigError(path, [ConfigProblem("", reason)]) from err
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        reason = f"not UTF-8 text (bad byte at offset {err.start})"
        raise ConfigError(path, [ConfigProblem("", reason)]) from err
    try:
        data: dict[str, Any] = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(path, [ConfigProblem("", _toml_reason(err))]) from err
    return data


def _toml_reason(err: tomllib.TOMLDecodeError) -> str:
    message = str(err)
    match = _TOML_POSITION.search(message)
    if match is None:
        return f"TOML syntax error: {message}"
    line, column = match.groups()
    return f"TOML syntax error at line {line}, column {column}: {message[:match.start()]}"


def _kind_problem(kind: object, choices: str) -> ConfigProblem:
    if kind is None:
        return ConfigProblem("kind", f"missing required key; must be {choices}")
    return ConfigProblem("kind", f"must be {choices}, got {_shown(kind)}")


def _translate(err: ValidationError, model: type[BaseModel]) -> list[ConfigProblem]:
    problems: list[ConfigProblem] = []
    for detail in err.errors(include_url=False):
        loc = detail["loc"]
        cause = detail.get("ctx", {}).get("error")
        if isinstance(cause, CrossFieldError):
            prefix = key_path(loc)
            problems.extend(ConfigProblem(f"{prefix}.{key}" if prefix else key, reason)
                            for key, reason in cause.problems)
        else:
            problems.append(ConfigProblem(key_path(loc), _reason(detail, model)))
    return problems


def key_path(loc: tuple[int | str, ...]) -> str:
    """``("boundary", 2, 0)`` → ``"boundary[2][0]"``; ``("radar", "baud")`` → ``"radar.baud"``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else part)
    return out


def _reason(detail: ErrorDetails, model: type[BaseModel]) -> str:
    kind, loc = detail["type"], detail["loc"]
    if kind == "missing":
        owner = _model_at(model, loc[:-1])
        info = owner.model_fields.get(str(loc[-1])) if owner else None
        about = f" ({info.description.rstrip('.')})" if info and info.description else ""
        return f"missing required key{about}"
    if kind == "extra_forbidden":
        owner = _model_at(model, loc[:-1])
        known = list(owner.model_fields) if owner else []
        close = difflib.get_close_matches(str(loc[-1]), known, n=1)
        return "unknown key" + (f'; did you mean "{close[0]}"?' if close else "")
    value = detail.get("input")
    if kind in ("model_type", "model_attributes_type", "dict_type"):
        return f"must be a table, got {_shown(value)}"
    ctx = detail.get("ctx", {})
    if kind in ("too_short", "too_long"):
        bound = "at least" if kind == "too_short" else "at most"
        limit = ctx.get("min_length" if kind == "too_short" else "max_length")
        actual = ctx.get("actual_length")
        return f"must have {bound} {limit} items, got {actual}: {_shown(value)}"
    if kind == "literal_error":
        # pydantic quotes the choices 'like this'; TOML strings are "like this".
        choices = str(ctx.get("expected")).replace("'", '"')
        return f"must be {choices}, got {_shown(value)}"
    message = detail["msg"]
    for prefix in ("Value error, ", "Assertion failed, "):
        if message.startswith(prefix):
            return message[len(prefix):]
    if message.startswith("Input should be "):
        message = "must be " + message[len("Input should be "):]
    return f"{message}, got {_shown(value)}"


def _model_at(model: type[BaseModel], loc: tuple[int | str, ...]) -> type[BaseModel] | None:
    """The model class that validates the table at ``loc``, if it is one."""
    current = model
    for part in loc:
        info = current.model_fields.get(part) if isinstance(part, str) else None
        if info is None or not (isinstance(info.annotation, type)
                                and issubclass(info.annotation, BaseModel)):
            return None
        current = info.annotation
    return current


def _shown(value: object) -> str:
    """A value the way it would be written in TOML, shortened if long."""
    text = _toml_value(value)
    return text if len(text) <= _MAX_SHOWN else text[:_MAX_SHOWN - 3] + "..."


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    return repr(value)


# --------------------------------------------------------------------------------------------
# The config directory of avoidd serve
# --------------------------------------------------------------------------------------------

VEHICLE_FILE = "vehicle.toml"
SERVICE_FILE = "avoidd.toml"
FIELDS_DIR = "fields"


@dataclass(frozen=True)
class ConfigDir:
    """``avoidd serve``'s config directory, loaded: ``vehicle.toml``, ``avoidd.toml`` and every
    ``fields/*.toml`` (by file stem, the name the operator and the progress files use)."""

    path: Path
    vehicle: VehicleConfig
    service: ServiceConfig
    fields: dict[str, tuple[Path, FieldConfig]]

    @property
    def state_dir(self) -> Path:
        """``[service] state_dir``; a relative one is relative to the config directory."""
        return self.path / self.service.service.state_dir

    def socket_path(self, environ: Mapping[str, str] | None = None) -> Path:
        """``[service] socket``, else ``$RUNTIME_DIRECTORY/control.sock`` (the first of its
        directories: systemd joins several with ``:``), else ``/run/avoidd/control.sock``."""
        if self.service.service.socket:
            return self.path / self.service.service.socket
        env = os.environ if environ is None else environ
        runtime = env.get("RUNTIME_DIRECTORY", "").split(":")[0] or DEFAULT_RUNTIME_DIR
        return Path(runtime) / "control.sock"

    def permitted_gids(self) -> tuple[int, ...]:
        """``[service] permitted_groups`` as gids; ConfigError naming the group not found."""
        gids: list[int] = []
        problems: list[ConfigProblem] = []
        for i, name in enumerate(self.service.service.permitted_groups):
            try:
                gids.append(grp.getgrnam(name).gr_gid)
            except KeyError:
                problems.append(ConfigProblem(f"service.permitted_groups[{i}]",
                                              f"no such group {name!r} on this machine"))
        if problems:
            raise ConfigError(self.path / SERVICE_FILE, problems)
        return tuple(gids)


def load_fields(folder: str | os.PathLike[str]) -> dict[str, tuple[Path, FieldConfig]]:
    """Every ``*.toml`` of ``folder`` as a field file, by stem; ConfigDirError listing every
    broken one (a missing folder is one problem)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigDirError([ConfigError(folder, [ConfigProblem(
            "", "no such directory (the field files go here, one per field)")])])
    fields: dict[str, tuple[Path, FieldConfig]] = {}
    errors: list[ConfigError] = []
    for path in sorted(folder.glob("*.toml")):
        try:
            fields[path.stem] = (path, load_field(path))
        except ConfigError as err:
            errors.append(err)
    if errors:
        raise ConfigDirError(errors)
    return fields


def load_config_dir(folder: str | os.PathLike[str]) -> ConfigDir:
    """:class:`ConfigDir` of ``folder``; ConfigDirError with every file's problems."""
    folder = Path(folder)
    errors: list[ConfigError] = []
    vehicle: VehicleConfig | None = None
    service: ServiceConfig | None = None
    fields: dict[str, tuple[Path, FieldConfig]] = {}
    try:
        vehicle = load_vehicle(folder / VEHICLE_FILE)
    except ConfigError as err:
        errors.append(err)
    try:
        service = load_service(folder / SERVICE_FILE)
    except ConfigError as err:
        errors.append(err)
    try:
        fields = load_fields(folder / FIELDS_DIR)
    except ConfigDirError as err:
        errors.extend(err.errors)
    if errors:
        raise ConfigDirError(errors)
    assert vehicle is not None
    assert service is not None
    return ConfigDir(folder, vehicle, service, fields)
