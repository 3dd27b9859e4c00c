"""Recording scripted demonstrations in the authors' layout (one folder per demonstration, one .npz per key)
with a `dataset.yaml` that `mpdiff train` reads: `mpdiff demos --task btm --num N --out DIR`.

Row k of every key belongs to control step k: the observation before the action, the action commanded at
step k (absolute, raw units; it leads the next observation's commanded state by one step), and for BTM the
tissue's node velocities at that moment (for the tissue-acceleration metric; RT's rope points are observed).
"""

from __future__ import annotations

import multiprocessing as mp
import shutil
import tempfile
from pathlib import Path

import numpy as np
import yaml
from tqdm import tqdm

from mpdiff.errors import InputError
from mpdiff.io import write_bytes_atomic
from mpdiff.tasks import EXPERT_TASKS, TASKS, Task

RETRY_SEED_OFFSET = 1_000_003  # attempt a of episode i uses seed + i + a * offset
MAX_ATTEMPTS = 5


def record_episode(task: str, seed: int, images: bool = False,
                   settle: int | None = None) -> tuple[dict[str, np.ndarray] | None, dict]:
    """One expert episode from reset seed `seed`: the arrays to store (None if it failed) and a summary.

    `settle`: expert steps recorded after the first success (default: the task's `settle_steps`; 0 stops where
    the environment's episode ends)."""
    spec = _expert_task(task)
    env = spec.env_class()(render_mode="rgb_array" if images else None)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    expert = spec.expert_class()(env, rng)
    rows: dict[str, list] = {}
    info = {"is_success": False}
    settle, succeeded_at = spec.settle_steps if settle is None else settle, None
    for step in range(spec.max_steps + settle):
        action = expert.act(obs)
        row = {**obs, "action": action, "time": np.array(step * spec.dt)}
        row |= {name: action[a:b] for name, (a, b) in spec.action_aliases.items()}
        if spec.extras is not None:
            row |= spec.extras(env)
        if images:
            row["rgb"] = env.render()
        for key, value in row.items():
            rows.setdefault(key, []).append(np.asarray(value))
        obs, _, terminated, truncated, info = env.step(action)
        if succeeded_at is None and info["is_success"]:
            succeeded_at = step
        if truncated or (terminated and not info["is_success"]):
            break
        if succeeded_at is not None and step - succeeded_at >= settle:
            break
        if succeeded_at is None and step + 1 >= spec.max_steps:
            break
    env.close()
    summary = {"seed": seed, "steps": step + 1, "success": bool(info["is_success"]), "strategy": expert.style.strategy}
    if not info["is_success"]:
        return None, summary
    return {k: np.stack(v) for k, v in rows.items()}, summary


def _expert_task(task: str) -> Task:
    if task not in EXPERT_TASKS:
        raise InputError(f"--task: demonstrations exist for {', '.join(EXPERT_TASKS)}, not {task!r}")
    return TASKS[task]


def _record_with_retries(args: tuple[str, int, int, bool]) -> tuple[int, dict | None, list[dict]]:
    task, index, seed, images = args
    attempts = []
    for attempt in range(MAX_ATTEMPTS):
        arrays, summary = record_episode(task, seed + index + attempt * RETRY_SEED_OFFSET, images)
        attempts.append(summary)
        if arrays is not None:
            return index, arrays, attempts
    return index, None, attempts


def write_demo(folder: Path, arrays: dict[str, np.ndarray]) -> None:
    """One demonstration folder, written under a temporary name and renamed into place."""
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
    try:
        for key, value in arrays.items():
            np.savez_compressed(tmp / f"{key}.npz", value)
        tmp.chmod(0o755)
        tmp.rename(folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def record_demos(task: str, num: int, out: Path, seed: int = 0, workers: int = 1, images: bool = False,
                 progress: bool = True) -> dict:
    """Record `num` successful expert demonstrations of `task` into `out` (which must not hold data yet).

    Episode i starts from reset seed seed + i; a failed episode is retried with another seed (up to 5 times)
    and counted. An index whose every attempt failed is replaced by the next unused one (num, num + 1, ...), so
    the folder holds `num` demonstrations whenever the expert can give them. Returns a summary: successes,
    failures, `replaced` ({failed index: its replacement}), `missing` (indices left without a demonstration),
    strategies, steps."""
    spec = _expert_task(task)
    if num < 1:
        raise InputError(f"--num: must be >= 1, got {num}")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise InputError(f"--out: {out} is not empty; choose a new folder")
    out.mkdir(parents=True, exist_ok=True)
    attempts: list[dict] = []
    failed: list[int] = []
    indices, next_index = list(range(num)), num
    ctx = mp.get_context("spawn")
    bar = tqdm(total=num, desc=f"demos {task}", unit="demo", disable=not progress)
    with ctx.Pool(workers) if workers > 1 else _Serial() as pool:
        # Rounds: all indices, then replacements for the ones that failed, at most num extra indices in all.
        while indices:
            round_failed = []
            for index, arrays, tries in pool.imap_unordered(_record_with_retries,
                                                            [(task, i, seed, images) for i in indices]):
                attempts += tries
                if arrays is None:
                    round_failed.append(index)
                else:
                    write_demo(out / f"demo_{index:04d}", arrays)
                    bar.update(1)
            failed += sorted(round_failed)
            extra = min(len(round_failed), 2 * num - next_index)
            indices = list(range(next_index, next_index + extra))
            next_index += extra
    bar.close()
    originals = [i for i in failed if i < num]
    replacements = sorted(set(range(num, next_index)) - set(failed))
    replaced = dict(zip(originals, replacements, strict=False))
    missing = originals[len(replacements):]
    description = spec.dataset_spec() | ({"image_keys": ["rgb"]} if images else {})  # cameras: `train --obs rgb`
    write_bytes_atomic(out / "dataset.yaml", yaml.safe_dump(description, sort_keys=False).encode())
    ok = [a for a in attempts if a["success"]]
    summary = {"task": task, "demos": len(ok), "failed_attempts": len(attempts) - len(ok), "replaced": replaced,
               "missing": missing,
               "success_rate": len(ok) / max(1, len(attempts)),
               "strategies": {s: sum(a["strategy"] == s for a in ok) for s in {a["strategy"] for a in ok}},
               "mean_steps": float(np.mean([a["steps"] for a in ok])) if ok else 0.0}
    return summary


def ensure_demos(task: str, num: int, out: Path, seed: int = 0, workers: int = 1,
                 progress: bool = True) -> dict | None:
    """`record_demos` into `out` unless a complete dataset is there: recorded under OUT.partial and renamed when
    complete, so an interrupted recording starts again and a finished one is reused. Returns the recording's
    summary, None when `out` was reused."""
    out = Path(out)
    if (out / "dataset.yaml").exists():
        return None
    tmp = out.with_name(f".{out.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    summary = record_demos(task, num, tmp, seed=seed, workers=workers, progress=progress)
    tmp.rename(out)
    return summary


class _Serial:
    """A stand-in for a process pool when one worker is asked for."""

    def __enter__(self) -> _Serial:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def imap_unordered(self, fn, jobs):  # noqa: ANN001, ANN201
        return map(fn, jobs)
