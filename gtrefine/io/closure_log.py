"""The log of the loop closures tried by a pose refinement (``loop_closures.parquet``, beside the
registration log): one row per candidate, accepted or rejected and why, and what inspect shows."""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from gtrefine.io.safe import read_parquet_of

CLOSURE_LOG_NAME = "loop_closures.parquet"
CLOSURE_LOG_SCHEMA = pa.schema(
    [
        ("sequence", pa.string()),
        ("reference_map", pa.int32()),  # local maps, numbered along the drive
        ("query_map", pa.int32()),
        ("source", pa.int32()),  # the reference map's anchor scan (its frame)
        ("target", pa.int32()),  # the query map's anchor scan
        ("reference_first", pa.int32()),  # the scans each map holds
        ("reference_last", pa.int32()),
        ("query_first", pa.int32()),
        ("query_last", pa.int32()),
        ("proposed_by", pa.string()),  # map_closures or proximity
        ("candidate_inliers", pa.int32()),  # MapClosures' RANSAC inliers (0: proximity)
        # share of the reference map's structure (0.5 m above its anchor sensor) matched within
        # [poses] voxel; the RMSE of all its points matched within [poses] max_correspondence
        ("fitness", pa.float64()),
        ("inlier_rmse", pa.float64()),
        ("accepted", pa.bool_()),
        # ok, low_fitness, too_few_points, registration_error, inconsistent (the
        # optimised graph disagreed with it by more than [poses] loop_max_residual)
        ("reason", pa.string()),
        ("error", pa.string()),
        ("residual_translation", pa.float64()),  # against the refined poses (NaN: not in graph)
        ("residual_rotation_deg", pa.float64()),
        ("transform", pa.list_(pa.float64(), 16)),  # row-major: source frame -> target frame
        ("candidate", pa.list_(pa.float64(), 16)),  # the candidate's initial transform
    ]
)
MATRIX_COLUMNS = ("transform", "candidate")


def closure_table(sequence: str, closures: list[Any]) -> pa.Table:
    """The log of ``closures`` (:class:`gtrefine.pipeline.loops.Closure`), in the order tried."""
    columns: dict[str, Any] = {
        "sequence": [sequence] * len(closures),
        "reference_map": [c.reference for c in closures],
        "query_map": [c.query for c in closures],
        "source": [c.source for c in closures],
        "target": [c.target for c in closures],
        "reference_first": [c.scans[0] for c in closures],
        "reference_last": [c.scans[1] for c in closures],
        "query_first": [c.scans[2] for c in closures],
        "query_last": [c.scans[3] for c in closures],
        "proposed_by": [c.proposed_by for c in closures],
        "candidate_inliers": [c.candidate_inliers for c in closures],
        "fitness": [c.fitness for c in closures],
        "inlier_rmse": [c.inlier_rmse for c in closures],
        "accepted": [c.accepted for c in closures],
        "reason": [c.reason for c in closures],
        "error": [c.error for c in closures],
        "residual_translation": [c.residual_translation for c in closures],
        "residual_rotation_deg": [c.residual_rotation_deg for c in closures],
    }
    arrays = [
        pa.array(columns[f.name], f.type)
        for f in CLOSURE_LOG_SCHEMA
        if f.name not in MATRIX_COLUMNS
    ]
    for matrices in ([c.transform for c in closures], [c.initial for c in closures]):
        flat = np.array(matrices, dtype=np.float64).reshape(-1)
        arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float64()), 16))
    return pa.Table.from_arrays(arrays, schema=CLOSURE_LOG_SCHEMA)


def read_closure_log(path: str | Path) -> pa.Table:
    table = read_parquet_of(
        Path(path),
        CLOSURE_LOG_SCHEMA.names,
        "loop closure log",
        "refine the poses again (delete the folder, then gtrefine poses)",
    )
    return table.cast(CLOSURE_LOG_SCHEMA)


def summarize_closures(log: pa.Table) -> dict[str, Any]:
    """Candidates by source and by reason, and the accepted closures' fitness and residuals."""
    data = log.drop_columns(list(MATRIX_COLUMNS)).to_pydict()
    accepted = np.array(data["accepted"], dtype=bool)

    def spread(name: str) -> dict[str, float]:
        values = np.array(data[name], dtype=np.float64)[accepted]
        values = values[np.isfinite(values)]
        if not len(values):
            return {}
        return {"p50": float(np.median(values)), "max": float(values.max())}

    return {
        "candidates": len(accepted),
        "accepted": int(accepted.sum()),
        "by_proposer": dict(Counter(data["proposed_by"])),
        "by_reason": dict(Counter(data["reason"])),
        "fitness": spread("fitness"),
        "residual_translation_m": spread("residual_translation"),
        "rejected": [
            {k: data[k][i] for k in ("query_map", "reference_map", "reason", "fitness")}
            for i in np.flatnonzero(~accepted)
        ][:10],
    }


def format_closure_summary(summary: dict[str, Any]) -> str:
    lines = [
        f"loop closures: {summary['accepted']} accepted of {summary['candidates']} candidates "
        f"(proposed by {', '.join(f'{k} {v}' for k, v in summary['by_proposer'].items()) or '-'})",
        "  by reason: " + (", ".join(f"{k} {v}" for k, v in summary["by_reason"].items()) or "-"),
    ]
    if summary["fitness"]:
        lines.append(
            f"  accepted: fitness median {summary['fitness']['p50']:.3f}, residual against the "
            f"refined poses median {summary['residual_translation_m'].get('p50', float('nan')):.4f}"
            f" m, max {summary['residual_translation_m'].get('max', float('nan')):.4f} m"
        )
    for row in summary["rejected"]:
        lines.append(
            f"  rejected: map {row['query_map']} with map {row['reference_map']}: {row['reason']} "
            f"(fitness {row['fitness']:.3f})"
        )
    return "\n".join(lines)


def closure_rows(log: pa.Table, scan: int) -> list[dict[str, Any]]:
    """The closures whose maps hold ``scan``."""
    rows = log.drop_columns(list(MATRIX_COLUMNS)).to_pylist()
    return [
        row
        for row in rows
        if row["reference_first"] <= scan <= row["reference_last"]
        or row["query_first"] <= scan <= row["query_last"]
    ]
