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
bootstrapped from the target network; each step costs the teacher's num_steps network calls. With
`sample_steps` k > 1 the student samples in k calls at the teacher's levels 0, level_stride, ..., re-noising its
last estimate before each call after the first (multistep consistency sampling), and each call is regressed onto
the teacher's sampler from the very input it gets: from that level down (`_direct_loss`).

Sampling with `pick` N > 1 draws N chunks in one batched call, each beside a twin from its noise nudged by
pick_delta u (u unit noise), and returns the steadiest: the draw whose chunk moved least (`steadiest`). A one-step
map is smooth in the noise, so where the teacher's draws split between two ways round an obstacle the student's
draws near the split land in between; there the chunk turns fastest with the noise, and picking the steadiest
draw avoids them without favouring the commonest way (docs/experiments/distillation.md: OA 81.5 -> 96 %).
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
    # (direct: on the teacher's levels 0, level_stride, 2 level_stride, ...)
    level_stride: int = 1  # direct with sample_steps > 1: call i at the teacher's sampler level i * level_stride
    boundary_sigma: float = 0.05  # width w of the boundary skip s(sigma) (0: diffusion.sigma_data, Song et al.'s;
    # 0.05 lets the student start as the teacher's denoiser above 2 sigma_min: 98 against 91-93/100 on BTM)
    pick: int = 1  # draws per chunk at sampling (one call of 2 pick rows); > 1: the steadiest (see `steadiest`)
    pick_delta: float = 0.3  # the nudge of the twin's unit noise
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
        if self.pick < 1 or not self.pick_delta > 0:
            raise ValueError(f"consistency.pick must be >= 1 and pick_delta > 0, got {self.pick} and "
                             f"{self.pick_delta}")
        if self.pick > 1 and self.sample_steps != 1:
            raise ValueError(f"consistency.pick: picks among one-step draws, so sample_steps must be 1, got "
                             f"{self.sample_steps}")
        if self.level_stride < 1:
            raise ValueError(f"consistency.level_stride must be >= 1, got {self.level_stride}")
        if self.velocity_weight < 0:
            raise ValueError(f"consistency.velocity_weight must be >= 0, got {self.velocity_weight}")
        # more than num_levels - 1 steps would round two of them to the same level (and never reach the lowest)
        if not 1 <= self.sample_steps <= self.num_levels - 1:
            raise ValueError(f"consistency.sample_steps must be in [1, num_levels - 1 = {self.num_levels - 1}], "
                             f"got {self.sample_steps}")


@dataclass(frozen=True)
class MPDConsistencyConfig(MPDConfig):
    """MPD's config (the teacher's) plus the distillation's."""

    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        c, levels = self.consistency, self.diffusion.num_steps
        if c.method == "direct" and (c.sample_steps - 1) * c.level_stride >= levels:
            raise ValueError(f"consistency.sample_steps: a direct student calls at the teacher's levels 0, "
                             f"level_stride, ..., so at most diffusion.num_steps = {levels} of them, got "
                             f"{c.sample_steps} steps with level_stride {c.level_stride}")


class MPDConsistencyPolicy(MPDPolicy):
    """The one-step student of an MPD teacher (see the module docstring)."""

    config: MPDConsistencyConfig

    def __init__(self, config: MPDConsistencyConfig) -> None:
        super().__init__(config)
        self.target = copy.deepcopy(self.net).requires_grad_(False)  # theta^-: saved, so that resume is exact
        d, c = config.diffusion, config.consistency
        levels = sigmas_karras(c.num_levels, d.sigma_min, d.sigma_max)[:-1].flip(0)  # (N,) ascending, float64
        self.register_buffer("levels", levels, persistent=False)
        if c.method == "direct":  # the teacher's own levels, where its sampler's tail gives each call's aim
            sample_levels = d.sigmas()[:c.sample_steps * c.level_stride:c.level_stride]
        else:
            sample_levels = levels[torch.linspace(len(levels) - 1, 0, c.sample_steps + 1)[:-1].round().long()]
        self.register_buffer("sample_levels", sample_levels, persistent=False)  # sigma_max first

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
        sampled chunk for the same unit noise eps (B, t_pred, D); target only gives the shape.

        With k sample levels the batch is split into k parts: part i samples the student's first i calls as
        `_sample_params` does (no gradient), and its call at level i is regressed onto the teacher's sampler
        started from the same re-noised chunk at that level. The parts' distances are weighted by their sizes."""
        stride = self.config.consistency.level_stride
        levels = self.sample_levels.to(target.dtype)
        sigma_min, B = self.config.diffusion.sigma_min, target.shape[0]
        loss = target.new_zeros(())
        parts = zip(*(t.tensor_split(len(levels)) for t in (state, init_pos, init_vel)), strict=True)
        for i, (s, pos, vel) in enumerate(parts):
            n = s.shape[0]
            if n == 0:
                continue
            shape = (n, *target.shape[1:])
            noise = torch.randn(shape, generator=generator, device=target.device, dtype=target.dtype)
            with torch.no_grad():
                x = noise * levels[0]
                for j in range(1, i + 1):  # the student's own calls before level i
                    chunk, _ = self.consistency(x, levels[j - 1].expand(n), s, pos, vel)
                    eps = torch.randn(shape, generator=generator, device=target.device, dtype=target.dtype)
                    x = renoise(chunk, eps, levels[j].item(), sigma_min)
                teacher = self.teacher()
                aim, aim_params = (teacher._sample_params(s, pos, vel, None, noise) if i == 0 else
                                   teacher._sample_params(s, pos, vel, None, start=i * stride, x=x))
            out, out_params = self.consistency(x, levels[i].expand(n), s, pos, vel)
            loss = loss + self.distance(out, out_params, aim, aim_params, pos, vel) * (n / B)
        return loss

    def _sample_params(self, state: Tensor, init_pos: Tensor, init_vel: Tensor, generator: torch.Generator | None,
                       noise: Tensor | None = None) -> tuple[Tensor, Tensor]:
        c, d = self.config, self.config.diffusion
        if c.consistency.pick > 1 and noise is None:
            return self._sample_picked(state, init_pos, init_vel, generator)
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
            x = eps * sigma if chunk is None else renoise(chunk, eps, sigma, d.sigma_min)
            s = torch.full((shape[0],), sigma, device=state.device, dtype=state.dtype)
            chunk, params = self.consistency(x, s, state, init_pos, init_vel, cond=conds.get(sigma))
        return chunk, params

    def _sample_picked(self, state: Tensor, init_pos: Tensor, init_vel: Tensor,
                       generator: torch.Generator | None) -> tuple[Tensor, Tensor]:
        """The steadiest of `pick` one-step draws per sample (module docstring): one call of B 2 pick rows, each
        draw's noise eps (B, pick, t_pred, D) beside eps + pick_delta u. Returns its chunk and parameters."""
        c, n = self.config, self.config.consistency.pick
        B, sigma = state.shape[0], self.sample_levels[0].to(state.dtype).item()
        shape = (B, n, c.t_pred, c.action_dim)
        eps = torch.randn(shape, generator=generator, device=state.device, dtype=state.dtype)
        u = torch.randn(shape, generator=generator, device=state.device, dtype=state.dtype)
        x = torch.cat([eps, eps + c.consistency.pick_delta * u], dim=1).flatten(0, 1) * sigma  # (B 2n, t_pred, D)
        # The condition depends on the sample only: computed for B rows, which the 2 pick draws of each share in
        # the cross-attention (the absorbed form measured slower here: 3.23 against 3.14 ms, cpu size, pick 4)
        sigmas = torch.full((B,), sigma, device=state.device, dtype=state.dtype)
        cond = self.net.condition(self.diffusion.scalings(sigmas)[3], self._state(state, init_pos, init_vel))
        rows = [t.repeat_interleave(2 * n, dim=0) for t in (sigmas, state, init_pos, init_vel)]
        chunk, params = self.consistency(x, *rows, cond=cond)
        chunk, params = chunk.view(B, 2 * n, *chunk.shape[1:]), params.view(B, 2 * n, -1)
        index = torch.arange(B, device=state.device)
        pick = steadiest(chunk[:, :n], chunk[:, n:])
        return chunk[index, pick], params[index, pick]


def renoise(chunk: Tensor, eps: Tensor, sigma: float, sigma_min: float) -> Tensor:
    """Multistep consistency sampling's step (Song et al. 2023, Alg. 1): the last clean estimate (B, t_pred, D)
    noised to level sigma with unit noise eps, x = chunk + sqrt(sigma^2 - sigma_min^2) eps."""
    return chunk + eps * (sigma**2 - sigma_min**2) ** 0.5


def steadiest(chunks: Tensor, twins: Tensor) -> Tensor:
    """The index (B,) of the draw whose chunk moved least from its twin: chunks and twins (B, N, t_pred, D), the
    twin sampled from the draw's noise nudged; the movement is the squared distance summed over the chunk."""
    return (chunks - twins).flatten(2).pow(2).sum(-1).argmin(dim=1)
