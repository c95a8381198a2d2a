"""A GPU run emulated on the CPU: bf16 autocast and the brute-force kNN that every non-CPU device
takes.

``torch.autocast("cpu", dtype=torch.bfloat16)`` puts matrix products in bf16 as CUDA autocast does,
and ``knn(..., brute_force=True)`` sends the kNN down the GPU path. Against that: the KD-tree
(double precision, the exact neighbours) and the fp32 run. The CUDA twins at the end run where a
GPU is.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest
import torch

import cdmodels.teacher.denoiser as denoiser_module
import cdmodels.teacher.encoders as encoders_module
from cdmodels.config import load_tables
from cdmodels.nn.knn import knn, knn_brute_force, knn_kdtree
from cdmodels.teacher.data import collate_pairs
from cdmodels.teacher.partial_scan import prepare_partial_scan
from cdmodels.teacher.train import SCHEMA, teacher_task, training_loss, validation_values
from cdmodels.train import to_device, with_overrides
from cdmodels.vae.model import PRESETS, VAE
from cdmodels.vae.train import training_loss as vae_training_loss
from cdmodels.vae.train import validation_values as vae_validation_values

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")

# bf16 keeps 8 bits of mantissa: a loss of a tiny random model moves by well under 5 % with it.
LOSS_RTOL = 0.05


def kitti_points(mini_root, count: int = 20000) -> torch.Tensor:
    """``count`` points of real KITTI scan 000000 as the teacher prepares it (3.5 .. 20 m)."""
    raw = np.fromfile(
        mini_root / "sequences" / "00" / "velodyne" / "000000.bin", dtype=np.float32
    ).reshape(-1, 4)
    scan = prepare_partial_scan(raw, None)
    chosen = np.random.default_rng(0).choice(len(scan), count, replace=False)
    return torch.from_numpy(scan[chosen])


def same_sets(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(Q,) bool: row i of a and of b hold the same neighbours, in whatever order."""
    return (a.sort(dim=1).values == b.sort(dim=1).values).all(dim=1)


@pytest.mark.parametrize(
    "dtype", [torch.bfloat16, torch.float16]
)  # the VAE's autocast, the teacher paper config's
def test_brute_force_under_autocast_finds_the_kdtree_neighbours_on_kitti(mini_root, dtype):
    points = kitti_points(mini_root)
    exact = knn_kdtree(points, points, 16)
    with torch.autocast("cpu", dtype=dtype):
        found = knn_brute_force(points, points, 16)
    same = same_sets(exact, found)
    assert same.all(), (
        f"only {float(same.float().mean()):.2%} of the 16-NN sets match the KD-tree's"
    )


@contextmanager
def recorded_knn(brute_force: bool = False):
    """Every kNN the teacher's encoder and denoiser ask for, in order, as (query, index) pairs; with
    ``brute_force`` each takes the GPU's brute-force path on CPU tensors too."""
    calls: list[torch.Tensor] = []

    def recording(query, reference, k):
        index = knn(query, reference, k, brute_force=brute_force)
        calls.append(index.cpu())
        return index

    saved = encoders_module.knn, denoiser_module.knn
    encoders_module.knn = denoiser_module.knn = recording
    try:
        yield calls
    finally:
        encoders_module.knn, denoiser_module.knn = saved


def teacher_batch(teacher_data):
    overrides = {
        "data.root": str(teacher_data / "gt"),
        "data.kitti_root": str(teacher_data / "kitti"),
        "data.scaffold_mix": 0.5,
    }
    tables = with_overrides(
        SCHEMA, load_tables(SCHEMA, teacher_data / "tiny.toml"), overrides, "test"
    )
    task = teacher_task(tables)
    train = collate_pairs([task.train_set[0], task.train_set[1]])
    val = collate_pairs([task.val_set[0]])
    return task.model, train, val


def teacher_pass(model, train, val, emulate: bool, device="cpu"):
    """One training step's loss and gradients and one validation, fp32 (KD-tree on CPU) or the GPU
    path."""
    model.zero_grad(set_to_none=True)
    autocast = torch.autocast(device, dtype=torch.bfloat16, enabled=emulate)
    with recorded_knn(brute_force=emulate) as calls:
        with autocast:
            loss, _ = training_loss(model, train)
        loss.backward()
        with torch.no_grad(), autocast:
            values = validation_values(model, val)
    grads = torch.cat([p.grad.flatten().float() for p in model.parameters() if p.grad is not None])
    return float(loss.detach()), grads, {k: v.float().cpu() for k, v in values.items()}, calls


def test_teacher_step_and_validation_under_bf16_emulation_match_fp32(teacher_data):
    model, train, val = teacher_batch(teacher_data)
    loss32, grads32, values32, calls32 = teacher_pass(model, train, val, emulate=False)
    loss16, grads16, values16, calls16 = teacher_pass(model, train, val, emulate=True)
    # The same neighbourhoods everywhere in the encoder and the denoiser, in training and
    # validation.
    assert len(calls16) == len(calls32) > 10
    for exact, found in zip(calls32, calls16):
        assert same_sets(exact, found).all()
    assert loss16 == pytest.approx(loss32, rel=LOSS_RTOL)
    assert float(torch.nn.functional.cosine_similarity(grads16, grads32, dim=0)) > 0.99
    for name in values32:
        torch.testing.assert_close(values16[name], values32[name], rtol=LOSS_RTOL, atol=1e-3)


def vae_pass(model, points, emulate: bool, device="cpu"):
    config = model.config
    model.zero_grad(set_to_none=True)
    with torch.autocast(device, dtype=torch.bfloat16, enabled=emulate):
        torch.manual_seed(0)  # the same latent sample in both passes
        loss, _ = vae_training_loss(config, model, {"points": points})
    loss.backward()
    with torch.no_grad(), torch.autocast(device, dtype=torch.bfloat16, enabled=emulate):
        torch.manual_seed(1)
        values = vae_validation_values(config, model, {"points": points})
    grads = torch.cat([p.grad.flatten().float() for p in model.parameters() if p.grad is not None])
    return float(loss.detach()), grads, {k: v.float().cpu() for k, v in values.items()}


def street_batch(count: int = 2, points: int = 512) -> torch.Tensor:
    rng = np.random.default_rng(0)
    clouds = [
        np.c_[rng.uniform(5, 20, points), rng.uniform(-8, 8, points), rng.uniform(-1.7, 2, points)]
        for _ in range(count)
    ]
    return torch.from_numpy(np.stack(clouds).astype(np.float32))


def test_vae_step_and_validation_under_bf16_emulation_match_fp32():
    torch.manual_seed(0)
    model = VAE(PRESETS["small"])
    points = street_batch()
    loss32, grads32, values32 = vae_pass(model, points, emulate=False)
    loss16, grads16, values16 = vae_pass(model, points, emulate=True)  # the VAE asks for no kNN
    assert loss16 == pytest.approx(loss32, rel=LOSS_RTOL)
    assert float(torch.nn.functional.cosine_similarity(grads16, grads32, dim=0)) > 0.99
    for name in values32:
        torch.testing.assert_close(values16[name], values32[name], rtol=LOSS_RTOL, atol=1e-3)


# --------------------------------------------------------------------------- the same on a real GPU


@CUDA
def test_cuda_knn_under_autocast_finds_the_kdtree_neighbours_on_kitti(mini_root):
    points = kitti_points(mini_root)
    exact = knn_kdtree(points, points, 16)
    for dtype in (torch.bfloat16, torch.float16):
        with torch.autocast("cuda", dtype=dtype):
            found = knn(points.cuda(), points.cuda(), 16).cpu()
        assert same_sets(exact, found).all()


@CUDA
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_cuda_teacher_step_and_validation_match_cpu_fp32(teacher_data, dtype):
    model, train, val = teacher_batch(teacher_data)
    loss32, grads32, values32, calls32 = teacher_pass(model, train, val, emulate=False)
    cuda = torch.device("cuda")
    model.to(cuda).zero_grad(set_to_none=True)
    with recorded_knn() as calls:
        with torch.autocast("cuda", dtype=dtype):
            loss, _ = training_loss(model, to_device(train, cuda))
        loss.backward()
        with torch.no_grad(), torch.autocast("cuda", dtype=dtype):
            values = validation_values(model, to_device(val, cuda))
    for exact, found in zip(calls32, calls):
        assert same_sets(exact, found).all()
    assert float(loss) == pytest.approx(loss32, rel=LOSS_RTOL)
    for name in values32:
        torch.testing.assert_close(
            values[name].float().cpu(), values32[name], rtol=LOSS_RTOL, atol=1e-3
        )


@CUDA
def test_cuda_vae_step_and_validation_match_cpu_fp32():
    torch.manual_seed(0)
    model = VAE(PRESETS["small"])
    points = street_batch()
    _, _, values32 = vae_pass(model, points, emulate=False)
    _, _, values = vae_pass(model.cuda(), points.cuda(), emulate=True, device="cuda")
    for name in (
        "chamfer_m2",
        "kl",
    ):  # through the posterior mean: no random draw that differs by device
        torch.testing.assert_close(values[name], values32[name], rtol=LOSS_RTOL, atol=1e-3)
