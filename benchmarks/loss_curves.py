"""Training and validation losses of several runs in one picture, and their validation losses side by side.

    python benchmarks/loss_curves.py RUN_A RUN_B [...] --out curves.png [--labels A B ...]

Reads each run's metrics.jsonl (steps, "train" and "val" records); prints one row per validation step with every
run's loss and its ratio to the first run's, and draws the training loss (lines) and validation loss (markers)
of all runs on a log scale. Made to show that a change to the arithmetic (train.precision) leaves the curves alone.
"""

import argparse
import json
from pathlib import Path


def losses(run: Path, kind: str) -> dict[int, float]:
    """{step: loss} of the run's records of this kind (a resumed run's repeated steps keep the last)."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return {r["step"]: r["loss"] for r in rows if r.get("kind") == kind and "loss" in r}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run directories (each with metrics.jsonl)")
    parser.add_argument("--labels", nargs="+", help="a label per run (default: the directory names)")
    parser.add_argument("--out", type=Path, required=True, help="the PNG to write")
    args = parser.parse_args()
    labels = args.labels or [run.name for run in args.runs]
    if len(labels) != len(args.runs):
        parser.error(f"{len(labels)} labels for {len(args.runs)} runs")
    train = [losses(run, "train") for run in args.runs]
    val = [losses(run, "val") for run in args.runs]

    print("step  " + "  ".join(f"{label:>12}" for label in labels) + "  (validation loss; x: ratio to the first)")
    for step in sorted(set(val[0]).intersection(*val[1:])):
        first = val[0][step]
        cells = [f"{v[step]:.5f} x{v[step] / first:.3f}" if i else f"{first:.5f}" for i, v in enumerate(val)]
        print(f"{step:>5} " + "  ".join(f"{c:>12}" for c in cells))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8), dpi=120)
    for label, t, v in zip(labels, train, val, strict=True):
        line, = ax.plot(sorted(t), [t[s] for s in sorted(t)], lw=1.0, label=f"{label} train")
        ax.plot(sorted(v), [v[s] for s in sorted(v)], "o", ms=4, color=line.get_color(), label=f"{label} validation")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
