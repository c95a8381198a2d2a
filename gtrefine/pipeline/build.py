"""Builds the ground truth of a sequence: anchors in contiguous chunks on parallel workers,
resumable.

Each worker takes a contiguous run of anchors, so that every scan is read and prepared once per
worker (``ScanCache``), and writes each finished frame atomically to ``.parts/`` beside the output.
The main process merges a shard's parts into its Parquet file (or NPZ files) in ``frames/`` as soon
as all its chunks are back, recording each file's SHA-256 in the manifest, and the ICP log once at
the end. A rerun of the same command verifies and then skips every frame already written, in a
shard or a part (a damaged file is named and rebuilt), so an interrupted build resumes where it
stopped and ends with the same bytes as an uninterrupted one. One run at a time holds the folder.
"""

from __future__ import annotations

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

from gtrefine.config import CONFIG_HEADER, SECTIONS_BEFORE_THEY_EXISTED, GtConfig, to_toml
from gtrefine.datasets import SequenceSource, sequence_name
from gtrefine.errors import BuildError, DamagedFile, SmearedPosesError, UserError
from gtrefine.io.atomic import (
    atomic_write_bytes,
    atomic_write_parquet,
    atomic_write_text,
    npz_bytes,
)
from gtrefine.io.dynamic_masks import DynamicMasks
from gtrefine.io.icp_log import ICP_LOG_NAME, ICP_LOG_SCHEMA, columns_to_table, decision_columns
from gtrefine.io.names import build_name, plain_name
from gtrefine.io.provenance import code_version, file_sha256
from gtrefine.io.safe import read_parquet, real_dir, refuse_links_inside, relative_to_root
from gtrefine.io.shards import (
    FRAMES_DIR,
    MANIFEST_NAME,
    NPZ_NAME,
    SHARD_NAME,
    check_frame_file,
    frame_of,
    load_error,
    shard_frames,
    shard_name,
    write_npz_frame,
    write_shard,
)
from gtrefine.pipeline.dynamics import DynamicsJob, dynamics_step, record_dynamics, report_dynamics
from gtrefine.pipeline.job import ResumableJob
from gtrefine.pipeline.options import RunOptions, frames_within
from gtrefine.pipeline.pose_check import CHECK_NAME, refusal_text
from gtrefine.pipeline.poses import PoseRefinement, RefinedPoses
from gtrefine.pipeline.preprocess import ScanCache
from gtrefine.pipeline.progress import progress_bar
from gtrefine.pipeline.runners import make_runner, parent_gone, threads_per_task
from gtrefine.pipeline.window import build_anchor, window_indices

CONFIG_NAME = "config.toml"
# A section missing from a saved manifest ran with what it had before the section existed.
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
    failed_scans: dict[int, str] = field(
        default_factory=dict
    )  # v3: scans its pose refinement could not read
    pose_check: dict[str, Any] | None = (
        None  # v3 on estimated poses: their smear check (pose_check.py)
    )

    @property
    def frames_per_s(self) -> float:
        return self.built / self.wall_s if self.wall_s > 0 else 0.0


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
        if (
            last
            and len(last) < length
            and last[-1] + 1 == anchor
            and last[0] // frames_per_shard == anchor // frames_per_shard
        ):
            last.append(anchor)
        else:
            chunks.append([anchor])
    return chunks


def run_chunk(
    source: SequenceSource,
    config_values: dict[str, Any],
    anchors: list[int],
    parts_dir: str,
    threads: int,
    parent: tuple[str, int] | None = None,
    dynamic: DynamicMasks | None = None,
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
                failures[anchor] = (
                    "no points left after filtering: check the scans of its window and the "
                    "[scan], [filters] and [gates] settings"
                )
                continue
            log = decision_columns(sequence.name, anchor, result.decisions)
            data = npz_bytes(points=result.points, **{f"log_{k}": v for k, v in log.items()})
            atomic_write_bytes(Path(parts_dir) / f"{anchor:06d}.npz", data)
            seconds[anchor] = time.perf_counter() - started
        except Exception as error:  # a failed frame is reported and the run goes on
            last = traceback.extract_tb(error.__traceback__)[-1]
            failures[anchor] = (
                f"{type(error).__name__}: {error} (at {Path(last.filename).name}:{last.lineno})"
            )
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
    """The files of one built sequence: ``frames/`` (shards or NPZ frames), parts, log, manifest,
    config.

    ``files`` maps each output file (relative to the folder) to its SHA-256, as the manifest records
    it.
    """

    def __init__(
        self,
        folder: Path,
        fmt: str,
        frames_per_shard: int,
        files: dict[str, str] | None = None,
        sizes: dict[str, int] | None = None,
    ):
        self.folder = folder
        self.frames_dir = folder / FRAMES_DIR
        self.fmt = fmt
        self.frames_per_shard = frames_per_shard
        self.parts = folder / PARTS_DIR
        self.files: dict[str, str] = files if files is not None else {}
        self.sizes: dict[str, int] = sizes if sizes is not None else {}  # bytes, what readers check

    def key(self, path: Path) -> str:
        return path.relative_to(self.folder).as_posix()

    def record(self, path: Path) -> None:
        self.files[self.key(path)] = file_sha256(path)
        self.sizes[self.key(path)] = path.stat().st_size

    def forget(self, key: str) -> None:
        self.files.pop(key, None)
        self.sizes.pop(key, None)

    def old_layout(self) -> list[Path]:
        if not self.folder.is_dir():
            return []
        return sorted(
            p for p in self.folder.iterdir() if SHARD_NAME.match(p.name) or NPZ_NAME.match(p.name)
        )

    def frame_files(self) -> list[Path]:
        if not self.frames_dir.is_dir():
            return []
        return sorted(
            p
            for p in self.frames_dir.iterdir()
            if SHARD_NAME.match(p.name) or NPZ_NAME.match(p.name)
        )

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
            found.append(
                f"{log}: damaged or missing (its SHA-256 differs from manifest.json); "
                "its frames are all rebuilt"
            )
            for path in self.frame_files():
                path.unlink()
            self.files.clear()
            self.sizes.clear()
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
            self.forget(key)
        for key in [k for k in self.files if k != log_key and not (self.folder / k).is_file()]:
            found.append(
                f"{self.folder / key}: recorded in manifest.json but missing; rebuilding its frames"
            )
            self.forget(key)
        return found

    def clean_parts(self) -> list[str]:
        """Discards what in ``.parts/`` is not a readable part (junk, truncated files, temporary
        files of
        killed workers), so that those frames are built again. Returns one line per file
        discarded."""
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
        part_paths = (
            sorted(
                p
                for p in self.parts.iterdir()
                if NPZ_NAME.match(p.name) and start <= frame_of(p) < stop
            )
            if self.parts.is_dir()
            else []
        )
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
                table = read_parquet(path)
                for frame, flat in zip(
                    table.column("frame").to_pylist(),
                    table.column("points").to_numpy(zero_copy_only=False),
                ):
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
            old = read_parquet(path)
            keep = (
                ~np.isin(np.asarray(old.column("anchor")), list(rebuilt))
                if rebuilt
                else np.ones(old.num_rows, bool)
            )
            tables.insert(0, old.filter(pa.array(keep)).cast(ICP_LOG_SCHEMA))
        table = pa.concat_tables(tables) if tables else ICP_LOG_SCHEMA.empty_table()
        if table.num_rows:
            order = np.lexsort(
                (np.asarray(table.column("scan")), np.asarray(table.column("anchor")))
            )
            table = table.take(pa.array(order))
        atomic_write_parquet(path, table.cast(ICP_LOG_SCHEMA).combine_chunks())
        self.record(path)


def _progress_watcher(
    parts: Path, todo: set[int], merged: set[int], bar: Any, stop: threading.Event
) -> None:
    shown = 0
    while not stop.wait(0.5):
        try:
            present = {frame_of(p) for p in parts.iterdir() if NPZ_NAME.match(p.name)}
        except OSError:  # not made yet, or removed at the end
            present = set()
        done = len((present | merged) & todo)
        bar.update(done - shown)
        shown = done


def _frames_record(
    output: OutputFolder, failures: dict[int, str], built: set[int] | None = None
) -> dict[str, Any]:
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


class SequenceBuild:
    """The build (or resume) of one sequence into ``OUT/<name>/<seq>/``, ``name`` defaulting to the
    variant.

    ``options`` (``RunOptions``) says how it runs: chunks of anchors on ``workers`` local processes
    (``backend="local"``, joblib) or on a Dask cluster (``backend="dask"``: the one at
    ``scheduler``, else a local one of ``workers`` processes), in ``fmt``, for ``frames``. The
    folder is locked for the run; a resume first verifies what it reuses (``OutputFolder.verify``,
    ``clean_parts``). An interrupted or failed run leaves the manifest's status ``interrupted`` or
    ``failed``, never ``running``. ``run()`` lists the steps; each is a method using the state the
    steps before it set.
    """

    def __init__(self, config: GtConfig, options: RunOptions):
        if options.root is None or options.seq is None:
            raise BuildError("a build needs a dataset root (--root) and a sequence (--seq)")
        self.config = config
        self.options = options
        self.name = build_name(options.name or config.variant, "--name", BuildError)
        seq = sequence_name(
            options.seq, options.dataset
        )  # before any work: it names the output folders
        real_dir(
            options.out, self.name, seq, create=False
        )  # a link below OUT: refused before v3 refines
        self.started = time.time()
        self.refinement: RefinedPoses | None = None
        self.failures: dict[int, str] = {}
        self.frame_seconds: dict[int, float] = {}
        self.merged: set[int] = set()
        self.new_logs: list[dict[str, np.ndarray]] = []

    def run(self) -> BuildSummary:
        self.open_inputs()
        self.check_poses()
        if self.folder.is_dir() and not os.access(self.folder, os.W_OK):
            return self.reuse_read_only()
        self.make_folder()
        with self.job.lock():
            self.open_manifest()
            self.verify_and_clean()
            self.plan_chunks()
            with self.job.running(self.manifest, on_stop=self.record_frames):
                self.judge_dynamics()
                self.run_and_merge()
                self.write_log()
            return self.finish()

    # ------------------------------------------------------------------ steps

    def open_inputs(self) -> None:
        """The sequence (v3: on the poses refined once per sequence, refined or reused first), the
        anchors asked for, the output folder, and the inputs the manifest records."""
        options = self.options
        self.runner = make_runner(options.backend, options.workers, options.scheduler)
        poses_file = options.poses_file
        if (
            self.config.variant == "v3"
        ):  # v3 = the pose-only build on the poses refined once per sequence
            self.refinement = PoseRefinement(self.config, options.replace(method=None)).run()
            poses_file = str(self.refinement.poses_path)
        self.source = SequenceSource(
            str(options.root), str(options.seq), poses_file, options.dataset
        )
        self.sequence = self.source.open()
        self.config = self.config.for_sequence(self.sequence.has_labels)  # [dynamics] auto resolved
        self.anchors = frames_within(options.frames, len(self.sequence))
        self.folder = real_dir(
            options.out,
            self.name,
            plain_name(self.sequence.name, "sequence", BuildError),
            create=False,
        )
        self.job = ResumableJob(self.folder, MANIFEST_NAME, BuildError, "rebuild it")
        for path in getattr(self.sequence, "scan_paths", []):
            if path.stat().st_size == 0:
                notice(
                    f"{path}: an empty scan (0 points); the frames whose windows it is in have "
                    "fewer points"
                )
        self.inputs = self._inputs()

    def check_poses(self) -> None:
        """Poses estimated from the scans (v3 without poses.txt) are refused before any
        frame is written when their smear check flagged them, unless the run options accept them;
        the check goes into the manifest (``pose_check``) either way."""
        check = self.refinement.smear_check if self.refinement is not None else None
        self.pose_check = None if check is None else {**check, "accepted": bool(check["smeared"])}
        if check is not None and check["smeared"] and not self.options.accept_smeared_poses:
            raise SmearedPosesError(
                refusal_text(
                    check, self.refinement.estimated_by, self.refinement.folder / CHECK_NAME
                )
            )

    def _inputs(self) -> dict[str, Any]:
        sequence = self.sequence
        inputs = {
            "dataset": self.options.dataset,
            "root": str(Path(self.options.root).resolve()),
            "sequence": sequence.name,
            "poses_file": relative_to_root(sequence.poses_file, self.options.out),
            "poses_sha256": file_sha256(sequence.poses_file),
            "scans": len(sequence),
            "scans_digest": getattr(sequence, "scans_digest", None),
            "labels": sequence.has_labels,
        }
        if (
            self.refinement is not None
        ):  # v3's registrations are logged once per sequence, not per anchor
            inputs.update(
                pose_method=self.refinement.method,
                registration_log=relative_to_root(self.refinement.log_path, self.options.out),
            )
        return inputs

    def reuse_read_only(self) -> BuildSummary:
        """A folder that cannot be written: fine when it already holds every requested frame,
        verified."""
        manifest = self.checked_manifest()
        output = OutputFolder(
            self.folder,
            self.options.fmt,
            self.config.output.frames_per_shard,
            dict(manifest.get("files", {})),
        )
        refuse_links_inside(self.folder, FRAMES_DIR)
        damaged = [
            key
            for key, sha in output.files.items()
            if not (self.folder / key).is_file() or file_sha256(self.folder / key) != sha
        ]
        missing = set(self.anchors) - output.built_frames()
        if manifest.get("status") != "complete" or missing or damaged or not output.files:
            raise BuildError(
                f"{self.folder}: not writable, and the build there is not complete for the frames "
                f"asked ({len(missing)} missing, {len(damaged)} damaged files); choose a writable "
                "--out"
            )
        return BuildSummary(
            self.folder, len(self.anchors), len(self.anchors), 0, {}, time.time() - self.started, {}
        )

    def make_folder(self) -> None:
        """Every folder below OUT a real folder (made where missing), never a link."""
        self.folder = real_dir(self.options.out, self.name, self.folder.name)

    def open_manifest(self) -> None:
        """The manifest (checked against this run, or new), the frame files it records, and the
        config saved beside them; frames in the old layout are refused with the move that fixes
        it."""
        refuse_links_inside(self.folder, FRAMES_DIR, PARTS_DIR)  # nothing is written through a link
        self.manifest = self.checked_manifest()
        self.manifest.pop("pose_check", None)
        if self.pose_check is not None:
            self.manifest["pose_check"] = self.pose_check
        self.output = OutputFolder(
            self.folder,
            self.options.fmt,
            self.config.output.frames_per_shard,
            self.manifest.setdefault("files", {}),
            self.manifest.setdefault("sizes", {}),
        )
        old = self.output.old_layout()
        if old:
            frames_dir, folder = self.output.frames_dir, self.folder
            raise BuildError(
                f"{folder} holds frames in the old layout ({old[0].name} beside manifest.json); "
                "move them into "
                f"{frames_dir}/ (mkdir {frames_dir} && mv {folder}/frames_*.parquet "
                f"{folder}/[0-9]*.npz "
                f"{frames_dir}/) and rerun, or delete the folder to rebuild it"
            )
        text = to_toml(self.config, CONFIG_HEADER)
        config_path = self.folder / CONFIG_NAME
        if not config_path.is_file() or config_path.read_bytes() != text.encode():
            atomic_write_text(config_path, text)

    def checked_manifest(self) -> dict[str, Any]:
        """The folder's manifest, refused if made with other settings or inputs, or a new one."""
        manifest = self.job.read_manifest()
        if manifest is None:
            return self._fresh_manifest()
        fmt = self.options.fmt
        changed = (
            [f"format: {manifest.get('format')!r} -> {fmt!r}"]
            if manifest.get("format") != fmt
            else []
        )
        self.job.refuse(
            self.job.differences(
                manifest, self.config.to_dict(), saved_defaults(), self.inputs, changed
            ),
            "a build",
            "choose another --out (or --name), or delete the folder",
        )
        manifest["code_version"] = code_version()
        manifest["inputs"] = self.inputs
        return manifest

    def _fresh_manifest(self) -> dict[str, Any]:
        return {
            "tool": "gtrefine",
            "code_version": code_version(),
            "name": self.name,
            "variant": self.config.variant,
            "format": self.options.fmt,
            "inputs": self.inputs,
            "config": self.config.to_dict(),
            "status": "new",
            "frames": {"done": [], "done_count": 0, "failed": {}},
            "runs": [],
        }

    def verify_and_clean(self) -> None:
        """Damaged or unrecorded frame files and unreadable parts are named, and their frames
        rebuilt."""
        for line in self.output.verify() + self.output.clean_parts():
            notice(line)

    def judge_dynamics(self) -> None:
        """Free-space masks (and per-scan counts) of the scans of the anchors' windows, once per
        sequence, reused from an interrupted run (:mod:`gtrefine.pipeline.dynamics`)."""
        job = DynamicsJob(self.source, self.runner, self.options.progress)
        self.dynamics = dynamics_step(
            job, len(self.sequence), self.anchors, self.folder, self.config, self.inputs
        )

    def plan_chunks(self) -> None:
        """The anchors left to build, in chunks of contiguous anchors within one shard each, and the
        shards to merge (those of the chunks, and those holding parts of an interrupted run)."""
        per_shard = self.config.output.frames_per_shard
        done_before = self.output.built_frames() | self.output.part_frames()
        self.todo = [a for a in self.anchors if a not in done_before]
        self.chunks = chunk_anchors(self.todo, self.options.workers, per_shard)
        self.pending = {a // per_shard for a in self.output.part_frames()}
        self.chunks_left: dict[int, int] = {}
        for chunk in self.chunks:
            shard = chunk[0] // per_shard
            self.chunks_left[shard] = self.chunks_left.get(shard, 0) + 1

    def run_and_merge(self) -> None:
        """Runs the chunks on the runner and merges each shard as soon as its last chunk is back."""
        for shard in sorted(self.pending - set(self.chunks_left)):
            self.merge(shard)
        stop = threading.Event()
        description = f"{self.name} seq {self.sequence.name}"
        with progress_bar(
            self.options.progress and bool(self.todo), len(self.todo), description, "frame"
        ) as bar:
            if self.options.progress and self.todo:
                threading.Thread(
                    target=_progress_watcher,
                    daemon=True,
                    args=(self.output.parts, set(self.todo), self.merged, bar, stop),
                ).start()
            try:
                self.run_chunks()
            finally:
                stop.set()

    def run_chunks(self) -> None:
        self.output.parts.mkdir(parents=True, exist_ok=True)
        parent = (socket.gethostname(), os.getpid())
        threads = threads_per_task(self.options.backend, self.options.workers)
        values = self.config.to_dict()
        masks = self.dynamics.masks if self.dynamics is not None else None
        parts = str(self.output.parts)
        tasks = [
            (chunk, (self.source, values, chunk, parts, threads, parent, masks))
            for chunk in self.chunks
        ]
        try:
            for chunk, (chunk_failures, chunk_seconds) in self.runner(run_chunk, tasks):
                self.failures.update(chunk_failures)
                self.frame_seconds.update(chunk_seconds)
                shard = chunk[0] // self.config.output.frames_per_shard
                self.chunks_left[shard] -= 1
                if self.chunks_left[shard] == 0:
                    self.merge(shard)
        except (
            UserError
        ):  # a full disk while merging, a damaged part: already one line naming the file
            raise
        except (
            Exception
        ) as error:  # frame errors are caught in the workers: this is the machinery failing
            raise self.job.machinery_failed(error, "frames", self.folder) from error

    def merge(self, shard: int) -> None:
        frames_merged, logs = self.output.merge_shard(shard)
        self.new_logs.extend(logs)
        self.merged.update(frames_merged)
        self.job.write_manifest(
            self.manifest
        )  # the new file's checksum is on record before anything else

    def write_log(self) -> None:
        """The ICP log (v3 has none per anchor: its registrations are logged once per sequence),
        then
        the parts that are now in their shards are removed."""
        if self.refinement is None:
            self.output.write_log(self.new_logs)
        parts = self.output.parts
        for path in list(parts.iterdir()):
            if NPZ_NAME.match(path.name) and frame_of(path) in self.merged:
                path.unlink()
        if parts.is_dir() and not any(parts.iterdir()):
            parts.rmdir()

    def record_frames(self, manifest: dict[str, Any]) -> None:
        manifest["frames"] = _frames_record(self.output, self.failures)

    def finish(self) -> BuildSummary:
        """The summary, and the manifest's status, frames and record of this run."""
        built = self.output.built_frames()
        anchors, todo = self.anchors, self.todo
        summary = BuildSummary(
            self.folder,
            len(anchors),
            len(anchors) - len(todo),
            len(set(todo) & built),
            self.failures,
            time.time() - self.started,
            self.frame_seconds,
            self.refinement.failed_scans if self.refinement is not None else {},
            self.pose_check,
        )
        manifest = self.manifest
        manifest["status"] = "complete" if set(anchors) <= built else "incomplete"
        manifest["frames"] = _frames_record(self.output, self.failures, built)
        manifest["runs"].append(
            {
                "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "requested": [anchors.start, anchors.stop],
                "skipped": summary.skipped,
                "built": summary.built,
                "failed": len(self.failures),
                "workers": self.options.workers,
                "backend": self.options.backend_description(),
                "wall_s": round(summary.wall_s, 3),
                "frames_per_s": round(summary.frames_per_s, 3),
                "seconds_per_frame": _seconds_summary(self.frame_seconds),
            }
        )
        if self.dynamics is not None:
            frames = sorted(set(anchors) & built)
            manifest["dynamics"] = record_dynamics(
                self.dynamics,
                self.folder,
                self.sequence.name,
                frames,
                self.config.window.half_window,
            )
            report_dynamics(manifest["dynamics"])
        self.job.write_manifest(manifest)
        return summary


def saved_defaults() -> dict[str, Any]:
    """What a manifest saved before a section existed ran with: today's defaults, with the sections
    of ``SECTIONS_BEFORE_THEY_EXISTED`` as they ran then."""
    defaults = GtConfig().to_dict()
    for section, values in SECTIONS_BEFORE_THEY_EXISTED.items():
        defaults[section] = {**defaults[section], **values}
    return defaults


def build_sequence(
    root: str | os.PathLike, seq: str, out: str | os.PathLike, config: GtConfig, **options: Any
) -> BuildSummary:
    """``SequenceBuild(config, RunOptions(root=root, seq=seq, out=out, **options)).run()``: a build
    from Python with the run options as keywords (``workers=4, frames="0:100"``)."""
    return SequenceBuild(config, RunOptions(root=root, seq=seq, out=out, **options)).run()
