"""How far the chunk's targets spread in each action frame: a guide for `relative_scale`.

    python benchmarks/action_frames.py --data ../shared/data/obstacle_avoidance --task oa [--t_pred 12]

Prints, for the min-max normalised actions of every window of the demonstrations, the standard deviation per DoF of
the chunk a_t .. a_{t+T-1} as it is ("absolute"), of its offsets from a_{t-1} ("relative") and of its offsets from
a_{t-1} + v_{t-1} k dt ("velocity", v the backward difference), at chunk steps 1, 3, 6 and T and over the chunk.
A frame's `relative_scale` brings the overall spread near the denoisers' sigma_data of 0.5.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mpdiff.data.demos import load_demos
from mpdiff.data.spec import load_spec


def frame_targets(actions: list[np.ndarray], t_pred: int, dt: float) -> dict[str, np.ndarray]:
    """Per frame, the (W, t_pred, D) targets of all W windows of `actions` (each (N, D), normalised)."""
    out: dict[str, list[np.ndarray]] = {"absolute": [], "relative": [], "velocity": []}
    k = dt * np.arange(1, t_pred + 1)[:, None]
    for a in actions:
        for t in range(2, len(a) - t_pred + 1):
            chunk, y0, v0 = a[t:t + t_pred], a[t - 1], (a[t - 1] - a[t - 2]) / dt
            out["absolute"].append(chunk)
            out["relative"].append(chunk - y0)
            out["velocity"].append(chunk - y0 - v0 * k)
    return {name: np.stack(v).astype(np.float64) for name, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, type=Path, help="a folder of demonstrations")
    ap.add_argument("--task", default=None, help="the task whose dataset spec applies (oa, btm, ...)")
    ap.add_argument("--t_pred", type=int, default=12, help="chunk length T")
    args = ap.parse_args()
    spec = load_spec(args.data, args.task)
    raw = [d.arrays[spec.action_key] for d in load_demos(args.data, spec.stored_keys)]
    lo, hi = np.concatenate(raw).min(axis=0), np.concatenate(raw).max(axis=0)
    actions = [2 * (a - lo) / np.where(hi > lo, hi - lo, 1.0) - 1 for a in raw]
    print(f"{len(actions)} demonstrations, dt {spec.dt:.4f} s, chunk of {args.t_pred} steps")
    for name, x in frame_targets(actions, args.t_pred, spec.dt).items():
        std = x.std(axis=0)
        steps = ", ".join(f"{i}: {np.round(std[i - 1], 3).tolist()}" for i in (1, 3, 6, args.t_pred))
        print(f"{name:>9}: std per step {steps}; over the chunk {np.round(x.std(axis=(0, 1)), 3).tolist()}")


if __name__ == "__main__":
    main()
