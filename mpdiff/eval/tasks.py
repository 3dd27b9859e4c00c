"""What the metrics read from an episode of each task (design.md §4), the same for rollouts and demonstrations.

An episode is a dict of arrays with one row per control step k: the observation before action k, the action
commanded at step k, and extras (BTM: the tissue's node velocities). Rollouts record exactly the rows a
demonstration folder stores, so one function measures both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mpdiff.eval.metrics import rope_acceleration, tissue_acceleration


@dataclass(frozen=True)
class TaskView:
    """How to read one task's episodes. Raw units in, normalised commanded states out."""

    name: str
    dt: float  # control period, s
    low: np.ndarray  # (D,) action box, raw units: q is normalised to [-1, 1] with it
    high: np.ndarray
    state: Callable[[dict[str, np.ndarray]], np.ndarray]  # episode -> (K, D) commanded state after limits, raw
    tips: Callable[[dict[str, np.ndarray]], np.ndarray]  # episode -> (K, C) Cartesian tool-tip positions, mm
    tissue: Callable[[dict[str, np.ndarray], float], float] | None  # episode, dt -> tissue acceleration (mm/s^2)
    needs: tuple[str, ...]  # keys the motion metrics read (the tissue key included)
    tissue_key: str | None = None
    start: Callable[[dict[str, np.ndarray]], np.ndarray] | None = None  # obs -> (D,) commanded state at reset
    mode: Callable[[dict[str, np.ndarray]], int] | None = None  # episode -> pass mode (oa), -1 if incomplete

    def normalise(self, raw: np.ndarray) -> np.ndarray:
        """(..., D) raw actions or states -> [-1, 1] over the action box."""
        return 2.0 * (np.asarray(raw, np.float64) - self.low) / (self.high - self.low) - 1.0

    def commanded(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(D,) the commanded state of one observation, as an action (the action history before the first step)."""
        if self.start is not None:
            return np.asarray(self.start(obs), np.float64)
        return self.state({k: np.asarray(v)[None] for k, v in obs.items()})[0]


def _concat(*keys: str) -> Callable[[dict], np.ndarray]:
    return lambda ep: np.concatenate([np.asarray(ep[k], np.float64).reshape(len(ep[k]), -1) for k in keys], axis=1)


def _btm() -> TaskView:
    from mpdiff.envs.btm import PD_HIGH, PD_LOW

    return TaskView("btm", 0.1, np.tile(PD_LOW, 2), np.tile(PD_HIGH, 2),
                    state=_concat("left_pd_state", "right_pd_state"), tips=_concat("left_tip", "right_tip"),
                    tissue=lambda ep, dt: tissue_acceleration(ep["tissue_velocities"], dt),
                    needs=("left_pd_state", "right_pd_state", "left_tip", "right_tip", "tissue_velocities"),
                    tissue_key="tissue_velocities")


def _rt() -> TaskView:
    from mpdiff.envs.rt import PTSD_HIGH, PTSD_LOW

    points = lambda ep: np.asarray(ep["rope_tracking_points"], np.float64).reshape(len(ep["rope_tracking_points"]),  # noqa: E731
                                                                                  -1, 3)
    return TaskView("rt", 0.1, PTSD_LOW, PTSD_HIGH, state=_concat("gripper_tpsd_state"), tips=_concat("gripper_tip"),
                    tissue=lambda ep, dt: rope_acceleration(points(ep), dt),
                    needs=("gripper_tpsd_state", "gripper_tip", "rope_tracking_points"),
                    tissue_key="rope_tracking_points")


def _oa() -> TaskView:
    from mpdiff.envs.oa import CONTROL_DT, WORKSPACE_HIGH, WORKSPACE_LOW, classify_mode

    def state(ep: dict) -> np.ndarray:
        # No commanded-state observation: the commanded target of step k is the previous action, clipped to the
        # workspace as the env clips it (the first row: the measured start, where the arm rests).
        action = np.clip(np.asarray(ep["action"], np.float64), WORKSPACE_LOW, WORKSPACE_HIGH)
        first = np.asarray(ep["agent_pos"], np.float64)[:1]
        return np.concatenate([first, action[:-1]])[: len(ep["agent_pos"])]

    return TaskView("oa", CONTROL_DT, np.asarray(WORKSPACE_LOW, np.float64), np.asarray(WORKSPACE_HIGH, np.float64),
                    state=state, tips=lambda ep: 1000.0 * np.asarray(ep["agent_pos"], np.float64),
                    tissue=None, needs=("agent_pos", "action"), start=lambda obs: obs["agent_pos"],
                    mode=lambda ep: classify_mode(np.asarray(ep["agent_pos"], np.float64)))


VIEWS: dict[str, Callable[[], TaskView]] = {"btm": _btm, "rt": _rt, "oa": _oa}


def task_view(name: str) -> TaskView:
    """The metrics' view of task `name`. Raises ValueError for a task without one."""
    if name not in VIEWS:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(VIEWS)}")
    return VIEWS[name]()
