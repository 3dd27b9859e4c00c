"""BESO (Reuss et al. 2023) as the MPD paper's baseline configures it (reference-mpd.md §4.1).

EDM preconditioning D(x; sigma) = c_skip x + c_out F(c_in x, c_noise, obs), with F the causal transformer and a
linear head on every action token; the t_obs - 1 past actions are denoised too, and the last t_pred are returned.
`precond: trajectory` takes MPD's c_skip = 0 and c_out = 1 instead, so that F predicts the clean chunk itself at
every noise level, the target MPD's network has (there through the ProDMP).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from mpdiff.diffusion.score import LOSS_WEIGHTINGS, SCALINGS, DiffusionConfig, ScoreDiffusion
from mpdiff.nets.conditions import Cond, conditions_by_level
from mpdiff.nets.encoders import make_encoder
from mpdiff.nets.transformer import CausalTransformer, TransformerConfig
from mpdiff.policies.base import OptimConfig, Policy, PolicyConfig, interpolate_linear


@dataclass(frozen=True)
class BESOConfig(PolicyConfig):
    """BESO; defaults are the authors' baseline configuration (reference-mpd.md §3.3, §4.1)."""

    predict_past: bool = True
    diffusion: DiffusionConfig = field(default_factory=lambda: DiffusionConfig(num_steps=5))
    loss_weighting: str = "none"  # none: MSE of D (the MPD authors' code); edm: lambda = 1 / c_out^2 (EDM, BESO)
    precond: str = "edm"  # edm: EDM's c_skip and c_out (BESO); trajectory: c_skip 0, c_out 1 (MPD's)
    net: TransformerConfig = field(default_factory=TransformerConfig)
    optim: OptimConfig = field(
        default_factory=lambda: OptimConfig(betas=(0.9, 0.95), warmup_steps=1000, ema_max_decay=0.9999))

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.loss_weighting not in LOSS_WEIGHTINGS:
            raise ValueError(f"loss_weighting must be one of {LOSS_WEIGHTINGS}, got {self.loss_weighting!r}")
        if self.precond not in SCALINGS:
            raise ValueError(f"precond must be one of {sorted(SCALINGS)}, got {self.precond!r}")


class BESOPolicy(Policy):
    """BESO: score-based diffusion directly on the action chunk."""

    config: BESOConfig

    def __init__(self, config: BESOConfig) -> None:
        super().__init__(config)
        c = config
        self.diffusion = ScoreDiffusion(c.diffusion, c.precond, c.loss_weighting)
        self.encoder = make_encoder("tokens", c.obs_dim, c.t_obs, c.images)
        self.net = CausalTransformer(c.net, c.action_dim, self.encoder.out_dim * (c.t_obs // c.cond_tokens),
                                     c.cond_tokens, c.horizon, c.action_dim, readout="all",
                                     memory_mask=c.predict_past)

    def denoise(self, x: Tensor, sigma: Tensor, state: Tensor, cond: Cond | None = None) -> Tensor:
        """D(x; sigma) for x (B, H, D), sigma (B,), state (B, t_obs, O') -> (B, H, D); `cond` is the network's
        precomputed condition for (sigma, state), if any."""
        def net(x_in: Tensor, c_noise: Tensor) -> Tensor:
            with self.autocast(x_in):
                return self.net(x_in, c_noise, state, cond=cond).float()

        return self.diffusion.denoise(net, x, sigma)

    def _loss(self, batch: dict[str, Tensor], state: Tensor, generator: torch.Generator | None) -> Tensor:
        c = self.config
        target = self.chunk_to_frame(batch["action"][:, -c.horizon:], batch["init_pos"], batch["init_vel"])
        x, sigma = self.diffusion.add_noise(target, generator)
        return self.diffusion.loss(self.denoise(x, sigma, state), target, sigma).mean()

    def _sample(self, state: Tensor, init_pos: Tensor, init_vel: Tensor, times: Tensor | None,
                generator: torch.Generator | None) -> Tensor:
        c = self.config
        levels, c_noise = self.diffusion.levels(state.dtype)
        conds = conditions_by_level(self.net, levels, c_noise, state)
        x = self.diffusion.sample(lambda x, sigma: self.denoise(x, sigma, state, conds.get(sigma[0].item())),
                                  (state.shape[0], c.horizon, c.action_dim), state, generator)
        chunk = self.chunk_from_frame(x, init_pos, init_vel)[:, -c.t_pred:]
        return chunk if times is None else interpolate_linear(chunk, init_pos, c.dt, times.to(chunk))
