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

With `coherence` N > 1, every plan draws N chunks in the same batched call and executes the one that agrees best
with what the previous plan meant for the same steps (`most_coherent`: the backward coherence of Bidirectional
Decoding, Liu et al. 2025), so that an episode keeps the way it chose while every episode still draws its own.
With `densest` N > 1 instead, it executes the one nearest to its N/4-th nearest neighbour among the N (`densest`:
mode seeking, which keeps a draw that falls between two ways out; it trades mode entropy for success).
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
    controller: bool = False  # execute through mpdiff.deploy.Controller on a simulated clock (see _Loop)
    latency_s: float | None = None  # with the controller: simulate this inference time (None: each call's real one)
    ensemble_m: float | None = None  # with the controller: the baselines' chunks averaged (ACT's temporal ensembling)
    coherence: int = 1  # chunks drawn per plan, the most coherent with the previous plan executed (1: plain)
    coherence_decay: float = 0.5  # the weight of overlap step k in `most_coherent` is decay^k (BID's beta)
    densest: int = 1  # chunks drawn per plan, the densest of them (`densest`) executed (1: plain)

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise InputError(f"--episodes: must be >= 1, got {self.episodes}")
        if self.workers < 1:
            raise InputError(f"--workers: must be >= 1, got {self.workers}")
        if self.timeout_s <= 0:
            raise InputError(f"--timeout: must be > 0, got {self.timeout_s}")
        if self.videos < 0:
            raise InputError(f"--video: must be >= 0, got {self.videos}")
        if self.latency_s is not None and (not self.controller or self.latency_s < 0):
            raise InputError(f"--latency: needs --controller and must be >= 0, got {self.latency_s * 1000:g} ms")
        if self.ensemble_m is not None and (not self.controller or self.ensemble_m < 0):
            raise InputError(f"--ensemble-m: needs --controller and must be >= 0, got {self.ensemble_m:g}")
        if self.coherence < 1 or (self.coherence > 1 and self.controller):
            raise InputError(f"--coherence: must be >= 1 and cannot go with --controller, got {self.coherence}")
        if not 0 < self.coherence_decay <= 1:
            raise InputError(f"--coherence-decay: must be in (0, 1], got {self.coherence_decay:g}")
        if self.densest < 1 or (self.densest > 1 and (self.controller or self.coherence > 1)):
            raise InputError(f"--densest: must be >= 1 and cannot go with --controller or --coherence, "
                             f"got {self.densest}")

    @property
    def candidates(self) -> int:
        """Chunks drawn per plan in one batched call."""
        return max(self.coherence, self.densest)


@dataclass
class Episode:
    """One episode's record: rows as a demonstration folder stores them, plus what the metrics need."""

    index: int
    seed: int
    rows: dict[str, list] = field(default_factory=dict)  # key -> per-step values (obs before the action, action)
    infos: list[dict] = field(default_factory=list)  # per step, the task's info_keys as the env returned them
    stream: list[np.ndarray] = field(default_factory=list)  # high-rate setpoints, (M, D) per executed step
    frames: list[np.ndarray] = field(default_factory=list)
    success: bool = False
    failure: str | None = None  # why the episode could not finish (worker crash, timeout, error)
    chunks: int = 0
    late_plans: int = 0  # with the controller: plans that arrived after their switch time
    join_vel_changes: np.ndarray | None = None  # with the controller: (J, D) velocity change at each chunk join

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
        self.controller = None  # with RolloutConfig.controller: this episode's mpdiff.deploy.Controller
        self.plan: np.ndarray | None = None  # with RolloutConfig.coherence: the last executed chunk, (T, D) normalised


def most_coherent(candidates: np.ndarray, previous: np.ndarray, shift: int, decay: float) -> int:
    """The index of the candidate chunk closest to the previous plan where they overlap (BID's backward coherence).

    Args:
        candidates: (N, T, D) chunks for the steps t .. t + T - 1, in normalised units.
        previous: (T, D) the previous plan, made `shift` steps earlier, so its row shift + k is candidates' row k.
        shift: steps executed since the previous plan, 1 <= shift < T.
        decay: the weight of overlap row k is decay^k, normalised over the T - shift overlapping rows.
    Returns:
        argmin_n sum_k w_k |candidates[n, k] - previous[shift + k]|.
    """
    overlap = previous.shape[0] - shift
    weights = decay ** np.arange(overlap)
    dist = np.linalg.norm(candidates[:, :overlap] - previous[None, shift:], axis=-1) @ (weights / weights.sum())
    return int(np.argmin(dist))


def densest(candidates: np.ndarray) -> int:
    """The index of the candidate chunk whose m-th nearest other candidate is nearest, m = max(1, N // 4).

    Args:
        candidates: (N, T, D) chunks for the same state, in normalised units; distances over whole chunks.
    Returns:
        argmin_n of the m-th smallest |candidates[n] - candidates[j]|, j != n.
    """
    if len(candidates) == 1:
        return 0
    flat = candidates.reshape(len(candidates), -1)
    dist = np.linalg.norm(flat[:, None] - flat[None], axis=-1)  # (N, N), 0 on the diagonal
    m = max(1, len(candidates) // 4)
    return int(np.argmin(np.sort(dist, axis=1)[:, m]))  # column 0 is each candidate itself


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
    if cfg.coherence > 1 and t_act >= policy_cfg.t_pred:
        raise InputError(f"--coherence: a chunk of {policy_cfg.t_pred} steps executed {t_act} at a time leaves no "
                         "overlap with the next plan to compare")
    per_step = setpoints_per_step(cfg.control_hz, view.dt)
    loop = _Loop(agent, cfg, view, t_act, per_step, make_env, on_chunk, on_episode, progress)
    try:
        return loop.run()
    finally:
        loop.close()


class _Loop:
    """The lock-step loop of `rollout`: slots (a worker and its episode), the queue of episode indices to run
    and the episodes done."""

    def __init__(self, agent: Agent, cfg: RolloutConfig, view: TaskView, t_act: int, per_step: int | None,
                 make_env: Callable | None, on_chunk: Callable | None, on_episode: Callable | None,
                 progress: bool) -> None:
        self.agent, self.cfg, self.view, self.t_act, self.per_step = agent, cfg, view, t_act, per_step
        self.on_chunk, self.on_episode = on_chunk, on_episode
        self.keep = agent.t_obs + 1  # one more row than observed: the action velocity of the previous step
        self.generator = torch.Generator(device=agent.device).manual_seed(cfg.seed)
        cameras = agent.spec.image_keys
        if len(cameras) > 1:
            raise InputError(f"the run's policy reads {len(cameras)} cameras ({', '.join(cameras)}); the simulated "
                             "tasks render one")
        render = cfg.videos > 0 or bool(cameras)  # frames for the videos and for a camera policy
        self.workers = [Worker(cfg.task, render, make_env, cfg.timeout_s)
                        for _ in range(min(cfg.workers, cfg.episodes))]
        self.slots = [_Slot(w) for w in self.workers]
        self.queue = list(range(cfg.episodes))
        self.done: dict[int, Episode] = {}
        self.bar = tqdm(total=cfg.episodes, desc=f"eval {cfg.task}", unit="episode", disable=not progress,
                        dynamic_ncols=True)
        self.max_chunks = math.ceil(2000 / t_act)  # a guard only: the envs' time limits end episodes much sooner

    def run(self) -> list[Episode]:
        self.start_episodes()
        while any(s.episode is not None for s in self.slots) or self.queue:
            active = [s for s in self.slots if s.episode is not None]
            if active:
                self.advance(active)
            self.start_episodes()
        return [self.done[i] for i in range(self.cfg.episodes)]

    def close(self) -> None:
        self.bar.close()
        for w in self.workers:
            w.close()

    def finish(self, slot: _Slot, failure: str | None = None) -> None:
        ep = slot.episode
        ep.failure = failure
        ep.success = failure is None and bool(ep.infos and ep.infos[-1].get("is_success", False))
        if slot.controller is not None:  # the joins the episode executed; the first leaves the start's hold
            end = ep.steps * self.view.dt
            changes = [j.vel_change for j in slot.controller.joins[1:] if j.t < end]
            ep.join_vel_changes = np.array(changes).reshape(len(changes), -1)
        self.done[ep.index] = ep
        slot.episode = None
        self.bar.update(1)
        self.bar.set_postfix(success=f"{sum(e.success for e in self.done.values())}/{len(self.done)}")
        if self.on_episode is not None:
            self.on_episode(ep)
        ep.frames = []  # videos are written by on_episode; keep the memory bounded

    def reply_or_fail(self, slot: _Slot, reason: str | None, deadline: float) -> tuple | None:
        """The worker's reply to the request just sent, or None after restarting the worker and failing the
        slot's episode."""
        reply = None
        if reason is None:
            reply, reason = slot.worker.receive(deadline)
        if reason is not None:
            slot.worker.restart()
            self.finish(slot, reason)
        return reply

    def start_episodes(self) -> None:
        """Reset idle slots with the next episode indices (in slot order, so assignment is deterministic)."""
        spec, pending = self.agent.spec, []
        for slot in self.slots:
            if slot.episode is None and self.queue:
                index = self.queue.pop(0)
                slot.episode = Episode(index=index, seed=self.cfg.reset_seed + index)
                reason = slot.worker.send(("reset", slot.episode.seed))
                pending.append((slot, reason, time.monotonic() + self.cfg.timeout_s))
        for slot, reason, deadline in pending:
            reply = self.reply_or_fail(slot, reason, deadline)
            if reply is None:
                continue
            _, obs, frame = reply
            missing = sorted(k for k in spec.stored_keys if k != spec.action_key and k not in obs)
            if missing:
                raise InputError(f"task {self.cfg.task} does not observe {', '.join(missing)}, which the run's policy"
                                 f" reads (observations here: {', '.join(sorted(obs))}); evaluate the run on the task"
                                 " it was trained for")
            slot.obs, slot.plan = obs, None
            start = self.view.commanded(obs)
            slot.history = {k: [np.asarray(obs[k], np.float64)] * self.keep for k in spec.stored_keys
                            if k != spec.action_key}
            slot.history[spec.action_key] = [np.asarray(start, np.float64)] * self.keep
            slot.history |= {k: [frame] * self.keep for k in spec.image_keys}
            if frame is not None and self.cfg.videos:
                slot.episode.frames.append(frame)
            if self.cfg.controller:
                from mpdiff.deploy import Controller

                slot.controller = Controller(self.agent, start_pos=start, seed=self.cfg.seed + slot.episode.index,
                                             latency_s=self.cfg.latency_s or 0.0, ensemble_m=self.cfg.ensemble_m)
                slot.controller.observe(self._observation(obs, frame), 0.0)
            if self.per_step is not None:
                slot.episode.stream.append(np.asarray(start, np.float64)[None])

    def _observation(self, obs: dict, frame: np.ndarray | None) -> dict:
        return {**obs, **{k: frame for k in self.agent.spec.image_keys}}

    def _streamed(self, active: list[_Slot]) -> tuple[np.ndarray, np.ndarray | None]:
        """With the controller: each slot re-plans at its episode's time (the simulated clock runs on by the
        policy call's real duration, or by cfg.latency_s), then the next t_act steps' setpoints are read from its
        stream."""
        dt, per_step = self.view.dt, self.per_step or 1
        chunks, paths = [], []
        for slot in active:
            ctrl, t = slot.controller, slot.episode.steps * dt
            before = ctrl.misses
            ctrl.replan(now=t, latency_s=self.cfg.latency_s)
            times = t + dt / per_step * np.arange(1, self.t_act * per_step + 1)
            dense = np.stack([ctrl.setpoint(u)[0] for u in times])
            slot.episode.late_plans += ctrl.misses - before  # counted when a late plan takes over
            chunks.append(dense[per_step - 1::per_step])
            paths.append(dense)
        return np.stack(chunks), (np.stack(paths) if self.per_step is not None else None)

    def _planned(self, active: list[_Slot]) -> tuple[np.ndarray, np.ndarray | None]:
        """One batched prediction of cfg.candidates chunks per active slot, the most coherent or the densest kept:
        (B, T, D) chunks at the control steps and, with control_hz, (B, T * per_step, D) setpoints."""
        n, per_step = self.cfg.candidates, self.per_step
        histories = [h for h in (_history(s) for s in active) for _ in range(n)]
        dt_out = None if per_step is None else self.view.dt / per_step
        out = self.agent.act_batch(histories, dt_out=dt_out, generator=self.generator)
        out = out.reshape(len(active), n, *out.shape[1:])
        steps = out if per_step is None else out[:, :, per_step - 1::per_step]
        key, keep = self.agent.spec.action_key, [0] * len(active)
        for i, slot in enumerate(active if n > 1 else []):
            normalised = self.agent.normalizer.normalize(key, steps[i].reshape(*steps.shape[1:3], -1))
            if self.cfg.densest > 1:
                keep[i] = densest(normalised)
            elif slot.plan is not None:
                keep[i] = most_coherent(normalised, slot.plan, self.t_act, self.cfg.coherence_decay)
            slot.plan = normalised[keep[i]]
        rows = np.arange(len(active))
        return steps[rows, keep], (None if per_step is None else out[rows, keep])

    def advance(self, active: list[_Slot]) -> None:
        """One batched prediction for the active slots (or one plan each through the controller), then t_act
        steps of each in its worker."""
        per_step, t_act = self.per_step, self.t_act
        if self.cfg.controller:
            chunks, paths = self._streamed(active)
        else:
            chunks, paths = self._planned(active)
        if self.on_chunk is not None:
            self.on_chunk(self.workers)
        pending = []
        for i, slot in enumerate(active):
            actions = chunks[i, :t_act]
            steps = None if paths is None else paths[i, : t_act * per_step].reshape(t_act, per_step, -1)
            slot.episode.chunks += 1
            pending.append((slot, actions, steps, slot.worker.send(("steps", actions, steps)),
                            time.monotonic() + self.cfg.timeout_s))
        for slot, actions, steps, reason, deadline in pending:
            reply = self.reply_or_fail(slot, reason, deadline)
            if reply is None:
                continue
            ended = _record(slot, reply[1], actions, steps, self.agent.spec, self.view, self.keep,
                            self.cfg.videos > 0)
            if slot.controller is not None:
                t = (slot.episode.steps - len(reply[1])) * self.view.dt
                for j, (obs, _, _, frame) in enumerate(reply[1]):
                    slot.controller.observe(self._observation(obs, frame), t + (j + 1) * self.view.dt)
            if ended or slot.episode.chunks >= self.max_chunks:
                self.finish(slot)


def _record(slot: _Slot, out: list, actions: np.ndarray, paths: np.ndarray | None, spec, view: TaskView,  # noqa: ANN001
            keep: int, videos: bool) -> bool:
    """Append the executed steps to the episode and the history; whether the episode ended."""
    ep = slot.episode
    for j, (obs, info, ended, frame) in enumerate(out):
        row = {**slot.obs, spec.action_key: actions[j]}
        for key, value in row.items():
            ep.rows.setdefault(key, []).append(np.asarray(value))
        ep.infos.append(info)
        if paths is not None:
            ep.stream.append(np.clip(paths[j], view.low, view.high))
        if frame is not None and videos:
            ep.frames.append(frame)
        slot.history[spec.action_key][-1] = np.asarray(actions[j], np.float64)
        for key, hist in slot.history.items():
            if key in spec.image_keys:
                hist.append(frame)
            elif key == spec.action_key:
                hist.append(np.full_like(hist[-1], np.nan))
            else:
                hist.append(np.asarray(obs[key], np.float64))
            del hist[:-keep]
        slot.obs = obs
        if ended:
            return True
    return False
