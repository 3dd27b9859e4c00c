"""Control steps per second of the simulated tasks, one process, state observations, with and without rendering
(issue 4: BTM at least 60 and RT at least 100 steps/s; issue 18: GLT and LL at least 30).

    python benchmarks/env_speed.py [--tasks btm rt glt ll] [--steps 200]

Each task replays its scripted demonstrator (reset seeds 0, 1, ... until --steps steps), so the tools move as in
the demonstrations and the tissue keeps moving; only `env.step` (and `env.render`) is timed, not the expert.
Run it with OMP_NUM_THREADS=1 and nothing else on the cores; the machine and its load are printed.
"""

import argparse
import os
import time

import numpy as np

import mpdiff.envs  # noqa: F401  (sets the headless rendering backend before mujoco loads)
from mpdiff.runtime import cpu_model
from mpdiff.tasks import EXPERT_TASKS, TASKS


def measure(name: str, render: bool, steps: int) -> float:
    """Control steps per second of task `name` over `steps` expert-driven steps."""
    task = TASKS[name]
    env = task.env_class()(render_mode="rgb_array" if render else None)
    elapsed, done, seed = 0.0, 0, 0
    while done < steps:
        obs, _ = env.reset(seed=seed)
        expert = task.expert_class()(env, np.random.default_rng(seed))
        for _ in range(task.max_steps):
            action = expert.act(obs)
            start = time.perf_counter()
            obs, _, terminated, truncated, _ = env.step(action)
            if render:
                env.render()
            elapsed += time.perf_counter() - start
            done += 1
            if terminated or truncated or done >= steps:
                break
        seed += 1
    env.close()
    return done / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(EXPERT_TASKS), choices=EXPERT_TASKS)
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    print(f"machine: {cpu_model()}, load average {os.getloadavg()[0]:.2f}")
    for task in args.tasks:
        for render in (False, True):
            print(f"{task} {'with' if render else 'without'} rendering (256x256): "
                  f"{measure(task, render, args.steps):.1f} control steps/s")


if __name__ == "__main__":
    main()
