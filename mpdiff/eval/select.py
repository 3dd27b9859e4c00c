"""Checkpoint selection by closed-loop success: the hook `mpdiff train` calls every train.eval_every steps on a
run with a --task (reference-mpd.md §3.6: the authors keep the model that does best in the environment).

The rollouts reset episode i with seed SELECT_RESET_SEED + i and draw their sampling noise from SELECT_SEED + the
training seed, so neither the scenes nor the draws that choose a run's `best` checkpoint are those of
`mpdiff eval` (reset seeds 1000 + i by default, noise seed 0..) or of the demonstrations (reset seeds 0, 1, ...),
and the evaluation measures the checkpoint on unseen episodes. (The obstacle-avoidance scene is the same in every
episode; there only the policy's noise differs.)
"""

from __future__ import annotations

import time

from mpdiff.agent import Agent
from mpdiff.data.normalize import Normalizer
from mpdiff.data.spec import DatasetSpec
from mpdiff.eval.evaluate import mode_summary
from mpdiff.eval.rollout import RolloutConfig, rollout
from mpdiff.policies.base import Policy
from mpdiff.tasks import task_view
from mpdiff.train import EvalHook, RunConfig

SELECT_SEED = 1_000_000
SELECT_RESET_SEED = 500_000


def selection_score(successes: int, episodes: int, entropy: float | None, min_entropy: float) -> float:
    """Success rate in [0, 1]; with modes (obstacle avoidance) times min(1, entropy / min_entropy), entropy
    normalised to [0, 1], plus 0.001 * entropy so that equal scores go to the more varied checkpoint.

    A checkpoint must reach both: one that succeeds every time in one way scores 0, and above min_entropy (the oa
    goal's 0.7) more modes no longer buy successes (docs/experiments/obstacle-avoidance.md measures the choice)."""
    rate = successes / episodes
    if entropy is None:
        return rate
    weight = min(1.0, entropy / min_entropy) if min_entropy > 0 else 1.0
    return rate * weight + 1e-3 * entropy


def selection_hook(cfg: RunConfig, workers: int = 2) -> EvalHook | None:
    """The closed-loop checkpoint selection that a run's config asks for (a task and train.eval_every > 0), with
    `workers` environment processes; None when it asks for none (`best` is then chosen by validation loss)."""
    if not (cfg.task and cfg.train.eval_every):
        return None
    return rollout_hook(cfg.task, cfg.dataset, episodes=cfg.train.eval_episodes, workers=workers, seed=cfg.train.seed,
                        min_entropy=cfg.train.eval_min_entropy)


def rollout_hook(task: str, spec: DatasetSpec, *, episodes: int, workers: int, seed: int,
                 min_entropy: float) -> EvalHook:
    """An eval hook for `mpdiff.train.train`: hook(ema_policy, normalizer, step) runs `episodes` rollouts of
    `task` and returns {"score" (selection_score with min_entropy, train.eval_min_entropy), "success_rate",
    "successes", "episodes", "wall_s"} (plus "mode_entropy" and "distinct_modes" on obstacle avoidance)."""

    def hook(policy: Policy, normalizer: Normalizer, step: int) -> dict:
        start = time.perf_counter()
        agent = Agent(policy, normalizer, spec)
        cfg = RolloutConfig(task=task, episodes=episodes, seed=SELECT_SEED + seed, reset_seed=SELECT_RESET_SEED,
                            workers=workers)
        done = rollout(agent, cfg, progress=False)
        successes = sum(ep.success for ep in done)
        out: dict = {"success_rate": successes / episodes, "successes": successes, "episodes": episodes}
        view = task_view(task)
        modes = mode_summary([view.results(ep.infos) | {"success": ep.success} for ep in done])
        out |= {k: modes[k] for k in ("mode_entropy", "distinct_modes") if k in modes}
        return {"score": selection_score(successes, episodes, modes.get("mode_entropy"), min_entropy), **out,
                "wall_s": time.perf_counter() - start}

    return hook
