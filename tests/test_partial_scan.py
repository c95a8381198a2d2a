from __future__ import annotations

import numpy as np

from cdmodels.teacher.partial_scan import ScanConfig, prepare_partial_scan, sequence_partial_scan
from gtrefine.datasets.semantickitti import Sequence


def _brute_force(raw: np.ndarray, labels: np.ndarray | None, low: float, high: float) -> np.ndarray:
    distance = np.linalg.norm(raw[:, :3].astype(np.float64), axis=1)
    keep = (distance >= low) & (distance <= high)
    if labels is not None:
        keep &= ~np.isin(labels & 0xFFFF, np.arange(252, 260))
    return raw[keep, :3]


def test_the_partial_scan_drops_the_ego_car_far_points_and_moving_classes(teacher_data):
    sequence = Sequence(teacher_data / "kitti", "00", require_poses=False)
    raw = sequence.scan(1)
    labels = sequence.labels(1, len(raw))
    kept = sequence_partial_scan(sequence, 1)
    np.testing.assert_array_equal(kept, _brute_force(raw, labels, 3.5, 20.0))
    assert kept.dtype == np.float32 and kept.shape[1] == 3
    # The crop is a 3D sphere, as gtrefine's targets: the points 15-18 m ahead and 14 m up
    # (20.5-22.8 m away) go.
    far = raw[:, 2] > 13
    assert (
        far.any()
        and (np.hypot(raw[far, 0], raw[far, 1]) < 20).all()
        and not (kept[:, 2] > 13).any()
    )
    # A user's scan has no labels: the moving object stays, everything else is filtered the same
    # way.
    user = prepare_partial_scan(raw, None)
    np.testing.assert_array_equal(user, _brute_force(raw, None, 3.5, 20.0))
    assert len(user) > len(kept)
    wide = prepare_partial_scan(
        raw, labels, ScanConfig(min_range=1.0, max_range=30.0, drop_moving=False)
    )
    np.testing.assert_array_equal(wide, _brute_force(raw, None, 1.0, 30.0))
