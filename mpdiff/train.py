"""Training: AdamW with decay groups, linear warm-up then cosine decay, EMA with the reference's warm-up,
validation, checkpoints and exact resume (reference-mpd.md §3.1, §3.3, §3.5, §3.6).

A run directory holds config.json (everything needed to rebuild the run), normalizer.json, metrics.jsonl (one
JSON object per line), loss.png and checkpoints/{last,best}. Under torchrun the batch is split over the
processes with DistributedSampler and rank 0 alone writes.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch.optim.swa_utils import AveragedModel
from torch.utils.data import DistributedSampler
from tqdm import tqdm

from mpdiff.checkpoint import load_checkpoint, save_checkpoint
from mpdiff.config import dotted_to_nested as nested
from mpdiff.config import from_dict, load_preset, merge, to_dict
from mpdiff.data import formats
from mpdiff.data.normalize import Normalizer
from mpdiff.data.spec import DatasetSpec
from mpdiff.data.windows import Windows, fit_normalizer, make_windows, split_demos
from mpdiff.errors import InputError
from mpdiff.io import write_bytes_atomic, write_json_atomic
from mpdiff.policies.base import Policy
from mpdiff.policies.registry import POLICIES, PRESET_OF, PRESETS, build_policy, policy_config
from mpdiff.runtime import machine_info

log = logging.getLogger(__name__)
PLOT_EVERY_S = 30.0  # loss.png is redrawn at most this often while training runs


# Validation, selection and inference stay float32 whatever the training precision.
PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}


@dataclass(frozen=True)
class TrainConfig:
    """The training loop's own settings; the optimiser's hyperparameters live in the policy config (optim)."""

    steps: int = 50_000  # optimiser steps
    seed: int = 0  # data split, data order, noise, initial weights
    log_every: int = 50  # steps between training records in metrics.jsonl
    val_every: int = 1000  # steps between validations (0: never)
    checkpoint_every: int = 1000  # steps between checkpoints of `last` (and the end of training)
    eval_every: int = 0  # steps between closed-loop evaluations (runs with a task; 0: never); they choose `best`
    eval_episodes: int = 48  # episodes per closed-loop evaluation
    eval_min_entropy: float = 0.7  # with modes (oa): the normalised mode entropy the score asks for (eval.select)
    grad_clip: float = 0.0  # max gradient norm (0: off, as the reference)
    obs_noise: float = 0.0  # std of a random offset added to each window's whole observation history (normalised)
    deviation_windows: int = 256  # validation windows sampled for the start/end-point deviation
    precision: str = "fp32"  # the networks' products in training: "fp32", or "bf16" autocast (PRECISIONS)

    def __post_init__(self) -> None:
        for name in ("steps", "log_every", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("val_every", "checkpoint_every", "eval_every", "deviation_windows"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("grad_clip", "obs_noise"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"train.precision must be one of {sorted(PRECISIONS)}, got {self.precision!r}")
        if not 0.0 <= self.eval_min_entropy <= 1.0:
            raise ValueError(f"train.eval_min_entropy must be in [0, 1], got {self.eval_min_entropy}")


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a training run; saved as config.json."""

    data: str
    policy_name: str
    preset: str = "cpu"
    task: str | None = None
    num_demos: int | None = None
    data_format: str | None = None  # how `data` is stored (mpdiff.data.formats); None: mpdiff's npz folders
    data_filter: str | None = None  # the robomimic filter key or LeRobot split that selects the demonstrations
    train: TrainConfig = field(default_factory=TrainConfig)
    dataset: DatasetSpec = field(default_factory=lambda: DatasetSpec(obs_keys=("obs",)))
    policy: dict = field(default_factory=dict)  # the policy's config, as to_dict gives it


OBS_CHOICES = ("state", "rgb", "rgb+state")  # what a policy observes: the dataset's state keys, its camera, or both
CAMERA_KEY = "rgb"  # the frames `mpdiff demos --images` records


def resolve_config(data: str, policy_name: str, preset: str = "cpu", task: str | None = None,
                   num_demos: int | None = None, overrides: dict[str, Any] | None = None,
                   steps: int | None = None, seed: int | None = None, obs: str = "state",
                   data_format: str | None = None, mapping: formats.KeyMap | None = None,
                   data_filter: str | None = None) -> tuple[RunConfig, list]:
    """Build the run config from presets (train.yaml, tasks.yaml, policies.yaml) and dotted overrides.

    `data` is in `data_format` (mpdiff.data.formats; detected when None), its keys' roles overridden by `mapping`,
    its demonstrations limited to the filter key or split `data_filter`.

    Overrides `train.*` go to TrainConfig, `data.*` to the DatasetSpec, all others to the policy config
    (e.g. `optim.lr`, `net.d_model`). `obs`: "state" (the dataset description's observation keys), "rgb" (its
    cameras, `image_keys`, else the "rgb" frames of `mpdiff demos --images`) or "rgb+state" (both).
    Returns the config and the loaded demonstrations."""
    if policy_name not in POLICIES:
        raise InputError(f"--policy: unknown policy {policy_name!r}; known: {', '.join(POLICIES)}")
    if preset not in PRESETS:
        raise InputError(f"--preset: unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    over = nested(overrides or {})
    fmt = formats.detect_format(data) if data_format is None else data_format
    spec, source = formats.training_spec(data, fmt, task, mapping, data_filter, num_demos)
    task_presets = load_preset("tasks.yaml").get(task or "", {})
    profile_of = PRESET_OF.get(policy_name, policy_name)  # a task's refinements of MPD apply to its one-step form
    policy_over = merge(task_presets.get("policy", {}).get(profile_of, {}),
                        task_presets.get("policy_by_profile", {}).get(preset, {}).get(profile_of, {}))
    # a task may refine the dataset description (`data:`) and the training loop (`train:`) for one policy; the
    # user's data.* and train.* come last
    data_over = merge(policy_over.pop("data", {}), over.pop("data", {}))
    policy_train = policy_over.pop("train", {})
    if data_over:
        spec = from_dict(DatasetSpec, merge(to_dict(spec), data_over), prefix="data.")
    if obs not in OBS_CHOICES:
        raise InputError(f"--obs: expected one of {', '.join(OBS_CHOICES)}, got {obs!r}")
    if obs == "state":
        spec = dataclasses.replace(spec, image_keys=())
    else:
        cameras = spec.image_keys or (CAMERA_KEY,)
        spec = dataclasses.replace(spec, image_keys=cameras, obs_keys=() if obs == "rgb" else spec.obs_keys,
                                   velocities={} if obs == "rgb" else spec.velocities)
    train_values = merge(load_preset("train.yaml")[preset], task_presets.get("train", {}).get(preset, {}))
    train_values = merge(merge(train_values, policy_train), over.pop("train", {}))
    if steps is not None:
        train_values["steps"] = steps
    if seed is not None:
        train_values["seed"] = seed
    train_cfg = from_dict(TrainConfig, train_values, prefix="train.")

    demos = formats.training_demos(data, fmt, spec, num_demos, data_filter, source)
    obs_dim = sum(int(demos[0].arrays[spec.velocities.get(k, k)][0].size)
                  for k in spec.obs_keys)
    action_dim = int(demos[0].arrays[spec.action_key][0].size)
    policy_over = merge(policy_over, over)
    policy_over["dt"] = spec.dt
    if spec.image_keys:
        policy_over["images.keys"] = list(spec.image_keys)
    cfg = policy_config(policy_name, obs_dim, action_dim, preset, _dotted(policy_over))
    # absolute, so that `mpdiff train --resume` works from any folder
    run = RunConfig(data=str(Path(data).resolve()), policy_name=policy_name, preset=preset, task=task,
                    num_demos=num_demos, data_format=None if fmt == "npz" else fmt, data_filter=data_filter,
                    train=train_cfg, dataset=spec, policy=to_dict(cfg))
    return run, demos


def load_run_config(run_dir: Path) -> RunConfig:
    """The saved config.json of a run. Raises InputError when it is missing or corrupt."""
    path = Path(run_dir) / "config.json"
    try:
        saved = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise InputError(f"{path}: missing; is {run_dir} a training run?") from e
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: corrupt ({e})") from e
    saved.pop("mpdiff_run", None)
    return from_dict(RunConfig, saved)


def _dotted(tree: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict) and key != "velocities":
            out |= _dotted(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out


def lr_factor(step: int, warmup_steps: int, total_steps: int) -> float:
    """Linear warm-up from 0 over warmup_steps, then cosine decay to 0 at total_steps (diffusers' cosine)."""
    if step < warmup_steps:
        return step / max(1, warmup_steps)
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return max(0.0, 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))


def ema_decay(updates: int, max_decay: float, power: float) -> float:
    """Decay after `updates` previous updates: min(max_decay, 1 - (1 + updates)^-power) (diffusers' EMAModel with
    warm-up, inv_gamma 1): 0 at the first update (a copy), 0.9944 at 1k, 0.999 near 10k."""
    return min(max_decay, 1.0 - (1.0 + updates) ** -power)


def make_ema(policy: Policy) -> AveragedModel:
    """An AveragedModel whose update uses `ema_decay` with the policy's optim settings."""
    o = policy.config.optim

    def update(ema_params: list, params: list, num_averaged: torch.Tensor) -> None:
        decay = ema_decay(int(num_averaged), o.ema_max_decay, o.ema_power)
        torch._foreach_lerp_(ema_params, params, 1.0 - decay)

    return AveragedModel(policy, multi_avg_fn=update)


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device: torch.device) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return _Dist(dist.get_rank(), dist.get_world_size())


class _Metrics:
    """metrics.jsonl: one flushed JSON object per line (rank 0 only)."""

    def __init__(self, path: Path, enabled: bool, keep_until: int | None) -> None:
        self.path, self.enabled, self.records = path, enabled, []
        if enabled and keep_until is not None and path.exists():  # resume: drop records past the checkpoint
            lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
            self.records = [r for r in map(json.loads, lines) if r["step"] <= keep_until]
            write_bytes_atomic(path, "".join(json.dumps(r) + "\n" for r in self.records).encode())
        elif enabled:
            write_bytes_atomic(path, b"")

    def write(self, record: dict) -> None:
        if not self.enabled:
            return
        self.records.append(record)
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()


def plot_losses(records: list[dict], path: Path) -> None:
    """Training and validation loss against step, log scale, and below it the gradient norm before clipping
    (mean and max per logging window) where the records have it; written atomically as a PNG."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grads = [r for r in records if r.get("kind") == "train" and "grad_norm" in r]
    fig, axes = plt.subplots(2 if grads else 1, 1, figsize=(6, 5.5 if grads else 3.5), dpi=120, sharex=True,
                             squeeze=False, height_ratios=[2, 1] if grads else None)
    ax = axes[0, 0]
    for kind, style in (("train", "-"), ("val", "o-")):
        rows = [r for r in records if r.get("kind") == kind and "loss" in r]
        if rows:
            ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], style, label=kind, ms=3)
    ax.set_yscale("log")
    ax.set_ylabel("loss")
    if ax.lines:
        ax.legend()
    if grads:
        steps = [r["step"] for r in grads]
        axes[1, 0].plot(steps, [r["grad_norm_max"] for r in grads], lw=0.8, alpha=0.6, label="max")
        axes[1, 0].plot(steps, [r["grad_norm"] for r in grads], lw=1.0, label="mean")
        axes[1, 0].set_yscale("log")
        axes[1, 0].set_ylabel("gradient norm")
        axes[1, 0].legend(fontsize=7)
    for a in axes[:, 0]:
        a.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("optimiser step")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_bytes_atomic(path, buf.getvalue())


@torch.no_grad()
def validate(policy: Policy, windows: Windows, batch_size: int, seed: int, deviation_windows: int) -> dict:
    """Mean loss over all validation windows at fixed noise (seeded, so comparable across steps), and the start-
    and end-point deviation (normalised units) of sampled chunks from the demonstrated ones."""
    g = torch.Generator(device=windows.starts.device).manual_seed(seed)
    total, count = 0.0, 0
    was_training = policy.training
    policy.eval()
    for first in range(0, len(windows), batch_size):
        index = torch.arange(first, min(first + batch_size, len(windows)), device=windows.starts.device)
        total += policy.compute_loss(windows.batch(index), generator=g).item() * len(index)
        count += len(index)
    policy.train(was_training)
    out = {"loss": total / count}
    if deviation_windows:
        index = torch.linspace(0, len(windows) - 1, min(deviation_windows, len(windows)),
                               device=windows.starts.device).long()
        batch = windows.batch(index)
        chunk = policy.predict(batch["obs"], batch["init_pos"], batch["init_vel"], images=batch.get("images"),
                               generator=g)
        target = batch["action"][:, -policy.config.t_pred:]
        out["start_dev"] = (chunk[:, 0] - target[:, 0]).norm(dim=-1).mean().item()
        out["end_dev"] = (chunk[:, -1] - target[:, -1]).norm(dim=-1).mean().item()
    return out


def _rng_state(noise: torch.Generator, device: torch.device) -> dict[str, torch.Tensor]:
    state = {"torch": torch.get_rng_state(), "noise": noise.get_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


EvalHook = Callable[[Policy, Normalizer, int], dict]


def train(cfg: RunConfig, run_dir: Path, *, demos: list | None = None, resume: bool = False,
          device: torch.device | None = None, eval_hook: EvalHook | None = None, progress: bool = True,
          initialise: Callable[[Policy], None] | None = None) -> dict:
    """Train `cfg` in `run_dir` (resuming from its last checkpoint with resume) and return the final records.

    initialise(policy) sets a new run's first weights in place (mpdiff.distill: the teacher's); the EMA starts
    from them.

    eval_hook(ema_policy, normalizer, step) -> metrics runs every train.eval_every steps (and at the end) on the
    main process; its "score" (higher is better) then chooses the best checkpoint instead of the validation loss
    (mpdiff.eval.select.rollout_hook: closed-loop success)."""
    trainer = Trainer(cfg, Path(run_dir), demos=demos, device=device or torch.device("cpu"), eval_hook=eval_hook)
    if resume:
        trainer.resume()
    else:
        if initialise is not None:
            initialise(trainer.policy)
            trainer.ema = make_ema(trainer.policy)
        trainer.start()
    bar = tqdm(total=cfg.train.steps, initial=trainer.step, desc=f"train {cfg.policy_name}", unit="step",
               dynamic_ncols=True, disable=not (progress and trainer.ddp.main), mininterval=0.5)
    trainer.policy.train()
    while trainer.step < cfg.train.steps:
        loss = trainer.optimise(trainer.next_batch())
        bar.update(1)
        if trainer.after_step(loss) is not None:
            bar.set_postfix(loss=f"{trainer.last_mean:.4f}", lr=f"{trainer.scheduler.get_last_lr()[0]:.2e}")
    bar.close()
    return trainer.finish()


class Trainer:
    """One training run in pieces: setup (here), `start` or `resume`, then `next_batch`, `optimise` and
    `after_step` per step, and `finish`. `train` strings them together."""

    def __init__(self, cfg: RunConfig, run_dir: Path, *, demos: list | None, device: torch.device,
                 eval_hook: EvalHook | None) -> None:
        self.cfg, self.run_dir, self.eval_hook = cfg, run_dir, eval_hook
        tc = cfg.train
        # -- seed, device, processes
        self.ddp = _init_distributed(device)
        torch.manual_seed(tc.seed)
        if device.type == "cuda" and self.ddp.world > 1:
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        self.device = device
        # -- data and normaliser (fitted on the training demonstrations only)
        spec, pc = cfg.dataset, cfg.policy
        if demos is None:
            demos = formats.training_demos(cfg.data, cfg.data_format or "npz", spec, cfg.num_demos, cfg.data_filter)
        self.train_demos, self.val_demos = split_demos(demos, spec.val_fraction, tc.seed)
        self.norm = fit_normalizer(self.train_demos, spec)
        config_cls, _ = POLICIES[cfg.policy_name]
        pcfg = from_dict(config_cls, pc)  # the defaults fill fields that older runs' configs lack (images)
        size = tuple(pcfg.images.resize)
        self.windows = make_windows(self.train_demos, spec, self.norm, pcfg.t_obs, pcfg.t_pred, size).to(device)
        self.val_windows = (make_windows(self.val_demos, spec, self.norm, pcfg.t_obs, pcfg.t_pred, size).to(device)
                            if self.val_demos else None)
        # -- policy, EMA, optimiser, schedule
        self.policy = build_policy(cfg.policy_name, pcfg).to(device)
        self.policy.train_dtype = PRECISIONS[tc.precision]
        self.ema = make_ema(self.policy)
        o = self.policy.config.optim
        # fused: one kernel over all parameters instead of a loop of small ones (about 10 % of a CPU step for DP-C)
        self.optimizer = torch.optim.AdamW(self.policy.param_groups(), lr=o.lr, betas=o.betas, eps=o.eps, fused=True)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer,
                                                           lambda s: lr_factor(s, o.warmup_steps, tc.steps))
        self.model: torch.nn.Module = self.policy
        if self.ddp.world > 1:
            ids = [device.index] if device.type == "cuda" else None
            self.model = torch.nn.parallel.DistributedDataParallel(self.policy, device_ids=ids)
        # -- batches: epoch e's order is fixed by (seed, e), so a resumed run sees the same batches
        self.batch_per_rank = max(1, o.batch_size // self.ddp.world)
        self.sampler = DistributedSampler(range(len(self.windows)), num_replicas=self.ddp.world, rank=self.ddp.rank,
                                          shuffle=True, seed=tc.seed, drop_last=len(self.windows) >= self.ddp.world)
        self.batches_per_epoch = max(1, len(self.sampler) // self.batch_per_rank)
        self.epoch: int | None = None
        self.order: torch.Tensor | None = None
        self.noise = torch.Generator(device=device).manual_seed(tc.seed * 1000 + self.ddp.rank)
        self.step, self.best = 0, {"score": -math.inf, "step": None}
        self.by_eval = eval_hook is not None and tc.eval_every > 0  # closed-loop success chooses `best`
        self.window_loss, self.window_count, self.last_log, self.last_mean = 0.0, 0, time.perf_counter(), math.nan
        self.window_grad_sum, self.window_grad_max = 0.0, 0.0  # gradient norms before clipping, since the last log
        self.last_plot = time.perf_counter()  # a run shorter than PLOT_EVERY_S draws one plot, its last

    def start(self) -> None:
        """A new run: write config.json, normalizer.json and the info record."""
        if self.ddp.main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_json_atomic(self.run_dir / "config.json", {**to_dict(self.cfg), "mpdiff_run": 1})
            write_json_atomic(self.run_dir / "normalizer.json", self.norm.to_json())
        self.metrics = _Metrics(self.run_dir / "metrics.jsonl", self.ddp.main, None)
        if self.ddp.main:
            self.metrics.write({"step": 0, "kind": "info", "machine": machine_info(self.device),
                                "windows": len(self.windows),
                                "val_windows": len(self.val_windows) if self.val_windows else 0,
                                "train_demos": len(self.train_demos), "val_demos": len(self.val_demos),
                                "params": sum(p.numel() for p in self.policy.parameters())})
        self.last_log = time.perf_counter()

    def resume(self) -> None:
        """Continue from checkpoints/last: weights, EMA, optimiser, schedule, random states, step and best."""
        last = self.run_dir / "checkpoints" / "last"
        ckpt = load_checkpoint(last)
        if ckpt["state"].get("policy_name") != self.cfg.policy_name:
            raise InputError(f"{last}: a checkpoint of policy {ckpt['state'].get('policy_name')!r}, but the run "
                             f"is {self.cfg.policy_name!r}")
        try:
            self.policy.load_state_dict(ckpt["model"])
            self.ema.load_state_dict(ckpt["ema"])
            self.optimizer.load_state_dict(ckpt["optimizer"])
        except (RuntimeError, ValueError, KeyError) as e:
            raise InputError(f"{last}: does not fit the run's config: {str(e).splitlines()[0]}") from e
        self.scheduler.load_state_dict(ckpt["state"]["scheduler"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        self.noise.set_state(ckpt["rng"]["noise"])
        if "cuda" in ckpt["rng"] and self.device.type == "cuda":
            torch.cuda.set_rng_state(ckpt["rng"]["cuda"], self.device)
        self.step, self.best = ckpt["state"]["step"], ckpt["state"]["best"]
        self.window_loss, self.window_count, *grads = ckpt["state"].get("log_window", (0.0, 0))
        self.window_grad_sum, self.window_grad_max = grads if grads else (0.0, 0.0)
        self.metrics = _Metrics(self.run_dir / "metrics.jsonl", self.ddp.main, self.step)
        self.last_log = time.perf_counter()

    def next_batch(self) -> dict[str, torch.Tensor]:
        """The batch of the current step (this rank's share)."""
        if self.epoch != self.step // self.batches_per_epoch:
            self.epoch = self.step // self.batches_per_epoch
            self.sampler.set_epoch(self.epoch)
            self.order = torch.tensor(list(self.sampler), device=self.device)
        position = self.step % self.batches_per_epoch
        batch = self.windows.batch(self.order[position * self.batch_per_rank:(position + 1) * self.batch_per_rank])
        if self.cfg.train.obs_noise:  # one offset per window: the history moves, its velocities stay exact
            obs = batch["obs"]
            offset = torch.randn(obs.shape[0], 1, obs.shape[2], generator=self.noise, device=obs.device)
            batch = {**batch, "obs": obs + self.cfg.train.obs_noise * offset}
        return batch

    def optimise(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Loss, backward, clip, optimiser and schedule step, EMA update; returns the (detached) loss."""
        loss = self.model(batch, generator=self.noise)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.train.grad_clip:
            norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.cfg.train.grad_clip)
        else:
            norm = torch.nn.utils.get_total_norm([p.grad for p in self.policy.parameters() if p.grad is not None])
        self.window_grad_sum = self.window_grad_sum + norm.detach()
        self.window_grad_max = norm.detach().clamp(min=self.window_grad_max)  # float or tensor: no host sync
        self.optimizer.step()
        self.scheduler.step()
        self.ema.update_parameters(self.policy)
        self.step += 1
        return loss.detach()

    def after_step(self, loss: torch.Tensor) -> float | None:
        """Log, validate, evaluate and checkpoint as the config asks at this step; the mean training loss since
        the last log when this step logged, else None."""
        tc, step, logged = self.cfg.train, self.step, None
        self.window_loss += loss
        self.window_count += 1
        if step % tc.log_every == 0 or step == tc.steps:
            logged = self.last_mean = float(self.window_loss) / self.window_count  # the loop's only host syncs
            now = time.perf_counter()
            self.metrics.write({"step": step, "kind": "train", "loss": logged,
                                "grad_norm": float(self.window_grad_sum) / self.window_count,
                                "grad_norm_max": float(self.window_grad_max),
                                "lr": self.scheduler.get_last_lr()[0],
                                "steps_per_s": self.window_count / max(now - self.last_log, 1e-9)})
            self.window_loss, self.window_count, self.last_log = 0.0, 0, now
            self.window_grad_sum, self.window_grad_max = 0.0, 0.0
        improved = False
        if self.val_windows is not None and tc.val_every and (step % tc.val_every == 0 or step == tc.steps):
            val = validate(self.ema.module, self.val_windows, self.policy.config.optim.batch_size, tc.seed + 7,
                           tc.deviation_windows)
            self.metrics.write({"step": step, "kind": "val", **val})
            if not self.by_eval and -val["loss"] > self.best["score"]:
                self.best, improved = {"score": -val["loss"], "step": step}, True
        if self.by_eval and self.ddp.main and (step % tc.eval_every == 0 or step == tc.steps):
            result = self.eval_hook(self.ema.module, self.norm, step)
            self.metrics.write({"step": step, "kind": "eval", **result})
            # A tie goes to the later checkpoint, as the authors' loop (reference-mpd.md 3.6): once the selection
            # rollouts saturate (48/48 on BTM and RT from 1000-3000 steps) the longer-trained weights are kept.
            if result.get("score", -math.inf) >= self.best["score"]:
                self.best, improved = {"score": result["score"], "step": step}, True
        if improved:
            self.checkpoint("best")
        if (tc.checkpoint_every and step % tc.checkpoint_every == 0) or step == tc.steps:
            self.checkpoint("last")
            # A plot costs about 0.7 s: at most one per PLOT_EVERY_S, and always the final one.
            if self.ddp.main and (step == tc.steps or time.perf_counter() - self.last_plot >= PLOT_EVERY_S):
                plot_losses(self.metrics.records, self.run_dir / "loss.png")
                self.last_plot = time.perf_counter()
        return logged

    def checkpoint(self, name: str) -> None:
        if not self.ddp.main:
            return
        # The partial logging window travels too, so that the first log after a resume averages the same steps.
        state = {"step": self.step, "best": self.best, "scheduler": self.scheduler.state_dict(),
                 "policy_name": self.cfg.policy_name, "log_window": [float(self.window_loss), self.window_count,
                                                     float(self.window_grad_sum), float(self.window_grad_max)]}
        save_checkpoint(self.run_dir / "checkpoints" / name, model=self.policy.state_dict(),
                        ema=self.ema.state_dict(), optimizer=self.optimizer.state_dict(),
                        rng=_rng_state(self.noise, self.device), state=state)

    def finish(self) -> dict:
        """`best` if nothing chose one, the replicas' agreement under torchrun; the final records."""
        if self.ddp.main and self.best["step"] is None:  # no validation ran: the last weights are the best we know
            self.checkpoint("best")
        if self.ddp.world > 1:  # every replica must hold the same weights after data-parallel training
            checksum = torch.stack([p.double().sum() for p in self.policy.parameters()]).sum().reshape(1)
            gathered = [torch.zeros_like(checksum) for _ in range(self.ddp.world)]
            dist.all_gather(gathered, checksum)
            self.metrics.write({"step": self.step, "kind": "final", "world_size": self.ddp.world,
                                "replicas_in_sync": all(bool(torch.equal(g, gathered[0])) for g in gathered)})
            # Drop the DDP wrapper (its reducer holds the gloo group and its pending work) before the group goes,
            # so that the group is torn down now and not at interpreter exit, where gloo can abort (SIGABRT).
            dist.barrier()
            self.model = self.policy
            gc.collect()
            dist.destroy_process_group()
        return {"step": self.step, "records": self.metrics.records, "best": self.best}
