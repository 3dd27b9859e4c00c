"""How decisively an obstacle-avoidance policy turns from states the humans never visit (issue 15).

    python benchmarks/oa_offdist.py RUN [RUN ...] [--checkpoint best|last] [--samples 64]

From five synthetic states (at rest where every episode starts; straight at the first row's obstacle, 19 and 15
cm before it; straight at the second row's left obstacle; drifting left between the rows), each a t_obs = 3
history (at rest, or at about 0.18 m/s) with the commanded positions equal to the observed ones, it samples chunks
(sampling seeds 0, 1, ...) and prints the lateral displacement at each chunk's end (mm): its mean, mean
magnitude, the share within 5 mm (undecided) and a histogram over -60 .. 60 mm in 10 mm bins. A policy that
decides late moves sideways too little here.

Then, between the rows at x 0.47 m, which of its inputs a policy's turn follows: the mean lateral displacement with
a leftward drift of 3 mm per step in neither, only the observed positions, only the commanded actions (the ProDMP's
start, init_pos and init_vel), or both.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import mpdiff

# name, x, y (m), velocity per control step (m)
STATES = (("at rest at the start (x .525, y -.28)", 0.525, -0.28, 0.0, 0.0),
          ("straight at row 1 (x .50, y -.19)", 0.50, -0.19, 0.0, 0.006),
          ("straight at row 1, closer (y -.15)", 0.50, -0.15, 0.0, 0.006),
          ("straight at row 2's left obstacle (x .425, y .03)", 0.425, 0.03, 0.0, 0.006),
          ("between rows, drifting left (x .47, y .03)", 0.47, 0.03, -0.003, 0.005))


def history(x: float, y: float, vx: float, vy: float) -> np.ndarray:
    """(3, 2) positions ending at (x, y), moving (vx, vy) per control step."""
    return np.array([[x - 2 * vx, y - 2 * vy], [x - vx, y - vy], [x, y]])


def lateral_ends(agent, rows: np.ndarray, samples: int) -> np.ndarray:  # noqa: ANN001
    """(samples,) mm: x at the end of each sampled chunk minus x now, from the (3, 2) position history."""
    ends = [agent.act({"agent_pos": rows, "action": rows}, generator=torch.Generator().manual_seed(s))[-1, 0]
            for s in range(samples)]
    return 1000 * (np.array(ends) - rows[-1, 0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="OA run directories")
    parser.add_argument("--checkpoint", default="best", choices=("best", "last"))
    parser.add_argument("--samples", type=int, default=64, help="chunks per state")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run in args.runs:
        agent = mpdiff.load(run, checkpoint=args.checkpoint)
        print(f"== {run} ({type(agent.policy.net).__name__}, {args.checkpoint})")
        for name, x, y, vx, vy in STATES:
            rows = history(x, y, vx, vy)
            ends = lateral_ends(agent, rows, args.samples)
            counts, _ = np.histogram(ends, bins=np.arange(-60, 61, 10))
            print(f"  {name}: mean {ends.mean():+.1f}, |.| mean {np.abs(ends).mean():.1f} mm, within 5 mm "
                  f"{np.mean(np.abs(ends) < 5):.2f}, histogram {counts.tolist()}")
        x, y, vy = 0.47, 0.03, 0.005
        means = []
        for name, obs_vx, act_vx in (("neither", 0.0, 0.0), ("observations", -0.003, 0.0),
                                     ("commanded actions", 0.0, -0.003), ("both", -0.003, -0.003)):
            observed, commanded = history(x, y, obs_vx, vy), history(x, y, act_vx, vy)
            ends = [agent.act({"agent_pos": observed, "action": commanded},
                              generator=torch.Generator().manual_seed(s))[-1, 0] - x for s in range(args.samples)]
            means.append(f"{name} {1000 * np.mean(ends):+.1f}")
        print("  drifting left in: " + ", ".join(means) + " mm")


if __name__ == "__main__":
    main()
