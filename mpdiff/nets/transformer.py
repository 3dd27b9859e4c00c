"""The causal transformer of Diffusion Policy as MPD, BESO and DP-T configure it (reference-mpd.md §2.1, §4.1).

A pre-LN transformer decoder over the (noisy) action steps, conditioned by cross-attention on a memory of
1 + t_obs tokens: the noise-level embedding, then one token per observation step. Self-attention is causal. With
`memory_mask` (the predict-past baselines) action token i sees condition token j only if i >= j - 1. The readout
is either a linear head on every token (BESO, DP-T) or, for MPD, LayerNorm and a bias-free linear map of the
last token to the ProDMP parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mpdiff.nets.embeddings import SigmaEmbedding


@dataclass(frozen=True)
class TransformerConfig:
    """Sizes of the causal transformer; defaults are the paper's (reference-mpd.md §2.1)."""

    n_layers: int = 6  # decoder layers
    n_heads: int = 4  # attention heads
    d_model: int = 256  # embedding width E
    ff_factor: int = 4  # feed-forward width = ff_factor * E
    dropout_attn: float = 0.3  # on attention weights, residual branches and the feed-forward hidden layer
    dropout_emb: float = 0.0  # on the summed token and positional embeddings
    n_cond_layers: int = 0  # 0: a token-wise MLP encodes the condition; > 0: that many encoder layers
    sigma_factor: int = 4  # hidden width of the sigma-embedding MLP = sigma_factor * E

    def __post_init__(self) -> None:
        for name in ("n_layers", "n_heads", "d_model", "ff_factor", "sigma_factor"):
            if getattr(self, name) < 1:
                raise ValueError(f"net.{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.n_heads or self.d_model % 2:
            raise ValueError(f"net.d_model ({self.d_model}) must be even and divisible by n_heads ({self.n_heads})")
        for name in ("dropout_attn", "dropout_emb"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"net.{name} must be in [0, 1), got {getattr(self, name)}")
        if self.n_cond_layers < 0:
            raise ValueError(f"net.n_cond_layers must be >= 0, got {self.n_cond_layers}")


class Attention(nn.Module):
    """Multi-head attention of x (B, T, E) over source (B, S, E); the causal flag or a (T, S) boolean mask
    (True = may attend) restricts it."""

    def __init__(self, d_model: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.n_heads, self.dropout = n_heads, dropout
        self.query = nn.Linear(d_model, d_model)
        self.key_value = nn.Linear(d_model, 2 * d_model)
        self.proj = nn.Linear(d_model, d_model)

    def forward(self, x: Tensor, source: Tensor, *, causal: bool = False, mask: Tensor | None = None) -> Tensor:
        B, T, E = x.shape
        S, nh = source.shape[1], self.n_heads
        q = self.query(x).view(B, T, nh, E // nh).transpose(1, 2)  # (B, nh, T, hs)
        k, v = self.key_value(source).view(B, S, 2, nh, E // nh).permute(2, 0, 3, 1, 4)  # 2 x (B, nh, S, hs)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p, is_causal=causal)
        return self.proj(y.transpose(1, 2).reshape(B, T, E))  # (B, nh, T, hs) -> (B, T, E)


class DecoderBlock(nn.Module):
    """Pre-LN decoder layer as torch's TransformerDecoderLayer(norm_first=True, activation="gelu")."""

    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        E, p = cfg.d_model, cfg.dropout_attn
        self.ln_self, self.ln_cross, self.ln_mlp = nn.LayerNorm(E), nn.LayerNorm(E), nn.LayerNorm(E)
        self.self_attn = Attention(E, cfg.n_heads, p)
        self.cross_attn = Attention(E, cfg.n_heads, p)
        self.mlp = nn.Sequential(nn.Linear(E, cfg.ff_factor * E), nn.GELU(), nn.Dropout(p), nn.Linear(cfg.ff_factor * E, E))
        self.drop = nn.Dropout(p)

    def forward(self, x: Tensor, memory: Tensor, memory_mask: Tensor | None) -> Tensor:
        h = self.ln_self(x)
        x = x + self.drop(self.self_attn(h, h, causal=True))
        x = x + self.drop(self.cross_attn(self.ln_cross(x), memory, mask=memory_mask))
        return x + self.drop(self.mlp(self.ln_mlp(x)))


class CausalTransformer(nn.Module):
    """F(c_in x, c_noise, obs tokens) of the transformer-based policies.

    Args:
        cfg: sizes.
        input_dim: D, features of each action step.
        cond_dim: features of each observation token.
        t_obs: observation tokens.
        horizon: action tokens H (t_pred, or t_obs - 1 + t_pred when predicting the past).
        output_dim: features of the readout (D per token, or P for the last-token readout).
        readout: "all" (LayerNorm + Linear with bias on every token) or "last" (LayerNorm + bias-free Linear on
            the last token, left at torch's default init as in the reference, §2.1).
        memory_mask: restrict action token i to condition tokens j <= i + 1 (§4.1).
    """

    def __init__(
        self,
        cfg: TransformerConfig,
        input_dim: int,
        cond_dim: int,
        t_obs: int,
        horizon: int,
        output_dim: int,
        readout: str = "all",
        memory_mask: bool = False,
    ) -> None:
        super().__init__()
        if readout not in ("all", "last"):
            raise ValueError(f"readout must be 'all' or 'last', got {readout!r}")
        E = cfg.d_model
        self.readout, self.horizon, self.t_obs = readout, horizon, t_obs
        self.sigma_emb = SigmaEmbedding(E, cfg.sigma_factor * E, E)
        self.obs_emb = nn.Linear(cond_dim, E)
        self.action_emb = nn.Linear(input_dim, E)
        self.cond_pos = nn.Parameter(torch.zeros(1, 1 + t_obs, E))
        self.action_pos = nn.Parameter(torch.zeros(1, horizon, E))
        self.drop = nn.Dropout(cfg.dropout_emb)
        if cfg.n_cond_layers == 0:
            self.cond_encoder: nn.Module = nn.Sequential(nn.Linear(E, 4 * E), nn.Mish(), nn.Linear(4 * E, E))
        else:
            layer = nn.TransformerEncoderLayer(E, cfg.n_heads, 4 * E, cfg.dropout_attn, "gelu", batch_first=True,
                                               norm_first=True)
            self.cond_encoder = nn.TransformerEncoder(layer, cfg.n_cond_layers, enable_nested_tensor=False)
        self.blocks = nn.ModuleList(DecoderBlock(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(E)
        if memory_mask:
            i, j = torch.arange(horizon)[:, None], torch.arange(1 + t_obs)[None, :]
            self.register_buffer("memory_mask", i >= j - 1, persistent=False)  # (H, 1 + t_obs)
        else:
            self.memory_mask = None
        self.apply(_init_weights)
        nn.init.normal_(self.cond_pos, std=0.02)
        nn.init.normal_(self.action_pos, std=0.02)
        self.head = nn.Linear(E, output_dim, bias=readout == "all")
        if readout == "all":
            _init_weights(self.head)

    def forward(self, x: Tensor, c_noise: Tensor, obs: Tensor) -> Tensor:
        """x (B, H, D) scaled noisy actions, c_noise (B,), obs (B, t_obs, cond_dim) ->
        (B, H, output_dim) for readout "all", (B, output_dim) for "last"."""
        sigma_token = self.sigma_emb(c_noise)[:, None]  # (B, 1, E)
        cond = torch.cat([sigma_token, self.obs_emb(obs)], dim=1) + self.cond_pos  # (B, 1 + t_obs, E)
        memory = self.cond_encoder(self.drop(cond))
        h = self.drop(self.action_emb(x) + self.action_pos)  # (B, H, E)
        for block in self.blocks:
            h = block(h, memory, self.memory_mask)
        if self.readout == "last":
            return self.head(self.ln_f(h[:, -1]))  # (B, E) -> (B, P)
        return self.head(self.ln_f(h))


def _init_weights(module: nn.Module) -> None:
    """Linear and attention in-projections N(0, 0.02) with zero bias, LayerNorm (1, 0) (reference-mpd.md §2.1)."""
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.MultiheadAttention):  # only in the optional condition encoder layers
        nn.init.normal_(module.in_proj_weight, std=0.02)
        nn.init.zeros_(module.in_proj_bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
