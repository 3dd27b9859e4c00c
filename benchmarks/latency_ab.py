"""Interleaved A/B of one inference change at batch 1 (issue 21): both variants in one process, blocks of calls
alternating, so that a VM whose speed drifts within minutes judges both alike.

    python benchmarks/latency_ab.py CHANGE POLICY PRESET [--blocks 20] [--calls 10] [--threads 2]

CHANGE: packed (nets/packed.py's oneDNN convolutions, on/off), functional (DecoderBlock._infer against the
module path), absorbed (the one-step MPD's batched absorbed condition against the plain one), calls (a direct
one-step MPD student sampling in one call against two: POLICY mpd_cm), pick (a direct one-step MPD sampling one
draw against the steadiest of 2, 4 and 8: consistency.pick), shared (the pick's draws sharing one cross-attention
memory against a copy of it for each draw: POLICY mpd_cm, pick 4), eval_mode (predict switching the policy to eval
mode and back on every call against leaving a policy already in eval mode as it is), compiled (the network through
inductor, nets/compiled.py, against the eager network; the first call compiles, 20-100 s). With POLICY mpd_cm it samples
as `mpdiff distill` makes it (the steadiest of 4). Prints the largest output
difference between the variants for the same noise and each variant's median and minimum in ms.
"""

import argparse
import contextlib
import dataclasses
import statistics
import time

import torch

import mpdiff.policies.base as base
import mpdiff.policies.consistency as consistency
from mpdiff.distill import DISTILL_CONSISTENCY
from mpdiff.nets import compiled, packed
from mpdiff.nets.transformer import DecoderBlock
from mpdiff.policies.registry import make_policy


def _module_block(self, x, residual, kv, mask, last_only):  # noqa: ANN001, ANN202 - the block's module path
    x = residual + self.drop(self.self_attn(self.ln_self(x), last_only))
    x = x + self.drop(self.cross_attn(self.ln_cross(x), kv, mask))
    return x + self.drop(self.mlp(self.ln_mlp(x)))


def variants(change: str, policy: torch.nn.Module) -> dict:
    """name -> a function that switches to that variant."""
    if change == "packed":
        return {"plain": lambda: setattr(packed, "ENABLED", False), "packed": lambda: setattr(packed, "ENABLED", True)}
    if change == "functional":
        fast = DecoderBlock._infer
        return {"modules": lambda: setattr(DecoderBlock, "_infer", _module_block),
                "functional": lambda: setattr(DecoderBlock, "_infer", fast)}
    if change == "absorbed":
        batched = consistency.conditions_by_level
        return {"absorbed": lambda: setattr(consistency, "conditions_by_level", batched),
                "plain": lambda: setattr(consistency, "conditions_by_level", lambda *a, **k: {})}
    if change == "calls":
        levels = policy.sample_levels.clone()
        return {"1 call": lambda: setattr(policy, "sample_levels", levels[:1]),
                "2 calls": lambda: setattr(policy, "sample_levels", levels[:2])}
    if change == "pick":
        def use(n: int) -> None:
            policy.config = dataclasses.replace(policy.config,
                                                consistency=dataclasses.replace(policy.config.consistency, pick=n))
        return {f"pick {n}": (lambda n=n: use(n)) for n in (1, 2, 4, 8)}
    if change == "eval_mode":
        skip = base._eval_mode

        @contextlib.contextmanager
        def walk(module):  # noqa: ANN001, ANN202 - the switch before: eval() and train() on every call
            was_training = module.training
            module.eval()
            try:
                yield
            finally:
                module.train(was_training)
        return {"walk": lambda: setattr(base, "_eval_mode", walk), "skip": lambda: setattr(base, "_eval_mode", skip)}
    if change == "shared":
        n = policy.config.consistency.pick
        condition = policy.net.condition

        def repeated(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202 - the memory copied for every draw
            return [tuple(t.repeat_interleave(2 * n, dim=0) for t in layer) for layer in condition(*args, **kwargs)]
        return {"repeated": lambda: setattr(policy.net, "condition", repeated),
                "shared": lambda: setattr(policy.net, "condition", condition)}
    if change == "compiled":
        if not compiled.compile_network(policy.net):
            raise SystemExit(f"{type(policy.net).__name__} stays eager (nets/compiled.py): nothing to compare")
        entered: list = []

        def eager() -> None:
            if not entered:
                entered.append(compiled.eager(policy.net))
                entered[0].__enter__()

        def fast() -> None:
            if entered:
                entered.pop().__exit__(None, None, None)
        return {"eager": eager, "compiled": fast}
    raise SystemExit(f"unknown change {change!r}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("change", choices=("packed", "functional", "absorbed", "calls", "pick", "shared", "eval_mode",
                                               "compiled"))
    parser.add_argument("policy")
    parser.add_argument("preset")
    parser.add_argument("--blocks", type=int, default=20)
    parser.add_argument("--calls", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    overrides = ({"consistency.method": "direct", "consistency.sample_steps": 2} if args.change == "calls" else
                 {"consistency.method": "direct"} if args.change == "pick" else
                 {"consistency.method": "direct", "consistency.pick": 4} if args.change == "shared" else
                 {f"consistency.{k}": v for k, v in DISTILL_CONSISTENCY.items()}
                 if args.change == "compiled" and args.policy == "mpd_cm" else None)
    policy = make_policy(args.policy, 16, 4, args.preset, overrides).eval()
    obs, pos, vel = torch.randn(1, policy.config.t_obs, 16), torch.randn(1, 4), torch.randn(1, 4)
    switch = variants(args.change, policy)
    outs = {}
    for name, use in switch.items():
        use()
        outs[name] = policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(1))
    a, b = list(outs.values())[:2]
    print(f"largest output difference: {(a - b).abs().max().item():.2e}")
    times: dict[str, list[float]] = {name: [] for name in switch}
    g = torch.Generator().manual_seed(0)
    for block in range(args.blocks):
        for name in (list(switch) if block % 2 else list(switch)[::-1]):
            switch[name]()
            policy.predict(obs, pos, vel, generator=g)
            for _ in range(args.calls):
                start = time.perf_counter()
                policy.predict(obs, pos, vel, generator=g)
                times[name].append((time.perf_counter() - start) * 1e3)
    for name, t in times.items():
        p95 = statistics.quantiles(t, n=20)[-1]
        print(f"{args.policy} {args.preset} {name}: median {statistics.median(t):.2f} ms, min {min(t):.2f}, "
              f"p95 {p95:.2f}, max {max(t):.2f} ms ({len(t)} calls, {torch.get_num_threads()} threads)")


if __name__ == "__main__":
    main()
