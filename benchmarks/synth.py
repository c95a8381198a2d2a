"""Synthetic sequence generator: seconds a frame, and the size of the drift it writes.

    python benchmarks/synth.py [--frames 60] [--seed 0] [--seeds 20] [--out DIR]

Prints (1) the time to synthesize FRAMES frames, per frame, beside the time of a bare ray cast of
the same rays on the same static scene (the floor any LiDAR simulation on Open3D pays); (2) the
drift of poses.txt against poses_true.txt, by offset between anchor and scan, with the mean
displacement of the later scan's points within 15 m (the quantity of the 0.15 m gate); (3) the
window figures over SEEDS seeds (poses only).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from gtrefine.core.geometry import mean_displacement, rotation_angle_deg
from gtrefine.datasets.semantickitti import Sequence, moving_mask
from gtrefine.synth import SynthConfig, format_summary, sequence_drift, synthesize
from gtrefine.synth.drift import drift_summary
from gtrefine.synth.lidar import ray_directions, raycasting_scene
from gtrefine.synth.sequence import plan_route, true_and_written_poses
from gtrefine.synth.street import build_street

OFFSETS = (1, 2, 3, 5, 10, 17, 34)
GATE_CROP = 15.0


def time_synthesis(out: Path, frames: int, seed: int, config: SynthConfig) -> tuple[Path, float]:
    start = time.perf_counter()
    folder = synthesize(out, "00", frames, seed, config, overwrite=True)
    return folder, time.perf_counter() - start


def time_bare_cast(frames: int, seed: int, config: SynthConfig) -> float:
    route = plan_route(config, frames, seed)
    street = build_street(
        config, route.road, route.s_min, route.s_max, route.drive.lane, 0.0, frames, seed
    )
    scene = raycasting_scene(street.static.transformed(route.map_to_world), 0)
    directions = ray_directions(config)
    start = time.perf_counter()
    for pose in route.world_poses:
        rays = np.empty((len(directions), 6), np.float32)
        rays[:, :3] = pose[:3, 3]
        rays[:, 3:] = np.einsum("ij,kj->ik", directions, pose[:3, :3])
        scene.cast_rays(o3d.core.Tensor(rays))
    return time.perf_counter() - start


def offset_table(folder: Path) -> str:
    written = Sequence(folder.parent.parent, folder.name)
    true = Sequence(folder.parent.parent, folder.name, poses_file=folder / "poses_true.txt")
    clouds = []
    for index in range(len(true)):
        scan = true.scan(index)
        keep = ~moving_mask(true.labels(index, len(scan)))
        keep &= np.linalg.norm(scan[:, :3], axis=1) < GATE_CROP
        clouds.append(scan[keep, :3].astype(np.float64))
    lines = [
        f"{'offset':>6}{'pairs':>6}{'t median m':>12}{'t max m':>9}{'r median deg':>14}{'r max deg':>10}"
        f"{'Δ median m':>12}{'Δ max m':>9}"
    ]
    for offset in OFFSETS:
        rows = []
        for i in range(len(true) - offset):
            j = i + offset
            error = np.linalg.inv(np.linalg.inv(written.poses[i]) @ written.poses[j]) @ (
                np.linalg.inv(true.poses[i]) @ true.poses[j]
            )
            rows.append(
                (
                    np.linalg.norm(error[:3, 3]),
                    rotation_angle_deg(error),
                    mean_displacement(clouds[j], error),
                )
            )
        if not rows:
            continue
        t, r, delta = np.array(rows).T
        lines.append(
            f"{offset:>6}{len(rows):>6}{np.median(t):>12.3f}{t.max():>9.3f}{np.median(r):>14.3f}{r.max():>10.3f}"
            f"{np.median(delta):>12.3f}{delta.max():>9.3f}"
        )
    return "\n".join(lines)


def seed_table(frames: int, seeds: int, config: SynthConfig) -> str:
    rows = []
    for seed in range(seeds):
        summary = drift_summary(*true_and_written_poses(config, frames, seed))
        rows.append(
            [
                summary[k][m]
                for k in ("frame_to_frame", "window_end")
                for m in (
                    "translation_median_m",
                    "translation_max_m",
                    "rotation_median_deg",
                    "rotation_max_deg",
                )
            ]
        )
    rows = np.array(rows)
    names = [
        "f2f t med",
        "f2f t max",
        "f2f r med",
        "f2f r max",
        "end t med",
        "end t max",
        "end r med",
        "end r max",
    ]
    lines = [f"{'over seeds':<14}" + "".join(f"{n:>11}" for n in names)]
    for label, values in (
        ("min", rows.min(0)),
        ("median", np.median(rows, 0)),
        ("max", rows.max(0)),
    ):
        lines.append(f"{label:<14}" + "".join(f"{v:>11.3f}" for v in values))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--drift", type=float, default=1.0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    config = SynthConfig(drift=args.drift)
    with tempfile.TemporaryDirectory() as scratch:
        out = args.out or Path(scratch)
        folder, seconds = time_synthesis(out, args.frames, args.seed, config)
        bare = time_bare_cast(args.frames, args.seed, config)
        print(
            f"synthesize {args.frames} frames ({config.rays_per_scan} rays a scan): {seconds:.2f} s, "
            f"{seconds / args.frames:.3f} s a frame (scene, scans, surface.npz and all)"
        )
        print(
            f"bare static ray cast of the same rays: {bare / args.frames:.3f} s a frame; "
            f"ratio {seconds / bare:.1f}"
        )
        print(f"surface.npz: {(folder / 'surface.npz').stat().st_size / 1e6:.1f} MB")
        print()
        print(format_summary(sequence_drift(folder)))
        print()
        print(
            "error of the written placement of scan i + offset relative to scan i "
            f"(Δ: mean displacement of its points within {GATE_CROP:g} m)"
        )
        print(offset_table(folder))
    print()
    print(seed_table(args.frames, args.seeds, config))


if __name__ == "__main__":
    main()
