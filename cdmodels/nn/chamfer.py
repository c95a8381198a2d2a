"""Differentiable squared Chamfer loss for training, the torch twin of metrics.squared_chamfer.

loss_b = 1/2 (mean_m min_n |t_m - p_n|^2 + mean_n min_m |p_n - t_m|^2), per batch element b.

Memory stays bounded: the forward pass walks pred in chunks of rows, computes each chunk's
(chunk, M) distances once and reduces them in both directions (row minima for pred -> target,
a running column minimum for target -> pred). Autograd keeps only the two argmin index arrays,
(B, N) and (B, M); the backward pass gathers the matched points again, so nothing of size N x M
outlives a chunk. Distances are exact differences (no |a|^2 + |b|^2 - 2ab expansion, which loses
every digit of a 1 cm distance at 50 m range in float32), computed in float32 at least, with
autocast switched off inside.
"""

from __future__ import annotations

import torch
from torch import Tensor

# Elements of one (chunk, M) distance block: 2^24 float32 = 64 MiB.
CHUNK_ELEMENTS = 1 << 24
REDUCTIONS = ("mean", "none")


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def nearest_indices(pred: Tensor, target: Tensor, chunk_size: int) -> tuple[Tensor, Tensor]:
    """Argmin indices without gradient: (B, N) nearest target of each pred point, (B, M) nearest
    pred of each target."""
    batch, num_pred, _ = pred.shape
    num_target = target.shape[1]
    pred_to_target = torch.empty(batch, num_pred, dtype=torch.long, device=pred.device)
    target_to_pred = torch.empty(batch, num_target, dtype=torch.long, device=pred.device)
    for b in range(batch):
        best = torch.full((num_target,), float("inf"), dtype=pred.dtype, device=pred.device)
        for start in range(0, num_pred, chunk_size):
            rows = pred[b, start : start + chunk_size]
            distances = torch.cdist(
                rows, target[b], compute_mode="donot_use_mm_for_euclid_dist"
            )  # (chunk, M)
            pred_to_target[b, start : start + len(rows)] = distances.argmin(dim=1)
            column_min, column_arg = distances.min(dim=0)
            closer = column_min < best  # strict: the first chunk wins ties, like argmin
            best = torch.where(closer, column_min, best)
            target_to_pred[b] = torch.where(closer, column_arg + start, target_to_pred[b])
    return pred_to_target, target_to_pred


def _gather(points: Tensor, index: Tensor) -> Tensor:
    """points (B, K, 3) at index (B, L) -> (B, L, 3)."""
    return torch.gather(points, 1, index.unsqueeze(-1).expand(-1, -1, 3))


class _SquaredChamfer(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pred: Tensor, target: Tensor, chunk_size: int) -> Tensor:
        dtype = _compute_dtype(pred.dtype)
        with torch.autocast(device_type=pred.device.type, enabled=False):
            pred_c = pred.detach().to(dtype)
            target_c = target.detach().to(dtype)
            pred_to_target, target_to_pred = nearest_indices(pred_c, target_c, chunk_size)
            pred_residual = pred_c - _gather(target_c, pred_to_target)  # (B, N, 3)
            target_residual = target_c - _gather(pred_c, target_to_pred)  # (B, M, 3)
            loss = 0.5 * (
                target_residual.square().sum(-1).mean(-1) + pred_residual.square().sum(-1).mean(-1)
            )
        ctx.save_for_backward(pred, target, pred_to_target, target_to_pred)
        return loss  # (B,)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_loss: Tensor) -> tuple[Tensor | None, Tensor | None, None]:
        pred, target, pred_to_target, target_to_pred = ctx.saved_tensors
        dtype = _compute_dtype(pred.dtype)
        with torch.autocast(device_type=pred.device.type, enabled=False):
            pred_c = pred.to(dtype)
            target_c = target.to(dtype)
            scale = grad_loss.to(dtype).view(-1, 1, 1)
            # d/dp 1/2 mean_n |p_n - t_b(n)|^2 = (p_n - t_b(n)) / N, and likewise for the target
            # term.
            pred_residual = (pred_c - _gather(target_c, pred_to_target)) * (scale / pred.shape[1])
            target_residual = (target_c - _gather(pred_c, target_to_pred)) * (
                scale / target.shape[1]
            )
            grad_pred = pred_residual.clone()
            grad_pred.scatter_add_(
                1, target_to_pred.unsqueeze(-1).expand(-1, -1, 3), -target_residual
            )
            grad_target = target_residual.clone()
            grad_target.scatter_add_(
                1, pred_to_target.unsqueeze(-1).expand(-1, -1, 3), -pred_residual
            )
        return (
            grad_pred.to(pred.dtype) if ctx.needs_input_grad[0] else None,
            grad_target.to(target.dtype) if ctx.needs_input_grad[1] else None,
            None,
        )


def chamfer_loss(
    pred: Tensor, target: Tensor, reduction: str = "mean", chunk_size: int | None = None
) -> Tensor:
    """Squared Chamfer distance (m^2) of pred (B, N, 3) against target (B, M, 3).

    reduction "mean": scalar mean over the batch; "none": (B,). chunk_size: pred rows per distance
    block (default: as many as fit 2^24 distances). Equals metrics.squared_chamfer(pred[b],
    target[b]).
    """
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    for name, cloud in (("pred", pred), ("target", target)):
        if cloud.ndim != 3 or cloud.shape[-1] != 3:
            raise ValueError(
                f"{name}: expected a (B, N, 3) tensor of x, y, z, got shape {tuple(cloud.shape)}"
            )
        if cloud.shape[1] == 0:
            raise ValueError(
                f"{name}: the clouds are empty; the Chamfer loss needs at least one point each"
            )
        if not cloud.is_floating_point():
            raise ValueError(f"{name}: expected floating-point coordinates, got {cloud.dtype}")
    if pred.shape[0] != target.shape[0]:
        raise ValueError(
            f"pred holds {pred.shape[0]} clouds but target {target.shape[0]}; the batch sizes must "
            "match"
        )
    if pred.shape[0] == 0:
        raise ValueError("pred and target hold no clouds (batch size 0)")
    if pred.device != target.device:
        raise ValueError(
            f"pred is on {pred.device} but target on {target.device}; move them to one device"
        )
    if chunk_size is None:
        chunk_size = max(1, CHUNK_ELEMENTS // target.shape[1])
    elif chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive number of rows, got {chunk_size}")
    losses = _SquaredChamfer.apply(pred, target, chunk_size)
    return losses.mean() if reduction == "mean" else losses
