"""Env factories for the rollout workers in tests. A module of its own with light imports: each worker process
imports it (spawn), and should not pay for torch."""

import time

import gymnasium

import mpdiff.envs as envs

SHORT = 30  # steps per evaluation episode in the tests (the task's limit is 150)


def short_env(task: str, render: bool) -> gymnasium.Env:
    """The task with a short time limit, to keep the tests fast."""
    return envs.make(task, max_episode_steps=SHORT, render_mode="rgb_array" if render else None)


class _Hang(gymnasium.Wrapper):
    def reset(self, **kwargs):  # noqa: ANN003, ANN202
        self.hang = kwargs.get("seed") == 1001  # episode 1 (design.md §5: reset seed 1000 + i)
        return self.env.reset(**kwargs)

    def step(self, action):  # noqa: ANN001, ANN202
        if self.hang:
            time.sleep(600)
        return self.env.step(action)


def hangs_on_second_episode(task: str, render: bool) -> gymnasium.Env:
    """An env whose episode 1 never answers its first chunk (a hung simulator)."""
    return _Hang(short_env(task, render))
