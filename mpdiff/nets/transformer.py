"""The causal transformer of Diffusion Policy as MPD, BESO and DP-T configure it (reference-mpd.md §2.1, §4.1).

A pre-LN transformer decoder over the (noisy) action steps, conditioned by cross-attention on a memory of
1 + t_obs tokens: the noise-level embedding, then one token per observation step. Self-attention is causal (the
authors') or, with `causal: false`, bidirectional. With `memory_mask` (the predict-past baselines) action token i
sees condition token j only if i >= j - 1. The readout is either a linear head on every token (BESO, DP-T) or,
for MPD, LayerNorm and a bias-free linear map of the last token (the authors') or of all tokens, flattened, to the
ProDMP parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mpdiff.nets.conditions import Cond
from mpdiff.nets.embeddings import SigmaEmbedding

READOUTS = ("all", "last", "flat")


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
    causal: bool = True  # causal self-attention over the action tokens (the authors', Diffusion Policy's)
    adaln: bool = False  # also modulate each block by the whole condition (DiT's adaLN-Zero), beside cross-attention
    memory_norm: bool = False  # LayerNorm on the cross-attention memory (as a pre-LN encoder's final norm)
    embed_init: str = "gpt"  # input embeddings: "gpt" N(0, 0.02) (the reference's) or "fan_in" (torch's default)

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
        if self.embed_init not in ("gpt", "fan_in"):
            raise ValueError(f"net.embed_init must be 'gpt' or 'fan_in', got {self.embed_init!r}")


class SelfAttention(nn.Module):
    """Multi-head self-attention over x (B, T, E), causal or bidirectional. With last_only, only the last token's
    output (B, 1, E) is computed: it attends to every token either way, so the result is the last row of the full
    one."""

    def __init__(self, d_model: int, n_heads: int, dropout: float, causal: bool = True) -> None:
        super().__init__()
        self.n_heads, self.dropout, self.causal = n_heads, dropout, causal
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)

    def forward(self, x: Tensor, last_only: bool = False) -> Tensor:
        B, T, E = x.shape
        q, k, v = self.qkv(x).view(B, T, 3, self.n_heads, E // self.n_heads).permute(2, 0, 3, 1, 4)  # (B, nh, T, hs)
        if last_only:
            q = q[:, :, -1:]
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=p, is_causal=self.causal and not last_only)
        return self.proj(y.transpose(1, 2).reshape(B, q.shape[2], E))  # (B, nh, T, hs) -> (B, T, E)


class CrossAttention(nn.Module):
    """Multi-head attention of x (B, T, E) over a memory (B, S, E); mask (T, S) boolean, True = may attend.

    The memory enters as `memory_kv(memory)`, its keys and values, so that it can be computed once for several
    calls. For inference `absorb` also folds the query and output projections into those keys and values
    (scores = x (W_q k^T) + b_q k^T, out = A (v W_o^T) + b_o per head): with a memory of 1 + t_obs tokens this
    replaces two E x E matrix products per token by products with E x (heads S) matrices. Same maths, other
    rounding (about 1e-7 relative)."""

    def __init__(self, d_model: int, n_heads: int, dropout: float) -> None:
        super().__init__()
        self.n_heads, self.dropout = n_heads, dropout
        self.query = nn.Linear(d_model, d_model)
        self.key_value = nn.Linear(d_model, 2 * d_model)
        self.proj = nn.Linear(d_model, d_model)

    def memory_kv(self, memory: Tensor) -> tuple[Tensor, Tensor]:
        """(B, S, E) -> keys and values, each (B, nh, S, hs)."""
        B, S, E = memory.shape
        k, v = self.key_value(memory).view(B, S, 2, self.n_heads, E // self.n_heads).permute(2, 0, 3, 1, 4)
        return k, v

    def absorb(self, kv: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """Keys and values (B, nh, S, hs) -> score map (B, E, nh S), score bias (B, 1, nh S) and value map
        (B, nh S, E), the attention scale included."""
        k, v = kv
        B, nh, S, hs = k.shape
        w_q = self.query.weight.view(nh, hs, -1)  # (nh, hs, E): rows of head h
        score_map = torch.einsum("hde,bhsd->behs", w_q, k).reshape(B, -1, nh * S) / hs**0.5
        score_bias = torch.einsum("hd,bhsd->bhs", self.query.bias.view(nh, hs), k).reshape(B, 1, nh * S) / hs**0.5
        w_o = self.proj.weight.view(-1, nh, hs)  # (E, nh, hs): columns of head h
        value_map = torch.einsum("bhsd,ehd->bhse", v, w_o).reshape(B, nh * S, -1)
        return score_map, score_bias, value_map

    def forward(self, x: Tensor, kv: tuple[Tensor, ...], mask: Tensor | None = None) -> Tensor:
        """x (B, T, E) and `memory_kv` (training or inference) or `absorb` (inference) of the memory -> (B, T, E).

        The memory may hold b samples, b dividing B: then rows i r .. (i + 1) r - 1 of x (r = B / b) all attend to
        memory i (several draws for one observation), computed as b rows of r T queries, without copying it."""
        B, T, E = x.shape
        b = kv[0].shape[0]
        if b != B:
            r = B // b
            mask = None if mask is None else mask.repeat(r, 1)
            return self.forward(x.reshape(b, r * T, E), kv, mask).view(B, T, E)
        if len(kv) == 3:
            score_map, score_bias, value_map = kv
            scores = (torch.baddbmm(score_bias, x, score_map)).view(B, T, self.n_heads, -1)  # (B, T, nh, S)
            if mask is not None:
                scores = scores.masked_fill(~mask[:, None], float("-inf"))
            return torch.baddbmm(self.proj.bias, scores.softmax(-1).view(B, T, -1), value_map)
        q = self.query(x).view(B, T, self.n_heads, E // self.n_heads).transpose(1, 2)  # (B, nh, T, hs)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, *kv, attn_mask=mask, dropout_p=p)
        return self.proj(y.transpose(1, 2).reshape(B, T, E))


class DecoderBlock(nn.Module):
    """Pre-LN decoder layer as torch's TransformerDecoderLayer(norm_first=True, activation="gelu")."""

    def __init__(self, cfg: TransformerConfig) -> None:
        super().__init__()
        E, p = cfg.d_model, cfg.dropout_attn
        self.ln_self, self.ln_cross, self.ln_mlp = nn.LayerNorm(E), nn.LayerNorm(E), nn.LayerNorm(E)
        self.self_attn = SelfAttention(E, cfg.n_heads, p, cfg.causal)
        self.cross_attn = CrossAttention(E, cfg.n_heads, p)
        self.mlp = nn.Sequential(nn.Linear(E, cfg.ff_factor * E), nn.GELU(), nn.Dropout(p),
                                 nn.Linear(cfg.ff_factor * E, E))
        self.drop = nn.Dropout(p)
        self.adaln = cfg.adaln

    def forward(self, x: Tensor, kv: tuple[Tensor, ...], memory_mask: Tensor | None,
                last_only: bool = False) -> Tensor:
        """x (B, T, E), kv the memory's keys and values (cross_attn.memory_kv), with adaln followed by the block's
        modulation (B, 6 E) -> (B, T, E), or (B, 1, E) for the last token alone."""
        residual = x[:, -1:] if last_only else x
        mask = memory_mask[-1:] if last_only and memory_mask is not None else memory_mask
        if not self.training and not self.adaln:
            return self._infer(x, residual, kv, mask, last_only)
        if not self.adaln:
            x = residual + self.drop(self.self_attn(self.ln_self(x), last_only))
            x = x + self.drop(self.cross_attn(self.ln_cross(x), kv, mask))
            return x + self.drop(self.mlp(self.ln_mlp(x)))
        *kv, mod = kv  # shift, scale and gate of the self-attention and of the MLP branch (adaLN-Zero)
        mod = mod.repeat_interleave(x.shape[0] // mod.shape[0], dim=0)  # a memory shared by draws (CrossAttention)
        shift_a, scale_a, gate_a, shift_m, scale_m, gate_m = mod[:, None].chunk(6, dim=-1)
        x = residual + gate_a * self.drop(self.self_attn(self.ln_self(x) * (1 + scale_a) + shift_a, last_only))
        x = x + self.drop(self.cross_attn(self.ln_cross(x), tuple(kv), mask))
        return x + gate_m * self.drop(self.mlp(self.ln_mlp(x) * (1 + scale_m) + shift_m))


    def _infer(self, x: Tensor, residual: Tensor, kv: tuple[Tensor, ...], mask: Tensor | None,
               last_only: bool) -> Tensor:
        """`forward` in eval mode without adaln, written with torch.nn.functional: no dropout and no module calls
        (a dozen per block, which cost as much as the small matrix products at batch 1), the same kernels and so
        the same numbers."""
        B, T, E = x.shape
        sa, ln1, ln2, ln3, fc1, fc2 = self.self_attn, self.ln_self, self.ln_cross, self.ln_mlp, self.mlp[0], self.mlp[3]
        h = F.layer_norm(x, (E,), ln1.weight, ln1.bias, ln1.eps)
        q, k, v = F.linear(h, sa.qkv.weight, sa.qkv.bias).view(B, T, 3, sa.n_heads, -1).permute(2, 0, 3, 1, 4)
        if last_only:
            q = q[:, :, -1:]
        y = F.scaled_dot_product_attention(q, k, v, is_causal=sa.causal and not last_only)
        x = residual + F.linear(y.transpose(1, 2).reshape(B, q.shape[2], E), sa.proj.weight, sa.proj.bias)
        x = x + self.cross_attn.forward(F.layer_norm(x, (E,), ln2.weight, ln2.bias, ln2.eps), kv, mask)
        h = F.gelu(F.linear(F.layer_norm(x, (E,), ln3.weight, ln3.bias, ln3.eps), fc1.weight, fc1.bias))
        return x + F.linear(h, fc2.weight, fc2.bias)


class CausalTransformer(nn.Module):
    """F(c_in x, c_noise, obs tokens) of the transformer-based policies.

    Args:
        cfg: sizes.
        input_dim: D, features of each action step.
        cond_dim: features of each observation token.
        t_obs: observation tokens.
        horizon: action tokens H (t_pred, or t_obs - 1 + t_pred when predicting the past).
        output_dim: features of the readout (D per token, or P for the last-token readout).
        readout: "all" (LayerNorm + Linear with bias on every token), "last" (LayerNorm + bias-free Linear on
            the last token, left at torch's default init as in the reference, §2.1) or "flat" (LayerNorm on every
            token + one bias-free Linear of the H tokens, concatenated, to output_dim; default init).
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
        if readout not in READOUTS:
            raise ValueError(f"readout must be one of {READOUTS}, got {readout!r}")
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
        self.memory_norm = nn.LayerNorm(E) if cfg.memory_norm else nn.Identity()
        self.blocks = nn.ModuleList(DecoderBlock(cfg) for _ in range(cfg.n_layers))
        if cfg.adaln:  # the whole memory -> one vector -> each block's modulation, zero at init (DiT)
            self.cond_vector = nn.Sequential(nn.Flatten(), nn.Linear((1 + t_obs) * E, E), nn.SiLU())
            self.modulation = nn.ModuleList(nn.Linear(E, 6 * E) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(E)
        if memory_mask:
            i, j = torch.arange(horizon)[:, None], torch.arange(1 + t_obs)[None, :]
            self.register_buffer("memory_mask", i >= j - 1, persistent=False)  # (H, 1 + t_obs)
        else:
            self.memory_mask = None
        self.apply(_init_weights)
        nn.init.normal_(self.cond_pos, std=0.02)
        nn.init.normal_(self.action_pos, std=0.02)
        if cfg.embed_init == "fan_in":  # a unit input gives an O(1) embedding whatever its width (O: 2 on OA)
            self.obs_emb.reset_parameters()
            self.action_emb.reset_parameters()
        for layer in getattr(self, "modulation", ()):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        self.head = nn.Linear(E * (horizon if readout == "flat" else 1), output_dim, bias=readout == "all")
        if readout == "all":
            _init_weights(self.head)

    def condition(self, c_noise: Tensor, obs: Tensor, absorbed: bool = False) -> Cond:
        """The cross-attention memory of every layer for noise level c_noise (B,) and observation tokens
        obs (B, t_obs, cond_dim): what `forward` needs besides x, computable for several levels at once.
        absorbed: in the inference form of CrossAttention.absorb."""
        sigma_token = self.sigma_emb(c_noise)[:, None]  # (B, 1, E)
        cond = torch.cat([sigma_token, self.obs_emb(obs)], dim=1) + self.cond_pos  # (B, 1 + t_obs, E)
        memory = self.memory_norm(self.cond_encoder(self.drop(cond)))
        kvs = [block.cross_attn.memory_kv(memory) for block in self.blocks]
        if absorbed:
            kvs = [block.cross_attn.absorb(kv) for block, kv in zip(self.blocks, kvs, strict=True)]
        if hasattr(self, "modulation"):
            vector = self.cond_vector(memory)  # (B, E)
            kvs = [(*kv, layer(vector)) for kv, layer in zip(kvs, self.modulation, strict=True)]
        return kvs

    def forward(self, x: Tensor, c_noise: Tensor, obs: Tensor, *, cond: Cond | None = None) -> Tensor:
        """x (B, H, D) scaled noisy actions, c_noise (B,), obs (B, t_obs, cond_dim) ->
        (B, H, output_dim) for readout "all", (B, output_dim) for "last" and "flat". `cond` (from `condition`) replaces
        c_noise and obs when given."""
        if cond is None:
            cond = self.condition(c_noise, obs)
        h = self.drop(self.action_emb(x) + self.action_pos)  # (B, H, E)
        last = len(self.blocks) - 1
        for i, (block, kv) in enumerate(zip(self.blocks, cond, strict=True)):
            # The "last" readout needs only the last token of the final layer: skip the other rows there.
            h = block(h, kv, self.memory_mask, last_only=self.readout == "last" and i == last)
        if self.readout == "last":
            return self.head(self.ln_f(h[:, -1]))  # (B, 1, E) -> (B, P)
        if self.readout == "flat":
            return self.head(self.ln_f(h).flatten(1))  # (B, H E) -> (B, P)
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
