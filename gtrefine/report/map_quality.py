"""A whole-sequence map's quality without truth, region by region along the track.

``gtrefine quality OUT --seq S --map v1 --map v3 [--map oracle] [--map NAME=FOLDER]`` reads maps
made by ``gtrefine map`` (``OUT/map/<variant>/sequences/<seq>/``, or any map folder named) and
cuts the track into regions of ``map_region_length`` metres of path (of the first map's poses;
every map is cut at the same scans). A region of a map is its points within
``map_region_radius`` metres (horizontally) of the sensor positions of the region's scans, by
that map's own poses (``poses.txt`` in the map folder), read from the map's Parquet tiles only.
Its MME and MPV (:mod:`gtrefine.core.sharpness`, the ``[quality]`` radius and planarity) are
measured at every ``map_stride``-th point of the region, over all the map's points around it.

Revisits: a scan within ``revisit_distance`` metres of an earlier scan at least ``revisit_gap``
metres of path before it (positions of the oracle map where there is one, else of the first
map) marks both scans' regions as revisited: there a map from locally consistent poses doubles
every surface seen twice. ``revisit.png`` shows the same crop (``revisit_crop`` metres square, about
the revisiting scan, by each map's poses) from every map side by side, from above.

Outputs beside the frame report (``OUT/quality/<seq>/`` or ``--report``): ``map_regions.parquet``
(one row per map and region), ``map_quality.json`` (per map: means, revisit means, and the ratio
to the oracle map where there is one), ``map_quality.png`` (MME and MPV along the track) and
``revisit.png``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
from scipy.spatial import cKDTree

from gtrefine.core.sharpness import sharpness
from gtrefine.core.trajectory import path_distances
from gtrefine.datasets import DEFAULT_DATASET, open_sequence
from gtrefine.errors import DatasetError, OutputError, QualityError
from gtrefine.io.atomic import atomic_save_figure, atomic_write_json, atomic_write_parquet
from gtrefine.io.names import plain_name
from gtrefine.io.safe import check_writable, real_dir
from gtrefine.io.static_map_files import read_map_manifest, read_map_region
from gtrefine.pipeline.progress import progress_bar
from gtrefine.pipeline.static_map import MAP_DIR
from gtrefine.report.quality import QUALITY_DIR, QualityConfig

REGIONS_NAME = "map_regions.parquet"
MAP_SUMMARY_NAME = "map_quality.json"
MAP_PLOT_NAME = "map_quality.png"
REVISIT_NAME = "revisit.png"


@dataclass
class MapInput:
    """One map to measure: its name, folder, and the (N, 4, 4) poses it was placed by."""

    name: str
    folder: Path
    poses: np.ndarray

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]


def map_folders(out: Path, seq: str, values: list[str]) -> dict[str, Path]:
    """``--map`` values: a variant of ``OUT/map/<variant>/sequences/<seq>/`` or ``NAME=FOLDER``."""
    folders: dict[str, Path] = {}
    for value in values:
        name, sep, path = value.partition("=")
        name = plain_name(name, "--map NAME", QualityError)
        folder = Path(path) if sep else out / MAP_DIR / name / "sequences" / seq
        if name in folders:
            raise QualityError(f"--map {value!r}: the name {name!r} is given twice")
        folders[name] = folder
    return folders


def open_map(name: str, folder: Path) -> MapInput:
    """A finished map and its poses, read by the dataset's own reader (as the map placed them:
    LiDAR poses in the frame of scan 0)."""
    try:
        manifest = read_map_manifest(folder)
    except OutputError as error:
        raise QualityError(f"--map {name}: {error}") from None
    inputs = manifest["inputs"]
    try:
        sequence = open_sequence(
            inputs["root"],
            inputs["sequence"],
            folder / "poses.txt",
            dataset=inputs.get("dataset", DEFAULT_DATASET),
        )
    except (DatasetError, FileNotFoundError) as error:
        raise QualityError(
            f"{folder}: the map's poses need its dataset ({inputs['root']}): {error}"
        ) from None
    return MapInput(name, folder, sequence.poses)


def region_bounds(poses: np.ndarray, length: float) -> list[range]:
    """Scans cut into consecutive runs of ``length`` metres of path (the last may be shorter)."""
    distance = path_distances(poses)
    labels = np.floor(distance / length).astype(int)
    starts = np.flatnonzero(np.diff(labels, prepend=-1))
    ends = np.append(starts[1:], len(poses))
    return [range(int(a), int(b)) for a, b in zip(starts, ends)]


def revisits(poses: np.ndarray, gap: float, distance: float) -> list[tuple[int, int]]:
    """(later, earlier) scan pairs of (N, 4, 4) poses within ``distance`` m in x, y and at least
    ``gap`` m of path apart: for each later scan, its nearest such earlier scan."""
    path, xy = path_distances(poses), poses[:, :2, 3]
    pairs = []
    for later, near in enumerate(cKDTree(xy).query_ball_point(xy, distance)):
        earlier = np.array([j for j in near if path[later] - path[j] >= gap], dtype=int)
        if len(earlier):
            nearest = np.argmin(np.linalg.norm(xy[earlier] - xy[later], axis=1))
            pairs.append((later, int(earlier[nearest])))
    return pairs


def region_points(
    map_input: MapInput, scans: range, radius: float, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """(points within ``radius`` of the scans' positions in x, y; every point ``margin`` beyond
    that, the neighbourhoods the measures need), from the map's tiles."""
    xy = map_input.positions[scans.start : scans.stop, :2]
    low, high = xy.min(axis=0) - radius - margin, xy.max(axis=0) + radius + margin
    points = read_map_region(map_input.folder, (low[0], high[0]), (low[1], high[1]))
    if not len(points):
        return points, points
    distance, _ = cKDTree(xy).query(points[:, :2], distance_upper_bound=radius + margin)
    return points[distance <= radius], points[np.isfinite(distance)]


def measure_region(
    map_input: MapInput, index: int, scans: range, config: QualityConfig
) -> dict[str, Any]:
    inner, around = region_points(map_input, scans, config.map_region_radius, config.radius)
    result = sharpness(around, config.params(), queries=inner[:: config.map_stride])
    return {
        "map": map_input.name,
        "region": index,
        "first_scan": scans.start,
        "last_scan": scans.stop - 1,
        "points": len(inner),
        "measured": result.measured,
        "mme": result.mme,
        "mpv": result.mpv,
    }


def _region_of(bounds: list[range]) -> np.ndarray:
    labels = np.empty(bounds[-1].stop, dtype=int)
    for index, scans in enumerate(bounds):
        labels[scans.start : scans.stop] = index
    return labels


def summarize_map(rows: list[dict[str, Any]], revisited: set[int]) -> dict[str, Any]:
    """Means over a map's regions, and over its revisited regions."""

    def mean(key: str, chosen: list[dict[str, Any]]) -> float | None:
        values = np.array([row[key] for row in chosen], dtype=float)
        values = values[np.isfinite(values)]
        return float(values.mean()) if len(values) else None

    again = [row for row in rows if row["region"] in revisited]
    return {
        "map": rows[0]["map"],
        "regions": len(rows),
        "mme_mean": mean("mme", rows),
        "mpv_mean": mean("mpv", rows),
        "revisit_regions": len(again),
        "revisit_mme_mean": mean("mme", again),
        "revisit_mpv_mean": mean("mpv", again),
    }


def _against_oracle(summaries: list[dict[str, Any]]) -> None:
    """Each map's MME and MPV means (over all regions and over the revisited ones) divided by the
    oracle map's: 1 where a map is as sharp as the one without pose error."""
    oracle = next((s for s in summaries if s["map"] == "oracle"), None)
    if oracle is None:
        return
    for summary in summaries:
        for prefix in ("", "revisit_"):
            for measure in ("mme", "mpv"):
                mine, base = summary[f"{prefix}{measure}_mean"], oracle[f"{prefix}{measure}_mean"]
                ratio = mine / base if mine is not None and base else None
                summary[f"{prefix}{measure}_over_oracle"] = ratio


def run_map_quality(
    out: Path,
    seq: str,
    values: list[str],
    config: QualityConfig,
    report_dir: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Measures the named maps region by region; writes the four files into ``report_dir``
    (default ``OUT/quality/<seq>/``)."""
    out = Path(out)
    folder = real_dir(report_dir) if report_dir is not None else real_dir(out, QUALITY_DIR, seq)
    check_writable(folder, "--report", QualityError)
    maps = [open_map(name, path) for name, path in map_folders(out, seq, values).items()]
    if len({len(m.poses) for m in maps}) > 1:
        raise QualityError(
            "the maps are of different sequences (scan counts "
            + ", ".join(f"{m.name} {len(m.poses)}" for m in maps)
            + "); give maps of one sequence"
        )
    bounds = region_bounds(maps[0].poses, config.map_region_length)
    reference = next((m for m in maps if m.name == "oracle"), maps[0])
    pairs = revisits(reference.poses, config.revisit_gap, config.revisit_distance)
    region = _region_of(bounds)
    revisited = {int(region[i]) for pair in pairs for i in pair}
    rows = []
    with progress_bar(progress, len(maps) * len(bounds), f"map quality seq {seq}", "region") as bar:
        for map_input in maps:
            for index, scans in enumerate(bounds):
                rows.append(measure_region(map_input, index, scans, config))
                rows[-1]["revisited"] = index in revisited
                bar.update(1)
    summaries = [summarize_map([r for r in rows if r["map"] == m.name], revisited) for m in maps]
    _against_oracle(summaries)
    atomic_write_parquet(folder / REGIONS_NAME, pa.Table.from_pylist(rows))
    plot_map_quality(rows, [m.name for m in maps], folder / MAP_PLOT_NAME, seq)
    crop = plot_revisit(maps, pairs, bounds, rows, config, folder / REVISIT_NAME)
    summary = {
        "sequence": seq,
        "settings": config.to_dict(),
        "maps": {m.name: str(m.folder) for m in maps},
        "positions_of": reference.name,
        "revisit_pairs": len(pairs),
        "revisit_crop": crop,
        "summaries": summaries,
        "files": {
            "regions": str(folder / REGIONS_NAME),
            "plot": str(folder / MAP_PLOT_NAME),
            "revisit": str(folder / REVISIT_NAME),
        },
    }
    atomic_write_json(folder / MAP_SUMMARY_NAME, summary)
    return summary


def plot_map_quality(rows: list[dict[str, Any]], names: list[str], path: Path, seq: str) -> Path:
    """PNG: MME and MPV of each region along the track, one line per map, revisits shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True)
    for name in names:
        mine = [row for row in rows if row["map"] == name]
        for axis, key in zip(axes, ("mme", "mpv")):
            axis.plot([r["region"] for r in mine], [r[key] for r in mine], "o-", label=name)
    for row in rows:
        if row["map"] == names[0] and row["revisited"]:
            for axis in axes:
                axis.axvspan(row["region"] - 0.5, row["region"] + 0.5, color="0.85", zorder=0)
    axes[0].set_ylabel("MME (nats)")
    axes[1].set_ylabel("MPV (m²)")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("region along the track (grey: revisited)")
    axes[0].set_title(f"sequence {seq}: map sharpness region by region")
    axes[0].legend(loc="best", fontsize=8)
    for axis in axes:
        axis.grid(alpha=0.3)
    figure.tight_layout()
    return atomic_save_figure(figure, path)


def _crop_scan(
    pairs: list[tuple[int, int]], bounds: list[range], rows: list[dict[str, Any]]
) -> tuple[int, str]:
    """The scan to crop about: the revisit farthest along the path from its first visit, else the
    middle scan of the first map's least sharp region."""
    if pairs:
        later, earlier = max(pairs, key=lambda pair: (pair[0] - pair[1], -pair[0]))
        return later, f"revisit: scan {later} sees the place of scan {earlier}"
    first = [row for row in rows if row["map"] == rows[0]["map"] and np.isfinite(row["mme"])]
    worst = max(first, key=lambda row: row["mme"]) if first else rows[0]
    scans = bounds[worst["region"]]
    middle = (scans.start + scans.stop - 1) // 2
    return middle, f"no revisit found: scan {middle}, in the least sharp region of {rows[0]['map']}"


def plot_revisit(
    maps: list[MapInput],
    pairs: list[tuple[int, int]],
    bounds: list[range],
    rows: list[dict[str, Any]],
    config: QualityConfig,
    path: Path,
) -> dict[str, Any]:
    """PNG: the same square crop from each map, from above, about one scan (by each map's poses),
    points between 1 m below and 2 m above the sensor (walls, poles; no road), coloured by
    height."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scan, why = _crop_scan(pairs, bounds, rows)
    half = config.revisit_crop / 2
    figure, axes = plt.subplots(1, len(maps), figsize=(4.6 * len(maps), 4.8), squeeze=False)
    for axis, map_input in zip(axes[0], maps):
        x, y, z = map_input.positions[scan]
        points = read_map_region(map_input.folder, (x - half, x + half), (y - half, y + half))
        points = points[(points[:, 2] > z - 1.0) & (points[:, 2] < z + 2.0)]
        axis.scatter(points[:, 0] - x, points[:, 1] - y, c=points[:, 2] - z, s=0.3, cmap="viridis")
        axis.set_xlim(-half, half)
        axis.set_ylim(-half, half)
        axis.set_aspect("equal")
        axis.set_title(f"{map_input.name}: {len(points):,} points")
        axis.set_xlabel("x about the scan (m)")
    axes[0][0].set_ylabel("y about the scan (m)")
    figure.suptitle(f"the same {config.revisit_crop:g} m crop from each map ({why})", fontsize=10)
    figure.tight_layout()
    atomic_save_figure(figure, path)
    return {"scan": scan, "why": why, "size_m": config.revisit_crop}


MAP_HEADERS = (
    "map",
    "regions",
    "MME mean",
    "MPV mean (m²)",
    "revisit regions",
    "revisit MME",
    "revisit MPV (m²)",
)


def format_map_quality(summary: dict[str, Any]) -> str:
    """The terminal table: one row per map (ratios to the oracle map where there is one)."""
    from gtrefine.report.tables import table

    oracle = any("mpv_over_oracle" in s for s in summary["summaries"])
    ratios = ["MME / oracle", "MPV / oracle", "revisit MME / oracle", "revisit MPV / oracle"]
    headers = list(MAP_HEADERS) + (ratios if oracle else [])
    keys = ["map", "regions", "mme_mean", "mpv_mean", "revisit_regions"]
    keys += ["revisit_mme_mean", "revisit_mpv_mean"]
    keys += (
        ["mme_over_oracle", "mpv_over_oracle", "revisit_mme_over_oracle", "revisit_mpv_over_oracle"]
        if oracle
        else []
    )
    body = [["-" if s.get(key) is None else s[key] for key in keys] for s in summary["summaries"]]
    settings = summary["settings"]
    return "\n".join(
        [
            table(headers, body),
            f"(regions of {settings['map_region_length']:g} m of path, points within "
            f"{settings['map_region_radius']:g} m of its scans, every {settings['map_stride']}th "
            f"measured at radius {settings['radius']:g} m; {summary['revisit_pairs']} revisiting "
            f"scans by the poses of {summary['positions_of']})",
            f"regions {summary['files']['regions']}, plot {summary['files']['plot']}, "
            f"crop {summary['files']['revisit']} ({summary['revisit_crop']['why']})",
        ]
    )
