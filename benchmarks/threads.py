"""Training speed by torch thread count, optionally with competing jobs: which `--threads` default holds up?

    python benchmarks/threads.py [--steps 300] [--preset tiny] [--competitors 1] [--threads 1 2]
        [--wait-policy default passive]

Trains an OA MPD (`mpdiff train ... --preset tiny`, or cpu) once per setting, back to back, while `--competitors`
single-threaded busy loops (numpy matrix products, like another training job) run on the same cores, and prints
steps/s (the last log window of metrics.jsonl), the load average and the setting. OMP_WAIT_POLICY=PASSIVE makes
idle OpenMP threads sleep instead of spinning.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
from pathlib import Path

OA = Path(os.environ.get("MPDIFF_OA_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" /
                         "obstacle_avoidance"))


def _busy() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    import numpy as np

    a = np.random.default_rng(0).standard_normal((300, 300))
    while True:
        a = np.tanh(a @ a)


def speed(threads: int, policy: str, steps: int, preset: str) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
        # "active" (spin, libgomp's default) must be asked for: mpdiff's CLI makes PASSIVE its default
        env["OMP_WAIT_POLICY"] = policy.upper()
        subprocess.run([sys.executable, "-m", "mpdiff.cli", "train", "--data", str(OA), "--task", "oa", "--policy",
                        "mpd", "--preset", preset, "--steps", str(steps), "--out", f"{tmp}/run", "--no-progress",
                        "--device", "cpu", "--train.log_every=50", "--train.val_every=0", "--train.eval_every=0",
                        "--threads", str(threads)],
                       check=True, env=env, capture_output=True)
        records = [json.loads(line) for line in Path(f"{tmp}/run/metrics.jsonl").read_text().splitlines()]
        return [r for r in records if r["kind"] == "train"][-1]["steps_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--preset", default="tiny", choices=("tiny", "cpu"))
    parser.add_argument("--competitors", type=int, default=1)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--wait-policy", nargs="+", default=["active", "passive"], choices=("active", "passive"))
    args = parser.parse_args()
    busy = [mp.Process(target=_busy, daemon=True) for _ in range(args.competitors)]
    for p in busy:
        p.start()
    try:
        for threads in args.threads:
            for policy in args.wait_policy:
                rate = speed(threads, policy, args.steps, args.preset)
                print(f"threads {threads}, OMP_WAIT_POLICY {policy}: {rate:.1f} steps/s "
                      f"(load average {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores, {args.competitors} "
                      "competing busy loops)", flush=True)
    finally:
        for p in busy:
            p.terminate()


if __name__ == "__main__":
    main()
