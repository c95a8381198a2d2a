"""Trajectory errors of estimated poses against reference poses, as the field reports them.

Both inputs are (N, 4, 4) poses of the same N scans in one frame (metres, degrees):

- ATE: absolute trajectory error after the rigid (SE(3), no scale) Umeyama alignment of the
  estimate's positions onto the reference's, by evo (``evo.core``, the tool behind ``evo_ape
  --align``): the distance of each aligned position from its reference position (on a straight
  reference, where that alignment is undefined, after aligning the first poses);
- RPE: relative pose error over ``delta`` frames by evo (``evo_rpe --delta N --delta_unit f``,
  consecutive pairs): the translation (m) and rotation (degrees) of
  ``inv(inv(Q_i) Q_j) inv(P_i) P_j`` for j = i + delta; no alignment needed;
- KITTI's relative translation (and rotation) error, as the KITTI odometry devkit
  (``evaluate_odometry.cpp``) defines it: every 10th frame starts segments of 100, 200, ..., 800 m
  of the reference's path; a segment ends at the first frame whose reference path length from
  the start exceeds the segment's length; its error is the translation (rotation) of
  ``inv(inv(P_s) P_e) inv(Q_s) Q_e`` divided by the segment's nominal length, averaged over all
  segments of all lengths (translation in %, rotation in degrees per 100 m). A trajectory
  shorter than 100 m has no segment (None).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)  # m, the devkit's
KITTI_STEP = 10  # frames between segment starts, the devkit's


@dataclass(frozen=True)
class Errors:
    """Statistics of one error over the poses or pairs measured."""

    rmse: float
    mean: float
    median: float
    max: float
    count: int

    @staticmethod
    def of(values: np.ndarray) -> Errors:
        values = np.asarray(values, dtype=float)
        if not len(values):
            nan = float("nan")
            return Errors(nan, nan, nan, nan, 0)
        return Errors(
            float(np.sqrt(np.mean(values**2))),
            float(values.mean()),
            float(np.median(values)),
            float(values.max()),
            len(values),
        )


@dataclass(frozen=True)
class KittiError:
    translation_pct: float  # mean translation error over the segments, % of the segment length
    rotation_deg_per_100m: float
    segments: int
    lengths_m: tuple[float, ...]  # the segment lengths that had at least one segment


def _check(reference: np.ndarray, estimate: np.ndarray) -> None:
    if reference.shape != estimate.shape or reference.shape[1:] != (4, 4):
        raise ValueError(
            f"poses of shapes {reference.shape} and {estimate.shape}: need two (N, 4, 4) arrays"
        )
    if len(reference) < 2:
        raise ValueError("a trajectory error needs at least two poses")


def _paths(reference: np.ndarray, estimate: np.ndarray):
    from evo.core.trajectory import PosePath3D

    return PosePath3D(poses_se3=list(reference)), PosePath3D(poses_se3=list(estimate))


def ate(reference: np.ndarray, estimate: np.ndarray) -> tuple[Errors, np.ndarray, bool]:
    """(statistics, (N,) per-pose distances in m, aligned) of the rigidly aligned estimate, by
    evo. Where the reference's positions leave the alignment undefined (a straight line: any
    rotation about it fits), the estimate's first pose is put on the reference's first pose
    instead (evo's ``--align_origin``) and ``aligned`` is False."""
    from evo.core import metrics
    from evo.core.geometry import GeometryException

    _check(reference, estimate)
    ref, est = _paths(reference, estimate)
    try:
        est.align(ref, correct_scale=False)
        aligned = True
    except GeometryException:
        est.align_origin(ref)
        aligned = False
    metric = metrics.APE(metrics.PoseRelation.translation_part)
    metric.process_data((ref, est))
    return Errors.of(metric.error), np.asarray(metric.error, dtype=float), aligned


def rpe(reference: np.ndarray, estimate: np.ndarray, delta: int) -> tuple[Errors, Errors]:
    """(translation in m, rotation in degrees) statistics over consecutive pairs ``delta`` frames
    apart, by evo; empty statistics where the trajectory is not longer than ``delta``.

    The rotation angles are those of evo's error poses, taken in one batch (evo's own
    ``rotation_angle_deg`` does the same per pair, at about 3 ms each: 15 s for 4,661 poses)."""
    from evo.core import metrics
    from evo.core.units import Unit
    from scipy.spatial.transform import Rotation

    _check(reference, estimate)
    if delta >= len(reference):
        return Errors.of(np.zeros(0)), Errors.of(np.zeros(0))
    ref, est = _paths(reference, estimate)
    metric = metrics.RPE(metrics.PoseRelation.translation_part, delta, Unit.frames)
    metric.process_data((ref, est))
    rotations = np.asarray(metric.E)[:, :3, :3]
    angles = np.degrees(Rotation.from_matrix(rotations).magnitude())
    return Errors.of(metric.error), Errors.of(angles)


def path_distances(poses: np.ndarray) -> np.ndarray:
    """(N,) path length from the first pose to each pose, in m (devkit: trajectoryDistances)."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _rotation_angle(rotations: np.ndarray) -> np.ndarray:
    """(K,) angles in radians of (K, 3, 3) rotations, as the devkit's rotationError."""
    cosine = 0.5 * (np.trace(rotations, axis1=1, axis2=2) - 1.0)
    return np.arccos(np.clip(cosine, -1.0, 1.0))


def kitti_error(
    reference: np.ndarray, estimate: np.ndarray, lengths: tuple[float, ...] = KITTI_LENGTHS
) -> KittiError | None:
    """KITTI's relative translation and rotation error (module docstring); None under 100 m."""
    _check(reference, estimate)
    distances = path_distances(reference)
    starts, ends, nominal = [], [], []
    for first in range(0, len(reference), KITTI_STEP):
        for length in lengths:
            last = int(np.searchsorted(distances, distances[first] + length, side="right"))
            if last < len(reference):
                starts.append(first)
                ends.append(last)
                nominal.append(length)
    if not starts:
        return None
    first, last, nominal = np.array(starts), np.array(ends), np.array(nominal)
    delta_ref = np.linalg.inv(reference[first]) @ reference[last]
    delta_est = np.linalg.inv(estimate[first]) @ estimate[last]
    error = np.linalg.inv(delta_est) @ delta_ref
    translation = np.linalg.norm(error[:, :3, 3], axis=1) / nominal
    rotation = _rotation_angle(error[:, :3, :3]) / nominal
    return KittiError(
        float(100.0 * translation.mean()),
        float(np.degrees(rotation.mean()) * 100.0),
        len(first),
        tuple(sorted({float(n) for n in nominal})),
    )
