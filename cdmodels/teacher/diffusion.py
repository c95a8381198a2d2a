"""Cosine noise schedule, forward noising, x0 from predicted noise, and K-step DDIM (eta = 0).

Indexing convention: timesteps are ``t = 0 .. T-1`` and ``alpha_bar[t] = prod_{i <= t} (1 -
beta_i)``,
so ``t = 0`` already holds one noising step and ``t = 200`` is the 201st. This is the convention of
improved DDPM and of diffusers, and the one that reproduces the paper's figures at t = 200:
alpha_bar = 0.8974 and SNR = 8.75 (the paper: 0.897 and 8.7; docs/method.md section 4: 0.898 +-
0.002). Counting
``t = 1 .. T`` instead would give alpha_bar = 0.8984 and SNR = 8.84 at t = 200.

The schedule is held in float64; values are cast to the dtype of the points they scale.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from cdmodels.errors import ConfigError


@dataclass(frozen=True)
class DiffusionConfig:
    timesteps: int = 1000
    cosine_s: float = 0.008
    beta_min: float = 1e-4
    beta_max: float = 0.9999
    # The diffusion acts on coordinates / data_scale; 1.0: on metres, so that the noise at
    # t = 200 (std sqrt(1 - alpha_bar) = 0.32) is a perturbation of the scene, not its erasure.
    data_scale: float = 1.0
    # Inference: one x0 prediction (steps = 1) or K DDIM steps, starting at this t.
    inference_t: int = 200
    inference_steps: int = 1

    def __post_init__(self) -> None:
        if self.timesteps < 2:
            raise ConfigError(f"timesteps = {self.timesteps}: must be >= 2")
        if not 0 < self.cosine_s < 1:
            raise ConfigError(f"cosine_s = {self.cosine_s}: must be in (0, 1)")
        if not 0 < self.beta_min < self.beta_max < 1:
            raise ConfigError(
                f"beta_min = {self.beta_min}, beta_max = {self.beta_max}: need 0 < beta_min < "
                "beta_max < 1"
            )
        if not self.data_scale > 0:
            raise ConfigError(f"data_scale = {self.data_scale}: must be > 0")
        if not 0 <= self.inference_t < self.timesteps:
            raise ConfigError(
                f"inference_t = {self.inference_t}: must be in 0 .. {self.timesteps - 1}"
            )
        if not 1 <= self.inference_steps <= self.inference_t + 1:
            raise ConfigError(
                f"inference_steps = {self.inference_steps}: must be in 1 .. inference_t + 1"
            )


def cosine_betas(timesteps: int, s: float, beta_min: float, beta_max: float) -> torch.Tensor:
    """(T,) float64 betas of the cosine schedule (Nichol & Dhariwal 2021), clipped."""
    steps = torch.arange(timesteps + 1, dtype=torch.float64) / timesteps
    f = torch.cos((steps + s) / (1 + s) * (math.pi / 2)) ** 2
    return (1 - f[1:] / f[:-1]).clamp(beta_min, beta_max)


class CosineSchedule:
    """alpha_bar from the clipped betas, and the maps between x0, x_t and epsilon."""

    def __init__(self, config: DiffusionConfig = DiffusionConfig()):
        self.config = config
        self.betas = cosine_betas(
            config.timesteps, config.cosine_s, config.beta_min, config.beta_max
        )
        self.alpha_bar = torch.cumprod(1 - self.betas, dim=0)  # (T,) float64

    @property
    def timesteps(self) -> int:
        return self.config.timesteps

    def signal_noise(
        self, t: torch.Tensor | int, like: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """sqrt(alpha_bar[t]) and sqrt(1 - alpha_bar[t]) shaped to broadcast over ``like`` (..., N,
        3).

        ``t`` is an int or a tensor of one timestep per leading batch entry of ``like``.
        """
        t = torch.as_tensor(t, dtype=torch.long)
        if ((t < 0) | (t >= self.timesteps)).any():
            raise ValueError(f"timestep {t.tolist()} outside 0 .. {self.timesteps - 1}")
        alpha_bar = self.alpha_bar[t].to(device=like.device, dtype=like.dtype)
        alpha_bar = alpha_bar.reshape(alpha_bar.shape + (1,) * (like.dim() - alpha_bar.dim()))
        return alpha_bar.sqrt(), (1 - alpha_bar).sqrt()

    def q_sample(
        self, x0: torch.Tensor, t: torch.Tensor | int, noise: torch.Tensor
    ) -> torch.Tensor:
        """x_t = sqrt(alpha_bar) x0 + sqrt(1 - alpha_bar) eps."""
        signal, sigma = self.signal_noise(t, x0)
        return signal * x0 + sigma * noise

    def x0_from_eps(
        self, x_t: torch.Tensor, t: torch.Tensor | int, eps: torch.Tensor
    ) -> torch.Tensor:
        """x0 = (x_t - sqrt(1 - alpha_bar) eps) / sqrt(alpha_bar)."""
        signal, sigma = self.signal_noise(t, x_t)
        return (x_t - sigma * eps) / signal

    def ddim_timesteps(self, t: int, steps: int) -> list[int]:
        """The K timesteps at which the model is evaluated, from t down, evenly spaced: K = 1 ->
        [t]."""
        if not 1 <= steps <= t + 1:
            raise ValueError(f"{steps} DDIM steps from t = {t}: need 1 <= steps <= t + 1")
        return [t * (steps - k) // steps for k in range(steps)]

    def ddim_sample(
        self,
        eps_model: Callable[[torch.Tensor, int], torch.Tensor],
        x_t: torch.Tensor,
        t: int,
        steps: int = 1,
    ) -> torch.Tensor:
        """x0 estimate from x_t after ``steps`` deterministic DDIM updates (eta = 0).

        Each update predicts eps at the current timestep, forms x0_hat and moves to the next
        timestep on the same (x0_hat, eps_hat) line; the last one returns x0_hat itself.
        """
        timesteps = self.ddim_timesteps(t, steps)
        x = x_t
        for current, following in zip(timesteps, timesteps[1:]):
            eps = eps_model(x, current)
            x = self.q_sample(self.x0_from_eps(x, current, eps), following, eps)
        last = timesteps[-1]
        return self.x0_from_eps(x, last, eps_model(x, last))
