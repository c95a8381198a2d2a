"""Size and memory of ``gtrefine view`` on a 1,000-frame build, against the plain Rerun script.

The build is synthetic shards (``--frames`` frames of ``--points`` points each, a thin slab with
a ground, no dataset root, so only the clouds and the points series are recorded), written into a
temporary folder with a manifest. Two sides, each in a fresh subprocess, alternating ``--repeat``
times:

- product: ``gtrefine.report.view.write_view`` (frames streamed into the ``.rrd`` one at a time);
- plain: what a user writes with the Rerun SDK: every frame read into a list, then logged into
  ``rr.memory_recording()`` and saved with ``rr.save`` (the recording held in memory until saved).

Printed: the recording's size (total and per frame), the process's peak resident memory (its
``ru_maxrss``), the wall time and the ratios, then one JSON line. The machine may be loaded by
other jobs: read the ratios, not the seconds.

    python benchmarks/bench_view.py [--frames 1000] [--points 40000] [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SIDES = ("product", "plain")


def make_build(out: Path, frames: int, points: int) -> None:
    from gtrefine.config import GtConfig
    from gtrefine.io.shards import shard_name, write_shard

    folder = out / "v1" / "00"
    (folder / "frames").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for start in range(0, frames, 64):
        stop = min(frames, start + 64)
        chunk = [
            (
                f,
                np.c_[rng.uniform(-20, 20, (points, 2)), rng.normal(-1.7, 0.05, points)].astype(
                    np.float32
                ),
            )
            for f in range(start, stop)
        ]
        write_shard(folder / "frames" / shard_name(start, stop), chunk)
    manifest = {"variant": "v1", "config": GtConfig(variant="v1").to_dict(), "inputs": {}}
    (folder / "manifest.json").write_text(json.dumps(manifest))


def run_product(out: Path, rrd: Path, budget: int) -> None:
    from gtrefine.report.view import ViewOptions, write_view

    write_view(out, "00", rrd, ViewOptions(point_budget=budget, window=False, progress=False))


def run_plain(out: Path, rrd: Path, budget: int) -> None:
    import rerun as rr

    from gtrefine.io.shards import FrameStore

    store = FrameStore(out / "v1" / "00")
    frames = [(f, store.read(f)) for f in store.frames]
    rr.init("plain-view")
    rr.memory_recording()
    for frame, points in frames:
        rr.set_time("frame", sequence=frame)
        rr.log("builds/v1/gt", rr.Points3D(points[:: -(-len(points) // budget)]))
        rr.log("series/points/v1", rr.Scalars(float(len(points))))
    rr.save(str(rrd))


def child(side: str, out: Path, rrd: Path, budget: int) -> None:
    started = time.perf_counter()
    (run_product if side == "product" else run_plain)(out, rrd, budget)
    wall = time.perf_counter() - started
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        json.dumps({"side": side, "wall_s": wall, "peak_mb": peak_mb, "bytes": rrd.stat().st_size})
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--points", type=int, default=40_000)
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        side, out, rrd, budget = args.child
        child(side, Path(out), Path(rrd), int(budget))
        return
    from gtrefine.io.recording import DEFAULT_POINT_BUDGET

    results: dict[str, list[dict]] = {side: [] for side in SIDES}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "gt"
        make_build(out, args.frames, args.points)
        for _ in range(args.repeat):
            for side in SIDES:
                rrd = Path(tmp) / f"{side}.rrd"
                line = subprocess.run(
                    [
                        sys.executable,
                        __file__,
                        "--child",
                        side,
                        str(out),
                        str(rrd),
                        str(DEFAULT_POINT_BUDGET),
                    ],
                    check=True,
                    capture_output=True,
                    text=True,
                )
                results[side].append(json.loads(line.stdout.strip().splitlines()[-1]))
                rrd.unlink()
    best = {side: min(runs, key=lambda r: r["peak_mb"]) for side, runs in results.items()}
    print(
        f"{args.frames} frames of {args.points:,} points, point budget {DEFAULT_POINT_BUDGET:,}, "
        "one build, no window"
    )
    print(
        f"{'side':<8} {'size (MB)':>10} {'per frame (MB)':>15} {'peak RSS (MB)':>14} "
        f"{'wall (s)':>9}"
    )
    for side, r in best.items():
        print(
            f"{side:<8} {r['bytes'] / 1e6:>10.1f} {r['bytes'] / 1e6 / args.frames:>15.3f} "
            f"{r['peak_mb']:>14.0f} "
            f"{r['wall_s']:>9.1f}"
        )
    ratio = best["plain"]["peak_mb"] / best["product"]["peak_mb"]
    print(
        f"peak memory plain / product: {ratio:.1f}x "
        "(machine shared with other jobs: times are indicative)"
    )
    print(
        json.dumps(
            {
                "frames": args.frames,
                "points": args.points,
                "budget": DEFAULT_POINT_BUDGET,
                "results": results,
                "peak_ratio_plain_over_product": ratio,
            }
        )
    )


if __name__ == "__main__":
    main()
