"""Training throughput: the full training step against the bare forward/backward (issue 3).

    python benchmarks/train_throughput.py [--presets paper cpu] [--policies mpd beso dp_t dp_c] [--steps 30]
                                          [--precisions fp32 bf16]

For each policy and preset, on the authors' obstacle-avoidance data (../shared/data/obstacle_avoidance):
  bare: `policy.compute_loss(batch)` + `backward()` on one fixed batch (no data, optimiser or EMA);
  full: `mpdiff.train.train` itself (batch gathering, forward, backward, AdamW, LR schedule, EMA, logging), its
        steps/s read from the metrics.jsonl records (median over logging windows after the first), without
        validation or checkpoints inside the timed windows.
Each at every --precisions (train.precision: bf16 autocasts the networks' products).
Prints samples/s of both (median, with the min and max over the timed steps or logging windows) and their ratio
(the target: full within 10 % of bare), with the machine named.
"""

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch

from mpdiff.runtime import machine_info, resolve_device
from mpdiff.train import PRECISIONS, resolve_config, train

OA = Path(__file__).resolve().parents[2] / "shared" / "data" / "obstacle_avoidance"


def bare_step_times(cfg, demos, device, steps: int) -> list[float]:
    """Seconds of each timed compute_loss + backward on one fixed batch (after 3 untimed), at cfg's precision."""
    from mpdiff.config import from_dict
    from mpdiff.data.windows import fit_normalizer, make_windows
    from mpdiff.policies.registry import POLICIES, build_policy

    config_cls, _ = POLICIES[cfg.policy_name]
    policy = build_policy(cfg.policy_name, from_dict(config_cls, cfg.policy)).to(device).train()
    policy.train_dtype = PRECISIONS[cfg.train.precision]
    norm = fit_normalizer(demos, cfg.dataset)
    windows = make_windows(demos, cfg.dataset, norm, policy.config.t_obs, policy.config.t_pred).to(device)
    batch = windows.batch(torch.arange(policy.config.optim.batch_size, device=device) % len(windows))
    g = torch.Generator(device=device).manual_seed(0)
    times = []
    for i in range(steps + 3):
        start = time.perf_counter()
        policy.zero_grad(set_to_none=True)
        policy.compute_loss(batch, generator=g).backward()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i >= 3:
            times.append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["paper", "cpu"])
    parser.add_argument("--policies", nargs="+", default=["mpd", "beso", "dp_t", "dp_c"])
    parser.add_argument("--steps", type=int, default=30, help="timed steps of each measurement")
    parser.add_argument("--precisions", nargs="+", default=["fp32"], choices=sorted(PRECISIONS),
                        help="train.precision values to measure, each in turn")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    device = resolve_device(args.device)
    rows = []
    print(machine_info(device))
    for preset, name, precision in ((p, n, q) for p in args.presets for n in args.policies for q in args.precisions):
        log_every = max(2, args.steps // 5)
        cfg, demos = resolve_config(str(OA), name, preset, task="oa", steps=args.steps + log_every,
                                    overrides={"train.val_every": 0, "train.checkpoint_every": 0,
                                               "train.log_every": log_every, "data.val_fraction": 0.0,
                                               "train.precision": precision})
        bare_times = bare_step_times(cfg, demos, device, args.steps)
        bare = statistics.median(bare_times)
        with tempfile.TemporaryDirectory() as tmp:
            out = train(cfg, Path(tmp) / "run", demos=demos, device=device, progress=False)
        rates = [r["steps_per_s"] for r in out["records"] if r.get("kind") == "train"][1:]
        full = 1.0 / statistics.median(rates)
        batch = cfg.policy["optim"]["batch_size"]
        bare_rates = sorted(batch / t for t in bare_times)  # samples/s of each step
        full_rates = sorted(batch * r for r in rates)  # samples/s of each logging window
        row = {"policy": name, "preset": preset, "precision": precision, "batch": batch,
               "bare_samples_per_s": batch / bare, "full_samples_per_s": batch / full,
               "full_over_bare_time": full / bare,
               "bare_min_median_max": [bare_rates[0], batch / bare, bare_rates[-1]],
               "full_min_median_max": [full_rates[0], batch / full, full_rates[-1]]}
        rows.append(row)
        print(f"{name:<5} {preset:<6} {precision} batch {batch:>4}: bare {batch / bare:9.1f} samples/s (min "
              f"{bare_rates[0]:.1f}, max {bare_rates[-1]:.1f}), full {batch / full:9.1f} samples/s (min "
              f"{full_rates[0]:.1f}, max {full_rates[-1]:.1f}), full/bare time {full / bare:.3f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": machine_info(device), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
