"""The score-based denoiser that MPD and BESO share, in the manner of EDM's `EDMPrecond` + `EDMLoss`.

    D(x; sigma) = c_skip(sigma) x + c_out(sigma) F(c_in(sigma) x, c_noise(sigma))

with F the policy's network (for MPD: the network followed by the ProDMP decode). `ScoreDiffusion` owns the
preconditioning (EDM's for BESO, MPD's trajectory scaling with c_skip = 0 and c_out = 1), the training density of
sigma, the noise, the per-sample loss and the sampler; the policies only supply F.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from mpdiff.diffusion.karras import (
    append_dims,
    get_sampler,
    get_sigmas,
    karras_scalings,
    rand_log_logistic,
    trajectory_scalings,
)

SCALINGS = {"edm": karras_scalings, "trajectory": trajectory_scalings}
LOSS_WEIGHTINGS = ("none", "edm")

Network = Callable[[Tensor, Tensor], Tensor]  # F(c_in x, c_noise) -> the network's estimate, shaped like x


@dataclass(frozen=True)
class DiffusionConfig:
    """Score-based diffusion in sigma (EDM); normalised action units (reference-mpd.md §3)."""

    sigma_data: float = 0.5
    sigma_min: float = 0.05
    sigma_max: float = 10.0
    loc: float = 0.5  # truncated log-logistic training density of sigma: location of ln sigma
    scale: float = 0.5  # ... and its scale
    num_steps: int = 3  # denoiser calls of the Euler sampler (Heun: 2 num_steps - 1)
    sampler: str = "euler"  # euler | heun | dpmpp_2m
    schedule: str = "exponential"  # exponential | karras

    def __post_init__(self) -> None:
        if not 0 < self.sigma_min < self.sigma_max:
            raise ValueError(f"diffusion needs 0 < sigma_min < sigma_max, got {self.sigma_min}, {self.sigma_max}")
        if not self.sigma_data > 0 or not self.scale > 0:
            raise ValueError("diffusion.sigma_data and diffusion.scale must be > 0")
        if self.num_steps < 1:
            raise ValueError(f"diffusion.num_steps must be >= 1, got {self.num_steps}")
        get_sampler(self.sampler)
        get_sigmas(self.schedule, 1, self.sigma_min, self.sigma_max)

    def sigmas(self) -> Tensor:
        """(num_steps + 1,) float64 noise levels, sigma_max .. sigma_min, 0."""
        return get_sigmas(self.schedule, self.num_steps, self.sigma_min, self.sigma_max)


class ScoreDiffusion:
    """Preconditioning, training noise, loss and sampling of a denoiser D(x; sigma) around a network F.

    Args:
        config: noise levels, training density and sampler.
        scaling: "edm" (Karras et al. 2022, BESO) or "trajectory" (MPD: c_skip 0, c_out 1).
        weighting: the loss weight lambda(sigma): "none" (plain MSE of D, the MPD authors') or "edm"
            (1 / c_out^2, EDM's, which weighs every noise level alike)."""

    def __init__(self, config: DiffusionConfig, scaling: str, weighting: str = "none") -> None:
        if scaling not in SCALINGS:
            raise ValueError(f"scaling must be one of {sorted(SCALINGS)}, got {scaling!r}")
        if weighting not in LOSS_WEIGHTINGS:
            raise ValueError(f"loss_weighting must be one of {LOSS_WEIGHTINGS}, got {weighting!r}")
        self.config, self.scaling, self.weighting = config, scaling, weighting

    def scalings(self, sigma: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(c_skip, c_out, c_in, c_noise), each shaped like sigma."""
        return SCALINGS[self.scaling](sigma, self.config.sigma_data)

    def denoise(self, network: Network, x: Tensor, sigma: Tensor) -> Tensor:
        """D(x; sigma) for x (B, ...) and sigma (B,)."""
        c_skip, c_out, c_in, c_noise = self.scalings(sigma)
        c_skip, c_out, c_in = (append_dims(c, x.dim()) for c in (c_skip, c_out, c_in))
        return c_skip * x + c_out * network(c_in * x, c_noise)

    def add_noise(self, target: Tensor, generator: torch.Generator | None) -> tuple[Tensor, Tensor]:
        """Training input: sigma (B,) from the truncated log-logistic density, then x = target + sigma eps."""
        d = self.config
        sigma = rand_log_logistic((target.shape[0],), d.loc, d.scale, d.sigma_min, d.sigma_max,
                                  generator=generator, device=target.device, dtype=target.dtype)
        eps = torch.randn(target.shape, generator=generator, device=target.device, dtype=target.dtype)
        return target + append_dims(sigma, target.dim()) * eps, sigma

    def loss(self, denoised: Tensor, target: Tensor, sigma: Tensor) -> Tensor:
        """Per-sample loss (B,): lambda(sigma) times the mean squared error of D over each sample's elements."""
        err = ((denoised - target) ** 2).flatten(1).mean(1)
        if self.weighting == "edm":
            err = err / self.scalings(sigma)[1] ** 2
        return err

    def levels(self, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """The noise levels the sampler calls D at (K,) in `dtype`, and their c_noise (K,)."""
        levels = self.config.sigmas()[:-1].to(dtype)
        return levels, self.scalings(levels)[3]

    def sample(self, denoise: Callable[[Tensor, Tensor], Tensor], shape: tuple[int, ...], like: Tensor,
               generator: torch.Generator | None, noise: Tensor | None = None, start: int = 0,
               x: Tensor | None = None) -> Tensor:
        """Integrate from unit noise times sigma_max (shape, on like's device and dtype; `noise`, if given, is that
        unit noise) down to sigma = 0 with the configured sampler; `denoise(x, sigma)` is D. With `x` (shape) the
        integration starts from that noisy chunk at the schedule's level `start` instead (the sampler's tail)."""
        sigmas = self.config.sigmas()[start:]
        if x is None:
            if noise is None:
                noise = torch.randn(shape, generator=generator, device=like.device, dtype=like.dtype)
            x = noise * sigmas[0].item()
        return get_sampler(self.config.sampler)(denoise, x, sigmas, generator=generator)
