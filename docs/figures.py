"""Figures of the simulated tasks for the README: `python docs/figures.py` writes docs/btm.png and docs/rt.png.

Left: the rendered start frame; middle: the end frame of a successful scripted demonstration; right: the
commanded tool-tip paths of 12 scripted demonstrations over the sheet outline, coloured by strategy.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from mpdiff.envs.record import record_episode  # noqa: E402

COLOURS = {"together": "tab:purple", "left_first": "tab:green", "right_first": "tab:blue"}


def rt_figure() -> None:
    """RT: start and end frames of one scripted demonstration, and the rope-tip paths of 12 (top view)."""
    arrays, seed = None, 2
    while arrays is None:  # the first seed from 2 whose demonstration succeeds
        arrays, summary = record_episode("rt", seed=seed, images=True)
        seed += 1
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.2), dpi=110)
    axes[0].imshow(arrays["rgb"][0])
    axes[0].set_title(f"RT start (seed {seed - 1})")
    axes[1].imshow(arrays["rgb"][-1])
    axes[1].set_title(f"end: rope through the eyelet after {summary['steps']} steps")
    for ax in axes[:2]:
        ax.axis("off")
    ax = axes[2]
    colours = {"from_above": "tab:orange", "from_side": "tab:blue"}
    seen = set()
    for seed in range(12):
        demo, info = record_episode("rt", seed=seed)
        if demo is None:
            continue
        tip = demo["rope_tracking_points"][:, :3]
        label = info["strategy"] if info["strategy"] not in seen else None
        seen.add(info["strategy"])
        ax.plot(tip[:, 0], tip[:, 1], color=colours[info["strategy"]], lw=1, label=label)
        centre = demo["eyelet_center_pose"][0]
        ax.scatter(centre[0], centre[1], s=14, color="goldenrod", marker="o")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title("rope-tip paths of 12 scripted demos (o: ring)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(Path(__file__).with_name("rt.png"))


def main() -> None:
    rt_figure()
    arrays, summary = record_episode("btm", seed=3, images=True)
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.2), dpi=110)
    axes[0].imshow(arrays["rgb"][0])
    axes[0].set_title("BTM start (seed 3)")
    axes[1].imshow(arrays["rgb"][-1])
    axes[1].set_title(f"end: markers on targets after {summary['steps']} steps")
    for ax in axes[:2]:
        ax.axis("off")
    ax = axes[2]
    ax.plot([-40, 40, 40, -40, -40], [-30, -30, 30, 30, -30], color="0.6", lw=1, label="sheet at rest")
    seen = set()
    for seed in range(12):
        demo, info = record_episode("btm", seed=seed)
        if demo is None:
            continue
        colour = COLOURS[info["strategy"]]
        label = info["strategy"] if info["strategy"] not in seen else None
        seen.add(info["strategy"])
        for tip in (demo["left_tip"], demo["right_tip"]):
            ax.plot(tip[:, 0], tip[:, 1], color=colour, lw=1, alpha=0.8, label=label)
            label = None
        targets = demo["target_positions"][0].reshape(2, 2)
        ax.scatter(targets[:, 0], targets[:, 1], s=12, color=colour, marker="x")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title("tool-tip paths of 12 scripted demos (x: targets)")
    ax.legend(fontsize=7, loc="lower center")
    fig.tight_layout()
    out = Path(__file__).with_name("btm.png")
    fig.savefig(out)
    print(out)


if __name__ == "__main__":
    main()
