"""`mpdiff eval`: rollouts of a trained run, their metrics, the same metrics on the run's training
demonstrations, latency, and the result files (design.md §5):

    OUT.json            the result: task, policy, preset, demos, training steps, seed, git commit, machine,
                        success rate with its Wilson interval, every metric, relative metrics, latency
    OUT.episodes.jsonl  one line per episode (seed, success, failure reason, steps, metrics)
    OUT.paths.npz       tool-tip paths of every episode (ep_0000, ...) and demonstration (demo_0000, ...), mm
    OUT.videos/         mp4 videos of the first successes and failures (with --video)
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from mpdiff.agent import Agent, load
from mpdiff.data import formats
from mpdiff.data.demos import load_demos
from mpdiff.data.windows import split_demos
from mpdiff.envs.base import CAMERA_SIZE
from mpdiff.errors import InputError
from mpdiff.eval.latency import time_calls
from mpdiff.eval.measure import demo_record, episode_metrics, relative_to, stream_metrics, summarise
from mpdiff.eval.metrics import MODES_OA, mode_entropy, success_interval
from mpdiff.eval.rollout import Episode, RolloutConfig, rollout, setpoints_per_step
from mpdiff.io import write_bytes_atomic, write_json_atomic
from mpdiff.policies.registry import sampler_steps as registry_sampler_steps
from mpdiff.runtime import machine_info
from mpdiff.tasks import TaskView, task_view


def git_commit() -> tuple[str | None, bool | None]:
    """The commit of the mpdiff source tree and whether it has uncommitted changes (None outside git)."""
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        return head, bool(dirty)
    except (OSError, subprocess.SubprocessError):
        return None, None


def mode_summary(records: list[dict]) -> dict:
    """Normalised mode entropy, distinct modes and per-mode counts of the successful episodes, from records with
    "success" and (obstacle avoidance) "mode"; {} when no record has a mode."""
    if not any("mode" in r for r in records):
        return {}
    modes = [r["mode"] for r in records if r.get("mode", -1) >= 0 and r["success"]]
    return {"mode_entropy": mode_entropy(modes, MODES_OA), "distinct_modes": len(set(modes)),
            "modes": {str(m): modes.count(m) for m in sorted(set(modes))}}


def run_data(run_dir: Path | None, data: str) -> tuple[Path, list[str]]:
    """The run's training data folder: `data` as recorded (absolute since 2026-12-17); a relative path of an
    older run is tried from the working directory, then from the run directory and each folder above it.
    Returns the first that exists (else the recorded one) and the paths tried."""
    path = Path(data)
    candidates = [path]
    if not path.is_absolute() and run_dir is not None:
        run_dir = run_dir.resolve()
        candidates += [folder / path for folder in (run_dir, *run_dir.parents)]
    for candidate in candidates:
        if candidate.is_dir():
            return candidate, [str(c) for c in candidates[: candidates.index(candidate) + 1]]
    return path, [str(c) for c in candidates]


def demo_metrics(agent: Agent, run: dict, view: TaskView, t_act: int, per_step: int | None,
                 run_dir: Path | None = None) -> tuple[dict, dict]:
    """Metrics of the run's training demonstrations (the same split as training, from the run's config.json
    `run`; `run_dir` helps find an older run's relative data path) and their tool-tip paths."""
    num, seed = run.get("num_demos"), run["train"]["seed"]
    keys = sorted(set(view.needs) | set(agent.spec.stored_keys))
    data, tried = run_data(run_dir, run["data"])
    fmt = run.get("data_format") or "npz"  # a run trained straight from another library's format (mpdiff convert)
    try:
        if fmt == "npz":
            demos = load_demos(data, keys, (), num)
        else:
            source = formats.read(data, fmt, num_demos=num, mask=run.get("data_filter"))
            demos = formats.select(source.demos, keys, ())
    except InputError as e:
        return {"data": str(data), "error": str(e) + (f" (tried {', '.join(tried)})" if len(tried) > 1 else "")}, {}
    train, _ = split_demos(demos, agent.spec.val_fraction, seed)
    records, paths, modes = [], {}, []
    for i, demo in enumerate(train):
        if view.mode is not None:
            modes.append(view.mode(demo.arrays))
            paths[f"demomode_{i:04d}"] = np.array(modes[-1])
        records.append(demo_record(demo.arrays, view, t_act, per_step))
        paths[f"demo_{i:04d}"] = view.tips(demo.arrays)
    out = {"data": str(data), "used": len(train), "metrics": summarise(records)}
    if view.mode is not None:
        valid = [m for m in modes if m >= 0]
        out |= {"mode_entropy": mode_entropy(valid, MODES_OA), "distinct_modes": len(set(valid))}
    return out, paths


def write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """H.264 mp4 of (H, W, 3) uint8 frames, written under a temporary name and renamed."""
    import av

    tmp = path.with_name(f".{path.name}.tmp")
    with av.open(str(tmp), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(path)


def _latency(agent: Agent, history: dict[str, np.ndarray], dt_out: float | None, calls: int, batch: int) -> dict:
    g = torch.Generator(device=agent.device).manual_seed(0)
    return time_calls(lambda: agent.act_batch([history] * batch, dt_out=dt_out, generator=g), calls=calls,
                      warmup=min(20, calls), device=agent.device)


def episode_records(episodes: list[Episode], view: TaskView, t_act: int, per_step: int | None,
                    control_hz: float | None) -> tuple[list[dict], dict[str, np.ndarray]]:
    """One record per episode (success, failure, steps, the task's numbers and, for episodes that ran, the motion
    metrics, also of the high-rate stream) and the tool-tip paths by episode name."""
    records, paths = [], {}
    for ep in episodes:
        record = {"index": ep.index, "seed": ep.seed, "success": ep.success, "failure": ep.failure,
                  "steps": ep.steps, "chunks": ep.chunks, "late_plans": ep.late_plans}
        arrays = ep.arrays()
        if ep.steps >= 1:
            record |= view.results(ep.infos)
            paths[f"ep_{ep.index:04d}"] = view.tips(arrays)
        if ep.failure is None and ep.steps >= 1:
            record["metrics"] = episode_metrics(arrays, view, t_act, ep.join_vel_changes)
            if per_step is not None:
                stream = np.concatenate(ep.stream)[: (ep.steps - 1) * per_step + 1]
                record["metrics"] |= stream_metrics(stream, view, control_hz, t_act * per_step,
                                                     ep.join_vel_changes)
        records.append(record)
    return records, paths


def policy_latency(agent: Agent, episode: Episode, view: TaskView, per_step: int | None, calls: int,
                   batch: int = 1) -> dict | None:
    """Latency (ms) of one plan of the agent on the first t_obs + 1 rows of an episode (batch: the chunks drawn
    per plan, RolloutConfig.candidates), also of the dense call with per_step; None when the episode is too
    short."""
    history = {k: np.stack(v) for k, v in episode.rows.items() if k in agent.spec.stored_keys}
    history = {k: v[: agent.t_obs + 1] for k, v in history.items()} if history else None
    if not history or len(next(iter(history.values()))) < agent.t_obs:
        return None
    # A camera policy's frames: their content does not change the time, their size is the task camera's
    frames = np.full((agent.t_obs + 1, CAMERA_SIZE, CAMERA_SIZE, 3), 128, np.uint8)
    history |= {k: frames for k in agent.spec.image_keys}
    latency = {"batch": batch, **_latency(agent, history, None, calls, batch)}
    if per_step is not None:
        latency["dense"] = _latency(agent, history, view.dt / per_step, calls, batch)
    return latency


def evaluate(run_dir: str | Path, cfg: RolloutConfig, out: str | Path | None = None, *, checkpoint: str = "best",
             device: str | torch.device = "cpu", progress: bool = True, latency_calls: int = 200,
             make_env: Callable | None = None, on_chunk: Callable | None = None, force: bool = False,
             sampler_steps: int | None = None, pick: int | None = None) -> dict:
    """Evaluate a run and write the result files (module docstring); returns the result dict.
    `out` defaults to RUN/eval/TASK.json; an existing result is replaced (with its videos) only with `force`.
    `sampler_steps`: denoising steps per chunk instead of the run's (`mpdiff.load`); the result records the number
    sampled with and whether it was overridden; `pick` likewise the one-step MPD's draws per chunk (`pick`)."""
    run_dir = Path(run_dir)
    agent = load(run_dir, checkpoint, device, sampler_steps=sampler_steps, pick=pick)
    view = task_view(cfg.task)
    out = Path(out) if out is not None else run_dir / "eval" / f"{cfg.task}.json"
    if out.suffix != ".json":
        raise InputError(f"--out: expected a .json path, got {out}")
    if out.exists() and not force:
        raise InputError(f"{out}: a result is already there; pass --force to replace it or --out another file")
    stem = out.with_suffix("")
    t_act = cfg.t_act or agent.policy.config.t_act
    per_step = setpoints_per_step(cfg.control_hz, view.dt)
    config = json.loads((run_dir / "config.json").read_text())
    video_dir = Path(f"{stem}.videos")
    if video_dir.is_dir():  # the videos of the result being replaced
        shutil.rmtree(video_dir)
    kept = {"success": 0, "failure": 0}
    fps = round(1 / view.dt)

    def on_episode(ep: Episode) -> None:
        kind = "success" if ep.success else "failure"
        if ep.frames and kept[kind] < cfg.videos:
            video_dir.mkdir(parents=True, exist_ok=True)
            write_video(video_dir / f"ep{ep.index:04d}_{kind}.mp4", ep.frames, fps)
            kept[kind] += 1

    start = time.perf_counter()
    episodes = rollout(agent, cfg, progress=progress, make_env=make_env, on_chunk=on_chunk, on_episode=on_episode)
    wall = time.perf_counter() - start

    records, paths = episode_records(episodes, view, t_act, per_step, cfg.control_hz)
    measured = [r["metrics"] for r in records if "metrics" in r]
    summary = summarise(measured)
    successes = sum(r["success"] for r in records)
    rate, low, high = success_interval(successes, len(records))

    demos, demo_paths = demo_metrics(agent, config, view, t_act, per_step, run_dir)
    paths |= demo_paths
    relative = relative_to(summary, demos["metrics"]) if "metrics" in demos else None
    # The demonstrations are all successes; failed episodes run to the time limit and weigh on sums.
    summary_ok = summarise([r["metrics"] for r in records if "metrics" in r and r["success"]])
    relative_ok = relative_to(summary_ok, demos["metrics"]) if "metrics" in demos and summary_ok else None

    latency = policy_latency(agent, episodes[0], view, per_step, latency_calls, cfg.candidates)
    task = mode_summary(records)
    commit, dirty = git_commit()
    result = {
        "task": cfg.task, "policy": config["policy_name"], "preset": config["preset"], "run": str(run_dir),
        "checkpoint": checkpoint, "training_steps": agent.step, "demos": demos, "seed": cfg.seed,
        "sampler_steps": registry_sampler_steps(config["policy_name"], agent.policy.config),
        "sampler_steps_override": sampler_steps is not None,
        "pick": getattr(getattr(agent.policy.config, "consistency", None), "pick", None),
        "reset_seed": cfg.reset_seed, "episodes": len(records), "workers": cfg.workers, "t_act": t_act,
        "control_hz": cfg.control_hz, "controller": cfg.controller,
        "controller_latency_s": cfg.latency_s, "ensemble_m": cfg.ensemble_m,
        "coherence": cfg.coherence, "coherence_decay": cfg.coherence_decay, "densest": cfg.densest,
        "late_plans": sum(r["late_plans"] for r in records),
        "git_commit": commit, "git_dirty": dirty, "machine": machine_info(agent.device),
        "success_rate": rate, "success_interval": [low, high], "successes": successes,
        "failed_episodes": [{"index": r["index"], "reason": r["failure"]} for r in records if r["failure"]],
        "metrics": summary, "relative_to_demos": relative, "metrics_successful": summary_ok,
        "relative_to_demos_successful": relative_ok, "task_metrics": task, "latency_ms": latency,
        "wall_s": wall, "files": {"episodes": f"{stem.name}.episodes.jsonl", "paths": f"{stem.name}.paths.npz",
                                  "videos": f"{video_dir.name}" if any(kept.values()) else None},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = "".join(json.dumps(_finite(r)) + "\n" for r in records)
    write_bytes_atomic(Path(f"{stem}.episodes.jsonl"), lines.encode())
    _save_npz(Path(f"{stem}.paths.npz"), paths)
    write_json_atomic(out, _finite(result))
    return result


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def _finite(value):  # noqa: ANN001, ANN202
    """JSON has no nan or inf: they become null."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return _finite(value.item())
    return value


SUMMARY_METRICS = ("episode_length", "path_length", "instrument_energy", "instrument_jerk", "true_jerk",
                   "tissue_acceleration", "chunk_join_velocity_jump", "hr_instrument_jerk", "hr_true_jerk",
                   "hr_chunk_join_velocity_jump")


def format_result(result: dict) -> str:
    """A few lines for the terminal: success with its interval, motion metrics and their ratio to the demos."""
    low, high = result["success_interval"]
    sampled = (f", sampled with {result['sampler_steps']} denoising steps (not the run's)"
               if result.get("sampler_steps_override") else "")
    if (result.get("pick") or 1) > 1:
        sampled += f", the steadiest of {result['pick']} draws per chunk"
    lines = [f"{result['task']} / {result['policy']} ({result['preset']}, {result['training_steps']} steps{sampled}): "
             f"success {result['successes']}/{result['episodes']} = {result['success_rate']:.0%} "
             f"(95 % Wilson interval {low:.0%}-{high:.0%}), reset seeds {result.get('reset_seed', 1000)} + i"]
    if result["failed_episodes"]:
        lines.append(f"  {len(result['failed_episodes'])} episodes failed to run: "
                     + "; ".join(f"#{f['index']}: {f['reason']}" for f in result["failed_episodes"][:3]))
    rel = result.get("relative_to_demos") or {}
    rel_ok = result.get("relative_to_demos_successful") or {}
    lines.append(f"  {'metric':<28} {'policy':>10} {'demos':>10} {'ratio':>7} {'ratio, successes':>17}")
    demo = (result.get("demos") or {}).get("metrics") or {}
    for k in SUMMARY_METRICS:
        value = result["metrics"].get(k)
        if value is None:
            continue
        nan = float("nan")
        ref, ratio, ratio_ok = demo.get(k), rel.get(k), rel_ok.get(k)
        lines.append(f"  {k:<28} {value:>10.4g} {nan if ref is None else ref:>10.4g} "
                     f"{nan if ratio is None else ratio:>7.3g} {nan if ratio_ok is None else ratio_ok:>17.3g}")
    for k, v in (result.get("task_metrics") or {}).items():
        if not isinstance(v, dict):
            lines.append(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
    if result.get("latency_ms"):
        lat = result["latency_ms"]
        machine = result["machine"]
        batch = lat.get("batch", 1)
        call = "agent.act" if batch == 1 else f"agent.act_batch, {batch} chunks per plan"
        lines.append(f"  latency (batch {batch}, {call}): median {lat['median_ms']:.1f} ms, p95 {lat['p95_ms']:.1f} ms "
                     f"on {machine['cpu']}, torch threads {machine['torch_threads']}, load average "
                     f"{machine.get('load_average')}")
    if "error" in (result.get("demos") or {}):
        lines.append(f"  demonstrations not measured: {result['demos']['error']}")
    return "\n".join(lines)


def evaluate_demos(data: str | Path, task: str, reference: str | Path | None = None, *, t_act: int | None = None,
                   control_hz: float | None = None) -> dict:
    """The metrics of every demonstration in `data` (all of them, no split), and each relative to the same
    metrics of `reference` (default: `data` itself, which gives ratios of 1)."""
    view = task_view(task)
    per_step = setpoints_per_step(control_hz, view.dt)

    def measure(root: Path) -> tuple[dict, int]:
        demos = load_demos(Path(root), list(view.needs))
        return summarise([demo_record(d.arrays, view, t_act, per_step) for d in demos]), len(demos)

    metrics, count = measure(Path(data))
    ref_metrics = metrics if reference is None else measure(Path(reference))[0]
    return {"task": task, "data": str(data), "demos": count, "reference": str(reference or data),
            "metrics": metrics, "relative_to_reference": relative_to(metrics, ref_metrics)}
