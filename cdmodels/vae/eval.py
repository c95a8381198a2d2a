"""The paper's Table 1 for a VAE checkpoint: squared Chamfer in m^2 on frames of one sequence,
parameters, inference time per frame, decoded points and latent shape."""

from __future__ import annotations

import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cdmodels.config import tables_from_dict
from cdmodels.data import FrameIndex, frame_rng, sample_points, spread_frames
from cdmodels.errors import CheckpointError, ConfigError
from cdmodels.evaluation.metrics import squared_chamfer
from cdmodels.train import build_from_checkpoint, code_version, load_checkpoint, resolve_device
from cdmodels.vae.model import VAE, denormalize
from cdmodels.vae.train import SCHEMA
from gtrefine.api import atomic_write_json

REFERENCES = ("input", "full")
WARMUP_PASSES = 3
# The collapse check: the own latent's squared CD at most this share of another frame's latent's.
OWN_OVER_OTHER = 0.5


def load_vae(ckpt: str | Path) -> tuple[VAE, dict[str, Any], dict[str, Any]]:
    """The model of a train-vae checkpoint (weights only), its config tables and the checkpoint
    state."""
    state = load_checkpoint(ckpt)
    if state.get("kind") != "vae":
        raise CheckpointError(
            f"{ckpt}: a {state.get('kind')!r} checkpoint, not a VAE (train-vae) checkpoint"
        )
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


def derangement(count: int, seed: int = 0) -> np.ndarray:
    """A seeded permutation of ``range(count)`` that moves every index (count >= 2)."""
    rng = np.random.default_rng(seed)
    while True:
        order = rng.permutation(count)
        if not (order == np.arange(count)).any():
            return order


def latent_scores(
    model: Any, batches: list[torch.Tensor], refs: list[np.ndarray]
) -> dict[str, list[float]]:
    """Squared CD (m^2) of each frame (``batches[k]``: (1, N, 3) metres) against ``refs[k]``
    when the decoder is given the frame's own posterior mean (``own``), the posterior mean of
    another frame (``other``: the frame half the list away, the farthest along the street;
    ``other_random``: a seeded derangement over all the frames, near ones included; NaN with a
    single frame) and the zero latent, the prior's mean (``zero``: the one cloud the decoder
    gives whatever it is told), each placed with the frame's own normalisation (the identity under
    ``sensor_radius``: the other frame's cloud where it lies about the sensor). ``model`` needs
    ``normalize``, and ``encode`` and ``decode`` on normalised clouds."""
    with torch.inference_mode():
        normalized = [model.normalize(batch) for batch in batches]
        means = [model.encode(points)[0] for points, _ in normalized]

        def score(k: int, z: torch.Tensor) -> float:
            cloud = denormalize(model.decode(z).float(), normalized[k][1])[0].cpu().numpy()
            return squared_chamfer(cloud, refs[k])

        count = len(batches)
        if count < 2:
            other = other_random = [float("nan")]
        else:
            shuffled = derangement(count)
            other = [score(k, means[(k + count // 2) % count]) for k in range(count)]
            other_random = [score(k, means[shuffled[k]]) for k in range(count)]
        return {
            "own": [score(k, means[k]) for k in range(count)],
            "other": other,
            "other_random": other_random,
            "zero": [score(k, torch.zeros_like(means[k])) for k in range(count)],
        }


def collapse_check(own: list[float], other: list[float], zero: list[float]) -> dict[str, Any]:
    """Whether the decoder uses its latent: the frames' mean squared CD through their own posterior
    mean is at most ``OWN_OVER_OTHER`` of that with another frame's latent, and below the decoder's
    output for the zero latent. A decoder that ignores its latent scores the same all three ways."""
    own_m2, other_m2, zero_m2 = (float(np.mean(values)) for values in (own, other, zero))
    ratio = own_m2 / other_m2 if other_m2 > 0 else float("nan")
    passed = bool(ratio <= OWN_OVER_OTHER and own_m2 < zero_m2)
    return {
        "passed": passed,
        "own_over_other": ratio,
        "own_over_zero": own_m2 / zero_m2 if zero_m2 > 0 else float("nan"),
        "rule": f"own latent <= {OWN_OVER_OTHER:g} x another frame's latent, and < zero latent",
    }


def _score_frames(
    model: VAE,
    index: FrameIndex,
    chosen: np.ndarray,
    data_config: Any,
    sequence: str,
    reference: str,
    torch_device: torch.device,
) -> tuple[list, ...]:
    """Per chosen frame: squared CD through the posterior mean and through a sampled latent, the
    timed reconstruction's milliseconds, and the frame's reference and input batch (for
    ``latent_scores``; see ``evaluate_vae``)."""
    chamfers, sampled_chamfers, latencies, refs, batches = [], [], [], [], []
    with torch.inference_mode():
        for n, i in enumerate(chosen):
            _, frame = index.items[i]
            full = index.read(i)
            points = sample_points(
                full, data_config.num_points, frame_rng(data_config.seed, 0, sequence, frame)
            )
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
            batches.append(batch)
    return chamfers, sampled_chamfers, latencies, refs, batches


def _chamfer_fields(
    chamfers: list[float], sampled_chamfers: list[float], scores: dict[str, list[float]]
) -> dict[str, Any]:
    """The squared-CD fields of a result (own mean latent, a sample, another frame's two ways,
    zero) and the collapse check they make (on the frame half the list away)."""
    swapped, zero, shuffled = scores["other"], scores["zero"], scores["other_random"]
    return {
        "squared_cd_mean_m2": float(np.mean(chamfers)),
        "squared_cd_std_m2": float(np.std(chamfers)),
        "squared_cd_per_frame_m2": [float(c) for c in chamfers],
        "squared_cd_sampled_mean_m2": float(np.mean(sampled_chamfers)),
        "squared_cd_sampled_std_m2": float(np.std(sampled_chamfers)),
        "squared_cd_other_latent_mean_m2": float(np.mean(swapped)),
        "squared_cd_other_latent_std_m2": float(np.std(swapped)),
        "squared_cd_other_random_latent_mean_m2": float(np.mean(shuffled)),
        "squared_cd_other_random_latent_std_m2": float(np.std(shuffled)),
        "own_over_other_random": float(np.mean(chamfers) / np.mean(shuffled)),
        "squared_cd_zero_latent_mean_m2": float(np.mean(zero)),
        "squared_cd_zero_latent_std_m2": float(np.std(zero)),
        "collapse_check": collapse_check(chamfers, swapped, zero),
    }


def _trained_on(data_config: Any) -> dict[str, Any]:
    """What the checkpoint was trained and validated on."""
    return {
        "variant": data_config.variant,
        "sequences": list(data_config.train_sequences),
        "validated_on": list(data_config.val_sequences),
    }


def evaluate_vae(
    ckpt: str | Path,
    data: str | Path,
    sequence: str = "08",
    frames: int = 50,
    device: str = "auto",
    reference: str = "input",
    variant: str | None = None,
    allow_partial: bool = False,
) -> dict[str, Any]:
    """Reconstructs ``frames`` frames of ``sequence`` one at a time and scores them in metres
    against the frame's ``input`` points (the ``data.num_points`` the model encoded) or the
    ``full`` built frame:

    - through the posterior mean (timed: normalise, encode, decode, back to metres; the Table 1
      value);
    - through one latent sample, seeded by the frame number (the path the loss trains);
    - through the posterior mean of *another* frame (the one half the list away), placed with this
      frame's normalisation: a latent the decoder uses scores far worse here than with its own
      frame; about the same score means the decoder ignores its input (posterior collapse).

    Mean ± std are over frames (population std)."""
    if reference not in REFERENCES:
        raise ConfigError(f"reference {reference!r}: choose one of {', '.join(REFERENCES)}")
    torch_device = resolve_device(device)
    model, tables, state = load_vae(ckpt)
    model.to(torch_device)
    data_config = tables["data"]
    variant = variant or data_config.variant
    index = FrameIndex(data, variant, (sequence,), split="eval", allow_partial=allow_partial)
    chosen = spread_frames(frames, len(index))

    chamfers, sampled_chamfers, latencies, refs, batches = _score_frames(
        model, index, chosen, data_config, sequence, reference, torch_device
    )
    scores = latent_scores(model, batches, refs)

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
        **_chamfer_fields(chamfers, sampled_chamfers, scores),
        "trained_on": _trained_on(data_config),
        "held_out": sequence not in data_config.train_sequences,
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
    check = result["collapse_check"]
    trained = result["trained_on"]
    rows = [
        (
            "Squared Chamfer Distance (CD)",
            f"{result['squared_cd_mean_m2']:.4f} ± {result['squared_cd_std_m2']:.4f} m²",
        ),
        (
            "Squared CD, sampled latent",
            f"{result['squared_cd_sampled_mean_m2']:.4f} ± "
            f"{result['squared_cd_sampled_std_m2']:.4f} m²",
        ),
        (
            "Squared CD, another frame's latent (collapse check)",
            f"{result['squared_cd_other_latent_mean_m2']:.4f} ± "
            f"{result['squared_cd_other_latent_std_m2']:.4f} m²",
        ),
        (
            "Squared CD, a random other frame's latent (seeded derangement)",
            f"{result['squared_cd_other_random_latent_mean_m2']:.4f} ± "
            f"{result['squared_cd_other_random_latent_std_m2']:.4f} m² "
            f"(own / this {result['own_over_other_random']:.2f})",
        ),
        (
            "Squared CD, zero latent (the decoder's one cloud)",
            f"{result['squared_cd_zero_latent_mean_m2']:.4f} ± "
            f"{result['squared_cd_zero_latent_std_m2']:.4f} m²",
        ),
        (
            "Collapse check",
            f"{'passed' if check['passed'] else 'FAILED'}: "
            f"own / other {check['own_over_other']:.2f}, "
            f"own / zero {check['own_over_zero']:.2f} ({check['rule']})",
        ),
        ("Parameters", f"{result['parameters']:,} ({result['parameters'] / 1e6:.1f} M)"),
        (
            "Inference time",
            f"{result['inference_ms_per_frame']:.1f} ms/frame ({result['device']}, batch 1, fp32)",
        ),
        ("Decoded points", f"{result['decoded_points']:,}"),
        ("Latent tokens", f"{tokens} × {dims}-d ({tokens * dims:,}-d total)"),
    ]
    lines = [
        f"VAE on {result['data']} ({len(result['frames'])} frames, reference: "
        f"{result['reference']} points, "
        f"{result['input_points']:,} input points), checkpoint {result['checkpoint']} (after "
        f"{result['epoch']} epochs, "
        f"step {result['step']})",
        f"Trained on {trained['variant']} sequences {', '.join(trained['sequences'])}; "
        f"evaluated on sequence {result['sequence']} "
        f"({'held out: not a training sequence' if result['held_out'] else 'a TRAINING sequence'})",
        "",
        "| Metric | Value |",
        "|---|---|",
        *(f"| {name} | {value} |" for name, value in rows),
    ]
    return "\n".join(lines) + "\n"


def write_json(path: str | Path, result: dict[str, Any]) -> None:
    atomic_write_json(path, result)
