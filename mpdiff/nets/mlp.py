"""A residual MLP denoiser over the whole flattened chunk, conditioned by FiLM on the noise level and the
flattened observation history (an alternative backbone to the causal transformer for low-dimensional state).

Every block scales and shifts its normalised input by a linear map of the condition, as the U-Net's residual
blocks do (Perez et al. 2018; reference-mpd.md §4.3). With state of a few numbers per step and chunks of a few
dozen, this reads the observation far more directly than cross-attention over per-step tokens.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mpdiff.nets.conditions import Cond
from mpdiff.nets.embeddings import SigmaEmbedding


@dataclass(frozen=True)
class MLPConfig:
    """Sizes of the residual FiLM MLP."""

    width: int = 512  # hidden width W
    n_blocks: int = 4  # residual blocks
    ff_factor: int = 2  # hidden width inside a block = ff_factor * W
    cond_dim: int = 256  # width of the condition vector (noise level and observation history)
    dropout: float = 0.0  # inside each block

    def __post_init__(self) -> None:
        for name in ("width", "n_blocks", "ff_factor"):
            if getattr(self, name) < 1:
                raise ValueError(f"mlp.{name} must be >= 1, got {getattr(self, name)}")
        if self.cond_dim < 4 or self.cond_dim % 2:
            raise ValueError(f"mlp.cond_dim must be even and >= 4, got {self.cond_dim}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"mlp.dropout must be in [0, 1), got {self.dropout}")


class FiLMBlock(nn.Module):
    """h + MLP(LayerNorm(h) (1 + scale) + shift), (scale, shift) = Linear(cond); zero-initialised FiLM, so the
    block starts as a plain pre-LN residual MLP."""

    def __init__(self, width: int, hidden: int, cond_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.film = nn.Linear(cond_dim, 2 * width)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, width))

    def forward(self, h: Tensor, cond: Tensor) -> Tensor:
        scale, shift = self.film(cond).chunk(2, dim=-1)
        return h + self.mlp(self.norm(h) * (1 + scale) + shift)


class FiLMMLP(nn.Module):
    """F(c_in x, c_noise, obs) -> (B, output_dim), with the call signature of `CausalTransformer`'s "last" readout.

    Args:
        cfg: sizes.
        input_dim: D, features of each action step; horizon: action steps H, so the chunk is H * D numbers.
        cond_dim: features of each observation step; t_obs: observation steps (flattened, oldest first).
        output_dim: features of the readout (MPD: the ProDMP parameters).
    """

    def __init__(self, cfg: MLPConfig, input_dim: int, cond_dim: int, t_obs: int, horizon: int,
                 output_dim: int) -> None:
        super().__init__()
        C = cfg.cond_dim
        self.sigma_emb = SigmaEmbedding(C, 4 * C, C)
        self.obs_emb = nn.Sequential(nn.Linear(t_obs * cond_dim, 4 * C), nn.Mish(), nn.Linear(4 * C, C))
        self.cond_act = nn.Mish()
        self.inp = nn.Linear(horizon * input_dim + C, cfg.width)
        self.blocks = nn.ModuleList(FiLMBlock(cfg.width, cfg.ff_factor * cfg.width, C, cfg.dropout)
                                    for _ in range(cfg.n_blocks))
        self.ln_f = nn.LayerNorm(cfg.width)
        self.head = nn.Linear(cfg.width, output_dim, bias=False)

    def condition(self, c_noise: Tensor, obs: Tensor, absorbed: bool = False) -> Cond:
        """The condition vector for noise level c_noise (B,) and observations obs (B, t_obs, cond_dim), as a
        one-layer `Cond` so that the policies' per-level precomputation (`batched_conditions`) applies."""
        return [(self.cond_act(self.sigma_emb(c_noise) + self.obs_emb(obs.flatten(1))),)]

    def forward(self, x: Tensor, c_noise: Tensor, obs: Tensor, *, cond: Cond | None = None) -> Tensor:
        """x (B, H, D) scaled noisy actions, c_noise (B,), obs (B, t_obs, cond_dim) -> (B, output_dim)."""
        c = (cond if cond is not None else self.condition(c_noise, obs))[0][0]  # (B, C)
        h = self.inp(torch.cat([x.flatten(1), c], dim=-1))
        for block in self.blocks:
            h = block(h, c)
        return self.head(self.ln_f(h))

