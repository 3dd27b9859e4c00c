"""What the MuJoCo tasks share: a base env with the high-rate path, rendering and closing, and helpers."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium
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


CAMERA_SIZE = 256  # pixels of the task camera's square frames (the authors' image size before their crop)


class Offscreen:
    """A square offscreen renderer without shadows, created on the first frame (never in the constructor)."""

    def __init__(self, model: mujoco.MjModel, camera: str, size: int = CAMERA_SIZE) -> None:
        self.model, self.camera, self.size = model, camera, size
        self._renderer: mujoco.Renderer | None = None

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """(size, size, 3) uint8 frame of `camera`."""
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.size, self.size)
            self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._renderer.update_scene(data, camera=self.camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def check_render_mode(render_mode: str | None) -> None:
    """The tasks render offscreen only."""
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")


def advance(model: mujoco.MjModel, data: mujoco.MjData, substeps: int, interpolate: bool,
            set_targets: Callable[[float], None]) -> bool:
    """One control period: `substeps` physics steps, calling set_targets(w) before each with w rising linearly to
    1 (interpolate) or w = 1 throughout (the target jumps at the first substep). Returns whether it diverged."""
    unstable_before = instability_count(data)
    for k in range(1, substeps + 1):
        set_targets(k / substeps if interpolate else 1.0)
        mujoco.mj_step(model, data)
    return has_diverged(data, unstable_before)


class TaskEnv(gymnasium.Env):
    """The part every MuJoCo task env has in common. A subclass sets `self.data` (its MjData), `self._offscreen`
    (an Offscreen of its model), `self.render_mode` and `self._path = None` in its constructor, and reads
    `self._path` (then clears it) in `step`."""

    data: mujoco.MjData
    _offscreen: Offscreen
    _path: np.ndarray | None

    def set_path(self, setpoints: np.ndarray) -> None:
        """Make the next `step` follow a high-rate stream: setpoints (M, action_dim) raw actions equally spaced
        over the control period, the last one due at its end (it should equal the step's action, which wins)."""
        self._path = check_path(setpoints, self.action_space)

    def render(self) -> np.ndarray | None:
        """A (256, 256, 3) uint8 frame of the task camera in "rgb_array" mode, else None."""
        return self._offscreen.render(self.data) if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self._offscreen.close()


def check_path(setpoints: np.ndarray, space: gymnasium.spaces.Box) -> np.ndarray:
    """Validated setpoints for the next control period: (M, D) finite raw actions, clipped to the action box.
    Raises ValueError for a wrong shape or a non-finite value."""
    path = np.asarray(setpoints, dtype=np.float64)
    if path.ndim != 2 or path.shape[1:] != space.shape or len(path) < 1:
        raise ValueError(f"setpoints must have shape (M, {space.shape[0]}), got {path.shape}")
    if not np.isfinite(path).all():
        raise ValueError("setpoints must be finite")
    return np.clip(path, space.low, space.high)


def point_on_path(start: np.ndarray, end: np.ndarray, path: np.ndarray | None, w: float) -> np.ndarray:
    """The commanded state at the fraction w in (0, 1] of a control period.

    Without a path it moves linearly from start to end. With a path (M, D) of setpoints (a high-rate stream, as a
    real controller would receive; setpoint j due at w = (j + 1) / M) it is piecewise linear through start, the
    setpoints and end, which replaces the last setpoint (so the control step's limits still hold at w = 1)."""
    if path is None:
        return start + w * (end - start)
    nodes = np.vstack([start, path[:-1], end])
    s = np.linspace(0.0, 1.0, len(nodes))
    return np.array([np.interp(w, s, nodes[:, d]) for d in range(nodes.shape[1])])
