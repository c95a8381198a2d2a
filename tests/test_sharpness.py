"""MME and MPV (gtrefine.core.sharpness) on hand-made clouds with known answers, against a
brute-force reference, and under rigid motions."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.spatial import cKDTree

from gtrefine.core.geometry import rotation_from_rotvec
from gtrefine.core.sharpness import (
    LOG_2PIE,
    SharpnessParams,
    neighbourhood_covariances,
    neighbourhood_moments,
    point_measures,
    sharpness,
    stack_symmetric,
    symmetric_eigenvalues,
)

SIGMA = 0.01
RADIUS = 0.5


def plane(
    rng: np.random.Generator, count: int, half: float, sigma: float, height: float = 0.0
) -> np.ndarray:
    """Uniform points on the square |x|, |y| <= half at z = height, with Gaussian thickness sigma."""
    return np.c_[rng.uniform(-half, half, (count, 2)), rng.normal(height, sigma, count)]


def interior(count: int, rng: np.random.Generator, half: float) -> np.ndarray:
    """Query points well inside the square (their balls see no edge), on z = 0."""
    return np.c_[rng.uniform(-half, half, (count, 2)), np.zeros(count)]


def test_plane_with_gaussian_thickness_gives_sigma_squared_and_the_disc_entropy():
    rng = np.random.default_rng(0)
    cloud = plane(rng, 40_000, 4.0, SIGMA)  # 625 points a m²: about 490 within 0.5 m
    params = SharpnessParams(radius=RADIUS)
    result = sharpness(cloud, params, queries=interior(2000, rng, 3.0))
    assert result.measured == result.points == 2000
    assert result.planar == 2000
    assert result.mpv == pytest.approx(SIGMA**2, rel=0.03)
    # Neighbours uniform on a disc of radius r (variance r²/4 on each in-plane axis), Gaussian
    # across.
    expected = 0.5 * (3 * LOG_2PIE + np.log((RADIUS**2 / 4) ** 2 * SIGMA**2))
    assert result.mme == pytest.approx(expected, abs=0.03)
    # Every point of the cloud as its own query: the edges change the disc, not the thickness.
    whole = sharpness(cloud, params)
    assert whole.mpv == pytest.approx(SIGMA**2, rel=0.05)


def test_doubled_plane_raises_both_measures_as_computed_by_hand():
    rng = np.random.default_rng(1)
    offset = 0.1
    single = plane(rng, 40_000, 4.0, SIGMA)
    doubled = np.r_[single, plane(rng, 40_000, 4.0, SIGMA, height=offset)]
    params = SharpnessParams(radius=RADIUS)
    queries = interior(2000, rng, 3.0)  # on the lower plane
    # The ball about a point of the lower plane holds a disc of radius r of it and one of radius
    # sqrt(r² - d²) of the upper plane: weights w and 1 - w of the mixture, w = r² / (2r² - d²).
    w = RADIUS**2 / (2 * RADIUS**2 - offset**2)
    normal = SIGMA**2 + w * (1 - w) * offset**2
    in_plane = w * RADIUS**2 / 4 + (1 - w) * (RADIUS**2 - offset**2) / 4
    result = sharpness(doubled, params, queries=queries)
    assert result.planar == 2000
    assert result.mpv == pytest.approx(normal, rel=0.03)
    assert normal == pytest.approx(SIGMA**2 + offset**2 / 4, rel=0.01)  # 26 times a single plane's
    expected_mme = 0.5 * (3 * LOG_2PIE + np.log(in_plane**2 * normal))
    assert result.mme == pytest.approx(expected_mme, abs=0.03)
    base = sharpness(single, params, queries=queries)
    assert result.mme - base.mme == pytest.approx(
        0.5 * np.log(normal / SIGMA**2) + np.log(in_plane / (RADIUS**2 / 4)), abs=0.04
    )


def brute_force(
    points: np.ndarray, queries: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    covs, counts = [], []
    for q in queries:
        near = points[np.linalg.norm(points - q, axis=1) <= radius]
        counts.append(len(near))
        covs.append(np.cov(near.T) if len(near) >= 2 else np.zeros((3, 3)))
    return np.array(covs), np.array(counts)


def test_covariances_equal_a_brute_force_reference():
    rng = np.random.default_rng(2)
    points = rng.uniform(-1, 1, (400, 3)) * [3, 3, 0.5] + [100.0, -50.0, 3.0]  # far from the origin
    for queries in (None, rng.uniform(-1, 1, (50, 3)) * [3, 3, 0.5] + [100.0, -50.0, 3.0]):
        cov, counts = neighbourhood_covariances(points, 0.6, queries)
        want_cov, want_counts = brute_force(points, points if queries is None else queries, 0.6)
        np.testing.assert_array_equal(counts, want_counts)
        np.testing.assert_allclose(cov, want_cov, atol=1e-12)


def test_measures_do_not_change_under_a_random_rigid_motion():
    rng = np.random.default_rng(3)
    cloud = np.r_[
        plane(rng, 6000, 3.0, 0.02),
        plane(rng, 6000, 3.0, 0.02)[:, [0, 2, 1]] + [0, 1.5, 1.5],
        rng.normal(0, 0.3, (2000, 3)) + [1, -1, 1],
    ]
    params = SharpnessParams(radius=0.4)
    before = sharpness(cloud, params)
    for seed in range(3):
        motion = np.random.default_rng([3, seed])
        rotation = rotation_from_rotvec(motion.normal(size=3))
        moved = cloud @ rotation.T + motion.uniform(-50, 50, 3)
        after = sharpness(moved, params)
        assert (after.measured, after.planar) == (before.measured, before.planar)
        assert after.mme == pytest.approx(before.mme, rel=1e-9)
        assert after.mpv == pytest.approx(before.mpv, rel=1e-7)


def test_lines_are_not_planar_and_sparse_points_are_not_measured():
    rng = np.random.default_rng(4)
    line = np.c_[rng.uniform(-3, 3, 3000), rng.normal(0, 0.005, (3000, 2))]
    result = sharpness(line, SharpnessParams(radius=0.3))
    assert result.measured == 3000 and result.planar == 0 and np.isnan(result.mpv)
    sparse = rng.uniform(-50, 50, (200, 3))  # about 0.00003 points per 0.3 m ball
    result = sharpness(sparse, SharpnessParams(radius=0.3))
    assert result.measured == 0 and np.isnan(result.mme) and np.isnan(result.mpv)
    empty = sharpness(np.zeros((0, 3)), SharpnessParams())
    assert empty.points == 0 and np.isnan(empty.mme)


def test_flat_neighbourhoods_have_a_finite_entropy_at_the_floor():
    grid = np.stack(np.meshgrid(np.arange(20) * 0.05, np.arange(20) * 0.05, [0.0]), -1).reshape(
        -1, 3
    )
    params = SharpnessParams(radius=0.2, eigenvalue_floor=1e-8)
    cov, counts = neighbourhood_covariances(grid, params.radius)
    entropy, variance, planar = point_measures(cov, params)
    assert (
        np.isfinite(entropy).all() and planar.all()
    )  # edges and corners (half and quarter discs) too
    np.testing.assert_allclose(variance, 1e-8)


@pytest.mark.parametrize(
    "change",
    [
        dict(radius=0.0),
        dict(min_neighbors=3),
        dict(planarity=0.0),
        dict(planarity=1.5),
        dict(min_spread=0.0),
        dict(eigenvalue_floor=0.0),
    ],
)
def test_bad_parameters_are_refused(change):
    with pytest.raises(ValueError):
        SharpnessParams(**change)


def test_closed_form_eigenvalues_equal_numpys():
    rng = np.random.default_rng(5)
    samples = rng.normal(size=(3000, 12, 3)) * rng.uniform(1e-3, 1, (3000, 1, 3))
    samples = samples @ np.linalg.qr(rng.normal(size=(3000, 3, 3)))[0]
    centred = samples - samples.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / 11
    want, got = np.linalg.eigvalsh(cov), symmetric_eigenvalues(cov)
    np.testing.assert_allclose(got / want[:, 2:], want / want[:, 2:], atol=1e-12)
    np.testing.assert_allclose(got[:, 0], want[:, 0], rtol=1e-6)  # the plane variance itself
    # Repeated eigenvalues (a ball, a disc, a line) cost the trigonometric form digits: 1e-8 of the
    # largest.
    special = np.array([np.eye(3) * 0.3, np.diag([1.0, 1.0, 1e-6]), np.diag([1.0, 1e-6, 1e-6])])
    want, got = np.linalg.eigvalsh(special), symmetric_eigenvalues(special)
    np.testing.assert_allclose(got, want, atol=1e-8)
    np.testing.assert_array_equal(symmetric_eigenvalues(np.zeros((1, 3, 3))), np.zeros((1, 3)))


def previous_covariances(points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The implementation before issue 15's speed work (balanced tree, 3x3 stack), kept as a
    reference."""
    centred = points - points.mean(axis=0)
    x, y, z = centred.T
    values = np.c_[np.ones(len(centred)), centred, x * x, x * y, x * z, y * y, y * z, z * z]
    count = len(points)
    pairs = cKDTree(centred).query_pairs(radius, output_type="ndarray")
    upper = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(count, count))
    sums = upper @ values + upper.T @ values + values
    counts = np.rint(sums[:, 0]).astype(np.int64)
    n = np.maximum(sums[:, 0], 1.0)
    mean = sums[:, 1:4] / n[:, None]
    second = sums[:, [4, 5, 6, 5, 7, 8, 6, 8, 9]].reshape(-1, 3, 3) / n[:, None, None]
    cov = (second - mean[:, :, None] * mean[:, None, :]) * (n / np.maximum(n - 1, 1))[:, None, None]
    cov[counts < 2] = 0.0
    return cov, counts


def previous_sharpness(
    points: np.ndarray, params: SharpnessParams
) -> tuple[float, float, int, int]:
    cov, counts = previous_covariances(points, params.radius)
    enough = counts >= params.min_neighbors
    entropy, variance, planar = point_measures(cov[enough], params)
    return (
        float(entropy.mean()) if len(entropy) else np.nan,
        float(variance[planar].mean()) if planar.any() else np.nan,
        int(enough.sum()),
        int(planar.sum()),
    )


def voxelized(points: np.ndarray, size: float) -> np.ndarray:
    """One point a voxel (the mean of its points), as the build's voxel grid gives."""
    _, inverse, counts = np.unique(
        np.floor(points / size).astype(np.int64), axis=0, return_inverse=True, return_counts=True
    )
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse.ravel(), points)
    return sums / counts[:, None]


def clouds_for_equality() -> dict[str, tuple[np.ndarray, float]]:
    rng = np.random.default_rng(6)
    flat = plane(rng, 6000, 2.0, 0.01)
    doubled = np.r_[flat, plane(rng, 6000, 2.0, 0.01, height=0.08)]
    street = np.r_[
        plane(rng, 20_000, 6.0, 0.02),
        plane(rng, 8000, 6.0, 0.03)[:, [0, 2, 1]] + [0, 4, 2],
        rng.normal(0, 0.6, (4000, 3)) + [2, -2, 1.5],
    ] + [350.0, -120.0, 4.0]
    # Exact binary coordinates, symmetric about 0: neighbours at exactly the radius (ties) are
    # common.
    axis = (np.arange(-8, 8) + 0.5) * 0.125
    grid = np.stack(np.meshgrid(axis, axis, axis[:6]), -1).reshape(-1, 3)
    return {
        "random": (rng.uniform(-1, 1, (3000, 3)) * [2, 2, 0.5] + [100.0, -50.0, 3.0], 0.3),
        "planar": (flat, 0.3),
        "doubled plane": (doubled, 0.3),
        "voxelized street": (voxelized(street, 0.1), 0.3),
        "not voxelized street": (street, 0.3),
        "grid with ties": (grid, 0.375),
    }


@pytest.mark.parametrize("name", list(clouds_for_equality()))
def test_moments_equal_the_previous_implementation_and_brute_force(name):
    points, radius = clouds_for_equality()[name]
    moments, counts = neighbourhood_moments(points, radius)
    want_cov, want_counts = previous_covariances(points, radius)
    np.testing.assert_array_equal(
        counts, want_counts
    )  # the same pairs, ties at the radius included
    scale = np.abs(want_cov).max()
    np.testing.assert_allclose(stack_symmetric(moments), want_cov, rtol=0, atol=1e-12 * scale)
    cov, _ = neighbourhood_covariances(points, radius)
    np.testing.assert_array_equal(cov, stack_symmetric(moments))
    sample = np.random.default_rng(7).choice(len(points), 300, replace=False)
    centred = points - points.mean(
        axis=0
    )  # the ties at the radius are decided on centred coordinates
    brute_cov, brute_counts = brute_force(centred, centred[sample], radius)
    np.testing.assert_array_equal(counts[sample], brute_counts)
    np.testing.assert_allclose(cov[sample], brute_cov, rtol=0, atol=1e-11 * scale)


@pytest.mark.parametrize("name", list(clouds_for_equality()))
def test_measures_equal_the_previous_implementation(name):
    points, radius = clouds_for_equality()[name]
    params = SharpnessParams(radius=radius)
    result = sharpness(points, params)
    mme, mpv, measured, planar = previous_sharpness(points, params)
    assert (result.measured, result.planar) == (measured, planar)
    assert result.mme == pytest.approx(mme, rel=1e-11, nan_ok=True)
    assert result.mpv == pytest.approx(mpv, rel=1e-9, nan_ok=True)


def test_eigenvalues_of_the_six_entries_equal_those_of_the_3x3_stack():
    rng = np.random.default_rng(8)
    samples = rng.normal(size=(500, 12, 3)) * rng.uniform(1e-3, 1, (500, 1, 3))
    centred = samples - samples.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred) / 11
    moments = cov[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    np.testing.assert_array_equal(stack_symmetric(moments), cov)
    np.testing.assert_array_equal(symmetric_eigenvalues(moments), symmetric_eigenvalues(cov))
