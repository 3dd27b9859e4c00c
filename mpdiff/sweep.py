"""`mpdiff sweep`: a grid of runs (tasks x policies x presets x numbers of demonstrations x seeds), trained and
evaluated on local processes, Ray or SLURM, and restartable at any moment.

    name: small
    tasks: [oa]
    policies: [mpd, dp_c]
    seeds: [0, 1]
    num_demos: [null]                 # null: all the demonstrations there are
    preset: tiny                      # or presets: [tiny, cpu]
    overrides: {train.steps: 30, train.eval_every: 0}
    eval: {episodes: 2}               # also reset_seed (5000), checkpoints ([best, last]), workers (1),
                                      # control_hz (the task's), latency_calls (200)
    data: {oa: ../shared/data/obstacle_avoidance}   # tasks without a scripted demonstrator
    record: {btm: 150}                # demonstrations to record (default: the most num_demos asks, else the paper's)

Each run lives in OUT/TASK/POLICY[-PRESET]/nDEMOS/seedK (nall for all demonstrations; -PRESET only when the grid
has several presets). Scripted demonstrations are recorded once per task into OUT/data/TASK with reset seeds 0,
1, ... and shared by the runs. A run is complete when its `sweep.json` exists (written last, atomically); a
restarted sweep skips complete runs, resumes interrupted trainings from their last checkpoint (a run killed before
its first checkpoint starts again) and evaluates what is missing. Evaluation episode i resets with reset_seed + i
(default 5000 + i), seeds that neither the demonstrations nor checkpoint selection (500000 + i) use.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import platform
import shutil
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpdiff.errors import InputError

BACKENDS = ("local", "ray", "slurm")


@dataclass(frozen=True)
class EvalSpec:
    """How every run of a sweep is evaluated."""

    episodes: int = 100
    reset_seed: int = 5000  # episode i resets with reset_seed + i
    checkpoints: tuple[str, ...] = ("best", "last")  # the paper reports the best; last is beside it
    workers: int = 1  # environment processes per evaluation
    control_hz: float | None = None  # None: the chunks are executed at the task's control rate
    latency_calls: int = 200  # batch-1 calls timed per evaluation (the protocol's at least 200)


@dataclass(frozen=True)
class Grid:
    """A sweep's grid file (see the module docstring)."""

    name: str
    tasks: tuple[str, ...]
    policies: tuple[str, ...]
    seeds: tuple[int, ...] = (0,)
    num_demos: tuple[int | None, ...] = (None,)
    presets: tuple[str, ...] = ("cpu",)
    overrides: dict[str, Any] = field(default_factory=dict)  # dotted keys, as `mpdiff train --section.key=value`
    eval: EvalSpec = field(default_factory=EvalSpec)
    data: dict[str, str] = field(default_factory=dict)  # task -> demonstrations folder
    record: dict[str, int] = field(default_factory=dict)  # task -> demonstrations to record


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: everything `run_one` needs, so that it can travel to another process or machine."""

    task: str
    policy: str
    preset: str
    num_demos: int | None
    seed: int
    run_dir: str
    data: str
    overrides: dict[str, Any]
    eval: EvalSpec
    threads: int
    device: str = "cpu"  # where the run trains and is evaluated: cpu, cuda or cuda:N


def load_grid(path: str | Path) -> Grid:
    """Read and check a grid file. Raises InputError naming the file and the bad entry."""
    from mpdiff.config import from_dict
    from mpdiff.io import read_yaml_mapping
    from mpdiff.policies import POLICY_NAMES, PRESETS
    from mpdiff.tasks import TASKS

    path = Path(path)
    try:
        raw = read_yaml_mapping(path, "name, tasks, policies, ... (a sweep grid)")
    except FileNotFoundError as e:
        raise InputError(f"{path}: no such grid file") from e
    if "preset" in raw:
        if "presets" in raw:
            raise InputError(f"{path}: give preset or presets, not both")
        raw["presets"] = [raw.pop("preset")]
    for key in ("tasks", "policies", "seeds", "num_demos", "presets"):
        if key in raw and not isinstance(raw[key], list):
            raw[key] = [raw[key]]
    missing = [k for k in ("name", "tasks", "policies") if k not in raw]
    if missing:
        raise InputError(f"{path}: missing {missing[0]!r}")
    try:
        grid = from_dict(Grid, raw)
    except InputError as e:
        raise InputError(f"{path}: {e}") from e
    checks = [("tasks", grid.tasks, TASKS), ("policies", grid.policies, POLICY_NAMES),
              ("presets", grid.presets, PRESETS)]
    for key, values, known in checks:
        bad = [v for v in values if v not in known]
        if bad or not values:
            raise InputError(f"{path}: {key}: {bad[0] if bad else 'empty'!r} is not one of {', '.join(known)}")
    if any(n is not None and n < 1 for n in grid.num_demos):
        raise InputError(f"{path}: num_demos: each must be >= 1 or null")
    e = grid.eval
    if e.episodes < 1 or e.latency_calls < 1 or not e.checkpoints or not set(e.checkpoints) <= {"best", "last"}:
        raise InputError(f"{path}: eval: episodes and latency_calls must be >= 1, checkpoints among best, last")
    if not grid.name.replace("-", "").replace("_", "").isalnum():
        raise InputError(f"{path}: name: {grid.name!r} must be letters, digits, - or _")
    return grid


def run_dir(out: Path, grid: Grid, task: str, policy: str, preset: str, num_demos: int | None, seed: int) -> Path:
    """OUT/TASK/POLICY[-PRESET]/nDEMOS/seedK."""
    name = policy if len(grid.presets) == 1 else f"{policy}-{preset}"
    return out / task / name / f"n{'all' if num_demos is None else num_demos}" / f"seed{seed}"


def expand(grid: Grid, out: Path, data: dict[str, Path], threads: int, device: str = "cpu") -> list[RunSpec]:
    """Every run of the grid, in a fixed order (task, policy, preset, demonstrations, seed)."""
    axes = itertools.product(grid.tasks, grid.policies, grid.presets, grid.num_demos, grid.seeds)
    return [RunSpec(task=t, policy=p, preset=pr, num_demos=n, seed=s, run_dir=str(run_dir(out, grid, t, p, pr, n, s)),
                    data=str(data[t]), overrides=dict(grid.overrides), eval=grid.eval, threads=threads,
                    device=device)
            for t, p, pr, n, s in axes]


def prepare_data(grid: Grid, out: Path, workers: int = 1, progress: bool = True) -> dict[str, Path]:
    """The demonstrations folder of each task: the grid's `data` entry, else OUT/data/TASK recorded once by the
    task's scripted demonstrator (as many as `record` says, else the most num_demos asks, else the paper's)."""
    from mpdiff.envs.record import ensure_demos
    from mpdiff.tasks import get_task

    folders = {}
    for task in grid.tasks:
        if task in grid.data:
            folders[task] = Path(grid.data[task])
            if not folders[task].is_dir():
                raise InputError(f"data: {task}: {folders[task]} is not a folder of demonstrations")
            continue
        spec = get_task(task)
        if spec.expert is None:
            raise InputError(f"data: {task} has no scripted demonstrator; name its demonstrations in the grid's data")
        asked = [n for n in grid.num_demos if n is not None]
        num = grid.record.get(task) or (max(asked) if asked else spec.paper_demos)
        folders[task] = out / "data" / task
        summary = ensure_demos(task, num, folders[task], seed=0, workers=workers, progress=progress)
        if summary is not None:
            print(f"{task}: {summary['demos']} demonstrations -> {folders[task]}", flush=True)
    return folders


def ensure_trained(run: Path, data: str | Path, policy: str, preset: str, *, task: str | None = None,
                   num_demos: int | None = None, overrides: dict[str, Any] | None = None, steps: int | None = None,
                   seed: int = 0, device: Any = "cpu", select: bool = True, progress: bool = True) -> str:
    """Train `run` to its last step: a new run, a resumed one (from its last checkpoint; a run killed before its
    first checkpoint starts again) or one already complete. Checkpoints are chosen by closed-loop success when the
    config asks for it (train.eval_every with a task) and `select` is true (false: wasted work for a caller that
    evaluates `last`). Returns "trained", "resumed" or "complete"."""
    import torch

    from mpdiff.eval.select import selection_hook
    from mpdiff.train import load_run_config, resolve_config, train

    device = torch.device(device) if isinstance(device, str) else device
    run = Path(run)
    state = run / "checkpoints" / "last" / "state.json"
    if (run / "config.json").exists() and not state.exists():
        shutil.rmtree(run)
    if not (run / "config.json").exists():
        cfg, demos = resolve_config(str(data), policy, preset, task=task, num_demos=num_demos,
                                    overrides=overrides or {}, steps=steps, seed=seed)
        train(cfg, run, demos=demos, device=device, eval_hook=selection_hook(cfg) if select else None,
              progress=progress)
        return "trained"
    cfg = load_run_config(run)
    if json.loads(state.read_text()).get("step", 0) >= cfg.train.steps:
        return "complete"
    train(cfg, run, resume=True, device=device, eval_hook=selection_hook(cfg) if select else None, progress=progress)
    return "resumed"


def checkpoint_step(run: Path, checkpoint: str) -> int | None:
    """The training step at which RUN/checkpoints/CHECKPOINT was saved, None without one."""
    from mpdiff.checkpoint import STATE

    state = run / "checkpoints" / checkpoint / STATE
    return json.loads(state.read_text())["step"] if state.exists() else None


def copy_result(src: Path, dst: Path, checkpoint: str) -> None:
    """Writes the eval result SRC (with its episodes and paths) as DST, the result of `checkpoint`, a checkpoint
    that holds the same weights; the evaluation is seeded, so evaluating it again would give the same numbers."""
    from mpdiff.io import write_bytes_atomic, write_json_atomic

    result = json.loads(src.read_text())
    files = {}
    for key, name in result.get("files", {}).items():
        if isinstance(name, str) and name.startswith(src.stem + ".") and (src.parent / name).exists():
            files[key] = dst.stem + name[len(src.stem):]
            write_bytes_atomic(dst.parent / files[key], (src.parent / name).read_bytes())
    write_json_atomic(dst, {**result, "checkpoint": checkpoint, "same_weights_as": result["checkpoint"],
                            "files": {**result.get("files", {}), **files}})


def result_path(spec: RunSpec, checkpoint: str) -> Path:
    e = spec.eval
    return Path(spec.run_dir) / "eval" / f"sweep-{checkpoint}-{e.reset_seed}-{e.episodes}.json"


def run_one(spec: RunSpec) -> dict:
    """Train (or resume) and evaluate one run with `spec.threads` torch threads; writes RUN/sweep.json last and
    returns it. A complete run is returned as it is."""
    from mpdiff.eval.evaluate import evaluate
    from mpdiff.eval.rollout import RolloutConfig
    from mpdiff.io import write_json_atomic
    from mpdiff.runtime import machine_info, resolve_device, set_threads

    done = Path(spec.run_dir) / "sweep.json"
    if done.exists():
        return json.loads(done.read_text())
    set_threads(spec.threads)
    device = resolve_device(spec.device)
    start = time.perf_counter()
    status = ensure_trained(Path(spec.run_dir), spec.data, spec.policy, spec.preset, task=spec.task,
                            num_demos=spec.num_demos, overrides=spec.overrides, seed=spec.seed, device=device,
                            progress=False)
    trained = time.perf_counter()
    results, by_step = {}, {}
    for checkpoint in spec.eval.checkpoints:
        path = result_path(spec, checkpoint)
        step = checkpoint_step(Path(spec.run_dir), checkpoint)
        if not path.exists() and step is not None and step in by_step:
            # `best` saved at the last step holds the weights of `last`, and the evaluation is seeded: same result
            copy_result(by_step[step], path, checkpoint)
        if not path.exists():
            cfg = RolloutConfig(task=spec.task, episodes=spec.eval.episodes, reset_seed=spec.eval.reset_seed,
                                workers=spec.eval.workers, control_hz=spec.eval.control_hz)
            evaluate(spec.run_dir, cfg, path, checkpoint=checkpoint, device=device, progress=False, force=True,
                     latency_calls=spec.eval.latency_calls)
        if step is not None:
            by_step.setdefault(step, path)
        r = json.loads(path.read_text())
        results[checkpoint] = {"file": str(path.relative_to(spec.run_dir)), "successes": r["successes"],
                               "episodes": r["episodes"], "success_rate": r["success_rate"],
                               "training_steps": r["training_steps"]}
    record = {"spec": dataclasses.asdict(spec), "results": results, "training": status,
              "train_s": trained - start, "wall_s": time.perf_counter() - start, "host": platform.node(),
              "machine": machine_info(device)}
    write_json_atomic(done, record)
    return record


def run_guarded(spec: RunSpec) -> dict:
    """`run_one`, with a failure recorded instead of raised: RUN/sweep-error.json and the returned record carry
    "error", so that one bad run does not stop the others. A restart tries the run again."""
    from mpdiff.io import write_json_atomic

    error = Path(spec.run_dir) / "sweep-error.json"
    try:
        record = run_one(spec)
    except Exception as e:  # noqa: BLE001 (any failure of one run; KeyboardInterrupt still stops the sweep)
        record = {"spec": dataclasses.asdict(spec), "error": f"{type(e).__name__}: {e}"}
        write_json_atomic(error, record)
        return record
    error.unlink(missing_ok=True)
    return record


def _say(record: dict) -> str:
    s = record["spec"]
    name = f"{s['task']} {s['policy']} {s['preset']} n{s['num_demos'] or 'all'} seed{s['seed']}"
    if "error" in record:
        return f"{name}: FAILED ({record['error'].splitlines()[0]}; {Path(s['run_dir']) / 'sweep-error.json'})"
    rates = ", ".join(f"{k} {v['successes']}/{v['episodes']}" for k, v in record["results"].items())
    return f"{name}: {rates} ({record['wall_s'] / 60:.1f} min)"


def run_local(specs: list[RunSpec], max_parallel: int) -> list[dict]:
    """Each run in a process of its own (spawned, so that no torch state is shared), `max_parallel` at a time.
    Not a multiprocessing Pool: its workers are daemons, which may not start the environment workers that
    checkpoint selection and evaluation use."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    records = []
    # `kill` stops a sweep as Ctrl-C does; Python lets only the main thread set handlers (a sweep started from
    # a notebook's or a service's worker thread keeps whatever SIGTERM handler the process has)
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if in_main else None
    try:
        if max_parallel == 1:
            return [_print(run_guarded(s)) for s in specs]
        context, todo, running = mp.get_context("spawn"), list(specs), {}
        try:
            while todo or running:
                while todo and len(running) < max_parallel:
                    spec = todo.pop(0)
                    (Path(spec.run_dir) / "sweep-error.json").unlink(missing_ok=True)  # a stale one is no answer
                    name = f"mpdiff-{spec.task}-{spec.policy}-seed{spec.seed}"
                    process = context.Process(target=_run_child, args=(spec,), name=name)
                    process.start()
                    running[process.sentinel] = (process, spec)
                for sentinel in wait(list(running)):
                    process, spec = running.pop(sentinel)
                    process.join()
                    records.append(_print(_child_record(spec, process.exitcode)))
        finally:
            # a sweep stopped by a signal stops its runs too (they resume from their checkpoints) instead of
            # leaving them to go on alone
            for process, _ in running.values():
                process.terminate()
            for process, _ in running.values():
                process.join()
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)
    return records


def _run_child(spec: RunSpec) -> None:
    """A run's process: leaves Ctrl-C to the sweep, and ends on the sweep's SIGTERM as a normal exit would (no
    traceback, its semaphores released and its environment workers stopped, where a plain SIGTERM leaves Python
    warning of leaked ones)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_130)
    run_guarded(spec)


def _child_record(spec: RunSpec, exitcode: int | None) -> dict:
    """What a run's process left: its sweep.json or its sweep-error.json; a process killed before it could write
    either (out of memory, say) gets a sweep-error.json with its exit code, so that a restart tries it again."""
    from mpdiff.io import write_json_atomic

    run = Path(spec.run_dir)
    for name in ("sweep.json", "sweep-error.json"):
        if (run / name).exists():
            return json.loads((run / name).read_text())
    record = {"spec": dataclasses.asdict(spec), "error": f"the run's process ended with exit code {exitcode}"}
    run.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run / "sweep-error.json", record)
    return record


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _exit_130(signum: int, frame: object) -> None:
    raise SystemExit(130)


def run_ray(specs: list[RunSpec], address: str | None, max_parallel: int) -> list[dict]:
    """One Ray task per run asking for `threads` CPUs: a local Ray instance, or the cluster at `address`."""
    try:
        import ray
    except ImportError as e:
        raise InputError("--backend ray: Ray is not installed; pip install 'mpdiff[ray]'") from e
    started = not ray.is_initialized()
    if started:
        # A local instance's workers run at nice 0: at Ray's default of 15 they starve beside any busy process
        # (a pure-Python loop ran 23x slower, `import torch` took 70 s instead of 5, with two jobs on 2 cores).
        local = {} if address else {"num_cpus": max_parallel * specs[0].threads,
                                    "_system_config": {"worker_niceness": 0}}
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False, **local)
    try:
        gpus = 0 if specs[0].device == "cpu" else 1
        remote = ray.remote(num_cpus=specs[0].threads, num_gpus=gpus)(run_guarded)
        pending = {remote.remote(s): s for s in specs}
        records = []
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                pending.pop(ref)
                records.append(_print(ray.get(ref)))
        return records
    finally:
        if started:
            ray.shutdown()


def run_slurm(specs: list[RunSpec], folder: Path, params: dict[str, Any]) -> list[dict]:
    """One SLURM array job per run through submitit (folder: its logs); `params` go to update_parameters
    (e.g. slurm_partition, timeout_min)."""
    try:
        import submitit
    except ImportError as e:
        raise InputError("--backend slurm: submitit is not installed; pip install 'mpdiff[slurm]'") from e
    executor = submitit.AutoExecutor(folder=str(folder))
    gpus = {} if specs[0].device == "cpu" else {"gpus_per_node": 1}
    executor.update_parameters(cpus_per_task=specs[0].threads, **gpus, **params)
    jobs = executor.map_array(run_guarded, specs)
    return [_print(job.result()) for job in jobs]


def _print(record: dict) -> dict:
    print(_say(record), flush=True)
    return record


def _check_same_settings(grid: Grid, previous: Path) -> None:
    """A sweep folder takes more tasks, policies, seeds or numbers of demonstrations, but not other settings:
    overrides, presets, eval, data and record do not show in the run directories' names, so a complete run made
    with other settings would be kept as if it were one of this grid's."""
    if not previous.exists():
        return
    axes = {"name": "", "tasks": (), "policies": (), "seeds": (), "num_demos": (), "data": {}, "record": {}}
    before = load_grid(previous)
    old, new = dataclasses.replace(before, **axes), dataclasses.replace(grid, **axes)
    differ = [f.name for f in dataclasses.fields(Grid) if getattr(old, f.name) != getattr(new, f.name)]
    # data and record are per task: a task added later brings its own entry; a task in both must keep its entry.
    shared = set(before.tasks) & set(grid.tasks)
    differ += [key for key in ("data", "record")
               if any(getattr(before, key).get(t) != getattr(grid, key).get(t) for t in shared)]
    if differ:
        raise InputError(f"--out: {previous.parent} holds a sweep with other {', '.join(differ)} ({previous}); "
                         "choose another --out")


def merge_grids(before: Grid, grid: Grid) -> Grid:
    """The grid of a folder that ran `before` and then `grid` (same settings, see `_check_same_settings`): each
    axis the union of both in first-seen order (seeds sorted), data and record merged per task."""
    def union(a: tuple, b: tuple) -> tuple:
        return tuple(dict.fromkeys(a + b))

    return dataclasses.replace(grid, name=before.name, tasks=union(before.tasks, grid.tasks),
                               policies=union(before.policies, grid.policies),
                               seeds=tuple(sorted(set(before.seeds) | set(grid.seeds))),
                               num_demos=union(before.num_demos, grid.num_demos),
                               data=before.data | grid.data, record=before.record | grid.record)


def grid_yaml(grid: Grid) -> bytes:
    """A grid file that `load_grid` reads back as `grid`."""
    import yaml

    from mpdiff.config import to_dict

    return yaml.safe_dump(to_dict(grid), sort_keys=False).encode()


def sweep(grid_path: str | Path, out: str | Path | None = None, *, backend: str = "local", address: str | None = None,
          max_parallel: int | None = None, threads: int | None = None, slurm: dict[str, Any] | None = None,
          device: str = "cpu", progress: bool = True) -> list[dict]:
    """Run the grid into `out` (default sweeps/NAME) and return one record per run, in the grid's order (a failed
    run's record carries "error").

    Without `threads`, the cores are shared out: max_parallel runs (default: one per core) with cores //
    max_parallel torch threads each, so that parallel runs do not oversubscribe the machine."""
    if backend not in BACKENDS:
        raise InputError(f"--backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
    from mpdiff.runtime import resolve_device

    device = str(resolve_device(device))  # "auto" -> cpu or cuda; cuda without a GPU fails here, before any run
    grid = load_grid(grid_path)
    out = Path(out or Path("sweeps") / grid.name)
    cores = os.cpu_count() or 1
    max_parallel = max(1, max_parallel or cores)
    threads = threads or max(1, cores // max_parallel)
    from mpdiff.io import write_bytes_atomic

    previous = out / "grid.yaml"
    _check_same_settings(grid, previous)
    merged = merge_grids(load_grid(previous), grid) if previous.exists() else grid
    out.mkdir(parents=True, exist_ok=True)
    # grid.yaml: every axis value that runs here were asked with; grids.jsonl: each command's own grid
    write_bytes_atomic(previous, Path(grid_path).read_bytes() if merged == grid else grid_yaml(merged))
    with open(out / "grids.jsonl", "a") as f:
        f.write(json.dumps({"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": platform.node(),
                            "grid": dataclasses.asdict(grid)}) + "\n")
    data = prepare_data(grid, out, workers=min(max_parallel, 2), progress=progress)
    specs = expand(grid, out, data, threads, device)
    todo = [s for s in specs if not (Path(s.run_dir) / "sweep.json").exists()]
    print(f"sweep {grid.name}: {len(specs)} runs, {len(specs) - len(todo)} complete, {len(todo)} to do "
          f"({backend}, {max_parallel} in parallel x {threads} torch threads) -> {out}", flush=True)
    if todo:
        if backend == "local":
            run_local(todo, max_parallel)
        elif backend == "ray":
            run_ray(todo, address, max_parallel)
        else:
            run_slurm(todo, out / "slurm", slurm or {})
    records = []
    for s in specs:
        done, error = Path(s.run_dir) / "sweep.json", Path(s.run_dir) / "sweep-error.json"
        records.append(json.loads((done if done.exists() else error).read_text()))
    return records
