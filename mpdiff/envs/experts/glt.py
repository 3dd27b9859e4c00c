"""A scripted Grasp Lift Touch demonstrator that moves like a person with a gamepad (reference-lapgym-tasks.md
§4.3, §7): the grasper goes to a point in front of an infundibulum vertex, into it, closes its jaw, and lifts the
infundibulum (further if the target stays hidden); once the target shows, the cauter's hook goes to a point in
front of it along its shaft and then onto it. A lost grasp is retried: open, approach, close again.

Steering uses the instruments' kinematics (Jacobians of the jaw centre and of the hook's point with respect to
pan, tilt and depth) and privileged vertex positions. Human traits: the gamepad's velocity limits (15 deg/s pan
and tilt, 25 deg/s spin, 25 mm/s depth, 20 deg/s jaw), a reaction delay, a ramped stick, pauses, noise, a
per-episode gain, the grasped vertex, and one of six strategies: the lift direction (back over the fundus, to the
left or to the right) times the approach order (the cauter waits for the target to show, or comes close while the
gallbladder is lifted).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mpdiff.envs.glt import (
    CAUTER_RCM,
    CONTROL_DT,
    GRASP,
    INFUNDIBULUM,
    JAW_LIMITS_DEG,
    LIFT,
    NX,
    NY,
    NZ,
    POINTS_MM,
    PTSD_HIGH,
    PTSD_LOW,
    TARGET_MM,
    TOUCH,
    GraspLiftTouchEnv,
)

V_MAX = np.array([15.0, 15.0, 25.0, 25.0, 20.0, 15.0, 15.0, 25.0, 25.0])  # reference §4.3, per action entry
LIFTS = {"back": np.array([0.0, -25.0, 30.0]), "left": np.array([-25.0, -10.0, 30.0]),
         "right": np.array([25.0, -10.0, 30.0])}  # mm, from where the vertex was grasped
ORDERS = ("sequential", "parallel")
STRATEGIES = tuple(f"{lift}_{order}" for lift in LIFTS for order in ORDERS)
LOW = np.concatenate([PTSD_LOW, [JAW_LIMITS_DEG[0]], PTSD_LOW])  # (9,) what the instruments accept
HIGH = np.concatenate([PTSD_HIGH, [JAW_LIMITS_DEG[1]], PTSD_HIGH])
OPEN_DEG = 45.0
PRE_GRASP_MM, HOVER_MM = 12.0, 20.0  # the approach points lie this far in front along the shaft
MAX_LIFT_SCALE = 1.6  # lifting further when the target stays hidden stops here (the tissue tears at 1.5 strain)


def grasp_candidates() -> tuple[int, ...]:
    """Top-layer infundibulum vertices of the inner columns: where a person would grasp."""
    top = [(ix * NY + iy) * NZ + NZ - 1 for ix in range(1, NX - 1) for iy in range(NY)]
    return tuple(i for i in top if i in INFUNDIBULUM)


@dataclass
class Style:
    strategy: str
    vertex: int  # the grasped vertex
    lift_jitter: np.ndarray  # (3,) mm added to the lift offset
    gain: float
    delay: int
    ramp: float
    pause_prob: float
    noise: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Style:
        return cls(strategy=str(rng.choice(STRATEGIES)), vertex=int(rng.choice(grasp_candidates())),
                   lift_jitter=rng.uniform(-4.0, 4.0, 3), gain=float(rng.uniform(0.4, 0.9)),
                   delay=int(rng.integers(0, 3)), ramp=float(rng.uniform(0.2, 0.5)),
                   pause_prob=float(rng.uniform(0.0, 0.03)), noise=float(rng.uniform(0.02, 0.06)))


def _jacobian(point: Callable[[np.ndarray], np.ndarray], q: np.ndarray, dofs: list[int]) -> np.ndarray:
    """(3, len(dofs)) d point / d q[dofs] by finite differences; point maps a tool state to (3,) mm."""
    base = point(q)
    jac = np.zeros((3, len(dofs)))
    for k, i in enumerate(dofs):
        dq = np.zeros_like(q)
        dq[i] = 0.5
        jac[:, k] = (point(q + dq) - base) / 0.5
    return jac


def _towards(point: Callable[[np.ndarray], np.ndarray], q: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """(len(q),) the change of pan, tilt and depth (entries 0, 1, 3) that would bring point(q) to goal."""
    step = np.zeros_like(q)
    step[[0, 1, 3]] = np.linalg.lstsq(_jacobian(point, q, [0, 1, 3]), goal - point(q), rcond=None)[0]
    return step


class GLTExpert:
    """Call `act(obs)` once per control step after `env.reset`; returns the absolute action (9,)."""

    def __init__(self, env: GraspLiftTouchEnv, rng: np.random.Generator) -> None:
        self.env, self.rng = env, rng
        self.style = Style.sample(rng)
        self.lift_dir, self.order = self.style.strategy.split("_")
        self.q = np.concatenate([env.gripper, env.cauter])
        self.velocity = np.zeros(9)
        self.seen: list[dict] = []
        self.mode, self.mode_steps = "reach", 0
        self.lift_scale, self.lift_from = 1.0, POINTS_MM[self.style.vertex]
        self.touching = False
        self.pause_left = 0

    def _set_mode(self, mode: str) -> None:
        self.mode, self.mode_steps = mode, 0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        s = self.style
        self.seen.append(obs)
        seen = self.seen[max(0, len(self.seen) - 1 - s.delay)]  # a delayed view of the scene
        phase = int(seen["phase"][0])
        step = np.zeros(9)
        gripper_goal, jaw_goal = self._gripper_step(phase)
        step[:5] = _towards(lambda g: self.env.jaw_centre(g), self.q[:5], gripper_goal)
        step[4] = jaw_goal - self.q[4]
        step[5:] = _towards(lambda c: self.env.hook_point(c), self.q[5:], self._cauter_goal(phase))
        command = np.clip(s.gain * step / CONTROL_DT, -V_MAX, V_MAX)  # stick deflection as a velocity
        command[4] = np.clip(step[4] / CONTROL_DT, -V_MAX[4], V_MAX[4])  # the jaw button is all or nothing
        if self.pause_left > 0:
            self.pause_left -= 1
            command[:] = 0.0
        elif self.rng.random() < s.pause_prob:
            self.pause_left = int(self.rng.integers(2, 6))
        command += self.rng.normal(0.0, 1.0, 9) * s.noise * V_MAX * (command != 0)
        self.velocity = np.clip(s.ramp * self.velocity + (1 - s.ramp) * command, -V_MAX, V_MAX)
        self.velocity[4] = command[4]
        self.q = np.clip(self.q + self.velocity * CONTROL_DT, LOW, HIGH)
        return self.q.copy()

    def _gripper_step(self, phase: int) -> tuple[np.ndarray, float]:
        """The jaw centre's goal (3,) mm and the jaw angle's goal (deg) for this step, advancing the modes:
        reach (in front of the vertex, jaw open), insert, close, lift; open (and reach again) after a miss."""
        env, q = self.env, self.q[:5]
        self.mode_steps += 1
        jaw_centre, vertex = env.jaw_centre(q), env.vertex_positions()[self.style.vertex]
        shaft = env.jaw_centre(q + [0, 0, 0, 1.0, 0]) - jaw_centre  # unit vector along the shaft (1 mm of depth)
        if self.mode == "reach":
            goal = vertex - PRE_GRASP_MM * shaft
            if np.linalg.norm(jaw_centre - goal) < 3.0 and q[4] >= OPEN_DEG - 5.0:
                self._set_mode("insert")
            return goal, OPEN_DEG
        if self.mode == "insert":
            if np.linalg.norm(jaw_centre - vertex) < 1.5:
                self._set_mode("close")
            return vertex, OPEN_DEG
        if self.mode == "close":
            if q[4] <= JAW_LIMITS_DEG[0] and self.mode_steps > 3 + self.style.delay:
                if phase >= LIFT:
                    self.lift_from, self.lift_scale = vertex.copy(), 1.0
                    self._set_mode("lift")
                else:
                    self._set_mode("open")
            return jaw_centre, JAW_LIMITS_DEG[0]
        if self.mode == "open":
            if q[4] >= OPEN_DEG - 5.0:
                self._set_mode("reach")
            return jaw_centre - 3.0 * shaft, OPEN_DEG
        # lift
        goal = self.lift_from + self.lift_scale * (LIFTS[self.lift_dir] + self.style.lift_jitter)
        if phase == GRASP and self.mode_steps > 3 + self.style.delay:  # the grasp was lost
            self._set_mode("open")
        elif phase == LIFT and np.linalg.norm(jaw_centre - goal) < 2.0 and self.mode_steps > 10:
            self.lift_scale = min(MAX_LIFT_SCALE, self.lift_scale + 0.1)  # still hidden: lift a little further
        return goal, JAW_LIMITS_DEG[0]

    def _cauter_goal(self, phase: int) -> np.ndarray:
        """The hook point's goal (3,) mm: held, in front of the target along the shaft, or on the target."""
        hook = self.env.hook_point(self.q[5:])
        axis = TARGET_MM - CAUTER_RCM[:3]
        hover = TARGET_MM - HOVER_MM * axis / np.linalg.norm(axis)
        if phase >= TOUCH and self.mode == "lift":
            self.touching = self.touching or np.linalg.norm(hook - hover) < 3.0
            return TARGET_MM if self.touching else hover
        self.touching = False
        if self.order == "parallel" and self.mode == "lift":
            return hover + np.array([0.0, 0.0, 10.0])  # close, but above the tissue still being lifted
        return hook
