"""One-step MPD: a trained MPD distilled into one network call (issue 21): consistency distillation (Song et al.
2023, FODMP's recipe for MPD), consistency training, or direct distillation (`mpdiff distill`'s default, below).

The student f(x, sigma) maps a noisy chunk at any level straight to a clean ProDMP trajectory, so sampling is one
network call: f(sigma_max eps, sigma_max). It has MPD's network and ProDMP head; its parameters are

    params = s(sigma) fit(x) + (1 - s(sigma)) P(x, sigma),   s(sigma) = w^2 / ((sigma - sigma_min)^2 + w^2)

with P the teacher's parametrisation (MPD's c_skip fit + c_out F) around the student's network F, fit the
least-squares ProDMP of x, and w = sigma_data (Song et al.'s c_skip) or `boundary_sigma`. At sigma_min, s = 1 and
f is the ProDMP nearest x (the boundary condition f(x, sigma_min) = x on the ProDMP manifold); above w, with F
initialised from the teacher's network, f starts as the teacher's denoiser. Every f is a ProDMP that starts at
(init_pos, init_vel), as MPD's chunks do.

Training (consistency distillation): a demonstrated chunk is noised to level sigma_{n+1} of N Karras levels, one
step of the teacher's probability-flow ODE (Euler or Heun) takes it to sigma_n, and the student at sigma_{n+1} is
regressed onto the target network (an EMA of the student, decay `target_decay`, no gradient) at sigma_n, the
distance taken in trajectory space (the decoded chunks, normalised action units). The teacher is loaded from its
run (`consistency.teacher`) when the loss first needs it, so `mpdiff train --resume` carries a distillation on.

Consistency training (`consistency.method: training`, Song et al. 2023 §5) needs no teacher: the ODE step is
replaced by its unbiased estimate from the demonstrated chunk itself, x_n = target + sigma_n eps with the same eps
as x_{n+1}, so the student learns from scratch (`mpdiff train --policy mpd_cm --consistency.method=training`).

Direct distillation (`consistency.method: direct`; Luhman & Luhman 2021, "knowledge distillation") skips the
levels in between: the student's one call f(sigma_max eps, sigma_max) is regressed onto the teacher's whole
sampler (its configured steps, deterministic) started from the same eps, so its target is exact rather than
bootstrapped from the target network; each step costs the teacher's num_steps network calls.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import torch
from torch import Tensor

from mpdiff.diffusion.karras import append_dims, sigmas_karras
from mpdiff.errors import InputError
from mpdiff.nets.conditions import Cond, conditions_by_level
from mpdiff.policies.mpd import MPDConfig, MPDPolicy

SOLVERS = ("euler", "heun")
METHODS = ("distillation", "training", "direct")
_TEACHERS: dict[tuple[str, str], MPDPolicy] = {}  # (run, checkpoint) -> the loaded teacher


@dataclass(frozen=True)
class ConsistencyConfig:
    """Distillation of an MPD teacher (`mpdiff distill` fills `teacher` and picks `direct`), or consistency training."""

    method: str = "distillation"  # distillation (from `teacher`) | training (from scratch, no teacher) | direct
    # (from `teacher`: one call from sigma_max onto the teacher's whole sampler from the same noise)
    teacher: str = ""  # the teacher's run directory (an MPD run)
    teacher_checkpoint: str = "last"
    num_levels: int = 18  # N noise levels (Karras, rho 7) from sigma_min to sigma_max for the ODE steps
    target_decay: float = 0.0  # EMA decay of the target network (Song et al. 2023: 0.95; 0: the online network,
    # as improved consistency training; on BTM 0 with boundary_sigma 0.05 gave 98/100, see distillation.md)
    solver: str = "heun"  # the teacher's ODE step between adjacent levels: euler | heun (2 teacher calls)
    sample_steps: int = 1  # network calls per chunk; > 1: multistep consistency sampling on the same levels
    boundary_sigma: float = 0.05  # width w of the boundary skip s(sigma) (0: diffusion.sigma_data, Song et al.'s;
    # 0.05 lets the student start as the teacher's denoiser above 2 sigma_min: 98 against 91-93/100 on BTM)
    velocity_weight: float = 0.0  # lambda of the velocity term of the distance (see `distance`); 1 on OA gave
    # 81/100 and rougher motion against 78-87 without it (distillation.md)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"consistency.method must be one of {METHODS}, got {self.method!r}")
        if self.num_levels < 2:
            raise ValueError(f"consistency.num_levels must be >= 2, got {self.num_levels}")
        if not 0.0 <= self.target_decay < 1.0:
            raise ValueError(f"consistency.target_decay must be in [0, 1), got {self.target_decay}")
        if self.solver not in SOLVERS:
            raise ValueError(f"consistency.solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.boundary_sigma < 0:
            raise ValueError(f"consistency.boundary_sigma must be >= 0, got {self.boundary_sigma}")
        if self.velocity_weight < 0:
            raise ValueError(f"consistency.velocity_weight must be >= 0, got {self.velocity_weight}")
        # more than num_levels - 1 steps would round two of them to the same level (and never reach the lowest)
        if not 1 <= self.sample_steps <= self.num_levels - 1:
            raise ValueError(f"consistency.sample_steps must be in [1, num_levels - 1 = {self.num_levels - 1}], "
                             f"got {self.sample_steps}")
        if self.method == "direct" and self.sample_steps != 1:
            raise ValueError(f"consistency.sample_steps: a direct distillation trains only the call from sigma_max, "
                             f"so it samples in 1 step, got {self.sample_steps}")


@dataclass(frozen=True)
class MPDConsistencyConfig(MPDConfig):
    """MPD's config (the teacher's) plus the distillation's."""

    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)


class MPDConsistencyPolicy(MPDPolicy):
    """The one-step student of an MPD teacher (see the module docstring)."""

    config: MPDConsistencyConfig

    def __init__(self, config: MPDConsistencyConfig) -> None:
        super().__init__(config)
        self.target = copy.deepcopy(self.net).requires_grad_(False)  # theta^-: saved, so that resume is exact
        d, c = config.diffusion, config.consistency
        levels = sigmas_karras(c.num_levels, d.sigma_min, d.sigma_max)[:-1].flip(0)  # (N,) ascending, float64
        self.register_buffer("levels", levels, persistent=False)
        steps = torch.linspace(len(levels) - 1, 0, c.sample_steps + 1)[:-1].round().long()
        self.register_buffer("sample_levels", levels[steps], persistent=False)  # sigma_max first

    def boundary_skip(self, sigma: Tensor) -> Tensor:
        """s(sigma) = w^2 / ((sigma - sigma_min)^2 + w^2) (B,): 1 at sigma_min, towards 0 above w."""
        d = self.config.diffusion
        w = self.config.consistency.boundary_sigma or d.sigma_data
        return w**2 / ((sigma - d.sigma_min) ** 2 + w**2)

    def consistency(self, x: Tensor, sigma: Tensor, state: Tensor, init_pos: Tensor, init_vel: Tensor,
                    net: torch.nn.Module | None = None, cond: Cond | None = None) -> tuple[Tensor, Tensor]:
        """f(x, sigma): x (B, t_pred, D) noisy chunk at levels sigma (B,), state (B, t_obs, O') encoded
        observations -> the clean chunk (B, t_pred, D), a ProDMP from (init_pos, init_vel), and its parameters
        (B, P). `net` replaces the student's network (the target network)."""
        params = self.denoised_params(x, sigma, state, init_pos, init_vel, cond, net)
        s = append_dims(self.boundary_skip(sigma), 2)
        params = s * self.prodmp.fit(x, init_pos, init_vel) + (1 - s) * params
        return self.prodmp.decode(params, init_pos, init_vel), params

    def distance(self, out: Tensor, out_params: Tensor, aim: Tensor, aim_params: Tensor, init_pos: Tensor,
                 init_vel: Tensor) -> Tensor:
        """The loss: the mean squared distance of two chunks (B, t_pred, D) in trajectory space, plus
        `velocity_weight` times that of their velocities times dt (both in normalised action units per control
        step; decoded from their ProDMP parameters (B, P))."""
        loss = (out - aim).pow(2).mean()
        weight = self.config.consistency.velocity_weight
        if weight:
            _, vel = self.prodmp.decode(out_params, init_pos, init_vel, return_velocity=True)
            _, aim_vel = self.prodmp.decode(aim_params, init_pos, init_vel, return_velocity=True)
            loss = loss + weight * ((vel - aim_vel) * self.prodmp.dt).pow(2).mean()
        return loss

    def teacher(self) -> MPDPolicy:
        """The teacher's EMA policy, loaded from its run once (not part of this module's state)."""
        if "_teacher" not in self.__dict__:
            from mpdiff.agent import load

            c = self.config.consistency
            if not c.teacher:
                raise InputError("consistency.teacher: no teacher run; distil with `mpdiff distill RUN --out DIR`")
            key = (c.teacher, c.teacher_checkpoint)
            if key not in _TEACHERS:  # shared with the trainer's EMA copy, which validates with it
                teacher = load(c.teacher, checkpoint=c.teacher_checkpoint).policy
                if not isinstance(teacher, MPDPolicy) or isinstance(teacher, MPDConsistencyPolicy):
                    raise InputError(f"{c.teacher}: the teacher must be an MPD run")
                _TEACHERS[key] = teacher.eval().requires_grad_(False)
            self.__dict__["_teacher"] = _TEACHERS[key].to(self.levels.device)
        return self.__dict__["_teacher"]

    @torch.no_grad()
    def update_target(self) -> None:
        """theta^- <- mu theta^- + (1 - mu) theta."""
        mu = self.config.consistency.target_decay
        for target, online in zip(self.target.parameters(), self.net.parameters(), strict=True):
            target.lerp_(online, 1.0 - mu)

    def _ode_step(self, x: Tensor, sigma: Tensor, sigma_next: Tensor, state: Tensor, init_pos: Tensor,
                  init_vel: Tensor) -> Tensor:
        """One step of the teacher's probability-flow ODE dx/dsigma = (x - D(x; sigma)) / sigma from sigma to
        sigma_next (B,) (Euler, or Heun's trapezoidal correction)."""
        teacher = self.teacher()
        h = append_dims(sigma_next - sigma, x.dim())
        slope = (x - teacher.denoise(x, sigma, state, init_pos, init_vel)[0]) / append_dims(sigma, x.dim())
        x_next = x + h * slope
        if self.config.consistency.solver == "heun":
            slope_next = ((x_next - teacher.denoise(x_next, sigma_next, state, init_pos, init_vel)[0])
                          / append_dims(sigma_next, x.dim()))
            x_next = x + h * 0.5 * (slope + slope_next)
        return x_next

    def _loss(self, batch: dict[str, Tensor], state: Tensor, generator: torch.Generator | None) -> Tensor:
        if torch.is_grad_enabled() and self.config.consistency.method != "direct":  # a training step (validation
            self.update_target()  # must not move the target); the direct loss has no target network
        target = batch["action"][:, -self.config.t_pred:]
        pos, vel = batch["init_pos"], batch["init_vel"]
        if self.config.consistency.method == "direct":
            return self._direct_loss(target, state, pos, vel, generator)
        B = target.shape[0]
        n = torch.randint(0, len(self.levels) - 1, (B,), generator=generator, device=target.device)
        sigma, sigma_up = self.levels[n].to(target.dtype), self.levels[n + 1].to(target.dtype)
        noise = torch.randn(target.shape, generator=generator, device=target.device, dtype=target.dtype)
        x_up = target + append_dims(sigma_up, target.dim()) * noise
        with torch.no_grad():
            if self.config.consistency.method == "training":  # the ODE step's estimate from the data (same noise)
                x = target + append_dims(sigma, target.dim()) * noise
            else:
                x = self._ode_step(x_up, sigma_up, sigma, state, pos, vel)
            aim, aim_params = self.consistency(x, sigma, state, pos, vel, net=self.target)
        out, out_params = self.consistency(x_up, sigma_up, state, pos, vel)
        return self.distance(out, out_params, aim, aim_params, pos, vel)

    def _direct_loss(self, target: Tensor, state: Tensor, init_pos: Tensor, init_vel: Tensor,
                     generator: torch.Generator | None) -> Tensor:
        """The distance (`distance`, in trajectory space) of f(sigma_max eps, sigma_max) from the teacher's
        sampled chunk for the same unit noise eps (B, t_pred, D); target only gives the shape."""
        noise = torch.randn(target.shape, generator=generator, device=target.device, dtype=target.dtype)
        with torch.no_grad():
            aim, aim_params = self.teacher()._sample_params(state, init_pos, init_vel, None, noise)
        sigma_max = self.sample_levels[0].to(target.dtype)
        out, out_params = self.consistency(noise * sigma_max, sigma_max.expand(target.shape[0]), state, init_pos,
                                           init_vel)
        return self.distance(out, out_params, aim, aim_params, init_pos, init_vel)

    def _sample_params(self, state: Tensor, init_pos: Tensor, init_vel: Tensor, generator: torch.Generator | None,
                       noise: Tensor | None = None) -> tuple[Tensor, Tensor]:
        c, d = self.config, self.config.diffusion
        levels = self.sample_levels.to(state.dtype)
        # For one call the plain condition is faster than the batched, absorbed one (interleaved A/B: cpu 4.4
        # against 5.0 ms, paper 10.3 against 11.3 ms); for several, precomputing them all pays as in MPD.
        conds = {} if len(levels) == 1 else conditions_by_level(self.net, levels, self.diffusion.scalings(levels)[3],
                                                                 self._state(state, init_pos, init_vel))
        shape = (state.shape[0], c.t_pred, c.action_dim)
        chunk = params = None
        for sigma in levels.tolist():
            if noise is not None and chunk is None:  # the given unit noise starts the first call
                eps = noise
            else:
                eps = torch.randn(shape, generator=generator, device=state.device, dtype=state.dtype)
            # multistep sampling (Song et al. 2023, Alg. 1): re-noise the last estimate to the next level
            x = eps * sigma if chunk is None else chunk + eps * (sigma**2 - d.sigma_min**2) ** 0.5
            s = torch.full((shape[0],), sigma, device=state.device, dtype=state.dtype)
            chunk, params = self.consistency(x, s, state, init_pos, init_vel, cond=conds.get(sigma))
        return chunk, params
