"""Image preprocessing (reference-mpd.md §5): uint8 frames divided by 255 (no mean/std normalisation), resized
with antialiasing, then randomly cropped in training (one crop per window, shared by its frames) and centre-cropped
in evaluation. The `paper` profile resizes to 256 and crops 224; `cpu` 96 and 84.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class ImageConfig:
    """How a policy sees its cameras. No keys: a state-only policy."""

    keys: tuple[str, ...] = ()  # image keys of the dataset, one network per key, in this order
    resize: tuple[int, int] = (256, 256)  # (H, W) every frame is resized to
    crop: tuple[int, int] = (224, 224)  # (H, W) of the crop the network sees
    keypoints: int = 32  # spatial-softmax keypoints per camera
    features: int = 128  # features per camera and step
    width: int = 64  # the ResNet-18 stem's channels (64: ResNet-18; a narrower trunk for tests and small CPUs)

    def __post_init__(self) -> None:
        if any(c > r for c, r in zip(self.crop, self.resize, strict=True)) or min(self.crop) < 1:
            raise ValueError(f"images.crop {self.crop} must be >= 1 and fit inside images.resize {self.resize}")
        if self.keypoints < 1 or self.features < 1:
            raise ValueError("images.keypoints and images.features must be >= 1")


def to_tensor(frames: np.ndarray) -> Tensor:
    """uint8 frames (..., H, W, 3) -> float32 (..., 3, H, W) in [0, 1]."""
    if frames.dtype != np.uint8 or frames.shape[-1] != 3:
        raise ValueError(f"expected uint8 RGB frames (..., H, W, 3), got {frames.dtype} {frames.shape}")
    return torch.from_numpy(np.ascontiguousarray(frames)).movedim(-1, -3).float() / 255.0


def resize(frames: Tensor, size: tuple[int, int]) -> Tensor:
    """(..., 3, H, W) -> (..., 3, size[0], size[1]), bilinear with antialiasing (as torchvision's Resize)."""
    if tuple(frames.shape[-2:]) == tuple(size):
        return frames
    lead = frames.shape[:-3]
    out = F.interpolate(frames.reshape(-1, *frames.shape[-3:]), size=size, mode="bilinear", antialias=True,
                        align_corners=False)
    return out.reshape(*lead, *out.shape[-3:])


def resize_frames(frames: np.ndarray, size: tuple[int, int] | None) -> Tensor:
    """uint8 frames (..., H, W, 3) -> uint8 (..., 3, size[0], size[1]) in one batched resize (none without size):
    how frames are held, both in training windows and in an agent's history."""
    x = torch.from_numpy(np.array(frames, dtype=np.uint8)).movedim(-1, -3)  # a copy: PIL arrays are read-only
    if size is None or tuple(x.shape[-2:]) == tuple(size):
        return x
    return resize(x.float(), size).round().clamp(0, 255).to(torch.uint8)


def random_crop(frames: Tensor, size: tuple[int, int], generator: torch.Generator | None = None) -> Tensor:
    """(B, T, 3, H, W) -> (B, T, 3, h, w): one random offset per sample, shared by its T frames."""
    B, _, _, H, W = frames.shape
    h, w = size
    top = torch.randint(0, H - h + 1, (B,), generator=generator).tolist()
    left = torch.randint(0, W - w + 1, (B,), generator=generator).tolist()
    return torch.stack([frames[b, ..., t:t + h, s:s + w] for b, (t, s) in enumerate(zip(top, left, strict=True))])


def center_crop(frames: Tensor, size: tuple[int, int]) -> Tensor:
    """(..., 3, H, W) -> (..., 3, h, w), the centred window (torchvision's rounding)."""
    H, W = frames.shape[-2:]
    h, w = size
    top, left = int(round((H - h) / 2.0)), int(round((W - w) / 2.0))
    return frames[..., top:top + h, left:left + w]
