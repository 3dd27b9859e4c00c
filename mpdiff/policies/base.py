"""What every policy shares: the config fields of the windows and optimiser, argument checks, and `Policy`.

A policy works in normalised units. Its training batch is one dict of tensors cut from a window of
t_obs + t_pred - 1 steps (reference-mpd.md §3.4):

    obs       (B, t_obs, O)             observation features, oldest first (times t - t_obs + 1 .. t)
    action    (B, t_obs - 1 + t_pred, D) commanded actions at the same window steps: the last t_pred are the
                                        targets a_t .. a_{t + t_pred - 1}; predict-past policies use all of them
    init_pos  (B, D)                    the previous commanded action a_{t-1} (MPD's initial position)
    init_vel  (B, D)                    its backward finite-difference velocity, units per second
    images    {key: (B, t_obs, 3, H, W)} with `config.images.keys` only: the frames at the observation steps,
                                        uint8 or float in [0, 1], at the size images.resize; the policy crops them
                                        (randomly in training, one crop per window; centred otherwise)
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from mpdiff.checks import check_tensor
from mpdiff.data.images import ImageConfig, center_crop, random_crop
from mpdiff.nets.groups import decay_groups

BATCH_KEYS = ("obs", "action", "init_pos", "init_vel")
ACTION_FRAMES = ("absolute", "relative", "velocity")


@dataclass(frozen=True)
class OptimConfig:
    """Training hyperparameters that belong to a policy (reference-mpd.md §3.3); train.py reads them."""

    lr: float = 1e-4  # AdamW peak learning rate
    betas: tuple[float, float] = (0.95, 0.999)
    eps: float = 1e-8
    weight_decay: float = 1e-3  # on Linear / attention / conv weights of the model
    encoder_weight_decay: float = 1e-6  # on the observation encoder's weights
    warmup_steps: int = 500  # linear warm-up, then cosine decay to 0
    ema_max_decay: float = 0.999  # EMA decay at step k: min(ema_max_decay, 1 - (1 + k)^-ema_power)
    ema_power: float = 0.75
    batch_size: int = 256

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"optim.lr must be > 0, got {self.lr}")
        if not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"optim.betas must lie in [0, 1), got {self.betas}")
        if self.warmup_steps < 0 or self.batch_size < 1:
            raise ValueError("optim.warmup_steps must be >= 0 and optim.batch_size >= 1")
        if not 0.0 <= self.ema_max_decay < 1.0:
            raise ValueError(f"optim.ema_max_decay must be in [0, 1), got {self.ema_max_decay}")


@dataclass(frozen=True)
class PolicyConfig:
    """Fields shared by all policies. obs_dim and action_dim come from the data."""

    obs_dim: int = 0  # O, observation features per step
    action_dim: int = 0  # D, action DoF
    t_obs: int = 3  # observation steps
    t_pred: int = 12  # predicted steps per chunk
    t_act: int = 12  # executed steps per chunk before re-planning
    dt: float = 0.1  # control period, s
    predict_past: bool = False  # also denoise the t_obs - 1 past actions (the baselines)
    obs_tokens: str = "steps"  # transformers' condition: one token per observation step (the authors'), or "flat":
    # one token of the whole history, flattened (as the U-Net's FiLM input), so that a linear map sees its
    # differences (DP-C's U-Net always reads the flattened history)
    action_frame: str = "absolute"  # raw-action policies: denoise the chunk as it is, or "relative": its offsets
    # from the current action a_{t-1}, times relative_scale, so that every chunk starts near 0 (MPD's ProDMP
    # starts at a_{t-1} by construction), or "velocity": its offsets from a_{t-1} + v_{t-1} t, the current
    # action carried on at its current velocity (MPD's ProDMP also starts with v_{t-1})
    relative_scale: float = 1.0
    optim: OptimConfig = field(default_factory=OptimConfig)
    images: ImageConfig = field(default_factory=ImageConfig)  # cameras; none: state only

    def __post_init__(self) -> None:
        if self.obs_dim < (0 if self.images.keys else 1) or self.action_dim < 1:
            raise ValueError(f"obs_dim and action_dim must be >= 1 (obs_dim >= 0 with images), got {self.obs_dim}"
                             f" and {self.action_dim}")
        if self.t_obs < 1 or self.t_pred < 1:
            raise ValueError(f"t_obs and t_pred must be >= 1, got {self.t_obs} and {self.t_pred}")
        if not 1 <= self.t_act <= self.t_pred:
            raise ValueError(f"t_act must be in [1, t_pred={self.t_pred}], got {self.t_act}")
        if not self.dt > 0:
            raise ValueError(f"dt must be > 0, got {self.dt}")
        if self.obs_tokens not in ("steps", "flat"):
            raise ValueError(f"obs_tokens must be 'steps' or 'flat', got {self.obs_tokens!r}")
        if self.action_frame not in ACTION_FRAMES:
            raise ValueError(f"action_frame must be one of {ACTION_FRAMES}, got {self.action_frame!r}")
        if not self.relative_scale > 0:
            raise ValueError(f"relative_scale must be > 0, got {self.relative_scale}")

    @property
    def horizon(self) -> int:
        """Action steps the network denoises: t_pred, plus t_obs - 1 past steps when predict_past."""
        return self.t_pred + (self.t_obs - 1 if self.predict_past else 0)

    @property
    def cond_tokens(self) -> int:
        """Observation tokens of a transformer's condition: t_obs, or 1 with obs_tokens "flat"."""
        return self.t_obs if self.obs_tokens == "steps" else 1

    @property
    def window(self) -> int:
        """Steps of a training window, t_obs + t_pred - 1."""
        return self.t_obs + self.t_pred - 1


def dense_times(t_pred: int, dt: float, dt_out: float) -> Tensor:
    """(K,) float64 times k dt_out, k = 1 .. K, covering the chunk's horizon (0, t_pred dt] in s."""
    if not 0 < dt_out <= dt:
        raise ValueError(f"dt_out must be in (0, dt={dt}] s, got {dt_out}")
    count = int(t_pred * dt / dt_out + 1e-9)
    return dt_out * torch.arange(1, count + 1, dtype=torch.float64)


def frame_origin(init_pos: Tensor, init_vel: Tensor, frame: str, horizon: int, t_pred: int,
                 dt: float) -> Tensor | None:
    """The (B, H, D) chunk that `to_frame` subtracts: a_{t-1} for "relative", a_{t-1} + v_{t-1} t for
    "velocity", with t the time of each of the H = horizon steps after a_{t-1} (the last t_pred are dt, ...,
    t_pred dt; past steps before them, 0 and below). init_pos, init_vel (B, D); None for "absolute"."""
    if frame == "absolute":
        return None
    origin = init_pos[:, None].expand(-1, horizon, -1)
    if frame == "velocity":
        steps = torch.arange(horizon, dtype=init_pos.dtype, device=init_pos.device) - (horizon - t_pred) + 1
        origin = origin + init_vel[:, None] * (dt * steps)[None, :, None]
    return origin


def to_frame(action: Tensor, origin: Tensor | None, frame: str, scale: float) -> Tensor:
    """The chunk (B, H, D) in the frame the network denoises: as it is ("absolute"), or (action - origin) *
    scale with origin (B, H, D) from `frame_origin`."""
    return action if frame == "absolute" else (action - origin) * scale


def from_frame(x: Tensor, origin: Tensor | None, frame: str, scale: float) -> Tensor:
    """The inverse of `to_frame`: (B, H, D) actions."""
    return x if frame == "absolute" else origin + x / scale


def interpolate_linear(chunk: Tensor, init_pos: Tensor, dt: float, times: Tensor) -> Tensor:
    """Piecewise-linear resampling of a chunk (the baselines' high-rate execution, reference-mpd.md §1.8).

    The chunk (B, T, D) holds the actions at dt, 2 dt, ..., T dt; init_pos (B, D) is the setpoint at 0.
    times (K,) in s within [0, T dt]. Returns (B, K, D)."""
    knots = torch.cat([init_pos[:, None], chunk], dim=1)  # (B, T + 1, D) at 0, dt, ..., T dt
    pos = (times / dt).clamp(0, chunk.shape[1])
    lo = pos.floor().long().clamp(max=chunk.shape[1] - 1)
    frac = (pos - lo).to(chunk.dtype)[None, :, None]
    return knots[:, lo] + frac * (knots[:, lo + 1] - knots[:, lo])


class Policy(nn.Module):
    """A diffusion policy: `compute_loss` for training, `predict` for a chunk of actions (normalised units).

    Subclasses set `self.encoder` (observation encoder) and implement `_loss` and `_sample`."""

    config: PolicyConfig
    encoder: nn.Module

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        # The dtype of the networks' products in training mode (train.precision); not saved with the weights.
        self.train_dtype: torch.dtype = torch.float32

    def autocast(self, x: Tensor) -> contextlib.AbstractContextManager:
        """bf16 autocast of the products in a network or encoder call when training with train.precision
        "bf16"; off otherwise. The callers return float32: preconditioning, the ProDMP decode and the loss never
        run in bf16, and inference is always float32."""
        if not self.training or self.train_dtype == torch.float32:
            return contextlib.nullcontext()  # not even a disabled autocast: inference pays nothing for it
        return torch.autocast(x.device.type, dtype=self.train_dtype)

    # -- checks ---------------------------------------------------------------------------------------------

    def _check_inputs(self, obs: Tensor, init_pos: Tensor, init_vel: Tensor,
                      images: dict[str, Tensor] | None = None) -> int:
        c = self.config
        batch = obs.shape[0] if isinstance(obs, Tensor) and obs.dim() == 3 else -1
        check_tensor("obs", obs, (batch, c.t_obs, c.obs_dim), f"(B, t_obs={c.t_obs}, O={c.obs_dim})")
        check_tensor("init_pos", init_pos, (batch, c.action_dim), f"(B, D={c.action_dim})")
        check_tensor("init_vel", init_vel, (batch, c.action_dim), f"(B, D={c.action_dim})")
        missing = [k for k in c.images.keys if k not in (images or {})]
        if missing:
            raise ValueError(f"images: missing camera(s) {missing}; this policy reads {list(c.images.keys)}")
        H, W = c.images.resize
        for key in c.images.keys:
            frames = images[key]
            if not isinstance(frames, Tensor) or frames.dtype not in (torch.uint8, torch.float32, torch.float64):
                raise ValueError(f"images[{key!r}]: expected a uint8 or float tensor, got "
                                 f"{getattr(frames, 'dtype', type(frames).__name__)}")
            if tuple(frames.shape) != (batch, c.t_obs, 3, H, W):
                raise ValueError(f"images[{key!r}] must have shape (B, t_obs={c.t_obs}, 3, H={H}, W={W}), got "
                                 f"{tuple(frames.shape)}")
        return batch

    def _check_batch(self, batch: dict[str, Tensor]) -> int:
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise ValueError(f"batch is missing key(s) {missing}; expected {list(BATCH_KEYS)}")
        size = self._check_inputs(batch["obs"], batch["init_pos"], batch["init_vel"], batch.get("images"))
        c = self.config
        check_tensor("batch['action']", batch["action"], (size, c.window, c.action_dim),
                    f"(B, t_obs - 1 + t_pred={c.window}, D={c.action_dim})")
        return size

    # -- training and inference -----------------------------------------------------------------------------

    def compute_loss(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """Mean training loss of a batch (keys and shapes in this module's docstring): a scalar tensor.

        `generator` fixes the noise levels and noise of this step (and the image crops)."""
        self._check_batch(batch)
        return self._loss(batch, self.encode(batch["obs"], batch.get("images"), generator), generator)

    def forward(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """The training loss, so that DistributedDataParallel (which hooks `forward`) can wrap a policy."""
        return self.compute_loss(batch, generator)

    def predict(
        self,
        obs: Tensor,
        init_pos: Tensor,
        init_vel: Tensor,
        *,
        images: dict[str, Tensor] | None = None,
        dt_out: float | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Sample the next chunk of actions (normalised units), without dropout whatever the module's mode.

        Args:
            obs: (B, t_obs, O), oldest first.
            init_pos: (B, D) the previous commanded action; init_vel: (B, D) its velocity per second.
            images: with config.images.keys, {key: (B, t_obs, 3, H, W)} frames at images.resize (centre-cropped).
            dt_out: None for the chunk at the control rate; else the same horizon sampled every dt_out seconds
                (MPD re-decodes its ProDMP, the others interpolate linearly).
            generator: fixes the initial noise (and any sampler noise).
        Returns:
            (B, t_pred, D) actions at dt, ..., t_pred dt, or (B, K, D) at dt_out, ..., K dt_out.
        """
        self._check_inputs(obs, init_pos, init_vel, images)
        times = None if dt_out is None else dense_times(self.config.t_pred, self.config.dt, dt_out)
        with torch.inference_mode(), _eval_mode(self):
            return self._sample(self.encode(obs, images), init_pos, init_vel, times, generator)

    def encode(self, obs: Tensor, images: dict[str, Tensor] | None = None,
               generator: torch.Generator | None = None) -> Tensor:
        """The network's observation condition: (B, t_obs, O') tokens, (B, 1, t_obs O') with obs_tokens "flat",
        or (B, O') for DP-C. Frames are scaled to [0, 1] and cropped to images.crop: at random in training mode
        (one crop per sample, from `generator`), centred otherwise."""
        with self.autocast(obs):
            state = self._encode(obs, images, generator).float()
        return state.flatten(1)[:, None] if self.config.obs_tokens == "flat" and state.dim() == 3 else state

    def _encode(self, obs: Tensor, images: dict[str, Tensor] | None, generator: torch.Generator | None) -> Tensor:
        if not self.config.images.keys:
            return self.encoder(obs)
        crop = self.config.images.crop
        frames = {}
        for key in self.config.images.keys:
            x = images[key]
            x = x.to(obs.dtype) / 255.0 if x.dtype == torch.uint8 else x.to(obs.dtype)
            frames[key] = random_crop(x, crop, generator) if self.training else center_crop(x, crop)
        return self.encoder(obs, frames)

    def chunk_to_frame(self, action: Tensor, init_pos: Tensor, init_vel: Tensor) -> Tensor:
        """The (B, H, D) chunk in the frame the network denoises (config.action_frame; `to_frame`)."""
        c = self.config
        origin = frame_origin(init_pos, init_vel, c.action_frame, action.shape[1], c.t_pred, c.dt)
        return to_frame(action, origin, c.action_frame, c.relative_scale)

    def chunk_from_frame(self, x: Tensor, init_pos: Tensor, init_vel: Tensor) -> Tensor:
        """The inverse of `chunk_to_frame`: (B, H, D) actions."""
        c = self.config
        origin = frame_origin(init_pos, init_vel, c.action_frame, x.shape[1], c.t_pred, c.dt)
        return from_frame(x, origin, c.action_frame, c.relative_scale)

    def param_groups(self) -> list[dict]:
        """AdamW groups: the model's decay rule (nets/groups.py) at optim.weight_decay, the encoder's at
        optim.encoder_weight_decay."""
        o = self.config.optim
        encoder_ids = {id(p) for p in self.encoder.parameters()}
        model = [{**g, "params": [p for p in g["params"] if id(p) not in encoder_ids]}
                 for g in decay_groups(self, o.weight_decay)]
        return [g for g in model + decay_groups(self.encoder, o.encoder_weight_decay) if g["params"]]

    def _loss(self, batch: dict[str, Tensor], state: Tensor, generator: torch.Generator | None) -> Tensor:
        """The loss of a batch whose observations are encoded in `state` (see `encode`)."""
        raise NotImplementedError

    def _sample(self, state: Tensor, init_pos: Tensor, init_vel: Tensor, times: Tensor | None,
                generator: torch.Generator | None) -> Tensor:
        """A chunk for encoded observations `state` (see `encode`)."""
        raise NotImplementedError

    def _noise(self, shape: tuple[int, ...], like: Tensor, generator: torch.Generator | None) -> Tensor:
        return torch.randn(shape, generator=generator, device=like.device, dtype=like.dtype)

    def extra_repr(self) -> str:
        return f"config={self.config}"


@contextlib.contextmanager
def _eval_mode(module: nn.Module) -> Iterator[None]:
    """Evaluate with dropout off, then restore the module's training flag. A module already in eval mode (as
    `mpdiff.load` returns a policy) is left as it is: `eval()` and `train()` walk every submodule, which took
    0.7 ms per call for the one-step MPD's 172 modules, a quarter of its batch-1 predict."""
    if not module.training:
        yield
        return
    module.eval()
    try:
        yield
    finally:
        module.train(True)
