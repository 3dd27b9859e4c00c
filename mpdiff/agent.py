"""A trained run as an agent in raw units: `mpdiff.load(run_dir).act(history)` (design.md §2)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from mpdiff.checkpoint import load_checkpoint
from mpdiff.config import from_dict
from mpdiff.data.normalize import Normalizer
from mpdiff.data.spec import DatasetSpec
from mpdiff.data.windows import features
from mpdiff.errors import InputError
from mpdiff.nets.compiled import compile_network
from mpdiff.policies.base import Policy
from mpdiff.policies.registry import POLICIES, build_policy, with_sampler_steps


class Agent:
    """A policy with the normalisation it was trained with. Holds no rollout state: pass the history."""

    def __init__(self, policy: Policy, normalizer: Normalizer, spec: DatasetSpec, run_dir: Path | None = None):
        self.policy, self.normalizer, self.spec, self.run_dir = policy.eval(), normalizer, spec, run_dir
        self.step: int | None = None  # the training step of the loaded checkpoint

    @property
    def t_obs(self) -> int:
        return self.policy.config.t_obs

    @property
    def device(self) -> torch.device:
        return next(self.policy.parameters()).device

    def _check_history(self, history: dict[str, np.ndarray]) -> int:
        rows = None
        for key in self.spec.stored_keys:
            if key not in history:
                raise InputError(f"history: missing key {key!r}; needs {', '.join(self.spec.stored_keys)}")
            array = np.asarray(history[key])
            if array.ndim < 1 or (rows is not None and len(array) != rows):
                raise InputError(f"history[{key!r}]: expected {rows or 'K'} rows (oldest first), got shape "
                                 f"{array.shape}")
            rows = len(array)
            width = self.normalizer.offset[key].size
            if array[0].size != width:
                raise InputError(f"history[{key!r}]: expected {width} values per step, got {array[0].size}")
        if rows < self.t_obs:
            raise InputError(f"history: needs at least t_obs = {self.t_obs} rows, got {rows}")
        for key in self.spec.image_keys:
            frames = history.get(key)
            if frames is None:
                raise InputError(f"history: missing camera {key!r} (uint8 frames (K, H, W, 3))")
            frames = np.asarray(frames)
            if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) < self.t_obs:
                raise InputError(f"history[{key!r}]: expected uint8 RGB frames (K >= {self.t_obs}, H, W, 3), got "
                                 f"{frames.dtype} {frames.shape}")
        return rows

    def _frames(self, histories: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor] | None:
        """The last t_obs frames of each camera, resized as in training: {key: (B, t_obs, 3, H, W) uint8}."""
        if not self.spec.image_keys:
            return None
        from mpdiff.data.images import resize_frames

        size = self.policy.config.images.resize
        return {key: resize_frames(np.stack([np.asarray(h[key])[-self.t_obs:] for h in histories]), size)
                .to(self.device) for key in self.spec.image_keys}

    def warm_up(self) -> None:
        """One batch-1 call on zero inputs, so that a compiled network (`load(compile=True)`) is built before
        the first real call."""
        c = self.policy.config
        zeros = lambda *shape: torch.zeros(*shape, device=self.device)  # noqa: E731
        images = {key: torch.zeros(1, c.t_obs, 3, *c.images.resize, dtype=torch.uint8, device=self.device)
                  for key in self.spec.image_keys} or None
        self.policy.predict(zeros(1, c.t_obs, c.obs_dim), zeros(1, c.action_dim), zeros(1, c.action_dim),
                            images=images)

    def act(self, history: dict[str, np.ndarray], *, dt_out: float | None = None,
            generator: torch.Generator | None = None) -> np.ndarray:
        """The next chunk in raw units.

        Args:
            history: {key: (K, ...) array} in raw units, oldest first, K >= t_obs rows ending at the current step:
                the observation keys and the action key (the commanded action of each step; the current step's
                is unknown and ignored, NaN allowed), and for a camera policy its frames, uint8 (K, H, W, 3) at
                any size (resized as in training). Rows before the last t_obs only feed the velocities.
                A window cut from a demonstration folder can be passed as it is; extra keys are ignored.
            dt_out: resample the chunk every dt_out seconds (MPD: ProDMP re-decoding).
        Returns:
            (t_pred, D) actions for the steps t .. t + t_pred - 1, or (K', D) at dt_out spacing.
        """
        return self.act_batch([history], dt_out=dt_out, generator=generator)[0]

    def inputs(self, histories: list[dict[str, np.ndarray]]) -> tuple[torch.Tensor, ...]:
        """The policy's normalised inputs for raw histories (see `act`): obs (B, t_obs, O), init_pos (B, D) and
        init_vel (B, D) (the previous commanded action and its velocity), and the frames (or None)."""
        if not histories:
            raise ValueError("histories must hold at least one history")
        obs, pos, vel = [], [], []
        for history in histories:
            rows = self._check_history(history)
            arrays = {k: np.asarray(history[k], dtype=np.float64)[:rows] for k in self.spec.stored_keys}
            o, action, action_vel = features(arrays, self.spec, self.normalizer)
            obs.append(o[-self.t_obs:])
            pos.append(action[-2])
            vel.append(action_vel[-2])
        to = lambda x: torch.as_tensor(np.stack(x), dtype=torch.float32, device=self.device)  # noqa: E731
        return to(obs), to(pos), to(vel), self._frames(histories)

    def act_batch(self, histories: list[dict[str, np.ndarray]], *, dt_out: float | None = None,
                  generator: torch.Generator | None = None) -> np.ndarray:
        """`act` for several histories (e.g. one per environment) in one batched policy call: (B, t_pred, D),
        or (B, K', D) at dt_out spacing, raw units."""
        obs, pos, vel, images = self.inputs(histories)
        chunk = self.policy.predict(obs, pos, vel, images=images, dt_out=dt_out, generator=generator)
        shape = np.asarray(histories[0][self.spec.action_key]).shape[1:]
        raw = self.normalizer.denormalize(self.spec.action_key, chunk.cpu().double().numpy())
        return raw.reshape(*raw.shape[:2], *shape)


def load(run_dir: str | Path, checkpoint: str = "best", device: str | torch.device = "cpu",
         sampler_steps: int | None = None, pick: int | None = None, compile: bool = False) -> Agent:
    """The EMA policy of a training run with its normalisation; nothing is unpickled. `sampler_steps` samples
    with that many denoising steps per chunk instead of the run's (MPD and BESO: diffusion.num_steps, DP-T and DP-C:
    ddpm.num_steps, the one-step MPD: consistency.sample_steps; `registry.SAMPLER_STEPS`): the same weights, as
    the noise levels the network was trained on do not depend on it. `pick` (the one-step MPD only) samples the
    steadiest of that many draws per chunk instead of the run's consistency.pick (policies/consistency.py).
    `compile` runs the network through torch.compile's inductor (nets/compiled.py: about 2x faster at batch 1 on
    a CPU, the same numbers to rounding); the first call of each batch size compiles it (20-100 s, `warm_up`).

    Raises InputError for a missing or corrupt file, a checkpoint that belongs to another policy, or sampler steps
    that the policy does not take."""
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    try:
        config = json.loads(config_path.read_text())
        normalizer = Normalizer.from_json(json.loads((run_dir / "normalizer.json").read_text()))
    except FileNotFoundError as e:
        raise InputError(f"{e.filename}: missing; is {run_dir} a training run?") from e
    except (json.JSONDecodeError, KeyError) as e:
        raise InputError(f"{run_dir}: corrupt run files ({e})") from e
    name = config.get("policy_name")
    if name not in POLICIES:
        raise InputError(f"{config_path}: unknown policy {name!r}")
    config_cls, _ = POLICIES[name]
    policy_config = from_dict(config_cls, config["policy"])
    if sampler_steps is not None:
        try:
            policy_config = with_sampler_steps(name, policy_config, sampler_steps)
        except ValueError as e:
            raise InputError(f"sampler steps {sampler_steps} for {run_dir}: {e}") from e
    if pick is not None:
        if name != "mpd_cm":
            raise InputError(f"--pick {pick}: only the one-step MPD (mpd_cm) picks among draws; {run_dir} is {name}")
        try:
            consistency = dataclasses.replace(policy_config.consistency, pick=pick)
        except ValueError as e:
            raise InputError(f"--pick {pick} for {run_dir}: {e}") from e
        policy_config = dataclasses.replace(policy_config, consistency=consistency)
    policy = build_policy(name, policy_config)
    ckpt = load_checkpoint(run_dir / "checkpoints" / checkpoint, training=False)
    if ckpt["state"].get("policy_name") != name:
        raise InputError(f"{run_dir / 'checkpoints' / checkpoint}: a checkpoint of policy "
                         f"{ckpt['state'].get('policy_name')!r}, but the run is {name!r}")
    weights = {k.removeprefix("module."): v for k, v in ckpt["ema"].items() if k.startswith("module.")}
    try:
        policy.load_state_dict(weights)
    except RuntimeError as e:
        raise InputError(f"{run_dir / 'checkpoints' / checkpoint}: weights do not fit the config: "
                         f"{str(e).splitlines()[0]}") from e
    spec = from_dict(DatasetSpec, config["dataset"])
    agent = Agent(policy.to(device), normalizer, spec, run_dir)
    agent.step = ckpt["state"].get("step")
    if compile:
        compile_network(policy.net)
    return agent
