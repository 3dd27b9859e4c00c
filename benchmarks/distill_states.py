"""Does the one-step MPD fall short of its teacher on the states its own rollouts visit (docs/experiments/
distillation.md, twenty-fifth session)?

    python benchmarks/distill_states.py gap STUDENT_RUN TEACHER_RUN [--episodes 20] [--per-episode]
    python benchmarks/distill_states.py dagger TEACHER_RUN OUT [--steps 4000] [--every 500] [--episodes 24]
    python benchmarks/distill_states.py row3 STUDENT_RUN TEACHER_RUN [--draws 16]

gap: the paired distance of student and teacher (mean squared, normalised action units, over each chunk; the same
unit noise for both, 4 draws per window) on demonstration windows and on the windows the student's own rollouts
read (reset seeds 9000 + i), with mean, median and 90th percentile. Covariate shift shows as a larger distance on
the rollout windows. --per-episode also lists each episode's plans in order (mean/max over 8 draws, x 1e4), to tell a
single outlying plan before a failure from a drift.

dagger: direct distillation (`mpdiff distill`'s default) with the student's own states too (DAgger, Ross et al.
2011): every `--every` steps the EMA student is rolled out for `--episodes` episodes (reset seeds 700000 + ..., which
neither checkpoint selection (500000 + i) nor the held-out evaluation (5000 + i) use) and the windows its plans read
join a buffer; from then on each batch is half demonstration windows, half buffer states, labelled as always by the
teacher's sampler from the same noise. OUT is an ordinary `mpd_cm` run (`mpdiff eval OUT ...`); not resumable.

row3: where the students' extra failures are (the third row, benchmarks/oa_failures.py), open loop: from every 2nd
state of every demonstration before row 3 (0.12 < y < 0.25 m), `--draws` chunks of student (`last`) and teacher
(`best`) for the same noise; the share of each that would hit a row-3 obstacle (chunk_hits' test), their paired RMS
distance against the teacher's own spread over two noise seeds, and for the chunks only the student's hit: how far
they are from the teacher's, whether the teacher's ends on the same side of that obstacle, whether the student's
ends nearer its x, and whether the teacher's draws at that state go both ways round it (a decision state).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from mpdiff.agent import Agent, load
from mpdiff.data.demos import load_demos
from mpdiff.envs.oa import EEF_RADIUS, OBSTACLES
from mpdiff.eval.rollout import RolloutConfig, rollout

OA = Path(__file__).resolve().parents[2] / "shared" / "data" / "obstacle_avoidance"


def rollout_states(agent: Agent, cfg: RolloutConfig) -> tuple[list[dict[str, np.ndarray]], list[int], list]:
    """The histories of every plan of `cfg.episodes` rollouts of `agent` (one environment worker, so the episodes
    run one after another), each plan's episode index, and the episodes."""
    seen: list[dict[str, np.ndarray]] = []
    episode_of: list[int] = []
    ended = [0]
    act_batch = agent.act_batch

    def record(histories: list[dict[str, np.ndarray]], **kw: object) -> np.ndarray:
        seen.extend({key: np.array(v) for key, v in h.items()} for h in histories)
        episode_of.extend([ended[0]] * len(histories))
        return act_batch(histories, **kw)

    def count(episode: object) -> None:
        ended[0] += 1

    agent.act_batch = record
    try:
        done = rollout(agent, cfg, progress=False, on_episode=count)
    finally:
        del agent.act_batch
    return seen, episode_of, done


def paired_distance(student: Agent, teacher: Agent, histories: list[dict[str, np.ndarray]], draws: int = 4
                    ) -> np.ndarray:
    """(draws, len(histories)) mean squared distance of the two policies' chunks for the same unit noise."""
    out = np.zeros((draws, len(histories)))
    for i in range(0, len(histories), 64):
        obs, pos, vel, _ = student.inputs(histories[i:i + 64])
        for seed in range(draws):
            with torch.no_grad():
                a = student.policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(seed))
                b = teacher.policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(seed))
            out[seed, i:i + 64] = (a - b).pow(2).mean(dim=(1, 2)).numpy()
    return out


def gap(args: argparse.Namespace) -> None:
    student, teacher = load(args.student, "last"), load(args.teacher, "best")
    visited, episode_of, episodes = rollout_states(student, RolloutConfig(task="oa", episodes=args.episodes,
                                                                          reset_seed=9000, workers=1))
    print(f"student: {sum(e.success for e in episodes)}/{args.episodes} successes, {len(visited)} plans")
    demos, rng = load_demos(OA, student.spec.stored_keys), np.random.default_rng(0)
    windows = []
    for _ in visited:  # as many demonstration windows, at random times
        arrays = demos[rng.integers(len(demos))].arrays
        end = int(rng.integers(student.t_obs + 1, len(arrays[student.spec.action_key])))
        windows.append({k: np.asarray(arrays[k])[:end] for k in student.spec.stored_keys})
    for name, hs in (("demonstration windows", windows), ("rollout windows", visited)):
        d = paired_distance(student, teacher, hs).ravel()
        print(f"{name:22s} mean {d.mean():.5f}  median {np.median(d):.5f}  p90 {np.quantile(d, 0.9):.5f}")
    for e, episode in enumerate(episodes if args.per_episode else []):
        d = paired_distance(student, teacher, [h for h, i in zip(visited, episode_of, strict=True) if i == e], 8)
        plans = " ".join(f"{m * 1e4:5.1f}/{x * 1e4:5.1f}" for m, x in zip(d.mean(0), d.max(0), strict=True))
        print(f"{'OK  ' if episode.success else 'FAIL'} episode {e:2d}: {plans}")


def dagger(args: argparse.Namespace) -> None:
    from mpdiff.distill import distill_config, initialise_from_teacher
    from mpdiff.eval.select import selection_hook
    from mpdiff.train import Trainer, make_ema

    cfg = distill_config(args.teacher, checkpoint="best", steps=args.steps)
    trainer = Trainer(cfg, Path(args.out), demos=None, device=torch.device("cpu"),
                      eval_hook=selection_hook(cfg, workers=1))
    initialise_from_teacher(trainer.policy)
    trainer.ema = make_ema(trainer.policy)
    trainer.start()
    buffer: list[torch.Tensor] | None = None  # obs, init_pos, init_vel of the visited states
    pick = torch.Generator().manual_seed(3)
    trainer.policy.train()
    bar = tqdm(total=args.steps, desc="dagger", mininterval=5)
    while trainer.step < args.steps:
        if trainer.step and trainer.step % args.every == 0:
            k = trainer.step // args.every
            agent = Agent(trainer.ema.module.eval(), trainer.norm, cfg.dataset)
            visited, _, episodes = rollout_states(agent, RolloutConfig(
                task=cfg.task, episodes=args.episodes, seed=2_000_000 + k, reset_seed=700_000 + args.episodes * k,
                workers=1))
            trainer.ema.module.train()
            new = [torch.cat(p) for p in zip(*(agent.inputs(visited[i:i + 256])[:3]
                                              for i in range(0, len(visited), 256)), strict=True)]
            buffer = new if buffer is None else [torch.cat(pair) for pair in zip(buffer, new, strict=True)]
            successes = sum(e.success for e in episodes)
            bar.write(f"step {trainer.step}: {successes}/{args.episodes} successes, {len(visited)} states, "
                      f"buffer {len(buffer[0])}")
        batch = trainer.next_batch()
        if buffer is not None:
            half = len(batch["obs"]) // 2
            index = torch.randint(0, len(buffer[0]), (half,), generator=pick)
            mixed = {k: torch.cat([batch[k][:half], b[index]])
                     for k, b in zip(("obs", "init_pos", "init_vel"), buffer, strict=True)}
            batch = {**mixed, "action": batch["action"][:2 * half]}  # the direct loss reads only its shape
        trainer.after_step(trainer.optimise(batch))
        bar.update(1)
    bar.close()
    trainer.finish()
    print(f"-> {args.out}")


def row3(args: argparse.Namespace) -> None:
    student, teacher = load(args.student, "last"), load(args.teacher, "best")
    rows, histories = teacher.t_obs + 1, []
    for demo in load_demos(OA, ["action", "agent_pos"]):
        a, p = (demo.arrays[k].astype(np.float64) for k in ("action", "agent_pos"))
        histories += [{"agent_pos": p[now - rows + 1:now + 1], "action": a[now - rows + 1:now + 1]}
                      for now in range(rows, len(a) - 12, 2) if 0.12 < p[now, 1] < 0.25]
    obstacles = np.array([v for k, v in OBSTACLES.items() if k.startswith("l3")])  # (3, 3): x, y, r in m
    n, draws = len(histories), args.draws

    def chunks(agent: Agent, seed: int) -> np.ndarray:  # (draws n, T, 2), draw-major; the same noise per seed
        return agent.act_batch(histories * draws, generator=torch.Generator().manual_seed(seed))

    def hits(c: np.ndarray) -> np.ndarray:  # (K, 3) whether chunk k comes within r + EEF_RADIUS of obstacle j
        return (np.linalg.norm(c[:, :, None] - obstacles[:, :2], axis=-1) - obstacles[:, 2] - EEF_RADIUS).min(1) < 0

    def rms(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # (K,) mm over the chunk
        return 1000 * ((a - b) ** 2).sum(-1).mean(-1) ** 0.5

    s, t, t_other = chunks(student, 1), chunks(teacher, 1), chunks(teacher, 2)
    hs, ht = hits(s), hits(t)
    paired, spread = rms(s, t), rms(t, t_other)
    print(f"{n} states x {draws} draws: row-3 hits teacher {ht.any(1).mean():.2%}, student {hs.any(1).mean():.2%}, "
          f"both {(ht.any(1) & hs.any(1)).mean():.2%}")
    print(f"student-teacher RMS distance, same noise: median {np.median(paired):.1f} mm, p90 "
          f"{np.quantile(paired, 0.9):.1f}; teacher's own over two noise seeds: median {np.median(spread):.1f} mm")
    k = np.flatnonzero(hs.any(1) & ~ht.any(1))
    if len(k):
        x = obstacles[hs[k].argmax(1), 0]  # the x of the obstacle the student's chunk hits
        same = np.sign(t[k, -1, 0] - x) == np.sign(s[k, -1, 0] - x)
        nearer = np.abs(s[k, -1, 0] - x) < np.abs(t[k, -1, 0] - x)
        ways = np.sign(t.reshape(draws, n, *t.shape[1:])[:, k % n, -1, 0] - x)  # (draws, len(k))
        print(f"only the student's hit: {len(k)}, {np.median(paired[k]):.1f} mm from the teacher's (median); the "
              f"teacher's ends on the same side {same.mean():.2f}, the student's nearer the obstacle's x "
              f"{nearer.mean():.2f}; the teacher's draws go both ways round it {(np.abs(ways.mean(0)) < 1).mean():.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="mode", required=True)
    g = sub.add_parser("gap", help="paired student-teacher distance, demonstration against rollout windows")
    g.add_argument("student")
    g.add_argument("teacher")
    g.add_argument("--episodes", type=int, default=20, help="student rollouts (reset seeds 9000 + i; default 20)")
    g.add_argument("--per-episode", action="store_true", help="also each episode's plans in order")
    d = sub.add_parser("dagger", help="direct distillation with the student's own states in half of each batch")
    d.add_argument("teacher")
    d.add_argument("out")
    d.add_argument("--steps", type=int, default=4000, help="training steps (default 4000)")
    d.add_argument("--every", type=int, default=500, help="steps between rollouts of the student (default 500)")
    d.add_argument("--episodes", type=int, default=24, help="episodes per rollout round (default 24)")
    r = sub.add_parser("row3", help="paired student and teacher chunks before OA's third row, where students fail")
    r.add_argument("student")
    r.add_argument("teacher")
    r.add_argument("--draws", type=int, default=16, help="chunks per state and policy (default 16)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    {"gap": gap, "dagger": dagger, "row3": row3}[args.mode](args)


if __name__ == "__main__":
    main()
