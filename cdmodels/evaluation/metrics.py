"""Point-cloud metrics of one frame: Chamfer distances and the LiDiff protocol (numpy in, floats
out).

Every distance comes from scipy's ``cKDTree`` (all cores); nothing builds an N x M matrix, and
histograms and voxel grids are kept sparse (keys of occupied cells). Conventions, one frame:

- ``pred`` is the completed cloud, ``ref`` the ground truth, both (N, 3) in metres;
- "ref -> pred" is the mean over ref points of the distance to the nearest pred point
  (completeness, LiDiff's recall direction); "pred -> ref" the mean over pred points
  (accuracy, LiDiff's precision direction);
- Chamfer distances are 1/2 (ref -> pred + pred -> ref), squared (m^2) or linear (m);
- precision, recall, F-score and IoU are fractions in [0, 1] (LiDiff prints percentages);
- JSD is the Jensen-Shannon *distance* (square root of the divergence, natural log), as LiDiff's
  ``scipy.spatial.distance.jensenshannon`` call returns it.

docs/metrics.md states each definition and where it follows or departs from LiDiff's code.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import simpson
from scipy.spatial import cKDTree
from scipy.spatial.distance import jensenshannon

# LiDiff: PrecisionRecall(0.05, 2 * 0.05, 100) and its area under the curve.
LIDIFF_THRESHOLDS = np.linspace(0.05, 0.10, 100)
# LiDiff: histogram_point_cloud(points, 0.5, 50.) for both JSDs.
HISTOGRAM_BIN = 0.5
HISTOGRAM_BOX = ((-50.0, 50.0), (-50.0, 50.0), (-50.0, 50.0))
IOU_VOXEL_SIZES = (0.5, 0.2, 0.1)
IOU_BOX = HISTOGRAM_BOX


def _checked_cloud(points: np.ndarray, name: str) -> np.ndarray:
    """The cloud as (N, 3) float64, or a ValueError that says what is wrong."""
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(
            f"{name}: expected an (N, 3) array of x, y, z in metres, got shape {array.shape}"
        )
    if len(array) == 0:
        raise ValueError(f"{name}: the cloud is empty; every metric needs at least one point")
    if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
        raise ValueError(f"{name}: expected real coordinates, got dtype {array.dtype}")
    array = array.astype(np.float64, copy=False)
    finite = np.isfinite(array).all(axis=1)
    if not finite.all():
        raise ValueError(
            f"{name}: {int((~finite).sum())} of {len(array)} points hold NaN or infinite "
            "coordinates; "
            "drop them before scoring"
        )
    return array


def nearest_distances(pred: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Euclidean nearest-neighbour distances (m): (for each ref point to pred, for each pred point
    to ref)."""
    pred = _checked_cloud(pred, "pred")
    ref = _checked_cloud(ref, "ref")
    ref_to_pred, _ = cKDTree(pred).query(ref, k=1, workers=-1)
    pred_to_ref, _ = cKDTree(ref).query(pred, k=1, workers=-1)
    return ref_to_pred, pred_to_ref


def chamfer_directions(pred: np.ndarray, ref: np.ndarray, squared: bool) -> tuple[float, float]:
    """(mean over ref of the distance to pred, mean over pred of the distance to ref), m^2 if
    squared else m."""
    ref_to_pred, pred_to_ref = nearest_distances(pred, ref)
    return _directions_from(ref_to_pred, pred_to_ref, squared)


def _directions_from(
    ref_to_pred: np.ndarray, pred_to_ref: np.ndarray, squared: bool
) -> tuple[float, float]:
    if squared:
        return float(np.mean(ref_to_pred**2)), float(np.mean(pred_to_ref**2))
    return float(np.mean(ref_to_pred)), float(np.mean(pred_to_ref))


def squared_chamfer(pred: np.ndarray, ref: np.ndarray) -> float:
    """1/2 (mean_ref min_pred |r - p|^2 + mean_pred min_ref |p - r|^2), in m^2."""
    return 0.5 * sum(chamfer_directions(pred, ref, squared=True))


def linear_chamfer(pred: np.ndarray, ref: np.ndarray) -> float:
    """1/2 (mean_ref min_pred |r - p| + mean_pred min_ref |p - r|), in m (LiDiff's CD)."""
    return 0.5 * sum(chamfer_directions(pred, ref, squared=False))


def _precision_recall_curves(
    ref_to_pred: np.ndarray, pred_to_ref: np.ndarray, thresholds: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision, recall, F-score at each threshold, a point counting when its distance is <
    threshold."""
    precision = np.searchsorted(np.sort(pred_to_ref), thresholds, side="left") / len(pred_to_ref)
    recall = np.searchsorted(np.sort(ref_to_pred), thresholds, side="left") / len(ref_to_pred)
    total = precision + recall
    fscore = np.divide(2 * precision * recall, total, out=np.zeros_like(total), where=total > 0)
    return precision, recall, fscore


def precision_recall_fscore(
    pred: np.ndarray, ref: np.ndarray, threshold: float
) -> tuple[float, float, float]:
    """Fraction of pred points within threshold (m, strict) of ref, of ref points within it of pred,
    and F1."""
    if not threshold > 0:
        raise ValueError(f"threshold must be a positive distance in metres, got {threshold}")
    precision, recall, fscore = _precision_recall_curves(
        *nearest_distances(pred, ref), np.array([threshold])
    )
    return float(precision[0]), float(recall[0]), float(fscore[0])


def _checked_thresholds(thresholds: np.ndarray) -> np.ndarray:
    thresholds = np.asarray(thresholds, dtype=np.float64)
    if thresholds.ndim != 1 or len(thresholds) < 2:
        raise ValueError(
            "thresholds: expected at least 2 distances in a 1-D array, got shape "
            f"{thresholds.shape}"
        )
    steps = np.diff(thresholds)
    if not (thresholds[0] > 0 and np.all(steps > 0) and np.allclose(steps, steps[0])):
        raise ValueError(
            "thresholds must be positive, increasing and evenly spaced (LiDiff integrates with a "
            "fixed dx)"
        )
    return thresholds


def _normalized_area(curve: np.ndarray, thresholds: np.ndarray) -> float:
    """LiDiff's area under a curve: Simpson's rule with a fixed dx, divided by the area of a curve
    of ones."""
    dx = thresholds[1] - thresholds[0]
    return float(simpson(curve, dx=dx) / simpson(np.ones_like(thresholds), dx=dx))


def _curve_areas(
    ref_to_pred: np.ndarray, pred_to_ref: np.ndarray, thresholds: np.ndarray
) -> tuple[float, float, float]:
    curves = _precision_recall_curves(ref_to_pred, pred_to_ref, thresholds)
    precision, recall, fscore = (_normalized_area(curve, thresholds) for curve in curves)
    return precision, recall, fscore


def fscore_auc(
    pred: np.ndarray, ref: np.ndarray, thresholds: np.ndarray = LIDIFF_THRESHOLDS
) -> float:
    """LiDiff's normalized area under the F-score curve over thresholds (default 0.05..0.10 m, 100
    steps)."""
    thresholds = _checked_thresholds(thresholds)
    return _curve_areas(*nearest_distances(pred, ref), thresholds)[2]


def _checked_grid(voxel_size: float, box: tuple[tuple[float, float], ...]) -> list[np.ndarray]:
    """Bin edges along x, y, z of a grid of voxel_size cells spanning box exactly."""
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be a positive length in metres, got {voxel_size}")
    if len(box) != 3 or any(len(axis) != 2 for axis in box):
        raise ValueError(f"box: expected ((xmin, xmax), (ymin, ymax), (zmin, zmax)), got {box}")
    edges = []
    for low, high in box:
        cells = round((high - low) / voxel_size)
        if not high > low or abs(cells * voxel_size - (high - low)) > 1e-9 * (high - low):
            raise ValueError(
                f"box side [{low}, {high}] is not a whole number of {voxel_size} m voxels"
            )
        edges.append(np.linspace(low, high, cells + 1))
    return edges


def _cell_keys(points: np.ndarray, edges: list[np.ndarray]) -> np.ndarray:
    """Linear cell index of each point inside the grid, binned exactly as np.histogramdd bins.

    Cells are [edge_i, edge_i+1), the last one closed on the right; points outside are dropped.
    """
    keys = np.zeros(len(points), dtype=np.int64)
    inside = np.ones(len(points), dtype=bool)
    for axis, axis_edges in enumerate(edges):
        coordinate = points[:, axis]
        index = np.searchsorted(axis_edges, coordinate, side="right") - 1
        cells = len(axis_edges) - 1
        index[coordinate == axis_edges[-1]] = cells - 1
        inside &= (index >= 0) & (index < cells)
        keys = keys * cells + index
    return keys[inside]


def _occupancy_counts(
    keys_a: np.ndarray, counts_a: np.ndarray, keys_b: np.ndarray, counts_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Two count vectors aligned over the union of the occupied cells of both (empty-empty cells add
    nothing)."""
    union = np.union1d(keys_a, keys_b)
    aligned_a = np.zeros(len(union))
    aligned_b = np.zeros(len(union))
    aligned_a[np.searchsorted(union, keys_a)] = counts_a
    aligned_b[np.searchsorted(union, keys_b)] = counts_b
    return aligned_a, aligned_b


def _jensen_shannon(
    pred_keys: np.ndarray, pred_counts: np.ndarray, ref_keys: np.ndarray, ref_counts: np.ndarray
) -> float:
    for name, keys in (("pred", pred_keys), ("ref", ref_keys)):
        if len(keys) == 0:
            raise ValueError(
                f"{name}: no point lies inside the histogram box {HISTOGRAM_BOX}; the JSD is "
                "undefined"
            )
    pred_hist, ref_hist = _occupancy_counts(pred_keys, pred_counts, ref_keys, ref_counts)
    return float(jensenshannon(ref_hist, pred_hist))


def jsd_3d(pred: np.ndarray, ref: np.ndarray) -> float:
    """Jensen-Shannon distance between the 3D point-count histograms (0.5 m bins over [-50,
    50]^3)."""
    edges = _checked_grid(HISTOGRAM_BIN, HISTOGRAM_BOX)
    pred_keys, pred_counts = np.unique(
        _cell_keys(_checked_cloud(pred, "pred"), edges), return_counts=True
    )
    ref_keys, ref_counts = np.unique(
        _cell_keys(_checked_cloud(ref, "ref"), edges), return_counts=True
    )
    return _jensen_shannon(pred_keys, pred_counts, ref_keys, ref_counts)


def jsd_bev(pred: np.ndarray, ref: np.ndarray) -> float:
    """Jensen-Shannon distance between bird's-eye-view maps: occupied 0.5 m voxels counted per x-y
    column.

    As LiDiff: the 3D histogram is clipped to 0/1 occupancy, then summed over z.
    """
    edges = _checked_grid(HISTOGRAM_BIN, HISTOGRAM_BOX)
    z_cells = len(edges[2]) - 1
    columns = []
    for name, points in (("pred", pred), ("ref", ref)):
        occupied = np.unique(_cell_keys(_checked_cloud(points, name), edges))
        columns.append(np.unique(occupied // z_cells, return_counts=True))
    (pred_keys, pred_counts), (ref_keys, ref_counts) = columns
    return _jensen_shannon(pred_keys, pred_counts, ref_keys, ref_counts)


def voxel_iou(
    pred: np.ndarray,
    ref: np.ndarray,
    voxel_size: float,
    box: tuple[tuple[float, float], ...] = IOU_BOX,
) -> float:
    """|occupied(pred) & occupied(ref)| / |occupied(pred) | occupied(ref)| of voxel_size cells over box (m).

    Coordinates are binned as they are (LiDiff divides them by the voxel size first, which
    shrinks its box to +-50 * voxel_size m); points outside the box are ignored. 0 when both are
    empty.
    """
    both, ref_only, pred_only = occupancy_counts(pred, ref, voxel_size, box)
    union = both + ref_only + pred_only
    return both / union if union else 0.0


def occupancy_counts(
    pred: np.ndarray,
    ref: np.ndarray,
    voxel_size: float,
    box: tuple[tuple[float, float], ...] = IOU_BOX,
) -> tuple[int, int, int]:
    """Voxels of voxel_size m over box held by (both, ref only, pred only): LiDiff's tp, fn, fp."""
    edges = _checked_grid(voxel_size, box)
    pred_cells = np.unique(_cell_keys(_checked_cloud(pred, "pred"), edges))
    ref_cells = np.unique(_cell_keys(_checked_cloud(ref, "ref"), edges))
    both = len(np.intersect1d(pred_cells, ref_cells, assume_unique=True))
    return both, len(ref_cells) - both, len(pred_cells) - both


def iou_key(voxel_size: float) -> str:
    """Name of the IoU entry of frame_metrics for a voxel size: iou_0.5, iou_0.2, iou_0.1."""
    return f"iou_{voxel_size:g}"


METRIC_KEYS = (
    "squared_cd",
    "linear_cd",
    "squared_cd_ref_to_pred",
    "squared_cd_pred_to_ref",
    "linear_cd_ref_to_pred",
    "linear_cd_pred_to_ref",
    "precision",
    "recall",
    "fscore",
    "jsd_3d",
    "jsd_bev",
    *(iou_key(size) for size in IOU_VOXEL_SIZES),
)


def frame_metrics(pred: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """Every metric of one frame, keyed as METRIC_KEYS; the nearest-neighbour queries run once.

    precision, recall and fscore are LiDiff's normalized areas over LIDIFF_THRESHOLDS.
    """
    pred = _checked_cloud(pred, "pred")
    ref = _checked_cloud(ref, "ref")
    ref_to_pred, pred_to_ref = nearest_distances(pred, ref)
    squared = _directions_from(ref_to_pred, pred_to_ref, squared=True)
    linear = _directions_from(ref_to_pred, pred_to_ref, squared=False)
    precision, recall, fscore = _curve_areas(ref_to_pred, pred_to_ref, LIDIFF_THRESHOLDS)
    metrics = {
        "squared_cd": 0.5 * sum(squared),
        "linear_cd": 0.5 * sum(linear),
        "squared_cd_ref_to_pred": squared[0],
        "squared_cd_pred_to_ref": squared[1],
        "linear_cd_ref_to_pred": linear[0],
        "linear_cd_pred_to_ref": linear[1],
        "precision": precision,
        "recall": recall,
        "fscore": fscore,
        "jsd_3d": jsd_3d(pred, ref),
        "jsd_bev": jsd_bev(pred, ref),
    }
    for size in IOU_VOXEL_SIZES:
        metrics[iou_key(size)] = voxel_iou(pred, ref, size)
    return metrics
