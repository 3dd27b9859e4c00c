"""Inference latency at batch 1 (design.md §5): the median and p95 of at least 200 calls after warm-up."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

from mpdiff.nets.compiled import compile_network
from mpdiff.policies.registry import make_policy
from mpdiff.prodmp import ProDMP


def time_calls(fn: Callable[[], object], calls: int = 200, warmup: int = 20,
               device: torch.device | None = None) -> dict:
    """Wall-clock time of `fn()`; CUDA work is synchronised after each call. Returns min_ms, median_ms, p95_ms,
    max_ms and calls."""
    if calls < 1:
        raise ValueError(f"calls must be >= 1, got {calls}")
    sync = torch.cuda.synchronize if device is not None and device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(calls):
        start = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - start) * 1e3)
    times.sort()
    return {"min_ms": times[0], "median_ms": statistics.median(times),
            "p95_ms": times[min(len(times) - 1, int(0.95 * len(times)))], "max_ms": times[-1], "calls": calls}


def policy_latency(name: str, preset: str, obs_dim: int, action_dim: int, *, calls: int = 200, warmup: int = 20,
                   dt_out: float | None = None, device: torch.device | None = None, seed: int = 0,
                   compile: bool = False) -> dict:
    """Latency of `predict` (all denoising steps, ProDMP decode or slicing, input checks) for a fresh policy
    in eval mode; the one-step MPD samples as `mpdiff distill`'s students do (DISTILL_CONSISTENCY). Weights are
    random: latency does not depend on their values. With `compile` the network runs through inductor
    (nets/compiled.py; a U-Net stays eager, compile_s None); the first call, which compiles it, is timed apart
    as compile_s."""
    from mpdiff.distill import DISTILL_CONSISTENCY

    device = device or torch.device("cpu")
    torch.manual_seed(seed)
    overrides = {f"consistency.{k}": v for k, v in DISTILL_CONSISTENCY.items()} if name == "mpd_cm" else None
    policy = make_policy(name, obs_dim, action_dim, preset, overrides).to(device).eval()
    c = policy.config
    g = torch.Generator(device=device).manual_seed(seed)
    obs = torch.randn(1, c.t_obs, obs_dim, device=device)
    init_pos, init_vel = torch.randn(1, action_dim, device=device), torch.randn(1, action_dim, device=device)
    compile_s = None
    if compile and compile_network(policy.net):
        start = time.perf_counter()
        policy.predict(obs, init_pos, init_vel, dt_out=dt_out, generator=g)
        compile_s = time.perf_counter() - start
    result = time_calls(lambda: policy.predict(obs, init_pos, init_vel, dt_out=dt_out, generator=g), calls,
                        warmup, device)
    consistency = getattr(c, "consistency", None)  # the one-step MPD: its network calls, not the teacher's steps
    steps = consistency.sample_steps if consistency else (getattr(c, "diffusion", None) or c.ddpm).num_steps
    params = sum(p.numel() for p in policy.parameters() if p.requires_grad)  # not a distilled target network
    pick = f", steadiest of {consistency.pick}" if consistency and consistency.pick > 1 else ""
    return {"what": f"{name} predict{pick}{', compiled' if compile_s is not None else ''}", "policy": name,
            "preset": preset, "steps": steps, "params": params, "dt_out": dt_out, "compiled": compile_s is not None,
            "compile_s": compile_s, **result}


def prodmp_latency(*, dense_dt: float | None = None, calls: int = 200, warmup: int = 20,
                   device: torch.device | None = None) -> dict:
    """ProDMP decode alone at the paper's settings (D 4, N 3, dt 0.1 s, 12 steps), batch 1; with dense_dt,
    the 1.2 s horizon at that period (1 kHz: 1200 samples). The basis is cached after the first call."""
    device = device or torch.device("cpu")
    mp = ProDMP(num_dof=4, num_basis=3, dt=0.1, traj_steps=12)
    params = torch.randn(1, mp.num_params, device=device)
    init_pos, init_vel = torch.randn(1, 4, device=device), torch.randn(1, 4, device=device)
    times = None if dense_dt is None else dense_dt * torch.arange(1, round(1.2 / dense_dt) + 1, dtype=torch.float64)
    result = time_calls(lambda: mp.decode(params, init_pos, init_vel, times=times), calls, warmup, device)
    what = "ProDMP decode" if times is None else f"ProDMP dense decode ({len(times)} samples)"
    return {"what": what, "policy": "-", "preset": "-", "steps": "-", "params": mp.num_params,
            "dt_out": dense_dt, **result}


def format_table(rows: list[dict], machine: dict) -> str:
    """A plain-text table of latency rows with the machine named on top."""
    head = (f"machine: {machine['cpu']}, {machine['cores']} cores, torch {machine['torch']} "
            f"({machine['torch_threads']} threads, OMP_WAIT_POLICY {machine.get('omp_wait_policy') or 'unset'}), "
            f"load average {machine.get('load_average')}, "
            f"device {machine['device']}"
            + (f" ({machine['gpu']})" if machine.get("gpu") else ""))
    columns = (f"{'what':<42} {'preset':<6} {'steps':>5} {'params':>10} {'min ms':>9} {'median ms':>10} {'p95 ms':>9}"
               f" {'max ms':>9} {'calls':>6}")
    lines = [head, columns]
    for r in rows:
        lines.append(f"{r['what']:<42} {r['preset']:<6} {r['steps']!s:>5} {r['params']:>10,} {r['min_ms']:>9.3f} "
                     f"{r['median_ms']:>10.3f} {r['p95_ms']:>9.3f} {r['max_ms']:>9.3f} {r['calls']:>6}")
    return "\n".join(lines)
