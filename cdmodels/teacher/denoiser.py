"""The denoiser: a point U-Net predicting the noise eps of noisy coordinates x_t.

Levels of 64 / 128 / 256 channels lead down to a 512-d bottleneck and back, with skip
connections. Every block adds a sinusoidal time embedding and the conditioning features of the
scan point nearest to each noisy point, then attends over each point's k nearest neighbours (with a
positional encoding of their offsets) and applies an MLP. A coarser level keeps one point in
``stride`` along the Hilbert order of the finer one and max-pools its finer neighbours into it;
the way back interpolates features from the 3 nearest coarser points (inverse distance).

No leak: the forward pass sees x_t, t and the scan, nothing else. Every neighbourhood, every
subsampling and every conditioning lookup is computed from the positions ``p(x_t, t)`` (below), so
the clean target cannot reach the output; tests/test_denoiser.py checks it.

Positions: x_t of the variance-preserving process is shrunk by sqrt(alpha_bar) (5 % at t = 200,
one metre at 20 m range), so neighbourhoods and scan lookups use the posterior mean of x0 under an
isotropic Gaussian scene prior of std ``scene_std``: p = sqrt(ab) x_t / (ab + (1 - ab) / std^2),
in metres. At t = 200 it undoes the shrink to within 0.12 % (2 cm at 20 m); at large t, where x_t is
all noise,
it shrinks towards the sensor instead of blowing the noise up (gain at most std / 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from cdmodels.errors import ConfigError
from cdmodels.nn.knn import knn
from cdmodels.nn.serialization import adaptive_grid, hilbert_key, serial_order
from cdmodels.teacher.diffusion import CosineSchedule


@dataclass(frozen=True)
class DenoiserConfig:
    channels: tuple[int, ...] = (64, 128, 256)
    bottleneck: int = 512
    depths: tuple[int, ...] = (1, 1, 2)  # blocks a level on the way down
    decoder_depths: tuple[int, ...] = (1, 1, 2)  # and on the way up
    bottleneck_depth: int = 1
    heads: tuple[int, ...] = (4, 8, 16)
    bottleneck_heads: int = 32
    neighbours: int = 16  # of the local attention
    stride: int = 4  # a coarser level keeps one point in stride
    pool_neighbours: int = 8  # finer points max-pooled into a coarser one
    up_neighbours: int = 3  # coarser points interpolated into a finer one
    time_dim: int = 256
    mlp_ratio: int = 4
    coord_scale: float = 20.0  # metres mapped to 1 in the input embedding
    offset_scale: float = 0.25  # metres: level l divides neighbour offsets by offset_scale * 2**l
    scene_std: float = 10.0  # metres: the scene prior of the positions

    def __post_init__(self) -> None:
        levels = len(self.channels)
        for name in ("depths", "decoder_depths", "heads"):
            if len(getattr(self, name)) != levels:
                raise ConfigError(
                    f"{name} {getattr(self, name)}: one entry a level of channels {self.channels}"
                )
        for width, heads in zip(
            self.channels + (self.bottleneck,), self.heads + (self.bottleneck_heads,)
        ):
            if width % heads:
                raise ConfigError(f"width {width} not divisible by {heads} heads")
        if min(self.depths) < 1 or self.bottleneck_depth < 1 or min(self.decoder_depths) < 0:
            raise ConfigError("depths and bottleneck_depth must be >= 1, decoder_depths >= 0")
        for name in ("neighbours", "pool_neighbours", "up_neighbours", "time_dim", "mlp_ratio"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be >= 1")
        if self.stride < 2:
            raise ConfigError(f"stride = {self.stride}: must be >= 2")
        if self.time_dim % 2:
            raise ConfigError(f"time_dim = {self.time_dim}: must be even")
        for name in ("coord_scale", "offset_scale", "scene_std"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be > 0")


def sinusoidal_embedding(t: int, dim: int, like: torch.Tensor) -> torch.Tensor:
    """(dim,) sin / cos of t at geometrically spaced frequencies (periods 2 pi .. 2 pi 10^4), as
    ``like``."""
    half = dim // 2
    frequencies = torch.exp(-math.log(10_000.0) * torch.arange(half, dtype=torch.float64) / half)
    angles = t * frequencies
    return torch.cat([angles.sin(), angles.cos()]).to(device=like.device, dtype=like.dtype)


@dataclass
class Level:
    """One resolution: positions, neighbours and the conditioning lookup, all from x_t."""

    positions: torch.Tensor  # (N, 3) metres
    neighbours: torch.Tensor  # (N, k) int64
    offsets: torch.Tensor  # (N, k, 3) neighbour - point, in units of this level's offset scale
    condition: torch.Tensor  # (N, cond_dim + 3) nearest scan point's features and offset


def build_level(
    positions: torch.Tensor, scan: torch.Tensor, scan_features: torch.Tensor, k: int, scale: float
) -> Level:
    index = knn(positions, positions, min(k, positions.shape[0]))
    nearest = knn(positions, scan, 1)[:, 0]
    condition = torch.cat([scan_features[nearest], (scan[nearest] - positions) / scale], dim=1)
    return Level(positions, index, (positions[index] - positions[:, None]) / scale, condition)


class LocalAttention(nn.Module):
    """Multi-head attention of each point over its k nearest neighbours.

    logits_ij = q_i . (k_j + pe_ij) / sqrt(D), out_i = sum_j softmax_j * (v_j + pe_ij),
    pe_ij = mlp(offset_ij). The (N, k, C) tensors are the memory: nothing N x N exists.
    """

    def __init__(self, channels: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(channels, 3 * channels)
        self.position = nn.Sequential(
            nn.Linear(3, channels), nn.GELU(), nn.Linear(channels, channels)
        )
        self.proj = nn.Linear(channels, channels)

    def forward(
        self, features: torch.Tensor, neighbours: torch.Tensor, offsets: torch.Tensor
    ) -> torch.Tensor:
        count, channels = features.shape
        k = neighbours.shape[1]
        head_dim = channels // self.heads
        q, key, value = (
            self.qkv(features).view(count, 3, self.heads, head_dim).unbind(1)
        )  # (N, H, D)
        encoding = self.position(offsets).view(count, k, self.heads, head_dim)  # (N, k, H, D)
        logits = (q[:, None] * (key[neighbours] + encoding)).sum(-1) / math.sqrt(
            head_dim
        )  # (N, k, H)
        weights = logits.softmax(dim=1)
        out = (weights[..., None] * (value[neighbours] + encoding)).sum(1)  # (N, H, D)
        return self.proj(out.reshape(count, channels))


class DenoiserBlock(nn.Module):
    """h += time(t) + condition; h += local attention(LN h); h += MLP(LN h)."""

    def __init__(self, channels: int, heads: int, cond_dim: int, time_dim: int, mlp_ratio: int):
        super().__init__()
        self.time = nn.Linear(time_dim, channels)
        self.condition = nn.Linear(cond_dim + 3, channels)
        self.norm1 = nn.LayerNorm(channels)
        self.attention = LocalAttention(channels, heads)
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = nn.Sequential(
            nn.Linear(channels, mlp_ratio * channels),
            nn.GELU(),
            nn.Linear(mlp_ratio * channels, channels),
        )

    def forward(self, features: torch.Tensor, level: Level, time: torch.Tensor) -> torch.Tensor:
        features = features + self.time(time) + self.condition(level.condition)
        features = features + self.attention(self.norm1(features), level.neighbours, level.offsets)
        return features + self.mlp(self.norm2(features))


class Downsample(nn.Module):
    """Coarse point i: max over its nearest finer points j of proj(h_j) + gelu(W offset_ij),
    normalised."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.proj = nn.Linear(in_channels, out_channels)
        self.position = nn.Sequential(nn.Linear(3, out_channels), nn.GELU())
        self.norm = nn.LayerNorm(out_channels)

    def forward(
        self,
        fine: torch.Tensor,
        fine_positions: torch.Tensor,
        coarse_positions: torch.Tensor,
        k: int,
        scale: float,
    ) -> torch.Tensor:
        index = knn(coarse_positions, fine_positions, min(k, fine_positions.shape[0]))
        offsets = (fine_positions[index] - coarse_positions[:, None]) / scale
        return self.norm((self.proj(fine)[index] + self.position(offsets)).amax(dim=1))


class Upsample(nn.Module):
    """kNN feature upsampling: inverse-distance interpolation of the coarse features, fused with the
    skip."""

    def __init__(self, coarse_channels: int, channels: int):
        super().__init__()
        self.proj = nn.Linear(coarse_channels, channels)
        self.fuse = nn.Sequential(
            nn.Linear(2 * channels, channels), nn.LayerNorm(channels), nn.GELU()
        )

    def forward(
        self,
        coarse: torch.Tensor,
        coarse_positions: torch.Tensor,
        skip: torch.Tensor,
        positions: torch.Tensor,
        k: int,
    ) -> torch.Tensor:
        index = knn(positions, coarse_positions, min(k, coarse_positions.shape[0]))  # (N, k)
        distance = (coarse_positions[index] - positions[:, None]).norm(dim=-1)
        weights = 1 / (distance + 1e-6)
        weights = weights / weights.sum(dim=1, keepdim=True)
        interpolated = (weights[..., None] * self.proj(coarse)[index]).sum(1)  # (N, C)
        return self.fuse(torch.cat([interpolated, skip], dim=1))


def coarser_positions(positions: torch.Tensor, stride: int) -> torch.Tensor:
    """One point in ``stride`` along the Hilbert order of ``positions`` (ties by coordinates)."""
    order = serial_order(hilbert_key(adaptive_grid(positions)), positions)
    return positions[order[::stride]]


class PointUNet(nn.Module):
    """eps_hat = f(x_t, t, scan, scan features): (N, 3) diffusion coordinates in, (N, 3) noise
    out."""

    def __init__(self, config: DenoiserConfig, cond_dim: int, schedule: CosineSchedule):
        super().__init__()
        self.config = config
        self.data_scale = schedule.config.data_scale
        self.register_buffer("alpha_bar", schedule.alpha_bar.clone(), persistent=False)
        widths = config.channels + (config.bottleneck,)
        depths = config.depths + (config.bottleneck_depth,)
        heads = config.heads + (config.bottleneck_heads,)

        def blocks(level: int, depth: int) -> nn.ModuleList:
            return nn.ModuleList(
                DenoiserBlock(
                    widths[level], heads[level], cond_dim, config.time_dim, config.mlp_ratio
                )
                for _ in range(depth)
            )

        self.time_mlp = nn.Sequential(
            nn.Linear(config.time_dim // 2, config.time_dim),
            nn.SiLU(),
            nn.Linear(config.time_dim, config.time_dim),
            nn.SiLU(),
        )
        self.embedding = nn.Sequential(
            nn.Linear(3, widths[0]), nn.GELU(), nn.Linear(widths[0], widths[0])
        )
        self.down = nn.ModuleList(
            Downsample(widths[level - 1], widths[level]) for level in range(1, len(widths))
        )
        self.encoder = nn.ModuleList(blocks(level, depths[level]) for level in range(len(widths)))
        self.up = nn.ModuleList(
            Upsample(widths[level + 1], widths[level]) for level in range(len(config.channels))
        )
        self.decoder = nn.ModuleList(
            blocks(level, config.decoder_depths[level]) for level in range(len(config.channels))
        )
        self.head = nn.Sequential(nn.LayerNorm(widths[0]), nn.Linear(widths[0], 3))

    def positions(self, x_t: torch.Tensor, t: int) -> torch.Tensor:
        """(N, 3) metres: the posterior mean of x0 given x_t under the Gaussian scene prior."""
        alpha_bar = self.alpha_bar[t].to(x_t.dtype)
        prior = (self.config.scene_std / self.data_scale) ** 2
        gain = alpha_bar.sqrt() / (alpha_bar + (1 - alpha_bar) / prior)
        return (gain * x_t * self.data_scale).detach()

    def forward(
        self, x_t: torch.Tensor, t: int, scan: torch.Tensor, scan_features: torch.Tensor
    ) -> torch.Tensor:
        config = self.config
        if not 0 <= int(t) < self.alpha_bar.shape[0]:
            raise ValueError(f"timestep {int(t)} outside 0 .. {self.alpha_bar.shape[0] - 1}")
        positions = self.positions(x_t, int(t))
        scan = scan.detach().to(positions.dtype)
        time = self.time_mlp(
            sinusoidal_embedding(int(t), config.time_dim // 2, self.time_mlp[0].weight)
        )
        features = self.embedding(positions / config.coord_scale)  # (N, C0)
        levels: list[Level] = []
        skips: list[torch.Tensor] = []
        for level, level_blocks in enumerate(self.encoder):
            scale = config.offset_scale * 2**level
            if level > 0:
                skips.append(features)
                coarse = coarser_positions(positions, config.stride)
                features = self.down[level - 1](
                    features, positions, coarse, config.pool_neighbours, scale
                )
                positions = coarse  # (N_l, 3)
            levels.append(build_level(positions, scan, scan_features, config.neighbours, scale))
            for block in level_blocks:
                features = block(features, levels[level], time)  # (N_l, C_l)
        for level in reversed(range(len(self.up))):
            features = self.up[level](
                features,
                levels[level + 1].positions,
                skips[level],
                levels[level].positions,
                config.up_neighbours,
            )
            for block in self.decoder[level]:
                features = block(features, levels[level], time)
        with torch.autocast(
            device_type=features.device.type, enabled=False
        ):  # eps_hat in float32 under autocast too
            return self.head(
                features
                if features.dtype == self.head[1].weight.dtype
                else features.to(self.head[1].weight.dtype)
            )  # (N, 3) eps_hat
