"""LiDAR odometry from scratch with KISS-ICP (PRBonn/kiss-icp), for sequences without poses.

Each scan (moving classes where labels exist and ego-car returns removed, full 360 degrees within
``kiss_max_range``) goes through KISS-ICP's own steps: voxelization at ``kiss_voxel_size``,
constant-velocity prediction, point-to-map ICP with its adaptive threshold, map update. One step
is added: the correction ICP makes to the prediction is gated like every other registration of
gtrefine (``gate_max_*``); a rejected scan keeps the prediction. KISS-ICP reports no fitness or
RMSE, so those columns of the log are NaN. Scans are not deskewed (their timestamps are unknown).
The result is KISS-ICP's LiDAR poses with scan 0 at the identity (1 and 2 threads gave the same
bits on a synthetic street).
"""

from __future__ import annotations

import os

import numpy as np

from gtrefine.config import GtConfig
from gtrefine.kitti import Sequence
from gtrefine.preprocess import full_scan_points
from gtrefine.registration import gate
from gtrefine.registrationlog import Registration


def kiss_config(config: GtConfig, threads: int):
    from kiss_icp.config import load_config

    settings = load_config(None)
    settings.data.max_range = config.kiss_max_range
    settings.data.min_range = config.min_range
    settings.data.deskew = False
    settings.mapping.voxel_size = config.kiss_voxel_size
    settings.registration.max_num_threads = threads
    return settings


def kiss_icp_poses(sequence: Sequence, config: GtConfig, progress: bool = True) -> tuple[np.ndarray, list[Registration]]:
    """(N, 4, 4) LiDAR poses in the frame of scan 0, and one log row per scan."""
    from kiss_icp.kiss_icp import KissICP

    odometry = KissICP(kiss_config(config, max(1, os.cpu_count() or 1)))
    poses = np.tile(np.eye(4), (len(sequence), 1, 1))
    registrations: list[Registration] = []
    indices = range(len(sequence))
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"poses (kiss-icp) seq {sequence.name}", unit="scan", smoothing=0.1)
    for index in indices:
        points = full_scan_points(sequence, index, config, config.kiss_max_range)
        frame = odometry.preprocessor.preprocess(points, np.zeros(0), odometry.last_delta)
        source, frame_downsample = odometry.voxelize(frame)
        prediction = odometry.last_pose @ odometry.last_delta
        map_points = 0 if odometry.local_map.empty() else len(odometry.local_map.point_cloud())
        if map_points == 0:
            found = prediction
            accepted, reason, translation, rotation, displacement = False, "no_reference", 0.0, 0.0, 0.0
        else:
            sigma = odometry.adaptive_threshold.get_threshold()
            found = odometry.registration.align_points_to_map(
                points=source, voxel_map=odometry.local_map, initial_guess=prediction,
                max_correspondance_distance=3 * sigma, kernel=sigma,
            )
            accepted, reason, translation, rotation, displacement = gate(np.linalg.inv(prediction) @ found, source, config)
        pose = found if accepted else prediction
        odometry.adaptive_threshold.update_model_deviation(np.linalg.inv(prediction) @ pose)
        odometry.local_map.update(frame_downsample, pose)
        odometry.last_delta = np.linalg.inv(odometry.last_pose) @ pose
        odometry.last_pose = pose
        poses[index] = pose
        to_previous = np.linalg.inv(poses[index - 1]) if index else np.eye(4)
        registrations.append(Registration(
            index, index - 1, index, len(source), map_points, to_previous @ prediction, to_previous @ found,
            float("nan"), float("nan"), np.zeros((6, 6)), translation, rotation, displacement, accepted, reason,
        ))
    return poses, registrations
