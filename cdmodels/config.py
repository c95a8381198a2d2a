"""Typed configs from TOML: each table (``[model]``, ``[data]``, ``[train]``, ...) fills one dataclass.

A run's config is a ``schema`` mapping table names to frozen dataclasses; a table left out of the
file takes the dataclass defaults. Unknown tables or keys are errors naming the file and the key;
values are type-checked (int, float, bool, str and tuples of those from TOML arrays). Files are
parsed with ``tomllib``, never evaluated. ``to_toml`` writes the resolved config back, so every run
saves exactly what it used.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import tomllib
import typing
from pathlib import Path
from typing import Any

from gtrefine.config import ConfigError
from gtrefine.shards import atomic_write_text

__all__ = ["ConfigError", "from_table", "load_tables", "tables_from_dict", "tables_to_dict", "to_toml", "save_toml"]

Schema = dict[str, type]
SCALARS = (bool, int, float, str)
TYPE_NAMES = {bool: "a boolean (true or false)", int: "an integer", float: "a number", str: "a string"}


def _unknown(kind: str, key: str, known: typing.Iterable[str], source: str) -> ConfigError:
    close = difflib.get_close_matches(key, list(known), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(known)})"
    return ConfigError(f"{source}: unknown {kind} {key!r}{hint}")


def _check_scalar(value: Any, expected: type, where: str) -> Any:
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, expected) or (expected is not bool and isinstance(value, bool)):
        raise ConfigError(f"{where} = {value!r} must be {TYPE_NAMES[expected]}")
    return value


def _check(value: Any, annotation: Any, where: str) -> Any:
    if annotation in SCALARS:
        return _check_scalar(value, annotation, where)
    origin = typing.get_origin(annotation)
    if origin is tuple:
        item_type = typing.get_args(annotation)[0]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} = {value!r} must be an array (each item {TYPE_NAMES[item_type]})")
        return tuple(_check_scalar(v, item_type, f"{where}[{i}]") for i, v in enumerate(value))
    raise TypeError(f"{where}: config fields must be bool, int, float, str or tuple[...]; got {annotation}")


def from_table(cls: type, table: dict[str, Any], source: str, name: str) -> Any:
    """One dataclass from one TOML table; ``source`` and ``name`` make the error messages."""
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls)]
    values = {}
    for key, value in table.items():
        if key not in known:
            raise _unknown(f"key in [{name}]", key, known, source)
        values[key] = _check(value, hints[key], f"{source}: {name}.{key}")
    try:
        return cls(**values)
    except ConfigError as error:
        message = str(error)
        where = "" if message.startswith(f"{name}.") else f"[{name}] "  # a dataclass that names its own table
        raise ConfigError(f"{source}: {where}{message}") from None


def tables_from_dict(schema: Schema, values: dict[str, Any], source: str) -> dict[str, Any]:
    for name, table in values.items():
        if name not in schema:
            raise _unknown("table", f"[{name}]", [f"[{n}]" for n in schema], source)
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: {name} must be a table ([{name}]), not a value")
    return {name: from_table(cls, values.get(name, {}), source, name) for name, cls in schema.items()}


def load_tables(schema: Schema, path: str | os.PathLike) -> dict[str, Any]:
    """The dataclasses of ``schema`` filled from the TOML file at ``path``."""
    path = Path(path)
    try:
        values = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from None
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

