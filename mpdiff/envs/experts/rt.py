"""A scripted Rope Threading demonstrator that moves like a person with a gamepad (reference-lapgym-tasks.md
§3.2, §7): first it turns the rope to face the eyelet and brings the tip in front of the ring, on its axis, then
it creeps the tip through along the ring's normal, and once the rope is through it pushes straight on.

Steering uses the gripper's kinematics with the rope tip taken as rigidly held (a kinematic Jacobian of the tip
with respect to pan, tilt, spin and depth; spin turns the rope's heading, and pan, tilt and depth both move the
tip and hold it against the sideways swing that the spin gives it). Human traits: the gamepad's velocity limits
(12 deg/s pan and tilt, 25 deg/s spin, 12 mm/s depth), a reaction delay, a ramped stick, pauses, noise, a
per-episode gain, and two strategies: approach from above (lower the tip last) or from the side (lower first).
It backs out and tries again when the tip went past beside the ring, was deflected or took too long.

Why the through phase looks at the rope and not only at the tip: the 5.7 mm ring leaves the 2 mm rope 1.85 mm
off its axis, so the rope touches the rim; a tip that is through then often turns up or sideways beyond the ring,
and judged by the tip alone (as the first version did) it looked like a miss beside the ring: that version backed
out of rope that was through and lost 15 of 50 episodes at 5.7 mm, all by the time limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpdiff.envs.kinematics import tool_pose
from mpdiff.envs.rt import CONTROL_DT, PTSD_HIGH, PTSD_LOW, RCM, RING_CENTRELINE_MM, RopeThreadingEnv, rope_passed

V_MAX = np.array([12.0, 12.0, 25.0, 12.0])  # deg/s, deg/s, deg/s, mm/s
STRATEGIES = ("from_above", "from_side")
PRE_DISTANCE_MM = 12.0  # the pre-threading point lies this far in front of the ring
MIN_PRE_DISTANCE_MM = 6.0  # ... or as little as this where the workspace's edge keeps the gripper from backing off
THROUGH_DISTANCE_MM = 16.0
THREADED_PUSH_MM = 4.0
ALIGN_MM = 0.8  # off the ring's axis at most this much before pushing in (a 5.7 mm ring leaves the rope 1.85 mm)
ADVANCE_MM = 2.5  # a step's push along the axis when on it; less the further off it the tip is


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


def _crossing(points: np.ndarray, centre: np.ndarray, normal: np.ndarray) -> float:
    """Distance (mm) from the ring's axis at which the rope, points (16, 3) mm from the tip, first crosses the
    ring's plane towards the grasp; inf if it does not cross."""
    along = (points - centre) @ normal
    for i in np.flatnonzero((along[:-1] > 0) & (along[1:] <= 0)):
        w = along[i] / (along[i] - along[i + 1])
        point = points[i] + w * (points[i + 1] - points[i])
        return float(np.linalg.norm(point - centre))
    return float("inf")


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
        self.pre_distance_mm = PRE_DISTANCE_MM

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        s = self.style
        if not np.allclose(obs["gripper_tpsd_state"], self.q):
            # the workspace rejected the last move: the stick moves the tool on from where it stayed
            self.q = obs["gripper_tpsd_state"].copy()
            if self.phase == "approach":  # stopped at its edge, the gripper cannot back off: come in closer
                self.pre_distance_mm = max(MIN_PRE_DISTANCE_MM, self.pre_distance_mm - 1.0)
        self.seen.append(obs)
        seen = self.seen[max(0, len(self.seen) - 1 - s.delay)]
        points = seen["rope_tracking_points"].reshape(16, 3)
        tip, held = points[0], points[15]
        centre, normal = self.env.ring()
        heading = tip[:2] - held[:2]
        heading_error = np.degrees(np.arctan2(heading[0] * normal[1] - heading[1] * normal[0], heading @ normal[:2]))
        goal = self._goal(points, centre, normal, heading_error)
        tip_local = np.linalg.solve(tool_pose(RCM, self.q), np.append(tip, 1.0))
        jac = _tip_jacobian(self.q, tip_local)
        step = np.zeros(4)
        step[2] = -heading_error  # spin turns the rope towards the ring's normal
        # pan, tilt and depth move the tip, and make up for the sideways swing of the tip that the spin causes
        step[[0, 1, 3]] = np.linalg.lstsq(jac[:, [0, 1, 3]], goal - tip - jac[:, 2] * step[2], rcond=None)[0]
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

    def _goal(self, points: np.ndarray, centre: np.ndarray, normal: np.ndarray, heading_error: float) -> np.ndarray:
        """Update the phase and return where the rope tip should go next (3,), mm.

        points: (16, 3) rope points as seen (tip first), mm; centre (3,), mm, and unit normal (3,) of the ring;
        heading_error: the rope's heading from the ring's normal, deg."""
        tip = points[0]
        if rope_passed(self.env.rope_points(), centre, normal):
            # threaded: keep pushing (a drooping tip past the ring would otherwise look like a miss beside it)
            self.phase = "threaded"
        pre = centre - self.pre_distance_mm * normal
        if self.phase == "approach" and np.linalg.norm((tip - pre)[:2]) > 4.0:
            # from above: stay 10 mm over the ring height until roughly in front of it; from the side: 3 mm, so
            # that the tip does not catch the ring's rim on the way
            pre = pre + np.array([0.0, 0.0, 10.0 if self.style.strategy == "from_above" else 3.0])
        offset = tip - centre
        along = offset @ normal  # < 0 in front of the ring, > 0 past it
        lateral = np.linalg.norm(offset - along * normal)
        if self.phase == "approach" and np.linalg.norm(tip - pre) < 2.0 and lateral < ALIGN_MM and \
                abs(heading_error) < 6.0:
            self.phase, self.through_steps = "through", 0
        # the tip is past the ring's plane and the rope crosses that plane inside the ring: it is through, wherever
        # the tip turned beyond it
        inside = along > 0 and _crossing(points, centre, normal) < RING_CENTRELINE_MM
        if self.phase == "through":
            self.through_steps += 1
            # went past beside the ring, got deflected or caught: back out and try again
            if along > 0 and not inside or along <= 0 and lateral > 8.0 or self.through_steps > 60:
                self.phase = "approach"
        if self.phase == "threaded" or self.phase == "through" and inside:
            return tip + THREADED_PUSH_MM * normal  # straight on along the ring's axis, not back to a point
        if self.phase == "through":
            # creep along the axis, the more slowly the further the tip is off it, as one does at a small hole
            advance = ADVANCE_MM * max(0.0, 1.0 - lateral / (2 * ALIGN_MM))
            return centre + min(along + advance, THROUGH_DISTANCE_MM) * normal
        return pre
