from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from gtrefine.io.shards import FrameStore, shard_name, write_npz_frame, write_shard


def _frames(count=5, seed=0):
    rng = np.random.default_rng(seed)
    return [
        (frame, rng.normal(size=(100 + 10 * frame, 3)).astype(np.float32)) for frame in range(count)
    ]


def test_parquet_shard_layout_and_lazy_reading(tmp_path):
    frames = _frames()
    write_shard(tmp_path / shard_name(0, 64), list(reversed(frames)))
    table = pq.read_table(tmp_path / "frames_000000-000063.parquet")
    assert table.schema.field("frame").type == "int32"
    assert table.schema.field("points").type.value_type == "float"
    assert table.column("frame").to_pylist() == [0, 1, 2, 3, 4]
    assert pq.ParquetFile(tmp_path / "frames_000000-000063.parquet").num_row_groups == 5
    flat = table.column("points")[2].as_py()
    np.testing.assert_array_equal(np.array(flat, np.float32).reshape(-1, 3), frames[2][1])
    store = FrameStore(tmp_path)
    assert store.frames == [0, 1, 2, 3, 4] and 3 in store and 7 not in store
    for (frame, points), (expected_frame, expected) in zip(store, frames):
        assert frame == expected_frame
        np.testing.assert_array_equal(points, expected)


def test_npz_frames_read_the_same(tmp_path):
    for frame, points in _frames(3):
        write_npz_frame(tmp_path, frame, points)
    store = FrameStore(tmp_path)
    assert store.frames == [0, 1, 2]
    np.testing.assert_array_equal(store.read(1), _frames(3)[1][1])
    with pytest.raises(KeyError, match="frame 9 is not built"):
        store.read(9)


def test_same_frames_give_the_same_bytes(tmp_path):
    write_shard(tmp_path / "a.parquet", _frames())
    write_shard(tmp_path / "b.parquet", _frames()[::-1])
    assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()


def test_missing_folder_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such ground-truth folder"):
        FrameStore(tmp_path / "v2" / "08")
