"""The registries are the one home of their facts: gymnasium, the command line and the envs agree with them."""

import argparse
import re

import gymnasium
import numpy as np
import pytest

import mpdiff.envs
from mpdiff.cli import _build_parser
from mpdiff.data.spec import DatasetSpec, load_spec
from mpdiff.tasks import EXPERT_TASKS, TASKS, Task, task_view


def test_every_registered_mpdiff_env_is_a_task_with_its_time_limit() -> None:
    assert mpdiff.envs.TASKS is TASKS
    registered = {k: v for k, v in gymnasium.registry.items() if k.startswith("mpdiff/")}
    assert set(registered) == {t.env_id for t in TASKS.values()}
    for task in TASKS.values():
        assert isinstance(task, Task) and task.name in TASKS
        spec = registered[task.env_id]
        assert spec.max_episode_steps == task.max_steps and spec.entry_point == task.entry_point
        assert mpdiff.envs.make(task.name).spec.max_episode_steps == task.max_steps


def _task_choices(parser: argparse.ArgumentParser) -> dict[str, tuple]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = {}
    for name, command in sub.choices.items():
        for action in command._actions:
            if "--task" in action.option_strings:
                out[name] = tuple(action.choices)
    return out


def test_every_task_option_of_the_command_line_lists_the_registry() -> None:
    choices = _task_choices(_build_parser())
    assert set(choices) == {"train", "info", "eval", "eval-demos", "demos", "quickstart", "convert"}
    for command, names in choices.items():
        # recording needs a scripted demonstrator (quickstart takes --data for the others)
        assert names == (EXPERT_TASKS if command == "demos" else tuple(TASKS)), command
    assert set(EXPERT_TASKS) == {n for n, t in TASKS.items() if t.expert is not None} and "oa" not in EXPERT_TASKS


@pytest.mark.parametrize("name", sorted(TASKS))
def test_the_env_the_metrics_and_the_dataset_read_one_dt(name: str, tmp_path) -> None:
    task = TASKS[name]
    module = __import__(task.entry_point.split(":")[0], fromlist=["CONTROL_DT"])
    assert task.dt == module.CONTROL_DT
    assert task_view(name).dt == task.dt
    spec = load_spec(tmp_path, name)  # no dataset.yaml here: the registry's description
    assert isinstance(spec, DatasetSpec) and spec.dt == task.dt and spec.action_key == task.dataset["action_key"]
    env = task.env_class()()
    obs, _ = env.reset(seed=0)
    _, _, _, _, info = env.step(task.view().commanded(obs))
    assert set(task.info_keys) <= set(info)  # the evaluation records these; a missing one fails the episode
    assert task.view().results([info] * 2)  # the task's own numbers (distances, mode), read without sniffing
    if task.extras is not None:
        assert set(task.extras(env)) & set(task.view().needs)
    env.close()


def test_an_unknown_task_is_named_with_the_known_ones() -> None:
    with pytest.raises(ValueError, match="unknown task 'lc'; known: btm, rt, rt_wide, glt, ll, oa"):
        task_view("lc")


def test_the_policy_names_of_the_command_line_are_the_registrys() -> None:
    from mpdiff.policies import POLICY_NAMES
    from mpdiff.policies.registry import POLICIES

    assert tuple(POLICIES) == (*POLICY_NAMES, "mpd_cm")  # the one-step MPD: mpdiff distill, or consistency training
    sub = next(a for a in _build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    choices = {command: tuple(next(a for a in sub.choices[command]._actions if "--policy" in a.option_strings).choices)
               for command in ("train", "quickstart")}
    assert choices == {"train": tuple(POLICIES), "quickstart": POLICY_NAMES}


def _documented_observations(doc: str) -> dict[str, tuple[int, ...]]:
    """key -> shape from the docstring's observation table (a row may name several keys: "a, b")."""
    section = doc.split("## Observation Space")[1].split("\n## ")[0]
    rows = re.findall(r"^\| ([\w, ]+) \| \((\d+),\) \|", section, re.M)
    return {key.strip(): (int(n),) for keys, n in rows for key in keys.split(",")}


def _documented_action_box(doc: str) -> tuple[list[float], list[float]]:
    section = doc.split("## Action Space")[1].split("\n## ")[0]
    rows = re.findall(r"^\| \d \| [^|]+ \| \[([-\d.]+), ([-\d.]+)\] \|", section, re.M)  # a table (BTM)
    if not rows:  # or prose: "clipped to [a, b] x [c, d] x ..." (RT)
        rows = re.findall(r"\[([-\d.]+), ([-\d.]+)\]", section.split("clipped to")[1].split(";")[0])
    return [float(lo) for lo, _ in rows], [float(hi) for _, hi in rows]


@pytest.mark.parametrize("name", ["btm", "rt"])
def test_the_env_docstring_tables_match_the_spaces(name: str) -> None:
    task = TASKS[name]
    module = __import__(task.entry_point.split(":")[0], fromlist=["__doc__"])
    env = task.env_class()()
    assert _documented_observations(module.__doc__) == {k: s.shape for k, s in env.observation_space.spaces.items()}
    low, high = _documented_action_box(module.__doc__)
    np.testing.assert_array_equal(low, env.action_space.low)
    np.testing.assert_array_equal(high, env.action_space.high)
    env.close()
