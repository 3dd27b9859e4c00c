"""A bimodal toy task for tests and quick diagnosis: paths that pass an obstacle on the left or the right.

Paths start at (0, -0.6) and move up at 1 unit/s; the lateral offset is x(t) = side * A * sin(pi t / (t_pred dt))^2
with side = +-1 at random. The start is at rest laterally, so nothing in the observation or the initial state tells
the side: a policy must keep both modes. Batches have the layout of `mpdiff.policies.base` (normalised units).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

AMPLITUDE = 0.6  # lateral offset of the two ways around the obstacle, normalised units


def bimodal_batch(size: int, t_obs: int, t_pred: int, dt: float, generator: torch.Generator) -> dict[str, Tensor]:
    """A training batch: obs (B, t_obs, 2) with 0.01 noise, action (B, t_obs - 1 + t_pred, 2), init_pos and
    init_vel (B, 2)."""
    side = torch.where(torch.rand(size, generator=generator) < 0.5, -1.0, 1.0)
    k = torch.arange(-(t_obs - 1), t_pred + 1, dtype=torch.float32)  # window steps relative to a_{t-1}
    phase = (k.clamp(min=0) * dt / (t_pred * dt)) * math.pi
    x = side[:, None] * AMPLITUDE * torch.sin(phase) ** 2
    y = (-0.6 + dt * k).expand(size, -1)
    actions = torch.stack([x, y], dim=-1)  # (B, t_obs + t_pred, 2): a_{t - t_obs} .. a_{t + t_pred - 1}
    obs = actions[:, :t_obs] + 0.01 * torch.randn(size, t_obs, 2, generator=generator)
    return {
        "obs": obs,
        "action": actions[:, 1:],  # (B, t_obs - 1 + t_pred, 2), starting at a_{t - t_obs + 1}
        "init_pos": actions[:, t_obs - 1],  # a_{t-1}
        "init_vel": (actions[:, t_obs - 1] - actions[:, t_obs - 2]) / dt,
    }


def mode_paths(t_pred: int, dt: float) -> Tensor:
    """(2, t_pred, 2) the left and the right path at dt, ..., t_pred dt."""
    k = torch.arange(1, t_pred + 1, dtype=torch.float32)
    x = AMPLITUDE * torch.sin(k / t_pred * math.pi) ** 2
    y = -0.6 + dt * k
    return torch.stack([torch.stack([-x, y], -1), torch.stack([x, y], -1)])


def mode_errors(chunk: Tensor, t_pred: int, dt: float) -> tuple[Tensor, Tensor]:
    """For sampled chunks (B, t_pred, 2): the RMSE to the nearest mode path (B,) and which one it is (B,), 1 = right."""
    rmse = ((chunk[:, None] - mode_paths(t_pred, dt)[None]) ** 2).mean(dim=(2, 3)).sqrt()  # (B, 2)
    best = rmse.min(dim=1)
    return best.values, best.indices
