"""Files of a whole-sequence static map (``gtrefine map``): ``map_clean.npy`` and Parquet tiles.

A finished map folder ``OUT/map/<variant>/sequences/<seq>/`` holds:

- ``map_clean.npy``: (M, 3) float32 x, y, z in metres in the LiDAR frame of scan 0, LiDiff's file;
- ``poses.txt`` and ``calib.txt``: the KITTI camera-frame poses the map was placed with and the
  calibration, byte for byte, so that LiDiff's loader (which reads them beside the map) crops the
  map about the same sensor positions;
- ``tiles/x<ix>_y<iy>.parquet`` (columns x, y, z float32): the same points cut into square tiles
  of ``tile_size`` metres in x and y, and ``tiles/index.parquet`` (ix, iy, bounds, points), so a
  reader loads one region without the whole map (:func:`read_map_region`);
- ``map_manifest.json``, written last: a folder without ``"status": "complete"`` is not a map.

While the map is built, points are appended to raw float32 files in ``.work/`` (the map stream in
order and one file per tile), so memory holds only what the sensor sees.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gtrefine.core.static_map import group_by_tile
from gtrefine.errors import OutputError
from gtrefine.io.atomic import atomic_write_parquet

MAP_NAME = "map_clean.npy"
MANIFEST_NAME = "map_manifest.json"
TILES_DIR = "tiles"
TILE_INDEX = "index.parquet"
WORK_DIR = ".work"
STREAM_NAME = "stream.f32"
COPY_BYTES = 1 << 24


def tile_name(tile: tuple[int, int]) -> str:
    return f"x{tile[0]}_y{tile[1]}"


class MapStream:
    """Append-only raw float32 files of a map being built: the map in order, each tile's points."""

    def __init__(self, folder: Path):
        self.work = folder / WORK_DIR
        if self.work.is_symlink():
            raise OutputError(
                f"{self.work} is a symbolic link; remove it (a map never follows links)"
            )
        if self.work.exists():
            shutil.rmtree(self.work)
        (self.work / TILES_DIR).mkdir(parents=True)
        self.points = 0
        self.tile_counts: dict[tuple[int, int], int] = {}

    def _tile_path(self, tile: tuple[int, int]) -> Path:
        return self.work / TILES_DIR / f"{tile_name(tile)}.f32"

    def append(self, points: np.ndarray, tiles: np.ndarray) -> None:
        """Appends (K, 3) float32 points to the stream and each to the file of its (K, 2) tile."""
        points = np.ascontiguousarray(points, dtype=np.float32)
        with open(self.work / STREAM_NAME, "ab") as handle:
            handle.write(points.tobytes())
        self.points += len(points)
        for tile, rows in group_by_tile(tiles):
            members = points[rows]
            with open(self._tile_path(tile), "ab") as handle:
                handle.write(members.tobytes())
            self.tile_counts[tile] = self.tile_counts.get(tile, 0) + len(members)

    def tile_points(self, tile: tuple[int, int]) -> np.ndarray:
        """(K, 3) float32 points appended to ``tile`` so far (empty for a tile never written)."""
        if tile not in self.tile_counts:
            return np.empty((0, 3), dtype=np.float32)
        return np.fromfile(self._tile_path(tile), dtype=np.float32).reshape(-1, 3)

    def write_npy(self, path: Path) -> None:
        """The stream as an (M, 3) float32 ``.npy`` file, copied in chunks, renamed into place."""
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        header = {
            "descr": np.lib.format.dtype_to_descr(np.dtype(np.float32)),
            "fortran_order": False,
            "shape": (self.points, 3),
        }
        try:
            with open(tmp, "wb") as out, open(self.work / STREAM_NAME, "rb") as stream:
                np.lib.format.write_array_header_1_0(out, header)
                shutil.copyfileobj(stream, out, COPY_BYTES)
                out.flush()
                os.fsync(out.fileno())
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()

    def write_tiles(self, folder: Path, tile_size: float) -> list[dict]:
        """One Parquet file per tile and ``index.parquet``; returns the index rows."""
        rows = []
        for tile in sorted(self.tile_counts):
            points = self.tile_points(tile)
            table = pa.table({axis: points[:, i] for i, axis in enumerate("xyz")})
            atomic_write_parquet(
                folder / f"{tile_name(tile)}.parquet", table, row_group_size=1 << 20
            )
            rows.append(
                {
                    "ix": tile[0],
                    "iy": tile[1],
                    "file": f"{tile_name(tile)}.parquet",
                    "x_min": tile[0] * tile_size,
                    "x_max": (tile[0] + 1) * tile_size,
                    "y_min": tile[1] * tile_size,
                    "y_max": (tile[1] + 1) * tile_size,
                    "points": len(points),
                }
            )
        index = pa.Table.from_pylist(
            rows,
            schema=pa.schema(
                [
                    ("ix", pa.int32()),
                    ("iy", pa.int32()),
                    ("file", pa.string()),
                    ("x_min", pa.float64()),
                    ("x_max", pa.float64()),
                    ("y_min", pa.float64()),
                    ("y_max", pa.float64()),
                    ("points", pa.int64()),
                ]
            ),
        )
        atomic_write_parquet(folder / TILE_INDEX, index)
        return rows

    def remove(self) -> None:
        shutil.rmtree(self.work, ignore_errors=True)


def read_map_manifest(folder: str | os.PathLike) -> dict:
    """The manifest of a finished map, or an ``OutputError`` saying what is missing."""
    path = Path(folder) / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise OutputError(
            f"{path}: not found; {folder} is not a finished map (run gtrefine map)"
        ) from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise OutputError(
            f"{path}: damaged (not JSON); delete {folder} and run gtrefine map again"
        ) from None
    if manifest.get("status") != "complete":
        raise OutputError(f"{path}: the map was not finished; run gtrefine map again")
    return manifest


def read_static_map(folder: str | os.PathLike) -> np.ndarray:
    """(M, 3) float32 points of a finished map (memory-mapped), checked against its manifest."""
    manifest = read_map_manifest(folder)
    path = Path(folder) / MAP_NAME
    points = np.load(path, mmap_mode="r", allow_pickle=False)
    if points.shape != (manifest["outputs"]["points"], 3) or points.dtype != np.float32:
        raise OutputError(
            f"{path}: holds {points.shape} {points.dtype}, its manifest says "
            f"({manifest['outputs']['points']}, 3) float32; the file was changed or truncated"
        )
    return points


def read_map_region(
    folder: str | os.PathLike, x_range: tuple[float, float], y_range: tuple[float, float]
) -> np.ndarray:
    """(K, 3) float32 map points with x0 <= x < x1 and y0 <= y < y1, read from the tiles only."""
    margin = read_map_manifest(folder)["config"]["voxel"]  # float32 rounding at a tile's edge
    tiles = Path(folder) / TILES_DIR
    index = pq.read_table(tiles / TILE_INDEX).to_pylist()
    parts = [np.empty((0, 3), dtype=np.float32)]
    for row in index:
        if row["x_max"] + margin <= x_range[0] or row["x_min"] - margin >= x_range[1]:
            continue
        if row["y_max"] + margin <= y_range[0] or row["y_min"] - margin >= y_range[1]:
            continue
        table = pq.read_table(tiles / row["file"])
        points = np.stack([table.column(axis).to_numpy() for axis in "xyz"], axis=1)
        inside = (
            (points[:, 0] >= x_range[0])
            & (points[:, 0] < x_range[1])
            & (points[:, 1] >= y_range[0])
            & (points[:, 1] < y_range[1])
        )
        parts.append(points[inside])
    return np.concatenate(parts)
