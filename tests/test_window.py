from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from gtrefine.config import FilterConfig, GtConfig, IcpConfig, ScanConfig, SpeedConfig, WindowConfig
from gtrefine.core.filters import frustum_mask
from gtrefine.core.geometry import transform_points
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.pipeline.preprocess import ScanCache
from gtrefine.pipeline.window import build_anchor, place_window, window_indices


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
    return build_anchor(
        anchor,
        cache.window(window_indices(anchor, len(sequence), config.window.half_window)),
        sequence.poses,
        config,
    )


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
            seen |= frustum_mask(
                transform_points(points, np.linalg.inv(placement)), projection, *sequence.image_size
            )
        assert seen.all()
        # The anchor's own returns dominate what is ahead of its camera.
        assert frustum_mask(points, projection, *sequence.image_size).mean() > 0.5


def test_v1_is_pose_only_and_v2_logs_every_scan(sequence):
    v1 = _build(sequence, 3, GtConfig(variant="v1"))
    assert v1.decisions == []
    for index, placement in v1.placements.items():
        np.testing.assert_allclose(
            placement, np.linalg.inv(sequence.poses[3]) @ sequence.poses[index], atol=1e-12
        )
    v2 = _build(sequence, 3, GtConfig())
    assert [d.scan for d in v2.decisions] == list(range(6))
    assert v2.decisions[0].decision.reason == "no_reference"
    for item in v2.decisions:
        decision = item.decision
        expected = decision.transform @ np.linalg.inv(sequence.poses[3]) @ sequence.poses[item.scan]
        if not decision.accepted:
            expected = np.linalg.inv(sequence.poses[3]) @ sequence.poses[item.scan]
        np.testing.assert_allclose(v2.placements[item.scan], expected, atol=1e-12)


def _window_of(sequence, anchor, config):
    cache = ScanCache(sequence, config)
    scans = cache.window(window_indices(anchor, len(sequence), config.window.half_window))
    return scans, build_anchor(anchor, scans, sequence.poses, config)


def _hand_local_correction(transform, placement, points):
    """Translation (m), rotation (deg) and mean point displacement (m) of a world-frame correction
    judged in the scan's own frame, from first principles (not gtrefine's geometry helpers)."""
    local = np.linalg.inv(placement) @ transform @ placement
    rotation, translation = local[:3, :3], local[:3, 3]
    angle = np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1)))
    moved = points @ rotation.T + translation
    return (
        float(np.sqrt(translation @ translation)),
        float(angle),
        float(np.sqrt(((moved - points) ** 2).sum(1)).mean()),
    )


def _brute_residual(source, reference, reach):
    """Fitness, inlier RMSE and truncated mean squared distance of source against reference, by
    brute-force nearest neighbours."""
    squared = ((source[:, None, :] - reference[None, :, :]) ** 2).sum(-1).min(axis=1)
    inlier = squared <= reach * reach
    return (
        float(inlier.mean()),
        float(np.sqrt(squared[inlier].mean())),
        float(np.minimum(squared, reach * reach).mean()),
    )


def test_paper_icp_decisions_on_real_scans_match_a_hand_computation(sequence):
    """The sample's poses agree with the scans to about 1 cm; the paper's ICP still proposes
    corrections of 0.06-0.23 m (point-to-point bias, docs/gtrefine.md). Each logged decision is
    checked against first principles: the correction judged in the scan's own frame, the rolling
    reference rebuilt from the final placements, the fit to it by brute force, the reason from the
    gate thresholds; and every correction ICP proposes lowers the truncated residual."""
    config = GtConfig()
    gates = config.gates
    scans, paper = _window_of(sequence, 3, config)
    to_anchor = np.linalg.inv(sequence.poses[3])
    reasons = []
    for position, item in enumerate(paper.decisions[1:], start=1):
        decision, index = item.decision, item.scan
        pose_only = to_anchor @ sequence.poses[index]
        translation, rotation, displacement = _hand_local_correction(
            decision.transform, pose_only, scans[index].points
        )
        assert decision.translation == pytest.approx(translation, abs=1e-9)
        assert decision.rotation_deg == pytest.approx(rotation, abs=1e-6)
        assert decision.displacement == pytest.approx(displacement, abs=1e-9)
        expected = (
            "motion"
            if translation > gates.max_translation or rotation > gates.max_rotation_deg
            else "ok"
            if displacement < gates.max_displacement
            else "displacement"
        )
        assert decision.reason == expected and decision.accepted == (expected == "ok")
        reasons.append(expected)
        previous = [d.scan for d in paper.decisions[:position]][-config.icp.reference_scans :]
        reference = np.concatenate(
            [transform_points(scans[k].icp_points, paper.placements[k]) for k in previous]
        )
        assert item.reference_points == len(reference)
        source = transform_points(scans[index].icp_points, pose_only)
        _, _, before = _brute_residual(source, reference, config.icp.max_correspondence)
        fitness, rmse, after = _brute_residual(
            transform_points(source, decision.transform), reference, config.icp.max_correspondence
        )
        assert decision.fitness == pytest.approx(fitness, abs=1e-12)
        assert decision.inlier_rmse == pytest.approx(rmse, rel=1e-9)
        assert after < before  # ICP lowered the (truncated) residual it minimises
    # on these scans both outcomes occur, so both branches above were exercised
    assert "ok" in reasons and "displacement" in reasons


def test_converged_icp_on_good_real_poses_moves_scans_by_centimetres(sequence):
    """Point-to-point ICP run to convergence on full 360-degree scans with fine clouds finds
    corrections of a few centimetres on poses good to about 1 cm (they accumulate along the rolling
    reference), measured here point by point, half the displacement gate of 0.15 m."""
    config = GtConfig(
        icp=IcpConfig(max_iterations=100, voxel=0.1, max_correspondence=0.3),
        scan=ScanConfig(use_frustum=False, crop_radius=30.0),
    )
    scans = ScanCache(sequence, config).window(
        window_indices(3, len(sequence), config.window.half_window)
    )
    placements, decisions = place_window(3, scans, sequence.poses, config)
    to_anchor = np.linalg.inv(sequence.poses[3])
    for item in decisions[1:]:
        points = scans[item.scan].points
        moved = transform_points(points, placements[item.scan])
        displacement = np.linalg.norm(
            moved - transform_points(points, to_anchor @ sequence.poses[item.scan]), axis=1
        )
        assert displacement.mean() < 0.08
        assert item.decision.accepted


def test_result_does_not_depend_on_what_the_worker_built_before(sequence):
    config = GtConfig()
    cache = ScanCache(sequence, config)
    for anchor in range(3):
        _build(sequence, anchor, config, cache)
    after_others = _build(sequence, 3, config, cache)
    alone = _build(sequence, 3, config)
    assert after_others.points.tobytes() == alone.points.tobytes()


def test_refined_anchor_frame_is_the_pose_frame_output_seen_from_the_refined_anchor(sequence):
    pose = _build(sequence, 0, GtConfig(window=WindowConfig(anchor_frame="pose")))
    refined = _build(sequence, 0, GtConfig(window=WindowConfig(anchor_frame="refined")))
    # Anchor 0 opens its window, so it is never moved: both frames coincide.
    assert pose.points.tobytes() == refined.points.tobytes()
    # Anchor 3's correction is accepted (0.15 m). A 1 cm voxel keeps nearly every point as it is,
    # so the two outputs can be compared point by point.
    fine = FilterConfig(voxel_size=0.01)
    pose = _build(sequence, 3, GtConfig(window=WindowConfig(anchor_frame="pose"), filters=fine))
    refined = _build(
        sequence, 3, GtConfig(window=WindowConfig(anchor_frame="refined"), filters=fine)
    )
    correction = refined.placements[3]
    np.testing.assert_allclose(correction, pose.placements[3], atol=1e-12)
    assert np.linalg.norm(correction[:3, 3]) > 0.1
    # x_refined = inv(anchor's placement) x_pose: mapped back, the refined cloud lies on the pose
    # cloud
    tree = cKDTree(pose.points)
    back, _ = tree.query(transform_points(refined.points.astype(np.float64), correction))
    as_is, _ = tree.query(refined.points)
    assert (
        back < 1e-3
    ).mean() > 0.95  # the same points, up to float32 rounding and a few voxel merges
    assert (
        as_is < 1e-3
    ).mean() < 0.01  # unmapped they are not: the frames differ by the correction
    # the anchor's own scan, in its own LiDAR frame, lies in the refined cloud but not in the pose
    # one
    own = ScanCache(sequence, GtConfig()).get(3).points
    in_refined, _ = cKDTree(refined.points).query(own)
    in_pose, _ = tree.query(own)
    assert (in_refined < 1e-3).mean() > 0.9 and (in_pose < 1e-3).mean() < 0.01


def test_the_rolling_reference_is_the_last_scans_at_their_final_placements(sequence, monkeypatch):
    """Each scan is registered against the union of the ``reference_scans`` scans processed just
    before it, each where it was finally placed (refined where accepted), in temporal order."""
    import gtrefine.pipeline.window as window

    real = window.register
    for count in (1, 2, 4):
        seen = []

        def spy(source, reference, *args):
            seen.append(reference.copy())
            return real(source, reference, *args)

        monkeypatch.setattr(window, "register", spy)
        scans, result = _window_of(sequence, 3, GtConfig(icp=IcpConfig(reference_scans=count)))
        monkeypatch.undo()
        order = [0, 1, 2, 3, 4, 5]
        assert [d.scan for d in result.decisions] == order and len(seen) == 5
        accepted = [d.scan for d in result.decisions if d.decision.accepted]
        assert accepted  # some final placements differ from the pose-only ones
        refined_members = 0
        for position, reference in enumerate(seen, start=1):
            members = order[max(0, position - count) : position]
            expected = np.concatenate(
                [transform_points(scans[k].icp_points, result.placements[k]) for k in members]
            )
            np.testing.assert_allclose(reference, expected, atol=1e-9)
            if any(k in accepted for k in members):  # and those are what the reference holds
                pose_only = np.concatenate(
                    [
                        transform_points(
                            scans[k].icp_points,
                            np.linalg.inv(sequence.poses[3]) @ sequence.poses[k],
                        )
                        for k in members
                    ]
                )
                assert np.abs(reference - pose_only).max() > 0.02
                refined_members += 1
        assert refined_members >= 1


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory):
    """Exact poses except scan 4 (off by 0.10 m) and scan 7 (off by 0.5 degrees of yaw)."""
    from gtrefine.core.geometry import make_transform, rotation_from_rotvec
    from gtrefine.datasets.semantickitti import lidar_to_camera_poses, write_camera_poses
    from gtrefine.synth import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("perturbed")
    path = synthesize(
        root, "00", frames=10, seed=3, config=SynthConfig(drift=0.0, azimuth_steps=1000)
    )
    truth = Sequence(root, "00").poses
    offsets = {
        4: make_transform(translation=[0.07, -0.07, 0.0]),
        7: make_transform(rotation_from_rotvec([0, 0, np.radians(0.5)])),
    }
    written = truth.copy()
    for index, offset in offsets.items():
        written[index] = truth[index] @ offset
    write_camera_poses(
        path / "poses.txt", lidar_to_camera_poses(written, Sequence(root, "00").calib.Tr)
    )
    return Sequence(root, "00"), truth


def _placement_errors(sequence, truth, config, anchor=5):
    cache = ScanCache(sequence, config)
    result = build_anchor(
        anchor,
        cache.window(window_indices(anchor, len(sequence), config.window.half_window)),
        sequence.poses,
        config,
    )
    before, after = {}, {}
    for index, placement in result.placements.items():
        points = cache.get(index).points
        true_place = transform_points(points, np.linalg.inv(truth[anchor]) @ truth[index])
        pose_place = transform_points(
            points, np.linalg.inv(sequence.poses[anchor]) @ sequence.poses[index]
        )
        before[index] = np.linalg.norm(pose_place - true_place, axis=1).mean()
        after[index] = np.linalg.norm(
            transform_points(points, placement) - true_place, axis=1
        ).mean()
    return before, after, result


@pytest.mark.slow
def test_converging_icp_corrects_known_pose_offsets(perturbed):
    sequence, truth = perturbed
    converging = GtConfig(
        window=WindowConfig(half_window=3),
        icp=IcpConfig(reference_scans=6, voxel=0.1, max_correspondence=0.3, max_iterations=50),
        scan=ScanConfig(use_frustum=False, crop_radius=25.0),
    )
    before, after, result = _placement_errors(sequence, truth, converging)
    assert before[4] > 0.09 and before[7] > 0.08
    assert after[4] < 0.03 and after[7] < 0.03
    assert all(after[i] < 0.03 for i in before)  # the exact scans stay (nearly) where they were
    assert all(item.decision.accepted for item in result.decisions[1:])


@pytest.mark.slow
def test_paper_icp_on_known_offsets_stays_within_what_the_gates_allow(perturbed):
    """Record of what the paper's settings do here, against the true poses: they reject the
    corrections of both offset scans (which keep their errors of 0.10 m and 0.09 m), and where they
    accept one for an exact scan, it moves the scan off the truth by exactly the mean displacement
    the gate measured."""
    sequence, truth = perturbed
    config = GtConfig(window=WindowConfig(half_window=3))
    before, after, result = _placement_errors(sequence, truth, config)
    assert before[4] > 0.09 and before[7] > 0.08
    moved = 0
    for item in result.decisions:
        decision = item.decision
        if not decision.accepted:
            assert after[item.scan] == pytest.approx(before[item.scan], abs=1e-9)
        else:
            assert item.scan not in (4, 7) and before[item.scan] < 1e-6  # an exact pose
            assert after[item.scan] == pytest.approx(decision.displacement, abs=1e-6)
            moved += 1
    assert moved >= 1


def _accumulate_before_issue_14(anchor, scans, placements, window, filters):
    """accumulate as it was before issue 14: merge, then crop (the filters after it are tested
    against
    their own earlier versions in test_filters.py)."""
    from gtrefine.core.filters import range_mask, remove_outliers, voxel_downsample

    output_frame = np.eye(4) if window.anchor_frame == "pose" else placements[anchor]
    to_output = np.linalg.inv(output_frame)
    cloud = np.concatenate(
        [transform_points(scans[j].points, to_output @ placements[j]) for j in sorted(scans)]
    )
    cloud = cloud[range_mask(cloud, 0.0, window.crop_radius)]
    cloud = voxel_downsample(cloud, filters.voxel_size)
    cloud = cloud[
        remove_outliers(
            cloud,
            filters.sor_neighbors,
            filters.sor_std_ratio,
            filters.ror_min_points,
            filters.ror_radius,
        )
    ]
    return cloud.astype(np.float32)


@pytest.mark.parametrize("anchor_frame, crop_radius", [("pose", 20.0), ("refined", 8.0)])
def test_accumulate_equals_the_version_it_replaced(sequence, anchor_frame, crop_radius):
    from gtrefine.pipeline.window import accumulate, place_window

    config = GtConfig(
        variant="v2",
        window=WindowConfig(anchor_frame=anchor_frame, crop_radius=crop_radius),
        speed=SpeedConfig(mode="exact"),
    )
    scans = ScanCache(sequence, config).window(
        window_indices(3, len(sequence), config.window.half_window)
    )
    placements, _ = place_window(3, scans, sequence.poses, config)
    mine = accumulate(3, scans, placements, config.window, config.filters, speed=config.speed)
    before = _accumulate_before_issue_14(3, scans, placements, config.window, config.filters)
    assert mine.tobytes() == before.tobytes() and mine.shape == before.shape


@pytest.mark.parametrize("variant", ["v1", "v2"])
def test_exact_mode_is_the_exact_path_to_the_bit(sequence, variant, monkeypatch):
    """[speed] mode = "exact" never calls the fast or compiled searches, and gives the bytes of the
    exact composition: ICP on cKDTree's own correspondences, then the exact merge and filters."""
    import gtrefine.core.icp as icp
    import gtrefine.pipeline.window as window

    def forbidden(*args, **kwargs):
        raise AssertionError("a faster mode ran in exact mode")

    monkeypatch.setattr(window, "remove_outliers_fast", forbidden)
    for name in ("NearestInReachFast", "icp_point_to_point_compiled", "mean_displacement_compiled"):
        monkeypatch.setattr(icp, name, forbidden)
    config = GtConfig(variant=variant, speed=SpeedConfig(mode="exact"))
    scans = ScanCache(sequence, config).window(
        window_indices(3, len(sequence), config.window.half_window)
    )
    result = build_anchor(3, scans, sequence.poses, config)
    # The placements, refined by the plain cKDTree ICP (the definition NearestInReach is tested
    # against).
    real_icp = icp.icp_point_to_point
    monkeypatch.setattr(
        icp,
        "icp_point_to_point",
        lambda source, target, reach, iterations, fast=False: real_icp(
            source, target, reach, iterations, target_tree=cKDTree(target)
        ),
    )
    placements, _ = place_window(3, scans, sequence.poses, config)
    assert all(np.array_equal(placements[j], result.placements[j]) for j in scans)
    expected = _accumulate_before_issue_14(3, scans, placements, config.window, config.filters)
    assert result.points.tobytes() == expected.tobytes() and result.points.shape == expected.shape


def test_fast_mode_stays_within_a_voxel_of_the_exact_output(sequence):
    config = GtConfig(variant="v2", speed=SpeedConfig(mode="exact"))
    fast = config.replace(speed={"mode": "fast"})
    cache = ScanCache(sequence, config)
    for anchor in (0, 3):
        exact, quick = (
            _build(sequence, anchor, config, cache),
            _build(sequence, anchor, fast, cache),
        )
        assert abs(len(quick.points) - len(exact.points)) <= 0.001 * len(exact.points)
        distance, _ = cKDTree(exact.points).query(quick.points)
        assert np.mean(distance <= 0.1) >= 0.999
        for j in exact.placements:  # ICP's corrections agree to far below a millimetre
            np.testing.assert_allclose(quick.placements[j], exact.placements[j], atol=1e-6)


def test_compiled_mode_makes_the_exact_decisions_within_a_voxel_of_the_exact_output(sequence):
    """The default mode: the same ICP decision for every scan as the exact path, the same
    corrections to far below a micrometre, the same cloud within a voxel."""
    exact = GtConfig(variant="v2", speed=SpeedConfig(mode="exact"))
    compiled = exact.replace(speed={"mode": "compiled"})
    assert GtConfig().speed == compiled.speed
    cache = ScanCache(sequence, exact)
    for anchor in (0, 3):
        reference, quick = (
            _build(sequence, anchor, exact, cache),
            _build(sequence, anchor, compiled, cache),
        )
        assert [(d.scan, d.decision.accepted, d.decision.reason) for d in quick.decisions] == [
            (d.scan, d.decision.accepted, d.decision.reason) for d in reference.decisions
        ]
        assert (
            sum(d.decision.accepted for d in reference.decisions) > 0
        )  # a correction was compared
        for j in reference.placements:
            np.testing.assert_allclose(quick.placements[j], reference.placements[j], atol=1e-9)
        assert abs(len(quick.points) - len(reference.points)) <= 0.001 * len(reference.points)
        distance, _ = cKDTree(reference.points).query(quick.points)
        assert np.mean(distance <= 0.1) >= 0.999
