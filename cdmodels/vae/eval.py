"""The paper's Table 1 for a VAE checkpoint: squared Chamfer in m^2 on frames of one sequence,
parameters, inference time per frame, decoded points and latent shape."""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cdmodels.config import tables_from_dict
from cdmodels.data import FrameIndex, frame_rng, sample_points, spread_frames
from cdmodels.evaluation.metrics import squared_chamfer
from cdmodels.train import build_from_checkpoint, code_version, load_checkpoint, resolve_device
from cdmodels.vae.model import VAE, denormalize, normalize
from cdmodels.vae.train import SCHEMA
from gtrefine.api import atomic_write_text

REFERENCES = ("input", "full")
WARMUP_PASSES = 3


def load_vae(ckpt: str | Path) -> tuple[VAE, dict[str, Any], dict[str, Any]]:
    """The model of a train-vae checkpoint (weights only), its config tables and the checkpoint state."""
    state = load_checkpoint(ckpt)
    if state.get("kind") != "vae":
        raise ValueError(f"{ckpt}: a {state.get('kind')!r} checkpoint, not a VAE (train-vae) checkpoint")
    tables = tables_from_dict(SCHEMA, state["config"], f"{ckpt} (config)")

    def make() -> VAE:
        model = VAE(tables["model"])
        model.load_state_dict(state["model"])
        return model

    return build_from_checkpoint(ckpt, state, make).eval(), tables, state


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    threads = torch.get_num_threads()
    return f"CPU {model}, {threads} thread{'' if threads == 1 else 's'}"


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def evaluate_vae(ckpt: str | Path, data: str | Path, sequence: str = "08", frames: int = 50, device: str = "auto",
                 reference: str = "input", variant: str | None = None, allow_partial: bool = False) -> dict[str, Any]:
    """Reconstructs ``frames`` frames of ``sequence`` one at a time and scores them in metres against the
    frame's ``input`` points (the ``data.num_points`` the model encoded) or the ``full`` built frame:

    - through the posterior mean (timed: normalise, encode, decode, back to metres; the Table 1 value);
    - through one latent sample, seeded by the frame number (the path the loss trains);
    - through the posterior mean of *another* frame (the one half the list away), placed with this
      frame's normalisation: a latent the decoder uses scores far worse here than with its own frame;
      about the same score means the decoder ignores its input (posterior collapse).

    Mean ± std are over frames (population std)."""
    if reference not in REFERENCES:
        raise ValueError(f"reference {reference!r}: choose one of {', '.join(REFERENCES)}")
    torch_device = resolve_device(device)
    model, tables, state = load_vae(ckpt)
    model.to(torch_device)
    data_config = tables["data"]
    variant = variant or data_config.variant
    index = FrameIndex(data, variant, (sequence,), split="eval", allow_partial=allow_partial)
    chosen = spread_frames(frames, len(index))

    chamfers, sampled_chamfers, latencies = [], [], []
    means, norms, refs = [], [], []
    with torch.inference_mode():
        for n, i in enumerate(chosen):
            _, frame = index.items[i]
            full = index.read(i)
            points = sample_points(full, data_config.num_points, frame_rng(data_config.seed, 0, sequence, frame))
            batch = torch.from_numpy(points).unsqueeze(0).to(torch_device)  # (1, N, 3)
            for _ in range(WARMUP_PASSES if n == 0 else 0):
                model.reconstruct(batch)
            _synchronize(torch_device)
            start = time.perf_counter()
            pred = model.reconstruct(batch)
            _synchronize(torch_device)
            latencies.append((time.perf_counter() - start) * 1e3)
            torch.manual_seed(frame)
            sampled = model.reconstruct(batch, sample=True)
            refs.append(points if reference == "input" else full)
            chamfers.append(squared_chamfer(pred[0].cpu().numpy(), refs[-1]))
            sampled_chamfers.append(squared_chamfer(sampled[0].cpu().numpy(), refs[-1]))
            normalized, norm = normalize(batch)
            means.append(model.encode(normalized)[0])
            norms.append(norm)
        count = len(chosen)
        swapped = [
            squared_chamfer(denormalize(model.decode(means[(k + count // 2) % count]).float(), norms[k])[0].cpu().numpy(),
                            refs[k])
            for k in range(count)
        ] if count > 1 else [float("nan")]

    config = tables["model"]
    return {
        "checkpoint": str(ckpt),
        "epoch": int(state["epoch"]),
        "step": int(state["step"]),
        "data": str(Path(data) / variant / sequence),
        "sequence": sequence,
        "frames": [int(index.items[i][1]) for i in chosen],
        "reference": reference,
        "input_points": data_config.num_points,
        "squared_cd_mean_m2": float(np.mean(chamfers)),
        "squared_cd_std_m2": float(np.std(chamfers)),
        "squared_cd_per_frame_m2": [float(c) for c in chamfers],
        "squared_cd_sampled_mean_m2": float(np.mean(sampled_chamfers)),
        "squared_cd_sampled_std_m2": float(np.std(sampled_chamfers)),
        "squared_cd_other_latent_mean_m2": float(np.mean(swapped)),
        "squared_cd_other_latent_std_m2": float(np.std(swapped)),
        "parameters": sum(p.numel() for p in model.parameters()),
        "inference_ms_per_frame": float(np.mean(latencies)),
        "inference_ms_median": float(np.median(latencies)),
        "device": device_name(torch_device),
        "decoded_points": config.decoder_points,
        "latent_shape": list(config.latent_shape),
        "code_version": code_version(),
    }


def table_markdown(result: dict[str, Any]) -> str:
    tokens, dims = result["latent_shape"]
    rows = [
        ("Squared Chamfer Distance (CD)", f"{result['squared_cd_mean_m2']:.4f} ± {result['squared_cd_std_m2']:.4f} m²"),
        ("Squared CD, sampled latent", f"{result['squared_cd_sampled_mean_m2']:.4f} ± {result['squared_cd_sampled_std_m2']:.4f} m²"),
        ("Squared CD, another frame's latent (collapse check)",
         f"{result['squared_cd_other_latent_mean_m2']:.4f} ± {result['squared_cd_other_latent_std_m2']:.4f} m²"),
        ("Parameters", f"{result['parameters']:,} ({result['parameters'] / 1e6:.1f} M)"),
        ("Inference time", f"{result['inference_ms_per_frame']:.1f} ms/frame ({result['device']}, batch 1, fp32)"),
        ("Decoded points", f"{result['decoded_points']:,}"),
        ("Latent tokens", f"{tokens} × {dims}-d ({tokens * dims:,}-d total)"),
    ]
    lines = [
        f"VAE on {result['data']} ({len(result['frames'])} frames, reference: {result['reference']} points, "
        f"{result['input_points']:,} input points), checkpoint {result['checkpoint']} (after {result['epoch']} epochs, "
        f"step {result['step']})",
        "",
        "| Metric | Value |",
        "|---|---|",
        *(f"| {name} | {value} |" for name, value in rows),
    ]
    return "\n".join(lines) + "\n"


def write_json(path: str | Path, result: dict[str, Any]) -> None:
    atomic_write_text(path, json.dumps(result, indent=2) + "\n")
