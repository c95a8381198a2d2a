from __future__ import annotations

import inspect
import math

import numpy as np
import torch

from cdmodels.nn.knn import knn
from cdmodels.teacher.denoiser import DenoiserConfig, LocalAttention, PointUNet
from cdmodels.teacher.diffusion import CosineSchedule
from cdmodels.teacher.model import Teacher, TeacherConfig, parameter_counts


def test_paper_denoiser_has_8_9_million_parameters() -> None:
    counts = parameter_counts(TeacherConfig.preset("paper"))
    assert abs(counts["denoiser"] - 8.9e6) <= 0.05 * 8.9e6
    parts = [value for key, value in counts.items() if key.startswith("denoiser.")]
    assert sum(parts) == counts["denoiser"]
    with torch.device("meta"):
        direct = PointUNet(DenoiserConfig(), 256, CosineSchedule())
    assert sum(p.numel() for p in direct.parameters()) == counts["denoiser"]


def test_denoiser_sees_no_target_argument() -> None:
    assert list(inspect.signature(PointUNet.forward).parameters) == [
        "self",
        "x_t",
        "t",
        "scan",
        "scan_features",
    ]


def _frame(count: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-4, 4, (count, 2)), np.full(count, -1.5)]
    return torch.from_numpy(ground + rng.normal(0, 0.05, ground.shape))


def test_no_leak_the_clean_target_changes_nothing_for_the_same_x_t() -> None:
    torch.manual_seed(0)
    teacher = Teacher(TeacherConfig.preset("small")).double()
    scan = _frame(300, seed=1)
    target_a, target_b = _frame(500, seed=2), _frame(500, seed=3) + torch.tensor([0.0, 0.0, 0.7])
    t = 200
    noise_a = torch.randn(500, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    signal, sigma = teacher.schedule.signal_noise(t, target_a)
    x_t = signal * target_a + sigma * noise_a
    noise_b = (x_t - signal * target_b) / sigma  # the noise that makes target_b give the same x_t
    # Through the training forward, the path the training loop takes: target scaffolds (scaffold =
    # x0).
    out = teacher(
        [scan, scan], [target_a, target_b], [target_a, target_b], [noise_a, noise_b], [t, t]
    )
    torch.testing.assert_close(out["x_t"][0], out["x_t"][1], rtol=0, atol=1e-12)
    torch.testing.assert_close(out["eps_hat"][0], out["eps_hat"][1], rtol=0, atol=1e-9)
    assert (
        abs(out["frame_loss"][0].item() - out["frame_loss"][1].item()) > 0.1
    )  # the targets differ, so do the losses
    # A scan scaffold: the same scaffold and noise with another clean x0 changes the loss, not the
    # output.
    scan_view = teacher(
        [scan, scan], [target_a, target_a], [target_a, target_b], [noise_a, noise_a], [t, t]
    )
    torch.testing.assert_close(scan_view["eps_hat"][0], scan_view["eps_hat"][1], rtol=0, atol=1e-9)
    assert abs(scan_view["frame_loss"][0].item() - scan_view["frame_loss"][1].item()) > 0.1
    # control: the output does follow x_t, so the equalities above are not a constant network's
    other = teacher([scan], [target_b], [target_b], [noise_a], [t])
    assert (other["eps_hat"][0] - out["eps_hat"][0]).abs().max().item() > 1e-3


def test_denoiser_output_shape_and_dependence_on_t_and_scan() -> None:
    torch.manual_seed(0)
    teacher = Teacher(TeacherConfig.preset("small"))
    scan, x_t = _frame(200, 5).float(), _frame(400, 6).float()
    features = teacher.encode(scan)
    with torch.no_grad():
        eps = teacher.denoise(x_t, 200, scan, features)
        other_t = teacher.denoise(x_t, 600, scan, features)
        other_scan = teacher.denoise(x_t, 200, scan + 0.3, features)
    assert eps.shape == (400, 3) and torch.isfinite(eps).all()
    assert (eps - other_t).abs().max() > 1e-4 and (eps - other_scan).abs().max() > 1e-4
    tiny = teacher.denoise(x_t[:5], 10, scan, features)  # fewer points than neighbours and strides
    assert tiny.shape == (5, 3) and torch.isfinite(tiny).all()


def test_knn_attention_matches_a_brute_force_loop() -> None:
    torch.manual_seed(0)
    channels, heads, k = 8, 2, 5
    attention = LocalAttention(channels, heads).double()
    points = torch.randn(12, 3, dtype=torch.float64)
    features = torch.randn(12, channels, dtype=torch.float64)
    neighbours = knn(points, points, k)
    offsets = points[neighbours] - points[:, None]
    fast = attention(features, neighbours, offsets)

    distance = np.linalg.norm(points.numpy()[:, None] - points.numpy()[None], axis=-1)
    head_dim = channels // heads
    q, key, value = attention.qkv(features).split(channels, dim=1)
    expected = torch.zeros(12, channels, dtype=torch.float64)
    for i in range(12):
        nearest = np.argsort(distance[i])[:k]
        assert set(nearest.tolist()) == set(neighbours[i].tolist())
        for h in range(heads):
            part = slice(h * head_dim, (h + 1) * head_dim)
            logits, values = [], []
            for j in nearest:
                encoding = attention.position(points[j] - points[i])[part]
                logits.append(torch.dot(q[i, part], key[j, part] + encoding) / math.sqrt(head_dim))
                values.append(value[j, part] + encoding)
            weights = torch.softmax(torch.stack(logits), dim=0)
            expected[i, part] = (weights[:, None] * torch.stack(values)).sum(0)
    torch.testing.assert_close(fast, attention.proj(expected), rtol=1e-10, atol=1e-12)


def test_positions_undo_the_signal_shrink_at_t_200() -> None:
    teacher = Teacher(TeacherConfig.preset("small"))
    x0 = torch.tensor([[20.0, 0.0, 0.0]])
    x_t = teacher.schedule.q_sample(x0, 200, torch.zeros_like(x0))  # 18.95 m: shrunk by 1 m
    position = teacher.denoiser.positions(x_t, 200)
    assert abs(position[0, 0].item() - 20.0) < 0.03
    assert teacher.denoiser.positions(torch.tensor([[1.0, 0, 0]]), 999).abs().max() < 0.01
