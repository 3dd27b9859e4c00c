"""Simulated tasks in MuJoCo, as gymnasium environments. Envs know nothing of policies.

`import mpdiff.envs` registers them: gymnasium.make("mpdiff/BimanualTissueManipulation-v0"), or
mpdiff.envs.make("btm"); likewise RopeThreading-v0 ("rt") and ObstacleAvoidance-v0 ("oa", the MPD authors'
obstacle-avoidance scene for their 74 human demonstrations).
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

ENVS = {
    "btm": ("mpdiff/BimanualTissueManipulation-v0", "mpdiff.envs.btm:BimanualTissueManipulationEnv", 150),
    "rt": ("mpdiff/RopeThreading-v0", "mpdiff.envs.rt:RopeThreadingEnv", 250),
    "oa": ("mpdiff/ObstacleAvoidance-v0", "mpdiff.envs.oa:ObstacleAvoidanceEnv", 150),
}

for _short, (_id, _entry, _steps) in ENVS.items():
    if _id not in gymnasium.registry:
        gymnasium.register(_id, entry_point=_entry, max_episode_steps=_steps)


def make(name: str, **kwargs) -> gymnasium.Env:
    """gymnasium.make for a short task name (btm), with its registered time limit."""
    if name not in ENVS:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(ENVS)}")
    return gymnasium.make(ENVS[name][0], **kwargs)
