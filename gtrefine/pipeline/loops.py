"""Loop closures of the pose graph (``[poses] loop_closures``): places the drive revisits.

After the graph of neighbouring registrations is optimised, the scans are placed by those poses
into local maps, one every ``[poses] loop_map_length`` metres of drive (each in the frame of its
first scan, the anchor; scans cropped at LOCAL_MAP_RADIUS as MapClosures' own pipeline crops
them, moving classes and ego returns removed as for registration, voxelized at ``[poses] voxel``).
Candidates come from two places:

- MapClosures (PRBonn, 2.2): each local map's density-map ORB descriptors are matched against
  every earlier map's; a candidate is a map pair with its RANSAC alignment (reference map ->
  query map) and inlier count, for maps more than three apart (MapClosures' own rule);
- proximity: earlier maps, not adjacent, that the optimised poses place within
  LOOP_SEARCH_RADIUS of the query map (initialised from those poses).

Each candidate is verified by GICP of the earlier (reference) map onto the query map, coarse to
fine (COARSE_CORRESPONDENCES, then ``[poses] max_correspondence``), and accepted when the share of
the reference map's structure (its points STRUCTURE_HEIGHT or more above the anchor sensor:
facades, trees, poles, not the ground, which matches almost anywhere) that lands within ``[poses]
voxel`` of a query point reaches ``[poses] loop_min_fitness``. Accepted closures join the graph as
between-factors of the two anchors under a Cauchy kernel of ``[poses] loop_max_residual`` metres
(:mod:`gtrefine.core.posegraph`; not redescending, so that closures far from the graph's poses
still pull them in); after
the solve, the closure the graph disagrees with most (residual above ``[poses]
loop_max_residual``) is dropped and the graph solved again, until every closure left agrees.

Streaming: one local map is built at a time; the finished maps are kept as float32 points only
(their GICP clouds are prepared when a candidate needs them).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from gtrefine.config import GtConfig
from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import rotation_angle_deg, transform_points, translation_norm
from gtrefine.core.gicp import align, information_matrix, registration_cloud
from gtrefine.core.posegraph import Edge, optimize
from gtrefine.datasets import LidarSequence
from gtrefine.io.dynamic_masks import DynamicMasks
from gtrefine.pipeline.preprocess import full_scan_points

LOCAL_MAP_RADIUS = 100.0  # metres about each scan: MapClosures' pipeline (KISS-ICP's max_range)
LOOP_SEARCH_RADIUS = 10.0  # metres between the optimised positions of scans of two maps
COARSE_CORRESPONDENCES = (3.0, 1.5)  # metres: the GICP stages before the fine one
MAP_CLOSURES_SKIP = 3  # MapClosures compares maps more than this many apart
STRUCTURE_HEIGHT = 0.5  # metres above the anchor sensor (about 2.2 m above the road)
MAX_ROUNDS = 8  # solves that may each drop the closure the graph disagrees with most
CLOSURE_REASONS = (
    "ok",
    "low_fitness",
    "too_few_points",
    "registration_error",
    "inconsistent",
)


@dataclass
class LocalMap:
    index: int
    anchor: int  # the scan whose frame the map is in (its first)
    last: int
    points: np.ndarray  # (M, 3) float32, anchor frame


@dataclass
class Closure:
    """One candidate loop closure between an earlier (reference) map and a later (query) map and
    what its verification made of it."""

    reference: int  # local map indices
    query: int
    source: int  # the reference map's anchor scan
    target: int  # the query map's anchor scan
    scans: tuple[int, int, int, int]  # first and last scan of the reference, then the query map
    proposed_by: str  # "map_closures" or "proximity"
    candidate_inliers: int  # MapClosures' RANSAC inliers (0 for proximity)
    initial: np.ndarray  # (4, 4) reference anchor frame -> query anchor frame
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    fitness: float = 0.0
    inlier_rmse: float = 0.0
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    accepted: bool = False
    reason: str = "too_few_points"
    error: str = ""
    residual_translation: float = float("nan")
    residual_rotation_deg: float = float("nan")

    def edge(self, kernel_m: float) -> Edge:
        """The closure as a graph edge under a Cauchy kernel of ``kernel_m`` metres."""
        return Edge(self.source, self.target, self.transform, self.information, "closure", kernel_m)


def map_bounds(poses: np.ndarray, length: float) -> list[tuple[int, int]]:
    """(anchor, last scan) of each local map: a map ends where the drive has left its anchor by
    ``length`` metres (and at the last scan); the next one starts at that scan."""
    bounds, anchor = [], 0
    for scan in range(1, len(poses)):
        away = translation_norm(np.linalg.inv(poses[anchor]) @ poses[scan])
        if away > length or scan == len(poses) - 1:
            bounds.append((anchor, scan))
            anchor = scan
    return bounds or [(0, len(poses) - 1)]


def local_maps(
    sequence: LidarSequence,
    poses: np.ndarray,
    config: GtConfig,
    dynamic: DynamicMasks | None = None,
    on_scan: Callable[[], None] | None = None,
) -> Iterator[LocalMap]:
    """The local maps of :func:`map_bounds`, in order, each built as the scans stream past. A scan
    that cannot be read adds nothing (the registrations reported it)."""
    voxel = config.poses.voxel
    bounds = map_bounds(poses, config.poses.loop_map_length)
    shared = None  # a map's anchor scan is also the last scan of the map before
    for index, (anchor, last) in enumerate(bounds):
        parts = [] if shared is None else [shared]
        for scan in range(anchor + (shared is not None), last + 1):
            try:
                points = full_scan_points(sequence, scan, config.scan, LOCAL_MAP_RADIUS, dynamic)
            except Exception:  # noqa: BLE001 - a scan that cannot be read is in failed_scans
                points = np.zeros((0, 3))
            points = voxel_downsample(points, voxel)
            to_anchor = np.linalg.inv(poses[anchor]) @ poses[scan]
            parts.append(transform_points(points, to_anchor).astype(np.float32))
            if len(parts) > 8:  # keep the map voxelized as it grows
                parts = [voxel_downsample(np.concatenate(parts).astype(np.float64), voxel)]
            if scan == last:
                shared = points.astype(np.float32)
            if on_scan is not None:
                on_scan()
        cloud = voxel_downsample(np.concatenate(parts).astype(np.float64), voxel)
        yield LocalMap(index, anchor, last, cloud.astype(np.float32))


def could_close(poses: np.ndarray, bounds: list[tuple[int, int]]) -> bool:
    """Whether any candidate is possible: maps far enough apart for MapClosures, or earlier maps,
    not adjacent, within LOOP_SEARCH_RADIUS."""
    if len(bounds) > MAP_CLOSURES_SKIP + 1:
        return True
    positions = poses[:, :3, 3]
    for q, (anchor, last) in enumerate(bounds):
        for r_anchor, r_last in bounds[: max(0, q - 1)]:
            here, there = positions[anchor : last + 1], positions[r_anchor : r_last + 1]
            if np.min(np.linalg.norm(here[:, None] - there[None], axis=2)) < LOOP_SEARCH_RADIUS:
                return True
    return False


def verify(closure: Closure, reference: LocalMap, query: LocalMap, config: GtConfig) -> Closure:
    """GICP of the reference map onto the query map from the candidate's transform, coarse to
    fine, and the gate on the share of its structure matched (module docstring)."""
    poses_config = config.poses
    source_points = reference.points.astype(np.float64)
    structure = source_points[source_points[:, 2] > STRUCTURE_HEIGHT]
    if min(len(structure), len(query.points)) < config.gates.min_points:
        return closure
    target = registration_cloud(query.points.astype(np.float64), poses_config)
    source = registration_cloud(source_points, poses_config)
    transform = closure.initial
    try:
        for distance in (*COARSE_CORRESPONDENCES, poses_config.max_correspondence):
            transform = align(source, target, transform, poses_config, distance).transform
    except Exception as error:  # noqa: BLE001 - logged with the closure, the run goes on
        closure.reason, closure.error = "registration_error", f"{type(error).__name__}: {error}"
        return closure
    information, _, rmse, _ = information_matrix(
        source.points, target, transform, poses_config.max_correspondence
    )
    _, fitness, _, _ = information_matrix(structure, target, transform, poses_config.voxel)
    closure.transform, closure.information = transform, information
    closure.fitness, closure.inlier_rmse = fitness, rmse
    if fitness < poses_config.loop_min_fitness:
        closure.reason = "low_fitness"
    else:
        closure.accepted, closure.reason = True, "ok"
    return closure


def _closure(
    reference: LocalMap, query: LocalMap, proposed_by: str, inliers: int, initial: np.ndarray
) -> Closure:
    return Closure(
        reference.index,
        query.index,
        reference.anchor,
        query.anchor,
        (reference.anchor, reference.last, query.anchor, query.last),
        proposed_by,
        inliers,
        np.asarray(initial, dtype=np.float64),
    )


def candidates(
    query: LocalMap,
    maps: list[LocalMap],
    poses: np.ndarray,
    found: list[tuple[int, np.ndarray, int]],
) -> list[Closure]:
    """The query map's candidates: MapClosures' (``found``: reference index, transform, inliers),
    then the earlier maps, not adjacent, that ``poses`` place near it."""
    proposed = {
        reference: _closure(maps[reference], query, "map_closures", inliers, transform)
        for reference, transform, inliers in found
    }
    here = poses[query.anchor : query.last + 1, :3, 3]
    for reference in maps[: max(0, query.index - 1)]:
        if reference.index in proposed:
            continue
        there = poses[reference.anchor : reference.last + 1, :3, 3]
        gap = np.min(np.linalg.norm(here[:, None] - there[None], axis=2))
        if gap < LOOP_SEARCH_RADIUS:
            initial = np.linalg.inv(poses[query.anchor]) @ poses[reference.anchor]
            proposed[reference.index] = _closure(reference, query, "proximity", 0, initial)
    return [proposed[k] for k in sorted(proposed)]


def find_closures(
    sequence: LidarSequence,
    poses: np.ndarray,
    config: GtConfig,
    dynamic: DynamicMasks | None = None,
    on_scan: Callable[[], None] | None = None,
) -> tuple[list[Closure], int]:
    """Every candidate closure of the drive, verified: (closures, local maps)."""
    from map_closures.config import MapClosuresConfig
    from map_closures.map_closures import MapClosures

    bounds = map_bounds(poses, config.poses.loop_map_length)
    if not could_close(poses, bounds):
        return [], len(bounds)  # no scan read
    detector = MapClosures(MapClosuresConfig())
    inliers_threshold = MapClosuresConfig().inliers_threshold
    maps: list[LocalMap] = []
    closures: list[Closure] = []
    for query in local_maps(sequence, poses, config, dynamic, on_scan):
        found = [
            (int(c.source_id), np.asarray(c.pose, dtype=np.float64), int(c.number_of_inliers))
            for c in detector.get_closures(query.index, query.points.astype(np.float64))
            if c.number_of_inliers > inliers_threshold
            and query.index - c.source_id > MAP_CLOSURES_SKIP
        ]
        maps.append(query)
        for closure in candidates(query, maps, poses, found):
            closures.append(verify(closure, maps[closure.reference], query, config))
    return closures, len(maps)


def dataset_edges(dataset: np.ndarray, config: GtConfig) -> list[Edge]:
    """Weak factors holding scans ``[poses] dataset_factor_span`` apart at the dataset's relative
    motion, with ``dataset_factor_sigma`` metres (and as many degrees) of error over a span."""
    span = config.poses.dataset_factor_span
    if not span:
        return []
    sigma = config.poses.dataset_factor_sigma
    information = np.diag([np.radians(sigma) ** -2] * 3 + [sigma**-2] * 3)
    return [
        Edge(i, i + span, np.linalg.inv(dataset[i + span]) @ dataset[i], information, "dataset")
        for i in range(0, len(dataset) - span, span)
    ]


def residual(closure: Closure, poses: np.ndarray) -> tuple[float, float]:
    relative = np.linalg.inv(poses[closure.target]) @ poses[closure.source]
    difference = np.linalg.inv(closure.transform) @ relative
    return translation_norm(difference), rotation_angle_deg(difference)


def close_loops(
    initial: np.ndarray,
    edges: list[Edge],
    closures: list[Closure],
    config: GtConfig,
    on_iteration: Callable[[int, float], None] | None = None,
) -> tuple[np.ndarray, int]:
    """The poses optimised with the accepted closures, from ``initial`` (the graph's solution
    without them), dropping the closure the graph disagrees with most while it is beyond
    ``[poses] loop_max_residual``; returns (poses, solves). Closures dropped are marked
    ``inconsistent``; every closure gets its residual against the final poses."""
    limit = kernel = config.poses.loop_max_residual
    kept = [c for c in closures if c.accepted]
    poses, solves = initial, 0
    while kept:
        poses = optimize(
            initial,
            edges + [c.edge(kernel) for c in kept],
            config.poses.max_correspondence,
            anchor=0,
            on_iteration=on_iteration,
        )
        solves += 1
        worst = max(kept, key=lambda c: residual(c, poses)[0])
        if residual(worst, poses)[0] <= limit:
            break
        worst.accepted, worst.reason = False, "inconsistent"
        kept.remove(worst)
        if solves >= MAX_ROUNDS:  # the rest that disagree go at once, and a last solve
            for closure in [c for c in kept if residual(c, poses)[0] > limit]:
                closure.accepted, closure.reason = False, "inconsistent"
                kept.remove(closure)
            limit = float("inf")
    if not kept and any(e.kind == "dataset" for e in edges):
        poses = optimize(initial, edges, config.poses.max_correspondence, anchor=0)
    elif not kept:
        poses = initial  # nothing closed: the graph's own solution, to the bit
    for closure in closures:
        if closure.reason in ("ok", "inconsistent"):
            closure.residual_translation, closure.residual_rotation_deg = residual(closure, poses)
    return poses, solves
