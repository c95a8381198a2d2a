"""The teacher's per-frame arrays that are the same every epoch, cached on disk and memory-mapped.

A training item spends most of its time on work that does not change between epochs: reading
and decompressing the target from its Parquet shard, voxelizing it at ``[scaffold] voxel_size``,
preparing the partial scan and voxelizing it for the encoder. Only the seeded cut of the target,
the noise and t change. With ``[data] cache_dir`` set, the first epoch writes, per frame,

    CACHE/<settings key>/<seq>/<frame>/{target_voxels,partial_scan,encoder_scan}.npy, stamp.json

(``stamp.json`` last, naming the source files' sizes and modification times), and later epochs
memory-map them. The settings key hashes everything the arrays depend on, so a changed setting
never reads arrays made otherwise; a changed source file is recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from gtrefine.api import atomic_write_bytes, atomic_write_text

CACHE_VERSION = 1
ARRAYS = ("target_voxels", "partial_scan", "encoder_scan")


def settings_key(scan: object, encoder: object, scaffold_voxel: float) -> str:
    """16 hex digits of the settings the cached arrays depend on."""
    encoder_settings = {
        k: v for k, v in asdict(encoder).items() if k in ("voxel_size", "max_points", "seed")
    }
    text = json.dumps(
        {
            "version": CACHE_VERSION,
            "scan": asdict(scan),
            "encoder": encoder_settings,
            "scaffold_voxel": scaffold_voxel,
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def file_stamp(*paths: Path) -> list[list]:
    return [[str(path), os.stat(path).st_size, os.stat(path).st_mtime_ns] for path in paths]


def npy_bytes(array: np.ndarray) -> bytes:
    import io

    sink = io.BytesIO()
    np.save(sink, np.ascontiguousarray(array), allow_pickle=False)
    return sink.getvalue()


class FrameCache:
    """``arrays(sequence, frame, sources, compute)``: a frame's cached arrays, else computed."""

    def __init__(self, folder: str | os.PathLike, key: str):
        self.folder = Path(folder) / key

    def arrays(
        self,
        sequence: str,
        frame: int,
        sources: list[Path],
        compute: Callable[[], dict[str, np.ndarray]],
    ) -> dict[str, np.ndarray]:
        where = self.folder / sequence / f"{frame:06d}"
        stamp = file_stamp(*sources)
        try:
            if json.loads((where / "stamp.json").read_text()) == stamp:
                return {
                    name: np.load(where / f"{name}.npy", mmap_mode="r", allow_pickle=False)
                    for name in ARRAYS
                }
        except (FileNotFoundError, ValueError, OSError):
            pass  # absent, half written or damaged: computed again below
        arrays = compute()
        for name in ARRAYS:
            atomic_write_bytes(where / f"{name}.npy", npy_bytes(arrays[name]))
        atomic_write_text(where / "stamp.json", json.dumps(stamp))
        return arrays
