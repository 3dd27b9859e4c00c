"""Rope Threading (LapGym RT, single-eyelet variant; reference-lapgym-tasks.md §3, §8.3), re-created in MuJoCo.

## Description
One 4-DoF laparoscopic gripper (pan, tilt, spin, depth about a remote centre of motion above the board) holds a
rope 30 mm from its free tip. The free end must be threaded through the ring of an eyelet on a post whose
position (+/-20 mm) and yaw (+/-35 deg) change per episode. The ring is the reference's: its tube (2 mm radius)
runs 4.85 mm from the ring centre, which leaves a free aperture of 5.7 mm for the 2 mm rope.

Simplifications (reference §8.3 allows them): only the 30 mm between the grasp and the tip are simulated (a
1-D elastic flex rod of 15 segments of 2 mm, so its 16 points are exactly the observed rope points), the grasp
is a clamp that cannot be lost, and there is no friction.

## Action Space
Box(4): absolute [pan (deg), tilt (deg), spin (deg), depth (mm)], clipped to [-90, 90] x [-90, 90] x [90, 270] x
[0, 100]; a non-finite entry keeps its previous value; a move that takes the tip out of the workspace box
x in [-20, 230], y in [-20, 180], z in [0, 100] mm is rejected whole (LapGym's semantics).

## Observation Space
| key | shape | meaning | unit |
|---|---|---|---|
| gripper_tpsd_state | (4,) | commanded [pan, tilt, spin, depth] after limits | deg, mm |
| gripper_tpsd_velocity | (4,) | backward difference of the commanded state | deg/s, mm/s |
| eyelet_center_pose | (4,) | ring centre x, y, z and yaw | mm, deg |
| rope_tracking_points | (48,) | rope points 0 (free tip) .. 15 (the grasped point), xyz each | mm |
| rope_tracking_points_normalized | (48,) | the same, scaled to [-1, 1] with the reference's fixed bounds | - |
| gripper_tip | (3,) | commanded tool-tip (jaw joint) position | mm |

## Episode End
Terminated when the rope has passed the eyelet (`rope_passed`, reference §3.5); truncated when the simulation
diverges (info["diverged"]); the 250-step limit comes from the registration.

## Arguments
render_mode: None or "rgb_array" (256 x 256, EGL or OSMesa, no shadows); interpolate: move the grasper linearly
over the substeps (True) or jump at the first substep (False, LapGym's POSITION semantics); aperture_mm: the
ring's free aperture in mm, in (2, 8.7], default the reference's 5.7: the tube's radius is 4.85 - aperture_mm / 2
about the same centreline. `RopeThreadingWideEnv` (task rt_wide, mpdiff/RopeThreadingWide-v0) has a 7.7 mm ring,
the first version's tube.

## Version History
v0: first MuJoCo version. Issue 18: the ring has the reference's 5.7 mm aperture (it was stated as 7.7 mm, with
a 1 mm tube, and the post's end narrowed it to 7.3 mm at the bottom); the wide ring is the option rt_wide.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from mpdiff.envs.base import Offscreen, TaskEnv, advance, check_render_mode, point_on_path
from mpdiff.envs.kinematics import apply_limits, tool_pose
from mpdiff.tasks import TASKS

RCM = np.array([100.0, 0.0, 100.0, 0.0, 180.0, 0.0])  # shaft pointing straight down
START_PTSD = np.array([0.0, 0.0, 180.0, 50.0])
START_NOISE = np.array([10.0, 10.0, 45.0, 10.0])
PTSD_LOW, PTSD_HIGH = np.array([-90.0, -90.0, 90.0, 0.0]), np.array([90.0, 90.0, 270.0, 100.0])
WORKSPACE = np.array([[-20.0, -20.0, 0.0], [230.0, 180.0, 100.0]])
EYE_BASE = np.array([60.0, 10.0, 0.0, 90.0])  # x, y, z (mm), yaw (deg)
EYE_NOISE = np.array([20.0, 20.0, 0.0, 35.0])
RING_OFFSET = np.array([1.55, 0.0, 18.7])  # ring centre relative to the base, eye frame, mm
# The reference's ring: 2 mm spheres whose centres lie 4.85 mm from the ring centre, a 5.7 mm free aperture
RING_CENTRELINE_MM, APERTURE_MM, WIDE_APERTURE_MM = 4.85, 5.7, 7.7
MIN_TUBE_MM, POST_RADIUS_MM, ROPE_RADIUS_MM, PASS_RADIUS_MM = 0.5, 1.2, 1.0, 4.0
ROPE_POINTS, ROPE_SPACING_MM = 16, 2.0
MIN_POINTS_THROUGH = 4  # (smallest index + 1) / 100 >= 0.05 with the reference's 100 points: 0 .. 3 through
POINT_BOUNDS = np.array([[30.06, -29.05, 3.84], [113.36, 49.27, 55.05]])  # reference §3.3, mm
CONTROL_DT, TIMESTEP, SETTLE_STEPS = TASKS["rt"].dt, 0.004, 10

XML = f"""
<mujoco model="rope_threading">
  <option timestep="{TIMESTEP}" integrator="discrete" solver="Newton" tolerance="1e-6" cone="elliptic"
          gravity="0 0 -0.981" viscosity="0.05"/>
  <visual><global offwidth="256" offheight="256"/>
    <quality shadowsize="1024" numslices="12" numstacks="6" numquads="2"/></visual>
  <worldbody>
    <light pos="0.06 0 0.4" dir="0 0 -1" castshadow="false"/>
    <camera name="view" pos="0.115 -0.06 0.075" quat="0.844 0.421 0.147 0.299" fovy="50"/>
    <geom name="board" type="box" pos="0.06 0.01 -0.0025" size="0.09 0.09 0.0025" rgba="0.6 0.45 0.3 1"/>
    <body name="grasper" mocap="true" pos="0.1 0 0.05">
      <geom type="capsule" fromto="0 0 0.002 0 0 0.125" size="0.00225" rgba="0.7 0.7 0.75 1" contype="0"
            conaffinity="0"/>
      <geom type="box" pos="0 0 -0.012" size="0.0015 0.003 0.012" rgba="0.4 0.4 0.45 1" contype="0"
            conaffinity="0"/>
    </body>
    <body name="eye" pos="0.06 0.01 0">
      <!-- the post's round end reaches the ring tube's axis, so it never narrows the aperture -->
      <geom type="capsule" fromto="0 0 0 0.00155 0 {(RING_OFFSET[2] - RING_CENTRELINE_MM - POST_RADIUS_MM) / 1000}"
            size="{POST_RADIUS_MM / 1000}" rgba="0.9 0.8 0.2 1" priority="1" solref="0.004 1" solimp="0.95 0.99 0.001"/>
      {{ring}}
      <site name="ring_center" pos="{RING_OFFSET[0] / 1000} 0 {RING_OFFSET[2] / 1000}" size="0.0005"/>
    </body>
    <flexcomp name="rope" type="grid" dim="1" count="{ROPE_POINTS} 1 1" spacing="0.002 0.002 0.002"
              pos="0.085 0 0.035" euler="0 0 180" radius="0.001" mass="0.002" rgba=".2 .4 .9 1">
      <!-- turned by 180 deg: vertex 0 at the grasp (x = 100 mm), vertex 15 the free tip (x = 70 mm) -->
      <edge equality="true" solref="0.002 1"/>
      <elasticity young="1e7" poisson="0.3" damping="0"/>  <!-- 1e8 with 0.5 g blew up in ring contacts -->
      <contact condim="3" friction="0" solref="0.004 1" solimp="0.95 0.99 0.001" selfcollide="none"/>
    </flexcomp>
  </worldbody>
</mujoco>
"""


def _ring_xml(aperture_mm: float, segments: int = 16) -> str:
    """Capsules around the ring in the eye's local x-z plane (its normal is the local y axis).

    The capsules' axes are the chords of a polygon whose sides touch the 4.85 mm centreline circle, and their radius
    is 4.85 mm - aperture_mm / 2, so the largest free circle about the centre is aperture_mm (mm) wide."""
    tube = (RING_CENTRELINE_MM - aperture_mm / 2) / 1000.0
    r = RING_CENTRELINE_MM / 1000.0 / math.cos(math.pi / segments)  # chord ends, so the chords' middles lie on it
    cx, cz = RING_OFFSET[0] / 1000.0, RING_OFFSET[2] / 1000.0
    parts = []
    for i in range(segments):
        a0, a1 = 2 * math.pi * i / segments, 2 * math.pi * (i + 1) / segments
        p0 = (cx + r * math.cos(a0), cz + r * math.sin(a0))
        p1 = (cx + r * math.cos(a1), cz + r * math.sin(a1))
        parts.append(f'<geom type="capsule" fromto="{p0[0]} 0 {p0[1]} {p1[0]} 0 {p1[1]}" size="{tube}"'
                     ' rgba="0.9 0.8 0.2 1" priority="1" solref="0.004 1" solimp="0.95 0.99 0.001"/>')
    return "\n      ".join(parts)


def build_model(aperture_mm: float = APERTURE_MM) -> mujoco.MjModel:
    """The scene with the rope's grasp-side end (vertices 0 and 1) re-bound to the grasper (mujoco-notes §3).

    aperture_mm: the eyelet ring's free aperture (diameter of the largest free circle about its centre), mm."""
    spec = mujoco.MjSpec.from_string(XML.replace("{ring}", _ring_xml(aperture_mm)))
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, tool_pose(RCM, START_PTSD)[:3, :3].ravel())
    body = spec.body("grasper")
    body.pos, body.quat = tool_pose(RCM, START_PTSD)[:3, 3] / 1000.0, quat
    flex = spec.flex("rope")
    bodies = list(flex.vertbody)
    rot = tool_pose(RCM, START_PTSD)[:3, :3]
    vert = np.zeros((len(bodies), 3))
    for i in (0, 1):  # vertex positions in the grasper frame
        world = np.array(spec.body(f"rope_{i}").pos)
        vert[i] = rot.T @ (world - body.pos)
        bodies[i] = "grasper"
    flex.vertbody = bodies
    flex.vert = vert.ravel().tolist()
    for name in ("rope_0", "rope_1", "rope_twist_0"):
        spec.delete(spec.body(name))
    return spec.compile()


def rope_passed(points_mm: np.ndarray, centre_mm: np.ndarray, normal: np.ndarray) -> bool:
    """The reference's rule (§3.5) on rope points ordered from the free tip (index 0), spaced 2 mm.

    S = indices of points within 4 mm of the ring centre. Passed if S is not empty, its smallest index is on
    the far side ((c - p) . n < 0), its largest on the near side, and points 0 .. 3 have already left the sphere
    on the far side (smallest index >= 4, the reference's (index + 1) / 100 >= 0.05)."""
    points_mm = np.asarray(points_mm, np.float64)
    near = np.flatnonzero(np.linalg.norm(points_mm - centre_mm, axis=1) <= PASS_RADIUS_MM)
    if near.size == 0:
        return False
    side = (centre_mm - points_mm) @ normal  # > 0 near side, < 0 far side
    return bool(side[near[0]] < 0 and side[near[-1]] > 0 and near[0] >= MIN_POINTS_THROUGH)


class RopeThreadingEnv(TaskEnv):
    """See the module docstring. Raises ValueError for an aperture_mm outside (2, 8.7]."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, interpolate: bool = True,
                 aperture_mm: float = APERTURE_MM) -> None:
        check_render_mode(render_mode)
        if not 2 * ROPE_RADIUS_MM < aperture_mm <= 2 * (RING_CENTRELINE_MM - MIN_TUBE_MM):
            raise ValueError(f"aperture_mm must be in ({2 * ROPE_RADIUS_MM}, "
                             f"{2 * (RING_CENTRELINE_MM - MIN_TUBE_MM)}], got {aperture_mm}")
        self.render_mode, self.interpolate, self.aperture_mm = render_mode, interpolate, float(aperture_mm)
        self.model = build_model(self.aperture_mm)
        self.data = mujoco.MjData(self.model)
        self.substeps = round(CONTROL_DT / TIMESTEP)
        self._mocap = self.model.body("grasper").mocapid[0]
        self._eye = self.model.body("eye").id
        self._offscreen = Offscreen(self.model, "view")
        self._path: np.ndarray | None = None
        self._flex_first, self._flex_count = int(self.model.flex_vertadr[0]), int(self.model.flex_vertnum[0])
        box = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), dtype=np.float64)  # noqa: E731
        self.action_space = gym.spaces.Box(PTSD_LOW, PTSD_HIGH, dtype=np.float64)
        self.observation_space = gym.spaces.Dict({
            "gripper_tpsd_state": gym.spaces.Box(PTSD_LOW, PTSD_HIGH, dtype=np.float64),
            "gripper_tpsd_velocity": box(4), "eyelet_center_pose": box(4), "rope_tracking_points": box(48),
            "rope_tracking_points_normalized": box(48), "gripper_tip": box(3),
        })

    # -- state ----------------------------------------------------------------------------------------------

    def _set_grasper(self, ptsd: np.ndarray) -> None:
        pose = tool_pose(RCM, ptsd)
        self.data.mocap_pos[self._mocap] = pose[:3, 3] / 1000.0
        mujoco.mju_mat2Quat(self.data.mocap_quat[self._mocap], pose[:3, :3].ravel())

    def rope_points(self) -> np.ndarray:
        """(16, 3) rope points from the free tip (0) to the grasped point (15), mm."""
        verts = self.data.flexvert_xpos[self._flex_first:self._flex_first + self._flex_count] * 1000.0
        return verts[::-1][:ROPE_POINTS]

    def ring(self) -> tuple[np.ndarray, np.ndarray]:
        """Ring centre (3,) mm and the unit normal (3,) pointing from the near side to the far side."""
        yaw = math.radians(self.eye_pose[3])
        return self.data.site("ring_center").xpos * 1000.0, np.array([-math.sin(yaw), math.cos(yaw), 0.0])

    def _obs(self) -> dict[str, np.ndarray]:
        points = self.rope_points()
        centre, _ = self.ring()
        scaled = 2 * (points - POINT_BOUNDS[0]) / (POINT_BOUNDS[1] - POINT_BOUNDS[0]) - 1
        return {"gripper_tpsd_state": self.ptsd.copy(), "gripper_tpsd_velocity": self.ptsd_velocity.copy(),
                "eyelet_center_pose": np.append(centre, self.eye_pose[3]), "rope_tracking_points": points.ravel(),
                "rope_tracking_points_normalized": scaled.ravel(), "gripper_tip": tool_pose(RCM, self.ptsd)[:3, 3]}

    # -- gymnasium API --------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self._path = None
        eye = (np.asarray(options["eye_xyzphi"], np.float64) if options and "eye_xyzphi" in options
               else EYE_BASE + self.np_random.uniform(-1, 1, 4) * EYE_NOISE)
        self.eye_pose = eye
        self.model.body_pos[self._eye] = eye[:3] / 1000.0
        mujoco.mju_euler2Quat(self.model.body_quat[self._eye], np.array([0.0, 0.0, math.radians(eye[3])]), "xyz")
        while True:  # the start pose: noise around the nominal one, inside the limits and the workspace
            start = START_PTSD + self.np_random.uniform(-1, 1, 4) * START_NOISE
            tip = tool_pose(RCM, start)[:3, 3]
            if np.all(start >= PTSD_LOW) and np.all(start <= PTSD_HIGH) and np.all(tip >= WORKSPACE[0]) and \
                    np.all(tip <= WORKSPACE[1]):
                break
        self._set_grasper(START_PTSD)
        mujoco.mj_forward(self.model, self.data)
        settle = SETTLE_STEPS * self.substeps
        for k in range(1, settle + 1):  # carry the clamped rope to the sampled start pose
            self._set_grasper(START_PTSD + min(1.0, 2 * k / settle) * (start - START_PTSD))
            mujoco.mj_step(self.model, self.data)
        self.ptsd, self.ptsd_velocity = start, np.zeros(4)
        return self._obs(), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict[str, Any]]:
        """Advance one control period (0.1 s). action: (4,) absolute [pan, tilt, spin (deg), depth (mm)].
        Raises ValueError for a wrong shape."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (4,):
            raise ValueError(f"action must have shape (4,), got {action.shape}")
        previous = self.ptsd.copy()
        target = np.where(np.isfinite(action), np.clip(action, PTSD_LOW, PTSD_HIGH), previous)
        self.ptsd, flags = apply_limits(previous, target, PTSD_LOW, PTSD_HIGH, RCM, WORKSPACE)
        self.ptsd_velocity = (self.ptsd - previous) / CONTROL_DT
        path, self._path = self._path, None
        diverged = advance(self.model, self.data, self.substeps, self.interpolate,
                           lambda w: self._set_grasper(point_on_path(previous, self.ptsd, path, w)))
        # 30 mm at rest; violent moves (1 m/s) stretch it by half for a step, a blown-up simulation far more
        length = np.linalg.norm(np.diff(self.rope_points(), axis=0), axis=1).sum()
        diverged = diverged or bool(length > 90.0)
        centre, normal = self.ring()
        success = not diverged and rope_passed(self.rope_points(), centre, normal)
        tip_distance = float(np.linalg.norm(self.rope_points()[0] - centre))
        info = {"is_success": success, "diverged": diverged, "limit_flags": flags, "tip_distance_mm": tip_distance}
        return self._obs(), 100.0 * success - 0.01 * tip_distance, success, diverged, info


class RopeThreadingWideEnv(RopeThreadingEnv):
    """The env with a wide ring, a 7.7 mm free aperture (1 mm tube, as the first version; task rt_wide)."""

    def __init__(self, render_mode: str | None = None, interpolate: bool = True) -> None:
        super().__init__(render_mode, interpolate, aperture_mm=WIDE_APERTURE_MM)
