"""Moving points found by free space, without labels: arrays in, masks out.

A point is judged dynamic when the space it occupies was seen empty by some scan: a ray of that
scan, from its sensor to one of its points, passed through the point's voxel. DUFOMap (Duberg et
al., RA-L 2024; ``pip install dufomap``) integrates the rays of all scans into one octree of
``resolution`` voxels, keeps a voxel free only where no hit lies within ``inflate_hits`` and no
unknown voxel within ``inflate_unknown`` voxels of it (what makes it robust to noise and to small
pose errors), then labels each queried point by its voxel.

The map is built in the frame of the first pose given, so coordinates stay small however far the
sequence has driven (DUFOMap stores float32).

DUFOMap runs on one thread. With more, its ray integration (a TBB reduction) gives verdicts that
differ from run to run by a few points, and a thread count above one, once set, holds for every
later map of the process: a resumed build was then not byte-identical to one built in one go
(docs/notes/dynamics-test.md). The build runs blocks in parallel instead.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from gtrefine.config import DynamicsConfig
from gtrefine.core.geometry import transform_points


def free_space_dynamic(
    ray_points: list[np.ndarray],
    judged_points: list[np.ndarray],
    poses: np.ndarray,
    settings: DynamicsConfig,
) -> list[np.ndarray]:
    """For each scan k, the (N_k,) bool mask of ``judged_points[k]`` lying in free space.

    ``ray_points[k]`` (R_k, 3) are the points of scan k (its own LiDAR frame) whose rays are cast
    from its sensor origin; ``judged_points[k]`` (N_k, 3) the points of scan k to judge (its own
    frame); ``poses[k]`` (4, 4) places scan k. Every scan's rays are integrated before any point is
    judged, so each scan is judged by the free space of all of them, its own included (a scan's own
    rays never free the voxels of its own points, which they end in).
    """
    if len(ray_points) != len(poses) or len(judged_points) != len(poses):
        raise ValueError("one ray cloud, one judged cloud and one pose per scan")
    os.environ.setdefault(
        "GLOG_minloglevel", "2"
    )  # DUFOMap logs its settings at every map otherwise
    from dufomap import dufomap  # a compiled extension: imported where it is used

    to_local = np.linalg.inv(poses[0]) if len(poses) else np.eye(4)
    placements = [to_local @ pose for pose in poses]
    with _signal_handlers_kept():
        mapper = dufomap(
            settings.resolution,
            settings.inflate_hits,
            settings.inflate_unknown,
            num_threads=1,
        )
    for rays, placement in zip(ray_points, placements):
        if len(rays):
            mapper.run(
                _float32(transform_points(rays, placement)), placement, cloud_transform=False
            )
    mapper.oncePropagateCluster(if_propagate=True, if_cluster=False)
    masks = []
    for points, placement in zip(judged_points, placements):
        if not len(points):
            masks.append(np.zeros(0, dtype=bool))
            continue
        labels = np.asarray(
            mapper.segment(
                _float32(transform_points(points, placement)), placement, cloud_transform=False
            )
        )
        masks.append(labels.astype(bool))
    return masks


@contextmanager
def _signal_handlers_kept() -> Iterator[None]:
    """DUFOMap starts Google logging, which installs its own handler of SIGTERM (it prints a stack
    and kills the process): the handler Python had (the CLI's, that records an interrupted run)
    is put back. Only the main thread can set handlers; elsewhere (a Dask worker's thread) there
    is none of ours to keep."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    saved = signal.getsignal(signal.SIGTERM)
    try:
        yield
    finally:
        if saved is not None:
            signal.signal(signal.SIGTERM, saved)


def _float32(points: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(points, dtype=np.float32)


def block_ranges(count: int, block_scans: int, context_scans: int) -> list[tuple[range, range]]:
    """(judged scans, mapped scans) of each block of a sequence of ``count`` scans: blocks of
    ``block_scans`` consecutive scans, each judged by a map of its own scans and ``context_scans``
    more on either side. They depend on the sequence's length and the settings only, so that a
    scan's mask is the same whatever the number of workers and wherever a run was interrupted."""
    blocks = []
    for start in range(0, count, block_scans):
        judged = range(start, min(count, start + block_scans))
        mapped = range(max(0, start - context_scans), min(count, judged.stop + context_scans))
        blocks.append((judged, mapped))
    return blocks


def split_against_labels(dynamic: np.ndarray, moving_label: np.ndarray) -> tuple[int, int]:
    """(points judged dynamic that the labels call moving, those the labels call static)."""
    return int((dynamic & moving_label).sum()), int((dynamic & ~moving_label).sum())
