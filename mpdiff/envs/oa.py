"""Obstacle Avoidance (the MPD authors' PyBullet xArm7 scene re-created in MuJoCo; reference-mpd.md §6.4, §6.5).

## Description
An end effector moves in the horizontal plane z = 0.12 m above a table with three rows of cylindrical obstacles
and must cross the finish line y = 0.35 m without touching one. The reference moves a UFactory xArm7 by inverse
kinematics and joint position control; here the end effector is one body on two slide joints (x, y) driven by
two PD position servos whose gains were fitted to the 74 human demonstrations (see `KP`), so that replaying
their recorded actions reproduces their recorded positions (benchmarks/oa_replay.py: 2.1 mm RMSE). The
collision geometry is a vertical cylinder of radius `EEF_RADIUS` (the gripper tool) reaching below the obstacle
tops. Passing a row on one side or another defines one of 2 x 3 x 4 = 24 modes (`classify_mode`).

## Action Space
Box(2): absolute target (x, y) of the end effector, raw units (not normalised), clipped to the workspace; a
non-finite entry keeps that component's previous target. The target is set once per control step (the
reference's semantics), unless `interpolate` or `set_path` say otherwise.

| index | meaning | range | unit |
|---|---|---|---|
| 0 | target x | [0.293, 0.707] | m |
| 1 | target y | [-0.3, 0.38] | m |

## Observation Space
Dict, float64, keyed as in the dataset (reference §6.4):

| key | shape | meaning | unit |
|---|---|---|---|
| agent_pos | (2,) | measured end-effector x, y | m |
| agent_vel | (2,) | simulated end-effector velocity x, y (not a finite difference, as in the dataset) | m/s |
| eef_pos | (3,) | measured end-effector x, y, z (z is 0.12 by construction) | m |
| eef_vel | (3,) | simulated end-effector velocity (z is 0) | m/s |

The recorded eef_pos z dips to 0.115 m while the xArm moves; here it stays at 0.12. The reference env's own
observation buffer gave agent_vel as a finite difference of normalised positions; the OA training config
recomputes the velocities from agent_pos anyway (reference §6.4).

## Rewards
reward = 1 on the success step, else 0 (info["reward_terms"]). The reference's reward (sum over obstacles of
exp(+d^2), a sign bug, minus |x - 0.4|) was never used for training or evaluation and is not reproduced.

## Starting State
The end effector at rest at `START` = (0.525, -0.28) m. The scene is deterministic: the reset seed only seeds
`np_random`, which nothing uses (as in the reference, whose seed is ignored).

## Episode End
Terminated on obstacle contact (info["contact"]: a MuJoCo contact between the end effector and an obstacle at
any physics step of the control step) or on success (info["is_success"]: y > `FINISH_Y` without contact).
Truncated when the simulation diverges (info["diverged"]; not expected with these gains); the reference's other
truncation, contact of the robot with anything else, cannot happen here. The 150-step (5 s) limit comes from
the registration.

## Modes
info["mode_code"] (9,) is the dataset's running code, one one-hot block per row: row 1 [x < 0.5, x >= 0.5] when
|y + 0.1| <= 0.03; row 2 [x < 0.425, 0.425 <= x < 0.575, x >= 0.575] when |y - 0.08| <= 0.03; row 3 [x < 0.35,
0.35 <= x < 0.5, 0.5 <= x < 0.65, x >= 0.65] at the first sample with y >= 0.26; each row is recorded once, at
the first control-step sample that satisfies its test. info["mode"] = l1 * 12 + l2 * 4 + l3 (l1 in 0..1, l2 in
0..2, l3 in 0..3, the block positions), or -1 while a row is unrecorded.

Fixes of the reference's `Mode.update` (reference §9, item 18):
- Level 3 read `if x < 0.35: ... ; if 0.35 < x < 0.5: ... elif 0.5 < x < 0.65: ... elif x > 0.35: bit 8`: the
  last branch compares with the first obstacle's x (0.35, "l3_top") instead of the last one's (0.65,
  "l3_bot"), so an x that falls through the strict inequalities (x = 0.35 or x = 0.5 exactly) was classed as
  "beyond the last obstacle". Here every row uses half-open bins [b_i, b_i+1) between the obstacle x's
  (`np.searchsorted(..., side="right")`), so each x gets exactly one bin: x = 0.5 is bin 2 (0.5-0.65), not 3.
  The same strict inequalities left rows 1 and 2 without any bit for x exactly on an obstacle's x; the
  half-open bins fix that too.
- A control step that jumps over the whole band of row 1 or 2 (possible for a policy, never in the demos)
  records the row with the x at which the step's segment crosses the row's y, instead of never recording it.
All 74 demonstrations' recorded codes are reproduced exactly from their agent_pos (tests/test_env_oa.py).

## Arguments
render_mode: None or "rgb_array" (256 x 256 top-down orthographic view, EGL or OSMesa, no shadows);
interpolate: move the target linearly from the previous one over the control step (False: it jumps at the
first physics step, the reference's IK-target semantics that the gains were fitted with).

## Version History
v0: first MuJoCo version.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from mpdiff.envs.base import Offscreen, TaskEnv, advance, check_render_mode, point_on_path
from mpdiff.tasks import TASKS

WORKSPACE_LOW = np.array([0.293, -0.3])  # m, the reference's workspace_limits (x, y); actions are clipped to it
WORKSPACE_HIGH = np.array([0.707, 0.38])
START = np.array([0.525, -0.28])  # m, XArm7 init_eef_pos
EEF_Z = 0.12  # m, the fixed IK target height
CONTROL_DT = TASKS["oa"].dt  # s
SUBSTEPS = 30  # physics steps per control step (the reference: 33 steps of 1 ms)
TIMESTEP = CONTROL_DT / SUBSTEPS  # s
# name: (x, y, radius) in m. ObstacleAvoidanceScene: origin (0.5, -0.1), row offsets (0.075, 0.18);
# obstacle_0.urdf (row 1) r 0.03, obstacle_1.urdf r 0.025, both 0.14 m long and centred at z = 0 (top at 0.07).
OBSTACLES = {
    "l1_mid": (0.5, -0.1, 0.03),
    "l2_top": (0.425, 0.08, 0.025),
    "l2_bot": (0.575, 0.08, 0.025),
    "l3_top": (0.35, 0.26, 0.025),
    "l3_mid": (0.5, 0.26, 0.025),
    "l3_bot": (0.65, 0.26, 0.025),
}
OBSTACLE_TOP = 0.07  # m
LEVEL_Y = (-0.1, 0.08, 0.26)  # m, y of the obstacle rows
LEVEL_BOUNDS = ((0.5,), (0.425, 0.575), (0.35, 0.5, 0.65))  # m, x of the row's obstacles: the bin edges
BAND_HALF_WIDTH = 0.03  # m, rows 1 and 2 are recorded within +/- this of their y (Mode.obs_half_extend_y)
FINISH_Y = 0.35  # m, success: y > FINISH_Y
NUM_MODES = 24
# The gripper tool as a vertical cylinder. The recorded agent_pos pass the obstacle surfaces at 14.0 mm at the
# closest (trajectroy_29), without contact in PyBullet. The replays here come to 13.3 mm (trajectroy_29 again):
# a radius of 10 mm keeps all 74 contact-free with 3.3 mm to spare for the tracking error.
EEF_RADIUS = 0.01  # m
EEF_MASS = 1.0  # kg; only KP / EEF_MASS and KV / EEF_MASS matter
# PD position servos per axis (x, y): force = KP (target - q) - KV dq, KP = m w^2, KV = 2 m zeta w. Fitted by
# `python benchmarks/oa_replay.py --fit`: a coarse-to-fine grid search per axis over the natural frequency w and
# the damping ratio zeta, minimising the RMSE between the replayed and the recorded agent_pos over all 74
# demonstrations (5229 steps), with w at most the 15 Hz Nyquist frequency of the 30 Hz recordings (pi / dt =
# 94 rad/s). Result: x 1.03 mm, y 1.82 mm, 2.09 mm in the plane (velocity RMSE 99 / 130 mm/s; a servo that holds
# each target exactly, agent_pos[k + 1] = action[k], would give 2.61 mm). The slow, lightly damped y axis
# matches a second-order ARX model identified from the same data (poles at w 32 rad/s, zeta 0.30); plausibly
# the whole arm turning about its base joint (the base is at (0.1, 0) m), while x only extends it. Above the
# Nyquist limit the samples are fitted by aliasing: w 160 rad/s, zeta 0.08 gives 1.68 mm in y, but velocities
# 1.45 m/s RMS off the recorded ones.
SERVO_W = (85.8, 35.9)  # rad/s
SERVO_ZETA = (0.632, 0.258)
KP = tuple(EEF_MASS * w**2 for w in SERVO_W)  # N/m
KV = tuple(2 * EEF_MASS * z * w for z, w in zip(SERVO_ZETA, SERVO_W, strict=True))  # N s/m


def _mjcf() -> str:
    obstacles = "\n".join(
        f'    <geom name="{name}" type="cylinder" pos="{x} {y} {OBSTACLE_TOP / 2}" size="{r} {OBSTACLE_TOP / 2}" '
        f'rgba="0.85 0.15 0.15 1" contype="1" conaffinity="1" condim="1"/>' for name, (x, y, r) in OBSTACLES.items())
    centre, size = (WORKSPACE_LOW + WORKSPACE_HIGH) / 2, (WORKSPACE_HIGH - WORKSPACE_LOW) / 2
    servos = "\n".join(f'    <position name="{axis}" joint="{axis}" kp="{kp}" kv="{kv}"/>'
                       for axis, kp, kv in zip("xy", KP, KV, strict=True))
    return f"""
<mujoco model="obstacle_avoidance">
  <option timestep="{TIMESTEP!r}" integrator="implicitfast"/>
  <visual><global offwidth="256" offheight="256"/><quality shadowsize="1024"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.2 0.2 0.2" specular="0 0 0"/></visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <light pos="0.5 0.04 1.5" dir="0 0 -1" directional="true" castshadow="false" diffuse="0.5 0.5 0.5"
           specular="0 0 0"/>
    <camera name="top" pos="0.5 0.04 1.0" xyaxes="1 0 0 0 1 0" projection="orthographic" fovy="0.76"/>
    <geom name="table" type="plane" size="0.6 0.6 0.01" pos="0.5 0.04 0" rgba="0.55 0.5 0.45 1"/>
    <geom name="workspace" type="box" pos="{centre[0]} {centre[1]} 0.0005" size="{size[0]} {size[1]} 0.0005"
          rgba="0.75 0.72 0.66 1"/>
    <geom name="finish_line" type="box" pos="0.4 {FINISH_Y} 0.002" size="0.5 0.01 0.002" rgba="0.1 0.8 0.1 1"/>
{obstacles}
    <body name="eef" pos="0 0 {EEF_Z}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <geom name="eef" type="cylinder" fromto="0 0 0 0 0 {OBSTACLE_TOP - EEF_Z - 0.02}" size="{EEF_RADIUS}"
            mass="{EEF_MASS}" rgba="0.15 0.35 0.9 1" contype="1" conaffinity="1" condim="1"/>
    </body>
  </worldbody>
  <actuator>
{servos}
  </actuator>
</mujoco>
"""


def build_model() -> mujoco.MjModel:
    """The compiled scene: table, workspace, finish line, six obstacles and the servoed end effector."""
    return mujoco.MjModel.from_xml_string(_mjcf())


def _bin(x: float, level: int) -> int:
    """Pass bin of x (m) at a row: half-open intervals between the row's obstacle x's (the level-3 fix)."""
    return int(np.searchsorted(LEVEL_BOUNDS[level], x, side="right"))


def update_mode_code(code: np.ndarray, prev_xy: np.ndarray | None, xy: np.ndarray) -> np.ndarray:
    """The running 9-dim mode code after the end effector moved from prev_xy to xy (one control step).

    Args:
        code: (9,) the code so far, one-hot blocks [2 | 3 | 4] for rows 1 to 3 (an all-zero block: unrecorded).
        prev_xy: (2,) the previous sample (m), None at the first one.
        xy: (2,) the new sample (m).
    Returns: (9,) float64, a new array; rows are recorded as described in the module docstring (Modes).
    """
    code = np.array(code, dtype=np.float64)
    x, y = float(xy[0]), float(xy[1])
    offsets = (0, 2, 5)
    for level, (row_y, offset) in enumerate(zip(LEVEL_Y, offsets, strict=True)):
        size = len(LEVEL_BOUNDS[level]) + 1
        if code[offset:offset + size].any():
            continue
        at = None
        if level == 2:
            at = x if y >= row_y else None
        elif abs(y - row_y) <= BAND_HALF_WIDTH:
            at = x
        elif prev_xy is not None and (prev_xy[1] - row_y) * (y - row_y) < 0:  # jumped over the whole band
            at = prev_xy[0] + (x - prev_xy[0]) * (row_y - prev_xy[1]) / (y - prev_xy[1])
        if at is not None:
            code[offset + _bin(at, level)] = 1.0
    return code


def mode_codes(path_xy: np.ndarray) -> np.ndarray:
    """Running mode codes of a sampled path (the dataset's `mode` key). path_xy: (K, 2) end-effector x, y (m),
    one sample per control step. Returns (K, 9) float64, row k the code after sample k."""
    path = np.asarray(path_xy, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 2:
        raise ValueError(f"path_xy must have shape (K, 2), got {path.shape}")
    codes, code, prev = np.zeros((len(path), 9)), np.zeros(9), None
    for k, xy in enumerate(path):
        code = update_mode_code(code, prev, xy)
        codes[k], prev = code, xy
    return codes


def mode_index(code: np.ndarray) -> int:
    """Mode index l1 * 12 + l2 * 4 + l3 in 0..23 of a (9,) code (the dataset's `mode` rows), -1 if a row is
    unrecorded. Raises ValueError for a wrong shape or a block with more than one entry set."""
    code = np.asarray(code)
    if code.shape != (9,):
        raise ValueError(f"mode code must have shape (9,), got {code.shape}")
    blocks = (code[0:2], code[2:5], code[5:9])
    if any(np.count_nonzero(b) > 1 for b in blocks):
        raise ValueError(f"mode code must have at most one entry per row block, got {code.tolist()}")
    if any(not b.any() for b in blocks):
        return -1
    l1, l2, l3 = (int(np.flatnonzero(b)[0]) for b in blocks)
    return l1 * 12 + l2 * 4 + l3


def classify_mode(path_xy: np.ndarray) -> int:
    """Mode index (0..23, `mode_index`) of a path sampled once per control step, (K, 2) x, y in m; -1 if it
    has not passed all three rows."""
    return mode_index(mode_codes(path_xy)[-1]) if len(path_xy) else -1


class ObstacleAvoidanceEnv(TaskEnv):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None, interpolate: bool = False) -> None:
        check_render_mode(render_mode)
        self.render_mode, self.interpolate = render_mode, interpolate
        self.model = build_model()
        self.data = mujoco.MjData(self.model)
        self._eef_body = self.model.body("eef").id
        self._eef_geom = self.model.geom("eef").id
        self._obstacle_geoms = frozenset(self.model.geom(name).id for name in OBSTACLES)
        self._offscreen = Offscreen(self.model, "top")
        self._path: np.ndarray | None = None
        box = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), dtype=np.float64)  # noqa: E731
        self.action_space = gym.spaces.Box(WORKSPACE_LOW, WORKSPACE_HIGH, dtype=np.float64)
        self.observation_space = gym.spaces.Dict({"agent_pos": box(2), "agent_vel": box(2), "eef_pos": box(3),
                                                  "eef_vel": box(3)})
        self.target, self.code, self._prev_xy = START.copy(), np.zeros(9), START.copy()

    # -- state ----------------------------------------------------------------------------------------------

    def _in_contact(self) -> bool:
        """Whether the last collision detection found an end-effector-obstacle contact."""
        if self.data.ncon == 0:  # the common case; reading data.contact costs about 80 us
            return False
        for g1, g2 in self.data.contact.geom[:self.data.ncon]:
            other = g2 if g1 == self._eef_geom else g1 if g2 == self._eef_geom else -1
            if other in self._obstacle_geoms:
                return True
        return False

    def _obs(self) -> dict[str, np.ndarray]:
        qpos, qvel = self.data.qpos[:2].copy(), self.data.qvel[:2].copy()
        return {"agent_pos": qpos, "agent_vel": qvel, "eef_pos": self.data.xpos[self._eef_body].copy(),
                "eef_vel": np.append(qvel, 0.0)}

    def get_state(self) -> dict:
        """Everything `set_state` needs to continue exactly from here (physics, target, mode code)."""
        state = np.zeros(mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        return {"physics": state, "target": self.target.copy(), "code": self.code.copy(),
                "prev_xy": self._prev_xy.copy()}

    def set_state(self, state: dict) -> None:
        """Restore a `get_state` snapshot of this episode."""
        mujoco.mj_setState(self.model, self.data, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)
        self.target, self.code = state["target"].copy(), state["code"].copy()
        self._prev_xy = state["prev_xy"].copy()

    # -- gymnasium API --------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """The end effector at rest at START, target START, no row recorded. seed only seeds np_random (unused:
        the scene is deterministic, as the reference's). Returns (obs, {"is_success": False})."""
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:2] = START
        self.data.ctrl[:] = START
        mujoco.mj_forward(self.model, self.data)
        self._path = None
        self.target, self.code, self._prev_xy = START.copy(), np.zeros(9), START.copy()
        return self._obs(), {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict[str, Any]]:
        """Advance one control period (1/30 s, SUBSTEPS physics steps).

        Args:
            action: (2,) absolute target (x, y) in m, clipped to the workspace; a non-finite entry keeps that
                component's previous target.
        Returns: obs as in the Observation Space; reward as in Rewards; terminated on contact or success;
            truncated on divergence; info with "is_success", "contact", "mode" (0..23 or -1), "mode_code" (9,),
            "target" (2,) the clipped target (m), "diverged" and "reward_terms".
        Raises: ValueError if action.shape != (2,).
        """
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {action.shape}")
        start = self.target
        self.target = np.where(np.isfinite(action), np.clip(action, WORKSPACE_LOW, WORKSPACE_HIGH), start)
        path, self._path = self._path, None
        contact = False

        def set_targets(w: float) -> None:
            nonlocal contact
            contact = contact or self._in_contact()  # collisions of the state before this physics step
            self.data.ctrl[:] = point_on_path(start, self.target, path, w)

        diverged = advance(self.model, self.data, SUBSTEPS, self.interpolate or path is not None, set_targets)
        mujoco.mj_forward(self.model, self.data)  # positions and contacts of the final state
        contact = contact or self._in_contact()
        obs = self._obs()
        self.code = update_mode_code(self.code, self._prev_xy, obs["agent_pos"])
        self._prev_xy = obs["agent_pos"]
        success = bool(obs["agent_pos"][1] > FINISH_Y) and not contact and not diverged
        info = {"is_success": success, "contact": contact, "mode": mode_index(self.code),
                "mode_code": self.code.copy(), "target": self.target.copy(), "diverged": diverged,
                "reward_terms": {"success": float(success)}}
        return obs, float(success), contact or success, diverged, info
