"""The published SemanticKITTI completion protocol (LiDiff's ``lidiff/utils/eval_path.py``).

Per frame j of a sequence with whole-sequence static map M (LiDiff's ``map_clean.npy``, or the one
``gtrefine map`` writes) and LiDAR pose G_j = inv(Tr) @ P_j @ Tr:

- the input scan is scan j's points within ``MAX_RANGE`` (50 m) of the sensor, x, y, z only;
- a prediction read from a file is cropped to 50 m the same way;
- the reference is M's points within 50 m of the sensor position, moved into the scan frame by
  inv(G_j), kept where -4 < z < 4.4, and then only inside the 10 m voxels the input scan occupies:
  open3d's ``VoxelGrid.create_from_point_cloud(scan, 10)`` (origin at the scan's minimum corner
  less half a voxel) and ``check_if_included``, reproduced here in numpy;
- scored by linear Chamfer in m, (mean ref->pred + mean pred->ref) / 2, the F-score area over
  0.05..0.10 m, the JSD of bird's-eye histograms (and 3D), and voxel IoU at 0.5 / 0.2 / 0.1 m with
  the fix of LiDiff #45 (metric coordinates binned over [-50, 50]^3), summed over frames as LiDiff
  sums its confusion counts before dividing.

The metrics themselves are :mod:`cdmodels.evaluation.metrics`'s.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from cdmodels import __version__
from cdmodels.errors import CloudError
from cdmodels.evaluation.clouds import CloudFile, open_clouds
from cdmodels.evaluation.metrics import (
    IOU_VOXEL_SIZES,
    LIDIFF_THRESHOLDS,
    _curve_areas,
    _directions_from,
    iou_key,
    jsd_3d,
    jsd_bev,
    nearest_distances,
    occupancy_counts,
)
from gtrefine.api import (
    DatasetError,
    lidiff_pose,
    read_calib,
    read_camera_poses,
    read_scan,
    read_static_map,
)

PROTOCOL = "lidiff"
MAX_RANGE = 50.0  # m
Z_RANGE = (-4.0, 4.4)  # m, open interval in the scan frame
VIEWPOINT_VOXEL = 10.0  # m
VOLUME = (
    "whole-sequence static map within 50 m of the sensor, -4 < z < 4.4 m in the scan frame, "
    "inside the 10 m voxels the input scan occupies (LiDiff eval_path.py)"
)
FRAME_KEYS = (
    "linear_cd",
    "linear_cd_ref_to_pred",
    "linear_cd_pred_to_ref",
    "precision",
    "recall",
    "fscore",
    "jsd_bev",
    "jsd_3d",
)
COUNT_KEYS = tuple(
    f"{iou_key(size)}_{part}" for size in IOU_VOXEL_SIZES for part in ("tp", "fn", "fp")
)

# Sequence 08, linear CD in m, as the papers report them (quoted, not measured here).
PUBLISHED_SEQ08 = (
    ("LiDiff", "0.434", "0.376 refined"),
    ("LiDPM", "0.446", ""),
    ("ScoreLiDAR", "0.342", "8 steps, refined; 0.548 with 1 step"),
    ("Distillation-DPO", "0.354", "0.645 with 1 step"),
    ("LiNeXt", "0.149", ""),
)


def within_range(points: np.ndarray, max_range: float = MAX_RANGE) -> np.ndarray:
    """The rows whose x, y, z lie strictly closer than max_range to the origin, x, y, z only."""
    distance = np.sqrt(np.sum(points[:, :3] ** 2, axis=-1))
    return points[distance < max_range, :3]


def viewpoint_mask(
    points: np.ndarray, scan: np.ndarray, voxel: float = VIEWPOINT_VOXEL
) -> np.ndarray:
    """True for each point inside a voxel that a scan point occupies, on open3d's grid of the scan
    (``VoxelGrid.create_from_point_cloud``, ``check_if_included``): origin = scan min - voxel / 2.
    """
    scan = np.asarray(scan, dtype=np.float64)
    if len(scan) == 0:
        return np.zeros(len(points), dtype=bool)
    origin = scan.min(axis=0) - 0.5 * voxel
    occupied = np.unique(np.floor((scan - origin) / voxel).astype(np.int64), axis=0)
    query = np.floor((np.asarray(points, dtype=np.float64) - origin) / voxel).astype(np.int64)
    cells = np.concatenate([occupied, query])
    low = cells.min(axis=0)
    span = cells.max(axis=0) - low + 1
    occupied_keys = np.ravel_multi_index((occupied - low).T, span)
    query_keys = np.ravel_multi_index((query - low).T, span)
    return np.isin(query_keys, occupied_keys)


def reference_cloud(
    static_map: np.ndarray, pose: np.ndarray, scan_points: np.ndarray
) -> np.ndarray:
    """(R, 3) float64 reference of a frame: the map cut about pose (4, 4) and by the scan voxels."""
    distance = np.sum((static_map - pose[:-1, -1]) ** 2, axis=-1) ** 0.5
    nearby = static_map[distance < MAX_RANGE]
    homogeneous = np.concatenate((nearby, np.ones((len(nearby), 1))), axis=-1)
    local = (homogeneous @ np.linalg.inv(pose).T)[:, :3]
    local = local[(local[:, 2] > Z_RANGE[0]) & (local[:, 2] < Z_RANGE[1])]
    return local[viewpoint_mask(local, scan_points)]


@dataclass
class SequenceMap:
    """A whole-sequence static map with the poses and scans of its sequence."""

    folder: Path
    points: np.ndarray  # (M, 3) float32, LiDAR frame of scan 0
    poses: np.ndarray  # (N, 4, 4) LiDAR poses as LiDiff computes them
    scans: Path

    @classmethod
    def open(
        cls, folder: str | os.PathLike, scans: str | os.PathLike | None = None
    ) -> "SequenceMap":
        """``folder`` holds map_clean.npy, poses.txt, calib.txt: gtrefine map's output or LiDiff's
        own sequence folder (whose velodyne/ is then the default ``scans``)."""
        folder = Path(folder)
        if (folder / "map_manifest.json").is_file():
            points = read_static_map(folder)
        elif (folder / "map_clean.npy").is_file():
            points = np.load(folder / "map_clean.npy", mmap_mode="r", allow_pickle=False)
        else:
            raise DatasetError(
                f"{folder}: no map_clean.npy; pass the folder gtrefine map wrote "
                "(OUT/map/<variant>/sequences/<seq>) or LiDiff's sequence folder"
            )
        tr = read_calib(folder / "calib.txt").Tr
        poses = np.stack([lidiff_pose(p, tr) for p in read_camera_poses(folder / "poses.txt")])
        scans = Path(scans) if scans is not None else folder / "velodyne"
        if not scans.is_dir():
            raise DatasetError(
                f"{scans}: no scan folder; pass --scans ROOT/sequences/<seq>/velodyne"
            )
        return cls(folder, np.asarray(points, dtype=np.float32), poses, scans)

    def frame(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(input scan within 50 m, reference) of frame ``index``, both in its scan frame."""
        if not 0 <= index < len(self.poses):
            raise DatasetError(
                f"{self.folder}/poses.txt: no pose for frame {index} ({len(self.poses)} poses)"
            )
        scan_points = within_range(read_scan(self.scans / f"{index:06d}.bin"))
        return scan_points, reference_cloud(self.points, self.poses[index], scan_points)


def frame_scores(pred: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """The per-frame numbers of the protocol: FRAME_KEYS and the voxel counts COUNT_KEYS."""
    ref_to_pred, pred_to_ref = nearest_distances(pred, ref)
    linear = _directions_from(ref_to_pred, pred_to_ref, squared=False)
    precision, recall, fscore = _curve_areas(ref_to_pred, pred_to_ref, LIDIFF_THRESHOLDS)
    scores = {
        "linear_cd": 0.5 * sum(linear),
        "linear_cd_ref_to_pred": linear[0],
        "linear_cd_pred_to_ref": linear[1],
        "precision": precision,
        "recall": recall,
        "fscore": fscore,
        "jsd_bev": jsd_bev(pred, ref),
        "jsd_3d": jsd_3d(pred, ref),
    }
    for size in IOU_VOXEL_SIZES:
        counts = occupancy_counts(pred, ref, size)
        for part, count in zip(("tp", "fn", "fp"), counts):
            scores[f"{iou_key(size)}_{part}"] = count
    return scores


def evaluate_lidiff(
    pred: str | os.PathLike,
    sequence_map: SequenceMap,
    progress: bool = True,
    allow_partial: bool = False,
) -> pa.Table:
    """One row per predicted frame (a folder of NNNNNN.ply/.bin/.npz or gtrefine frames, a file)."""
    source = open_clouds(pred, allow_partial)
    frames = [source.frame] if isinstance(source, CloudFile) else source.frames
    if frames == [None]:
        raise CloudError(f"{pred}: name the prediction by its frame number (e.g. 000123.ply)")
    rows: dict[str, list] = {
        key: [] for key in ("frame", "pred_points", "ref_points", *FRAME_KEYS, *COUNT_KEYS)
    }
    for frame in tqdm(frames, desc="evaluate (lidiff)", unit="frame", disable=not progress):
        cloud = source.read() if isinstance(source, CloudFile) else source.read(frame)
        prediction = within_range(cloud)
        _, ref = sequence_map.frame(frame)
        if len(ref) == 0 or len(prediction) == 0:
            side = "reference (map near the sensor)" if len(ref) == 0 else "prediction within 50 m"
            raise CloudError(
                f"frame {frame}: the {side} is empty; do the map and poses belong to the scans?"
            )
        scores = frame_scores(prediction, ref)
        for key, value in (
            ("frame", frame),
            ("pred_points", len(prediction)),
            ("ref_points", len(ref)),
            *scores.items(),
        ):
            rows[key].append(value)
    types = {key: pa.int64() for key in ("frame", "pred_points", "ref_points", *COUNT_KEYS)}
    table = pa.table(
        {key: pa.array(values, types.get(key, pa.float64())) for key, values in rows.items()}
    )
    provenance = {
        "protocol": PROTOCOL,
        "volume": VOLUME,
        "pred": str(Path(pred).resolve()),
        "map": str(sequence_map.folder.resolve()),
        "scans": str(sequence_map.scans.resolve()),
        "cdmodels_version": __version__,
    }
    return table.replace_schema_metadata(
        {"cdmodels.evaluation.lidiff_protocol": json.dumps(provenance)}
    )


def summarize_lidiff(table: pa.Table) -> dict[str, object]:
    """Mean and population std over frames of FRAME_KEYS; IoU per voxel size from summed counts."""
    if table.num_rows == 0:
        raise CloudError("no frames were evaluated: no prediction matched a frame of the map")
    summary: dict[str, object] = {"protocol": PROTOCOL, "frames": table.num_rows}
    for key in FRAME_KEYS:
        values = table.column(key).to_numpy()
        summary[key] = {"mean": float(np.mean(values)), "std": float(np.std(values))}
    ious = {}
    for size in IOU_VOXEL_SIZES:
        tp, fn, fp = (
            int(np.sum(table.column(f"{iou_key(size)}_{part}").to_numpy()))
            for part in ("tp", "fn", "fp")
        )
        ious[f"{size:g}"] = tp / (tp + fn + fp) if tp + fn + fp else 0.0
    summary["iou"] = ious
    return summary


def format_lidiff_table(
    rows: list[tuple[str, dict[str, object]]], evaluation: str, training: str
) -> str:
    """Markdown: our rows (name, summary) beside the published seq 08 rows, labelled as quoted."""
    frames = rows[0][1]["frames"] if rows else 0
    lines = [
        f"Protocol: LiDiff (eval_path.py). Volume: {VOLUME}.",
        f"Evaluated on: {evaluation} ({frames} frames). Trained on: {training}.",
        "",
        "| method | CD (m) | JSD BEV | IoU 0.5 / 0.2 / 0.1 m (%) | F-score (%) | source |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for name, summary in rows:
        iou = summary["iou"]
        lines.append(
            f"| {name} | {summary['linear_cd']['mean']:.3f} | {summary['jsd_bev']['mean']:.3f} | "
            f"{100 * iou['0.5']:.1f} / {100 * iou['0.2']:.1f} / {100 * iou['0.1']:.1f} | "
            f"{100 * summary['fscore']['mean']:.1f} | measured |"
        )
    for method, cd, note in PUBLISHED_SEQ08:
        lines.append(f"| {method} | {cd} | | | | quoted, seq 08{'; ' + note if note else ''} |")
    return "\n".join(lines)
