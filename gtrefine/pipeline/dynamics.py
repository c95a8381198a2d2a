"""The dynamics step: which points of each scan move, judged once per sequence before the frames.

``[dynamics] method`` (resolved by ``GtConfig.for_sequence``): ``labels`` drops the moving classes
in the per-scan preparation as before; ``free-space`` and ``both`` also judge every raw point of
every scan by DUFOMap (:mod:`gtrefine.core.dynamics`), with the scans placed by the poses the build
uses (the dataset's for v1 and v2, the refined ones for v3, the poses being refined for
``gtrefine poses``). Scans are judged in fixed blocks of ``block_scans``, each by a map of its scans
and ``context_scans`` more on either side (what a window of ``2 * 17 + 1`` scans sees), so that
each scan's rays are integrated about ``1 + 2 * context / block`` times instead of once per window
containing it, and the result does not depend on workers or interruptions. A point judged dynamic
is left out of the prepared scan, so it is dropped from every frame whose window holds its scan;
the scans on disk are never touched.

Blocks are written to ``dynamics/`` beside the output (:mod:`gtrefine.io.dynamic_masks`) and
reused by a resume while their key (settings, poses, inputs) is the same. The per-scan counts give
each frame's figures: points of its window's prepared scans removed as dynamic, split against the
labels where there are labels (``dynamics_log.parquet`` and the manifest).
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from gtrefine.config import GtConfig, ScanConfig
from gtrefine.core.dynamics import block_ranges, free_space_dynamic, split_against_labels
from gtrefine.core.filters import range_mask, voxel_downsample
from gtrefine.datasets import SequenceSource
from gtrefine.datasets.semantickitti import moving_mask
from gtrefine.errors import BuildError
from gtrefine.io.atomic import atomic_write_parquet
from gtrefine.io.dynamic_masks import (
    STAT_COLUMNS,
    DynamicMasks,
    block_name,
    read_block,
    write_block,
)
from gtrefine.pipeline.preprocess import prepared_mask
from gtrefine.pipeline.progress import progress_bar
from gtrefine.pipeline.runners import Runner

DYNAMICS_DIR = "dynamics"
DYNAMICS_LOG_NAME = "dynamics_log.parquet"


@dataclass
class DynamicsStep:
    """What the step made: the masks (None where free space is not used) and per-scan counts."""

    method: str
    folder: Path
    key: str
    masks: DynamicMasks | None
    stats: np.ndarray  # (scans, 4): STAT_COLUMNS, -1 where it does not apply
    judged: int  # scans of the blocks this run needed
    blocks: int
    blocks_made: int
    wall_s: float


def dynamics_key(config: GtConfig, scan: ScanConfig, inputs: dict[str, Any]) -> str:
    """What the masks and counts of a sequence depend on."""
    text = json.dumps(
        {"dynamics": config.dynamics.to_dict(), "scan": scan.to_dict(), "inputs": inputs},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(text.encode()).hexdigest()


def judge_block(
    source: SequenceSource,
    config_values: dict[str, Any],
    scan_values: dict[str, Any],
    judged: range,
    mapped: range,
    path: str,
    key: str,
) -> int:
    """Worker task: the masks and counts of the scans ``judged``, by a map of the scans ``mapped``,
    written to the block file ``path``; returns the number of scans judged."""
    config = GtConfig.from_dict(config_values)
    scan_config = ScanConfig.from_dict(scan_values)
    settings = config.dynamics
    sequence = source.open()
    scans = {j: _read_scan(sequence, j) for j in mapped if settings.uses_free_space or j in judged}
    masks: dict[int, np.ndarray | None] = {j: None for j in judged}
    if settings.uses_free_space:
        if sequence.poses is None:
            raise BuildError(
                f"{sequence.poses_file}: free-space dynamics needs poses to place the scans"
            )
        rays = [
            _ray_points(scans[j], scan_config.min_range, settings.max_range, settings.resolution)
            for j in mapped
        ]
        near = {j: range_mask(scans[j], 0.0, scan_config.crop_radius) for j in judged}
        judged_points = [
            scans[j][near[j], :3].astype(np.float64) if j in judged else np.zeros((0, 3))
            for j in mapped
        ]
        found = free_space_dynamic(
            rays, judged_points, sequence.poses[mapped.start : mapped.stop], settings
        )
        for j in judged:  # points beyond the preparation's crop are never kept: not judged
            masks[j] = np.zeros(len(scans[j]), dtype=bool)
            masks[j][near[j]] = found[j - mapped.start]
    readable = {j: scans[j] is not UNREADABLE for j in judged}
    stats = np.array(
        [
            _scan_stats(sequence, j, scans[j], masks[j], scan_config, settings.uses_labels)
            if readable[j]
            else [0, 0, 0, 0]
            for j in judged
        ],
        dtype=np.int64,
    ).reshape(-1, 4)
    write_block(
        Path(path),
        key,
        [masks[j] if readable[j] else None for j in judged],
        [len(scans[j]) if readable[j] else -1 for j in judged],
        stats,
    )
    return len(judged)


UNREADABLE = np.zeros(
    (0, 4), np.float32
)  # a scan that does not read: no rays, no mask (its frames fail)


def _read_scan(sequence: Any, index: int) -> np.ndarray:
    try:
        return sequence.scan(index)
    except Exception:  # noqa: BLE001 - its frames fail with its error; a rerun redoes the block
        return UNREADABLE


def _ray_points(
    scan: np.ndarray, min_range: float, max_range: float, resolution: float
) -> np.ndarray:
    """The points a scan casts rays to: within [min_range, max_range] of its sensor, one a voxel."""
    return voxel_downsample(
        scan[range_mask(scan, min_range, max_range), :3].astype(np.float64), resolution
    )


def _scan_stats(
    sequence: Any,
    index: int,
    scan: np.ndarray,
    dynamic: np.ndarray | None,
    config: ScanConfig,
    uses_labels: bool,
) -> list[int]:
    labels = sequence.labels(index, len(scan))
    camera = sequence.lidar_to_image if config.use_frustum else None
    keep, _ = prepared_mask(scan, None, camera, config.image_size(sequence.image_size), config)
    moving = moving_mask(labels) & keep if labels is not None else None
    if dynamic is None:
        free = [-1, -1, -1]
    elif moving is None:
        free = [int((dynamic & keep).sum()), -1, -1]
    else:
        free = [int((dynamic & keep).sum()), *split_against_labels(dynamic & keep, moving)]
    by_labels = (
        int(moving.sum()) if moving is not None and uses_labels and config.drop_moving else -1
    )
    return [*free, by_labels]


@dataclass(frozen=True)
class DynamicsJob:
    """How the step's blocks are judged: the sequence's source, the runner of the block tasks
    (one thread each, see :mod:`gtrefine.core.dynamics`), and whether to show a progress bar."""

    source: SequenceSource
    runner: Runner
    progress: bool


def run_dynamics(
    job: DynamicsJob,
    count: int,
    needed: range,
    folder: Path,
    config: GtConfig,
    scan: ScanConfig,
    inputs: dict[str, Any],
) -> DynamicsStep:
    """Judges (or reuses) the blocks holding the scans ``needed`` of a sequence of ``count`` scans
    into ``folder``; ``scan`` are the preparation settings the masks and counts refer to. Blocks of
    another key are made again. Scans of blocks not needed have counts of 0."""
    started = time.time()
    settings = config.dynamics
    key = dynamics_key(config, scan, inputs)
    folder.mkdir(parents=True, exist_ok=True)
    blocks = _needed_blocks(folder, count, needed, settings.block_scans, settings.context_scans)
    todo = [
        (judged, mapped)
        for judged, mapped in blocks
        if not _reusable(folder / block_name(judged), key)
    ]
    tasks = _block_tasks(job, todo, folder, config, scan, key)
    total = sum(len(judged) for judged, _ in blocks)
    initial = total - sum(len(judged) for judged, _ in todo)
    with progress_bar(job.progress, total, "dynamics (free space)", initial=initial) as bar:
        for _, judged_count in job.runner(judge_block, tasks):
            bar.update(judged_count)
    stats = _block_stats(folder, key, blocks, count)
    masks = (
        DynamicMasks(folder, key, settings.block_scans, count) if settings.uses_free_space else None
    )
    return DynamicsStep(
        settings.method,
        folder,
        key,
        masks,
        stats,
        total,
        len(blocks),
        len(todo),
        time.time() - started,
    )


def _needed_blocks(
    folder: Path, count: int, needed: range, block_scans: int, context_scans: int
) -> list[tuple[range, range]]:
    """The (judged, mapped) blocks of a sequence of ``count`` scans that hold scans ``needed``;
    files in ``folder`` that are no block of the sequence are removed."""
    blocks = block_ranges(count, block_scans, context_scans)
    names = {block_name(judged) for judged, _ in blocks}
    for stale in folder.iterdir():  # blocks of a sequence of another length, temporary files
        if stale.name not in names and (stale.is_file() or stale.is_symlink()):
            stale.unlink()
    return [
        (judged, mapped)
        for judged, mapped in blocks
        if judged.start < needed.stop and needed.start < judged.stop
    ]


def _block_tasks(
    job: DynamicsJob,
    todo: list[tuple[range, range]],
    folder: Path,
    config: GtConfig,
    scan: ScanConfig,
    key: str,
) -> list[tuple[int, tuple]]:
    """The runner's tasks of ``judge_block`` for the blocks ``todo``, by their first scan."""
    return [
        (
            judged.start,
            (
                job.source,
                config.to_dict(),
                scan.to_dict(),
                judged,
                mapped,
                str(folder / block_name(judged)),
                key,
            ),
        )
        for judged, mapped in todo
    ]


def _block_stats(
    folder: Path, key: str, blocks: list[tuple[range, range]], count: int
) -> np.ndarray:
    """The per-scan counts of the ``blocks`` written with ``key`` (0 for scans of other blocks)."""
    stats = np.zeros((count, 4), dtype=np.int64)
    for judged, _ in blocks:
        block = read_block(folder / block_name(judged), key)
        if block is None:
            raise BuildError(
                f"{folder / block_name(judged)}: not written by the dynamics step; rerun to resume"
            )
        stats[judged.start : judged.stop] = block.stats
    return stats


def _reusable(path: Path, key: str) -> bool:
    """A block made with ``key`` in which every scan read (one with unreadable scans is redone)."""
    block = read_block(path, key)
    return block is not None and bool((block.points >= 0).all())


def frame_figures(stats: np.ndarray, anchors: list[int], half_window: int) -> dict[str, list[int]]:
    """Per frame, the sums of its window's per-scan counts (-1 where a count does not apply)."""
    count = len(stats)
    sums = np.concatenate([np.zeros((1, 4), np.int64), np.cumsum(np.maximum(stats, 0), axis=0)])
    applies = (stats >= 0).all(axis=0) if count else np.zeros(4, bool)
    figures: dict[str, list[int]] = {"frame": [int(a) for a in anchors]}
    for column, name in enumerate(STAT_COLUMNS):
        values = [
            int(
                sums[min(count, a + half_window + 1), column]
                - sums[max(0, a - half_window), column]
            )
            for a in anchors
        ]
        figures[name] = values if applies[column] else [-1] * len(anchors)
    return figures


def figures_table(sequence: str, figures: dict[str, list[int]]) -> pa.Table:
    columns = {
        "sequence": pa.array([sequence] * len(figures["frame"]), pa.string()),
        "frame": pa.array(figures["frame"], pa.int32()),
    }
    columns.update({name: pa.array(figures[name], pa.int64()) for name in STAT_COLUMNS})
    return pa.table(columns)


def figures_summary(figures: dict[str, list[int]]) -> dict[str, Any]:
    """Totals and per-frame medians of the figures that apply."""
    summary: dict[str, Any] = {}
    for name in STAT_COLUMNS:
        values = np.array(figures[name])
        if len(values) and (values >= 0).all():
            summary[name] = {
                "total": int(values.sum()),
                "median_per_frame": float(np.median(values)),
                "max_per_frame": int(values.max()),
            }
    return summary


def dynamics_step(
    job: DynamicsJob,
    count: int,
    anchors: range,
    folder: Path,
    config: GtConfig,
    inputs: dict[str, Any],
) -> DynamicsStep | None:
    """The build's dynamics step into ``folder/dynamics`` for the windows of ``anchors`` (None for
    ``method = "none"``)."""
    if config.dynamics.method == "none":
        return None
    half = config.window.half_window
    needed = range(max(0, anchors.start - half), min(count, anchors.stop + half))
    try:
        return run_dynamics(job, count, needed, folder / DYNAMICS_DIR, config, config.scan, inputs)
    except BuildError:
        raise
    except Exception as error:  # the machinery or a scan failing: nothing of the frames is lost
        raise BuildError(
            f"the dynamics step stopped ({type(error).__name__}: {error}); the blocks finished "
            f"so far are kept in {folder / DYNAMICS_DIR}: rerun the same command to resume"
        ) from error


def record_dynamics(
    step: DynamicsStep, folder: Path, sequence: str, frames: list[int], half_window: int
) -> dict[str, Any]:
    """Writes ``dynamics_log.parquet`` (one row a frame) and returns the manifest's record."""
    figures = frame_figures(step.stats, frames, half_window)
    atomic_write_parquet(folder / DYNAMICS_LOG_NAME, figures_table(sequence, figures))
    scans = step.judged
    return {
        "method": step.method,
        "log": DYNAMICS_LOG_NAME,
        "blocks": step.blocks,
        "blocks_made": step.blocks_made,
        "wall_s": round(step.wall_s, 3),
        "seconds_per_scan": round(step.wall_s / scans, 4)
        if scans and step.blocks_made == step.blocks
        else None,
        "summary": figures_summary(figures),
        "per_frame": figures,
    }


def report_dynamics(record: dict[str, Any]) -> None:
    """One line on the terminal: what the step removed."""
    summary = record["summary"]
    frames = len(record["per_frame"]["frame"])
    parts = []
    if "free_space" in summary:
        free = summary["free_space"]
        parts.append(
            f"{free['total']:,} window points judged dynamic by free space over {frames} frames "
            f"(median {free['median_per_frame']:,.0f} a frame)"
        )
        if "free_space_labelled_moving" in summary:
            parts.append(
                f"against the labels: {summary['free_space_labelled_moving']['total']:,} labelled "
                f"moving, {summary['free_space_labelled_static']['total']:,} labelled static"
            )
    if "labels" in summary:
        parts.append(f"{summary['labels']['total']:,} window points removed by label")
    print(
        f"notice: dynamics ({record['method']}): {'; '.join(parts) or 'nothing removed'} "
        f"({record['log']})",
        file=sys.stderr,
    )
