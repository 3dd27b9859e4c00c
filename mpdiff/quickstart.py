"""`mpdiff quickstart`: the main job on a fresh CPU machine, in four steps that each reuse finished work.

1. record scripted demonstrations (OUT/data-TASK, written under a temporary name and renamed when complete), or
   take a folder of them (`data`: a task without a scripted demonstrator, such as oa);
2. train the policy (OUT/run-TASK-POLICY; an interrupted run is resumed from its last checkpoint);
3. evaluate it in closed loop, with the chunks executed as setpoints at 5 times the control rate (50 Hz on BTM),
   and keep a few videos;
4. write the HTML report and print a summary.
"""

from __future__ import annotations

import time
from pathlib import Path


def _say(text: str) -> None:
    print(f"\n== {text}", flush=True)


def quickstart(out: Path, *, task: str = "btm", policy: str = "mpd", demos: int = 100, steps: int | None = None,
               preset: str = "cpu", episodes: int = 50, workers: int = 2, seed: int = 0, device: str = "auto",
               control_hz: float | None = None, videos: int = 2, data: str | Path | None = None,
               progress: bool = True) -> int:
    """Run the four steps into `out`; returns the exit status (0). `control_hz` defaults to 5 times the task's
    control rate; `data` replaces the recorded demonstrations (required for a task without an expert)."""
    from mpdiff.errors import InputError
    from mpdiff.eval.evaluate import evaluate, format_result
    from mpdiff.eval.report import write_report
    from mpdiff.eval.rollout import RolloutConfig
    from mpdiff.runtime import machine_info
    from mpdiff.tasks import get_task

    spec = get_task(task)
    if data is None and spec.expert is None:
        raise InputError(f"--task {task} has no scripted demonstrator: pass --data with its demonstrations")
    control_hz = control_hz or 5 / spec.dt
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    run = out / f"run-{task}-{policy}"

    start = time.perf_counter()
    data = _demonstrations(out, task, demos, seed, workers, progress) if data is None else Path(data)
    times["demonstrations"] = time.perf_counter() - start

    start = time.perf_counter()
    _train(run, data, task, policy, preset, steps, seed, device, progress)
    times["training"] = time.perf_counter() - start

    start = time.perf_counter()
    _say(f"3/4 evaluate {episodes} episodes ({workers} workers, {control_hz:g} Hz setpoints)")
    rollout_cfg = RolloutConfig(task=task, episodes=episodes, seed=seed, workers=workers, control_hz=control_hz,
                                videos=videos)
    result = evaluate(run, rollout_cfg, run / "eval" / f"{task}.json", checkpoint="last", device="cpu",
                      progress=progress, force=True)  # the quickstart's own folder: a re-run measures again
    times["evaluation"] = time.perf_counter() - start

    start = time.perf_counter()
    _say("4/4 report")
    page = write_report(run)
    times["report"] = time.perf_counter() - start

    _say("summary")
    print(format_result(result))
    machine = machine_info()
    print("  time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in times.items())
          + f"; total {sum(times.values()) / 60:.1f} min ({machine['cpu']}, {machine['cores']} cores,"
          f" torch threads {machine['torch_threads']}, load average {machine['load_average']})")
    print(f"  report: {page.resolve()}")
    return 0


def _demonstrations(out: Path, task: str, demos: int, seed: int, workers: int, progress: bool) -> Path:
    """Step 1: OUT/data-TASK, recorded unless a complete one is there."""
    from mpdiff.envs.record import ensure_demos

    data = out / f"data-{task}"
    _say(f"1/4 {demos} scripted {task} demonstrations -> {data}")
    summary = ensure_demos(task, demos, data, seed=seed, workers=workers, progress=progress)
    if summary is None:
        print(f"reusing {data}")
    else:
        print(f"{summary['demos']} demonstrations, expert success rate {summary['success_rate']:.0%}, "
              f"mean {summary['mean_steps']:.0f} steps")
    return data


def _train(run: Path, data: Path, task: str, policy: str, preset: str, steps: int | None, seed: int, device: str,
           progress: bool) -> None:
    """Step 2: train into `run`, or resume it, or reuse it when it is complete."""
    from mpdiff.runtime import resolve_device
    from mpdiff.sweep import ensure_trained

    dev = resolve_device(device)
    _say(f"2/4 train {policy} ({preset} profile) on {dev} on {data} -> {run}")
    # The quickstart evaluates `last`: no closed-loop checkpoint selection while it trains.
    status = ensure_trained(run, data, policy, preset, task=task, steps=steps, seed=seed, device=dev, select=False,
                            progress=progress)
    if status != "trained":
        print(f"{status}: {run}")
