"""Bimanual Tissue Manipulation (LapGym BTM re-created in MuJoCo; reference-lapgym-tasks.md §2, §8.2).

## Description
An 80 x 60 mm tissue sheet (2-D elastic flex) lies in the plane z = 0 with its bottom edge (y = -30 mm) fixed.
Its two top corners are held by two graspers, each a 2-DoF laparoscopic instrument (pan about a remote centre
of motion on the extension of the sheet diagonal, and depth along the shaft). Two markers printed on the sheet
at (-20, 0) and (20, 0) mm must be brought within 3 mm of two targets by moving the corners only: both
corners move both markers, so the two tools must move together.

## Action Space
Box(4): absolute targets, raw units, clipped to the box; a non-finite entry keeps that component's previous value.

| index | meaning | range | unit |
|---|---|---|---|
| 0 | left pan | [-45, 45] | deg |
| 1 | left depth | [-156, 0] | mm |
| 2 | right pan | [-45, 45] | deg |
| 3 | right depth | [-156, 0] | mm |

## Observation Space
Dict, raw units unless the name says otherwise:

| key | shape | meaning | unit |
|---|---|---|---|
| left_pd_state, right_pd_state | (2,) | commanded [pan, depth] after limits | deg, mm |
| left_pd_velocity, right_pd_velocity | (2,) | backward difference of the commanded state | deg/s, mm/s |
| marker_positions | (4,) | [left x, left y, right x, right y] of the markers | mm |
| target_positions | (4,) | [left x, left y, right x, right y] of the targets | mm |
| marker_positions_in_image, target_positions_in_image | (4,) | the same points projected by the camera | [0, 1] |
| left_tip, right_tip | (3,) | commanded tool-tip positions | mm |

## Rewards
reward = -0.002 sum(d_i / 100 mm) - 0.4 sum(delta d_i / 100 mm) + 0.004 (markers at target) + 100 (success),
d_i the marker-target distances (reference §2.6); the terms are in info["reward_terms"].

## Starting State
Graspers at ptsd (0, 0, 0, -130): the tips on the corners (-40, 30) and (40, 30) mm. Targets uniform in
[-40, -24] x [6, 42] mm (left) and [24, 40] x [6, 42] mm (right), or given by `options={"target_positions":
[[lx, ly], [rx, ry]]}`. 50 physics steps settle the sheet before the first observation.

## Episode End
Terminated when both markers are within 3 mm of their targets (info["is_success"]); truncated when the
simulation diverges (info["diverged"]); the 150-step limit comes from the registration.

## Arguments
render_mode: None or "rgb_array" (256 x 256, EGL or OSMesa, no shadows); interpolate: move the graspers
linearly over the substeps (True) or jump at the first substep (False, LapGym's POSITION semantics).

## Version History
v0: first MuJoCo version.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from mpdiff.envs.base import Offscreen, TaskEnv, advance, check_render_mode, point_on_path
from mpdiff.envs.kinematics import apply_limits, tool_pose, tool_tip
from mpdiff.tasks import TASKS

THETA_DEG = math.degrees(math.atan2(80.0, 60.0))  # the sheet diagonal, 53.13 deg
RCMS = {"left": np.array([-144.0, 108.0, 0.0, -90.0, -THETA_DEG, 0.0]),
        "right": np.array([144.0, 108.0, 0.0, -90.0, THETA_DEG, 0.0])}
PD_LOW, PD_HIGH = np.array([-45.0, -156.0]), np.array([45.0, 0.0])
START_PD = np.array([0.0, -130.0])
TARGET_RADIUS_MM = 3.0
CONTROL_DT = TASKS["btm"].dt  # s
TIMESTEP = 0.004  # s; 25 physics steps per control step
SETTLE_STEPS = 50
NX, NY = 9, 7  # flex vertices along x and y: 10 mm spacing
MARKER_VERTS = (2 * NY + 3, 6 * NY + 3)  # (-20, 0) and (20, 0) mm; index = ix * NY + iy
GRASP_VERTS = {"left": (NY - 1, NY - 2, 2 * NY - 1), "right": (NX * NY - 1, NX * NY - 2, (NX - 1) * NY - 1)}
CAMERA_MM, CAMERA_FOVY_DEG = np.array([0.0, 50.0, 180.0]), 50.0
LEFT_TARGET_BOX = np.array([[-40.0, 6.0], [-24.0, 42.0]])
RIGHT_TARGET_BOX = np.array([[24.0, 6.0], [40.0, 42.0]])

XML = f"""
<mujoco model="bimanual_tissue_manipulation">
  <option timestep="{TIMESTEP}" integrator="discrete" solver="CG" tolerance="1e-6" iterations="100"
          gravity="0 0 -0.0098"/>
  <visual><global offwidth="256" offheight="256"/>
    <quality shadowsize="1024" numslices="12" numstacks="6" numquads="2"/></visual>
  <worldbody>
    <light pos="0 0.05 0.4" dir="0 0 -1" castshadow="false"/>
    <camera name="top" pos="0 0.05 0.18" xyaxes="1 0 0 0 1 0" fovy="{CAMERA_FOVY_DEG}"/>
    <geom type="plane" size="0.2 0.2 0.01" pos="0 0.05 -0.01" rgba="0.25 0.25 0.3 1" contype="0" conaffinity="0"/>
    <body name="grasper_left" mocap="true" pos="-0.04 0.03 0">  <!-- local z: along the shaft to the RCM -->
      <geom type="capsule" fromto="0 0 0.004 0 0 0.13" size="0.0025" rgba="0.7 0.7 0.75 1" contype="0"
            conaffinity="0"/>
      <geom type="box" pos="0 0 0.002" size="0.003 0.0015 0.003" rgba="0.4 0.4 0.45 1" contype="0" conaffinity="0"/>
    </body>
    <body name="grasper_right" mocap="true" pos="0.04 0.03 0">
      <geom type="capsule" fromto="0 0 0.004 0 0 0.13" size="0.0025" rgba="0.7 0.7 0.75 1" contype="0"
            conaffinity="0"/>
      <geom type="box" pos="0 0 0.002" size="0.003 0.0015 0.003" rgba="0.4 0.4 0.45 1" contype="0" conaffinity="0"/>
    </body>
    <site name="target_left" pos="-0.03 0.02 0.001" size="0.003" rgba="0 0.8 0 0.6" type="cylinder"/>
    <site name="target_right" pos="0.03 0.02 0.001" size="0.003" rgba="0 0.3 1 0.6" type="cylinder"/>
    <flexcomp name="tissue" type="grid" dim="2" count="{NX} {NY} 1" spacing="0.01 0.01 0.01" pos="0 0 0"
              radius="0.001" mass="0.05" rgba=".85 .45 .45 1">
      <elasticity young="1e5" poisson="0.3" thickness="0.002" elastic2d="both" damping="0.01"/>
      <contact selfcollide="none" condim="3" solref="0.01 1" contype="0" conaffinity="0"/>
      <pin gridrange="0 0 {NX - 1} 0"/>
    </flexcomp>
  </worldbody>
</mujoco>
"""


def build_model() -> mujoco.MjModel:
    """The BTM scene with grasp equalities (corner vertex plus two neighbours per grasper) and marker sites."""
    spec = mujoco.MjSpec.from_string(XML)
    for side in RCMS:  # the grasp equalities are defined in the start pose, so the bodies must start there
        pose = tool_pose(RCMS[side], [START_PD[0], 0.0, 0.0, START_PD[1]])
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, pose[:3, :3].ravel())
        spec.body(f"grasper_{side}").pos = pose[:3, 3] / 1000.0
        spec.body(f"grasper_{side}").quat = quat
    # In-plane sheet: the SOFA scene's sheet stays in its plane (gravity in-plane and near zero); a free 2-D
    # flex of this resolution buckles out of plane by tens of mm under a few mm of corner motion.
    for i in range(NX * NY):
        if i % NY == 0:
            continue  # pinned bottom-edge vertices have no body
        for joint in spec.body(f"tissue_{i}").joints:
            if joint.axis[2] == 1.0:
                spec.delete(joint)
    for side, verts in GRASP_VERTS.items():
        for v in verts:
            eq = spec.add_equality(type=mujoco.mjtEq.mjEQ_CONNECT, name1=f"tissue_{v}", name2=f"grasper_{side}",
                                   objtype=mujoco.mjtObj.mjOBJ_BODY, solref=[0.002, 1.0])
            eq.data = np.zeros(len(eq.data))  # anchor at the vertex itself (MjSpec's default is not zero)
    for name, v, rgba in (("marker_left", MARKER_VERTS[0], [0, 0.8, 0, 1]),
                          ("marker_right", MARKER_VERTS[1], [0, 0.3, 1, 1])):
        spec.body(f"tissue_{v}").add_site(name=name, size=[0.003, 0, 0], rgba=rgba)
    return spec.compile()


def project_to_image(points_mm: np.ndarray) -> np.ndarray:
    """Camera projection of (..., 3) points in mm to image coordinates in [0, 1] (u right, v down)."""
    rel = np.asarray(points_mm, np.float64) - CAMERA_MM
    scale = 2.0 * math.tan(math.radians(CAMERA_FOVY_DEG) / 2.0)
    depth = -rel[..., 2]
    return np.stack([0.5 + rel[..., 0] / depth / scale, 0.5 - rel[..., 1] / depth / scale], axis=-1)


def markers_at_targets(markers_mm: np.ndarray, targets_mm: np.ndarray) -> np.ndarray:
    """(2,) bool: each marker (2, 2 or 3) within TARGET_RADIUS_MM of its target (2, 2), in the sheet plane."""
    markers_mm, targets_mm = np.asarray(markers_mm)[:, :2], np.asarray(targets_mm)[:, :2]
    return np.linalg.norm(markers_mm - targets_mm, axis=-1) <= TARGET_RADIUS_MM


class BimanualTissueManipulationEnv(TaskEnv):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, interpolate: bool = True) -> None:
        check_render_mode(render_mode)
        self.render_mode, self.interpolate = render_mode, interpolate
        self.model = build_model()
        self.data = mujoco.MjData(self.model)
        self.substeps = round(CONTROL_DT / TIMESTEP)
        self._mocap = {s: self.model.body(f"grasper_{s}").mocapid[0] for s in RCMS}
        self._markers = [self.model.site(n).id for n in ("marker_left", "marker_right")]
        self._targets_site = [self.model.site(n).id for n in ("target_left", "target_right")]
        self._offscreen = Offscreen(self.model, "top")
        self._path: np.ndarray | None = None
        free = [self.model.body(f"tissue_{i}").id for i in range(NX * NY) if i % NY != 0]
        self._vertex_dofs = np.concatenate([self.model.body_dofadr[b] + np.arange(2) for b in free])
        box = lambda lo, hi, n: gym.spaces.Box(lo, hi, (n,), dtype=np.float64)  # noqa: E731
        self.action_space = gym.spaces.Box(np.tile(PD_LOW, 2), np.tile(PD_HIGH, 2), dtype=np.float64)
        self.observation_space = gym.spaces.Dict({
            "left_pd_state": gym.spaces.Box(PD_LOW, PD_HIGH, dtype=np.float64),
            "right_pd_state": gym.spaces.Box(PD_LOW, PD_HIGH, dtype=np.float64),
            "left_pd_velocity": box(-np.inf, np.inf, 2),
            "right_pd_velocity": box(-np.inf, np.inf, 2),
            "marker_positions": box(-np.inf, np.inf, 4),
            "target_positions": box(-np.inf, np.inf, 4),
            "marker_positions_in_image": box(-np.inf, np.inf, 4),
            "target_positions_in_image": box(-np.inf, np.inf, 4),
            "left_tip": box(-np.inf, np.inf, 3),
            "right_tip": box(-np.inf, np.inf, 3),
        })

    # -- state ----------------------------------------------------------------------------------------------

    def _set_graspers(self, pd: dict[str, np.ndarray]) -> None:
        """Mocap poses of both tools: the tip at the commanded position, local z along the shaft to the RCM."""
        for side, state in pd.items():
            pose = tool_pose(RCMS[side], [state[0], 0.0, 0.0, state[1]])
            self.data.mocap_pos[self._mocap[side]] = pose[:3, 3] / 1000.0
            mujoco.mju_mat2Quat(self.data.mocap_quat[self._mocap[side]], pose[:3, :3].ravel())

    def marker_positions(self) -> np.ndarray:
        """(2, 3) marker positions, mm."""
        return np.stack([self.data.site_xpos[i] for i in self._markers]) * 1000.0

    def node_velocities(self) -> np.ndarray:
        """(N, 3) velocities of the sheet's free vertices, mm/s (the tissue-acceleration metric's input).

        Read from qvel: each free vertex has one x and one y slide joint in the world frame. (mj_objectVelocity
        would read cvel, which mj_step leaves at the start of its last substep.)"""
        v = self.data.qvel[self._vertex_dofs].reshape(-1, 2) * 1000.0
        return np.concatenate([v, np.zeros((len(v), 1))], axis=1)

    def _obs(self) -> dict[str, np.ndarray]:
        markers = self.marker_positions()
        targets = np.concatenate([self.targets, np.zeros((2, 1))], axis=1)
        tips = {s: tool_tip(RCMS[s], [p[0], 0.0, 0.0, p[1]]) for s, p in self.pd.items()}
        return {
            "left_pd_state": self.pd["left"].copy(), "right_pd_state": self.pd["right"].copy(),
            "left_pd_velocity": self.pd_velocity["left"].copy(), "right_pd_velocity": self.pd_velocity["right"].copy(),
            "marker_positions": markers[:, :2].reshape(4), "target_positions": self.targets.reshape(4).copy(),
            "marker_positions_in_image": project_to_image(markers).reshape(4),
            "target_positions_in_image": project_to_image(targets).reshape(4),
            "left_tip": tips["left"], "right_tip": tips["right"],
        }

    def get_state(self) -> dict:
        """Everything `set_state` needs to continue exactly from here (physics and commanded states)."""
        state = np.zeros(mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        return {"physics": state, "pd": {s: p.copy() for s, p in self.pd.items()},
                "pd_velocity": {s: v.copy() for s, v in self.pd_velocity.items()},
                "distances": self._distances.copy()}

    def set_state(self, state: dict) -> None:
        """Restore a `get_state` snapshot of this episode."""
        mujoco.mj_setState(self.model, self.data, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)
        self.pd = {s: p.copy() for s, p in state["pd"].items()}
        self.pd_velocity = {s: v.copy() for s, v in state["pd_velocity"].items()}
        self._distances = state["distances"].copy()

    # -- gymnasium API --------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self._path = None
        if options and "target_positions" in options:
            targets = np.asarray(options["target_positions"], np.float64)
            if targets.shape != (2, 2) or not np.all(np.isfinite(targets)):
                raise ValueError(f"options['target_positions'] must be finite of shape (2, 2), got {targets.shape}")
        else:
            targets = np.stack([self.np_random.uniform(*LEFT_TARGET_BOX), self.np_random.uniform(*RIGHT_TARGET_BOX)])
        self.targets = targets
        for site, xy in zip(self._targets_site, targets, strict=True):
            self.model.site_pos[site] = [xy[0] / 1000.0, xy[1] / 1000.0, 0.001]
        self.pd = {s: START_PD.copy() for s in RCMS}
        self.pd_velocity = {s: np.zeros(2) for s in RCMS}
        self._set_graspers(self.pd)
        mujoco.mj_forward(self.model, self.data)
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(self.model, self.data)
        self._distances = np.linalg.norm(self.marker_positions()[:, :2] - self.targets, axis=1)
        return self._obs(), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict[str, Any]]:
        """Advance one control period (0.1 s). action: (4,) [left pan deg, left depth mm, right pan deg,
        right depth mm], clipped to the action box; non-finite entries keep the previous value.
        Raises ValueError for a wrong shape."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (4,):
            raise ValueError(f"action must have shape (4,), got {action.shape}")
        previous = {s: p.copy() for s, p in self.pd.items()}
        flags = {}
        for i, side in enumerate(RCMS):
            target = action[2 * i:2 * i + 2]
            target = np.where(np.isfinite(target), np.clip(target, PD_LOW, PD_HIGH), previous[side])
            self.pd[side], flags[side] = apply_limits(previous[side], target, PD_LOW, PD_HIGH)
            self.pd_velocity[side] = (self.pd[side] - previous[side]) / CONTROL_DT
        path, self._path = self._path, None
        start, end = np.concatenate([previous["left"], previous["right"]]), np.concatenate([self.pd["left"],
                                                                                            self.pd["right"]])
        diverged = advance(self.model, self.data, self.substeps, self.interpolate, lambda w: self._set_graspers(
            dict(zip(RCMS, np.split(point_on_path(start, end, path, w), 2), strict=True))))
        diverged = diverged or bool(np.abs(self.data.qvel).max(initial=0.0) > 50.0)
        markers = self.marker_positions()
        distances = np.linalg.norm(markers[:, :2] - self.targets, axis=1)
        at_target = markers_at_targets(markers, self.targets)
        success = bool(at_target.all()) and not diverged
        terms = {"distance": -0.002 * float(distances.sum()) / 100.0,
                 "delta_distance": -0.4 * float((distances - self._distances).sum()) / 100.0,
                 "markers_at_target": 0.004 * float(at_target.sum()), "success": 100.0 * success}
        self._distances = distances
        info = {"is_success": success, "diverged": diverged, "reward_terms": terms, "distances_mm": distances,
                "limit_flags": flags, "tissue_velocities": self.node_velocities()}  # (N, 3) mm/s, for the metrics
        return self._obs(), float(sum(terms.values())), success, diverged, info
