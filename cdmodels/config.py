"""Typed configs from TOML: each table (``[model]``, ``[data]``, ``[train]``, ...) fills one
dataclass.

A run's config is a ``schema`` mapping table names to frozen dataclasses; a table left out of the
file takes the dataclass defaults. Unknown tables or keys are errors naming the file and the key;
values are type-checked (int, float, bool, str and tuples of those from TOML arrays). Files are
parsed with ``tomllib``, never evaluated, by the loader both packages share (``gtrefine.api``).
``save_toml`` writes the resolved config back, so every run saves exactly what it used.
"""

from __future__ import annotations

import os
from typing import Any

from gtrefine.api import (
    atomic_write_text,
    config_from_dict,
    read_toml,
    tables_from_dict,
    tables_to_dict,
)
from gtrefine.api import to_toml as _values_to_toml

__all__ = [
    "from_table",
    "load_tables",
    "tables_from_dict",
    "tables_to_dict",
    "to_toml",
    "save_toml",
]

Schema = dict[str, type]


def from_table(cls: type, table: dict[str, Any], source: str, name: str) -> Any:
    """One dataclass from one TOML table; ``source`` and ``name`` make the error messages."""
    return config_from_dict(cls, table, source, name)


def load_tables(schema: Schema, path: str | os.PathLike) -> dict[str, Any]:
    """The dataclasses of ``schema`` filled from the TOML file at ``path``."""
    return tables_from_dict(schema, read_toml(path), str(path))


def to_toml(tables: dict[str, Any], header: str = "") -> str:
    return _values_to_toml(tables_to_dict(tables), header)


def save_toml(path: str | os.PathLike, tables: dict[str, Any], header: str = "") -> None:
    atomic_write_text(path, to_toml(tables, header))
