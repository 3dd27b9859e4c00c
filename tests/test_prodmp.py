"""Tests of mpdiff.prodmp against computations written here from reference-mpd.md §1, not against the module.

The main reference is a direct numerical integration of the ProDMP's ODE in scaled time s = t / tau (§1.3),

    y'' + alpha y' + (alpha^2 / 4) y = (alpha^2 / 4) g_abs + x(s) sum_i w_i phi_i(x(s)),

with y(0) = y0, dy/ds(0) = tau v0 (§1.4) and velocities (dy/ds) / tau, solved by scipy's DOP853 at rtol = atol =
1e-12. The phase, RBF centres, bandwidths and normalisation used by that ODE are re-implemented below from the §1.2
formulas; nothing in this file evaluates mpdiff's basis except where a test is about the basis object itself.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from mpdiff.prodmp import ProDMP, _basis_centres

# Both decode (closed forms + 8-point Gauss-Legendre on 1/256 panels, ~1e-13) and DOP853 at rtol = atol = 1e-12
# (global error ~1e-11 over s in [0, 6]) are far more accurate than this; measured agreement is ~1e-12. The margin
# is still ~100x below the errors of plausible mistakes: the reference's linear table interpolation (3e-4, §1.6), a
# missing 1e-15 guard in the RBF normalisation (1e-5 for N 3, 0.3 for N 12), a shifted centre or a wrong bandwidth.
ODE_RTOL = 1e-6


# ---------------------------------------------------------------------------------------------------------------
# Independent reference: the §1.2 basis and a direct ODE solve.


def ref_centres(num_basis: int, alpha_phase: float, bandwidth_factor: float) -> tuple[np.ndarray, np.ndarray]:
    """§1.2 for N > 1 and no outside bases: N centre times equally spaced over s in [0, 1], mapped to phase with
    exp(-alpha_phase s); h_i = factor / (c_{i+1} - c_i)^2 with one extra centre a spacing past the last."""
    s_centres = np.array([i / (num_basis - 1) for i in range(num_basis + 1)])
    c = np.exp(-alpha_phase * s_centres)
    h = bandwidth_factor / (c[1:] - c[:-1]) ** 2
    return c[:-1], h


def ref_forcing(s: float, weights: np.ndarray, c: np.ndarray, h: np.ndarray, alpha_phase: float) -> np.ndarray:
    """f(s) = x(s) sum_i w_i phi_i(x(s)), phi_i = exp(-h_i (x - c_i)^2 / 2) / (sum_j ... + 1e-15) (§1.2).

    The 1e-15 guard is part of the specification and matters: past the last centre the unnormalised sum underflows
    (N 12: from s ~ 1.3) and the guard switches the forcing off there. weights: (M, N) -> (M,)."""
    x = math.exp(-alpha_phase * s)
    phi = np.exp(-0.5 * h * (x - c) ** 2)
    phi = phi / (phi.sum() + 1e-15)
    return x * (weights @ phi)


def ref_decode(
    times: np.ndarray,
    params: np.ndarray,
    init_pos: np.ndarray,
    init_vel: np.ndarray,
    *,
    num_basis: int,
    tau: float,
    alpha: float = 10.0,
    alpha_phase: float = 1.0,
    bandwidth_factor: float = 9.0,
    weights_scale: float | np.ndarray = 1.0,
    goal_scale: float = 1.0,
    relative_goal: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (per second) by integrating the ODE with DOP853 (rtol = atol = 1e-12).

    Args:
        times: (T,) seconds in [0, 6 tau], any order.
        params: (B, D (N + 1)) DoF-major [w_1 .. w_N, g]; init_pos, init_vel: (B, D).
    Returns:
        (B, T, D) positions and (B, T, D) velocities.
    """
    batch, dof = init_pos.shape
    theta = params.reshape(batch * dof, num_basis + 1)  # every (row, DoF) pair is one independent ODE
    weights = theta[:, :num_basis] * np.broadcast_to(weights_scale, (num_basis,))
    goal = goal_scale * theta[:, num_basis] + (init_pos.reshape(-1) if relative_goal else 0.0)
    c, h = ref_centres(num_basis, alpha_phase, bandwidth_factor)
    m = batch * dof

    def rhs(s: float, state: np.ndarray) -> np.ndarray:
        y, dy = state[:m], state[m:]
        ddy = alpha**2 / 4 * (goal - y) - alpha * dy + ref_forcing(s, weights, c, h, alpha_phase)
        return np.concatenate([dy, ddy])

    s_query = np.asarray(times, dtype=np.float64) / tau
    s_eval, inverse = np.unique(s_query, return_inverse=True)
    state0 = np.concatenate([init_pos.reshape(-1), tau * init_vel.reshape(-1)])
    if s_eval[-1] > 0:
        sol = solve_ivp(rhs, (0.0, s_eval[-1]), state0, method="DOP853", rtol=1e-12, atol=1e-12, t_eval=s_eval)
        assert sol.success, sol.message
        states = sol.y  # (2M, K)
    else:
        states = state0[:, None]
    states = states[:, inverse]  # (2M, T) back in query order
    pos = states[:m].reshape(batch, dof, -1).transpose(0, 2, 1)
    vel = states[m:].reshape(batch, dof, -1).transpose(0, 2, 1) / tau
    return pos, vel


def random_inputs(
    num_dof: int, num_basis: int, batch: int, seed: int, dtype: torch.dtype = torch.float64, weight_std: float = 50.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """params (B, P), init_pos (B, D), init_vel (B, D). Weights of O(50) as the raw basis needs (§1.10)."""
    gen = torch.Generator().manual_seed(seed)
    theta = torch.randn(batch, num_dof, num_basis + 1, generator=gen, dtype=torch.float64)
    theta[..., :num_basis] *= weight_std
    init_pos = torch.randn(batch, num_dof, generator=gen, dtype=torch.float64)
    init_vel = torch.randn(batch, num_dof, generator=gen, dtype=torch.float64)
    return theta.reshape(batch, -1).to(dtype), init_pos.to(dtype), init_vel.to(dtype)


def assert_close_scaled(actual: np.ndarray, expected: np.ndarray, rtol: float) -> None:
    """|actual - expected| <= rtol * max(1, max |expected|): a tolerance relative to the trajectory's scale, as
    pointwise relative errors are meaningless where a trajectory crosses zero."""
    scale = max(1.0, float(np.abs(expected).max()))
    np.testing.assert_allclose(actual, expected, rtol=0, atol=rtol * scale)


PAPER = {"num_dof": 4, "num_basis": 3, "dt": 0.1, "traj_steps": 12, "tau": 1.2}  # SOFA tasks, §1.9
OA = {"num_dof": 2, "num_basis": 12, "dt": 1 / 30, "traj_steps": 12, "tau": 0.4}  # obstacle avoidance, §1.9

ODE_CASES = {
    "seed0": ({"num_dof": 3, "num_basis": 5, "dt": 0.05, "traj_steps": 10}, 0),
    "seed1_alpha": (
        {
            "num_dof": 2,
            "num_basis": 4,
            "dt": 0.1,
            "traj_steps": 8,
            "alpha": 16.0,
            "alpha_phase": 2.0,
            "basis_bandwidth_factor": 3.0,
        },
        1,
    ),
    "seed2_tau": ({"num_dof": 2, "num_basis": 6, "dt": 0.02, "traj_steps": 25, "tau": 0.7}, 2),
    "scales_absolute_goal": (
        {
            "num_dof": 2,
            "num_basis": 4,
            "dt": 0.1,
            "traj_steps": 12,
            "weights_scale": [0.5, 2.0, 1.5, 3.0],
            "goal_scale": 1.7,
            "relative_goal": False,
        },
        3,
    ),
    "scalar_weights_scale": (
        {"num_dof": 2, "num_basis": 3, "dt": 0.1, "traj_steps": 12, "weights_scale": 2.0, "goal_scale": 0.6},
        4,
    ),
    "paper": (PAPER, 5),
    "obstacle_avoidance": (OA, 6),
}


@pytest.mark.parametrize(("config", "seed"), list(ODE_CASES.values()), ids=list(ODE_CASES))
def test_decode_matches_ode_integration(config: dict, seed: int) -> None:
    mp = ProDMP(**config)
    params, init_pos, init_vel = random_inputs(mp.num_dof, mp.num_basis, batch=3, seed=seed)
    default_times = np.arange(1, mp.traj_steps + 1) * mp.dt
    gen = np.random.default_rng(seed)
    arbitrary_times = np.concatenate([[0.0, 6 * mp.tau], gen.uniform(0, 6 * mp.tau, 30)])  # unsorted, both ends
    ref_kwargs = {
        "num_basis": mp.num_basis,
        "tau": mp.tau,
        "alpha": config.get("alpha", 10.0),
        "alpha_phase": config.get("alpha_phase", 1.0),
        "bandwidth_factor": config.get("basis_bandwidth_factor", 9.0),
        "weights_scale": np.asarray(config.get("weights_scale", 1.0)),
        "goal_scale": config.get("goal_scale", 1.0),
        "relative_goal": config.get("relative_goal", True),
    }
    ref_pos, ref_vel = ref_decode(
        np.concatenate([default_times, arbitrary_times]),
        params.numpy(),
        init_pos.numpy(),
        init_vel.numpy(),
        **ref_kwargs,
    )
    steps = mp.traj_steps

    pos, vel = mp.decode(params, init_pos, init_vel, return_velocity=True)  # default grid dt .. T dt
    assert pos.shape == vel.shape == (3, steps, mp.num_dof) and pos.dtype == torch.float64
    assert_close_scaled(pos.numpy(), ref_pos[:, :steps], ODE_RTOL)
    assert_close_scaled(vel.numpy(), ref_vel[:, :steps], ODE_RTOL)

    pos, vel = mp.decode(params, init_pos, init_vel, times=torch.from_numpy(arbitrary_times), return_velocity=True)
    assert_close_scaled(pos.numpy(), ref_pos[:, steps:], ODE_RTOL)
    assert_close_scaled(vel.numpy(), ref_vel[:, steps:], ODE_RTOL)


def test_basis_centres_match_reference_example() -> None:
    centres, widths = _basis_centres(3, alpha_phase=1.0, bandwidth_factor=9.0, num_basis_outside=0)
    np.testing.assert_allclose(centres, [1.0, 0.607, 0.368], atol=5e-4)  # §1.2, quoted to 3 decimals
    np.testing.assert_allclose(widths, [58, 158, 430], rtol=5e-3)  # quoted to 2-3 significant digits
    for num_basis in (3, 12):
        centres, widths = _basis_centres(num_basis, 1.0, 9.0, 0)
        ref_c, ref_h = ref_centres(num_basis, 1.0, 9.0)
        np.testing.assert_allclose(centres, ref_c, rtol=1e-12)
        np.testing.assert_allclose(widths, ref_h, rtol=1e-12)
    centres, widths = _basis_centres(12, 1.0, 9.0, 0)
    assert centres[0] == 1.0 and centres[-1] == pytest.approx(math.exp(-1.0), rel=1e-12)
    assert widths[0] == pytest.approx(1.2e3, rel=0.05) and widths[-1] == pytest.approx(8.8e3, rel=0.01)  # §1.2


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("config", [PAPER, OA, {**PAPER, "relative_goal": False, "weights_scale": 3.0}])
def test_initial_state_is_exact(config: dict, dtype: torch.dtype) -> None:
    mp = ProDMP(**config)
    params, init_pos, init_vel = random_inputs(mp.num_dof, mp.num_basis, batch=8, seed=11, dtype=dtype)
    pos, vel = mp.decode(params, init_pos, init_vel, times=torch.zeros(1), return_velocity=True)
    assert pos.dtype == vel.dtype == dtype
    assert torch.equal(pos[:, 0], init_pos)  # exactly: the basis row at s = 0 is [0 .. 0, 1, 0] (§1.4)
    assert torch.equal(vel[:, 0], init_vel)


@pytest.mark.parametrize("relative_goal", [True, False])
def test_zero_params_closed_form(relative_goal: bool) -> None:
    """theta = 0: y = y0 + tau v0 s e^{-alpha s/2} (relative goal, §1.5) or, with g_abs = 0,
    (1 + alpha s/2) e^{-alpha s/2} y0 + tau v0 s e^{-alpha s/2} (§1.4)."""
    mp = ProDMP(**PAPER, relative_goal=relative_goal)
    _, init_pos, init_vel = random_inputs(mp.num_dof, mp.num_basis, batch=4, seed=3)
    times = torch.linspace(0, 6 * mp.tau, 97, dtype=torch.float64)
    pos, vel = mp.decode(
        torch.zeros(4, mp.num_params, dtype=torch.float64), init_pos, init_vel, times=times, return_velocity=True
    )
    s = (times / mp.tau).numpy()[None, :, None]
    decay = np.exp(-mp.alpha * s / 2)
    y0, v0 = init_pos.numpy()[:, None], init_vel.numpy()[:, None]
    if relative_goal:
        exp_pos = y0 + mp.tau * v0 * s * decay
        exp_vel = v0 * (1 - mp.alpha * s / 2) * decay
    else:
        exp_pos = (1 + mp.alpha * s / 2) * decay * y0 + mp.tau * v0 * s * decay
        exp_vel = -(mp.alpha**2) / 4 * s * decay * y0 / mp.tau + v0 * (1 - mp.alpha * s / 2) * decay
    np.testing.assert_allclose(pos.numpy(), exp_pos, rtol=0, atol=1e-12)  # closed forms on both sides
    np.testing.assert_allclose(vel.numpy(), exp_vel, rtol=0, atol=1e-12)


def test_goal_basis_closed_form() -> None:
    """Only a relative goal g: y = y0 + g (1 - (1 + alpha s/2) e^{-alpha s/2}) with v0 = 0 (§1.3, §1.5)."""
    mp = ProDMP(**OA)
    theta = torch.zeros(2, mp.num_dof, mp.num_basis + 1, dtype=torch.float64)
    theta[..., -1] = torch.tensor([[0.3, -1.2], [2.0, 0.7]], dtype=torch.float64)
    init_pos = torch.tensor([[0.1, 0.2], [-0.5, 1.0]], dtype=torch.float64)
    times = torch.linspace(0, 6 * mp.tau, 61, dtype=torch.float64)
    pos = mp.decode(theta.reshape(2, -1), init_pos, torch.zeros_like(init_pos), times=times)
    s = (times / mp.tau).numpy()[None, :, None]
    expected = init_pos.numpy()[:, None] + theta[..., -1].numpy()[:, None] * (
        1 - (1 + mp.alpha * s / 2) * np.exp(-mp.alpha * s / 2)
    )
    np.testing.assert_allclose(pos.numpy(), expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("config", [PAPER, OA], ids=["paper_N3", "oa_N12"])
@pytest.mark.parametrize("batched_times", [False, True], ids=["times_T", "times_BT"])
def test_fit_then_decode_reproduces_trajectory(config: dict, batched_times: bool) -> None:
    """A trajectory in the span is recovered. N 12 has 13 parameters per DoF for 12 samples, so only the trajectory
    (not the parameters) is identifiable. ridge 1e-15 keeps N 12 solvable; the default ridge 1e-9 (on unit-norm
    columns) is checked to the same tolerance."""
    mp = ProDMP(**config)
    batch = 5
    params, init_pos, init_vel = random_inputs(mp.num_dof, mp.num_basis, batch=batch, seed=21)
    times = None
    if batched_times:  # a different sorted grid per row, within [0, 2 tau]
        gen = torch.Generator().manual_seed(22)
        times = torch.sort(2 * mp.tau * torch.rand(batch, mp.traj_steps, generator=gen, dtype=torch.float64)).values
    traj = mp.decode(params, init_pos, init_vel, times=times)

    fitted = mp.fit(traj, init_pos, init_vel, times=times, ridge=1e-15)
    refit = mp.decode(fitted, init_pos, init_vel, times=times)
    # measured 3e-11 (N 3) and 2e-9 (N 12) on the default grid; 2e-7 for N 12 on the random (B, T) grids, where
    # the 13 x 13 normal equations are solved at a condition number near 1 / eps
    assert_close_scaled(refit.numpy(), traj.numpy(), 1e-6)
    if mp.num_basis + 1 <= mp.traj_steps and not batched_times:
        np.testing.assert_allclose(fitted.numpy(), params.numpy(), rtol=0, atol=1e-6 * params.abs().max().item())

    # fit scales the basis columns to unit norm before applying the ridge, so the default 1e-9 is small for the
    # tiny raw weight columns too
    refit_default = mp.decode(mp.fit(traj, init_pos, init_vel, times=times), init_pos, init_vel, times=times)
    assert_close_scaled(refit_default.numpy(), traj.numpy(), 1e-6)


def test_fit_default_ridge_is_harmless_with_auto_scale() -> None:
    """With columns of order 1 (auto_scale_basis) the default ridge 1e-9 costs ~1e-7 of the trajectory."""
    mp = ProDMP(**OA, auto_scale_basis=True)
    params, init_pos, init_vel = random_inputs(mp.num_dof, mp.num_basis, batch=5, seed=23, weight_std=1.0)
    traj = mp.decode(params, init_pos, init_vel)
    refit = mp.decode(mp.fit(traj, init_pos, init_vel), init_pos, init_vel)
    assert_close_scaled(refit.numpy(), traj.numpy(), 1e-6)


@pytest.mark.parametrize(("dtype", "rtol"), [(torch.float32, 1e-6), (torch.float64, 1e-12)])
def test_dense_decode_matches_default_grid(dtype: torch.dtype, rtol: float) -> None:
    """1 kHz decode (t = k ms, k = 1 .. 1200) equals the 10 Hz grid at shared instants: the basis is evaluated at
    each query time, not interpolated from a table (§1.6, §1.8). float32 tolerance: one rounding of the float64 basis
    plus a 6-term float32 dot product, ~1e-7 of the trajectory scale."""
    mp = ProDMP(**PAPER)
    params, init_pos, init_vel = random_inputs(mp.num_dof, mp.num_basis, batch=4, seed=31, dtype=dtype)
    coarse_pos, coarse_vel = mp.decode(params, init_pos, init_vel, return_velocity=True)
    dense_times = torch.arange(1, 1201, dtype=torch.float64) * 1e-3
    dense_pos, dense_vel = mp.decode(params, init_pos, init_vel, times=dense_times, return_velocity=True)
    assert dense_pos.shape == (4, 1200, mp.num_dof)
    shared = torch.arange(99, 1200, 100)  # k = 100, 200, ..., 1200
    assert_close_scaled(dense_pos[:, shared].double().numpy(), coarse_pos.double().numpy(), rtol)
    assert_close_scaled(dense_vel[:, shared].double().numpy(), coarse_vel.double().numpy(), rtol)


def test_batched_times_match_per_row_decodes() -> None:
    mp = ProDMP(**OA)
    batch = 4
    params, init_pos, init_vel = random_inputs(mp.num_dof, mp.num_basis, batch=batch, seed=41)
    gen = torch.Generator().manual_seed(42)
    times = 6 * mp.tau * torch.rand(batch, 9, generator=gen, dtype=torch.float64)
    times[1] = times[0]  # two rows sharing a grid must not confuse the per-grid basis
    pos, vel = mp.decode(params, init_pos, init_vel, times=times, return_velocity=True)
    assert pos.shape == (batch, 9, mp.num_dof)
    for b in range(batch):
        row_pos, row_vel = mp.decode(
            params[b : b + 1], init_pos[b : b + 1], init_vel[b : b + 1], times=times[b], return_velocity=True
        )
        torch.testing.assert_close(pos[b], row_pos[0], rtol=0, atol=1e-12)
        torch.testing.assert_close(vel[b], row_vel[0], rtol=0, atol=1e-12)
    # and the first row against the ODE, so the batched path is also checked against an independent solution
    ref_pos, _ = ref_decode(
        times[0].numpy(),
        params[:1].numpy(),
        init_pos[:1].numpy(),
        init_vel[:1].numpy(),
        num_basis=mp.num_basis,
        tau=mp.tau,
    )
    assert_close_scaled(pos[:1].numpy(), ref_pos, ODE_RTOL)


def test_scalar_weights_scale_doubles_the_weight_part() -> None:
    """The reference silently replaces a scalar weights_scale by ones (§1.5); here 2.0 must double the weight part
    y - y(w = 0) and leave the rest alone."""
    config = {**PAPER, "relative_goal": True}
    params, init_pos, init_vel = random_inputs(4, 3, batch=3, seed=51)
    no_weights = params.view(3, 4, 4).clone()
    no_weights[..., :3] = 0
    no_weights = no_weights.reshape(3, -1)
    times = torch.linspace(0, 6 * 1.2, 50, dtype=torch.float64)
    plain, doubled = ProDMP(**config), ProDMP(**config, weights_scale=2.0)
    base = plain.decode(no_weights, init_pos, init_vel, times=times)
    weight_part = plain.decode(params, init_pos, init_vel, times=times) - base
    assert weight_part.abs().max() > 0.1  # weights of O(50) on bases peaking near 0.016
    torch.testing.assert_close(doubled.decode(no_weights, init_pos, init_vel, times=times), base, rtol=0, atol=1e-12)
    torch.testing.assert_close(
        doubled.decode(params, init_pos, init_vel, times=times) - base, 2 * weight_part, rtol=0, atol=1e-12
    )


@pytest.mark.parametrize("config", [PAPER, OA], ids=["paper_N3", "oa_N12"])
def test_auto_scale_basis_only_rescales_parameters(config: dict) -> None:
    """auto_scale_basis divides each theta column by its max |.| over [0, 6 tau]. So decode_auto(theta * k) must
    equal decode_plain(theta), with k_j the max |column j| of the unscaled basis, derived here from
    `ProDMP.basis` of the plain object on a 12001-point grid. The implementation takes the max on its own, coarser
    grid, which underestimates a peak by <= ~5e-5 relative (h^2 |f''| / 8 for the narrowest N 12 basis), hence
    the 2e-4 tolerance; the goal column's max (~1 at 6 tau) is reached on any grid containing the endpoint."""
    plain, auto = ProDMP(**config), ProDMP(**config, auto_scale_basis=True)
    n = plain.num_basis
    grid = np.linspace(0.0, 6 * plain.tau, 12001)
    k = np.abs(plain.basis(grid)[0][:, : n + 1]).max(axis=0)  # (N + 1,) per-column scale
    assert k[:n].max() < 0.02 and k[n] == pytest.approx(1.0, abs=1e-9)  # raw weight bases are tiny (§1.10)

    params, init_pos, init_vel = random_inputs(plain.num_dof, n, batch=3, seed=61)
    scaled = params * torch.from_numpy(np.tile(k, plain.num_dof))
    times = torch.linspace(0, 6 * plain.tau, 73, dtype=torch.float64)
    expected_pos, expected_vel = plain.decode(params, init_pos, init_vel, times=times, return_velocity=True)
    pos, vel = auto.decode(scaled, init_pos, init_vel, times=times, return_velocity=True)
    assert_close_scaled(pos.numpy(), expected_pos.numpy(), 2e-4)
    assert_close_scaled(vel.numpy(), expected_vel.numpy(), 2e-4)
    # the auto-scaled columns peak at 1 (to the same grid tolerance), so weights of order 1 give motions of order 1
    auto_peak = np.abs(auto.basis(grid)[0][:, : n + 1]).max(axis=0)
    np.testing.assert_allclose(auto_peak, 1.0, rtol=0, atol=2e-4)


def test_cache_reuses_and_bounds_grids(monkeypatch: pytest.MonkeyPatch) -> None:
    mp = ProDMP(**PAPER, cache_size=2)
    params, init_pos, init_vel = random_inputs(4, 3, batch=2, seed=71)
    first = mp.decode(params, init_pos, init_vel)
    assert len(mp._cache) == 1
    grid = torch.linspace(0.05, 1.0, 7, dtype=torch.float64)
    on_grid = mp.decode(params, init_pos, init_vel, times=grid)
    assert len(mp._cache) == 2

    def fail(times: np.ndarray) -> None:
        raise AssertionError("basis recomputed for a cached grid")

    monkeypatch.setattr(mp, "basis", fail)  # cached grids must not reach `basis` again
    torch.testing.assert_close(mp.decode(params, init_pos, init_vel), first, rtol=0, atol=0)
    torch.testing.assert_close(mp.decode(params, init_pos, init_vel, times=grid.clone()), on_grid, rtol=0, atol=0)
    assert len(mp._cache) == 2
    monkeypatch.undo()

    mp.decode(params, init_pos, init_vel, times=grid[:3])  # a third grid evicts the least recently used
    assert len(mp._cache) == 2
    single = mp.decode(params.float(), init_pos.float(), init_vel.float(), times=grid[:3])  # keyed by dtype too
    assert single.dtype == torch.float32 and len(mp._cache) == 2


def _inputs(mp: ProDMP, batch: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (torch.zeros(batch, mp.num_params), torch.zeros(batch, mp.num_dof), torch.zeros(batch, mp.num_dof))


BAD_DECODE = {
    "params_wrong_P": ({"params": torch.zeros(2, 15)}, "params"),
    "params_1d": ({"params": torch.zeros(16)}, "params"),
    "init_pos_wrong_D": ({"init_pos": torch.zeros(2, 3)}, "init_pos"),
    "init_vel_wrong_D": ({"init_vel": torch.zeros(2, 5)}, "init_vel"),
    "params_batch_mismatch": ({"params": torch.zeros(3, 16)}, "params"),
    "init_vel_batch_mismatch": ({"init_vel": torch.zeros(1, 4)}, "init_vel"),
    "params_integer": ({"params": torch.zeros(2, 16, dtype=torch.long)}, "params"),
    "init_pos_integer": ({"init_pos": torch.zeros(2, 4, dtype=torch.int32)}, "init_pos"),
    "times_negative": ({"times": torch.tensor([-0.01, 0.1])}, "times"),
    "times_past_6_tau": ({"times": torch.tensor([0.1, 6 * 1.2 + 0.01])}, "times"),
    "times_wrong_batch": ({"times": torch.rand(3, 12)}, "times"),
    "times_3d": ({"times": torch.rand(2, 12, 1)}, "times"),
}


@pytest.mark.parametrize(("bad", "name"), list(BAD_DECODE.values()), ids=list(BAD_DECODE))
def test_decode_rejects_bad_inputs(bad: dict, name: str) -> None:
    mp = ProDMP(**PAPER)
    params, init_pos, init_vel = _inputs(mp)
    kwargs = {"params": params, "init_pos": init_pos, "init_vel": init_vel, **bad}
    with pytest.raises(ValueError, match=name):
        mp.decode(kwargs.pop("params"), kwargs.pop("init_pos"), kwargs.pop("init_vel"), **kwargs)


def test_fit_rejects_bad_traj() -> None:
    mp = ProDMP(**PAPER)
    _, init_pos, init_vel = _inputs(mp)
    with pytest.raises(ValueError, match="traj"):
        mp.fit(torch.zeros(2, 11, 4), init_pos, init_vel)
    with pytest.raises(ValueError, match="traj"):
        mp.fit(torch.zeros(2, 12, 4, dtype=torch.long), init_pos, init_vel)


BAD_CONSTRUCTOR = {
    "num_basis_0": ({"num_basis": 0}, "num_basis"),
    "num_dof_0": ({"num_dof": 0}, "num_dof"),
    "traj_steps_0": ({"traj_steps": 0}, "traj_steps"),
    "dt_0": ({"dt": 0.0}, "dt"),
    "dt_negative": ({"dt": -0.1}, "dt"),
    "tau_negative": ({"tau": -1.0}, "tau"),
    "weights_scale_length": ({"weights_scale": [1.0, 2.0]}, "weights_scale"),
}


@pytest.mark.parametrize(("bad", "name"), list(BAD_CONSTRUCTOR.values()), ids=list(BAD_CONSTRUCTOR))
def test_constructor_rejects_bad_arguments(bad: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        ProDMP(**{**PAPER, **bad})


@pytest.mark.parametrize("num_basis, dt", [(3, 0.1), (12, 1 / 30)])  # BTM's and OA's primitives
def test_basis_table_reads_the_exact_basis_at_any_time(num_basis: int, dt: float) -> None:
    prodmp = ProDMP(num_dof=2, num_basis=num_basis, dt=dt, traj_steps=12, auto_scale_basis=True)
    table = prodmp.table()
    assert prodmp.table() is table  # built once
    times = np.random.default_rng(0).uniform(0.0, 3.0 * prodmp.tau, 64)  # beyond the table's 2 tau too
    exact_pos, exact_vel = prodmp.basis(times)
    read = [table.at(t) for t in times]
    pos, vel = np.array([r[0] for r in read]), np.array([r[1] for r in read])
    assert np.abs(pos - exact_pos).max() <= 1e-9 * np.abs(exact_pos).max()
    assert np.abs(vel - exact_vel).max() <= 1e-6 * np.abs(exact_vel).max()
    k = 1234  # a grid point: the stored rows themselves
    np.testing.assert_array_equal(table.at(k * table.step)[0], table.pos[k])


@pytest.mark.parametrize("relative_goal", [True, False])
def test_homogeneous_columns_are_the_odes_free_responses(relative_goal: bool) -> None:
    """basis @ h = the closed forms xi1 = (1 + alpha s/2) e^{-alpha s/2} and tau xi2 = tau s e^{-alpha s/2}: no
    share of the goal, whatever its scale (auto_scale_basis rescales the goal column)."""
    prodmp = ProDMP(num_dof=2, num_basis=12, dt=1 / 30, traj_steps=12, auto_scale_basis=True,
                    relative_goal=relative_goal)
    times = np.linspace(0.0, 3.0 * prodmp.tau, 31)
    pos, vel = prodmp.basis(times)
    h = prodmp.homogeneous()
    s, a, tau = times / prodmp.tau, prodmp.alpha, prodmp.tau
    decay = np.exp(-a * s / 2)
    np.testing.assert_allclose(pos @ h[0], (1 + a * s / 2) * decay, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pos @ h[1], tau * s * decay, rtol=0, atol=1e-12)
    np.testing.assert_allclose(vel @ h[0], -(a**2) / 4 * s * decay / tau, rtol=0, atol=1e-12)
    np.testing.assert_allclose(vel @ h[1], (1 - a * s / 2) * decay, rtol=0, atol=1e-12)
