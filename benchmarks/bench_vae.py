"""Speed of the paper VAE (7.1 M parameters): inference latency and training step time.

    PYTHONPATH=. python benchmarks/bench_vae.py [--config pipelines/vae/paper.toml] [--repeats 5]
    [--steps 2]

CPU, always:
1. Inference, batch 1 (``VAE.reconstruct``: normalise, encode, posterior mean, decode, back to
   metres) of ``data.num_points`` input points, fp32 and under bf16 autocast. Reference in the same
   run: the model's forward FLOPs (torch's FLOP counter) against the GFLOP/s one large fp32 matmul
   reaches on this CPU, so the table shows what share of the machine's matmul speed the model uses.
2. One training step (forward, squared Chamfer + beta KL, backward, AdamW) at ``train.batch_size``.
   Reference: the Chamfer loss alone (forward + backward, same sizes), its share of the step.
GPU, when CUDA is available: the same figures on the GPU (bf16 autocast as in training, and fp32);
the paper reports 1.6 ms per frame on an RTX 4090.

Prints a table, then one JSON line with every figure.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable
from contextlib import nullcontext

import torch
from torch.utils.flop_counter import FlopCounterMode

from cdmodels.config import load_tables
from cdmodels.nn.chamfer import chamfer_loss
from cdmodels.vae.eval import device_name
from cdmodels.vae.model import VAE, normalize, vae_loss
from cdmodels.vae.train import SCHEMA

SEED = 0


def timed(fn: Callable[[], object], repeats: int, device: torch.device, warmup: int = 1) -> float:
    """Median seconds of ``fn`` over ``repeats`` runs after ``warmup`` runs (synchronised on
    CUDA)."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def autocast(device: torch.device, dtype: torch.dtype | None):
    return torch.autocast(device.type, dtype=dtype) if dtype is not None else nullcontext()


def street_points(batch: int, count: int, device: torch.device) -> torch.Tensor:
    """(B, N, 3) metres: a ground plane and two facades, 40 m x 30 m."""
    g = torch.Generator().manual_seed(SEED)
    points = torch.rand(batch, count, 3, generator=g) * torch.tensor(
        [40.0, 30.0, 0.05]
    ) - torch.tensor([20.0, 15.0, 1.7])
    facade = torch.rand(batch, count, generator=g) < 0.3
    points[..., 1] = torch.where(facade, torch.sign(points[..., 1]) * 12.0, points[..., 1])
    points[..., 2] = torch.where(
        facade, torch.rand(batch, count, generator=g) * 10.0 - 1.7, points[..., 2]
    )
    return points.to(device)


def matmul_gflops(device: torch.device, size: int = 2048) -> float:
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)
    seconds = timed(lambda: a @ b, 5, device)
    return 2 * size**3 / seconds / 1e9


def forward_flops(model: VAE, points: torch.Tensor) -> int:
    normalized, _ = normalize(points)
    with FlopCounterMode(
        display=False
    ) as counter:  # grad mode on: the counter's module hooks need it
        model.decode(model.encode(normalized)[0])
    return counter.get_total_flops()


def inference_figures(model: VAE, num_points: int, device: torch.device, repeats: int) -> dict:
    points = street_points(1, num_points, device)
    figures = {}
    with torch.inference_mode():
        for name, dtype in (("fp32", None), ("bf16", torch.bfloat16)):

            def run(dtype=dtype):
                with autocast(device, dtype):
                    model.reconstruct(points)

            figures[f"inference_ms_{name}"] = timed(run, repeats, device, warmup=2) * 1e3
    return figures


def training_figures(
    model: VAE,
    config,
    batch: int,
    num_points: int,
    device: torch.device,
    steps: int,
    dtype: torch.dtype | None,
) -> dict:
    points = street_points(batch, num_points, device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=1e-4)
    model.train()

    def step():
        normalized, _ = normalize(points)
        with autocast(device, dtype):
            pred, mu, logvar = model(normalized)
            loss, _ = vae_loss(config, pred, normalized, mu, logvar)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()

    pred = torch.rand(batch, config.decoder_points, 3, device=device, requires_grad=True)
    target = normalize(points)[0]

    def chamfer_only():
        chamfer_loss(pred, target).backward()

    step_s = timed(step, steps, device)
    chamfer_s = timed(chamfer_only, steps, device)
    model.eval()
    return {
        "train_step_s": step_s,
        "chamfer_fwd_bwd_s": chamfer_s,
        "chamfer_share": chamfer_s / step_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="pipelines/vae/paper.toml")
    parser.add_argument("--repeats", type=int, default=5, help="timed inference runs (median)")
    parser.add_argument("--steps", type=int, default=2, help="timed training steps (median)")
    args = parser.parse_args()

    tables = load_tables(SCHEMA, args.config)
    config, num_points, batch = (
        tables["model"],
        tables["data"].num_points,
        tables["train"].batch_size,
    )
    torch.manual_seed(SEED)
    model = VAE(config).eval()
    parameters = sum(p.numel() for p in model.parameters())
    cpu = torch.device("cpu")

    result = {
        "config": args.config,
        "parameters": parameters,
        "input_points": num_points,
        "decoded_points": config.decoder_points,
        "batch_size": batch,
        "torch": torch.__version__,
        "cpu": device_name(cpu),
        "machine": platform.machine(),
    }
    flops = forward_flops(model, street_points(1, num_points, cpu))
    result["forward_gflop"] = flops / 1e9
    result["cpu_matmul_gflops"] = matmul_gflops(cpu)
    result.update(
        {f"cpu_{k}": v for k, v in inference_figures(model, num_points, cpu, args.repeats).items()}
    )
    result["cpu_fp32_model_gflops"] = flops / (result["cpu_inference_ms_fp32"] / 1e3) / 1e9
    result["cpu_fp32_share_of_matmul"] = (
        result["cpu_fp32_model_gflops"] / result["cpu_matmul_gflops"]
    )
    result.update(
        {
            f"cpu_{k}": v
            for k, v in training_figures(
                model, config, batch, num_points, cpu, args.steps, None
            ).items()
        }
    )

    if torch.cuda.is_available():
        gpu = torch.device("cuda")
        model = model.to(gpu)
        result["gpu"] = device_name(gpu)
        result["gpu_matmul_gflops"] = matmul_gflops(gpu)
        result.update(
            {
                f"gpu_{k}": v
                for k, v in inference_figures(model, num_points, gpu, args.repeats * 4).items()
            }
        )
        result.update(
            {
                f"gpu_{k}": v
                for k, v in training_figures(
                    model, config, batch, num_points, gpu, args.steps * 5, torch.bfloat16
                ).items()
            }
        )
        result["gpu_peak_memory_gib"] = torch.cuda.max_memory_allocated(gpu) / 2**30
    else:
        result["gpu"] = None

    print(
        f"VAE {args.config}: {parameters:,} parameters, {num_points:,} input points, "
        f"{config.decoder_points:,} decoded, torch {torch.__version__}"
    )
    print(f"CPU: {result['cpu']}")
    print(f"| figure | CPU |{' GPU |' if result['gpu'] else ''}")
    print(f"|---|---:|{'---:|' if result['gpu'] else ''}")
    rows = [
        ("inference, batch 1, fp32 (ms/frame)", "inference_ms_fp32", "{:.1f}"),
        ("inference, batch 1, bf16 autocast (ms/frame)", "inference_ms_bf16", "{:.1f}"),
        (f"training step, batch {batch} (s)", "train_step_s", "{:.3f}"),
        ("  of which Chamfer loss fwd+bwd (s)", "chamfer_fwd_bwd_s", "{:.3f}"),
        ("  Chamfer share of the step", "chamfer_share", "{:.0%}"),
        ("reference: 2048^3 fp32 matmul (GFLOP/s)", "matmul_gflops", "{:.0f}"),
    ]
    for label, key, fmt in rows:
        line = f"| {label} | {fmt.format(result['cpu_' + key])} |"
        if result["gpu"]:
            line += f" {fmt.format(result['gpu_' + key])} |"
        print(line)
    print(
        f"forward {result['forward_gflop']:.2f} GFLOP a frame; fp32 CPU inference runs at "
        f"{result['cpu_fp32_model_gflops']:.1f} GFLOP/s, {result['cpu_fp32_share_of_matmul']:.0%} "
        "of the matmul reference; "
        "bf16/fp32 time ratio "
        f"{result['cpu_inference_ms_bf16'] / result['cpu_inference_ms_fp32']:.2f}"
    )
    if result["gpu"]:
        print(
            f"GPU: {result['gpu']} (training step under bf16 autocast); peak memory "
            f"{result['gpu_peak_memory_gib']:.2f} GiB; "
            f"the paper: 1.6 ms/frame on an RTX 4090"
        )
    else:
        print("GPU: CUDA is not available on this machine; the GPU section did not run")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
