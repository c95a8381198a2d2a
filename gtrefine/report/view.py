"""``gtrefine view``: a Rerun recording of a sequence's builds that a person scrubs frame by frame.

One timeline, ``frame`` (the anchor). The 3D view is the anchor's LiDAR frame, where every build
keeps its ground truth; per frame it holds

- ``builds/<name>/gt``: the build's ground-truth cloud, coloured by height;
- ``builds/<name>/window/<decision>``: the window's scans as the build placed them (their
  ``[icp] voxel`` clouds, what ICP registered), one cloud per ICP decision (``DECISIONS``:
  accepted; rejected by motion, by displacement Δ; no correspondences; pose only), and
  ``builds/<name>/window/scans``: one point per scan at its placed sensor origin, labelled
  with the decision's numbers;
- ``world/...``: the trajectories (dataset poses, refined poses, truth), placed so that the
  anchor's dataset pose is the origin; v3's registrations as edges between refined sensor
  origins, the ones of the anchor labelled, and loop closures where the registration log has them;
- ``series/<measure>/<name>``: points per frame, the quality report's MME, MPV and MPV ratio
  (``gtrefine quality``, read where it exists), and the score against the truth where the
  sequence has it (mean squared distance to the true surfaces, ghost share);
- ``events/smear/<name>``: a warning at each frame the smear alarm flags.

Frames are streamed: one frame of each build is in memory at a time, plus the prepared scans of
one window. ``every`` and ``point_budget`` bound the recording's size. What a build lacks (no
dataset root for the window, no quality report, no truth) is left out and named in ``notes``.
A further layer is one more function in ``FRAME_LAYERS`` (per build and frame) or
``STATIC_LAYERS`` (once), each given the ``SequenceView`` and the recording.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from gtrefine.config import GtConfig
from gtrefine.core.geometry import transform_points
from gtrefine.datasets import DEFAULT_DATASET, LidarSequence, open_sequence
from gtrefine.errors import DatasetError, UserError, ViewError
from gtrefine.io.icp_log import ICP_LOG_NAME
from gtrefine.io.recording import (
    DEFAULT_POINT_BUDGET,
    Recording,
    check_rrd_path,
    cloud,
    require_rerun,
    viewer_env,
)
from gtrefine.io.registration_log import pointer_of_build, read_registration_log
from gtrefine.io.shards import FrameStore
from gtrefine.pipeline.preprocess import ScanCache
from gtrefine.pipeline.progress import progress_bar
from gtrefine.pipeline.window import window_indices
from gtrefine.report.quality import FRAMES_NAME, QUALITY_DIR, SUMMARY_NAME, build_folders
from gtrefine.report.render import densest_structure
from gtrefine.report.score import SURFACE, TRUE_POSES, Truth, frame_accuracy, load_truth

APPLICATION = "clouddiffusion-gtrefine"
# The ICP decision on a window scan: its class id (the index), name and colour in the recording.
DECISIONS = (
    ("accepted", (40, 200, 80)),
    ("rejected_motion", (230, 60, 50)),
    ("rejected_displacement", (250, 160, 30)),
    ("no_correspondences", (170, 90, 220)),
    ("pose_only", (140, 140, 140)),
)
DECISION_OF_REASON = {
    "ok": "accepted",
    "motion": "rejected_motion",
    "displacement": "rejected_displacement",
    "no_correspondences": "no_correspondences",
    "too_few_points": "no_correspondences",
    "no_reference": "pose_only",
}
TRAJECTORY_COLORS = {"dataset": (200, 200, 200), "refined": (60, 140, 255), "truth": (255, 215, 0)}
QUALITY_SERIES = ("mme", "mpv", "mpv_ratio")


@dataclass(frozen=True)
class ViewOptions:
    """What ``gtrefine view`` records: builds (None: all), frames, every k-th, points a cloud."""

    names: tuple[str, ...] | None = None
    frames: range | None = None
    every: int = 1
    point_budget: int = DEFAULT_POINT_BUDGET
    window: bool = True
    root: str | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ViewError(f"--every {self.every}: must be 1 or more")
        if self.point_budget < 1:
            raise ViewError(f"--point-budget {self.point_budget}: must be 1 or more")


@dataclass
class BuildSource:
    """One build as the recording reads it: its frames, settings, poses and ICP decisions."""

    name: str
    folder: Path
    store: FrameStore
    config: GtConfig
    sequence: LidarSequence | None  # opened with the poses the build used; None without the dataset
    decisions: dict[int, list[dict[str, Any]]]  # anchor -> its log rows (v2), empty otherwise
    note: str = ""

    def placement(self, anchor: int, row: dict[str, Any] | None, scan: int) -> np.ndarray:
        """Where the build put ``scan`` in the output frame of ``anchor`` (as the build did)."""
        poses = self.sequence.poses
        correction = _matrix(row) if row is not None and row["accepted"] else np.eye(4)
        output = np.eye(4)
        if self.config.window.anchor_frame == "refined":
            own = next((r for r in self.decisions.get(anchor, []) if r["scan"] == anchor), None)
            output = _matrix(own) if own is not None and own["accepted"] else np.eye(4)
        return np.linalg.inv(output) @ correction @ np.linalg.inv(poses[anchor]) @ poses[scan]


def _matrix(row: dict[str, Any]) -> np.ndarray:
    return np.asarray(row["correction"], dtype=np.float64).reshape(4, 4)


def _read_decisions(folder: Path) -> dict[int, list[dict[str, Any]]]:
    path = folder / ICP_LOG_NAME
    if not path.is_file():
        return {}
    columns = [
        "anchor",
        "scan",
        "accepted",
        "reason",
        "fitness",
        "translation",
        "rotation_deg",
        "displacement",
        "correction",
    ]
    by_anchor: dict[int, list[dict[str, Any]]] = {}
    for row in pq.read_table(path, columns=columns).to_pylist():
        by_anchor.setdefault(int(row["anchor"]), []).append(row)
    return by_anchor


def open_build(folder: Path, root: str | None) -> BuildSource:
    """A build's frames, config, decisions and (where its dataset is reachable) its sequence."""
    manifest_path = folder / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text())
        config = GtConfig.from_dict(manifest["config"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ViewError(f"{manifest_path}: not a readable gtrefine manifest ({error})") from None
    store = FrameStore(folder)
    inputs = manifest.get("inputs", {})
    root = root if root is not None else inputs.get("root")
    sequence, note = None, ""
    if root is None:
        note = "the manifest names no dataset root (pass --root)"
    else:
        try:
            sequence = open_sequence(
                root,
                inputs.get("sequence", folder.name),
                inputs.get("poses_file"),
                dataset=inputs.get("dataset", DEFAULT_DATASET),
            )
        except (DatasetError, FileNotFoundError) as error:
            note = f"dataset unavailable, no window or trajectory: {error}"
    return BuildSource(
        folder.parent.name, folder, store, config, sequence, _read_decisions(folder), note
    )


# ----------------------------------------------------------------------------- what a frame holds


def decision_label(scan: int, row: dict[str, Any] | None) -> tuple[str, str]:
    """(decision, label) of one window scan from its log row (None: placed by its pose only)."""
    if row is None:
        return "pose_only", f"{scan}: pose only"
    decision = DECISION_OF_REASON.get(row["reason"], "pose_only")
    if row["reason"] in ("no_reference", "too_few_points", "no_correspondences"):
        return decision, f"{scan}: {row['reason']}"
    return decision, (
        f"{scan}: {row['reason']} Δ {row['displacement']:.3f} m, t {row['translation']:.3f} m, "
        f"r {row['rotation_deg']:.2f}°, fitness {row['fitness']:.2f}"
    )


def log_ground_truth(
    view: SequenceView, build: BuildSource, frame: int, recording: Recording
) -> None:
    entity = f"builds/{build.name}/gt"
    if frame not in build.store:
        recording.log(entity, recording.rr.Clear(recursive=False))
        return
    points = build.store.read(frame)
    recording.log(entity, cloud(recording.rr, points, view.options.point_budget, radius=0.05))
    recording.log(f"series/points/{build.name}", recording.rr.Scalars(float(len(points))))
    if view.truth is not None and 0 <= frame < len(view.truth.poses):
        accuracy, ghost = frame_accuracy(points, view.truth, frame)
        recording.log(f"series/accuracy_m2/{build.name}", recording.rr.Scalars(accuracy))
        recording.log(f"series/ghost_share/{build.name}", recording.rr.Scalars(ghost))


def log_window(view: SequenceView, build: BuildSource, frame: int, recording: Recording) -> None:
    """The window's scans as placed, one cloud per decision, and a labelled point per scan."""
    rr = recording.rr
    if not view.options.window or build.sequence is None or frame not in build.store:
        return
    rows = {int(r["scan"]): r for r in build.decisions.get(frame, [])}
    cache = view.scan_cache(build)
    scans = cache.window(
        window_indices(frame, len(build.sequence), build.config.window.half_window)
    )
    parts: dict[str, list[np.ndarray]] = {name: [] for name, _ in DECISIONS}
    origins, labels, classes = [], [], []
    names = [name for name, _ in DECISIONS]
    for scan in sorted(scans):
        placement = build.placement(frame, rows.get(scan), scan)
        decision, label = decision_label(scan, rows.get(scan))
        parts[decision].append(transform_points(scans[scan].icp_points, placement))
        origins.append(placement[:3, 3])
        labels.append(label)
        classes.append(names.index(decision))
    for name, color in DECISIONS:
        points = np.concatenate(parts[name]) if parts[name] else np.zeros((0, 3))
        recording.log(
            f"builds/{build.name}/window/{name}",
            cloud(rr, points, view.options.point_budget, color=color, radius=0.02),
        )
    recording.log(
        f"builds/{build.name}/window/scans",
        rr.Points3D(
            np.array(origins, np.float32),
            labels=labels,
            class_ids=classes,
            radii=0.15,
            show_labels=True,
        ),  # the viewer hides labels beyond a few points otherwise
    )


def log_quality(view: SequenceView, build: BuildSource, frame: int, recording: Recording) -> None:
    row = view.quality.get((build.name, frame))
    if row is None:
        return
    for measure in QUALITY_SERIES:
        value = row.get(measure)
        if value is not None and np.isfinite(value):
            recording.log(f"series/{measure}/{build.name}", recording.rr.Scalars(float(value)))
    alarm = row.get(view.alarm_measure)
    if alarm is not None and np.isfinite(alarm) and alarm > view.smear_threshold:
        recording.log(
            f"events/smear/{build.name}",
            recording.rr.TextLog(
                f"{build.name} frame {frame}: {view.alarm_measure} {alarm:.3g} > "
                f"{view.smear_threshold:g} (smeared)",
                level=recording.rr.TextLogLevel.WARN,
            ),
        )


def log_anchor_pose(view: SequenceView, frame: int, recording: Recording) -> None:
    """World -> the anchor's frame by its dataset pose, so the trajectories pass by the clouds."""
    if view.dataset_poses is None or not 0 <= frame < len(view.dataset_poses):
        return
    to_anchor = np.linalg.inv(view.dataset_poses[frame])
    recording.log(
        "world", recording.rr.Transform3D(translation=to_anchor[:3, 3], mat3x3=to_anchor[:3, :3])
    )
    if view.registrations is not None:
        log_anchor_registrations(view, frame, recording)


# ----------------------------------------------------------------------------- logged once


def log_trajectories(view: SequenceView, recording: Recording) -> None:
    for kind, poses in view.trajectories.items():
        recording.log(
            f"world/trajectory/{kind}",
            recording.rr.LineStrips3D(
                [poses[:, :3, 3].astype(np.float32)],
                colors=[TRAJECTORY_COLORS[kind]],
                radii=0.05,
                labels=[kind],
            ),
            static=True,
        )


def edge_kind(row: dict[str, Any], neighbors: int) -> str:
    """accepted / rejected registration, or loop_closure: a pair farther apart than the graph's
    neighbours (or marked ``loop`` in the log, where a loop-closure step writes that column)."""
    if row.get("loop") or abs(int(row["source"]) - int(row["target"])) > neighbors:
        return "loop_closures"
    return "accepted" if row["accepted"] else "rejected"


def log_registrations(view: SequenceView, recording: Recording) -> None:
    """v3's registrations as edges between the refined sensor origins, by kind (static)."""
    if view.registrations is None or view.refined_poses is None:
        return
    origins = view.refined_poses[:, :3, 3]
    colors = {"accepted": (60, 140, 255), "rejected": (230, 60, 50), "loop_closures": (255, 0, 255)}
    strips: dict[str, list[np.ndarray]] = {kind: [] for kind in colors}
    for row in view.registrations:
        strips[edge_kind(row, view.graph_neighbors)].append(origins[[row["source"], row["target"]]])
    for kind, lines in strips.items():
        if lines:
            recording.log(
                f"world/registrations/{kind}",
                recording.rr.LineStrips3D(
                    np.array(lines, np.float32), colors=[colors[kind]], radii=0.02
                ),
                static=True,
            )


def log_anchor_registrations(view: SequenceView, frame: int, recording: Recording) -> None:
    origins = view.refined_poses[:, :3, 3]
    mine = view.registrations_of.get(frame, [])
    labels = [
        f"{r['source']}→{r['target']}: {r['reason']} Δ {r['displacement']:.3f} m" for r in mine
    ]
    recording.log(
        "world/registrations/of_anchor",
        recording.rr.LineStrips3D(
            np.array([origins[[r["source"], r["target"]]] for r in mine], np.float32).reshape(
                -1, 2, 3
            ),
            labels=labels,
            colors=[(255, 255, 255)],
            radii=0.04,
        ),
    )


FRAME_LAYERS: tuple[Callable[..., None], ...] = (log_ground_truth, log_window, log_quality)
STATIC_LAYERS: tuple[Callable[..., None], ...] = (log_trajectories, log_registrations)


# ----------------------------------------------------------------------------- the run


@dataclass
class ViewSummary:
    path: Path
    builds: list[str]
    frames: int
    bytes: int
    notes: list[str] = field(default_factory=list)


class SequenceView:
    """One recording of a sequence's builds: ``run()`` opens the inputs, logs the static layers,
    then streams the frames."""

    def __init__(self, out: str | Path, seq: str, options: ViewOptions = ViewOptions()):
        self.out = Path(out)
        self.seq = seq
        self.options = options
        self.notes: list[str] = []
        self.builds: list[BuildSource] = []
        self.truth: Truth | None = None
        self.dataset_poses: np.ndarray | None = None
        self.refined_poses: np.ndarray | None = None
        self.trajectories: dict[str, np.ndarray] = {}
        self.registrations: list[dict[str, Any]] | None = None
        self.registrations_of: dict[int, list[dict[str, Any]]] = {}
        self.graph_neighbors = 0
        self.quality: dict[tuple[str, int], dict[str, Any]] = {}
        self.alarm_measure, self.smear_threshold = "mpv_ratio", float("inf")
        self._caches: dict[tuple, ScanCache] = {}

    def run(self, rrd: str | Path) -> ViewSummary:
        self.open_builds()
        self.open_trajectories()
        self.open_registrations()
        self.open_quality()
        frames = self.frames()
        with Recording(rrd, APPLICATION) as recording:
            self.log_legend(recording)
            for layer in STATIC_LAYERS:
                layer(self, recording)
            bar = progress_bar(self.options.progress, len(frames), f"view {self.seq}", "frame")
            with bar:
                for frame in frames:
                    recording.at(frame)
                    log_anchor_pose(self, frame, recording)
                    for build in self.builds:
                        for layer in FRAME_LAYERS:
                            layer(self, build, frame, recording)
                    bar.update(1)
        path = Path(rrd)
        return ViewSummary(
            path, [b.name for b in self.builds], len(frames), path.stat().st_size, self.notes
        )

    def open_builds(self) -> None:
        names = list(self.options.names) if self.options.names else None
        try:
            folders = build_folders(self.out, self.seq, names)
        except UserError as error:
            raise ViewError(str(error)) from None
        self.builds = [open_build(folder, self.options.root) for folder in folders]
        self.notes += [f"{b.name}: {b.note}" for b in self.builds if b.note]

    def open_trajectories(self) -> None:
        """The dataset poses, refined ones (OUT/poses/<seq>) and truth, where they exist."""
        with_data = next((b for b in self.builds if b.sequence is not None), None)
        if with_data is None:
            return
        path = with_data.sequence.path
        if (path / "poses.txt").is_file():  # the dataset's own poses, whatever a build used
            self.dataset_poses = with_data.sequence.read_poses(path / "poses.txt")
            self.trajectories["dataset"] = self.dataset_poses
        refined = self.out / "poses" / self.seq / "poses_refined.txt"
        if refined.is_file():
            self.refined_poses = self.trajectories["refined"] = with_data.sequence.read_poses(
                refined
            )
        if (path / TRUE_POSES).is_file() and (path / SURFACE).is_file():
            self.truth = load_truth(with_data.sequence)
            self.trajectories["truth"] = self.truth.poses

    def open_registrations(self) -> None:
        pointer = next(
            (p for p in (pointer_of_build(b.folder) for b in self.builds) if p is not None), None
        )
        if pointer is None or self.refined_poses is None:
            return
        try:
            log = read_registration_log(pointer)
        except FileNotFoundError as error:
            self.notes.append(f"registrations left out: {error}")
            return
        self.registrations = log.drop_columns(["transform", "correction"]).to_pylist()
        for row in self.registrations:
            for scan in {int(row["source"]), int(row["target"])}:
                self.registrations_of.setdefault(scan, []).append(row)
        manifest = pointer.parent / "poses_manifest.json"
        config = json.loads(manifest.read_text()).get("config", {}) if manifest.is_file() else {}
        self.graph_neighbors = int(config.get("poses", {}).get("graph_neighbors", 5))

    def open_quality(self) -> None:
        folder = self.out / QUALITY_DIR / self.seq
        if not (folder / FRAMES_NAME).is_file():
            self.notes.append(
                f"no quality series: {folder / FRAMES_NAME} missing (run gtrefine quality first)"
            )
            return
        for row in pq.read_table(folder / FRAMES_NAME).to_pylist():
            self.quality[(row["build"], int(row["frame"]))] = row
        if (folder / SUMMARY_NAME).is_file():
            settings = json.loads((folder / SUMMARY_NAME).read_text()).get("settings", {})
            self.alarm_measure = settings.get("alarm_measure", self.alarm_measure)
            self.smear_threshold = float(settings.get("smear_threshold", 1.0))

    def frames(self) -> list[int]:
        built = sorted(set().union(*(b.store.frames for b in self.builds)))
        chosen = [f for f in built if self.options.frames is None or f in self.options.frames]
        if not chosen:
            raise ViewError(
                f"{self.out}: no built frame of sequence {self.seq} in the frames asked for"
            )
        return chosen[:: self.options.every]

    def scan_cache(self, build: BuildSource) -> ScanCache:
        """One cache of prepared scans for builds that prepare them alike (reading costs most)."""
        key = (str(build.sequence.path), build.config.scan, build.config.icp.voxel)
        if key not in self._caches:
            self._caches[key] = ScanCache(build.sequence, build.config)
        return self._caches[key]

    def log_legend(self, recording: Recording) -> None:
        """The decisions' names and colours, and the layout the viewer opens with: one 3D view per
        build side by side (its cloud, window and the trajectories), the series and events below."""
        rr = recording.rr
        context = rr.AnnotationContext(
            [(i, name, color) for i, (name, color) in enumerate(DECISIONS)]
        )
        for build in self.builds:
            recording.log(f"builds/{build.name}/window", context, static=True)
        import rerun.blueprint as rrb

        x, y = self.look_target()
        eye = rrb.archetypes.EyeControls3D(
            position=[x - 10.0, y - 6.0, 22.0], look_target=[x, y, 0.0], eye_up=[0.0, 0.0, 1.0]
        )
        views = [
            rrb.Spatial3DView(
                name=b.name, contents=[f"/builds/{b.name}/**", "/world/**"], eye_controls=eye
            )
            for b in self.builds
        ]
        measures = ["mpv_ratio", "points"] + (["accuracy_m2"] if self.truth is not None else [])
        below = [rrb.TimeSeriesView(name=m, contents=f"/series/{m}/**") for m in measures]
        below.append(rrb.TextLogView(name="smear alarm", contents="/events/**"))
        layout = rrb.Vertical(rrb.Horizontal(*views), rrb.Horizontal(*below), row_shares=[3, 1])
        panels = [
            rrb.TimePanel(timeline="frame"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.BlueprintPanel(state="collapsed"),
        ]
        recording.stream.send_blueprint(rrb.Blueprint(layout, *panels))

    def look_target(self) -> tuple[float, float]:
        """Where the 3D views first look: the densest structure of the first build's first frame,
        where doubled walls show best (as ``gtrefine render`` zooms)."""
        build = self.builds[0]
        first = next((f for f in self.frames() if f in build.store), None)
        return densest_structure(build.store.read(first), 8.0) if first is not None else (8.0, 0.0)


def write_view(
    out: str | Path, seq: str, rrd: str | Path, options: ViewOptions = ViewOptions()
) -> ViewSummary:
    """``gtrefine view``: writes the recording ``rrd`` of the builds of ``OUT/*/<seq>``."""
    require_rerun()  # before any work: without the extra, one line saying what to install
    check_rrd_path(rrd)
    return SequenceView(out, seq, options).run(rrd)


def viewer_command(path: str | Path, web: bool = True) -> list[str]:
    """The command that opens ``path`` in Rerun's viewer: the web viewer on 127.0.0.1 (what works
    over SSH), or the native one."""
    command = [sys.executable, "-m", "rerun"]
    return command + (["--web-viewer", "--bind", "127.0.0.1", str(path)] if web else [str(path)])


def open_viewer(path: str | Path, web: bool = True) -> int:
    """Serves ``path`` until Ctrl-C, with Rerun's analytics off for this viewer (``viewer_env``)."""
    require_rerun()
    try:
        return subprocess.run(viewer_command(path, web), env=viewer_env(), check=False).returncode
    except KeyboardInterrupt:
        return 0
