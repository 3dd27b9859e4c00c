"""Where an obstacle-avoidance policy's closed-loop episodes fail, plan by plan (issue 15).

    python benchmarks/oa_plans.py RUN [--checkpoint best|last] [--episodes 16] [--reset-seed 7000]

Runs episodes of `oa` in this process (one env, the policy's t_act, sampling seed = episode index) and records,
at every re-plan, the lateral displacement the sampled chunk plans (x at its end minus x now, mm) and where the
tool is (x, y in mm). Prints each failed episode's plans, then the success count, how often the second plan
reverses the first (a policy that does not commit at the start) and the mean magnitude of the first two plans.
Use exploration reset seeds (7000 + i by default), not the held-out 5000 + i of the results.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch

import mpdiff
import mpdiff.envs  # noqa: F401  (registers the environments)


def episode(agent, seed: int, t_act: int) -> tuple[bool, list[tuple[int, int, int]]]:  # noqa: ANN001
    """One episode: success and the plans as (lateral mm, x mm, y mm) at each re-plan."""
    env = gym.make("mpdiff/ObstacleAvoidance-v0")
    obs, _ = env.reset(seed=seed)
    pos, act = [obs["agent_pos"].copy()] * 3, [obs["agent_pos"].copy()] * 3  # at rest: commanded = measured
    generator = torch.Generator().manual_seed(seed)
    plans: list[tuple[int, int, int]] = []
    while True:
        commanded = np.array(act[-3:])
        commanded[-1] = np.nan  # the current step's action is what the policy is asked for
        chunk = agent.act({"agent_pos": np.array(pos[-3:]), "action": commanded}, generator=generator)
        x, y = 1000 * pos[-1]
        plans.append((round(1000 * chunk[-1, 0] - x), round(x), round(y)))
        for a in chunk[:t_act]:
            act[-1] = a
            obs, _, terminated, truncated, info = env.step(a)
            pos.append(obs["agent_pos"].copy())
            act.append(a)
            if terminated or truncated:
                env.close()
                return bool(info.get("is_success")), plans


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="an OA run directory")
    parser.add_argument("--checkpoint", default="best", choices=("best", "last"))
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--reset-seed", type=int, default=7000, help="episode i resets with this + i")
    args = parser.parse_args()
    torch.set_num_threads(1)
    agent = mpdiff.load(args.run, checkpoint=args.checkpoint)
    t_act = agent.policy.config.t_act
    results = [episode(agent, args.reset_seed + i, t_act) for i in range(args.episodes)]
    for i, (success, plans) in enumerate(results):
        if not success:
            print(f"failed episode {i}: (planned lateral, x, y) mm:", plans)
    firsts = [p for _, p in results if len(p) > 1 and abs(p[0][0]) > 5 and abs(p[1][0]) > 5]
    reversed_ = sum(np.sign(p[0][0]) != np.sign(p[1][0]) for p in firsts)
    print(f"{args.run} ({args.checkpoint}): success {sum(s for s, _ in results)}/{len(results)}, reset seeds "
          f"{args.reset_seed} + i; second plan reverses the first in {reversed_}/{len(firsts)}; mean |lateral| of "
          f"the first plan {np.mean([abs(p[0][0]) for _, p in results]):.1f} mm, of the second "
          f"{np.mean([abs(p[1][0]) for _, p in results if len(p) > 1]):.1f} mm")


if __name__ == "__main__":
    main()
