from __future__ import annotations

import numpy as np
import pytest

from gtrefine.config import GtConfig, IcpConfig, ScanConfig, WindowConfig
from gtrefine.core.filters import frustum_mask
from gtrefine.core.geometry import transform_points
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.pipeline.preprocess import ScanCache
from gtrefine.pipeline.window import build_anchor, window_indices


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
    return build_anchor(anchor, cache.window(window_indices(anchor, len(sequence), config.window.half_window)), sequence.poses, config)


@pytest.mark.parametrize("variant", ["v1", "v2"])
def test_real_scans_give_cropped_gt_inside_the_window_frustums(sequence, variant):
    config = GtConfig(variant=variant)
    projection = sequence.calib.lidar_to_image
    for anchor in range(len(sequence)):
        result = _build(sequence, anchor, config)
        points = result.points
        assert points.dtype == np.float32 and len(points) > 5000
        assert np.linalg.norm(points, axis=1).max() <= config.window.crop_radius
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
    converged = _build(sequence, 3, GtConfig(icp=IcpConfig(max_iterations=100, voxel=0.1, max_correspondence=0.3), scan=ScanConfig(use_frustum=False, crop_radius=30.0)))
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
    pose = _build(sequence, 0, GtConfig(window=WindowConfig(anchor_frame="pose")))
    refined = _build(sequence, 0, GtConfig(window=WindowConfig(anchor_frame="refined")))
    # Anchor 0 opens its window, so it is never moved: both frames coincide.
    assert pose.points.tobytes() == refined.points.tobytes()
    moved = _build(sequence, 3, GtConfig(window=WindowConfig(anchor_frame="refined")))
    correction = moved.placements[3]
    assert not np.allclose(correction, np.eye(4))


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory):
    """Exact poses except scan 4 (off by 0.10 m) and scan 7 (off by 0.5 degrees of yaw)."""
    from gtrefine.core.geometry import make_transform, rotation_from_rotvec
    from gtrefine.datasets.semantickitti import lidar_to_camera_poses, write_camera_poses
    from gtrefine.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("perturbed")
    path = synthesize(root, "00", frames=10, seed=3, config=SynthConfig(drift=0.0, azimuth_steps=1000))
    truth = Sequence(root, "00").poses
    offsets = {4: make_transform(translation=[0.07, -0.07, 0.0]), 7: make_transform(rotation_from_rotvec([0, 0, np.radians(0.5)]))}
    written = truth.copy()
    for index, offset in offsets.items():
        written[index] = truth[index] @ offset
    write_camera_poses(path / "poses.txt", lidar_to_camera_poses(written, Sequence(root, "00").calib.Tr))
    return Sequence(root, "00"), truth


def _placement_errors(sequence, truth, config, anchor=5):
    cache = ScanCache(sequence, config)
    result = build_anchor(anchor, cache.window(window_indices(anchor, len(sequence), config.window.half_window)), sequence.poses, config)
    before, after = {}, {}
    for index, placement in result.placements.items():
        points = cache.get(index).points
        true_place = transform_points(points, np.linalg.inv(truth[anchor]) @ truth[index])
        pose_place = transform_points(points, np.linalg.inv(sequence.poses[anchor]) @ sequence.poses[index])
        before[index] = np.linalg.norm(pose_place - true_place, axis=1).mean()
        after[index] = np.linalg.norm(transform_points(points, placement) - true_place, axis=1).mean()
    return before, after, result


@pytest.mark.slow
def test_converging_icp_corrects_known_pose_offsets(perturbed):
    sequence, truth = perturbed
    converging = GtConfig(window=WindowConfig(half_window=3), icp=IcpConfig(reference_scans=6, voxel=0.1, max_correspondence=0.3, max_iterations=50), scan=ScanConfig(use_frustum=False, crop_radius=25.0))
    before, after, result = _placement_errors(sequence, truth, converging)
    assert before[4] > 0.09 and before[7] > 0.08
    assert after[4] < 0.03 and after[7] < 0.03
    assert all(after[i] < 0.03 for i in before)  # the exact scans stay (nearly) where they were
    assert all(item.decision.accepted for item in result.decisions[1:])


@pytest.mark.slow
def test_paper_icp_on_known_offsets_stays_within_what_the_gates_allow(perturbed):
    """Record of what the paper's settings do here: they do not correct the offsets reliably,
    and they move exact scans; but no scan moves by more than the displacement gate allows."""
    sequence, truth = perturbed
    config = GtConfig(window=WindowConfig(half_window=3))
    before, after, result = _placement_errors(sequence, truth, config)
    for item in result.decisions:
        if not item.decision.accepted:
            assert after[item.scan] == pytest.approx(before[item.scan], abs=1e-9)
        assert after[item.scan] <= before[item.scan] + config.gates.max_displacement


def _accumulate_before_issue_14(anchor, scans, placements, window, filters):
    """accumulate as it was before issue 14: merge, then crop (the filters after it are tested against
    their own earlier versions in test_filters.py)."""
    from gtrefine.core.filters import range_mask, remove_outliers, voxel_downsample

    output_frame = np.eye(4) if window.anchor_frame == "pose" else placements[anchor]
    to_output = np.linalg.inv(output_frame)
    cloud = np.concatenate([transform_points(scans[j].points, to_output @ placements[j]) for j in sorted(scans)])
    cloud = cloud[range_mask(cloud, 0.0, window.crop_radius)]
    cloud = voxel_downsample(cloud, filters.voxel_size)
    cloud = cloud[remove_outliers(cloud, filters.sor_neighbors, filters.sor_std_ratio, filters.ror_min_points,
                                  filters.ror_radius)]
    return cloud.astype(np.float32)


@pytest.mark.parametrize("anchor_frame, crop_radius", [("pose", 20.0), ("refined", 8.0)])
def test_accumulate_equals_the_version_it_replaced(sequence, anchor_frame, crop_radius):
    from gtrefine.pipeline.window import accumulate, place_window

    config = GtConfig(variant="v2", window=WindowConfig(anchor_frame=anchor_frame, crop_radius=crop_radius))
    scans = ScanCache(sequence, config).window(window_indices(3, len(sequence), config.window.half_window))
    placements, _ = place_window(3, scans, sequence.poses, config)
    mine = accumulate(3, scans, placements, config.window, config.filters)
    before = _accumulate_before_issue_14(3, scans, placements, config.window, config.filters)
    assert mine.tobytes() == before.tobytes() and mine.shape == before.shape
