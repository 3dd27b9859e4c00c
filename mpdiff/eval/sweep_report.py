"""`mpdiff report SWEEP_DIR`: the paper's artefacts from the runs of one or more sweeps.

It reads every RUN/sweep.json below the folder and the evaluation results they name, never re-runs anything,
and writes into OUT (default SWEEP_DIR/report):

    index.html                  all of the below, every number linked to its run directory
    table1_best.md / .csv       Table I: success per task (columns) and policy (rows), mean and standard deviation
    table1_last.md / .csv       over training seeds, the 95 % Wilson interval of the pooled episodes; the paper
                                reports the best checkpoint, the last one is beside it
    motion.csv, motion_TASK.png motion metrics relative to the training demonstrations per policy (log scale)
    data_efficiency.csv / .png  success over the number of demonstrations, for tasks swept over several
    latency.csv / .png          batch-1 latency per policy and the chunk rate it allows, against the rate needed

A cell of Table I pools the runs of one task and policy that train on all the demonstrations (`nall`), else on
the most a sweep gave that task.
"""

from __future__ import annotations

import csv
import html
import io
import json
import math
import os
import statistics
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mpdiff.errors import InputError
from mpdiff.eval.metrics import success_interval
from mpdiff.eval.report import LABELS, METRICS, STYLE, UNITS, _finish, _plt
from mpdiff.io import write_bytes_atomic

CHECKPOINTS = ("best", "last")


@dataclass
class Row:
    """One run's evaluation of one checkpoint."""

    task: str
    policy: str  # the run folder's policy name (POLICY or POLICY-PRESET)
    num_demos: int | None  # the grid's number of demonstrations; None: all
    seed: int
    checkpoint: str
    run: Path
    result: dict  # the evaluation's JSON (mpdiff eval)
    record: dict  # the run's sweep.json

    @property
    def successes(self) -> int:
        return int(self.result["successes"])

    @property
    def episodes(self) -> int:
        return int(self.result["episodes"])


@dataclass
class Cell:
    """The runs of one task, policy, number of demonstrations and checkpoint, pooled."""

    rows: list[Row] = field(default_factory=list)

    @property
    def rates(self) -> list[float]:
        return [r.successes / r.episodes for r in self.rows]

    @property
    def mean(self) -> float:
        return statistics.mean(self.rates)

    @property
    def std(self) -> float | None:  # sample standard deviation over seeds; None for one seed
        return statistics.stdev(self.rates) if len(self.rows) > 1 else None

    @property
    def interval(self) -> tuple[float, float]:
        _, low, high = success_interval(sum(r.successes for r in self.rows), sum(r.episodes for r in self.rows))
        return low, high


def is_sweep(root: Path) -> bool:
    """True when `root` holds sweep runs (RUN/sweep.json below it) and is not itself a run directory."""
    return not (root / "config.json").exists() and any(root.glob("**/sweep.json"))


def collect(root: Path) -> list[Row]:
    """Every evaluated checkpoint of every complete sweep run below `root`."""
    rows = []
    for done in sorted(root.glob("**/sweep.json")):
        try:
            record = json.loads(done.read_text())
            spec = record["spec"]
            for checkpoint, entry in record["results"].items():
                result = json.loads((done.parent / entry["file"]).read_text())
                rows.append(Row(task=spec["task"], policy=Path(spec["run_dir"]).parts[-3],
                                num_demos=spec["num_demos"], seed=int(spec["seed"]), checkpoint=checkpoint,
                                run=done.parent, result=result, record=record))
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise InputError(f"{done}: unreadable sweep record or evaluation ({type(e).__name__}: {e})") from e
    if not rows:
        raise InputError(f"{root}: no complete sweep runs (no RUN/sweep.json below it)")
    return rows


def _order(names, known: tuple[str, ...]) -> list[str]:
    """Known names in their registry order, the others after them, sorted."""
    names = set(names)
    base = {n: n.split("-")[0] for n in names}
    return sorted(names, key=lambda n: (known.index(base[n]) if base[n] in known else len(known), n))


def table_cells(rows: list[Row], checkpoint: str) -> dict[tuple[str, str], Cell]:
    """Table I's cells: (task, policy) -> the runs on all demonstrations (else the most there are)."""
    main: dict[str, int | None] = {}
    for r in rows:
        if r.task not in main or main[r.task] is not None and (r.num_demos is None or r.num_demos > main[r.task]):
            main[r.task] = r.num_demos
    cells: dict[tuple[str, str], Cell] = defaultdict(Cell)
    for r in rows:
        if r.checkpoint == checkpoint and r.num_demos == main[r.task]:
            cells[r.task, r.policy].rows.append(r)
    return dict(cells)


def _ranks(cells: dict[tuple[str, str], Cell], task: str) -> dict[str, int]:
    """policy -> 1 for the best mean success on `task`, 2 for the second (ties share a rank)."""
    means = sorted({round(c.mean, 6) for (t, _), c in cells.items() if t == task}, reverse=True)
    return {p: means.index(round(c.mean, 6)) + 1 for (t, p), c in cells.items() if t == task}


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _marked(cells: dict[tuple[str, str], Cell], task: str, policy: str, bold: tuple[str, str]) -> str:
    """A cell's mean ± std (%), between `bold` when it is the best on its task and underlined when second."""
    c = cells[task, policy]
    rank = _ranks(cells, task)[policy]
    value = _pct(c.mean) + (f" ± {_pct(c.std)}" if c.std is not None else "")
    return f"{bold[0]}{value}{bold[1]}" if rank == 1 else f"<u>{value}</u>" if rank == 2 else value


def table1_markdown(cells: dict[tuple[str, str], Cell], tasks: list[str], policies: list[str]) -> str:
    """Markdown Table I: mean ± std (%) over seeds, best bold, second underlined, [95 % interval] and seeds."""
    lines = ["| policy | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for p in policies:
        out = []
        for t in tasks:
            c = cells.get((t, p))
            if c is None:
                out.append("-")
                continue
            value = _marked(cells, t, p, ("**", "**"))
            low, high = c.interval
            out.append(f"{value} [{_pct(low)}, {_pct(high)}] ({len(c.rows)})")
        lines.append(f"| {p} | " + " | ".join(out) + " |")
    return "\n".join(lines) + "\n"


def table1_csv(cells: dict[tuple[str, str], Cell], checkpoint: str, root: Path) -> str:
    """One line per cell; `runs` are the run directories relative to the sweep folder `root`."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["task", "policy", "checkpoint", "seeds", "mean_success", "std_success", "successes", "episodes",
                "ci95_low", "ci95_high", "per_seed", "runs"])
    for (t, p), c in sorted(cells.items()):
        low, high = c.interval
        w.writerow([t, p, checkpoint, len(c.rows), f"{c.mean:.4f}", "" if c.std is None else f"{c.std:.4f}",
                    sum(r.successes for r in c.rows), sum(r.episodes for r in c.rows), f"{low:.4f}", f"{high:.4f}",
                    " ".join(f"{r.successes}/{r.episodes}" for r in c.rows),
                    " ".join(os.path.relpath(r.run, root) for r in c.rows)])
    return buf.getvalue()


README_BEGIN, README_END = "<!-- results:begin -->", "<!-- results:end -->"


def verdicts(cells: dict[tuple[str, str], Cell], tasks: list[str], reference: str = "mpd") -> dict[str, str]:
    """Per task, where `reference` stands against the best other policy: "wins" when its 95 % interval lies above
    theirs, "loses" when below, else "ties"; tasks without the reference or another policy are left out."""
    out = {}
    for task in tasks:
        if (task, reference) not in cells:
            continue
        others = [(c.mean, p, c) for (t, p), c in cells.items() if t == task and p != reference]
        if not others:
            continue
        _, best, other = max(others, key=lambda x: x[0])
        (low, high), (o_low, o_high) = cells[task, reference].interval, other.interval
        word = "wins" if low > o_high else "loses" if high < o_low else "ties"
        gap = 100 * (cells[task, reference].mean - other.mean)
        out[task] = f"{task}: {reference} {word} against {best} ({gap:+.1f} points)"
    return out


def motion_verdicts(cells: dict[tuple[str, str], Cell], tasks: list[str], reference: str = "mpd",
                    metric: str = "instrument_energy") -> dict[str, str]:
    """Per task, `reference`'s mean ratio of `metric` to the demonstrations beside the other policies' range;
    tasks where the reference or every other policy lacks the metric are left out."""
    out = {}
    for task in tasks:
        ref = _mean_relative(cells[task, reference]).get(metric) if (task, reference) in cells else None
        others = [v for (t, p), c in cells.items() if t == task and p != reference
                  if (v := _mean_relative(c).get(metric)) is not None]
        if ref is not None and others:
            span = f"{min(others):.2f}x" if len(others) == 1 else f"{min(others):.2f}-{max(others):.2f}x"
            out[task] = f"{task}: {reference} {ref:.2f}x, the others {span}"
    return out


def readme_block(cells: dict[tuple[str, str], Cell], tasks: list[str], policies: list[str], source: str) -> str:
    """The README's results: Table I in Markdown, where MPD wins, ties or loses, and where it comes from."""
    lines = [README_BEGIN, "", table1_markdown(cells, tasks, policies).rstrip(), ""]
    said = verdicts(cells, tasks)
    if said:
        lines += ["Against the best baseline per task (95 % intervals of the pooled episodes): "
                  + "; ".join(said.values()) + ".", ""]
    moved = motion_verdicts(cells, tasks)
    if moved:
        lines += ["Instrument energy relative to the training demonstrations (lower is gentler): "
                  + "; ".join(moved.values()) + ".", ""]
    lines += [f"Generated by `mpdiff report` from [{source}]({source}).", "", README_END]
    return "\n".join(lines)


def replace_readme_block(readme: Path, block: str) -> None:
    """Replace the text between the results markers of `readme` (atomically). Raises InputError without them."""
    text = readme.read_text()
    if README_BEGIN not in text or README_END not in text:
        raise InputError(f"{readme}: no {README_BEGIN} ... {README_END} block to replace")
    head, rest = text.split(README_BEGIN, 1)
    _, tail = rest.split(README_END, 1)
    write_bytes_atomic(readme, (head + block + tail).encode())


def _mean_relative(cell: Cell) -> dict[str, float]:
    """Per motion metric, the mean over the cell's runs of its ratio to the training demonstrations."""
    out = {}
    for m in METRICS:
        values = [v for r in cell.rows if (v := (r.result.get("relative_to_demos") or {}).get(m)) is not None]
        if values:
            out[m] = statistics.mean(values)
    return out


def motion_figure(cells: dict[tuple[str, str], Cell], task: str, policies: list[str], path: Path) -> bool:
    """Grouped bars per motion metric, one bar per policy, ratio to the demonstrations on a log scale."""
    rel = {p: _mean_relative(cells[task, p]) for p in policies if (task, p) in cells}
    metrics = [m for m in METRICS if any(m in r for r in rel.values())]
    if not metrics:
        return False
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(8.0, 1.1 * len(metrics) + 2), 4.2))
    width = 0.8 / len(rel)
    for i, (p, values) in enumerate(rel.items()):
        ax.bar(np.arange(len(metrics)) + (i - (len(rel) - 1) / 2) * width, [values.get(m, np.nan) for m in metrics],
               width, label=p)
    ax.axhline(1.0, color="black", lw=1, ls="--", label="demonstrations")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(metrics)), [LABELS[m] for m in metrics], rotation=25, ha="right")
    ax.set_ylabel("relative to demonstrations")
    ax.grid(axis="y", which="both", alpha=0.3)
    return _finish(fig, ax, path, f"{task}: motion relative to the training demonstrations (lower is gentler)")


def data_efficiency(rows: list[Row], checkpoint: str) -> dict[str, dict[str, dict[int, Cell]]]:
    """task -> policy -> number of demonstrations -> cell, for tasks swept over two or more numbers."""
    out: dict[str, dict[str, dict[int, Cell]]] = defaultdict(lambda: defaultdict(lambda: defaultdict(Cell)))
    for r in rows:
        if r.checkpoint == checkpoint and r.num_demos is not None:
            out[r.task][r.policy][r.num_demos].rows.append(r)
    return {t: {p: dict(sorted(by_n.items())) for p, by_n in ps.items()} for t, ps in out.items()
            if len({n for by_n in ps.values() for n in by_n}) > 1}


def data_efficiency_figure(curves: dict[str, dict[str, dict[int, Cell]]], path: Path) -> bool:
    if not curves:
        return False
    plt = _plt()
    fig, axes = plt.subplots(1, len(curves), figsize=(5.2 * len(curves), 4.0), squeeze=False)
    for ax, (task, policies) in zip(axes[0], curves.items(), strict=True):
        for p, by_n in policies.items():
            ns = list(by_n)
            ax.errorbar(ns, [100 * c.mean for c in by_n.values()], yerr=[100 * (c.std or 0) for c in by_n.values()],
                        marker="o", capsize=3, label=p)
        ax.set_xlabel("demonstrations")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.set_title(task)
        ax.legend(fontsize=8)
    fig.suptitle("Success over the number of demonstrations\n(mean and std over seeds)", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def latency_rows(rows: list[Row]) -> list[dict]:
    """Per task, policy and machine (last checkpoint): the median over runs of the batch-1 median and p95 latency,
    the chunk rate it allows (1 / median) and the rate the task needs (control rate / executed actions per chunk).
    Timings from different machines are never pooled: a folder grown across sessions gets one row per machine."""
    from mpdiff.tasks import get_task

    def machine(r: Row) -> str:
        m = r.result.get("machine") or {}
        return f"{m.get('cpu')}, {m.get('torch_threads')} threads, {m.get('device')}"

    groups: dict[tuple[str, str, str], list[Row]] = defaultdict(list)
    for r in rows:
        if r.checkpoint == "last" and r.result.get("latency_ms"):
            groups[r.task, r.policy, machine(r)].append(r)
    out = []
    for (task, policy, where), rs in sorted(groups.items()):
        median = statistics.median(r.result["latency_ms"]["median_ms"] for r in rs)
        p95 = statistics.median(r.result["latency_ms"]["p95_ms"] for r in rs)
        hz = rs[0].result.get("control_hz") or 1 / get_task(task).dt
        needed = hz / rs[0].result["t_act"]
        out.append({"task": task, "policy": policy, "runs": len(rs), "median_ms": median, "p95_ms": p95,
                    "chunk_rate_hz": 1000 / median, "needed_hz": needed, "machine": where})
    return out


def latency_figure(lat: list[dict], path: Path) -> bool:
    if not lat:
        return False
    plt = _plt()
    tasks = sorted({r["task"] for r in lat})
    machines = list(dict.fromkeys(r["machine"] for r in lat))
    series = list(dict.fromkeys((r["policy"], r["machine"]) for r in lat))  # one bar per policy and machine
    fig, ax = plt.subplots(figsize=(max(6.0, 1.4 * len(tasks) + 2), 4.0))
    width = 0.8 / len(series)
    for i, (p, m) in enumerate(series):
        values = {r["task"]: r["median_ms"] for r in lat if (r["policy"], r["machine"]) == (p, m)}
        ax.bar(np.arange(len(tasks)) + (i - (len(series) - 1) / 2) * width, [values.get(t, np.nan) for t in tasks],
               width, label=p if len(machines) == 1 else f"{p} ({m.split(',')[0]})")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(tasks)), tasks)
    ax.set_ylabel("batch-1 latency, median (ms)")
    ax.grid(axis="y", which="both", alpha=0.3)
    return _finish(fig, ax, path, "Inference time per chunk")


def _csv(header: list[str], rows: list[list]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def _link(out: Path, run: Path, text: str) -> str:
    return f"<a href='{html.escape(os.path.relpath(run, out))}/'>{html.escape(text)}</a>"


def _table1_html(cells: dict[tuple[str, str], Cell], tasks: list[str], policies: list[str], out: Path) -> str:
    head = "<tr><th>policy</th>" + "".join(f"<th>{html.escape(t)} (%)</th>" for t in tasks) + "</tr>"
    body = []
    for p in policies:
        tds = []
        for t in tasks:
            c = cells.get((t, p))
            if c is None:
                tds.append("<td>-</td>")
                continue
            value = _marked(cells, t, p, ("<b>", "</b>"))
            low, high = c.interval
            seeds = " ".join(_link(out, r.run, f"s{r.seed}: {r.successes}/{r.episodes}") for r in c.rows)
            tds.append(f"<td>{value}<br><small>95 % CI {_pct(low)}-{_pct(high)}<br>{seeds}</small></td>")
        body.append(f"<tr><td>{html.escape(p)}</td>{''.join(tds)}</tr>")
    return f"<table><thead>{head}</thead><tbody>{''.join(body)}</tbody></table>"


def _seeds_note(rows: list[Row]) -> str:
    from mpdiff.eval.select import SELECT_RESET_SEED

    evals = sorted({(r.result["reset_seed"], r.episodes) for r in rows})
    text = "; ".join(f"{s} to {s + n - 1}" for s, n in evals)
    seeds = sorted({r.seed for r in rows})
    return (f"Evaluation episodes reset with the seeds {text}: the demonstrations were recorded on reset seeds 0, 1, "
            f"... and closed-loop checkpoint selection (the <code>best</code> checkpoint) used {SELECT_RESET_SEED} + "
            f"i, so no evaluation episode was seen in training or selection. Training seeds: "
            f"{', '.join(map(str, seeds))}.")


def write_sweep_report(root: str | Path, out: str | Path | None = None, readme: str | Path | None = None) -> Path:
    """Write the report of the sweep runs below `root` into `out` (default root/report); returns index.html.
    With `readme`, also replace that file's results block with Table I of the best checkpoint and the verdicts."""
    from mpdiff.policies import POLICY_NAMES
    from mpdiff.tasks import TASKS

    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such directory")
    rows = collect(root)
    out = Path(out) if out is not None else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    tasks = _order({r.task for r in rows}, tuple(TASKS))
    policies = _order({r.policy for r in rows}, tuple(POLICY_NAMES))
    checkpoints = [c for c in CHECKPOINTS if any(r.checkpoint == c for r in rows)]
    records = {str(r.run): r.record for r in rows}
    machines = sorted({f"{m.get('cpu')} ({m.get('cores')} cores, GPU {m.get('gpu')})"
                       for rec in records.values() if (m := rec.get("machine"))})
    hours = sum(rec.get("wall_s", 0) for rec in records.values()) / 3600
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>mpdiff sweep report: {html.escape(root.name)}"
             f"</title><style>{STYLE}</style></head><body><h1>mpdiff sweep report: {html.escape(root.name)}</h1>",
             f"<p class=note>{len(records)} runs on {html.escape(', '.join(machines))}; {hours:.1f} run-hours of wall "
             f"time (training, selection and evaluation, summed over runs). {_seeds_note(rows)} Success is in %: the "
             "mean ± standard deviation over training seeds (none for one seed), then the 95 % Wilson interval of "
             "the pooled episodes and each seed's result, linked to its run directory. Best in bold, second "
             "underlined.</p>"]
    for checkpoint in checkpoints:
        cells = table_cells(rows, checkpoint)
        md = table1_markdown(cells, tasks, policies)
        write_bytes_atomic(out / f"table1_{checkpoint}.md", md.encode())
        write_bytes_atomic(out / f"table1_{checkpoint}.csv", table1_csv(cells, checkpoint, root).encode())
        title = "the best checkpoint by closed-loop selection (as the paper)" if checkpoint == "best" else \
            "the last checkpoint"
        parts.append(f"<h2>Table I: success, {title}</h2>" + _table1_html(cells, tasks, policies, out))
    shown = "best" if "best" in checkpoints else checkpoints[0]
    cells = table_cells(rows, shown)
    said = verdicts(cells, tasks)
    if said:
        parts.append("<p>Against the best baseline per task (" + shown + " checkpoint, 95 % intervals): "
                     + html.escape("; ".join(said.values())) + ".</p>")
    if readme is not None:
        source = os.path.relpath(out / f"table1_{shown}.md", Path(readme).parent)
        replace_readme_block(Path(readme), readme_block(cells, tasks, policies, source))
    motion = []
    parts.append(f"<h2>Motion relative to the demonstrations ({shown} checkpoint)</h2><p class=note>The mean over "
                 "seeds of each metric divided by the same metric of the run's training demonstrations (1 = as the "
                 "demonstrations, lower is gentler), as the paper's figure.</p>")
    for task in tasks:
        for p in policies:
            if (task, p) in cells:
                rel = _mean_relative(cells[task, p])
                motion.append([task, p, shown, len(cells[task, p].rows)] + [_num(rel.get(m)) for m in METRICS])
        if motion_figure(cells, task, policies, out / f"motion_{task}.png"):
            parts.append(f"<img src='motion_{task}.png' alt='motion {html.escape(task)}'>")
    write_bytes_atomic(out / "motion.csv", _csv(["task", "policy", "checkpoint", "seeds"]
                                                + [f"{m} ({UNITS[m]}, ratio)" for m in METRICS], motion).encode())
    curves = data_efficiency(rows, shown)
    if curves:
        data_rows = [[t, p, n, len(c.rows), f"{c.mean:.4f}", "" if c.std is None else f"{c.std:.4f}"]
                     for t, ps in curves.items() for p, by_n in ps.items() for n, c in by_n.items()]
        write_bytes_atomic(out / "data_efficiency.csv", _csv(["task", "policy", "num_demos", "seeds",
                                                              "mean_success", "std_success"], data_rows).encode())
        data_efficiency_figure(curves, out / "data_efficiency.png")
        parts.append(f"<h2>Success over the number of demonstrations ({shown} checkpoint)</h2>"
                     "<img src='data_efficiency.png' alt='data efficiency'>")
    lat = latency_rows(rows)
    if lat:
        write_bytes_atomic(out / "latency.csv", _csv(list(lat[0]), [list(r.values()) for r in lat]).encode())
        latency_figure(lat, out / "latency.png")
        trs = "".join(f"<tr><td>{html.escape(r['task'])}</td><td>{html.escape(r['policy'])}</td><td>{r['runs']}</td>"
                      f"<td>{r['median_ms']:.1f}</td><td>{r['p95_ms']:.1f}</td><td>{r['chunk_rate_hz']:.1f}</td>"
                      f"<td>{r['needed_hz']:.2f}</td><td>{html.escape(r['machine'])}</td></tr>" for r in lat)
        parts.append("<h2>Inference time</h2><p class=note>Batch-1 <code>agent.act</code> latency measured by each "
                     "run's evaluation (the median over runs of their median and 95th percentile), the chunk rate it "
                     "allows and the rate the task needs (its control rate over the actions executed per chunk)."
                     "</p><table><thead><tr><th>task</th><th>policy</th><th>runs</th><th>median (ms)</th>"
                     "<th>p95 (ms)</th><th>chunk rate (Hz)</th><th>needed (Hz)</th><th>machine</th></tr></thead>"
                     f"<tbody>{trs}</tbody></table><img src='latency.png' alt='latency'>")
    parts.append("</body></html>")
    page = out / "index.html"
    write_bytes_atomic(page, "\n".join(parts).encode())
    return page


def _num(v: float | None) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4g}"
