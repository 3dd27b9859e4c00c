"""Observation encoders (reference-mpd.md §5): one token per observation step (the transformer policies), or the
whole history flattened into one vector (DP-C). With image keys the frames join the state: nets/resnet.py."""

from __future__ import annotations

from torch import Tensor, nn

from mpdiff.data.images import ImageConfig


def make_encoder(layout: str, obs_dim: int, t_obs: int, images: ImageConfig) -> nn.Module:
    """layout "tokens" (B, t_obs, F) or "flat" (B, F); with `images.keys` the ResNet-18 encoders of those keys."""
    if images.keys:
        from mpdiff.nets.resnet import FrameTokens, StackedFrames

        kind = FrameTokens if layout == "tokens" else StackedFrames
        return kind(obs_dim, t_obs, images.keys, images.keypoints, images.features, images.width)
    return (StateTokens if layout == "tokens" else FlattenHistory)(obs_dim, t_obs)


class StateTokens(nn.Module):
    """state_passthrough: (B, t_obs, O) observation features, one token per step, oldest first. out_dim = O."""

    def __init__(self, obs_dim: int, t_obs: int) -> None:
        super().__init__()
        self.obs_dim, self.t_obs, self.out_dim = obs_dim, t_obs, obs_dim

    def forward(self, obs: Tensor, images: dict[str, Tensor] | None = None) -> Tensor:
        return obs


class FlattenHistory(nn.Module):
    """state_flatten_time: (B, t_obs, O) -> (B, t_obs * O), time-major. out_dim = t_obs * O."""

    def __init__(self, obs_dim: int, t_obs: int) -> None:
        super().__init__()
        self.obs_dim, self.t_obs, self.out_dim = obs_dim, t_obs, t_obs * obs_dim

    def forward(self, obs: Tensor, images: dict[str, Tensor] | None = None) -> Tensor:
        return obs.flatten(1)
