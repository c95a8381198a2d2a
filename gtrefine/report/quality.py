"""Ground-truth quality without the truth: map sharpness (MME, MPV) of every frame of a build.

``gtrefine quality OUT --seq S`` reads each build ``OUT/<name>/<seq>/`` one frame at a time
(``FrameStore``) and measures, per frame (``gtrefine.core.sharpness``):

- ``mme``, ``mpv``: the mean map entropy and mean plane variance of the ground-truth cloud;
- ``scan_mme``, ``scan_mpv``: the same of the anchor scan alone, passed through the build's own
  preparation, crop, voxel grid and outlier filters (a window of one scan: no drift between scans,
  so the sharp floor for that place), read from the build's dataset root;
- ``mpv_ratio`` = mpv / scan_mpv and ``mme_gain`` = mme - scan_mme (nats): the smear alarm's
  inputs. A build whose median ``mpv_ratio`` exceeds ``smear_threshold`` is flagged as smeared;
- optionally (``window = true``) ``window_mme``, ``window_mpv``: the window accumulated before
  voxelization (the same placements the build used), measured at every ``window_stride``-th
  ground-truth point.

Outputs in ``OUT/quality/<seq>/`` (or ``--out``): ``quality_frames.parquet`` (one row per build
and frame), ``quality_summary.json`` (per build: means, spreads, worst frames, the alarm),
``quality.png`` (the measures along the sequence, one line per build) and ``quality.toml`` (the
settings, loadable with ``--config``). No truth and no labels are needed.

``check_poses`` runs the same alarm on a pose-only build of a few sampled anchors from a poses
file, without writing a build: ``gtrefine poses`` calls it after a kiss-icp refinement.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from gtrefine.config import ConfigError, GtConfig, Section, read_toml, to_toml
from gtrefine.core.filters import range_mask
from gtrefine.core.geometry import transform_points
from gtrefine.core.sharpness import Sharpness, SharpnessParams, sharpness
from gtrefine.datasets import DEFAULT_DATASET, LidarSequence, open_sequence
from gtrefine.errors import DatasetError, QualityError
from gtrefine.io.atomic import (
    atomic_save_figure,
    atomic_write_json,
    atomic_write_parquet,
    atomic_write_text,
)
from gtrefine.io.icp_log import ICP_LOG_NAME, read_log
from gtrefine.io.manifest import read_manifest
from gtrefine.io.names import plain_name
from gtrefine.io.safe import check_writable, real_dir, recorded_path
from gtrefine.io.shards import FrameStore
from gtrefine.pipeline.pose_check import (
    ALARM_MEASURES,
    SmearAlarm,
    floor_cloud,
    format_check,
    smear_check,
)
from gtrefine.pipeline.preprocess import ScanCache
from gtrefine.pipeline.progress import progress_bar
from gtrefine.pipeline.window import window_indices

QUALITY_DIR = "quality"
FRAMES_NAME = "quality_frames.parquet"
SUMMARY_NAME = "quality_summary.json"
PLOT_NAME = "quality.png"
CONFIG_NAME = "quality.toml"
ROW_ORDER = ("v1", "v2", "v3", "oracle")  # as gtrefine score orders its rows


@dataclass(frozen=True)
class QualityConfig(Section):
    # Neighbourhoods of the sharpness measures (gtrefine.core.sharpness): radius (m), the fewest
    # points within it (the point included), MPV's planarity test (lambda3 <= planarity * lambda2,
    # lambda2 >= min_spread * lambda1).
    radius: float = 0.3
    min_neighbors: int = 10
    planarity: float = 0.5
    min_spread: float = 0.1
    # Smear alarm: the median over a build's frames of alarm_measure (mpv_ratio: MPV of the frame
    # over MPV of its anchor scan alone; mme_gain: the MME difference in nats) above smear_threshold
    # flags the build (docs/quality.md: calibrated on synthetic streets).
    alarm_measure: str = "mpv_ratio"
    smear_threshold: float = 1.0
    # Worst frames listed per build (by alarm_measure, or by MPV without the anchor scans).
    worst_frames: int = 5
    # Second view: the window accumulated before voxelization, at every window_stride-th GT point
    # (costs about one build of the frame: the window's scans are read and placed again).
    window: bool = False
    window_stride: int = 8
    # Maps (gtrefine quality --map, report/map_quality.py): regions of map_region_length m of path,
    # the map's points within map_region_radius m of the region's scans, every map_stride-th one
    # measured; revisits: scans within revisit_distance m of one at least revisit_gap m of path
    # earlier; revisit.png: a square crop of revisit_crop m about one of them, from every map.
    map_region_length: float = 20.0
    map_region_radius: float = 10.0
    map_stride: int = 4
    revisit_gap: float = 40.0  # beyond a +-17 scan window at KITTI's 1 m or so a scan
    revisit_distance: float = 5.0
    revisit_crop: float = 24.0

    def __post_init__(self) -> None:
        try:
            self.params()
        except ValueError as error:
            raise ConfigError(str(error)) from None
        if self.alarm_measure not in ALARM_MEASURES:
            raise ConfigError(
                f"alarm_measure = {self.alarm_measure!r}: choose one of {', '.join(ALARM_MEASURES)}"
            )
        if not np.isfinite(self.smear_threshold):
            raise ConfigError(f"smear_threshold = {self.smear_threshold}: must be a finite number")
        for name in ("map_region_length", "map_region_radius", "revisit_gap", "revisit_crop"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be > 0")
        if not self.revisit_distance >= 0:
            raise ConfigError(f"revisit_distance = {self.revisit_distance}: must be >= 0")
        for name in ("worst_frames", "window_stride", "map_stride"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be >= 1")

    def params(self) -> SharpnessParams:
        return SharpnessParams(self.radius, self.min_neighbors, self.planarity, self.min_spread)

    def alarm(self, samples: int = SmearAlarm.samples) -> SmearAlarm:
        """The smear alarm of these settings, as a pose check runs it on ``samples`` anchors."""
        return SmearAlarm(self.params(), self.alarm_measure, self.smear_threshold, samples)


def load_quality_config(path: str | Path | None = None, **overrides: Any) -> QualityConfig:
    """Defaults, then the TOML file's keys, then ``overrides`` (CLI options), validated once."""
    values = read_toml(path) if path is not None else {}
    values.update({k: v for k, v in overrides.items() if v is not None})
    return QualityConfig.from_dict(values, source=str(path) if path else "quality config")


# ----------------------------------------------------------------------------- one frame


def _as_row(prefix: str, result: Sharpness | None) -> dict[str, float]:
    if result is None:
        return {f"{prefix}mme": float("nan"), f"{prefix}mpv": float("nan")}
    return {f"{prefix}mme": result.mme, f"{prefix}mpv": result.mpv}


def frame_row(
    name: str,
    frame: int,
    points: np.ndarray,
    params: SharpnessParams,
    floor: Sharpness | None,
    window: Sharpness | None = None,
) -> dict[str, Any]:
    """One row of the per-frame table (``window`` only when the second view is measured)."""
    started = time.perf_counter()
    result = sharpness(points, params)
    row: dict[str, Any] = {
        "build": name,
        "frame": int(frame),
        "points": int(result.points),
        "measured": int(result.measured),
        "planar": int(result.planar),
        "mme": result.mme,
        "mpv": result.mpv,
    }
    row.update(_as_row("scan_", floor))
    row["mpv_ratio"] = row["mpv"] / row["scan_mpv"] if floor is not None else float("nan")
    row["mme_gain"] = row["mme"] - row["scan_mme"] if floor is not None else float("nan")
    if window is not None:
        row.update(_as_row("window_", window))
    row["seconds"] = time.perf_counter() - started
    return row


# ----------------------------------------------------------------------------- one build


@dataclass
class _Source:
    """What a build was made from, for the anchor scans and the window view (None: unavailable)."""

    sequence: LidarSequence | None
    config: GtConfig
    note: str
    corrections: dict[tuple[int, int], np.ndarray]


def _read_manifest(folder: Path) -> dict[str, Any]:
    path = folder / "manifest.json"
    if not path.is_file():
        raise QualityError(
            f"{path}: missing; {folder} is not a gtrefine build (expected "
            "OUT/<name>/<seq>/manifest.json)"
        )
    return read_manifest(path, QualityError, f"rebuild {folder} with gtrefine build")


def _source(
    folder: Path, manifest: dict[str, Any], root: str | Path | None, need_poses: bool
) -> _Source:
    try:
        config = GtConfig.from_saved(manifest["config"])
    except (KeyError, TypeError, ConfigError) as error:
        raise QualityError(f"{folder / 'manifest.json'}: no usable config ({error})") from None
    inputs = manifest.get("inputs", {})
    root = root if root is not None else inputs.get("root")
    seq = inputs.get("sequence", folder.name)
    if root is None:
        return _Source(None, config, "the manifest names no dataset root (pass --root)", {})
    try:
        poses_file = inputs.get("poses_file") if need_poses else None
        poses_file = recorded_path(poses_file, folder.parent.parent) if poses_file else None
        sequence = open_sequence(
            root,
            seq,
            poses_file,
            dataset=inputs.get("dataset", DEFAULT_DATASET),
            require_poses=need_poses,
        )
    except (DatasetError, FileNotFoundError) as error:
        return _Source(None, config, f"dataset unavailable: {error}", {})
    return _Source(sequence, config, "", _corrections(folder) if need_poses else {})


def _corrections(folder: Path) -> dict[tuple[int, int], np.ndarray]:
    """The accepted ICP corrections of a v2 build, by (anchor, scan); none for the other
    variants."""
    path = folder / ICP_LOG_NAME
    if not path.is_file():
        return {}
    log = read_log(folder).select(["anchor", "scan", "accepted", "correction"]).to_pydict()
    return {
        (a, s): np.array(c).reshape(4, 4)
        for a, s, ok, c in zip(log["anchor"], log["scan"], log["accepted"], log["correction"])
        if ok
    }


def _window_view(
    source: _Source, cache: ScanCache, anchor: int, points: np.ndarray, config: QualityConfig
) -> Sharpness:
    """The window as placed by the build (pose placement and accepted ICP corrections), merged and
    cropped but not voxelized nor filtered, measured at every window_stride-th GT point."""
    build = source.config
    poses = source.sequence.poses
    to_anchor = np.linalg.inv(poses[anchor])
    output = (
        source.corrections.get((anchor, anchor), np.eye(4))
        if build.window.anchor_frame == "refined"
        else np.eye(4)
    )
    to_output = np.linalg.inv(output)
    scans = cache.window(window_indices(anchor, len(source.sequence), build.window.half_window))
    cloud = np.concatenate(
        [
            transform_points(
                scans[j].points,
                to_output @ source.corrections.get((anchor, j), np.eye(4)) @ to_anchor @ poses[j],
            )
            for j in sorted(scans)
        ]
    )
    cloud = cloud[range_mask(cloud, 0.0, build.window.crop_radius)]
    return sharpness(cloud, config.params(), queries=points[:: config.window_stride])


def _anchor_floor(
    source: _Source,
    cache: ScanCache,
    frame: int,
    config: QualityConfig,
    floors: dict[tuple, Sharpness],
) -> Sharpness:
    """The measures of the anchor's own prepared scan, cached across builds prepared alike."""
    build, params = source.config, config.params()
    prep_key = (
        build.scan,
        build.window.crop_radius,
        build.filters,
        build.speed,
    )  # what the floor depends on
    key = (source.sequence.path.resolve(), frame, prep_key, params)
    if key not in floors:
        # Without the window view only this anchor's scan is needed: window() drops the earlier
        # ones, so the cache holds one scan, not every scan of the sequence.
        scan = cache.get(frame) if config.window else cache.window(range(frame, frame + 1))[frame]
        floors[key] = sharpness(floor_cloud(scan, build), params)
    return floors[key]


def measure_build(
    folder: Path,
    config: QualityConfig,
    frames: range | None = None,
    root: str | Path | None = None,
    progress: bool = True,
    floors: dict[tuple, Sharpness] | None = None,
) -> tuple[list[dict[str, Any]], str]:
    """Per-frame rows of one build, reading one frame at a time, and a note on what was not
    measured.

    ``floors`` caches the anchor scans' measures across builds made with the same preparation.
    """
    manifest = _read_manifest(folder)
    store = FrameStore(folder)
    source = _source(folder, manifest, root, need_poses=config.window)
    if source.sequence is not None:  # the anchor scans must be those the build was made from
        store.check_inputs(source.sequence)
    params = config.params()
    build = source.config
    floors = {} if floors is None else floors
    cache = ScanCache(source.sequence, build) if source.sequence is not None else None
    chosen = [f for f in store.frames if frames is None or f in frames]
    rows = []
    with progress_bar(
        progress and bool(chosen), len(chosen), f"quality {folder.parent.name}", "frame"
    ) as bar:
        for frame in chosen:
            points = store.read(frame)
            floor = window = None
            if cache is not None and 0 <= frame < len(source.sequence):
                floor = _anchor_floor(source, cache, frame, config, floors)
                if config.window:
                    window = _window_view(source, cache, frame, points, config)
            rows.append(frame_row(folder.parent.name, frame, points, params, floor, window))
            bar.update(1)
    note = source.note
    if config.window and source.sequence is None:
        note = note or "window view unavailable"
    return rows, note


# ----------------------------------------------------------------------------- summary and outputs


def _stats(values: np.ndarray) -> tuple[float, float]:
    values = values[np.isfinite(values)]
    return (
        (float(values.mean()), float(values.std())) if len(values) else (float("nan"), float("nan"))
    )


def _median(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(np.median(values)) if len(values) else float("nan")


def summarize_build(
    name: str, rows: list[dict[str, Any]], config: QualityConfig, note: str = ""
) -> dict[str, Any]:
    """Means and spreads of a build's frames, its worst frames and the smear alarm."""
    column = (
        {
            key: np.array([row[key] for row in rows], dtype=float)
            for key in rows[0]
            if key != "build"
        }
        if rows
        else {}
    )
    get = lambda key: column.get(key, np.zeros(0))  # noqa: E731
    mme_mean, mme_std = _stats(get("mme"))
    mpv_mean, mpv_std = _stats(get("mpv"))
    alarm = get(config.alarm_measure)
    has_floor = bool(np.isfinite(alarm).any())
    rank_by = config.alarm_measure if has_floor else "mpv"
    ranked = sorted(
        (row for row in rows if np.isfinite(row[rank_by])), key=lambda row: -row[rank_by]
    )
    median_alarm = _median(alarm)
    summary: dict[str, Any] = {
        "build": name,
        "frames": len(rows),
        "points_mean": _stats(get("points"))[0],
        "mme_mean": mme_mean,
        "mme_std": mme_std,
        "mpv_mean": mpv_mean,
        "mpv_std": mpv_std,
        "planar_share_mean": _stats(get("planar") / np.maximum(get("measured"), 1))[0],
        "scan_mme_mean": _stats(get("scan_mme"))[0],
        "scan_mpv_mean": _stats(get("scan_mpv"))[0],
        "mpv_ratio_median": _median(get("mpv_ratio")),
        "mme_gain_median": _median(get("mme_gain")),
        "alarm_measure": config.alarm_measure,
        "smear_threshold": config.smear_threshold,
        "smeared": bool(has_floor and median_alarm > config.smear_threshold),
        "smeared_frames": int(np.sum(alarm > config.smear_threshold)) if has_floor else None,
        "worst_frames": [
            {
                "frame": row["frame"],
                "mme": row["mme"],
                "mpv": row["mpv"],
                "mpv_ratio": row["mpv_ratio"],
                "mme_gain": row["mme_gain"],
            }
            for row in ranked[: config.worst_frames]
        ],
        "seconds_per_frame": _stats(get("seconds"))[0],
    }
    if "window_mme" in column:
        summary["window_mme_mean"], summary["window_mme_std"] = _stats(get("window_mme"))
        summary["window_mpv_mean"], summary["window_mpv_std"] = _stats(get("window_mpv"))
    if note:
        summary["note"] = note
    return summary


def frames_table(rows: list[dict[str, Any]]) -> pa.Table:
    if not rows:
        return pa.table({"build": pa.array([], pa.string()), "frame": pa.array([], pa.int32())})
    columns = {key: [row.get(key, float("nan")) for row in rows] for key in rows[0]}
    types = {
        "build": pa.string(),
        "frame": pa.int32(),
        "points": pa.int32(),
        "measured": pa.int32(),
        "planar": pa.int32(),
    }
    return pa.table(
        {key: pa.array(values, types.get(key, pa.float64())) for key, values in columns.items()}
    )


def plot_quality(
    rows: list[dict[str, Any]],
    names: list[str],
    path: Path,
    title: str,
    threshold: float,
    alarm: str,
) -> Path:
    """PNG of MME, MPV and the smear alarm's measure along the sequence, one line per build."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [
        ("mme", "MME (nats)"),
        ("mpv", "MPV (m²)"),
        (alarm, "MPV / anchor scan's" if alarm == "mpv_ratio" else "MME - anchor scan's (nats)"),
    ]
    figure, axes = plt.subplots(len(keys), 1, figsize=(10, 8), sharex=True)
    for name in names:
        mine = [row for row in rows if row["build"] == name]
        x = [row["frame"] for row in mine]
        for axis, (key, _) in zip(axes, keys):
            axis.plot(x, [row[key] for row in mine], label=name, linewidth=1.2)
    for axis, (key, label) in zip(axes, keys):
        axis.set_ylabel(label)
        axis.grid(alpha=0.3)
    axes[1].set_yscale("log")
    axes[2].axhline(
        threshold, color="red", linestyle="--", linewidth=1, label=f"smear threshold {threshold:g}"
    )
    axes[0].legend(loc="best", fontsize=8)
    axes[2].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("frame")
    axes[0].set_title(title)
    figure.tight_layout()
    return atomic_save_figure(figure, path)


@dataclass
class QualityReport:
    folder: Path
    summary: dict[str, Any]

    @property
    def frames_path(self) -> Path:
        return self.folder / FRAMES_NAME

    @property
    def plot_path(self) -> Path:
        return self.folder / PLOT_NAME


def build_folders(out: Path, seq: str, names: list[str] | None) -> list[Path]:
    """The named builds, or every ``OUT/<name>/<seq>/`` with a manifest (v1, v2, v3, oracle
    first)."""
    if names is None:
        rank = {name: i for i, name in enumerate(ROW_ORDER)}
        folders = sorted(
            (p.parent for p in out.glob(f"*/{seq}/manifest.json")),
            key=lambda p: (rank.get(p.parent.name, len(rank)), p.parent.name),
        )
        if not folders:
            raise QualityError(
                f"{out}: no built folder for sequence {seq} (expected "
                f"OUT/<name>/{seq}/manifest.json)"
            )
        return folders
    folders = []
    for name in names:
        folder = out / plain_name(name, "--names", QualityError) / seq
        if not (folder / "manifest.json").is_file():
            raise QualityError(
                f"{folder / 'manifest.json'}: missing; no build named {name!r} for sequence {seq} "
                f"in {out}"
            )
        folders.append(folder)
    return folders


def run_quality(
    out: str | Path,
    seq: str,
    names: list[str] | None = None,
    frames: range | None = None,
    config: QualityConfig = QualityConfig(),
    root: str | Path | None = None,
    report_dir: str | Path | None = None,
    progress: bool = True,
) -> QualityReport:
    """Measures every frame of the named builds (default: all) and writes the report's four
    files."""
    out = Path(out)
    if root is not None and not (Path(root) / "sequences" / seq).is_dir():
        raise QualityError(
            f"{Path(root) / 'sequences' / seq}: --root holds no such sequence folder"
        )
    folders = build_folders(out, seq, names)
    # never through a link inside OUT; checked writable before any work
    folder = real_dir(report_dir) if report_dir is not None else real_dir(out, QUALITY_DIR, seq)
    check_writable(folder, "--report", QualityError)
    report_folder = folder
    floors: dict[tuple, Sharpness] = {}
    rows: list[dict[str, Any]] = []
    builds = []
    for folder in folders:
        mine, note = measure_build(folder, config, frames, root, progress, floors)
        rows.extend(mine)
        builds.append(summarize_build(folder.parent.name, mine, config, note))
        builds[-1]["pose_check"] = _read_manifest(folder).get("pose_check")
    folder = report_folder
    summary = {
        "sequence": seq,
        "out": str(out.resolve()),
        "frames": None if frames is None else [frames.start, frames.stop],
        "settings": config.to_dict(),
        "builds": builds,
        "files": {
            "frames": str(folder / FRAMES_NAME),
            "plot": str(folder / PLOT_NAME),
            "config": str(folder / CONFIG_NAME),
        },
    }
    summary = _json_safe(summary)
    atomic_write_parquet(folder / FRAMES_NAME, frames_table(rows))
    atomic_write_text(
        folder / CONFIG_NAME,
        to_toml(config, "gtrefine quality settings (load with gtrefine quality --config FILE)"),
    )
    plot_quality(
        rows,
        [b["build"] for b in builds],
        folder / PLOT_NAME,
        f"sequence {seq}: sharpness of each frame",
        config.smear_threshold,
        config.alarm_measure,
    )
    atomic_write_json(folder / SUMMARY_NAME, summary)
    return QualityReport(folder, summary)


def _json_safe(value: Any) -> Any:
    """NaN (a measure with nothing to average, a ratio without the anchor scans) becomes null."""
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


QUALITY_HEADERS = (
    "build",
    "frames",
    "MME mean",
    "MME std",
    "MPV mean (m²)",
    "MPV std",
    "planar (%)",
    "MPV / scan",
    "MME - scan",
    "smeared frames",
    "smeared",
)


def _quality_row(b: dict[str, Any]) -> list[Any]:
    """One build's row of the terminal table (None where a measure does not apply)."""
    return [
        b["build"],
        b["frames"],
        b["mme_mean"],
        b["mme_std"],
        b["mpv_mean"],
        b["mpv_std"],
        None if b["planar_share_mean"] is None else 100 * b["planar_share_mean"],
        b["mpv_ratio_median"],
        b["mme_gain_median"],
        "-" if b["smeared_frames"] is None else b["smeared_frames"],
        "SMEARED" if b["smeared"] else ("-" if b["smeared_frames"] is None else "no"),
    ]


def format_quality(summary: dict[str, Any]) -> str:
    """The terminal table: one row per build, then its worst frames and any notes."""
    from gtrefine.report.tables import table

    settings = summary["settings"]
    alarm = settings["alarm_measure"]
    headers = list(QUALITY_HEADERS)
    body = [_quality_row(b) for b in summary["builds"]]
    if any("window_mme_mean" in b for b in summary["builds"]):
        headers += ["window MME", "window MPV"]
        for row, b in zip(body, summary["builds"]):
            row += [b.get("window_mme_mean"), b.get("window_mpv_mean")]
    body = [["-" if value is None else value for value in row] for row in body]
    lines = [table(headers, body)]
    lines.append(
        f"(radius {settings['radius']:g} m, at least {settings['min_neighbors']} points; "
        f"MPV / scan, MME - scan: medians over frames against each anchor scan alone; "
        f"smeared: median {alarm} above {settings['smear_threshold']:g})"
    )
    key = alarm if any(b["smeared_frames"] is not None for b in summary["builds"]) else "mpv"
    for b in summary["builds"]:
        worst = ", ".join(
            f"{w['frame']} ({w[key]:.3g})" for w in b["worst_frames"] if w[key] is not None
        )
        lines.append(f"  {b['build']}: worst frames by {key}: {worst or 'none'}")
        if b.get("note"):
            lines.append(f"  {b['build']}: {b['note']}")
        if b.get("pose_check"):
            lines.append(
                f"  {b['build']}: built on estimated poses, {format_check(b['pose_check'])}"
            )
    lines.append(f"per-frame table {summary['files']['frames']}, plot {summary['files']['plot']}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- poses without a
# build


def check_poses(
    root: str | Path,
    seq: str,
    poses_file: str | Path,
    build_config: GtConfig,
    config: QualityConfig = QualityConfig(),
    samples: int = 8,
    write_to: str | Path | None = None,
    dataset: str = DEFAULT_DATASET,
) -> dict[str, Any]:
    """:func:`gtrefine.pipeline.pose_check.smear_check` of the sequence placed by ``poses_file``,
    with this config's alarm, on ``samples`` anchors."""
    sequence = open_sequence(root, seq, poses_file, dataset=dataset)
    return smear_check(sequence, build_config, config.alarm(samples), write_to)
