"""A network's condition, computed once per noise level before sampling.

Every denoising network here (transformer, U-Net, FiLM-MLP) splits its call in two: `net.condition(c_noise, obs)`
builds what depends on the noise level and the observations only (the transformer's cross-attention memory, the
FiLM inputs), and `net(x, c_noise, obs, cond=...)` reuses it. A sampler visits a few known levels, so the
policies compute all their conditions in one batched pass first.
"""

from __future__ import annotations

from torch import Tensor, nn

Cond = list[tuple[Tensor, ...]]  # per layer: the condition's tensors (transformer: keys and values of its memory)


def batched_conditions(net: nn.Module, c_noise: Tensor, obs: Tensor) -> list[Cond]:
    """`net.condition` for K noise levels c_noise (K,) and one observation batch (B, t_obs, cond_dim), in one
    batched pass (each weight is read once, not K times). Returns K conditions for batch B."""
    K, B = c_noise.shape[0], obs.shape[0]
    both = net.condition(c_noise.repeat_interleave(B), obs.repeat(K, *([1] * (obs.dim() - 1))),  # K B rows
                         absorbed=not net.training)
    return [[tuple(t[i * B:(i + 1) * B] for t in layer) for layer in both] for i in range(K)]


def conditions_by_level(net: nn.Module, levels: Tensor, c_noise: Tensor, state: Tensor) -> dict[float, Cond]:
    """The conditions for every noise level a sampler will call the denoiser at, computed before sampling in one
    batched pass. Keys are the levels as the sampler passes them (levels (K,) already in the dtype of x), so a
    call at another level (churn) is simply not found and computed on the spot."""
    return dict(zip(levels.tolist(), batched_conditions(net, c_noise, state), strict=True))
