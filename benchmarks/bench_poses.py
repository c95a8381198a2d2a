"""Pose refinement (variant v3): seconds a scan, and the whole v3 build per anchor against v2's.

    python benchmarks/bench_poses.py [--frames 60] [--seed 0] [--repeats 3] [--workers 2] [--out
    DIR]

On a synthetic street of FRAMES full-size scans (default SynthConfig: 64 x 1875 rays), prints:
(1) the graph refinement's seconds a scan with 1 worker and with WORKERS workers, the median of
REPEATS runs each (each run refines from scratch: reading, cropping, voxelizing, covariances,
every registration, the pose graph, the log); (2) the seconds per anchor of the v1, v2 and v3
builds with WORKERS workers (v3 including its pose refinement), the median of REPEATS runs, and
the ratio v3 / v2. Then one JSON line with every figure. Runs alternate, so that a change in the
machine's load hits every configuration alike.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from gtrefine.config import GtConfig
from gtrefine.pipeline.build import build_sequence
from gtrefine.pipeline.poses import refine_poses
from gtrefine.synth import SynthConfig, synthesize


def timed(function, *args, **kwargs) -> float:
    start = time.perf_counter()
    function(*args, **kwargs)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        work = args.out or Path(scratch)
        root = work / "kitti"
        synthesize(root, "00", args.frames, args.seed, SynthConfig(), overwrite=True)
        config = GtConfig(variant="v3")
        refine = {1: [], args.workers: []}
        builds = {"v1": [], "v2": [], "v3": []}
        for repeat in range(args.repeats):
            for workers in refine:
                out = work / f"refine_{workers}"
                shutil.rmtree(out, ignore_errors=True)
                refine[workers].append(
                    timed(
                        refine_poses,
                        root,
                        "00",
                        out,
                        config,
                        method="graph",
                        workers=workers,
                        progress=False,
                    )
                )
            for variant in builds:
                out = work / f"build_{variant}"
                shutil.rmtree(out, ignore_errors=True)
                builds[variant].append(
                    timed(
                        build_sequence,
                        root,
                        "00",
                        out,
                        config.replace(variant=variant),
                        workers=args.workers,
                        progress=False,
                    )
                )
    per_scan = {w: statistics.median(times) / args.frames for w, times in refine.items()}
    per_anchor = {v: statistics.median(times) / args.frames for v, times in builds.items()}
    print(
        f"synthetic street, seed {args.seed}, {args.frames} full-size scans, {os.cpu_count()} "
        "cores, "
        f"median of {args.repeats} runs (load average at the end: {os.getloadavg()[0]:.1f})"
    )
    print(
        f"{'pose refinement (graph, K=' + str(config.poses.graph_neighbors) + ')':<36}{'s a scan':>10}"
    )
    for workers, seconds in per_scan.items():
        print(
            f"{'  ' + str(workers) + ' worker' + ('s' if workers > 1 else ''):<36}{seconds:>10.4f}"
        )
    print(f"  speed-up with {args.workers} workers: {per_scan[1] / per_scan[args.workers]:.2f}")
    print(f"{'build, ' + str(args.workers) + ' workers':<36}{'s an anchor':>10}")
    for variant, seconds in per_anchor.items():
        note = " (pose refinement included)" if variant == "v3" else ""
        print(f"{'  ' + variant + note:<36}{seconds:>10.4f}")
    print(
        f"  v3 / v2: {per_anchor['v3'] / per_anchor['v2']:.2f}   v3 / v1: {per_anchor['v3'] / per_anchor['v1']:.2f}"
    )
    print(
        json.dumps(
            {
                "frames": args.frames,
                "seed": args.seed,
                "repeats": args.repeats,
                "cores": os.cpu_count(),
                "refine_s_per_scan": {str(w): round(s, 4) for w, s in per_scan.items()},
                "build_s_per_anchor": {v: round(s, 4) for v, s in per_anchor.items()},
                "v3_over_v2": round(per_anchor["v3"] / per_anchor["v2"], 3),
                "runs_s": {
                    "refine": {str(w): [round(t, 2) for t in ts] for w, ts in refine.items()},
                    "build": {v: [round(t, 2) for t in ts] for v, ts in builds.items()},
                },
            }
        )
    )


if __name__ == "__main__":
    main()
