"""Control steps per second of the simulated tasks, one process, state observations, with and without rendering
(issue 4: BTM at least 60 and RT at least 100 steps/s).

    python benchmarks/env_speed.py [--steps 200]

The actions follow a slow sinusoid inside the action box, so the tissue keeps moving.
"""

import argparse
import time

import numpy as np

import mpdiff.envs  # noqa: F401  (sets the headless rendering backend before mujoco loads)
from mpdiff.envs.btm import BimanualTissueManipulationEnv
from mpdiff.envs.rt import RopeThreadingEnv
from mpdiff.runtime import cpu_model


def action(task: str, k: int) -> np.ndarray:
    phase = 2 * np.pi * k / 100
    if task == "btm":
        return np.array([10 * np.sin(phase), -120 + 10 * np.cos(phase), -10 * np.sin(phase), -120 + 10 * np.cos(phase)])
    return np.array([10 * np.sin(phase), 10 * np.cos(phase), 180.0, 50 + 10 * np.sin(phase)])


def measure(task: str, render: bool, steps: int) -> float:
    cls = BimanualTissueManipulationEnv if task == "btm" else RopeThreadingEnv
    env = cls(render_mode="rgb_array" if render else None)
    env.reset(seed=0)
    start = time.perf_counter()
    for k in range(steps):
        env.step(action(task, k))
        if render:
            env.render()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    print(f"machine: {cpu_model()}")
    for task in ("btm", "rt"):
        for render in (False, True):
            print(f"{task} {'with' if render else 'without'} rendering (256x256): "
                  f"{measure(task, render, args.steps):.1f} control steps/s")


if __name__ == "__main__":
    main()
