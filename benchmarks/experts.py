"""Scripted demonstrators: success rate over 50 seeded episodes and what they do (issue 4).

    python benchmarks/experts.py [--task btm] [--episodes 50]

Episode i starts from reset seed i and draws its style (strategy, gain, delay, ...) from default_rng(i).
"""

import argparse
import time
from collections import Counter

import numpy as np

import mpdiff.envs  # noqa: F401  (sets the headless rendering backend before mujoco loads)
from mpdiff.tasks import EXPERT_TASKS, TASKS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="btm", choices=EXPERT_TASKS)
    parser.add_argument("--episodes", type=int, default=50)
    args = parser.parse_args()
    task = TASKS[args.task]
    env, expert_cls, max_steps = task.env_class()(), task.expert_class(), task.max_steps
    successes, lengths, strategies = 0, [], Counter()
    start = time.perf_counter()
    for seed in range(args.episodes):
        obs, _ = env.reset(seed=seed)
        expert = expert_cls(env, np.random.default_rng(seed))
        for step in range(max_steps):  # noqa: B007 (the count is used after the loop)
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            if terminated or truncated:
                break
        successes += info["is_success"]
        lengths.append(step + 1)
        strategies[expert.style.strategy, info["is_success"]] += 1
    elapsed = time.perf_counter() - start
    print(f"{args.task}: {successes}/{args.episodes} successful ({successes / args.episodes:.0%}), episode length "
          f"{np.min(lengths)} / {np.mean(lengths):.1f} / {np.max(lengths)} steps (min / mean / max), "
          f"{elapsed / args.episodes:.2f} s per episode")
    print("strategy, success -> episodes:", dict(strategies))


if __name__ == "__main__":
    main()
