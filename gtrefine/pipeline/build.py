"""Builds the ground truth of a sequence: anchors in contiguous chunks on parallel workers, resumable.

Each worker takes a contiguous run of anchors, so that every scan is read and prepared once per
worker (``ScanCache``), and writes each finished frame atomically to ``.parts/`` beside the output.
The main process merges a shard's parts into its Parquet file (or NPZ files) in ``frames/`` as soon
as all its chunks are back, recording each file's SHA-256 in the manifest, and the ICP log once at
the end. A rerun of the same command verifies and then skips every frame already written, in a
shard or a part (a damaged file is named and rebuilt), so an interrupted build resumes where it
stopped and ends with the same bytes as an uninterrupted one. One run at a time holds the folder.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gtrefine.config import CONFIG_HEADER, GtConfig, migrate_flat_keys, to_toml
from gtrefine.errors import BuildError
from gtrefine.io.lock import BuildLock
from gtrefine.io.names import plain_name
from gtrefine.io.manifest import input_differences, read_manifest, setting_differences
from gtrefine.io.provenance import code_version, file_sha256
from gtrefine.pipeline.poses import refine_poses
from gtrefine.io.icp_log import ICP_LOG_NAME, ICP_LOG_SCHEMA, columns_to_table, decision_columns
from gtrefine.datasets import DEFAULT_DATASET, SequenceSource
from gtrefine.pipeline.runners import make_runner, threads_per_task
from gtrefine.pipeline.preprocess import ScanCache
from gtrefine.io.atomic import atomic_write_bytes, atomic_write_parquet, atomic_write_text, npz_bytes
from gtrefine.io.shards import (
    DamagedFile, FORMATS, FRAMES_DIR, MANIFEST_NAME, NPZ_NAME, SHARD_NAME, check_frame_file, frame_of, load_error, shard_frames,
    shard_name,
    write_npz_frame, write_shard,
)
from gtrefine.pipeline.window import build_anchor, window_indices
from gtrefine.pipeline.dynamics import dynamics_step, record_dynamics, report_dynamics
from gtrefine.io.dynamic_masks import DynamicMasks

CONFIG_NAME = "config.toml"
PARTS_DIR = ".parts"


@dataclass
class BuildSummary:
    folder: Path
    requested: int
    skipped: int
    built: int
    failed: dict[int, str] = field(default_factory=dict)
    wall_s: float = 0.0
    frame_seconds: dict[int, float] = field(default_factory=dict)  # worker time of each frame built
    failed_scans: dict[int, str] = field(default_factory=dict)  # v3: scans its pose refinement could not read

    @property
    def frames_per_s(self) -> float:
        return self.built / self.wall_s if self.wall_s > 0 else 0.0


def parse_frames(text: str | None, count: int) -> range:
    """``START:STOP`` (either may be empty) to a range of anchors within 0 .. count."""
    if not text:
        return range(count)
    start_text, sep, stop_text = text.partition(":")
    try:
        start = int(start_text) if start_text else 0
        stop = (int(stop_text) if stop_text else count) if sep else start + 1
    except ValueError:
        raise BuildError(f"--frames {text!r}: expected START:STOP, for example 0:100") from None
    if not 0 <= start < stop <= count:
        raise BuildError(f"--frames {text!r}: the sequence has frames 0..{count - 1}")
    return range(start, stop)


def frame_ranges(frames: list[int]) -> list[list[int]]:
    """[0, 1, 2, 5] -> [[0, 3], [5, 6]] (half-open ranges)."""
    ranges: list[list[int]] = []
    for frame in sorted(frames):
        if ranges and ranges[-1][1] == frame:
            ranges[-1][1] = frame + 1
        else:
            ranges.append([frame, frame + 1])
    return ranges


def chunk_anchors(anchors: list[int], workers: int, frames_per_shard: int) -> list[list[int]]:
    """Contiguous chunks that never cross a shard boundary, about one per worker and shard."""
    if not anchors:
        return []
    length = max(1, min(frames_per_shard, math.ceil(len(anchors) / workers)))
    chunks: list[list[int]] = []
    for anchor in sorted(anchors):
        last = chunks[-1] if chunks else None
        if last and len(last) < length and last[-1] + 1 == anchor and last[0] // frames_per_shard == anchor // frames_per_shard:
            last.append(anchor)
        else:
            chunks.append([anchor])
    return chunks


def parent_gone(parent: tuple[str, int] | None) -> bool:
    """True when the build's main process (``(host, pid)``) has died: its workers stop then."""
    if parent is None:
        return False
    host, pid = parent
    if host != socket.gethostname():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def run_chunk(
    source: SequenceSource, config_values: dict[str, Any], anchors: list[int], parts_dir: str, threads: int,
    parent: tuple[str, int] | None = None, dynamic: DynamicMasks | None = None,
) -> tuple[dict[int, str], dict[int, float]]:
    """Worker task: builds the anchors (ascending, contiguous) and writes one part file each.

    Returns the anchors that failed with their error (the others are on disk), and the seconds
    each built anchor took (its share of scan preparation included). A frame left with no points
    fails with that reason. When ``parent`` (the main process's host and pid) has died, the worker
    exits before its next anchor instead of computing for nobody. ``dynamic``: the free-space masks
    of the dynamics step, where it uses free space.
    """
    config = GtConfig.from_dict(config_values)
    sequence = source.open()
    cache = ScanCache(sequence, config, dynamic)
    failures: dict[int, str] = {}
    seconds: dict[int, float] = {}
    for anchor in anchors:
        if parent_gone(parent):
            os._exit(1)
        started = time.perf_counter()
        try:
            scans = cache.window(window_indices(anchor, len(sequence), config.window.half_window))
            result = build_anchor(anchor, scans, sequence.poses, config, threads)
            if len(result.points) == 0:
                failures[anchor] = ("no points left after filtering: check the scans of its window and the "
                                    "[scan], [filters] and [gates] settings")
                continue
            log = decision_columns(sequence.name, anchor, result.decisions)
            data = npz_bytes(points=result.points, **{f"log_{k}": v for k, v in log.items()})
            atomic_write_bytes(Path(parts_dir) / f"{anchor:06d}.npz", data)
            seconds[anchor] = time.perf_counter() - started
        except Exception as error:  # a failed frame is reported and the run goes on
            last = traceback.extract_tb(error.__traceback__)[-1]
            failures[anchor] = f"{type(error).__name__}: {error} (at {Path(last.filename).name}:{last.lineno})"
    return failures, seconds


def _read_part(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    with np.load(path, allow_pickle=False) as data:
        points = data["points"]
        log = {key[4:]: data[key] for key in data.files if key.startswith("log_")}
    if points.dtype != np.float32 or points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points of shape {points.shape} and type {points.dtype}")
    return points, log


def notice(message: str) -> None:
    print(f"notice: {message}", file=sys.stderr)


class OutputFolder:
    """The files of one built sequence: ``frames/`` (shards or NPZ frames), parts, log, manifest, config.

    ``files`` maps each output file (relative to the folder) to its SHA-256, as the manifest records it.
    """

    def __init__(self, folder: Path, fmt: str, frames_per_shard: int, files: dict[str, str] | None = None):
        self.folder = folder
        self.frames_dir = folder / FRAMES_DIR
        self.fmt = fmt
        self.frames_per_shard = frames_per_shard
        self.parts = folder / PARTS_DIR
        self.files: dict[str, str] = files if files is not None else {}

    def key(self, path: Path) -> str:
        return path.relative_to(self.folder).as_posix()

    def record(self, path: Path) -> None:
        self.files[self.key(path)] = file_sha256(path)

    def old_layout(self) -> list[Path]:
        if not self.folder.is_dir():
            return []
        return sorted(p for p in self.folder.iterdir() if SHARD_NAME.match(p.name) or NPZ_NAME.match(p.name))

    def frame_files(self) -> list[Path]:
        if not self.frames_dir.is_dir():
            return []
        return sorted(p for p in self.frames_dir.iterdir() if SHARD_NAME.match(p.name) or NPZ_NAME.match(p.name))

    def built_frames(self) -> set[int]:
        frames: set[int] = set()
        for path in self.frame_files():
            if SHARD_NAME.match(path.name):
                frames.update(shard_frames(path))
            else:
                frames.add(frame_of(path))
        return frames

    def verify(self) -> list[str]:
        """Checks every frame file and the log before a resume reuses them: a file whose SHA-256
        differs from the recorded one, or one that does not read as a frame file, is deleted (so its
        frames are rebuilt); a file not recorded yet (its run was killed before the manifest was
        written) is read in full and recorded. Returns what was found, one line per file."""
        found: list[str] = []
        log = self.folder / ICP_LOG_NAME
        log_key = self.key(log)
        if log_key in self.files and (not log.is_file() or file_sha256(log) != self.files[log_key]):
            found.append(f"{log}: damaged or missing (its SHA-256 differs from manifest.json); "
                         "its frames are all rebuilt")
            for path in self.frame_files():
                path.unlink()
            self.files.clear()
            log.unlink(missing_ok=True)
            return found
        for path in self.frame_files():
            key = self.key(path)
            expected = self.files.get(key)
            if expected is not None:
                if file_sha256(path) == expected:
                    continue
                why = "its SHA-256 differs from the one recorded in manifest.json"
            else:
                try:
                    check_frame_file(path)
                    self.record(path)
                    continue
                except DamagedFile as error:
                    why = error.why
            found.append(f"{path}: damaged ({why}); rebuilding its frames")
            path.unlink()
            self.files.pop(key, None)
        for key in [k for k in self.files if k != log_key and not (self.folder / k).is_file()]:
            found.append(f"{self.folder / key}: recorded in manifest.json but missing; rebuilding its frames")
            del self.files[key]
        return found

    def clean_parts(self) -> list[str]:
        """Discards what in ``.parts/`` is not a readable part (junk, truncated files, temporary files of
        killed workers), so that those frames are built again. Returns one line per file discarded."""
        found: list[str] = []
        if not self.parts.is_dir():
            return found
        for path in sorted(self.parts.iterdir()):
            if path.name.startswith(".") and ".tmp" in path.name:
                path.unlink()  # a killed worker's unfinished write
                continue
            why = None
            if not NPZ_NAME.match(path.name) or not path.is_file():
                why = "not a part file; discarded"
            else:
                try:
                    _read_part(path)
                except Exception as error:  # truncated, damaged or foreign: built again
                    why = f"unreadable ({load_error(error)}); discarded, its frame is built again"
            if why is not None:
                found.append(f"{path}: {why}")
                if path.is_dir():
                    shutil.rmtree(path)
                else:
                    path.unlink()
        return found

    def part_frames(self) -> set[int]:
        if not self.parts.is_dir():
            return set()
        return {frame_of(p) for p in self.parts.iterdir() if NPZ_NAME.match(p.name)}

    def shard_path(self, shard: int) -> Path:
        start = shard * self.frames_per_shard
        return self.frames_dir / shard_name(start, start + self.frames_per_shard)

    def merge_shard(self, shard: int) -> tuple[set[int], list[dict[str, np.ndarray]]]:
        """Moves the shard's parts into its output file(s), recording their checksums; returns the
        frames merged and their log columns."""
        start, stop = shard * self.frames_per_shard, (shard + 1) * self.frames_per_shard
        part_paths = sorted(p for p in self.parts.iterdir() if NPZ_NAME.match(p.name)
                            and start <= frame_of(p) < stop) if self.parts.is_dir() else []
        if not part_paths:
            return set(), []
        frames: dict[int, np.ndarray] = {}
        logs = []
        for path in part_paths:
            points, log = _read_part(path)
            frames[frame_of(path)] = points
            logs.append(log)
        merged = set(frames)
        if self.fmt == "npz":
            for frame, points in frames.items():
                write_npz_frame(self.frames_dir, frame, points)
                self.record(self.frames_dir / f"{frame:06d}.npz")
        else:
            path = self.shard_path(shard)
            if path.is_file():
                table = pq.read_table(path)
                for frame, flat in zip(table.column("frame").to_pylist(), table.column("points").to_numpy(zero_copy_only=False)):
                    frames.setdefault(int(frame), np.asarray(flat, dtype=np.float32).reshape(-1, 3))
            write_shard(path, list(frames.items()))
            self.record(path)
        return merged, logs

    def write_log(self, new_logs: list[dict[str, np.ndarray]]) -> None:
        """Rewrites the ICP log: earlier rows of frames not rebuilt, plus the new ones, sorted."""
        path = self.folder / ICP_LOG_NAME
        tables = [columns_to_table(log) for log in new_logs]
        rebuilt = {int(log["anchor"][0]) for log in new_logs if len(log["anchor"])}
        if path.is_file():
            old = pq.read_table(path)
            keep = ~np.isin(np.asarray(old.column("anchor")), list(rebuilt)) if rebuilt else np.ones(old.num_rows, bool)
            tables.insert(0, old.filter(pa.array(keep)).cast(ICP_LOG_SCHEMA))
        table = pa.concat_tables(tables) if tables else ICP_LOG_SCHEMA.empty_table()
        if table.num_rows:
            order = np.lexsort((np.asarray(table.column("scan")), np.asarray(table.column("anchor"))))
            table = table.take(pa.array(order))
        atomic_write_parquet(path, table.cast(ICP_LOG_SCHEMA).combine_chunks())
        self.record(path)


def _progress_watcher(parts: Path, todo: set[int], merged: set[int], bar: Any, stop: threading.Event) -> None:
    while not stop.wait(0.5):
        try:
            present = {frame_of(p) for p in parts.iterdir() if NPZ_NAME.match(p.name)}
        except OSError:  # not made yet, or removed at the end
            present = set()
        done = len((present | merged) & todo)
        bar.update(done - bar.n)


def _write_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    atomic_write_text(folder / MANIFEST_NAME, json.dumps(manifest, indent=2))


def build_sequence(
    root: str | os.PathLike,
    seq: str,
    out: str | os.PathLike,
    config: GtConfig,
    *,
    workers: int = 1,
    frames: str | None = None,
    fmt: str = "parquet",
    poses_file: str | os.PathLike | None = None,
    name: str | None = None,
    progress: bool = True,
    backend: str = "local",
    scheduler: str | None = None,
    dataset: str = DEFAULT_DATASET,
) -> BuildSummary:
    """Builds (or resumes) ``OUT/<name>/<seq>/``, ``name`` defaulting to the variant.

    Chunks run on ``workers`` local processes (``backend="local"``, joblib) or on a Dask cluster
    (``backend="dask"``: the one at ``scheduler``, else a local one of ``workers`` processes).
    The folder is locked for the run (``gtrefine.io.lock``); a resume first verifies what it
    reuses (``OutputFolder.verify``, ``clean_parts``). An interrupted or failed run leaves the
    manifest's status ``interrupted`` or ``failed``, never ``running``.
    """
    if fmt not in FORMATS:
        raise BuildError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    if workers < 1:
        raise BuildError(f"--workers {workers}: must be >= 1")
    name = plain_name(name or config.variant, "--name", BuildError)
    try:
        runner = make_runner(backend, workers, scheduler)
    except ValueError as error:
        raise BuildError(str(error)) from None
    started = time.time()
    refinement = None
    if config.variant == "v3":  # v3 = the pose-only build on the poses refined once per sequence
        refinement = refine_poses(root, seq, out, config, workers=workers, poses_file=poses_file, progress=progress,
                                  dataset=dataset, backend=backend, scheduler=scheduler)
        poses_file = refinement.poses_path
    source = SequenceSource(str(root), str(seq), str(poses_file) if poses_file else None, dataset)
    sequence = source.open()
    config = config.for_sequence(sequence.has_labels)
    anchors = parse_frames(frames, len(sequence))
    folder = Path(out) / name / plain_name(sequence.name, "sequence", BuildError)
    for path in getattr(sequence, "scan_paths", []):
        if path.stat().st_size == 0:
            notice(f"{path}: an empty scan (0 points); the frames whose windows it is in have fewer points")
    inputs = {
        "dataset": dataset,
        "root": str(Path(root).resolve()),
        "sequence": sequence.name,
        "poses_file": str(sequence.poses_file.resolve()),
        "poses_sha256": file_sha256(sequence.poses_file),
        "scans": len(sequence),
        "labels": sequence.has_labels,
    }
    if refinement is not None:  # v3's registrations are logged once per sequence, not per anchor
        inputs.update(pose_method=refinement.method, registration_log=str(refinement.log_path.resolve()))
    if folder.is_dir() and not os.access(folder, os.W_OK):
        return _read_only_build(folder, config, fmt, inputs, name, anchors, started)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise BuildError(f"{error.filename}: cannot create the output folder ({error.strerror}); "
                         "choose a writable --out") from None
    with BuildLock(folder):
        return _locked_build(source, sequence, folder, config, fmt, inputs, name, anchors, workers, runner,
                             backend, scheduler, refinement, progress, started)


def _read_only_build(folder: Path, config: GtConfig, fmt: str, inputs: dict[str, Any], name: str,
                     anchors: range, started: float) -> BuildSummary:
    """A build folder that cannot be written: fine when it already holds every requested frame, verified."""
    manifest = _open_manifest(folder, config, fmt, inputs, name)
    output = OutputFolder(folder, fmt, config.output.frames_per_shard, dict(manifest.get("files", {})))
    damaged = [key for key, sha in output.files.items()
               if not (folder / key).is_file() or file_sha256(folder / key) != sha]
    missing = set(anchors) - output.built_frames()
    if manifest.get("status") != "complete" or missing or damaged or not output.files:
        raise BuildError(f"{folder}: not writable, and the build there is not complete for the frames asked "
                         f"({len(missing)} missing, {len(damaged)} damaged files); choose a writable --out")
    return BuildSummary(folder, len(anchors), len(anchors), 0, {}, time.time() - started, {})


def _locked_build(source: SequenceSource, sequence: Any, folder: Path, config: GtConfig, fmt: str,
                  inputs: dict[str, Any], name: str, anchors: range, workers: int, runner: Any, backend: str,
                  scheduler: str | None, refinement: Any, progress: bool, started: float) -> BuildSummary:
    manifest = _open_manifest(folder, config, fmt, inputs, name)
    output = OutputFolder(folder, fmt, config.output.frames_per_shard, manifest.setdefault("files", {}))
    old = output.old_layout()
    if old:
        raise BuildError(
            f"{folder} holds frames in the old layout ({old[0].name} beside manifest.json); move them into "
            f"{output.frames_dir}/ (mkdir {output.frames_dir} && mv {folder}/frames_*.parquet {folder}/[0-9]*.npz "
            f"{output.frames_dir}/) and rerun, or delete the folder to rebuild it"
        )
    text = to_toml(config, CONFIG_HEADER)
    config_path = folder / CONFIG_NAME
    if not config_path.is_file() or config_path.read_bytes() != text.encode():
        atomic_write_text(config_path, text)
    for line in output.verify() + output.clean_parts():
        notice(line)
    threads = threads_per_task(backend, workers)
    dynamics = dynamics_step(source, len(sequence), anchors, folder, config, runner, threads, inputs, progress)

    done_before = output.built_frames() | output.part_frames()
    todo = [a for a in anchors if a not in done_before]
    chunks = chunk_anchors(todo, workers, config.output.frames_per_shard)
    manifest["status"] = "running"
    manifest["pid"] = os.getpid()
    manifest.pop("error", None)
    _write_manifest(folder, manifest)

    failures: dict[int, str] = {}
    frame_seconds: dict[int, float] = {}
    merged: set[int] = set()
    new_logs: list[dict[str, np.ndarray]] = []
    # Shards holding parts of an earlier, interrupted run are merged too.
    pending = {a // config.output.frames_per_shard for a in output.part_frames()}
    chunks_left = {}
    for chunk in chunks:
        shard = chunk[0] // config.output.frames_per_shard
        chunks_left[shard] = chunks_left.get(shard, 0) + 1

    def merge(shard: int) -> None:
        frames_merged, logs = output.merge_shard(shard)
        new_logs.extend(logs)
        merged.update(frames_merged)
        _write_manifest(folder, manifest)  # the new file's checksum is on record before anything else

    bar = None
    stop = threading.Event()
    try:
        for shard in sorted(pending - set(chunks_left)):
            merge(shard)
        if progress and todo:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc=f"{name} seq {sequence.name}", unit="frame", smoothing=0.1)
            watcher = threading.Thread(
                target=_progress_watcher, args=(output.parts, set(todo), merged, bar, stop), daemon=True
            )
            watcher.start()
        output.parts.mkdir(parents=True, exist_ok=True)
        parent = (socket.gethostname(), os.getpid())
        tasks = [
            (chunk, (source, config.to_dict(), chunk, str(output.parts), threads, parent,
                     dynamics.masks if dynamics is not None else None))
            for chunk in chunks
        ]
        try:
            for chunk, (chunk_failures, chunk_seconds) in runner(run_chunk, tasks):
                failures.update(chunk_failures)
                frame_seconds.update(chunk_seconds)
                shard = chunk[0] // config.output.frames_per_shard
                chunks_left[shard] -= 1
                if chunks_left[shard] == 0:
                    merge(shard)
        except Exception as error:  # frame errors are caught in the workers: this is the machinery failing
            raise BuildError(
                f"the parallel run stopped ({type(error).__name__}: {error}). The frames finished so far "
                f"are kept in {folder}; rerun the same command to resume"
            ) from error
        if refinement is None:
            output.write_log(new_logs)
        for path in list(output.parts.iterdir()):
            if NPZ_NAME.match(path.name) and frame_of(path) in merged:
                path.unlink()
        if output.parts.is_dir() and not any(output.parts.iterdir()):
            output.parts.rmdir()
    except BaseException as error:
        interrupted = isinstance(error, (KeyboardInterrupt, SystemExit))
        manifest["status"] = "interrupted" if interrupted else "failed"
        manifest["error"] = f"{type(error).__name__}: {error}"
        manifest["frames"] = _frames_record(output, failures)
        manifest.pop("pid", None)
        try:
            _write_manifest(folder, manifest)
        except OSError:
            pass
        raise
    finally:
        stop.set()
        if bar is not None:
            bar.close()

    built = output.built_frames()
    wall = time.time() - started
    summary = BuildSummary(
        folder, len(anchors), len(anchors) - len(todo), len(set(todo) & built), failures, wall, frame_seconds,
        refinement.failed_scans if refinement is not None else {},
    )
    manifest["status"] = "complete" if set(anchors) <= built else "incomplete"
    manifest.pop("pid", None)
    manifest["frames"] = _frames_record(output, failures, built)
    manifest["runs"].append(
        {
            "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "requested": [anchors.start, anchors.stop],
            "skipped": summary.skipped,
            "built": summary.built,
            "failed": len(failures),
            "workers": workers,
            "backend": backend if scheduler is None else f"dask at {scheduler}",
            "wall_s": round(wall, 3),
            "frames_per_s": round(summary.frames_per_s, 3),
            "seconds_per_frame": _seconds_summary(frame_seconds),
        }
    )
    if dynamics is not None:
        manifest["dynamics"] = record_dynamics(dynamics, folder, sequence.name, sorted(set(anchors) & built),
                                               config.window.half_window)
        report_dynamics(manifest["dynamics"])
    _write_manifest(folder, manifest)
    return summary


def _frames_record(output: OutputFolder, failures: dict[int, str], built: set[int] | None = None) -> dict[str, Any]:
    if built is None:
        try:
            built = output.built_frames()
        except Exception:  # recording what is there must not hide the error being reported
            built = set()
    return {
        "done": frame_ranges(sorted(built)),
        "done_count": len(built),
        "failed": {str(k): v for k, v in sorted(failures.items())},
    }


def _seconds_summary(seconds: dict[int, float]) -> dict[str, float]:
    """Median and max worker seconds per frame of a run (empty when nothing was built)."""
    if not seconds:
        return {}
    values = np.array(list(seconds.values()))
    return {"median": round(float(np.median(values)), 4), "max": round(float(values.max()), 4)}


def _open_manifest(folder: Path, config: GtConfig, fmt: str, inputs: dict[str, Any], name: str) -> dict[str, Any]:
    """The folder's manifest, checked against this run's settings, or a new one."""
    path = folder / MANIFEST_NAME
    fresh = {
        "tool": "gtrefine",
        "code_version": code_version(),
        "name": name,
        "variant": config.variant,
        "format": fmt,
        "inputs": inputs,
        "config": config.to_dict(),
        "status": "new",
        "frames": {"done": [], "done_count": 0, "failed": {}},
        "runs": [],
    }
    manifest = read_manifest(path, BuildError, f"delete the folder {folder} to rebuild it")
    if manifest is None:
        return fresh
    saved_config = dict(migrate_flat_keys(manifest.get("config", {}), str(path)))
    for name, default in GtConfig().to_dict().items():  # a section added since (speed): its default is what ran
        if isinstance(default, dict) and name not in saved_config:
            saved_config[name] = default
    if "dynamics" not in manifest.get("config", {}):  # before [dynamics], labels (where there were any) ran
        saved_config["dynamics"] = {**saved_config["dynamics"], "method": "labels"}
    differences = setting_differences(saved_config, config.to_dict())
    if manifest.get("format") != fmt:
        differences.append(f"format: {manifest.get('format')!r} -> {fmt!r}")
    differences += input_differences(manifest.get("inputs", {}), inputs, ("poses_sha256", "scans", "labels"))
    if differences:
        raise BuildError(
            f"{folder} holds a build made with other settings ({'; '.join(differences)}). "
            "Resuming would mix the two: choose another --out (or --name), or delete the folder"
        )
    manifest["code_version"] = fresh["code_version"]
    manifest["inputs"] = inputs
    return manifest
