"""Poses for a recording without them: odometry first, then the refinement treats its poses as the
dataset's (``graph``: registered with their next K scans, gated, optimised).

``[poses] estimator`` picks the odometry: ``gicp`` (the default, :mod:`gtrefine.core.gicp_odometry`:
small_gicp's GICP of each scan onto a local map of its last ``[poses] odometry_map_scans`` scans,
from a constant-velocity guess) or ``kiss-icp`` (:mod:`gtrefine.pipeline.odometry`). Both read the
scans as the refinement does (moving classes where labels exist and ego-car returns removed, full
360 degrees); gicp within ``[poses] crop_radius`` at ``[poses] voxel``. The estimate is written as
``poses_estimated.txt`` beside the refined poses and described in the manifest (``estimate``).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from gtrefine.config import GtConfig, PoseConfig
from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import translation_norm
from gtrefine.core.gicp_odometry import OdometrySettings, ScanToMapOdometry
from gtrefine.datasets import LidarSequence, SequenceSource
from gtrefine.io.provenance import file_sha256
from gtrefine.io.registration_log import Registration
from gtrefine.pipeline.odometry import kiss_icp_poses, odometry_registration
from gtrefine.pipeline.preprocess import full_scan_points
from gtrefine.pipeline.progress import progress_bar
from gtrefine.pipeline.runners import usable_cores

ESTIMATED_NAME = "poses_estimated.txt"


def odometry_settings(poses: PoseConfig, cost: str = "GICP") -> OdometrySettings:
    return OdometrySettings(
        voxel=poses.voxel,
        covariance_neighbors=poses.covariance_neighbors,
        max_correspondence=poses.max_correspondence,
        coarse_correspondence=poses.odometry_coarse_correspondence,
        max_iterations=poses.max_iterations,
        map_scans=poses.odometry_map_scans,
        cost=cost,
    )


def gicp_odometry_poses(
    sequence: LidarSequence, config: GtConfig, progress: bool = True, cost: str = "GICP"
) -> tuple[np.ndarray, list[Registration]]:
    """(N, 4, 4) LiDAR poses in the frame of scan 0 by scan-to-map GICP, and one row per scan."""
    odometry = ScanToMapOdometry(odometry_settings(config.poses, cost), usable_cores())
    rows: list[Registration] = []
    with progress_bar(progress, len(sequence), f"poses (gicp odometry) seq {sequence.name}") as bar:
        for index in range(len(sequence)):
            points = full_scan_points(sequence, index, config.scan, config.poses.crop_radius)
            points = voxel_downsample(points, config.poses.voxel)
            step = odometry.register(points)
            previous = odometry.poses[index - 1] if index else np.eye(4)
            rows.append(
                odometry_registration(
                    index,
                    step.map_points,
                    step.prediction,
                    step.pose,
                    previous,
                    points,
                    step.converged,
                )
            )
            bar.update(1)
    return np.array(odometry.poses), rows


ESTIMATORS = {"gicp": gicp_odometry_poses, "kiss-icp": kiss_icp_poses}


def estimate_poses(
    source: SequenceSource, config: GtConfig, folder: Path, progress: bool
) -> tuple[SequenceSource, dict[str, Any]]:
    """Runs the configured odometry on the sequence (which has no poses), writes its poses to
    ``folder/poses_estimated.txt``; returns the source that reads them, and the manifest's
    ``estimate`` section."""
    started = time.time()
    sequence = source.open()
    estimator = config.poses.estimator
    poses, rows = ESTIMATORS[estimator](sequence, config, progress)
    path = folder / ESTIMATED_NAME
    sequence.write_poses(path, poses)
    steps = [translation_norm(r.transform) for r in rows[1:]]
    section = {
        "estimator": estimator,
        "poses": ESTIMATED_NAME,
        "poses_sha256": file_sha256(path),
        "not_converged": sum(r.reason == "ok" and not r.accepted for r in rows),
        "median_step_m": float(np.median(steps)) if steps else 0.0,
        "wall_s": round(time.time() - started, 3),
    }
    placed = SequenceSource(source.root, source.seq, str(path), source.dataset)
    return placed, section
