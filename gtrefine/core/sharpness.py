"""No-reference sharpness of a point cloud: mean map entropy (MME) and mean plane variance (MPV).

For every query point p, the covariance Σ of the cloud's points within ``radius`` of p (p itself
included, unbiased estimate: divided by n - 1) describes how thick the surface is there:

- entropy h(p) = ½ ln det(2πe Σ), the differential entropy of a Gaussian of that covariance
  (nats); MME is its mean over the points with at least ``min_neighbors`` points within the radius;
- plane variance v(p) = λ₃, the smallest eigenvalue of Σ (m²); MPV is its mean over the points
  whose neighbourhood is planar: λ₃ ≤ ``planarity`` · λ₂ and λ₂ ≥ ``min_spread`` · λ₁
  (eigenvalues λ₁ ≥ λ₂ ≥ λ₃), i.e. flat, and spread in two directions rather than along a line
  (a half disc, at the edge of a surface, has λ₂ / λ₁ = 0.28; a scan ring far less).

A plane of Gaussian thickness σ gives v ≈ σ²; a plane doubled at a distance d gives about
σ² + d²/4 (the exact value for a ball of radius r: σ² + w(1 - w) d² with w = r² / (2r² - d²)).
Doubled walls and ghost surfaces raise both measures. Eigenvalues are floored at
``eigenvalue_floor`` so that a perfectly flat neighbourhood has a finite entropy.

One KD-tree pair query gives every (point, neighbour) pair; the covariances are summed through a
sparse matrix product (no Python loop over points). Pure numpy and scipy:
no configuration object, no file I/O. Speed and what was tried: docs/quality.md, "Speed".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

LOG_2PIE = float(np.log(2.0 * np.pi * np.e))


@dataclass(frozen=True)
class SharpnessParams:
    """Settings of the neighbourhoods: radius (m), minimum points within it (the point included),
    the two eigenvalue ratios of MPV's planarity test and the eigenvalue floor (m²)."""

    radius: float = 0.5
    min_neighbors: int = 10
    planarity: float = 0.5
    min_spread: float = 0.1
    eigenvalue_floor: float = 1e-10

    def __post_init__(self) -> None:
        if not self.radius > 0:
            raise ValueError(f"radius = {self.radius}: must be > 0")
        if self.min_neighbors < 4:
            raise ValueError(
                f"min_neighbors = {self.min_neighbors}: must be >= 4 (a 3D covariance needs 4 "
                "points)"
            )
        if not 0 < self.planarity <= 1:
            raise ValueError(f"planarity = {self.planarity}: must be in (0, 1]")
        if not 0 < self.min_spread <= 1:
            raise ValueError(f"min_spread = {self.min_spread}: must be in (0, 1]")
        if not self.eigenvalue_floor > 0:
            raise ValueError(f"eigenvalue_floor = {self.eigenvalue_floor}: must be > 0")


@dataclass(frozen=True)
class Sharpness:
    """MME (nats) and MPV (m²) of a cloud, with how many query points each averages over."""

    mme: float
    mpv: float
    points: int  # query points
    measured: int  # with at least min_neighbors points within the radius (MME's points)
    planar: int  # of those, planar (MPV's points)

    @property
    def planar_share(self) -> float:
        return self.planar / self.measured if self.measured else float("nan")


# The six distinct entries of a symmetric 3x3 matrix, in the order of the sums' columns 4-9.
PAIRS6 = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def _indices(index: np.ndarray, size: int) -> np.ndarray:
    return np.ascontiguousarray(index, dtype=np.int32 if size < 2**31 - 1 else np.int64)


def neighbourhood_moments(
    points: np.ndarray, radius: float, queries: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(M, 6) covariances (entries xx, xy, xz, yy, yz, zz) of the points within ``radius`` of each
    query point and (M,) counts; see ``neighbourhood_covariances``, which stacks them as 3x3.

    The KD-tree is built unbalanced and uncompacted (``balanced_tree=False, compact_nodes=False``):
    the same pairs (the test is the squared distance <= radius², either way), faster to build; the
    pairs come in another order, so the sums differ from a balanced tree's in the last bits only.
    Each entry is (Σ ab / n - (Σ a / n)(Σ b / n)) · n / (n - 1), computed on six columns only
    (the 3x3 stack repeated three of them).
    """
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    centre = points.mean(axis=0) if len(points) else np.zeros(3)
    centred = points - centre
    values = np.empty((len(centred), 10))
    values[:, 0] = 1.0
    values[:, 1:4] = centred
    for column, (a, b) in enumerate(PAIRS6, start=4):
        np.multiply(centred[:, a], centred[:, b], out=values[:, column])
    tree = cKDTree(centred, balanced_tree=False, compact_nodes=False)
    if queries is None:
        count = len(points)
        pairs = tree.query_pairs(radius, output_type="ndarray")  # i < j, each unordered pair once
        # 32-bit indices, contiguous: scipy then neither copies nor scans them to pick an index
        # type.
        first, second = _indices(pairs[:, 0], count), _indices(pairs[:, 1], count)
        upper = sp.coo_matrix((np.ones(len(pairs)), (first, second)), shape=(count, count))
        sums = upper @ values + upper.T @ values + values  # + values: the point itself
    else:
        queries = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3) - centre
        count = len(queries)
        found = cKDTree(queries).sparse_distance_matrix(tree, radius, output_type="ndarray")
        near = sp.coo_matrix(
            (np.ones(len(found)), (_indices(found["i"], count), _indices(found["j"], len(points)))),
            shape=(count, len(points)),
        )
        sums = near @ values
    counts = np.rint(sums[:, 0]).astype(np.int64)
    n = np.maximum(sums[:, 0], 1.0)
    mean = sums[:, 1:4] / n[:, None]
    scale = n / np.maximum(n - 1, 1)
    moments = np.empty((count, 6))
    for column, (a, b) in enumerate(PAIRS6):
        moments[:, column] = (sums[:, 4 + column] / n - mean[:, a] * mean[:, b]) * scale
    moments[counts < 2] = 0.0
    return moments, counts


def neighbourhood_covariances(
    points: np.ndarray, radius: float, queries: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3, 3) covariances of the points within ``radius`` of each query point and (M,) counts.

    ``queries`` defaults to ``points`` themselves (each point is then its own neighbour). Counts
    below 2 give a zero covariance. The pairs form a sparse 0/1 matrix A (query x point); the
    sums of 1, p and p pᵀ over each neighbourhood are A times those per-point values, in float64
    on coordinates centred on the cloud's mean.
    """
    moments, counts = neighbourhood_moments(points, radius, queries)
    return stack_symmetric(moments), counts


def stack_symmetric(moments: np.ndarray) -> np.ndarray:
    """(M, 3, 3) symmetric matrices from their (M, 6) entries xx, xy, xz, yy, yz, zz."""
    return moments[:, [0, 1, 2, 1, 3, 4, 2, 4, 5]].reshape(-1, 3, 3)


def symmetric_eigenvalues(cov: np.ndarray) -> np.ndarray:
    """(M, 3) eigenvalues, ascending, of (M, 3, 3) symmetric matrices, or of their (M, 6) entries
    xx, xy, xz, yy, yz, zz, in closed form (the trigonometric solution of the characteristic
    cubic): 5-7x faster than ``np.linalg.eigvalsh`` on 3x3 stacks, equal to it within about 1e-14
    of the largest eigenvalue, 1e-8 where two eigenvalues coincide (a line's two small ones;
    tested)."""
    if cov.ndim == 2:
        a00, a01, a02, a11, a12, a22 = cov.T
    else:
        a00, a11, a22 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
        a01, a02, a12 = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    q = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    safe = np.where(p > 0, p, 1.0)
    det = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    ) / safe**3
    phi = np.arccos(np.clip(det / 2, -1.0, 1.0)) / 3
    largest = q + 2 * p * np.cos(phi)
    smallest = q + 2 * p * np.cos(phi + 2 * np.pi / 3)
    middle = 3 * q - largest - smallest
    return np.stack([smallest, np.clip(middle, smallest, largest), largest], axis=1)


def point_measures(
    cov: np.ndarray, params: SharpnessParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-point entropy (nats), plane variance (m²) and planarity flag from (M, 3, 3) covariances
    or their (M, 6) entries."""
    eig = symmetric_eigenvalues(cov) if len(cov) else np.zeros((0, 3))  # ascending: λ₃, λ₂, λ₁
    eig = np.maximum(eig, params.eigenvalue_floor)
    entropy = 0.5 * (3 * LOG_2PIE + np.log(eig).sum(axis=1))
    planar = (eig[:, 0] <= params.planarity * eig[:, 1]) & (
        eig[:, 1] >= params.min_spread * eig[:, 2]
    )
    return entropy, eig[:, 0], planar


def sharpness(
    points: np.ndarray,
    params: SharpnessParams = SharpnessParams(),
    queries: np.ndarray | None = None,
) -> Sharpness:
    """MME and MPV of ``points`` (N, 3), measured at ``queries`` (default: every point).

    NaN where no query point has ``min_neighbors`` points within the radius (MME) or none of
    those is planar (MPV).
    """
    moments, counts = neighbourhood_moments(points, params.radius, queries)
    enough = counts >= params.min_neighbors
    entropy, variance, planar = point_measures(moments[enough], params)
    return Sharpness(
        mme=float(entropy.mean()) if len(entropy) else float("nan"),
        mpv=float(variance[planar].mean()) if planar.any() else float("nan"),
        points=len(counts),
        measured=int(enough.sum()),
        planar=int(planar.sum()),
    )
