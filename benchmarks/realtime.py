"""Deadline misses of a real 1 kHz control loop while the planner infers on the same cores (issue 22).

    python benchmarks/realtime.py RUN [RUN ...] --data DIR [--seconds 10] [--rate 1000] [--threads 1]
        [--switch-interval S] [--json FILE]

For each run, `mpdiff.deploy.Controller` plans in its background thread on the wall clock (`start()`), while this
process's main thread is the control loop: tick k is due at t0 + k / rate; the loop sleeps until then, asks
`setpoint()`, and feeds the observation of a recorded demonstration once per control step (open loop, the
demonstrations replayed one after another). A tick is a deadline miss when its setpoint arrives after the next
tick's due time (later than one period); the ticks that passed meanwhile are skipped and missed. After --warmup
seconds (not counted) it prints per run: ticks, tick misses, the tick lateness (median, p99, max), the setpoint
call's own duration, plans, plans that arrived after their switch time (the Controller's `misses`), and the plan
time. `--baseline` first runs the loop without a planner: what the machine alone causes. With `--serve ADDRESS`
the loop is a client of `mpdiff serve` (started separately on the run) in its own process: by default
`mpdiff.deploy.Client`, one setpoint request per tick (the setpoint column is then the request's round trip);
with `--plans` `mpdiff.deploy.PlanClient`, which fetches the plans every --poll seconds without waiting and
decodes the setpoints in the loop.

Both threads share one Python interpreter: while the planner runs Python code it holds the GIL, and the control
thread gets it back only at the interpreter's switch interval (`sys.getswitchinterval()`, 5 ms by default) or
when a torch kernel releases it. `--switch-interval` sets it (a robot's loop would set, say, 0.0005 s).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import mpdiff
from mpdiff.data.demos import load_demos
from mpdiff.deploy import Controller
from mpdiff.runtime import machine_info


def observations(agent, data: str, demos: int):  # noqa: ANN001, ANN201
    """The demonstrations' observation rows, endlessly, one per control step."""
    key = agent.spec.action_key
    loaded = list(load_demos(data, agent.spec.stored_keys, agent.spec.image_keys, demos))
    while True:
        for demo in loaded:
            for k in range(len(demo)):
                yield {name: demo.arrays[name][k] for name in agent.spec.stored_keys if name != key}


def tick_loop(rate: float, seconds: float, warmup: float, per_step: int, on_step, setpoint, on_counted=None) -> dict:  # noqa: ANN001
    """The 1 kHz loop: every tick sleeps to its due time and calls setpoint(now); every per_step-th tick first
    on_step(k, now); on_counted() once when the counted part begins, after `warmup` s. Returns t0 and the timing
    of the counted ticks."""
    period, ticks, first = 1.0 / rate, int((warmup + seconds) * rate), int(warmup * rate)
    lateness, call, stalls, missed, k = [], [], [], 0, 0
    t0 = time.monotonic() + 0.05
    while k < ticks:
        due = t0 + k * period
        time.sleep(max(0.0, due - time.monotonic()))  # no spinning: a spinning thread holds the GIL
        if k >= first and on_counted is not None:
            on_counted()
            on_counted = None
        began = time.monotonic()
        if k % per_step == 0:
            on_step(k, began)
        setpoint(began)
        done = time.monotonic()
        behind = int((done - t0) / period) - k
        if k >= first:
            lateness.append(done - due)
            call.append(done - began)
            missed += max(behind, 0)
            if behind > 0:
                stalls.append((round(due - t0, 3), round(1e3 * (done - due), 1)))
        # A tick whose setpoint came after the next tick's due time missed its deadline; the ticks whose due
        # times passed meanwhile are skipped (a robot's loop holds the last setpoint) and count as missed, the
        # latest of them is served at once.
        k += max(behind, 1)
    lateness, call = np.array(lateness), np.array(call)
    return {"t0": t0, "ticks": ticks - first, "tick_misses": int(missed),
            "lateness_ms": [float(np.median(lateness) * 1e3), float(np.quantile(lateness, 0.99) * 1e3),
                            float(lateness.max() * 1e3)],
            "setpoint_us": [float(np.median(call) * 1e6), float(call.max() * 1e6)], "stalls": stalls}


def run_loop(run: str, data: str, seconds: float, rate: float, demos: int, planner: bool = True,
             warmup: float = 1.0) -> dict:
    agent = mpdiff.load(run, checkpoint="last")
    c, key = agent.policy.config, agent.spec.action_key
    demo0 = next(iter(load_demos(data, agent.spec.stored_keys, agent.spec.image_keys, 1)))
    ctrl = Controller(agent, start_pos=demo0.arrays[key][0], rate_hz=rate)
    plan_ms: list[float] = []
    plan = ctrl._plan

    def timed(*args):  # noqa: ANN002, ANN202
        start = time.perf_counter()
        result = plan(*args)
        plan_ms.append(1000 * (time.perf_counter() - start))
        return result

    ctrl._plan = timed
    obs = observations(agent, data, demos)
    per_step = round(c.dt * rate)

    def on_step(k: int, now: float) -> None:
        ctrl.observe(next(obs), now)
        if planner and k == per_step * (agent.t_obs + 1):  # enough history: the planner can start
            ctrl.start()

    timing = tick_loop(rate, seconds, warmup, per_step, on_step, ctrl.setpoint)
    if planner:
        ctrl.stop()
    counted = [j for j in ctrl.joins if j.t >= timing["t0"] + warmup]
    return {"run": run, **timing, "plans": len(counted), "late_plans": sum(j.late for j in counted),
            "plan_ms": [float(np.median(plan_ms)), float(np.max(plan_ms))] if plan_ms else [float("nan")] * 2}


def run_served(run: str, address: str, data: str, seconds: float, rate: float, demos: int,
               warmup: float = 1.0, plans: bool = False, poll_s: float = 0.005) -> dict:
    """The same loop as a client of `mpdiff serve` in another process: each tick is one `setpoint` request, or
    with `plans` a setpoint decoded here from the plans fetched every poll_s."""
    from mpdiff.deploy import Client, PlanClient

    agent = mpdiff.load(run, checkpoint="last")  # for its observation keys and rate only
    key, per_step = agent.spec.action_key, round(agent.policy.config.dt * rate)
    demo0 = next(iter(load_demos(data, agent.spec.stored_keys, agent.spec.image_keys, 1)))
    client = PlanClient(address, poll_s=poll_s) if plans else Client(address)
    client.start(demo0.arrays[key][0])
    obs = observations(agent, data, demos)
    before: list[dict] = []
    timing = tick_loop(rate, seconds, warmup, per_step, lambda k, now: client.observe(next(obs)),
                       lambda now: client.setpoint(), on_counted=lambda: before.append(client.stats()))
    stats = client.stats()
    extra = {"poll_ms": client.latency_report(), "client_joins": len(client.stream.joins)} if plans else {}
    client.close()
    return {"run": run, "served": address, "plans_client": plans, **extra, **timing,
            "plans": stats["joins"] - before[0]["joins"], "late_plans": stats["misses"] - before[0]["misses"],
            "plan_ms": [float("nan"), float("nan")]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="run directories (checkpoint `last`)")
    parser.add_argument("--data", required=True, help="the demonstrations whose observations are replayed")
    parser.add_argument("--demos", type=int, default=5, help="how many demonstrations to replay, in a loop")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each run's control loop")
    parser.add_argument("--warmup", type=float, default=1.0,
                        help="seconds run first and not counted (the first plans, first calls of every kernel)")
    parser.add_argument("--rate", type=float, default=1000.0, help="control-loop rate in Hz")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the planner")
    parser.add_argument("--switch-interval", type=float, default=None, metavar="S",
                        help="the interpreter's thread switch interval in seconds (default: Python's, 0.005)")
    parser.add_argument("--baseline", action="store_true",
                        help="first run the loop without a planner (the first run's controller holding its start): "
                             "the misses that the machine alone causes")
    parser.add_argument("--serve", default=None, metavar="ADDRESS",
                        help="be a client of `mpdiff serve` at ADDRESS (tcp://127.0.0.1:5555) instead: each tick a "
                             "setpoint request; the server plans in its own process (the runs name its agent)")
    parser.add_argument("--plans", action="store_true",
                        help="with --serve: fetch plans (PlanClient) and decode the setpoints here, not a request per "
                             "tick")
    parser.add_argument("--poll", type=float, default=0.005, metavar="S",
                        help="with --plans: how often to ask the server for new plans, in s")
    parser.add_argument("--json", default=None, metavar="FILE", help="also write the results as JSON")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    print(f"{args.rate:g} Hz loop, {args.seconds:g} s per run, planner on {args.threads} torch thread(s), "
          f"switch interval {sys.getswitchinterval() * 1e3:g} ms", flush=True)
    results = []
    loops = [(run, True) for run in args.runs]
    for run, planner in ([(args.runs[0], False)] if args.baseline else []) + loops:
        if args.serve and planner:
            r = run_served(run, args.serve, args.data, args.seconds, args.rate, args.demos, args.warmup, args.plans,
                           args.poll)
        else:
            r = run_loop(run, args.data, args.seconds, args.rate, args.demos, planner, args.warmup)
        r["planner"] = planner
        r["run"] = str(run)
        state = Path(run) / "checkpoints" / "last" / "state.json"  # which weights were timed (issue 22's tables)
        r["training_step"] = json.loads(state.read_text())["step"] if state.exists() else None
        results.append(r)
        run = run if planner else "no planner (baseline)"
        lm, su, pm = r["lateness_ms"], r["setpoint_us"], r["plan_ms"]
        print(f"{run}: {r['tick_misses']}/{r['ticks']} ticks missed; lateness median {lm[0]:.3f}, p99 {lm[1]:.3f},"
              f" max {lm[2]:.2f} ms; setpoint {su[0]:.0f} us median, {su[1]:.0f} max; {r['late_plans']}/{r['plans']}"
              f" plans late; plan {pm[0]:.1f} ms median, {pm[1]:.1f} max", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "machine": machine_info(torch.device("cpu")), "results": results}, f,
                      indent=1)


if __name__ == "__main__":
    main()
