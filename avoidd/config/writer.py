"""Config files written from models: the vehicle and field files avoidd itself reads.

Used where a program, not a person, makes a config: the simulated world gives avoidd a vehicle
file whose radar port and camera source are its own, and a field imported from a planning tool
becomes a field file. The text is plain TOML (``key = value`` at the top, one ``[table]`` per
section, arrays inline), so it round-trips through :func:`avoidd.config.load_vehicle` /
:func:`avoidd.config.load_field` to an equal model; there is no TOML writer in the standard
library, and these files need nothing more than this.
"""

from __future__ import annotations

import json
import math
from typing import Any

from pydantic import BaseModel


def toml_value(value: object) -> str:
    """One TOML value: booleans, finite numbers, strings (JSON escapes are TOML's), arrays."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            msg = f"TOML config values must be finite, got {value!r}"
            raise ValueError(msg)
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + " }"
    msg = f"no TOML form for {type(value).__name__} {value!r}"
    raise TypeError(msg)


def to_toml(model: BaseModel, *, header: str = "") -> str:
    """``model`` as a config file: scalars and arrays first, then each sub-model as a table.

    ``header`` lines are written first as comments (say who wrote the file and from what).
    """
    data: dict[str, Any] = model.model_dump(mode="json")
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    lines += [f"{k} = {toml_value(v)}" for k, v in data.items()
              if k not in tables and v is not None]
    for name, table in tables.items():
        lines += ["", f"[{name}]"]
        lines += [f"{k} = {toml_value(v)}" for k, v in table.items() if v is not None]
    return "\n".join(lines) + "\n"


__all__ = ["to_toml", "toml_value"]
