"""Ground-truth quality measured against known truth (sequences with ``poses_true.txt`` and
``surface.npz``, such as the synthetic ones).

For every built folder ``OUT/<name>/<seq>``:
- placement error: for each (anchor, scan) of every window, the mean distance between where the
  build placed the scan's points relative to the anchor and where the true poses put them,
  before refinement (dataset poses) and after (with the accepted ICP corrections);
- accuracy: the mean squared distance of the GT points, taken to the world by the anchor's TRUE
  pose, to the true static surfaces (exact point-to-mesh distance);
- ghost share: the fraction of GT points farther than ``ghost_distance`` from any true surface
  (doubled walls, smeared objects).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d

from gtrefine.config import GtConfig
from gtrefine.core.geometry import transform_points
from gtrefine.datasets import DEFAULT_DATASET, LidarSequence, open_sequence
from gtrefine.errors import DatasetError, OutputError
from gtrefine.io.icp_log import ICP_LOG_NAME, read_log
from gtrefine.io.safe import recorded_path
from gtrefine.io.shards import FrameStore
from gtrefine.pipeline.preprocess import ScanCache
from gtrefine.pipeline.trajectory import TRUE_POSES
from gtrefine.pipeline.window import window_indices

SURFACE = "surface.npz"
ROW_ORDER = ("v1", "v2", "v3", "oracle")


@dataclass
class Truth:
    poses: np.ndarray  # (N, 4, 4) true LiDAR poses
    scene: o3d.t.geometry.RaycastingScene

    def distance(self, world_points: np.ndarray) -> np.ndarray:
        query = o3d.core.Tensor(np.ascontiguousarray(world_points, dtype=np.float32))
        return self.scene.compute_distance(query).numpy().astype(np.float64)


def load_truth(sequence: LidarSequence) -> Truth:
    poses_path, surface_path = sequence.path / TRUE_POSES, sequence.path / SURFACE
    for path in (poses_path, surface_path):
        if not path.is_file():
            raise DatasetError(
                f"{path}: missing. Scoring needs the true poses and surfaces, which only synthetic "
                "sequences have (gtrefine synth writes both)"
            )
    poses = sequence.read_poses(poses_path)
    if len(poses) != len(sequence):
        raise DatasetError(
            f"{poses_path}: {len(poses)} poses but the sequence has {len(sequence)} scans"
        )
    with np.load(surface_path, allow_pickle=False) as data:
        vertices = np.ascontiguousarray(data["vertices"], dtype=np.float32)
        triangles = np.ascontiguousarray(data["triangles"], dtype=np.uint32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
    return Truth(poses, scene)


def frame_accuracy(
    points: np.ndarray, truth: Truth, anchor: int, ghost_distance: float = 0.2
) -> tuple[float, float]:
    """(mean squared distance in m², ghost share) of a frame's GT points, taken to the world by the
    anchor's true pose, to the true surfaces."""
    distance = truth.distance(transform_points(np.asarray(points, np.float64), truth.poses[anchor]))
    return float(np.mean(distance**2)), float(np.mean(distance > ghost_distance))


def built_folders(out: Path, seq: str) -> list[Path]:
    """``OUT/<name>/<seq>`` folders holding a manifest, the usual variants first."""
    folders = [p.parent for p in sorted(out.glob(f"*/{seq}/manifest.json"))]
    rank = {name: i for i, name in enumerate(ROW_ORDER)}
    return sorted(folders, key=lambda p: (rank.get(p.parent.name, len(rank)), p.parent.name))


def _corrections(folder: Path) -> dict[tuple[int, int], np.ndarray]:
    path = folder / ICP_LOG_NAME
    if not path.is_file():
        return {}
    log = read_log(folder).select(["anchor", "scan", "accepted", "correction"]).to_pydict()
    return {
        (a, s): np.array(c).reshape(4, 4)
        for a, s, ok, c in zip(log["anchor"], log["scan"], log["accepted"], log["correction"])
        if ok
    }


def _placement_errors(
    anchor: int,
    sequence: LidarSequence,
    truth: Truth,
    used_poses: np.ndarray,
    corrections: dict,
    config: GtConfig,
    cache: ScanCache,
    out: tuple[list[float], list[float]],
) -> None:
    """Appends to ``out`` (before, after) the mean placement error of each scan of ``anchor``'s
    window against the truth, with the poses used and with the refined corrections."""
    before, after = out
    to_anchor = np.linalg.inv(used_poses[anchor])
    to_true_anchor = np.linalg.inv(truth.poses[anchor])
    output_frame = (
        corrections.get((anchor, anchor), np.eye(4))
        if config.window.anchor_frame == "refined"
        else np.eye(4)
    )
    for scan in window_indices(anchor, len(sequence), config.window.half_window):
        sample = cache.get(scan).icp_points
        true_place = transform_points(sample, to_true_anchor @ truth.poses[scan])
        pose_place = to_anchor @ used_poses[scan]
        refined = (
            np.linalg.inv(output_frame) @ corrections.get((anchor, scan), np.eye(4)) @ pose_place
        )
        before.append(
            float(np.linalg.norm(transform_points(sample, pose_place) - true_place, axis=1).mean())
        )
        after.append(
            float(np.linalg.norm(transform_points(sample, refined) - true_place, axis=1).mean())
        )


def score_folder(
    folder: Path, sequence: LidarSequence, truth: Truth, ghost_distance: float = 0.2
) -> dict[str, Any]:
    store = FrameStore(folder)
    store.check_inputs(sequence)  # a build of another (say longer) sequence is refused by name
    manifest = store.manifest or {}
    config = GtConfig.from_dict(manifest["config"])
    used_poses = sequence.read_poses(
        recorded_path(manifest["inputs"]["poses_file"], folder.parent.parent)
    )
    if len(used_poses) != len(sequence):
        raise OutputError(
            f"{folder}: built on {len(used_poses)} poses, but {sequence.path} holds "
            f"{len(sequence)} scans; pass the --root the build was made from"
        )
    corrections = _corrections(folder)
    cache = ScanCache(sequence, config)
    accuracy, ghost, counts, before, after = [], [], [], [], []
    for anchor in store.frames:
        points = store.read(anchor)
        frame_mse, frame_ghost = frame_accuracy(points, truth, anchor, ghost_distance)
        accuracy.append(frame_mse)
        ghost.append(frame_ghost)
        counts.append(len(points))
        _placement_errors(
            anchor, sequence, truth, used_poses, corrections, config, cache, (before, after)
        )
    return {
        "name": folder.parent.name,
        "variant": manifest["variant"],
        "poses_file": manifest["inputs"]["poses_file"],
        "frames": len(store.frames),
        "points_per_frame": float(np.mean(counts)) if counts else 0.0,
        "placement_error_before_m": float(np.mean(before)) if before else 0.0,
        "placement_error_after_m": float(np.mean(after)) if after else 0.0,
        "accuracy_m2": float(np.mean(accuracy)) if accuracy else 0.0,
        "accuracy_std_m2": float(np.std(accuracy)) if accuracy else 0.0,
        "ghost_share": float(np.mean(ghost)) if ghost else 0.0,
        "ghost_distance_m": ghost_distance,
    }


def score_builds(
    out: str | Path,
    root: str | Path,
    seq: str,
    ghost_distance: float = 0.2,
    dataset: str = DEFAULT_DATASET,
) -> list[dict[str, Any]]:
    out = Path(out)
    sequence = open_sequence(root, seq, dataset=dataset)
    folders = built_folders(out, sequence.name)
    if not folders:
        raise OutputError(
            f"{out}: no built folder for sequence {sequence.name} (expected "
            f"OUT/<name>/{sequence.name}/manifest.json)"
        )
    truth = load_truth(sequence)
    return [score_folder(folder, sequence, truth, ghost_distance) for folder in folders]
