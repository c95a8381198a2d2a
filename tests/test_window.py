from __future__ import annotations

import numpy as np
import pytest

from gtrefine.config import GtConfig
from gtrefine.filters import frustum_mask
from gtrefine.geometry import transform_points
from gtrefine.kitti import Sequence
from gtrefine.preprocess import ScanCache
from gtrefine.window import build_anchor, window_indices


def test_window_is_clipped_at_the_sequence_ends():
    assert window_indices(0, 100, 17) == range(0, 18)
    assert window_indices(50, 100, 17) == range(33, 68)
    assert window_indices(99, 100, 17) == range(82, 100)
    assert len(window_indices(50, 100, 17)) == 35


@pytest.fixture(scope="module")
def sequence(mini_root):
    return Sequence(mini_root, "00")


def _build(sequence, anchor, config, cache=None):
    cache = cache or ScanCache(sequence, config)
    return build_anchor(anchor, cache.window(window_indices(anchor, len(sequence), config.half_window)), sequence.poses, config)


@pytest.mark.parametrize("variant", ["v1", "v2"])
def test_real_scans_give_cropped_gt_inside_the_window_frustums(sequence, variant):
    config = GtConfig(variant=variant)
    projection = sequence.calib.lidar_to_image
    for anchor in range(len(sequence)):
        result = _build(sequence, anchor, config)
        points = result.points
        assert points.dtype == np.float32 and len(points) > 5000
        assert np.linalg.norm(points, axis=1).max() <= config.anchor_crop_radius
        seen = np.zeros(len(points), dtype=bool)
        for placement in result.placements.values():
            seen |= frustum_mask(transform_points(points, np.linalg.inv(placement)), projection, *sequence.image_size)
        assert seen.all()
        # The anchor's own returns dominate what is ahead of its camera.
        assert frustum_mask(points, projection, *sequence.image_size).mean() > 0.5


def test_v1_is_pose_only_and_v2_logs_every_scan(sequence):
    v1 = _build(sequence, 3, GtConfig(variant="v1"))
    assert v1.decisions == []
    for index, placement in v1.placements.items():
        np.testing.assert_allclose(placement, np.linalg.inv(sequence.poses[3]) @ sequence.poses[index], atol=1e-12)
    v2 = _build(sequence, 3, GtConfig())
    assert [d.scan for d in v2.decisions] == list(range(6))
    assert v2.decisions[0].decision.reason == "no_reference"
    for item in v2.decisions:
        decision = item.decision
        expected = decision.transform @ np.linalg.inv(sequence.poses[3]) @ sequence.poses[item.scan]
        if not decision.accepted:
            expected = np.linalg.inv(sequence.poses[3]) @ sequence.poses[item.scan]
        np.testing.assert_allclose(v2.placements[item.scan], expected, atol=1e-12)


def test_paper_icp_corrections_on_good_real_poses_stay_within_the_gates(sequence):
    """The sample's poses agree with the scans to about 1 cm. What the paper's ICP makes of them:
    every accepted correction stays under the gates, yet they reach 0.06-0.15 m: point-to-point
    bias, not pose error (docs/gtrefine.md). Point-to-point ICP run to convergence on full 360°
    scans with fine clouds finds corrections of a few centimetres (they accumulate along the
    rolling reference)."""
    paper = _build(sequence, 3, GtConfig())
    for item in paper.decisions[1:]:
        decision = item.decision
        if decision.accepted:
            assert decision.displacement < 0.15 and decision.translation <= 0.5 and decision.rotation_deg <= 5
    converged = _build(sequence, 3, GtConfig(
        icp_max_iterations=100, icp_voxel=0.1, icp_max_correspondence=0.3, use_frustum=False, scan_crop_radius=30.0,
    ))
    assert all(item.decision.accepted for item in converged.decisions[1:])
    assert max(item.decision.displacement for item in converged.decisions[1:]) < 0.08


def test_result_does_not_depend_on_what_the_worker_built_before(sequence):
    config = GtConfig()
    cache = ScanCache(sequence, config)
    for anchor in range(3):
        _build(sequence, anchor, config, cache)
    after_others = _build(sequence, 3, config, cache)
    alone = _build(sequence, 3, config)
    assert after_others.points.tobytes() == alone.points.tobytes()


def test_refined_anchor_frame_differs_only_by_the_anchors_own_correction(sequence):
    pose = _build(sequence, 0, GtConfig(anchor_frame="pose"))
    refined = _build(sequence, 0, GtConfig(anchor_frame="refined"))
    # Anchor 0 opens its window, so it is never moved: both frames coincide.
    assert pose.points.tobytes() == refined.points.tobytes()
    moved = _build(sequence, 3, GtConfig(anchor_frame="refined"))
    correction = moved.placements[3]
    assert not np.allclose(correction, np.eye(4))
