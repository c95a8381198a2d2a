"""Pose refinement once per sequence, the first half of variant v3: ``OUT/poses/<seq>/``.

Every scan is registered by GICP on its full 360 degrees (no frustum), cropped to
``pose_crop_radius`` and voxelized at ``pose_voxel`` (moving classes and ego-car returns removed
as for the window). Methods:

- ``graph`` (default): each scan with each of its next ``pose_graph_neighbors`` scans, initialised
  from the dataset's relative motion, every registration independent (parallel over workers),
  gated on the correction it makes to that motion; then a global pose-graph optimisation of all
  accepted registrations, scan 0 kept at its dataset pose. Where rejections leave the graph in two
  pieces, the dataset's relative motion bridges the gap.
- ``sequential``: each scan against the union of its last ``pose_reference_scans`` refined scans,
  initialised with its predecessor's correction applied to the dataset's relative motion, gated on
  the increment; a rejected scan keeps that initial guess.
- ``kiss-icp``: poses from scratch by KISS-ICP, for sequences without ``poses.txt`` (see
  :mod:`gtrefine.pipeline.odometry`).

Outputs: ``poses_refined.txt`` (KITTI camera-frame poses, usable as ``gtrefine build --poses``),
``registration_log.parquet`` (one row per registration, :mod:`gtrefine.io.registration_log`),
``config.toml`` and ``poses_manifest.json`` (written last: a folder without a complete manifest is
refined again). Finished refinements are reused while inputs, method and pose settings stay the same.
"""

from __future__ import annotations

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

from gtrefine.config import CONFIG_HEADER, GtConfig, migrate_flat_keys, to_toml
from gtrefine.errors import PoseError
from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import rotation_angle_deg, transform_points, translation_norm
from gtrefine.core.gicp import RegistrationCloud, align, registration_cloud, union_cloud
from gtrefine.datasets import DEFAULT_DATASET, LidarSequence, SequenceSource
from gtrefine.core.posegraph import Edge, optimize, uncovered_gaps
from gtrefine.pipeline.odometry import kiss_icp_poses
from gtrefine.pipeline.preprocess import full_scan_points
from gtrefine.pipeline.dynamics import DYNAMICS_DIR, run_dynamics
from gtrefine.io.dynamic_masks import DynamicMasks
from gtrefine.core.icp import gate
from gtrefine.io.registration_chunks import CHUNKS_DIR, chunk_files, chunk_metadata, chunk_name, read_chunk, write_chunk
from gtrefine.io.registration_log import REGISTRATION_LOG_NAME, REASONS, Registration, log_table
from gtrefine.pipeline.runners import Runner, make_runner, threads_per_task, usable_cores
from gtrefine.io.lock import BuildLock
from gtrefine.io.atomic import atomic_write_parquet, atomic_write_text
from gtrefine.io.manifest import input_differences, read_manifest, setting_differences
from gtrefine.io.provenance import code_version, file_sha256

METHODS = ("graph", "sequential", "kiss-icp")
DEFAULT_METHOD = "graph"
POSES_DIR = "poses"
POSES_NAME = "poses_refined.txt"
MANIFEST_NAME = "poses_manifest.json"
CONFIG_NAME = "config.toml"


@dataclass
class PoseRefinement:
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
    failed_scans: dict[int, str] = field(default_factory=dict)  # scans that could not be read: index -> error

    @property
    def poses_path(self) -> Path:
        return self.folder / POSES_NAME

    @property
    def log_path(self) -> Path:
        return self.folder / REGISTRATION_LOG_NAME


def scan_cloud(sequence: LidarSequence, index: int, config: GtConfig, threads: int = 1,
               dynamic: DynamicMasks | None = None) -> RegistrationCloud:
    points = full_scan_points(sequence, index, config.scan, config.poses.crop_radius, dynamic)
    return registration_cloud(voxel_downsample(points, config.poses.voxel), config.poses, threads)


def not_registered(source: int, target: int, target_scans: int, source_points: int, target_points: int,
                   initial: np.ndarray, reason: str, error: str = "") -> Registration:
    return Registration(source, target, target_scans, source_points, target_points, initial, initial,
                        0.0, 0.0, np.zeros((6, 6)), 0.0, 0.0, 0.0, False, reason, error)


def register_pair(source: RegistrationCloud, target: RegistrationCloud, initial: np.ndarray, config: GtConfig,
                  source_index: int, target_index: int, target_scans: int = 1) -> Registration:
    """GICP of ``source`` onto ``target`` from ``initial``, gated on the correction it makes to ``initial``
    (in the source scan's frame, as v2 gates its corrections)."""
    if len(source) < config.gates.min_points or len(target) < config.gates.min_points:
        return not_registered(source_index, target_index, target_scans, len(source), len(target), initial, "too_few_points")
    alignment = align(source, target, initial, config.poses)
    correction = np.linalg.inv(initial) @ alignment.transform
    accepted, reason, translation, rotation, displacement = gate(correction, source.points, config.gates)
    return Registration(
        source_index, target_index, target_scans, len(source), len(target), initial, alignment.transform,
        alignment.fitness, alignment.inlier_rmse, alignment.information, translation, rotation, displacement,
        accepted, reason,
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


def graph_chunk(source: SequenceSource, config_values: dict[str, Any], sources: range, threads: int,
                path: str, key: str, dynamic: DynamicMasks | None = None) -> tuple[int, dict[int, str]]:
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
                rows.append(not_registered(i, j, 1, len(scan_i) if scan_i is not None else 0,
                                           len(scan_j) if scan_j is not None else 0, initial, "scan_error",
                                           scan_errors[bad]))
                continue
            try:
                rows.append(register_pair(scan_i, scan_j, initial, config, i, j))
            except Exception as error:  # noqa: BLE001
                rows.append(not_registered(i, j, 1, len(scan_i), len(scan_j), initial, "registration_error",
                                           f"{type(error).__name__}: {' '.join(str(error).split())}"))
    clouds.clear()
    write_chunk(path, rows, scan_errors, key)
    return len(sources), scan_errors


def _bar(total: int | None, desc: str, progress: bool, unit: str = "scan", initial: int = 0) -> Any:
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, smoothing=0.1, initial=initial)


def _chunk_key(config: GtConfig, inputs: dict[str, Any]) -> str:
    """What a chunk's registrations depend on: the pose settings and the inputs."""
    import hashlib

    text = json.dumps({"config": config.pose_settings(), "inputs": inputs}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def graph_poses(sequence: LidarSequence, source: SequenceSource, config: GtConfig, folder: Path, runner: Runner,
                threads: int, key: str, progress: bool, dynamic: DynamicMasks | None = None,
                ) -> tuple[np.ndarray, list[Registration], dict[str, Any], dict[int, str]]:
    """(poses, registrations, graph details, scans that could not be read). Registrations are made
    in chunks (:func:`graph_chunks`) written to ``folder/registrations``; chunks already there with
    the same ``key`` and no scan errors are reused, so an interrupted run redoes only the rest."""
    count = len(sequence)
    chunk_dir = folder / CHUNKS_DIR
    chunk_dir.mkdir(parents=True, exist_ok=True)
    chunks = graph_chunks(count, config.poses.graph_neighbors)
    existing = chunk_files(chunk_dir)
    todo = []
    for chunk in chunks:
        name = chunk_name(chunk)
        metadata = chunk_metadata(existing[name]) if name in existing else None
        if metadata is None or metadata[0] != key or metadata[1]:
            todo.append(chunk)
    phase_started = time.time()
    bar = _bar(count, f"poses (graph) seq {sequence.name}: registrations", progress,
               initial=count - sum(len(c) for c in todo))
    tasks = [(chunk.start, (source, config.to_dict(), chunk, threads, str(chunk_dir / chunk_name(chunk)), key,
                            dynamic)) for chunk in todo]
    try:
        for _, (size, _errors) in runner(graph_chunk, tasks):
            if bar is not None:
                bar.update(size)
    except Exception as error:  # scan errors are caught in the workers: this is the machinery failing
        raise PoseError(
            f"the parallel run stopped ({type(error).__name__}: {error}). The registrations finished so far "
            f"are kept in {chunk_dir}; rerun the same command to resume"
        ) from error
    finally:
        if bar is not None:
            bar.close()
    registrations: list[Registration] = []
    scan_errors: dict[int, str] = {}
    for chunk in chunks:  # in scan order: the graph must not depend on the order chunks finished in
        path = chunk_dir / chunk_name(chunk)
        registrations.extend(read_chunk(path))
        metadata = chunk_metadata(path)
        scan_errors.update(metadata[1] if metadata else {})
    registrations.sort(key=lambda r: (r.source, r.target))
    registered_at = time.time()
    edges = [Edge(r.source, r.target, r.transform, r.information) for r in registrations if r.accepted]
    weight = _typical_information(edges)
    touched = {e.source for e in edges} | {e.target for e in edges}
    isolated = [i for i in range(count) if i not in touched] if count > 1 else []
    for i in isolated:  # a scan without any accepted registration follows the dataset's motion
        low = i - 1 if i > 0 else 0
        edges.append(Edge(low, low + 1, np.linalg.inv(sequence.poses[low + 1]) @ sequence.poses[low], weight))
    gaps = uncovered_gaps(count, edges)
    edges += [Edge(i, i + 1, np.linalg.inv(sequence.poses[i + 1]) @ sequence.poses[i], weight) for i in gaps]
    bar = _bar(None, f"poses (graph) seq {sequence.name}: optimisation", progress, unit="iteration")

    def on_iteration(iteration: int, error: float) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix(error=f"{error:.4g}", refresh=False)

    try:
        poses = optimize(sequence.poses, edges, config.poses.max_correspondence, anchor=0, on_iteration=on_iteration) \
            if count > 1 else sequence.poses.copy()
    finally:
        if bar is not None:
            bar.close()
    details = {"edges": len(edges), "bridged_gaps": gaps, "bridged_scans": isolated, "chunks": len(chunks),
               "chunks_redone": len(todo),
               "phases_s": {"registrations": round(registered_at - phase_started, 3),
                            "optimisation": round(time.time() - registered_at, 3)}}
    return poses, registrations, details, scan_errors


def _typical_information(edges: list[Edge]) -> np.ndarray:
    """The weight of a bridging edge: the element-wise median information of the accepted odometry
    registrations (of all accepted ones if none), the identity if nothing was accepted."""
    odometry = [e.information for e in edges if e.is_odometry] or [e.information for e in edges]
    return np.median(np.array(odometry), axis=0) if odometry else np.eye(6)


def sequential_poses(sequence: LidarSequence, config: GtConfig, progress: bool, dynamic: DynamicMasks | None = None,
                     ) -> tuple[np.ndarray, list[Registration], dict[str, Any]]:
    threads = usable_cores()
    dataset = sequence.poses
    refined = dataset.copy()
    clouds: dict[int, RegistrationCloud] = {0: scan_cloud(sequence, 0, config, threads, dynamic)}
    registrations = [not_registered(0, -1, 0, len(clouds[0]), 0, np.eye(4), "no_reference")]
    bar = _bar(len(sequence), f"poses (sequential) seq {sequence.name}", progress)
    try:
        if bar is not None:
            bar.update(1)
        for i in range(1, len(sequence)):
            clouds[i] = scan_cloud(sequence, i, config, threads, dynamic)
            references = range(max(0, i - config.poses.reference_scans), i)
            for stale in [k for k in clouds if k < references.start]:
                del clouds[stale]
            to_previous = np.linalg.inv(refined[i - 1])
            target = union_cloud([transform_points(clouds[k].points, to_previous @ refined[k]) for k in references], config.poses, threads)
            initial = np.linalg.inv(dataset[i - 1]) @ dataset[i]
            registration = register_pair(clouds[i], target, initial, config, i, i - 1, len(references))
            registrations.append(registration)
            refined[i] = refined[i - 1] @ (registration.transform if registration.accepted else initial)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return refined, registrations, {}


def _pose_change(before: np.ndarray, after: np.ndarray) -> tuple[float, float]:
    changes = [np.linalg.inv(b) @ a for b, a in zip(before, after)]
    return (max((translation_norm(c) for c in changes), default=0.0),
            max((rotation_angle_deg(c) for c in changes), default=0.0))


def _summary(folder: Path, manifest: dict[str, Any], reused: bool) -> PoseRefinement:
    log = manifest["registrations"]
    return PoseRefinement(
        folder, manifest["method"], reused, manifest["inputs"]["scans"], log["total"], log["accepted"],
        log["by_reason"], manifest["change"]["max_translation_m"], manifest["change"]["max_rotation_deg"],
        manifest["run"]["wall_s"], {int(k): v for k, v in manifest.get("failed_scans", {}).items()},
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


def _check_existing(folder: Path, method: str | None, root: str | os.PathLike, sequence: LidarSequence,
                    config: GtConfig) -> dict[str, Any] | None:
    """The manifest of a finished refinement made the same way (reuse it), None if there is none
    or it was interrupted or left scans out (it is then resumed); one made otherwise is an error,
    finished or, where it left chunks of registrations, interrupted. ``method`` None accepts the
    method it was made with."""
    path = folder / MANIFEST_NAME
    manifest = read_manifest(path, PoseError, f"delete the folder {folder} to refine the poses again")
    if manifest is None or manifest.get("method") not in METHODS:
        return None
    if manifest.get("status") != "complete":
        if not chunk_files(folder / CHUNKS_DIR):
            return None
        differences = setting_differences(migrate_flat_keys(manifest.get("config", {}), str(path)), config.pose_settings())
        if method is not None and manifest["method"] != method:
            differences.append(f"method: {manifest['method']!r} -> {method!r}")
        differences += input_differences(manifest.get("inputs", {}), _inputs(root, sequence, method or manifest["method"]),
                                         ("poses_sha256", "scans", "labels"))
        if differences:
            raise PoseError(
                f"{folder} holds an unfinished refinement made otherwise ({'; '.join(differences)}). Resuming "
                "would mix the two: rerun with its settings, choose another --out, or delete the folder"
            )
        return None
    differences = setting_differences(migrate_flat_keys(manifest.get("config", {}), str(path)), config.pose_settings())
    if method is not None and manifest["method"] != method:
        differences.append(f"method: {manifest['method']!r} -> {method!r}")
    inputs = _inputs(root, sequence, method or manifest["method"])
    differences += input_differences(manifest.get("inputs", {}), inputs, ("poses_sha256", "scans", "labels"))
    poses_path = folder / POSES_NAME
    if not poses_path.is_file() or file_sha256(poses_path) != manifest.get("outputs", {}).get("poses_sha256"):
        differences.append(f"{POSES_NAME} is missing or was changed after the refinement")
    if differences:
        raise PoseError(
            f"{folder} holds poses refined otherwise ({'; '.join(differences)}). Choose another --out, "
            "or delete the folder to refine again"
        )
    return manifest


def static_points_step(source: SequenceSource, sequence: LidarSequence, folder: Path, config: GtConfig, method: str,
                       runner: Runner, threads: int, manifest: dict[str, Any], progress: bool) -> DynamicMasks | None:
    """Free-space masks of the scans placed by the poses being refined, so that registration sees
    static points only (``[dynamics]`` free-space or both; kiss-icp has no poses to place them by)."""
    if not config.dynamics.uses_free_space or method == "kiss-icp":
        return None
    scan = config.scan.replace(crop_radius=config.poses.crop_radius, use_frustum=False)
    try:
        step = run_dynamics(source, len(sequence), range(len(sequence)), folder / DYNAMICS_DIR, config, scan,
                            runner, threads, manifest["inputs"], progress)
    except Exception as error:
        raise PoseError(f"the dynamics step stopped ({type(error).__name__}: {error}); rerun the same command "
                        "to resume") from error
    manifest["dynamics"] = {"method": step.method, "blocks": step.blocks, "blocks_made": step.blocks_made,
                            "wall_s": round(step.wall_s, 3),
                            "points_judged_dynamic": int(np.maximum(step.stats[:, 0], 0).sum())}
    return step.masks


def refine_poses(
    root: str | os.PathLike,
    seq: str,
    out: str | os.PathLike,
    config: GtConfig,
    *,
    method: str | None = None,
    workers: int = 1,
    poses_file: str | os.PathLike | None = None,
    progress: bool = True,
    dataset: str = DEFAULT_DATASET,
    backend: str = "local",
    scheduler: str | None = None,
) -> PoseRefinement:
    """Refines (or reuses) the poses of a sequence into ``OUT/poses/<seq>/``.

    ``method`` None takes the finished refinement already there whatever its method, or else
    ``graph`` for a sequence with poses and ``kiss-icp`` for one without. ``poses_file`` replaces
    the sequence's ``poses.txt`` as the poses to refine. The graph method's registrations run on
    ``backend`` (local processes or a Dask cluster, :mod:`gtrefine.pipeline.runners`) and are kept
    in chunks, so an interrupted refinement resumes; scans that cannot be read are bridged with the
    dataset's motion and listed in ``failed_scans`` (the manifest then says ``incomplete``, and a
    rerun redoes the registrations they touched).
    """
    if method is not None and method not in METHODS:
        raise PoseError(f"--method {method!r}: choose one of {', '.join(METHODS)}")
    if workers < 1:
        raise PoseError(f"--workers {workers}: must be >= 1")
    try:
        runner = make_runner(backend, workers, scheduler)
    except ValueError as error:
        raise PoseError(str(error)) from None
    started = time.time()
    source = SequenceSource(str(root), str(seq), str(poses_file) if poses_file else None, dataset, require_poses=False)
    sequence = source.open()
    config = config.for_sequence(sequence.has_labels)
    if method == "kiss-icp" and poses_file is not None:
        raise PoseError("--method kiss-icp estimates the poses from the scans alone; it takes no --poses file")
    folder = Path(out) / POSES_DIR / sequence.name
    existing = _check_existing(folder, method, root, sequence, config)
    if existing is not None:
        return _summary(folder, existing, reused=True)
    chosen = method or (DEFAULT_METHOD if sequence.poses is not None else "kiss-icp")
    if chosen != "kiss-icp" and sequence.poses is None:
        raise PoseError(
            f"{sequence.poses_file}: not found. The {chosen} method refines existing poses; for a recording "
            "without poses use --method kiss-icp (or pass --poses FILE)"
        )

    folder.mkdir(parents=True, exist_ok=True)
    with BuildLock(folder, PoseError):  # one refinement of a sequence at a time
        existing = _check_existing(folder, method, root, sequence, config)  # another run may have just finished it
        if existing is not None:
            return _summary(folder, existing, reused=True)
        manifest: dict[str, Any] = {
            "tool": "gtrefine poses",
            "code_version": code_version(),
            "method": chosen,
            "status": "running",
            "inputs": _inputs(root, sequence, chosen),
            "config": config.pose_settings(),
        }
        atomic_write_text(folder / MANIFEST_NAME, json.dumps(manifest, indent=2))
        atomic_write_text(folder / CONFIG_NAME, to_toml(config, CONFIG_HEADER))

        details: dict[str, Any] = {}
        scan_errors: dict[int, str] = {}
        dynamic = static_points_step(source, sequence, folder, config, chosen, runner,
                                     threads_per_task(backend, workers), manifest, progress)
        if chosen == "graph":
            key = _chunk_key(config, manifest["inputs"])
            poses, registrations, details, scan_errors = graph_poses(
                sequence, source, config, folder, runner, threads_per_task(backend, workers), key, progress, dynamic)
        elif chosen == "sequential":
            poses, registrations, details = sequential_poses(sequence, config, progress, dynamic)
        else:
            poses, registrations = kiss_icp_poses(sequence, config, progress)
        writing_started = time.time()
        bar = _bar(3, f"poses ({chosen}) seq {sequence.name}: writing", progress, unit="file")
        atomic_write_parquet(folder / REGISTRATION_LOG_NAME, log_table(sequence.name, chosen, registrations, None if chosen == "kiss-icp" else poses))
        if bar is not None:
            bar.update(1)
        sequence.write_poses(folder / POSES_NAME, poses)
        if bar is not None:
            bar.update(1)

        written = sequence.read_poses(folder / POSES_NAME)
        max_t, max_r = _pose_change(sequence.poses, written) if sequence.poses is not None else (0.0, 0.0)
        reasons = Counter(r.reason for r in registrations)
        wall = time.time() - started
        if "phases_s" in details:
            details["phases_s"]["writing"] = round(time.time() - writing_started, 3)
        manifest.update({
            "status": "incomplete" if scan_errors else "complete",
            "failed_scans": {str(k): v for k, v in sorted(scan_errors.items())},
            "outputs": {"poses": POSES_NAME, "poses_sha256": file_sha256(folder / POSES_NAME), "registration_log": REGISTRATION_LOG_NAME},
            "registrations": {
                "total": len(registrations),
                "accepted": sum(r.accepted for r in registrations),
                "by_reason": {reason: reasons.get(reason, 0) for reason in REASONS},
            },
            "change": {"max_translation_m": max_t, "max_rotation_deg": max_r},
            **({"graph": details} if details else {}),
            "run": {
                "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "workers": workers if chosen == "graph" else 1,
                "backend": (backend if scheduler is None else f"dask at {scheduler}") if chosen == "graph" else "local",
                "wall_s": round(wall, 3),
                "seconds_per_scan": round(wall / len(sequence), 4),
            },
        })
        atomic_write_text(folder / MANIFEST_NAME, json.dumps(manifest, indent=2))
        if bar is not None:
            bar.update(1)
            bar.close()
        return _summary(folder, manifest, reused=False)
