"""Coordinate scaffolds that the teacher noises to t = 200 and denoises, and kNN densification.

Two scaffolds, and every completion result must say which one it used:

- ``target``: the completion target itself, voxel-deduplicated (one centroid a ``voxel_size``
  cell, by gtrefine's voxelizer) and cut to ``max_points``. The paper's headline protocol; it
  needs the answer at inference time, so it measures denoising, not completion.
- ``scan``: built from the partial scan alone: the voxel-deduplicated scan repeated
  ``scan_repeats`` times with N(0, scan_jitter^2) jitter, cropped to the sphere of ``crop_radius``
  about the sensor (3D, gtrefine's ``range_mask``: the crop of every target), cut to
  ``max_points``. The only protocol a real user can run, and nothing of the reference enters it:
  ``complete`` (with or without ``--target``), ``eval-teacher`` and validation build the identical
  scaffold for the same partial scan. (An earlier protocol also cut it to the reference's
  axis-aligned box, six numbers of the answer; it is gone.)

Scoring crops prediction and reference alike to the *evaluation volume*, the same sphere
(``in_evaluation_volume``; ``evaluation_volume`` names it in every output): a configuration
constant, not a property of the answer.

Training with scan scaffolds (the mixed-scaffold fine-tune) needs an answer to "what should this
scaffold come back to", ``[scaffold] scan_target``:

- ``nearest``: each scaffold point's x0 is its nearest target point (``scaffold_targets``), and the
  loss is the usual eps-MSE. The learned motion then only ever pulls a point onto the surface it
  already lies near: a perfect model of it cannot put a point where the scan saw nothing (the disc
  inside ``min_range``, occlusions, the gaps between rings), so completeness cannot improve by
  construction (docs/teacher.md measures this ceiling).
- ``chamfer``: the loss is the squared Chamfer distance, both directions, of the one-step x0
  prediction against the target cropped to the evaluation volume (``in_evaluation_volume``): the
  score itself. Its reference-to-prediction term pulls some points into what the scan missed. The
  scan view is then noised to a t in 0 .. ``inference_t``, the range inference starts from.

Everything is in metres in the anchor's LiDAR frame and seeded: the same input gives the same
scaffold, whatever the order of its points (up to the last bits of the voxel centroids).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cdmodels.errors import ConfigError, ScaffoldError
from cdmodels.nn.knn import knn
from cdmodels.nn.subsample import seeded_cut, voxel_subsample
from gtrefine.api import range_mask

SCAFFOLDS = ("target", "scan")
SCAN_TARGETS = ("nearest", "chamfer")


@dataclass(frozen=True)
class ScaffoldConfig:
    voxel_size: float = 0.05
    max_points: int = 20000
    scan_repeats: int = 10
    scan_jitter: float = 0.05  # metres, std of the jitter of each copy
    crop_radius: float = 20.0  # metres, 3D distance from the sensor (gtrefine's anchor crop)
    seed: int = 0
    # What a scan scaffold is trained to come back to (module docstring): "nearest" or "chamfer".
    scan_target: str = "chamfer"

    def __post_init__(self) -> None:
        for name in ("voxel_size", "scan_jitter", "crop_radius"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be > 0")
        for name in ("max_points", "scan_repeats"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} = {getattr(self, name)}: must be >= 1")
        if self.scan_target not in SCAN_TARGETS:
            raise ConfigError(
                f"scaffold.scan_target = {self.scan_target!r}: choose one of "
                f"{', '.join(SCAN_TARGETS)}"
            )


def target_scaffold(target: np.ndarray, config: ScaffoldConfig = ScaffoldConfig()) -> np.ndarray:
    """(<= max_points, 3) float32: the target voxel-deduplicated at ``voxel_size`` (cell centroids),
    cut (seeded)."""
    if len(target) == 0:
        raise ScaffoldError("the target scaffold needs a non-empty completion target")
    return voxel_subsample(target, config.voxel_size, config.max_points, config.seed)


def scan_scaffold(scan: np.ndarray, config: ScaffoldConfig = ScaffoldConfig()) -> np.ndarray:
    """(<= max_points, 3) float32 from the partial scan alone, cropped to the sphere of
    ``crop_radius``."""
    base = voxel_subsample(scan, config.voxel_size).astype(np.float64)
    rng = np.random.default_rng(config.seed)
    copies = np.repeat(base, config.scan_repeats, axis=0)
    copies += rng.normal(0.0, config.scan_jitter, size=copies.shape)
    kept = copies[range_mask(copies, 0.0, config.crop_radius)]
    if len(kept) == 0:
        raise ScaffoldError(
            f"no point of the scan ({len(scan)} points) lies inside the sphere of "
            f"{config.crop_radius} m "
            "about the sensor"
        )
    return seeded_cut(kept, config.max_points, config.seed).astype(np.float32)


def evaluation_volume(config: ScaffoldConfig) -> str:
    """The volume scores are taken in, in words, for every output that reports scores."""
    return (
        f"sphere of {config.crop_radius:g} m about the sensor (3D), prediction and reference "
        "cropped alike; "
        "from the configuration, not from the reference"
    )


def in_evaluation_volume(points: np.ndarray, config: ScaffoldConfig) -> np.ndarray:
    """The points (N, >= 3) inside the evaluation volume: applied to prediction and reference
    alike."""
    points = np.asarray(points)
    return points[range_mask(points[:, :3], 0.0, config.crop_radius)]


def scaffold_targets(scaffold: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(N, 3) float32: for each scaffold point, its nearest target point (the clean point it should
    come back to). A target scaffold (a subset of the target) gets itself back."""
    nearest = knn(
        torch.from_numpy(np.ascontiguousarray(scaffold, dtype=np.float32)),
        torch.from_numpy(np.ascontiguousarray(target, dtype=np.float32)),
        1,
    )[:, 0].numpy()
    return np.ascontiguousarray(target[nearest], dtype=np.float32)


def build_scaffold(
    kind: str,
    scan: np.ndarray,
    target: np.ndarray | None = None,
    config: ScaffoldConfig = ScaffoldConfig(),
) -> np.ndarray:
    """The scaffold ``kind`` of a partial scan; ``target`` is used by the ``target`` scaffold
    only."""
    if kind == "target":
        if target is None:
            raise ScaffoldError(
                "scaffold 'target' needs the completion target (the answer) at inference time; "
                "give it, or use scaffold 'scan', which needs the partial scan only"
            )
        return target_scaffold(target, config)
    if kind == "scan":
        return scan_scaffold(scan, config)
    raise ScaffoldError(f"scaffold {kind!r}: choose one of {', '.join(SCAFFOLDS)}")


@torch.no_grad()
def densify(points: torch.Tensor, count: int, neighbours: int = 8, seed: int = 0) -> torch.Tensor:
    """(count, 3) from (N, 3): a seeded subset when count <= N, else new points on kNN edges.

    Each new point lies at a seeded fraction in [0.25, 0.75] of the way from a point to one of its
    ``neighbours`` nearest neighbours; rounds repeat on the grown cloud until ``count`` is reached.
    """
    if count < 1 or len(points) == 0:
        raise ValueError(f"densify: {count} points asked of a cloud of {len(points)}")
    generator = torch.Generator().manual_seed(seed)
    if count <= len(points):
        keep = torch.randperm(len(points), generator=generator)[:count].sort().values
        return points[keep.to(points.device)]
    while len(points) < count:
        if len(points) == 1:
            raise ValueError("densify: a single point has no neighbours to interpolate towards")
        k = min(neighbours, len(points) - 1)
        edges = knn(points, points, k + 1)[:, 1:]  # (N, k), self excluded
        missing = min(count - len(points), edges.numel())
        pick = torch.randperm(edges.numel(), generator=generator)[:missing].to(points.device)
        start, end = pick // k, edges.reshape(-1)[pick]
        fraction = (0.25 + 0.5 * torch.rand(missing, 1, generator=generator)).to(
            points.device, points.dtype
        )
        points = torch.cat([points, points[start] + fraction * (points[end] - points[start])])
    return points
