from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from gtrefine.config import GateConfig, GtConfig, IcpConfig
from gtrefine.core.geometry import make_transform, rotation_about_z, rotation_angle_deg, rotation_from_rotvec, transform_points
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.pipeline.preprocess import prepare_scan
from gtrefine.core.icp import gate, icp_point_to_point, register

CONFIG = GtConfig()
ICP, GATES = IcpConfig(), GateConfig()


def _open3d_icp(source, target, distance, iterations):
    result = o3d.pipelines.registration.registration_icp(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)),
        distance, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
    )
    return np.asarray(result.transformation), result.fitness, result.inlier_rmse


def _box_room(seed=0, count=4000):
    """Points on a floor and three walls at different distances: registration is well posed."""
    rng = np.random.default_rng(seed)
    n = count // 4
    floor = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-6, 6, n), np.zeros(n)])
    wall_x = np.column_stack([np.full(n, 8.0), rng.uniform(-6, 6, n), rng.uniform(0, 3, n)])
    wall_y = np.column_stack([rng.uniform(-8, 8, n), np.full(n, 6.0), rng.uniform(0, 3, n)])
    pillar = np.column_stack([rng.uniform(2, 3, n), np.full(n, -3.0), rng.uniform(0, 3, n)])
    return np.vstack([floor, wall_x, wall_y, pillar])


@pytest.mark.parametrize("iterations", [4, 30])
def test_icp_matches_open3d_on_real_scans(mini_root, iterations):
    sequence = Sequence(mini_root, "00")
    reference, moving = prepare_scan(sequence, 0, CONFIG), prepare_scan(sequence, 2, CONFIG)
    placement = np.linalg.inv(sequence.poses[0]) @ sequence.poses[2]
    source = transform_points(moving.icp_points, placement)
    mine = icp_point_to_point(source, reference.icp_points, 1.0, iterations)
    theirs = _open3d_icp(source, reference.icp_points, 1.0, iterations)
    np.testing.assert_allclose(mine[0], theirs[0], atol=1e-10)
    assert mine[1] == pytest.approx(theirs[1], abs=1e-12)
    assert mine[2] == pytest.approx(theirs[2], abs=1e-10)


def _icp_before_issue_14(source, target, max_correspondence, max_iterations):
    """icp_point_to_point as it was before issue 14 (cKDTree correspondences)."""
    from scipy.spatial import cKDTree

    from gtrefine.core.icp import _rigid_fit

    tree = cKDTree(target)

    def correspondences(points):
        distance, index = tree.query(points, k=1, distance_upper_bound=max_correspondence)
        inlier = np.isfinite(distance)
        count = int(inlier.sum())
        rmse = float(np.sqrt(np.mean(distance[inlier] ** 2))) if count else 0.0
        return inlier, index, count / len(points), rmse

    transform = np.eye(4)
    inlier, index, fitness, rmse = correspondences(source)
    for _ in range(max_iterations):
        if not inlier.any():
            break
        moved = transform_points(source, transform)
        transform = _rigid_fit(moved[inlier], target[index[inlier]]) @ transform
        previous = (fitness, rmse)
        inlier, index, fitness, rmse = correspondences(transform_points(source, transform))
        if abs(previous[0] - fitness) < 1e-6 and abs(previous[1] - rmse) < 1e-6:
            break
    return transform, fitness, rmse


@pytest.mark.parametrize("iterations", [4, 30])
def test_icp_equals_the_version_it_replaced_bit_for_bit(mini_root, iterations):
    # Real scans registered against the union of the scans before them, as in a window.
    from scipy.spatial import cKDTree

    sequence = Sequence(mini_root, "00")
    scans = [prepare_scan(sequence, i, CONFIG) for i in range(4)]
    for moving in (1, 2, 3):
        placement = np.linalg.inv(sequence.poses[0]) @ sequence.poses[moving]
        source = transform_points(scans[moving].icp_points, placement)
        target = np.vstack([transform_points(scans[k].icp_points, np.linalg.inv(sequence.poses[0]) @ sequence.poses[k])
                            for k in range(moving)])
        for distance in (1.0, 0.3):
            mine = icp_point_to_point(source, target, distance, iterations)
            before = _icp_before_issue_14(source, target, distance, iterations)
            np.testing.assert_array_equal(mine[0], before[0])
            assert mine[1:] == before[1:]
            with_tree = icp_point_to_point(source, target, distance, iterations, target_tree=cKDTree(target))
            np.testing.assert_array_equal(with_tree[0], before[0])


def test_icp_recovers_a_known_offset():
    target = _box_room()
    truth = make_transform(rotation_from_rotvec([0.0, 0.0, np.radians(1.0)]), [0.12, -0.08, 0.03])
    source = transform_points(_box_room(seed=1), np.linalg.inv(truth))
    transform, fitness, _ = icp_point_to_point(source, target, 1.0, 50)
    np.testing.assert_allclose(transform[:3, 3], truth[:3, 3], atol=0.01)
    # of the 1 degree applied (the two samples of the room differ, so point-to-point ICP is slightly biased)
    assert rotation_angle_deg(np.linalg.inv(truth) @ transform) < 0.3
    assert fitness > 0.95


def test_icp_is_deterministic():
    target = _box_room()
    source = transform_points(_box_room(seed=2), make_transform(rotation_about_z(0.01), [0.1, 0, 0]))
    first = icp_point_to_point(source, target, 1.0, 10)[0]
    assert all(np.array_equal(first, icp_point_to_point(source, target, 1.0, 10)[0]) for _ in range(5))


# Points within 1 m of the origin, so a rotation of 5 degrees moves them by under 0.09 m.
UNIT_POINTS = np.random.default_rng(3).normal(size=(500, 3)) * 0.3


@pytest.mark.parametrize(
    "transform, accepted, reason",
    [
        (make_transform(translation=[0.501, 0, 0]), False, "motion"),
        (make_transform(translation=[0.499, 0, 0]), False, "displacement"),  # passes the motion gate, Δ = 0.499
        (make_transform(rotation_about_z(np.radians(5.01))), False, "motion"),
        (make_transform(rotation_about_z(np.radians(4.99))), True, "ok"),
        (make_transform(translation=[0, 0.1501, 0]), False, "displacement"),
        (make_transform(translation=[0, 0.1499, 0]), True, "ok"),
    ],
)
def test_gates_just_over_and_just_under(transform, accepted, reason):
    decision = gate(transform, UNIT_POINTS, GATES)
    assert decision[:2] == (accepted, reason)


def test_gate_judges_the_correction_in_the_scans_own_frame():
    """The same registration far from the world origin gives the same decision and numbers."""
    target = _box_room()
    scan = _box_room(seed=4)
    offset = make_transform(rotation_from_rotvec([0, 0, np.radians(0.8)]), [0.05, 0.02, 0])
    decisions = []
    for placement in (np.eye(4), make_transform(rotation_about_z(1.0), [950.0, -400.0, 20.0])):
        source = transform_points(scan, placement @ offset)
        reference = transform_points(target, placement)
        decisions.append(register(source, reference, scan, placement @ offset, IcpConfig(max_iterations=30), GATES))
    near, far = decisions
    assert near.accepted and far.accepted
    assert far.translation == pytest.approx(near.translation, abs=1e-6)
    assert far.rotation_deg == pytest.approx(near.rotation_deg, abs=1e-6)
    assert far.displacement == pytest.approx(near.displacement, abs=1e-6)


def test_too_few_points_are_not_registered():
    decision = register(np.zeros((5, 3)), _box_room(), np.zeros((5, 3)), np.eye(4), ICP, GATES)
    assert decision.reason == "too_few_points" and not decision.accepted
    np.testing.assert_array_equal(decision.applied, np.eye(4))


def test_a_source_out_of_reach_of_the_reference_is_its_own_reason_not_accepted():
    """No correspondence within max_correspondence: ICP returns the identity with fitness 0, which
    is not a registration that passed the gates."""
    far_away = _box_room(seed=5) + np.array([50.0, 0.0, 0.0])
    decision = register(far_away, _box_room(), far_away, np.eye(4), ICP, GATES)
    assert (decision.accepted, decision.reason, decision.fitness) == (False, "no_correspondences", 0.0)
    np.testing.assert_array_equal(decision.applied, np.eye(4))
