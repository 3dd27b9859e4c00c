"""The task registry: one frozen record per simulated task, the single home of its facts.

`TASKS["btm"]` holds the short name, the gymnasium id and entry point, the time limit (`max_steps`) and control
period (`dt`), the dataset description that `mpdiff demos` writes (and that `--task` supplies for data without a
dataset.yaml), the scripted expert, the info keys and extras that evaluation records, and how the metrics read an
episode (`Task.view()`, a `TaskView`). Gymnasium registration (`mpdiff.envs`), `mpdiff demos`, the evaluation
workers and metrics and every `--task` choice of the command line are derived from it.

Adding a task: the env module, its expert, one entry below and their tests.

This module imports only numpy: env modules read their `dt` from it, and it reaches them lazily by name.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np


@dataclass(frozen=True)
class TaskView:
    """How the metrics (design.md §4) read one task's episodes, the same for rollouts and demonstrations.

    An episode is a dict of arrays with one row per control step k: the observation before action k, the action
    commanded at step k, and the task's extras. Raw units in, normalised commanded states out."""

    name: str
    dt: float  # control period, s
    low: np.ndarray  # (D,) action box, raw units: q is normalised to [-1, 1] with it
    high: np.ndarray
    state: Callable[[dict[str, np.ndarray]], np.ndarray]  # episode -> (K, D) commanded state after limits, raw
    tips: Callable[[dict[str, np.ndarray]], np.ndarray]  # episode -> (K, C) Cartesian tool-tip positions, mm
    tissue: Callable[[dict[str, np.ndarray], float], float] | None  # episode, dt -> tissue acceleration (mm/s^2)
    needs: tuple[str, ...]  # keys the motion metrics read (the tissue key included)
    results: Callable[[list[dict]], dict]  # the per-step infos of an episode -> its task-specific numbers
    tissue_key: str | None = None
    start: Callable[[dict[str, np.ndarray]], np.ndarray] | None = None  # obs -> (D,) commanded state at reset
    mode: Callable[[dict[str, np.ndarray]], int] | None = None  # episode -> pass mode (oa), -1 if incomplete

    def normalise(self, raw: np.ndarray) -> np.ndarray:
        """(..., D) raw actions or states -> [-1, 1] over the action box."""
        return 2.0 * (np.asarray(raw, np.float64) - self.low) / (self.high - self.low) - 1.0

    def normalise_velocity(self, raw: np.ndarray) -> np.ndarray:
        """(..., D) raw velocities (or differences) -> the units of `normalise`."""
        return 2.0 * np.asarray(raw, np.float64) / (self.high - self.low)

    def commanded(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """(D,) the commanded state of one observation, as an action (the action history before the first step)."""
        if self.start is not None:
            return np.asarray(self.start(obs), np.float64)
        return self.state({k: np.asarray(v)[None] for k, v in obs.items()})[0]


@dataclass(frozen=True)
class Task:
    """One simulated task. Entry points are "module:attribute" strings, imported on use."""

    name: str  # short name: the command line's --task
    env_id: str  # gymnasium id
    entry_point: str  # the env class
    max_steps: int  # time limit, control steps
    dt: float  # control period, s
    dataset: dict[str, Any]  # DatasetSpec fields of this task's data, dt excepted
    view_factory: Callable[[Task], TaskView]  # builds the metrics' view (imports the env's constants)
    info_keys: tuple[str, ...] = ("is_success",)  # info entries an evaluation records per step
    extras: Callable[[Any], dict[str, np.ndarray]] | None = None  # env -> arrays stored beside an observation
    expert: str | None = None  # the scripted demonstrator's class, None when the task has none
    settle_steps: int = 0  # expert steps recorded after the first success
    action_aliases: dict[str, tuple[int, int]] = field(default_factory=dict)  # name -> action[a:b], stored too
    paper_demos: int | None = None  # demonstrations the paper trained on (Table I); None: all there are

    def dataset_spec(self) -> dict[str, Any]:
        """The DatasetSpec fields of this task's data (what `mpdiff demos` writes to dataset.yaml)."""
        return {"dt": self.dt, **self.dataset}

    def view(self) -> TaskView:
        return self.view_factory(self)

    def env_class(self) -> type:
        return _load(self.entry_point)

    def expert_class(self) -> type:
        if self.expert is None:
            raise ValueError(f"task {self.name!r} has no scripted demonstrator")
        return _load(self.expert)


def _load(entry: str) -> Any:
    module, attribute = entry.split(":")
    return getattr(importlib.import_module(module), attribute)


def _concat(*keys: str) -> Callable[[dict], np.ndarray]:
    return lambda ep: np.concatenate([np.asarray(ep[k], np.float64).reshape(len(ep[k]), -1) for k in keys], axis=1)


# -- bimanual tissue manipulation ---------------------------------------------------------------------------------


def _btm_view(task: Task) -> TaskView:
    from mpdiff.envs.btm import PD_HIGH, PD_LOW
    from mpdiff.eval.metrics import tissue_acceleration

    def results(infos: list[dict]) -> dict:  # the worse marker's distance to its target
        worst = [float(np.max(i["distances_mm"])) for i in infos]
        return {"final_distance_mm": worst[-1], "closest_distance_mm": min(worst)} if worst else {}

    return TaskView(task.name, task.dt, np.tile(PD_LOW, 2), np.tile(PD_HIGH, 2),
                    state=_concat("left_pd_state", "right_pd_state"), tips=_concat("left_tip", "right_tip"),
                    tissue=lambda ep, dt: tissue_acceleration(ep["tissue_velocities"], dt),
                    needs=("left_pd_state", "right_pd_state", "left_tip", "right_tip", "tissue_velocities"),
                    results=results, tissue_key="tissue_velocities")


BTM = Task(
    name="btm", env_id="mpdiff/BimanualTissueManipulation-v0",
    entry_point="mpdiff.envs.btm:BimanualTissueManipulationEnv", max_steps=150, dt=0.1,
    # pad_start t_obs - 1 and pad_end t_pred - 1 (for the default t_obs 3, t_pred 12), as Diffusion Policy's
    # sampler pads: a rollout starts with t_obs copies of the first observation, and without the end padding the
    # last 11 states of every demonstration are never a window's current state (docs/experiments/learning.md).
    dataset={"obs_keys": ["left_pd_state", "right_pd_state", "left_pd_velocity", "right_pd_velocity",
                          "target_positions_in_image", "marker_positions_in_image"],
             "action_key": "action",
             "velocities": {"left_pd_velocity": "left_pd_state", "right_pd_velocity": "right_pd_state"},
             "normalization": "minmax", "pad_start": 2, "pad_end": 11, "val_fraction": 0.1},
    view_factory=_btm_view,
    info_keys=("is_success", "diverged", "distances_mm"),
    extras=lambda env: {"tissue_velocities": env.unwrapped.node_velocities()},
    expert="mpdiff.envs.experts.btm:BTMExpert",
    # the 3 mm test ends an episode the moment it passes: a demonstration ending there teaches a policy to stop
    # on the threshold, so the expert keeps converging a little longer
    settle_steps=5,
    action_aliases={"left_pd_state_action": (0, 2), "right_pd_state_action": (2, 4)},
    paper_demos=150,
)


# -- rope threading -----------------------------------------------------------------------------------------------


def _rt_view(task: Task) -> TaskView:
    from mpdiff.envs.rt import PTSD_HIGH, PTSD_LOW
    from mpdiff.eval.metrics import rope_acceleration

    def points(ep: dict) -> np.ndarray:  # (K, 16, 3) mm
        return np.asarray(ep["rope_tracking_points"], np.float64).reshape(len(ep["rope_tracking_points"]), -1, 3)

    def results(infos: list[dict]) -> dict:  # rope tip to the eyelet
        tips = [float(i["tip_distance_mm"]) for i in infos]
        return {"final_tip_distance_mm": tips[-1], "closest_tip_distance_mm": min(tips)} if tips else {}

    return TaskView(task.name, task.dt, PTSD_LOW, PTSD_HIGH, state=_concat("gripper_tpsd_state"),
                    tips=_concat("gripper_tip"), tissue=lambda ep, dt: rope_acceleration(points(ep), dt),
                    needs=("gripper_tpsd_state", "gripper_tip", "rope_tracking_points"), results=results,
                    tissue_key="rope_tracking_points")


RT = Task(
    name="rt", env_id="mpdiff/RopeThreading-v0", entry_point="mpdiff.envs.rt:RopeThreadingEnv", max_steps=250,
    dt=0.1,
    dataset={"obs_keys": ["gripper_tpsd_state", "gripper_tpsd_velocity", "eyelet_center_pose",
                          "rope_tracking_points_normalized"],
             "action_key": "action", "velocities": {"gripper_tpsd_velocity": "gripper_tpsd_state"},
             "normalization": "minmax", "pad_start": 2, "pad_end": 11, "val_fraction": 0.1},
    view_factory=_rt_view,
    info_keys=("is_success", "diverged", "tip_distance_mm"),
    expert="mpdiff.envs.experts.rt:RTExpert",
    settle_steps=5,  # the expert pushes on after the rope first passes, as for BTM
    action_aliases={"gripper_tpsd_state_action": (0, 4)},
    paper_demos=200,
)

# the same task with a 7.7 mm ring instead of the reference's 5.7 mm (the first version's was nominally 7.7 mm
# and measured 7.5; mpdiff/envs/rt.py)
RT_WIDE = replace(RT, name="rt_wide", env_id="mpdiff/RopeThreadingWide-v0",
                  entry_point="mpdiff.envs.rt:RopeThreadingWideEnv")


# -- grasp lift touch -----------------------------------------------------------------------------------------------


def _glt_view(task: Task) -> TaskView:
    from mpdiff.envs.glt import CAUTER_HIGH, CAUTER_LOW, GRIPPER_HIGH, GRIPPER_LOW
    from mpdiff.eval.metrics import tissue_acceleration

    def results(infos: list[dict]) -> dict:  # the phase reached and the hook's distance to the target
        distances = [float(i["target_distance_mm"]) for i in infos]
        return {"final_phase": int(infos[-1]["phase"]), "max_phase": max(int(i["phase"]) for i in infos),
                "closest_target_distance_mm": min(distances)} if infos else {}

    return TaskView(task.name, task.dt, np.concatenate([GRIPPER_LOW, CAUTER_LOW]),
                    np.concatenate([GRIPPER_HIGH, CAUTER_HIGH]),
                    state=_concat("gripper_tpsda_state", "cauter_tpsd_state"),
                    tips=_concat("gripper_tip", "cauter_tip"),
                    tissue=lambda ep, dt: tissue_acceleration(ep["gallbladder_velocities"], dt),
                    needs=("gripper_tpsda_state", "cauter_tpsd_state", "gripper_tip", "cauter_tip",
                           "gallbladder_velocities"), results=results, tissue_key="gallbladder_velocities")


GLT = Task(
    name="glt", env_id="mpdiff/GraspLiftTouch-v0", entry_point="mpdiff.envs.glt:GraspLiftTouchEnv", max_steps=500,
    dt=0.1,
    dataset={"obs_keys": ["phase", "gallbladder_state_normalized", "gripper_tpsda_state", "gripper_tpsda_velocity",
                          "cauter_tpsd_state", "cauter_tpsd_velocity"],
             "action_key": "action",
             "velocities": {"gripper_tpsda_velocity": "gripper_tpsda_state",
                            "cauter_tpsd_velocity": "cauter_tpsd_state"},
             "normalization": "minmax", "pad_start": 2, "pad_end": 11, "val_fraction": 0.1},
    view_factory=_glt_view,
    info_keys=("is_success", "diverged", "torn", "phase", "target_distance_mm"),
    extras=lambda env: {"gallbladder_velocities": env.unwrapped.node_velocities()},
    expert="mpdiff.envs.experts.glt:GLTExpert",
    settle_steps=5,  # the hook stays on the target a little after DONE, as BTM's expert keeps converging
    action_aliases={"gripper_tpsda_state_action": (0, 5), "cauter_tpsd_state_action": (5, 9)},
    paper_demos=90,
)


# -- ligating loop ------------------------------------------------------------------------------------------------


def _ll_view(task: Task) -> TaskView:
    from mpdiff.envs.ll import PTSDC_HIGH, PTSDC_LOW
    from mpdiff.eval.metrics import tissue_acceleration

    def results(infos: list[dict]) -> dict:  # how much of the band the loop touched, and how closed it was
        overlaps = [float(i["overlap"]) for i in infos]
        return {"final_overlap": overlaps[-1], "max_overlap": max(overlaps),
                "final_closure": float(infos[-1]["closure"])} if infos else {}

    return TaskView(task.name, task.dt, PTSDC_LOW, PTSDC_HIGH, state=_concat("loop_tpsdc_state"),
                    tips=_concat("loop_tip"), tissue=lambda ep, dt: tissue_acceleration(ep["tissue_velocities"], dt),
                    needs=("loop_tpsdc_state", "loop_tip", "tissue_velocities"), results=results,
                    tissue_key="tissue_velocities")


LL = Task(
    name="ll", env_id="mpdiff/LigatingLoop-v0", entry_point="mpdiff.envs.ll:LigatingLoopEnv", max_steps=300,
    dt=0.1,
    dataset={"obs_keys": ["cavity_tracking_positions_normalized", "loop_tracking_positions_normalized",
                          "marking_tracking_positions_normalized", "loop_tpsdc_state", "loop_tpsdc_velocity"],
             "action_key": "action", "velocities": {"loop_tpsdc_velocity": "loop_tpsdc_state"},
             "normalization": "minmax", "pad_start": 2, "pad_end": 11, "val_fraction": 0.1},
    view_factory=_ll_view,
    info_keys=("is_success", "diverged", "overlap", "closure"),
    # the tube's vertex velocities for the tissue-acceleration metric, and the tip for the path length (the
    # observation is the reference's 64 values, which hold neither)
    extras=lambda env: {"tissue_velocities": env.unwrapped.node_velocities(), "loop_tip": env.unwrapped.tip()},
    expert="mpdiff.envs.experts.ll:LLExpert",
    settle_steps=5,  # the expert keeps closing after the first success, as for BTM
    action_aliases={"loop_tpsdc_state_action": (0, 5)},
    paper_demos=135,
)


# -- obstacle avoidance (the MPD authors' scene for their 74 human demonstrations) -----------------------------------


def _oa_view(task: Task) -> TaskView:
    from mpdiff.envs.oa import WORKSPACE_HIGH, WORKSPACE_LOW, classify_mode

    def state(ep: dict) -> np.ndarray:
        # No commanded-state observation: the commanded target of step k is the previous action, clipped to the
        # workspace as the env clips it (the first row: the measured start, where the arm rests).
        action = np.clip(np.asarray(ep["action"], np.float64), WORKSPACE_LOW, WORKSPACE_HIGH)
        first = np.asarray(ep["agent_pos"], np.float64)[:1]
        return np.concatenate([first, action[:-1]])[: len(ep["agent_pos"])]

    def results(infos: list[dict]) -> dict:  # the pass mode, -1 when the rows were not all passed
        return {"mode": int(infos[-1]["mode"]), "contact": bool(infos[-1]["contact"])} if infos else {}

    return TaskView(task.name, task.dt, np.asarray(WORKSPACE_LOW, np.float64),
                    np.asarray(WORKSPACE_HIGH, np.float64), state=state,
                    tips=lambda ep: 1000.0 * np.asarray(ep["agent_pos"], np.float64), tissue=None,
                    needs=("agent_pos", "action"), results=results, start=lambda obs: obs["agent_pos"],
                    mode=lambda ep: classify_mode(np.asarray(ep["agent_pos"], np.float64)))


OA = Task(
    name="oa", env_id="mpdiff/ObstacleAvoidance-v0", entry_point="mpdiff.envs.oa:ObstacleAvoidanceEnv",
    max_steps=150, dt=1 / 30,
    # The authors' demonstrations (reference-mpd.md §6.4): observations are the measured end-effector position
    # agent_pos, targets the commanded position `action`. The authors normalise with the workspace box, which the
    # commanded actions exceed (up to 1.38); min-max statistics of the training demonstrations span them exactly.
    dataset={"obs_keys": ["agent_pos"], "action_key": "action", "normalization": "minmax", "val_fraction": 0.1},
    view_factory=_oa_view,
    info_keys=("is_success", "diverged", "mode", "contact"),
)

TASKS: dict[str, Task] = {t.name: t for t in (BTM, RT, RT_WIDE, GLT, LL, OA)}
EXPERT_TASKS: tuple[str, ...] = tuple(name for name, t in TASKS.items() if t.expert is not None)


def get_task(name: str) -> Task:
    """The registry entry of `name`. Raises ValueError naming the known tasks."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}")
    return TASKS[name]


def task_view(name: str) -> TaskView:
    """The metrics' view of task `name`. Raises ValueError for an unknown task."""
    return get_task(name).view()
