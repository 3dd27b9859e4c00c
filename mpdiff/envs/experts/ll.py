"""A scripted Ligating Loop demonstrator that moves like a person with a gamepad (reference-lapgym-tasks.md §5.2,
§7): it opens the loop, centres it on the tube axis beyond the free end, slides it along the axis until the tip is
level with the band, and closes it there.

Steering treats the loop as rigidly held: the free wire's centre of mass (privileged, from the simulator) is
moved with a kinematic Jacobian with respect to pan, tilt and depth; spin stays put. Closing tightens the loop
towards the tip (the contact is frictionless), which is why the tip, not the loop, is aimed at the band. Human
traits: the gamepad's velocity limits (20 deg/s, 20 mm/s, one closure index per step), a reaction delay, a ramped
stick, pauses, noise, a per-episode gain and aim point, and two strategies: close only after the slide
("close_after") or start closing during its last part ("close_while_sliding").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpdiff.envs.kinematics import tool_pose
from mpdiff.envs.ll import CONTROL_DT, PTSDC_HIGH, PTSDC_LOW, RCM, LigatingLoopEnv

V_MAX = np.array([20.0, 20.0, 20.0, 20.0, 1 / 5.4])  # deg/s, deg/s, deg/s, mm/s; closure: one index (1/54) per step
STRATEGIES = ("close_after", "close_while_sliding")
PRE_Z_MM = 62.0  # the loop's centre on the tube axis this high before the slide: clear of the end (z = 50)
OPEN_ENOUGH = 0.12  # closure below which the loop is wide enough to pass over the tube
SLIDE_STEP_MM = 2.5  # how far ahead of the loop's centre the slide aims per step
CLOSE_WHILE_SLIDING_MM = 4.0  # the sliding closer starts closing this far (tip z) above its aim


@dataclass
class Style:
    """One episode's way of moving, drawn per episode."""

    strategy: str
    gain: float  # fraction of the Jacobian step commanded per step
    delay: int  # steps between seeing and acting
    ramp: float  # stick smoothing, 0 (jumps) .. 1 (never moves)
    pause_prob: float  # chance per step to start a pause
    noise: float  # stick noise, fraction of V_MAX
    aim_z_mm: float  # tip height at which the loop is closed, inside the band z in (35, 43)
    open_first: bool  # open the loop before moving (else while moving)

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Style:
        return cls(strategy=str(rng.choice(STRATEGIES)), gain=float(rng.uniform(0.35, 0.8)),
                   delay=int(rng.integers(0, 3)), ramp=float(rng.uniform(0.2, 0.5)),
                   pause_prob=float(rng.uniform(0.0, 0.03)), noise=float(rng.uniform(0.02, 0.06)),
                   aim_z_mm=float(rng.uniform(37.5, 40.5)), open_first=bool(rng.random() < 0.5))


def _point_jacobian(ptsd: np.ndarray, point_local: np.ndarray) -> np.ndarray:
    """(3, 3) d(point, mm) / d(pan, tilt, depth) for a point fixed in the tool frame (finite differences)."""
    base = (tool_pose(RCM, ptsd) @ point_local)[:3]
    jac = np.zeros((3, 3))
    for column, i in enumerate((0, 1, 3)):
        dq = np.zeros(4)
        dq[i] = 0.5
        jac[:, column] = ((tool_pose(RCM, ptsd + dq) @ point_local)[:3] - base) / 0.5
    return jac


class LLExpert:
    """Call `act(obs)` once per control step after `env.reset`; returns the absolute action (5,)."""

    def __init__(self, env: LigatingLoopEnv, rng: np.random.Generator) -> None:
        self.env, self.rng = env.unwrapped, rng
        self.style = Style.sample(rng)
        self.q = self.env.ptsdc.copy()
        self.velocity = np.zeros(5)
        self.seen: list[np.ndarray] = []
        self.phase = "open"
        self.pause_left = 0

    def _loop_centre(self) -> np.ndarray:
        segments = self.env.free_segments()
        return segments.mean(axis=(0, 1)) if len(segments) else self.env.tip()

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        s = self.style
        self.seen.append(self._loop_centre())
        centre = self.seen[max(0, len(self.seen) - 1 - s.delay)]  # a delayed view of the scene
        tip = tool_pose(RCM, self.q[:4])[:3, 3]
        closure = self.q[4]
        if self.phase == "open" and closure <= OPEN_ENOUGH:
            self.phase = "approach"
        if self.phase == "approach" and np.linalg.norm(centre - [0.0, 0.0, PRE_Z_MM]) < 3.0:
            self.phase = "slide"
        if self.phase == "slide" and tip[2] <= s.aim_z_mm + 0.5:
            self.phase = "close"
        goal, closure_goal = centre, closure
        if self.phase in ("open", "approach"):
            closure_goal = 0.0
            if self.phase == "approach" or not s.open_first:
                goal = np.array([0.0, 0.0, PRE_Z_MM])
        elif self.phase == "slide":  # along the axis; the centre's x, y back onto it
            goal = np.array([0.0, 0.0, centre[2] - SLIDE_STEP_MM])
            if s.strategy == "close_while_sliding" and tip[2] < s.aim_z_mm + CLOSE_WHILE_SLIDING_MM:
                closure_goal = 0.3
        else:
            goal = np.array([0.0, 0.0, centre[2]]) + np.array([0.0, 0.0, s.aim_z_mm - tip[2]])
            closure_goal = 1.0
        centre_local = np.linalg.solve(tool_pose(RCM, self.q[:4]), np.append(centre, 1.0))
        step = np.zeros(5)
        step[[0, 1, 3]] = np.linalg.lstsq(_point_jacobian(self.q[:4], centre_local), goal - centre, rcond=None)[0]
        step[4] = closure_goal - closure
        command = np.clip(s.gain * step / CONTROL_DT, -V_MAX, V_MAX)
        command[4] = np.clip(step[4] / CONTROL_DT, -V_MAX[4], V_MAX[4])  # the closure buttons are on or off
        if self.pause_left > 0:
            self.pause_left -= 1
            command[:] = 0.0
        elif self.rng.random() < s.pause_prob:
            self.pause_left = int(self.rng.integers(2, 6))
        command[:4] += self.rng.normal(0.0, 1.0, 4) * s.noise * V_MAX[:4] * (command[:4] != 0)
        self.velocity = np.clip(s.ramp * self.velocity + (1 - s.ramp) * command, -V_MAX, V_MAX)
        self.velocity[4] = command[4]
        self.q = np.clip(self.q + self.velocity * CONTROL_DT, PTSDC_LOW, PTSDC_HIGH)
        return self.q.copy()
