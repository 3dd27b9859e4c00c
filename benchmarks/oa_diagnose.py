"""Why an obstacle-avoidance policy fails: four open-loop probes of trained runs against the 74 demonstrations.

    python benchmarks/oa_diagnose.py RUN [RUN ...] [--checkpoint last] [--data ../shared/data/obstacle_avoidance]

1. First chunk from the reset state: a histogram of the lateral (x) displacement at the chunk's end over 512
   samples, beside the demonstrations' own first chunks (windows starting at steps 0-2). The humans' is bimodal
   (left or right of the first obstacle); a policy that averages the modes puts its mass in between.
2. The denoiser by noise level (MPD only): on demonstration windows, the MSE of D(target + sigma eps; sigma) to the
   target, and its variance over eps. A denoiser that ignores its noisy input has the same MSE at every sigma
   and no variance (a deterministic policy); one that ignores the observation is poor at large sigma.
3. The approach to the first obstacle: at each demonstration's step where y first exceeds -0.19 m, 32 sampled
   chunks' lateral displacement against the demonstration's. The humans have decided by then (no demonstration
   is within 2 cm of the obstacle's x), so a policy that reads its state should agree in sign and correlate.
4. Sampled chunks that would collide: from every 6th state of every demonstration below y = 0.3 m, 8 sampled
   chunks each; the share whose commanded points come within r + EEF_RADIUS of an obstacle's centre. The humans'
   own next 12 actions never do. A policy re-plans about five times an episode, so this share must be a few
   per cent for a high success rate; a policy that averages two ways around an obstacle goes through it.
5. What the turn follows: from every 6th state of every demonstration at the first and second rows (y in
   [-0.13, 0.11] m), 8 sampled chunks each, the share whose lateral displacement has the sign of the humans' next
   12 steps and the correlation with them, with the recorded history, without the observed motion (the observed
   positions held at the current one), without the commanded motion (the previous actions held at the last one:
   init_vel 0) and without both. A policy that reads the tool's motion keeps its agreement without the commanded
   motion; one that follows its own last plan loses it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

import mpdiff
from mpdiff.data.demos import Demo, load_demos
from mpdiff.data.windows import make_windows
from mpdiff.envs.oa import EEF_RADIUS, OBSTACLES, START

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "obstacle_avoidance"
BINS = np.linspace(-0.12, 0.12, 13)  # m, 2 cm wide
DRAWS = 8  # sampled chunks per state in the collision probe


def first_chunks(agent: mpdiff.Agent, demos: list[Demo]) -> tuple[np.ndarray, np.ndarray]:
    rows = agent.t_obs + 1
    history = {"agent_pos": np.repeat(START[None], rows, 0), "action": np.repeat(START[None], rows, 0)}
    chunks = agent.act_batch([history] * 512, generator=torch.Generator().manual_seed(0))
    human = [d.arrays["action"][s + 13, 0] - d.arrays["action"][s + 1, 0] for d in demos for s in range(3)]
    return np.histogram(chunks[:, -1, 0] - START[0], BINS)[0], np.histogram(human, BINS)[0]


@torch.no_grad()
def denoiser_by_sigma(agent: mpdiff.Agent, demos: list[Demo]) -> list[tuple[float, float, float]]:
    policy, c = agent.policy, agent.policy.config
    batches = []
    for demo in demos[:20]:  # every 5th training window of each of the first 20 demonstrations
        windows = make_windows([demo], agent.spec, agent.normalizer, c.t_obs, c.t_pred)
        batches.append(windows.batch(torch.arange(0, len(windows) - 1, 5)))
    batch = {k: torch.cat([b[k] for b in batches]) for k in batches[0]}
    target = batch["action"][:, -c.t_pred:]
    generator, state, out = torch.Generator().manual_seed(0), policy.encoder(batch["obs"]), []
    for sigma in (0.05, 0.2, 0.7, 2.0, 10.0):
        s = torch.full((len(target),), sigma)
        draws = torch.stack([policy.denoise(target + sigma * torch.randn(target.shape, generator=generator), s,
                                            state, batch["init_pos"], batch["init_vel"])[0] for _ in range(8)])
        out.append((sigma, ((draws - target) ** 2).mean().item(), draws.var(0).mean().item()))
    return out


def approach(agent: mpdiff.Agent, demos: list[Demo]) -> dict[str, float]:
    human, policy, spread, agree = [], [], [], []
    rows = agent.t_obs + 1
    for demo in demos:
        a, p = (demo.arrays[k].astype(np.float64) for k in ("action", "agent_pos"))
        s = int(np.argmax(p[:, 1] > -0.19)) - agent.t_obs  # the window's last row is the approach step
        history = {"agent_pos": p[s:s + rows], "action": a[s:s + rows]}
        chunks = agent.act_batch([history] * 32, generator=torch.Generator().manual_seed(0))
        now = s + rows - 1
        lateral = chunks[:, -1, 0] - a[now - 1, 0]
        human.append(a[now + 11, 0] - a[now - 1, 0])
        policy.append(lateral.mean())
        spread.append(lateral.std())
        agree.append(np.mean(np.sign(lateral) == np.sign(human[-1])))
    return {"correlation": float(np.corrcoef(human, policy)[0, 1]), "same_side": float(np.mean(agree)),
            "sample_std_m": float(np.mean(spread)), "human_mean_abs_m": float(np.mean(np.abs(human)))}


def chunk_hits(chunks: np.ndarray) -> np.ndarray:
    """(K, T, 2) commanded points (m) -> (K,) whether any comes within r + EEF_RADIUS of an obstacle's centre."""
    obstacles = np.array(list(OBSTACLES.values()))  # (n, 3): x, y, r
    gap = np.linalg.norm(chunks[:, :, None] - obstacles[:, :2], axis=-1) - obstacles[:, 2] - EEF_RADIUS
    return gap.min(axis=(1, 2)) < 0


def collisions(agent: mpdiff.Agent, demos: list[Demo], draws: int = DRAWS) -> tuple[float, float, int]:
    """Share of sampled chunks that would collide, the humans' share, and the number of states."""
    histories, human, t_pred = [], [], agent.policy.config.t_pred
    for demo in demos:
        a, p = (demo.arrays[k].astype(np.float64) for k in ("action", "agent_pos"))
        for now in range(agent.t_obs + 1, len(a) - t_pred, 6):
            if p[now, 1] > 0.3:
                break
            histories.append({"agent_pos": p[now - agent.t_obs:now + 1], "action": a[now - agent.t_obs:now + 1]})
            human.append(a[now:now + t_pred])
    generator = torch.Generator().manual_seed(0)
    chunks = np.concatenate([agent.act_batch(histories[i:i + 256], generator=generator)
                             for _ in range(draws) for i in range(0, len(histories), 256)])
    return float(chunk_hits(chunks).mean()), float(chunk_hits(np.stack(human)).mean()), len(histories)


def turn_inputs(agent: mpdiff.Agent, demos: list[Demo], draws: int = DRAWS) -> dict[str, tuple[float, float]]:
    """{variant: (same-side share, correlation)} of probe 5."""
    rows, base, human = agent.t_obs + 1, [], []
    for demo in demos:
        a, p = (demo.arrays[k].astype(np.float64) for k in ("action", "agent_pos"))
        for now in range(rows, len(a) - 12, 6):
            if -0.13 <= p[now, 1] < 0.11:
                base.append((p[now - rows + 1:now + 1], a[now - rows + 1:now + 1]))
                human.append(a[now + 11, 0] - p[now, 0])
    human_draws = np.tile(human, draws)
    out = {}
    for variant, hold_obs, hold_act in (("recorded", False, False), ("no observed motion", True, False),
                                        ("no commanded motion", False, True), ("neither", True, True)):
        histories = [{"agent_pos": np.repeat(p[-1:], rows, 0) if hold_obs else p,
                      "action": np.repeat(a[-2:-1], rows, 0) if hold_act else a} for p, a in base]
        generator = torch.Generator().manual_seed(0)
        lateral = np.concatenate([agent.act_batch(histories[i:i + 256], generator=generator)[:, -1, 0]
                                  - np.array([h["agent_pos"][-1, 0] for h in histories[i:i + 256]])
                                  for _ in range(draws) for i in range(0, len(histories), 256)])
        out[variant] = (float(np.mean(np.sign(lateral) == np.sign(human_draws))),
                        float(np.corrcoef(lateral, human_draws)[0, 1]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--checkpoint", default="last")
    parser.add_argument("--data", type=Path, default=DATA)
    args = parser.parse_args()
    demos = load_demos(args.data, ["action", "agent_pos"])
    for run in args.runs:
        agent = mpdiff.load(run, args.checkpoint)
        print(f"== {run} ({agent.policy.config.__class__.__name__}, step {agent.step})")
        ours, human = first_chunks(agent, demos)
        print(f"  first chunk, lateral displacement histogram ({BINS[0]:+.2f} .. {BINS[-1]:+.2f} m, 2 cm bins)")
        print(f"    policy: {ours.tolist()}\n    humans: {human.tolist()}")
        if hasattr(agent.policy, "prodmp"):
            for sigma, mse, var in denoiser_by_sigma(agent, demos):
                print(f"  denoiser at sigma {sigma:5.2f}: MSE to target {mse:.4f}, variance over noise {var:.5f}")
        a = approach(agent, demos)
        print(f"  approach to the first obstacle: correlation with the humans {a['correlation']:.2f}, same side "
              f"{a['same_side']:.2f}, sample std {a['sample_std_m'] * 100:.1f} cm "
              f"(humans move {a['human_mean_abs_m'] * 100:.1f} cm sideways)")
        share, human_share, states = collisions(agent, demos)
        print(f"  sampled chunks that would collide: {share:.1%} (humans' {human_share:.1%}; "
              f"{states} states x {DRAWS})")
        turns = turn_inputs(agent, demos)
        print("  at rows 1-2, same side as the humans / correlation: "
              + ", ".join(f"{k} {same:.2f} / {corr:.2f}" for k, (same, corr) in turns.items()))


if __name__ == "__main__":
    main()
