"""Pictures of the tasks: each scripted expert's episode from reset seed 0 (docs/tasks.md).

    OMP_NUM_THREADS=1 python benchmarks/render_tasks.py [--tasks glt ll btm rt] [--out docs/tasks]

One PNG per task, <out>/<task>.png: the camera frame at the start, the middle and the end of the episode, each
titled with its step and the task's phase (GLT) or success, and a fourth panel with the commanded tool-tip paths
(the `*_tip` observations and extras, mm) in 3-D. The expert is built as `benchmarks/experts.py` builds it, with
`np.random.default_rng(seed)`; the episode runs until it terminates, truncates or reaches the task's time limit.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import mpdiff.envs  # noqa: E402, F401  (sets the headless rendering backend before mujoco loads)
from mpdiff.tasks import EXPERT_TASKS, TASKS, Task  # noqa: E402

GLT_PHASES = ("GRASP", "LIFT", "TOUCH", "DONE")  # mpdiff.envs.glt's phase values 0 .. 3


def run_episode(task: Task, seed: int) -> dict:
    """The expert's episode from reset `seed`, rendered at every step.

    Returns a dict with "frames" (K + 1, 256, 256, 3) uint8 (frame 0 after reset, frame k after step k),
    "status" (K + 1,) strings for the titles, "tips" {name: (K + 1, 3) mm}, "success" (bool) and "seed"."""
    env = task.env_class()(render_mode="rgb_array")
    obs, info = env.reset(seed=seed)
    expert = task.expert_class()(env, np.random.default_rng(seed))
    frames, status, tips = [env.render()], [_status(task, obs, info)], [_tips(task, env, obs)]
    for _ in range(task.max_steps):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        frames.append(env.render())
        status.append(_status(task, obs, info))
        tips.append(_tips(task, env, obs))
        if terminated or truncated:
            break
    env.close()
    paths = {name: np.array([t[name] for t in tips]) for name in tips[0]}
    return {"frames": np.array(frames), "status": status, "tips": paths, "success": bool(info["is_success"]),
            "seed": seed}


def _status(task: Task, obs: dict[str, np.ndarray], info: dict) -> str:
    """The title's task state: GLT's phase, otherwise whether the success test holds."""
    success = bool(info.get("is_success", False))
    if task.name == "glt":
        return f"phase {GLT_PHASES[int(obs['phase'][0])]}" + (", success" if success else "")
    return "success" if success else "not (yet) successful"


def _tips(task: Task, env: gym.Env, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """(3,) commanded tool-tip positions, mm, by name: the observation's `*_tip` keys and the task's extras'."""
    tips = {k: np.asarray(v, np.float64).copy() for k, v in obs.items() if k.endswith("_tip")}
    if task.extras is not None:
        tips.update({k: np.asarray(v, np.float64).copy() for k, v in task.extras(env).items() if k.endswith("_tip")})
    return tips


def draw(task: Task, episode: dict, path: Path) -> None:
    """Save the three frames and the tip paths of `episode` (see run_episode) side by side to `path` (PNG)."""
    last = len(episode["frames"]) - 1
    steps = (0, last // 2, last)
    fig = plt.figure(figsize=(17.0, 4.6))
    grid = fig.add_gridspec(1, 4, width_ratios=(1.0, 1.0, 1.0, 1.3))
    for i, k in enumerate(steps):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(episode["frames"][k])
        ax.set_title(f"step {k} of {last}: {episode['status'][k]}", fontsize=10)
        ax.set_axis_off()
    ax = fig.add_subplot(grid[0, 3], projection="3d")
    for name, xyz in episode["tips"].items():
        (line,) = ax.plot(xyz[:, 0], xyz[:, 1], xyz[:, 2], label=name)
        ax.scatter(*xyz[0], color=line.get_color(), marker="o", s=20)
        ax.scatter(*xyz[-1], color=line.get_color(), marker="x", s=30)
    ax.set_xlabel("x (mm)", fontsize=8)
    ax.set_ylabel("y (mm)", fontsize=8)
    ax.set_zlabel("z (mm)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_box_aspect(None, zoom=0.9)  # room for the z label
    # one mm scale on every axis, so the paths keep their shape (and BTM's, in z = 0, no float-noise z axis)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("commanded tool-tip paths (o start, x end)", fontsize=10)
    result = "succeeded" if episode["success"] else "did not succeed"
    fig.suptitle(f"{task.name}: {task.env_id}, scripted expert from reset seed {episode['seed']} "
                 f"({result} in {last} steps)", fontsize=11)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 0.94))
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["glt", "ll"], choices=EXPERT_TASKS, metavar="TASK",
                        help=f"tasks to draw, of {', '.join(EXPERT_TASKS)} (default: glt ll)")
    parser.add_argument("--out", type=Path, default=Path("docs/tasks"), metavar="DIR",
                        help="folder for the PNGs (default: docs/tasks)")
    parser.add_argument("--seed", type=int, default=0, metavar="N", help="reset and expert seed (default: 0)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.tasks:
        task = TASKS[name]
        episode = run_episode(task, args.seed)
        path = args.out / f"{name}.png"
        draw(task, episode, path)
        print(f"{name}: {len(episode['frames']) - 1} steps, success {episode['success']} -> {path} "
              f"({path.stat().st_size / 1000:.0f} kB)")


if __name__ == "__main__":
    main()
