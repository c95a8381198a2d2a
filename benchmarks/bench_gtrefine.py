"""Speed of ``gtrefine build`` against a plain Open3D pipeline of the same method, per anchor, v1,
v2 and v3.

- product: ``gtrefine.pipeline.build.build_sequence`` with one worker (each scan prepared once and
  reused by every window that contains it);
- reference: what a user would write with Open3D's compiled operations: each anchor loads and
  prepares its 35 scans afresh (numpy masks), ``voxel_down_sample`` (0.35 m for ICP, 0.1 m for the
  map), ``registration_icp`` point to point (v2), ``remove_statistical_outlier`` and
  ``remove_radius_outlier``. v3's reference reads the poses the product refined (the refinement
  runs once per sequence, before any anchor; its time is reported on its own line).

Every run is a fresh subprocess pinned to ``--cores`` cores (``os.sched_setaffinity``; Open3D's
threads and the product's KD-tree threads share them). The figure compared is the marginal cost
of an anchor: (wall time of an N-anchor run - wall time of a one-anchor run) / (N - 1), process
start included in both, so reading the first window and importing cancel out. The two sides run
alternately ``--repeat`` times; the ratio of every alternate pair is printed, and the median of
the pairs. Prints a table, the stage breakdown of both sides, and one JSON line.

The product runs in the checkout's default ``[speed]`` mode ("compiled"). ``--modes exact,fast``
adds other modes as sides, alternating with the product and the reference, and states how their
clouds differ from the product's (point counts, nearest distances, the share within 0.1 m) and
every build's ``gtrefine score`` against the synthetic street's truth.

Open3D's voxel grid starts half a voxel below the cloud's lower corner, not at the frame's origin,
and its output order is a hash map's, so the reference's clouds are not the product's: the
comparison states the point counts and the nearest-neighbour distances between the two.

    python benchmarks/bench_gtrefine.py [--frames 60] [--anchors 5:35] [--variants v1,v2,v3]
    [--cores 1] [--repeat 2]
        [--modes exact,fast]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def peak_rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def pin(cores: int) -> None:
    available = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, set(available[:cores]))


# ---------------------------------------------------------------- the plain Open3D reference


class Clock:
    """Adds the seconds between laps to named stages."""

    def __init__(self, stages: dict[str, float] | None):
        self.stages, self.last = stages, time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        if self.stages is not None:
            self.stages[name] = self.stages.get(name, 0.0) + now - self.last
        self.last = now


def reference_anchor(
    path: Path,
    anchor: int,
    poses: np.ndarray,
    projection: np.ndarray,
    image: tuple[int, int],
    icp: bool,
    stages: dict[str, float] | None = None,
) -> np.ndarray:
    import open3d as o3d

    registration = o3d.pipelines.registration
    clock = Clock(stages)
    window = range(max(0, anchor - 17), min(len(poses), anchor + 18))
    scans = {}
    for j in window:
        raw = np.fromfile(path / "velodyne" / f"{j:06d}.bin", dtype=np.float32).reshape(-1, 4)
        xyz = raw[:, :3].astype(np.float64)
        distance = np.linalg.norm(xyz, axis=1)
        keep = (distance >= 3.5) & (distance <= 15.0)
        label_path = path / "labels" / f"{j:06d}.label"
        if label_path.is_file():
            semantic = np.fromfile(label_path, dtype=np.uint32) & 0xFFFF
            keep &= ~((semantic >= 252) & (semantic <= 259))
        uvw = xyz @ projection[:, :3].T + projection[:, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        keep &= (uvw[:, 2] > 0) & (u >= 0) & (u < image[0]) & (v >= 0) & (v < image[1])
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz[keep]))
        scans[j] = (cloud, cloud.voxel_down_sample(0.35) if icp else None)
    clock.lap("load + prepare 35 scans")
    to_anchor = np.linalg.inv(poses[anchor])
    placements, processed = {}, []
    for j in window:
        placement = to_anchor @ poses[j]
        cloud, icp_cloud = scans[j]
        if icp and processed:
            source = o3d.geometry.PointCloud(icp_cloud).transform(placement)
            reference = o3d.geometry.PointCloud()
            for k in processed[-3:]:
                reference += o3d.geometry.PointCloud(scans[k][1]).transform(placements[k])
            if len(source.points) >= 20 and len(reference.points) >= 20:
                result = registration.registration_icp(
                    source,
                    reference,
                    1.0,
                    np.eye(4),
                    registration.TransformationEstimationPointToPoint(),
                    registration.ICPConvergenceCriteria(max_iteration=4),
                )
                correction = np.asarray(result.transformation)
                local = np.linalg.inv(placement) @ correction @ placement
                rotation = local[:3, :3]
                skew = [
                    rotation[2, 1] - rotation[1, 2],
                    rotation[0, 2] - rotation[2, 0],
                    rotation[1, 0] - rotation[0, 1],
                ]
                angle = np.degrees(
                    np.arctan2(0.5 * np.linalg.norm(skew), 0.5 * (np.trace(rotation) - 1))
                )
                points = np.asarray(cloud.points)
                displacement = np.linalg.norm(
                    points @ local[:3, :3].T + local[:3, 3] - points, axis=1
                ).mean()
                if (
                    result.fitness > 0
                    and np.linalg.norm(local[:3, 3]) <= 0.5
                    and angle <= 5.0
                    and displacement < 0.15
                ):
                    placement = correction @ placement
        placements[j] = placement
        processed.append(j)
    clock.lap("ICP + gates, 34 scans")
    merged = o3d.geometry.PointCloud()
    for j in window:
        merged += o3d.geometry.PointCloud(scans[j][0]).transform(placements[j])
    merged = merged.select_by_index(
        np.flatnonzero(np.linalg.norm(np.asarray(merged.points), axis=1) <= 20.0)
    )
    clock.lap("merge + crop")
    merged = merged.voxel_down_sample(0.1)
    clock.lap("voxel 0.1 m")
    merged, _ = merged.remove_statistical_outlier(nb_neighbors=10, std_ratio=2.0)
    clock.lap("SOR")
    merged, _ = merged.remove_radius_outlier(nb_points=5, radius=0.5)
    clock.lap("ROR")
    return np.asarray(merged.points).astype(np.float32)


def run_reference(
    root: Path, anchors: range, variant: str, poses_file: Path | None, result_file: Path | None
) -> dict:
    from gtrefine.datasets.semantickitti import (
        Sequence,
    )  # only to read poses and calibration the same way

    sequence = Sequence(root, "00", poses_file)
    seconds, clouds = {}, {}
    for anchor in anchors:
        started = time.perf_counter()
        clouds[str(anchor)] = reference_anchor(
            sequence.path,
            anchor,
            sequence.poses,
            sequence.calib.lidar_to_image,
            sequence.image_size,
            variant == "v2",
        )
        seconds[anchor] = time.perf_counter() - started
    if result_file is not None:
        np.savez(result_file, **clouds)
    return {"seconds": seconds, "peak_rss_mb": peak_rss_mb()}


# ---------------------------------------------------------------- the product


def product_config(variant: str, speed: str):
    """The product's config: the checkout's default ``[speed]`` mode unless ``speed`` names one
    (an older checkout, ``--before``, may have no [speed] section)."""
    from gtrefine.config import GtConfig

    config = GtConfig(variant=variant)
    return config.replace(speed={"mode": speed}) if speed else config


def run_product(
    root: Path, anchors: range, variant: str, out: Path, name: str, speed: str = ""
) -> dict:
    from gtrefine.pipeline.build import build_sequence

    config = product_config(variant, speed)
    summary = build_sequence(
        root,
        "00",
        out,
        config,
        workers=1,
        name=name,
        frames=f"{anchors.start}:{anchors.stop}",
        progress=False,
    )
    return {
        "seconds": summary.frame_seconds,
        "wall_s": summary.wall_s,
        "peak_rss_mb": peak_rss_mb(),
        "folder": str(summary.folder),
    }


def product_stages(
    root: Path, anchors: list[int], variant: str, poses_file: Path | None, speed: str = ""
) -> dict[str, float]:
    """Median seconds of each stage of the product over ``anchors`` (one thread, as on one core).
    Preparing the one scan that enters the window is timed on the scan itself."""
    from gtrefine.core import filters
    from gtrefine.core.geometry import transform_points
    from gtrefine.datasets.semantickitti import Sequence
    from gtrefine.pipeline.preprocess import ScanCache, prepare_scan
    from gtrefine.pipeline.window import place_window, window_indices

    config, sequence = product_config(variant, speed), Sequence(root, "00", poses_file)
    fast = getattr(getattr(config, "speed", None), "fast", False)
    outliers = filters.remove_outliers_fast if fast else filters.remove_outliers
    cache = ScanCache(sequence, config)
    laps: dict[str, list[float]] = {}
    for anchor in anchors:
        indices = window_indices(anchor, len(sequence), config.window.half_window)
        scans = cache.window(indices)
        clock = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            laps.setdefault(name, []).append(now - clock)
            clock = now

        prepare_scan(sequence, indices.stop - 1, config)
        lap("prepare the scan entering the window")
        placements, _ = place_window(anchor, scans, sequence.poses, config)
        lap("ICP + gates, 34 scans" if config.uses_icp else "placement (poses only)")
        cloud = np.concatenate([transform_points(scans[j].points, placements[j]) for j in indices])
        cloud = cloud[filters.range_mask(cloud, 0.0, config.window.crop_radius)]
        lap("merge + crop")
        cloud = filters.voxel_downsample(cloud, config.filters.voxel_size)
        lap("voxel 0.1 m")
        outliers(cloud, 10, 2.0, 5, 0.5, 1)
        lap("SOR + ROR")
    return {name: float(np.median(values)) for name, values in laps.items()}


def reference_stages(
    root: Path, anchors: list[int], variant: str, poses_file: Path | None
) -> dict[str, float]:
    from gtrefine.datasets.semantickitti import Sequence

    sequence = Sequence(root, "00", poses_file)
    laps: dict[str, list[float]] = {}
    for anchor in anchors:
        stages: dict[str, float] = {}
        reference_anchor(
            sequence.path,
            anchor,
            sequence.poses,
            sequence.calib.lidar_to_image,
            sequence.image_size,
            variant == "v2",
            stages,
        )
        for name, value in stages.items():
            laps.setdefault(name, []).append(value)
    return {name: float(np.median(values)) for name, values in laps.items()}


# ---------------------------------------------------------------- driver


def subprocess_json(arguments: list[str], code: Path = REPO) -> tuple[dict, float]:
    """Runs this script with ``arguments`` on the ``gtrefine`` of checkout ``code``: (its JSON line
    with ``cpu_s``, the CPU seconds it used, user + system, added; its wall time including process
    start)."""
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(code), os.environ.get("PYTHONPATH", "")]).rstrip(
            os.pathsep
        ),
    }
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    result = subprocess.run(
        [sys.executable, __file__, *arguments], capture_output=True, text=True, cwd=REPO, env=env
    )
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if result.returncode != 0:
        raise SystemExit(f"benchmark subprocess failed:\n{result.stderr[-3000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {**json.loads(result.stdout.strip().splitlines()[-1]), "cpu_s": cpu}, wall


def compare(product_folder: Path, reference_file: Path, anchors: range) -> dict:
    """Point counts and nearest-neighbour distances between the product's and the reference's
    clouds."""
    from scipy.spatial import cKDTree

    from gtrefine.io.shards import FrameStore

    store = FrameStore(product_folder)
    count_ratio, to_reference, to_product, within = [], [], [], []
    with np.load(reference_file, allow_pickle=False) as reference:
        for anchor in anchors:
            mine, theirs = (
                store.read(anchor).astype(np.float64),
                reference[str(anchor)].astype(np.float64),
            )
            count_ratio.append(len(theirs) / len(mine))
            forward, _ = cKDTree(theirs).query(mine, k=1)
            backward, _ = cKDTree(mine).query(theirs, k=1)
            to_reference.append(forward.mean())
            to_product.append(backward.mean())
            within.append(float((forward <= 0.1).mean()))
    return {
        "reference_points_per_product_point": round(float(np.median(count_ratio)), 4),
        "mean_nn_distance_product_to_reference_m": round(float(np.median(to_reference)), 4),
        "mean_nn_distance_reference_to_product_m": round(float(np.median(to_product)), 4),
        "product_points_within_0.1m_of_reference": round(float(np.median(within)), 4),
    }


def compare_builds(other_folder: Path, product_folder: Path, anchors: range) -> dict:
    """How another mode's clouds differ from the product's, per anchor (median; max where
    stated)."""
    from scipy.spatial import cKDTree

    from gtrefine.io.shards import FrameStore

    other_store, product_store = FrameStore(other_folder), FrameStore(product_folder)
    count_difference, distance, within, identical = [], [], [], 0
    for anchor in anchors:
        other, product = other_store.read(anchor), product_store.read(anchor)
        identical += int(other.shape == product.shape and other.tobytes() == product.tobytes())
        count_difference.append((len(other) - len(product)) / len(product))
        nearest, _ = cKDTree(product.astype(np.float64)).query(other.astype(np.float64), k=1)
        distance.append(nearest.mean())
        within.append(float((nearest <= 0.1).mean()))
    return {
        "anchors_byte_identical": f"{identical}/{len(anchors)}",
        "point_count_difference_median": round(float(np.median(count_difference)), 6),
        "point_count_difference_max_abs": round(float(np.max(np.abs(count_difference))), 6),
        "mean_nn_distance_to_product_m_median": float(f"{np.median(distance):.3g}"),
        "mean_nn_distance_to_product_m_max": float(f"{np.max(distance):.3g}"),
        "points_within_0.1m_of_product_min": round(float(np.min(within)), 6),
    }


def score_pair(root: Path, folders: dict[str, Path]) -> dict:
    """``gtrefine score`` of each build against the synthetic street's true poses and surfaces."""
    from gtrefine.datasets import open_sequence
    from gtrefine.report.score import load_truth, score_folder

    sequence = open_sequence(root, "00")
    truth = load_truth(sequence)
    keys = ("accuracy_m2", "ghost_share", "placement_error_after_m", "points_per_frame")
    return {
        side: {k: v for k, v in score_folder(folder, sequence, truth).items() if k in keys}
        for side, folder in folders.items()
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument(
        "--anchors", default="5:35", help="anchor frames START:STOP of the N-anchor runs"
    )
    parser.add_argument("--variants", default="v1,v2,v3")
    parser.add_argument("--root", type=Path, default=REPO / "out" / "bench" / "kitti")
    parser.add_argument("--cores", type=int, default=1, help="cores every run is pinned to")
    parser.add_argument("--repeat", type=int, default=2, help="alternate runs of each side")
    parser.add_argument(
        "--before",
        type=Path,
        help="another checkout of the project, timed as a third side "
        "(the product before a change), alternately with the two others",
    )
    parser.add_argument(
        "--modes",
        default="",
        help="other [speed] modes (exact, fast), each timed as another side, "
        "alternately with the others, its output compared with the product's",
    )
    parser.add_argument(
        "--role", choices=["product", "reference", "stages"], help=argparse.SUPPRESS
    )
    parser.add_argument("--speed", default="", help=argparse.SUPPRESS)
    parser.add_argument("--variant", default="v2", help=argparse.SUPPRESS)
    parser.add_argument("--scratch", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--name", default="run", help=argparse.SUPPRESS)
    parser.add_argument("--poses", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    start, stop = (int(x) for x in args.anchors.split(":"))
    anchors = range(start, stop)
    if args.role is not None:
        pin(args.cores)
        if args.role == "product":
            result = run_product(
                args.root, anchors, args.variant, args.scratch, args.name, args.speed
            )
        elif args.role == "reference":
            result = run_reference(args.root, anchors, args.variant, args.poses, args.scratch)
        else:
            picks = list(anchors)[:: max(1, len(anchors) // 5)][:5]
            result = {
                "product": product_stages(args.root, picks, args.variant, args.poses, args.speed)
            }
            if args.name == "run":
                result["reference"] = reference_stages(args.root, picks, args.variant, args.poses)
        print(json.dumps(result))
        return

    from gtrefine.datasets.semantickitti import Sequence
    from gtrefine.synth import synthesize

    sequence_path = args.root / "sequences" / "00"
    if (
        not sequence_path.is_dir()
        or len(list((sequence_path / "velodyne").glob("*.bin"))) != args.frames
    ):
        print(f"synthesizing {args.frames} full-size frames into {args.root} ...", flush=True)
        synthesize(args.root, "00", frames=args.frames, seed=0, overwrite=True)
    points_per_scan = np.mean(
        [len(Sequence(args.root, "00").scan(i)) for i in (0, args.frames // 2)]
    )
    variants = args.variants.split(",")
    count = len(anchors)
    one = f"{start}:{start + 1}"
    report: dict = {
        "benchmark": "gtrefine_build",
        "frames": args.frames,
        "anchors": [start, stop],
        "cores": args.cores,
        "points_per_scan": round(float(points_per_scan)),
        "repeat": args.repeat,
        "variants": {},
    }
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        base = ["--root", str(args.root), "--frames", str(args.frames), "--cores", str(args.cores)]
        refine_s = None
        modes = [m for m in args.modes.split(",") if m]
        sides = ("product", *(["before"] if args.before else []), *modes, "reference")
        for variant in variants:
            out = scratch / variant
            poses: list[str] = []
            if variant == "v3":  # the refinement, once: every later v3 run reuses it
                _, refine_s = subprocess_json(
                    [
                        "--role",
                        "product",
                        "--variant",
                        "v3",
                        "--anchors",
                        one,
                        "--scratch",
                        str(out),
                        "--name",
                        "refine",
                        *base,
                    ]
                )
                from gtrefine.pipeline.poses import POSES_DIR, POSES_NAME

                poses = ["--poses", str(out / POSES_DIR / "00" / POSES_NAME)]
            runs = []
            for run in range(args.repeat):
                row = {}
                for side in sides:
                    for label, frames in (("one", one), ("many", args.anchors)):
                        extra = (
                            ["--scratch", str(out), "--name", f"r{run}-{side}-{label}"]
                            if side != "reference"
                            else [
                                *poses,
                                *(
                                    ["--scratch", str(out / "reference.npz")]
                                    if label == "many"
                                    else []
                                ),
                            ]
                        )
                        role = "reference" if side == "reference" else "product"
                        speed = ["--speed", side] if side in modes else []
                        result, wall = subprocess_json(
                            [
                                "--role",
                                role,
                                "--variant",
                                variant,
                                "--anchors",
                                frames,
                                *extra,
                                *speed,
                                *base,
                            ],
                            args.before if side == "before" else REPO,
                        )
                        row[f"{side}_{label}"] = {"wall_s": wall, **result}
                for side in sides:
                    for clock, key in (("wall_s", "marginal_s"), ("cpu_s", "marginal_cpu_s")):
                        row[f"{side}_{key}"] = (
                            row[f"{side}_many"][clock] - row[f"{side}_one"][clock]
                        ) / (count - 1)
                row["ratio"] = row["reference_marginal_s"] / row["product_marginal_s"]
                row["cpu_ratio"] = row["reference_marginal_cpu_s"] / row["product_marginal_cpu_s"]
                if args.before:
                    row["before_ratio"] = row["before_marginal_s"] / row["product_marginal_s"]
                for mode in modes:
                    row[f"{mode}_ratio"] = row["reference_marginal_s"] / row[f"{mode}_marginal_s"]
                    row[f"{mode}_over_product"] = (
                        row[f"{mode}_marginal_s"] / row["product_marginal_s"]
                    )
                    row[f"{mode}_cpu_ratio"] = (
                        row["reference_marginal_cpu_s"] / row[f"{mode}_marginal_cpu_s"]
                    )
                runs.append(row)
                print(
                    f"  {variant} pair {run + 1}: marginal s per anchor (wall / CPU) "
                    + ", ".join(
                        f"{side} {row[f'{side}_marginal_s']:.3f} / "
                        f"{row[f'{side}_marginal_cpu_s']:.3f}"
                        for side in sides
                    ),
                    flush=True,
                )
            product_folder = Path(runs[-1]["product_many"]["folder"])
            equality = compare(product_folder, out / "reference.npz", anchors)
            stages, _ = subprocess_json(
                ["--role", "stages", "--variant", variant, "--anchors", args.anchors, *poses, *base]
            )
            mode_folders = {mode: Path(runs[-1][f"{mode}_many"]["folder"]) for mode in modes}
            if modes:
                scores = score_pair(args.root, {"product": product_folder, **mode_folders})
            if args.before:  # the same stages on the other checkout, right after
                before, _ = subprocess_json(
                    [
                        "--role",
                        "stages",
                        "--variant",
                        variant,
                        "--anchors",
                        args.anchors,
                        "--name",
                        "before",
                        *poses,
                        *base,
                    ],
                    args.before,
                )
                stages["before"] = before["product"]
            for mode in modes:
                mode_stages, _ = subprocess_json(
                    [
                        "--role",
                        "stages",
                        "--variant",
                        variant,
                        "--anchors",
                        args.anchors,
                        "--name",
                        mode,
                        "--speed",
                        mode,
                        *poses,
                        *base,
                    ]
                )
                stages[mode] = mode_stages["product"]

            def pick(key: str) -> list[float]:
                return [row[key] for row in runs]

            def median_frame(row: dict, side: str) -> float:
                return float(np.median(list(row[f"{side}_many"]["seconds"].values())))

            report["variants"][variant] = {
                "product_marginal_s": [round(x, 4) for x in pick("product_marginal_s")],
                "reference_marginal_s": [round(x, 4) for x in pick("reference_marginal_s")],
                "ratio_per_pair": [round(x, 2) for x in pick("ratio")],
                "ratio_median": round(float(np.median(pick("ratio"))), 2),
                "product_marginal_cpu_s": [round(x, 4) for x in pick("product_marginal_cpu_s")],
                "reference_marginal_cpu_s": [round(x, 4) for x in pick("reference_marginal_cpu_s")],
                "cpu_ratio_per_pair": [round(x, 2) for x in pick("cpu_ratio")],
                "product_median_frame_s": [round(median_frame(r, "product"), 4) for r in runs],
                "reference_median_frame_s": [round(median_frame(r, "reference"), 4) for r in runs],
                "product_wall_s": {
                    "one": [round(r["product_one"]["wall_s"], 2) for r in runs],
                    "many": [round(r["product_many"]["wall_s"], 2) for r in runs],
                },
                "reference_wall_s": {
                    "one": [round(r["reference_one"]["wall_s"], 2) for r in runs],
                    "many": [round(r["reference_many"]["wall_s"], 2) for r in runs],
                },
                "product_peak_rss_mb": round(
                    max(r["product_many"]["peak_rss_mb"] for r in runs), 1
                ),
                "reference_peak_rss_mb": round(
                    max(r["reference_many"]["peak_rss_mb"] for r in runs), 1
                ),
                "clouds": equality,
                "stages_s": {
                    side: {k: round(v, 4) for k, v in values.items()}
                    for side, values in stages.items()
                    if isinstance(values, dict)
                },  # not the stage run's own cpu_s
            }
            for mode, folder in mode_folders.items():
                report["variants"][variant][mode] = {
                    "marginal_s": [round(x, 4) for x in pick(f"{mode}_marginal_s")],
                    "reference_ratio_per_pair": [round(x, 2) for x in pick(f"{mode}_ratio")],
                    "over_product_per_pair": [round(x, 2) for x in pick(f"{mode}_over_product")],
                    "marginal_cpu_s": [round(x, 4) for x in pick(f"{mode}_marginal_cpu_s")],
                    "reference_cpu_ratio_per_pair": [
                        round(x, 2) for x in pick(f"{mode}_cpu_ratio")
                    ],
                    "median_frame_s": [round(median_frame(r, mode), 4) for r in runs],
                    "peak_rss_mb": round(max(r[f"{mode}_many"]["peak_rss_mb"] for r in runs), 1),
                    "vs_product": compare_builds(folder, product_folder, anchors),
                    "clouds": compare(folder, out / "reference.npz", anchors),
                }
            if modes:
                report["variants"][variant]["score"] = scores
            if variant == "v3":
                report["variants"][variant]["refinement_wall_s_once"] = round(refine_s, 2)
            if args.before:
                report["variants"][variant].update(
                    before_marginal_s=[round(x, 4) for x in pick("before_marginal_s")],
                    before_ratio_per_pair=[round(x, 2) for x in pick("before_ratio")],
                    before_median_frame_s=[round(median_frame(r, "before"), 4) for r in runs],
                    before_peak_rss_mb=round(max(r["before_many"]["peak_rss_mb"] for r in runs), 1),
                )

    print(
        f"\ngtrefine build against plain Open3D, {points_per_scan:,.0f} points a scan, anchors "
        f"{args.anchors} of "
        f"{args.frames} frames, one worker, pinned to {args.cores} core(s); marginal s per anchor"
    )
    header = [
        "variant",
        "product",
        "reference",
        "ratio per pair",
        "median ratio",
        "product RSS MB",
        "reference RSS MB",
    ]
    print("  " + " | ".join(header))
    for variant, row in report["variants"].items():
        print(
            "  "
            + " | ".join(
                [
                    variant,
                    " / ".join(f"{x:.3f}" for x in row["product_marginal_s"]),
                    " / ".join(f"{x:.3f}" for x in row["reference_marginal_s"]),
                    " / ".join(f"{x:.2f}x" for x in row["ratio_per_pair"]),
                    f"{row['ratio_median']:.2f}x",
                    f"{row['product_peak_rss_mb']:.0f}",
                    f"{row['reference_peak_rss_mb']:.0f}",
                ]
            )
        )
    print(
        "  CPU seconds (user + system) per anchor, the same runs: product | reference | ratio per "
        "pair"
    )
    for variant, row in report["variants"].items():
        print(
            f"  {variant} | "
            + " / ".join(f"{x:.3f}" for x in row["product_marginal_cpu_s"])
            + " | "
            + " / ".join(f"{x:.3f}" for x in row["reference_marginal_cpu_s"])
            + " | "
            + " / ".join(f"{x:.2f}x" for x in row["cpu_ratio_per_pair"])
        )
    if args.before:
        print(
            f"\n  before ({args.before}): marginal s per anchor, speed-up of this checkout per "
            "pair, peak RSS MB"
        )
        for variant, row in report["variants"].items():
            print(
                f"  {variant} | "
                + " / ".join(f"{x:.3f}" for x in row["before_marginal_s"])
                + " | "
                + " / ".join(f"{x:.2f}x" for x in row["before_ratio_per_pair"])
                + f" | {row['before_peak_rss_mb']:.0f}"
            )
    for mode in modes:
        print(
            f'\n  [speed] mode = "{mode}": marginal s per anchor | Open3D / {mode} per pair | '
            f"{mode} / product per pair | peak RSS MB"
        )
        for variant, row in report["variants"].items():
            side = row[mode]
            print(
                f"  {variant} | "
                + " / ".join(f"{x:.3f}" for x in side["marginal_s"])
                + " | "
                + " / ".join(f"{x:.2f}x" for x in side["reference_ratio_per_pair"])
                + " | "
                + " / ".join(f"{x:.2f}x" for x in side["over_product_per_pair"])
                + f" | {side['peak_rss_mb']:.0f}"
            )
        for variant, row in report["variants"].items():
            print(
                f"  {variant} {mode} CPU s per anchor: "
                + " / ".join(f"{x:.3f}" for x in row[mode]["marginal_cpu_s"])
                + ", Open3D / "
                + mode
                + " per pair: "
                + " / ".join(f"{x:.2f}x" for x in row[mode]["reference_cpu_ratio_per_pair"])
            )
            print(f"  {variant} {mode} vs product: {row[mode]['vs_product']}")
    for variant, row in report["variants"].items():
        if "score" in row:
            print(f"  {variant} score (against the truth): {row['score']}")
    for variant, row in report["variants"].items():
        print(f"\n{variant}: clouds {row['clouds']}")
        if "refinement_wall_s_once" in row:
            print(
                f"  pose refinement, once per sequence of {args.frames} frames (process included): "
                f"{row['refinement_wall_s_once']:.1f} s"
            )
        for side, values in row["stages_s"].items():
            print(
                f"  {side} stages (median s): "
                + ", ".join(f"{k} {v:.3f}" for k, v in values.items())
            )
    print(json.dumps(report))


if __name__ == "__main__":
    main()
