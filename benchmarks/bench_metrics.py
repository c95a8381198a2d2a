"""Speed and memory of the Chamfer metrics, each against a simple reference in the same run.

    PYTHONPATH=. python benchmarks/bench_metrics.py [--repeats 3]

1. Squared CD of 20,000 predicted vs 180,000 reference points: metrics.squared_chamfer (KD-tree)
   against a chunked brute-force torch reference (float64, every pair), their ratio and the
   relative difference of the two values.
2. chamfer.chamfer_loss forward + backward on 8,000 x 20,000 points on CPU, against dense
   autograd on the full torch.cdist matrix. Peak memory is measured in a fresh subprocess per
   variant: tracemalloc does not see torch's allocator, and getrusage's ru_maxrss does not work
   there either, because Linux carries the parent's high-water mark into a child across
   fork/exec (this script's parent holds the large brute-force blocks). The child resets its
   own high-water mark (/proc/self/clear_refs), and the figure is the growth of the peak
   resident set (VmHWM) over the resident set right before the call (torch imported, inputs
   built): everything the forward, the saved tensors and the backward hold at their worst moment.

Prints a table, then one JSON line with every figure.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np
import torch

from cdmodels.evaluation.metrics import squared_chamfer
from cdmodels.nn.chamfer import chamfer_loss

SEED = 0


def street(rng: np.random.Generator, count: int) -> np.ndarray:
    """Points on LiDAR-like surfaces over 100 m x 100 m: a ground plane (70 %) and two facades along
    x."""
    ground = count * 7 // 10
    points = rng.uniform([-50, -50, -1.75], [50, 50, -1.70], size=(count, 3))
    facade = points[ground:]
    facade[:, 1] = np.where(rng.random(len(facade)) < 0.5, -12.0, 12.0) + rng.normal(
        scale=0.02, size=len(facade)
    )
    facade[:, 2] = rng.uniform(-1.7, 8.0, size=len(facade))
    return points


def metric_clouds(num_pred: int = 20_000, num_ref: int = 180_000) -> tuple[np.ndarray, np.ndarray]:
    """A dense reference street and a sparser prediction of the same surfaces, 5 cm noise."""
    rng = np.random.default_rng(SEED)
    ref = street(rng, num_ref)
    pred = street(rng, num_pred) + rng.normal(scale=0.05, size=(num_pred, 3))
    return pred.astype(np.float32), ref.astype(np.float32)


def brute_force_squared_chamfer(pred: np.ndarray, ref: np.ndarray, chunk: int = 128) -> float:
    """Every pair in float64, pred rows in chunks; each chunk gives pred -> ref row minima and ref
    -> pred column minima."""
    pred_t = torch.from_numpy(pred.astype(np.float64))
    ref_t = torch.from_numpy(ref.astype(np.float64))
    ref_to_pred = torch.full((len(ref),), float("inf"), dtype=torch.float64)
    pred_to_ref = []
    for start in range(0, len(pred), chunk):
        squared = torch.cdist(
            pred_t[start : start + chunk], ref_t, compute_mode="donot_use_mm_for_euclid_dist"
        ).square_()
        pred_to_ref.append(squared.min(dim=1).values)
        ref_to_pred = torch.minimum(ref_to_pred, squared.min(dim=0).values)
    return 0.5 * (ref_to_pred.mean().item() + torch.cat(pred_to_ref).mean().item())


def best_time(function, repeats: int) -> tuple[float, object]:
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return min(times), result


def loss_inputs() -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(SEED)
    pred = (torch.rand(1, 8_000, 3, generator=generator) - 0.5) * torch.tensor([100.0, 100.0, 6.0])
    target = (torch.rand(1, 20_000, 3, generator=generator) - 0.5) * torch.tensor(
        [100.0, 100.0, 6.0]
    )
    return pred, target


def dense_chamfer(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    squared = torch.cdist(pred, target).square()  # (B, N, M), kept by autograd for backward
    return (0.5 * (squared.min(dim=1).values.mean(-1) + squared.min(dim=2).values.mean(-1))).mean()


def _status_mib(field: str) -> float:
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"/proc/self/status has no {field}; the memory figures need Linux")


def measure_loss(variant: str, repeats: int) -> dict[str, float]:
    """Runs in its own process: fastest forward + backward and the peak RSS growth of one call."""
    pred, target = loss_inputs()
    loss_function = chamfer_loss if variant == "chunked" else dense_chamfer

    def forward_backward() -> float:
        p, t = pred.clone().requires_grad_(), target.clone().requires_grad_()
        loss = loss_function(p, t)
        loss.backward()
        return loss.item()

    with open("/proc/self/clear_refs", "w") as handle:
        handle.write("5")  # resets the peak (VmHWM) to the current resident set
    before = _status_mib("VmRSS")
    start = time.perf_counter()
    value = forward_backward()
    first = time.perf_counter() - start
    peak = _status_mib("VmHWM")
    seconds = best_time(forward_backward, repeats - 1)[0] if repeats > 1 else first
    return {
        "seconds": min(first, seconds),
        "peak_growth_mib": peak - before,
        "peak_rss_mib": peak,
        "loss": value,
    }


def loss_in_subprocess(variant: str, repeats: int) -> dict[str, float]:
    command = [sys.executable, __file__, "--measure-loss", variant, "--repeats", str(repeats)]
    output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
    return json.loads(output.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="timed runs of each fast variant (the fastest is kept)",
    )
    parser.add_argument("--measure-loss", choices=["chunked", "dense"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure_loss:
        print(json.dumps(measure_loss(args.measure_loss, args.repeats)))
        return

    pred, ref = metric_clouds()
    kd_seconds, kd_value = best_time(lambda: squared_chamfer(pred, ref), args.repeats)
    brute_seconds, brute_value = best_time(lambda: brute_force_squared_chamfer(pred, ref), 1)
    chunked = loss_in_subprocess("chunked", args.repeats)
    dense = loss_in_subprocess("dense", 1)

    figures = {
        "cpu_threads": torch.get_num_threads(),
        "cd_points": [len(pred), len(ref)],
        "cd_kdtree_s": kd_seconds,
        "cd_bruteforce_torch_s": brute_seconds,
        "cd_speedup": brute_seconds / kd_seconds,
        "cd_value_m2": kd_value,
        "cd_relative_difference": abs(kd_value - brute_value) / brute_value,
        "loss_points": [8_000, 20_000],
        "loss_fwd_bwd_s": chunked["seconds"],
        "loss_peak_growth_mib": chunked["peak_growth_mib"],
        "loss_peak_rss_mib": chunked["peak_rss_mib"],
        "dense_fwd_bwd_s": dense["seconds"],
        "dense_peak_growth_mib": dense["peak_growth_mib"],
        "dense_peak_rss_mib": dense["peak_rss_mib"],
        "loss_relative_difference": abs(chunked["loss"] - dense["loss"]) / dense["loss"],
    }
    rows = [
        ("squared CD 20k vs 180k, KD-tree", f"{kd_seconds:.3f} s", f"{kd_value:.6g} m²"),
        (
            "squared CD 20k vs 180k, brute-force torch",
            f"{brute_seconds:.3f} s",
            f"{brute_value:.6g} m²",
        ),
        (
            "  ratio brute-force / KD-tree",
            f"{figures['cd_speedup']:.1f}x",
            f"rel. diff {figures['cd_relative_difference']:.1e}",
        ),
        (
            "loss fwd+bwd 8k x 20k, chunked",
            f"{chunked['seconds']:.3f} s",
            f"peak +{chunked['peak_growth_mib']:.0f} MiB",
        ),
        (
            "loss fwd+bwd 8k x 20k, dense cdist",
            f"{dense['seconds']:.3f} s",
            f"peak +{dense['peak_growth_mib']:.0f} MiB",
        ),
        (
            "  ratio dense / chunked",
            f"{dense['seconds'] / chunked['seconds']:.2f}x",
            f"memory {dense['peak_growth_mib'] / max(chunked['peak_growth_mib'], 1e-9):.1f}x",
        ),
    ]
    print(f"CPU threads: {figures['cpu_threads']}")
    for name, time_text, extra in rows:
        print(f"{name:<44} {time_text:>10}   {extra}")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
