"""Conditioning encoders: 256-d features for each point of the voxelized partial scan, chosen by
name.

- ``builtin`` (default): a serialized-attention point encoder in the spirit of Point Transformer V3,
  in pure PyTorch. Each stage orders its points along a space-filling curve (z-order and Hilbert,
  alternating from block to block), attends inside fixed-size patches of that order, and adds a
  positional encoding computed from the offsets to each point's k nearest neighbours. Grid pooling
  (cell size doubling) leads to coarser stages; unpooling with skip connections leads back, and a
  head maps the finest features to ``feature_dim``. Permuting the input points permutes the output
  features the same way (the orders break ties by coordinates, not input position).
- ``sonata``: the user's own install of Sonata (facebookresearch/sonata, a pre-trained PTv3) and a
  local checkpoint, frozen, plus a trainable linear map of its per-point features to
  ``feature_dim``.

Both take the scan in metres in the anchor's LiDAR frame, prepared by :func:`subsample_scan`.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cdmodels.errors import ConfigError, EncoderError
from cdmodels.nn.knn import knn
from cdmodels.nn.serialization import CURVES, curve_key, serial_order
from cdmodels.nn.subsample import voxel_subsample

ENCODERS = ("builtin", "sonata")


@dataclass(frozen=True)
class EncoderConfig:
    name: str = "builtin"
    feature_dim: int = 256  # conditioning features per scan point
    # Scan preparation: voxel deduplication, then a seeded cut to at most max_points.
    voxel_size: float = 0.05
    max_points: int = 20000
    seed: int = 0
    frozen: bool = False  # True: no gradient reaches the encoder (weights come from a checkpoint)
    # builtin: one entry a stage; stage s > 0 pools cells strides[s - 1] times the size of stage s -
    # 1.
    channels: tuple[int, ...] = (48, 96, 192, 384)
    strides: tuple[int, ...] = (4, 4, 4)
    depths: tuple[int, ...] = (2, 2, 2, 2)
    heads: tuple[int, ...] = (3, 6, 12, 24)
    decoder_depths: tuple[int, ...] = (1, 1, 1)  # one a stage but the coarsest, finest first
    patch_size: int = 256
    neighbours: int = 16  # of the positional encoding
    mlp_ratio: int = 4
    coord_scale: float = 20.0  # metres mapped to 1 in the input embedding
    # sonata: a local checkpoint file (nothing is downloaded) and the width of its upcast features.
    sonata_checkpoint: str = ""
    sonata_feature_dim: int = 1088

    def __post_init__(self) -> None:
        if self.name not in ENCODERS:
            raise ConfigError(f"encoder name = {self.name!r}: choose one of {', '.join(ENCODERS)}")
        if not self.voxel_size > 0 or not self.coord_scale > 0:
            raise ConfigError("voxel_size and coord_scale must be > 0")
        for name in (
            "feature_dim",
            "max_points",
            "patch_size",
            "neighbours",
            "mlp_ratio",
            "sonata_feature_dim",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be >= 1")
        stages = len(self.channels)
        if stages < 1 or len(self.depths) != stages or len(self.heads) != stages:
            raise ConfigError(
                f"channels {self.channels}, depths {self.depths}, heads {self.heads}: one entry a "
                "stage each"
            )
        for name in ("decoder_depths", "strides"):
            if len(getattr(self, name)) != stages - 1:
                raise ConfigError(
                    f"{name} {getattr(self, name)}: one entry a stage but the first ({stages - 1})"
                )
        if min(self.strides, default=2) < 2:
            raise ConfigError(f"strides {self.strides}: each must be >= 2")
        for width, heads in zip(self.channels, self.heads):
            if width % heads:
                raise ConfigError(f"channels {width} not divisible by {heads} heads")
        if min(self.depths) < 1 or min(self.decoder_depths, default=1) < 0:
            raise ConfigError("depths must be >= 1 and decoder_depths >= 0")


def subsample_scan(scan: np.ndarray, config: EncoderConfig) -> np.ndarray:
    """(M, 3) float32: the scan's xyz voxel-deduplicated at ``voxel_size``, at most ``max_points``
    (seeded)."""
    return voxel_subsample(scan, config.voxel_size, config.max_points, config.seed)


# ----------------------------------------------------------------------------- builtin encoder


@dataclass
class Stage:
    """The geometry of one stage: positions, grid cells, the two serial orders, the neighbours."""

    positions: torch.Tensor  # (N, 3) metres
    grid: torch.Tensor  # (N, 3) int64 cells of this stage
    orders: tuple[torch.Tensor, torch.Tensor]  # (N,) z-order, Hilbert
    neighbours: torch.Tensor  # (N, k) int64
    offsets: torch.Tensor  # (N, k, 3) neighbour - point, in cells of this stage


def build_stage(positions: torch.Tensor, grid: torch.Tensor, cell: float, neighbours: int) -> Stage:
    shifted = grid - grid.min(dim=0).values
    orders = tuple(serial_order(curve_key(shifted, curve), positions) for curve in CURVES)
    index = knn(positions, positions, min(neighbours, positions.shape[0]))
    offsets = (positions[index] - positions[:, None]) / cell
    return Stage(positions, grid, orders, index, offsets)  # type: ignore[arg-type]


class NeighbourPositionEncoding(nn.Module):
    """Conditional positional encoding: max over the k neighbours of value(f_j) + gelu(W offset_ij).

    Nothing wider than C runs on the (N, k) pairs: the pairs cost N k C, the projections N C^2.
    """

    def __init__(self, channels: int):
        super().__init__()
        self.value = nn.Linear(channels, channels)
        self.position = nn.Sequential(nn.Linear(3, channels), nn.GELU())
        self.out = nn.Sequential(nn.Linear(channels, channels), nn.LayerNorm(channels))

    def forward(self, features: torch.Tensor, stage: Stage) -> torch.Tensor:
        gathered = self.value(features)[stage.neighbours] + self.position(
            stage.offsets
        )  # (N, k, C)
        return self.out(gathered.amax(dim=1))


class SerializedAttention(nn.Module):
    """Multi-head attention inside consecutive patches of a serial order.

    The last patch is the last ``patch_size`` points of the order (it overlaps its predecessor
    rather than being padded); points it shares with the previous patch keep that patch's result.
    """

    def __init__(self, channels: int, heads: int, patch_size: int):
        super().__init__()
        self.heads, self.patch_size = heads, patch_size
        self.qkv = nn.Linear(channels, 3 * channels)
        self.proj = nn.Linear(channels, channels)

    def forward(self, features: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
        count, channels = features.shape
        size = min(self.patch_size, count)
        patches = math.ceil(count / size)
        starts = torch.arange(patches, device=features.device) * size
        starts[-1] = count - size
        members = order[starts[:, None] + torch.arange(size, device=features.device)]  # (P, S)
        qkv = self.qkv(features)[members].view(patches, size, 3, self.heads, channels // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # (P, H, S, D) each
        out = (
            F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(patches, size, channels)
        )
        already = (patches - 1) * size - (
            count - size
        )  # points of the last patch that the one before holds
        serial = torch.cat([out[:-1].reshape(-1, channels), out[-1, already:]])  # (N, C)
        result = torch.empty_like(serial)
        result[order] = serial
        return self.proj(result)


class EncoderBlock(nn.Module):
    def __init__(
        self, channels: int, heads: int, patch_size: int, mlp_ratio: int, curve_index: int
    ):
        super().__init__()
        self.curve_index = curve_index  # 0: z-order, 1: Hilbert
        self.position = NeighbourPositionEncoding(channels)
        self.norm1 = nn.LayerNorm(channels)
        self.attention = SerializedAttention(channels, heads, patch_size)
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = nn.Sequential(
            nn.Linear(channels, mlp_ratio * channels),
            nn.GELU(),
            nn.Linear(mlp_ratio * channels, channels),
        )

    def forward(self, features: torch.Tensor, stage: Stage) -> torch.Tensor:
        features = features + self.position(features, stage)
        features = features + self.attention(self.norm1(features), stage.orders[self.curve_index])
        return features + self.mlp(self.norm2(features))


class GridPooling(nn.Module):
    """Cells ``stride`` times the size: features max-pooled after a projection, positions
    averaged."""

    def __init__(self, in_channels: int, out_channels: int, stride: int):
        super().__init__()
        self.stride = stride
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = nn.Sequential(nn.LayerNorm(out_channels), nn.GELU())

    def forward(
        self, features: torch.Tensor, stage: Stage
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        grid = torch.div(stage.grid, self.stride, rounding_mode="floor")
        coarse_grid, cluster = torch.unique(grid, dim=0, return_inverse=True)  # sorted: order-free
        count = coarse_grid.shape[0]
        projected = self.proj(features)
        pooled = projected.new_full((count, projected.shape[1]), -torch.inf)
        pooled = pooled.scatter_reduce(
            0, cluster[:, None].expand_as(projected), projected, reduce="amax"
        )
        members = torch.bincount(cluster, minlength=count).to(stage.positions.dtype)
        positions = torch.zeros(
            count, 3, dtype=stage.positions.dtype, device=stage.positions.device
        )
        positions = positions.index_add(0, cluster, stage.positions) / members[:, None]
        return self.norm(pooled), positions, coarse_grid, cluster


class GridUnpooling(nn.Module):
    """Back to the finer stage: projected skip features plus the projected coarse features of the
    cell."""

    def __init__(self, coarse_channels: int, skip_channels: int, out_channels: int):
        super().__init__()
        self.proj = nn.Sequential(
            nn.Linear(coarse_channels, out_channels), nn.LayerNorm(out_channels), nn.GELU()
        )
        self.proj_skip = nn.Sequential(
            nn.Linear(skip_channels, out_channels), nn.LayerNorm(out_channels), nn.GELU()
        )

    def forward(
        self, coarse: torch.Tensor, skip: torch.Tensor, cluster: torch.Tensor
    ) -> torch.Tensor:
        return self.proj_skip(skip) + self.proj(coarse)[cluster]


class BuiltinEncoder(nn.Module):
    """Serialized-attention U-Net encoder: (M, 3) scan points in metres -> (M, feature_dim)."""

    def __init__(self, config: EncoderConfig):
        super().__init__()
        self.config = config
        channels = config.channels
        self.embedding = nn.Sequential(
            nn.Linear(3, channels[0]), nn.LayerNorm(channels[0]), nn.GELU()
        )
        blocks = 0

        def stage_blocks(width: int, heads: int, depth: int) -> nn.ModuleList:
            nonlocal blocks
            made = nn.ModuleList(
                EncoderBlock(
                    width, heads, config.patch_size, config.mlp_ratio, (blocks + i) % len(CURVES)
                )
                for i in range(depth)
            )
            blocks += depth
            return made

        self.down = nn.ModuleList(
            GridPooling(channels[s - 1], channels[s], config.strides[s - 1])
            for s in range(1, len(channels))
        )
        self.encoder = nn.ModuleList(
            stage_blocks(channels[s], config.heads[s], config.depths[s])
            for s in range(len(channels))
        )
        self.up = nn.ModuleList(
            GridUnpooling(channels[s + 1], channels[s], channels[s])
            for s in range(len(channels) - 1)
        )
        self.decoder = nn.ModuleList(
            stage_blocks(channels[s], config.heads[s], config.decoder_depths[s])
            for s in range(len(channels) - 1)
        )
        self.head = nn.Sequential(
            nn.LayerNorm(channels[0]), nn.Linear(channels[0], config.feature_dim)
        )

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        config = self.config
        grid = torch.floor(points.detach() / config.voxel_size).long()
        stages = [build_stage(points.detach(), grid, config.voxel_size, config.neighbours)]
        features = self.embedding(points / config.coord_scale)  # (M, C0)
        skips, clusters = [], []
        for s, blocks in enumerate(self.encoder):
            if s > 0:
                skips.append(features)
                features, positions, grid, cluster = self.down[s - 1](features, stages[-1])
                clusters.append(cluster)
                cell = config.voxel_size * math.prod(config.strides[:s])
                stages.append(build_stage(positions, grid, cell, config.neighbours))
            for block in blocks:
                features = block(features, stages[s])  # (N_s, C_s)
        for s in reversed(range(len(self.up))):
            features = self.up[s](features, skips[s], clusters[s])
            for block in self.decoder[s]:
                features = block(features, stages[s])
        return self.head(features)  # (M, feature_dim)


# ----------------------------------------------------------------------------- Sonata backend

SONATA_INSTALL = (
    "the 'sonata' encoder needs your own install of Sonata "
    "(https://github.com/facebookresearch/sonata): "
    "install spconv-cu<CUDA>, torch-scatter, timm, huggingface_hub and addict for your CUDA and "
    "torch, "
    "then clone that repository and run `python setup.py install` in it (or put its sonata/ folder "
    "on "
    "PYTHONPATH); download the checkpoint sonata.pth (Hugging Face: facebook/sonata) yourself and "
    "set "
    "[encoder] sonata_checkpoint to its path, since nothing is downloaded at run time. "
    'Or set [encoder] name = "builtin", which needs nothing else'
)


def _estimate_normals(coord: np.ndarray) -> np.ndarray:
    """Unit normals from 16 neighbours, oriented towards the sensor at the origin (Sonata reads
    normals)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(coord.astype(np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
    cloud.orient_normals_towards_camera_location(np.zeros(3))
    return np.asarray(cloud.normals, dtype=np.float32)


SONATA_GRID_SEED = 0


def seeded_transform(
    transform: Any, data: dict[str, Any], seed: int = SONATA_GRID_SEED
) -> dict[str, Any]:
    """``transform(data)`` with numpy's global RNG seeded for the call and restored after.

    Sonata's ``GridSample(mode="train")`` keeps one random point per voxel, drawn from numpy's
    global
    generator: unseeded, the same scan gave other features (and completions) from call to call."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        return transform(data)
    finally:
        np.random.set_state(state)


class SonataEncoder(nn.Module):
    """Frozen Sonata backbone from a local checkpoint, and a trainable Linear to ``feature_dim``.

    The backbone's weights stay out of this module's state_dict: they are the user's checkpoint.
    LiDAR scans carry no colour: the colour channels are zero, normals are estimated.
    """

    def __init__(self, config: EncoderConfig):
        super().__init__()
        try:
            sonata = importlib.import_module("sonata")
        except ImportError as error:
            raise EncoderError(f"{SONATA_INSTALL} (import failed: {error})") from None
        checkpoint = Path(config.sonata_checkpoint).expanduser()
        if not config.sonata_checkpoint or not checkpoint.is_file():
            raise EncoderError(
                f"[encoder] sonata_checkpoint = {config.sonata_checkpoint!r}: not a file. Download "
                "sonata.pth "
                "(Hugging Face: facebook/sonata) yourself and give its path; nothing is downloaded "
                "at run time"
            )
        custom = (
            None
            if importlib.util.find_spec("flash_attn")
            else {"enable_flash": False, "enc_patch_size": [1024] * 5}
        )
        # A path to an existing file: sonata.load reads it locally (its names, e.g. "sonata", would
        # download).
        self.backbone = sonata.load(str(checkpoint), custom_config=custom)
        self.backbone.requires_grad_(False).eval()
        self.transform = sonata.transform.Compose(
            [
                dict(type="CenterShift", apply_z=True),
                dict(
                    type="GridSample",
                    grid_size=config.voxel_size,
                    hash_type="fnv",
                    mode="train",
                    return_grid_coord=True,
                    return_inverse=True,
                ),
                dict(type="NormalizeColor"),
                dict(type="ToTensor"),
                dict(
                    type="Collect",
                    keys=("coord", "grid_coord", "color", "inverse"),
                    feat_keys=("coord", "color", "normal"),
                ),
            ]
        )
        self.project = nn.Linear(config.sonata_feature_dim, config.feature_dim)
        self.register_state_dict_post_hook(_drop_backbone_keys)
        self.register_load_state_dict_post_hook(_ignore_missing_backbone_keys)

    def train(self, mode: bool = True) -> SonataEncoder:
        super().train(mode)
        self.backbone.eval()  # frozen: no dropout, no drop-path, whatever the wrapper's mode
        return self

    @torch.no_grad()
    def backbone_features(self, points: torch.Tensor) -> torch.Tensor:
        coord = points.detach().cpu().numpy().astype(np.float32)
        data = {"coord": coord, "color": np.zeros_like(coord), "normal": _estimate_normals(coord)}
        data = seeded_transform(self.transform, data)
        data = {
            key: value.to(points.device) if isinstance(value, torch.Tensor) else value
            for key, value in data.items()
        }
        point = self.backbone(data)
        # Upcast to the finest stage as Sonata's README does: concatenate two levels, then
        # broadcast.
        for _ in range(2):
            parent = point.pop("pooling_parent")
            inverse = point.pop("pooling_inverse")
            parent.feat = torch.cat([parent.feat, point.feat[inverse]], dim=-1)
            point = parent
        while "pooling_parent" in point.keys():
            parent = point.pop("pooling_parent")
            inverse = point.pop("pooling_inverse")
            parent.feat = point.feat[inverse]
            point = parent
        features = point.feat[point.inverse].float()  # (M, C) back on the input points
        if features.shape[1] != self.project.in_features:
            raise EncoderError(
                f"Sonata gives {features.shape[1]}-d features; set [encoder] sonata_feature_dim = "
                f"{features.shape[1]}"
            )
        return features

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.project(self.backbone_features(points))


def _drop_backbone_keys(
    module: nn.Module, state_dict: dict, prefix: str, local_metadata: dict
) -> None:
    for key in [key for key in state_dict if key.startswith(prefix + "backbone.")]:
        del state_dict[key]


def _ignore_missing_backbone_keys(module: nn.Module, incompatible) -> None:
    for key in [key for key in incompatible.missing_keys if ".backbone." in f".{key}"]:
        incompatible.missing_keys.remove(key)


# ----------------------------------------------------------------------------- choice by name


def build_encoder(config: EncoderConfig) -> nn.Module:
    encoder = BuiltinEncoder(config) if config.name == "builtin" else SonataEncoder(config)
    if config.frozen:
        encoder.requires_grad_(False)
    return encoder
