"""Scan-to-map GICP odometry (gtrefine/core/gicp_odometry.py) against the true motion."""

from __future__ import annotations

import numpy as np
import pytest

from gtrefine.config import GtConfig
from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import rotation_angle_deg, translation_norm
from gtrefine.core.gicp_odometry import OdometrySettings, ScanToMapOdometry
from gtrefine.datasets.semantickitti import Sequence, camera_to_lidar_poses, read_camera_poses
from gtrefine.pipeline.estimate import odometry_settings
from gtrefine.pipeline.preprocess import full_scan_points


def _street(drifting_root, frames: int):
    """(registration points of the first scans, their true LiDAR poses relative to scan 0)."""
    sequence = Sequence(drifting_root, "00")
    config = GtConfig()
    true = camera_to_lidar_poses(
        read_camera_poses(drifting_root / "sequences/00/poses_true.txt"), sequence.calib.Tr
    )
    clouds = [
        voxel_downsample(full_scan_points(sequence, i, config.scan, 30.0), 0.3)
        for i in range(frames)
    ]
    return clouds, np.linalg.inv(true[0]) @ true[:frames]


def _motion_errors(poses, truth):
    relative = [
        np.linalg.inv(np.linalg.inv(t0) @ t1) @ (np.linalg.inv(p0) @ p1)
        for p0, p1, t0, t1 in zip(poses[:-1], poses[1:], truth[:-1], truth[1:])
    ]
    return [translation_norm(r) for r in relative], [rotation_angle_deg(r) for r in relative]


def test_gicp_odometry_recovers_the_true_motion_of_a_street(drifting_root):
    """From standing still (scan 0 at the identity, no poses), every frame-to-frame motion of about
    1 m is found to a centimetre and 0.1 degree, and the distance driven to 1 %."""
    clouds, truth = _street(drifting_root, 10)
    odometry = ScanToMapOdometry(odometry_settings(GtConfig().poses), threads=1)
    steps = [odometry.register(points) for points in clouds]
    poses = np.array([s.pose for s in steps])
    np.testing.assert_allclose(poses[0], np.eye(4))
    translation, rotation = _motion_errors(poses, truth)
    assert max(translation) < 0.01 and max(rotation) < 0.1, (translation, rotation)
    driven = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1).sum()
    estimated = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    assert driven > 8.0 and abs(estimated / driven - 1) < 0.01
    assert all(s.map_points > 0 and s.converged for s in steps[1:])
    again = ScanToMapOdometry(odometry_settings(GtConfig().poses), threads=2)
    for points, step in zip(clouds, steps):  # the same bits whatever the threads
        assert np.array_equal(again.register(points).pose, step.pose)


def test_the_prediction_repeats_the_last_motion(drifting_root):
    """The constant-velocity guess of scan 2 is pose 1 moved again by the motion from 0 to 1: within
    a few centimetres of the truth on a street driven at a nearly constant speed."""
    clouds, truth = _street(drifting_root, 3)
    odometry = ScanToMapOdometry(OdometrySettings(), threads=1)
    odometry.register(clouds[0])
    first = odometry.register(clouds[1])
    np.testing.assert_allclose(first.prediction, np.eye(4))  # nothing known yet: standing still
    second = odometry.register(clouds[2])
    expected = first.pose @ first.pose  # motion 0 -> 1 applied once more (pose 0 is the identity)
    np.testing.assert_allclose(second.prediction, expected, atol=1e-12)
    assert translation_norm(np.linalg.inv(truth[2]) @ second.prediction) < 0.1


def test_an_unknown_cost_is_refused():
    with pytest.raises(ValueError, match="GICP, ICP"):
        ScanToMapOdometry(OdometrySettings(cost="NDT"))
