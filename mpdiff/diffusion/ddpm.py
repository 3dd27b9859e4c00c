"""Discrete-time DDPM (Ho et al. 2020) with DDPM and DDIM sampling, as Diffusion Policy's baselines use it
(reference-mpd.md §4.2): squaredcos_cap_v2 betas, epsilon prediction, fixed-small variance, optional clipping
of the predicted x0. Written from the equations; matches diffusers' `DDPMScheduler`/`DDIMScheduler` defaults.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import torch
from torch import Tensor

from mpdiff.diffusion.karras import append_dims

EpsModel = Callable[[Tensor, Tensor], Tensor]  # (x_t (B, ...), t (B,) integer steps) -> predicted noise


def betas_squaredcos_cap_v2(num_train_steps: int, max_beta: float = 0.999) -> Tensor:
    """Cosine schedule (Nichol & Dhariwal 2021): beta_i = min(1 - abar((i+1)/N) / abar(i/N), max_beta) with
    abar(t) = cos((t + 0.008) / 1.008 * pi / 2)^2. Returns (N,) float64."""
    def abar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    n = num_train_steps
    return torch.tensor([min(1 - abar((i + 1) / n) / abar(i / n), max_beta) for i in range(n)], dtype=torch.float64)


@dataclass(frozen=True)
class DDPMSchedule:
    """The forward process of a discrete-time DDPM: x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps, t = 0 .. N-1."""

    num_train_steps: int = 100

    def __post_init__(self) -> None:
        if self.num_train_steps < 1:
            raise ValueError(f"num_train_steps must be >= 1, got {self.num_train_steps}")

    @cached_property
    def alphas_cumprod(self) -> Tensor:
        """(N,) float64 abar_t."""
        return torch.cumprod(1.0 - betas_squaredcos_cap_v2(self.num_train_steps), dim=0)

    def add_noise(self, x0: Tensor, eps: Tensor, t: Tensor) -> Tensor:
        """x_t for clean x0 (B, ...), noise eps like x0 and integer steps t (B,)."""
        abar = self.alphas_cumprod.to(x0.device)[t].to(x0.dtype)
        abar = append_dims(abar, x0.dim())
        return abar.sqrt() * x0 + (1 - abar).sqrt() * eps

    def timesteps(self, num_inference_steps: int) -> list[int]:
        """Diffusers' "leading" spacing: step ratio N // n, steps (n-1) ratio, ..., ratio, 0 (100, 5 -> 80 .. 0)."""
        if not 1 <= num_inference_steps <= self.num_train_steps:
            raise ValueError(f"num_inference_steps must be in [1, {self.num_train_steps}], got {num_inference_steps}")
        ratio = self.num_train_steps // num_inference_steps
        return [i * ratio for i in reversed(range(num_inference_steps))]


def eps_from_x0(x_t: Tensor, x0: Tensor, abar_t: Tensor) -> Tensor:
    """The noise eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t) that takes x0 to x_t, for x_t and x0 (B, ...) and
    abar_t (B,): what a network that predicts x0 (Diffusion Policy's prediction_type "sample") gives the samplers."""
    abar_t = append_dims(abar_t.to(x_t.dtype), x_t.dim())
    return (x_t - abar_t.sqrt() * x0) / (1 - abar_t).sqrt()


def _x0_from_eps(x_t: Tensor, eps: Tensor, abar_t: float, clip_sample: float | None) -> Tensor:
    x0 = (x_t - math.sqrt(1 - abar_t) * eps) / math.sqrt(abar_t)
    return x0.clamp(-clip_sample, clip_sample) if clip_sample is not None else x0


@torch.no_grad()
def sample_ddpm(
    eps_model: EpsModel,
    x: Tensor,
    schedule: DDPMSchedule,
    num_inference_steps: int,
    *,
    clip_sample: float | None = 1.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Ancestral DDPM sampling (Ho et al. 2020, eq. 7) on a strided grid, fixed-small variance
    beta~_t = (1 - abar_prev) / (1 - abar_t) beta_t, as diffusers' DDPMScheduler.step.

    Args:
        x: (B, ...) unit Gaussian noise x_T.
        clip_sample: clip the predicted x0 to [-c, c] (Diffusion Policy: 1); None disables it.
    Returns:
        (B, ...) the sample x_0.
    """
    abar = schedule.alphas_cumprod.tolist()
    steps = schedule.timesteps(num_inference_steps)
    stride = schedule.num_train_steps // num_inference_steps
    for t in steps:
        t_prev = t - stride
        abar_t, abar_prev = abar[t], (abar[t_prev] if t_prev >= 0 else 1.0)
        alpha_t = abar_t / abar_prev  # the strided step's own alpha
        eps = eps_model(x, torch.full((x.shape[0],), t, device=x.device, dtype=torch.long))
        x0 = _x0_from_eps(x, eps, abar_t, clip_sample)
        mean = (math.sqrt(abar_prev) * (1 - alpha_t) * x0 + math.sqrt(alpha_t) * (1 - abar_prev) * x) / (1 - abar_t)
        x = mean
        if t > 0:
            variance = max((1 - abar_prev) / (1 - abar_t) * (1 - alpha_t), 1e-20)
            noise = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
            x = x + math.sqrt(variance) * noise
    return x


@torch.no_grad()
def sample_ddim(
    eps_model: EpsModel,
    x: Tensor,
    schedule: DDPMSchedule,
    num_inference_steps: int,
    *,
    eta: float = 0.0,
    clip_sample: float | None = 1.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """DDIM sampling (Song et al. 2021, eq. 12) on the same grid as `sample_ddpm`; eta = 0 is deterministic.

    x_prev = sqrt(abar_prev) x0 + sqrt(1 - abar_prev - s^2) eps + s z, s = eta sqrt(beta~_t). The eps used for
    the direction is recomputed from the clipped x0, as diffusers does. Shapes as in `sample_ddpm`.
    """
    abar = schedule.alphas_cumprod.tolist()
    stride = schedule.num_train_steps // num_inference_steps
    for t in schedule.timesteps(num_inference_steps):
        t_prev = t - stride
        abar_t, abar_prev = abar[t], (abar[t_prev] if t_prev >= 0 else 1.0)
        eps = eps_model(x, torch.full((x.shape[0],), t, device=x.device, dtype=torch.long))
        x0 = _x0_from_eps(x, eps, abar_t, clip_sample)
        if clip_sample is not None:
            eps = (x - math.sqrt(abar_t) * x0) / math.sqrt(1 - abar_t)
        std = eta * math.sqrt((1 - abar_prev) / (1 - abar_t) * (1 - abar_t / abar_prev))
        x = math.sqrt(abar_prev) * x0 + math.sqrt(max(1 - abar_prev - std**2, 0.0)) * eps
        if std > 0:
            x = x + std * torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
    return x
