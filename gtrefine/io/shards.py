"""Ground-truth frame files: Parquet shards or NPZ frames, written atomically, and a lazy reader.

A built sequence folder ``OUT/<name>/<seq>/`` holds ``manifest.json``, ``config.toml``, the ICP log
and a folder ``frames/`` holding either
- Parquet shards ``frames_SSSSSS-EEEEEE.parquet`` (anchor frames SSSSSS..EEEEEE), one row and one
  row group per frame, columns ``frame`` int32, ``num_points`` int32 and ``points``
  list<float32> (x0 y0 z0 x1 ...), in the anchor's LiDAR frame, so that ``frames/`` reads as one
  table (``pyarrow.dataset.dataset(folder / "frames")``, duckdb, polars); or
- one ``NNNNNN.npz`` per frame with key ``points``, (N, 3) float32.

The old layout (the same files directly in ``OUT/<name>/<seq>/``) is still read. The manifest
records every file's SHA-256; ``FrameStore`` checks each file against it the first time it reads
from that file, and refuses a build whose manifest is not ``complete`` unless told
``allow_partial``.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from gtrefine.errors import DamagedFile, MissingFrame, MissingOutput, OutputError
from gtrefine.io.atomic import atomic_write_bytes, atomic_write_parquet, npz_bytes
from gtrefine.io.manifest import read_manifest
from gtrefine.io.provenance import file_sha256

FORMATS = ("parquet", "npz")
FRAME_SCHEMA = pa.schema(
    [("frame", pa.int32()), ("num_points", pa.int32()), ("points", pa.list_(pa.float32()))]
)
SHARD_NAME = re.compile(r"^frames_(\d{6,})-(\d{6,})\.parquet$")
NPZ_NAME = re.compile(r"^(\d{6,})\.npz$")
FRAMES_DIR = "frames"
MANIFEST_NAME = "manifest.json"
PARTIAL_HINT = "pass --allow-partial to use the frames it holds"


def frame_of(path: Path) -> int:
    """The first frame of a shard or NPZ frame file from its name."""
    match = SHARD_NAME.match(path.name) or NPZ_NAME.match(path.name)
    if match is None:
        raise ValueError(f"{path}: not a frame file name")
    return int(match.group(1))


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
    atomic_write_bytes(
        Path(folder) / f"{frame:06d}.npz", npz_bytes(points=np.asarray(points, np.float32))
    )


def load_error(error: BaseException) -> str:
    """Why a file did not load, in words that never suggest loading it unsafely."""
    if "pickle" in str(error).lower():
        return "it holds pickled Python objects, which are never loaded"
    return f"{type(error).__name__}: {str(error).strip().splitlines()[0][:200] if str(error).strip() else ''}"


def _damaged(path: Path, why: str) -> DamagedFile:
    return DamagedFile(path, why)


def _points_of(row: pa.Table, path: Path, frame: int | None = None) -> np.ndarray:
    values = row.column("points").combine_chunks().flatten().to_numpy()
    if values.size % 3:
        raise _damaged(path, f"frame {frame}: {values.size} coordinates, not a multiple of 3")
    return values.astype(np.float32, copy=False).reshape(-1, 3)


def read_npz_points(path: Path) -> np.ndarray:
    """(N, 3) float32 of an NPZ frame file; a damaged or foreign file is an ``OutputError`` naming
    it."""
    try:
        with np.load(path, allow_pickle=False) as data:
            points = data["points"]
    except Exception as error:  # zipfile, numpy and pickle refusals all mean: not a frame file
        raise _damaged(path, load_error(error)) from None
    if points.dtype.kind != "f" or points.ndim != 2 or points.shape[1] != 3:
        raise _damaged(
            path, f"points of shape {points.shape} and type {points.dtype}, expected (N, 3) float"
        )
    return points.astype(np.float32, copy=False)


def shard_frames(path: Path) -> list[int]:
    """The frames of a shard, in row-group order (reads the ``frame`` column only)."""
    try:
        file = pq.ParquetFile(path)
        _check_frame_schema(path, file.schema_arrow)
        return [
            int(f)
            for f in file.read(columns=["frame"], use_threads=False).column("frame").to_pylist()
        ]
    except OutputError:
        raise
    except Exception as error:  # pyarrow raises several types for truncated or foreign files
        raise _damaged(path, load_error(error)) from None


def _check_frame_schema(path: Path, schema: pa.Schema) -> None:
    """A shard's columns: ``frame`` an integer and ``points`` a flat list of floats (from its footer
    alone), so that a Parquet file of another shape is named, not read into a traceback."""
    frame = schema.field("frame").type if "frame" in schema.names else None
    points = schema.field("points").type if "points" in schema.names else None
    flat_floats = (
        points is not None
        and (pa.types.is_list(points) or pa.types.is_large_list(points))
        and pa.types.is_floating(points.value_type)
    )
    if frame is None or not pa.types.is_integer(frame) or not flat_floats:
        found = ", ".join(f"{field.name}: {field.type}" for field in schema) or "none"
        raise _damaged(
            path, f"columns {found}; a frame shard holds frame: int32 and points: list<float>"
        )


def check_frame_file(path: Path) -> dict[int, int]:
    """Reads a whole shard or NPZ frame file; ``{frame: number of points}``, or ``OutputError``
    naming it."""
    if NPZ_NAME.match(path.name):
        return {frame_of(path): len(read_npz_points(path))}
    try:
        table = pq.ParquetFile(path).read(use_threads=False)
        if table.schema.names != FRAME_SCHEMA.names:
            raise _damaged(path, f"columns {table.schema.names}, expected {FRAME_SCHEMA.names}")
        frames = table.column("frame").to_pylist()
        counts = table.column("num_points").to_pylist()
        lengths = pc.list_value_length(table.column("points")).to_pylist()
        values = table.column("points").combine_chunks().flatten()
    except OutputError:
        raise
    except Exception as error:
        raise _damaged(path, load_error(error)) from None
    for frame, count, length in zip(frames, counts, lengths):
        if length != 3 * count:
            raise _damaged(path, f"frame {frame}: {length} coordinates for {count} points")
    if len(values) and not np.isfinite(values.to_numpy(zero_copy_only=False)).all():
        raise _damaged(path, "non-finite coordinates")
    return dict(zip((int(f) for f in frames), counts))


def frame_files(folder: Path) -> list[Path]:
    """The shard and NPZ frame files of a built sequence folder, new layout (``frames/``) or old."""
    where = folder / FRAMES_DIR if (folder / FRAMES_DIR).is_dir() else folder
    if not where.is_dir():
        return []
    return sorted(p for p in where.iterdir() if SHARD_NAME.match(p.name) or NPZ_NAME.match(p.name))


def manifest_frames(manifest: dict) -> int:
    return int(manifest.get("frames", {}).get("done_count", 0) or 0)


def _recorded(manifest: dict, key: str) -> dict:
    value = manifest.get(key, {})
    return value if isinstance(value, dict) else {}


def check_recorded_files(folder: Path, manifest: dict) -> None:
    """Each file the manifest records is there, a regular file, with its recorded size (cheap: one
    ``lstat`` a file; the SHA-256 is checked by ``verify``, a resume and before a file's first
    read)."""
    sizes = _recorded(manifest, "sizes")
    for key in _recorded(manifest, "files"):
        path = folder / key
        try:
            info = os.lstat(path)
        except FileNotFoundError:
            raise OutputError(
                f"{path}: recorded in manifest.json but missing: the build is damaged; rerun the "
                "same gtrefine build to rebuild it (gtrefine verify lists every problem)"
            ) from None
        if not stat.S_ISREG(info.st_mode):
            raise OutputError(
                f"{path}: recorded in manifest.json but not a regular file (a link or folder); "
                "remove it and rerun the same gtrefine build"
            )
        if key in sizes and sizes[key] != info.st_size:
            raise _damaged(path, f"{info.st_size} bytes, manifest.json records {sizes[key]}")


def check_recorded_frames(
    folder: Path, manifest: dict, present: list[int], allow_partial: bool
) -> None:
    """The frame files hold what the manifest says: every frame file is recorded, and a complete
    build holds exactly the frames it lists as done, all within its sequence's scans."""
    files = _recorded(manifest, "files")
    for path in frame_files(folder):
        if path.relative_to(folder).as_posix() not in files:
            raise OutputError(
                f"{path}: not recorded in manifest.json (copied in, or left by another run); "
                "remove it, or rerun the same gtrefine build"
            )
    scans = _recorded(manifest, "inputs").get("scans")
    if isinstance(scans, int) and present and not 0 <= present[0] <= present[-1] < scans:
        raise OutputError(
            f"{folder}: holds frames outside its sequence's 0..{scans - 1}; rebuild it"
        )
    if manifest.get("status") != "complete" or allow_partial:
        return
    said = {
        f
        for start, stop in _recorded(manifest, "frames").get("done", [])
        for f in range(int(start), int(stop))
    }
    if said != set(present):
        raise OutputError(
            f"{folder}: manifest.json says 'complete' with {len(said)} frames, but its frame files "
            "hold "
            f"{len(present)} ({len(set(present) - said)} not listed, {len(said - set(present))} "
            "missing); the "
            "manifest was edited or the build is damaged: rerun the same gtrefine build, or "
            f"{PARTIAL_HINT}"
        )


class FrameStore:
    """Read access to a built sequence folder, Parquet or NPZ, one frame at a time.

    ``store.frames`` lists the frames present; ``store.read(frame)`` returns (N, 3) float32;
    iterating yields ``(frame, points)`` in frame order, reading a row group at a time.
    A folder with a gtrefine manifest must be ``complete`` (else ``OutputError`` saying how many
    frames it holds) unless ``allow_partial`` (a command's ``--allow-partial``); each file is
    checked against the SHA-256 the manifest records for it before its first read. A folder
    without a gtrefine manifest (frames written by other tools) is read as it is.
    """

    def __init__(self, folder: str | os.PathLike, allow_partial: bool = False):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise MissingOutput(
                f"{self.folder}: no such ground-truth folder (expected OUT/<variant>/<seq>)"
            )
        manifest = read_manifest(
            self.folder / MANIFEST_NAME, OutputError, "rebuild the folder with gtrefine build"
        )
        self.manifest = manifest
        self._checksums: dict[str, str] = {}
        self._verified: set[Path] = set()
        if manifest is not None and (manifest.get("tool") == "gtrefine" or "status" in manifest):
            status = manifest.get("status")
            if status != "complete" and not allow_partial:
                scans = manifest.get("inputs", {}).get("scans", "?")
                how = {
                    "running": "is still running, or was killed",
                    "interrupted": "was interrupted",
                    "failed": "failed",
                }.get(str(status), f"is {status!r}")
                raise OutputError(
                    f"{self.folder}: not a complete build: its manifest says the build {how} "
                    f"({manifest_frames(manifest)} of {scans} frames built); rerun the same "
                    "gtrefine build "
                    f"to finish it, or {PARTIAL_HINT}"
                )
            self._checksums = dict(manifest.get("files", {}))
            check_recorded_files(self.folder, manifest)
        self._where: dict[int, tuple[Path, int | None]] = {}
        for path in frame_files(self.folder):
            if SHARD_NAME.match(path.name):
                for group, frame in enumerate(shard_frames(path)):
                    self._where[frame] = (path, group)
            else:
                self._where[frame_of(path)] = (path, None)
        self.frames = sorted(self._where)
        if self._checksums:
            check_recorded_frames(self.folder, manifest, self.frames, allow_partial)

    def check_inputs(self, sequence: object, what: str = "--root") -> None:
        """The build was made from ``sequence``: same number of scans, and the same scans' digest
        where
        the manifest records one; else an ``OutputError`` naming both (frames would meet wrong
        scans)."""
        inputs = (self.manifest or {}).get("inputs", {})
        scans, digest = inputs.get("scans"), inputs.get("scans_digest")
        path = getattr(sequence, "path", what)
        if isinstance(scans, int) and scans != len(sequence):
            raise OutputError(
                f"{self.folder}: built from a sequence of {scans} scans, but {path} holds "
                f"{len(sequence)}; pass the {what} the build was made from"
            )
        ours = getattr(sequence, "scans_digest", None)
        if digest and ours and digest != ours:
            raise OutputError(
                f"{self.folder}: built from other scans than those of {path} (the scans' names "
                f"and sizes differ from those manifest.json records); pass the {what} the "
                "build was made from"
            )

    def __len__(self) -> int:
        return len(self.frames)

    def __contains__(self, frame: int) -> bool:
        return frame in self._where

    def _verify(self, path: Path) -> None:
        if path in self._verified:
            return
        key = path.relative_to(self.folder).as_posix()
        expected = self._checksums.get(key)
        if expected is not None and file_sha256(path) != expected:
            raise _damaged(path, "its SHA-256 differs from the one recorded in manifest.json")
        self._verified.add(path)

    def path_of(self, frame: int) -> Path:
        """The file that holds ``frame`` (a shard of several frames, or its own NPZ)."""
        if frame not in self._where:
            raise KeyError(f"{self.folder}: frame {frame} is not built")
        return self._where[frame][0]

    def read(self, frame: int) -> np.ndarray:
        if frame not in self._where:
            raise MissingFrame(f"{self.folder}: frame {frame} is not built")
        path, group = self._where[frame]
        self._verify(path)
        if group is None:
            return read_npz_points(path)
        try:
            row = pq.ParquetFile(path).read_row_group(group, columns=["points"], use_threads=False)
        except Exception as error:
            raise _damaged(path, load_error(error)) from None
        return _points_of(row, path, frame)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for frame in self.frames:
            yield frame, self.read(frame)
