"""The authors' image encoder (reference-mpd.md §5), without torchvision: a ResNet-18 trunk whose BatchNorms are
all GroupNorm (channels / 16 groups), a 1x1 convolution to 32 keypoint maps, a spatial soft-argmax to their
expected (x, y), and a linear layer to 128 features (robomimic's VisualCore with ResNet18Conv and SpatialSoftmax).

    frames (N, C, H, W) in [0, 1] -> trunk (N, 512, ceil(H / 32), ceil(W / 32)) -> keypoints (N, 32, 2)
                                  -> features (N, 128)

`FrameTokens` encodes each observation step's frame on its own into one token per step (MPD, BESO and DP-T);
`StackedFrames` stacks the t_obs frames on the channel axis into one vector (DP-C), as the authors did.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def group_norm(channels: int) -> nn.GroupNorm:
    """The authors' replacement for BatchNorm2d: GroupNorm with channels / 16 groups."""
    return nn.GroupNorm(channels // 16, channels)


class BasicBlock(nn.Module):
    """ResNet's two 3x3 convolutions with a residual connection (a 1x1 projection when the shape changes)."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = group_norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = group_norm(c_out)
        self.down = None if stride == 1 and c_in == c_out else nn.Sequential(
            nn.Conv2d(c_in, c_out, 1, stride, bias=False), group_norm(c_out))

    def forward(self, x: Tensor) -> Tensor:
        y = torch.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class ResNet18Trunk(nn.Module):
    """ResNet-18 without its pooling and classifier: (N, C, H, W) -> (N, 8 width, ceil(H / 32), ceil(W / 32)).
    `width` is the stem's channels, 64 in ResNet-18; the stages have width, 2, 4 and 8 width (a multiple of 16,
    for GroupNorm's channels / 16 groups)."""

    def __init__(self, in_channels: int = 3, width: int = 64) -> None:
        super().__init__()
        if width < 16 or width % 16:
            raise ValueError(f"width must be a positive multiple of 16, got {width}")
        self.stem = nn.Sequential(nn.Conv2d(in_channels, width, 7, 2, 3, bias=False), group_norm(width), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        layers, c_in = [], width
        for c_out, stride in ((width, 1), (2 * width, 2), (4 * width, 2), (8 * width, 2)):
            layers += [BasicBlock(c_in, c_out, stride), BasicBlock(c_out, c_out, 1)]
            c_in = c_out
        self.layers = nn.Sequential(*layers)
        self.out_channels = 8 * width
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        return self.layers(self.stem(x))


class SpatialSoftmax(nn.Module):
    """Soft-argmax per feature map: (B, K, H, W) -> (B, K, 2), the expected (x, y) under softmax(features /
    temperature) over the H W positions, with x along W and y along H, both from -1 to 1."""

    def __init__(self, temperature: float = 1.0) -> None:
        super().__init__()
        self.temperature = temperature

    def forward(self, features: Tensor) -> Tensor:
        B, K, H, W = features.shape
        weights = torch.softmax(features.reshape(B, K, H * W) / self.temperature, dim=-1).reshape(B, K, H, W)
        xs = torch.linspace(-1.0, 1.0, W, device=features.device, dtype=features.dtype)
        ys = torch.linspace(-1.0, 1.0, H, device=features.device, dtype=features.dtype)
        return torch.stack([(weights.sum(2) * xs).sum(-1), (weights.sum(3) * ys).sum(-1)], dim=-1)


class ImageEncoder(nn.Module):
    """One camera's network: frames (N, C, H, W) in [0, 1] -> (N, features)."""

    def __init__(self, in_channels: int = 3, keypoints: int = 32, features: int = 128, width: int = 64) -> None:
        super().__init__()
        self.trunk = ResNet18Trunk(in_channels, width)
        self.keypoints = nn.Conv2d(self.trunk.out_channels, keypoints, 1)
        self.softmax = SpatialSoftmax()
        self.out = nn.Linear(2 * keypoints, features)
        self.out_dim = features

    def forward(self, frames: Tensor) -> Tensor:
        return self.out(self.softmax(self.keypoints(self.trunk(frames))).flatten(1))


def _slot(key: str) -> str:
    """A camera key as a module name: torch's ModuleDict takes no dots (LeRobot's observation.images.top)."""
    return key.replace(".", "__")


class FrameTokens(nn.Module):
    """Transformer policies: each step's frames encoded on their own, one network per camera, concatenated with
    the step's state features into one token per step. images {key: (B, t_obs, 3, H, W)}, obs (B, t_obs, O)
    -> (B, t_obs, O + cameras * features)."""

    def __init__(self, obs_dim: int, t_obs: int, image_keys: tuple[str, ...], keypoints: int = 32,
                 features: int = 128, width: int = 64) -> None:
        super().__init__()
        self.image_keys = tuple(image_keys)
        self.nets = nn.ModuleDict({_slot(k): ImageEncoder(3, keypoints, features, width) for k in self.image_keys})
        self.obs_dim, self.t_obs = obs_dim, t_obs
        self.out_dim = obs_dim + len(self.image_keys) * features

    def forward(self, obs: Tensor, images: dict[str, Tensor]) -> Tensor:
        B, T = obs.shape[:2]
        tokens = [self.nets[_slot(k)](images[k].flatten(0, 1)).reshape(B, T, -1) for k in self.image_keys]
        return torch.cat([obs, *tokens], dim=-1)


class StackedFrames(nn.Module):
    """DP-C: the t_obs frames of a camera stacked on the channel axis (3 t_obs input channels) into one vector,
    one network per camera, after the flattened state history. images {key: (B, t_obs, 3, H, W)}, obs
    (B, t_obs, O) -> (B, t_obs O + cameras * features)."""

    def __init__(self, obs_dim: int, t_obs: int, image_keys: tuple[str, ...], keypoints: int = 32,
                 features: int = 128, width: int = 64) -> None:
        super().__init__()
        self.image_keys = tuple(image_keys)
        self.nets = nn.ModuleDict({_slot(k): ImageEncoder(3 * t_obs, keypoints, features, width)
                                   for k in self.image_keys})
        self.obs_dim, self.t_obs = obs_dim, t_obs
        self.out_dim = t_obs * obs_dim + len(self.image_keys) * features

    def forward(self, obs: Tensor, images: dict[str, Tensor]) -> Tensor:
        vectors = [self.nets[_slot(k)](images[k].flatten(1, 2)) for k in self.image_keys]
        return torch.cat([obs.flatten(1), *vectors], dim=-1)
