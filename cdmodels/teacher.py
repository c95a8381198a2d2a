"""The diffusion teacher: conditioning encoder + point U-Net denoiser under a cosine schedule.

Interfaces take and give coordinates in metres in the anchor's LiDAR frame. Inside, the
diffusion runs on ``metres / diffusion.data_scale`` (1.0 by default: on metres) and the result is
multiplied back. Training: eps-prediction with MSE, t uniform over 0 .. T-1. Inference: the
scaffold noised to t = 200, x0 from one prediction (or K DDIM steps), then kNN densification.

The configuration is one TOML file of tables ``[model]``, ``[encoder]``, ``[denoiser]``,
``[diffusion]`` and ``[scaffold]``; presets ``paper``, ``demo`` and ``small`` (for tests).
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import time
import tomllib
import typing
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cdmodels.denoiser import DenoiserConfig, PointUNet
from cdmodels.diffusion import CosineSchedule, DiffusionConfig
from cdmodels.encoders import BuiltinEncoder, EncoderConfig, build_encoder, prepare_scan
from cdmodels.scaffolds import ScaffoldConfig, densify
from gtrefine.config import ConfigError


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
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    scaffold: ScaffoldConfig = field(default_factory=ScaffoldConfig)

    @staticmethod
    def preset(name: str) -> TeacherConfig:
        if name not in PRESETS:
            raise ConfigError(f"teacher preset {name!r}: choose one of {', '.join(PRESETS)} or give a TOML file")
        return PRESETS[name]

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {f.name: dataclasses.asdict(getattr(self, f.name)) for f in fields(self)}


PRESETS: dict[str, TeacherConfig] = {
    # The paper's model: a 9.0 M parameter denoiser, 20,000 points in and out.
    "paper": TeacherConfig(),
    # Trains on a CPU in minutes on the synthetic shards: a few thousand points a frame.
    "demo": TeacherConfig(
        model=ModelConfig(output_points=4000),
        encoder=EncoderConfig(
            channels=(32, 64), depths=(1, 1), heads=(2, 4), decoder_depths=(1,), strides=(4,),
            patch_size=64, neighbours=8, max_points=4000,
        ),
        denoiser=DenoiserConfig(
            channels=(32, 64), bottleneck=128, depths=(1, 1), decoder_depths=(1, 1), heads=(2, 4),
            bottleneck_heads=4, neighbours=8, time_dim=64, mlp_ratio=2,
        ),
        scaffold=ScaffoldConfig(max_points=4000),
    ),
    # For tests: seconds on a CPU with a few hundred points.
    "small": TeacherConfig(
        model=ModelConfig(output_points=1000),
        encoder=EncoderConfig(
            feature_dim=32, channels=(16, 32), depths=(1, 1), heads=(2, 2), decoder_depths=(1,), strides=(4,),
            patch_size=32, neighbours=8, max_points=1000,
        ),
        denoiser=DenoiserConfig(
            channels=(16, 32), bottleneck=64, depths=(1, 1), decoder_depths=(1, 1), heads=(2, 2),
            bottleneck_heads=4, neighbours=8, time_dim=32, mlp_ratio=2,
        ),
        scaffold=ScaffoldConfig(max_points=1000),
    ),
}


# ----------------------------------------------------------------------------- TOML in and out


def _value(kind: Any, value: Any, where: str) -> Any:
    if typing.get_origin(kind) is tuple:
        (item,) = {arg for arg in typing.get_args(kind) if arg is not Ellipsis}
        if not isinstance(value, list):
            raise ConfigError(f"{where} = {value!r} must be a list of {item.__name__}")
        return tuple(_value(item, entry, where) for entry in value)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
        raise ConfigError(f"{where} = {value!r} must be a {kind.__name__}")
    return value


def _section(cls: type, values: dict[str, Any], source: str, table: str) -> Any:
    hints = typing.get_type_hints(cls)
    known = [f.name for f in fields(cls)]
    clean = {}
    for key, value in values.items():
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"{source}: unknown key {key!r} in [{table}]{hint}")
        clean[key] = _value(hints[key], value, f"{source}: [{table}] {key}")
    try:
        return cls(**clean)
    except ConfigError as error:
        raise ConfigError(f"{source}: [{table}] {error}") from None


def config_from_dict(values: dict[str, Any], source: str = "config") -> TeacherConfig:
    tables = {f.name: typing.get_type_hints(TeacherConfig)[f.name] for f in fields(TeacherConfig)}
    sections = {}
    for table, content in values.items():
        if table not in tables:
            close = difflib.get_close_matches(table, tables, n=1)
            hint = f" (did you mean [{close[0]}]?)" if close else ""
            raise ConfigError(f"{source}: unknown table [{table}]{hint}; tables: {', '.join(tables)}")
        if not isinstance(content, dict):
            raise ConfigError(f"{source}: {table} must be a table ([{table}] followed by key = value lines)")
        sections[table] = _section(tables[table], content, source, table)
    return TeacherConfig(**sections)


def load_teacher_config(name_or_path: str | os.PathLike) -> TeacherConfig:
    """A preset by name (``paper``, ``demo``, ``small``) or a TOML file; missing keys keep the defaults."""
    if str(name_or_path) in PRESETS:
        return PRESETS[str(name_or_path)]
    path = Path(name_or_path)
    try:
        values = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file, and not a preset ({', '.join(PRESETS)})") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from None
    return config_from_dict(values, source=str(path))


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(item) for item in value) + "]"
    return repr(value)


def to_toml(config: TeacherConfig) -> str:
    lines = ["# cdmodels teacher configuration (load with --config FILE)"]
    for table, values in config.to_dict().items():
        lines += ["", f"[{table}]"] + [f"{key} = {_toml_value(value)}" for key, value in values.items()]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- timing


class StageTimer:
    """Wall-clock seconds by stage. Waits for the device around a stage: CUDA runs asynchronously."""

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
    loss: torch.Tensor  # () MSE between eps_hat and eps
    eps_hat: torch.Tensor  # (N, 3) the denoiser's output
    noise: torch.Tensor  # (N, 3) the eps that made x_t
    x_t: torch.Tensor  # (N, 3) diffusion coordinates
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

    def prepare_scan(self, scan: np.ndarray) -> np.ndarray:
        """(M, 3) float32: the scan as the encoder reads it (voxelized, at most max_points)."""
        return prepare_scan(scan, self.config.encoder)

    def encode(self, scan: torch.Tensor) -> torch.Tensor:
        """(M, 3) prepared scan points in metres -> (M, feature_dim) conditioning features."""
        if self.config.encoder.frozen:
            with torch.no_grad():
                return self.encoder(scan)
        return self.encoder(scan)

    def denoise(self, x_t: torch.Tensor, t: int, scan: torch.Tensor, scan_features: torch.Tensor) -> torch.Tensor:
        """eps_hat of x_t. Its inputs are all the denoiser ever sees: no target can be passed."""
        return self.denoiser(x_t, t, scan, scan_features)

    def training_loss(
        self,
        scan: torch.Tensor,
        target: torch.Tensor,
        generator: torch.Generator | None = None,
        t: int | None = None,
        noise: torch.Tensor | None = None,
    ) -> TrainingStep:
        """One frame: x_t from the target with t ~ U{0..T-1} and eps ~ N(0, I), then MSE(eps_hat, eps).

        ``t`` and ``noise`` are drawn from ``generator`` (on the CPU, so that a seed gives the same
        draw on every device) unless given.
        """
        if t is None:
            t = int(torch.randint(self.schedule.timesteps, (), generator=generator))
        if noise is None:
            noise = torch.randn(target.shape, generator=generator, dtype=target.dtype).to(target.device)
        x_t = self.schedule.q_sample(target / self.config.diffusion.data_scale, t, noise)
        eps_hat = self.denoise(x_t, t, scan, self.encode(scan))
        return TrainingStep(torch.mean((eps_hat - noise) ** 2), eps_hat, noise, x_t, t)

    def predict(
        self,
        scan: torch.Tensor,
        scaffold: torch.Tensor,
        t: int | None = None,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        timer: StageTimer | None = None,
    ) -> torch.Tensor:
        """(N, 3) x0_hat in metres from the scaffold noised to t (default 200): one step or K DDIM steps."""
        diffusion = self.config.diffusion
        t = diffusion.inference_t if t is None else t
        steps = diffusion.inference_steps if steps is None else steps
        if generator is None:
            generator = torch.Generator().manual_seed(self.config.model.seed)
        noise = torch.randn(scaffold.shape, generator=generator, dtype=scaffold.dtype).to(scaffold.device)
        with _maybe(timer, "encoder"):
            features = self.encode(scan)
        with _maybe(timer, "denoiser"):
            x_t = self.schedule.q_sample(scaffold / diffusion.data_scale, t, noise)
            x0 = self.schedule.ddim_sample(lambda x, step: self.denoise(x, step, scan, features), x_t, t, steps)
        return x0 * diffusion.data_scale

    @torch.no_grad()
    def complete(
        self,
        scan: np.ndarray,
        scaffold: np.ndarray,
        points: int | None = None,
        t: int | None = None,
        steps: int | None = None,
        timer: StageTimer | None = None,
    ) -> np.ndarray:
        """(points, 3) float32 completion of a raw scan (N, >=3) from a scaffold built for it.

        Stages: preparation (voxelizing the scan), transfers (host <-> device), encoder, denoiser,
        densification; ``timer`` receives the seconds of each.
        """
        model = self.config.model
        with _maybe(timer, "preparation"):
            prepared = self.prepare_scan(scan)
        with _maybe(timer, "transfers"):
            scan_points = torch.from_numpy(prepared).to(self.device)
            scaffold_points = torch.from_numpy(np.ascontiguousarray(scaffold[:, :3], dtype=np.float32)).to(self.device)
        x0 = self.predict(scan_points, scaffold_points, t, steps, timer=timer)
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
            else nn.ModuleDict({"sonata_map": nn.Linear(config.encoder.sonata_feature_dim, config.encoder.feature_dim)})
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
    counts.update({f"encoder.{parts.get(name, name)}": _count(part) for name, part in encoder.named_children()})
    return counts


def parameter_report(config: TeacherConfig, source: str) -> dict[str, Any]:
    """What ``cdmodels info --model teacher`` prints: the counts, the config they come from."""
    report: dict[str, Any] = {"model": "teacher", "config": source, "encoder": config.encoder.name}
    report["parameters"] = parameter_counts(config)
    if config.encoder.name == "sonata":
        report["note"] = "sonata: only the trainable map is counted; the frozen backbone is your checkpoint"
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
