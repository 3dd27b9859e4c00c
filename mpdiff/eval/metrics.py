"""Episode metrics of design.md §4, one pure numpy function each, used unchanged on rollouts and on
demonstrations (reference-lapgym-tasks.md §6 for the paper's definitions).

q is the commanded instrument state after limits in normalised [-1, 1] units, concatenated over instruments,
(K, D) for an episode of K control steps; x the Cartesian tool-tip positions (K, 3 n) in mm; dt the control
period in s.
"""

from __future__ import annotations

import math

import numpy as np

MODES_OA = 24


def success_interval(successes: int, episodes: int, z: float = 1.959963984540054) -> tuple[float, float, float]:
    """Success rate and its 95 % Wilson score interval: (rate, low, high)."""
    if episodes < 1 or not 0 <= successes <= episodes:
        raise ValueError(f"need 0 <= successes <= episodes and episodes >= 1, got {successes}, {episodes}")
    p = successes / episodes
    denom = 1 + z**2 / episodes
    centre = (p + z**2 / (2 * episodes)) / denom
    half = z * math.sqrt(p * (1 - p) / episodes + z**2 / (4 * episodes**2)) / denom
    return p, max(0.0, centre - half), min(1.0, centre + half)


def path_length(x: np.ndarray) -> float:
    """Sum over k of |x(k) - x(k-1)|: x (K, C) positions (mm; C = 3 per tool, one joint norm). Returns mm."""
    x = np.asarray(x, np.float64)
    return float(np.linalg.norm(np.diff(x, axis=0), axis=1).sum()) if len(x) > 1 else 0.0


def instrument_acceleration(q: np.ndarray, dt: float) -> np.ndarray:
    """a(k) = (q(k) - 2 q(k-1) + q(k-2)) / dt^2 for k = 0 .. K-1, the state before the first step repeated
    (q(-1) = q(-2) = q(0)). q (K, D) normalised; returns (K, D) in normalised units / s^2."""
    q = np.asarray(q, np.float64)
    padded = np.concatenate([q[:1], q[:1], q])
    return (padded[2:] - 2 * padded[1:-1] + padded[:-2]) / dt**2


def instrument_energy(q: np.ndarray, dt: float) -> float:
    """Sum over k of |a(k)| (the paper's energy, not squared). q (K, D) normalised; normalised units / s^2."""
    return float(np.linalg.norm(instrument_acceleration(q, dt), axis=1).sum())


def instrument_jerk(q: np.ndarray, dt: float) -> float:
    """Mean over k = 1 .. K-1 of | |a(k)| - |a(k-1)| | / dt (the paper's jerk, of the acceleration's norm).
    Returns normalised units / s^3 (0 for K < 2)."""
    norms = np.linalg.norm(instrument_acceleration(q, dt), axis=1)
    return float(np.abs(np.diff(norms)).mean() / dt) if len(norms) > 1 else 0.0


def true_jerk(q: np.ndarray, dt: float) -> float:
    """Mean over k = 1 .. K-1 of |a(k) - a(k-1)| / dt, the norm of the jerk vector. Normalised units / s^3."""
    a = instrument_acceleration(q, dt)
    return float(np.linalg.norm(np.diff(a, axis=0), axis=1).mean() / dt) if len(a) > 1 else 0.0


def tissue_acceleration(node_velocities: np.ndarray, dt: float) -> float:
    """Mean over nodes and steps k = 1 .. K-1 of |v_i(k) - v_i(k-1)| / dt. node_velocities (K, N, 3), mm/s;
    returns mm/s^2 (0 for K < 2)."""
    v = np.asarray(node_velocities, np.float64)
    return float(np.linalg.norm(np.diff(v, axis=0), axis=-1).mean() / dt) if len(v) > 1 else 0.0


def rope_acceleration(points: np.ndarray, dt: float) -> float:
    """The rope's tissue acceleration from positions: mean over points and k of |p(k) - 2 p(k-1) + p(k-2)| / dt^2,
    the state before the first step repeated. points (K, N, 3) mm; returns mm/s^2."""
    p = np.asarray(points, np.float64)
    padded = np.concatenate([p[:1], p[:1], p])
    return float(np.linalg.norm(padded[2:] - 2 * padded[1:-1] + padded[:-2], axis=-1).mean() / dt**2)


def chunk_join_velocity_jump(q: np.ndarray, dt: float, t_act: int) -> float:
    """Mean |v(k) - v(k-1)| over the steps k that start a new executed chunk (k = t_act, 2 t_act, ...), with
    v(k) = (q(k) - q(k-1)) / dt. q (K, D) normalised; returns normalised units / s (0 without a join)."""
    q = np.asarray(q, np.float64)
    v = np.diff(q, axis=0) / dt  # v[j] is the velocity of step j + 1
    joins = [k for k in range(t_act, len(q)) if k % t_act == 0 and k >= 2]
    if not joins:
        return 0.0
    return float(np.mean([np.linalg.norm(v[k - 1] - v[k - 2]) for k in joins]))


def join_velocity_jump(vel_changes: np.ndarray) -> float:
    """Mean |v_after - v_before| over chunk joins given as the velocity changes themselves (J, D) normalised units
    per second (a controller's joins, from its plans' velocities at each switch time); 0 without a join."""
    vel_changes = np.asarray(vel_changes, np.float64)
    return float(np.linalg.norm(vel_changes, axis=-1).mean()) if len(vel_changes) else 0.0


def mode_entropy(modes: list[int], num_modes: int = MODES_OA) -> float:
    """Shannon entropy of the modes reached (e.g. of the successful episodes), divided by ln num_modes; 0 when
    empty. modes: integers in [0, num_modes)."""
    if not modes:
        return 0.0
    counts = np.bincount(np.asarray(modes, int), minlength=num_modes).astype(np.float64)
    p = counts[counts > 0] / counts.sum()
    return float(0.0 - (p * np.log(p)).sum() / math.log(num_modes))  # 0.0 - x: no -0.0 for one mode
