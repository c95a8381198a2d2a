"""Atomic writes: a file is written under a temporary name in its folder, synced, then renamed,
so a reader (or a resumed run) never sees half a file. The one place both packages write files."""

from __future__ import annotations

import io
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gtrefine.io.safe import open_no_follow, refuse_link, write_error


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Writes ``data`` to ``path`` atomically. Never through a link: a link (or a folder) at
    ``path``
    is refused, and the temporary file is created without following one. A full disk is a
    ``DiskFullError`` naming ``path``; the temporary file is removed whatever happens."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    refuse_link(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        os.unlink(tmp)  # left by a killed process of the same pid; unlink never follows a link
    except FileNotFoundError:
        pass
    try:
        fd = open_no_follow(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except OSError as err:
        user_error = write_error(path, err)
        if user_error is None:
            raise
        raise user_error from None
    finally:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass


def write_new_file(path: str | os.PathLike, data: bytes) -> None:
    """Writes a new file inside a staging folder that is renamed into place whole (no rename or sync
    a
    file): created exclusively without following a link; a full disk is a ``DiskFullError`` naming
    it."""
    try:
        with os.fdopen(open_no_follow(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL), "wb") as handle:
            handle.write(data)
    except OSError as err:
        user_error = write_error(path, err)
        if user_error is None:
            raise
        raise user_error from None


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def parquet_bytes(
    table: pa.Table, row_group_size: int | None = None, metadata: dict[str, str] | None = None
) -> bytes:
    if metadata:
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **metadata})
    sink = io.BytesIO()
    pq.write_table(table, sink, row_group_size=row_group_size, compression="zstd")
    return sink.getvalue()


def atomic_write_parquet(
    path: str | os.PathLike, table: pa.Table, row_group_size: int | None = None
) -> None:
    atomic_write_bytes(path, parquet_bytes(table, row_group_size))


def npz_bytes(**arrays: np.ndarray) -> bytes:
    sink = io.BytesIO()
    np.savez(sink, **arrays)
    return sink.getvalue()


def atomic_save_figure(figure: Any, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Saves a matplotlib figure as PNG atomically, closes it, and returns the path."""
    import matplotlib.pyplot as plt

    sink = io.BytesIO()
    figure.savefig(sink, format="png", dpi=dpi)
    plt.close(figure)
    atomic_write_bytes(path, sink.getvalue())
    return Path(path)


NULL_REASONS = "null_reasons"


def _finite(value: Any, where: str, nulls: dict[str, str]) -> Any:
    if isinstance(value, dict):
        return {
            key: _finite(item, f"{where}.{key}" if where else str(key), nulls)
            for key, item in value.items()
        }
    if isinstance(value, (list, tuple)):
        return [_finite(item, f"{where}[{index}]", nulls) for index, item in enumerate(value)]
    if isinstance(value, (float, np.floating)) and not math.isfinite(float(value)):
        nulls[where or "value"] = (
            f"not a finite number ({float(value)}): nothing was measured there"
        )
        return None
    if isinstance(value, np.generic):
        return value.item()
    return value


def json_text(value: Any, indent: int | None = 2) -> str:
    """Strict JSON (no ``NaN`` or ``Infinity`` tokens, which strict parsers refuse): a non-finite
    number becomes ``null``, and an object at the top gains ``null_reasons`` saying why, by key."""
    nulls: dict[str, str] = {}
    clean = _finite(value, "", nulls)
    if nulls and isinstance(clean, dict):
        clean = {**clean, NULL_REASONS: {**clean.get(NULL_REASONS, {}), **nulls}}
    return json.dumps(clean, indent=indent, allow_nan=False)


def atomic_write_json(path: str | os.PathLike, value: Any) -> None:
    atomic_write_text(path, json_text(value) + "\n")
