"""Moving objects removed by free space (``[dynamics]``), against the truth of synthetic streets.

    python benchmarks/bench_dynamics.py [--seeds 0,1,2] [--frames 50] [--anchors 15:35] [--out DIR]

For each seed, a street of FRAMES full-size scans with the cars of every lane plus MOVERS (parked
cars that drive off half-way, pedestrians, one crossing, cyclists, trucks; docs/synthetic.md), and
per-point truth of what moved (``moved/``). Builds of the anchors ANCHORS:

- ``fs-true``: v1 on the true poses, free space only;
- ``fs-v1``: v1 on the drifting poses (poses.txt), free space only; ``v1-labels``, ``v1-none``:
  the same with labels, and with nothing removed;
- ``v3-labels``, ``v3-free``, ``v3-none``: v3 (poses refined from poses.txt) with labels, with
  free space only (no label is read to remove anything), and with nothing removed.

Prints, per build, DynamicMap_Benchmark's figures over the points the build prepares (each window
scan's points within 15 m and inside the camera frustum, ego returns dropped), judged once per
scan: SA = static points kept, DA = dynamic points removed, AA = sqrt(SA * DA), with truth
"dynamic" = on an object that moves at some frame of the sequence (``moved`` > 0); DA of the
objects at rest when scanned (the parked cars before they leave, people before they walk) on its
own; then ``gtrefine score``'s accuracy (mean squared distance to the true static surfaces) and
ghost share (> 0.2 m) of each build, and the seconds a frame of the dynamics step beside the
build's own. The last line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from gtrefine.config import DynamicsConfig, GtConfig
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.io.dynamic_masks import BlockFile
from gtrefine.pipeline.build import build_sequence
from gtrefine.pipeline.preprocess import prepared_mask
from gtrefine.report.score import load_truth, score_folder
from gtrefine.synth import SynthConfig, synthesize

MOVERS = SynthConfig(departing_cars=2, pedestrians=6, cyclists=2, trucks=2)
BUILDS = {  # name: (variant, dynamics method, poses: "true" or "written")
    "fs-true": ("v1", "free-space", "true"),
    "fs-v1": ("v1", "free-space", "written"),
    "v1-labels": ("v1", "labels", "written"),
    "v1-none": ("v1", "none", "written"),
    "v3-labels": ("v3", "labels", "written"),
    "v3-free": ("v3", "free-space", "written"),
    "v3-none": ("v3", "none", "written"),
}


def judged_figures(
    folder: Path, sequence: Sequence, scans: range, config: GtConfig
) -> dict[str, float]:
    """SA, DA, AA over the prepared points of ``scans``, from the build's own block files."""
    masks = {}
    for path in sorted((folder / "dynamics").glob("block_*.npz")):
        block = BlockFile(path)
        masks.update({j: block.mask(j) for j in block.scans if j in scans})
    counts = np.zeros((2, 2), dtype=np.int64)  # [truth dynamic][judged dynamic]
    resting = np.zeros(2, dtype=np.int64)  # truth 2: [kept, removed]
    camera, size = sequence.lidar_to_image, config.scan.image_size(sequence.image_size)
    for j in scans:
        scan = sequence.scan(j)
        keep, _ = prepared_mask(scan, None, camera, size, config.scan.replace(drop_moving=False))
        truth = np.fromfile(sequence.path / "moved" / f"{j:06d}.bin", dtype=np.uint8)[keep]
        judged = masks[j][keep]
        np.add.at(counts, ((truth > 0).astype(int), judged.astype(int)), 1)
        resting += np.bincount(judged[truth == 2].astype(int), minlength=2)
    sa = counts[0, 0] / max(1, counts[0].sum())
    da = counts[1, 1] / max(1, counts[1].sum())
    return {
        "SA": 100 * sa,
        "DA": 100 * da,
        "AA": 100 * math.sqrt(sa * da),
        "static_points": int(counts[0].sum()),
        "dynamic_points": int(counts[1].sum()),
        "static_removed": int(counts[0, 1]),
        "resting_points": int(resting.sum()),
        "DA_resting": 100 * resting[1] / max(1, resting.sum()),
    }


def run_seed(
    root: Path, out: Path, seed: int, frames: int, anchors: str, builds: list[str]
) -> dict[str, dict]:
    if not (root / "sequences" / "00" / "moved").is_dir():
        synthesize(root, "00", frames, seed=seed, config=MOVERS, overwrite=True)
    folder = root / "sequences" / "00"
    sequence = Sequence(root, "00", poses_file=folder / "poses_true.txt")
    truth = load_truth(sequence)
    start, stop = (int(v) for v in anchors.split(":"))
    results = {}
    for name in builds:
        variant, method, poses = BUILDS[name]
        config = GtConfig(variant=variant, dynamics=DynamicsConfig(method=method))
        poses_file = folder / "poses_true.txt" if poses == "true" else None
        started = time.perf_counter()
        summary = build_sequence(
            root,
            "00",
            out / name,
            config,
            frames=anchors,
            poses_file=poses_file,
            name=name,
            progress=False,
        )
        wall = time.perf_counter() - started
        manifest = json.loads((summary.folder / "manifest.json").read_text())
        score = score_folder(summary.folder, sequence, truth)
        row = {
            "accuracy_m2": score["accuracy_m2"],
            "ghost_pct": 100 * score["ghost_share"],
            "wall_s": wall,
            "frame_s_median": manifest["runs"][-1]["seconds_per_frame"]["median"],
            "points_per_frame": score["points_per_frame"],
        }
        dynamics = manifest.get("dynamics")
        if dynamics is not None and method != "labels":
            row["dynamics_s_per_frame"] = dynamics["wall_s"] / (stop - start)
            row["dynamics_s_per_scan"] = dynamics["seconds_per_scan"]
            built = GtConfig.from_dict(manifest["config"])
            row.update(
                judged_figures(
                    summary.folder,
                    sequence,
                    range(max(0, start - 17), min(frames, stop + 17)),
                    built,
                )
            )
        results[name] = row
        print(
            f"seed {seed} {name:10s} "
            + " ".join(
                f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()
            ),
            flush=True,
        )
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--anchors", default="15:35")
    parser.add_argument("--builds", default=",".join(BUILDS), help=f"some of {', '.join(BUILDS)}")
    parser.add_argument(
        "--out", type=Path, help="keep the sequences and builds here (default: a temporary folder)"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        base = args.out or Path(scratch)
        results = {}
        for seed in (int(s) for s in args.seeds.split(",")):
            results[seed] = run_seed(
                base / f"street{seed}",
                base / f"out{seed}",
                seed,
                args.frames,
                args.anchors,
                args.builds.split(","),
            )
    print(json.dumps({"frames": args.frames, "anchors": args.anchors, "results": results}))


if __name__ == "__main__":
    main()
