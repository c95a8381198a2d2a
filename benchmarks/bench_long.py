"""v3 at the length of a real sequence: the pose graph alone, and gtrefine poses on a long street.

    python benchmarks/bench_long.py graph [--nodes 4661] [--neighbors 5] [--solver sparse|dense]
    python benchmarks/bench_long.py poses --out DIR [--frames 4000] [--workers 2] [--window
    2000:2020]
                                          [--config SYNTH_TOML] [--seed 0] [--no-score]

``graph``: a chain of NODES poses along a curving drive with NEIGHBORS between-edges a node (each
the true relative motion times 3 mm / 0.01 deg noise, Open3D-like information matrices), every
pose but the anchor perturbed by 5 cm and 0.2 deg; prints wall time and peak RSS of the solve (run
in a fresh subprocess, so RSS is the solver's and Python's) and the largest error of a pose relative
to the one 17 scans before it (a window end), initial and optimised (the edge noise accumulates
over the 4.6 km chain, so absolute errors say little).

``poses``: synthesizes (once; reused when DIR/kitti holds it) a street of FRAMES reduced scans with
odometry-like drift and surface samples only around the anchor window, runs ``gtrefine poses
--workers W`` as a subprocess while sampling the RSS of its whole process tree every 0.1 s, and
prints wall time and peak RSS of each phase (registrations, optimisation, writing: from the
manifest's ``phases_s``), seconds a scan, the written drift of the street, the window pose error
of the written and refined poses over the anchor window, and (unless --no-score) the score of v1,
v3 and the oracle built on the anchors of the window. One JSON line at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

LONG_SYNTH = """# reduced scans, odometry-like drift (about 0.2 m over a 34-scan window, whatever the length)
beams = 32
upper_beams = 16
azimuth_steps = 900
drift = 0.5
drift_mode = "odometry"
surface_frames = "{window}"
"""


def chain(nodes: int, neighbors: int, seed: int = 0):
    from gtrefine.core.geometry import make_transform, rotation_from_rotvec
    from gtrefine.core.posegraph import Edge

    rng = np.random.default_rng(seed)
    truth, pose = [np.eye(4)], np.eye(4)
    for i in range(1, nodes):
        step = make_transform(
            rotation_from_rotvec([0.0005 * np.sin(i / 50), 0.0003, 0.01 * np.sin(i / 200)]),
            [1.0, 0.0, 0.01],
        )
        pose = pose @ step
        truth.append(pose)
    truth = np.array(truth)
    mixing = np.eye(6) + 0.1 * rng.normal(size=(6, 6))
    information = mixing @ np.diag([5e4] * 3 + [5e3] * 3) @ mixing.T
    edges = []
    for i in range(nodes):
        for j in range(i + 1, min(nodes, i + neighbors + 1)):
            noise = make_transform(
                rotation_from_rotvec(rng.normal(0, np.radians(0.01), 3)), rng.normal(0, 0.003, 3)
            )
            edges.append(Edge(i, j, np.linalg.inv(truth[j]) @ truth[i] @ noise, information))
    initial = np.array(
        [
            p
            @ make_transform(
                rotation_from_rotvec(rng.normal(0, np.radians(0.2), 3)), rng.normal(0, 0.05, 3)
            )
            for p in truth
        ]
    )
    initial[0] = truth[0]
    return truth, initial, edges


def graph_child(args: argparse.Namespace) -> None:
    from gtrefine.core.posegraph import optimize, optimize_dense

    truth, initial, edges = chain(args.nodes, args.neighbors)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    solve = optimize if args.solver == "sparse" else optimize_dense
    start = time.perf_counter()
    poses = solve(initial, edges, 0.6)
    wall = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    def window_end_error(estimate: np.ndarray, offset: int = 17) -> float:
        """Largest translation error (m) of a pose relative to the one ``offset`` scans earlier."""
        return max(
            float(
                np.linalg.norm(
                    (
                        np.linalg.inv(np.linalg.inv(estimate[i]) @ estimate[i + offset])
                        @ (np.linalg.inv(truth[i]) @ truth[i + offset])
                    )[:3, 3]
                )
            )
            for i in range(len(truth) - offset)
        )

    print(
        json.dumps(
            {
                "nodes": args.nodes,
                "edges": len(edges),
                "solver": args.solver,
                "wall_s": round(wall, 3),
                "peak_rss_mb": round(peak, 1),
                "rss_before_solve_mb": round(before, 1),
                "window_end_error_max_m": {
                    "initial": round(window_end_error(initial), 4),
                    "optimised": round(window_end_error(poses), 4),
                },
            }
        )
    )


def graph(args: argparse.Namespace) -> None:
    command = [
        sys.executable,
        __file__,
        "graph-child",
        "--nodes",
        str(args.nodes),
        "--neighbors",
        str(args.neighbors),
        "--solver",
        args.solver,
    ]
    result = subprocess.run(command, capture_output=True, text=True, check=True)
    print(result.stdout.strip())


class TreeSampler:
    """Peak RSS of a process and its children, sampled every ``period`` seconds."""

    def __init__(self, pid: int, period: float = 0.1):
        import psutil

        self.process, self.period, self.samples = psutil.Process(pid), period, []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self) -> None:
        import psutil

        while not self.stop.is_set():
            total = 0
            try:
                for p in [self.process, *self.process.children(recursive=True)]:
                    try:
                        total += p.memory_info().rss
                    except psutil.Error:
                        pass
            except psutil.Error:
                break
            self.samples.append((time.time(), total / 2**20))
            time.sleep(self.period)

    def peak(self, start: float, stop: float) -> float:
        values = [m for t, m in self.samples if start <= t <= stop]
        return round(max(values), 1) if values else float("nan")


def window_error(
    true_poses: np.ndarray, poses: np.ndarray, anchors: range, half: int = 17
) -> float:
    """Mean translation error (m) of the relative pose of every (anchor, scan) pair of the
    windows."""
    errors = []
    for a in anchors:
        for k in range(max(0, a - half), min(len(poses), a + half + 1)):
            truth = np.linalg.inv(true_poses[a]) @ true_poses[k]
            mine = np.linalg.inv(poses[a]) @ poses[k]
            errors.append(np.linalg.norm((np.linalg.inv(mine) @ truth)[:3, 3]))
    return float(np.mean(errors))


def gtrefine(*arguments: str) -> None:
    subprocess.run([sys.executable, "-m", "gtrefine.cli", *arguments], check=True)


def poses(args: argparse.Namespace) -> None:
    from gtrefine.datasets.semantickitti import Sequence
    from gtrefine.synth import sequence_drift

    out = Path(args.out)
    root = out / "kitti"
    start_w, stop_w = (int(v) for v in args.window.split(":"))
    surface = f"{max(0, start_w - 20)}:{stop_w + 20}"
    folder = root / "sequences" / "00"
    synth_seconds = None
    if not (folder / "synth.toml").is_file():
        config = Path(args.config) if args.config else out / "long_synth.toml"
        if not args.config:
            out.mkdir(parents=True, exist_ok=True)
            config.write_text(LONG_SYNTH.format(window=surface))
        started = time.time()
        gtrefine(
            "synth",
            str(root),
            "--seq",
            "00",
            "--scans",
            str(args.frames),
            "--seed",
            str(args.seed),
            "--config",
            str(config),
            "--threads",
            "1",
        )
        synth_seconds = round(time.time() - started, 1)
    drift = sequence_drift(folder)
    refined_out = out / f"gt_{args.workers}w"
    started = time.time()
    child = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "gtrefine.cli",
            "poses",
            "--root",
            str(root),
            "--seq",
            "00",
            "--out",
            str(refined_out),
            "--workers",
            str(args.workers),
            "--quiet",
        ]
    )
    sampler = TreeSampler(child.pid)
    child.wait()
    finished = time.time()
    sampler.stop.set()
    sampler.thread.join()
    if child.returncode != 0:
        raise SystemExit(f"gtrefine poses failed ({child.returncode})")
    manifest = json.loads((refined_out / "poses" / "00" / "poses_manifest.json").read_text())
    phases = manifest["graph"]["phases_s"]
    t_registered = started + phases["registrations"]
    t_optimised = t_registered + phases["optimisation"]
    sequence = Sequence(root, "00")
    true_poses = sequence.read_poses(folder / "poses_true.txt")
    refined = sequence.read_poses(refined_out / "poses" / "00" / "poses_refined.txt")
    anchors = range(start_w, stop_w)
    result = {
        "frames": len(sequence),
        "workers": args.workers,
        "cores": os.cpu_count(),
        "synth_s": synth_seconds,
        "points_per_scan": int(
            np.median(
                [
                    sequence.scan(i).shape[0]
                    for i in range(0, len(sequence), max(1, len(sequence) // 20))
                ]
            )
        ),
        "drift_window_end_m": {
            "median": round(drift["window_end"]["translation_median_m"], 3),
            "max": round(drift["window_end"]["translation_max_m"], 3),
        },
        "wall_s": round(finished - started, 1),
        "seconds_per_scan": round((finished - started) / len(sequence), 4),
        "phases_s": phases,
        "peak_rss_mb": {
            "all": sampler.peak(started, finished),
            "registrations": sampler.peak(started, t_registered),
            "optimisation": sampler.peak(t_registered, t_optimised),
            "writing": sampler.peak(t_optimised, finished),
        },
        "accepted": manifest["registrations"]["accepted"],
        "registrations": manifest["registrations"]["total"],
        "window": args.window,
        "window_pose_error_mm": {
            "written": round(1000 * window_error(true_poses, sequence.poses, anchors), 2),
            "refined": round(1000 * window_error(true_poses, refined, anchors), 2),
        },
    }
    if not args.no_score:
        for variant, extra in (
            ("v1", []),
            ("v3", []),
            (
                "oracle",
                ["--variant", "v1", "--name", "oracle", "--poses", str(folder / "poses_true.txt")],
            ),
        ):
            arguments = extra or ["--variant", variant]
            gtrefine(
                "build",
                "--root",
                str(root),
                "--seq",
                "00",
                "--out",
                str(refined_out),
                *arguments,
                "--frames",
                args.window,
                "--workers",
                str(args.workers),
                "--quiet",
            )
        scored = subprocess.run(
            [
                sys.executable,
                "-m",
                "gtrefine.cli",
                "score",
                str(refined_out),
                "--root",
                str(root),
                "--seq",
                "00",
                "--json",
            ],
            capture_output=True,
            text=True,
            check=True,
        )
        rows = json.loads(scored.stdout)
        result["score"] = rows
        print(
            subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "gtrefine.cli",
                    "score",
                    str(refined_out),
                    "--root",
                    str(root),
                    "--seq",
                    "00",
                ],
                capture_output=True,
                text=True,
            ).stdout
        )
    print(json.dumps(result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name in ("graph", "graph-child"):
        sub = commands.add_parser(name)
        sub.add_argument("--nodes", type=int, default=4661)
        sub.add_argument("--neighbors", type=int, default=5)
        sub.add_argument("--solver", choices=["sparse", "dense"], default="sparse")
    sub = commands.add_parser("poses")
    sub.add_argument("--out", required=True)
    sub.add_argument("--frames", type=int, default=4000)
    sub.add_argument("--workers", type=int, default=2)
    sub.add_argument("--window", default="2000:2020")
    sub.add_argument("--config", default=None)
    sub.add_argument("--seed", type=int, default=0)
    sub.add_argument("--no-score", action="store_true")
    args = parser.parse_args()
    {"graph": graph, "graph-child": graph_child, "poses": poses}[args.command](args)


if __name__ == "__main__":
    main()
