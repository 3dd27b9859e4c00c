"""Grasp Lift Touch (LapGym GLT re-created in MuJoCo; reference-lapgym-tasks.md §4, §8.4).

## Description
A soft gallbladder (3-D elastic flex, 108 vertices, 70 x 24 x 16 mm) lies along y on a rigid liver (an ellipsoid
with its top at z = 0); the bottom vertices of its fundus half (y <= -12 mm) are pinned to the liver bed. A white
target sphere (4.5 mm) on the liver is hidden under the free infundibulum half. A grasper (pan, tilt, spin, depth
and jaw angle) must grasp the infundibulum (y >= 15 mm) by closing its jaw on it, lift it until the camera sees the
target, and an electrocautery hook (pan, tilt, spin, depth) entering through a second trocar must then touch the
target. Procedural shapes replace the reference meshes (§8.4 allows it), in this scene's own frame: z up, mm.
The scene (meshes, MJCF, visibility and distance geometry) is built in `mpdiff.envs.glt_scene`.

Grasping: when the commanded jaw angle falls below 10 deg, the (at most 10) gallbladder vertices nearest the jaw
centre inside the jaws (3 .. 20 mm beyond the tip, within 6 mm of the axis) are tied to the grasper by connect
equalities; opening to 10 deg or more releases them. The grasp counts as "at the infundibulum" when at least two
tied vertices belong to the infundibulum. The tools do not collide with anything (the demonstrations of §8.2 had
shaft collisions off too), and the gallbladder does not collide with the liver: resting on its pinned bed at
almost zero gravity it stays on the surface, and what a tool pushes into the liver is what the overlap test
measures.

## Action Space
Box(9): absolute targets, raw units, clipped to the box; a non-finite entry keeps that component's previous value.
A jaw angle above 60 deg is ignored (the instrument accepts [0, 60]); a move that takes a tool tip out of the
workspace box [-200, 130]^3 mm is rejected whole for that tool (LapGym's semantics).

| index | meaning | range | unit |
|---|---|---|---|
| 0 | grasper pan | [-75, 75] | deg |
| 1 | grasper tilt | [-40, 75] | deg |
| 2 | grasper spin | [-1000, 1000] | deg |
| 3 | grasper depth | [12, 300] | mm |
| 4 | grasper jaw angle | [0, 90] | deg |
| 5 | cauter pan | [-75, 75] | deg |
| 6 | cauter tilt | [-40, 75] | deg |
| 7 | cauter spin | [-1000, 1000] | deg |
| 8 | cauter depth | [12, 300] | mm |

## Observation Space
Dict, raw units unless the name says otherwise; the first six keys are the reference's 49 values (§4.4):

| key | shape | meaning | unit |
|---|---|---|---|
| phase | (1,) | GRASP 0, LIFT 1, TOUCH 2, DONE 3 | - |
| gallbladder_state_normalized | (30,) | 10 tracked surface points, xyz, scaled to [-1, 1] by POINT_BOUNDS | - |
| gripper_tpsda_state | (5,) | commanded [pan, tilt, spin, depth, jaw angle] after limits | deg, mm |
| gripper_tpsda_velocity | (5,) | backward difference of the commanded state | deg/s, mm/s |
| cauter_tpsd_state | (4,) | commanded [pan, tilt, spin, depth] after limits | deg, mm |
| cauter_tpsd_velocity | (4,) | backward difference of the commanded state | deg/s, mm/s |
| gallbladder_state | (30,) | the tracked points, raw | mm |
| gripper_tip, cauter_tip | (3,) | commanded tool-tip positions | mm |

## Rewards
The terms of the MPD configuration (§4.6) that this scene has, distances d in mm scaled by 1/572 mm:
-0.5 d(hook, target) - 1.0 delta d(hook, target) + 10 (new grasp) - 10 (lost grasp) + 200 (success)
+ 10 (phase change) - 0.1 overlap - 0.01 delta overlap - 0.1 (tool-tool collision); in GRASP -0.2 d(jaw,
infundibulum) - 10 delta of it; in TOUCH -5 delta d(hook, target). The terms are in info["reward_terms"].

## Starting State
Tools at the reference's ptsd, grasper (-15, 30, -20, 130) with jaw 45 deg and cauter (-15, 45, 0, 150), plus
uniform noise of +/-(10 deg, 10 deg, 45 deg, 10 mm) on each ptsd and +/-20 deg on the jaw, clipped to the limits;
the trocars are placed so that these poses hover over the scene. 50 physics steps settle the gallbladder.

## Episode End
Phases are recomputed every step and can go back (§4.6): GRASP unless grasped at the infundibulum; then TOUCH if
the target is visible (a ray from the camera to the target's centre or a point of its rim misses the gallbladder's
surface) and the gallbladder-liver overlap (share of vertices inside the liver, minus that at reset) is at most
0.1, else LIFT; DONE when in TOUCH the hook's tip is within 5 mm of the target's centre. Terminated in DONE
(info["is_success"]); truncated when the simulation diverges or a grasp tears the gallbladder (an edge stretched
past 2.5 times its rest length), with info["truncation_reason"] "diverged" or "torn"; the 500-step limit comes
from the registration.

## Arguments
render_mode: None or "rgb_array" (256 x 256, EGL or OSMesa, no shadows); interpolate: move the tools linearly
over the substeps (True) or jump at the first substep (False, LapGym's POSITION semantics).

## Version History
v0: first MuJoCo version.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from mpdiff.envs.base import Offscreen, TaskEnv, advance, check_render_mode, point_on_path
from mpdiff.envs.glt_scene import (
    CAMERA_MM,
    HOOK_MM,
    INFUNDIBULUM,
    PINNED,
    POINTS_MM,
    TARGET_MM,
    TIMESTEP,
    build_model,
    farthest_points,
    inside_liver,
    segment_distance,
    target_visible,
)
from mpdiff.envs.glt_scene import NX as NX  # NX, NY, NZ re-exported: the expert indexes the grid through this module
from mpdiff.envs.glt_scene import NY as NY
from mpdiff.envs.glt_scene import NZ as NZ
from mpdiff.envs.kinematics import apply_limits, tool_pose, tool_tip
from mpdiff.tasks import TASKS

GRASP, LIFT, TOUCH, DONE = 0, 1, 2, 3
# Trocars [x, y, z (mm), X, Y, Z (deg)], solved so that the reference's start ptsd point at the scene
GRIPPER_RCM = np.array([-70.0, -120.0, 120.0, -91.2, 26.8, -154.7])
CAUTER_RCM = np.array([100.0, 120.0, 120.0, 79.9, -29.9, 4.0])
GRIPPER_START = np.array([-15.0, 30.0, -20.0, 130.0, 45.0])  # ptsda, reference §4.2
CAUTER_START = np.array([-15.0, 45.0, 0.0, 150.0])
PTSD_NOISE, JAW_NOISE_DEG = np.array([10.0, 10.0, 45.0, 10.0]), 20.0  # reference §4.5
PTSD_LOW, PTSD_HIGH = np.array([-75.0, -40.0, -1000.0, 12.0]), np.array([75.0, 75.0, 1000.0, 300.0])
JAW_LIMITS_DEG, JAW_ACTION_MAX_DEG = (0.0, 60.0), 90.0
GRIPPER_LOW, GRIPPER_HIGH = np.append(PTSD_LOW, JAW_LIMITS_DEG[0]), np.append(PTSD_HIGH, JAW_ACTION_MAX_DEG)
CAUTER_LOW, CAUTER_HIGH = PTSD_LOW, PTSD_HIGH
WORKSPACE = np.array([[-200.0, -200.0, -200.0], [130.0, 130.0, 130.0]])
GRASP_ANGLE_DEG = 10.0  # the jaw grasps below this commanded angle and releases at or above it
JAW_REACH_MM = (3.0, 20.0, 6.0)  # tied vertices lie this far beyond the tip (from, to) and within this of the axis
JAW_CENTRE_MM = 11.0  # the point between the jaws, along the shaft beyond the tip
MAX_GRASP_VERTS, MIN_INFUNDIBULUM_VERTS = 10, 2  # reference: up to 10 nodes per jaw; nodes on both jaws
GOAL_TOLERANCE_MM, MAX_OVERLAP = 5.0, 0.1
TOOL_COLLISION_MM = 5.0  # distance of the two shaft segments counted as a collision (reference §4.2)
TEAR_STRAIN = 1.5  # edge strain (length / rest - 1) counted as torn; the expert's lifts stretch edges to at most 0.94
DISTANCE_SCALE_MM = float(np.linalg.norm([330.0, 330.0, 330.0]))  # the reward's 1/572 mm
TRACKED_POINTS = 10
POINT_BOUNDS = np.array([[-45.0, -60.0, -10.0], [45.0, 45.0, 80.0]])  # mm: the gallbladder at rest and lifted
CONTROL_DT = TASKS["glt"].dt  # s
SETTLE_STEPS = 50


def phase_of(grasped: bool, visible: bool, overlap: float, hook_distance_mm: float) -> int:
    """The reference's phase (§4.6) from this step's tests: GRASP, LIFT, TOUCH or DONE."""
    if not grasped:
        return GRASP
    if not visible or overlap > MAX_OVERLAP:
        return LIFT
    return DONE if hook_distance_mm <= GOAL_TOLERANCE_MM else TOUCH


class GraspLiftTouchEnv(TaskEnv):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, interpolate: bool = True) -> None:
        check_render_mode(render_mode)
        self.render_mode, self.interpolate = render_mode, interpolate
        self.model = build_model()
        self.data = mujoco.MjData(self.model)
        self.substeps = round(CONTROL_DT / TIMESTEP)
        self._mocap = {n: self.model.body(n).mocapid[0] for n in ("gripper", "gripper_jaw", "cauter")}
        self._offscreen = Offscreen(self.model, "view")
        self._path: np.ndarray | None = None
        self._vert0, nvert = int(self.model.flex_vertadr[0]), int(self.model.flex_vertnum[0])
        shell = self.model.flex_shell[self.model.flex_shelldataadr[0]:][: 3 * self.model.flex_shellnum[0]]
        self._shell = shell.reshape(-1, 3)  # (F, 3) surface triangles, flex vertex indices
        surface = np.unique(self._shell)
        self._tracked = surface[farthest_points(POINTS_MM[surface], TRACKED_POINTS)]
        self._eq = {i: self.model.equality(f"grasp_{i}").id for i in range(nvert) if i not in PINNED}
        free = [self.model.body(f"gallbladder_{i}").id for i in self._eq]
        self._vertex_dofs = np.concatenate([self.model.body_dofadr[b] + np.arange(3) for b in free])
        edges = self.model.flex_edge[self.model.flex_edgeadr[0]:][: self.model.flex_edgenum[0]]
        self._edges = edges.reshape(-1, 2)
        self._rest_lengths = np.linalg.norm(POINTS_MM[self._edges[:, 0]] - POINTS_MM[self._edges[:, 1]], axis=1)
        box = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), dtype=np.float64)  # noqa: E731
        self.action_space = gym.spaces.Box(np.concatenate([GRIPPER_LOW, CAUTER_LOW]),
                                           np.concatenate([GRIPPER_HIGH, CAUTER_HIGH]), dtype=np.float64)
        self.observation_space = gym.spaces.Dict({
            "phase": gym.spaces.Box(float(GRASP), float(DONE), (1,), dtype=np.float64),
            "gallbladder_state_normalized": box(3 * TRACKED_POINTS),
            "gripper_tpsda_state": gym.spaces.Box(np.append(PTSD_LOW, JAW_LIMITS_DEG[0]),
                                                  np.append(PTSD_HIGH, JAW_LIMITS_DEG[1]), dtype=np.float64),
            "gripper_tpsda_velocity": box(5),
            "cauter_tpsd_state": gym.spaces.Box(PTSD_LOW, PTSD_HIGH, dtype=np.float64),
            "cauter_tpsd_velocity": box(4),
            "gallbladder_state": box(3 * TRACKED_POINTS),
            "gripper_tip": box(3), "cauter_tip": box(3),
        })

    # -- state ----------------------------------------------------------------------------------------------

    def _set_tools(self, gripper: np.ndarray, cauter: np.ndarray) -> None:
        """Mocap poses: the grasper at ptsda `gripper` (5,), its moving jaw opened by the angle, the cauter (4,)."""
        poses = {"gripper": tool_pose(GRIPPER_RCM, gripper[:4]), "cauter": tool_pose(CAUTER_RCM, cauter)}
        jaw = poses["gripper"].copy()
        c, s = np.cos(np.radians(gripper[4])), -np.sin(np.radians(gripper[4]))  # opens away from the fixed jaw
        jaw[:3, :3] = jaw[:3, :3] @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        poses["gripper_jaw"] = jaw
        for name, pose in poses.items():
            self.data.mocap_pos[self._mocap[name]] = pose[:3, 3] / 1000.0
            mujoco.mju_mat2Quat(self.data.mocap_quat[self._mocap[name]], pose[:3, :3].ravel())

    def vertex_positions(self) -> np.ndarray:
        """(N, 3) gallbladder vertex positions, mm (pinned ones included), in the order of POINTS_MM."""
        return self.data.flexvert_xpos[self._vert0:self._vert0 + len(POINTS_MM)] * 1000.0

    def node_velocities(self) -> np.ndarray:
        """(N_free, 3) velocities of the free gallbladder vertices, mm/s (the tissue-acceleration metric's input).
        Read from qvel: each free vertex has x, y and z slide joints in the world frame."""
        return self.data.qvel[self._vertex_dofs].reshape(-1, 3) * 1000.0

    def jaw_centre(self, gripper: np.ndarray | None = None) -> np.ndarray:
        """(3,) the point between the jaws for ptsda `gripper` (default: the commanded state), mm."""
        pose = tool_pose(GRIPPER_RCM, (self.gripper if gripper is None else gripper)[:4])
        return pose[:3, 3] + JAW_CENTRE_MM * pose[:3, 2]

    def hook_point(self, cauter: np.ndarray | None = None) -> np.ndarray:
        """(3,) the hook's collision centre for ptsd `cauter` (default: the commanded state), mm."""
        pose = tool_pose(CAUTER_RCM, self.cauter if cauter is None else cauter)
        return pose[:3, 3] + HOOK_MM * pose[:3, 2]

    def infundibulum_centre(self) -> np.ndarray:
        """(3,) mean position of the infundibulum's vertices, mm."""
        return self.vertex_positions()[list(INFUNDIBULUM)].mean(axis=0)

    def _jaw_vertices(self, pose: np.ndarray) -> np.ndarray:
        """Indices of the free vertices between the jaws of the grasper at `pose` (4, 4), nearest the jaw centre
        first (at most MAX_GRASP_VERTS)."""
        local = (self.vertex_positions() - pose[:3, 3]) @ pose[:3, :3]  # (N, 3) in the tool frame
        near, far, radius = JAW_REACH_MM
        inside = (local[:, 2] >= near) & (local[:, 2] <= far) & (np.linalg.norm(local[:, :2], axis=1) <= radius)
        inside[list(PINNED)] = False
        candidates = np.flatnonzero(inside)
        order = np.argsort(np.linalg.norm(local[candidates] - [0.0, 0.0, JAW_CENTRE_MM], axis=1))
        return candidates[order][:MAX_GRASP_VERTS]

    def _update_grasp(self, previous: np.ndarray) -> None:
        """Tie the vertices between the jaws when the jaw closes past GRASP_ANGLE_DEG; release them when it opens.
        previous (5,): the ptsda state the grasper is still in (the mocap's pose), which anchors the grasp."""
        if self.gripper[4] >= GRASP_ANGLE_DEG:
            for i in self.grasped:
                self.data.eq_active[self._eq[i]] = False
            self.grasped = []
        elif previous[4] >= GRASP_ANGLE_DEG:
            pose = tool_pose(GRIPPER_RCM, previous[:4])
            self.grasped = [int(i) for i in self._jaw_vertices(pose)]
            for i in self.grasped:  # the anchor: the vertex where it is now, in the grasper's frame (m)
                self.model.eq_data[self._eq[i], 3:6] = pose[:3, :3].T @ (self.vertex_positions()[i] - pose[:3, 3]) / 1e3
                self.data.eq_active[self._eq[i]] = True

    def is_grasped(self) -> bool:
        """The grasp counts (reference §4.2) when at least MIN_INFUNDIBULUM_VERTS tied vertices are infundibulum's."""
        return sum(i in INFUNDIBULUM for i in self.grasped) >= MIN_INFUNDIBULUM_VERTS

    def overlap(self) -> float:
        """Share of gallbladder vertices inside the liver, minus that share at reset."""
        return float(inside_liver(self.vertex_positions()).mean()) - self._overlap0

    def visible(self) -> bool:
        """Whether the camera sees the target past the gallbladder (`target_visible`)."""
        return target_visible(CAMERA_MM, TARGET_MM, self.vertex_positions()[self._shell])

    def max_strain(self) -> float:
        """Largest edge strain of the gallbladder (length / rest length - 1)."""
        v = self.vertex_positions()
        return float(np.max(np.linalg.norm(v[self._edges[:, 0]] - v[self._edges[:, 1]], axis=1) / self._rest_lengths
                            - 1.0))

    def _obs(self) -> dict[str, np.ndarray]:
        points = self.vertex_positions()[self._tracked]
        scaled = 2 * (points - POINT_BOUNDS[0]) / (POINT_BOUNDS[1] - POINT_BOUNDS[0]) - 1
        return {
            "phase": np.array([float(self.phase)]), "gallbladder_state_normalized": scaled.ravel(),
            "gripper_tpsda_state": self.gripper.copy(), "gripper_tpsda_velocity": self.gripper_velocity.copy(),
            "cauter_tpsd_state": self.cauter.copy(), "cauter_tpsd_velocity": self.cauter_velocity.copy(),
            "gallbladder_state": points.ravel(), "gripper_tip": tool_tip(GRIPPER_RCM, self.gripper[:4]),
            "cauter_tip": tool_tip(CAUTER_RCM, self.cauter),
        }

    def _sample_start(self) -> tuple[np.ndarray, np.ndarray]:
        """Start states with the reference's noise, inside the limits and with both tips in the workspace."""
        while True:
            gripper = GRIPPER_START + self.np_random.uniform(-1, 1, 5) * np.append(PTSD_NOISE, JAW_NOISE_DEG)
            gripper[4] = np.clip(gripper[4], *JAW_LIMITS_DEG)
            cauter = CAUTER_START + self.np_random.uniform(-1, 1, 4) * PTSD_NOISE
            tips = [tool_tip(GRIPPER_RCM, gripper[:4]), tool_tip(CAUTER_RCM, cauter)]
            if all(np.all(t >= WORKSPACE[0]) and np.all(t <= WORKSPACE[1]) for t in tips):
                return gripper, cauter

    # -- gymnasium API --------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)  # also deactivates every grasp equality
        self._path = None
        self.gripper, self.cauter = self._sample_start()
        self.gripper_velocity, self.cauter_velocity = np.zeros(5), np.zeros(4)
        self.grasped: list[int] = []
        self._overlap = 0.0
        self._set_tools(self.gripper, self.cauter)
        mujoco.mj_forward(self.model, self.data)
        for _ in range(SETTLE_STEPS):
            mujoco.mj_step(self.model, self.data)
        self._overlap0 = 0.0
        self._overlap0 = self.overlap()
        self._distance = float(np.linalg.norm(self.hook_point() - TARGET_MM))
        self._jaw_distance = float(np.linalg.norm(self.jaw_centre() - self.infundibulum_centre()))
        self.phase = phase_of(False, self.visible(), 0.0, self._distance)
        return self._obs(), {"is_success": False}

    def _command(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
        """The commanded states after LapGym's limits: non-finite entries keep the previous value, jaw angles
        outside [0, 60] are ignored, a tool whose tip would leave the workspace keeps its whole previous state."""
        low, high = self.action_space.low, self.action_space.high
        previous = np.concatenate([self.gripper, self.cauter])
        target = np.where(np.isfinite(action), np.clip(action, low, high), previous)
        gripper, gripper_flags = apply_limits(self.gripper[:4], target[:4], PTSD_LOW, PTSD_HIGH, GRIPPER_RCM,
                                              WORKSPACE)
        jaw_ok = JAW_LIMITS_DEG[0] <= target[4] <= JAW_LIMITS_DEG[1]
        gripper = np.append(gripper, target[4] if jaw_ok else self.gripper[4])
        cauter, cauter_flags = apply_limits(self.cauter, target[5:], PTSD_LOW, PTSD_HIGH, CAUTER_RCM, WORKSPACE)
        gripper_flags["state_limits"] |= not jaw_ok
        return gripper, cauter, {"gripper": gripper_flags, "cauter": cauter_flags}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict[str, Any]]:
        """Advance one control period (0.1 s). action: (9,) absolute [grasper pan, tilt, spin (deg), depth (mm),
        jaw (deg), cauter pan, tilt, spin (deg), depth (mm)]. Raises ValueError for a wrong shape."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (9,):
            raise ValueError(f"action must have shape (9,), got {action.shape}")
        start = np.concatenate([self.gripper, self.cauter])
        self.gripper, self.cauter, flags = self._command(action)
        end = np.concatenate([self.gripper, self.cauter])
        self.gripper_velocity = (self.gripper - start[:5]) / CONTROL_DT
        self.cauter_velocity = (self.cauter - start[5:]) / CONTROL_DT
        was_grasped, previous_phase = self.is_grasped(), self.phase
        self._update_grasp(start[:5])
        path, self._path = self._path, None
        diverged = advance(self.model, self.data, self.substeps, self.interpolate, lambda w: self._set_tools(
            *np.split(point_on_path(start, end, path, w), [5])))
        diverged = diverged or bool(np.abs(self.data.qvel).max(initial=0.0) > 50.0)
        torn = not diverged and self.max_strain() > TEAR_STRAIN
        grasped = self.is_grasped()
        distance = float(np.linalg.norm(self.hook_point() - TARGET_MM))
        overlap = self.overlap() if not diverged else 0.0
        self.phase = phase_of(grasped, not diverged and self.visible(), overlap, distance)
        success = self.phase == DONE and not diverged and not torn
        terms = self._reward_terms(distance, overlap, grasped, was_grasped, previous_phase, success)
        if diverged:  # a state MuJoCo could not reset can leave NaN distances behind
            terms = {k: float(np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0)) for k, v in terms.items()}
        reason = "diverged" if diverged else "torn" if torn else ""
        info = {"is_success": success, "diverged": diverged, "torn": torn, "truncation_reason": reason,
                "phase": self.phase, "target_distance_mm": distance, "overlap": overlap, "grasped": grasped,
                "reward_terms": terms, "limit_flags": flags}
        obs = self._obs() if not diverged else {k: np.where(np.isfinite(v), v, 0.0) for k, v in self._obs().items()}
        return obs, float(sum(terms.values())), success, diverged or torn, info

    def _reward_terms(self, distance: float, overlap: float, grasped: bool, was_grasped: bool, previous_phase: int,
                      success: bool) -> dict[str, float]:
        """The reference's reward terms (§4.6) that this scene has; distances scaled by 1/572 mm."""
        jaw_distance = float(np.linalg.norm(self.jaw_centre() - self.infundibulum_centre()))
        g_pose, c_pose = tool_pose(GRIPPER_RCM, self.gripper[:4]), tool_pose(CAUTER_RCM, self.cauter)
        collision = segment_distance(GRIPPER_RCM[:3], g_pose[:3, 3], CAUTER_RCM[:3], c_pose[:3, 3]) < TOOL_COLLISION_MM
        delta = (distance - self._distance) / DISTANCE_SCALE_MM
        terms = {"distance_cauter_target": -0.5 * distance / DISTANCE_SCALE_MM, "delta_distance_cauter_target":
                 -1.0 * delta, "new_grasp": 10.0 * (grasped and not was_grasped),
                 "lost_grasp": -10.0 * (was_grasped and not grasped), "successful_task": 200.0 * success,
                 "phase_change": 10.0 * (self.phase != previous_phase), "overlap": -0.1 * overlap,
                 "delta_overlap": -0.01 * (overlap - self._overlap), "collision_cauter_gripper": -0.1 * collision,
                 "distance_gripper_infundibulum": 0.0, "delta_distance_gripper_infundibulum": 0.0,
                 "delta_distance_cauter_target_touch": 0.0}
        if self.phase == GRASP:
            terms["distance_gripper_infundibulum"] = -0.2 * jaw_distance / DISTANCE_SCALE_MM
            terms["delta_distance_gripper_infundibulum"] = -10.0 * (jaw_distance - self._jaw_distance) / \
                DISTANCE_SCALE_MM
        if self.phase == TOUCH:
            terms["delta_distance_cauter_target_touch"] = -5.0 * delta
        self._distance, self._jaw_distance, self._overlap = distance, jaw_distance, overlap
        return terms
