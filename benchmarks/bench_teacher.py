"""Per-stage latency of the diffusion teacher: 20,000 points in, 20,000 out, one x0 step at t = 200.

    PYTHONPATH=. python benchmarks/bench_teacher.py [--config paper] [--repeats 5] [--threads N]

Runs the paper config (random weights: latency does not depend on them) on the CPU and, where
torch sees one, on CUDA; prints a table by stage (preparation, transfers, encoder, denoiser,
densification) and one JSON line. The reference printed beside it is the paper's RTX 4090 figure
(129 encoder + 70 denoiser + 10 densification, 209 ms a frame): another device, so the ratio says
how far this machine is from it, not whether the code is slower. A second, same-run comparison
times the kNN that the CPU path uses (KD-tree) against the chunked brute force that CUDA uses,
and checks the brute force under autocast (bf16 on the CPU; bf16 and fp16 on CUDA, where there is
one) against the KD-tree: the share of identical neighbour sets, which must be 1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from cdmodels.nn.knn import knn_brute_force, knn_kdtree
from cdmodels.teacher.model import StageTimer, Teacher, parameter_counts
from cdmodels.teacher.partial_scan import prepare_partial_scan
from cdmodels.teacher.scaffolds import scan_scaffold
from cdmodels.teacher.train import load_teacher_config

PAPER_MS = {"encoder": 129.0, "denoiser": 70.0, "densification": 10.0, "total": 209.0}
STAGES = ("preparation", "transfers", "encoder", "denoiser", "densification")
# The real KITTI scan 00/000000 of the sample that ships with the tests
# (tests/data/semantickitti-mini).
SAMPLE_SCAN = (
    Path(__file__).resolve().parents[1]
    / "tests"
    / "data"
    / "semantickitti-mini"
    / "sequences"
    / "00"
    / "velodyne"
    / "000000.bin"
)


def load_scan(path: str | None) -> tuple[np.ndarray, str]:
    """A raw scan (N, 4) and where it came from."""
    from gtrefine.datasets.semantickitti import read_scan

    for candidate in [Path(path)] if path else [SAMPLE_SCAN]:
        if candidate.is_file():
            return read_scan(candidate), str(candidate)
    rng = np.random.default_rng(0)  # no KITTI scan at hand: a synthetic ground, wall and clutter
    ground = np.c_[rng.uniform(-40, 40, (90000, 2)), rng.normal(-1.7, 0.03, 90000)]
    wall = np.c_[rng.uniform(-40, 40, 30000), np.full(30000, 9.0), rng.uniform(-1.7, 3.0, 30000)]
    return np.r_[ground, wall].astype(np.float32), "synthetic"


def time_device(
    teacher: Teacher,
    scan: np.ndarray,
    scaffold: np.ndarray,
    points: int,
    repeats: int,
    device: str,
    autocast: bool,
) -> dict[str, float]:
    teacher = teacher.to(device).eval()
    runs: list[dict[str, float]] = []
    for attempt in range(repeats + 1):  # the first run warms caches and kernels up and is dropped
        timer = StageTimer(device)
        with torch.autocast(device_type="cuda", dtype=torch.float16, enabled=autocast):
            teacher.complete(scan, scaffold, points=points, timer=timer)
        if attempt:
            runs.append(dict(timer.seconds))
    result = {stage: 1000 * statistics.median(run[stage] for run in runs) for stage in STAGES}
    result["total"] = 1000 * statistics.median(sum(run.values()) for run in runs)
    return result


def time_knn(points: torch.Tensor, k: int, repeats: int) -> dict[str, float]:
    timings = {}
    methods = [("kdtree", knn_kdtree, points), ("brute_force", knn_brute_force, points)]
    if torch.cuda.is_available():  # the path training takes on a GPU, under its autocast
        methods.append(("brute_force_cuda_fp16_autocast", knn_brute_force, points.cuda()))
    for name, method, where in methods:
        sync = torch.cuda.synchronize if where.device.type == "cuda" else (lambda: None)
        with torch.autocast(
            where.device.type, dtype=torch.float16, enabled=where.device.type == "cuda"
        ):
            method(where[:1000], where, k)
            seconds = []
            for _ in range(repeats):
                sync()
                start = time.perf_counter()
                method(where, where, k)
                sync()
                seconds.append(time.perf_counter() - start)
        timings[name] = 1000 * statistics.median(seconds)
    return timings


def knn_agreement(points: torch.Tensor, k: int) -> dict[str, float]:
    """Share of points whose brute-force neighbour set under autocast equals the KD-tree's (must be
    1)."""
    exact = knn_kdtree(points, points, k).sort(dim=1).values
    cases = [("cpu_bf16", "cpu", torch.bfloat16)]
    if torch.cuda.is_available():
        cases += [("cuda_bf16", "cuda", torch.bfloat16), ("cuda_fp16", "cuda", torch.float16)]
    shares = {}
    for name, device, dtype in cases:
        with torch.autocast(device, dtype=dtype):
            found = (
                knn_brute_force(points.to(device), points.to(device), k).cpu().sort(dim=1).values
            )
        shares[name] = float((found == exact).all(dim=1).float().mean())
    return shares


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="paper", help="preset or TOML file (default: paper)")
    parser.add_argument(
        "--scan",
        default=None,
        help="a KITTI .bin scan (default: the sample's scan 00/000000 in tests/data, else "
        "synthetic)",
    )
    parser.add_argument("--points", type=int, default=20000, help="points in (scaffold) and out")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's)"
    )
    parser.add_argument("--fp16", action="store_true", help="CUDA: fp16 autocast, as in training")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    config = load_teacher_config(args.config)
    torch.manual_seed(0)
    teacher = Teacher(config)
    raw, scan_source = load_scan(args.scan)
    start = time.perf_counter()
    scan = prepare_partial_scan(raw, None, config.scan)  # what `cdmodels complete` feeds the model
    filter_ms = 1000 * (time.perf_counter() - start)
    start = time.perf_counter()
    scaffold = scan_scaffold(scan, dataclasses.replace(config.scaffold, max_points=args.points))
    scaffold_ms = 1000 * (time.perf_counter() - start)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    counts = parameter_counts(config)

    results = {
        device: time_device(
            teacher,
            scan,
            scaffold,
            args.points,
            args.repeats,
            device,
            args.fp16 and device == "cuda",
        )
        for device in devices
    }
    knn_ms = time_knn(
        torch.from_numpy(scaffold), config.denoiser.neighbours, max(1, args.repeats // 2)
    )
    knn_same = knn_agreement(torch.from_numpy(scaffold), config.denoiser.neighbours)

    print(
        f"teacher latency, config {args.config}: denoiser {counts['denoiser']:,} / encoder "
        f"{counts['encoder']:,} parameters"
    )
    print(
        f"scan {scan_source} ({len(raw):,} points, {len(scan):,} within {config.scan.min_range:g} "
        ".. "
        f"{config.scan.max_range:g} m: {filter_ms:.1f} ms), scaffold 'scan' of {len(scaffold):,} "
        "points "
        f"({scaffold_ms:.1f} ms, CPU), {args.points:,} out, t = {config.diffusion.inference_t}, "
        f"{config.diffusion.inference_steps} step(s), median of {args.repeats}"
    )
    print(
        f"CPU: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; "
        "CUDA: "
        f"{torch.cuda.get_device_name(0) if torch.cuda.is_available() else 'none on this machine'}"
    )
    header = (
        f"{'stage':<15}"
        + "".join(f"{device + ' ms':>12}" for device in devices)
        + f"{'paper 4090 ms':>15}"
        + "".join(f"{device + '/paper':>12}" for device in devices)
    )
    print(header)
    print("-" * len(header))
    for stage in STAGES + ("total",):
        paper = PAPER_MS.get(stage)
        row = f"{stage:<15}" + "".join(f"{results[device][stage]:>12.1f}" for device in devices)
        row += f"{paper:>15.0f}" if paper else f"{'-':>15}"
        row += "".join(
            f"{results[device][stage] / paper:>12.1f}" if paper else f"{'-':>12}"
            for device in devices
        )
        print(row)
    print(
        f"kNN {len(scaffold):,} x {len(scaffold):,}, k = {config.denoiser.neighbours} on CPU: "
        f"KD-tree {knn_ms['kdtree']:.1f} ms, "
        f"chunked brute force {knn_ms['brute_force']:.1f} ms (brute / KD-tree = "
        f"{knn_ms['brute_force'] / knn_ms['kdtree']:.1f})"
        + (
            "; CUDA brute force under fp16 autocast "
            f"{knn_ms['brute_force_cuda_fp16_autocast']:.1f} ms"
            if "brute_force_cuda_fp16_autocast" in knn_ms
            else ""
        )
    )
    print(
        "brute-force neighbour sets equal to the KD-tree's under autocast: "
        + ", ".join(f"{name} {100 * share:.2f} %" for name, share in knn_same.items())
    )
    print(
        json.dumps(
            {
                "benchmark": "teacher_latency",
                "config": args.config,
                "scaffold": "scan",
                "points_in": len(scaffold),
                "points_out": args.points,
                "scan": scan_source,
                "scan_points": len(raw),
                "partial_scan_points": len(scan),
                "scan_filter_ms": filter_ms,
                "scaffold_ms": scaffold_ms,
                "threads": torch.get_num_threads(),
                "parameters": {"denoiser": counts["denoiser"], "encoder": counts["encoder"]},
                "ms": results,
                "paper_ms_rtx4090": PAPER_MS,
                "knn_ms": knn_ms,
                "knn_same_sets_as_kdtree": knn_same,
            }
        )
    )


if __name__ == "__main__":
    main()
