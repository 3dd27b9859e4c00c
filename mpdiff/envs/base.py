"""Helpers shared by the MuJoCo tasks (composed into the envs, not inherited)."""

from __future__ import annotations

import mujoco
import numpy as np

# MuJoCo resets the state itself when positions, velocities or accelerations blow up, and counts a warning.
_INSTABILITY = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)


def instability_count(data: mujoco.MjData) -> int:
    """How many times this MjData has been reset by MuJoCo for an unstable state."""
    return int(sum(data.warning[w].number for w in _INSTABILITY))


def has_diverged(data: mujoco.MjData, count_before: int) -> bool:
    """True when the state is not finite or MuJoCo had to reset it since `instability_count` gave count_before."""
    finite = bool(np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all())
    return not finite or instability_count(data) > count_before
