from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch

from cdmodels.evaluation.metrics import squared_chamfer
from cdmodels.vae.model import (
    PRESETS,
    VAE,
    VAEConfig,
    denormalize,
    kl_divergence,
    normalize,
    parameter_counts,
    reparameterize,
    vae_loss,
)

SMALL = PRESETS["small"]


def street_frame(rng: np.random.Generator, count: int = 4000) -> np.ndarray:
    """A street-like cloud in metres: road plane, two facades, three parked-car boxes, a pole."""

    def plane(n, origin, u, v):
        a, b = rng.random((2, n, 1))
        return origin + a * u + b * v

    def box(n, lo, hi):
        faces = []
        for axis in range(3):
            for side in (lo, hi):
                p = rng.uniform(lo, hi, size=(n // 6, 3))
                p[:, axis] = side[axis]
                faces.append(p)
        return np.concatenate(faces)

    parts = [
        plane(
            count * 4 // 10,
            np.array([-20.0, -8, -1.7]),
            np.array([40.0, 0, 0]),
            np.array([0, 16.0, 0]),
        ),
        plane(
            count * 2 // 10,
            np.array([-20.0, -8, -1.7]),
            np.array([40.0, 0, 0]),
            np.array([0, 0, 9.0]),
        ),
        plane(
            count * 2 // 10,
            np.array([-20.0, 8, -1.7]),
            np.array([40.0, 0, 0]),
            np.array([0, 0, 12.0]),
        ),
        *(
            box(count // 20, np.array([x, -6.0, -1.7]), np.array([x + 4.3, -4.2, -0.2]))
            for x in (-12.0, -3.0, 9.0)
        ),
        plane(
            count // 20, np.array([5.0, 6.0, -1.7]), np.array([0.0, 0.2, 0]), np.array([0, 0, 6.0])
        ),
    ]
    return np.concatenate(parts).astype(np.float32)


def test_shapes_of_every_stage():
    torch.manual_seed(0)
    model = VAE(SMALL)
    points = torch.randn(2, 300, 3)
    mu, logvar = model.encode(points)
    assert mu.shape == logvar.shape == (2, SMALL.num_tokens, SMALL.latent_dim)
    assert model.decode(mu).shape == (2, SMALL.decoder_points, 3)
    pred, mu2, _ = model(points)
    assert pred.shape == (2, SMALL.decoder_points, 3) and torch.equal(mu, mu2)
    assert model.reconstruct(points * 10).shape == (2, SMALL.decoder_points, 3)


def test_kl_matches_a_hand_computation():
    # mu = 1, log sigma^2 = 0: 1/2 per number; mu = 0, sigma^2 = 4: (3 - ln 4) / 2; N(0, 1): 0.
    mu = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    logvar = torch.tensor([[[0.0, math.log(4.0)], [0.0, 0.0]]])
    total = 0.5 + (3 - math.log(4.0)) / 2
    assert kl_divergence(mu, logvar, "sum").item() == pytest.approx(total, rel=1e-6)
    assert kl_divergence(mu, logvar, "mean").item() == pytest.approx(total / 4, rel=1e-6)
    two = kl_divergence(
        torch.cat([mu, torch.zeros_like(mu)]), torch.cat([logvar, torch.zeros_like(logvar)]), "sum"
    )
    assert two.tolist() == pytest.approx([total, 0.0], abs=1e-6)


def test_loss_is_chamfer_plus_beta_kl_by_hand():
    """Two frames of a few points and posteriors whose KL has a closed form, worked out by hand."""
    pred = torch.tensor([[[0.0, 0, 0], [1, 0, 0]], [[0.0, 0, 0], [0, 0, 0]]])
    target = torch.tensor(
        [[[0.0, 0, 0], [0, 2, 0], [3, 0, 0]], [[0.0, 0, 1], [0, 0, -3], [0, 0, 1]]]
    )
    # Frame 0: pred -> target squared distances 0, 1 (mean 1/2); target -> pred 0, 4, 4 (mean 8/3).
    # Frame 1: pred -> target 1, 1 (mean 1); target -> pred 1, 9, 1 (mean 11/3).
    # Chamfer = half the sum of the two means: 19/12 and 7/3; their batch mean 47/24.
    chamfer = 47 / 24
    # KL(N(mu, s^2) || N(0, 1)) = ln(1/s) + (s^2 + mu^2)/2 - 1/2 per latent number: mu = 1, s = 1
    # gives 1/2; mu = 0, s^2 = 4 gives 3/2 - ln 2; mu = 0, s = 1 gives 0. Frame 0 holds one of each
    # of the
    # first two among its 2 x 2 numbers, frame 1 only zeros: summed per frame 2 - ln 2 and 0.
    mu = torch.zeros(2, 2, 2)
    logvar = torch.zeros(2, 2, 2)
    mu[0, 0, 0] = 1.0
    logvar[0, 0, 1] = math.log(4.0)
    kl_sum = (2 - math.log(2)) / 2  # batch mean of the per-frame sums
    for reduction, kl in (("sum", kl_sum), ("mean", kl_sum / 4)):
        loss, terms = vae_loss(
            VAEConfig(beta=0.25, kl_reduction=reduction), pred, target, mu, logvar
        )
        assert terms["chamfer"].item() == pytest.approx(chamfer, rel=1e-6)
        assert terms["kl"].item() == pytest.approx(kl, rel=1e-6)
        assert loss.item() == pytest.approx(chamfer + 0.25 * kl, rel=1e-6)


def test_kl_matches_torch_distributions():
    torch.manual_seed(1)
    mu, logvar = (
        torch.randn(3, 4, 5, dtype=torch.float64),
        torch.randn(3, 4, 5, dtype=torch.float64),
    )
    posterior = torch.distributions.Normal(mu, (0.5 * logvar).exp())
    prior = torch.distributions.Normal(torch.zeros_like(mu), torch.ones_like(mu))
    reference = torch.distributions.kl_divergence(posterior, prior).flatten(1).sum(dim=1)  # (B,)
    torch.testing.assert_close(kl_divergence(mu, logvar, "sum"), reference)
    torch.testing.assert_close(kl_divergence(mu, logvar, "mean"), reference / 20)


def test_normalisation_round_trip_and_isotropy():
    rng = np.random.default_rng(2)
    points = torch.from_numpy(rng.normal(size=(2, 500, 3)) * [20.0, 5.0, 1.0] + [100.0, -30.0, 2.0])
    normalized, norm = normalize(points)
    assert normalized.abs().amax(dim=(1, 2)).tolist() == pytest.approx([1.0, 1.0])
    assert normalized.mean(dim=1).abs().max().item() < 1e-12
    assert torch.allclose(denormalize(normalized, norm), points, atol=1e-10)
    # one scale for all three axes: distances shrink by the same factor in every direction
    d_raw = torch.cdist(points[0, :20], points[0, :20])
    d_norm = torch.cdist(normalized[0, :20], normalized[0, :20])
    assert torch.allclose(d_norm * norm.scale[0, 0, 0], d_raw, atol=1e-9)


def test_reparameterisation_uses_sigma_exp_half_logvar():
    mu = torch.tensor([0.5, -1.0])
    logvar = torch.tensor([math.log(4.0), math.log(0.25)])
    noise = torch.tensor([1.0, 2.0])
    assert reparameterize(mu, logvar, noise).tolist() == pytest.approx(
        [0.5 + 2.0, -1.0 + 0.5 * 2.0]
    )
    torch.manual_seed(3)
    samples = reparameterize(mu.expand(200_000, 2), logvar.expand(200_000, 2))
    assert samples.std(dim=0).tolist() == pytest.approx([2.0, 0.5], rel=0.01)


def test_paper_config_counts_7107523_parameters_without_allocating():
    counts = parameter_counts(VAEConfig())
    assert counts["total"] == 7_107_523
    assert counts == {
        "encoder": 283_520,
        "pooler": 798_464,
        "posterior": 16_448,
        "latent_projection": 8_448,
        "decoder_queries": 2_048_000,
        "decoder_blocks": 3_951_360,
        "head": 1_283,
        "total": 7_107_523,
    }
    small = parameter_counts(SMALL)
    assert small["total"] == sum(p.numel() for p in VAE(SMALL).parameters())
    assert sum(v for k, v in small.items() if k != "total") == small["total"]


def test_reconstruct_works_in_metres_through_the_posterior_mean():
    torch.manual_seed(4)
    model = VAE(SMALL).eval()
    points = torch.from_numpy(street_frame(np.random.default_rng(4), 1000)).unsqueeze(0)
    first = model.reconstruct(points)
    assert torch.equal(first, model.reconstruct(points))  # deterministic: z = mu
    # The per-frame normalisation makes the output follow any shift and scale of the input.
    moved = model.reconstruct(points * 3.0 + torch.tensor([50.0, -7.0, 1.0]))
    assert torch.allclose(moved, first * 3.0 + torch.tensor([50.0, -7.0, 1.0]), atol=1e-3)
    normalized, norm = normalize(points)
    mu, _ = model.encode(normalized)
    assert torch.allclose(first, denormalize(model.decode(mu), norm))
    assert not torch.equal(model.reconstruct(points, sample=True), first)


def _optimize(
    model: VAE,
    config: VAEConfig,
    optimizer: torch.optim.Optimizer,
    normalized: torch.Tensor,
    steps: int,
) -> None:
    """Plain full-batch steps on normalised clouds (the real loop is tested in test_train.py)."""
    for _ in range(steps):
        pred, mu, logvar = model(normalized)
        loss, _ = vae_loss(config, pred, normalized, mu, logvar)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()


@pytest.mark.slow
def test_a_small_vae_overfits_one_street_frame():
    torch.manual_seed(5)
    frame = torch.from_numpy(street_frame(np.random.default_rng(5), 2000)).unsqueeze(
        0
    )  # (1, 2000, 3) metres
    config = VAEConfig(
        encoder_widths=(32, 64, 64),
        num_tokens=8,
        latent_dim=8,
        ffn_hidden=128,
        decoder_points=512,
        decoder_blocks=2,
    )
    model = VAE(config)

    def score() -> float:
        return squared_chamfer(model.reconstruct(frame)[0].numpy(), frame[0].numpy())

    before = score()
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    normalized, _ = normalize(frame)
    start, after, step = time.perf_counter(), before, 0
    while after >= before / 10 and time.perf_counter() - start < 60:
        _optimize(model, config, optimizer, normalized, 20)
        step += 20
        after = score()
    assert after < before / 10, f"squared CD {before:.3f} -> {after:.3f} m^2 in {step} steps"


def _shapes(rng: np.random.Generator, count: int) -> torch.Tensor:
    """A sphere, a cube's surface, a flat strip and a torus: (4, count, 3), each on its own
    scale."""
    sphere = rng.normal(size=(count, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    cube = rng.uniform(-1, 1, (count, 3))
    face = rng.integers(0, 3, count)
    cube[np.arange(count), face] = np.sign(cube[np.arange(count), face])
    strip = np.column_stack(
        [rng.uniform(-1, 1, count), 0.3 * rng.uniform(-1, 1, count), np.zeros(count)]
    )
    t, u = rng.uniform(0, 2 * np.pi, (2, count))
    torus = np.column_stack(
        [(1 + 0.3 * np.cos(u)) * np.cos(t), (1 + 0.3 * np.cos(u)) * np.sin(t), 0.3 * np.sin(u)]
    )
    return torch.from_numpy(np.stack([sphere, cube, strip, torus]).astype(np.float32))


@pytest.mark.slow
def test_each_frame_decodes_from_its_own_posterior_mean():
    """The latent carries the frame: trained on four different shapes, each shape's posterior mean
    decodes closer to that shape than to any other (a collapsed posterior decodes one blur)."""
    torch.manual_seed(6)
    shapes = _shapes(np.random.default_rng(6), 512)
    model = VAE(SMALL)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    normalized, _ = normalize(shapes)
    _optimize(model, SMALL, optimizer, normalized, 250)
    decoded = model.reconstruct(shapes)
    distances = np.array(
        [
            [squared_chamfer(decoded[i].numpy(), shapes[j].numpy()) for j in range(4)]
            for i in range(4)
        ]
    )
    assert (distances.argmin(axis=1) == np.arange(4)).all(), distances


def test_sensor_normalisation_divides_by_the_radius_and_keeps_the_place():
    points = torch.tensor([[[10.0, -4.0, 2.0], [30.0, 6.0, -1.0]]])
    model = VAE(VAEConfig(**{**SMALL.__dict__, "sensor_radius": 20.0}))
    normalized, norm = model.normalize(points)
    assert torch.allclose(normalized, torch.tensor([[[0.5, -0.2, 0.1], [1.5, 0.3, -0.05]]]))
    assert torch.allclose(denormalize(normalized, norm), points)
    # Not centred: the same cloud 5 m further along x is 0.25 further along x.
    shifted, _ = model.normalize(points + torch.tensor([5.0, 0.0, 0.0]))
    assert torch.allclose(shifted - normalized, torch.tensor([0.25, 0.0, 0.0]).expand(1, 2, 3))
    # The paper's model centres each frame on its mean.
    assert torch.allclose(VAE(SMALL).normalize(points)[0].mean(dim=1), torch.zeros(1, 3), atol=1e-6)


def test_fourier_features_by_hand():
    from cdmodels.vae.model import fourier_features

    x = torch.tensor([[0.25, -0.5, 1.0]])
    got = fourier_features(x, 2)
    angles = [math.pi * f * v for v in (0.25, -0.5, 1.0) for f in (1, 2)]
    expected = [0.25, -0.5, 1.0] + [math.sin(a) for a in angles] + [math.cos(a) for a in angles]
    assert got.shape == (1, 15)
    assert torch.allclose(got[0], torch.tensor(expected), atol=1e-6)
    assert fourier_features(x, 0) is x


def test_options_keep_the_paper_count_unless_chosen():
    paper = PRESETS["paper"]
    assert (paper.sensor_radius, paper.fourier_frequencies, paper.sectors) == (0.0, 0, 0)
    assert parameter_counts(VAEConfig(sensor_radius=20.0, sectors=8))["total"] == 7_107_523
    # Fourier features widen only the first Linear and its skip: 2 x 36 x 128 more weights.
    assert parameter_counts(VAEConfig(fourier_frequencies=6))["total"] == 7_107_523 + 2 * 36 * 128


@pytest.mark.parametrize("field, value", [("sectors", 3), ("sectors", -1), ("sensor_radius", -1.0)])
def test_bad_options_are_refused(field, value):
    from cdmodels.errors import ConfigError

    with pytest.raises(ConfigError, match=f"model.{field}"):
        VAEConfig(**{**SMALL.__dict__, field: value})


def test_a_sector_token_reads_only_its_sector_and_a_decoded_point_only_its_tokens():
    """With 4 sectors of 8 tokens, moving points of one quadrant changes only that quadrant's two
    tokens, and changing one token's latent moves only the decoded points of its sector."""
    torch.manual_seed(0)
    config = VAEConfig(**{**SMALL.__dict__, "sectors": 4, "sensor_radius": 20.0})
    model = VAE(config).eval()
    rng = np.random.default_rng(0)
    angles = rng.uniform(-math.pi, math.pi, 256)
    radii = rng.uniform(0.2, 0.9, 256)
    points = np.stack([radii * np.cos(angles), radii * np.sin(angles), rng.uniform(-1, 1, 256)], 1)
    moved = points.copy()
    # Sectors are quarters of [-pi, pi): sector 2 holds azimuths in [0, pi/2).
    quadrant = (angles >= 0) & (angles < math.pi / 2)
    moved[quadrant, 2] += 0.3
    with torch.no_grad():
        mu, _ = model.encode(torch.tensor(points, dtype=torch.float32)[None])
        mu_moved, _ = model.encode(torch.tensor(moved, dtype=torch.float32)[None])
        changed = (mu - mu_moved).abs().amax(dim=2)[0] > 1e-6
        assert changed.tolist() == [False, False, False, False, True, True, False, False]

        z = torch.randn(1, 8, 8)
        nudged = z.clone()
        nudged[0, 1] += 1.0  # token 1: sector 0
        moved_points = (model.decode(z) - model.decode(nudged)).abs().amax(dim=2)[0] > 1e-6
    expected = torch.arange(512) * 4 // 512 == 0  # decoded points 0-127: sector 0
    assert torch.equal(moved_points, expected)


def test_free_bits_floor_each_numbers_batch_mean_kl_by_hand():
    """Batch-mean KL per number of the hand example above: 1/4 at [0, 0], (3/2 - ln 2)/2 = 0.403
    at [0, 1], 0 at the two others. With a floor of 0.3 nats the term is 0.3 + 0.403 + 0.3 + 0.3,
    summed (or over 4 numbers for "mean"); the logged KL stays the KL."""
    pred = torch.zeros(2, 1, 3)
    target = torch.zeros(2, 1, 3)
    mu = torch.zeros(2, 2, 2)
    logvar = torch.zeros(2, 2, 2)
    mu[0, 0, 0] = 1.0
    logvar[0, 0, 1] = math.log(4.0)
    second = (1.5 - math.log(2)) / 2
    for reduction, scale in (("sum", 1.0), ("mean", 0.25)):
        config = VAEConfig(beta=2.0, kl_reduction=reduction, free_bits=0.3)
        loss, terms = vae_loss(config, pred, target, mu, logvar)
        assert loss.item() == pytest.approx(2.0 * scale * (0.9 + second), rel=1e-6)
        assert terms["kl"].item() == pytest.approx(scale * (0.25 + second), rel=1e-6)
