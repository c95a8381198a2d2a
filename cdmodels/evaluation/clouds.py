"""Cloud files: single files (.npz, .ply, .bin) or folders of frames, matched frame by frame; PLY
out.

A folder is either a gtrefine output folder ``OUT/<variant>/<seq>`` (Parquet shards or NNNNNN.npz,
read through ``gtrefine.io.shards.FrameStore``) or a folder of numbered ``.ply`` or ``.bin`` files
(predictions written as NNNNNN.ply, a SemanticKITTI ``velodyne`` folder).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdmodels.errors import CloudError, MissingCloud
from gtrefine.api import FrameStore, atomic_write_bytes, read_scan

CLOUD_SUFFIXES = (".npz", ".ply", ".bin")
NUMBERED_FILE = re.compile(r"^(\d+)\.(ply|bin)$")


def _checked_points(points: np.ndarray, path: Path) -> np.ndarray:
    if points.ndim != 2 or points.shape[1] != 3:
        raise CloudError(f"{path}: expected (N, 3) points, got shape {points.shape}")
    return points.astype(np.float32, copy=False)


def _read_npz(path: Path) -> np.ndarray:
    try:
        with np.load(path, allow_pickle=False) as data:
            if "points" not in data:
                raise CloudError(
                    f"{path}: no 'points' array (it holds {sorted(data.files)}); save the cloud as "
                    "points=(N, 3)"
                )
            points = data["points"]
    except ValueError as error:
        if "pickle" in str(error).lower():  # numpy's words suggest loading it unsafely: never
            raise CloudError(
                f"{path}: refused: its points are pickled Python objects, which are never loaded; "
                "save the cloud as points=(N, 3) float"
            ) from None
        if str(path) in str(error):
            raise
        raise CloudError(f"{path}: not a readable .npz cloud ({error})") from None
    except Exception as error:  # zipfile.BadZipFile, truncated members
        raise CloudError(
            f"{path}: not a readable .npz cloud ({type(error).__name__}: {error})"
        ) from None
    return _checked_points(points, path)


def _read_ply(path: Path) -> np.ndarray:
    import open3d  # a second of import time, paid only by those who read PLY files

    cloud = open3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points)
    if len(points) == 0:
        raise CloudError(
            f"{path}: open3d read no points; is it a PLY point cloud with x, y, z vertices?"
        )
    return _checked_points(points, path)


def read_cloud(path: str | os.PathLike) -> np.ndarray:
    """(N, 3) float32 points of one .npz (key points), .ply or KITTI .bin file (x, y, z of each scan
    row)."""
    path = Path(path)
    if not path.is_file():
        raise MissingCloud(f"{path}: no such cloud file")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _read_npz(path)
    if suffix == ".ply":
        return _read_ply(path)
    if suffix == ".bin":
        return np.ascontiguousarray(read_scan(path)[:, :3])
    raise CloudError(
        f"{path}: unknown cloud format {suffix!r}; expected one of {', '.join(CLOUD_SUFFIXES)} or "
        "a folder"
    )


def ply_bytes(points: np.ndarray, comments: tuple[str, ...] = ()) -> bytes:
    """A binary little-endian PLY of (N, 3) points (float32 x, y, z vertices), as Open3D and
    CloudCompare read it."""
    points = np.ascontiguousarray(np.asarray(points)[:, :3], dtype="<f4")
    lines = ["ply", "format binary_little_endian 1.0"]
    lines += [f"comment {' '.join(comment.split())}" for comment in comments]  # one line each
    lines += [
        f"element vertex {len(points)}",
        "property float x",
        "property float y",
        "property float z",
        "end_header",
    ]
    return ("\n".join(lines) + "\n").encode("ascii", errors="replace") + points.tobytes()


def write_ply(path: str | os.PathLike, points: np.ndarray, comments: tuple[str, ...] = ()) -> None:
    """Writes the PLY atomically (a temporary file renamed): a reader never sees half a cloud."""
    atomic_write_bytes(path, ply_bytes(points, comments))


@dataclass(frozen=True)
class CloudFile:
    """One cloud file; its frame number is its name's (000123.ply -> 123), None when the name holds
    none."""

    path: Path

    @property
    def frame(self) -> int | None:
        return int(self.path.stem) if self.path.stem.isdigit() else None

    def read(self) -> np.ndarray:
        return read_cloud(self.path)


class CloudFolder:
    """Numbered frames of a folder: ``.frames`` sorted, ``.read(frame)``, ``.describe(frame)`` for
    messages."""

    def __init__(self, folder: str | os.PathLike, allow_partial: bool = False):
        self.path = Path(folder)
        self._store = FrameStore(self.path, allow_partial)
        self._files: dict[int, Path] = {}
        if len(self._store) == 0:
            self._files = _numbered_files(self.path)
        self.frames = sorted(self._files) if self._files else list(self._store.frames)
        if not self.frames:
            raise CloudError(_no_frames_message(self.path))

    def read(self, frame: int) -> np.ndarray:
        if frame in self._files:
            return read_cloud(self._files[frame])
        return self._store.read(frame)

    def describe(self, frame: int) -> str:
        return str(self._files[frame]) if frame in self._files else f"{self.path} frame {frame}"


def _numbered_files(folder: Path) -> dict[int, Path]:
    by_suffix: dict[str, dict[int, Path]] = {}
    for path in folder.iterdir():
        match = NUMBERED_FILE.match(path.name)
        if match and path.is_file():
            frames = by_suffix.setdefault(match.group(2), {})
            frame = int(match.group(1))
            if frame in frames:
                raise CloudError(
                    f"{folder}: frame {frame} appears twice ({frames[frame].name}, {path.name}); "
                    "keep one"
                )
            frames[frame] = path
    if len(by_suffix) > 1:
        raise CloudError(
            f"{folder}: holds both numbered .ply and .bin files; put each kind of cloud in its own "
            "folder"
        )
    return next(iter(by_suffix.values()), {})


def _no_frames_message(folder: Path) -> str:
    message = (
        f"{folder}: no frames found; expected a gtrefine output folder OUT/<variant>/<seq> "
        "(frames_*.parquet or NNNNNN.npz) or numbered NNNNNN.ply / NNNNNN.bin files"
    )
    subfolders = sorted(path.name for path in folder.iterdir() if path.is_dir())
    if subfolders:
        message += f"; it holds the folders {', '.join(subfolders[:8])}: pass one of them"
    return message


CloudSource = CloudFile | CloudFolder


def open_clouds(path: str | os.PathLike, allow_partial: bool = False) -> CloudSource:
    """A cloud file or a folder of frames, checked to exist and to hold something readable."""
    path = Path(path)
    if path.is_dir():
        return CloudFolder(path, allow_partial)
    if path.is_file():
        if path.suffix.lower() not in CLOUD_SUFFIXES:
            raise CloudError(
                f"{path}: unknown cloud format {path.suffix!r}; expected one of "
                f"{', '.join(CLOUD_SUFFIXES)} or a folder"
            )
        return CloudFile(path)
    raise MissingCloud(f"{path}: no such cloud file or folder")


@dataclass(frozen=True)
class FramePair:
    """One frame to score: its number and where its pred and ref clouds come from."""

    frame: int
    pred: CloudSource
    pred_frame: int | None
    ref: CloudSource
    ref_frame: int | None

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        return _read_frame(self.pred, self.pred_frame), _read_frame(self.ref, self.ref_frame)

    def describe(self) -> str:
        return f"pred {_describe(self.pred, self.pred_frame)} vs ref {_describe(self.ref, self.ref_frame)}"


def _read_frame(source: CloudSource, frame: int | None) -> np.ndarray:
    return source.read() if isinstance(source, CloudFile) else source.read(frame)


def _describe(source: CloudSource, frame: int | None) -> str:
    return str(source.path) if isinstance(source, CloudFile) else source.describe(frame)


def _listed(frames: list[int]) -> str:
    shown = ", ".join(str(frame) for frame in frames[:10])
    return shown + (f" and {len(frames) - 10} more" if len(frames) > 10 else "")


def match_frames(pred: CloudSource, ref: CloudSource) -> list[FramePair]:
    """Pairs to score: two files as they are, a numbered file with that frame of a folder, two
    folders frame by frame.

    Two folders must hold the same frames: a frame on one side only is an error, not skipped.
    """
    if isinstance(pred, CloudFile) and isinstance(ref, CloudFile):
        frame = next((f for f in (ref.frame, pred.frame) if f is not None), 0)
        return [FramePair(frame, pred, None, ref, None)]
    if isinstance(pred, CloudFile) or isinstance(ref, CloudFile):
        file, folder = (pred, ref) if isinstance(pred, CloudFile) else (ref, pred)
        if file.frame is None:
            raise CloudError(
                f"{file.path}: cannot match this file to a frame of {folder.path}; "
                f"name it by its frame number (e.g. 000123{file.path.suffix})"
            )
        if file.frame not in folder.frames:
            raise CloudError(f"{folder.path}: holds no frame {file.frame} to match {file.path}")
        pred_frame = None if pred is file else file.frame
        ref_frame = None if ref is file else file.frame
        return [FramePair(file.frame, pred, pred_frame, ref, ref_frame)]
    missing_in_ref = sorted(set(pred.frames) - set(ref.frames))
    missing_in_pred = sorted(set(ref.frames) - set(pred.frames))
    if missing_in_ref or missing_in_pred:
        problems = []
        if missing_in_ref:
            problems.append(f"pred frames {_listed(missing_in_ref)} have no ref in {ref.path}")
        if missing_in_pred:
            problems.append(f"ref frames {_listed(missing_in_pred)} have no pred in {pred.path}")
        raise CloudError(
            "frames do not match: "
            + "; ".join(problems)
            + ". Pass folders that hold the same frames"
        )
    return [FramePair(frame, pred, frame, ref, frame) for frame in pred.frames]
