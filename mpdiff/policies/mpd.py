"""Movement Primitive Diffusion (paper Sec. III; reference-mpd.md §2-3).

The denoiser D(x; sigma) = decode(c_skip fit(x) + c_out F(c_in x, c_noise, obs), init_pos, init_vel): the
network F outputs ProDMP parameters, and every denoised estimate is a ProDMP trajectory that starts exactly
at the previous commanded action with its velocity. The authors' preconditioning (`precond: trajectory`) has
c_skip = 0 and c_out = 1, so F alone must reproduce the chunk at every noise level; `precond: edm` takes EDM's
c_skip and c_out around fit(x), the least-squares ProDMP parameters of the noisy chunk, so that at low noise F
only corrects it (D = b + c_skip P (x - b) + c_out H F, with H the parameters' basis, P its projection and b the
zero-parameter motion from the start). Training regresses the decoded trajectory onto the demonstrated chunk
(`loss_weighting`); sampling follows the probability-flow ODE from sigma_max, and the final chunk is the ProDMP
of the last denoiser call, so it can be re-decoded at any rate.

F is the paper's causal transformer (`backbone: transformer`), a FiLM residual MLP over the flattened chunk
(`backbone: mlp`, nets/mlp.py) or Diffusion Policy's 1-D U-Net with a linear readout (`backbone: unet`,
nets/unet1d.py). With `condition_on_init` F also sees the ProDMP's start (init_pos, init_vel dt),
which the authors' network does not (reference-mpd.md §2.1): only the decode uses it there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from mpdiff.diffusion.karras import append_dims
from mpdiff.diffusion.score import LOSS_WEIGHTINGS, DiffusionConfig, ScoreDiffusion
from mpdiff.nets.conditions import Cond, conditions_by_level
from mpdiff.nets.encoders import make_encoder
from mpdiff.nets.mlp import FiLMMLP, MLPConfig
from mpdiff.nets.transformer import CausalTransformer, TransformerConfig
from mpdiff.nets.unet1d import UNetConfig, UNetReadout
from mpdiff.policies.base import Policy, PolicyConfig, _eval_mode
from mpdiff.prodmp import ProDMP


@dataclass(frozen=True)
class ProDMPConfig:
    """ProDMP settings (reference-mpd.md §1.9); tau = tau_factor * t_pred * dt."""

    num_basis: int = 3  # N weights per DoF (obstacle avoidance: 12)
    basis_bandwidth_factor: float = 9.0
    alpha: float = 10.0
    alpha_phase: float = 1.0
    tau_factor: float = 1.0
    num_basis_outside: int = 0
    relative_goal: bool = True
    weights_scale: float = 1.0
    goal_scale: float = 1.0
    auto_scale_basis: bool = False  # normalise each basis column to peak 1 (see ProDMP)


BACKBONES = ("transformer", "mlp", "unet")
PRECONDS = {"trajectory": "trajectory", "edm": "edm"}  # MPDConfig.precond -> ScoreDiffusion scaling


@dataclass(frozen=True)
class MPDConfig(PolicyConfig):
    """Movement Primitive Diffusion; defaults are the paper's (reference-mpd.md §3.3, §10)."""

    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    prodmp: ProDMPConfig = field(default_factory=ProDMPConfig)
    backbone: str = "transformer"  # transformer (the paper's) | mlp (FiLM residual MLP over the whole chunk) | unet
    net: TransformerConfig = field(default_factory=TransformerConfig)
    mlp: MLPConfig = field(default_factory=MLPConfig)
    unet: UNetConfig = field(default_factory=UNetConfig)
    condition_on_init: bool = False  # also give the network init_pos and init_vel * init_vel_steps * dt (the start)
    init_vel_steps: float = 1.0  # the start velocity as the displacement over this many control steps (1: one step)
    readout: str = "last"  # transformer: the last token (the authors') or "flat" (all tokens) -> ProDMP parameters
    precond: str = "trajectory"  # trajectory: c_skip 0, c_out 1 (the authors'); edm: EDM's around fit(x) (see above)
    loss_weighting: str = "none"  # none: MSE of D (the authors'); edm: lambda = 1 / c_out^2 (with precond edm)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.readout not in ("last", "flat"):
            raise ValueError(f"readout must be 'last' or 'flat', got {self.readout!r}")
        if self.precond not in PRECONDS:
            raise ValueError(f"precond must be one of {sorted(PRECONDS)}, got {self.precond!r}")
        if self.action_frame != "absolute":
            raise ValueError("action_frame: MPD's ProDMP starts at the current action already; only 'absolute'")
        if self.loss_weighting not in LOSS_WEIGHTINGS:
            raise ValueError(f"loss_weighting must be one of {LOSS_WEIGHTINGS}, got {self.loss_weighting!r}")
        if self.predict_past:
            raise ValueError("predict_past is not supported by mpd: the ProDMP starts at the previous action")


class MPDPolicy(Policy):
    """MPD: a network F (`config.backbone`) whose output is the ProDMP parameters (reference-mpd.md §2.1: the
    causal transformer's last token)."""

    config: MPDConfig

    def __init__(self, config: MPDConfig) -> None:
        super().__init__(config)
        c, p = config, config.prodmp
        self.prodmp = ProDMP(
            num_dof=c.action_dim, num_basis=p.num_basis, dt=c.dt, traj_steps=c.t_pred, alpha=p.alpha,
            alpha_phase=p.alpha_phase, basis_bandwidth_factor=p.basis_bandwidth_factor,
            relative_goal=p.relative_goal, tau=p.tau_factor * c.t_pred * c.dt, weights_scale=p.weights_scale,
            goal_scale=p.goal_scale, num_basis_outside=p.num_basis_outside, auto_scale_basis=p.auto_scale_basis,
        )
        self.diffusion = ScoreDiffusion(c.diffusion, PRECONDS[c.precond], c.loss_weighting)
        self.encoder = make_encoder("tokens", c.obs_dim, c.t_obs, c.images)
        tokens = c.cond_tokens  # condition tokens, each of cond_dim features
        cond_dim = self.encoder.out_dim * (c.t_obs // tokens) + (2 * c.action_dim if c.condition_on_init else 0)
        if c.backbone == "mlp":
            self.net: CausalTransformer | FiLMMLP | UNetReadout = FiLMMLP(c.mlp, c.action_dim, cond_dim, tokens,
                                                                          c.t_pred, self.prodmp.num_params)
        elif c.backbone == "unet":
            self.net = UNetReadout(c.unet, c.action_dim, cond_dim, tokens, c.t_pred, self.prodmp.num_params)
        else:
            self.net = CausalTransformer(c.net, c.action_dim, cond_dim, tokens, c.t_pred, self.prodmp.num_params,
                                         readout=c.readout)

    def denoise(self, x: Tensor, sigma: Tensor, state: Tensor, init_pos: Tensor, init_vel: Tensor,
                cond: Cond | None = None) -> tuple[Tensor, Tensor]:
        """D(x; sigma): x (B, t_pred, D) noisy chunk, sigma (B,), state (B, t_obs, O') encoded observations;
        `cond` is the network's precomputed condition for (sigma, state), if any.

        Returns the denoised chunk (B, t_pred, D) and the ProDMP parameters (B, P)."""
        params = self.denoised_params(x, sigma, state, init_pos, init_vel, cond)
        return self.prodmp.decode(params, init_pos, init_vel), params

    def denoised_params(self, x: Tensor, sigma: Tensor, state: Tensor, init_pos: Tensor, init_vel: Tensor,
                        cond: Cond | None = None, net: torch.nn.Module | None = None) -> Tensor:
        """The ProDMP parameters (B, P) of D(x; sigma), arguments as `denoise`'s; `net` in place of `self.net`
        (a distillation's target network)."""
        if cond is None:  # the precomputed condition already holds the state
            state = self._state(state, init_pos, init_vel)
        c_skip, c_out, c_in, c_noise = self.diffusion.scalings(sigma)
        net = self.net if net is None else net
        with self.autocast(x):
            out = net(append_dims(c_in, x.dim()) * x, c_noise, state, cond=cond).float()
        params = append_dims(c_out, 2) * out
        if self.config.precond == "edm":  # the skip lives in parameter space, so D stays a ProDMP
            params = params + append_dims(c_skip, 2) * self.prodmp.fit(x, init_pos, init_vel)
        return params

    def _state(self, state: Tensor, init_pos: Tensor, init_vel: Tensor) -> Tensor:
        """The network's condition tokens: the encoded observation tokens (B, cond_tokens, O') (Policy.encode),
        with condition_on_init also the ProDMP's start (init_pos, init_vel init_vel_steps dt) on every token."""
        c = self.config
        if not c.condition_on_init:
            return state
        start = torch.cat([init_pos, init_vel * (c.init_vel_steps * c.dt)], dim=-1)
        return torch.cat([state, start[:, None].expand(-1, state.shape[1], -1)], dim=-1)

    def _loss(self, batch: dict[str, Tensor], state: Tensor, generator: torch.Generator | None) -> Tensor:
        target = batch["action"][:, -self.config.t_pred:]  # a_t .. a_{t + t_pred - 1}
        x, sigma = self.diffusion.add_noise(target, generator)
        denoised, _ = self.denoise(x, sigma, state, batch["init_pos"], batch["init_vel"])
        return self.diffusion.loss(denoised, target, sigma).mean()

    def _sample(self, state: Tensor, init_pos: Tensor, init_vel: Tensor, times: Tensor | None,
                generator: torch.Generator | None) -> Tensor:
        chunk, params = self._sample_params(state, init_pos, init_vel, generator)
        return chunk if times is None else self.prodmp.decode(params, init_pos, init_vel, times=times)

    def _sample_params(self, state: Tensor, init_pos: Tensor, init_vel: Tensor, generator: torch.Generator | None,
                       noise: Tensor | None = None, start: int = 0,
                       x: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The sampled chunk (B, t_pred, D) and its ProDMP parameters (B, P); `noise` (B, t_pred, D), if given, is
        the unit noise the sampler starts from (times sigma_max). With `x` (B, t_pred, D) the sampler starts from
        that noisy chunk at its level `start` (diffusion.sigmas()[start]) instead."""
        c = self.config
        levels, c_noise = self.diffusion.levels(state.dtype)
        conds = conditions_by_level(self.net, levels, c_noise, self._state(state, init_pos, init_vel))
        final_params = None

        def denoise(x: Tensor, sigma: Tensor) -> Tensor:
            nonlocal final_params
            chunk, final_params = self.denoise(x, sigma, state, init_pos, init_vel, conds.get(sigma[0].item()))
            return chunk

        chunk = self.diffusion.sample(denoise, (state.shape[0], c.t_pred, c.action_dim), state, generator, noise,
                                      start, x)
        # The schedule ends at sigma = 0, where every sampler returns the last denoised estimate: that ProDMP.
        return chunk, final_params

    def predict_params(self, obs: Tensor, init_pos: Tensor, init_vel: Tensor, *,
                       images: dict[str, Tensor] | None = None, generator: torch.Generator | None = None) -> Tensor:
        """The ProDMP parameters (B, P) of the chunk `predict` would return for the same noise; decode them
        with `self.prodmp` from any start state, at any times (mpdiff.deploy re-plans from the commanded state)."""
        self._check_inputs(obs, init_pos, init_vel, images)
        with torch.inference_mode(), _eval_mode(self):
            return self._sample_params(self.encode(obs, images), init_pos, init_vel, generator)[1]
