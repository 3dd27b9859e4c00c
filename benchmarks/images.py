"""Speed of camera policies (issue 20): the image encoder's forward at batch 64, training samples per second, and
closed-loop control steps per second with the task camera rendered.

    OMP_NUM_THREADS=1 python benchmarks/images.py [--threads 1] [--repeats 5] [--task btm]

Prints one line per measurement with the median of `repeats` timed calls after one warm-up, the torch threads and
the load average. Run it on idle cores (or say what else ran).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

import mpdiff
from mpdiff.nets.resnet import ImageEncoder


def timed(fn, repeats: int) -> float:  # noqa: ANN001
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--task", default="btm")
    parser.add_argument("--episode-steps", type=int, default=60, help="control steps of the closed-loop timing")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    where = f"(torch threads {args.threads}, load average {os.getloadavg()[0]:.2f})"
    for profile in ("paper", "cpu", "tiny"):
        images = mpdiff.make_policy("mpd", obs_dim=1, action_dim=1, preset=profile).config.images
        encoder = ImageEncoder(3, images.keypoints, images.features, images.width)
        x = torch.rand(64, 3, *images.crop)
        with torch.no_grad():
            s = timed(lambda: encoder(x), args.repeats)  # noqa: B023
        print(f"encoder forward, batch 64, {profile} ({images.crop[0]}x{images.crop[1]}, width {images.width}): "
              f"{1000 * s:.0f} ms {where}", flush=True)
    for profile in ("cpu", "tiny"):
        policy = mpdiff.make_policy("mpd", obs_dim=0, action_dim=4, preset=profile,
                                    overrides={"images.keys": ["rgb"]})
        c = policy.config
        B = c.optim.batch_size
        batch = {"obs": torch.zeros(B, c.t_obs, 0), "action": torch.randn(B, c.window, 4),
                 "init_pos": torch.zeros(B, 4), "init_vel": torch.zeros(B, 4),
                 "images": {"rgb": torch.randint(0, 256, (B, c.t_obs, 3, *c.images.resize), dtype=torch.uint8)}}
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-4, fused=True)

        def step() -> None:
            loss = policy.compute_loss(batch)  # noqa: B023
            opt.zero_grad()  # noqa: B023
            loss.backward()
            opt.step()  # noqa: B023

        s = timed(step, args.repeats)
        print(f"MPD training step with one camera, {profile}, batch {B}: {1000 * s:.0f} ms = {B / s:.0f} samples/s "
              f"{where}", flush=True)
    from mpdiff import envs

    env = envs.make(args.task, render_mode="rgb_array")
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(args.episode_steps):
        env.step(env.action_space.sample() * 0)
        env.render()
    s = (time.perf_counter() - start) / args.episode_steps
    env.close()
    print(f"{args.task} env step + 256x256 render: {1000 * s:.1f} ms = {1 / s:.0f} control steps/s {where}")


if __name__ == "__main__":
    main()
