"""Closed-loop rollouts of an agent in parallel worker processes (reference-mpd.md §7.1, design.md §5).

The loop: every active environment gets a chunk predicted from its last t_obs observations and its commanded
state, executes t_act actions of it (all of them in its worker, one message per chunk), and re-plans. All workers
advance in lock step and the agent predicts for all of them in one batched call, so an evaluation is
reproducible for a given seed and worker count. There is no auto-reset: a finished slot takes the next episode
index, which resets with seed reset_seed + index (1000 by default). A worker that crashes, raises or stays silent
past the timeout is killed and replaced; its episode is recorded as failed with the reason, and the evaluation goes
on.

With `control_hz`, every chunk is also sampled at that rate (MPD re-decodes its ProDMP, the baselines interpolate
linearly) and each control step follows those setpoints (`env.set_path`), as a real robot's controller would.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from mpdiff.agent import Agent
from mpdiff.envs.worker import Worker
from mpdiff.errors import InputError
from mpdiff.tasks import TaskView, task_view

RESET_SEED = 1000  # by default episode i resets with seed RESET_SEED + i (design.md §5)


@dataclass(frozen=True)
class RolloutConfig:
    """How an evaluation runs; printed into the result."""

    task: str
    episodes: int = 50
    seed: int = 0  # the policy's sampling noise
    reset_seed: int = RESET_SEED  # episode i resets with seed reset_seed + i (demonstrations use 0, 1, ...)
    workers: int = 2  # environment processes
    t_act: int | None = None  # executed steps per chunk (None: the policy's t_act)
    control_hz: float | None = None  # execute the chunks at this setpoint rate (None: the control rate)
    videos: int = 0  # keep up to this many success and as many failure videos (0: render nothing)
    timeout_s: float = 120.0  # a worker silent this long for one chunk is restarted, its episode failed

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise InputError(f"--episodes: must be >= 1, got {self.episodes}")
        if self.workers < 1:
            raise InputError(f"--workers: must be >= 1, got {self.workers}")
        if self.timeout_s <= 0:
            raise InputError(f"--timeout: must be > 0, got {self.timeout_s}")
        if self.videos < 0:
            raise InputError(f"--video: must be >= 0, got {self.videos}")


@dataclass
class Episode:
    """One episode's record: rows as a demonstration folder stores them, plus what the metrics need."""

    index: int
    seed: int
    rows: dict[str, list] = field(default_factory=dict)  # key -> per-step values (obs before the action, action)
    infos: list[dict] = field(default_factory=list)  # per step, the INFO_KEYS the env returned
    stream: list[np.ndarray] = field(default_factory=list)  # high-rate setpoints, (M, D) per executed step
    frames: list[np.ndarray] = field(default_factory=list)
    success: bool = False
    failure: str | None = None  # why the episode could not finish (worker crash, timeout, error)
    chunks: int = 0

    @property
    def steps(self) -> int:
        """Control steps executed."""
        return len(self.infos)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.stack(v) for k, v in self.rows.items() if v}


# -- the loop -------------------------------------------------------------------------------------------------------


class _Slot:
    """A worker and the episode it runs, with the rolling history the agent reads."""

    def __init__(self, worker: Worker) -> None:
        self.worker, self.episode = worker, None
        self.obs: dict[str, np.ndarray] | None = None  # current observation (before the next action)
        self.history: dict[str, list] = {}


def _history(slot: _Slot) -> dict[str, np.ndarray]:
    return {k: np.stack(v) for k, v in slot.history.items()}  # the lists hold exactly `keep` rows


def setpoints_per_step(control_hz: float | None, dt: float) -> int | None:
    """Setpoints per control step of period dt at control_hz (None: none). Raises InputError unless control_hz
    is a whole multiple of the control rate."""
    if control_hz is None:
        return None
    per_step = round(control_hz * dt)
    if per_step < 1 or abs(control_hz * dt - per_step) > 1e-6:
        raise InputError(f"--control-hz: {control_hz} Hz is not a whole multiple of the control rate {1 / dt:g} Hz")
    return per_step


def rollout(agent: Agent, cfg: RolloutConfig, *, progress: bool = True, make_env: Callable | None = None,
            on_chunk: Callable[[list[Worker]], None] | None = None,
            on_episode: Callable[[Episode], None] | None = None) -> list[Episode]:
    """Run cfg.episodes episodes of cfg.task with `agent`; returns them in index order.

    make_env(task, render) replaces the task's env factory (tests); on_chunk(workers) is called after every
    batched prediction (tests use it to kill a worker); on_episode(episode) when an episode ends (videos)."""
    view = task_view(cfg.task)
    spec, policy_cfg = agent.spec, agent.policy.config
    t_act = cfg.t_act or policy_cfg.t_act
    if not 1 <= t_act <= policy_cfg.t_pred:
        raise InputError(f"--t-act: must be in [1, t_pred = {policy_cfg.t_pred}], got {t_act}")
    if abs(spec.dt - view.dt) > 1e-9:
        raise InputError(f"the run was trained at dt = {spec.dt} s but task {cfg.task} steps at {view.dt} s")
    per_step = setpoints_per_step(cfg.control_hz, view.dt)
    keep = agent.t_obs + 1  # one more row than observed: the action velocity of the previous step
    generator = torch.Generator(device=agent.device).manual_seed(cfg.seed)
    render = cfg.videos > 0
    workers = [Worker(cfg.task, render, make_env, cfg.timeout_s) for _ in range(min(cfg.workers, cfg.episodes))]
    slots = [_Slot(w) for w in workers]
    queue = list(range(cfg.episodes))
    done: dict[int, Episode] = {}
    bar = tqdm(total=cfg.episodes, desc=f"eval {cfg.task}", unit="episode", disable=not progress, dynamic_ncols=True)

    def finish(slot: _Slot, failure: str | None = None) -> None:
        ep = slot.episode
        ep.failure = failure
        ep.success = failure is None and bool(ep.infos and ep.infos[-1].get("is_success", False))
        done[ep.index] = ep
        slot.episode = None
        bar.update(1)
        bar.set_postfix(success=f"{sum(e.success for e in done.values())}/{len(done)}")
        if on_episode is not None:
            on_episode(ep)
        ep.frames = []  # videos are written by on_episode; keep the memory bounded

    def fail(slot: _Slot, reason: str) -> None:
        slot.worker.restart()
        finish(slot, reason)

    def reply_or_fail(slot: _Slot, reason: str | None, deadline: float) -> tuple | None:
        """The worker's reply to the request just sent, or None after failing the slot's episode."""
        reply = None
        if reason is None:
            reply, reason = slot.worker.receive(deadline)
        if reason is not None:
            fail(slot, reason)
        return reply

    def start_episodes() -> None:
        """Reset idle slots with the next episode indices (in slot order, so assignment is deterministic)."""
        pending = []
        for slot in slots:
            if slot.episode is None and queue:
                index = queue.pop(0)
                slot.episode = Episode(index=index, seed=cfg.reset_seed + index)
                reason = slot.worker.send(("reset", slot.episode.seed))
                pending.append((slot, reason, time.monotonic() + cfg.timeout_s))
        for slot, reason, deadline in pending:
            reply = reply_or_fail(slot, reason, deadline)
            if reply is None:
                continue
            _, obs, frame = reply
            slot.obs = obs
            start = view.commanded(obs)
            slot.history = {k: [np.asarray(obs[k], np.float64)] * keep for k in spec.stored_keys
                            if k != spec.action_key}
            slot.history[spec.action_key] = [np.asarray(start, np.float64)] * keep
            if frame is not None:
                slot.episode.frames.append(frame)
            if per_step is not None:
                slot.episode.stream.append(np.asarray(start, np.float64)[None])

    max_chunks = math.ceil(2000 / t_act)  # a guard only: the envs' time limits end every episode much sooner
    start_episodes()
    try:
        while any(s.episode is not None for s in slots) or queue:
            active = [s for s in slots if s.episode is not None]
            if not active:
                start_episodes()
                continue
            histories = [_history(s) for s in active]
            if per_step is None:
                chunks, paths = agent.act_batch(histories, generator=generator), None
            else:
                dense = agent.act_batch(histories, dt_out=view.dt / per_step, generator=generator)
                chunks, paths = dense[:, per_step - 1::per_step], dense
            if on_chunk is not None:
                on_chunk(workers)
            pending = []
            for i, slot in enumerate(active):
                actions = chunks[i, :t_act]
                steps = None if paths is None else paths[i, : t_act * per_step].reshape(t_act, per_step, -1)
                slot.episode.chunks += 1
                pending.append((slot, actions, steps, slot.worker.send(("steps", actions, steps)),
                                time.monotonic() + cfg.timeout_s))
            for slot, actions, steps, reason, deadline in pending:
                reply = reply_or_fail(slot, reason, deadline)
                if reply is None:
                    continue
                ended = _record(slot, reply[1], actions, steps, spec, view, keep)
                if ended or slot.episode.chunks >= max_chunks:
                    finish(slot)
            start_episodes()
    finally:
        bar.close()
        for w in workers:
            w.close()
    return [done[i] for i in range(cfg.episodes)]


def _record(slot: _Slot, out: list, actions: np.ndarray, paths: np.ndarray | None, spec, view: TaskView,  # noqa: ANN001
            keep: int) -> bool:
    """Append the executed steps to the episode and the history; whether the episode ended."""
    ep = slot.episode
    for j, (obs, info, ended, frame) in enumerate(out):
        row = {**slot.obs, spec.action_key: actions[j]}
        for key, value in row.items():
            ep.rows.setdefault(key, []).append(np.asarray(value))
        ep.infos.append(info)
        if paths is not None:
            ep.stream.append(np.clip(paths[j], view.low, view.high))
        if frame is not None:
            ep.frames.append(frame)
        slot.history[spec.action_key][-1] = np.asarray(actions[j], np.float64)
        for key, hist in slot.history.items():
            hist.append(np.asarray(obs[key], np.float64) if key != spec.action_key else np.full_like(hist[-1],
                                                                                                  np.nan))
            del hist[:-keep]
        slot.obs = obs
        if ended:
            return True
    return False
