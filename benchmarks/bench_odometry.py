"""Poses for recordings without poses.txt: GICP odometry against KISS-ICP, raw and through v3.

    python benchmarks/bench_odometry.py [--frames 30] [--seeds 0 1] [--speeds 0.5 1.0 1.5]
        [--rays 1000] [--still-streets 2] [--no-builds] [--no-raw] [--out DIR [--reuse]]
    python benchmarks/bench_odometry.py --long 1000   # time a scan and memory along a long street
    python benchmarks/bench_odometry.py --kitti       # the real sample against SemanticKITTI's poses

Each street is a `gtrefine synth` street (the project's generator) turned into a recording without
poses as a user would have it: scans, calib.txt and times.txt, no poses.txt and no labels, so
moving cars stay in the scans (streets "moving": the generator's default traffic; "still": no
moving cars). Protocol: the truth is the generator's poses_true.txt and surface.npz; nothing of it
reaches the estimate.

Part 1, raw odometry on every scan (error of each frame-to-frame motion against the truth, the
ratio of the estimated to the true distance driven, and the end point's error): gicp (the
default estimator), the same pipeline with small_gicp's point-to-point ICP, both with the ground
removed (returns below 1.3 m under the sensor; a measurement of what the covariances do with
ring-sampled ground), and KISS-ICP, with and without the ground.

Part 2, v3 builds (2 workers, every anchor) scored by `gtrefine score`'s measures: on the written
poses (poses.txt restored, the reference of the 2x target), on the gicp estimate and on the
kiss-icp estimate (both refined by the graph and smear-checked). A refused build is shown as such.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from gtrefine.config import GtConfig
from gtrefine.core.filters import voxel_downsample
from gtrefine.core.geometry import translation_norm
from gtrefine.core.gicp_odometry import ScanToMapOdometry
from gtrefine.datasets import open_sequence
from gtrefine.errors import SmearedPosesError
from gtrefine.pipeline.build import build_sequence
from gtrefine.pipeline.estimate import ESTIMATORS, odometry_settings
from gtrefine.pipeline.odometry import kiss_config
from gtrefine.pipeline.poses import refine_poses
from gtrefine.pipeline.preprocess import full_scan_points
from gtrefine.report.score import load_truth, score_folder
from gtrefine.synth import SynthConfig, synthesize

GROUND_BELOW = -1.3  # m in the sensor frame: the synthetic sensor is about 1.73 m above the road


def make_streets(work: Path, args) -> list[tuple[str, Path]]:
    """(label, recording root) for every street: synthesized, then stripped of poses and labels."""
    cases = [(s, v, True) for s in args.seeds for v in args.speeds]
    cases += [(s, 1.0, False) for s in range(10, 10 + args.still_streets)]
    streets = []
    for seed, speed, moving in cases:
        label = f"seed {seed}, {speed:g} m/frame, {'moving' if moving else 'still'}"
        config = SynthConfig(
            speed=speed,
            azimuth_steps=args.rays,
            moving_car_spacing=45.0 if moving else 1e7,
        )
        root = work / f"s{seed}_{speed:g}_{int(moving)}"
        streets.append((label, root))
        if args.reuse and (root / "poses_written.txt").is_file():
            continue
        folder = synthesize(root, "00", args.frames, seed, config, overwrite=True)
        shutil.rmtree(folder / "labels", ignore_errors=True)
        shutil.move(folder / "poses.txt", root / "poses_written.txt")
    return streets


def true_poses(root: Path) -> np.ndarray:
    sequence = open_sequence(root, "00", require_poses=False)
    return sequence.read_poses(sequence.path / "poses_true.txt")


def motion_errors(estimate: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Frame-to-frame translation error (mean, max), driven-distance ratio, end-point error."""
    estimate = np.linalg.inv(estimate[0]) @ estimate
    truth = np.linalg.inv(truth[0]) @ truth
    steps = [
        translation_norm(np.linalg.inv(np.linalg.inv(t0) @ t1) @ (np.linalg.inv(e0) @ e1))
        for e0, e1, t0, t1 in zip(estimate[:-1], estimate[1:], truth[:-1], truth[1:])
    ]
    driven = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1).sum()
    estimated = np.linalg.norm(np.diff(estimate[:, :3, 3], axis=0), axis=1).sum()
    return {
        "step_mean_mm": 1000 * float(np.mean(steps)),
        "step_max_mm": 1000 * float(np.max(steps)),
        "distance_ratio": float(estimated / driven),
        "end_m": float(np.linalg.norm(estimate[-1, :3, 3] - truth[-1, :3, 3])),
    }


def own_odometry(root: Path, cost: str, ground: bool) -> tuple[np.ndarray, float]:
    config = GtConfig()
    sequence = open_sequence(root, "00", require_poses=False)
    odometry = ScanToMapOdometry(odometry_settings(config.poses, cost), threads=2)
    started = time.perf_counter()
    for index in range(len(sequence)):
        points = full_scan_points(sequence, index, config.scan, config.poses.crop_radius)
        if not ground:
            points = points[points[:, 2] > GROUND_BELOW]
        odometry.register(voxel_downsample(points, config.poses.voxel))
    return np.array(odometry.poses), (time.perf_counter() - started) / len(sequence)


def kiss_odometry(root: Path, ground: bool) -> tuple[np.ndarray, float]:
    """KISS-ICP unchanged (gtrefine's settings, pipeline/odometry.py), optionally without ground."""
    from kiss_icp.kiss_icp import KissICP

    config = GtConfig()
    sequence = open_sequence(root, "00", require_poses=False)
    odometry, poses = KissICP(kiss_config(config, 2)), []
    started = time.perf_counter()
    for index in range(len(sequence)):
        points = full_scan_points(sequence, index, config.scan, config.kiss.max_range)
        if not ground:
            points = points[points[:, 2] > GROUND_BELOW]
        odometry.register_frame(points, np.zeros(0))
        poses.append(odometry.last_pose.copy())
    return np.array(poses), (time.perf_counter() - started) / len(sequence)


def raw_table(streets: list[tuple[str, Path]]) -> list[dict]:
    rows = []
    for label, root in streets:
        truth = true_poses(root)
        runs = {
            "gicp": lambda: own_odometry(root, "GICP", True),
            "icp (point-to-point)": lambda: own_odometry(root, "ICP", True),
            "gicp, no ground": lambda: own_odometry(root, "GICP", False),
            "icp, no ground": lambda: own_odometry(root, "ICP", False),
            "kiss-icp": lambda: kiss_odometry(root, True),
            "kiss-icp, no ground": lambda: kiss_odometry(root, False),
        }
        for name, run in runs.items():
            poses, seconds = run()
            rows.append(
                {
                    "street": label,
                    "method": name,
                    "s_a_scan": seconds,
                    **motion_errors(poses, truth),
                }
            )
        print(format_raw(rows[-len(runs) :]), flush=True)
    return rows


def format_raw(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        lines.append(
            f"{r['street']:<32} {r['method']:<22} {r['step_mean_mm']:9.1f} {r['step_max_mm']:9.1f}"
            f" {r['distance_ratio']:8.3f} {r['end_m']:8.3f} {r['s_a_scan']:8.3f}"
        )
    return "\n".join(lines)


def score(folder: Path, root: Path) -> dict:
    sequence = open_sequence(root, "00", require_poses=False)
    result = score_folder(folder, sequence, load_truth(sequence))
    return {
        "accuracy_m2": result["accuracy_m2"],
        "ghost_pct": 100 * result["ghost_share"],
        "placement_mm": 1000 * result["placement_error_after_m"],
    }


def build_table(streets: list[tuple[str, Path]], work: Path) -> list[dict]:
    rows = []
    for label, root in streets:
        folder = root / "sequences" / "00"
        cases = {
            "written poses": ("gicp", True),
            "gicp estimate": ("gicp", False),
            "kiss-icp estimate": ("kiss-icp", False),
        }
        for name, (estimator, written) in cases.items():
            out = work / "out" / root.name / name.split()[0]
            shutil.rmtree(out, ignore_errors=True)
            if written:
                shutil.copy(root / "poses_written.txt", folder / "poses.txt")
            config = GtConfig(variant="v3").replace(poses={"estimator": estimator})
            row = {"street": label, "poses": name}
            try:
                summary = build_sequence(root, "00", out, config, workers=2, progress=False)
                row.update(score(summary.folder, root))
                check = summary.pose_check
                row["smear_median"] = check["median"] if check else None
            except SmearedPosesError as error:
                row["refused"] = str(error)
            finally:
                (folder / "poses.txt").unlink(missing_ok=True)
            rows.append(row)
        reference = rows[-3].get("accuracy_m2")
        for row in rows[-3:]:
            if reference and "accuracy_m2" in row:
                row["vs_written"] = row["accuracy_m2"] / reference
        print(format_builds(rows[-3:]), flush=True)
    return rows


def format_builds(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        if "refused" in r:
            lines.append(f"{r['street']:<32} {r['poses']:<18} refused: {r['refused'][:60]}")
            continue
        smear = "" if r.get("smear_median") is None else f"{r['smear_median']:.3f}"
        lines.append(
            f"{r['street']:<32} {r['poses']:<18} {r['accuracy_m2']:10.3e} {r['vs_written']:7.3f}x"
            f" {r['ghost_pct']:7.3f} {r['placement_mm']:9.2f} {smear:>7}"
        )
    return "\n".join(lines)


def long_street(work: Path, frames: int) -> dict:
    """The gicp odometry on one long street of reduced scans (32 x 900 rays, about 28,000 points):
    seconds a scan over the first and the last tenth, peak RSS, errors against the truth."""
    import resource

    config = SynthConfig(beams=32, upper_beams=16, azimuth_steps=900, surface_frames="0:2")
    root = work / f"long_{frames}"
    folder = synthesize(root, "00", frames, 0, config, overwrite=True)
    shutil.rmtree(folder / "labels", ignore_errors=True)
    (folder / "poses.txt").unlink()
    sequence = open_sequence(root, "00", require_poses=False)
    settings = GtConfig()
    odometry = ScanToMapOdometry(odometry_settings(settings.poses), threads=2)
    times = []
    for index in range(len(sequence)):
        started = time.perf_counter()
        points = full_scan_points(sequence, index, settings.scan, settings.poses.crop_radius)
        odometry.register(voxel_downsample(points, settings.poses.voxel))
        times.append(time.perf_counter() - started)
    tenth = max(1, frames // 10)
    result = {
        "frames": frames,
        "s_a_scan_first_tenth": float(np.mean(times[:tenth])),
        "s_a_scan_last_tenth": float(np.mean(times[-tenth:])),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        **motion_errors(np.array(odometry.poses), true_poses(root)),
    }
    print(f"long street: {json.dumps(result)}", flush=True)
    return result


def kitti_sample(work: Path) -> list[dict]:
    """The six real KITTI scans of tests/data without their poses.txt: each estimator alone and
    refined by the graph, against SemanticKITTI's poses (which agree with the scans to about 1 cm a
    frame, the sample's README)."""
    mini = Path(__file__).resolve().parent.parent / "tests" / "data" / "semantickitti-mini"
    reference = open_sequence(mini, "00").poses
    root = work / "kitti"
    shutil.rmtree(root, ignore_errors=True)
    shutil.copytree(mini / "sequences", root / "sequences")
    (root / "sequences" / "00" / "poses.txt").unlink()
    sequence = open_sequence(root, "00", require_poses=False)
    dataset = refine_poses(
        mini, "00", work / "kitti_out" / "dataset", GtConfig(variant="v3"), progress=False
    )
    rows = [
        {
            "poses": "poses.txt + graph",
            **motion_errors(open_sequence(mini, "00", dataset.poses_path).poses, reference),
        }
    ]
    for estimator in ("gicp", "kiss-icp"):
        poses, _ = ESTIMATORS[estimator](sequence, GtConfig(), False)
        rows.append({"poses": estimator, **motion_errors(poses, reference)})
        config = GtConfig(variant="v3").replace(poses={"estimator": estimator})
        refined = refine_poses(root, "00", work / "kitti_out" / estimator, config, progress=False)
        poses = open_sequence(root, "00", refined.poses_path).poses
        rows.append(
            {
                "poses": f"{estimator} + graph",
                "smear_median": refined.smear_check["median"],
                **motion_errors(poses, reference),
            }
        )
    for r in rows:
        print(
            f"KITTI sample  {r['poses']:<16} {r['step_mean_mm']:7.1f} {r['step_max_mm']:7.1f}"
            f" {r['distance_ratio']:7.4f} {r['end_m']:7.3f}"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--speeds", type=float, nargs="+", default=[0.5, 1.0, 1.5])
    parser.add_argument("--rays", type=int, default=1000, help="azimuth steps (full size: 1875)")
    parser.add_argument("--still-streets", type=int, default=2)
    parser.add_argument("--no-builds", action="store_true")
    parser.add_argument("--no-raw", action="store_true")
    parser.add_argument("--reuse", action="store_true", help="keep streets already in --out")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--long", type=int, default=0, help="only: the odometry on one long street")
    parser.add_argument("--kitti", action="store_true", help="only: the real KITTI sample")
    args = parser.parse_args()
    work = args.out or Path(tempfile.mkdtemp(prefix="bench_odometry_"))
    if args.long:
        long_street(work, args.long)
        return
    if args.kitti:
        print(
            "KITTI sample (6 scans) against SemanticKITTI's poses: frame-to-frame error mean / max"
        )
        print("(mm), distance ratio, end error (m)")
        print(json.dumps({"kitti": kitti_sample(work)}))
        return
    streets = make_streets(work, args)
    print(f"{len(streets)} streets of {args.frames} frames, 64 x {args.rays} rays, in {work}")
    print(
        "raw odometry: frame-to-frame error mean / max (mm), distance ratio, end error (m), "
        "s a scan (2 cores, loaded)"
    )
    raw = [] if args.no_raw else raw_table(streets)
    builds = [] if args.no_builds else build_table_with_header(streets, work)
    print(json.dumps({"frames": args.frames, "rays": args.rays, "raw": raw, "builds": builds}))


def build_table_with_header(streets, work):
    print(
        "v3 builds: accuracy (m²), / written poses, ghost (%), placement error (mm), smear median"
    )
    return build_table(streets, work)


if __name__ == "__main__":
    main()
