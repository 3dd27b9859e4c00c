"""A scripted Rope Threading demonstrator that moves like a person with a gamepad (reference-lapgym-tasks.md
§3.2, §7): first it turns the rope to face the eyelet and brings the tip in front of the ring, then it pushes
the tip through along the ring's normal.

Steering uses the gripper's kinematics with the rope tip taken as rigidly held (a kinematic Jacobian of the tip
with respect to pan, tilt and depth; spin turns the rope's heading). Human traits: the gamepad's velocity limits
(12 deg/s pan and tilt, 25 deg/s spin, 12 mm/s depth), a reaction delay, a ramped stick, pauses, noise, a
per-episode gain, and two strategies: approach from above (lower the tip last) or from the side (lower first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpdiff.envs.kinematics import tool_pose
from mpdiff.envs.rt import CONTROL_DT, PTSD_HIGH, PTSD_LOW, RCM, RopeThreadingEnv, rope_passed

V_MAX = np.array([12.0, 12.0, 25.0, 12.0])  # deg/s, deg/s, deg/s, mm/s
STRATEGIES = ("from_above", "from_side")
PRE_DISTANCE_MM = 12.0  # the pre-threading point lies this far in front of the ring
THROUGH_DISTANCE_MM = 16.0
THREADED_PUSH_MM = 4.0


@dataclass
class Style:
    strategy: str
    gain: float
    delay: int
    ramp: float
    pause_prob: float
    noise: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Style:
        return cls(strategy=str(rng.choice(STRATEGIES)), gain=float(rng.uniform(0.4, 0.9)),
                   delay=int(rng.integers(0, 2)), ramp=float(rng.uniform(0.2, 0.5)),
                   pause_prob=float(rng.uniform(0.0, 0.03)), noise=float(rng.uniform(0.02, 0.06)))


def _tip_jacobian(ptsd: np.ndarray, tip_local: np.ndarray) -> np.ndarray:
    """(3, 4) d(tip position, mm) / d(ptsd) for a tip fixed in the tool frame (finite differences)."""
    base = (tool_pose(RCM, ptsd) @ tip_local)[:3]
    jac = np.zeros((3, 4))
    for i, h in enumerate((0.5, 0.5, 0.5, 0.5)):
        dq = np.zeros(4)
        dq[i] = h
        jac[:, i] = ((tool_pose(RCM, ptsd + dq) @ tip_local)[:3] - base) / h
    return jac


class RTExpert:
    """Call `act(obs)` once per control step after `env.reset`; returns the absolute action (4,)."""

    def __init__(self, env: RopeThreadingEnv, rng: np.random.Generator) -> None:
        self.env, self.rng = env, rng
        self.style = Style.sample(rng)
        self.q = env.ptsd.copy()
        self.velocity = np.zeros(4)
        self.seen: list[dict] = []
        self.phase = "approach"
        self.through_steps = 0
        self.pause_left = 0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        s = self.style
        self.seen.append(obs)
        seen = self.seen[max(0, len(self.seen) - 1 - s.delay)]
        points = seen["rope_tracking_points"].reshape(16, 3)
        tip, held = points[0], points[15]
        centre, normal = self.env.ring()
        heading = tip[:2] - held[:2]
        heading_error = np.degrees(np.arctan2(heading[0] * normal[1] - heading[1] * normal[0], heading @ normal[:2]))
        if rope_passed(self.env.rope_points(), centre, normal):
            # threaded: keep pushing (a drooping tip past the ring would otherwise look like a miss beside it)
            self.phase = "threaded"
        pre = centre - PRE_DISTANCE_MM * normal
        if self.phase == "approach" and np.linalg.norm((tip - pre)[:2]) > 4.0:
            # from above: stay 10 mm over the ring height until roughly in front of it; from the side: 3 mm, so
            # that the tip does not catch the ring's rim on the way
            pre = pre + np.array([0.0, 0.0, 10.0 if s.strategy == "from_above" else 3.0])
        if self.phase == "approach" and np.linalg.norm(tip - pre) < 2.0 and abs(heading_error) < 6.0:
            self.phase, self.through_steps = "through", 0
        offset = tip - centre
        lateral = np.linalg.norm(offset - (offset @ normal) * normal)
        if self.phase == "through":
            self.through_steps += 1
            # went past beside the ring, got deflected or caught: back out and try again
            if offset @ normal > 0 and lateral > 3.5 or lateral > 8.0 or self.through_steps > 40:
                self.phase = "approach"
        goal = pre if self.phase == "approach" else centre + THROUGH_DISTANCE_MM * normal
        if self.phase == "threaded":
            goal = tip + THREADED_PUSH_MM * normal  # straight on along the ring's axis, not back to a point
        tip_local = np.linalg.solve(tool_pose(RCM, self.q), np.append(tip, 1.0))
        jac = _tip_jacobian(self.q, tip_local)[:, [0, 1, 3]]  # pan, tilt, depth move the tip
        step = np.zeros(4)
        step[[0, 1, 3]] = np.linalg.lstsq(jac, goal - tip, rcond=None)[0]
        step[2] = -heading_error  # spin turns the rope towards the ring's normal
        gain = s.gain if self.phase == "approach" else 0.6 * s.gain  # push through carefully
        command = np.clip(gain * step / CONTROL_DT, -V_MAX, V_MAX)
        if self.pause_left > 0:
            self.pause_left -= 1
            command[:] = 0.0
        elif self.rng.random() < s.pause_prob:
            self.pause_left = int(self.rng.integers(2, 6))
        command += self.rng.normal(0.0, 1.0, 4) * s.noise * V_MAX * (command != 0)
        self.velocity = np.clip(s.ramp * self.velocity + (1 - s.ramp) * command, -V_MAX, V_MAX)
        self.q = np.clip(self.q + self.velocity * CONTROL_DT, PTSD_LOW, PTSD_HIGH)
        return self.q.copy()
