"""Ground truth of one anchor: place its window of scans, refine them by rolling-reference ICP
(variant v2) or keep the pose-only placement (v1, same code path), accumulate and filter.

All placements are expressed relative to the anchor's dataset pose (``inv(G_i) @ G_j``), which
keeps coordinates small however far the car has driven. The motion gate measures each correction
in the corrected scan's own LiDAR frame (translation = how far its sensor origin moves), so a
gate decision does not depend on where the sequence's world origin happens to be.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gtrefine.config import FilterConfig, GtConfig, SpeedConfig, WindowConfig
from gtrefine.core.filters import (
    range_mask,
    remove_outliers,
    remove_outliers_fast,
    voxel_downsample,
)
from gtrefine.core.geometry import transform_points
from gtrefine.core.icp import ScanDecision, not_registered, register
from gtrefine.pipeline.preprocess import PreparedScan


@dataclass
class WindowResult:
    anchor: int
    points: np.ndarray  # (K, 3) float32 in the output frame (see WindowConfig.anchor_frame)
    placements: dict[
        int, np.ndarray
    ]  # scan -> (4, 4) final placement relative to the anchor's dataset pose
    decisions: list[ScanDecision] = field(default_factory=list)


def window_indices(anchor: int, count: int, half_window: int) -> range:
    """Scans anchor - w .. anchor + w, clipped to the sequence's 0 .. count - 1."""
    return range(max(0, anchor - half_window), min(count, anchor + half_window + 1))


def place_window(
    anchor: int, scans: dict[int, PreparedScan], poses: np.ndarray, config: GtConfig
) -> tuple[dict[int, np.ndarray], list[ScanDecision]]:
    """Placements of the window's scans relative to the anchor's pose, and the ICP decisions (v2).

    Scans are processed in temporal order; the first keeps its pose-only placement, every later
    one is registered against the union of the ``[icp] reference_scans`` most recently processed
    scans
    (refined or not) and keeps its pose-only placement where a gate rejects the correction.
    ``config.speed.mode`` picks the ICP: "compiled" (the default) one compiled call a scan, "fast"
    the exact path's loop on ``NearestInReachFast``'s correspondences, "exact" issue 14's bits.
    """
    to_anchor = np.linalg.inv(poses[anchor])
    placements: dict[int, np.ndarray] = {}
    decisions: list[ScanDecision] = []
    processed: list[int] = []
    reference_clouds: dict[int, np.ndarray] = {}
    for index in sorted(scans):
        placement = to_anchor @ poses[index]
        if config.uses_icp:
            if not processed:
                source_count, reference_count = len(scans[index].icp_points), 0
                decision = not_registered("no_reference")
            else:
                reference = np.concatenate(
                    [reference_clouds[k] for k in processed[-config.icp.reference_scans :]]
                )
                reference_count = len(reference)
                source = transform_points(scans[index].icp_points, placement)
                source_count = len(source)
                decision = register(
                    source,
                    reference,
                    scans[index].points,
                    placement,
                    config.icp,
                    config.gates,
                    config.speed.mode,
                )
            placement = decision.applied @ placement
            decisions.append(ScanDecision(index, source_count, reference_count, decision))
            reference_clouds[index] = transform_points(scans[index].icp_points, placement)
            processed.append(index)
        placements[index] = placement
    return placements, decisions


def accumulate(
    anchor: int,
    scans: dict[int, PreparedScan],
    placements: dict[int, np.ndarray],
    window: WindowConfig,
    filters: FilterConfig,
    workers: int = 1,
    speed: SpeedConfig = SpeedConfig(),
) -> np.ndarray:
    """Merges the placed scans in the output frame, crops, voxelizes, removes outliers: (K, 3)
    float32.

    ``speed.mode`` "fast" or "compiled" (the default) takes the outlier filters' neighbours from
    small_gicp's tree (``remove_outliers_fast``): faster, not bit-identical; "exact" does not."""
    output_frame = np.eye(4) if window.anchor_frame == "pose" else placements[anchor]
    to_output = np.linalg.inv(output_frame)
    parts = []
    for j in sorted(
        scans
    ):  # cropped scan by scan: the same points in the same order as after the merge
        placed = transform_points(scans[j].points, to_output @ placements[j])
        parts.append(placed[range_mask(placed, 0.0, window.crop_radius)])
    cloud = np.concatenate(parts)
    cloud = voxel_downsample(cloud, filters.voxel_size)
    outliers = remove_outliers_fast if speed.fast else remove_outliers
    cloud = cloud[
        outliers(
            cloud,
            filters.sor_neighbors,
            filters.sor_std_ratio,
            filters.ror_min_points,
            filters.ror_radius,
            workers,
        )
    ]
    return cloud.astype(np.float32)


def build_anchor(
    anchor: int,
    scans: dict[int, PreparedScan],
    poses: np.ndarray,
    config: GtConfig,
    workers: int = 1,
) -> WindowResult:
    """The ground truth of one anchor from its window's prepared scans (keys: the window's
    indices)."""
    placements, decisions = place_window(anchor, scans, poses, config)
    points = accumulate(
        anchor, scans, placements, config.window, config.filters, workers, config.speed
    )
    return WindowResult(anchor, points, placements, decisions)
