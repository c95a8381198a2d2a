from __future__ import annotations

import numpy as np
import pytest
import torch

from cdmodels.evaluation.metrics import squared_chamfer
from cdmodels.nn.chamfer import chamfer_loss


def dense_chamfer(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Plain autograd reference on the full (B, N, M) matrix of squared distances."""
    squared = (pred[:, :, None, :] - target[:, None, :, :]).square().sum(-1)
    return 0.5 * (squared.min(dim=1).values.mean(-1) + squared.min(dim=2).values.mean(-1))


@pytest.fixture
def batch():
    generator = torch.Generator().manual_seed(3)
    pred = torch.randn(3, 300, 3, generator=generator) * 10
    target = torch.randn(3, 450, 3, generator=generator) * 10
    return pred, target


def test_loss_equals_kd_tree_squared_chamfer(batch):
    pred, target = batch
    # Far from the origin on purpose: a |a|^2 + |b|^2 - 2ab expansion would lose the digits here.
    pred, target = pred + 40.0, target + 40.0
    losses = chamfer_loss(pred, target, reduction="none")
    assert losses.shape == (3,) and losses.dtype == torch.float32
    expected = [squared_chamfer(pred[b].numpy(), target[b].numpy()) for b in range(3)]
    np.testing.assert_allclose(losses.numpy(), expected, rtol=1e-5)
    assert chamfer_loss(pred, target).item() == pytest.approx(np.mean(expected), rel=1e-5)


def test_loss_on_the_three_point_example():
    pred = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 2, 0]]])
    target = torch.tensor([[[0.0, 0, 0], [1, 1, 0]]])
    assert chamfer_loss(pred, target).item() == pytest.approx(0.75)
    assert chamfer_loss(pred, pred).item() == 0.0


def test_gradient_passes_gradcheck():
    generator = torch.Generator().manual_seed(0)
    pred = torch.randn(2, 5, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    target = torch.randn(2, 7, 3, generator=generator, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda p, t: chamfer_loss(p, t, reduction="none", chunk_size=2), (pred, target)
    )


def test_value_and_gradient_match_dense_autograd(batch):
    pred, target = (cloud.clone().requires_grad_() for cloud in batch)
    chamfer_loss(pred, target).backward()
    dense_pred, dense_target = (cloud.clone().requires_grad_() for cloud in batch)
    dense_chamfer(dense_pred, dense_target).mean().backward()
    torch.testing.assert_close(pred.grad, dense_pred.grad, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(target.grad, dense_target.grad, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("chunk_size", [1, 7, 299, 300, 10_000])
def test_chunking_changes_nothing(batch, chunk_size):
    results = []
    for size in (None, chunk_size):
        pred, target = (cloud.clone().requires_grad_() for cloud in batch)
        losses = chamfer_loss(pred, target, reduction="none", chunk_size=size)
        losses.sum().backward()
        results.append((losses.detach(), pred.grad, target.grad))
    for unchunked, chunked in zip(*results):
        assert torch.equal(unchunked, chunked)


def test_autograd_keeps_no_distance_matrix():
    """What autograd saves for backward is O(B (N + M)), not the (B, N, M) distances."""
    generator = torch.Generator().manual_seed(1)
    pred = torch.randn(2, 800, 3, generator=generator, requires_grad=True)
    target = torch.randn(2, 2000, 3, generator=generator, requires_grad=True)
    saved: list[int] = []

    def pack(tensor):
        saved.append(tensor.numel())
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        loss = chamfer_loss(pred, target)
    loss.backward()
    assert sum(saved) <= 2 * 4 * (800 + 2000)  # inputs (x, y, z) and one index a point
    assert pred.grad is not None and target.grad is not None


def test_autocast_computes_in_float32(batch):
    pred, target = batch
    plain = chamfer_loss(pred, target)
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        cast = chamfer_loss(pred, target)
    assert cast.dtype == torch.float32
    assert torch.equal(plain, cast)
    half_pred = pred.to(torch.bfloat16).requires_grad_()
    with torch.autocast(device_type="cpu", dtype=torch.bfloat16):
        loss = chamfer_loss(half_pred, target)
    loss.backward()
    assert loss.dtype == torch.float32 and half_pred.grad.dtype == torch.bfloat16
    assert loss.item() == pytest.approx(
        chamfer_loss(half_pred.detach().float(), target).item(), rel=1e-6
    )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_under_autocast_matches_cpu(batch):
    pred, target = batch
    with torch.autocast(device_type="cuda", dtype=torch.float16):
        loss = chamfer_loss(pred.cuda(), target.cuda(), reduction="none")
    torch.testing.assert_close(
        loss.cpu(), chamfer_loss(pred, target, reduction="none"), rtol=1e-5, atol=0
    )


@pytest.mark.parametrize(
    ("pred_shape", "target_shape", "message"),
    [
        ((2, 5, 2), (2, 5, 3), r"pred: expected a \(B, N, 3\)"),
        ((5, 3), (2, 5, 3), r"pred: expected a \(B, N, 3\)"),
        ((2, 5, 3), (2, 0, 3), "target: the clouds are empty"),
        ((2, 5, 3), (3, 5, 3), "batch sizes must match"),
        ((0, 5, 3), (0, 5, 3), "batch size 0"),
    ],
)
def test_bad_shapes_raise_clear_errors(pred_shape, target_shape, message):
    with pytest.raises(ValueError, match=message):
        chamfer_loss(torch.zeros(pred_shape), torch.zeros(target_shape))


def test_bad_arguments_raise_clear_errors(batch):
    pred, target = batch
    with pytest.raises(ValueError, match="reduction"):
        chamfer_loss(pred, target, reduction="sum")
    with pytest.raises(ValueError, match="chunk_size"):
        chamfer_loss(pred, target, chunk_size=0)
    with pytest.raises(ValueError, match="floating-point"):
        chamfer_loss(pred.long(), target)
