"""v3's loop closures on a street that revisits: written poses, v3 without and with loops.

    python benchmarks/bench_loops.py --out DIR [--frames 4000] [--route out_and_back|block]
                                     [--workers 2] [--seed 0] [--dataset-span 0]

Synthesizes (once; reused when DIR/kitti holds it) a street of FRAMES reduced scans (32 x 900
rays) driven along ``--route`` with odometry-like drift (``drift = 0.5``, ``drift_mode =
"odometry"``), then runs ``gtrefine poses`` three ways into DIR/without, DIR/with (and, with
``--dataset-span N``, DIR/dataset: loops plus weak dataset factors every N scans). The
registrations are made once: the later runs reuse DIR/without's chunks (their key leaves the
loop settings out). Prints, against the true poses:

- ATE: RMSE of the sensor positions after the rigid (rotation + translation, no scale)
  alignment that minimises it (Kabsch/Umeyama without scale), in 3D, horizontally and
  vertically;
- revisit error: over the true revisit pairs of ``revisits.parquet``, the translation error of
  the later scan's pose relative to the earlier one (mean and max): how far apart the two
  passes of one place lie;
- closures: accepted closures that are true (their transform within 0.3 m and 1 degree of the
  true relative pose of the two anchors) and false (the others);
- revisits closed: the share of scans with a true revisit whose local map is joined by an
  accepted true closure to a map holding one of its true partners;
- wall time and peak RSS (kB from ``getrusage``: the largest single process of the run's tree)
  of each ``gtrefine poses`` run.

One JSON line at the end.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

LOOP_SYNTH = """# reduced scans, odometry-like drift, a route that revisits
beams = 32
upper_beams = 16
azimuth_steps = 900
drift = 0.5
drift_mode = "odometry"
route = "{route}"
surface_frames = "0:10"
"""
TRUE_CLOSURE_M, TRUE_CLOSURE_DEG = 0.3, 1.0


PEAK_RSS = (  # runs the command and prints the peak RSS (kB) of its whole process tree
    "import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, "
    "stdout=subprocess.DEVNULL); print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
)


def gtrefine(*arguments: str) -> tuple[float, float]:
    """(wall seconds, peak RSS in MB of the largest process of its tree) of a gtrefine command."""
    started = time.time()
    command = [str(Path(sys.executable).with_name("gtrefine")), *arguments]
    done = subprocess.run(
        [sys.executable, "-c", PEAK_RSS, *command], check=True, capture_output=True, text=True
    )
    return round(time.time() - started, 1), round(int(done.stdout.split()[-1]) / 1024, 1)


def ate(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    """RMSE of positions after the best rigid alignment of ``estimate`` onto ``truth``: in 3D,
    horizontally (x, y of the world frame, the first scan's) and vertically."""
    a, b = estimate[:, :3, 3], truth[:, :3, 3]
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    u, _, vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.sign(np.linalg.det(u @ vt))
    rotation = u @ np.diag([1.0, 1.0, d]) @ vt
    squared = ((a - ca) @ rotation.T + cb - b) ** 2
    rmse = [np.sqrt(np.mean(np.sum(part, axis=1))) for part in (squared, squared[:, :2])]
    return float(rmse[0]), float(rmse[1]), float(np.sqrt(np.mean(squared[:, 2])))


def revisit_errors(estimate: np.ndarray, truth: np.ndarray, pairs: dict) -> np.ndarray:
    later, earlier = pairs["later"], pairs["earlier"]
    estimated = np.linalg.inv(estimate[earlier]) @ estimate[later]
    true = np.linalg.inv(truth[earlier]) @ truth[later]
    return np.linalg.norm((np.linalg.inv(estimated) @ true)[:, :3, 3], axis=1)


def closure_figures(folder: Path, truth: np.ndarray, pairs: dict) -> dict:
    from gtrefine.core.geometry import rotation_angle_deg, translation_norm
    from gtrefine.io.closure_log import read_closure_log

    rows = read_closure_log(folder / "loop_closures.parquet").to_pylist()
    true_rows, false_rows = [], []
    for row in rows:
        if not row["accepted"]:
            continue
        transform = np.array(row["transform"]).reshape(4, 4)
        relative = np.linalg.inv(truth[row["target"]]) @ truth[row["source"]]
        error = np.linalg.inv(transform) @ relative
        ok = translation_norm(error) <= TRUE_CLOSURE_M and rotation_angle_deg(error) <= 1.0
        (true_rows if ok else false_rows).append(row)
    closed = set()
    for later, earlier in zip(pairs["later"], pairs["earlier"]):
        for row in true_rows:
            if (
                row["query_first"] <= later <= row["query_last"]
                and row["reference_first"] <= earlier <= row["reference_last"]
            ):
                closed.add(int(later))
                break
    revisiting = set(int(v) for v in pairs["later"])
    by_proposer: dict[str, int] = {}
    for row in true_rows:
        by_proposer[row["proposed_by"]] = by_proposer.get(row["proposed_by"], 0) + 1
    return {
        "candidates": len(rows),
        "true_accepted": len(true_rows),
        "false_accepted": len(false_rows),
        "true_accepted_by_proposer": by_proposer,
        "rejected": sum(not r["accepted"] for r in rows),
        "revisit_scans": len(revisiting),
        "revisits_closed_pct": round(100 * len(closed) / max(1, len(revisiting)), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument("--route", default="out_and_back", choices=("out_and_back", "block"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dataset-span", type=int, default=0)
    args = parser.parse_args()

    from gtrefine.datasets.semantickitti import (
        camera_to_lidar_poses,
        read_calib,
        read_camera_poses,
    )
    from gtrefine.synth.revisits import REVISITS_NAME, read_revisits

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    root = out / "kitti"
    folder = root / "sequences" / "00"
    times = {}
    if not (folder / "synth.toml").is_file():
        config = out / "loop_synth.toml"
        config.write_text(LOOP_SYNTH.format(route=args.route))
        times["synth_s"], _ = gtrefine(
            "synth", str(root), "--seq", "00", "--scans", str(args.frames),
            "--seed", str(args.seed), "--config", str(config), "--overwrite",
        )  # fmt: skip
    runs = {"without": "[poses]\nloop_closures = false\n", "with": ""}
    if args.dataset_span:
        runs["dataset"] = f"[poses]\ndataset_factor_span = {args.dataset_span}\n"
    for name, text in runs.items():
        target = out / name / "poses" / "00"
        if name != "without" and not (target / "registrations").exists():
            shutil.copytree(
                out / "without" / "poses" / "00" / "registrations", target / "registrations"
            )
        settings = out / f"{name}.toml"
        settings.write_text(text)
        times[f"{name}_s"], times[f"{name}_peak_rss_mb"] = gtrefine(
            "poses", "--root", str(root), "--seq", "00", "--out", str(out / name),
            "--workers", str(args.workers), "--config", str(settings),
        )  # fmt: skip

    tr = read_calib(folder / "calib.txt").Tr
    truth = camera_to_lidar_poses(read_camera_poses(folder / "poses_true.txt"), tr)
    pairs = read_revisits(folder / REVISITS_NAME)
    estimates = {"written": camera_to_lidar_poses(read_camera_poses(folder / "poses.txt"), tr)}
    for name in runs:
        path = out / name / "poses" / "00" / "poses_refined.txt"
        estimates[f"v3 {name} loops" if name != "dataset" else "v3 loops + dataset"] = (
            camera_to_lidar_poses(read_camera_poses(path), tr)
        )
    print(
        f"{args.route} street, {args.frames} scans of 32 x 900 rays, seed {args.seed}, "
        f"odometry-like drift 0.5; {len(pairs['later'])} true revisit pairs"
    )
    print(
        f"{'poses':<22}{'ATE (m)':>10}{'ATE xy (m)':>12}{'ATE z (m)':>11}{'revisit mean (m)':>18}"
        f"{'revisit max (m)':>17}"
    )
    figures = {}
    for name, poses in estimates.items():
        errors = revisit_errors(poses, truth, pairs)
        total, horizontal, vertical = ate(poses, truth)
        figures[name] = {
            "ate_m": round(total, 4),
            "ate_xy_m": round(horizontal, 4),
            "ate_z_m": round(vertical, 4),
            "revisit_mean_m": round(float(errors.mean()), 4),
            "revisit_max_m": round(float(errors.max()), 4),
        }
        row = figures[name]
        print(
            f"{name:<22}{row['ate_m']:>10.4f}{row['ate_xy_m']:>12.4f}{row['ate_z_m']:>11.4f}"
            f"{row['revisit_mean_m']:>18.4f}"
            f"{row['revisit_max_m']:>17.4f}"
        )
    closures = closure_figures(out / "with" / "poses" / "00", truth, pairs)
    print(
        f"closures: {closures['true_accepted']} true and {closures['false_accepted']} false "
        f"accepted, {closures['rejected']} rejected, of {closures['candidates']} candidates "
        f"(true by proposer: {closures['true_accepted_by_proposer']}); revisits closed: "
        f"{closures['revisits_closed_pct']} % of {closures['revisit_scans']} scans"
    )
    manifest = json.loads((out / "with" / "poses" / "00" / "poses_manifest.json").read_text())
    loops = manifest.get("graph", {}).get("loops", {})
    print(f"loop step: {json.dumps(loops)}")
    print(f"wall and peak RSS (largest process of each run): {json.dumps(times)}")
    print(json.dumps({"frames": args.frames, "route": args.route, "times": times,
                      "poses": figures, "closures": closures, "loops": loops}))  # fmt: skip


if __name__ == "__main__":
    main()
