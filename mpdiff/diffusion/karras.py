"""Score-based diffusion in the EDM formulation (Karras et al. 2022) as BESO and MPD use it (reference-mpd.md §2-3).

Preconditioning, the training noise density, noise schedules and ODE samplers, each a small pure function.
Samplers take any denoiser callable `denoise(x, sigma) -> D(x; sigma)` with x (B, T, D) and sigma (B,), and a
decreasing schedule `sigmas` (n + 1,) that ends in 0; they know nothing of networks or ProDMPs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

Denoise = Callable[[Tensor, Tensor], Tensor]


def append_dims(x: Tensor, target_dims: int) -> Tensor:
    """Append singleton dimensions so that a (B,) tensor broadcasts against a (B, ...) tensor of target_dims."""
    if x.dim() > target_dims:
        raise ValueError(f"cannot broadcast a {x.dim()}-D tensor to {target_dims} dimensions")
    return x.reshape(*x.shape, *([1] * (target_dims - x.dim())))


# -- preconditioning (reference-mpd.md §2.2) ---------------------------------------------------------------------


def karras_scalings(sigma: Tensor, sigma_data: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """EDM preconditioning (Karras et al. 2022, Table 1): (c_skip, c_out, c_in, c_noise), each shaped like sigma.

    c_skip = sigma_d^2 / (sigma^2 + sigma_d^2), c_out = sigma sigma_d / sqrt(sigma^2 + sigma_d^2),
    c_in = 1 / sqrt(sigma^2 + sigma_d^2), c_noise = ln(sigma) / 4. Used by BESO.
    """
    var = sigma**2 + sigma_data**2
    c_skip = sigma_data**2 / var
    c_out = sigma * sigma_data / var.sqrt()
    c_in = var.rsqrt()
    c_noise = sigma.log() / 4
    return c_skip, c_out, c_in, c_noise


def trajectory_scalings(sigma: Tensor, sigma_data: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """MPD's preconditioning: c_skip = 0 and c_out = 1 (the decoded ProDMP is the estimate itself); c_in and
    c_noise as in `karras_scalings`."""
    c_skip = torch.zeros_like(sigma)
    c_out = torch.ones_like(sigma)
    c_in = (sigma**2 + sigma_data**2).rsqrt()
    c_noise = sigma.log() / 4
    return c_skip, c_out, c_in, c_noise


# -- the training density of sigma (reference-mpd.md §3.1) -------------------------------------------------------


def _logistic_cdf(x: float, loc: float, scale: float) -> float:
    return 1.0 / (1.0 + math.exp(-(x - loc) / scale))


def log_logistic_quantile(q: Tensor, loc: float, scale: float, sigma_min: float, sigma_max: float) -> Tensor:
    """Inverse CDF of the log-logistic density truncated to [sigma_min, sigma_max] at probabilities q in [0, 1].

    ln sigma is logistic(loc, scale); truncation maps q to u = F(ln sigma_min) + q (F(ln sigma_max) -
    F(ln sigma_min)), and sigma = exp(loc + scale logit(u)). Computed in float64.
    """
    lo = _logistic_cdf(math.log(sigma_min), loc, scale)
    hi = _logistic_cdf(math.log(sigma_max), loc, scale)
    u = lo + q.double() * (hi - lo)
    return (loc + scale * torch.logit(u)).exp()


def rand_log_logistic(
    shape: tuple[int, ...],
    loc: float = 0.5,
    scale: float = 0.5,
    sigma_min: float = 0.05,
    sigma_max: float = 10.0,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Training noise levels from the truncated log-logistic density by inverse CDF (BESO, MPD; §3.1).

    Defaults are the reference's: median 1.61, 10 % quantile 0.54, 90 % quantile 4.39.
    """
    q = torch.rand(shape, generator=generator, device=device, dtype=torch.float64)
    return log_logistic_quantile(q, loc, scale, sigma_min, sigma_max).to(dtype)


# -- noise schedules ---------------------------------------------------------------------------------------------


def _append_zero(sigmas: Tensor) -> Tensor:
    return torch.cat([sigmas, sigmas.new_zeros(1)])


def sigmas_exponential(n: int, sigma_min: float, sigma_max: float) -> Tensor:
    """n levels equally spaced in ln sigma from sigma_max down to sigma_min, then 0: (n + 1,) float64.

    MPD's 3-step schedule is [10, 0.7071, 0.05, 0] (reference-mpd.md §3.2).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if n == 1:
        return _append_zero(torch.tensor([float(sigma_max)], dtype=torch.float64))
    log_sigmas = torch.linspace(math.log(sigma_max), math.log(sigma_min), n, dtype=torch.float64)
    return _append_zero(log_sigmas.exp())


def sigmas_karras(n: int, sigma_min: float, sigma_max: float, rho: float = 7.0) -> Tensor:
    """The schedule of Karras et al. 2022, eq. 5: (sigma_max^(1/rho) + i/(n-1) (sigma_min^(1/rho) -
    sigma_max^(1/rho)))^rho for i = 0 .. n-1, then 0: (n + 1,) float64."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    ramp = torch.linspace(0, 1, n, dtype=torch.float64)
    min_inv_rho, max_inv_rho = sigma_min ** (1 / rho), sigma_max ** (1 / rho)
    return _append_zero((max_inv_rho + ramp * (min_inv_rho - max_inv_rho)) ** rho)


# -- samplers ----------------------------------------------------------------------------------------------------


def _churn(
    x: Tensor, sigma: float, gamma: float, s_noise: float, generator: torch.Generator | None
) -> tuple[Tensor, float]:
    """Raise the noise level from sigma to sigma_hat = (1 + gamma) sigma by adding fresh noise (Karras Alg. 2)."""
    sigma_hat = sigma * (1.0 + gamma)
    if gamma > 0:
        eps = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype) * s_noise
        x = x + eps * math.sqrt(sigma_hat**2 - sigma**2)
    return x, sigma_hat


def _gamma(sigma: float, n: int, s_churn: float, s_tmin: float, s_tmax: float) -> float:
    return min(s_churn / n, math.sqrt(2.0) - 1.0) if s_tmin <= sigma <= s_tmax else 0.0


def _call(denoise: Denoise, x: Tensor, sigma: float) -> Tensor:
    return denoise(x, x.new_full((x.shape[0],), sigma))


@torch.no_grad()
def sample_euler(
    denoise: Denoise,
    x: Tensor,
    sigmas: Tensor,
    *,
    s_churn: float = 0.0,
    s_tmin: float = 0.0,
    s_tmax: float = float("inf"),
    s_noise: float = 1.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Euler steps of dx/dsigma = (x - D(x; sigma)) / sigma (Karras et al. 2022, Alg. 2 without its 2nd-order
    correction), with optional churn. With s_churn = 0 the update is (sigma'/sigma) x + (1 - sigma'/sigma) D, the
    reference's "DDIM" sampler. The last step to sigma = 0 returns D itself.

    Args:
        x: (B, ...) initial sample, unit noise already times sigmas[0].
        sigmas: (n + 1,) decreasing, ending in 0.
    Returns:
        (B, ...) the sample at sigma = 0.
    """
    levels = sigmas.tolist()
    n = len(levels) - 1
    for sigma, sigma_next in zip(levels[:-1], levels[1:], strict=True):
        x, sigma_hat = _churn(x, sigma, _gamma(sigma, n, s_churn, s_tmin, s_tmax), s_noise, generator)
        denoised = _call(denoise, x, sigma_hat)
        d = (x - denoised) / sigma_hat  # ODE slope at this noise level
        x = denoised if sigma_next == 0 else x + (sigma_next - sigma_hat) * d
    return x


@torch.no_grad()
def sample_heun(
    denoise: Denoise,
    x: Tensor,
    sigmas: Tensor,
    *,
    s_churn: float = 0.0,
    s_tmin: float = 0.0,
    s_tmax: float = float("inf"),
    s_noise: float = 1.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Heun's second-order method (Karras et al. 2022, Alg. 2): an Euler step, then the trapezoidal correction
    with the slope at sigma_next; the last step to sigma = 0 is a plain Euler step (it returns D). Shapes as in
    `sample_euler`; 2n - 1 denoiser calls."""
    levels = sigmas.tolist()
    n = len(levels) - 1
    for sigma, sigma_next in zip(levels[:-1], levels[1:], strict=True):
        x, sigma_hat = _churn(x, sigma, _gamma(sigma, n, s_churn, s_tmin, s_tmax), s_noise, generator)
        denoised = _call(denoise, x, sigma_hat)
        d = (x - denoised) / sigma_hat
        if sigma_next == 0:
            x = denoised
            continue
        x_next = x + (sigma_next - sigma_hat) * d
        d_next = (x_next - _call(denoise, x_next, sigma_next)) / sigma_next
        x = x + (sigma_next - sigma_hat) * 0.5 * (d + d_next)
    return x


@torch.no_grad()
def sample_dpmpp_2m(denoise: Denoise, x: Tensor, sigmas: Tensor, *,
                    generator: torch.Generator | None = None) -> Tensor:
    """DPM-Solver++(2M) (Lu et al. 2022, Alg. 2) in t = -ln sigma: a multistep exponential integrator that
    extrapolates the denoised estimate linearly from the previous step. Shapes as in `sample_euler`; it draws no
    noise, so `generator` (taken like every sampler's) is unused."""
    levels = sigmas.tolist()
    old_denoised, h_last = None, None
    for sigma, sigma_next in zip(levels[:-1], levels[1:], strict=True):
        denoised = _call(denoise, x, sigma)
        if sigma_next == 0:
            return denoised
        h = math.log(sigma) - math.log(sigma_next)
        if old_denoised is None:
            d = denoised
        else:
            r = h_last / h
            d = (1 + 1 / (2 * r)) * denoised - (1 / (2 * r)) * old_denoised
        x = (sigma_next / sigma) * x - math.expm1(-h) * d
        old_denoised, h_last = denoised, h
    return x


SAMPLERS: dict[str, Callable[..., Tensor]] = {"euler": sample_euler, "heun": sample_heun, "dpmpp_2m": sample_dpmpp_2m}
SCHEDULES: dict[str, Callable[..., Tensor]] = {"exponential": sigmas_exponential, "karras": sigmas_karras}


def get_sampler(name: str) -> Callable[..., Tensor]:
    """The sampler called `name`; raises ValueError listing the known ones."""
    if name not in SAMPLERS:
        raise ValueError(f"sampler must be one of {sorted(SAMPLERS)}, got {name!r}")
    return SAMPLERS[name]


def get_sigmas(schedule: str, n: int, sigma_min: float, sigma_max: float) -> Tensor:
    """The (n + 1,) schedule called `schedule` ("exponential" or "karras"), ending in 0."""
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule must be one of {sorted(SCHEDULES)}, got {schedule!r}")
    return SCHEDULES[schedule](n, sigma_min, sigma_max)
