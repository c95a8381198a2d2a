"""``gtrefine map``: the whole-sequence static map the field trains and evaluates on (LiDiff's).

``StaticMapBuild(...).run()`` places every scan of a sequence by its poses, drops moving classes
by label and points within 3.5 m, and keeps the first point of each 0.1 m voxel, exactly as
LiDiff's ``map_from_scans.py`` (see :mod:`gtrefine.core.static_map`). Variants:

- ``v1``: the dataset's ``poses.txt``: LiDiff's ``map_clean.npy`` itself;
- ``v3``: the poses refined once per sequence by ``gtrefine poses`` (``OUT/poses/<seq>/``);
- ``oracle``: the true poses of a synthetic sequence (``poses_true.txt``), the map without pose
  error that ``gtrefine quality --map`` compares the others with.

Output: ``OUT/map/<variant>/sequences/<seq>/`` (:mod:`gtrefine.io.static_map_files`). Memory holds
only the tiles near the sensor; the map itself streams to disk.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from tqdm import tqdm

from gtrefine.core.static_map import (
    LIDIFF_NEAR,
    LIDIFF_VOXEL,
    FirstVoxelTiles,
    lidiff_pose,
    one_torch_thread,
    static_points,
)
from gtrefine.datasets import LidarSequence, open_sequence
from gtrefine.errors import BuildError, OutputError, PoseError, SmearedPosesError
from gtrefine.io.atomic import atomic_write_text
from gtrefine.io.lock import BuildLock
from gtrefine.io.manifest import read_manifest
from gtrefine.io.provenance import code_version, file_sha256
from gtrefine.io.static_map_files import MANIFEST_NAME, MAP_NAME, TILES_DIR, MapStream
from gtrefine.pipeline.options import RunOptions
from gtrefine.pipeline.pose_check import CHECK_NAME, refusal_text
from gtrefine.pipeline.trajectory import TRUE_POSES

MAP_DIR = "map"
VARIANTS = ("v1", "v3", "oracle")
REFINED_POSES = Path("poses") / "{seq}" / "poses_refined.txt"
REFINED_MANIFEST = "poses_manifest.json"


@dataclass(frozen=True)
class MapConfig:
    """How the map is made; LiDiff's values are the defaults (saved in every map's manifest)."""

    voxel: float = LIDIFF_VOXEL  # m
    near: float = LIDIFF_NEAR  # m, over the norm of (x, y, z, remission) as LiDiff
    tile_size: float = 51.2  # m, side of a Parquet tile and of a key set in memory
    idle_scans: int = (
        50  # a tile's key set leaves memory after this many scans without a point in it
    )

    def __post_init__(self) -> None:
        if not (self.voxel > 0 and self.near >= 0 and self.idle_scans >= 1):
            raise BuildError(f"map settings {asdict(self)}: voxel > 0, near >= 0, idle_scans >= 1")
        if abs(round(self.tile_size / self.voxel) * self.voxel - self.tile_size) > 1e-9:
            raise BuildError(
                f"tile_size {self.tile_size} m is not a whole number of {self.voxel} m voxels"
            )

    @property
    def tile_voxels(self) -> int:
        return round(self.tile_size / self.voxel)


@dataclass
class MapSummary:
    folder: Path
    reused: bool
    scans: int
    points: int
    tiles: int
    labels: bool
    wall_s: float
    peak_rss_mib: float


def refined_poses_file(out: str | os.PathLike, seq: str, accept_smeared: bool = False) -> Path:
    """``OUT/poses/<seq>/poses_refined.txt`` of a finished refinement, else a ``PoseError``;
    estimated poses their smear check flagged are a ``SmearedPosesError`` unless accepted."""
    path = Path(out) / str(REFINED_POSES).format(seq=seq)
    manifest = read_manifest(
        path.parent / REFINED_MANIFEST, PoseError, f"run gtrefine poses --seq {seq} again"
    )
    if manifest is None or manifest.get("status") != "complete":
        raise PoseError(
            f"{path.parent}: no finished pose refinement; run gtrefine poses --seq {seq} "
            f"--out {out} first (v3 maps are placed by its poses)"
        )
    if not path.is_file() or file_sha256(path) != manifest.get("outputs", {}).get("poses_sha256"):
        raise PoseError(
            f"{path}: missing or changed after its refinement; run gtrefine poses again"
        )
    check = manifest.get("smear_check")
    if check is not None and check["smeared"] and not accept_smeared:
        estimator = manifest.get("estimate", {}).get("estimator")
        method = (
            f"{estimator} odometry, refined by {manifest['method']}"
            if estimator
            else manifest["method"]
        )
        raise SmearedPosesError(refusal_text(check, method, path.parent / CHECK_NAME))
    return path


class StaticMapBuild:
    """One map of one sequence; ``run()`` lists its steps."""

    def __init__(self, variant: str, options: RunOptions, config: MapConfig = MapConfig()):
        if variant not in VARIANTS:
            raise BuildError(
                f"--variant {variant!r}: a map is v1 (dataset poses), v3 (refined poses) or "
                "oracle (true poses, synthetic sequences)"
            )
        if options.root is None or options.seq is None:
            raise BuildError("a map needs a dataset root (--root) and a sequence (--seq)")
        self.root, self.seq, self.out = Path(options.root), options.seq, Path(options.out)
        self.variant, self.config, self.dataset, self.progress = (
            variant,
            config,
            options.dataset,
            options.progress,
        )
        self.folder = self.out / MAP_DIR / variant / "sequences" / self.seq
        self.accept_smeared_poses = options.accept_smeared_poses

    def run(self) -> MapSummary:
        started = time.time()
        sequence, poses_file = self.open_inputs()
        inputs = self.describe_inputs(sequence, poses_file)
        existing = self.finished(inputs)
        if existing is not None:
            return self.summary(existing, reused=True)
        self.prepare_folder()
        with BuildLock(self.folder, BuildError):
            stream = MapStream(self.folder)
            with one_torch_thread():
                self.accumulate(sequence, stream)
            self.write_outputs(sequence, poses_file, stream)
            manifest = self.write_manifest(inputs, stream, time.time() - started)
            stream.remove()
        return self.summary(manifest, reused=False)

    def open_inputs(self) -> tuple[LidarSequence, Path]:
        poses_file = None
        if self.variant == "v3":
            poses_file = refined_poses_file(self.out, self.seq, self.accept_smeared_poses)
        elif self.variant == "oracle":
            poses_file = self.true_poses_file()
        sequence = open_sequence(self.root, self.seq, poses_file, dataset=self.dataset)
        return sequence, Path(sequence.poses_file)

    def true_poses_file(self) -> Path:
        folder = open_sequence(self.root, self.seq, dataset=self.dataset, require_poses=False).path
        path = folder / TRUE_POSES
        if not path.is_file():
            raise BuildError(
                f"{path}: missing; the oracle map needs the true poses, which only synthetic "
                "sequences have (gtrefine synth writes them)"
            )
        return path

    def describe_inputs(self, sequence: LidarSequence, poses_file: Path) -> dict[str, Any]:
        return {
            "root": str(self.root.resolve()),
            "sequence": sequence.name,
            "dataset": self.dataset,
            "variant": self.variant,
            "poses_file": str(poses_file.resolve()),
            "poses_sha256": file_sha256(poses_file),
            "scans": len(sequence),
            "labels": sequence.has_labels,
        }

    def finished(self, inputs: dict[str, Any]) -> dict[str, Any] | None:
        """The manifest of a finished map of the same inputs and settings (reused), else None."""
        manifest = read_manifest(self.folder / MANIFEST_NAME, OutputError, f"delete {self.folder}")
        if manifest is None or manifest.get("status") != "complete":
            return None
        same = manifest.get("inputs") == inputs and manifest.get("config") == asdict(self.config)
        map_path = self.folder / MAP_NAME
        intact = map_path.is_file() and file_sha256(map_path) == manifest["outputs"].get(
            "map_sha256"
        )
        return manifest if same and intact else None

    def prepare_folder(self) -> None:
        for part in (self.out, self.out / MAP_DIR, self.folder.parent, self.folder):
            if part.is_symlink():
                raise OutputError(
                    f"{part} is a symbolic link; a map is written only into real folders"
                )
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / MANIFEST_NAME).unlink(
            missing_ok=True
        )  # from here on the folder is not a map

    def accumulate(self, sequence: LidarSequence, stream: MapStream) -> None:
        """Every scan, in order: filtered, placed, and its points of new voxels appended."""
        tr = sequence.calib.Tr if hasattr(sequence, "calib") else None
        camera_poses = getattr(sequence, "camera_poses", None)
        voxels = FirstVoxelTiles(
            self.config.voxel, self.config.tile_voxels, self.config.idle_scans, stream.tile_points
        )
        bar = tqdm(
            total=len(sequence),
            desc=f"map {self.variant} seq {sequence.name}",
            unit="scan",
            disable=not self.progress,
        )
        for index in range(len(sequence)):
            scan = sequence.scan(index)
            labels = sequence.labels(index, len(scan))
            pose = lidiff_pose(camera_poses[index], tr) if tr is not None else sequence.poses[index]
            points = static_points(scan, labels, pose, self.config.near)
            new, tiles = voxels.add(points)
            stream.append(points[new], tiles)
            bar.update(1)
            bar.set_postfix(points=stream.points, refresh=False)
        bar.close()
        self.reloads = voxels.reloads

    def write_outputs(self, sequence: LidarSequence, poses_file: Path, stream: MapStream) -> None:
        stream.write_npy(self.folder / MAP_NAME)
        tiles = self.folder / TILES_DIR
        if tiles.is_symlink():
            raise OutputError(f"{tiles} is a symbolic link; remove it")
        shutil.rmtree(tiles, ignore_errors=True)
        self.tile_rows = stream.write_tiles(tiles, self.config.tile_size)
        atomic_write_text(self.folder / "poses.txt", poses_file.read_text())
        calib = sequence.path / "calib.txt" if hasattr(sequence, "path") else None
        if calib is not None and calib.is_file():
            atomic_write_text(self.folder / "calib.txt", calib.read_text())

    def write_manifest(
        self, inputs: dict[str, Any], stream: MapStream, wall: float
    ) -> dict[str, Any]:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        manifest = {
            "tool": "gtrefine map",
            "code_version": code_version(),
            "status": "complete",
            "inputs": inputs,
            "config": asdict(self.config),
            "frame": "LiDAR frame of scan 0 (inv(Tr) @ P @ Tr), metres, as LiDiff's map_clean.npy",
            "moving_objects": (
                "removed by label" if inputs["labels"] else "kept: the sequence has no labels"
            ),
            "outputs": {
                "map": MAP_NAME,
                "map_sha256": file_sha256(self.folder / MAP_NAME),
                "points": stream.points,
                "tiles": len(self.tile_rows),
            },
            "run": {
                "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "wall_s": round(wall, 3),
                "peak_rss_mib": round(peak, 1),
                "tile_reloads": self.reloads,
            },
        }
        atomic_write_text(self.folder / MANIFEST_NAME, json.dumps(manifest, indent=2))
        return manifest

    def summary(self, manifest: dict[str, Any], reused: bool) -> MapSummary:
        run, outputs = manifest["run"], manifest["outputs"]
        return MapSummary(
            self.folder,
            reused,
            manifest["inputs"]["scans"],
            outputs["points"],
            outputs["tiles"],
            manifest["inputs"]["labels"],
            run["wall_s"],
            run["peak_rss_mib"],
        )


def format_map_summary(summary: MapSummary) -> str:
    state = (
        "reused"
        if summary.reused
        else f"built in {summary.wall_s:.1f} s, peak {summary.peak_rss_mib:.0f} MiB"
    )
    labels = "" if summary.labels else "; no labels: moving objects were NOT removed"
    return (
        f"{summary.folder}: {summary.points:,} points from {summary.scans} scans, "
        f"{summary.tiles} tiles "
        f"({state}){labels}"
    )
