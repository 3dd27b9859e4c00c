"""Simulated tasks in MuJoCo, as gymnasium environments. Envs know nothing of policies.

`import mpdiff.envs` registers every task of the registry (`TASKS`, from `mpdiff.tasks`):
gymnasium.make("mpdiff/BimanualTissueManipulation-v0"), or mpdiff.envs.make("btm"); likewise RopeThreading-v0
("rt") and ObstacleAvoidance-v0 ("oa", the MPD authors' obstacle-avoidance scene for their 74 human
demonstrations).
"""

from __future__ import annotations

import os


def _headless_backend() -> str:
    """EGL where its library is present (Mesa's llvmpipe renders on plain CPU machines), else OSMesa."""
    import ctypes.util

    return "egl" if ctypes.util.find_library("EGL") else "osmesa"


# Offscreen rendering needs a headless OpenGL backend, chosen before mujoco is first imported. A value set by the
# user wins.
os.environ.setdefault("MUJOCO_GL", _headless_backend())

import gymnasium  # noqa: E402

from mpdiff.tasks import TASKS, Task, get_task  # noqa: E402

__all__ = ["TASKS", "Task", "make"]

for _task in TASKS.values():
    if _task.env_id not in gymnasium.registry:
        gymnasium.register(_task.env_id, entry_point=_task.entry_point, max_episode_steps=_task.max_steps)


def make(name: str, **kwargs) -> gymnasium.Env:
    """gymnasium.make for a short task name (btm), with its registered time limit."""
    return gymnasium.make(get_task(name).env_id, **kwargs)
