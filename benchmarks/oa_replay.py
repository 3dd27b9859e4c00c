"""Open-loop replay of the 74 human obstacle-avoidance demonstrations in the MuJoCo scene (issue 6), and the fit
of the end-effector servo gains that makes it reproduce them.

    python benchmarks/oa_replay.py [--data ../shared/data/obstacle_avoidance] [--out replay.json] [--fit]

Replay: from reset, step k sends the recorded action[k] (the recorded agent_pos[k + 1] is the position after it,
reference-mpd.md §6.4), for k = 0 .. K - 2; if the episode has not ended by then, the last action is held until it
does or the 150-step limit. Per demonstration it reports success, contact, the simulated and the recorded mode
(`mode_index` of the last recorded `mode` row), the smallest distance between the end-effector and an obstacle
surface, and the tracking error of agent_pos over the compared steps (RMSE and max, mm).

--fit first refits the PD gains (`SERVO_W`, `SERVO_ZETA` in mpdiff/envs/oa.py, KP = m w^2, KV = 2 m zeta w): per
axis, a coarse-to-fine grid search over the natural frequency w and the damping ratio zeta minimising the agent_pos
RMSE over all demonstrations, with w at most the 15 Hz Nyquist frequency of the 30 Hz recordings (pi / dt =
94 rad/s; above it a resonance is not identifiable from the samples, and fits there match them by aliasing). The
fit runs the env's MuJoCo model through `mujoco.rollout` (the same physics steps, in C; the axes are independent,
so one rollout scores a candidate of each), and the replay that follows checks the result through the env itself.
On 2 shared cores the fit takes about 2 minutes, the replay about 1 s.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import mujoco
import numpy as np
from mujoco import rollout

import mpdiff.envs  # noqa: F401  (sets the headless rendering backend before mujoco loads)
from mpdiff.data.demos import load_demos
from mpdiff.envs.oa import (
    CONTROL_DT,
    EEF_MASS,
    EEF_RADIUS,
    KP,
    KV,
    OBSTACLES,
    SUBSTEPS,
    ObstacleAvoidanceEnv,
    mode_index,
)
from mpdiff.tasks import TASKS

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "obstacle_avoidance"
KEYS = ["action", "agent_pos", "agent_vel", "mode"]
MAX_STEPS = TASKS["oa"].max_steps  # the registration's time limit


def clearance(path_xy: np.ndarray) -> float:
    """Smallest distance (m) between the end-effector surface and an obstacle surface along a (K, 2) path."""
    centres = np.array([(x, y) for x, y, _ in OBSTACLES.values()])
    radii = np.array([r for _, _, r in OBSTACLES.values()])
    d = np.linalg.norm(path_xy[:, None, :] - centres[None], axis=-1) - radii - EEF_RADIUS  # (K, 6)
    return float(d.min())


def replay(env: ObstacleAvoidanceEnv, actions: np.ndarray) -> dict:
    """Step the recorded actions (K, 2) (m) open loop, as described in the module docstring.
    Returns positions (n + 1, 2) m from the reset on, the last info and the number of steps n."""
    obs, _ = env.reset(seed=0)
    positions, info = [obs["agent_pos"]], {}
    for k in range(MAX_STEPS):
        obs, _, terminated, truncated, info = env.step(actions[min(k, len(actions) - 2)])
        positions.append(obs["agent_pos"])
        if terminated or truncated:
            break
    return {"positions": np.array(positions), "info": info, "steps": len(positions) - 1}


def check_demo(env: ObstacleAvoidanceEnv, name: str, arrays: dict[str, np.ndarray]) -> dict:
    """Replay one demonstration and compare it with its recording (JSON-ready numbers, lengths in mm)."""
    run = replay(env, arrays["action"].astype(np.float64))
    recorded = arrays["agent_pos"].astype(np.float64)
    n = min(run["steps"], len(recorded) - 1)  # compared steps 1 .. n
    err = np.linalg.norm(run["positions"][1:n + 1] - recorded[1:n + 1], axis=1)
    info = run["info"]
    return {"demo": name, "success": bool(info["is_success"]), "contact": bool(info["contact"]),
            "steps": run["steps"], "recorded_steps": len(recorded) - 1,
            "mode": int(info["mode"]), "recorded_mode": mode_index(arrays["mode"][-1]),
            "clearance_mm": 1000 * clearance(run["positions"]),
            "rmse_mm": 1000 * float(np.sqrt(np.mean(err**2))), "max_mm": 1000 * float(err.max())}


# -- gain fit -----------------------------------------------------------------------------------------------


class ServoFit:
    """The demonstrations as one batch of `mujoco.rollout` runs, for evaluating servo gains quickly."""

    def __init__(self, env: ObstacleAvoidanceEnv, demos: list[dict[str, np.ndarray]]) -> None:
        self.model = env.model
        self.data = mujoco.MjData(self.model)
        env.reset(seed=0)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.initial = np.zeros(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(env.model, env.data, self.initial, spec)
        nq = self.model.nq  # FULLPHYSICS = [time, qpos, qvel, act, ...]
        self.qpos, self.qvel = slice(1, 1 + nq), slice(1 + nq, 1 + 2 * nq)
        lengths = [len(d["agent_pos"]) for d in demos]
        steps = max(lengths) - 1

        def after_each_step(a: np.ndarray) -> np.ndarray:  # (K, 2) -> (steps, 2): rows 1 .. K - 1, zero-padded
            return np.vstack([a[1:], np.zeros((steps - len(a) + 1, 2))]).astype(np.float64)

        clipped = [np.clip(d["action"].astype(np.float64), env.action_space.low, env.action_space.high)
                   for d in demos]
        # (B, steps, 2) control-step targets, padded with the last one; each held for SUBSTEPS physics steps
        targets = np.stack([np.vstack([a[:-1], np.repeat(a[-2:-1], steps - len(a) + 1, axis=0)]) for a in clipped])
        self.control = np.repeat(targets, SUBSTEPS, axis=1)  # (B, steps * SUBSTEPS, 2)
        self.recorded_pos = np.stack([after_each_step(d["agent_pos"]) for d in demos])  # (B, steps, 2)
        self.recorded_vel = np.stack([after_each_step(d["agent_vel"]) for d in demos])
        self.mask = np.arange(steps)[None] < np.array(lengths)[:, None] - 1  # (B, steps)

    def errors(self, kp: np.ndarray, kv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-axis RMSE over all demonstrations with gains kp, kv (2,) each: agent_pos (2,) m and agent_vel
        (2,) m/s, at the end of each control step."""
        saved = self.model.actuator_gainprm[:, 0].copy(), self.model.actuator_biasprm[:, 1:3].copy()
        self.model.actuator_gainprm[:, 0] = kp
        self.model.actuator_biasprm[:, 1], self.model.actuator_biasprm[:, 2] = -kp, -kv
        state, _ = rollout.rollout(self.model, self.data, self.initial, self.control)
        self.model.actuator_gainprm[:, 0], self.model.actuator_biasprm[:, 1:3] = saved
        ends = state[:, SUBSTEPS - 1::SUBSTEPS]  # (B, steps, nstate): the end of each control step
        pos_err = (ends[..., self.qpos] - self.recorded_pos)[self.mask]
        vel_err = (ends[..., self.qvel] - self.recorded_vel)[self.mask]
        return np.sqrt(np.mean(pos_err**2, axis=0)), np.sqrt(np.mean(vel_err**2, axis=0))

    def score(self, candidates: np.ndarray) -> np.ndarray:
        """candidates (2, C, 2): per axis C points (log w, log zeta). Returns (2, C) agent_pos RMSE (m); one
        rollout scores one candidate of each axis (the axes are independent)."""
        w, zeta = np.exp(candidates[..., 0]), np.exp(candidates[..., 1])  # (2, C)
        kp, kv = EEF_MASS * w**2, 2 * EEF_MASS * zeta * w
        return np.stack([self.errors(kp[:, c], kv[:, c])[0] for c in range(candidates.shape[1])], axis=1)


def grid(box: np.ndarray, n: tuple[int, int]) -> np.ndarray:
    """(n0 * n1, 2) points of a regular grid over box (2, 2) = [[lo, hi] of log w, [lo, hi] of log zeta]."""
    axes = [np.linspace(*box[i], n[i]) for i in (0, 1)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)


def fit_gains(servo: ServoFit, w_max: float, rounds: int = 4) -> list[dict]:
    """Coarse-to-fine grid search for each axis's (w, zeta) minimising the agent_pos RMSE, w <= w_max.

    A grid over w in [10, w_max] rad/s and zeta in [0.05, 2] (log-spaced, 10 x 10) is scored once; each axis's
    best point is then refined by `rounds` 5 x 5 grids reaching one spacing either side of the best point so far
    (halving the spacing each round). Returns [x, y], each a dict of w, zeta, kp, kv, rmse_mm, vel_rmse_mm_s."""
    region = np.log([[10.0, w_max], [0.05, 2.0]])
    points = grid(region, (10, 10))
    err = servo.score(np.stack([points, points]))  # (2, 100)
    best = [points[np.argmin(err[a])] for a in (0, 1)]
    spacing = (region[:, 1] - region[:, 0]) / 9
    for _ in range(rounds):
        boxes = [np.clip(np.stack([b - spacing, b + spacing], 1), region[:, :1], region[:, 1:]) for b in best]
        candidates = np.stack([grid(b, (5, 5)) for b in boxes])  # (2, 25, 2)
        scores = servo.score(candidates)
        best = [candidates[a][np.argmin(scores[a])] for a in (0, 1)]
        spacing = spacing / 2
    w, zeta = np.exp(np.array(best)).T  # (2,) each
    kp, kv = EEF_MASS * w**2, 2 * EEF_MASS * zeta * w
    pos, vel = servo.errors(kp, kv)
    return [{"w": float(w[a]), "zeta": float(zeta[a]), "kp": float(kp[a]), "kv": float(kv[a]),
             "rmse_mm": 1000 * float(pos[a]), "vel_rmse_mm_s": 1000 * float(vel[a])} for a in (0, 1)]


def fit(env: ObstacleAvoidanceEnv, demos: list[dict[str, np.ndarray]]) -> dict:
    """Refit the gains (natural frequency below the Nyquist frequency of the 30 Hz samples); print and return them."""
    servo = ServoFit(env, demos)
    pos, vel = servo.errors(np.array(KP), np.array(KV))
    print(f"current KP {KP} N/m, KV {KV} N s/m: agent_pos RMSE x, y {np.round(1000 * pos, 3)} mm, agent_vel RMSE "
          f"{np.round(1000 * vel, 1)} mm/s")
    w_nyquist = np.pi / CONTROL_DT  # rad/s: 15 Hz, the Nyquist frequency of the 30 Hz recordings
    gains = fit_gains(servo, w_nyquist)
    plane = float(np.hypot(gains[0]["rmse_mm"], gains[1]["rmse_mm"]))
    print(f"fitted (w <= {w_nyquist:.1f} rad/s): " + "; ".join(
        f"{a}: w {g['w']:.1f} rad/s, zeta {g['zeta']:.3f} -> KP {g['kp']:.1f} N/m, KV {g['kv']:.2f} N s/m, RMSE "
        f"{g['rmse_mm']:.3f} mm, velocity RMSE {g['vel_rmse_mm_s']:.0f} mm/s" for a, g in zip("xy", gains, strict=True))
        + f"; agent_pos RMSE in the plane {plane:.3f} mm", flush=True)
    return {"x": gains[0], "y": gains[1], "rmse_mm": plane}


# -- driver -------------------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, metavar="DIR",
                        help="demonstration folder (default: %(default)s)")
    parser.add_argument("--out", type=Path, default=None, metavar="FILE", help="write the results as JSON")
    parser.add_argument("--fit", action="store_true", help="refit the servo gains first and print them")
    args = parser.parse_args()
    demos = load_demos(args.data, keys=KEYS)
    env = ObstacleAvoidanceEnv()
    fitted = fit(env, [d.arrays for d in demos]) if args.fit else None

    start = time.perf_counter()
    rows = [check_demo(env, d.path.name, d.arrays) for d in demos]
    elapsed = time.perf_counter() - start
    for r in rows:
        print(f"{r['demo']}: {'success' if r['success'] else 'FAIL'}{' CONTACT' if r['contact'] else ''}, "
              f"{r['steps']} steps (recorded {r['recorded_steps']}), mode {r['mode']} (recorded "
              f"{r['recorded_mode']}), clearance {r['clearance_mm']:.1f} mm, RMSE {r['rmse_mm']:.2f} mm, "
              f"max {r['max_mm']:.2f} mm")
    n = len(rows)
    rmse = np.array([r["rmse_mm"] for r in rows])
    summary = {
        "demos": n, "successes": sum(r["success"] for r in rows), "contacts": sum(r["contact"] for r in rows),
        "mode_matches": sum(r["mode"] == r["recorded_mode"] for r in rows),
        "same_length": sum(r["steps"] == r["recorded_steps"] for r in rows),
        "rmse_mm_mean": float(rmse.mean()), "rmse_mm_max": float(rmse.max()),
        "rmse_mm_all_steps": float(np.sqrt(np.average(rmse**2, weights=[r["steps"] for r in rows]))),
        "max_error_mm": max(r["max_mm"] for r in rows),
        "min_clearance_mm": min(r["clearance_mm"] for r in rows),
        "eef_radius_mm": 1000 * EEF_RADIUS, "kp": list(KP), "kv": list(KV), "seconds": elapsed,
    }
    print(f"\n{summary['successes']}/{n} succeed, {summary['contacts']} with contact, {summary['mode_matches']}/{n} "
          f"reproduce their recorded mode, {summary['same_length']}/{n} end at the recorded step; agent_pos RMSE "
          f"mean {summary['rmse_mm_mean']:.2f} mm, max {summary['rmse_mm_max']:.2f} mm (all steps pooled "
          f"{summary['rmse_mm_all_steps']:.2f} mm), largest error {summary['max_error_mm']:.2f} mm; smallest "
          f"obstacle clearance {summary['min_clearance_mm']:.1f} mm (EEF radius {summary['eef_radius_mm']:.0f} mm); "
          f"{elapsed:.1f} s")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"summary": summary, "fit": fitted, "demos": rows}, indent=1))


if __name__ == "__main__":
    main()
