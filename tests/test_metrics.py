from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from scipy.integrate import simpson
from scipy.spatial.distance import jensenshannon

from cdmodels.evaluation.metrics import (
    HISTOGRAM_BOX,
    LIDIFF_THRESHOLDS,
    METRIC_KEYS,
    chamfer_directions,
    frame_metrics,
    fscore_auc,
    jsd_3d,
    jsd_bev,
    linear_chamfer,
    precision_recall_fscore,
    squared_chamfer,
    voxel_iou,
)


def brute_distances(pred: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dense reference: (min over pred for each ref point, min over ref for each pred point)."""
    dense = np.sqrt(((ref[:, None, :] - pred[None, :, :]) ** 2).sum(-1))  # (M, N)
    return dense.min(axis=1), dense.min(axis=0)


def brute_precision_recall_fscore(pred, ref, threshold):
    ref_to_pred, pred_to_ref = brute_distances(pred, ref)
    precision = np.mean(pred_to_ref < threshold)
    recall = np.mean(ref_to_pred < threshold)
    fscore = 0.0 if precision == 0 or recall == 0 else 2 * precision * recall / (precision + recall)
    return precision, recall, fscore


def dense_histogram(points, bins, box):
    return np.histogramdd(points, bins=bins, range=box)[0]


@pytest.fixture
def clouds():
    """A 10 m street-like ref cloud and a noisy, partial prediction of it."""
    rng = np.random.default_rng(7)
    ref = rng.uniform(-10, 10, size=(400, 3))
    pred = ref[:300] + rng.normal(scale=0.05, size=(300, 3))
    pred = np.vstack([pred, rng.uniform(-10, 10, size=(50, 3))])
    return pred, ref


def test_chamfer_directions_match_brute_force(clouds):
    pred, ref = clouds
    ref_to_pred, pred_to_ref = brute_distances(pred, ref)
    assert chamfer_directions(pred, ref, squared=False) == pytest.approx(
        (ref_to_pred.mean(), pred_to_ref.mean()), rel=1e-12
    )
    assert chamfer_directions(pred, ref, squared=True) == pytest.approx(
        ((ref_to_pred**2).mean(), (pred_to_ref**2).mean()), rel=1e-12
    )
    assert squared_chamfer(pred, ref) == pytest.approx(
        0.5 * ((ref_to_pred**2).mean() + (pred_to_ref**2).mean()), rel=1e-12
    )
    assert linear_chamfer(pred, ref) == pytest.approx(
        0.5 * (ref_to_pred.mean() + pred_to_ref.mean()), rel=1e-12
    )


def test_three_point_example_by_hand():
    pred = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    ref = np.array([[0.0, 0, 0], [1, 1, 0]])
    # ref -> pred: 0 and 1 (to (1,0,0)); pred -> ref: 0, 1, sqrt(2) (from (0,2,0) to (1,1,0)).
    assert chamfer_directions(pred, ref, squared=True) == pytest.approx((0.5, 1.0))
    assert chamfer_directions(pred, ref, squared=False) == pytest.approx(
        (0.5, (1 + np.sqrt(2)) / 3)
    )
    assert squared_chamfer(pred, ref) == pytest.approx(0.75)
    assert linear_chamfer(pred, ref) == pytest.approx(0.25 + (1 + np.sqrt(2)) / 6)
    assert precision_recall_fscore(pred, ref, 1.2) == pytest.approx((2 / 3, 1.0, 0.8))
    # Strictly closer than the threshold, as LiDiff: the distance-1 points do not count at 1.0.
    assert precision_recall_fscore(pred, ref, 1.0) == pytest.approx((1 / 3, 1 / 2, 0.4))


@pytest.mark.parametrize("threshold", [0.05, 0.08, 0.1, 2.0])
def test_precision_recall_fscore_match_brute_force(clouds, threshold):
    pred, ref = clouds
    assert precision_recall_fscore(pred, ref, threshold) == pytest.approx(
        brute_precision_recall_fscore(pred, ref, threshold), rel=1e-12
    )


def test_fscore_auc_is_lidiffs_normalized_simpson_area(clouds):
    pred, ref = clouds
    curve = [brute_precision_recall_fscore(pred, ref, t)[2] for t in LIDIFF_THRESHOLDS]
    dx = LIDIFF_THRESHOLDS[1] - LIDIFF_THRESHOLDS[0]
    expected = simpson(curve, dx=dx) / simpson(np.ones(len(LIDIFF_THRESHOLDS)), dx=dx)
    assert 0.1 < expected < 0.9  # the example exercises a curve that is neither 0 nor 1
    assert fscore_auc(pred, ref) == pytest.approx(expected, rel=1e-12)
    assert (
        LIDIFF_THRESHOLDS[0] == 0.05
        and LIDIFF_THRESHOLDS[-1] == 0.10
        and len(LIDIFF_THRESHOLDS) == 100
    )


def test_fscore_auc_is_one_when_every_point_is_within_the_smallest_threshold(clouds):
    _, ref = clouds
    assert fscore_auc(ref + 0.01, ref) == pytest.approx(1.0)
    assert fscore_auc(ref + 1.0, ref) == 0.0


def test_jsd_3d_matches_lidiffs_dense_histogram(clouds):
    pred, ref = clouds
    hist_pred = dense_histogram(pred, 200, HISTOGRAM_BOX).ravel()
    hist_ref = dense_histogram(ref, 200, HISTOGRAM_BOX).ravel()
    expected = jensenshannon(hist_ref / hist_ref.sum(), hist_pred / hist_pred.sum())
    assert 0 < expected < 1
    assert jsd_3d(pred, ref) == pytest.approx(expected, rel=1e-10)


def test_jsd_bev_counts_occupied_voxels_per_column(clouds):
    pred, ref = clouds
    # Duplicated points must not count twice in the BEV map (occupancy is clipped to 1 first).
    pred = np.vstack([pred, pred[:100]])
    bev_pred = np.clip(dense_histogram(pred, 200, HISTOGRAM_BOX), 0, 1).sum(-1).ravel()
    bev_ref = np.clip(dense_histogram(ref, 200, HISTOGRAM_BOX), 0, 1).sum(-1).ravel()
    expected = jensenshannon(bev_ref / bev_ref.sum(), bev_pred / bev_pred.sum())
    assert jsd_bev(pred, ref) == pytest.approx(expected, rel=1e-10)


def test_jsd_is_the_distance_in_nats():
    a = np.array([[0.1, 0.1, 0.1], [1.1, 0.1, 0.1]])
    b = a + [0.0, 5.0, 0.0]
    # Disjoint supports: divergence ln 2, distance sqrt(ln 2), whatever the counts.
    assert jsd_3d(a, b) == pytest.approx(np.sqrt(np.log(2)))
    assert jsd_bev(a, b) == pytest.approx(np.sqrt(np.log(2)))
    # Points of the same 0.5 m voxel share one bin.
    assert jsd_3d(a, a + 0.2) == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("voxel_size", [0.5, 0.2, 0.1])
def test_voxel_iou_matches_dense_occupancy(clouds, voxel_size):
    pred, ref = clouds
    box = ((-5.0, 5.0), (-5.0, 5.0), (-5.0, 5.0))
    bins = round(10 / voxel_size)
    occupied_pred = dense_histogram(pred, bins, box) > 0
    occupied_ref = dense_histogram(ref, bins, box) > 0
    expected = (occupied_pred & occupied_ref).sum() / (occupied_pred | occupied_ref).sum()
    assert 0 < expected < 1
    assert voxel_iou(pred, ref, voxel_size, box=box) == pytest.approx(expected, rel=1e-12)


def test_voxel_iou_default_box_matches_dense_occupancy(clouds):
    pred, ref = clouds
    occupied_pred = dense_histogram(pred, 200, HISTOGRAM_BOX) > 0
    occupied_ref = dense_histogram(ref, 200, HISTOGRAM_BOX) > 0
    expected = (occupied_pred & occupied_ref).sum() / (occupied_pred | occupied_ref).sum()
    assert voxel_iou(pred, ref, 0.5) == pytest.approx(expected, rel=1e-12)


def test_voxel_iou_bins_metric_coordinates_over_the_whole_box():
    # LiDiff divides by the voxel size before binning over +-50, which drops everything beyond
    # 5 m at 0.1 m voxels; here two points of the same 0.1 m voxel at 30 m overlap.
    pred = np.array([[30.01, 0.01, 0.01]])
    ref = np.array([[30.02, 0.03, 0.04]])
    assert voxel_iou(pred, ref, 0.1) == 1.0
    assert voxel_iou(pred, ref + [0.1, 0, 0], 0.1) == 0.0
    # Outside the box counts for nothing; the upper edge belongs to the last voxel, as in
    # np.histogramdd.
    assert voxel_iou(np.vstack([pred, [[80.0, 0, 0]]]), ref, 0.1) == 1.0
    assert voxel_iou(np.array([[50.0, 50.0, 50.0]]), np.array([[49.95, 49.95, 49.95]]), 0.1) == 1.0


def test_identical_clouds_score_perfectly(clouds):
    _, ref = clouds
    scores = frame_metrics(ref, ref)
    for key in (
        "squared_cd",
        "linear_cd",
        "squared_cd_ref_to_pred",
        "linear_cd_pred_to_ref",
        "jsd_3d",
        "jsd_bev",
    ):
        assert scores[key] == pytest.approx(0.0, abs=1e-7), key
    for key in ("precision", "recall", "fscore", "iou_0.5", "iou_0.2", "iou_0.1"):
        assert scores[key] == pytest.approx(1.0), key


def test_metrics_are_symmetric_in_pred_and_ref(clouds):
    pred, ref = clouds
    forward, backward = frame_metrics(pred, ref), frame_metrics(ref, pred)
    for key in (
        "squared_cd",
        "linear_cd",
        "fscore",
        "jsd_3d",
        "jsd_bev",
        "iou_0.5",
        "iou_0.2",
        "iou_0.1",
    ):
        assert forward[key] == pytest.approx(backward[key], rel=1e-12), key
    assert forward["precision"] == pytest.approx(backward["recall"], rel=1e-12)
    assert forward["squared_cd_ref_to_pred"] == pytest.approx(
        backward["squared_cd_pred_to_ref"], rel=1e-12
    )
    assert forward["linear_cd_pred_to_ref"] == pytest.approx(
        backward["linear_cd_ref_to_pred"], rel=1e-12
    )


def test_distance_metrics_are_translation_invariant(clouds):
    pred, ref = clouds
    shift = np.array([3.7, -12.25, 0.9])
    for function in (squared_chamfer, linear_chamfer, fscore_auc):
        assert function(pred + shift, ref + shift) == pytest.approx(
            function(pred, ref), rel=1e-9
        ), function.__name__
    # Grid metrics hold under shifts by whole voxels.
    grid_shift = np.array([2.0, -1.5, 0.5])
    assert voxel_iou(pred + grid_shift, ref + grid_shift, 0.5) == pytest.approx(
        voxel_iou(pred, ref, 0.5)
    )
    assert jsd_3d(pred + grid_shift, ref + grid_shift) == pytest.approx(
        jsd_3d(pred, ref), rel=1e-12
    )
    assert jsd_bev(pred + grid_shift, ref + grid_shift) == pytest.approx(
        jsd_bev(pred, ref), rel=1e-12
    )


def test_frame_metrics_holds_every_metric_once(clouds):
    pred, ref = clouds
    scores = frame_metrics(pred.astype(np.float32), ref.astype(np.float32))
    assert tuple(scores) == METRIC_KEYS
    assert all(isinstance(value, float) for value in scores.values())
    assert scores["squared_cd"] == pytest.approx(squared_chamfer(pred, ref), rel=1e-5)
    assert scores["linear_cd"] == pytest.approx(linear_chamfer(pred, ref), rel=1e-5)
    assert scores["fscore"] == pytest.approx(fscore_auc(pred, ref), rel=1e-3)
    assert scores["jsd_bev"] == pytest.approx(jsd_bev(pred, ref), rel=1e-6)
    assert scores["iou_0.2"] == pytest.approx(voxel_iou(pred, ref, 0.2))


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (np.zeros((0, 3)), "empty"),
        (np.array([[0.0, np.nan, 1.0], [1.0, 2.0, 3.0]]), "NaN"),
        (np.array([[0.0, np.inf, 1.0]]), "NaN or infinite"),
        (np.zeros((5, 2)), r"\(N, 3\)"),
        (np.zeros((5, 4)), r"\(N, 3\)"),
        (np.zeros(3), r"\(N, 3\)"),
        (np.array([["a", "b", "c"]]), "real coordinates"),
    ],
)
def test_bad_clouds_raise_clear_errors(bad, message):
    good = np.zeros((4, 3))
    for function in (squared_chamfer, linear_chamfer, fscore_auc, jsd_3d, jsd_bev, frame_metrics):
        with pytest.raises(ValueError, match=message):
            function(bad, good)
        with pytest.raises(ValueError, match="ref: "):
            function(good, bad)
    with pytest.raises(ValueError, match="pred: "):
        voxel_iou(bad, good, 0.5)


def test_bad_parameters_raise_clear_errors(clouds):
    pred, ref = clouds
    with pytest.raises(ValueError, match="positive distance"):
        precision_recall_fscore(pred, ref, 0.0)
    with pytest.raises(ValueError, match="evenly spaced"):
        fscore_auc(pred, ref, thresholds=np.array([0.05, 0.06, 0.08]))
    with pytest.raises(ValueError, match="whole number"):
        voxel_iou(pred, ref, 0.3)
    with pytest.raises(ValueError, match="positive length"):
        voxel_iou(pred, ref, -0.1)
    with pytest.raises(ValueError, match="histogram box"):
        jsd_3d(pred + 100.0, ref)


def test_memory_stays_linear_in_the_number_of_points():
    """20k x 20k points: a dense distance matrix alone would take 3.2 GB, a dense 0.1 m grid 1
    GB."""
    rng = np.random.default_rng(1)
    big = rng.uniform(-40, 40, size=(20000, 3))
    tracemalloc.start()
    try:
        scores = frame_metrics(big + 0.01, big)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert scores["squared_cd"] == pytest.approx(3e-4, rel=1e-9)
    assert peak < 64 * 2**20
