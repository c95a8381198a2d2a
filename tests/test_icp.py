from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from gtrefine.config import GateConfig, GtConfig, IcpConfig
from gtrefine.core.geometry import (
    make_transform,
    mean_displacement,
    rotation_about_z,
    rotation_angle_deg,
    rotation_from_rotvec,
    transform_points,
)
from gtrefine.core.icp import gate, icp_point_to_point, register
from gtrefine.core.icp_compiled import (
    _build_tree,
    _correspondences,
    icp_point_to_point_compiled,
    mean_displacement_compiled,
)
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.pipeline.preprocess import prepare_scan

CONFIG = GtConfig()
ICP, GATES = IcpConfig(), GateConfig()


def _open3d_icp(source, target, distance, iterations):
    result = o3d.pipelines.registration.registration_icp(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)),
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)),
        distance,
        np.eye(4),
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
        target = np.vstack(
            [
                transform_points(
                    scans[k].icp_points, np.linalg.inv(sequence.poses[0]) @ sequence.poses[k]
                )
                for k in range(moving)
            ]
        )
        for distance in (1.0, 0.3):
            mine = icp_point_to_point(source, target, distance, iterations)
            before = _icp_before_issue_14(source, target, distance, iterations)
            np.testing.assert_array_equal(mine[0], before[0])
            assert mine[1:] == before[1:]
            with_tree = icp_point_to_point(
                source, target, distance, iterations, target_tree=cKDTree(target)
            )
            np.testing.assert_array_equal(with_tree[0], before[0])


def test_icp_recovers_a_known_offset():
    target = _box_room()
    truth = make_transform(rotation_from_rotvec([0.0, 0.0, np.radians(1.0)]), [0.12, -0.08, 0.03])
    source = transform_points(_box_room(seed=1), np.linalg.inv(truth))
    transform, fitness, _ = icp_point_to_point(source, target, 1.0, 50)
    np.testing.assert_allclose(transform[:3, 3], truth[:3, 3], atol=0.01)
    # of the 1 degree applied (the two samples of the room differ, so point-to-point ICP is slightly
    # biased)
    assert rotation_angle_deg(np.linalg.inv(truth) @ transform) < 0.3
    assert fitness > 0.95


def test_icp_is_deterministic():
    target = _box_room()
    source = transform_points(
        _box_room(seed=2), make_transform(rotation_about_z(0.01), [0.1, 0, 0])
    )
    first = icp_point_to_point(source, target, 1.0, 10)[0]
    assert all(
        np.array_equal(first, icp_point_to_point(source, target, 1.0, 10)[0]) for _ in range(5)
    )


# Points within 1 m of the origin, so a rotation of 5 degrees moves them by under 0.09 m.
UNIT_POINTS = np.random.default_rng(3).normal(size=(500, 3)) * 0.3


@pytest.mark.parametrize(
    "transform, accepted, reason",
    [
        (make_transform(translation=[0.501, 0, 0]), False, "motion"),
        (
            make_transform(translation=[0.499, 0, 0]),
            False,
            "displacement",
        ),  # passes the motion gate, Δ = 0.499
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
        decisions.append(
            register(
                source, reference, scan, placement @ offset, IcpConfig(max_iterations=30), GATES
            )
        )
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
    assert (decision.accepted, decision.reason, decision.fitness) == (
        False,
        "no_correspondences",
        0.0,
    )
    np.testing.assert_array_equal(decision.applied, np.eye(4))


# ---------------------------------------------------------------- the compiled ICP ([speed] mode =
# "compiled")


def _window_registrations(mini_root):
    """Real scans placed by their poses, each against the union of the scans before it (a
    window)."""
    sequence = Sequence(mini_root, "00")
    scans = [prepare_scan(sequence, i, CONFIG) for i in range(4)]
    placed = [
        transform_points(s.icp_points, np.linalg.inv(sequence.poses[0]) @ sequence.poses[i])
        for i, s in enumerate(scans)
    ]
    return [(placed[m], np.vstack(placed[:m])) for m in (1, 2, 3)]


def _assert_same_transform(mine, theirs, metres=1e-6, radians=1e-6):
    change = np.linalg.inv(theirs) @ mine
    assert np.linalg.norm(change[:3, 3]) < metres
    assert np.radians(rotation_angle_deg(change)) < radians


@pytest.mark.parametrize("iterations", [4, 30])
def test_compiled_icp_matches_open3d_on_real_scans(mini_root, iterations):
    for source, target in _window_registrations(mini_root):
        for distance in (1.0, 0.3):
            transform, fitness, rmse, fits = icp_point_to_point_compiled(
                source, target, distance, iterations
            )
            theirs = _open3d_icp(source, target, distance, iterations)
            _assert_same_transform(transform, theirs[0])
            assert fitness == pytest.approx(theirs[1], abs=1e-9) and rmse == pytest.approx(
                theirs[2], abs=1e-9
            )
            assert 1 <= fits <= iterations


def test_compiled_icp_matches_open3d_from_a_known_offset():
    target = _box_room()
    truth = make_transform(rotation_from_rotvec([0.01, -0.005, np.radians(2.0)]), [0.3, -0.2, 0.05])
    source = transform_points(_box_room(seed=1), np.linalg.inv(truth))
    for iterations in (4, 50):
        transform, fitness, _, fits = icp_point_to_point_compiled(source, target, 1.0, iterations)
        _assert_same_transform(transform, _open3d_icp(source, target, 1.0, iterations)[0])
    assert fits < 50  # converged by Open3D's rule before the limit
    np.testing.assert_allclose(transform[:3, 3], truth[:3, 3], atol=0.01)
    assert fitness > 0.95


def test_compiled_icp_stops_by_the_exact_paths_rule():
    """Its number of fits is the exact path's: the same fitness and RMSE changes end the loop."""
    target = _box_room()
    source = transform_points(
        _box_room(seed=2), make_transform(rotation_about_z(0.02), [0.2, 0.1, 0])
    )
    for iterations in (1, 2, 4, 100):
        fits = icp_point_to_point_compiled(source, target, 1.0, iterations)[3]
        exact_fits = next(
            k
            for k in range(1, iterations + 1)
            if np.array_equal(
                icp_point_to_point(source, target, 1.0, k)[0],
                icp_point_to_point(source, target, 1.0, iterations)[0],
            )
        )
        assert fits == exact_fits


def _brute_force_nearest(queries, target, bound):
    squared = ((queries[:, None, :] - target[None, :, :]) ** 2).sum(axis=2)
    index = np.argmin(squared, axis=1)  # the first of equal minima: the lower index
    best = squared[np.arange(len(queries)), index]
    return np.where(best < bound, index, -1), np.where(best < bound, best, 0.0)


@pytest.mark.parametrize("cloud", ["random", "grid", "clustered", "one_point_repeated"])
def test_compiled_nearest_point_equals_brute_force(cloud):
    rng = np.random.default_rng(7)
    if cloud == "random":
        target = rng.uniform(-5, 5, (3000, 3))
    elif cloud == "grid":  # ties everywhere: equal distances to several grid points
        axis = np.arange(-3.0, 3.5, 0.5)
        target = np.stack(np.meshgrid(axis, axis, axis), axis=-1).reshape(-1, 3)[
            rng.permutation(13**3)
        ]
    elif cloud == "clustered":  # far apart clusters, exponentially spaced: a deep, unbalanced tree
        target = np.vstack([rng.normal(size=(200, 3)) * 10.0**-k + 2.0**k for k in range(8)])
    else:
        target = np.tile([1.0, 2.0, 3.0], (40, 1))
    queries = np.vstack(
        [
            rng.uniform(-6, 6, (2000, 3)),
            target[:300] + rng.normal(size=(min(300, len(target)), 3)) * 0.05,
            target[:100],
        ]
    )
    if cloud == "grid":
        queries = np.vstack(
            [queries, np.arange(-3.25, 3.5, 0.5)[:, None].repeat(3, axis=1)]
        )  # equidistant
    tree = _build_tree(target)
    for bound in (1.0, 0.09):
        pairs = np.full(len(queries), -1, dtype=np.int64)
        fitness, rmse, count = _correspondences(queries, target, tree, bound, pairs)
        expected, squared = _brute_force_nearest(queries, target, bound)
        np.testing.assert_array_equal(pairs, expected)
        assert count == (expected >= 0).sum() and fitness == count / len(queries)
        assert rmse == pytest.approx(
            np.sqrt(squared[expected >= 0].mean()) if count else 0.0, rel=1e-12
        )
        # from the pairs held before (how ICP calls it from its second search on): the same answer
        shuffled = expected.copy()
        shuffled[::3] = rng.integers(0, len(target), len(shuffled[::3]))
        _correspondences(queries, target, tree, bound, shuffled)
        np.testing.assert_array_equal(shuffled, expected)


def test_compiled_icp_is_deterministic_and_handles_empty_clouds():
    target = _box_room()
    source = transform_points(
        _box_room(seed=3), make_transform(rotation_about_z(0.01), [0.1, 0, 0])
    )
    first = icp_point_to_point_compiled(source, target, 1.0, 10)
    assert all(
        np.array_equal(first[0], icp_point_to_point_compiled(source, target, 1.0, 10)[0])
        for _ in range(5)
    )
    for empty_source, empty_target in ((np.zeros((0, 3)), target), (source, np.zeros((0, 3)))):
        transform, fitness, rmse, fits = icp_point_to_point_compiled(
            empty_source, empty_target, 1.0, 4
        )
        np.testing.assert_array_equal(transform, np.eye(4))
        assert (fitness, rmse, fits) == (0.0, 0.0, 0)


def test_compiled_mean_displacement_equals_numpys():
    points = _box_room(seed=6) + [900.0, -300.0, 10.0]
    transform = make_transform(rotation_from_rotvec([0.001, 0.002, 0.03]), [0.1, -0.05, 0.02])
    assert mean_displacement_compiled(points, transform) == pytest.approx(
        mean_displacement(points, transform), rel=1e-12
    )
    assert mean_displacement_compiled(np.zeros((0, 3)), transform) == 0.0


def test_register_in_compiled_mode_decides_as_the_exact_path(mini_root):
    sequence = Sequence(mini_root, "00")
    scans = [prepare_scan(sequence, i, CONFIG) for i in range(4)]
    for (source, target), moving in zip(_window_registrations(mini_root), (1, 2, 3)):
        placement = np.linalg.inv(sequence.poses[0]) @ sequence.poses[moving]
        exact = register(source, target, scans[moving].points, placement, ICP, GATES, "exact")
        compiled = register(source, target, scans[moving].points, placement, ICP, GATES, "compiled")
        assert (compiled.accepted, compiled.reason) == (exact.accepted, exact.reason)
        _assert_same_transform(compiled.transform, exact.transform, 1e-9, 1e-9)
        assert compiled.displacement == pytest.approx(exact.displacement, rel=1e-12)
