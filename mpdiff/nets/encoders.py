"""Observation encoders for low-dimensional state (reference-mpd.md §5): one token per observation step, or the
whole history flattened into one vector. Image encoders plug into the same slot."""

from __future__ import annotations

from torch import Tensor, nn


class StateTokens(nn.Module):
    """state_passthrough: (B, t_obs, O) observation features, one token per step, oldest first. out_dim = O."""

    def __init__(self, obs_dim: int, t_obs: int) -> None:
        super().__init__()
        self.obs_dim, self.t_obs, self.out_dim = obs_dim, t_obs, obs_dim

    def forward(self, obs: Tensor) -> Tensor:
        return obs


class FlattenHistory(nn.Module):
    """state_flatten_time: (B, t_obs, O) -> (B, t_obs * O), time-major. out_dim = t_obs * O."""

    def __init__(self, obs_dim: int, t_obs: int) -> None:
        super().__init__()
        self.obs_dim, self.t_obs, self.out_dim = obs_dim, t_obs, t_obs * obs_dim

    def forward(self, obs: Tensor) -> Tensor:
        return obs.flatten(1)
