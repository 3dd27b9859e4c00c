"""Obstacle avoidance: train every policy on the authors' 74 human demonstrations with the same budget and seed,
evaluate each in closed loop, and print one table (issue #6).

    python benchmarks/oa_policies.py --preset cpu --episodes 48 --out runs/oa-cpu

Each run is `mpdiff train --data DATA --task oa --policy P --preset PRESET --seed S --out OUT/P` followed by
`mpdiff eval OUT/P --task oa --episodes N --seed S`; finished runs and evaluations are reused. Ends with
`mpdiff report OUT`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "obstacle_avoidance"


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(DATA), help="the obstacle-avoidance demonstrations")
    ap.add_argument("--policies", default="mpd,beso,dp_t,dp_c", help="comma-separated policy names")
    ap.add_argument("--preset", default="cpu", help="paper, cpu or tiny")
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the profile's)")
    ap.add_argument("--episodes", type=int, default=48, help="evaluation episodes")
    ap.add_argument("--seed", type=int, default=0, help="training and evaluation seed")
    ap.add_argument("--workers", type=int, default=2, help="environment processes")
    ap.add_argument("--checkpoint", default="best",
                    help="best (with the cpu profile: the best closed-loop selection score in training) or last")
    ap.add_argument("--device", default="auto", help="training device")
    ap.add_argument("--out", default="runs/oa-cpu", help="folder of the runs")
    args = ap.parse_args()
    cli = [sys.executable, "-m", "mpdiff.cli"]
    out = Path(args.out)
    rows = []
    for policy in args.policies.split(","):
        run_dir = out / policy
        if not (run_dir / "checkpoints" / "last").exists():
            steps = ["--steps", str(args.steps)] if args.steps else []
            run([*cli, "train", "--data", args.data, "--task", "oa", "--policy", policy, "--preset", args.preset,
                 "--seed", str(args.seed), "--out", str(run_dir), "--device", args.device, "--no-progress", *steps])
        result_path = run_dir / "eval" / "oa.json"
        if not result_path.exists():
            run([*cli, "eval", str(run_dir), "--task", "oa", "--episodes", str(args.episodes), "--seed",
                 str(args.seed), "--workers", str(args.workers), "--checkpoint", args.checkpoint, "--no-progress"])
        rows.append(json.loads(result_path.read_text()))
    run([*cli, "report", str(out)])
    print(f"\n{args.preset} profile, seed {args.seed}, {args.episodes} episodes, checkpoint {args.checkpoint}, "
          f"{rows[0]['machine']['cpu']} ({rows[0]['machine']['cores']} cores)\n")
    print("| policy | steps | success (95 % CI) | mode entropy / ln 24 | distinct modes | path length rel. | "
          "jerk rel. | true jerk rel. | chunk-join jump rel. | latency median / p95 ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        rel, task, lat = r["relative_to_demos"] or {}, r["task_metrics"], r["latency_ms"] or {}
        f = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        low, high = r["success_interval"]
        print(f"| {r['policy']} | {r['training_steps']} | {r['successes']}/{r['episodes']} = {r['success_rate']:.0%} "
              f"({low:.0%}-{high:.0%}) | {task.get('mode_entropy', 0):.2f} | {task.get('distinct_modes', 0)} | "
              f"{f(rel.get('path_length'))} | {f(rel.get('instrument_jerk'))} | {f(rel.get('true_jerk'))} | "
              f"{f(rel.get('chunk_join_velocity_jump'))} | {f(lat.get('median_ms'))} / {f(lat.get('p95_ms'))} |")


if __name__ == "__main__":
    main()
