"""`mpdiff report`: one HTML page with PNG figures for a run directory or a folder of runs.

It reads what `mpdiff train` and `mpdiff eval` wrote (config.json, metrics.jsonl, eval/*.json with their
episodes, paths and videos) and never re-runs anything. Figures: the results table, motion metrics relative to
the demonstrations (log scale, as the paper's bar chart), tool-tip paths of rollouts over the demonstrations'
(as the paper's trajectory figure), BTM success over the marker-target distance threshold (as the paper's
real-robot figure), OA modes, loss curves; videos are linked from where eval wrote them.
"""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path

import numpy as np

from mpdiff.errors import InputError
from mpdiff.eval.measure import HIGH_RATE, MOTION
from mpdiff.io import write_bytes_atomic

# One order for the chart and both tables: every metric an evaluation reports.
METRICS = (*MOTION, "chunk_join_velocity_jump", *HIGH_RATE)
_BASE_LABELS = {"episode_length": "episode length", "path_length": "path length",
                "instrument_acceleration": "instrument accel.", "instrument_energy": "instrument energy",
                "instrument_jerk": "instrument jerk", "true_jerk": "true jerk", "tissue_acceleration": "tissue accel.",
                "chunk_join_velocity_jump": "chunk-join jump"}
# q is the commanded state normalised to [-1, 1] over the action box, so its derivatives are in 1/s^n
_BASE_UNITS = {"episode_length": "steps", "path_length": "mm", "instrument_acceleration": "1/s²",
               "instrument_energy": "1/s²", "instrument_jerk": "1/s³", "true_jerk": "1/s³",
               "tissue_acceleration": "mm/s²", "chunk_join_velocity_jump": "1/s"}
LABELS = _BASE_LABELS | {f"hr_{k}": f"{v} (high rate)" for k, v in _BASE_LABELS.items()}
UNITS = _BASE_UNITS | {f"hr_{k}": v for k, v in _BASE_UNITS.items()}


def find_runs(root: Path) -> list[Path]:
    """`root` itself when it is a run directory, else the run directories below it (sorted)."""
    if (root / "config.json").exists():
        return [root]
    runs = sorted(p.parent for p in root.glob("**/config.json") if (p.parent / "metrics.jsonl").exists())
    if not runs:
        raise InputError(f"{root}: neither a run directory nor a folder of runs (no config.json found)")
    return runs


def load_results(run: Path) -> list[dict]:
    """The eval results of a run (eval/*.json written by mpdiff eval), each with its episodes and paths."""
    results = []
    for path in sorted((run / "eval").glob("*.json")):
        if "." in path.stem:
            continue
        try:
            result = json.loads(path.read_text())
            stem = path.with_suffix("")
            result["_episodes"] = [json.loads(line) for line in Path(f"{stem}.episodes.jsonl").read_text().splitlines()
                                   if line.strip()]
            with np.load(f"{stem}.paths.npz") as paths:
                result["_paths"] = {k: paths[k] for k in paths.files}
        except (OSError, json.JSONDecodeError, ValueError, KeyError) as e:
            raise InputError(f"{path}: unreadable eval result ({e})") from e
        result["_file"], result["_run"] = path, run
        results.append(result)
    return results


def _label(result: dict) -> str:
    return f"{result['_run'].name}: {result['policy']} ({result['preset']})"


# -- figures ----------------------------------------------------------------------------------------------------


def _plt():  # noqa: ANN202
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _finish(fig, ax, path: Path, title: str) -> bool:  # noqa: ANN001
    """Legend and title, then save as PNG and close."""
    ax.legend(fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return True


def relative_bars(results: list[dict], path: Path) -> bool:
    """Grouped bars of each motion metric relative to the demonstrations, log scale, 1 = as the demos."""
    rows = [r for r in results if r.get("relative_to_demos")]
    metrics = [m for m in METRICS if any((r["relative_to_demos"] or {}).get(m) for r in rows)]
    if not rows or not metrics:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(metrics) + 2), 4.2))
    width = 0.8 / len(rows)
    for i, r in enumerate(rows):
        values = [r["relative_to_demos"].get(m) or np.nan for m in metrics]
        ax.bar(np.arange(len(metrics)) + (i - (len(rows) - 1) / 2) * width, values, width, label=_label(r))
    ax.axhline(1.0, color="black", lw=1, ls="--", label="demonstrations")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(metrics)), [LABELS[m] for m in metrics], rotation=25, ha="right")
    ax.set_ylabel("relative to demonstrations")
    ax.grid(axis="y", which="both", alpha=0.3)
    return _finish(fig, ax, path, "Motion relative to the training demonstrations (lower is gentler)")


def tip_paths(result: dict, path: Path) -> bool:
    """Tool-tip paths (top view, x-y) of the rollouts over those of the demonstrations; one panel per tool."""
    paths = result["_paths"]
    demos = [v for k, v in sorted(paths.items()) if k.startswith("demo_")]
    episodes = {e["index"]: e for e in result["_episodes"]}
    rollouts = [(episodes.get(int(k[3:]), {}), v) for k, v in sorted(paths.items()) if k.startswith("ep_")]
    if not rollouts:
        return False
    tools = rollouts[0][1].shape[1] // 3 if rollouts[0][1].shape[1] % 3 == 0 else 1
    dims = 3 if rollouts[0][1].shape[1] % 3 == 0 else 2
    plt = _plt()
    fig, axes = plt.subplots(1, tools, figsize=(5.2 * tools, 4.6), squeeze=False)
    names = ["left tool", "right tool"] if tools == 2 else ["tool"]
    for t, ax in enumerate(axes[0]):
        sl = slice(dims * t, dims * t + 2)
        for d in demos:
            ax.plot(d[:, sl][:, 0], d[:, sl][:, 1], color="0.6", lw=0.8, alpha=0.6)
        for ep, x in rollouts:
            ax.plot(x[:, sl][:, 0], x[:, sl][:, 1], color="tab:green" if ep.get("success") else "tab:red", lw=1.0,
                    alpha=0.7)
        ax.plot([], [], color="0.6", label=f"demonstrations ({len(demos)})")
        ax.plot([], [], color="tab:green", label="rollout, success")
        ax.plot([], [], color="tab:red", label="rollout, failure")
        ax.set_title(names[t])
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=8)
    fig.suptitle(f"Tool-tip paths, {_label(result)}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def threshold_curve(results: list[dict], path: Path) -> bool:
    """BTM: fraction of episodes whose worse marker came within d of its target, over d (the paper's real-robot
    figure; the task's own success test is d = 3 mm)."""
    rows = [r for r in results if any("closest_distance_mm" in e for e in r["_episodes"])]
    if not rows:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    d = np.linspace(0, 20, 201)
    for r in rows:
        closest = np.array([e.get("closest_distance_mm", np.inf) for e in r["_episodes"]])
        ax.plot(d, [(closest <= x).mean() for x in d], label=_label(r))
    ax.axvline(3.0, color="black", lw=1, ls="--", label="success test (3 mm)")
    ax.set_xlabel("marker-target distance threshold (mm)")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    return _finish(fig, ax, path, "Success over the distance threshold")


def loss_curves(runs: list[Path], path: Path) -> bool:
    """Training and validation loss of every run, log scale."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4))
    drawn = False
    for run in runs:
        records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
        train = [(r["step"], r["loss"]) for r in records if r.get("kind") == "train"]
        val = [(r["step"], r["loss"]) for r in records if r.get("kind") == "val"]
        for points, style, kind in ((train, "-", "train"), (val, "o--", "val")):
            if points:
                ax.plot(*zip(*points, strict=True), style, label=f"{run.name} {kind}", ms=3)
                drawn = True
    if not drawn:
        plt.close(fig)
        return False
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3, which="both")
    return _finish(fig, ax, path, "Loss curves")


def mode_figures(result: dict, path: Path) -> bool:
    """OA: rollout paths over the obstacles coloured by mode, beside the demonstrations, and a mode histogram."""
    episodes = {e["index"]: e for e in result["_episodes"]}
    if not any("mode" in e for e in episodes.values()):
        return False
    from mpdiff.envs.oa import FINISH_Y, OBSTACLES

    plt = _plt()
    cmap = plt.get_cmap("tab20", 24)
    fig = plt.figure(figsize=(15, 5.2))
    left = fig.add_subplot(1, 3, 1)
    middle = fig.add_subplot(1, 3, 2, sharex=left, sharey=left)
    hist = fig.add_subplot(1, 3, 3)
    paths = result["_paths"]
    demo_modes = {k.split("_")[1]: int(v) for k, v in paths.items() if k.startswith("demomode_")}
    demos = [(demo_modes.get(k.split("_")[1], -1), True, v) for k, v in sorted(paths.items()) if k.startswith("demo_")]
    rollouts = [(episodes.get(int(k[3:]), {}).get("mode", -1), bool(episodes.get(int(k[3:]), {}).get("success")), v)
                for k, v in sorted(paths.items()) if k.startswith("ep_")]
    for ax, title, items in ((left, f"demonstrations ({len(demos)})", demos),
                             (middle, f"rollouts ({len(rollouts)}, failures dashed)", rollouts)):
        for x, y, r in OBSTACLES.values():
            ax.add_patch(plt.Circle((1000 * x, 1000 * y), 1000 * r, color="0.3"))
        ax.axhline(1000 * FINISH_Y, color="black", lw=0.8, ls=":")
        for mode, success, p in items:
            if success and mode >= 0:
                ax.plot(p[:, 0], p[:, 1], color=cmap(mode), lw=1.1, alpha=0.9)
            else:
                ax.plot(p[:, 0], p[:, 1], color="0.55", lw=0.8, ls="--", alpha=0.8)
        ax.set_title(f"{title}, coloured by mode")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_aspect("equal", adjustable="box")
    modes = [e.get("mode", -1) for e in episodes.values() if e.get("success")]
    counts = np.bincount([m for m in modes if m >= 0], minlength=24)
    demo_counts = np.bincount([m for m in demo_modes.values() if m >= 0], minlength=24)
    hist.bar(np.arange(24) - 0.2, demo_counts / max(1, demo_counts.sum()), 0.4, color="0.6", label="demos")
    hist.bar(np.arange(24) + 0.2, counts / max(1, counts.sum()), 0.4, color=[cmap(i) for i in range(24)],
             label="successful rollouts")
    hist.set_xlabel("mode (l1 * 12 + l2 * 4 + l3)")
    hist.set_ylabel("share")
    return _finish(fig, hist, path, "Modes")


# -- the page -------------------------------------------------------------------------------------------------------


def _fmt(v: object, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return html.escape(str(v))


def _table(results: list[dict]) -> str:
    shown = [m for m in METRICS if any((r.get("relative_to_demos") or {}).get(m) is not None for r in results)]
    head = ["run", "task", "policy", "preset", "checkpoint (step)", "training demos", "episodes",
            "success (95 % CI)", "latency median / p95 (ms)"] + [f"{LABELS[m]} (ratio)" for m in shown]
    rows = []
    for r in results:
        low, high = r["success_interval"]
        lat = r.get("latency_ms") or {}
        rel = r.get("relative_to_demos") or {}
        cells = [r["_run"].name, r["task"], r["policy"], r["preset"], f"{r['checkpoint']} ({r['training_steps']})",
                 (r.get("demos") or {}).get("used"), r["episodes"],
                 f"{r['success_rate']:.0%} ({low:.0%}-{high:.0%})",
                 f"{_fmt(lat.get('median_ms'))} / {_fmt(lat.get('p95_ms'))}" if lat else "-"] + [rel.get(m)
                                                                                                 for m in shown]
        rows.append("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in cells) + "</tr>")
    return ("<table><thead><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr></thead><tbody>"
            + "".join(rows) + "</tbody></table>")


def _metrics_table(result: dict) -> str:
    demo = (result.get("demos") or {}).get("metrics") or {}
    rel = result.get("relative_to_demos") or {}
    ok, rel_ok = result.get("metrics_successful") or {}, result.get("relative_to_demos_successful") or {}
    names = [m for m in METRICS if m in result["metrics"]] + [m for m in result["metrics"] if m not in METRICS]
    rows = "".join(f"<tr><td>{html.escape(LABELS.get(k, k))} ({UNITS.get(k, '-')})</td>"
                   f"<td>{_fmt(result['metrics'][k], 4)}</td><td>{_fmt(demo.get(k), 4)}</td>"
                   f"<td>{_fmt(rel.get(k))}</td><td>{_fmt(ok.get(k), 4)}</td><td>{_fmt(rel_ok.get(k))}</td></tr>"
                   for k in names)
    task = "".join(f"<tr><td>{html.escape(k)}</td><td colspan=5>{_fmt(v, 4)}</td></tr>"
                   for k, v in (result.get("task_metrics") or {}).items() if not isinstance(v, dict))
    return ("<table><thead><tr><th>metric (unit)</th><th>all rollouts</th><th>demonstrations</th><th>ratio</th>"
            "<th>successful rollouts</th><th>ratio</th></tr></thead>"
            f"<tbody>{rows}{task}</tbody></table>")


STYLE = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1400px;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:14px}th,td{border:1px solid #ccc;padding:4px 8px;
text-align:right}th{background:#f0f0f0}td:first-child,th:first-child{text-align:left}img{max-width:100%;
border:1px solid #ddd;margin:0.5em 0}video{width:256px;margin:4px}.note{color:#555;font-size:13px}"""


def write_report(root: Path, out: Path | None = None) -> Path:
    """Write out/index.html (default root/report) with its figures; returns the page's path."""
    root = Path(root)
    if not root.exists():
        raise InputError(f"{root}: no such directory")
    runs = find_runs(root)
    results = [r for run in runs for r in load_results(run)]
    out = Path(out) if out is not None else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>mpdiff report: {html.escape(root.name)}"
             f"</title><style>{STYLE}</style></head><body><h1>mpdiff report: {html.escape(root.name)}</h1>"]
    if results:
        machine = results[0].get("machine") or {}
        parts.append(f"<p class=note>Evaluated on {html.escape(str(machine.get('cpu')))} "
                     f"({machine.get('cores')} cores, GPU: {html.escape(str(machine.get('gpu')))}); git commit "
                     f"{html.escape(str(results[0].get('git_commit')))}"
                     f"{' (with local changes)' if results[0].get('git_dirty') else ''}. Ratios divide a metric by"
                     " the same metric of the run's training demonstrations (1 = as the demonstrations; lower is"
                     " gentler). Training demos: the demonstrations the run trained on, after its validation split."
                     " Motion metrics are of the commanded state normalised to [-1, 1] over the action box, at the"
                     " control rate; the high-rate (hr) ones of the setpoint stream a controller follows at the"
                     " evaluation's setpoint rate, and the demonstrations' of their linear interpolation at that"
                     " rate, which is what the environment executes for them.</p>")
        parts.append("<h2>Results</h2>" + _table(results))
    else:
        parts.append("<p>No evaluation results yet: run <code>mpdiff eval RUN --task TASK</code>.</p>")
    figures = []
    if relative_bars(results, out / "relative.png"):
        figures.append(("Motion relative to the demonstrations", "relative.png"))
    if threshold_curve(results, out / "threshold.png"):
        figures.append(("Success over the marker-target distance threshold", "threshold.png"))
    if loss_curves(runs, out / "loss.png"):
        figures.append(("Loss curves", "loss.png"))
    for title, name in figures:
        parts.append(f"<h2>{html.escape(title)}</h2><img src='{name}' alt='{html.escape(title)}'>")
    for i, r in enumerate(results):
        parts.append(f"<h2>{html.escape(_label(r))} on {r['task']}</h2>")
        low, high = r["success_interval"]
        rate = (f"executed as {r['control_hz']:g} Hz setpoints" if r["control_hz"]
                else "executed at the task's control rate")
        workers = f"{r['workers']} worker{'s' if r['workers'] != 1 else ''}"
        parts.append(f"<p class=note>Checkpoint <code>{html.escape(str(r['checkpoint']))}</code> (step "
                     f"{r['training_steps']}): success {r['successes']}/{r['episodes']} = {r['success_rate']:.0%} "
                     f"(95 % interval {low:.0%}-{high:.0%}); reset seeds {r.get('reset_seed', '-')} + i, sampling "
                     f"seed {r['seed']}; chunks of t_act {r['t_act']} steps {rate}; {workers}, "
                     f"{r['wall_s']:.0f} s; {len(r['failed_episodes'])} episodes failed to run.</p>")
        parts.append(_metrics_table(r))
        if tip_paths(r, out / f"paths_{i}.png"):
            parts.append(f"<img src='paths_{i}.png' alt='tool-tip paths'>")
        if mode_figures(r, out / f"modes_{i}.png"):
            parts.append(f"<img src='modes_{i}.png' alt='modes'>")
        videos = r.get("files", {}).get("videos")
        if videos:  # copied into the report folder, so that it can be moved or zipped whole
            (out / "videos").mkdir(exist_ok=True)
            for video in sorted((r["_file"].parent / videos).glob("*.mp4")):
                rel = f"videos/{i}_{video.name}"
                shutil.copyfile(video, out / rel)
                parts.append(f"<figure style='display:inline-block'><video controls muted src='{html.escape(rel)}'>"
                             f"</video><figcaption>{html.escape(video.stem)}</figcaption></figure>")
    parts.append("</body></html>")
    page = out / "index.html"
    write_bytes_atomic(page, "\n".join(parts).encode())
    return page
