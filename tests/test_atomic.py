from __future__ import annotations

import io

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from gtrefine.io import atomic
from gtrefine.io.safe import DiskFullError


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "out" / "file.txt"
    atomic.atomic_write_text(path, "first")
    assert path.read_text() == "first"

    def broken_replace(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", broken_replace)
    with pytest.raises(DiskFullError, match=r"file\.txt: cannot write it: No space left"):
        atomic.atomic_write_text(path, "second")
    assert path.read_text() == "first"
    assert sorted(p.name for p in path.parent.iterdir()) == ["file.txt"]


def test_parquet_and_npz_bytes_read_back_with_the_usual_tools(tmp_path):
    table = pa.table({"frame": pa.array([3, 4], pa.int32())})
    data = atomic.parquet_bytes(table, metadata={"sha": "abc"})
    read = pq.read_table(io.BytesIO(data))
    assert read.column("frame").to_pylist() == [3, 4] and read.schema.metadata[b"sha"] == b"abc"
    points = np.arange(12, dtype=np.float32).reshape(4, 3)
    with np.load(io.BytesIO(atomic.npz_bytes(points=points)), allow_pickle=False) as loaded:
        np.testing.assert_array_equal(loaded["points"], points)
