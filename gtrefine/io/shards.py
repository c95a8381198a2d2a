"""Ground-truth frame files: Parquet shards or NPZ frames, written atomically, and a lazy reader.

A built sequence folder ``OUT/<variant>/<seq>/`` holds either
- Parquet shards ``frames_SSSSSS-EEEEEE.parquet`` (anchor frames SSSSSS..EEEEEE), one row and one
  row group per frame, columns ``frame`` int32, ``num_points`` int32 and ``points``
  list<float32> (x0 y0 z0 x1 ...), in the anchor's LiDAR frame; or
- one ``NNNNNN.npz`` per frame with key ``points``, (N, 3) float32.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gtrefine.io.atomic import atomic_write_bytes, atomic_write_parquet, npz_bytes

FORMATS = ("parquet", "npz")
FRAME_SCHEMA = pa.schema(
    [("frame", pa.int32()), ("num_points", pa.int32()), ("points", pa.list_(pa.float32()))]
)
SHARD_NAME = re.compile(r"^frames_(\d{6})-(\d{6})\.parquet$")
NPZ_NAME = re.compile(r"^(\d{6})\.npz$")


def shard_name(start: int, stop: int) -> str:
    """File name of the shard holding frames start .. stop - 1."""
    return f"frames_{start:06d}-{stop - 1:06d}.parquet"


def frames_table(frames: list[tuple[int, np.ndarray]]) -> pa.Table:
    frame_ids = pa.array([f for f, _ in frames], pa.int32())
    counts = pa.array([len(p) for _, p in frames], pa.int32())
    flat = [np.ascontiguousarray(p, dtype=np.float32).reshape(-1) for _, p in frames]
    offsets = np.zeros(len(flat) + 1, dtype=np.int32)
    offsets[1:] = np.cumsum([len(f) for f in flat])
    values = pa.array(np.concatenate(flat) if flat else np.zeros(0, np.float32), pa.float32())
    points = pa.ListArray.from_arrays(pa.array(offsets, pa.int32()), values)
    return pa.Table.from_arrays([frame_ids, counts, points], schema=FRAME_SCHEMA)


def write_shard(path: str | os.PathLike, frames: list[tuple[int, np.ndarray]]) -> None:
    """Writes (frame, (N, 3) points) pairs, sorted by frame, one row group each, atomically."""
    frames = sorted(frames, key=lambda item: item[0])
    atomic_write_parquet(path, frames_table(frames), row_group_size=1)


def write_npz_frame(folder: str | os.PathLike, frame: int, points: np.ndarray) -> None:
    atomic_write_bytes(Path(folder) / f"{frame:06d}.npz", npz_bytes(points=np.asarray(points, np.float32)))


def _points_of(row: pa.Table) -> np.ndarray:
    values = row.column("points").combine_chunks().flatten().to_numpy()
    return values.astype(np.float32, copy=False).reshape(-1, 3)


class FrameStore:
    """Read access to a built sequence folder, Parquet or NPZ, one frame at a time.

    ``store.frames`` lists the frames present; ``store.read(frame)`` returns (N, 3) float32;
    iterating yields ``(frame, points)`` in frame order, reading a row group at a time.
    """

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"{self.folder}: no such ground-truth folder (expected OUT/<variant>/<seq>)")
        self._where: dict[int, tuple[Path, int | None]] = {}
        for path in sorted(self.folder.iterdir()):
            if SHARD_NAME.match(path.name):
                frames = pq.read_table(path, columns=["frame"]).column("frame").to_pylist()
                for group, frame in enumerate(frames):
                    self._where[int(frame)] = (path, group)
            elif NPZ_NAME.match(path.name):
                self._where[int(path.name[:6])] = (path, None)
        self.frames = sorted(self._where)

    def __len__(self) -> int:
        return len(self.frames)

    def __contains__(self, frame: int) -> bool:
        return frame in self._where

    def read(self, frame: int) -> np.ndarray:
        if frame not in self._where:
            raise KeyError(f"{self.folder}: frame {frame} is not built")
        path, group = self._where[frame]
        if group is None:
            with np.load(path, allow_pickle=False) as data:
                return data["points"].astype(np.float32, copy=False)
        return _points_of(pq.ParquetFile(path).read_row_group(group, columns=["points"]))

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for frame in self.frames:
            yield frame, self.read(frame)
