"""Diffusion Policy's 1-D conditional U-Net over time with FiLM conditioning (reference-mpd.md §4.3).

Channels are the action dimensions; the condition vector [step embedding, flattened observations] scales and
shifts each residual block. The horizon is padded (edge values repeated) to a multiple of 2^(levels - 1) and the
output cropped back, so any t_pred works (the reference instead changed t_pred to 10).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mpdiff.nets import packed
from mpdiff.nets.conditions import Cond
from mpdiff.nets.embeddings import SigmaEmbedding


@dataclass(frozen=True)
class UNetConfig:
    """Sizes of the conditional U-Net; defaults are Diffusion Policy's (reference-mpd.md §4.3)."""

    down_dims: tuple[int, ...] = (256, 512, 1024)  # channels per level
    kernel_size: int = 5
    n_groups: int = 8  # GroupNorm groups; every entry of down_dims must be divisible by it
    step_embed_dim: int = 128  # width of the diffusion-step embedding

    def __post_init__(self) -> None:
        if not self.down_dims or any(d % self.n_groups for d in self.down_dims):
            raise ValueError(f"net.down_dims {self.down_dims} must be non-empty multiples of n_groups={self.n_groups}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"net.kernel_size must be odd and >= 1, got {self.kernel_size}")
        if self.step_embed_dim < 4 or self.step_embed_dim % 2:
            raise ValueError(f"net.step_embed_dim must be even and >= 4, got {self.step_embed_dim}")


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish, length preserved."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel_size, padding=kernel_size // 2), nn.GroupNorm(n_groups, c_out),
                         nn.Mish())

    def forward(self, x: Tensor) -> Tensor:
        """x (B, C_in, L) -> (B, C_out, L); the convolution packed in inference (nets/packed.py)."""
        conv, norm, act = self
        return act(norm(packed.conv1d(conv, x)))


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks; FiLM (per-channel scale and bias from the condition) after the first; 1x1 skip."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.conv1 = Conv1dBlock(c_in, c_out, kernel_size, n_groups)
        self.conv2 = Conv1dBlock(c_out, c_out, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: Tensor, film: Tensor) -> Tensor:
        """x (B, C_in, L), film = self.film(cond) (B, 2 C_out) -> (B, C_out, L)."""
        scale, bias = film[..., None].chunk(2, dim=1)  # 2 x (B, C_out, 1)
        out = scale * self.conv1(x) + bias
        skip = packed.conv1d(self.skip, x) if isinstance(self.skip, nn.Conv1d) else x
        return self.conv2(out) + skip


class ConditionalUnet1D(nn.Module):
    """eps_theta(x_t, t, cond) of DP-C.

    Args:
        cfg: sizes.
        input_dim: D action channels.
        global_cond_dim: length of the flattened observation vector.
    """

    def __init__(self, cfg: UNetConfig, input_dim: int, global_cond_dim: int) -> None:
        super().__init__()
        k, g = cfg.kernel_size, cfg.n_groups
        self.step_emb = SigmaEmbedding(cfg.step_embed_dim, 4 * cfg.step_embed_dim, cfg.step_embed_dim)
        cond_dim = cfg.step_embed_dim + global_cond_dim
        dims = [input_dim, *cfg.down_dims]
        self.down = nn.ModuleList()
        for level, (c_in, c_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = level == len(cfg.down_dims) - 1
            self.down.append(nn.ModuleList([
                ConditionalResidualBlock1D(c_in, c_out, cond_dim, k, g),
                ConditionalResidualBlock1D(c_out, c_out, cond_dim, k, g),
                nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1),
            ]))
        mid = cfg.down_dims[-1]
        self.mid = nn.ModuleList([ConditionalResidualBlock1D(mid, mid, cond_dim, k, g) for _ in range(2)])
        self.up = nn.ModuleList()
        for c_skip_in, c_out in reversed(list(zip(dims[1:-1], dims[2:], strict=True))):
            self.up.append(nn.ModuleList([
                ConditionalResidualBlock1D(2 * c_out, c_skip_in, cond_dim, k, g),
                ConditionalResidualBlock1D(c_skip_in, c_skip_in, cond_dim, k, g),
                nn.ConvTranspose1d(c_skip_in, c_skip_in, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(Conv1dBlock(cfg.down_dims[0], cfg.down_dims[0], k, g),
                                   nn.Conv1d(cfg.down_dims[0], input_dim, 1))
        self.multiple = 2 ** (len(cfg.down_dims) - 1)

    def blocks(self) -> list[ConditionalResidualBlock1D]:
        """The residual blocks in the order `forward` visits them."""
        down = [block for res1, res2, _ in self.down for block in (res1, res2)]
        up = [block for res1, res2, _ in self.up for block in (res1, res2)]
        return [*down, *self.mid, *up]

    def condition(self, step: Tensor, global_cond: Tensor, absorbed: bool = False) -> Cond:
        """What depends on the step and the observations only: every residual block's FiLM scale and bias
        (B, 2 C_out) from [step embedding, global_cond], one `Cond` entry per block in visiting order, so that a
        sampler computes them for all its steps in one batched pass (nets/conditions.py). `absorbed` is unused."""
        vector = torch.cat([self.step_emb(step), global_cond], dim=-1)
        return [(block.film(vector),) for block in self.blocks()]

    def forward(self, x: Tensor, step: Tensor, global_cond: Tensor, *, cond: Cond | None = None) -> Tensor:
        """x (B, H, D), step (B,) diffusion step (or c_noise), global_cond (B, cond) -> (B, H, D); `cond`, if given,
        is `condition(step, global_cond)` computed beforehand."""
        H = x.shape[1]
        pad = -H % self.multiple
        h = x.transpose(1, 2)  # (B, H, D) -> (B, D, H) for Conv1d
        if pad:
            h = F.pad(h, (0, pad), mode="replicate")
        films = iter(film for film, in (cond if cond is not None else self.condition(step, global_cond)))
        skips = []
        for res1, res2, downsample in self.down:
            h = res2(res1(h, next(films)), next(films))
            skips.append(h)
            h = packed.conv1d(downsample, h) if isinstance(downsample, nn.Conv1d) else h
        for block in self.mid:
            h = block(h, next(films))
        for res1, res2, upsample in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = packed.conv_transpose1d(upsample, res2(res1(h, next(films)), next(films)))
        return self.final(h)[..., :H].transpose(1, 2)  # (B, D, H + pad) -> (B, H, D)


class UNetReadout(nn.Module):
    """F(c_in x, c_noise, obs) -> (B, output_dim) on the U-Net, with the call signature of `CausalTransformer`'s
    "last" readout: the U-Net maps the noisy chunk to a chunk (B, H, D), which one linear layer reads out as the
    output (MPD: the ProDMP parameters). The condition is the flattened observation history.

    Args:
        cfg: U-Net sizes.
        input_dim: D, features of each action step; horizon: action steps H.
        cond_dim: features of each observation step; t_obs: observation steps.
        output_dim: features of the readout.
    """

    def __init__(self, cfg: UNetConfig, input_dim: int, cond_dim: int, t_obs: int, horizon: int,
                 output_dim: int) -> None:
        super().__init__()
        self.unet = ConditionalUnet1D(cfg, input_dim, t_obs * cond_dim)
        self.head = nn.Linear(horizon * input_dim, output_dim)

    def condition(self, c_noise: Tensor, obs: Tensor, absorbed: bool = False) -> Cond:
        """The U-Net's condition (every block's FiLM) for c_noise (B,) and obs (B, t_obs, cond_dim), so that the
        policies' per-level precomputation (`batched_conditions`) applies."""
        return self.unet.condition(c_noise, obs.flatten(1))

    def forward(self, x: Tensor, c_noise: Tensor, obs: Tensor, *, cond: Cond | None = None) -> Tensor:
        """x (B, H, D) scaled noisy actions, c_noise (B,), obs (B, t_obs, cond_dim) -> (B, output_dim)."""
        cond = cond if cond is not None else self.condition(c_noise, obs)
        return self.head(self.unet(x, c_noise, obs.flatten(1), cond=cond).flatten(1))
