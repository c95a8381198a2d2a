from __future__ import annotations

import numpy as np
import pytest

from gtrefine.config import GtConfig, PoseConfig
from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import (
    make_transform,
    rotation_angle_deg,
    rotation_from_rotvec,
    transform_points,
    translation_norm,
)
from gtrefine.core.gicp import align, information_matrix, registration_cloud
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.pipeline.preprocess import full_scan_points


def test_information_matrix_is_open3ds():
    import open3d as o3d

    rng = np.random.default_rng(1)
    source = rng.uniform(-10, 10, (2000, 3))
    target = source + rng.normal(0, 0.05, source.shape) + [0.1, 0.0, 0.0]
    transform = make_transform(rotation_from_rotvec([0.0, 0.01, 0.02]), [0.05, 0.02, -0.01])
    information, fitness, rmse, inliers = information_matrix(
        source, registration_cloud(target, PoseConfig()), transform, 0.3
    )
    expected = o3d.pipelines.registration.get_information_matrix_from_point_clouds(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)),
        0.3,
        transform,
    )
    np.testing.assert_allclose(information, np.asarray(expected), rtol=1e-12, atol=1e-9)
    assert fitness == inliers / len(source) and 0 < rmse < 0.3


@pytest.fixture(scope="module")
def real_cloud(mini_root):
    config = GtConfig()
    points = full_scan_points(Sequence(mini_root, "00"), 0, config.scan, config.poses.crop_radius)
    return voxel_downsample(points, config.poses.voxel)


@pytest.mark.parametrize("backend, neighbors", [("small_gicp", 10), ("open3d", 20)])
def test_both_backends_recover_a_known_motion_of_a_real_scan(real_cloud, backend, neighbors):
    config = PoseConfig(backend=backend, covariance_neighbors=neighbors)
    motion = make_transform(
        rotation_from_rotvec([0.002, -0.001, np.radians(1.0)]), [0.25, -0.1, 0.03]
    )
    source = registration_cloud(real_cloud, config)
    target = registration_cloud(transform_points(real_cloud, motion), config)
    result = align(source, target, np.eye(4), config)
    error = np.linalg.inv(motion) @ result.transform
    assert translation_norm(error) < 1e-3 and rotation_angle_deg(error) < 0.01
    assert result.fitness > 0.99 and result.inlier_rmse < 1e-3
    again = align(source, target, np.eye(4), config)
    assert np.array_equal(again.transform, result.transform)  # single-threaded alignment: same bits
