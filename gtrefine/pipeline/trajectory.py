"""Trajectory figures of a sequence's poses: ATE, RPE and KITTI's relative error, and their plot.

The reference is the truth where the sequence has it (``poses_true.txt`` beside the scans, which
``gtrefine synth`` writes), else the dataset's poses (``poses.txt``: on SemanticKITTI, SuMa's).
Every pose set is measured against it by :mod:`gtrefine.core.trajectory` (evo's ATE, rigidly
aligned, and RPE; KITTI's devkit error over 100-800 m where the track is long enough), on the
LiDAR poses in the frame of scan 0 (``LidarSequence.poses``: the trajectory of the sensor whose
scans the builds and maps place; on SemanticKITTI these differ from the camera-frame poses of
``poses.txt`` by the calibration ``Tr``).

Outputs (beside a refinement's report, or wherever ``gtrefine trajectory --out`` says):
``trajectory_errors.json`` (one row per pose set, the reference named) and ``trajectory.png``
(the tracks from above, and the aligned error along the track).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from gtrefine.core.trajectory import ate, kitti_error, path_distances, rpe
from gtrefine.datasets import LidarSequence
from gtrefine.errors import DatasetError, PoseError
from gtrefine.io.atomic import atomic_save_figure, atomic_write_json
from gtrefine.io.names import plain_name

TRUE_POSES = "poses_true.txt"
ERRORS_NAME = "trajectory_errors.json"
PLOT_NAME = "trajectory.png"


def reference_poses(sequence: LidarSequence) -> tuple[str, np.ndarray | None]:
    """("truth", poses) where the sequence has ``poses_true.txt``, else ("dataset", its poses,
    None for a recording without poses)."""
    path = sequence.path / TRUE_POSES
    if path.is_file():
        poses = sequence.read_poses(path)
        if len(poses) != len(sequence):
            raise DatasetError(
                f"{path}: {len(poses)} poses but the sequence has {len(sequence)} scans"
            )
        return "truth", poses
    return "dataset", sequence.poses


def trajectory_row(
    name: str, reference: np.ndarray, estimate: np.ndarray, span: int
) -> dict[str, Any]:
    """The figures of one pose set: ATE (m), RPE over 1 and ``span`` frames (where the track is
    longer), KITTI's error (None under 100 m)."""
    errors, _, aligned = ate(reference, estimate)
    row: dict[str, Any] = {
        "poses": name,
        "ate_m": asdict(errors),
        "alignment": "rigid (Umeyama, SE(3))" if aligned else "first pose (straight reference)",
        "end_to_start_m": float(
            np.linalg.norm(estimate[-1, :3, 3] - estimate[0, :3, 3])
            - np.linalg.norm(reference[-1, :3, 3] - reference[0, :3, 3])
        ),
    }
    for delta in sorted({d for d in (1, span) if d < len(reference)}):
        translation, rotation = rpe(reference, estimate, delta)
        row[f"rpe_{delta}"] = {
            "delta_frames": delta,
            "translation_m": asdict(translation),
            "rotation_deg": asdict(rotation),
        }
    kitti = kitti_error(reference, estimate)
    row["kitti"] = None if kitti is None else asdict(kitti)
    return row


def measure_trajectories(
    sequence: LidarSequence, named: dict[str, np.ndarray], span: int
) -> dict[str, Any] | None:
    """Every named pose set against the reference (the dataset's poses are added as a row where
    the reference is the truth); None where there is no reference or a single scan."""
    kind, reference = reference_poses(sequence)
    if reference is None or len(reference) < 2:
        return None
    rows = {}
    if kind == "truth" and sequence.poses is not None:
        rows["dataset"] = sequence.poses
    rows.update(named)
    return {
        "sequence": sequence.name,
        "reference": kind,
        "reference_file": str(sequence.path / TRUE_POSES)
        if kind == "truth"
        else str(sequence.poses_file),
        "frame": "LiDAR poses in the frame of scan 0",
        "scans": len(reference),
        "path_length_m": float(path_distances(reference)[-1]),
        "rows": [trajectory_row(name, reference, poses, span) for name, poses in rows.items()],
    }


def plot_trajectories(
    reference: tuple[str, np.ndarray], named: dict[str, np.ndarray], path: Path, title: str
) -> Path:
    """PNG: the tracks from above (x, y of each pose set as it is, not aligned) and each set's
    rigidly aligned position error along the reference's path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kind, truth = reference
    figure, (top, along) = plt.subplots(1, 2, figsize=(13, 5.5))
    top.plot(truth[:, 0, 3], truth[:, 1, 3], "k-", linewidth=2.2, label=kind, alpha=0.6)
    distance = path_distances(truth)
    for name, poses in named.items():
        (line,) = top.plot(poses[:, 0, 3], poses[:, 1, 3], linewidth=1.2, label=name)
        errors, per_pose, _ = ate(truth, poses)
        along.plot(
            distance, per_pose, color=line.get_color(), label=f"{name}: ATE {errors.rmse:.3g} m"
        )
    top.plot(truth[0, 0, 3], truth[0, 1, 3], "ko", markersize=5)
    top.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title(f"{title}: from above (start: dot)")
    top.legend(loc="best", fontsize=8)
    along.set_xlabel(f"path length of the {kind} (m)")
    along.set_ylabel("aligned position error (m)")
    along.set_yscale("log")
    along.set_title(f"error against the {kind}, rigidly aligned")
    along.grid(alpha=0.3)
    along.legend(loc="best", fontsize=8)
    figure.tight_layout()
    return atomic_save_figure(figure, path)


def write_trajectory_report(
    sequence: LidarSequence, named: dict[str, np.ndarray], span: int, folder: Path
) -> dict[str, Any] | None:
    """Measures the pose sets and writes ``trajectory_errors.json`` and ``trajectory.png`` into
    ``folder``; returns the figures (None, and nothing written, without a reference)."""
    report = measure_trajectories(sequence, named, span)
    if report is None:
        return None
    kind, reference = reference_poses(sequence)
    shown = {"dataset": sequence.poses} if kind == "truth" and sequence.poses is not None else {}
    shown.update(named)
    plot_trajectories((kind, reference), shown, folder / PLOT_NAME, f"sequence {sequence.name}")
    report["files"] = {"errors": str(folder / ERRORS_NAME), "plot": str(folder / PLOT_NAME)}
    atomic_write_json(folder / ERRORS_NAME, report)
    return report


def parse_named_poses(values: list[str]) -> dict[str, Path]:
    """``NAME=FILE`` pairs (``--poses v3=OUT/poses/00/poses_refined.txt``) as {name: path}."""
    named: dict[str, Path] = {}
    for value in values:
        name, sep, path = value.partition("=")
        if not sep or not path:
            raise PoseError(f"--poses {value!r}: give NAME=FILE (e.g. v3=OUT/poses/00/poses.txt)")
        name = plain_name(name, "--poses NAME", PoseError)
        if name in named or name in ("dataset", "truth"):
            raise PoseError(f"--poses {value!r}: the name {name!r} is taken; choose another")
        named[name] = Path(path)
    if not named:
        raise PoseError("no poses to measure: give --poses NAME=FILE at least once")
    return named


def compare_trajectories(
    sequence: LidarSequence, files: dict[str, Path], folder: Path, span: int
) -> dict[str, Any]:
    """``gtrefine trajectory``: each poses file (in the dataset's convention, one pose a scan)
    against the sequence's reference, written into ``folder`` (a real folder, made if missing)."""
    named = {}
    for name, path in files.items():
        if not path.is_file():
            raise PoseError(f"{path}: no such poses file (--poses {name}=FILE)")
        poses = sequence.read_poses(path)
        if len(poses) != len(sequence):
            raise PoseError(
                f"{path}: {len(poses)} poses but sequence {sequence.name} has {len(sequence)} "
                "scans; give the poses of this sequence"
            )
        named[name] = poses
    report = write_trajectory_report(sequence, named, span, folder)
    if report is None:
        raise PoseError(
            f"{sequence.path}: neither {TRUE_POSES} nor the dataset's poses; nothing to measure "
            "the poses against"
        )
    return report
