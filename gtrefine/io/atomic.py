"""Atomic writes: a file is written under a temporary name in its folder, synced, then renamed,
so a reader (or a resumed run) never sees half a file. The one place both packages write files."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def parquet_bytes(table: pa.Table, row_group_size: int | None = None, metadata: dict[str, str] | None = None) -> bytes:
    if metadata:
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **metadata})
    sink = io.BytesIO()
    pq.write_table(table, sink, row_group_size=row_group_size, compression="zstd")
    return sink.getvalue()


def atomic_write_parquet(path: str | os.PathLike, table: pa.Table, row_group_size: int | None = None) -> None:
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
