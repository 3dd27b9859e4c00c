"""Ligating Loop (LapGym LL re-created in MuJoCo; reference-lapgym-tasks.md §5, §8.5).

## Description
A hollow tube (inner radius 8 mm, outer 10 mm, 50 mm long, soft 3-D flex) sticks out horizontally from a wall
along +z, its base fixed; gravity (0.1 g) points along -y. A band 8 mm wide on its outer surface, z in (35, 43) mm,
7 to 15 mm from the free end, is marked. A loop instrument (pan, tilt, spin and depth about a remote centre of
motion at (-50, 0, 65) mm whose shaft points along +x) carries a snare: a loop of wire 126 mm long that hangs
from the tip in the plane of the shaft and gravity. Retracting wire into the shaft (the closure DoF) shortens the
free loop. The loop has to be passed over the free end of the tube, slid onto the band and closed there.

Simplifications (reference §8.5 allows them): the loop is a chain of 30 capsules (4.19 mm, radius 1 mm) with
bending springs that keep a teardrop rest shape (both wires leave the tip at 45 deg to the shaft); retracting
pins the wire's end links to points on the shaft axis behind the tip (connect equalities, their collisions off
inside the shaft); the tube is a tetrahedral flex (12 x 5 x 2 vertices) moved by a trilinear interpolation cage of
two cells along its axis (2.5 times faster in contact than a quadratic one); contacts are frictionless, as in the
SOFA scene. The shaft does not collide (its contact with the tube is
detected geometrically and penalised).
The scene (tube, wire chain, band, MJCF and the geometry on it) is built in `mpdiff.envs.ll_scene`.

## Action Space
Box(5): absolute targets, raw units, clipped to the box; a non-finite entry keeps that component's previous value.
The closure moves at most 0.1 per control step towards its target (the snare's retraction speed, 113 mm/s).

| index | meaning | range | unit |
|---|---|---|---|
| 0 | pan | [-90, 90] | deg |
| 1 | tilt | [-90, 90] | deg |
| 2 | spin | [0, 360] | deg |
| 3 | depth | [0, 100] | mm |
| 4 | closure | [0, 1] | - |

A move that takes the tip out of the workspace x, y in [-50, 50], z in [0, 100] mm is rejected whole (LapGym).

## Observation Space
Dict, 64 values; positions scaled to [-1, 1] with the reference's fixed bounds (§5.3):

| key | shape | meaning | unit |
|---|---|---|---|
| cavity_tracking_positions_normalized | (27,) | 9 outer tube vertices: z = 0, 25, 50 mm x 3 angles 120 deg apart | - |
| loop_tracking_positions_normalized | (18,) | 6 evenly spaced points of the wire, from the clamped end | - |
| marking_tracking_positions_normalized | (9,) | 3 surface points 120 deg apart at z = 31 mm (reference quirk) | - |
| loop_tpsdc_state | (5,) | commanded [pan, tilt, spin, depth, closure] after limits | deg, mm, - |
| loop_tpsdc_velocity | (5,) | backward difference of the commanded state | deg/s, mm/s, 1/s |

## Rewards
reward = -0.05 d / 173.2 mm - 100 delta d / 173.2 mm - 0.05 (shaft touches the tube) + overlap + 6 closure overlap
- 0.1 closure + 100 (success), d the distance between the free loop's centre of mass and the band's (reference
§5.5); the terms are in info["reward_terms"].

## Starting State
The tool at ptsd (0, 0, 180, 30) plus uniform noise of +/-(20 deg, 20 deg, 0, 10 mm); unperturbed, the loop hangs
around the tube's axis 15 mm beyond its free end. An initial closure uniform in [0, 1] is reached during 1.5 s of
settling before the first observation. A start where the loop touches the tube after settling is drawn again (the
reference drops such unsolvable resets from its evaluation seeds).

## Episode End
Terminated when the closure exceeds 0.5 and the loop touches more than 10 % of the band (info["is_success"]);
truncated when the simulation diverges (info["diverged"], the reason in info["diverged_reason"]; the last
observation is then made finite); the 300-step limit comes from the registration.

## Arguments
render_mode: None or "rgb_array" (256 x 256, EGL or OSMesa, no shadows); interpolate: move the tool linearly over
the substeps (True) or jump at the first substep (False, LapGym's POSITION semantics).

## Version History
v0: first MuJoCo version.
"""

from __future__ import annotations

import logging
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from mpdiff.envs.base import Offscreen, TaskEnv, advance, check_render_mode, point_on_path
from mpdiff.envs.kinematics import apply_limits, tool_pose
from mpdiff.envs.ll_scene import (
    BAND_Z_MM,
    ENTRY_TIMECONST,
    HOLD_TIMECONST,
    LINK_MM,
    LOOP_LINKS,
    LOOP_RADIUS_MM,
    RCM,
    SHAFT_LENGTH_MM,
    SHAFT_RADIUS_MM,
    START_PTSD,
    TIMESTEP,
    TUBE_ANGLES,
    TUBE_LAYERS,
    TUBE_LENGTH_MM,
    build_model,
    retraction,
    segment_distance,
    surface_weights,
    tube_points,
    tube_vertex,
)
from mpdiff.tasks import TASKS

logger = logging.getLogger(__name__)

START_NOISE = np.array([20.0, 20.0, 0.0, 10.0])
PTSDC_LOW, PTSDC_HIGH = np.array([-90.0, -90.0, 0.0, 0.0, 0.0]), np.array([90.0, 90.0, 360.0, 100.0, 1.0])
WORKSPACE = np.array([[-50.0, -50.0, 0.0], [50.0, 50.0, 100.0]])
MAX_CLOSURE_STEP = 0.1  # per control step; a jump of many links per substep yanks the chain through the tube

MARKING_Z_MM = 31.0  # the observed marking nodes come from the band painted at construction, z in (30, 34)
CAVITY_TRACKING_Z_MM, TRACKING_ANGLES = (0.0, 25.0, 50.0), (0, 4, 8)  # tube angle indices: 0, 120, 240 deg
LOOP_TRACKING = (0, 6, 12, 19, 25, 31)  # evenly spaced over the wire's 32 points
CONTACT_MM = LOOP_RADIUS_MM + 0.5 + 1.0  # wire radius + tube collision radius + tolerance, from the wire's axis
SUCCESS_CLOSURE, SUCCESS_OVERLAP = 0.5, 0.1  # target_loop_closed_ratio, target_loop_overlap_ratio

CAVITY_BOUNDS = np.array([[-16.5, -12.1, 0.0], [14.8, 20.5, 51.1]])  # reference §5.3, mm
LOOP_BOUNDS = np.array([[-123.3, -62.3, 26.2], [28.9, 43.0, 85.5]])
MARKING_BOUNDS = np.array([[-14.3, -11.4, 26.3], [13.1, 16.9, 33.2]])
DISTANCE_SCALE_MM = float(np.linalg.norm([100.0, 100.0, 100.0]))

CONTROL_DT = TASKS["ll"].dt  # s
SETTLE_STEPS = 15  # control periods of settling at reset (the closure needs up to 10 at its rate limit)
MAX_RESETS = 20
MAX_SPEED = 200.0  # m/s, rad/s: a blown-up state (the expert's episodes stay below 15 rad/s, on the wire's links)


def band_overlap(band_mm: np.ndarray, segments_mm: np.ndarray) -> float:
    """Fraction of band points (S, 3) within CONTACT_MM of any wire segment (L, 2, 3), mm: the reference's
    fraction of band triangles touched by the loop (§5.5), measured on evenly spread surface points."""
    return float(np.mean(segment_distance(band_mm, segments_mm) <= CONTACT_MM))


def is_success(closure: float, overlap: float) -> bool:
    """The reference's test (§5.5, in-cavity checks disabled): c overlap > 0, overlap > 0.1 and c > 0.5."""
    return closure * overlap > 0 and overlap > SUCCESS_OVERLAP and closure > SUCCESS_CLOSURE


def _normalised(points_mm: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    return (2 * (points_mm - bounds[0]) / (bounds[1] - bounds[0]) - 1).ravel()


class LigatingLoopEnv(TaskEnv):
    """See the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, interpolate: bool = True) -> None:
        check_render_mode(render_mode)
        self.render_mode, self.interpolate = render_mode, interpolate
        self.model = build_model()
        self.data = mujoco.MjData(self.model)
        self.substeps = round(CONTROL_DT / TIMESTEP)
        self._mocap = self.model.body("tool").mocapid[0]
        self._links = np.array([self.model.body(f"link_{i}").id for i in range(LOOP_LINKS + 1)])
        self._wires = np.array([self.model.geom(f"wire_{i}").id for i in range(LOOP_LINKS + 1)])
        self._retract = np.array([self.model.eq(f"retract_{j}").id for j in range(1, LOOP_LINKS + 2)])
        tube = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_FLEX, "tube")
        self._tube_first, self._tube_count = int(self.model.flex_vertadr[tube]), int(self.model.flex_vertnum[tube])
        self._node_dofs, self._node_weights = self._tube_interpolation()
        band_z = np.repeat(np.arange(BAND_Z_MM[0] + 0.5, BAND_Z_MM[1]), 24)  # 8 rows 1 mm apart x 24 angles
        self._band = surface_weights(band_z, np.tile(np.arange(24) * 15.0, 8))
        self._marking = surface_weights(np.full(3, MARKING_Z_MM), np.array([0.0, 120.0, 240.0]))
        layers = [round(z / TUBE_LENGTH_MM * (TUBE_LAYERS - 1)) for z in CAVITY_TRACKING_Z_MM]
        self._cavity = np.array([tube_vertex(layer, k, 1) for layer in layers for k in TRACKING_ANGLES])
        self._outer = np.array([tube_vertex(j, k, 1) for j in range(TUBE_LAYERS) for k in range(TUBE_ANGLES)])
        self._band_tiles = np.flatnonzero(self.model.geom_bodyid == self.model.body("band").id)
        self._band_rest = (self._band @ tube_points()).mean(axis=0)
        self._offscreen = Offscreen(self.model, "view")
        self._path: np.ndarray | None = None
        box = lambda n: gym.spaces.Box(-np.inf, np.inf, (n,), dtype=np.float64)  # noqa: E731
        self.action_space = gym.spaces.Box(PTSDC_LOW, PTSDC_HIGH, dtype=np.float64)
        self.observation_space = gym.spaces.Dict({
            "cavity_tracking_positions_normalized": box(27), "loop_tracking_positions_normalized": box(18),
            "marking_tracking_positions_normalized": box(9),
            "loop_tpsdc_state": gym.spaces.Box(PTSDC_LOW, PTSDC_HIGH, dtype=np.float64), "loop_tpsdc_velocity": box(5),
        })

    def _tube_interpolation(self) -> tuple[np.ndarray, np.ndarray]:
        """The cage's free node dofs (n, 3) and the (V, n) weights that map node to vertex positions (the
        quadratic interpolation is linear in the nodes, so probing each node once gives it exactly)."""
        m, d = self.model, mujoco.MjData(self.model)
        tube = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, "tube")
        nodes = [m.flex_nodebodyid[m.flex_nodeadr[tube] + i] for i in range(m.flex_nodenum[tube])]
        dofs = np.array([m.body_dofadr[b] + np.arange(3) for b in nodes if m.body_dofnum[b] == 3])
        mujoco.mj_kinematics(m, d)
        mujoco.mj_flex(m, d)
        base = d.flexvert_xpos[self._tube_first:self._tube_first + self._tube_count, 0].copy()
        weights = np.zeros((self._tube_count, len(dofs)))
        for n, dof in enumerate(dofs):
            d.qpos[m.jnt_qposadr[m.dof_jntid[dof[0]]]] += 1.0
            mujoco.mj_kinematics(m, d)
            mujoco.mj_flex(m, d)
            weights[:, n] = d.flexvert_xpos[self._tube_first:self._tube_first + self._tube_count, 0] - base
            d.qpos[:] = m.qpos0
        return dofs, weights

    # -- state ----------------------------------------------------------------------------------------------

    def _set_tool(self, ptsd: np.ndarray) -> None:
        """Mocap pose of the instrument: the tip at the commanded position, local z along the shaft."""
        pose = tool_pose(RCM, ptsd)
        self.data.mocap_pos[self._mocap] = pose[:3, 3] / 1000.0
        mujoco.mju_mat2Quat(self.data.mocap_quat[self._mocap], pose[:3, :3].ravel())

    def _set_closure(self, closure: float) -> None:
        """Pull the wire's end into the shaft: activate and place the connects of the retracted points (on the
        shaft axis, one link apart) and switch off the collisions of the links in the shaft.

        The point entering the shaft (less than a link deep) is pulled in softly: it is switched on wherever the
        loop holds it, up to a link away from the axis, and a 2 ms connect would whip the chain."""
        depth = retraction(closure)  # (31,) points 1 .. 31, mm
        inside = ~np.isnan(depth)
        self.data.eq_active[self._retract] = inside
        self.model.eq_data[self._retract, 5] = -np.nan_to_num(depth) / 1000.0
        entering = inside & (np.nan_to_num(depth) < LINK_MM)
        self.model.eq_solref[self._retract, 0] = np.where(entering, ENTRY_TIMECONST, HOLD_TIMECONST)
        retracted = np.append(False, inside[:-1] & inside[1:])  # both ends of link i are points i and i + 1
        self.model.geom_contype[self._wires] = np.where(retracted, 0, 2)

    def tube_vertices(self) -> np.ndarray:
        """(V, 3) tube vertex positions, mm."""
        return self.data.flexvert_xpos[self._tube_first:self._tube_first + self._tube_count] * 1000.0

    def node_velocities(self) -> np.ndarray:
        """(V, 3) velocities of the tube's vertices, mm/s (the tissue-acceleration metric's input): the cage
        nodes' slide-joint velocities through the interpolation weights."""
        return self._node_weights @ self.data.qvel[self._node_dofs] * 1000.0

    def wire_points(self) -> np.ndarray:
        """(LOOP_LINKS + 2, 3) wire points from the clamped end (0) to the end inside the shaft, mm."""
        ends = self.data.xpos[self._links[-1]] + self.data.xmat[self._links[-1]].reshape(3, 3)[:, 0] * LINK_MM / 1000
        return np.vstack([self.data.xpos[self._links], ends]) * 1000.0

    def free_segments(self) -> np.ndarray:
        """(L, 2, 3) the wire's links outside the shaft, as segments between their end points, mm."""
        points = self.wire_points()
        free = self.model.geom_contype[self._wires] != 0
        return np.stack([points[:-1][free], points[1:][free]], axis=1)

    def band_points(self) -> np.ndarray:
        """(192, 3) points on the band's outer surface (8 rows 1 mm apart x 24 angles), mm."""
        return self._band @ self.tube_vertices()

    def tip(self) -> np.ndarray:
        """(3,) commanded tool-tip position, mm."""
        return tool_pose(RCM, self.ptsdc[:4])[:3, 3]

    def shaft_touches_tube(self) -> bool:
        """Whether the (non-colliding) shaft reaches the tube's outer surface vertices."""
        pose = tool_pose(RCM, self.ptsdc[:4])
        shaft = np.stack([pose[:3, 3], pose[:3, 3] - pose[:3, 2] * SHAFT_LENGTH_MM])[None]  # (1, 2, 3)
        return bool(segment_distance(self.tube_vertices()[self._outer], shaft).min() <= SHAFT_RADIUS_MM + 0.5)

    def _obs(self) -> dict[str, np.ndarray]:
        verts = self.tube_vertices()
        return {
            "cavity_tracking_positions_normalized": _normalised(verts[self._cavity], CAVITY_BOUNDS),
            "loop_tracking_positions_normalized": _normalised(self.wire_points()[list(LOOP_TRACKING)], LOOP_BOUNDS),
            "marking_tracking_positions_normalized": _normalised(self._marking @ verts, MARKING_BOUNDS),
            "loop_tpsdc_state": self.ptsdc.copy(), "loop_tpsdc_velocity": self.ptsdc_velocity.copy(),
        }

    # -- gymnasium API --------------------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self._path = None
        for _ in range(MAX_RESETS):
            start = START_PTSD + self.np_random.uniform(-1, 1, 4) * START_NOISE
            closure = float(self.np_random.uniform(0.0, 1.0))
            tip = tool_pose(RCM, start)[:3, 3]
            if np.any(tip < WORKSPACE[0]) or np.any(tip > WORKSPACE[1]):
                continue
            if self._settle(start, closure):
                break
        else:
            logger.warning("no solvable start in %d draws; the episode starts from the last one", MAX_RESETS)
        self.ptsdc, self.ptsdc_velocity = np.append(start, closure), np.zeros(5)
        self._distance = self._loop_band_distance()
        return self._obs(), {"is_success": False}

    def _settle(self, start: np.ndarray, closure: float) -> bool:
        """From the built (open) state, carry the loop to `start` and close it to `closure` at the rate limit, then
        let it rest. Returns whether the start is solvable: finite, and the wire clear of the tube."""
        mujoco.mj_resetData(self.model, self.data)
        self._set_tool(START_PTSD)
        mujoco.mj_forward(self.model, self.data)
        self._set_closure(0.0)
        total = SETTLE_STEPS * self.substeps
        for k in range(1, total + 1):
            w = min(1.0, 2 * k / total)
            self._set_tool(START_PTSD + w * (start - START_PTSD))
            self._set_closure(min(closure, MAX_CLOSURE_STEP * k / self.substeps))
            mujoco.mj_step(self.model, self.data)
        clear = segment_distance(self.tube_vertices()[self._outer], self.free_segments()).min() > CONTACT_MM
        return bool(np.isfinite(self.data.qpos).all()) and clear

    def _loop_band_distance(self) -> float:
        """Distance between the free wire's centre of mass and the band's, mm (the reward's d)."""
        segments = self.free_segments()
        loop = segments.mean(axis=(0, 1)) if len(segments) else self.tip()
        return float(np.linalg.norm(loop - self.band_points().mean(axis=0)))

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict[str, Any]]:
        """Advance one control period (0.1 s). action: (5,) [pan, tilt, spin (deg), depth (mm), closure], clipped to
        the action box; non-finite entries keep the previous value. Raises ValueError for a wrong shape."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (5,):
            raise ValueError(f"action must have shape (5,), got {action.shape}")
        previous = self.ptsdc.copy()
        target = np.where(np.isfinite(action), np.clip(action, PTSDC_LOW, PTSDC_HIGH), previous)
        target[4] = np.clip(target[4], previous[4] - MAX_CLOSURE_STEP, previous[4] + MAX_CLOSURE_STEP)
        ptsd, flags = apply_limits(previous[:4], target[:4], PTSDC_LOW[:4], PTSDC_HIGH[:4], RCM, WORKSPACE)
        self.ptsdc = np.append(ptsd, target[4])
        self.ptsdc_velocity = (self.ptsdc - previous) / CONTROL_DT
        path, self._path = self._path, None

        def set_targets(w: float) -> None:
            q = point_on_path(previous, self.ptsdc, path, w)
            self._set_tool(q[:4])
            self._set_closure(float(np.clip(q[4], 0.0, 1.0)))

        diverged = advance(self.model, self.data, self.substeps, self.interpolate, set_targets)
        reason = "non-finite or unstable state" if diverged else ""
        if not diverged and np.abs(self.data.qvel).max(initial=0.0) > MAX_SPEED:
            diverged, reason = True, f"a velocity above {MAX_SPEED:.0f} m/s or rad/s"
        overlap = 0.0 if diverged else band_overlap(self.band_points(), self.free_segments())
        closure = float(self.ptsdc[4])
        success = not diverged and is_success(closure, overlap)
        distance = self._distance if diverged else self._loop_band_distance()
        terms = {"distance": -0.05 * distance / DISTANCE_SCALE_MM,
                 "delta_distance": -100.0 * (distance - self._distance) / DISTANCE_SCALE_MM,
                 "shaft_contact": -0.05 * float(not diverged and self.shaft_touches_tube()),
                 "overlap": overlap, "closed_around_band": 6.0 * closure * overlap,
                 "closure": -0.1 * closure, "success": 100.0 * success}
        self._distance = distance
        info = {"is_success": success, "diverged": diverged, "diverged_reason": reason, "overlap": overlap,
                "closure": closure, "reward_terms": terms, "limit_flags": flags}
        obs = self._obs()
        if diverged:  # the episode ends here; keep what the caller stores finite
            obs = {k: np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0) for k, v in obs.items()}
        return obs, float(sum(terms.values())), success, diverged, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        shift = (self.band_points().mean(axis=0) - self._band_rest) / 1000.0  # the painted band follows the tube
        self.data.geom_xpos[self._band_tiles] = self.model.geom_pos[self._band_tiles] + shift
        return super().render()
