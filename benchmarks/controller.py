"""Chunk joins of the 1 kHz setpoint stream (issue 22): each run's agent drives `mpdiff.deploy.Controller` on a
simulated clock while the observations of recorded demonstrations arrive at the task's rate.

    OMP_NUM_THREADS=1 python benchmarks/controller.py RUN [RUN ...] --data DIR [--demos 5] [--rate 1000]
        [--ensemble-m 0.01] [--checkpoint last|best] [--track OBS_KEY] [--plot FILE.png]

Every plan takes as long as its policy call really took (timed here, one thread), so a slow policy misses its
switch time; the stream is sampled at --rate. Prints per run: joins, deadline misses, the largest position and
velocity jumps at a join (normalised action units, and per second), and the mean |jerk| of the stream (third
finite difference, normalised units per s^3) at the joins (within 5 ms) and elsewhere. Open loop (but see --track): the
observations are the demonstrations', not the consequences of the setpoints.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import mpdiff
from mpdiff.data.demos import load_demos
from mpdiff.deploy import Controller


def stream(run: str, data: str, demos: int, rate: float, ensemble_m: float | None = None,
           checkpoint: str = "last", track: str | None = None) -> dict:
    """The stream's joins and jerk over `demos` demonstrations; `track` names an observation that the commanded
    setpoint replaces from the second control step on (a perfect tracker of the commands)."""
    agent = mpdiff.load(run, checkpoint=checkpoint)
    c, key = agent.policy.config, agent.spec.action_key
    offset, scale = (getattr(agent.normalizer, name)[key].astype(np.float64) for name in ("offset", "scale"))
    out = {"joins": 0, "misses": 0, "pos_jump": 0.0, "vel_jump": 0.0, "jerk_join": [], "jerk_else": [],
           "plan_ms": [], "first": None}
    for demo in load_demos(data, agent.spec.stored_keys, agent.spec.image_keys, demos):
        clock = [0.0]
        ctrl = Controller(agent, start_pos=demo.arrays[key][0], rate_hz=rate, clock=lambda: clock[0],  # noqa: B023
                          ensemble_m=ensemble_m)
        plan = ctrl._plan

        def timed(*args, plan=plan):  # noqa: ANN001, ANN202
            start = time.perf_counter()
            result = plan(*args)
            elapsed = time.perf_counter() - start
            out["plan_ms"].append(1000 * elapsed)
            clock[0] += elapsed  # the simulated clock runs on while the policy computes  # noqa: B023
            return result

        ctrl._plan = timed
        steps, per_step = len(demo), round(c.dt * rate)
        positions = []
        for k in range(steps * per_step):
            t = clock[0] = k / rate
            if k % per_step == 0:
                obs = {name: demo.arrays[name][k // per_step] for name in agent.spec.stored_keys if name != key}
                if track and k:
                    obs[track] = ctrl.setpoint(t)[0].astype(obs[track].dtype)
                ctrl.observe(obs, t)
                if (k // per_step) % c.t_act == 0:
                    ctrl.replan()
            positions.append((ctrl.setpoint(t)[0] - offset) / scale)
        x = np.array(positions)
        if out["first"] is None:  # the first demonstration's stream, for the plot
            out["first"] = (x, [j.t for j in ctrl.joins])
        jerk = np.abs(np.diff(x, 3, axis=0)).max(axis=1) * rate**3
        near = np.zeros(len(jerk), bool)
        for j in ctrl.joins:
            i = int(round(j.t * rate))
            near[max(0, i - 5): i + 5] = True
        out["joins"] += len(ctrl.joins)
        out["misses"] += ctrl.misses
        out["pos_jump"] = max(out["pos_jump"], *(j.pos_jump / scale.min() for j in ctrl.joins))
        out["vel_jump"] = max(out["vel_jump"], *(j.vel_jump / scale.min() for j in ctrl.joins))
        out["jerk_join"] += jerk[near].tolist()
        out["jerk_else"] += jerk[~near].tolist()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--data", required=True)
    parser.add_argument("--demos", type=int, default=5)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--ensemble-m", type=float, default=None, metavar="M",
                        help="the baselines: ACT's temporal ensembling with weights exp(-M i)")
    parser.add_argument("--track", default=None, metavar="OBS_KEY",
                        help="replace this observation (one in the action's space, as OA's agent_pos) by the "
                             "commanded setpoint: a tool that follows its commands exactly, instead of the "
                             "demonstration's, which open loop lets drift apart from the commands")
    parser.add_argument("--checkpoint", default="last", help="each run's checkpoint: last, best or a step folder")
    parser.add_argument("--plot", default=None, metavar="FILE.png",
                        help="position and velocity of DoF 0 of each run's first stream, joins marked")
    args = parser.parse_args()
    streams = {}
    for run in args.runs:
        r = stream(run, args.data, args.demos, args.rate, args.ensemble_m, args.checkpoint, args.track)
        streams[run] = r["first"]
        print(f"{run}: {r['joins']} joins, {r['misses']} late; largest jump at a join: position {r['pos_jump']:.2e},"
              f" velocity {r['vel_jump']:.2e} /s; mean |jerk| near joins {np.mean(r['jerk_join']):.3g}, elsewhere "
              f"{np.mean(r['jerk_else']):.3g} /s^3; plan median {np.median(r['plan_ms']):.1f} ms", flush=True)
    if args.plot:
        plot(streams, args.rate, args.plot)


def plot(streams: dict, rate: float, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
    for (run, (x, joins)), colour in zip(streams.items(), colours, strict=False):
        t = np.arange(len(x)) / rate
        policy = json.loads((Path(run) / "config.json").read_text())["policy_name"]
        name = f"{policy} ({Path(run).name})"
        axes[0].plot(t, x[:, 0], color=colour, lw=1, label=name)
        axes[1].plot(t[1:], np.diff(x[:, 0]) * rate, color=colour, lw=1)
        for j in joins:
            axes[1].axvline(j, color=colour, lw=0.5, ls=":")
    axes[0].set_ylabel("position, DoF 0 (normalised)")
    axes[1].set_ylabel("velocity (1/s)")
    axes[1].set_xlabel("time (s); dotted: chunk joins")
    axes[0].legend(fontsize=8)
    fig.suptitle("1 kHz setpoint stream through mpdiff.deploy.Controller")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"plot -> {path}")


if __name__ == "__main__":
    main()
