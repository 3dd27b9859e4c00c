"""Where one batch-1 `predict` spends its time (issue 21): torch.profiler's self-time table, and how fast the
network's matrix products run with their weights hot in cache against cycled from memory.

    python benchmarks/profile_predict.py POLICY PRESET [--calls 20] [--threads 2] [--top 15] [--pick N] [--compile]
    python benchmarks/profile_predict.py --products [--threads 2]

POLICY PRESET: a fresh policy (obs_dim 16, action_dim 4), or `--run RUN [--checkpoint best]` for a trained one
(its own sizes). The table sums the self CPU time of each operator over `--calls` calls after as many warm-up
calls and divides by the calls, so its rows are milliseconds per chunk; the line above it is the median wall time
per call with the profiler on. `--products` times `F.linear` at the transformers' shapes (12 rows; 2000 calls in
5 repeats, the best kept): hot on one weight, and cycling through enough weights (120 MB) that each comes from
memory, as the weights of a multi-step sampler do once per step. `--compile` profiles the network compiled by
inductor (nets/compiled.py); its kernels then show as one row per graph.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import torch
import torch.nn.functional as F

from mpdiff.policies.registry import make_policy

SHAPES = ((12, 256, 768), (12, 256, 256), (12, 256, 1024), (12, 1024, 256), (12, 128, 512), (12, 512, 128))


def products(repeats: int = 5, calls: int = 2000) -> None:
    """Prints us per F.linear(x (rows, k), W (n, k)) hot and cycled, and its GFLOP/s."""
    for rows, k, n in SHAPES:
        x = torch.randn(rows, k)
        cycle = max(1, int(120e6 // (4 * k * n)))
        weights = [torch.randn(n, k) for _ in range(cycle)]
        bias = torch.randn(n)
        result = {}
        for name, pool in (("hot", weights[:1]), ("cycled", weights)):
            best = float("inf")
            for _ in range(repeats):
                start = time.perf_counter()
                for i in range(calls):
                    F.linear(x, pool[i % len(pool)], bias)
                best = min(best, (time.perf_counter() - start) / calls)
            result[name] = best * 1e6
        gflops = {name: 2 * rows * k * n / us / 1e3 for name, us in result.items()}
        print(f"{rows:>3} x {k:>4} x {n:>4}: hot {result['hot']:7.1f} us ({gflops['hot']:5.1f} GFLOP/s), "
              f"cycled over {cycle:>3} weights {result['cycled']:7.1f} us ({gflops['cycled']:5.1f} GFLOP/s)")


def load_policy(args: argparse.Namespace) -> tuple[torch.nn.Module, tuple[torch.Tensor, ...]]:
    if args.run:
        from mpdiff.agent import load

        policy = load(args.run, args.checkpoint, pick=args.pick).policy
    else:
        policy = make_policy(args.policy, 16, 4, args.preset)
        if args.pick is not None:
            c = policy.config
            policy.config = dataclasses.replace(c, consistency=dataclasses.replace(c.consistency, pick=args.pick))
    c = policy.config
    inputs = (torch.randn(1, c.t_obs, c.obs_dim), torch.randn(1, c.action_dim), torch.randn(1, c.action_dim))
    return policy.eval(), inputs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("policy", nargs="?", help="mpd, mpd_cm, beso, dp_t or dp_c (a fresh policy)")
    parser.add_argument("preset", nargs="?", help="paper, cpu or tiny")
    parser.add_argument("--run", help="a training run instead of a fresh policy")
    parser.add_argument("--checkpoint", default="best", help="with --run: best or last")
    parser.add_argument("--pick", type=int, help="the one-step MPD: the steadiest of this many draws")
    parser.add_argument("--calls", type=int, default=20, help="profiled calls, after as many warm-up calls")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--top", type=int, default=15, help="rows of the table")
    parser.add_argument("--products", action="store_true", help="time F.linear hot and cycled instead")
    parser.add_argument("--compile", action="store_true", help="the network compiled by inductor (nets/compiled.py)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.products:
        products()
        return
    if not args.run and not (args.policy and args.preset):
        parser.error("give POLICY PRESET or --run RUN")
    policy, inputs = load_policy(args)
    if args.compile:
        from mpdiff.nets.compiled import compile_network

        compile_network(policy.net)
    g = torch.Generator().manual_seed(0)
    for _ in range(args.calls):
        policy.predict(*inputs, generator=g)
    walls = []
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(args.calls):
            start = time.perf_counter()
            policy.predict(*inputs, generator=g)
            walls.append((time.perf_counter() - start) * 1e3)
    events = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
    events.sort(key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events) / args.calls / 1e3
    name = args.run or f"{args.policy} {args.preset}"
    print(f"{name}: median {statistics.median(walls):.2f} ms per call with the profiler on; operators' self time "
          f"{total:.2f} ms per call ({args.calls} calls, {torch.get_num_threads()} threads)")
    print(f"{'operator':<40} {'ms/call':>8} {'share':>6} {'calls/call':>10}")
    for e in events[: args.top]:
        ms = e.self_cpu_time_total / args.calls / 1e3
        print(f"{e.key:<40} {ms:8.3f} {ms / total:6.1%} {e.count / args.calls:10.1f}")


if __name__ == "__main__":
    main()
