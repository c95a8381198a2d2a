from __future__ import annotations

import math

import pytest
import torch

from cdmodels.teacher.diffusion import CosineSchedule, DiffusionConfig, cosine_betas


@pytest.fixture(scope="module")
def schedule() -> CosineSchedule:
    return CosineSchedule(DiffusionConfig())


def test_alpha_bar_at_200_matches_the_method_and_the_paper(schedule: CosineSchedule) -> None:
    alpha_bar = schedule.alpha_bar[200].item()
    assert abs(alpha_bar - 0.898) <= 0.002  # docs/method.md section 4
    assert abs(alpha_bar - 0.897) <= 0.0005  # the paper's figure, with t counted from 0
    assert abs(alpha_bar / (1 - alpha_bar) - 8.7) < 0.1  # the paper's SNR


def test_alpha_bar_is_the_product_of_the_clipped_betas_by_hand() -> None:
    T, s = 1000, 0.008
    f = lambda t: math.cos((t / T + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    product = 1.0
    for i in range(201):
        beta = min(max(1 - f(i + 1) / f(i), 1e-4), 0.9999)
        product *= 1 - beta
    assert CosineSchedule().alpha_bar[200].item() == pytest.approx(product, rel=1e-12)


def test_schedule_properties(schedule: CosineSchedule) -> None:
    betas = cosine_betas(1000, 0.008, 1e-4, 0.9999)
    assert betas.shape == (1000,)
    assert betas.min().item() >= 1e-4 and betas.max().item() <= 0.9999
    assert betas[0].item() == 1e-4  # the unclipped first beta is 4e-5: clipping is active
    assert betas[-1].item() == 0.9999  # and at the end too
    alpha_bar = schedule.alpha_bar
    assert (alpha_bar[1:] < alpha_bar[:-1]).all()  # strictly decreasing
    assert alpha_bar[0].item() == pytest.approx(1 - 1e-4)
    assert alpha_bar[-1].item() < 1e-8


def test_noising_then_x0_from_true_eps_returns_the_input(schedule: CosineSchedule) -> None:
    generator = torch.Generator().manual_seed(0)
    x0 = torch.randn(2, 500, 3, generator=generator, dtype=torch.float64) * 15
    noise = torch.randn(x0.shape, generator=generator, dtype=torch.float64)
    t = torch.tensor([0, 200])
    x_t = schedule.q_sample(x0, t, noise)
    assert not torch.allclose(x_t, x0)
    torch.testing.assert_close(schedule.x0_from_eps(x_t, t, noise), x0, rtol=0, atol=1e-12)
    for step in (0, 200, 999):
        x_t = schedule.q_sample(x0[0], step, noise[0])
        # at t = 999 sqrt(alpha_bar) is 1.6e-5: the division magnifies rounding by 6e4
        torch.testing.assert_close(
            schedule.x0_from_eps(x_t, step, noise[0]), x0[0], rtol=0, atol=1e-9
        )


def test_q_sample_uses_per_item_timesteps(schedule: CosineSchedule) -> None:
    x0 = torch.ones(2, 4, 3, dtype=torch.float64)
    x_t = schedule.q_sample(x0, torch.tensor([10, 900]), torch.zeros_like(x0))
    assert x_t[0, 0, 0].item() == pytest.approx(schedule.alpha_bar[10].sqrt().item())
    assert x_t[1, 0, 0].item() == pytest.approx(schedule.alpha_bar[900].sqrt().item())


@pytest.mark.parametrize("steps", [1, 2, 5, 201])
def test_ddim_with_the_true_eps_returns_x0(schedule: CosineSchedule, steps: int) -> None:
    generator = torch.Generator().manual_seed(1)
    x0 = torch.randn(300, 3, generator=generator, dtype=torch.float64) * 10
    noise = torch.randn(x0.shape, generator=generator, dtype=torch.float64)
    x_t = schedule.q_sample(x0, 200, noise)
    seen: list[int] = []

    def true_eps(x: torch.Tensor, t: int) -> torch.Tensor:
        seen.append(t)
        signal, sigma = schedule.signal_noise(t, x)
        return (x - signal * x0) / sigma

    torch.testing.assert_close(
        schedule.ddim_sample(true_eps, x_t, 200, steps), x0, rtol=0, atol=1e-10
    )
    assert seen == schedule.ddim_timesteps(200, steps)
    assert len(set(seen)) == steps and seen[0] == 200


def test_ddim_with_a_wrong_eps_does_not_return_x0(schedule: CosineSchedule) -> None:
    x0 = torch.zeros(10, 3, dtype=torch.float64)
    x_t = schedule.q_sample(x0, 200, torch.ones_like(x0))
    result = schedule.ddim_sample(lambda x, t: torch.zeros_like(x), x_t, 200, 3)
    assert (result - x0).abs().min().item() > 0.1


def test_ddim_timesteps() -> None:
    schedule = CosineSchedule()
    assert schedule.ddim_timesteps(200, 1) == [200]
    assert schedule.ddim_timesteps(200, 4) == [200, 150, 100, 50]
    assert schedule.ddim_timesteps(3, 4) == [3, 2, 1, 0]
    with pytest.raises(ValueError, match="DDIM steps"):
        schedule.ddim_timesteps(3, 5)


def test_config_is_validated() -> None:
    with pytest.raises(ValueError, match="inference_t"):
        DiffusionConfig(inference_t=1000)
    with pytest.raises(ValueError, match="beta_min"):
        DiffusionConfig(beta_min=0.5, beta_max=0.1)
    with pytest.raises(ValueError, match="timestep"):
        CosineSchedule().q_sample(torch.zeros(1, 3), 1000, torch.zeros(1, 3))
