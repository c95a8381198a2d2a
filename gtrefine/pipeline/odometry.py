"""LiDAR odometry from scratch with KISS-ICP (PRBonn/kiss-icp), for sequences without poses.

Each scan, with moving classes (where labels exist) and ego-car returns removed and the full
360 degrees within ``[kiss] max_range``, goes through KISS-ICP unchanged: voxelization at
``[kiss] voxel_size``, constant-velocity prediction, point-to-map ICP with its adaptive threshold
and robust kernel, map update. Those take the place of gtrefine's gates (which would reject the
first frames, whose prediction is standing still): every registered scan is accepted, and the log
records its deviation from the prediction (translation, rotation, mean displacement of its
points). KISS-ICP reports no fitness or RMSE: those columns are NaN. Scans are not deskewed
(their timestamps are unknown). The poses are KISS-ICP's LiDAR poses, scan 0 at the identity;
1 and 2 threads gave the same bits on a synthetic street.
"""

from __future__ import annotations

import numpy as np

from gtrefine.config import GtConfig
from gtrefine.core.geometry import mean_displacement, rotation_angle_deg, translation_norm
from gtrefine.datasets.base import LidarSequence
from gtrefine.io.registration_log import Registration
from gtrefine.pipeline.preprocess import full_scan_points
from gtrefine.pipeline.progress import progress_bar
from gtrefine.pipeline.runners import usable_cores


def odometry_registration(
    index: int,
    map_points: int,
    prediction: np.ndarray,
    pose: np.ndarray,
    previous: np.ndarray,
    source: np.ndarray,
    converged: bool = True,
) -> Registration:
    """The log row of one odometry step of scan ``index`` against a map of ``map_points``: the
    registered ``pose`` and the constant-velocity ``prediction``, relative to the ``previous``
    scan's pose, and the deviation between them (``source``: the scan's registered points)."""
    deviation = np.linalg.inv(prediction) @ pose
    to_previous = np.linalg.inv(previous)
    return Registration(
        index,
        index - 1,
        index,
        len(source),
        map_points,
        to_previous @ prediction,
        to_previous @ pose,
        float("nan"),
        float("nan"),
        np.zeros((6, 6)),
        translation_norm(deviation),
        rotation_angle_deg(deviation),
        mean_displacement(source, deviation),
        bool(map_points) and converged,
        "ok" if map_points else "no_reference",
    )


def kiss_config(config: GtConfig, threads: int):
    from kiss_icp.config import load_config

    settings = load_config(None)
    settings.data.max_range = config.kiss.max_range
    settings.data.min_range = config.scan.min_range
    settings.data.deskew = False
    settings.mapping.voxel_size = config.kiss.voxel_size
    settings.registration.max_num_threads = threads
    return settings


def kiss_icp_poses(
    sequence: LidarSequence, config: GtConfig, progress: bool = True
) -> tuple[np.ndarray, list[Registration]]:
    """(N, 4, 4) LiDAR poses in the frame of scan 0, and one log row per scan."""
    from kiss_icp.kiss_icp import KissICP

    odometry = KissICP(kiss_config(config, usable_cores()))
    poses = np.tile(np.eye(4), (len(sequence), 1, 1))
    registrations: list[Registration] = []
    with progress_bar(progress, len(sequence), f"poses (kiss-icp) seq {sequence.name}") as bar:
        for index in range(len(sequence)):
            points = full_scan_points(sequence, index, config.scan, config.kiss.max_range)
            prediction = odometry.last_pose @ odometry.last_delta
            map_points = 0 if odometry.local_map.empty() else len(odometry.local_map.point_cloud())
            _, source = odometry.register_frame(points, np.zeros(0))
            poses[index] = odometry.last_pose
            previous = poses[index - 1] if index else np.eye(4)
            registrations.append(
                odometry_registration(index, map_points, prediction, poses[index], previous, source)
            )
            bar.update(1)
    return poses, registrations
