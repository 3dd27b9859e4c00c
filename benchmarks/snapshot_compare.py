"""Compare two outputs of benchmarks/snapshot.sh: every stored array, every training and validation loss, the
evaluation metrics. Prints each difference and their count; exit status 1 when there is any.

    python benchmarks/snapshot_compare.py BEFORE AFTER
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

KEYS = ("successes", "metrics", "task_metrics", "relative_to_demos", "metrics_successful")


def losses(run: Path) -> list:
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line]
    return [(r["step"], r.get("loss")) for r in records if r["kind"] in ("train", "val")]


def main(a: Path, b: Path) -> int:
    differences = 0
    for f in sorted(a.rglob("*.npz")):
        x, y = np.load(f), np.load(b / f.relative_to(a))
        for key in x.files:
            if not np.array_equal(x[key], y[key]):
                print(f"differs: {f.relative_to(a)} {key}")
                differences += 1
    for task in ("btm", "rt", "oa"):
        if losses(a / f"run_{task}") != losses(b / f"run_{task}"):
            print(f"differs: run_{task} losses")
            differences += 1
        ea, eb = (json.loads((d / f"eval_{task}.json").read_text()) for d in (a, b))
        for key in KEYS:
            if ea.get(key) != eb.get(key):
                print(f"differs: eval_{task} {key}")
                differences += 1
    print(f"differences: {differences}")
    return 1 if differences else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
