"""Probabilistic Dynamic Movement Primitives (ProDMP, Li et al. 2023) as MPD uses them (reference-mpd.md §1).

In scaled time s = t / tau the primitive is the critically damped second-order system

    y'' + alpha y' + (alpha^2 / 4) y = (alpha^2 / 4) g + f(s),    f(s) = x(s) sum_i w_i phi_i(x(s)),

with phase x(s) = exp(-alpha_phase s) and normalised radial basis functions phi_i. Started at s = 0 from
(y0, dy/ds = tau v0) its solution is an affine map of theta = [w_1 .. w_N, g]:

    y(s) = xi1(s) y0 + xi2(s) tau v0 + Phi(s)^T theta        (relative goal: g_abs = g + y0)

so decoding a batch is one matrix product with a basis that depends on the time grid only. The basis is computed
once per grid in float64 (homogeneous and goal parts in closed form, weight parts by Gauss-Legendre quadrature
of the variation-of-parameters integral, exact to about 1e-13) and cached on the `ProDMP` object.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from mpdiff.checks import check_tensor

_MAX_TIME_FACTOR = 6.0  # decode times may reach 6 tau, as in the reference's tables (reference-mpd.md §1.6)
_PANEL_WIDTH = 1.0 / 256  # quadrature panel width in s; the narrowest basis (N 12) spans about 0.01 in s
_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(8)


# ---------------------------------------------------------------------------------------------------------------
# The formulas of reference-mpd.md §1, as pure numpy functions of scaled time s (float64).


def _phase(s: np.ndarray, alpha_phase: float) -> np.ndarray:
    """Exponential phase x(s) = exp(-alpha_phase s) (§1.1)."""
    return np.exp(-alpha_phase * s)


def _basis_centres(
    num_basis: int, alpha_phase: float, bandwidth_factor: float, num_basis_outside: int
) -> tuple[np.ndarray, np.ndarray]:
    """Centres c_i (in phase) and bandwidths h_i of the N radial basis functions (§1.2). Returns two (N,) arrays."""
    if num_basis == 1:
        return _phase(np.array([0.5]), alpha_phase), np.array([bandwidth_factor])
    spacing = 1.0 / (num_basis - 2 * num_basis_outside - 1)  # in s
    s_centres = -num_basis_outside * spacing + spacing * np.arange(num_basis + 1)  # one extra for the last width
    c_all = _phase(s_centres, alpha_phase)  # the unbound phase: no clip at s = 0
    widths = bandwidth_factor / np.diff(c_all) ** 2
    return c_all[:-1], widths


def _forcing_basis(s: np.ndarray, centres: np.ndarray, widths: np.ndarray, alpha_phase: float) -> np.ndarray:
    """x(s) phi_i(x(s)) for each basis i, the phi_i normalised to sum 1 when N > 1 (§1.2, §1.3). (...,) -> (..., N)."""
    x = _phase(s, alpha_phase)[..., None]
    phi = np.exp(-0.5 * widths * (x - centres) ** 2)
    if len(centres) > 1:
        phi = phi / (phi.sum(axis=-1, keepdims=True) + 1e-15)
    return x * phi


def _homogeneous(s: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """xi1, xi2 and their s-derivatives: the responses to y(0) = 1 and to dy/ds(0) = 1 (§1.4 with s0 = 0)."""
    decay = np.exp(-0.5 * alpha * s)
    xi1 = (1.0 + 0.5 * alpha * s) * decay
    xi2 = s * decay
    dxi1 = -0.25 * alpha**2 * s * decay
    dxi2 = (1.0 - 0.5 * alpha * s) * decay
    return xi1, xi2, dxi1, dxi2


def _goal_basis(s: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Phi_g(s) = 1 - (1 + alpha s / 2) exp(-alpha s / 2) and its s-derivative (§1.3, closed form)."""
    decay = np.exp(-0.5 * alpha * s)
    return 1.0 - (1.0 + 0.5 * alpha * s) * decay, 0.25 * alpha**2 * s * decay


def _weight_basis(
    s: np.ndarray, centres: np.ndarray, widths: np.ndarray, alpha: float, alpha_phase: float
) -> tuple[np.ndarray, np.ndarray]:
    """Particular solutions Phi_i(s) for a unit weight w_i from rest, and their s-derivatives (§1.3).

    Phi_i(s) = int_0^s G(s - u) x(u) phi_i(u) du with the Green's function G(r) = r exp(-alpha r / 2); written this
    way there is no cancellation between exp(+alpha s / 2) and exp(-alpha s / 2) terms. The state
    [Phi, Phi'] is propagated from knot to knot (query times plus panels of width `_PANEL_WIDTH`): the homogeneous
    part in closed form and each panel's integral by 8-point Gauss-Legendre.

    Args:
        s: (K,) scaled times >= 0, any order.
    Returns:
        (K, N) positions and (K, N) derivatives with respect to s.
    """
    s_max = float(s.max(initial=0.0))
    knots = np.union1d(np.concatenate([[0.0], s]), np.arange(0.0, s_max, _PANEL_WIDTH))
    left, right = knots[:-1], knots[1:]
    width = right - left  # (M,)
    u = left[:, None] + 0.5 * width[:, None] * (_GAUSS_NODES + 1.0)  # (M, 8) quadrature nodes
    quad_w = 0.5 * width[:, None] * _GAUSS_WEIGHTS  # (M, 8)
    r = right[:, None] - u  # time to the panel's end
    decay = np.exp(-0.5 * alpha * r)
    f = _forcing_basis(u, centres, widths, alpha_phase)  # (M, 8, N)
    incr_pos = np.einsum("mq,mqn->mn", quad_w * r * decay, f)
    incr_vel = np.einsum("mq,mqn->mn", quad_w * (1.0 - 0.5 * alpha * r) * decay, f)
    xi1, xi2, dxi1, dxi2 = _homogeneous(width, alpha)

    pos = np.zeros((len(knots), len(centres)))
    vel = np.zeros_like(pos)
    for m in range(len(width)):  # a linear recurrence over at most a few thousand panels, run once per grid
        pos[m + 1] = xi1[m] * pos[m] + xi2[m] * vel[m] + incr_pos[m]
        vel[m + 1] = dxi1[m] * pos[m] + dxi2[m] * vel[m] + incr_vel[m]
    index = np.searchsorted(knots, s)
    return pos[index], vel[index]


# ---------------------------------------------------------------------------------------------------------------


class ProDMP:
    """A ProDMP for `num_dof` independent DoFs with `num_basis` weights and a goal each (reference-mpd.md §1).

    Parameters are DoF-major blocks `[w_1 .. w_N, g]` (P = num_dof * (num_basis + 1)), the reference's layout.
    Decoding is `pos = M(t) z` with z = [theta, y0, v0] per DoF and M cached per time grid, so it costs one
    batched matrix product. Positions at t = 0 equal init_pos and velocities init_vel, exactly, for any params.

    Args:
        num_dof: D, independent dimensions.
        num_basis: N radial basis functions per DoF.
        dt: control period in s; the default decode grid is dt, 2 dt, ..., traj_steps dt.
        traj_steps: T, steps of the default grid (t_pred).
        alpha: DMP stiffness alpha (beta = alpha / 4, critically damped).
        alpha_phase: phase decay alpha_x.
        basis_bandwidth_factor: h_i = factor / (c_{i+1} - c_i)^2.
        relative_goal: the goal g is relative to init_pos (g_abs = goal_scale g + y0).
        tau: duration in s; None means traj_steps * dt.
        weights_scale: scalar or (N,) factor on the weights (a scalar is applied, unlike the reference).
        goal_scale: factor on the goal.
        num_basis_outside: basis centres placed beyond each end of [0, tau].
        auto_scale_basis: divide each basis column by its largest magnitude over [0, 6 tau], so that weights of
            order 1 give motions of order 1 (the raw weight bases peak near 0.01; reference §1.10).
        cache_size: number of time grids whose basis is kept.
    """

    def __init__(
        self,
        num_dof: int,
        num_basis: int,
        dt: float,
        traj_steps: int,
        alpha: float = 10.0,
        alpha_phase: float = 1.0,
        basis_bandwidth_factor: float = 9.0,
        relative_goal: bool = True,
        tau: float | None = None,
        weights_scale: float | Sequence[float] = 1.0,
        goal_scale: float = 1.0,
        num_basis_outside: int = 0,
        auto_scale_basis: bool = False,
        cache_size: int = 16,
    ) -> None:
        for name, value in (("num_dof", num_dof), ("num_basis", num_basis), ("traj_steps", traj_steps)):
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        for name, value in (("dt", dt), ("alpha", alpha), ("alpha_phase", alpha_phase)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if not basis_bandwidth_factor > 0:
            raise ValueError(f"basis_bandwidth_factor must be > 0, got {basis_bandwidth_factor!r}")
        if num_basis_outside < 0 or (num_basis > 1 and num_basis - 2 * num_basis_outside - 1 <= 0):
            raise ValueError(f"num_basis_outside must be in [0, (num_basis - 2) / 2], got {num_basis_outside}")
        ws_list = np.asarray(weights_scale, dtype=np.float64).tolist()
        self.settings = {  # the arguments, as plain numbers: ProDMP(**p.settings) builds the same ProDMP elsewhere
            "num_dof": int(num_dof), "num_basis": int(num_basis), "dt": float(dt), "traj_steps": int(traj_steps),
            "alpha": float(alpha), "alpha_phase": float(alpha_phase),
            "basis_bandwidth_factor": float(basis_bandwidth_factor), "relative_goal": bool(relative_goal),
            "tau": None if tau is None else float(tau), "weights_scale": ws_list, "goal_scale": float(goal_scale),
            "num_basis_outside": int(num_basis_outside), "auto_scale_basis": bool(auto_scale_basis)}
        self.num_dof, self.num_basis, self.traj_steps = int(num_dof), int(num_basis), int(traj_steps)
        self.dt, self.alpha, self.alpha_phase = float(dt), float(alpha), float(alpha_phase)
        self.tau = float(tau) if tau is not None else self.traj_steps * self.dt
        if not self.tau > 0:
            raise ValueError(f"tau must be > 0, got {tau!r}")
        self.relative_goal = bool(relative_goal)
        self._centres, self._widths = _basis_centres(num_basis, alpha_phase, basis_bandwidth_factor, num_basis_outside)

        ws = np.asarray(weights_scale, dtype=np.float64)
        ws = np.full(num_basis, float(ws)) if ws.ndim == 0 else ws
        if ws.shape != (num_basis,):
            raise ValueError(f"weights_scale must be a scalar or have shape ({num_basis},), got {ws.shape}")
        self._theta_scale = np.concatenate([ws, [float(goal_scale)]])  # (N + 1,)
        if auto_scale_basis:
            pos, _ = self._theta_basis(np.linspace(0.0, _MAX_TIME_FACTOR, 1537))
            self._theta_scale = self._theta_scale / np.abs(pos).max(axis=0)
        self._cache: OrderedDict[tuple, Tensor] = OrderedDict()
        self._cache_size = int(cache_size)
        self._tables: dict[tuple, BasisTable] = {}

    @property
    def num_params(self) -> int:
        """P = num_dof * (num_basis + 1)."""
        return self.num_dof * (self.num_basis + 1)

    def default_times(self) -> Tensor:
        """(traj_steps,) float64: dt, 2 dt, ..., traj_steps dt, in s."""
        return self.dt * torch.arange(1, self.traj_steps + 1, dtype=torch.float64)

    # -- basis ------------------------------------------------------------------------------------------------

    def _theta_basis(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unscaled weight and goal columns at scaled times s: two (K, N + 1) arrays (position, d/ds)."""
        w_pos, w_vel = _weight_basis(s, self._centres, self._widths, self.alpha, self.alpha_phase)
        g_pos, g_vel = _goal_basis(s, self.alpha)
        return np.concatenate([w_pos, g_pos[:, None]], 1), np.concatenate([w_vel, g_vel[:, None]], 1)

    def basis(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The affine map from z = [w_1 .. w_N, g, y0, v0] of one DoF to its position and velocity at `times`.

        Args:
            times: (K,) seconds after the initial state, in [0, 6 tau].
        Returns:
            (K, N + 3) position basis and (K, N + 3) velocity basis (per second), float64.
        """
        times = np.asarray(times, dtype=np.float64)
        if times.ndim != 1 or not np.all(np.isfinite(times)):
            raise ValueError(f"times must be a finite 1-D array, got shape {times.shape}")
        if times.size and (times.min() < 0 or times.max() > _MAX_TIME_FACTOR * self.tau * (1 + 1e-12)):
            raise ValueError(
                f"times must lie in [0, 6 tau] = [0, {_MAX_TIME_FACTOR * self.tau:g}] s, "
                f"got [{times.min():g}, {times.max():g}]"
            )
        s = times / self.tau
        theta_pos, theta_vel = self._theta_basis(s)
        xi1, xi2, dxi1, dxi2 = _homogeneous(s, self.alpha)
        if self.relative_goal:  # g_abs = g + y0 adds y0 times the unscaled goal column (reference §1.5)
            xi1, dxi1 = xi1 + theta_pos[:, -1], dxi1 + theta_vel[:, -1]
        pos = np.concatenate([theta_pos * self._theta_scale, xi1[:, None], self.tau * xi2[:, None]], 1)
        vel = np.concatenate([theta_vel * self._theta_scale, dxi1[:, None], self.tau * dxi2[:, None]], 1) / self.tau
        return pos, vel

    def homogeneous(self) -> np.ndarray:
        """(2, N + 3): one DoF's z vectors of the ODE's homogeneous solutions xi1 and tau xi2 (under relative_goal
        without the goal's share of y0). Adding a h[0] + b h[1] to z moves the state at time 0 by a (position) and
        b (velocity, per second) and leaves the forced response (weights, absolute goal) as it is; the change
        decays to zero (the ODE is critically damped)."""
        n = self.num_basis
        h = np.zeros((2, n + 3))
        h[0, n + 1] = 1.0
        if self.relative_goal:  # the y0 column carries + the unscaled goal column; take it out again
            h[0, n] = -1.0 / self._theta_scale[-1]
        h[1, n + 2] = 1.0
        return h

    def table(self, step: float = 2.5e-4, span: float = 2.0) -> BasisTable:
        """`basis` on a grid of about `step` seconds over [0, span tau], for reading at single times quickly (a
        1 kHz controller); built once per (step, span) and kept."""
        key = ("table", float(step), float(span))
        if key not in self._tables:
            self._tables[key] = BasisTable(self, step, span * self.tau)
        return self._tables[key]

    def _basis_tensor(self, times: Tensor | None, dtype: torch.dtype, device: torch.device) -> Tensor:
        """Cached (..., 2K, N + 3) stack of position and velocity bases for `times`, as `dtype` on `device`."""
        if times is None:
            key: tuple = ("default", dtype, device)
        else:
            host = times.detach().to("cpu", torch.float64).contiguous()
            key = (tuple(host.shape), host.numpy().tobytes(), dtype, device)
        cached = self._cache.get(key)
        if cached is not None:
            self._cache.move_to_end(key)
            return cached
        flat = self.default_times().numpy() if times is None else host.reshape(-1).numpy()
        unique, inverse = np.unique(flat, return_inverse=True)
        pos, vel = self.basis(unique)
        pos, vel = pos[inverse], vel[inverse]
        k = flat.size if times is None or times.dim() == 1 else times.shape[-1]
        stacked = np.concatenate([pos.reshape(-1, k, pos.shape[-1]), vel.reshape(-1, k, vel.shape[-1])], axis=1)
        if times is None or times.dim() == 1:
            stacked = stacked[0]
        with torch.inference_mode(False):  # a basis cached by predict() must also serve training (autograd)
            tensor = torch.as_tensor(stacked, dtype=dtype, device=device)
        self._cache[key] = tensor
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return tensor

    # -- decode and fit ---------------------------------------------------------------------------------------

    def _check_inputs(self, params: Tensor | None, init_pos: Tensor, init_vel: Tensor, times: Tensor | None) -> int:
        if not isinstance(init_pos, Tensor) or init_pos.dim() != 2:
            raise ValueError(f"init_pos must be a tensor of shape (B, D={self.num_dof}), got "
                             f"{tuple(init_pos.shape) if isinstance(init_pos, Tensor) else type(init_pos).__name__}")
        batch = init_pos.shape[0]
        check_tensor("init_pos", init_pos, (batch, self.num_dof), f"(B, D={self.num_dof})")
        check_tensor("init_vel", init_vel, (batch, self.num_dof), f"(B, D={self.num_dof})")
        if params is not None:
            check_tensor("params", params, (batch, self.num_params), f"(B, P={self.num_params})")
            for name, x in (("init_pos", init_pos), ("init_vel", init_vel)):
                if x.dtype != params.dtype or x.device != params.device:
                    raise ValueError(f"{name} must have the dtype and device of params ({params.dtype}, "
                                     f"{params.device}), got {x.dtype}, {x.device}")
        if times is not None:
            if not isinstance(times, Tensor) or times.dim() not in (1, 2):
                raise ValueError("times must be a tensor of shape (T,) or (B, T), in s")
            if times.dim() == 2 and times.shape[0] != batch:
                raise ValueError(f"times of shape (B, T) must have B = {batch}, got {tuple(times.shape)}")
        return batch

    def decode(
        self,
        params: Tensor,
        init_pos: Tensor,
        init_vel: Tensor,
        *,
        times: Tensor | None = None,
        return_velocity: bool = False,
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Trajectory of the ProDMP with `params` started from (init_pos, init_vel) (reference-mpd.md §1.4-1.5):
        pos(s) = xi1(s) y0 + xi2(s) tau v0 + Phi(s)^T theta, s = times / tau.

        Args:
            params: (B, P), DoF-major blocks [w_1 .. w_N, g]; g relative to init_pos if relative_goal.
            init_pos: (B, D) in the trajectory's units; init_vel: (B, D) in those units per second.
            times: (T,) or (B, T), seconds after the initial state, in [0, 6 tau]; None means dt, ..., traj_steps dt.
            return_velocity: also return the velocity.
        Returns:
            pos (B, T, D); with return_velocity also vel (B, T, D) in units per second. Same dtype as params.
        Raises:
            ValueError: a shape, dtype or time range is wrong.
        """
        batch = self._check_inputs(params, init_pos, init_vel, times)
        basis = self._basis_tensor(times, params.dtype, params.device)  # (2T, N + 3) or (B, 2T, N + 3)
        z = torch.cat([params.view(batch, self.num_dof, -1), init_pos[..., None], init_vel[..., None]], dim=-1)
        out = torch.matmul(basis, z.transpose(1, 2))  # (B, 2T, D): position rows, then velocity rows
        steps = out.shape[1] // 2
        if return_velocity:
            return out[:, :steps], out[:, steps:]
        return out[:, :steps]

    def fit(
        self,
        traj: Tensor,
        init_pos: Tensor,
        init_vel: Tensor,
        *,
        times: Tensor | None = None,
        ridge: float = 1e-9,
    ) -> Tensor:
        """Parameters whose decode best matches `traj`: ridge least squares (H^T H + ridge I)^-1 H^T r (§1.7).

        Args:
            traj: (B, T, D) positions at `times`.
            init_pos: (B, D); init_vel: (B, D) per second.
            times: (T,) or (B, T) in s; None means the default grid.
            ridge: Tikhonov regulariser on the unit-norm basis columns; needed where N + 1 > T and the system is
                singular (OA: N 12, T 12).
        Returns:
            params (B, P), same dtype as traj.
        """
        batch = self._check_inputs(None, init_pos, init_vel, times)
        steps = self.traj_steps if times is None else times.shape[-1]
        check_tensor("traj", traj, (batch, steps, self.num_dof), f"(B, T={steps}, D={self.num_dof})")
        solve, h_init = self._fit_operator(times, ridge, traj.device)
        init = torch.stack([init_pos, init_vel], dim=1).double()  # (B, 2, D)
        residual = traj.double() - torch.matmul(h_init, init)  # (B, T, D)
        theta = torch.matmul(solve, residual)  # (B, N + 1, D)
        return theta.transpose(1, 2).reshape(batch, self.num_params).to(traj.dtype)

    def _fit_operator(self, times: Tensor | None, ridge: float, device: torch.device) -> tuple[Tensor, Tensor]:
        """Cached float64 (..., N + 1, T) ridge least-squares map and (..., T, 2) initial-state basis of `fit`."""
        basis = self._basis_tensor(times, torch.float64, device)
        key = ("fit", ridge, id(basis))
        cached = self._cache.get(key)
        if cached is not None and cached[0] is basis:  # the id of a basis still cached, not of a freed one
            self._cache.move_to_end(key)
            return cached[1]
        steps = basis.shape[-2] // 2
        h, h_init = basis[..., :steps, : self.num_basis + 1], basis[..., :steps, self.num_basis + 1 :]
        with torch.inference_mode(False):  # as the basis: a map cached by predict() also serves training
            # Columns scaled to unit norm first, so that the ridge means the same for the tiny weight columns
            # (peak about 0.01, reference §1.10) as for the goal column.
            norm = h.norm(dim=-2, keepdim=True).clamp_min(1e-300)  # (..., 1, N + 1)
            h = h / norm
            eye = torch.eye(h.shape[-1], dtype=torch.float64, device=device)
            gram = torch.matmul(h.transpose(-1, -2), h) + ridge * eye
            solve = torch.linalg.solve(gram, h.transpose(-1, -2)) / norm.transpose(-1, -2)
        self._cache[key] = (basis, (solve, h_init))
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return solve, h_init

    def __repr__(self) -> str:
        return (
            f"ProDMP(num_dof={self.num_dof}, num_basis={self.num_basis}, dt={self.dt:g}, "
            f"traj_steps={self.traj_steps}, tau={self.tau:g}, alpha={self.alpha:g}, alpha_phase={self.alpha_phase:g}, "
            f"relative_goal={self.relative_goal})"
        )


class BasisTable:
    """`ProDMP.basis` at a single time in a few microseconds instead of milliseconds (its quadrature runs from s = 0
    every call): the position and velocity basis on a uniform grid over [0, end] s, read between grid points by
    cubic Hermite interpolation of the position basis with the velocity basis as its slope, so the interpolated
    position and velocity are continuous in t and exact at the grid points. Between them the position is within
    about (step / tau)^4 and the velocity within (step / tau)^3 of the exact basis, relative (below 1e-9 and 1e-7
    at the default 0.25 ms for tau >= 0.4 s); beyond `end` `at` falls back to the exact `ProDMP.basis`."""

    def __init__(self, prodmp: ProDMP, step: float, end: float) -> None:
        if not 0 < step <= end:
            raise ValueError(f"need 0 < step <= end, got step {step!r}, end {end!r}")
        self.prodmp, self.end = prodmp, min(float(end), _MAX_TIME_FACTOR * prodmp.tau)
        n = int(np.ceil(self.end / step))
        self.step = self.end / n
        self.pos, self.vel = prodmp.basis(np.linspace(0.0, self.end, n + 1))  # (n + 1, N + 3) each

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The position and velocity rows (N + 3,) of `ProDMP.basis` at t seconds (0 <= t <= 6 tau)."""
        if t > self.end:
            pos, vel = self.prodmp.basis(np.array([t]))
            return pos[0], vel[0]
        h = self.step
        k = min(int(t / h), len(self.pos) - 2)
        u = t / h - k
        p0, p1, v0, v1 = self.pos[k], self.pos[k + 1], self.vel[k] * h, self.vel[k + 1] * h
        u2, u3 = u * u, u * u * u
        pos = (2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * v0 + (3 * u2 - 2 * u3) * p1 + (u3 - u2) * v1
        vel = ((6 * u2 - 6 * u) * (p0 - p1) + (3 * u2 - 4 * u + 1) * v0 + (3 * u2 - 2 * u) * v1) / h
        return pos, vel


__all__ = ["BasisTable", "ProDMP"]
