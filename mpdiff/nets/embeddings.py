"""Sinusoidal embeddings of the noise level (transformer sigma token, U-Net FiLM condition)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class SinusoidalEmbedding(nn.Module):
    """[sin(c f_k), cos(c f_k)] with dim / 2 frequencies f_k = exp(-k ln(1e4) / (dim / 2 - 1)) (Vaswani et al.).

    Input (B,) values (c_noise, or an integer DDPM step) -> (B, dim)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"embedding dim must be even and >= 4, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / (half - 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, c: Tensor) -> Tensor:
        arg = c.to(self.freqs.dtype)[:, None] * self.freqs  # (B, dim / 2)
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class SigmaEmbedding(nn.Sequential):
    """Sinusoidal(dim) -> Linear(dim, hidden) -> Mish -> Linear(hidden, out) (reference-mpd.md §2.1, §4.3)."""

    def __init__(self, dim: int, hidden: int, out: int) -> None:
        super().__init__(SinusoidalEmbedding(dim), nn.Linear(dim, hidden), nn.Mish(), nn.Linear(hidden, out))
