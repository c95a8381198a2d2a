"""Peak memory of ``gtrefine map`` against sequence length, beside the plain open3d version.

    PYTHONPATH=. python benchmarks/bench_map.py [--lengths 250,500,1000] [--plain 125,250,500]
        [--points 124000]

Each run is a fresh process fed synthetic full-size scans (``--points`` rays a scan of a 64-ring
LiDAR cast at a street fixed in the world: ground and building fronts, 80 m range) driven 1 m a
scan, so the map grows with length as a real one does. ``gtrefine map``'s accumulation
(``StaticMapBuild.accumulate``: LiDiff's filters, the tiled first-point voxel sets, the map
streamed to disk) is measured at each of ``--lengths``; the plain version a user would write
(every placed scan kept in a list, concatenated, ``open3d`` ``voxel_down_sample`` at 0.1 m) at each
of ``--plain``. Printed: peak resident memory (MiB, ``ru_maxrss``), seconds a scan, map points,
and the plain version's peak extrapolated linearly to 4,661 scans.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

SEQUENCE_08 = 4661


def street_pose(index: int) -> np.ndarray:
    """LiDAR pose of scan ``index``: 1 m a scan along x, weaving 2 m across the street."""
    pose = np.eye(4)
    pose[:3, 3] = [float(index), 2.0 * np.sin(index / 200.0), 0.0]
    return pose


def ray_directions(points: int) -> np.ndarray:
    """(points, 3) unit rays of a 64-ring spinning LiDAR, elevations -25..+3 degrees."""
    rings = 64
    elevation = np.deg2rad(np.linspace(-25.0, 3.0, rings))[:, None]
    azimuth = np.linspace(0, 2 * np.pi, points // rings, endpoint=False)[None, :]
    directions = np.stack(
        np.broadcast_arrays(
            np.cos(elevation) * np.cos(azimuth),
            np.cos(elevation) * np.sin(azimuth),
            np.sin(elevation),
        ),
        -1,
    )
    return directions.reshape(-1, 3)


def synthetic_scan(index: int, points: int) -> np.ndarray:
    """(K, 4) float32 x, y, z, remission in the sensor frame: rays cast at a street fixed in the
    world (ground 1.73 m below the sensor, building fronts at y = +-12 m up to 10 m, 80 m range),
    2 cm of noise; consecutive scans see the same surfaces, so the map grows as a real one."""
    rng = np.random.default_rng(index)
    rays = ray_directions(points)
    sensor_y = street_pose(index)[1, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        to_ground = np.where(rays[:, 2] < 0, -1.73 / rays[:, 2], np.inf)
        wall_y = np.where(rays[:, 1] > 0, 12.0 - sensor_y, -12.0 - sensor_y)
        to_wall = np.where(rays[:, 1] != 0, wall_y / rays[:, 1], np.inf)
    wall_height = rays[:, 2] * to_wall
    to_wall = np.where(wall_height < 10.0 - 1.73, to_wall, np.inf)
    distance = np.minimum(to_ground, to_wall)
    hit = distance < 80.0
    xyz = rays[hit] * (distance[hit] + rng.normal(0, 0.02, int(hit.sum())))[:, None]
    return np.concatenate([xyz, rng.random((len(xyz), 1))], axis=1).astype(np.float32)


class SyntheticSequence:
    """What ``StaticMapBuild.accumulate`` reads of a ``LidarSequence``: scans, LiDAR poses."""

    def __init__(self, length: int, points: int):
        self.name = "bench"
        self.length, self.points = length, points
        self.poses = np.stack([street_pose(i) for i in range(length)])
        self.has_labels = False

    def __len__(self) -> int:
        return self.length

    def scan(self, index: int) -> np.ndarray:
        return synthetic_scan(index, self.points)

    def labels(self, index: int, num_points: int) -> None:
        return None


def run_ours(length: int, points: int) -> dict:
    from gtrefine.core.static_map import one_torch_thread
    from gtrefine.io.static_map_files import MapStream
    from gtrefine.pipeline.options import RunOptions
    from gtrefine.pipeline.static_map import StaticMapBuild

    with tempfile.TemporaryDirectory() as tmp:
        build = StaticMapBuild("v1", RunOptions(root=tmp, seq="bench", out=tmp, progress=False))
        build.folder.mkdir(parents=True)
        stream = MapStream(build.folder)
        started = time.perf_counter()
        with one_torch_thread():
            build.accumulate(SyntheticSequence(length, points), stream)
        wall = time.perf_counter() - started
        return {"points": stream.points, "wall_s": wall, "reloads": build.reloads}


def run_plain(length: int, points: int) -> dict:
    import open3d as o3d

    sequence = SyntheticSequence(length, points)
    started = time.perf_counter()
    placed = []
    for index in range(length):
        scan = sequence.scan(index)
        scan = scan[np.linalg.norm(scan, axis=1) > 3.5]
        placed.append(
            scan[:, :3] @ sequence.poses[index][:3, :3].T.astype(np.float32)
            + sequence.poses[index][:3, 3].astype(np.float32)
        )
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(placed)))
    down = cloud.voxel_down_sample(0.1)
    return {"points": len(down.points), "wall_s": time.perf_counter() - started}


def child(kind: str, length: int, points: int) -> None:
    result = (run_ours if kind == "ours" else run_plain)(length, points)
    result["peak_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(result))


def measure(kind: str, length: int, points: int) -> dict:
    command = [
        sys.executable,
        __file__,
        "--child",
        kind,
        "--length",
        str(length),
        "--points",
        str(points),
    ]
    output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", default="250,500,1000")
    parser.add_argument("--plain", default="125,250,500")
    parser.add_argument("--points", type=int, default=124_000)
    parser.add_argument("--child", choices=["ours", "plain"])
    parser.add_argument("--length", type=int)
    args = parser.parse_args()
    if args.child:
        child(args.child, args.length, args.points)
        return
    print(f"{'version':<28} {'scans':>6} {'peak MiB':>9} {'s/scan':>7} {'map points':>12}")
    plain_rows = []
    for kind, lengths in (("plain", args.plain), ("ours", args.lengths)):
        for length in (int(v) for v in lengths.split(",") if v):
            row = measure(kind, length, args.points)
            name = "gtrefine map (tiled)" if kind == "ours" else "plain list + open3d voxel"
            print(
                f"{name:<28} {length:>6} {row['peak_mib']:>9.0f} {row['wall_s'] / length:>7.3f} "
                f"{row['points']:>12,}",
                flush=True,
            )
            if kind == "plain":
                plain_rows.append((length, row["peak_mib"]))
    if len(plain_rows) >= 2:
        (l0, m0), (l1, m1) = plain_rows[0], plain_rows[-1]
        slope = (m1 - m0) / (l1 - l0)
        print(
            f"plain version extrapolated to {SEQUENCE_08} scans: "
            f"{m1 + slope * (SEQUENCE_08 - l1):,.0f} MiB "
            f"({slope:.1f} MiB a scan)"
        )


if __name__ == "__main__":
    main()
