"""The smear check of estimated poses, before anything is built on them.

Poses estimated from the scans alone have nothing to be compared with; what can be checked is the
map they give. ``smear_check`` builds, in memory, a pose-only (v1) frame at a few evenly spaced
anchors and measures each frame's mean plane variance (MPV, ``gtrefine.core.sharpness``) against
that of its anchor scan alone (a window of one scan: no drift between scans, so the sharp floor
for that place), with the moving points removed as the refinement removed them (labels, or its
free-space masks: without them the trails of moving cars in an unlabelled recording raise the
ratio above the threshold on the true poses). Where the median of ``mpv_ratio`` (or
``mme_gain``) over the anchors exceeds the threshold, the poses are flagged as smeared: a build on
them would double its walls. ``gtrefine quality`` runs the same alarm on every frame of a
finished build.

The result is written as ``smear_check.json`` beside the poses (``OUT/poses/<seq>/``), recorded in
the poses' manifest, and checked by ``SequenceBuild`` (and ``StaticMapBuild``) before any frame
is written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gtrefine.config import GtConfig
from gtrefine.core.sharpness import SharpnessParams, sharpness
from gtrefine.datasets.base import LidarSequence
from gtrefine.io.atomic import atomic_write_json
from gtrefine.io.dynamic_masks import DynamicMasks
from gtrefine.pipeline.preprocess import PreparedScan, ScanCache
from gtrefine.pipeline.window import accumulate, build_anchor, window_indices

CHECK_NAME = "smear_check.json"
ALARM_MEASURES = ("mpv_ratio", "mme_gain")
ACCEPT_OPTION = "--accept-smeared-poses"


@dataclass(frozen=True)
class SmearAlarm:
    """The alarm's settings (``gtrefine quality``'s defaults, docs/quality.md): the sharpness
    neighbourhoods, the measure, its threshold and the anchors a pose check samples."""

    params: SharpnessParams = field(default_factory=lambda: SharpnessParams(radius=0.3))
    measure: str = "mpv_ratio"
    threshold: float = 1.0
    samples: int = 8


def floor_cloud(scan: PreparedScan, build_config: GtConfig) -> np.ndarray:
    """The anchor scan alone through the build's crop, voxel grid and outlier filters (a window
    of one scan)."""
    return accumulate(
        scan.index,
        {scan.index: scan},
        {scan.index: np.eye(4)},
        build_config.window,
        build_config.filters,
        speed=build_config.speed,
    )


def _finite_median(values: list[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.median(finite)) if finite else None


def _alarm_value(points: np.ndarray, floor: np.ndarray, alarm: SmearAlarm) -> float:
    frame, alone = sharpness(points, alarm.params), sharpness(floor, alarm.params)
    if alarm.measure == "mme_gain":
        return float(frame.mme - alone.mme)
    return float(frame.mpv / alone.mpv) if alone.mpv > 0 else float("nan")


def smear_check(
    sequence: LidarSequence,
    build_config: GtConfig,
    alarm: SmearAlarm = SmearAlarm(),
    write_to: str | Path | None = None,
    dynamic: DynamicMasks | None = None,
) -> dict[str, Any]:
    """The smear alarm on pose-only frames at ``alarm.samples`` evenly spaced anchors placed by the
    sequence's poses: each anchor's value, their median, the threshold and the flag (also written as
    JSON to ``write_to``). A median that cannot be measured (no planar points) is not flagged."""
    build = build_config.replace(variant="v1")
    count = len(sequence)
    anchors = sorted({int(a) for a in np.linspace(0, count - 1, min(alarm.samples, count)).round()})
    cache = ScanCache(sequence, build, dynamic)
    values = []
    for anchor in anchors:
        scans = cache.window(window_indices(anchor, count, build.window.half_window))
        points = build_anchor(anchor, scans, sequence.poses, build).points
        values.append(_alarm_value(points, floor_cloud(scans[anchor], build), alarm))
    median = _finite_median(values)
    check = {
        "check": "smear check",
        "poses_file": str(sequence.poses_file),
        "anchors": anchors,
        "alarm_measure": alarm.measure,
        "values": [v if math.isfinite(v) else None for v in values],
        "median": median,
        "threshold": alarm.threshold,
        "smeared": bool(median is not None and median > alarm.threshold),
        "settings": {
            "radius": alarm.params.radius,
            "min_neighbors": alarm.params.min_neighbors,
            "planarity": alarm.params.planarity,
            "min_spread": alarm.params.min_spread,
            "samples": alarm.samples,
        },
    }
    if write_to is not None:
        atomic_write_json(write_to, check)
    return check


def _number(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.3g}"


def with_unconfirmed_gaps(
    check: dict[str, Any], gaps: list[int], scans: list[int] | None = None
) -> dict[str, Any]:
    """The check of estimated poses refined by the graph, with what the graph had to bridge: gaps
    (no accepted registration spans scans i and i + 1) and scans without any accepted
    registration. Nothing confirmed the estimate there (a place where the odometry slipped, which
    the smear median may not see), so either flags the poses too."""
    scans = list(scans or [])
    unconfirmed = bool(gaps) or bool(scans)
    return {
        **check,
        "bridged_gaps": list(gaps),
        "bridged_scans": scans,
        "smeared": check["smeared"] or unconfirmed,
    }


def _listed(values: list[int], text) -> str:
    return ", ".join(text(v) for v in values[:5]) + (", ..." if len(values) > 5 else "")


def _gaps_text(check: dict[str, Any]) -> str:
    gaps, scans = check.get("bridged_gaps") or [], check.get("bridged_scans") or []
    parts = []
    if gaps:
        parts.append(
            "no accepted registration confirms the estimated motion between scans "
            f"{_listed(gaps, lambda i: f'{i}-{i + 1}')} ({len(gaps)} bridged "
            f"gap{'s' if len(gaps) > 1 else ''})"
        )
    if scans:
        parts.append(
            f"scan{'s' if len(scans) > 1 else ''} {_listed(scans, str)} without any accepted "
            "registration (placed by the estimate alone)"
        )
    return "".join(f"; {part}" for part in parts)


def format_check(check: dict[str, Any]) -> str:
    """One line: what was checked, the figure, the threshold and the verdict."""
    verdict = (
        "SMEARED: the ground truth built on these poses would be blurred by drift "
        "(doubled walls); do not trust these poses"
        if check["smeared"]
        else "not smeared"
    )
    accepted = f" (built anyway: {ACCEPT_OPTION})" if check.get("accepted") else ""
    figure = f"median {check['alarm_measure']} {_number(check['median'])}"
    return (
        f"smear check of {check['poses_file']} on {len(check['anchors'])} anchors "
        f"(pose-only windows): {figure} (threshold {check['threshold']:g}){_gaps_text(check)}: "
        f"{verdict}{accepted}"
    )


def refusal_text(check: dict[str, Any], method: str, check_path: Path) -> str:
    """The build's one line when it refuses poses the check flagged."""
    figure = f"median {check['alarm_measure']} {_number(check['median'])}"
    above = check["median"] is not None and check["median"] > check["threshold"]
    relation = "above" if above else "within"
    return (
        f"smear check failed: {figure} {relation} the threshold {check['threshold']:g} on the "
        f"poses estimated by {method} ({check_path}){_gaps_text(check)}; nothing was built. "
        f"Give the recording's poses "
        f"(poses.txt in the sequence folder, or "
        f"--poses FILE), or pass {ACCEPT_OPTION} to build on them anyway"
    )
