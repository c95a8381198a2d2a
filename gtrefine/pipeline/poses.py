"""Pose refinement once per sequence, the first half of variant v3: ``OUT/poses/<seq>/``.

Every scan is registered by GICP on its full 360 degrees (no frustum), cropped to
``[poses] crop_radius`` and voxelized at ``[poses] voxel`` (moving classes and ego-car returns
removed as for the window, by the ``[scan]`` settings). Methods:

- ``graph`` (default): each scan with each of its next ``[poses] graph_neighbors`` scans,
  initialised
  from the dataset's relative motion, every registration independent (parallel over workers),
  gated (``[gates]``) on the correction it makes to that motion; then a global pose-graph
  optimisation of all
  accepted registrations, scan 0 kept at its dataset pose. Where rejections leave the graph in two
  pieces, the dataset's relative motion bridges the gap.
- ``sequential``: each scan against the union of its last ``[poses] reference_scans`` refined scans,
  initialised with its predecessor's correction applied to the dataset's relative motion, gated on
  the increment; a rejected scan keeps that initial guess.
- ``kiss-icp``: poses from scratch by KISS-ICP (its ``[kiss]`` settings), for sequences without
  ``poses.txt`` (see :mod:`gtrefine.pipeline.odometry`), not refined.

A sequence without poses gets them first from odometry (``[poses] estimator``, gicp by default:
:mod:`gtrefine.pipeline.estimate`), which ``graph`` or ``sequential`` then refine as dataset poses;
the refined poses of an estimate are smear-checked (:mod:`gtrefine.pipeline.pose_check`).

Outputs: ``poses_refined.txt`` (KITTI camera-frame poses, usable as ``gtrefine build --poses``),
``registration_log.parquet`` (one row per registration, :mod:`gtrefine.io.registration_log`),
``config.toml`` and ``poses_manifest.json`` (written last: a folder without a complete manifest is
refined again). Finished refinements are reused while inputs, method and pose settings (the
``[poses]``, ``[gates]``, ``[kiss]`` sections and ``[scan] min_range`` and ``drop_moving``) stay the
same. ``PoseRefinement(config, options).run()`` runs it (see :class:`PoseRefinement`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from gtrefine.config import CONFIG_HEADER, GtConfig, to_toml
from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import rotation_angle_deg, transform_points, translation_norm
from gtrefine.core.gicp import RegistrationCloud, align, registration_cloud, union_cloud
from gtrefine.core.icp import gate
from gtrefine.core.posegraph import Edge, optimize, uncovered_gaps
from gtrefine.datasets import LidarSequence, SequenceSource, sequence_name
from gtrefine.errors import PoseError
from gtrefine.io.atomic import atomic_write_json, atomic_write_parquet, atomic_write_text
from gtrefine.io.closure_log import CLOSURE_LOG_NAME, closure_table
from gtrefine.io.dynamic_masks import DynamicMasks
from gtrefine.io.names import plain_name
from gtrefine.io.provenance import code_version, file_sha256
from gtrefine.io.registration_chunks import (
    CHUNKS_DIR,
    chunk_files,
    chunk_metadata,
    chunk_name,
    read_chunk,
    write_chunk,
)
from gtrefine.io.registration_log import REASONS, REGISTRATION_LOG_NAME, Registration, log_table
from gtrefine.io.safe import real_dir, refuse_links_inside
from gtrefine.pipeline.dynamics import DYNAMICS_DIR, DynamicsJob, run_dynamics
from gtrefine.pipeline.estimate import estimate_poses
from gtrefine.pipeline.job import ResumableJob
from gtrefine.pipeline.loops import Closure, close_loops, dataset_edges, find_closures
from gtrefine.pipeline.odometry import kiss_icp_poses
from gtrefine.pipeline.options import RunOptions
from gtrefine.pipeline.pose_check import CHECK_NAME, smear_check, with_unconfirmed_gaps
from gtrefine.pipeline.preprocess import full_scan_points
from gtrefine.pipeline.progress import progress_bar
from gtrefine.pipeline.runners import make_runner, threads_per_task, usable_cores
from gtrefine.pipeline.trajectory import write_trajectory_report

METHODS = ("graph", "sequential", "kiss-icp")
DEFAULT_METHOD = "graph"
POSES_DIR = "poses"
POSES_NAME = "poses_refined.txt"
MANIFEST_NAME = "poses_manifest.json"
CONFIG_NAME = "config.toml"


@dataclass
class RefinedPoses:
    """What a pose refinement made (or found already made): ``PoseRefinement.run()``'s result."""

    folder: Path
    method: str
    reused: bool
    scans: int
    registrations: int
    accepted: int
    by_reason: dict[str, int]
    max_change_m: float  # largest move of a scan's sensor from the sequence's poses (0 without any)
    max_change_deg: float
    wall_s: float
    failed_scans: dict[int, str] = field(
        default_factory=dict
    )  # scans that could not be read: index -> error
    smear_check: dict[str, Any] | None = None  # the check of estimated poses, pose_check.py
    estimator: str | None = None  # the odometry that estimated the poses (no poses.txt)
    trajectory: dict[str, Any] | None = None  # ATE, RPE, KITTI error (pipeline/trajectory.py)

    @property
    def estimated_by(self) -> str:
        """Which odometry made the poses, and which method refined them, in words."""
        if self.estimator is None or self.estimator == self.method:
            return self.method
        return f"{self.estimator} odometry, refined by {self.method}"

    @property
    def poses_path(self) -> Path:
        return self.folder / POSES_NAME

    @property
    def log_path(self) -> Path:
        return self.folder / REGISTRATION_LOG_NAME


def scan_cloud(
    sequence: LidarSequence,
    index: int,
    config: GtConfig,
    threads: int = 1,
    dynamic: DynamicMasks | None = None,
) -> RegistrationCloud:
    points = full_scan_points(sequence, index, config.scan, config.poses.crop_radius, dynamic)
    return registration_cloud(voxel_downsample(points, config.poses.voxel), config.poses, threads)


def not_registered(
    source: int,
    target: int,
    target_scans: int,
    source_points: int,
    target_points: int,
    initial: np.ndarray,
    reason: str,
    error: str = "",
) -> Registration:
    return Registration(
        source,
        target,
        target_scans,
        source_points,
        target_points,
        initial,
        initial,
        0.0,
        0.0,
        np.zeros((6, 6)),
        0.0,
        0.0,
        0.0,
        False,
        reason,
        error,
    )


def register_pair(
    source: RegistrationCloud,
    target: RegistrationCloud,
    initial: np.ndarray,
    config: GtConfig,
    source_index: int,
    target_index: int,
    target_scans: int = 1,
) -> Registration:
    """GICP of ``source`` onto ``target`` from ``initial``, gated on the correction it makes to
    ``initial``
    (in the source scan's frame, as v2 gates its corrections)."""
    if len(source) < config.gates.min_points or len(target) < config.gates.min_points:
        return not_registered(
            source_index,
            target_index,
            target_scans,
            len(source),
            len(target),
            initial,
            "too_few_points",
        )
    alignment = align(source, target, initial, config.poses)
    correction = np.linalg.inv(initial) @ alignment.transform
    accepted, reason, translation, rotation, displacement = gate(
        correction, source.points, config.gates
    )
    return Registration(
        source_index,
        target_index,
        target_scans,
        len(source),
        len(target),
        initial,
        alignment.transform,
        alignment.fitness,
        alignment.inlier_rmse,
        alignment.information,
        translation,
        rotation,
        displacement,
        accepted,
        reason,
    )


CHUNK_MAX_SCANS = 100  # source scans a chunk of registrations holds at most (see graph_chunks)


def graph_chunks(count: int, neighbors: int) -> list[range]:
    """Contiguous runs of source scans, a chunk each: at least 4K long (each chunk prepares K scans
    its neighbour also prepares), at most CHUNK_MAX_SCANS (what an interruption loses), about an
    eighth of a short sequence (to share it among workers). They depend on the sequence's length
    and K only, so that a resumed run finds the chunks of the interrupted one whatever --workers."""
    length = max(4 * neighbors, min(CHUNK_MAX_SCANS, math.ceil(count / 8)))
    return [range(start, min(count, start + length)) for start in range(0, count, length)]


def scan_error_text(sequence: LidarSequence, index: int, error: BaseException) -> str:
    """One line naming the scan's file (where the reader knows it) and what went wrong."""
    paths = getattr(sequence, "scan_paths", None)
    name = str(paths[index]) if paths is not None and 0 <= index < len(paths) else f"scan {index}"
    text = " ".join(str(error).split()) or type(error).__name__
    return text if name in text else f"{name}: {type(error).__name__}: {text}"


def _failed_pair(
    pair: tuple[int, int],
    scan_i: RegistrationCloud | None,
    scan_j: RegistrationCloud | None,
    initial: np.ndarray,
    status: str,
    reason: str,
) -> Registration:
    """The row of a registration that did not run or raised: point counts of the clouds read (0
    for one that could not be), the initial guess kept, and why."""
    return not_registered(
        pair[0],
        pair[1],
        1,
        len(scan_i) if scan_i is not None else 0,
        len(scan_j) if scan_j is not None else 0,
        initial,
        status,
        reason,
    )


def graph_chunk(
    source: SequenceSource,
    config_values: dict[str, Any],
    sources: range,
    threads: int,
    path: str,
    key: str,
    dynamic: DynamicMasks | None = None,
) -> tuple[int, dict[int, str]]:
    """Worker task: the registrations of the scans ``sources`` (contiguous) with their next K scans,
    written to the chunk file ``path``; returns (scans, the scans that could not be read).

    Streaming: it holds at most the K + 1 prepared clouds its current registrations need. A scan
    that cannot be read or prepared fails the registrations it is in (``scan_error``), a
    registration that raises fails alone (``registration_error``); the chunk is written anyway."""
    config = GtConfig.from_dict(config_values)
    sequence = source.open()
    count, neighbors, poses = len(sequence), config.poses.graph_neighbors, sequence.poses
    clouds: dict[int, RegistrationCloud | None] = {}
    scan_errors: dict[int, str] = {}

    def cloud(index: int) -> RegistrationCloud | None:
        if index not in clouds:
            try:
                clouds[index] = scan_cloud(sequence, index, config, threads, dynamic)
            except Exception as error:  # noqa: BLE001 - reported by scan, the run goes on
                clouds[index] = None
                scan_errors[index] = scan_error_text(sequence, index, error)
        return clouds[index]

    rows: list[Registration] = []
    for i in sources:
        for stale in [k for k in clouds if k < i]:
            del clouds[stale]
        for j in range(i + 1, min(count, i + neighbors + 1)):
            initial = np.linalg.inv(poses[j]) @ poses[i]
            scan_i, scan_j = cloud(i), cloud(j)
            if scan_i is None or scan_j is None:
                bad = i if scan_i is None else j
                reason = scan_errors[bad]
                rows.append(_failed_pair((i, j), scan_i, scan_j, initial, "scan_error", reason))
                continue
            try:
                rows.append(register_pair(scan_i, scan_j, initial, config, i, j))
            except Exception as error:  # noqa: BLE001
                reason = f"{type(error).__name__}: {' '.join(str(error).split())}"
                rows.append(
                    _failed_pair((i, j), scan_i, scan_j, initial, "registration_error", reason)
                )
    clouds.clear()
    write_chunk(path, rows, scan_errors, key)
    return len(sources), scan_errors


GRAPH_ONLY_KEYS = ("loop_", "dataset_factor_")  # [poses] keys the registrations do not read


def _chunk_key(config: GtConfig, inputs: dict[str, Any]) -> str:
    """What a chunk's registrations depend on: the pose settings (but the loop closures' and the
    dataset factors', which only the graph reads) and the inputs."""
    settings = config.pose_settings()
    settings["poses"] = {
        k: v for k, v in settings["poses"].items() if not k.startswith(GRAPH_ONLY_KEYS)
    }
    text = json.dumps({"config": settings, "inputs": inputs}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def chunks_to_redo(chunk_dir: Path, chunks: list[range], key: str) -> list[range]:
    """The chunks without a chunk file made with ``key`` and free of scan errors."""
    existing = chunk_files(chunk_dir)
    todo = []
    for chunk in chunks:
        name = chunk_name(chunk)
        metadata = chunk_metadata(existing[name]) if name in existing else None
        if metadata is None or metadata[0] != key or metadata[1]:
            todo.append(chunk)
    return todo


def read_chunks(chunk_dir: Path, chunks: list[range]) -> tuple[list[Registration], dict[int, str]]:
    """Every registration of the chunks, in scan order (the graph must not depend on the order the
    chunks finished in), and the scans that could not be read."""
    registrations: list[Registration] = []
    scan_errors: dict[int, str] = {}
    for chunk in chunks:
        path = chunk_dir / chunk_name(chunk)
        registrations.extend(read_chunk(path))
        metadata = chunk_metadata(path)
        scan_errors.update(metadata[1] if metadata else {})
    registrations.sort(key=lambda r: (r.source, r.target))
    return registrations, scan_errors


def graph_edges(
    sequence: LidarSequence, registrations: list[Registration]
) -> tuple[list[Edge], list[int], list[int]]:
    """The accepted registrations as edges, plus the dataset's relative motion (weighted as a
    typical
    odometry registration) for each scan no accepted registration touches and across each gap;
    returns (edges, gaps bridged, scans bridged)."""
    count = len(sequence)
    edges = [
        Edge(r.source, r.target, r.transform, r.information) for r in registrations if r.accepted
    ]
    weight = _typical_information(edges)
    touched = {e.source for e in edges} | {e.target for e in edges}
    isolated = [i for i in range(count) if i not in touched] if count > 1 else []
    for i in isolated:  # a scan without any accepted registration follows the dataset's motion
        low = i - 1 if i > 0 else 0
        edges.append(
            Edge(low, low + 1, np.linalg.inv(sequence.poses[low + 1]) @ sequence.poses[low], weight)
        )
    gaps = uncovered_gaps(count, edges)
    edges += [
        Edge(i, i + 1, np.linalg.inv(sequence.poses[i + 1]) @ sequence.poses[i], weight)
        for i in gaps
    ]
    return edges, gaps, isolated


def _typical_information(edges: list[Edge]) -> np.ndarray:
    """The weight of a bridging edge: the element-wise median information of the accepted odometry
    registrations (of all accepted ones if none), the identity if nothing was accepted."""
    odometry = [e.information for e in edges if e.is_odometry] or [e.information for e in edges]
    return np.median(np.array(odometry), axis=0) if odometry else np.eye(6)


def sequential_poses(
    sequence: LidarSequence,
    config: GtConfig,
    progress: bool,
    dynamic: DynamicMasks | None = None,
) -> tuple[np.ndarray, list[Registration], dict[str, Any]]:
    threads = usable_cores()
    dataset = sequence.poses
    refined = dataset.copy()
    clouds: dict[int, RegistrationCloud] = {0: scan_cloud(sequence, 0, config, threads, dynamic)}
    registrations = [not_registered(0, -1, 0, len(clouds[0]), 0, np.eye(4), "no_reference")]
    with progress_bar(progress, len(sequence), f"poses (sequential) seq {sequence.name}") as bar:
        bar.update(1)
        for i in range(1, len(sequence)):
            clouds[i] = scan_cloud(sequence, i, config, threads, dynamic)
            references = range(max(0, i - config.poses.reference_scans), i)
            for stale in [k for k in clouds if k < references.start]:
                del clouds[stale]
            to_previous = np.linalg.inv(refined[i - 1])
            target = union_cloud(
                [transform_points(clouds[k].points, to_previous @ refined[k]) for k in references],
                config.poses,
                threads,
            )
            initial = np.linalg.inv(dataset[i - 1]) @ dataset[i]
            registration = register_pair(
                clouds[i], target, initial, config, i, i - 1, len(references)
            )
            registrations.append(registration)
            refined[i] = refined[i - 1] @ (
                registration.transform if registration.accepted else initial
            )
            bar.update(1)
    return refined, registrations, {}


def _pose_change(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    changes = [np.linalg.inv(b) @ a for b, a in zip(before, after)]
    return (
        max((translation_norm(c) for c in changes), default=0.0),
        max((rotation_angle_deg(c) for c in changes), default=0.0),
    )


def _summary(folder: Path, manifest: dict[str, Any], reused: bool) -> RefinedPoses:
    log = manifest["registrations"]
    return RefinedPoses(
        folder,
        manifest["method"],
        reused,
        manifest["inputs"]["scans"],
        log["total"],
        log["accepted"],
        log["by_reason"],
        manifest["change"]["max_translation_m"],
        manifest["change"]["max_rotation_deg"],
        manifest["run"]["wall_s"],
        {int(k): v for k, v in manifest.get("failed_scans", {}).items()},
        manifest.get("smear_check"),
        "kiss-icp"
        if manifest["method"] == "kiss-icp"
        else manifest.get("estimate", {}).get("estimator"),
        manifest.get("trajectory"),
    )


def _inputs(root: str | os.PathLike, sequence: LidarSequence, method: str) -> dict[str, Any]:
    """What a refinement by ``method`` reads: kiss-icp ignores the sequence's poses."""
    with_poses = sequence.poses is not None and method != "kiss-icp"
    return {
        "root": str(Path(root).resolve()),
        "sequence": sequence.name,
        "poses_file": str(sequence.poses_file.resolve()) if with_poses else None,
        "poses_sha256": file_sha256(sequence.poses_file) if with_poses else None,
        "scans": len(sequence),
        "labels": sequence.has_labels,
    }


class PoseRefinement:
    """The refinement (or reuse) of a sequence's poses into ``OUT/poses/<seq>/``.

    ``options.method`` None takes the finished refinement already there whatever its method, or
    else ``graph`` (on the poses of ``[poses] estimator`` for a sequence without poses);
    ``options.poses_file`` replaces the sequence's ``poses.txt`` as the poses to refine. The graph
    method's registrations run on ``options.backend`` (local processes or a Dask cluster,
    :mod:`gtrefine.pipeline.runners`) and are kept in chunks, so an interrupted refinement
    resumes; scans that cannot be read are bridged with the dataset's motion and listed in
    ``failed_scans`` (the manifest then says ``incomplete``, and a rerun redoes the registrations
    they touched). ``run()`` lists the steps.
    """

    def __init__(self, config: GtConfig, options: RunOptions):
        if options.method is not None and options.method not in METHODS:
            raise PoseError(f"--method {options.method!r}: choose one of {', '.join(METHODS)}")
        if options.root is None or options.seq is None:
            raise PoseError(
                "a pose refinement needs a dataset root (--root) and a sequence (--seq)"
            )
        if options.method == "kiss-icp" and options.poses_file is not None:
            raise PoseError(
                "--method kiss-icp estimates the poses from the scans alone; it takes no --poses "
                "file"
            )
        sequence_name(options.seq, options.dataset)  # before any work: it names the output folder
        self.config = config
        self.options = options
        self.started = time.time()
        self.details: dict[str, Any] = {}
        self.scan_errors: dict[int, str] = {}

    def run(self) -> RefinedPoses:
        self.open_inputs()
        finished = self.finished_refinement()
        if finished is not None:
            return self.recorded_check(_summary(self.folder, finished, reused=True))
        self.choose_method()
        self.folder = real_dir(
            self.options.out, POSES_DIR, self.folder.name
        )  # real folders, never links
        with self.job.lock():  # one refinement of a sequence at a time
            refuse_links_inside(self.folder, CHUNKS_DIR)
            finished = self.finished_refinement()  # another run may have just finished it
            if finished is not None:
                return self.recorded_check(_summary(self.folder, finished, reused=True))
            self.start_manifest()
            with self.job.running(self.manifest):
                self.estimate()
                self.judge_dynamics()
                self.register()
                self.write_outputs()
                self.measure_trajectory()
                self.check_estimate()
            return self.finish()

    # ------------------------------------------------------------------ steps

    def open_inputs(self) -> None:
        options = self.options
        self.runner = make_runner(options.backend, options.workers, options.scheduler)
        self.source = SequenceSource(
            str(options.root),
            str(options.seq),
            options.poses_file,
            options.dataset,
            require_poses=False,
        )
        self.sequence = self.source.open()
        self.config = self.config.for_sequence(self.sequence.has_labels)  # [dynamics] auto resolved
        name = plain_name(self.sequence.name, "sequence", PoseError)
        self.folder = real_dir(options.out, POSES_DIR, name, create=False)
        self.job = ResumableJob(self.folder, MANIFEST_NAME, PoseError, "refine the poses again")

    def finished_refinement(self) -> dict[str, Any] | None:
        """The manifest of a finished refinement made the same way (to reuse), None if there is none
        or it was interrupted or left scans out (it is then resumed); one made otherwise is refused,
        finished or, where it left chunks of registrations, unfinished."""
        manifest = self.job.read_manifest()
        if manifest is None or manifest.get("method") not in METHODS:
            return None
        finished = manifest.get("status") == "complete"
        if not finished and not chunk_files(self.folder / CHUNKS_DIR):
            return None
        method = self.options.method
        changed = (
            [f"method: {manifest['method']!r} -> {method!r}"]
            if method not in (None, manifest["method"])
            else []
        )
        poses_path = self.folder / POSES_NAME
        if finished and (
            not poses_path.is_file()
            or file_sha256(poses_path) != manifest.get("outputs", {}).get("poses_sha256")
        ):
            changed.append(f"{POSES_NAME} is missing or was changed after the refinement")
        inputs = _inputs(self.options.root, self.sequence, method or manifest["method"])
        differences = self.job.differences(
            manifest, self.config.pose_settings(), GtConfig().pose_settings(), inputs, changed
        )
        if finished:
            self.job.refuse(
                differences,
                "poses refined",
                "choose another --out, or delete the folder to refine again",
            )
            return manifest
        self.job.refuse(
            differences,
            "an unfinished refinement",
            "rerun with its settings, choose another --out, or delete the folder",
        )
        return None

    def choose_method(self) -> None:
        self.method = self.options.method or DEFAULT_METHOD

    def start_manifest(self) -> None:
        self.manifest: dict[str, Any] = {
            "tool": "gtrefine poses",
            "code_version": code_version(),
            "method": self.method,
            "status": "running",
            "inputs": _inputs(self.options.root, self.sequence, self.method),
            "config": self.config.pose_settings(),
        }
        self.job.write_manifest(self.manifest)
        atomic_write_text(self.folder / CONFIG_NAME, to_toml(self.config, CONFIG_HEADER))

    def estimate(self) -> None:
        """A sequence without poses gets them from odometry (``[poses] estimator``,
        :mod:`gtrefine.pipeline.estimate`), which the method then refines as dataset poses."""
        self.estimated = self.sequence.poses is None
        if self.estimated and self.method != "kiss-icp":
            self.source, self.manifest["estimate"] = estimate_poses(
                self.source, self.config, self.folder, self.options.progress
            )
            self.sequence = self.source.open()

    def judge_dynamics(self) -> None:
        """Free-space masks of the scans placed by the poses being refined, so that registration
        sees static points only ([dynamics] free-space or both; kiss-icp has no poses to place the
        scans by), over the full 360 degrees and ``[poses] crop_radius`` the registration uses."""
        self.dynamic = None
        if not self.config.dynamics.uses_free_space or self.method == "kiss-icp":
            return
        config, count, folder = self.config, len(self.sequence), self.folder / DYNAMICS_DIR
        scan = config.scan.replace(crop_radius=config.poses.crop_radius, use_frustum=False)
        try:
            job = DynamicsJob(self.source, self.runner, self.options.progress)
            step = run_dynamics(
                job, count, range(count), folder, config, scan, self.manifest["inputs"]
            )
        except PoseError:
            raise
        except Exception as error:  # the machinery or a scan failing: the blocks done are kept
            raise self.job.machinery_failed(error, "free-space blocks", folder) from error
        self.manifest["dynamics"] = {
            "method": step.method,
            "blocks": step.blocks,
            "blocks_made": step.blocks_made,
            "wall_s": round(step.wall_s, 3),
            "points_judged_dynamic": int(np.maximum(step.stats[:, 0], 0).sum()),
        }
        self.dynamic = step.masks

    def register(self) -> None:
        """The poses and every registration made for them, by the chosen method."""
        self.closures: list[Closure] = []
        if self.method == "graph":
            self.register_graph()
            self.optimise_graph()
            self.close_loops()
        elif self.method == "sequential":
            self.poses, self.registrations, self.details = sequential_poses(
                self.sequence, self.config, self.options.progress, self.dynamic
            )
        else:
            self.poses, self.registrations = kiss_icp_poses(
                self.sequence, self.config, self.options.progress
            )

    def register_graph(self) -> None:
        """Each scan with its next K scans, in chunks (:func:`graph_chunks`) written to
        ``registrations/``; chunks already there with the same key and no scan errors are reused,
        so an interrupted run redoes only the rest."""
        options, count = self.options, len(self.sequence)
        chunk_dir = self.folder / CHUNKS_DIR
        chunk_dir.mkdir(parents=True, exist_ok=True)
        chunks = graph_chunks(count, self.config.poses.graph_neighbors)
        estimate = self.manifest.get("estimate")  # estimated poses: their bytes key the chunks
        inputs = (
            {**self.manifest["inputs"], "estimate": estimate["poses_sha256"]} if estimate else None
        )
        key = _chunk_key(self.config, inputs or self.manifest["inputs"])
        todo = chunks_to_redo(chunk_dir, chunks, key)
        self.phase_started = time.time()
        threads, values = threads_per_task(options.backend, options.workers), self.config.to_dict()
        tasks = [
            (
                chunk.start,
                (
                    self.source,
                    values,
                    chunk,
                    threads,
                    str(chunk_dir / chunk_name(chunk)),
                    key,
                    self.dynamic,
                ),
            )
            for chunk in todo
        ]
        description = f"poses (graph) seq {self.sequence.name}: registrations"
        with progress_bar(
            options.progress, count, description, initial=count - sum(len(c) for c in todo)
        ) as bar:
            try:
                for _, (size, _errors) in self.runner(graph_chunk, tasks):
                    bar.update(size)
            except (
                Exception
            ) as error:  # scan errors are caught in the workers: this is the machinery failing
                raise self.job.machinery_failed(error, "registrations", chunk_dir) from error
        self.registrations, self.scan_errors = read_chunks(chunk_dir, chunks)
        self.details = {"chunks": len(chunks), "chunks_redone": len(todo)}

    def optimise_graph(self) -> None:
        """The global pose-graph optimisation of the accepted registrations, scan 0 kept at its
        pose."""
        registered_at = time.time()
        sequence = self.sequence
        edges, gaps, isolated = graph_edges(sequence, self.registrations)
        description = f"poses (graph) seq {sequence.name}: optimisation"
        with progress_bar(self.options.progress, None, description, unit="iteration") as bar:

            def on_iteration(iteration: int, error: float) -> None:
                bar.update(1)
                bar.set_postfix(error=f"{error:.4g}", refresh=False)

            self.poses = (
                optimize(
                    sequence.poses,
                    edges,
                    self.config.poses.max_correspondence,
                    anchor=0,
                    on_iteration=on_iteration,
                )
                if len(sequence) > 1
                else sequence.poses.copy()
            )
        self.edges = edges
        self.details = {
            "edges": len(edges),
            "bridged_gaps": gaps,
            "bridged_scans": isolated,
            **self.details,
            "phases_s": {
                "registrations": round(registered_at - self.phase_started, 3),
                "optimisation": round(time.time() - registered_at, 3),
            },
        }

    def close_loops(self) -> None:
        """Loop closures on the graph's poses (:mod:`gtrefine.pipeline.loops`; ``[poses]
        loop_closures``) and the weak dataset factors (``[poses] dataset_factor_span``), then the
        graph solved again with them; without either, the poses stay as they are."""
        poses_config, sequence, progress = self.config.poses, self.sequence, self.options.progress
        extra = dataset_edges(sequence.poses, self.config)
        if not (poses_config.loop_closures and len(sequence) > 1) and not extra:
            return
        started, maps = time.time(), 0
        if poses_config.loop_closures and len(sequence) > 1:
            description = f"poses (graph) seq {sequence.name}: loop closures (local maps)"
            with progress_bar(progress, len(sequence), description) as bar:
                self.closures, maps = find_closures(
                    sequence, self.poses, self.config, self.dynamic, lambda: bar.update(1)
                )
        searched = time.time()
        description = f"poses (graph) seq {sequence.name}: optimisation with closures"
        with progress_bar(progress, None, description, unit="iteration") as bar:

            def on_iteration(iteration: int, error: float) -> None:
                bar.update(1)

            self.poses, solves = close_loops(
                self.poses, self.edges + extra, self.closures, self.config, on_iteration
            )
        reasons = Counter(c.reason for c in self.closures)
        self.details["loops"] = {
            "local_maps": maps,
            "candidates": len(self.closures),
            "accepted": sum(c.accepted for c in self.closures),
            "by_reason": dict(sorted(reasons.items())),
            "dataset_factors": len(extra),
            "solves": solves,
            "phases_s": {
                "search": round(searched - started, 3),
                "optimisation": round(time.time() - searched, 3),
            },
        }

    def write_outputs(self) -> None:
        """The registration log and the refined poses (read back: the manifest describes the
        file)."""
        self.writing_started = time.time()
        sequence, method = self.sequence, self.method
        with progress_bar(
            self.options.progress, 2, f"poses ({method}) seq {sequence.name}: writing", unit="file"
        ) as bar:
            table = log_table(
                sequence.name,
                method,
                self.registrations,
                None if method == "kiss-icp" else self.poses,
            )
            atomic_write_parquet(self.folder / REGISTRATION_LOG_NAME, table)
            if method == "graph" and self.config.poses.loop_closures:
                closures = closure_table(sequence.name, self.closures)
                atomic_write_parquet(self.folder / CLOSURE_LOG_NAME, closures)
            bar.update(1)
            sequence.write_poses(self.folder / POSES_NAME, self.poses)
            bar.update(1)
        self.written = sequence.read_poses(self.folder / POSES_NAME)

    def measure_trajectory(self) -> None:
        """ATE, RPE and KITTI's error of the refined poses (and of the dataset's) against the
        truth, or against the dataset's poses where there is no truth: ``trajectory_errors.json``
        and ``trajectory.png`` (:mod:`gtrefine.pipeline.trajectory`)."""
        span = 2 * self.config.window.half_window
        report = write_trajectory_report(
            self.sequence, {"refined": self.written}, span, self.folder
        )
        if report is not None:
            self.manifest["trajectory"] = report

    def check_estimate(self) -> None:
        """Poses estimated from the scans alone have no poses to be compared with: the smear check
        of the map the refined poses give (:mod:`gtrefine.pipeline.pose_check`), written as
        ``smear_check.json`` and recorded in the manifest; gaps the graph bridged flag them too."""
        if self.estimated:
            graph = self.details if self.method == "graph" else {}
            self.manifest["smear_check"] = self.smear_check(
                self.folder / POSES_NAME, graph.get("bridged_gaps", []), graph.get("bridged_scans")
            )

    def recorded_check(self, summary: RefinedPoses) -> RefinedPoses:
        """A reused kiss-icp refinement made before the check was recorded is checked now."""
        if summary.method == "kiss-icp" and summary.smear_check is None:
            summary.smear_check = self.smear_check(summary.poses_path)
        return summary

    def smear_check(
        self, poses_path: Path, gaps: list[int] | None = None, scans: list[int] | None = None
    ) -> dict[str, Any]:
        options = self.options
        placed = SequenceSource(
            str(options.root), str(options.seq), str(poses_path), options.dataset
        ).open()
        dynamic = getattr(self, "dynamic", None)  # free-space masks of this run, where judged
        check = smear_check(placed, self.config, dynamic=dynamic)
        if gaps is not None:
            check = with_unconfirmed_gaps(check, gaps, scans)
        atomic_write_json(self.folder / CHECK_NAME, check)
        return check

    def finish(self) -> RefinedPoses:
        """The manifest, written last: what was made, how the poses changed, and this run."""
        sequence, registrations, options = self.sequence, self.registrations, self.options
        max_t, max_r = (
            _pose_change(sequence.poses, self.written) if sequence.poses is not None else (0.0, 0.0)
        )
        reasons = Counter(r.reason for r in registrations)
        wall = time.time() - self.started
        if "phases_s" in self.details:
            self.details["phases_s"]["writing"] = round(time.time() - self.writing_started, 3)
        graph = self.method == "graph"
        self.manifest.update(
            {
                "status": "incomplete" if self.scan_errors else "complete",
                "failed_scans": {str(k): v for k, v in sorted(self.scan_errors.items())},
                "outputs": {
                    "poses": POSES_NAME,
                    "poses_sha256": file_sha256(self.folder / POSES_NAME),
                    "registration_log": REGISTRATION_LOG_NAME,
                    **(
                        {"loop_closures": CLOSURE_LOG_NAME}
                        if graph and self.config.poses.loop_closures
                        else {}
                    ),
                },
                "registrations": {
                    "total": len(registrations),
                    "accepted": sum(r.accepted for r in registrations),
                    "by_reason": {reason: reasons.get(reason, 0) for reason in REASONS},
                },
                "change": {"max_translation_m": max_t, "max_rotation_deg": max_r},
                **({"graph": self.details} if self.details else {}),
                "run": {
                    "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                    "workers": options.workers if graph else 1,
                    "backend": options.backend_description() if graph else "local",
                    "wall_s": round(wall, 3),
                    "seconds_per_scan": round(wall / len(sequence), 4),
                },
            }
        )
        self.job.write_manifest(self.manifest)
        return _summary(self.folder, self.manifest, reused=False)


def refine_poses(
    root: str | os.PathLike, seq: str, out: str | os.PathLike, config: GtConfig, **options: Any
) -> RefinedPoses:
    """``PoseRefinement(config, RunOptions(root=root, seq=seq, out=out, **options)).run()``: a
    refinement from Python with the run options as keywords (``method="graph", workers=4``)."""
    return PoseRefinement(config, RunOptions(root=root, seq=seq, out=out, **options)).run()
