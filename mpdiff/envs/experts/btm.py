"""A scripted BTM demonstrator that moves like a person with a gamepad (reference-lapgym-tasks.md §1.4, §7).

It steers the two corners with a marker Jacobian estimated by probing the simulator (privileged, re-estimated
every few steps), but commands velocities as a person would: at most 25 deg/s and 25 mm/s per DoF (the human
v_max), a reaction delay, a stick that ramps up and down instead of jumping, a per-episode gain that over- or
under-shoots and is corrected, occasional pauses, and one of three strategies per episode: both tools at once,
left first, or right first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpdiff.envs.btm import CONTROL_DT, PD_HIGH, PD_LOW, BimanualTissueManipulationEnv

V_MAX = 25.0  # deg/s (pan) and mm/s (depth): the human demonstrations' limit
STRATEGIES = ("together", "left_first", "right_first")


@dataclass
class Style:
    """One episode's way of moving, drawn per episode."""

    strategy: str
    gain: float  # fraction of the Jacobian step commanded per step: < 1 undershoots, > 1 overshoots
    delay: int  # steps between seeing and acting
    ramp: float  # stick smoothing, 0 (jumps) .. 1 (never moves)
    pause_prob: float  # chance per step to start a pause
    noise: float  # stick noise, fraction of V_MAX

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Style:
        return cls(strategy=str(rng.choice(STRATEGIES)), gain=float(rng.uniform(0.25, 0.8)),
                   delay=int(rng.integers(1, 3)), ramp=float(rng.uniform(0.3, 0.6)),
                   pause_prob=float(rng.uniform(0.0, 0.04)), noise=float(rng.uniform(0.02, 0.08)))


def marker_jacobian(env: BimanualTissueManipulationEnv, q: np.ndarray, probe: float = 2.0) -> np.ndarray:
    """(4, 4) d(marker xy) / d(pd state) around the commanded state q (4,), by simulating small held moves from
    the current state; the state is restored afterwards."""
    snapshot = env.get_state()

    def markers_after(action: np.ndarray) -> np.ndarray:
        env.set_state(snapshot)
        for _ in range(3):
            obs = env.step(action)[0]
        return obs["marker_positions"]

    base = markers_after(q)
    jac = np.zeros((4, 4))
    for i in range(4):
        dq = np.zeros(4)
        dq[i] = probe if q[i] + probe <= np.tile(PD_HIGH, 2)[i] else -probe
        jac[:, i] = (markers_after(q + dq) - base) / dq[i]
    env.set_state(snapshot)
    return jac


class BTMExpert:
    """Call `act(obs)` once per control step after `env.reset`; returns the absolute action (4,)."""

    def __init__(self, env: BimanualTissueManipulationEnv, rng: np.random.Generator, refresh_every: int = 10):
        self.env, self.rng, self.refresh_every = env, rng, refresh_every
        self.style = Style.sample(rng)
        self.q = np.concatenate([env.pd["left"], env.pd["right"]])
        self.velocity = np.zeros(4)
        self.seen: list[dict] = []
        self.jac: np.ndarray | None = None
        self.pause_left = 0
        self.step_count = 0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        s = self.style
        self.seen.append(obs)
        if self.jac is None or self.step_count % self.refresh_every == 0:
            self.jac = marker_jacobian(self.env, self.q)
        self.step_count += 1
        seen = self.seen[max(0, len(self.seen) - 1 - s.delay)]  # a delayed view of the scene
        error = seen["target_positions"] - seen["marker_positions"]  # (4,) mm
        wanted = np.linalg.lstsq(self.jac, error, rcond=None)[0]  # (4,) pd change that would close the gap
        if s.strategy != "together":  # one tool leads until its marker is close, the other then follows
            lead = slice(0, 2) if s.strategy == "left_first" else slice(2, 4)
            follow = slice(2, 4) if s.strategy == "left_first" else slice(0, 2)
            if np.linalg.norm(error[lead]) > 6.0:
                wanted[follow] *= 0.15
        command = np.clip(s.gain * wanted / CONTROL_DT, -V_MAX, V_MAX)  # stick deflection as a velocity
        command[np.abs(command) < 0.6] = 0.0  # a stick's dead zone
        if self.pause_left > 0:
            self.pause_left -= 1
            command[:] = 0.0
        elif self.rng.random() < s.pause_prob:
            self.pause_left = int(self.rng.integers(2, 8))
        command += self.rng.normal(0.0, s.noise * V_MAX, 4) * (command != 0)
        self.velocity = s.ramp * self.velocity + (1 - s.ramp) * command
        self.velocity = np.clip(self.velocity, -V_MAX, V_MAX)
        self.q = np.clip(self.q + self.velocity * CONTROL_DT, np.tile(PD_LOW, 2), np.tile(PD_HIGH, 2))
        return self.q.copy()
