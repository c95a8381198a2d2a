"""The diffusion teacher: conditioning encoder + point U-Net denoiser under a cosine schedule.

Interfaces take and give coordinates in metres in the anchor's LiDAR frame. Inside, the
diffusion runs on ``metres / diffusion.data_scale`` (1.0 by default: on metres) and the result is
multiplied back. Training (``forward``): eps-prediction with MSE on a batch of frames, each noised
from its scaffold. Inference: the scaffold noised to t = 200, x0 from one prediction (or K DDIM
steps), then kNN densification.

``TeacherConfig`` holds the model's tables ``[model]``, ``[scan]``, ``[encoder]``, ``[denoiser]``,
``[diffusion]`` and ``[scaffold]``; presets ``paper``, ``demo`` and ``small`` (for tests). A run's
TOML adds ``[data]``, ``[train]`` and ``[init]`` (``cdmodels/teacher/train.py``); every file is
read by ``cdmodels/config.py``.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
from torch import nn

from cdmodels.errors import ConfigError
from cdmodels.nn.chamfer import chamfer_loss
from cdmodels.teacher.denoiser import DenoiserConfig, PointUNet
from cdmodels.teacher.diffusion import CosineSchedule, DiffusionConfig
from cdmodels.teacher.encoders import BuiltinEncoder, EncoderConfig, build_encoder, subsample_scan
from cdmodels.teacher.partial_scan import ScanConfig
from cdmodels.teacher.scaffolds import ScaffoldConfig, densify


@dataclass(frozen=True)
class ModelConfig:
    output_points: int = 20000  # points of a completion, after densification
    densify_neighbours: int = 8
    seed: int = 0  # of the inference noise and the densification

    def __post_init__(self) -> None:
        if self.output_points < 1 or self.densify_neighbours < 1:
            raise ConfigError("output_points and densify_neighbours must be >= 1")


@dataclass(frozen=True)
class TeacherConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    scaffold: ScaffoldConfig = field(default_factory=ScaffoldConfig)

    @staticmethod
    def preset(name: str) -> TeacherConfig:
        if name not in PRESETS:
            raise ConfigError(
                f"teacher preset {name!r}: choose one of {', '.join(PRESETS)} or give a TOML file"
            )
        return PRESETS[name]

    @staticmethod
    def from_tables(tables: dict[str, Any]) -> TeacherConfig:
        """The model part of a run's tables (the others, [data], [train], ..., are ignored)."""
        return TeacherConfig(**{f.name: tables[f.name] for f in fields(TeacherConfig)})

    def tables(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


# The model's TOML tables and their dataclasses, for cdmodels.config.
MODEL_SCHEMA: dict[str, type] = {
    "model": ModelConfig,
    "scan": ScanConfig,
    "encoder": EncoderConfig,
    "denoiser": DenoiserConfig,
    "diffusion": DiffusionConfig,
    "scaffold": ScaffoldConfig,
}


PRESETS: dict[str, TeacherConfig] = {
    # The paper's model: a 9.0 M parameter denoiser, 20,000 points in and out.
    "paper": TeacherConfig(),
    # Trains on a CPU in minutes on the synthetic shards: a few thousand points a frame.
    "demo": TeacherConfig(
        model=ModelConfig(output_points=4000),
        encoder=EncoderConfig(
            channels=(32, 64),
            depths=(1, 1),
            heads=(2, 4),
            decoder_depths=(1,),
            strides=(4,),
            patch_size=64,
            neighbours=8,
            max_points=4000,
        ),
        denoiser=DenoiserConfig(
            channels=(32, 64),
            bottleneck=128,
            depths=(1, 1),
            decoder_depths=(1, 1),
            heads=(2, 4),
            bottleneck_heads=4,
            neighbours=8,
            time_dim=64,
            mlp_ratio=2,
        ),
        scaffold=ScaffoldConfig(max_points=4000),
    ),
    # For tests: seconds on a CPU with a few hundred points.
    "small": TeacherConfig(
        model=ModelConfig(output_points=1000),
        encoder=EncoderConfig(
            feature_dim=32,
            channels=(16, 32),
            depths=(1, 1),
            heads=(2, 2),
            decoder_depths=(1,),
            strides=(4,),
            patch_size=32,
            neighbours=8,
            max_points=1000,
        ),
        denoiser=DenoiserConfig(
            channels=(16, 32),
            bottleneck=64,
            depths=(1, 1),
            decoder_depths=(1, 1),
            heads=(2, 2),
            bottleneck_heads=4,
            neighbours=8,
            time_dim=32,
            mlp_ratio=2,
        ),
        scaffold=ScaffoldConfig(max_points=1000),
    ),
}


# ----------------------------------------------------------------------------- timing


class StageTimer:
    """Wall-clock seconds by stage. Waits for the device around a stage: CUDA runs
    asynchronously."""

    def __init__(self, device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.seconds: dict[str, float] = defaultdict(float)

    def _wait(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        self._wait()
        start = time.perf_counter()
        yield
        self._wait()
        self.seconds[name] += time.perf_counter() - start


@contextmanager
def _maybe(timer: StageTimer | None, name: str) -> Iterator[None]:
    if timer is None:
        yield
    else:
        with timer.stage(name):
            yield


# ----------------------------------------------------------------------------- the model


@dataclass
class TrainingStep:
    loss: torch.Tensor  # () float32 MSE between eps_hat and the eps it should be
    eps_hat: torch.Tensor  # (N, 3) the denoiser's output
    eps: torch.Tensor  # (N, 3) the eps that maps x_t to x0: the drawn noise for a target scaffold
    x_t: torch.Tensor  # (N, 3) diffusion coordinates, the denoiser's only view of the frame
    t: int


class Teacher(nn.Module):
    def __init__(self, config: TeacherConfig = TeacherConfig()):
        super().__init__()
        self.config = config
        self.schedule = CosineSchedule(config.diffusion)
        self.encoder = build_encoder(config.encoder)
        self.denoiser = PointUNet(config.denoiser, config.encoder.feature_dim, self.schedule)

    @property
    def device(self) -> torch.device:
        return self.denoiser.alpha_bar.device

    def subsample_scan(self, scan: np.ndarray) -> np.ndarray:
        """(M, 3) float32: the scan as the encoder reads it (voxelized, at most max_points)."""
        return subsample_scan(scan, self.config.encoder)

    def encode(self, scan: torch.Tensor) -> torch.Tensor:
        """(M, 3) prepared scan points in metres -> (M, feature_dim) conditioning features."""
        if self.config.encoder.frozen:
            with torch.no_grad():
                return self.encoder(scan)
        return self.encoder(scan)

    def denoise(
        self, x_t: torch.Tensor, t: int, scan: torch.Tensor, scan_features: torch.Tensor
    ) -> torch.Tensor:
        """eps_hat of x_t. Its inputs are all the denoiser ever sees: no target can be passed."""
        return self.denoiser(x_t, t, scan, scan_features)

    def frame_loss(
        self,
        scan: torch.Tensor,
        scaffold: torch.Tensor,
        x0: torch.Tensor,
        noise: torch.Tensor,
        t: int,
        loss: str = "eps",
    ) -> TrainingStep:
        """One frame: x_t = sqrt(ab) scaffold + sqrt(1 - ab) noise, then the loss of eps_hat.

        ``scaffold`` (N, 3) is what the noise is added to, in metres. ``loss`` "eps": ``x0`` (N, 3)
        is the clean point each scaffold point should come back to and the loss MSE(eps_hat, eps*),
        eps* = (x_t - sqrt(ab) x0) / sqrt(1 - ab) the noise that x0_from_eps needs to return
        ``x0``: for a target scaffold (scaffold = x0) it is ``noise`` itself, the usual objective;
        for a scan scaffold it adds the way from each scaffold point to its target point.
        ``loss`` "chamfer": ``x0`` (M, 3) is the target cloud and the loss the squared Chamfer
        distance (m^2, both directions) of the predicted x0 against it; ``eps`` is then ``noise``
        (docs/teacher.md, "Mixed-scaffold fine-tune").
        """
        scale = self.config.diffusion.data_scale
        x_t = self.schedule.q_sample(scaffold / scale, t, noise)
        eps_hat = self.denoise(x_t, t, scan, self.encode(scan))
        if loss == "chamfer":
            x0_hat = self.schedule.x0_from_eps(x_t.float(), t, eps_hat.float()) * scale
            value = chamfer_loss(x0_hat[None], x0.float()[None])
            return TrainingStep(value, eps_hat, noise, x_t, t)
        if loss != "eps":
            raise ValueError(f"frame loss {loss!r}: choose eps or chamfer")
        signal, sigma = self.schedule.signal_noise(t, x_t)
        eps = (
            noise + (signal / sigma) * (scaffold - x0) / scale
        )  # exactly noise when scaffold is x0
        value = torch.mean((eps_hat.float() - eps.float()) ** 2)
        return TrainingStep(value, eps_hat, eps, x_t, t)

    def forward(
        self,
        scans: list[torch.Tensor],
        scaffolds: list[torch.Tensor],
        x0: list[torch.Tensor],
        noise: list[torch.Tensor],
        t: list[int],
        losses: list[str] | None = None,
    ) -> dict[str, Any]:
        """The training loss of a batch of frames, given as lists (frames differ in size).

        Each frame's loss is ``frame_loss``'s (``losses``: each frame's, "eps" or "chamfer"; None:
        all "eps"); the batch loss is the mean of the frames' losses, so every frame weighs the
        same whatever its size. The training loop calls this through the (DDP-wrapped) module.
        Returns ``loss`` (), ``frame_loss`` (B,), and per frame ``eps_hat`` and ``x_t``.
        """
        losses = ["eps"] * len(scans) if losses is None else losses
        steps = [
            self.frame_loss(*frame)
            for frame in zip(scans, scaffolds, x0, noise, (int(v) for v in t), losses)
        ]
        frame_loss = torch.stack([step.loss for step in steps])
        return {
            "loss": frame_loss.mean(),
            "frame_loss": frame_loss,
            "eps_hat": [step.eps_hat for step in steps],
            "x_t": [step.x_t for step in steps],
        }

    def predict(
        self,
        scan: torch.Tensor,
        scaffold: torch.Tensor,
        t: int | None = None,
        steps: int | None = None,
        noise: torch.Tensor | None = None,
        timer: StageTimer | None = None,
    ) -> torch.Tensor:
        """(N, 3) x0_hat in metres from the scaffold noised to t (default 200): one step or K DDIM
        steps.

        ``noise`` (N, 3) is the eps of the noising; by default drawn with ``inference_noise``.
        """
        diffusion = self.config.diffusion
        t = diffusion.inference_t if t is None else t
        steps = diffusion.inference_steps if steps is None else steps
        if noise is None:
            noise = self.inference_noise(scaffold)
        with _maybe(timer, "encoder"):
            features = self.encode(scan)
        with _maybe(timer, "denoiser"):
            x_t = self.schedule.q_sample(scaffold / diffusion.data_scale, t, noise)
            x0 = self.schedule.ddim_sample(
                lambda x, step: self.denoise(x, step, scan, features), x_t, t, steps
            )
        return x0 * diffusion.data_scale

    def inference_noise(self, scaffold: torch.Tensor) -> torch.Tensor:
        """The default eps of an inference: seeded by ``[model] seed``, drawn on the CPU (the same
        on every device)."""
        generator = torch.Generator().manual_seed(self.config.model.seed)
        return torch.randn(scaffold.shape, generator=generator, dtype=scaffold.dtype).to(
            scaffold.device
        )

    @torch.no_grad()
    def complete(
        self,
        scan: np.ndarray,
        scaffold: np.ndarray,
        points: int | None = None,
        t: int | None = None,
        steps: int | None = None,
        noise: torch.Tensor | None = None,
        timer: StageTimer | None = None,
    ) -> np.ndarray:
        """(points, 3) float32 completion of a partial scan (N, >= 3; ``prepare_partial_scan``) from
        its scaffold.

        Stages: preparation (voxelizing the scan), transfers (host <-> device), encoder, denoiser,
        densification; ``timer`` receives the seconds of each.
        """
        model = self.config.model
        with _maybe(timer, "preparation"):
            prepared = self.subsample_scan(scan)
        with _maybe(timer, "transfers"):
            scan_points = torch.from_numpy(prepared).to(self.device)
            scaffold_points = torch.from_numpy(
                np.ascontiguousarray(scaffold[:, :3], dtype=np.float32)
            ).to(self.device)
        x0 = self.predict(
            scan_points,
            scaffold_points,
            t,
            steps,
            None if noise is None else noise.to(self.device),
            timer,
        )
        with _maybe(timer, "densification"):
            dense = densify(x0, points or model.output_points, model.densify_neighbours, model.seed)
        with _maybe(timer, "transfers"):
            return dense.cpu().numpy()


# ----------------------------------------------------------------------------- parameter counts


def _count(module: nn.Module) -> int:
    return sum(parameter.numel() for parameter in module.parameters())


def parameter_counts(config: TeacherConfig) -> dict[str, int]:
    """Parameters of the denoiser and the encoder, in total and by part (built on the meta device).

    For the ``sonata`` encoder only the trainable linear map is counted: the frozen backbone is the
    user's checkpoint (108 M parameters for the paper's Sonata).
    """
    with torch.device("meta"):
        schedule = CosineSchedule(config.diffusion)
        denoiser = PointUNet(config.denoiser, config.encoder.feature_dim, schedule)
        encoder = (
            BuiltinEncoder(config.encoder)
            if config.encoder.name == "builtin"
            else nn.ModuleDict(
                {
                    "sonata_map": nn.Linear(
                        config.encoder.sonata_feature_dim, config.encoder.feature_dim
                    )
                }
            )
        )
    counts = {
        "denoiser": _count(denoiser),
        "denoiser.time_mlp": _count(denoiser.time_mlp),
        "denoiser.embedding": _count(denoiser.embedding),
        "denoiser.down_blocks": sum(_count(blocks) for blocks in denoiser.encoder[:-1]),
        "denoiser.downsampling": _count(denoiser.down),
        "denoiser.bottleneck": _count(denoiser.encoder[-1]),
        "denoiser.upsampling": _count(denoiser.up),
        "denoiser.up_blocks": _count(denoiser.decoder),
        "denoiser.head": _count(denoiser.head),
    }
    counts["encoder"] = _count(encoder)
    parts = {"down": "pooling", "encoder": "down_blocks", "up": "unpooling", "decoder": "up_blocks"}
    counts.update(
        {
            f"encoder.{parts.get(name, name)}": _count(part)
            for name, part in encoder.named_children()
        }
    )
    return counts


def parameter_report(config: TeacherConfig, source: str) -> dict[str, Any]:
    """What ``cdmodels info --model teacher`` prints: the counts, the config they come from."""
    report: dict[str, Any] = {"model": "teacher", "config": source, "encoder": config.encoder.name}
    report["parameters"] = parameter_counts(config)
    if config.encoder.name == "sonata":
        report["note"] = (
            "sonata: only the trainable map is counted; the frozen backbone is your checkpoint"
        )
    return report


def format_parameter_report(report: dict[str, Any]) -> str:
    counts = report["parameters"]
    lines = [f"teacher parameters (config {report['config']}, encoder {report['encoder']})"]
    for key, value in counts.items():
        part = key.split(".", 1)
        label = part[0] if len(part) == 1 else "  " + part[1]
        lines.append(f"  {label:<22} {value:>12,}")
    if "note" in report:
        lines.append(f"  ({report['note']})")
    return "\n".join(lines)
