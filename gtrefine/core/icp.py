"""Point-to-point ICP of a placed scan against its rolling reference, and the gates on the
result."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from gtrefine.config import GateConfig, IcpConfig
from gtrefine.core.geometry import (
    mean_displacement,
    rotation_angle_deg,
    transform_points,
    translation_norm,
)
from gtrefine.core.icp_compiled import icp_point_to_point_compiled, mean_displacement_compiled
from gtrefine.core.nearest import NearestInReach, NearestInReachFast

REASONS = ("ok", "motion", "displacement", "no_reference", "too_few_points", "no_correspondences")


@dataclass(frozen=True)
class IcpDecision:
    """One ICP run and what the gates made of it. ``transform`` is the world-frame correction ICP
    found (identity where ICP did not run); it is applied only where ``accepted``."""

    transform: np.ndarray
    fitness: float
    inlier_rmse: float
    translation: float
    rotation_deg: float
    displacement: float
    accepted: bool
    reason: str

    @property
    def applied(self) -> np.ndarray:
        return self.transform if self.accepted else np.eye(4)


@dataclass(frozen=True)
class ScanDecision:
    """One scan of a window and what its registration against the rolling reference decided."""

    scan: int
    source_points: int
    reference_points: int
    decision: IcpDecision


def not_registered(reason: str) -> IcpDecision:
    return IcpDecision(np.eye(4), 0.0, 0.0, 0.0, 0.0, 0.0, False, reason)


def _rigid_fit(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least-squares rigid transform mapping source onto target (Kabsch/Umeyama without scale)."""
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    covariance = np.einsum("ni,nj->ij", source - source_mean, target - target_mean)
    u, _, vt = np.linalg.svd(covariance)
    reflection = np.eye(3)
    reflection[2, 2] = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ reflection @ u.T
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = target_mean - rotation @ source_mean
    return transform


def icp_point_to_point(
    source: np.ndarray,
    target: np.ndarray,
    max_correspondence: float,
    max_iterations: int,
    target_tree: cKDTree | None = None,
    fast: bool = False,
) -> tuple[np.ndarray, float, float]:
    """Point-to-point ICP from the identity: (transform, fitness, inlier RMSE).

    The algorithm of Open3D's ``registration_icp`` with ``TransformationEstimationPointToPoint``
    (nearest neighbour within ``max_correspondence``, rigid fit, stop after ``max_iterations`` or
    when fitness and RMSE change by less than 1e-6), which it matches to 1e-13 (tested). Written
    here because Open3D's multi-threaded correspondence search makes its result differ in the
    last bits from run to run, and a build must give the same bytes every time.

    Correspondences come from ``target_tree`` (a ``cKDTree`` of ``target``) where given, else from
    ``NearestInReach``, which returns exactly what ``cKDTree`` would, faster; with ``fast`` (the
    opt-in fast mode) from ``NearestInReachFast``, which may settle ties another way.
    """
    if target_tree is not None:

        def nearest(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return target_tree.query(points, k=1, distance_upper_bound=max_correspondence)
    else:
        nearest = (NearestInReachFast if fast else NearestInReach)(target, max_correspondence).query

    def correspondences(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
        distance, index = nearest(points)
        inlier = np.isfinite(distance)
        count = int(inlier.sum())
        rmse = float(np.sqrt(np.mean(distance[inlier] ** 2))) if count else 0.0
        return inlier, index, count / len(points), rmse

    transform = np.eye(4)
    inlier, index, fitness, rmse = correspondences(source)
    moved = transform_points(source, transform)
    for _ in range(max_iterations):
        if not inlier.any():
            break
        transform = _rigid_fit(moved[inlier], target[index[inlier]]) @ transform
        previous = (fitness, rmse)
        moved = transform_points(source, transform)  # reused by the next iteration's fit
        inlier, index, fitness, rmse = correspondences(moved)
        if abs(previous[0] - fitness) < 1e-6 and abs(previous[1] - rmse) < 1e-6:
            break
    return transform, fitness, rmse


def gate(
    transform: np.ndarray, placed_points: np.ndarray, gates: GateConfig, compiled: bool = False
) -> tuple[bool, str, float, float, float]:
    """Applies the motion gate, then the displacement gate: (accepted, reason, t, r, delta).

    Motion: rejected if the translation exceeds ``gates.max_translation`` or the rotation
    ``gates.max_rotation_deg``. Displacement: accepted only if the mean per-point displacement of
    the placed scan is below ``gates.max_displacement`` (``compiled``: the same mean from one
    compiled loop, equal in all but the last bits).
    """
    translation = translation_norm(transform)
    rotation = rotation_angle_deg(transform)
    mean = mean_displacement_compiled if compiled else mean_displacement
    displacement = mean(placed_points, transform)
    if translation > gates.max_translation or rotation > gates.max_rotation_deg:
        return False, "motion", translation, rotation, displacement
    if not displacement < gates.max_displacement:
        return False, "displacement", translation, rotation, displacement
    return True, "ok", translation, rotation, displacement


def register(
    source: np.ndarray,
    reference: np.ndarray,
    scan_points: np.ndarray,
    placement: np.ndarray,
    icp: IcpConfig,
    gates: GateConfig,
    mode: str = "exact",
) -> IcpDecision:
    """ICP of ``source`` (the placed scan, downsampled) against ``reference``, then the gates.

    ``placement`` maps the scan's LiDAR frame into the frame of ``source`` and ``reference``, and
    ``scan_points`` is the full scan in its LiDAR frame. The gates judge the correction expressed
    in the scan's own frame: its translation is the move of the sensor origin, independent of
    where the registration frame's origin lies; the mean displacement is frame independent.
    ``mode`` is ``[speed] mode``: "exact" (``icp_point_to_point``, the bits of issue 14), "fast"
    (the same with ``NearestInReachFast``'s correspondences) or "compiled" (ICP in one compiled
    call, ``icp_point_to_point_compiled``, and the displacement gate's mean in one compiled loop).
    """
    if len(source) < gates.min_points or len(reference) < gates.min_points:
        return not_registered("too_few_points")
    compiled = mode == "compiled"
    if compiled:
        correction, fitness, rmse, _ = icp_point_to_point_compiled(
            source, reference, icp.max_correspondence, icp.max_iterations
        )
    else:
        correction, fitness, rmse = icp_point_to_point(
            source, reference, icp.max_correspondence, icp.max_iterations, fast=mode == "fast"
        )
    if (
        fitness == 0.0
    ):  # no point of the source within reach of the reference: nothing was registered
        return not_registered("no_correspondences")
    local = np.linalg.inv(placement) @ correction @ placement
    accepted, reason, translation, rotation, displacement = gate(
        local, scan_points, gates, compiled
    )
    return IcpDecision(
        correction, fitness, rmse, translation, rotation, displacement, accepted, reason
    )
