"""What free space removes from real scans: the KITTI sample (no labels).

    python benchmarks/kitti_dynamics.py [--root tests/data/semantickitti-mini]
                                        [--png docs/img/kitti_dynamics.png]

Builds v1 of every frame with the default ``[dynamics]`` (free space, as for any sequence without
labels), prints the points judged dynamic per scan (within the 15 m the build prepares and, of
them, inside the camera frustum) and per frame (the figures of the manifest), and renders a
bird's-eye view of the scans placed in scan 0's frame: kept points grey, removed ones red.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from gtrefine.config import GtConfig
from gtrefine.core.filters import range_mask
from gtrefine.core.geometry import transform_points
from gtrefine.datasets.semantickitti import Sequence
from gtrefine.io.atomic import atomic_save_figure
from gtrefine.io.dynamic_masks import BlockFile
from gtrefine.pipeline.build import build_sequence
from gtrefine.pipeline.preprocess import prepared_mask

REPO = Path(__file__).resolve().parents[1]


def render(points: np.ndarray, removed: np.ndarray, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(9, 7))
    axis.scatter(points[~removed, 0], points[~removed, 1], s=0.05, c="0.6", linewidths=0)
    axis.scatter(
        points[removed, 0], points[removed, 1], s=0.8, c="red", linewidths=0, label="judged dynamic"
    )
    axis.set_aspect("equal")
    axis.set_xlabel("x (m), scan 0's LiDAR frame")
    axis.set_ylabel("y (m)")
    axis.set_title(title)
    axis.legend(loc="upper right", markerscale=8)
    atomic_save_figure(figure, path, dpi=130)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=REPO / "tests" / "data" / "semantickitti-mini")
    parser.add_argument("--png", type=Path, default=REPO / "docs" / "img" / "kitti_dynamics.png")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as out:
        summary = build_sequence(args.root, "00", out, GtConfig(variant="v1"), progress=False)
        manifest = json.loads((summary.folder / "manifest.json").read_text())
        config = GtConfig.from_dict(manifest["config"])
        blocks = [BlockFile(p) for p in sorted((summary.folder / "dynamics").glob("block_*.npz"))]
        sequence = Sequence(args.root, "00")
        placed, removed = [], []
        for block in blocks:
            for j in block.scans:
                scan = sequence.scan(j)
                mask = block.mask(j)
                near = range_mask(scan, config.scan.min_range, config.scan.crop_radius)
                keep, _ = prepared_mask(
                    scan,
                    None,
                    sequence.lidar_to_image,
                    config.scan.image_size(sequence.image_size),
                    config.scan,
                )
                print(
                    f"scan {j}: {len(scan):,} points, {int((mask & near).sum()):,} of the "
                    f"{int(near.sum()):,} within 3.5-15 m judged dynamic, "
                    f"{int((mask & keep).sum()):,} of "
                    f"the {int(keep.sum()):,} the build prepares (frustum)"
                )
                world = transform_points(scan[near, :3].astype(np.float64), sequence.poses[j])
                placed.append(world)
                removed.append(mask[near])
        record = manifest["dynamics"]
        print("per frame, window points judged dynamic:", record["per_frame"]["free_space"])
        print(
            json.dumps(
                {
                    "method": record["method"],
                    "summary": record["summary"],
                    "wall_s": record["wall_s"],
                }
            )
        )
        points, removed_all = np.concatenate(placed), np.concatenate(removed)
        render(
            points,
            removed_all,
            args.png,
            f"KITTI sample, {len(sequence)} scans: {int(removed_all.sum()):,} of "
            f"{len(points):,} points within 15 m judged dynamic by free space",
        )
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
