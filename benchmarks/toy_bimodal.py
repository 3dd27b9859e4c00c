"""Does a policy learn the bimodal toy task (mpdiff.data.toy)? A controlled experiment for one suspicion at a time.

    python benchmarks/toy_bimodal.py dp_t --steps 2000 --seeds 2 [--preset tiny] [--net.causal=false ...]

Trains POLICY on fresh toy batches (AdamW with the policy's lr and betas, cosine decay, no EMA) and samples 256
chunks from held-out observations. Prints per seed: the median RMSE of a sample to the nearest mode path (a
collapsed policy that averages the modes is 0.42 away), the share of samples that go right (both modes: near
50 %), the share that would run through the obstacle, and the last training loss. Run it with OMP_NUM_THREADS=1
beside other jobs.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import mpdiff
from mpdiff.cli import _split_overrides
from mpdiff.data.toy import AMPLITUDE, bimodal_batch, mode_errors


def run(policy_name: str, preset: str, overrides: dict, steps: int, seed: int) -> dict:
    torch.manual_seed(seed)
    policy = mpdiff.make_policy(policy_name, obs_dim=2, action_dim=2, preset=preset,
                                overrides={"t_obs": 2, **overrides})
    c = policy.config
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(policy.param_groups(), lr=c.optim.lr, betas=c.optim.betas)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    start, losses = time.perf_counter(), []
    for _ in range(steps):
        loss = policy.compute_loss(bimodal_batch(c.optim.batch_size, c.t_obs, c.t_pred, c.dt, g), generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    batch = bimodal_batch(256, c.t_obs, c.t_pred, c.dt, torch.Generator().manual_seed(10_000 + seed))
    chunk = policy.predict(batch["obs"], batch["init_pos"], batch["init_vel"],
                           generator=torch.Generator().manual_seed(20_000 + seed))
    err, side = mode_errors(chunk, c.t_pred, c.dt)
    through = (chunk[:, c.t_pred // 2 - 1, 0].abs() < AMPLITUDE / 2).float().mean().item()
    return {"median_err": err.median().item(), "right": side.float().mean().item(), "through": through,
            "loss": statistics.mean(losses[-50:]), "s": time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("policy", choices=("mpd", "beso", "dp_t", "dp_c"))
    parser.add_argument("--preset", default="tiny", choices=("paper", "cpu", "tiny"))
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--seeds", type=int, default=2, help="training seeds 0 .. K-1")
    args, extra = parser.parse_known_args()
    overrides = _split_overrides(extra)
    print(f"{args.policy} {args.preset} {args.steps} steps {overrides or ''} (threads {torch.get_num_threads()})")
    errs = []
    for seed in range(args.seeds):
        r = run(args.policy, args.preset, overrides, args.steps, seed)
        errs.append(r["median_err"])
        print(f"  seed {seed}: nearest-mode error {r['median_err']:.3f}, right {r['right']:.0%}, "
              f"through {r['through']:.0%}, loss {r['loss']:.4f}, {r['s']:.0f} s", flush=True)
    print(f"  mean nearest-mode error {statistics.mean(errs):.3f}")


if __name__ == "__main__":
    main()
