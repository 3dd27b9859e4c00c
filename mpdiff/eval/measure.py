"""Episode -> metrics (design.md §4), and the summaries of many episodes: the same code for rollouts and for
demonstration folders, so that a policy's motion can be divided by its demonstrations'.
"""

from __future__ import annotations

import math

import numpy as np

from mpdiff.eval.metrics import (
    chunk_join_velocity_jump,
    instrument_acceleration,
    instrument_energy,
    instrument_jerk,
    join_velocity_jump,
    path_length,
    true_jerk,
)
from mpdiff.tasks import TaskView

# Motion metrics that are also reported relative to the demonstrations (the paper's bar chart and more).
MOTION = ("episode_length", "path_length", "instrument_acceleration", "instrument_energy", "instrument_jerk",
          "true_jerk", "tissue_acceleration")
HIGH_RATE = ("hr_instrument_acceleration", "hr_instrument_energy", "hr_instrument_jerk", "hr_true_jerk",
             "hr_chunk_join_velocity_jump")


def motion_metrics(q: np.ndarray, dt: float, prefix: str = "") -> dict[str, float]:
    """Acceleration (mean norm), energy, jerk and true jerk of normalised commanded states q (K, D) at period dt."""
    return {f"{prefix}instrument_acceleration": float(np.linalg.norm(instrument_acceleration(q, dt), axis=1).mean()),
            f"{prefix}instrument_energy": instrument_energy(q, dt), f"{prefix}instrument_jerk": instrument_jerk(q, dt),
            f"{prefix}true_jerk": true_jerk(q, dt)}


def episode_metrics(episode: dict[str, np.ndarray], view: TaskView, t_act: int | None = None,
                    join_vel_changes: np.ndarray | None = None) -> dict[str, float]:
    """The motion metrics of one episode (rows = control steps), at the control rate. With t_act, also the
    chunk-join velocity jump at every t_act-th step, measured on the steps, or with join_vel_changes (J, D) raw
    units per second (a controller's joins: the plans' velocity changes at its switch times) from those. The
    tissue metric only when the episode holds the task's tissue key."""
    q = view.normalise(view.state(episode))
    out = {"episode_length": float(len(q)), "path_length": path_length(view.tips(episode)),
           **motion_metrics(q, view.dt)}
    if view.tissue is not None and view.tissue_key in episode:
        out["tissue_acceleration"] = view.tissue(episode, view.dt)
    if join_vel_changes is not None:
        out["chunk_join_velocity_jump"] = join_velocity_jump(view.normalise_velocity(join_vel_changes))
    elif t_act is not None:  # row 0 is the state before the first action: q[1:][k] is the result of action k
        out["chunk_join_velocity_jump"] = chunk_join_velocity_jump(q[1:], view.dt, t_act)
    return out


def stream_metrics(stream: np.ndarray, view: TaskView, rate_hz: float, join_every: int | None = None,
                   join_vel_changes: np.ndarray | None = None) -> dict[str, float]:
    """Motion metrics of a high-rate setpoint stream (S, D) raw units at rate_hz, prefixed hr_. The stream starts
    with the state before the first setpoint; with join_every (setpoints per executed chunk), also the chunk-join
    velocity jump on the stream, or with join_vel_changes as `episode_metrics`' (a controller's joins happen
    between the stream's samples, where differences of samples would mix the jump with the acceleration)."""
    q = view.normalise(stream)
    out = motion_metrics(q, 1.0 / rate_hz, prefix="hr_")
    if join_vel_changes is not None:
        out["hr_chunk_join_velocity_jump"] = join_velocity_jump(view.normalise_velocity(join_vel_changes))
    elif join_every is not None:
        out["hr_chunk_join_velocity_jump"] = chunk_join_velocity_jump(q[1:], 1.0 / rate_hz, join_every)
    return out


def linear_stream(states: np.ndarray, per_step: int) -> np.ndarray:
    """What a controller receives when the control-rate states (K, D) are interpolated linearly at per_step
    setpoints per step (the demonstrations' and the envs' own execution): ((K - 1) per_step + 1, D)."""
    states = np.asarray(states, np.float64)
    s = np.arange((len(states) - 1) * per_step + 1) / per_step
    return np.stack([np.interp(s, np.arange(len(states)), states[:, d]) for d in range(states.shape[1])], axis=1)


def demo_record(episode: dict[str, np.ndarray], view: TaskView, t_act: int | None = None,
                per_step: int | None = None) -> dict[str, float]:
    """The metrics of a demonstration: `episode_metrics`, and with per_step those of its linearly interpolated
    stream at per_step setpoints per control step (what the env executes for it)."""
    record = episode_metrics(episode, view, t_act)
    if per_step is not None:
        record |= stream_metrics(linear_stream(view.state(episode), per_step), view, per_step / view.dt,
                                 None if t_act is None else t_act * per_step)
    return record


def summarise(records: list[dict[str, float]]) -> dict[str, float | None]:
    """Mean over episodes of every metric any record holds (records lacking it, or nan, are left out)."""
    keys = sorted({k for r in records for k in r})
    out: dict[str, float | None] = {}
    for k in keys:
        values = [r[k] for r in records if r.get(k) is not None and not math.isnan(r[k])]
        out[k] = float(np.mean(values)) if values else None
    return out


def relative_to(summary: dict[str, float | None], demos: dict[str, float | None]) -> dict[str, float | None]:
    """Each motion metric (control rate and high rate) divided by the demonstrations' (None where either lacks
    it or the demonstrations' value is 0)."""
    out = {}
    for k in (*MOTION, "chunk_join_velocity_jump", *HIGH_RATE):
        value, ref = summary.get(k), demos.get(k)
        out[k] = value / ref if value is not None and ref else None
    return out
