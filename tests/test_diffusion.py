"""Tests of mpdiff.diffusion (karras, ddpm) against closed forms and computations written here from the papers and
reference-mpd.md §2.2, §3.1, §3.2 and §4.2.

The samplers are run on one-dimensional Gaussian data of std s, for which everything is known in closed form:
the ideal EDM denoiser is D(x; sigma) = s^2 / (s^2 + sigma^2) x, the probability-flow ODE dx/dsigma = (x - D) / sigma
has the solution x(sigma_b) = x(sigma_a) sqrt((s^2 + sigma_b^2) / (s^2 + sigma_a^2)), and the ideal DDPM noise
predictor is eps_hat(x_t, t) = sqrt(1 - abar_t) x_t / (abar_t s^2 + 1 - abar_t).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from mpdiff.diffusion.ddpm import DDPMSchedule, betas_squaredcos_cap_v2, sample_ddim, sample_ddpm
from mpdiff.diffusion.karras import (
    append_dims,
    get_sampler,
    get_sigmas,
    karras_scalings,
    log_logistic_quantile,
    rand_log_logistic,
    sample_dpmpp_2m,
    sample_euler,
    sample_heun,
    sigmas_exponential,
    sigmas_karras,
    trajectory_scalings,
)

S_DATA = 0.5  # std of the Gaussian test data (MPD's sigma_data)
SIGMA_DATA = 0.5  # reference-mpd.md §2.2


# ---------------------------------------------------------------------------------------------------------------
# Schedules (§3.2)


def test_sigmas_exponential_mpd_and_beso_values() -> None:
    mpd = sigmas_exponential(3, 0.05, 10.0)
    assert mpd.dtype == torch.float64 and mpd.shape == (4,)
    np.testing.assert_allclose(mpd.numpy(), [10, 0.70711, 0.05, 0], rtol=0, atol=5e-6)  # quoted to 5 decimals
    beso = sigmas_exponential(5, 0.05, 10.0)
    quoted, half_unit = np.array([10, 2.659, 0.7071, 0.188, 0.05, 0]), np.array([0, 5e-4, 5e-5, 5e-4, 0, 0])
    assert np.all(np.abs(beso.numpy() - quoted) <= half_unit + 1e-12), beso  # each to its quoted decimal
    for n in (2, 3, 5, 35):
        np.testing.assert_allclose(
            sigmas_exponential(n, 0.05, 10.0).numpy(), np.r_[np.geomspace(10, 0.05, n), 0], rtol=1e-12, atol=0
        )
    np.testing.assert_array_equal(sigmas_exponential(1, 0.05, 10.0).numpy(), [10, 0])
    with pytest.raises(ValueError, match="n"):
        sigmas_exponential(0, 0.05, 10.0)


@pytest.mark.parametrize("rho", [1.0, 3.0, 7.0])
def test_sigmas_karras_formula(rho: float) -> None:
    n, sigma_min, sigma_max = 9, 0.002, 80.0
    sigmas = sigmas_karras(n, sigma_min, sigma_max, rho=rho).numpy()
    i = np.arange(n)
    expected = (sigma_max ** (1 / rho) + i / (n - 1) * (sigma_min ** (1 / rho) - sigma_max ** (1 / rho))) ** rho
    np.testing.assert_allclose(sigmas, np.r_[expected, 0], rtol=1e-12, atol=0)  # Karras et al. 2022, eq. 5
    assert sigmas[0] == pytest.approx(sigma_max, rel=1e-12) and sigmas[n - 1] == pytest.approx(sigma_min, rel=1e-12)
    assert sigmas[-1] == 0 and np.all(np.diff(sigmas) < 0)
    if rho == 1.0:  # rho = 1 is a linear ramp
        np.testing.assert_allclose(sigmas[:-1], np.linspace(sigma_max, sigma_min, n), rtol=1e-12, atol=1e-13)


def test_schedule_and_sampler_lookup() -> None:
    torch.testing.assert_close(get_sigmas("karras", 5, 0.05, 10.0), sigmas_karras(5, 0.05, 10.0), rtol=0, atol=0)
    torch.testing.assert_close(get_sigmas("exponential", 3, 0.05, 10.0), sigmas_exponential(3, 0.05, 10.0))
    assert get_sampler("euler") is sample_euler and get_sampler("heun") is sample_heun
    with pytest.raises(ValueError, match="sampler"):
        get_sampler("ddim")
    with pytest.raises(ValueError, match="schedule"):
        get_sigmas("cosine", 5, 0.05, 10.0)


# ---------------------------------------------------------------------------------------------------------------
# Preconditioning (§2.2)

SIGMAS = torch.tensor([0.05, 0.3, 0.7071, 2.0, 10.0], dtype=torch.float64)


def test_karras_scalings_give_unit_variance_input_and_target() -> None:
    """For x0 ~ N(0, sigma_d^2) and x = x0 + sigma n: c_in x has unit std (EDM's input condition) and the F-target
    (x0 - c_skip x) / c_out has unit std (EDM's training-target condition). 1e6 samples: the std of a sample std is
    1 / sqrt(2 n) = 7e-4, so 5e-3 is 7 standard errors."""
    gen = torch.Generator().manual_seed(0)
    x0 = SIGMA_DATA * torch.randn(10**6, generator=gen, dtype=torch.float64)
    noise = torch.randn(10**6, generator=gen, dtype=torch.float64)
    for sigma in SIGMAS.tolist():
        c_skip, c_out, c_in, _ = karras_scalings(torch.tensor(sigma, dtype=torch.float64), SIGMA_DATA)
        x = x0 + sigma * noise
        assert (c_in * x).std().item() == pytest.approx(1.0, abs=5e-3)
        assert ((x0 - c_skip * x) / c_out).std().item() == pytest.approx(1.0, abs=5e-3)


def test_karras_scalings_edm_identities() -> None:
    """Exact forms of the two conditions above: Var(c_in x) = c_in^2 (sigma^2 + sigma_d^2) = 1, and
    Var(x0 - c_skip x) = (1 - c_skip)^2 sigma_d^2 + c_skip^2 sigma^2 = c_out^2.
    Algebra: with v = sigma^2 + sigma_d^2, 1 - c_skip = sigma^2 / v, so the left side is
    (sigma^4 sigma_d^2 + sigma_d^4 sigma^2) / v^2 = sigma^2 sigma_d^2 / v = c_out^2."""
    c_skip, c_out, c_in, c_noise = karras_scalings(SIGMAS, SIGMA_DATA)
    assert c_skip.shape == c_out.shape == c_in.shape == c_noise.shape == SIGMAS.shape
    sd2 = SIGMA_DATA**2
    torch.testing.assert_close(c_in**2 * (SIGMAS**2 + sd2), torch.ones_like(SIGMAS), rtol=1e-12, atol=0)
    torch.testing.assert_close((1 - c_skip) ** 2 * sd2 + c_skip**2 * SIGMAS**2, c_out**2, rtol=1e-12, atol=0)
    torch.testing.assert_close(c_skip, sd2 / (SIGMAS**2 + sd2), rtol=1e-12, atol=0)  # the Gaussian MMSE weight
    torch.testing.assert_close(c_noise, SIGMAS.log() / 4, rtol=1e-12, atol=0)


def test_scalings_at_mpd_noise_levels() -> None:
    sigmas = sigmas_exponential(3, 0.05, 10.0)[:-1]  # [10, 0.7071, 0.05]
    _, _, c_in, c_noise = karras_scalings(sigmas, SIGMA_DATA)
    np.testing.assert_allclose(c_in.numpy(), [0.0999, 1.1547, 1.9901], rtol=0, atol=5e-5)  # §3.2, 4 decimals
    np.testing.assert_allclose(c_noise.numpy(), [0.576, -0.087, -0.749], rtol=0, atol=5e-4)  # §3.2, 3 decimals
    np.testing.assert_allclose(c_in.numpy(), [1 / math.sqrt(s**2 + 0.25) for s in sigmas.tolist()], rtol=1e-12)
    c_skip, c_out, t_in, t_noise = trajectory_scalings(sigmas, SIGMA_DATA)
    assert torch.equal(c_skip, torch.zeros(3, dtype=torch.float64))  # MPD: the decoded ProDMP is the estimate
    assert torch.equal(c_out, torch.ones(3, dtype=torch.float64))
    torch.testing.assert_close(t_in, c_in, rtol=1e-15, atol=0)
    torch.testing.assert_close(t_noise, c_noise, rtol=1e-15, atol=0)


# ---------------------------------------------------------------------------------------------------------------
# Training sigma density (§3.1)

LEVELS = [0.1, 0.25, 0.5, 0.75, 0.9]
QUOTED = [0.54, 0.94, 1.61, 2.71, 4.39]  # §3.1, 2 decimals


def scipy_quantile(q: np.ndarray, loc: float = 0.5, scale: float = 0.5, lo: float = 0.05, hi: float = 10.0):
    """ln sigma ~ logistic(loc, scale) truncated to [ln lo, ln hi], inverted with scipy's logistic distribution."""
    f_lo, f_hi = stats.logistic.cdf(np.log([lo, hi]), loc, scale)
    return np.exp(stats.logistic.ppf(f_lo + q * (f_hi - f_lo), loc, scale))


def test_log_logistic_quantile_matches_scipy_and_reference() -> None:
    q = torch.tensor([0.0, *LEVELS, 1.0], dtype=torch.float64)
    quantiles = log_logistic_quantile(q, 0.5, 0.5, 0.05, 10.0)
    np.testing.assert_allclose(quantiles.numpy(), scipy_quantile(q.numpy()), rtol=1e-10)
    np.testing.assert_allclose(quantiles[1:-1].numpy(), QUOTED, rtol=0, atol=5e-3)
    assert quantiles[0].item() == pytest.approx(0.05, rel=1e-10)
    assert quantiles[-1].item() == pytest.approx(10.0, rel=1e-10)
    lo, hi = stats.logistic.cdf(np.log([0.05, 10.0]), 0.5, 0.5)  # the truncated u-range quoted in §3.1
    assert lo == pytest.approx(9.2e-4, abs=5e-6) and hi == pytest.approx(0.9735, abs=5e-5)


def test_rand_log_logistic_support_quantiles_and_reproducibility() -> None:
    """1e5 samples. The empirical CDF at each analytic quantile has std sqrt(q (1 - q) / n) <= 1.6e-3; a tolerance
    of 4 such standard errors fails a wrong loc or scale (e.g. 0.55 for 0.5 shifts the median's CDF by ~0.05)."""
    n = 10**5
    sigma = rand_log_logistic((n,), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert sigma.shape == (n,) and sigma.dtype == torch.float64
    assert sigma.min().item() >= 0.05 and sigma.max().item() <= 10.0
    analytic = scipy_quantile(np.array(LEVELS))
    ecdf = (sigma.numpy()[:, None] <= analytic).mean(axis=0)
    standard_error = np.sqrt(np.array(LEVELS) * (1 - np.array(LEVELS)) / n)
    assert np.all(np.abs(ecdf - LEVELS) <= 4 * standard_error), ecdf
    empirical = torch.quantile(sigma, torch.tensor(LEVELS, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(empirical, analytic, rtol=1e-2)  # the same check in sigma units, looser

    again = rand_log_logistic((n,), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.equal(sigma, again)
    other = rand_log_logistic((n,), generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    assert not torch.equal(sigma, other)
    assert rand_log_logistic((3, 4), generator=torch.Generator().manual_seed(0)).dtype == torch.float32


# ---------------------------------------------------------------------------------------------------------------
# Samplers on Gaussian data (§3.2)


def ideal_denoiser(s: float = S_DATA):
    """D(x; sigma) = s^2 / (s^2 + sigma^2) x for data N(0, s^2); checks that sigma comes per sample, shape (B,)."""

    def denoise(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        assert sigma.shape == (x.shape[0],) and sigma.dtype == x.dtype
        return s**2 / (s**2 + append_dims(sigma, x.dim()) ** 2) * x

    return denoise


def initial_noise(sigma_max: float, seed: int = 0, shape: tuple[int, ...] = (64, 12, 2)) -> torch.Tensor:
    """x_T = sigma_max n, the samplers' input (B, T, D), float64 so discretisation error dominates rounding."""
    return sigma_max * torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def flow_error(sampler, denoise, n: int, sigma_min: float = 0.002, sigma_max: float = 10.0) -> float:
    """max |x_0 - exact| / max |exact| for a Karras schedule, exact = x_T s / sqrt(s^2 + sigma_max^2).

    The last step to sigma = 0 is not an ODE step: every sampler returns D(x; sigma_min) there, which for exact x
    is the exact solution times s / sqrt(s^2 + sigma_min^2) = 1 - 8e-6 at sigma_min 0.002 (EDM's default), 50x below
    the smallest discretisation error measured here (4e-4), so it does not distort the convergence ratios. (At MPD's
    sigma_min 0.05 that factor would be 0.995 and the error would stall at 5e-3.)"""
    x = initial_noise(sigma_max)
    exact = x * S_DATA / math.sqrt(S_DATA**2 + sigma_max**2)
    out = sampler(denoise, x, sigmas_karras(n, sigma_min, sigma_max))
    assert out.shape == x.shape
    return ((out - exact).abs().max() / exact.abs().max()).item()


@pytest.mark.parametrize(
    ("sampler", "order", "tol_128"),
    [(sample_euler, 1, 2e-2), (sample_heun, 2, 1e-3), (sample_dpmpp_2m, 2, 1e-3)],
    ids=["euler", "heun", "dpmpp_2m"],
)
def test_sampler_converges_to_probability_flow_solution(sampler, order: int, tol_128: float) -> None:
    """Doubling n divides the error by 2^order: measured 2.00 / 2.00 (Euler), 4.23 / 4.11 (Heun), 4.35 / 4.16
    (DPM++2M) for n 32 -> 64 -> 128; the bands allow the pre-asymptotic drift without admitting the other order."""
    errors = [flow_error(sampler, ideal_denoiser(), n) for n in (32, 64, 128)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    band = (1.8, 2.2) if order == 1 else (3.6, 4.6)
    assert all(band[0] < r < band[1] for r in ratios), (errors, ratios)
    assert errors[-1] < tol_128, errors  # measured 1.5e-2 / 4.0e-4 / 4.0e-4


@pytest.mark.parametrize("sampler", [sample_euler, sample_heun, sample_dpmpp_2m], ids=["euler", "heun", "dpmpp_2m"])
def test_flow_check_fails_for_wrong_denoisers(sampler) -> None:
    """The convergence check compares numbers: a denoiser returning x, or one with the wrong data std, is far off."""
    assert flow_error(sampler, lambda x, sigma: x, 128) > 0.5
    assert flow_error(sampler, ideal_denoiser(0.6), 128) > 0.1


def ddim_reference(denoise, x: torch.Tensor, sigmas: list[float]) -> torch.Tensor:
    """The reference's "DDIM" update x <- (sigma'/sigma) x + (1 - sigma'/sigma) D(x; sigma) (§3.2), ending in D."""
    for sigma, sigma_next in zip(sigmas[:-1], sigmas[1:], strict=True):
        d = denoise(x, x.new_full((x.shape[0],), sigma))
        x = (sigma_next / sigma) * x + (1 - sigma_next / sigma) * d
    return x


@pytest.mark.parametrize("n", [1, 3, 10])
def test_euler_without_churn_equals_ddim_update(n: int) -> None:
    def nonlinear(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:  # any denoiser, not only a linear one
        sig = append_dims(sigma, x.dim())
        return torch.tanh(x / (1 + sig)) * (0.3 + x.mean(dim=(1, 2), keepdim=True) ** 2)

    x = initial_noise(10.0, seed=1, shape=(8, 12, 2))
    sigmas = sigmas_exponential(n, 0.05, 10.0)
    torch.testing.assert_close(
        sample_euler(nonlinear, x, sigmas), ddim_reference(nonlinear, x, sigmas.tolist()), rtol=0, atol=1e-12
    )
    # MPD's 3 steps on Gaussian data, written out: D at 10 and 0.7071, then the output D(x; 0.05)
    if n == 3:
        out = sample_euler(ideal_denoiser(), x, sigmas)
        factor = 1.0
        levels = sigmas.tolist()
        for sigma, sigma_next in zip(levels[:-2], levels[1:-1], strict=True):
            factor *= sigma_next / sigma + (1 - sigma_next / sigma) * S_DATA**2 / (S_DATA**2 + sigma**2)
        factor *= S_DATA**2 / (S_DATA**2 + levels[-2] ** 2)
        torch.testing.assert_close(out, factor * x, rtol=1e-12, atol=0)


@pytest.mark.parametrize("sampler", [sample_euler, sample_heun], ids=["euler", "heun"])
def test_churn_is_reproducible_and_changes_the_path(sampler) -> None:
    x = initial_noise(10.0, seed=2, shape=(16, 12, 2))
    sigmas = sigmas_karras(10, 0.05, 10.0)
    plain = sampler(ideal_denoiser(), x, sigmas)
    churned = sampler(ideal_denoiser(), x, sigmas, s_churn=5.0, generator=torch.Generator().manual_seed(3))
    again = sampler(ideal_denoiser(), x, sigmas, s_churn=5.0, generator=torch.Generator().manual_seed(3))
    other = sampler(ideal_denoiser(), x, sigmas, s_churn=5.0, generator=torch.Generator().manual_seed(4))
    assert torch.equal(churned, again)
    assert (churned - plain).abs().max() > 1e-2 and (churned - other).abs().max() > 1e-2
    # churn only acts for sigma in [s_tmin, s_tmax]: a window above the schedule leaves the ODE path unchanged
    gated = sampler(
        ideal_denoiser(), x, sigmas, s_churn=5.0, s_tmin=20.0, s_tmax=30.0, generator=torch.Generator().manual_seed(3)
    )
    torch.testing.assert_close(gated, plain, rtol=0, atol=0)


@pytest.mark.parametrize("sampler", [sample_euler, sample_heun], ids=["euler", "heun"])
@pytest.mark.parametrize(("s_churn", "gamma"), [(0.6, 0.3), (10.0, math.sqrt(2) - 1)], ids=["gamma", "capped"])
def test_churn_step_formula(sampler, s_churn: float, gamma: float) -> None:
    """Schedule [sigma, sigma', 0] with churn only at sigma (s_tmin between the two), Karras et al. 2022, Alg. 2:
    gamma = min(s_churn / n, sqrt(2) - 1) with n = 2 steps, sigma_hat = (1 + gamma) sigma,
    x_hat = x + sqrt(sigma_hat^2 - sigma^2) s_noise eps, d = (x_hat - D(x_hat; sigma_hat)) / sigma_hat, then an Euler
    (or Heun) step from sigma_hat to sigma' and the output D(x'; sigma'). eps is the generator's first standard normal
    draw of x's shape."""
    sigma, sigma_next, s_noise = 2.0, 1.0, 0.8
    denoise = ideal_denoiser()
    x = initial_noise(sigma, seed=5, shape=(4, 3, 2))
    out = sampler(
        denoise,
        x,
        torch.tensor([sigma, sigma_next, 0.0], dtype=torch.float64),
        s_churn=s_churn,
        s_tmin=1.5,
        s_noise=s_noise,
        generator=torch.Generator().manual_seed(6),
    )
    eps = torch.randn(x.shape, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    sigma_hat = (1 + gamma) * sigma
    x_hat = x + math.sqrt(sigma_hat**2 - sigma**2) * s_noise * eps

    def slope(y: torch.Tensor, level: float) -> torch.Tensor:
        return (y - S_DATA**2 / (S_DATA**2 + level**2) * y) / level

    d = slope(x_hat, sigma_hat)
    x_next = x_hat + (sigma_next - sigma_hat) * d
    if sampler is sample_heun:
        x_next = x_hat + (sigma_next - sigma_hat) * 0.5 * (d + slope(x_next, sigma_next))
    expected = S_DATA**2 / (S_DATA**2 + sigma_next**2) * x_next
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=0)


def dpmpp_2m_reference(denoise, x: torch.Tensor, sigmas: list[float]) -> torch.Tensor:
    """DPM-Solver++(2M), Lu et al. 2022, Alg. 2, for alpha_t = 1, sigma_t = sigma (lambda = -ln sigma):
    h_i = lambda_i - lambda_{i-1}, r_i = h_{i-1} / h_i, D_i = (1 + 1 / (2 r_i)) x0_{i-1} - x0_{i-2} / (2 r_i) (first
    step D_1 = x0_0), x_i = (sigma_i / sigma_{i-1}) x_{i-1} - (e^{-h_i} - 1) D_i; the final step to 0 returns x0."""
    x0_history: list[torch.Tensor] = []
    h_history: list[float] = []
    for sigma, sigma_next in zip(sigmas[:-1], sigmas[1:], strict=True):
        x0 = denoise(x, x.new_full((x.shape[0],), sigma))
        if sigma_next == 0:
            return x0
        h = math.log(sigma / sigma_next)
        if x0_history:
            r = h_history[-1] / h
            d = (1 + 1 / (2 * r)) * x0 - x0_history[-1] / (2 * r)
        else:
            d = x0
        x = (sigma_next / sigma) * x - (math.exp(-h) - 1) * d
        x0_history.append(x0)
        h_history.append(h)
    return x


def test_dpmpp_2m_matches_algorithm() -> None:
    """On a schedule whose step ratios r vary (Karras, rho = 7, and a shuffled one): the r_i convention matters only
    through the error constant (swapping r for 1 / r stays second order), so it is checked against Alg. 2 directly."""

    def nonlinear(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        return torch.sin(x) / (1 + append_dims(sigma, x.dim()) ** 2)

    x = initial_noise(10.0, seed=15, shape=(8, 12, 2))
    shuffled = torch.tensor([10.0, 6.0, 5.5, 1.0, 0.9, 0.2, 0.05, 0.0], dtype=torch.float64)
    for sigmas in (sigmas_karras(12, 0.05, 10.0), shuffled):
        torch.testing.assert_close(
            sample_dpmpp_2m(nonlinear, x, sigmas), dpmpp_2m_reference(nonlinear, x, sigmas.tolist()), rtol=0, atol=1e-12
        )


def test_stochastic_heun_keeps_the_data_marginal() -> None:
    """With churn the sampler is an SDE solver; for the ideal denoiser its output is still ~N(0, s^2). 8e4 values
    (std error of the std 0.25 %), 64 steps (discretisation ~0.5 %): 2 % fails a noise injection of the wrong size."""
    x = initial_noise(10.0, seed=7, shape=(40000, 2)) * math.sqrt(1 + S_DATA**2 / 100)  # x_T ~ N(0, s^2 + 10^2)
    out = sample_heun(
        ideal_denoiser(), x, sigmas_karras(64, 0.002, 10.0), s_churn=10.0, generator=torch.Generator().manual_seed(8)
    )
    assert out.std().item() == pytest.approx(S_DATA, rel=2e-2)


# ---------------------------------------------------------------------------------------------------------------
# DDPM (§4.2)


def ref_alphas_cumprod(num_train_steps: int, max_beta: float = 0.999) -> tuple[np.ndarray, np.ndarray]:
    """Nichol & Dhariwal 2021 cosine schedule, vectorised numpy: (betas, abar), each (N,)."""
    t = np.arange(num_train_steps + 1) / num_train_steps
    f = np.cos((t + 0.008) / 1.008 * np.pi / 2) ** 2
    betas = np.minimum(1 - f[1:] / f[:-1], max_beta)
    return betas, np.cumprod(1 - betas)


def test_betas_squaredcos_cap_v2() -> None:
    for n in (10, 100, 1000):
        betas = betas_squaredcos_cap_v2(n)
        assert betas.dtype == torch.float64 and betas.shape == (n,)
        np.testing.assert_allclose(betas.numpy(), ref_alphas_cumprod(n)[0], rtol=1e-12, atol=1e-15)
    assert betas_squaredcos_cap_v2(100)[-1].item() == 0.999  # abar(1) = 0: the cap binds at the last step
    assert betas_squaredcos_cap_v2(100, max_beta=0.5)[-1].item() == 0.5
    np.testing.assert_allclose(DDPMSchedule(100).alphas_cumprod.numpy(), ref_alphas_cumprod(100)[1], rtol=1e-12)


def test_ddpm_timesteps() -> None:
    schedule = DDPMSchedule(100)
    assert schedule.timesteps(5) == [80, 60, 40, 20, 0]  # §4.2, diffusers' "leading" spacing
    assert schedule.timesteps(10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    assert schedule.timesteps(100) == list(range(99, -1, -1))
    assert schedule.timesteps(1) == [0]
    for bad in (0, 101):
        with pytest.raises(ValueError, match="num_inference_steps"):
            schedule.timesteps(bad)
    with pytest.raises(ValueError, match="num_train_steps"):
        DDPMSchedule(0)


def test_add_noise_formula() -> None:
    schedule = DDPMSchedule(100)
    gen = torch.Generator().manual_seed(9)
    x0 = torch.randn(6, 12, 2, generator=gen, dtype=torch.float64)
    eps = torch.randn(6, 12, 2, generator=gen, dtype=torch.float64)
    t = torch.tensor([0, 1, 20, 50, 98, 99])
    abar = ref_alphas_cumprod(100)[1][t.numpy()][:, None, None]
    expected = np.sqrt(abar) * x0.numpy() + np.sqrt(1 - abar) * eps.numpy()
    np.testing.assert_allclose(schedule.add_noise(x0, eps, t).numpy(), expected, rtol=1e-12, atol=1e-14)
    assert schedule.add_noise(x0.float(), eps.float(), t).dtype == torch.float32


def ideal_eps(s: float, num_train_steps: int = 100):
    """eps_hat(x_t, t) = E[eps | x_t] = sqrt(1 - abar_t) x_t / (abar_t s^2 + 1 - abar_t) for x0 ~ N(0, s^2)."""
    abar = torch.from_numpy(ref_alphas_cumprod(num_train_steps)[1])

    def eps_model(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        assert t.shape == (x.shape[0],) and t.dtype == torch.long
        a = append_dims(abar[t].to(x.dtype), x.dim())
        return (1 - a).sqrt() * x / (a * s**2 + 1 - a)

    return eps_model


def pf_solution(x_t: torch.Tensor, abar_t: float, s: float) -> torch.Tensor:
    """Probability-flow solution at t = 0 for x0 ~ N(0, s^2): x_t s / sqrt(abar_t s^2 + 1 - abar_t)."""
    return x_t * s / math.sqrt(abar_t * s**2 + 1 - abar_t)


def test_ddim_follows_the_probability_flow() -> None:
    """DDIM (eta 0) is first order: 2.99e-2 at 50 steps, 1.57e-2 at 100 (includes the last step's denoise at
    abar_0 = 0.9994, a 1.3e-3 shrink). It is Euler in xbar = x / sqrt(abar), sigma = sqrt((1 - abar) / abar):
    compared against sample_euler on that grid with the ideal EDM denoiser, it agrees to rounding."""
    schedule = DDPMSchedule(100)
    abar = ref_alphas_cumprod(100)[1]
    x = torch.randn(4096, 12, 2, generator=torch.Generator().manual_seed(10), dtype=torch.float64)
    errors = []
    for n in (50, 100):
        out = sample_ddim(ideal_eps(S_DATA), x, schedule, n, eta=0.0, clip_sample=None)
        exact = pf_solution(x, abar[schedule.timesteps(n)[0]], S_DATA)
        errors.append(((out - exact).abs().max() / exact.abs().max()).item())
        steps = schedule.timesteps(n)
        sigmas = torch.tensor([math.sqrt((1 - abar[t]) / abar[t]) for t in steps] + [0.0], dtype=torch.float64)
        euler = sample_euler(ideal_denoiser(), x / math.sqrt(abar[steps[0]]), sigmas)
        torch.testing.assert_close(out, euler, rtol=1e-9, atol=1e-12)
    assert errors[1] < 3e-2 and 1.6 < errors[0] / errors[1] < 2.4, errors


def ddpm_output_std(schedule_abar: np.ndarray, steps: list[int], stride: int, s: float) -> float:
    """Std of ancestral DDPM's output for x_T ~ N(0, 1) and the ideal eps, by the scalar variance recursion
    Var' = A^2 Var + beta~, A = (sqrt(abar_prev) beta_t c + sqrt(alpha_t) (1 - abar_prev)) / (1 - abar_t),
    c = sqrt(abar_t) s^2 / (abar_t s^2 + 1 - abar_t) (x0_hat = c x_t), beta_t = 1 - abar_t / abar_prev
    (Ho et al. 2020, eq. 7)."""
    var = 1.0
    for t in steps:
        abar_t = schedule_abar[t]
        abar_prev = schedule_abar[t - stride] if t - stride >= 0 else 1.0
        alpha_t = abar_t / abar_prev
        c = math.sqrt(abar_t) * s**2 / (abar_t * s**2 + 1 - abar_t)
        gain = (math.sqrt(abar_prev) * (1 - alpha_t) * c + math.sqrt(alpha_t) * (1 - abar_prev)) / (1 - abar_t)
        beta_tilde = (1 - abar_prev) / (1 - abar_t) * (1 - alpha_t) if t > 0 else 0.0
        var = gain**2 * var + beta_tilde
    return math.sqrt(var)


@pytest.mark.parametrize("n", [5, 100])
def test_ddpm_sample_std(n: int) -> None:
    """2e5 samples: the std error of the std is s / sqrt(2 * 2e5) ~ 8e-4, so 4e-3 is 5 standard errors. The exact
    output std is below s (0.328 at 5 steps, 0.482 at 100): fixed-small variance drops Var(x0 | x_t), and the last
    step returns the posterior mean; at 100 steps that costs under 4 %."""
    schedule = DDPMSchedule(100)
    abar = ref_alphas_cumprod(100)[1]
    x = torch.randn(200000, 1, generator=torch.Generator().manual_seed(11), dtype=torch.float64)
    out = sample_ddpm(ideal_eps(S_DATA), x, schedule, n, clip_sample=None, generator=torch.Generator().manual_seed(12))
    expected = ddpm_output_std(abar, schedule.timesteps(n), 100 // n, S_DATA)
    assert out.std().item() == pytest.approx(expected, abs=4e-3)
    if n == 100:
        assert expected == pytest.approx(S_DATA, rel=4e-2)
    # DDIM with eta = 1 is the same Markov chain (Song et al. 2021, sec. 4.1) and draws the same noise
    ddim = sample_ddim(
        ideal_eps(S_DATA), x, schedule, n, eta=1.0, clip_sample=None, generator=torch.Generator().manual_seed(12)
    )
    torch.testing.assert_close(ddim, out, rtol=0, atol=1e-10)


def strided_steps(abar: np.ndarray, n: int) -> list[tuple[int, float, float]]:
    """(t, abar_t, abar_prev) for n leading-spaced steps of a 100-step schedule, abar_prev = 1 past t = 0."""
    stride = 100 // n
    return [(t, abar[t], abar[t - stride] if t >= stride else 1.0) for t in range(stride * (n - 1), -1, -stride)]


def ddpm_ddim_reference(eps_model, x: torch.Tensor, n: int, clip: float, eta: float | None, seed: int) -> torch.Tensor:
    """Written from the papers with diffusers' conventions: x0_hat = clip((x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t)).
    eta None: ancestral DDPM (Ho et al. 2020, eqs. 6-7, strided beta_t = 1 - abar_t / abar_prev, fixed-small variance).
    Otherwise DDIM (Song et al. 2021, eq. 12) with eps re-derived from the clipped x0_hat."""
    gen = torch.Generator().manual_seed(seed)
    for t, abar_t, abar_prev in strided_steps(ref_alphas_cumprod(100)[1], n):
        beta_t = 1 - abar_t / abar_prev
        eps = eps_model(x, torch.full((x.shape[0],), t, dtype=torch.long))
        x0 = ((x - math.sqrt(1 - abar_t) * eps) / math.sqrt(abar_t)).clamp(-clip, clip)
        var = (1 - abar_prev) / (1 - abar_t) * beta_t
        if eta is None:
            coef_x0 = math.sqrt(abar_prev) * beta_t / (1 - abar_t)
            coef_xt = math.sqrt(1 - beta_t) * (1 - abar_prev) / (1 - abar_t)
            x = coef_x0 * x0 + coef_xt * x
            if t > 0:
                x = x + math.sqrt(var) * torch.randn(x.shape, generator=gen, dtype=x.dtype)
        else:
            eps = (x - math.sqrt(abar_t) * x0) / math.sqrt(1 - abar_t)
            std = eta * math.sqrt(var)
            x = math.sqrt(abar_prev) * x0 + math.sqrt(1 - abar_prev - std**2) * eps
            if std > 0:
                x = x + std * torch.randn(x.shape, generator=gen, dtype=x.dtype)
    return x


@pytest.mark.parametrize("eta", [None, 0.0, 0.5], ids=["ddpm", "ddim", "ddim_eta"])
def test_clipped_sampling_matches_the_equations(eta: float | None) -> None:
    """With clip_sample=1 on data of std 3 most x0 estimates are clipped, so this checks the clipped paths (and DDIM's
    re-derived eps) step by step against the reference above. The eps model is the ideal one plus a non-monotone
    term: with the ideal model alone, a clipped estimate stays saturated and DDIM (eta 0) would give the same output
    with or without the re-derived eps."""
    ideal = ideal_eps(3.0)

    def eps(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return ideal(x, t) + 0.5 * torch.sin(3 * x)

    schedule = DDPMSchedule(100)
    x = torch.randn(64, 12, 2, generator=torch.Generator().manual_seed(16), dtype=torch.float64)
    for n in (2, 5, 10):
        gen = torch.Generator().manual_seed(17)
        if eta is None:
            out = sample_ddpm(eps, x, schedule, n, clip_sample=1.0, generator=gen)
        else:
            out = sample_ddim(eps, x, schedule, n, eta=eta, clip_sample=1.0, generator=gen)
        torch.testing.assert_close(out, ddpm_ddim_reference(eps, x, n, 1.0, eta, 17), rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [1, 5])
def test_clip_sample_bounds_the_output(n: int) -> None:
    """Data of std 3 lie mostly outside [-1, 1]. Both samplers' last step returns the (clipped) x0 estimate itself
    (abar_prev = 1 at t = 0, no noise), so with clip_sample=1 the output is inside [-1, 1] up to one rounding; without
    clipping it is not."""
    schedule = DDPMSchedule(100)
    x = torch.randn(2000, 12, 2, generator=torch.Generator().manual_seed(13), dtype=torch.float64)
    eps = ideal_eps(3.0)
    for clipped, unclipped in (
        (
            sample_ddpm(eps, x, schedule, n, clip_sample=1.0, generator=torch.Generator().manual_seed(14)),
            sample_ddpm(eps, x, schedule, n, clip_sample=None, generator=torch.Generator().manual_seed(14)),
        ),
        (sample_ddim(eps, x, schedule, n, clip_sample=1.0), sample_ddim(eps, x, schedule, n, clip_sample=None)),
    ):
        assert clipped.abs().max().item() <= 1.0 + 1e-12
        assert unclipped.abs().max().item() > 3.0


# ---------------------------------------------------------------------------------------------------------------
# The shared score denoiser (score.py): preconditioning, noise, loss and sampling around a network F
# ---------------------------------------------------------------------------------------------------------------


def _ideal_network(scaling: str):
    """F(c_in x, c_noise) that makes D the ideal denoiser of N(0, S_DATA^2) data, written from EDM's Table 1:
    sigma = exp(4 c_noise), x = x_in sqrt(sigma^2 + sigma_d^2), F = (D* - c_skip x) / c_out."""

    def network(x_in: torch.Tensor, c_noise: torch.Tensor) -> torch.Tensor:
        sigma = append_dims((4 * c_noise).exp(), x_in.dim())
        x = x_in * (sigma**2 + SIGMA_DATA**2).sqrt()
        ideal = S_DATA**2 / (S_DATA**2 + sigma**2) * x
        if scaling == "trajectory":  # c_skip 0, c_out 1
            return ideal
        c_skip = SIGMA_DATA**2 / (sigma**2 + SIGMA_DATA**2)
        c_out = sigma * SIGMA_DATA / (sigma**2 + SIGMA_DATA**2).sqrt()
        return (ideal - c_skip * x) / c_out

    return network


@pytest.mark.parametrize("scaling", ["edm", "trajectory"])
def test_score_diffusion_denoises_with_the_preconditioning_and_samples_the_flow(scaling: str) -> None:
    from mpdiff.diffusion.score import DiffusionConfig, ScoreDiffusion

    diffusion = ScoreDiffusion(DiffusionConfig(sigma_min=0.002, sigma_max=2.0, num_steps=128, schedule="karras",
                                               sampler="heun"), scaling)
    x = torch.randn(64, 3, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    sigma = torch.linspace(0.01, 5.0, 64, dtype=torch.float64)
    denoised = diffusion.denoise(_ideal_network(scaling), x, sigma)
    ideal = S_DATA**2 / (S_DATA**2 + append_dims(sigma, 3) ** 2) * x
    torch.testing.assert_close(denoised, ideal, rtol=1e-12, atol=1e-12)
    # sampling: the probability-flow ODE of Gaussian data from sigma_max to 0 (see flow_error)
    out = diffusion.sample(lambda x, s: diffusion.denoise(_ideal_network(scaling), x, s), (256, 1, 1),
                           x, torch.Generator().manual_seed(1))
    start = torch.randn(256, 1, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 2.0
    exact = start * S_DATA / math.sqrt(S_DATA**2 + 2.0**2)
    assert ((out - exact).abs().max() / exact.abs().max()).item() < 1e-3  # Heun, 128 steps (see flow_error)


def test_score_diffusion_noise_and_per_sample_loss() -> None:
    from mpdiff.diffusion.score import DiffusionConfig, ScoreDiffusion

    config = DiffusionConfig(sigma_min=0.05, sigma_max=1.0, loc=-0.7, scale=0.5)
    target = torch.randn(256, 12, 2, generator=torch.Generator().manual_seed(0))
    x, sigma = ScoreDiffusion(config, "edm").add_noise(target, torch.Generator().manual_seed(3))
    assert sigma.shape == (256,) and sigma.min() >= 0.05 and sigma.max() <= 1.0
    again = torch.Generator().manual_seed(3)  # sigma first, then the noise, from one generator
    expected_sigma = rand_log_logistic((256,), -0.7, 0.5, 0.05, 1.0, generator=again)
    eps = torch.randn(target.shape, generator=again)
    torch.testing.assert_close(sigma, expected_sigma)
    torch.testing.assert_close(x, target + sigma[:, None, None] * eps)
    denoised = target + 0.1 * torch.arange(256.0)[:, None, None] / 256  # sample b is off by 0.1 b / 256
    plain = ScoreDiffusion(config, "edm").loss(denoised, target, sigma)
    torch.testing.assert_close(plain, (0.1 * torch.arange(256.0) / 256) ** 2)
    weighted = ScoreDiffusion(config, "edm", "edm").loss(denoised, target, sigma)
    c_out = sigma * SIGMA_DATA / (sigma**2 + SIGMA_DATA**2).sqrt()
    torch.testing.assert_close(weighted, plain / c_out**2)
    with pytest.raises(ValueError, match="scaling must be one of"):
        ScoreDiffusion(config, "karras")


@pytest.mark.parametrize("name", ["euler", "heun", "dpmpp_2m"])
def test_every_sampler_takes_a_generator(name: str) -> None:
    x = torch.randn(3, 4, 2)
    out = get_sampler(name)(lambda x, s: 0.5 * x, x, get_sigmas("exponential", 3, 0.05, 1.0),
                            generator=torch.Generator().manual_seed(0))
    assert out.shape == x.shape


MODE, WIDTH = 0.5, 0.05  # x0 = +-MODE + N(0, WIDTH^2), equal weights: a sharp two-way decision (OA's rows)


def mixture_x0_mean(x: torch.Tensor, a: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """E[x0 | a x0 + s n = x] for the two-mode mixture above (each mode's Gaussian posterior, weighted by its
    responsibility): the ideal denoiser, whatever the parametrisation (DDPM: a = sqrt(abar), s = sqrt(1 - abar);
    EDM: a = 1, s = sigma). x (B, 1); a and s broadcast to it ((B, 1) or scalars). Returns (B, 1)."""
    v = (a * WIDTH) ** 2 + s**2
    right = torch.sigmoid(2 * a * MODE * x / v)  # responsibility of +MODE: exp(-(x - aM)^2 / 2v) / (sum of both)
    post = lambda m: m + a * WIDTH**2 / v * (x - a * m)  # noqa: E731
    return right * post(MODE) + (1 - right) * post(-MODE)


def between_modes(x: torch.Tensor) -> float:
    return (x.abs() < MODE / 2).double().mean().item()


def test_five_ddpm_steps_cannot_sample_a_sharp_two_way_decision_even_with_the_ideal_model() -> None:
    """Why DP-T's 5 steps (the paper's) lose to 20-50 on OA with the same weights (learning.md 1.6g): on the 100-step
    cosine schedule, the strided ancestral sampler (and DDIM) with the *ideal* noise prediction of a two-mode
    mixture puts 15 % of its samples between the modes at 5 steps, 3 % at 10 (DP-C's) and under 1 % at 20; BESO's
    5 Euler steps on sigma 1 .. 0.05 put 0.1 % there. A policy sampling between 'left' and 'right' of an obstacle
    goes into it."""
    schedule = DDPMSchedule(100)
    abar = schedule.alphas_cumprod

    def eps(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a = abar[t].to(x.dtype)[:, None].sqrt()
        s = (1 - a**2).sqrt()
        return (x - a * mixture_x0_mean(x, a, s)) / s

    x = torch.randn(100000, 1, generator=torch.Generator().manual_seed(13), dtype=torch.float64)
    ddpm = {n: between_modes(sample_ddpm(eps, x, schedule, n, clip_sample=None,
                                         generator=torch.Generator().manual_seed(14))) for n in (5, 10, 20)}
    ddim5 = between_modes(sample_ddim(eps, x, schedule, 5, clip_sample=None))
    assert ddpm[5] > 0.12 and ddim5 > 0.10 and 0.01 < ddpm[10] < 0.05 and ddpm[20] < 0.005, (ddpm, ddim5)
    one = torch.ones((), dtype=torch.float64)
    euler = sample_euler(lambda y, sigma: mixture_x0_mean(y, one, sigma[:, None]), x * 1.0,
                         sigmas_exponential(5, 0.05, 1.0))
    assert between_modes(euler) < 0.005
