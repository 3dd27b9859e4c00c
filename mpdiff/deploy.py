"""Streaming setpoints from a trained agent: `Controller` plans the next chunk in the background and hands over
without a jump.

A robot's controller asks for a setpoint every millisecond while the policy needs tens of milliseconds per chunk.
`Controller.setpoint(t)` answers from the current plan; a planning thread (or the caller, with `replan(now)` on a
simulated clock) takes the latest observations (time t_o) and the commanded state then, asks the policy for the
chunk that starts there, and hands it over at the switch time t_s = now + the expected inference time, in time
with t_o: what the policy meant for t_o + k dt happens at t_o + k dt, as Diffusion Policy's real-robot runs drop
the actions that inference made past.

- MPD: the ProDMP starts at t_o; at t_s the ODE's homogeneous solutions take up the difference to the commanded
  (pos, vel) there, and decay, so position and velocity are continuous at every join while the weights and the
  goal keep their timing. A plan that arrives after t_s (a deadline miss, counted) is handed over the same way at
  the moment it arrives, so even a late plan joins without a jump.
- The baselines' chunks (actions at the control rate, action k due at t_o + (k + 1) dt) are interpolated linearly
  from the commanded position at the switch time through the actions still ahead; their velocity jumps at the
  joins, and `joins` measures by how much. With `ensemble_m` the overlapping chunks are averaged instead (ACT's
  temporal ensembling).

Times are seconds on the controller's clock; positions and velocities are the agent's raw action units (per
second for velocities). The plans and their joins live in a `Stream`; behind `mpdiff serve`, `PlanClient` keeps
a copy of the server's stream on the robot's side.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from mpdiff.agent import Agent


class Plan:
    """Setpoints of one chunk from its start time t0: `at(t)` -> (pos (D,), vel (D,)), held after its end."""

    t0: float
    late: bool = False  # arrived after its switch time (a deadline miss)
    seq: int = 0  # its number among a Controller's plans (1, 2, ...), for serving

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError


class HoldPlan(Plan):
    """Stay at `pos` (before the first chunk)."""

    def __init__(self, pos: np.ndarray, t0: float = 0.0) -> None:
        self.pos, self.t0 = np.asarray(pos, np.float64), t0

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.pos.copy(), np.zeros_like(self.pos)


class ProDMPPlan(Plan):
    """An MPD chunk: per DoF the ProDMP's coefficients z (D, N + 3) = [w_1 .. w_N, g, y0, v0] (normalised units,
    ProDMP.basis's layout) with time 0 at `origin`, followed from t0 on; decoded at any time through the ProDMP's
    `table` (exact at its 0.25 ms grid, within 1e-9 between); `offset` and `scale` map the ProDMP's normalised units
    to raw ones. `start` makes one from the policy's parameters and a raw start state."""

    def __init__(self, prodmp, z: np.ndarray, t0: float, origin: float, offset: np.ndarray,  # noqa: ANN001
                 scale: np.ndarray) -> None:
        self.prodmp, self.t0, self.origin = prodmp, t0, origin
        self.z = np.asarray(z, np.float64).reshape(prodmp.num_dof, -1)
        self.offset, self.scale = np.asarray(offset, np.float64), np.asarray(scale, np.float64)
        self.table = prodmp.table()
        self.horizon = 6 * prodmp.tau  # where the basis is defined; held beyond

    @classmethod
    def start(cls, prodmp, params: np.ndarray, t0: float, pos: np.ndarray, vel: np.ndarray,  # noqa: ANN001
              offset: np.ndarray, scale: np.ndarray) -> ProDMPPlan:
        """The ProDMP of parameters (P,) (normalised) started at t0 from the raw (pos, vel)."""
        offset, scale = np.asarray(offset, np.float64), np.asarray(scale, np.float64)
        z = np.concatenate([np.asarray(params, np.float64).reshape(prodmp.num_dof, -1),
                            ((np.asarray(pos, np.float64) - offset) / scale)[:, None],
                            (np.asarray(vel, np.float64) / scale)[:, None]], axis=1)
        return cls(prodmp, z, t0, t0, offset, scale)

    def handed_over(self, t: float, pos: np.ndarray, vel: np.ndarray) -> ProDMPPlan:
        """This plan followed from t on, through the raw (pos, vel) at t: the ODE's homogeneous solutions take up
        the difference, which then decays, while the forced response (weights, goal) keeps its time from the
        origin, the observation the policy planned from. Beyond 2 tau after the origin, where that difference
        would need ill-conditioned amounts of them, the same parameters start afresh at t (origin t)."""
        s = t - self.origin
        if s > 2 * self.prodmp.tau:
            n = self.prodmp.num_basis + 1
            z = self.z.copy()
            z[:, n], z[:, n + 1] = (pos - self.offset) / self.scale, vel / self.scale
            return ProDMPPlan(self.prodmp, z, t, t, self.offset, self.scale)
        pos_basis, vel_basis = self.table.at(max(s, 0.0))
        h = self.prodmp.homogeneous()  # (2, N + 3)
        m = np.array([[h[0] @ pos_basis, h[1] @ pos_basis], [h[0] @ vel_basis, h[1] @ vel_basis]])
        gap = np.stack([(pos - self.offset) / self.scale - self.z @ pos_basis, vel / self.scale - self.z @ vel_basis])
        ab = np.linalg.solve(m, gap)  # (2, D): the homogeneous solutions' amounts per DoF
        return ProDMPPlan(self.prodmp, self.z + ab.T @ h, t, self.origin, self.offset, self.scale)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        s = min(max(t - self.origin, 0.0), self.horizon)
        pos_basis, vel_basis = self.table.at(s)
        vel = self.z @ vel_basis if t - self.origin < self.horizon else np.zeros(len(self.z))
        return self.z @ pos_basis * self.scale + self.offset, vel * self.scale


class LinearPlan(Plan):
    """A baseline's chunk (K, D) raw: action k is due at origin + (k + 1) dt (origin: the observation it was
    planned from; default t0). From t0 on, straight lines from `pos` through the actions still due at least half a
    step later (the earlier ones are past: the policy took that long), held at the last."""

    def __init__(self, chunk: np.ndarray, t0: float, dt: float, pos: np.ndarray,
                 origin: float | None = None) -> None:
        self.chunk, self.t0, self.dt = np.asarray(chunk, np.float64), t0, dt
        self.origin = t0 if origin is None else origin
        due = self.origin + dt * np.arange(1, len(self.chunk) + 1)
        ahead = due >= t0 + 0.5 * dt
        if not ahead.any():  # planned longer ago than the chunk lasts: go to its last action in one step
            ahead[-1], due[-1] = True, t0 + dt
        self.times = np.concatenate([[t0], due[ahead]])
        self.knots = np.concatenate([np.asarray(pos, np.float64)[None], self.chunk[ahead]])
        self.end = self.times[-1]

    def handed_over(self, t: float, pos: np.ndarray, vel: np.ndarray | None = None) -> LinearPlan:
        """The same chunk followed from t on, from the commanded `pos` there."""
        return LinearPlan(self.chunk, t, self.dt, pos, self.origin)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if t >= self.end:
            return self.knots[-1].copy(), np.zeros(self.knots.shape[1])
        k = max(int(np.searchsorted(self.times, t, side="right")) - 1, 0)
        span = self.times[k + 1] - self.times[k]
        slope = (self.knots[k + 1] - self.knots[k]) / span
        return self.knots[k] + min(max(t - self.times[k], 0.0), span) * slope, slope


class EnsemblePlan(Plan):
    """ACT's temporal ensembling (Zhao et al. 2023) of the baselines' chunks: at each time the average of the
    chunks that still cover it, weighted exp(-m i) with i = 0 for the oldest; after them, the newest."""

    def __init__(self, plans: list[LinearPlan], m: float) -> None:
        self.plans, self.m, self.t0 = plans, m, plans[-1].t0

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        covering = [p for p in self.plans if t <= p.end] or self.plans[-1:]
        weights = np.exp(-self.m * np.arange(len(covering)))
        parts = [p.at(t) for p in covering]
        pos = sum(w * p for w, (p, _) in zip(weights, parts, strict=True)) / weights.sum()
        vel = sum(w * v for w, (_, v) in zip(weights, parts, strict=True)) / weights.sum()
        return pos, vel


@dataclass
class Join:
    """A hand-over from one plan to the next: the switch time and the jumps there (raw units, per second)."""

    t: float
    pos_jump: float  # max over DoF of |new pos - old pos| at t
    vel_change: np.ndarray  # (D,) new vel - old vel at t
    late: bool  # the plan arrived after its switch time (a deadline miss)

    @property
    def vel_jump(self) -> float:
        """max over DoF of |new vel - old vel| at t."""
        return float(np.abs(self.vel_change).max())


class Stream:
    """The setpoints of a sequence of plans: the current plan, the plans waiting for their start times (in order),
    and the joins between them. `Controller` keeps one under its lock; `mpdiff.deploy.PlanClient` keeps a copy fed
    with the server's plans, so both decode the same stream."""

    def __init__(self, start_pos: np.ndarray, ensemble_m: float | None = None) -> None:
        self.plan: Plan = HoldPlan(start_pos)
        self.pending: list[Plan] = []
        self.ensemble_m = ensemble_m  # the baselines: temporal ensembling with this m (ACT: 0.01); None: off
        self.misses, self.joins = 0, []

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The commanded (pos, vel) at t, switching to each waiting plan whose start time has come."""
        while self.pending and t >= self.pending[0].t0:
            self._switch(self.pending.pop(0))
        return self.plan.at(t)

    def add(self, plan: Plan) -> None:
        """Queue a plan. One still waiting (a late one, on a slow machine) takes over first: the Controller's
        expected latency is the largest measured, so a new plan never starts before it; one that would is dropped,
        never joined."""
        self.pending = [p for p in self.pending if p.t0 < plan.t0] + [plan]

    def state_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The (pos, vel) that `at(t)` will command, the waiting plans that start by then taken over, without
        switching to them now."""
        plan = self.plan
        for waiting in self.pending:
            if waiting.t0 > t:
                break
            plan = self._following(plan, waiting)
        return plan.at(t)

    def _following(self, current: Plan, plan: Plan) -> Plan:
        """What the stream follows once `plan` takes over from `current`: the plan, or with ensembling the
        average of the chunks that still cover its start."""
        if self.ensemble_m is None or not isinstance(plan, LinearPlan):
            return plan
        members = current.plans if isinstance(current, EnsemblePlan) else \
            [current] if isinstance(current, LinearPlan) else []
        ensemble = EnsemblePlan([p for p in members if p.end > plan.t0] + [plan], self.ensemble_m)
        ensemble.late = plan.late
        return ensemble

    def _switch(self, plan: Plan) -> None:
        plan = self._following(self.plan, plan)
        old_pos, old_vel = self.plan.at(plan.t0)
        new_pos, new_vel = plan.at(plan.t0)
        self.joins.append(Join(plan.t0, float(np.abs(new_pos - old_pos).max()), new_vel - old_vel, plan.late))
        self.misses += plan.late
        self.plan = plan


class Controller:
    """Setpoints at any rate from an agent, re-planned every `replan_every_s` (default: t_act control steps).

    `observe(obs)` once per control step (dt of the task) with the task's observation dict; `setpoint(t)` at the
    controller's rate; `start()` runs the planning thread (stop with `stop()`), or call `replan(now)` yourself
    on a simulated clock. Thread-safe. `misses` counts plans that arrived after their switch time."""

    def __init__(self, agent: Agent, start_pos: np.ndarray, *, rate_hz: float = 1000.0,
                 replan_every_s: float | None = None, latency_s: float = 0.0,
                 clock: Callable[[], float] = time.monotonic, seed: int = 0, ensemble_m: float | None = None) -> None:
        c = agent.policy.config
        self.agent, self.rate_hz, self.clock = agent, rate_hz, clock
        self.replan_every_s = replan_every_s if replan_every_s is not None else c.t_act * c.dt
        self.lock = threading.Lock()
        self.stream = Stream(start_pos, ensemble_m)
        self.recent: list[Plan] = []  # the last plans queued, each with its number `seq` (1, 2, ...) for serving
        self.rows: list[dict[str, np.ndarray]] = []  # observations, oldest first, with the commanded action
        self.observed = (0.0, np.asarray(start_pos, np.float64), np.zeros(len(start_pos)))  # see observe()
        self.latency_s = latency_s  # expected inference time: the given one, then the largest measured
        if hasattr(agent.policy, "prodmp"):  # the setpoints' basis table, built here rather than in the first tick
            agent.policy.prodmp.table()
        self.generator = torch.Generator(device=agent.device).manual_seed(seed)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # -- the control loop's side ----------------------------------------------------------------------------------

    def setpoint(self, t: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The commanded (pos, vel) at time t (default: now), switching to a waiting plan once its time comes."""
        t = self.clock() if t is None else t
        with self.lock:
            return self.stream.at(t)

    @property
    def joins(self) -> list[Join]:
        return self.stream.joins

    @property
    def misses(self) -> int:
        """Plans that arrived after their switch time."""
        return self.stream.misses

    def plans_after(self, seq: int) -> list[Plan]:
        """The recent plans numbered above `seq`, oldest first (what a `PlanClient` has not seen yet)."""
        with self.lock:
            return [p for p in self.recent if p.seq > seq]

    def observe(self, obs: dict[str, np.ndarray], t: float | None = None) -> None:
        """Record the observation of the control step at time t (default: now); the previous step's commanded
        action is the setpoint at t. Raises ValueError for a camera frame of another size than the earlier ones."""
        t = self.clock() if t is None else t
        pos, vel = self.setpoint(t)
        key = self.agent.spec.action_key
        with self.lock:
            self.observed = (t, pos, vel)  # the latest observation's time and the commanded state then
            for camera in self.agent.spec.image_keys:  # the planner stacks a camera's frames over the history
                if self.rows and np.shape(obs[camera]) != self.rows[-1][camera].shape:
                    raise ValueError(f"{camera}: a frame of shape {list(np.shape(obs[camera]))}, but the earlier "
                                     f"frames were {list(self.rows[-1][camera].shape)}")
            if self.rows:
                self.rows[-1][key] = pos
            self.rows.append({**{k: np.asarray(v) for k, v in obs.items()}, key: np.full_like(pos, np.nan)})
            if len(self.rows) == 1:  # the history starts at rest: t_obs copies, as the rollouts' resets
                self.rows = [dict(self.rows[0], **{key: pos}) for _ in range(self.agent.t_obs)] + self.rows
            del self.rows[: -(self.agent.t_obs + 1)]

    # -- planning ---------------------------------------------------------------------------------------------------

    def replan(self, now: float | None = None, latency_s: float | None = None) -> None:
        """Plan the next chunk from the latest observations. On a simulated clock pass `now` and the inference
        time to simulate (`latency_s`; None: the policy call's real duration); otherwise the clock is read
        before and after the policy call."""
        with self.lock:
            if len(self.rows) < self.agent.t_obs + 1:
                return
            history = {k: np.stack([r[k] for r in self.rows]) for k in self.rows[0]}
            t_obs, obs_pos, obs_vel = self.observed
        start = self.clock() if now is None else now
        t_switch = start + self.latency_s
        began = time.perf_counter()
        plan = self._plan(history, obs_pos, obs_vel, t_obs)
        if latency_s is None and now is not None:
            latency_s = time.perf_counter() - began
        done = start + latency_s if latency_s is not None else self.clock()
        self.latency_s = max(self.latency_s, done - start)
        with self.lock:
            late = done > t_switch
            t_over = done if late else t_switch  # a late plan takes over where it arrives
            plan = plan.handed_over(t_over, *self.stream.state_at(t_over))
            plan.late = late
            plan.seq = self.recent[-1].seq + 1 if self.recent else 1
            self.stream.add(plan)
            self.recent = [*self.recent[-15:], plan]

    def _plan(self, history: dict[str, np.ndarray], pos: np.ndarray, vel: np.ndarray, t0: float) -> Plan:
        """The policy's chunk for the observation at t0, started there from the commanded (pos, vel) then."""
        agent, key = self.agent, self.agent.spec.action_key
        obs, _, _, images = agent.inputs([history])
        norm = agent.normalizer
        dev = agent.device
        init_pos = torch.as_tensor(norm.normalize(key, pos[None]), dtype=torch.float32, device=dev)
        init_vel = torch.as_tensor((vel / norm.scale[key])[None], dtype=torch.float32, device=dev)
        if hasattr(agent.policy, "predict_params"):
            params = agent.policy.predict_params(obs, init_pos, init_vel, images=images, generator=self.generator)
            return ProDMPPlan.start(agent.policy.prodmp, params[0].double().cpu().numpy(), t0, pos, vel,
                              norm.offset[key], norm.scale[key])
        chunk = agent.policy.predict(obs, init_pos, init_vel, images=images, generator=self.generator)
        raw = norm.denormalize(key, chunk[0].double().cpu().numpy())
        return LinearPlan(raw, t0, agent.policy.config.dt, pos)

    # -- the planning thread ----------------------------------------------------------------------------------------

    def start(self) -> None:
        """Plan every replan_every_s in a background thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="mpdiff-planner", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _loop(self) -> None:
        next_t = self.clock()
        while not self._stop.is_set():
            self.replan()
            next_t += self.replan_every_s
            self._stop.wait(max(0.0, next_t - self.clock()))


from mpdiff.serve import Client, PlanClient, Server  # noqa: E402  (the socket side; pyzmq is imported on use)

__all__ = ["Client", "Controller", "EnsemblePlan", "HoldPlan", "Join", "LinearPlan", "Plan", "PlanClient", "ProDMPPlan",
           "Server", "Stream"]
