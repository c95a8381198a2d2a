"""Speed of ``gtrefine build`` against a plain reference of the same algorithm, on the same anchors.

- product: ``gtrefine.pipeline.build.build_sequence`` with one worker (each scan prepared once and reused
  by every window that contains it);
- reference: the same algorithm written here without any sharing of work: each anchor loads and
  prepares its 35 scans itself, Open3D for ICP, SOR and ROR, numpy for the rest.

Both run in fresh subprocesses (peak RSS measured per process) on a full-size synthetic sequence
(64 x 1875 rays a scan), and their clouds are compared point by point.

    python benchmarks/bench_gtrefine.py [--frames 60] [--anchors 20:40] [--root DIR] [--workers 1] [--repeat 2]

The two sides run alternately ``--repeat`` times; each side's best run is reported (other jobs on
a shared machine only ever slow a run down), with the ratio of every pair. Prints a table, a
stage breakdown of one anchor, and one JSON line.
"""

from __future__ import annotations

import argparse
import json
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


# ---------------------------------------------------------------- the plain reference


def reference_voxel(points: np.ndarray, size: float) -> np.ndarray:
    cells, inverse = np.unique(np.floor(points / size).astype(np.int64), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(cells), 3))
    np.add.at(sums, inverse, points)
    return sums / np.bincount(inverse)[:, None]


def reference_anchor(path: Path, anchor: int, poses: np.ndarray, projection: np.ndarray, image: tuple[int, int]) -> np.ndarray:
    import open3d as o3d

    registration = o3d.pipelines.registration
    count = len(poses)
    window = range(max(0, anchor - 17), min(count, anchor + 18))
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
        points = xyz[keep]
        scans[j] = (points, reference_voxel(points, 0.35))
    to_anchor = np.linalg.inv(poses[anchor])
    placements, processed = {}, []
    for j in window:
        placement = to_anchor @ poses[j]
        points, icp_points = scans[j]
        if processed:
            source = icp_points @ placement[:3, :3].T + placement[:3, 3]
            reference = np.concatenate([
                scans[k][1] @ placements[k][:3, :3].T + placements[k][:3, 3] for k in processed[-3:]
            ])
            if len(source) >= 20 and len(reference) >= 20:
                result = registration.registration_icp(
                    o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source)),
                    o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reference)),
                    1.0, np.eye(4), registration.TransformationEstimationPointToPoint(),
                    registration.ICPConvergenceCriteria(max_iteration=4),
                )
                correction = np.asarray(result.transformation)
                local = np.linalg.inv(placement) @ correction @ placement
                rotation = local[:3, :3]
                skew = [rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]]
                angle = np.degrees(np.arctan2(0.5 * np.linalg.norm(skew), 0.5 * (np.trace(rotation) - 1)))
                moved = points @ local[:3, :3].T + local[:3, 3]
                displacement = np.linalg.norm(moved - points, axis=1).mean()
                if np.linalg.norm(local[:3, 3]) <= 0.5 and angle <= 5.0 and displacement < 0.15:
                    placement = correction @ placement
        placements[j] = placement
        processed.append(j)
    cloud = np.concatenate([scans[j][0] @ placements[j][:3, :3].T + placements[j][:3, 3] for j in window])
    cloud = cloud[np.linalg.norm(cloud, axis=1) <= 20.0]
    cloud = reference_voxel(cloud, 0.1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud))
    pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=10, std_ratio=2.0)
    pcd, _ = pcd.remove_radius_outlier(nb_points=5, radius=0.5)
    return np.asarray(pcd.points).astype(np.float32)


def run_reference(root: Path, anchors: range, result_file: Path) -> dict:
    from gtrefine.datasets.semantickitti import Sequence  # only to read poses and calibration the same way

    sequence = Sequence(root, "00")
    seconds, clouds = {}, {}
    for anchor in anchors:
        started = time.perf_counter()
        clouds[str(anchor)] = reference_anchor(
            sequence.path, anchor, sequence.poses, sequence.calib.lidar_to_image, sequence.image_size
        )
        seconds[anchor] = time.perf_counter() - started
    np.savez(result_file, **clouds)
    return {"seconds": seconds, "peak_rss_mb": peak_rss_mb()}


# ---------------------------------------------------------------- the product


def run_product(root: Path, anchors: range, out: Path, workers: int) -> dict:
    from gtrefine.pipeline.build import build_sequence
    from gtrefine.config import GtConfig

    summary = build_sequence(root, "00", out, GtConfig(), workers=workers, frames=f"{anchors.start}:{anchors.stop}",
                             progress=False)
    return {"seconds": summary.frame_seconds, "wall_s": summary.wall_s, "peak_rss_mb": peak_rss_mb(),
            "folder": str(summary.folder)}


def stage_breakdown(root: Path, anchor: int) -> dict[str, float]:
    """Seconds of each stage of one anchor in the product (scans already prepared)."""
    from gtrefine.config import GtConfig
    from gtrefine.core.filters import range_mask, remove_outliers, voxel_downsample
    from gtrefine.core.geometry import transform_points
    from gtrefine.datasets.semantickitti import Sequence
    from gtrefine.pipeline.preprocess import ScanCache
    from gtrefine.pipeline.window import place_window, window_indices

    config, sequence = GtConfig(), Sequence(root, "00")
    cache = ScanCache(sequence, config)
    indices = window_indices(anchor, len(sequence), config.window.half_window)
    stages = {}
    started = time.perf_counter()
    cache.get(anchor)
    stages["prepare one scan"] = time.perf_counter() - started
    scans = cache.window(indices)
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        stages[name] = now - clock
        clock = now

    lap("prepare the other 34 scans (once per worker)")
    placements, _ = place_window(anchor, scans, sequence.poses, config)
    lap("ICP + gates, 34 scans")
    cloud = np.concatenate([transform_points(scans[j].points, placements[j]) for j in indices])
    cloud = cloud[range_mask(cloud, 0.0, config.window.crop_radius)]
    lap(f"merge + crop ({len(cloud):,} points)")
    cloud = voxel_downsample(cloud, config.filters.voxel_size)
    lap(f"voxel 0.1 m ({len(cloud):,} cells)")
    threads = 2
    remove_outliers(cloud, 10, 2.0, 5, 0.5, threads)
    lap("SOR + ROR")
    return stages


# ---------------------------------------------------------------- driver


def subprocess_json(arguments: list[str]) -> dict:
    result = subprocess.run([sys.executable, __file__, *arguments], capture_output=True, text=True, cwd=REPO)
    if result.returncode != 0:
        raise SystemExit(f"benchmark subprocess failed:\n{result.stderr[-3000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def compare(product_folder: Path, reference_file: Path, anchors: range) -> dict:
    from gtrefine.io.shards import FrameStore

    store = FrameStore(product_folder)
    worst, same_counts = 0.0, True
    with np.load(reference_file, allow_pickle=False) as reference:
        for anchor in anchors:
            mine, theirs = store.read(anchor), reference[str(anchor)]
            if len(mine) != len(theirs):
                same_counts = False
                continue
            worst = max(worst, float(np.abs(mine - theirs).max()) if len(mine) else 0.0)
    return {"same_point_counts": same_counts, "max_abs_difference_m": worst, "equal": same_counts and worst < 1e-5}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--anchors", default="20:40", help="anchor frames START:STOP timed on both sides")
    parser.add_argument("--root", type=Path, default=REPO / "out" / "bench" / "kitti")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=2, help="alternate runs of each side")
    parser.add_argument("--role", choices=["product", "reference"], help=argparse.SUPPRESS)
    parser.add_argument("--scratch", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    start, stop = (int(x) for x in args.anchors.split(":"))
    anchors = range(start, stop)
    if args.role == "product":
        print(json.dumps(run_product(args.root, anchors, args.scratch, args.workers)))
        return
    if args.role == "reference":
        print(json.dumps(run_reference(args.root, anchors, args.scratch)))
        return

    from gtrefine.datasets.semantickitti import Sequence
    from gtrefine.synth import synthesize

    sequence_path = args.root / "sequences" / "00"
    if not sequence_path.is_dir() or len(list((sequence_path / "velodyne").glob("*.bin"))) != args.frames:
        print(f"synthesizing {args.frames} full-size frames into {args.root} ...", flush=True)
        synthesize(args.root, "00", frames=args.frames, seed=0, overwrite=True)
    points_per_scan = np.mean([len(Sequence(args.root, "00").scan(i)) for i in (0, args.frames // 2)])
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        common = ["--root", str(args.root), "--anchors", args.anchors, "--frames", str(args.frames)]
        products, references = [], []
        for run in range(args.repeat):
            products.append(subprocess_json(
                ["--role", "product", "--scratch", str(scratch / f"out{run}"), "--workers", str(args.workers), *common]
            ))
            references.append(subprocess_json(["--role", "reference", "--scratch", str(scratch / "reference.npz"), *common]))
        equality = compare(Path(products[-1]["folder"]), scratch / "reference.npz", anchors)
    def median(run: dict) -> float:
        return float(np.median(list(run["seconds"].values())))

    pair_ratios = [median(r) / median(p) for p, r in zip(products, references)]
    product, reference = min(products, key=median), min(references, key=median)
    stages = stage_breakdown(args.root, (start + stop) // 2)

    mine = np.array(list(product["seconds"].values()))
    theirs = np.array(list(reference["seconds"].values()))
    ratio = float(np.median(theirs) / np.median(mine))
    rows = [
        ("anchors timed", f"{len(anchors)} ({args.anchors}) of {args.frames} frames, {points_per_scan:,.0f} points a scan"),
        (f"product, {args.workers} worker: s per anchor (median / max)", f"{np.median(mine):.3f} / {mine.max():.3f}"),
        ("product: wall time of the build (s)", f"{product['wall_s']:.1f}"),
        ("product: peak RSS (MB)", f"{product['peak_rss_mb']:.0f}"),
        ("reference: s per anchor (median / max)", f"{np.median(theirs):.3f} / {theirs.max():.3f}"),
        ("reference: peak RSS (MB)", f"{reference['peak_rss_mb']:.0f}"),
        ("speed-up, best reference / best product (medians)", f"{ratio:.2f}x"),
        ("speed-up of each alternate pair", ", ".join(f"{r:.2f}x" for r in pair_ratios)),
        ("same clouds", f"{equality['equal']} (max |difference| {equality['max_abs_difference_m']:.2e} m)"),
    ]
    width = max(len(name) for name, _ in rows)
    print("\ngtrefine build, v2 paper settings")
    for name, value in rows:
        print(f"  {name.ljust(width)}  {value}")
    print(f"\nstages of anchor {(start + stop) // 2} in the product (s)")
    for name, value in stages.items():
        print(f"  {name.ljust(width)}  {value:.3f}")
    print(json.dumps({
        "benchmark": "gtrefine_build",
        "frames": args.frames,
        "anchors": [start, stop],
        "points_per_scan": round(float(points_per_scan)),
        "workers": args.workers,
        "product_s_per_anchor_median": round(float(np.median(mine)), 4),
        "product_s_per_anchor_max": round(float(mine.max()), 4),
        "product_peak_rss_mb": round(product["peak_rss_mb"], 1),
        "reference_s_per_anchor_median": round(float(np.median(theirs)), 4),
        "reference_peak_rss_mb": round(reference["peak_rss_mb"], 1),
        "speedup": round(ratio, 3),
        "speedup_pairs": [round(r, 3) for r in pair_ratios],
        "repeat": args.repeat,
        **equality,
        "stages_s": {k: round(v, 4) for k, v in stages.items()},
    }))


if __name__ == "__main__":
    main()
