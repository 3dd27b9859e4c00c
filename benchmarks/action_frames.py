"""How far the chunk's targets spread in each action frame: a guide for `relative_scale`.

    python benchmarks/action_frames.py --data ../shared/data/obstacle_avoidance --task oa [--t_pred 12]

Prints, for the actions of every window of the demonstrations, normalised as training normalises them, the standard
deviation per DoF of the chunk a_t .. a_{t+T-1} in each `action_frame` (policies/base.py: as it is, its offsets
from a_{t-1}, its offsets from a_{t-1} + v_{t-1} k dt), at chunk steps 1, 3, 6 and T and over the chunk. A frame's
`relative_scale` brings the spread over the chunk near the denoisers' sigma_data of 0.5.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from mpdiff.data.demos import load_demos
from mpdiff.data.spec import load_spec
from mpdiff.data.windows import features, fit_normalizer
from mpdiff.policies.base import ACTION_FRAMES, frame_origin, to_frame


def frame_targets(actions: list[np.ndarray], velocities: list[np.ndarray], t_pred: int,
                  dt: float) -> dict[str, np.ndarray]:
    """Per frame, the (W, t_pred, D) targets of all W windows of `actions` (each (N, D), normalised) with their
    backward-difference `velocities` (each (N, D))."""
    chunks, pos, vel = [], [], []
    for a, v in zip(actions, velocities, strict=True):
        for t in range(2, len(a) - t_pred + 1):
            chunks.append(a[t:t + t_pred]), pos.append(a[t - 1]), vel.append(v[t - 1])
    chunk, init_pos, init_vel = (torch.as_tensor(np.stack(x), dtype=torch.float64) for x in (chunks, pos, vel))
    return {frame: to_frame(chunk, frame_origin(init_pos, init_vel, frame, t_pred, t_pred, dt), frame, 1.0).numpy()
            for frame in ACTION_FRAMES}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, type=Path, help="a folder of demonstrations")
    ap.add_argument("--task", default=None, help="the task whose dataset spec applies (oa, btm, ...)")
    ap.add_argument("--t_pred", type=int, default=12, help="chunk length T")
    args = ap.parse_args()
    spec = load_spec(args.data, args.task)
    demos = load_demos(args.data, spec.stored_keys)
    norm = fit_normalizer(demos, spec)
    _, actions, velocities = zip(*(features(d.arrays, spec, norm) for d in demos), strict=True)
    print(f"{len(actions)} demonstrations, dt {spec.dt:.4f} s, chunk of {args.t_pred} steps")
    for name, x in frame_targets(list(actions), list(velocities), args.t_pred, spec.dt).items():
        std = x.std(axis=0)
        steps = ", ".join(f"{i}: {np.round(std[i - 1], 3).tolist()}" for i in (1, 3, 6, args.t_pred))
        print(f"{name:>9}: std per step {steps}; over the chunk {np.round(x.std(axis=(0, 1)), 3).tolist()}")


if __name__ == "__main__":
    main()
