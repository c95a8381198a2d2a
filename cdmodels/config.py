"""Typed configs from TOML: each table (``[model]``, ``[data]``, ``[train]``, ...) fills one dataclass.

A run's config is a ``schema`` mapping table names to frozen dataclasses; a table left out of the
file takes the dataclass defaults. Unknown tables or keys are errors naming the file and the key;
values are type-checked (int, float, bool, str and tuples of those from TOML arrays). Files are
parsed with ``tomllib``, never evaluated. ``to_toml`` writes the resolved config back, so every run
saves exactly what it used.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from gtrefine.config import ConfigError, config_from_dict, read_toml, unknown_key
from gtrefine.io.shards import atomic_write_text

__all__ = ["ConfigError", "from_table", "load_tables", "tables_from_dict", "tables_to_dict", "to_toml", "save_toml"]

Schema = dict[str, type]


def from_table(cls: type, table: dict[str, Any], source: str, name: str) -> Any:
    """One dataclass from one TOML table; ``source`` and ``name`` make the error messages."""
    return config_from_dict(cls, table, source, name)


def tables_from_dict(schema: Schema, values: dict[str, Any], source: str) -> dict[str, Any]:
    for name, table in values.items():
        if name not in schema:
            raise unknown_key("table", f"[{name}]", [f"[{n}]" for n in schema], source)
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: {name} must be a table ([{name}]), not a value")
    return {name: from_table(cls, values.get(name, {}), source, name) for name, cls in schema.items()}


def load_tables(schema: Schema, path: str | os.PathLike) -> dict[str, Any]:
    """The dataclasses of ``schema`` filled from the TOML file at ``path``."""
    values = read_toml(path)
    return tables_from_dict(schema, values, str(path))


def tables_to_dict(tables: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Plain dicts (lists for tuples): what goes into a checkpoint."""
    return {
        name: {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(obj).items()}
        for name, obj in tables.items()
    }


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)  # always has a '.' or an exponent, so it reads back as a float
    return str(value)


def to_toml(tables: dict[str, Any], header: str = "") -> str:
    lines = [f"# {line}" for line in header.splitlines()]
    for name, table in tables_to_dict(tables).items():
        lines += ["", f"[{name}]"] + [f"{key} = {_toml_value(value)}" for key, value in table.items()]
    return "\n".join(lines).lstrip("\n") + "\n"


def save_toml(path: str | os.PathLike, tables: dict[str, Any], header: str = "") -> None:
    atomic_write_text(path, to_toml(tables, header))

