"""Scores predicted clouds against reference clouds frame by frame: a per-frame table and mean +-
std."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from cdmodels import __version__
from cdmodels.errors import CloudError
from cdmodels.evaluation.clouds import FramePair, match_frames, open_clouds
from cdmodels.evaluation.metrics import (
    HISTOGRAM_BIN,
    HISTOGRAM_BOX,
    IOU_BOX,
    IOU_VOXEL_SIZES,
    LIDIFF_THRESHOLDS,
    METRIC_KEYS,
    frame_metrics,
    iou_key,
)
from gtrefine.api import atomic_write_parquet, json_text

UNITS = {
    "squared_cd": "m²",
    "squared_cd_ref_to_pred": "m²",
    "squared_cd_pred_to_ref": "m²",
    "linear_cd": "m",
    "linear_cd_ref_to_pred": "m",
    "linear_cd_pred_to_ref": "m",
}
IOU_KEYS = tuple(iou_key(size) for size in IOU_VOXEL_SIZES)


def protocol() -> dict[str, object]:
    """The fixed evaluation settings, written into every per-frame table."""
    return {
        "fscore_thresholds_m": [
            float(LIDIFF_THRESHOLDS[0]),
            float(LIDIFF_THRESHOLDS[-1]),
            len(LIDIFF_THRESHOLDS),
        ],
        "histogram_bin_m": HISTOGRAM_BIN,
        "histogram_box_m": HISTOGRAM_BOX,
        "iou_voxel_sizes_m": IOU_VOXEL_SIZES,
        "iou_box_m": IOU_BOX,
    }


def evaluate_frames(pairs: list[FramePair], progress: bool = True) -> pa.Table:
    """One row per pair: frame, pred_points, ref_points and every metric of METRIC_KEYS."""
    columns: dict[str, list] = {"frame": [], "pred_points": [], "ref_points": []}
    columns.update({key: [] for key in METRIC_KEYS})
    for pair in tqdm(pairs, desc="evaluate", unit="frame", disable=not progress):
        pred, ref = pair.read()
        try:
            metrics = frame_metrics(pred, ref)
        except ValueError as error:
            raise CloudError(f"{pair.describe()}: {error}") from None
        columns["frame"].append(pair.frame)
        columns["pred_points"].append(len(pred))
        columns["ref_points"].append(len(ref))
        for key in METRIC_KEYS:
            columns[key].append(metrics[key])
    types = {"frame": pa.int32(), "pred_points": pa.int32(), "ref_points": pa.int32()}
    return pa.table(
        {key: pa.array(values, types.get(key, pa.float64())) for key, values in columns.items()}
    )


def evaluate(
    pred: str | os.PathLike,
    ref: str | os.PathLike,
    progress: bool = True,
    allow_partial: bool = False,
) -> pa.Table:
    """Per-frame metrics of pred against ref (files or folders), with how they were made in the
    metadata."""
    pairs = match_frames(open_clouds(pred, allow_partial), open_clouds(ref, allow_partial))
    table = evaluate_frames(pairs, progress)
    provenance = {
        "pred": str(Path(pred).resolve()),
        "ref": str(Path(ref).resolve()),
        "cdmodels_version": __version__,
        "protocol": protocol(),
    }
    return table.replace_schema_metadata(
        {"cdmodels.evaluation.evaluate": json_text(provenance, None)}
    )


def _mean_std(values: np.ndarray) -> dict[str, float]:
    # Population std (ddof 0), as LiDiff's np.std over frames.
    return {"mean": float(np.mean(values)), "std": float(np.std(values))}


def summarize(table: pa.Table) -> dict[str, object]:
    """Mean and std over frames of every metric; the IoUs grouped as iou: {mean: {"0.5": ...}, std:
    {...}}."""
    if table.num_rows == 0:
        raise CloudError("no frames were evaluated")
    summary: dict[str, object] = {}
    for key in METRIC_KEYS:
        if key not in IOU_KEYS:
            summary[key] = _mean_std(table.column(key).to_numpy())
    ious = {
        f"{size:g}": _mean_std(table.column(iou_key(size)).to_numpy()) for size in IOU_VOXEL_SIZES
    }
    summary["iou"] = {
        stat: {size: values[stat] for size, values in ious.items()} for stat in ("mean", "std")
    }
    summary["frames"] = table.num_rows
    return summary


def format_summary(summary: dict[str, object]) -> str:
    """The closing table: one metric a line, mean +- std and unit."""
    lines = [f"{'metric':<24} {'mean':>12}   {'std':<12} unit"]
    for key in METRIC_KEYS:
        if key in IOU_KEYS:
            size = key.removeprefix("iou_")
            mean, std = summary["iou"]["mean"][size], summary["iou"]["std"][size]
        else:
            mean, std = summary[key]["mean"], summary[key]["std"]
        lines.append(f"{key:<24} {mean:>12.6g} ± {std:<12.6g} {UNITS.get(key, '')}".rstrip())
    lines.append(f"frames: {summary['frames']}")
    return "\n".join(lines)


def write_frames(table: pa.Table, path: str | os.PathLike) -> None:
    atomic_write_parquet(path, table)
