"""Trajectory figures at SemanticKITTI's length: ATE, RPE (evo) and KITTI's error on 4,661 poses.

    python benchmarks/bench_trajectory.py [--poses 4661] [--repeats 3]

Times gtrefine's ``trajectory_row`` (evo's ATE and RPE over 1 and 34 frames, KITTI's devkit error)
and, in the same run, the plain version of KITTI's error a user would transcribe from the devkit
(``evaluate_odometry.cpp``: a loop over start frames and lengths, a linear search for each
segment's last frame), checks that both give the same figure, and prints the ratio and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def drive(count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A winding 1 m-a-frame drive and an estimate of it with odometry-like drift."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.01, count))
    steps = np.stack([np.cos(yaw), np.sin(yaw), rng.normal(0, 0.01, count)], axis=1)
    truth = np.tile(np.eye(4), (count, 1, 1))
    truth[:, :3, 3] = np.cumsum(steps, axis=0)
    truth[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    estimate = truth.copy()
    estimate[:, :3, 3] += np.cumsum(rng.normal(0, 0.003, (count, 3)), axis=0)
    return truth, estimate


def devkit_translation_error(truth: np.ndarray, estimate: np.ndarray) -> float:
    """KITTI's mean translation error (%), transcribed loop for loop from the devkit."""
    distances = [0.0]
    for i in range(1, len(truth)):
        distances.append(
            distances[-1] + float(np.linalg.norm(truth[i, :3, 3] - truth[i - 1, :3, 3]))
        )
    errors = []
    for first in range(0, len(truth), 10):
        for length in range(100, 900, 100):
            last = next(
                (i for i in range(first, len(truth)) if distances[i] > distances[first] + length),
                -1,
            )
            if last == -1:
                continue
            delta_gt = np.linalg.inv(truth[first]) @ truth[last]
            delta_est = np.linalg.inv(estimate[first]) @ estimate[last]
            error = np.linalg.inv(delta_est) @ delta_gt
            errors.append(float(np.linalg.norm(error[:3, 3])) / length)
    return 100.0 * float(np.mean(errors))


def timed(function, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        started = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - started)
    return float(np.median(times)), result


def main() -> None:
    from gtrefine.core.trajectory import kitti_error
    from gtrefine.pipeline.trajectory import trajectory_row

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=4661)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    truth, estimate = drive(args.poses)
    row_s, row = timed(lambda: trajectory_row("estimate", truth, estimate, 34), args.repeats)
    ours_s, ours = timed(lambda: kitti_error(truth, estimate), args.repeats)
    plain_s, plain = timed(lambda: devkit_translation_error(truth, estimate), args.repeats)
    assert abs(ours.translation_pct - plain) <= 1e-9 * plain, (ours.translation_pct, plain)
    print(f"{args.poses} poses, {ours.segments} KITTI segments, median of {args.repeats} runs")
    print(f"  all figures (ATE, RPE 1 and 34 by evo, KITTI)   {row_s:8.3f} s")
    print(f"  KITTI's error, gtrefine                        {ours_s:8.3f} s")
    print(f"  KITTI's error, the devkit transcribed          {plain_s:8.3f} s")
    print(f"  devkit / gtrefine: {plain_s / ours_s:.1f}x, same figure {ours.translation_pct:.4f} %")
    print(
        json.dumps(
            {
                "poses": args.poses,
                "segments": ours.segments,
                "all_figures_s": round(row_s, 4),
                "kitti_s": round(ours_s, 4),
                "kitti_devkit_s": round(plain_s, 4),
                "ratio": round(plain_s / ours_s, 2),
                "ate_rmse_m": row["ate_m"]["rmse"],
                "kitti_translation_pct": ours.translation_pct,
            }
        )
    )


if __name__ == "__main__":
    main()
