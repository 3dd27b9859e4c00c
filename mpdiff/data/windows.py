"""Training windows (reference-mpd.md §3.4, §6.3): every run of t_obs + t_pred - 1 consecutive steps inside a
demonstration (stride 1), held in memory as tensors and gathered into the batch dict of `mpdiff.policies.base`.

Window step j = 0 .. t_obs + t_pred - 2 is time t - t_obs + 1 + j. Observations are steps 0 .. t_obs - 1 (the
current time t is step t_obs - 1); the actions of every step form `action`, the last t_pred of which
(a_t .. a_{t + t_pred - 1}) are the targets; the initial state is the previous commanded action a_{t-1}
(step t_obs - 2) and its backward finite-difference velocity on normalised actions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from mpdiff.data.demos import Demo
from mpdiff.data.normalize import Normalizer
from mpdiff.data.spec import DatasetSpec
from mpdiff.errors import InputError


def backward_velocity(x: np.ndarray, dt: float) -> np.ndarray:
    """v[0] = 0 and v[k] = (x[k] - x[k-1]) / dt for x (K, F): units of x per second."""
    v = np.zeros_like(x)
    v[1:] = (x[1:] - x[:-1]) / dt
    return v


def fit_normalizer(demos: list[Demo], spec: DatasetSpec) -> Normalizer:
    """Statistics of the stored keys over the given (training) demonstrations."""
    return Normalizer.fit({k: [d.arrays[k] for d in demos] for k in spec.normalized_keys}, spec.normalization)


def features(arrays: dict[str, np.ndarray], spec: DatasetSpec, norm: Normalizer) -> tuple[np.ndarray, ...]:
    """Normalised observation features (K, O), actions (K, D) and action velocities (K, D) of one sequence."""
    flat = {k: norm.normalize(k, arrays[k].reshape(len(arrays[k]), -1)) for k in spec.stored_keys}
    for derived, source in spec.velocities.items():
        flat[derived] = backward_velocity(flat[source], spec.dt)
    obs = np.concatenate([flat[k] for k in spec.obs_keys], axis=1) if spec.obs_keys else \
        np.zeros((len(flat[spec.action_key]), 0))  # cameras only
    action = flat[spec.action_key]
    return obs, action, backward_velocity(action, spec.dt)


def split_demos(demos: list[Demo], val_fraction: float, seed: int) -> tuple[list[Demo], list[Demo]]:
    """Random split by demonstration (never within one), fixed by seed; at least one for validation when
    val_fraction > 0 and there are two or more demonstrations."""
    if val_fraction == 0 or len(demos) < 2:
        return list(demos), []
    order = np.random.default_rng(seed).permutation(len(demos))
    n_val = min(len(demos) - 1, max(1, round(val_fraction * len(demos))))
    val = sorted(order[:n_val].tolist())
    return [d for i, d in enumerate(demos) if i not in val], [demos[i] for i in val]


@dataclass
class Windows:
    """All frames of a set of demonstrations, concatenated, and the first frame of every window."""

    obs: Tensor  # (N, O) normalised
    action: Tensor  # (N, D) normalised
    action_vel: Tensor  # (N, D) normalised units per second
    starts: Tensor  # (M,) long, index into the frames of each window's step 0
    t_obs: int
    t_pred: int
    images: dict[str, Tensor] = field(default_factory=dict)  # key -> (N, 3, H, W) uint8 at images.resize

    def __len__(self) -> int:
        return len(self.starts)

    @property
    def window(self) -> int:
        return self.t_obs + self.t_pred - 1

    def batch(self, index: Tensor) -> dict[str, Tensor]:
        """Windows `index` (B,) as the policies' batch dict (keys and shapes in mpdiff.policies.base)."""
        frames = self.starts[index][:, None] + torch.arange(self.window, device=self.starts.device)  # (B, W)
        prev = frames[:, self.t_obs - 2]  # a_{t-1}
        batch = {"obs": self.obs[frames[:, : self.t_obs]], "action": self.action[frames],
                 "init_pos": self.action[prev], "init_vel": self.action_vel[prev]}
        if self.images:
            batch["images"] = {k: v[frames[:, : self.t_obs]] for k, v in self.images.items()}
        return batch

    def to(self, device: torch.device) -> Windows:
        return Windows(self.obs.to(device), self.action.to(device), self.action_vel.to(device),
                       self.starts.to(device), self.t_obs, self.t_pred,
                       {k: v.to(device) for k, v in self.images.items()})


def make_windows(demos: list[Demo], spec: DatasetSpec, norm: Normalizer, t_obs: int, t_pred: int,
                 image_size: tuple[int, int] | None = None) -> Windows:
    """Windows of t_obs + t_pred - 1 steps, stride 1, inside each demonstration (after `spec.pad_start` copies of
    its first frame and `spec.pad_end` of its last; padded frames have zero velocity). The frames of
    `spec.image_keys` are held as uint8 at `image_size` (H, W).

    Raises InputError naming a demonstration shorter than one window, unless spec.skip_short, or a bad frame."""
    if t_obs < 2:
        raise InputError(f"t_obs: must be >= 2 (the initial state is the action before the current step), got {t_obs}")
    window = t_obs + t_pred - 1
    obs, action, vel, starts, offset = [], [], [], [], 0
    frames: dict[str, list[Tensor]] = {k: [] for k in spec.image_keys}
    for demo in demos:
        arrays = demo.arrays
        if spec.pad_start or spec.pad_end:
            arrays = {k: np.concatenate([np.repeat(a[:1], spec.pad_start, 0), a, np.repeat(a[-1:], spec.pad_end, 0)])
                      for k, a in arrays.items()}
        length = len(next(iter(arrays.values())))
        if length < window:
            if spec.skip_short:
                continue
            raise InputError(f"{demo.path}: {length} steps, shorter than one window of t_obs + t_pred - 1 = {window}")
        o, a, v = features(arrays, spec, norm)
        for key in spec.image_keys:
            x = read_frames(demo, key, image_size)
            frames[key].append(torch.cat([x[:1].expand(spec.pad_start, -1, -1, -1), x,
                                          x[-1:].expand(spec.pad_end, -1, -1, -1)]))
        obs.append(o)
        action.append(a)
        vel.append(v)
        starts.append(offset + np.arange(length - window + 1))
        offset += length
    if not starts:
        raise InputError(f"no demonstration is as long as one window ({window} steps)")
    cat = lambda parts: torch.from_numpy(np.concatenate(parts).astype(np.float32))  # noqa: E731
    return Windows(cat(obs), cat(action), cat(vel), torch.from_numpy(np.concatenate(starts)), t_obs, t_pred,
                   {k: torch.cat(v) for k, v in frames.items()})


def read_frames(demo: Demo, key: str, size: tuple[int, int] | None) -> Tensor:
    """All frames of one camera of a demonstration as uint8 (T, 3, H, W), resized to `size` (H, W).

    Raises InputError naming the file of a frame that is not uint8 RGB or not the size of the first."""
    from mpdiff.data.images import resize_frames

    sequence = demo.images[key]
    out, first, frames = [], None, iter(sequence)
    for i in range(len(sequence)):
        try:
            frame = next(frames)
        except (OSError, ValueError, KeyError, EOFError) as e:  # PIL's unreadable image is an OSError
            raise InputError(f"{sequence.source(i)}: cannot read frame {i} ({e})") from e
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[-1] != 3:
            raise InputError(f"{sequence.source(i)}: frame {i} is {frame.dtype} {frame.shape}; expected uint8 RGB "
                             "(H, W, 3)")
        if first is not None and frame.shape != first:
            raise InputError(f"{sequence.source(i)}: frame {i} is {frame.shape[0]}x{frame.shape[1]}, the first is "
                             f"{first[0]}x{first[1]}")
        first = frame.shape
        out.append(frame)
    return resize_frames(np.stack(out), size)
