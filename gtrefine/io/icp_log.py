"""The per-frame log of ICP decisions: its table schema, and the acceptance picture users
inspect."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from gtrefine.core.icp import REASONS, ScanDecision
from gtrefine.errors import MissingOutput, OutputError
from gtrefine.io.safe import read_parquet_of

ICP_LOG_NAME = "icp_log.parquet"
ICP_LOG_SCHEMA = pa.schema(
    [
        ("sequence", pa.string()),
        ("anchor", pa.int32()),
        ("scan", pa.int32()),
        ("offset", pa.int32()),
        ("source_points", pa.int32()),
        ("reference_points", pa.int32()),
        ("fitness", pa.float64()),
        ("inlier_rmse", pa.float64()),
        ("translation", pa.float64()),
        ("rotation_deg", pa.float64()),
        ("displacement", pa.float64()),
        ("accepted", pa.bool_()),
        ("reason", pa.string()),
        # ICP's correction, row-major 4x4, in the frame of the anchor's dataset pose (applied only
        # if accepted)
        ("correction", pa.list_(pa.float64(), 16)),
    ]
)


def decision_columns(
    sequence: str, anchor: int, decisions: list[ScanDecision]
) -> dict[str, np.ndarray]:
    """The log rows of one anchor as numpy columns (what a worker stores beside the frame)."""
    d = [item.decision for item in decisions]
    return {
        "sequence": np.array([sequence] * len(d), dtype=str),
        "anchor": np.full(len(d), anchor, dtype=np.int32),
        "scan": np.array([item.scan for item in decisions], dtype=np.int32),
        "offset": np.array([item.scan - anchor for item in decisions], dtype=np.int32),
        "source_points": np.array([item.source_points for item in decisions], dtype=np.int32),
        "reference_points": np.array([item.reference_points for item in decisions], dtype=np.int32),
        "fitness": np.array([x.fitness for x in d], dtype=np.float64),
        "inlier_rmse": np.array([x.inlier_rmse for x in d], dtype=np.float64),
        "translation": np.array([x.translation for x in d], dtype=np.float64),
        "rotation_deg": np.array([x.rotation_deg for x in d], dtype=np.float64),
        "displacement": np.array([x.displacement for x in d], dtype=np.float64),
        "accepted": np.array([x.accepted for x in d], dtype=bool),
        "reason": np.array([x.reason for x in d], dtype=str),
        "correction": np.array([x.transform.reshape(16) for x in d], dtype=np.float64).reshape(
            -1, 16
        ),
    }


def columns_to_table(columns: dict[str, np.ndarray]) -> pa.Table:
    arrays = []
    for field in ICP_LOG_SCHEMA:
        values = columns[field.name]
        if field.name == "correction":
            flat = pa.array(
                np.ascontiguousarray(values, dtype=np.float64).reshape(-1), pa.float64()
            )
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, 16))
        else:
            arrays.append(
                pa.array(values.tolist() if values.dtype.kind == "U" else values, field.type)
            )
    return pa.Table.from_arrays(arrays, schema=ICP_LOG_SCHEMA)


def read_log(folder: str | Path) -> pa.Table:
    path = Path(folder) / ICP_LOG_NAME
    if not path.is_file():
        raise MissingOutput(f"{path}: no ICP log here; build the sequence first (gtrefine build)")
    table = read_parquet_of(
        path,
        ICP_LOG_SCHEMA.names,
        "ICP log",
        "rerun the same gtrefine build (a resume rebuilds a damaged log's frames)",
    )
    try:
        return table.cast(ICP_LOG_SCHEMA)
    except (pa.ArrowInvalid, pa.ArrowTypeError, ValueError) as error:
        raise OutputError(
            f"{path}: not an ICP log of this version (columns of other types: "
            f"{str(error).splitlines()[0][:120]}); rebuild the sequence"
        ) from None


def summarize(log: pa.Table, top: int = 10) -> dict[str, Any]:
    """The acceptance picture: decisions by reason, the displacement distribution, worst frames."""
    reasons = log.column("reason").to_pylist()
    accepted = np.array(log.column("accepted").to_pylist(), dtype=bool)
    anchors = np.array(log.column("anchor").to_pylist(), dtype=np.int64)
    displacement = np.array(log.column("displacement").to_pylist(), dtype=np.float64)
    registered = np.array(
        [r not in ("no_reference", "too_few_points") for r in reasons], dtype=bool
    )
    counts = Counter(reasons)
    rejected = registered & ~accepted
    per_frame = Counter(anchors[rejected].tolist())
    frames = sorted(set(anchors.tolist()))
    percentiles = (5, 25, 50, 75, 95)
    return {
        "frames": len(frames),
        "decisions": len(reasons),
        "registered": int(registered.sum()),
        "accepted": int(accepted.sum()),
        "rejected": int(rejected.sum()),
        "acceptance_rate": float(accepted.sum() / registered.sum()) if registered.any() else 0.0,
        "by_reason": {reason: int(counts.get(reason, 0)) for reason in REASONS},
        "displacement_m": {
            f"p{p}": float(np.percentile(displacement[registered], p)) if registered.any() else 0.0
            for p in percentiles
        },
        "displacement_accepted_mean_m": float(displacement[accepted].mean())
        if accepted.any()
        else 0.0,
        "most_rejections": [
            {"frame": int(f), "rejected": int(n)} for f, n in per_frame.most_common(top)
        ],
    }


def frame_rows(log: pa.Table, frame: int) -> list[dict[str, Any]]:
    rows = log.filter(pc.equal(log.column("anchor"), frame)).drop_columns(["correction"])
    return rows.to_pylist()
