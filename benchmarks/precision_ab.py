"""Interleaved A/B of train.precision: one training forward + backward at fp32 and at bf16, in one process.

    python benchmarks/precision_ab.py POLICY PRESET [--blocks 5] [--threads 1] [--encoder-only]

On the authors' obstacle-avoidance data (../shared/data/obstacle_avoidance), one fixed batch of the preset's size,
fixed noise and dropout masks: `compute_loss` + `backward` with the policy's `train_dtype` float32, then
bfloat16, alternating, after two warm-up steps of each. Prints the median step time of each, their ratio, and both
losses (bf16 moves the loss by rounding only). Both variants see the same load, so the ratio holds on a busy
machine where the times do not. --encoder-only times the camera encoder (ResNet-18 with spatial softmax,
nets/resnet.py) alone at the preset's images settings: random frames at its crop size, batch size, loss the mean
square of its features.
"""

import argparse
import statistics
import time
from pathlib import Path

import torch

from mpdiff.config import from_dict
from mpdiff.data.windows import fit_normalizer, make_windows
from mpdiff.nets.resnet import ImageEncoder
from mpdiff.policies.registry import POLICIES, build_policy
from mpdiff.runtime import machine_info
from mpdiff.train import resolve_config

OA = Path(__file__).resolve().parents[2] / "shared" / "data" / "obstacle_avoidance"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("policy", choices=sorted(POLICIES))
    parser.add_argument("preset")
    parser.add_argument("--blocks", type=int, default=5, help="timed steps of each precision, alternating")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--encoder-only", action="store_true", help="time the preset's camera encoder alone")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg, demos = resolve_config(str(OA), args.policy, args.preset, task="oa")
    config_cls, _ = POLICIES[cfg.policy_name]
    policy = build_policy(cfg.policy_name, from_dict(config_cls, cfg.policy)).train()
    windows = make_windows(demos, cfg.dataset, fit_normalizer(demos, cfg.dataset), policy.config.t_obs,
                           policy.config.t_pred)
    batch_size = policy.config.optim.batch_size
    batch = windows.batch(torch.arange(batch_size) % len(windows))
    im = policy.config.images
    encoder = ImageEncoder(keypoints=im.keypoints, features=im.features, width=im.width).train()
    frames = torch.rand(batch_size, 3, *im.crop, generator=torch.Generator().manual_seed(0))

    def step(dtype: torch.dtype) -> float:
        if args.encoder_only:
            encoder.zero_grad(set_to_none=True)
            with torch.autocast("cpu", dtype=dtype, enabled=dtype != torch.float32):
                loss = encoder(frames).float().square().mean()
        else:
            policy.train_dtype = dtype
            policy.zero_grad(set_to_none=True)
            torch.manual_seed(0)  # the same dropout masks in every step
            loss = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
        loss.backward()
        return float(loss.detach())

    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    for dtype in dtypes.values():
        step(dtype), step(dtype)
    times: dict[str, list[float]] = {name: [] for name in dtypes}
    loss = {}
    for _ in range(args.blocks):
        for name, dtype in dtypes.items():
            start = time.perf_counter()
            loss[name] = step(dtype)
            times[name].append(time.perf_counter() - start)
    fp32, bf16 = (statistics.median(times[name]) for name in dtypes)
    print(machine_info(torch.device("cpu")))
    what = f"camera encoder (width {im.width}, {im.crop[0]}x{im.crop[1]})" if args.encoder_only else args.policy
    print(f"{what} {args.preset} batch {batch_size}, {args.threads} thread(s), {args.blocks} blocks: fp32 "
          f"{1e3 * fp32:.1f} ms, bf16 {1e3 * bf16:.1f} ms (median), fp32/bf16 {fp32 / bf16:.2f}x; loss "
          f"{loss['fp32']:.5f} fp32, {loss['bf16']:.5f} bf16")


if __name__ == "__main__":
    main()
