"""Finished registrations of the pose refinement, in chunks: what makes ``gtrefine poses``
resumable.

A chunk holds every registration of a run of source scans ``SSSSSS..EEEEEE`` with their next K
scans: ``OUT/poses/<seq>/registrations/chunk_SSSSSS-EEEEEE.parquet``, written atomically by the
worker that made it. Each row keeps what the pose graph and the log need (initial guess, result,
information matrix, gates, the error text of a registration that could not be made) in float64,
so a graph built from chunks read back is the graph of the run that wrote them, bit for bit. The
file's metadata holds the scans that could not be read (``scan_errors``: index -> error) and a
``key`` (the settings and inputs it was made with): a chunk with scan errors or another key is
made again.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gtrefine.io.atomic import atomic_write_parquet
from gtrefine.io.registration_log import Registration

CHUNKS_DIR = "registrations"
CHUNK_NAME = re.compile(r"^chunk_(\d{6})-(\d{6})\.parquet$")
CHUNK_SCHEMA = pa.schema(
    [
        ("source", pa.int32()),
        ("target", pa.int32()),
        ("target_scans", pa.int32()),
        ("source_points", pa.int32()),
        ("target_points", pa.int32()),
        ("initial", pa.list_(pa.float64(), 16)),
        ("transform", pa.list_(pa.float64(), 16)),
        ("fitness", pa.float64()),
        ("inlier_rmse", pa.float64()),
        ("information", pa.list_(pa.float64(), 36)),
        ("translation", pa.float64()),
        ("rotation_deg", pa.float64()),
        ("displacement", pa.float64()),
        ("accepted", pa.bool_()),
        ("reason", pa.string()),
        ("error", pa.string()),
    ]
)


def chunk_name(sources: range | list[int]) -> str:
    return f"chunk_{sources[0]:06d}-{sources[-1]:06d}.parquet"


def _matrices(values: list[np.ndarray], size: int) -> pa.Array:
    flat = (
        np.ascontiguousarray(np.array(values, dtype=np.float64).reshape(-1))
        if values
        else np.zeros(0)
    )
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float64()), size)


def write_chunk(
    path: str | os.PathLike,
    registrations: list[Registration],
    scan_errors: dict[int, str],
    key: str,
) -> None:
    rows = registrations
    columns = {
        "source": pa.array([r.source for r in rows], pa.int32()),
        "target": pa.array([r.target for r in rows], pa.int32()),
        "target_scans": pa.array([r.target_scans for r in rows], pa.int32()),
        "source_points": pa.array([r.source_points for r in rows], pa.int32()),
        "target_points": pa.array([r.target_points for r in rows], pa.int32()),
        "initial": _matrices([r.initial for r in rows], 16),
        "transform": _matrices([r.transform for r in rows], 16),
        "fitness": pa.array([r.fitness for r in rows], pa.float64()),
        "inlier_rmse": pa.array([r.inlier_rmse for r in rows], pa.float64()),
        "information": _matrices([r.information for r in rows], 36),
        "translation": pa.array([r.translation for r in rows], pa.float64()),
        "rotation_deg": pa.array([r.rotation_deg for r in rows], pa.float64()),
        "displacement": pa.array([r.displacement for r in rows], pa.float64()),
        "accepted": pa.array([bool(r.accepted) for r in rows], pa.bool_()),
        "reason": pa.array([r.reason for r in rows], pa.string()),
        "error": pa.array([r.error for r in rows], pa.string()),
    }
    table = pa.Table.from_arrays([columns[f.name] for f in CHUNK_SCHEMA], schema=CHUNK_SCHEMA)
    metadata = {
        b"key": key.encode(),
        b"scan_errors": json.dumps({str(k): v for k, v in sorted(scan_errors.items())}).encode(),
    }
    atomic_write_parquet(path, table.replace_schema_metadata(metadata))


def chunk_metadata(path: str | os.PathLike) -> tuple[str, dict[int, str]] | None:
    """(key, scan errors) of a chunk file, None where it cannot be read (it is then made again)."""
    try:
        metadata = pq.read_schema(path).metadata or {}
        return metadata[b"key"].decode(), {
            int(k): v for k, v in json.loads(metadata[b"scan_errors"]).items()
        }
    except Exception:  # noqa: BLE001 - a damaged chunk is simply redone
        return None


def read_chunk(path: str | os.PathLike) -> list[Registration]:
    data = pq.read_table(path).to_pydict()

    def matrix(values: list[float], side: int) -> np.ndarray:
        return np.array(values, dtype=np.float64).reshape(side, side)

    return [
        Registration(
            data["source"][k],
            data["target"][k],
            data["target_scans"][k],
            data["source_points"][k],
            data["target_points"][k],
            matrix(data["initial"][k], 4),
            matrix(data["transform"][k], 4),
            data["fitness"][k],
            data["inlier_rmse"][k],
            matrix(data["information"][k], 6),
            data["translation"][k],
            data["rotation_deg"][k],
            data["displacement"][k],
            data["accepted"][k],
            data["reason"][k],
            data["error"][k],
        )
        for k in range(len(data["source"]))
    ]


def chunk_files(folder: str | os.PathLike) -> dict[str, Path]:
    folder = Path(folder)
    if not folder.is_dir():
        return {}
    return {p.name: p for p in folder.iterdir() if CHUNK_NAME.match(p.name)}
