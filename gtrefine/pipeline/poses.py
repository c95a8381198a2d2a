"""Pose refinement once per sequence, the first half of variant v3: ``OUT/poses/<seq>/``.

Every scan is registered by GICP on its full 360 degrees (no frustum), cropped to
``pose_crop_radius`` and voxelized at ``pose_voxel`` (moving classes and ego-car returns removed
as for the window). Methods:

- ``graph`` (default): each scan with each of its next ``pose_graph_neighbors`` scans, initialised
  from the dataset's relative motion, every registration independent (parallel over workers),
  gated on the correction it makes to that motion; then a global pose-graph optimisation of all
  accepted registrations, scan 0 kept at its dataset pose. Where rejections leave the graph in two
  pieces, the dataset's relative motion bridges the gap.
- ``sequential``: each scan against the union of its last ``pose_reference_scans`` refined scans,
  initialised with its predecessor's correction applied to the dataset's relative motion, gated on
  the increment; a rejected scan keeps that initial guess.
- ``kiss-icp``: poses from scratch by KISS-ICP, for sequences without ``poses.txt`` (see
  :mod:`gtrefine.pipeline.odometry`).

Outputs: ``poses_refined.txt`` (KITTI camera-frame poses, usable as ``gtrefine build --poses``),
``registration_log.parquet`` (one row per registration, :mod:`gtrefine.io.registration_log`),
``config.toml`` and ``poses_manifest.json`` (written last: a folder without a complete manifest is
refined again). Finished refinements are reused while inputs, method and pose settings stay the same.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import Counter
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from gtrefine.config import CONFIG_HEADER, GtConfig, migrate_flat_keys, to_toml
from gtrefine.errors import PoseError
from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import rotation_angle_deg, transform_points, translation_norm
from gtrefine.core.gicp import RegistrationCloud, align, registration_cloud, union_cloud
from gtrefine.datasets import DEFAULT_DATASET, LidarSequence, SequenceSource
from gtrefine.core.posegraph import Edge, optimize, uncovered_gaps
from gtrefine.pipeline.odometry import kiss_icp_poses
from gtrefine.pipeline.preprocess import full_scan_points
from gtrefine.core.icp import REASONS, gate
from gtrefine.io.registration_log import REGISTRATION_LOG_NAME, Registration, log_table
from gtrefine.io.atomic import atomic_write_parquet, atomic_write_text
from gtrefine.io.manifest import input_differences, read_manifest, setting_differences
from gtrefine.io.provenance import code_version, file_sha256

METHODS = ("graph", "sequential", "kiss-icp")
DEFAULT_METHOD = "graph"
POSES_DIR = "poses"
POSES_NAME = "poses_refined.txt"
MANIFEST_NAME = "poses_manifest.json"
CONFIG_NAME = "config.toml"


@dataclass
class PoseRefinement:
    folder: Path
    method: str
    reused: bool
    scans: int
    registrations: int
    accepted: int
    by_reason: dict[str, int]
    max_change_m: float  # largest move of a scan's sensor from the sequence's poses (0 without any)
    max_change_deg: float
    wall_s: float

    @property
    def poses_path(self) -> Path:
        return self.folder / POSES_NAME

    @property
    def log_path(self) -> Path:
        return self.folder / REGISTRATION_LOG_NAME


def scan_cloud(sequence: LidarSequence, index: int, config: GtConfig, threads: int = 1) -> RegistrationCloud:
    points = full_scan_points(sequence, index, config.scan, config.poses.crop_radius)
    return registration_cloud(voxel_downsample(points, config.poses.voxel), config.poses, threads)


def not_registered(source: int, target: int, target_scans: int, source_points: int, target_points: int,
                   initial: np.ndarray, reason: str) -> Registration:
    return Registration(source, target, target_scans, source_points, target_points, initial, initial,
                        0.0, 0.0, np.zeros((6, 6)), 0.0, 0.0, 0.0, False, reason)


def register_pair(source: RegistrationCloud, target: RegistrationCloud, initial: np.ndarray, config: GtConfig,
                  source_index: int, target_index: int, target_scans: int = 1) -> Registration:
    """GICP of ``source`` onto ``target`` from ``initial``, gated on the correction it makes to ``initial``
    (in the source scan's frame, as v2 gates its corrections)."""
    if len(source) < config.gates.min_points or len(target) < config.gates.min_points:
        return not_registered(source_index, target_index, target_scans, len(source), len(target), initial, "too_few_points")
    alignment = align(source, target, initial, config.poses)
    correction = np.linalg.inv(initial) @ alignment.transform
    accepted, reason, translation, rotation, displacement = gate(correction, source.points, config.gates)
    return Registration(
        source_index, target_index, target_scans, len(source), len(target), initial, alignment.transform,
        alignment.fitness, alignment.inlier_rmse, alignment.information, translation, rotation, displacement,
        accepted, reason,
    )


def graph_chunk(source: SequenceSource, config_values: dict[str, Any], sources: list[int], threads: int) -> list[Registration]:
    """Worker task: the registrations of the scans ``sources`` (contiguous) with their next K scans."""
    config = GtConfig.from_dict(config_values)
    sequence = source.open()
    stop = min(len(sequence), sources[-1] + config.poses.graph_neighbors + 1)
    clouds = {i: scan_cloud(sequence, i, config, threads) for i in range(sources[0], stop)}
    poses = sequence.poses
    return [
        register_pair(clouds[i], clouds[j], np.linalg.inv(poses[j]) @ poses[i], config, i, j)
        for i in sources
        for j in range(i + 1, min(len(sequence), i + config.poses.graph_neighbors + 1))
    ]


def _graph_chunks(count: int, workers: int, neighbors: int) -> list[list[int]]:
    """Contiguous runs of source scans: a few per worker, long against the K scans each re-reads."""
    length = max(4 * neighbors, math.ceil(count / (4 * workers)))
    return [list(range(start, min(count, start + length))) for start in range(0, count, length)]


def _bar(total: int, desc: str, progress: bool) -> Any:
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="scan", smoothing=0.1)


def graph_poses(sequence: LidarSequence, dataset: str, config: GtConfig, workers: int, progress: bool) -> tuple[np.ndarray, list[Registration], dict[str, Any]]:
    from joblib import Parallel, delayed

    count = len(sequence)
    threads = max(1, (os.cpu_count() or 1) // workers)
    chunks = _graph_chunks(count, workers, config.poses.graph_neighbors)
    source = SequenceSource(str(sequence.root), sequence.name, str(sequence.poses_file), dataset)
    tasks = [(source, config.to_dict(), chunk, threads) for chunk in chunks]
    registrations: list[Registration] = []
    bar = _bar(count, f"poses (graph) seq {sequence.name}", progress)
    try:
        jobs = Parallel(n_jobs=workers, return_as="generator_unordered")(
            delayed(_with_size)(graph_chunk, task) for task in tasks
        )
        for size, rows in jobs:
            registrations.extend(rows)
            if bar is not None:
                bar.update(size)
    finally:
        if bar is not None:
            bar.close()
    registrations.sort(key=lambda r: (r.source, r.target))  # chunks come back in any order; the graph must not
    edges = [Edge(r.source, r.target, r.transform, r.information) for r in registrations if r.accepted]
    gaps = uncovered_gaps(count, edges)
    if gaps:
        weight = _typical_information(edges)
        edges += [Edge(i, i + 1, np.linalg.inv(sequence.poses[i + 1]) @ sequence.poses[i], weight) for i in gaps]
    poses = optimize(sequence.poses, edges, config.poses.max_correspondence, anchor=0) if count > 1 else sequence.poses.copy()
    return poses, registrations, {"edges": len(edges), "bridged_gaps": gaps}


def _with_size(function: Any, task: tuple) -> tuple[int, list[Registration]]:
    return len(task[2]), function(*task)


def _typical_information(edges: list[Edge]) -> np.ndarray:
    """The weight of a bridging edge: the element-wise median information of the accepted odometry
    registrations (of all accepted ones if none), the identity if nothing was accepted."""
    odometry = [e.information for e in edges if e.is_odometry] or [e.information for e in edges]
    return np.median(np.array(odometry), axis=0) if odometry else np.eye(6)


def sequential_poses(sequence: LidarSequence, config: GtConfig, progress: bool) -> tuple[np.ndarray, list[Registration], dict[str, Any]]:
    threads = max(1, os.cpu_count() or 1)
    dataset = sequence.poses
    refined = dataset.copy()
    clouds: dict[int, RegistrationCloud] = {0: scan_cloud(sequence, 0, config, threads)}
    registrations = [not_registered(0, -1, 0, len(clouds[0]), 0, np.eye(4), "no_reference")]
    bar = _bar(len(sequence), f"poses (sequential) seq {sequence.name}", progress)
    try:
        if bar is not None:
            bar.update(1)
        for i in range(1, len(sequence)):
            clouds[i] = scan_cloud(sequence, i, config, threads)
            references = range(max(0, i - config.poses.reference_scans), i)
            for stale in [k for k in clouds if k < references.start]:
                del clouds[stale]
            to_previous = np.linalg.inv(refined[i - 1])
            target = union_cloud([transform_points(clouds[k].points, to_previous @ refined[k]) for k in references], config.poses, threads)
            initial = np.linalg.inv(dataset[i - 1]) @ dataset[i]
            registration = register_pair(clouds[i], target, initial, config, i, i - 1, len(references))
            registrations.append(registration)
            refined[i] = refined[i - 1] @ (registration.transform if registration.accepted else initial)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return refined, registrations, {}


def _pose_change(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    changes = [np.linalg.inv(b) @ a for b, a in zip(before, after)]
    return (max((translation_norm(c) for c in changes), default=0.0),
            max((rotation_angle_deg(c) for c in changes), default=0.0))


def _summary(folder: Path, manifest: dict[str, Any], reused: bool) -> PoseRefinement:
    log = manifest["registrations"]
    return PoseRefinement(
        folder, manifest["method"], reused, manifest["inputs"]["scans"], log["total"], log["accepted"],
        log["by_reason"], manifest["change"]["max_translation_m"], manifest["change"]["max_rotation_deg"],
        manifest["run"]["wall_s"],
    )


def _inputs(root: str | os.PathLike, sequence: LidarSequence, method: str) -> dict[str, Any]:
    """What a refinement by ``method`` reads: kiss-icp ignores the sequence's poses."""
    with_poses = sequence.poses is not None and method != "kiss-icp"
    return {
        "root": str(Path(root).resolve()),
        "sequence": sequence.name,
        "poses_file": str(sequence.poses_file.resolve()) if with_poses else None,
        "poses_sha256": file_sha256(sequence.poses_file) if with_poses else None,
        "scans": len(sequence),
        "labels": sequence.has_labels,
    }


def _check_existing(folder: Path, method: str | None, root: str | os.PathLike, sequence: LidarSequence,
                    config: GtConfig) -> dict[str, Any] | None:
    """The manifest of a finished refinement made the same way (reuse it), None if there is none
    or it was interrupted; a finished one made otherwise is an error. ``method`` None accepts
    the method it was made with."""
    path = folder / MANIFEST_NAME
    manifest = read_manifest(path, PoseError, f"delete the folder {folder} to refine the poses again")
    if manifest is None or manifest.get("status") != "complete" or manifest.get("method") not in METHODS:
        return None
    differences = setting_differences(migrate_flat_keys(manifest.get("config", {}), str(path)), config.pose_settings())
    if method is not None and manifest["method"] != method:
        differences.append(f"method: {manifest['method']!r} -> {method!r}")
    inputs = _inputs(root, sequence, method or manifest["method"])
    differences += input_differences(manifest.get("inputs", {}), inputs, ("poses_sha256", "scans", "labels"))
    poses_path = folder / POSES_NAME
    if not poses_path.is_file() or file_sha256(poses_path) != manifest.get("outputs", {}).get("poses_sha256"):
        differences.append(f"{POSES_NAME} is missing or was changed after the refinement")
    if differences:
        raise PoseError(
            f"{folder} holds poses refined otherwise ({'; '.join(differences)}). Choose another --out, "
            "or delete the folder to refine again"
        )
    return manifest


def refine_poses(
    root: str | os.PathLike,
    seq: str,
    out: str | os.PathLike,
    config: GtConfig,
    *,
    method: str | None = None,
    workers: int = 1,
    poses_file: str | os.PathLike | None = None,
    progress: bool = True,
    dataset: str = DEFAULT_DATASET,
) -> PoseRefinement:
    """Refines (or reuses) the poses of a sequence into ``OUT/poses/<seq>/``.

    ``method`` None takes the finished refinement already there whatever its method, or else
    ``graph`` for a sequence with poses and ``kiss-icp`` for one without. ``poses_file`` replaces
    the sequence's ``poses.txt`` as the poses to refine.
    """
    if method is not None and method not in METHODS:
        raise PoseError(f"--method {method!r}: choose one of {', '.join(METHODS)}")
    if workers < 1:
        raise PoseError(f"--workers {workers}: must be >= 1")
    started = time.time()
    source = SequenceSource(str(root), str(seq), str(poses_file) if poses_file else None, dataset, require_poses=False)
    sequence = source.open()
    if method == "kiss-icp" and poses_file is not None:
        raise PoseError("--method kiss-icp estimates the poses from the scans alone; it takes no --poses file")
    folder = Path(out) / POSES_DIR / sequence.name
    existing = _check_existing(folder, method, root, sequence, config)
    if existing is not None:
        return _summary(folder, existing, reused=True)
    chosen = method or (DEFAULT_METHOD if sequence.poses is not None else "kiss-icp")
    if chosen != "kiss-icp" and sequence.poses is None:
        raise PoseError(
            f"{sequence.poses_file}: not found. The {chosen} method refines existing poses; for a recording "
            "without poses use --method kiss-icp (or pass --poses FILE)"
        )

    folder.mkdir(parents=True, exist_ok=True)
    manifest: dict[str, Any] = {
        "tool": "gtrefine poses",
        "code_version": code_version(),
        "method": chosen,
        "status": "running",
        "inputs": _inputs(root, sequence, chosen),
        "config": config.pose_settings(),
    }
    atomic_write_text(folder / MANIFEST_NAME, json.dumps(manifest, indent=2))
    atomic_write_text(folder / CONFIG_NAME, to_toml(config, CONFIG_HEADER))

    details: dict[str, Any] = {}
    if chosen == "graph":
        poses, registrations, details = graph_poses(sequence, dataset, config, workers, progress)
    elif chosen == "sequential":
        poses, registrations, details = sequential_poses(sequence, config, progress)
    else:
                poses, registrations = kiss_icp_poses(sequence, config, progress)
    atomic_write_parquet(folder / REGISTRATION_LOG_NAME, log_table(sequence.name, chosen, registrations, None if chosen == "kiss-icp" else poses))
    sequence.write_poses(folder / POSES_NAME, poses)

    written = sequence.read_poses(folder / POSES_NAME)
    max_t, max_r = _pose_change(sequence.poses, written) if sequence.poses is not None else (0.0, 0.0)
    reasons = Counter(r.reason for r in registrations)
    wall = time.time() - started
    manifest.update({
        "status": "complete",
        "outputs": {"poses": POSES_NAME, "poses_sha256": file_sha256(folder / POSES_NAME), "registration_log": REGISTRATION_LOG_NAME},
        "registrations": {
            "total": len(registrations),
            "accepted": sum(r.accepted for r in registrations),
            "by_reason": {reason: reasons.get(reason, 0) for reason in REASONS},
        },
        "change": {"max_translation_m": max_t, "max_rotation_deg": max_r},
        **({"graph": details} if details else {}),
        "run": {
            "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "workers": workers if chosen == "graph" else 1,
            "wall_s": round(wall, 3),
            "seconds_per_scan": round(wall / len(sequence), 4),
        },
    })
    atomic_write_text(folder / MANIFEST_NAME, json.dumps(manifest, indent=2))
    return _summary(folder, manifest, reused=False)
