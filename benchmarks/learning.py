"""Does a policy learn a task? Train K seeds and evaluate each on held-out episodes, in one resumable command.

    python benchmarks/learning.py TASK POLICY --seeds K --data DIR [--first-seed F] [--preset cpu] [--episodes 100]
        [--reset-seed 5000] [--jobs 2] [--out learning] [--section.key=value ...]

For seed k = F .. F+K-1 (--first-seed F, default 0) it runs `mpdiff train --data DIR --task TASK --policy POLICY
--preset PRESET --seed k` into OUT/TASK/POLICY[-TAG]/seedk (TAG names the overrides, if any), then `mpdiff eval
RUN --task TASK --episodes N --reset-seed S` on the run's `best` (or --checkpoint last) checkpoint. The
evaluation's reset seeds S + i (default 5000 + i) are neither the demonstrations' (mpdiff demos: 0, 1, ...), nor
the checkpoint-selection rollouts' (500000 + i), nor `mpdiff eval`'s default 1000 + i, so nothing that trained or
chose the checkpoint saw those episodes.

Killed and restarted, it keeps finished evaluations, resumes an interrupted training from its last checkpoint
and starts what is missing. `--jobs J` runs J seeds side by side, each with one torch thread (OMP_NUM_THREADS=1;
two 2-thread jobs on 2 cores run many times slower). Prints one line per seed (success with its 95 % Wilson
interval, the chosen checkpoint, mode entropy where the task has modes, energy, true jerk and chunk-join velocity
jump relative to the demonstrations) and the pooled rate over all seeds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from mpdiff.eval.metrics import success_interval
from mpdiff.policies import POLICY_NAMES, PRESETS
from mpdiff.tasks import TASKS


def tag(overrides: list[str]) -> str:
    """A folder-safe name for a list of overrides: --net.causal=false -> net.causal=false."""
    text = re.sub(r"[^A-Za-z0-9._=,-]+", "", "_".join(o.lstrip("-") for o in overrides))
    if len(text) <= 120:
        return text
    # A cut name alone would let two override lists that share a prefix resume each other's runs.
    return text[:111] + "-" + hashlib.sha1(text.encode()).hexdigest()[:8]


def _run(cmd: list[str], log: Path) -> None:
    env = os.environ | {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with log.open("a") as f:
        f.write("$ " + " ".join(cmd) + "\n")
        f.flush()
        done = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:3])} ... failed with exit code {done.returncode}; see {log}")


def one_seed(args: argparse.Namespace, overrides: list[str], seed: int, root: Path) -> dict:
    """Train (or resume) and evaluate one seed; returns the evaluation's result JSON."""
    run = root / f"seed{seed}"
    result_path = run / "eval" / f"learning-{args.reset_seed}-{args.episodes}.json"
    if result_path.exists():
        return json.loads(result_path.read_text())
    root.mkdir(parents=True, exist_ok=True)
    log = root / f"seed{seed}.log"
    mpdiff = [sys.executable, "-m", "mpdiff.cli"]
    state = run / "checkpoints" / "last" / "state.json"
    if (run / "config.json").exists():
        config = json.loads((run / "config.json").read_text())
        done = json.loads(state.read_text())["step"] if state.exists() else 0
        if done < config["train"]["steps"]:
            if not state.exists():  # killed before its first checkpoint: start again
                shutil.rmtree(run)
                return one_seed(args, overrides, seed, root)
            _run([*mpdiff, "train", "--resume", str(run), "--no-progress"], log)
    else:
        _run([*mpdiff, "train", "--data", args.data, "--task", args.task, "--policy", args.policy, "--preset",
              args.preset, "--seed", str(seed), "--out", str(run), "--no-progress", *overrides], log)
    _run([*mpdiff, "eval", str(run), "--task", args.task, "--episodes", str(args.episodes), "--reset-seed",
          str(args.reset_seed), "--workers", str(args.workers), "--checkpoint", args.checkpoint, "--out",
          str(result_path), "--no-progress"], log)
    return json.loads(result_path.read_text())


def line(seed: int, r: dict) -> str:
    low, high = r["success_interval"]
    text = (f"seed {seed}: {r['successes']}/{r['episodes']} = {r['success_rate']:.0%} ({low:.0%}-{high:.0%}), "
            f"{r['checkpoint']} = step {r['training_steps']}")
    modes = r.get("task_metrics") or {}
    if "mode_entropy" in modes:
        text += f", mode entropy {modes['mode_entropy']:.2f}, {modes.get('distinct_modes')} modes"
    ratios = r.get("relative_to_demos") or {}
    names = {"instrument_energy": "energy", "true_jerk": "true jerk", "chunk_join_velocity_jump": "join"}
    motion = [f"{name} {ratios[key]:.2f}x" for key, name in names.items() if ratios.get(key) is not None]
    if motion:
        text += f"; {', '.join(motion)} the demonstrations'"
    return text


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("task", choices=tuple(TASKS))
    parser.add_argument("policy", choices=(*POLICY_NAMES, "mpd_cm"),
                        help="a policy; mpd_cm with --consistency.method=training: one-step MPD trained from scratch")
    parser.add_argument("--data", required=True, help="demonstrations (oa: ../shared/data/obstacle_avoidance)")
    parser.add_argument("--seeds", type=int, default=3, help="training seeds F .. F+K-1")
    parser.add_argument("--first-seed", type=int, default=0, metavar="F", help="the first training seed")
    parser.add_argument("--preset", default="cpu", choices=PRESETS)
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes per seed")
    parser.add_argument("--reset-seed", type=int, default=5000, help="evaluation episode i resets with S + i")
    parser.add_argument("--checkpoint", default="best", choices=("best", "last"))
    parser.add_argument("--workers", type=int, default=1, help="environment processes per evaluation")
    parser.add_argument("--jobs", type=int, default=1, help="seeds trained side by side (one thread each)")
    parser.add_argument("--out", default="learning", help="folder of the runs")
    args, overrides = parser.parse_known_args()
    bad = [o for o in overrides if not (o.startswith("--") and "=" in o)]
    if bad:
        parser.error(f"unrecognized arguments {bad} (overrides look like --section.key=value)")
    root = Path(args.out) / args.task / (args.policy + (f"-{tag(overrides)}" if overrides else ""))
    print(f"{args.task} / {args.policy} ({args.preset}) {' '.join(overrides)} -> {root}; evaluation on reset seeds "
          f"{args.reset_seed} + i, {args.episodes} episodes, {args.checkpoint} checkpoint", flush=True)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        seeds = range(args.first_seed, args.first_seed + args.seeds)
        futures = {seed: pool.submit(one_seed, args, overrides, seed, root) for seed in seeds}
        results = {}
        for seed, future in futures.items():
            results[seed] = future.result()
            print(line(seed, results[seed]), flush=True)
    successes = sum(r["successes"] for r in results.values())
    episodes = sum(r["episodes"] for r in results.values())
    _, low, high = success_interval(successes, episodes)
    print(f"pooled: {successes}/{episodes} = {successes / episodes:.0%} ({low:.0%}-{high:.0%}) over {len(results)} "
          "training seeds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
