"""`mpdiff bench`: the paper's protocol as two sweeps and their report.

    OUT/table/                             Table I: every task and policy on the paper's number of demonstrations
                                           (GLT 90, RT 200, BTM 150, LL 135; OA its 74), `seeds` training seeds
    OUT/data_efficiency/                   BTM and RT at 30, 60, 90, 120, 150 and 200 demonstrations
    OUT/NAME/grid.yaml, OUT/NAME/grids.jsonl
                                           the union of every command's grid; each command's own grid
    OUT/report/                            `mpdiff report OUT`: Table I, motion metrics, data efficiency, latency

Every run selects its `best` checkpoint by closed-loop success during training (`eval_episodes` episodes every
`eval_every` steps, on reset seeds of their own) and is evaluated on 100 episodes that neither training nor
selection saw (reset seeds 5000 + i), for the best and the last checkpoint; each evaluation also times 200
batch-1 calls. Both sweeps can be stopped and restarted at any moment, and a bench folder takes more policies or
seeds later (`--policies mpd --seeds 3` after `--seeds 1` adds seeds 1 and 2 of MPD).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mpdiff.errors import InputError

DATA_EFFICIENCY_DEMOS = (30, 60, 90, 120, 150, 200)  # the paper's data-efficiency figure (BTM and RT)
PAPER_TASKS = ("btm", "rt", "glt", "ll", "oa")
OA_DATA_ENV = "MPDIFF_OA_DATA"  # where the authors' obstacle-avoidance demonstrations are, when not --data


@dataclass(frozen=True)
class BenchProfile:
    """What `mpdiff bench --profile NAME` runs beyond the policy and training profile of the same name."""

    eval_every: int  # training steps between closed-loop selection evaluations
    eval_episodes: int  # episodes per selection evaluation
    episodes: int = 100  # final evaluation episodes per checkpoint
    latency_calls: int = 200
    steps: int | None = None  # training steps; None: the profile's (per task)
    record: int | None = None  # demonstrations recorded per scripted task; None: the paper's number
    data_demos: tuple[int, ...] = DATA_EFFICIENCY_DEMOS


# cpu: 5000 training steps (OA 40000), selection every 1000 steps (on OA too, where tasks.yaml says 2000);
# paper: 50000 steps, every 5000 on 100 episodes, as the paper evaluates every 100 of its 3000 epochs on 100
# episodes; tiny: a smoke test of the pipeline in well under a minute per run, whose numbers mean nothing.
PROFILES = {"cpu": BenchProfile(eval_every=1000, eval_episodes=48),
            "paper": BenchProfile(eval_every=5000, eval_episodes=100),
            "tiny": BenchProfile(eval_every=10, eval_episodes=1, episodes=1, latency_calls=2, steps=20, record=3,
                                 data_demos=(2, 3))}


def grids(profile: str, tasks: list[str], policies: list[str], seeds: int, data: dict[str, str],
          data_efficiency: list[str]) -> dict[str, dict]:
    """The bench's grid files as mappings: "table" and, when `data_efficiency` names tasks, "data_efficiency"."""
    p = PROFILES[profile]
    overrides = {"train.eval_every": p.eval_every, "train.eval_episodes": p.eval_episodes}
    if p.steps is not None:
        overrides |= {"train.steps": p.steps, "train.checkpoint_every": p.eval_every, "train.val_every": p.eval_every}
    common = {"policies": list(policies), "seeds": list(range(seeds)), "preset": profile, "overrides": overrides,
              "eval": {"episodes": p.episodes, "checkpoints": ["best", "last"], "latency_calls": p.latency_calls}}
    table = {"name": f"bench-{profile}-table", "tasks": list(tasks), "num_demos": [None],
             "data": {t: d for t, d in data.items() if t in tasks},
             "record": {t: p.record for t in tasks if t not in data and p.record}, **common}
    out = {"table": table}
    if data_efficiency:
        out["data_efficiency"] = {"name": f"bench-{profile}-data-efficiency", "tasks": list(data_efficiency),
                                  "num_demos": list(p.data_demos),
                                  "record": {t: max(p.data_demos) for t in data_efficiency if t not in data},
                                  "data": {t: d for t, d in data.items() if t in data_efficiency}, **common}
    return out


def resolve_data(tasks: list[str], data: dict[str, str]) -> dict[str, str]:
    """Demonstration folders for the tasks without a scripted demonstrator (OA): `data`, else $MPDIFF_OA_DATA."""
    from mpdiff.tasks import get_task

    data = dict(data)
    for task in tasks:
        if task in data or get_task(task).expert is not None:
            continue
        if task == "oa" and os.environ.get(OA_DATA_ENV):
            data["oa"] = os.environ[OA_DATA_ENV]
        else:
            raise InputError(f"--tasks: {task} has no scripted demonstrator; give its demonstrations with --data "
                             f"{task}=DIR" + (f" or ${OA_DATA_ENV}" if task == "oa" else ""))
    return {t: str(Path(d).resolve()) for t, d in data.items()}


def bench(out: str | Path, profile: str = "cpu", *, tasks: list[str] | None = None, policies: list[str] | None = None,
          seeds: int = 3, data: dict[str, str] | None = None, data_efficiency: list[str] | None = None,
          backend: str = "local", address: str | None = None, max_parallel: int | None = None,
          threads: int | None = None, device: str = "cpu", slurm: dict | None = None,
          progress: bool = True) -> Path:
    """Write the grids into `out`, sweep them and write the report; returns the report's index.html."""
    import yaml

    from mpdiff.eval.sweep_report import write_sweep_report
    from mpdiff.io import write_bytes_atomic
    from mpdiff.policies import POLICY_NAMES
    from mpdiff.sweep import sweep

    if profile not in PROFILES:
        raise InputError(f"--profile: expected one of {', '.join(PROFILES)}, got {profile!r}")
    tasks = list(tasks or PAPER_TASKS)
    policies = list(policies or POLICY_NAMES)
    data_efficiency = [t for t in (data_efficiency if data_efficiency is not None else ["btm", "rt"]) if t in tasks]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    failed = 0
    for name, grid in grids(profile, tasks, policies, seeds, resolve_data(tasks, data or {}),
                            data_efficiency).items():
        path = out / f".{name}-command.yaml"  # this command's grid; OUT/NAME/grid.yaml merges every command's
        write_bytes_atomic(path, yaml.safe_dump(grid, sort_keys=False).encode())
        try:
            records = sweep(path, out / name, backend=backend, address=address, max_parallel=max_parallel,
                            threads=threads, slurm=slurm, device=device, progress=progress)
        finally:
            path.unlink(missing_ok=True)
        failed += sum("error" in r for r in records)
    if failed:
        print(f"{failed} runs failed (RUN/sweep-error.json); a restart tries them again", flush=True)
    return write_sweep_report(out)
