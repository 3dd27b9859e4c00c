"""Diffusion Policy (Chi et al. 2023) baselines as the MPD paper configures them (reference-mpd.md §4.2, §4.3):
discrete-time DDPM with epsilon prediction, on a causal transformer (DP-T) or a 1-D conditional U-Net (DP-C).
Both denoise the t_obs - 1 past actions too and return the last t_pred. `ddpm.prediction: sample` makes the
network predict the clean chunk instead (Diffusion Policy's prediction_type "sample"), as MPD's and BESO's with
`precond: trajectory` do.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from mpdiff.diffusion.ddpm import DDPMSchedule, eps_from_x0, sample_ddim, sample_ddpm
from mpdiff.nets.conditions import Cond, conditions_by_level
from mpdiff.nets.encoders import make_encoder
from mpdiff.nets.transformer import CausalTransformer, TransformerConfig
from mpdiff.nets.unet1d import ConditionalUnet1D, UNetConfig
from mpdiff.policies.base import OptimConfig, Policy, PolicyConfig, interpolate_linear

SAMPLERS = ("ddpm", "ddim")
PREDICTIONS = ("epsilon", "sample")


@dataclass(frozen=True)
class DDPMConfig:
    """The discrete-time noise process (reference-mpd.md §4.2)."""

    num_train_steps: int = 100
    num_steps: int = 5  # inference steps ("leading" spacing: 80, 60, 40, 20, 0)
    sampler: str = "ddpm"  # ddpm (ancestral, the reference) | ddim (deterministic)
    clip_sample: float | None = 1.0  # clip the predicted x0 to [-c, c]; None disables
    prediction: str = "epsilon"  # what the network predicts: epsilon (the reference) | sample (the clean chunk x0)

    def __post_init__(self) -> None:
        if self.sampler not in SAMPLERS:
            raise ValueError(f"ddpm.sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"ddpm.prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        if not 1 <= self.num_steps <= self.num_train_steps:
            raise ValueError(f"ddpm.num_steps must be in [1, num_train_steps={self.num_train_steps}]")
        # The leading grid starts at (n - 1) (N // n): 80 of 100 for 5 steps, but 50 for 51. Sampling starts from
        # pure noise, which is what x_t is only near t = N, so a grid that starts low is a silently broken sampler.
        start = (self.num_steps - 1) * (self.num_train_steps // self.num_steps)
        if start < 0.75 * self.num_train_steps:
            raise ValueError(f"ddpm.num_steps={self.num_steps} starts DDPM's grid at step {start} of "
                             f"{self.num_train_steps}, where x_t is far from pure noise: use a divisor of "
                             f"{self.num_train_steps} (at least 4) or another number whose grid starts above "
                             f"{0.75 * self.num_train_steps:g}")


@dataclass(frozen=True)
class DPTConfig(PolicyConfig):
    """DP-T, Diffusion Policy with the causal transformer (reference-mpd.md §3.3, §4.2)."""

    predict_past: bool = True
    ddpm: DDPMConfig = field(default_factory=DDPMConfig)
    net: TransformerConfig = field(default_factory=TransformerConfig)
    optim: OptimConfig = field(
        default_factory=lambda: OptimConfig(betas=(0.9, 0.95), warmup_steps=1000, ema_max_decay=0.9999))


@dataclass(frozen=True)
class DPCConfig(PolicyConfig):
    """DP-C, Diffusion Policy with the 1-D conditional U-Net (reference-mpd.md §3.3, §4.3). The reference uses
    t_pred = t_act = 10 for the U-Net's sake; here the horizon is padded instead, so t_pred stays 12."""

    predict_past: bool = True
    ddpm: DDPMConfig = field(default_factory=lambda: DDPMConfig(num_steps=10))
    net: UNetConfig = field(default_factory=UNetConfig)
    optim: OptimConfig = field(
        default_factory=lambda: OptimConfig(weight_decay=1e-6, warmup_steps=500, ema_max_decay=0.9999))


class DiffusionPolicy(Policy):
    """DDPM on the action chunk; `self.eps(x_t, t, state)` is the network's noise prediction (or the noise of its
    clean-chunk prediction, with ddpm.prediction "sample")."""

    config: DPTConfig | DPCConfig

    def __init__(self, config: DPTConfig | DPCConfig) -> None:
        super().__init__(config)
        self.schedule = DDPMSchedule(config.ddpm.num_train_steps)

    def eps(self, x: Tensor, t: Tensor, state: Tensor, cond: Cond | None = None) -> Tensor:
        """Predicted noise (B, H, D) for x_t (B, H, D) at integer steps t (B,), encoded observations state; `cond`
        the network's condition for (t, state) when precomputed. With ddpm.prediction "sample" the network's x0
        is turned into the noise that takes it to x_t."""
        with self.autocast(x):
            out = self.net(x, t.to(x.dtype), state, cond=cond).float()
        if self.config.ddpm.prediction == "epsilon":
            return out
        return eps_from_x0(x, out, self.schedule.alphas_cumprod.to(x.device)[t])

    def _eps_model(self, state: Tensor) -> Callable[[Tensor, Tensor], Tensor]:
        """eps(x_t, t) for one sampling run with the observations fixed: the network's conditions of every
        sampling step computed first, in one batched pass."""
        steps = torch.tensor(self.schedule.timesteps(self.config.ddpm.num_steps), device=state.device)
        conds = conditions_by_level(self.net, steps, steps.to(state.dtype), state)
        return lambda x, t: self.eps(x, t, state, conds.get(t[0].item()))

    def _loss(self, batch: dict[str, Tensor], state: Tensor, generator: torch.Generator | None) -> Tensor:
        c = self.config
        target = self.chunk_to_frame(batch["action"][:, -c.horizon:], batch["init_pos"], batch["init_vel"])
        t = torch.randint(0, self.schedule.num_train_steps, (target.shape[0],), generator=generator,
                          device=target.device)
        noise = self._noise(target.shape, target, generator)
        x_t = self.schedule.add_noise(target, noise, t)
        wanted = noise if c.ddpm.prediction == "epsilon" else target
        with self.autocast(x_t):
            out = self.net(x_t, t.to(x_t.dtype), state).float()
        return F.mse_loss(out, wanted)

    def _sample(self, state: Tensor, init_pos: Tensor, init_vel: Tensor, times: Tensor | None,
                generator: torch.Generator | None) -> Tensor:
        c, d = self.config, self.config.ddpm
        x = self._noise((state.shape[0], c.horizon, c.action_dim), state, generator)
        sampler = sample_ddpm if d.sampler == "ddpm" else sample_ddim
        x = sampler(self._eps_model(state), x, self.schedule, d.num_steps, clip_sample=d.clip_sample,
                    generator=generator)
        chunk = self.chunk_from_frame(x, init_pos, init_vel)[:, -c.t_pred:]
        return chunk if times is None else interpolate_linear(chunk, init_pos, c.dt, times.to(chunk))


class DPTPolicy(DiffusionPolicy):
    """DP-T: the integer DDPM step goes straight into the sinusoidal embedding (Absolute scaling, §2.2)."""

    def __init__(self, config: DPTConfig) -> None:
        super().__init__(config)
        c = config
        self.encoder = make_encoder("tokens", c.obs_dim, c.t_obs, c.images)
        self.net = CausalTransformer(c.net, c.action_dim, self.encoder.out_dim * (c.t_obs // c.cond_tokens),
                                     c.cond_tokens, c.horizon, c.action_dim, readout="all",
                                     memory_mask=c.predict_past)


class DPCPolicy(DiffusionPolicy):
    """DP-C: FiLM-conditioned U-Net on [step embedding, flattened observation history]."""

    def __init__(self, config: DPCConfig) -> None:
        super().__init__(config)
        c = config
        self.encoder = make_encoder("flat", c.obs_dim, c.t_obs, c.images)
        self.net = ConditionalUnet1D(c.net, c.action_dim, self.encoder.out_dim)
