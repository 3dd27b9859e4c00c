"""`mpdiff quickstart`: the main job on a fresh CPU machine, in four steps that each reuse finished work.

1. record scripted demonstrations (OUT/data-TASK, written under a temporary name and renamed when complete);
2. train the policy (OUT/run-TASK-POLICY; an interrupted run is resumed from its last checkpoint);
3. evaluate it in closed loop, with the chunks executed as 50 Hz setpoints, and keep a few videos;
4. write the HTML report and print a summary.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path


def _say(text: str) -> None:
    print(f"\n== {text}", flush=True)


def quickstart(out: Path, *, task: str = "btm", policy: str = "mpd", demos: int = 100, steps: int | None = None,
               preset: str = "cpu", episodes: int = 50, workers: int = 2, seed: int = 0, device: str = "auto",
               control_hz: float = 50.0, videos: int = 2) -> int:
    """Run the four steps into `out`; returns the exit status (0)."""
    from mpdiff.envs.record import record_demos
    from mpdiff.eval.evaluate import evaluate, format_result
    from mpdiff.eval.report import write_report
    from mpdiff.eval.rollout import RolloutConfig
    from mpdiff.runtime import resolve_device
    from mpdiff.train import load_run_config, resolve_config, train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    data, run = out / f"data-{task}", out / f"run-{task}-{policy}"

    start = time.perf_counter()
    _say(f"1/4 {demos} scripted {task} demonstrations -> {data}")
    if (data / "dataset.yaml").exists():
        print(f"reusing {data}")
    else:
        tmp = out / f".data-{task}.partial"
        shutil.rmtree(tmp, ignore_errors=True)
        summary = record_demos(task, demos, tmp, seed=seed, workers=workers)
        tmp.rename(data)
        print(f"{summary['demos']} demonstrations, expert success rate {summary['success_rate']:.0%}, "
              f"mean {summary['mean_steps']:.0f} steps")
    times["demonstrations"] = time.perf_counter() - start

    start = time.perf_counter()
    dev = resolve_device(device)
    _say(f"2/4 train {policy} ({preset} profile) on {dev} -> {run}")
    if (run / "config.json").exists():
        cfg = load_run_config(run)
        state = run / "checkpoints" / "last" / "state.json"
        done = json.loads(state.read_text()).get("step", 0) if state.exists() else 0
        if done >= cfg.train.steps:
            print(f"reusing {run} ({done} steps)")
        else:
            print(f"resuming {run} at step {done}")
            train(cfg, run, resume=state.exists(), device=dev)
    else:
        cfg, loaded = resolve_config(str(data), policy, preset, task=task, steps=steps, seed=seed)
        train(cfg, run, demos=loaded, device=dev)
    times["training"] = time.perf_counter() - start

    start = time.perf_counter()
    _say(f"3/4 evaluate {episodes} episodes ({workers} workers, {control_hz:g} Hz setpoints)")
    rollout_cfg = RolloutConfig(task=task, episodes=episodes, seed=seed, workers=workers, control_hz=control_hz,
                                videos=videos)
    result = evaluate(run, rollout_cfg, run / "eval" / f"{task}.json", checkpoint="last", device="cpu")
    times["evaluation"] = time.perf_counter() - start

    start = time.perf_counter()
    _say("4/4 report")
    page = write_report(run)
    times["report"] = time.perf_counter() - start

    _say("summary")
    print(format_result(result))
    print("  time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in times.items())
          + f"; total {sum(times.values()) / 60:.1f} min")
    print(f"  report: {page.resolve()}")
    return 0
