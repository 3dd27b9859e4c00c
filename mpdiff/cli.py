"""The `mpdiff` command line (design.md §3). Each subcommand parses, calls one library function, returns a status."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import textwrap
from pathlib import Path

from mpdiff.data.formats import FORMATS, WRITABLE
from mpdiff.errors import InputError
from mpdiff.policies import POLICY_NAMES
from mpdiff.policies import PRESETS as PRESET_NAMES
from mpdiff.runtime import DEFAULT_THREADS
from mpdiff.tasks import EXPERT_TASKS, TASKS

TASK_NAMES = tuple(TASKS)
ALL_POLICIES = (*POLICY_NAMES, "mpd_cm")  # the four policies and the one-step MPD (distilled or consistency-trained)


def _one_of(names: tuple[str, ...]) -> str:
    return ", ".join(names[:-1]) + f" or {names[-1]}" if len(names) > 1 else names[0]


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as InputError (one line, exit status 2) instead of exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        command = self.prog.removeprefix("mpdiff").strip()  # main prints "mpdiff: error: " before it
        raise InputError(f"{command}: {message}" if command else message)


class _Formatter(argparse.HelpFormatter):
    """Wraps description paragraphs to the terminal, keeps indented lines (examples) as written, and shows each
    option's default unless it is None or False (their help says what happens then)."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        blocks = []
        for block in text.split("\n\n"):
            lines = block.splitlines()
            if any(line.startswith("  ") for line in lines):
                blocks.append("\n".join(indent + line for line in lines))
            else:
                blocks.append(textwrap.fill(" ".join(block.split()), width, initial_indent=indent,
                                            subsequent_indent=indent))
        return "\n\n".join(blocks)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if default is not None and default is not False and default is not argparse.SUPPRESS and "default" not in text \
                and action.option_strings:
            text += " (default: %(default)s)"
        return text


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


# Commands that time or serve batch-1 inference on cores of their own: idle OpenMP threads spin a while before they
# sleep, as OpenMP's default, instead of sleeping at once (runtime.set_threads).
SPINNING_COMMANDS = ("latency", "serve")


def _add_threads(parser: argparse.ArgumentParser, command: str = "") -> None:
    spin = command in SPINNING_COMMANDS
    parser.add_argument("--threads", type=_positive_int, default=DEFAULT_THREADS, metavar="N",
                        help="torch threads of this process and the ones it starts. 1 holds up when other jobs share"
                             " the cores; on 2 idle cores 2 trained 1.5x faster, beside one other job 0.8x as fast"
                             " (docs/experiments/threads.md). Recorded beside every timing with the load average" +
                             ("; idle threads spin a while before sleeping (OpenMP's default; the other commands set"
                              " OMP_WAIT_POLICY=PASSIVE: at batch 1 on 2 threads paper MPD took 1.8-2.7x as long), so"
                              " give this command its cores" if spin else ""))


def _add_source(parser: argparse.ArgumentParser, flag: str = "--format") -> None:
    """The options that say how to read a dataset: its format, the roles of its keys, a filter key."""
    parser.add_argument(flag, default=None, choices=FORMATS, metavar="F", dest="format",
                        help=f"the data's format: {_one_of(FORMATS)} (npz: mpdiff's folders of <key>.npz; the"
                             " others as LeRobot v3.0/v2.x, Diffusion Policy zarr, robomimic HDF5 and Minari store"
                             " them). Detected from the layout when omitted")
    parser.add_argument("--map", action="append", default=None, metavar="ROLE=KEY[,KEY]",
                        help="which of the data's keys are the observations (obs=K1,K2: concatenated in this order),"
                             " the actions (action=K) or the cameras (images=CAM); repeat for several roles."
                             " Overrides the description stored in the data, --task's or the format's (LeRobot:"
                             " observation.* and action; zarr: action and the rest; robomimic: obs/* and actions;"
                             " Minari: observations and actions). The initial state is the previous action")
    parser.add_argument("--filter", default=None, metavar="NAME",
                        help="only the demonstrations of this robomimic filter key (mask/NAME, e.g. train) or"
                             " LeRobot split (meta/info.json splits)")


def _add_convert(sub: argparse._SubParsersAction) -> None:
    conv = sub.add_parser(
        "convert", formatter_class=_Formatter, help="convert demonstrations between LeRobot, zarr, robomimic, ...",
        description="Read demonstrations in one format and write them in another: from LeRobot (v3.0 and v2.x:"
                    " parquet frames, mp4 videos), Diffusion Policy's zarr ReplayBuffer (a folder or .zarr.zip),"
                    " robomimic HDF5, Minari or mpdiff's npz folders; to npz, LeRobot v3.0 (H.264 mp4 for cameras)"
                    " or zarr. Every array is kept as it is (camera frames within the video codec's rounding when"
                    " LeRobot is involved). DST must not exist; it appears only once complete. Needs"
                    ' pip install "mpdiff[formats]".',
        epilog="examples:\n  mpdiff convert ../shared/data/obstacle_avoidance oa.zarr.zip --task oa\n"
               "  mpdiff convert pusht_replay.zarr data/pusht --dt 0.1 --map obs=state\n"
               "  mpdiff convert lift_ph.hdf5 data/lift --filter train\n"
               "  mpdiff convert data/btm btm-lerobot --to lerobot")
    conv.add_argument("src", metavar="SRC", help="the dataset to read (a folder or a file)")
    conv.add_argument("dst", metavar="DST", help="the dataset to write (a new path)")
    _add_source(conv, "--from")
    conv.add_argument("--to", default=None, choices=WRITABLE, metavar="F",
                      help=f"format of DST: {_one_of(WRITABLE)} (a DST ending in .zip: a zipped store). Default: zarr"
                           " when DST ends in .zarr or .zarr.zip, else npz")
    conv.add_argument("--task", default=None, choices=TASK_NAMES, metavar="TASK",
                      help=f"the task ({_one_of(TASK_NAMES)}) whose dataset description to use when SRC stores none")
    conv.add_argument("--dt", type=float, default=None, metavar="S",
                      help="control period in seconds, for sources that store none (zarr, Minari) or to override it")
    _add_threads(conv)
    conv.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_latency(sub: argparse._SubParsersAction) -> None:
    lat = sub.add_parser(
        "latency", formatter_class=_Formatter,
        help="batch-1 inference latency of predict (median and p95) and of ProDMP decoding",
        description="Time `predict` at batch 1 for fresh policies (random weights; latency does not depend on them)"
                    " and ProDMP decoding alone, and print a table with the machine named.",
        epilog="example:\n  mpdiff latency --policy mpd --preset paper --obs-dim 16 --action-dim 4")
    lat.add_argument("--policy", default="mpd", choices=(*ALL_POLICIES, "all"), metavar="NAME",
                     help=f"policy to time: one of {', '.join(ALL_POLICIES)} (mpd_cm: the one-step MPD of"
                          " mpdiff distill) or all")
    lat.add_argument("--preset", default="paper", choices=(*PRESET_NAMES, "all"), metavar="PRESET",
                     help=f"model profile: one of {', '.join(PRESET_NAMES)} or all (default paper, unlike train's"
                          " cpu: the sizes whose latency the paper reports)")
    lat.add_argument("--obs-dim", type=_positive_int, default=16, metavar="O", help="observation features per step")
    lat.add_argument("--action-dim", type=_positive_int, default=4, metavar="D", help="action DoF")
    lat.add_argument("--calls", type=_positive_int, default=200, metavar="N", help="timed calls (after warm-up)")
    lat.add_argument("--warmup", type=int, default=20, metavar="N", help="untimed calls first")
    lat.add_argument("--dt-out", type=float, default=None, metavar="S",
                     help="also decode/interpolate the chunk every S seconds (e.g. 0.001 for 1 kHz)")
    lat.add_argument("--device", default="cpu", metavar="DEV",
                     help="auto, cpu or cuda (default cpu, unlike train's auto: the table is the CPU's unless asked)")
    lat.add_argument("--compile", default="off", choices=("off", "on", "both"),
                     help="run the networks through torch.compile's inductor (max-autotune, C++ wrapper, frozen"
                          " weights; needs a C++ compiler): off, on, or both, one row each. Compiling takes 20-100 s"
                          " per policy, timed apart as compile_s in --json (docs/experiments/latency.md)")
    _add_threads(lat, "latency")
    lat.add_argument("--json", default=None, metavar="FILE", help="also write the rows and machine as JSON")


def _add_train(sub: argparse._SubParsersAction) -> None:
    tr = sub.add_parser(
        "train", formatter_class=_Formatter, help="train a policy on a folder of demonstrations",
        description="Train a policy on demonstrations (one folder per demonstration, one .npz per key) and write a"
                    " run directory: config.json, normalizer.json, metrics.jsonl, loss.png, checkpoints/{last,best}."
                    " `best` has the lowest validation loss; with --task and train.eval_every > 0 (the oa cpu profile:"
                    " every 1000 steps) it is instead the checkpoint with the highest selection score in"
                    " train.eval_episodes closed-loop episodes (the success rate; on oa times min(1, mode entropy /"
                    " train.eval_min_entropy)), whose sampling noise is apart from mpdiff eval's."
                    " Any further --section.key=value overrides a config field: train.* the loop (e.g."
                    " --train.val_every=200; --train.precision=bf16 runs the networks' products in bf16 autocast,"
                    " 1.8-2.2x faster for the paper MPD on an AVX512-BF16 CPU), data.* the dataset description,"
                    " everything else the policy"
                    " (e.g. --t_pred=24, --optim.lr=3e-4, --net.d_model=128, --diffusion.num_steps=5).",
        epilog="examples:\n  mpdiff train --data data/btm --task btm --policy mpd --out runs/btm-mpd\n"
               "  mpdiff train --data ../shared/data/obstacle_avoidance --task oa --preset tiny --steps 200\n"
               "  mpdiff train --data pusht.zarr.zip --format zarr --map obs=state --data.dt=0.1\n"
               "  mpdiff train --resume runs/btm-mpd")
    tr.add_argument("--data", metavar="DIR", help="folder of demonstration folders, or a dataset in another format"
                                                  " (--format)")
    _add_source(tr)
    tr.add_argument("--task", default=None, choices=TASK_NAMES, metavar="TASK",
                    help=f"the task ({_one_of(TASK_NAMES)}): its dataset description when DIR has no dataset.yaml,"
                         " its presets (presets/tasks.yaml) and, with train.eval_every > 0, its rollouts")
    tr.add_argument("--policy", default="mpd", choices=ALL_POLICIES, metavar="NAME",
                    help=f"one of {', '.join(POLICY_NAMES)}, or mpd_cm with --consistency.method=training: a one-step "
                         "MPD trained from scratch by consistency training (mpdiff distill makes one from an MPD run)")
    tr.add_argument("--preset", default="cpu", choices=PRESET_NAMES, metavar="PRESET",
                    help="model and budget profile: paper (the paper's, for a GPU), cpu (2 cores), tiny (tests); "
                         "a task may refine it (presets/tasks.yaml: with --task oa, cpu MPD uses its own recipe "
                         "and every cpu policy trains 40000 steps, re-plans after 6 steps and is selected by rollouts)")
    tr.add_argument("--steps", type=_positive_int, default=None, metavar="N",
                    help="optimiser steps (default: the profile's)")
    tr.add_argument("--num-demos", type=_positive_int, default=None, metavar="K",
                    help="use only the first K demonstrations in sorted order (all by default)")
    tr.add_argument("--obs", default="state", choices=("state", "rgb", "rgb+state"),
                    help="what the policy observes: the dataset's state keys, the camera frames (rgb, recorded by"
                         " mpdiff demos --images; each step's frame through a ResNet-18) or both")
    tr.add_argument("--seed", type=int, default=None, metavar="S", help="seed of split, order, noise and weights "
                    "(default: the profile's, 0)")
    tr.add_argument("--out", default=None, metavar="RUN_DIR", help="run directory (default: runs/<task>-<policy>)")
    tr.add_argument("--resume", default=None, metavar="RUN_DIR",
                    help="continue RUN_DIR from its last checkpoint with its saved config")
    tr.add_argument("--checkpoint-every", type=_positive_int, default=None, metavar="N",
                    help="steps between checkpoints (default: the profile's)")
    tr.add_argument("--device", default="auto", metavar="DEV", help="auto (cuda when present), cpu or cuda")
    _add_threads(tr)
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_demos(sub: argparse._SubParsersAction) -> None:
    demos = sub.add_parser(
        "demos", formatter_class=_Formatter, help="record scripted demonstrations of a simulated task",
        description="Run the task's scripted demonstrator (human-like: velocity-limited, delayed, several"
                    " strategies) and write one folder per successful demonstration, one .npz per key, plus a"
                    " dataset.yaml that mpdiff train reads. A failed episode is retried with a new seed (5 tries);"
                    " an index whose tries all fail is replaced by the next unused index, so that the folder holds"
                    " N demonstrations.",
        epilog="example:\n  mpdiff demos --task btm --num 150 --out data/btm --workers 2")
    demos.add_argument("--task", required=True, choices=EXPERT_TASKS, metavar="TASK",
                       help=f"a task with a scripted demonstrator: {_one_of(EXPERT_TASKS)}")
    demos.add_argument("--num", type=_positive_int, required=True, metavar="N", help="demonstrations to record")
    demos.add_argument("--out", required=True, metavar="DIR", help="new (or empty) folder for the demonstrations")
    demos.add_argument("--seed", type=int, default=0, metavar="S", help="demonstration i starts from reset seed S + i")
    demos.add_argument("--workers", type=_positive_int, default=2, metavar="K",
                       help="parallel processes; the demonstrations are the same for any K")
    demos.add_argument("--images", action="store_true", help="also store 256x256 RGB frames (rgb.npz)")
    _add_threads(demos)
    demos.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_info(sub: argparse._SubParsersAction) -> None:
    info = sub.add_parser(
        "info", formatter_class=_Formatter, help="summarise a folder of demonstrations",
        description="Demonstrations, lengths, keys with shapes, dtypes and ranges, and the number of training"
                    " windows for the given t_obs and t_pred.",
        epilog="examples:\n  mpdiff info ../shared/data/obstacle_avoidance --task oa\n"
               "  mpdiff info lift_ph.hdf5 --filter train")
    info.add_argument("data", metavar="DIR", help="folder of demonstration folders, or a dataset in another format"
                                                  " (--format)")
    _add_source(info)
    info.add_argument("--task", default=None, choices=TASK_NAMES, metavar="TASK",
                      help=f"the task ({_one_of(TASK_NAMES)}) whose dataset description to use if DIR has no"
                           " dataset.yaml")
    info.add_argument("--t-obs", type=_positive_int, default=3, metavar="N", help="observation steps per window")
    info.add_argument("--t-pred", type=_positive_int, default=12, metavar="N", help="predicted steps per window")


def _add_eval(sub: argparse._SubParsersAction) -> None:
    ev = sub.add_parser(
        "eval", formatter_class=_Formatter, help="evaluate a trained run in closed loop in a simulated task",
        description="Roll the run's policy out in parallel environment processes: predict a chunk from the last"
                    " t_obs observations and the commanded state, execute t_act actions, re-plan. Episode i resets"
                    " with seed S + i (--reset-seed, default 1000); a crashed or hanging worker is restarted and its"
                    " episode counted as a failure. Writes OUT (the result JSON: success rate with a 95 % Wilson"
                    " interval, every motion metric (docs/guide.md, Evaluation), each also relative to the run's"
                    " training demonstrations, the reset seeds, latency, machine, git commit), OUT.episodes.jsonl,"
                    " OUT.paths.npz and, with --video, mp4 files.",
        epilog="examples:\n  mpdiff eval runs/btm-mpd --task btm --episodes 100 --workers 2\n"
               "  mpdiff eval runs/btm-mpd --task btm --control-hz 50 --video 3")
    ev.add_argument("run", metavar="RUN_DIR", help="training run directory")
    ev.add_argument("--task", required=True, choices=TASK_NAMES, metavar="TASK", help=_one_of(TASK_NAMES))
    ev.add_argument("--episodes", type=_positive_int, default=50, metavar="N", help="episodes (reset seeds S + i)")
    ev.add_argument("--reset-seed", type=int, default=1000, metavar="S",
                    help="episode i resets with seed S + i, recorded in the result. Demonstrations (mpdiff demos"
                         " --seed 0) use 0, 1, ..., and the checkpoint-selection rollouts of mpdiff train use"
                         " 500000 + i, so the default measures on episodes that neither saw")
    ev.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the policy's sampling noise")
    ev.add_argument("--workers", type=_positive_int, default=2, metavar="K",
                    help="environment processes; results are reproducible for the same seed and K")
    ev.add_argument("--t-act", type=_positive_int, default=None, metavar="N",
                    help="actions executed per chunk before re-planning (default: the policy's)")
    ev.add_argument("--sampler-steps", type=_positive_int, default=None, metavar="N",
                    help="denoising steps per chunk instead of the run's (the same weights; MPD and BESO:"
                         " diffusion.num_steps, DP-T and DP-C: ddpm.num_steps, the one-step MPD:"
                         " consistency.sample_steps); recorded in the result as sampler_steps")
    ev.add_argument("--pick", type=_positive_int, default=None, metavar="N",
                    help="the one-step MPD only: sample N draws per chunk in one batched call and execute the"
                         " steadiest (the chunk that moves least when its noise is nudged), instead of the run's"
                         " consistency.pick; recorded in the result as pick")
    ev.add_argument("--control-hz", type=float, default=None, metavar="HZ",
                    help="execute each chunk as setpoints at HZ (a multiple of the control rate, e.g. 50 or 250 on"
                         " the 10 Hz tasks): MPD re-decodes its ProDMP, the others interpolate linearly; adds hr_*"
                         " metrics measured on that stream")
    ev.add_argument("--video", type=int, nargs="?", const=2, default=0, metavar="N",
                    help="render and keep mp4 videos of the first N successes and N failures (N = 2 if omitted)")
    ev.add_argument("--checkpoint", default="best", choices=("best", "last"), metavar="NAME", help="best or last")
    ev.add_argument("--timeout", type=float, default=120.0, metavar="S",
                    help="seconds a worker may take for one chunk before it is restarted")
    ev.add_argument("--out", default=None, metavar="FILE.json", help="result file (default: RUN_DIR/eval/TASK.json)")
    ev.add_argument("--force", action="store_true", help="replace an existing result file (and its videos)")
    ev.add_argument("--device", default="cpu", metavar="DEV",
                    help="auto, cpu or cuda, for the policy (default cpu, unlike train's auto: the result's latency"
                         " is then the CPU's unless asked)")
    _add_threads(ev)
    ev.add_argument("--controller", action="store_true",
                    help="execute through mpdiff.deploy.Controller on a simulated clock: each plan starts at the"
                         " commanded state where it takes over, after the policy call's real duration; late plans"
                         " are counted (late_plans)")
    ev.add_argument("--latency", type=float, default=None, metavar="MS",
                    help="with --controller: let every policy call take MS milliseconds of simulated time instead of"
                         " its real duration, so that the result does not depend on this machine's speed or load"
                         " (0: plans take over at once)")
    ev.add_argument("--ensemble-m", type=float, default=None, metavar="M",
                    help="with --controller: the baselines' overlapping chunks averaged with ACT's temporal"
                         " ensembling, weights exp(-M i), i = 0 the oldest (ACT: 0.01; with --t-act 1 every step"
                         " re-plans, as ACT); MPD's plans are not averaged. Default: each chunk alone")
    ev.add_argument("--coherence", type=_positive_int, default=1, metavar="N",
                    help="draw N chunks per plan in one batched call and execute the one closest to what the"
                         " previous plan meant for the same steps (the backward coherence of Bidirectional"
                         " Decoding, Liu et al. 2025; BID: N 10), so that an episode keeps its way; 1: plain."
                         " Not with --controller")
    ev.add_argument("--coherence-decay", type=float, default=0.5, metavar="B",
                    help="with --coherence: overlap step k weighs B^k in the distance (BID: 0.5)")
    ev.add_argument("--densest", type=_positive_int, default=1, metavar="N",
                    help="draw N chunks per plan in one batched call and execute the densest: the one nearest to"
                         " its N/4-th nearest neighbour among them (mode seeking: a draw between two ways is not"
                         " executed; it trades mode entropy for success, docs/experiments/distillation.md); 1:"
                         " plain. Not with --controller or --coherence")
    ev.add_argument("--latency-calls", type=_positive_int, default=200, metavar="N",
                    help="batch-1 agent.act calls timed for the latency figure")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_eval_demos(sub: argparse._SubParsersAction) -> None:
    ed = sub.add_parser(
        "eval-demos", formatter_class=_Formatter, help="measure a folder of demonstrations with the eval metrics",
        description="The motion metrics of every demonstration in DIR, computed by the same code as for rollouts,"
                    " and their ratio to those of --relative-to (default: DIR itself).",
        epilog="example:\n  mpdiff eval-demos data/btm --task btm --relative-to data/btm-experts")
    ed.add_argument("data", metavar="DIR", help="folder of demonstration folders")
    ed.add_argument("--task", required=True, choices=TASK_NAMES, metavar="TASK", help=_one_of(TASK_NAMES))
    ed.add_argument("--relative-to", default=None, metavar="DIR", help="reference demonstrations (default: DIR)")
    ed.add_argument("--t-act", type=_positive_int, default=None, metavar="N",
                    help="also measure the velocity jump every N steps (to compare with rollouts' chunk joins)")
    ed.add_argument("--control-hz", type=float, default=None, metavar="HZ",
                    help="also measure the linearly interpolated stream at HZ, a whole multiple of the task's control"
                         " rate (hr_* metrics)")
    ed.add_argument("--out", default=None, metavar="FILE.json", help="also write the result as JSON")


def _add_report(sub: argparse._SubParsersAction) -> None:
    rep = sub.add_parser(
        "report", formatter_class=_Formatter, help="HTML report of a run, a folder of runs, a sweep or a bench",
        description="Write DIR/report/index.html and its PNGs. For a run directory (with eval results from mpdiff"
                    " eval) or a folder of them: the results table, motion metrics relative to the demonstrations"
                    " (log scale), tool-tip paths of rollouts over the demonstrations, success over the"
                    " marker-target distance threshold (BTM), modes (OA), loss curves and rollout videos. For a"
                    " sweep or bench folder (runs with sweep.json): Table I (success per task and policy, mean and"
                    " std over seeds, best bold, second underlined, 95 % intervals, for the best and the last"
                    " checkpoint), motion metrics per policy, success over the number of demonstrations and latency,"
                    " also as CSV and Markdown files.",
        epilog="examples:\n  mpdiff report runs/btm-mpd\n  mpdiff report sweeps/small\n"
               "  mpdiff report bench/cpu --out docs/results/cpu")
    rep.add_argument("dir", metavar="RUN_OR_SWEEP_DIR", help="a run directory, a folder of them, a sweep or a bench")
    rep.add_argument("--out", default=None, metavar="DIR", help="report folder (default: DIR/report)")
    rep.add_argument("--readme", default=None, metavar="FILE",
                     help="for a sweep: also write Table I and where MPD wins, ties or loses into FILE, between its"
                          " <!-- results:begin --> and <!-- results:end --> lines")


def _add_quickstart(sub: argparse._SubParsersAction) -> None:
    qs = sub.add_parser(
        "quickstart", formatter_class=_Formatter, help="the main job: demos, training, evaluation and a report",
        description="On a fresh machine, CPU only: record scripted Bimanual Tissue Manipulation demonstrations"
                    " (or use --data), train MPD with the cpu profile, evaluate it in closed loop with the chunks"
                    " executed as setpoints at 5 times the control rate, write the HTML report and print a summary."
                    " Steps already done in OUT are reused, so an interrupted quickstart continues where it"
                    " stopped.",
        epilog="examples:\n  mpdiff quickstart --out quickstart\n"
               "  mpdiff quickstart --task oa --data ../shared/data/obstacle_avoidance --out quickstart-oa")
    qs.add_argument("--out", default="quickstart", metavar="DIR", help="folder for data, run and report")
    qs.add_argument("--task", default="btm", choices=TASK_NAMES, metavar="TASK",
                    help=f"{_one_of(TASK_NAMES)}; one without a scripted demonstrator (oa) needs --data")
    qs.add_argument("--data", default=None, metavar="DIR",
                    help="train on these demonstrations instead of recording --demos of them (with --task oa: the"
                         " authors' 74, ../shared/data/obstacle_avoidance)")
    qs.add_argument("--policy", default="mpd", choices=POLICY_NAMES, metavar="NAME", help="policy to train")
    qs.add_argument("--demos", type=_positive_int, default=100, metavar="N", help="demonstrations to record")
    qs.add_argument("--steps", type=_positive_int, default=None, metavar="N",
                    help="training steps (default: the cpu profile's)")
    qs.add_argument("--preset", default="cpu", choices=PRESET_NAMES, metavar="PRESET", help="model profile")
    qs.add_argument("--episodes", type=_positive_int, default=50, metavar="N", help="evaluation episodes")
    qs.add_argument("--workers", type=_positive_int, default=2, metavar="K", help="parallel processes")
    qs.add_argument("--seed", type=int, default=0, metavar="S", help="seed of demonstrations, training, evaluation")
    qs.add_argument("--device", default="auto", metavar="DEV", help="auto (cuda when present), cpu or cuda")
    qs.add_argument("--control-hz", type=float, default=None, metavar="HZ",
                    help="setpoint rate of the evaluation (default: 5 times the task's control rate)")
    qs.add_argument("--video", type=int, default=2, metavar="N",
                    help="keep up to N success and N failure videos (0: none)")
    _add_threads(qs)
    qs.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    sw = sub.add_parser(
        "sweep", formatter_class=_Formatter, help="a grid of runs: train and evaluate each, restartable",
        description="Expand GRID.yaml (tasks x policies x presets x numbers of demonstrations x seeds, plus dotted"
                    " overrides) into run directories OUT/TASK/POLICY/nDEMOS/seedK, record the scripted"
                    " demonstrations each task needs once (OUT/data/TASK), then train and evaluate every run on"
                    " held-out episodes (reset seeds 5000 + i unless the grid's eval says otherwise). Kill it at"
                    " any moment and start it again: complete runs are kept, an interrupted training resumes from"
                    " its last checkpoint. The grid's keys are documented in `python -c 'import mpdiff.sweep;"
                    " help(mpdiff.sweep)'`.",
        epilog="example grid (small.yaml):\n"
               "  name: small\n  tasks: [oa]\n  policies: [mpd, dp_c]\n  seeds: [0, 1]\n  preset: tiny\n"
               "  overrides: {train.steps: 30, train.eval_every: 0}\n  eval: {episodes: 2}\n"
               "  data: {oa: ../shared/data/obstacle_avoidance}\n\n"
               "examples:\n  mpdiff sweep small.yaml --out sweeps/small\n"
               "  mpdiff sweep small.yaml --backend ray --address auto      # join a running Ray cluster")
    sw.add_argument("grid", metavar="GRID.yaml", help="the grid file")
    sw.add_argument("--out", default=None, metavar="DIR", help="the sweep's folder (default: sweeps/NAME)")
    _add_backend(sw)


def _add_backend(parser: argparse.ArgumentParser) -> None:
    """The options of `sweep` and `bench` that say where and how the runs go."""
    parser.add_argument("--backend", default="local", choices=("local", "ray", "slurm"),
                        help="local: --max-parallel processes on this machine, one per run; ray: one Ray task per run"
                             " (a local instance, or --address); slurm: one array job per run through submitit")
    parser.add_argument("--address", default=None, metavar="ADDR", help="Ray cluster to join (ray backend)")
    parser.add_argument("--max-parallel", type=_positive_int, default=None, metavar="K",
                        help="runs at the same time (default: one per core)")
    parser.add_argument("--threads", type=_positive_int, default=None, metavar="N",
                        help="torch threads per run (default: cores // K, so that parallel runs do not oversubscribe"
                             " the cores)")
    parser.add_argument("--device", default="cpu", metavar="DEV",
                        help="cpu, cuda or cuda:N for every run; with cuda, Ray and SLURM ask one GPU per run")
    parser.add_argument("--slurm", action="append", default=[], metavar="KEY=VALUE",
                        help="a submitit parameter for the slurm backend, e.g. --slurm slurm_partition=gpu"
                             " --slurm timeout_min=600 (repeatable)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_distill(sub: argparse._SubParsersAction) -> None:
    di = sub.add_parser(
        "distill", formatter_class=_Formatter, help="a one-step MPD from a trained MPD run (distillation)",
        description="Distillation of a trained MPD run into a student (policy mpd_cm) that samples a chunk in one"
                    " network call. By default (consistency.method direct) the student's call from sigma_max is"
                    " regressed onto the teacher's whole sampler started from the same noise; with"
                    " --consistency.method=distillation it is consistency distillation: the teacher's probability-flow"
                    " ODE between adjacent noise levels and an EMA target network. Either way the distance is taken"
                    " between the decoded trajectories (consistency.velocity_weight > 0 adds their velocities'). The"
                    " student samples the steadiest of consistency.pick (4) draws per chunk, all in that one call:"
                    " the draw whose chunk moves least when its noise is nudged (mpdiff eval --pick N overrides"
                    " it). The student's run has"
                    " the teacher's data, split, network sizes and checkpoint selection, starts from the teacher's"
                    " weights, and works with mpdiff eval, report, train --resume and mpdiff.load. Further"
                    " --section.key=value overrides: train.* the loop, consistency.* the distillation (method"
                    " direct|distillation; sample_steps: network calls per chunk, for direct at the teacher's first"
                    " levels, each trained onto the teacher's sampler from its own input; for distillation"
                    " num_levels, target_decay, solver euler|heun), any other policy field (e.g. --optim.lr=5e-5;"
                    " --net.n_layers above the teacher's: a deeper student whose extra layers start as the"
                    " identity; below it: a shallower one with the teacher's first layers).",
        epilog="examples:\n  mpdiff distill runs/btm-mpd --out runs/btm-mpd-1step\n"
               "  mpdiff eval runs/btm-mpd-1step --task btm --episodes 100\n"
               "  mpdiff distill runs/btm-mpd --out runs/btm-mpd-1step   # again: resumes it")
    di.add_argument("teacher", metavar="RUN_DIR", help="the teacher: a trained MPD run directory")
    di.add_argument("--out", required=True, metavar="RUN_DIR",
                    help="the student's run directory (resumed when it already holds this distillation)")
    di.add_argument("--checkpoint", default="last", metavar="NAME", help="the teacher's checkpoint (last or best)")
    di.add_argument("--steps", type=_positive_int, default=None, metavar="N",
                    help="optimiser steps of the distillation (default 4000)")
    di.add_argument("--device", default="auto", metavar="DEV", help="auto (cuda when present), cpu or cuda")
    _add_threads(di)
    di.add_argument("--no-progress", action="store_true", help="no progress bar")


def _add_serve(sub: argparse._SubParsersAction) -> None:
    sv = sub.add_parser(
        "serve", formatter_class=_Formatter,
        help="serve a trained agent: observations in, setpoints or plans out (ZeroMQ)",
        description="Serve RUN_DIR's agent on a ZeroMQ socket (msgpack messages; the protocol is in"
                    " mpdiff/serve.py): each client gets a controller that plans in the background and streams"
                    " setpoints that join without a jump (MPD). A client asks for each setpoint"
                    " (mpdiff.deploy.Client) or, for a 1 kHz loop, for the plans, which it decodes itself"
                    " (mpdiff.deploy.PlanClient). Malformed requests get an error reply and a log line; the server"
                    " keeps serving. Needs the serve extra.",
        epilog="examples:\n  mpdiff serve runs/btm-mpd --port 5555\n"
               "  python -c \"from mpdiff.deploy import Client; c = Client('tcp://127.0.0.1:5555'); print(c.stats())\"")
    sv.add_argument("run", metavar="RUN_DIR", help="training run directory")
    sv.add_argument("--port", type=_positive_int, default=5555, metavar="P", help="TCP port")
    sv.add_argument("--host", default="127.0.0.1", metavar="HOST",
                    help="interface to listen on (loopback; 0.0.0.0 opens it to the network)")
    sv.add_argument("--checkpoint", default="best", choices=("best", "last"), help="best or last")
    sv.add_argument("--rate-hz", type=float, default=1000.0, metavar="HZ", help="the controller's setpoint rate")
    sv.add_argument("--ensemble-m", type=float, default=None, metavar="M",
                    help="the baselines: average overlapping chunks with ACT's temporal ensembling, weights exp(-M i)"
                         " (ACT: 0.01); default: linear interpolation through each chunk")
    sv.add_argument("--device", default="cpu", metavar="DEV", help="cpu or cuda")
    sv.add_argument("--compile", action="store_true",
                    help="run the network through torch.compile's inductor: about 2x faster plans at batch 1 on a"
                         " CPU, compiled (20-100 s, needs a C++ compiler) before serving")
    _add_threads(sv, "serve")


def _add_bench(sub: argparse._SubParsersAction) -> None:
    from mpdiff.bench import DATA_EFFICIENCY_DEMOS, PAPER_TASKS, PROFILES

    be = sub.add_parser(
        "bench", formatter_class=_Formatter, help="the paper's experiments: Table I, data efficiency, latency",
        description="The paper's protocol as two sweeps and their report in OUT (default bench/PROFILE): every task"
                    " and policy on the paper's number of demonstrations (GLT 90, RT 200, BTM 150, LL 135, OA its"
                    f" 74) and BTM and RT at {', '.join(map(str, DATA_EFFICIENCY_DEMOS))} demonstrations. Each run"
                    " chooses its best checkpoint by closed-loop success during training and is evaluated on 100"
                    " episodes on reset seeds that training and selection never saw, for the best and the last"
                    " checkpoint, with its batch-1 latency. Restartable at any moment; run it again with more"
                    " --seeds or --policies to add runs to the same folder.",
        epilog="examples:\n  mpdiff bench --profile cpu --seeds 1 --data oa=../shared/data/obstacle_avoidance\n"
               "  mpdiff bench --profile cpu --policies mpd dp_c --seeds 3     # more seeds for two policies\n"
               "  mpdiff bench --profile paper --backend ray --device cuda      # one GPU per run on a Ray cluster\n"
               "  mpdiff report bench/cpu                                      # the report again")
    be.add_argument("--profile", default="cpu", choices=tuple(PROFILES),
                    help="cpu: 5000 training steps (OA 40000), sized for 2 cores; paper: the authors' sizes, for"
                         " GPUs; tiny: a smoke test of the pipeline (3 demonstrations, 20 steps, 1 episode)")
    be.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS), metavar="TASK",
                    help=f"tasks (default: {' '.join(PAPER_TASKS)})")
    be.add_argument("--policies", nargs="+", default=None, metavar="POLICY", help="policies (default: all four)")
    be.add_argument("--seeds", type=_positive_int, default=3, metavar="K", help="training seeds 0 .. K-1")
    be.add_argument("--data", action="append", default=[], metavar="TASK=DIR",
                    help="demonstrations of a task without a scripted demonstrator (oa; default $MPDIFF_OA_DATA)")
    be.add_argument("--data-efficiency", nargs="*", default=["btm", "rt"], metavar="TASK",
                    help="tasks of the data-efficiency sweep (default: btm rt; none: skip it)")
    be.add_argument("--out", default=None, metavar="DIR", help="the bench's folder (default: bench/PROFILE)")
    _add_backend(be)


def _version() -> str:
    from mpdiff import __version__

    return __version__


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="mpdiff", formatter_class=_Formatter,
        description="Movement Primitive Diffusion (MPD) and its baselines (BESO, DP-T, DP-C): record or bring"
                    " demonstrations, train a policy, evaluate it in closed loop in a simulated task, and report."
                    " New here? `mpdiff quickstart` runs the whole path on a CPU in a few minutes.",
        epilog="examples:\n"
               "  mpdiff quickstart                                   # demos, training, evaluation, report\n"
               "  mpdiff demos --task btm --num 150 --out data/btm\n"
               "  mpdiff train --data data/btm --task btm --policy mpd --out runs/btm-mpd\n"
               "  mpdiff eval runs/btm-mpd --task btm --episodes 100\n"
               "  mpdiff report runs/btm-mpd\n"
               "  mpdiff COMMAND --help                               # every option of a command")
    parser.add_argument("--version", action="version", version=f"mpdiff {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    _add_latency(sub)
    _add_train(sub)
    _add_demos(sub)
    _add_info(sub)
    _add_convert(sub)
    _add_eval(sub)
    _add_eval_demos(sub)
    _add_report(sub)
    _add_quickstart(sub)
    _add_sweep(sub)
    _add_bench(sub)
    _add_serve(sub)
    _add_distill(sub)
    return parser


def _split_overrides(extra: list[str]) -> dict:
    from mpdiff.config import parse_override

    overrides = {}
    for text in extra:
        if not text.startswith("--") or "=" not in text:
            raise InputError(f"unrecognized argument {text!r} (config overrides look like --key=value or "
                             "--section.key=value)")
        key, value = parse_override(text)
        overrides[key] = value
    return overrides


def _train_run_dir(args: argparse.Namespace) -> Path:
    return Path(args.resume or args.out or f"runs/{args.task or Path(args.data).name}-{args.policy}")


def _cmd_train(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.config import to_dict
    from mpdiff.data.formats import parse_map
    from mpdiff.runtime import resolve_device
    from mpdiff.train import load_run_config, resolve_config, train

    overrides = _split_overrides(extra)
    device = resolve_device(args.device)
    if args.resume:
        run_dir = _train_run_dir(args)
        if args.data or overrides or args.format or args.map or args.filter:
            raise InputError("--resume: continues with the run's saved config; drop --data, its options and overrides")
        cfg, demos = load_run_config(run_dir), None
    else:
        if not args.data:
            raise InputError("--data: required (or --resume RUN_DIR)")
        train_over = {"train.checkpoint_every": args.checkpoint_every} if args.checkpoint_every else {}
        cfg, demos = resolve_config(args.data, args.policy, args.preset, args.task, args.num_demos,
                                    overrides | train_over, steps=args.steps, seed=args.seed, obs=args.obs,
                                    data_format=args.format, mapping=parse_map(args.map), data_filter=args.filter)
        run_dir = _train_run_dir(args)
        if (run_dir / "config.json").exists():
            raise InputError(f"--out: {run_dir} already holds a run; use --resume {run_dir} or another --out")
    print(json.dumps({"run_dir": str(run_dir), "device": str(device), **to_dict(cfg)}, indent=1), flush=True)
    from mpdiff.eval.select import selection_hook

    result = train(cfg, run_dir, demos=demos, resume=bool(args.resume), device=device, eval_hook=selection_hook(cfg),
                   progress=not args.no_progress)
    vals = [r for r in result["records"] if r.get("kind") == "val"]
    summary = f"trained {result['step']} steps -> {run_dir}"
    if vals:
        summary += f"; val loss {vals[-1]['loss']:.4g}, start/end deviation {vals[-1].get('start_dev', 0):.3g}" \
                   f"/{vals[-1].get('end_dev', 0):.3g} (normalised)"
    evals = [r for r in result["records"] if r.get("kind") == "eval"]
    if evals:
        chosen = next((r for r in evals if r["step"] == result["best"]["step"]), evals[-1])
        modes = f", mode entropy {chosen['mode_entropy']:.2f}" if "mode_entropy" in chosen else ""
        summary += f"; best = step {chosen['step']}, {chosen['successes']}/{chosen['episodes']} successes{modes} in " \
                   "the selection rollouts"
    print(summary)
    return 0


def _cmd_demos(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.envs.record import MAX_ATTEMPTS, record_demos

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    summary = record_demos(args.task, args.num, Path(args.out), args.seed, args.workers, args.images,
                           progress=not args.no_progress)
    print(f"{summary['demos']} demonstrations -> {args.out} ({summary['failed_attempts']} failed attempts retried,"
          f" expert success rate {summary['success_rate']:.0%}, mean {summary['mean_steps']:.1f} steps, "
          f"strategies {summary['strategies']})")
    if summary["replaced"]:
        print(f"replaced indices whose {MAX_ATTEMPTS} attempts all failed (index: replacement): {summary['replaced']}")
    if summary["missing"]:
        print(f"{args.out}: the expert gave no demonstration for indices {summary['missing']}", file=sys.stderr)
    return 0 if not summary["missing"] else 1


def _cmd_info(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.data.formats import parse_map
    from mpdiff.data.info import dataset_summary, format_summary

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    print(format_summary(dataset_summary(Path(args.data), args.task, args.t_obs, args.t_pred, args.format,
                                         parse_map(args.map), args.filter)))
    return 0


def _cmd_convert(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.data.formats import convert, default_target, parse_map

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    to = args.to or default_target(args.dst)
    data = convert(args.src, args.dst, args.format, to, parse_map(args.map), task=args.task, mask=args.filter,
                   dt=args.dt, progress=not args.no_progress)
    d = data.description
    steps = sum(len(demo) for demo in data.demos)
    print(f"{len(data.demos)} demonstrations, {steps} steps: {args.src} ({data.format}) -> {args.dst} ({to})")
    if d.get("obs_keys") or d.get("image_keys"):
        print(f"description: dt {d.get('dt', 0.1):.4g} s, observations {', '.join(d.get('obs_keys') or []) or '-'},"
              f" actions {d.get('action_key')}, cameras {', '.join(d.get('image_keys') or []) or '-'}"
              + ("" if to != "lerobot" else " (as named in the source; LeRobot names in DST/meta/mpdiff.yaml)"))
    for note in data.notes:
        print(f"note: {note}")
    return 0


def _cmd_latency(args: argparse.Namespace, extra: list[str]) -> int:

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    from mpdiff.eval.latency import format_table, policy_latency, prodmp_latency
    from mpdiff.io import write_json_atomic
    from mpdiff.runtime import machine_info, resolve_device

    device = resolve_device(args.device)
    names = ALL_POLICIES if args.policy == "all" else (args.policy,)
    presets = PRESET_NAMES if args.preset == "all" else (args.preset,)
    rows = [prodmp_latency(calls=args.calls, warmup=args.warmup, device=device),
            prodmp_latency(dense_dt=0.001, calls=args.calls, warmup=args.warmup, device=device)]
    compiles = {"off": (False,), "on": (True,), "both": (False, True)}[args.compile]
    for preset in presets:
        for name in names:
            for compile in compiles:
                for dt_out in (None, args.dt_out) if args.dt_out else (None,):
                    row = policy_latency(name, preset, args.obs_dim, args.action_dim, calls=args.calls,
                                         warmup=args.warmup, dt_out=dt_out, device=device, compile=compile)
                    if compile and not row["compiled"] and args.compile == "both":
                        continue  # a U-Net stays eager (nets/compiled.py): its row is there already
                    rows.append(row)
                    print(format_table(rows[-1:], machine_info(device)).splitlines()[-1], file=sys.stderr,
                          flush=True)
    machine = machine_info(device)
    print(format_table(rows, machine))
    if args.json:
        write_json_atomic(args.json, {"machine": machine, "rows": rows})
    return 0


def _cmd_eval(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.eval.evaluate import evaluate, format_result
    from mpdiff.eval.rollout import RolloutConfig
    from mpdiff.runtime import resolve_device

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    cfg = RolloutConfig(task=args.task, episodes=args.episodes, seed=args.seed, reset_seed=args.reset_seed,
                        workers=args.workers, t_act=args.t_act, control_hz=args.control_hz, videos=args.video,
                        timeout_s=args.timeout, controller=args.controller,
                        latency_s=None if args.latency is None else args.latency / 1000, ensemble_m=args.ensemble_m,
                        coherence=args.coherence, coherence_decay=args.coherence_decay,
                        densest=args.densest)
    result = evaluate(args.run, cfg, args.out, checkpoint=args.checkpoint, device=resolve_device(args.device),
                      progress=not args.no_progress, force=args.force, latency_calls=args.latency_calls,
                      sampler_steps=args.sampler_steps, pick=args.pick)
    print(format_result(result))
    print(f"result -> {args.out or Path(args.run) / 'eval' / f'{args.task}.json'}")
    return 0


def _cmd_eval_demos(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.eval.evaluate import evaluate_demos
    from mpdiff.io import write_json_atomic

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    result = evaluate_demos(args.data, args.task, args.relative_to, t_act=args.t_act, control_hz=args.control_hz)
    print(f"{result['demos']} demonstrations in {args.data}, relative to {result['reference']}:")
    print(f"  {'metric':<28} {'value':>10} {'ratio':>7}")
    for k, v in result["metrics"].items():
        ratio = result["relative_to_reference"].get(k)
        print(f"  {k:<28} {v:>10.4g} " + (f"{ratio:>7.4g}" if ratio is not None else f"{'-':>7}"))
    if args.out:
        write_json_atomic(args.out, result)
    return 0


def _cmd_report(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.eval.report import write_report
    from mpdiff.eval.sweep_report import is_sweep, write_sweep_report

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    root, out = Path(args.dir), Path(args.out) if args.out else None
    if root.is_dir() and is_sweep(root):
        page = write_sweep_report(root, out, args.readme)
    elif args.readme:
        raise InputError(f"--readme: {root} is not a sweep (no RUN/sweep.json below it)")
    else:
        page = write_report(root, out)
    print(f"report -> {page}")
    return 0


def _cmd_sweep(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.sweep import sweep

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    slurm = _slurm_params(args.slurm)
    records = sweep(args.grid, args.out, backend=args.backend, address=args.address, max_parallel=args.max_parallel,
                    threads=args.threads, slurm=slurm, device=args.device, progress=not args.no_progress)
    failed = [r for r in records if "error" in r]
    print(f"{len(records) - len(failed)} runs complete" + (f", {len(failed)} failed (started again on a restart)"
                                                           if failed else ""))
    return 1 if failed else 0


def _slurm_params(texts: list[str]) -> dict:
    from mpdiff.config import parse_override

    slurm = {}
    for text in texts:
        if "=" not in text:
            raise InputError(f"--slurm: expected KEY=VALUE, got {text!r}")
        key, value = parse_override("--" + text)
        slurm[key] = value
    return slurm


def _cmd_bench(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.bench import bench

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    data = {}
    for text in args.data:
        task, sep, folder = text.partition("=")
        if not sep or not task or not folder:
            raise InputError(f"--data: expected TASK=DIR, got {text!r}")
        data[task] = folder
    page = bench(args.out or Path("bench") / args.profile, args.profile, tasks=args.tasks, policies=args.policies,
                 seeds=args.seeds, data=data, data_efficiency=args.data_efficiency, backend=args.backend,
                 address=args.address, max_parallel=args.max_parallel, threads=args.threads, device=args.device,
                 slurm=_slurm_params(args.slurm), progress=not args.no_progress)
    print(f"report -> {page}")
    return 0


def _cmd_distill(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.distill import distill_config, initialise_from_teacher
    from mpdiff.eval.select import selection_hook
    from mpdiff.runtime import resolve_device
    from mpdiff.train import load_run_config, train

    device = resolve_device(args.device)
    cfg = distill_config(args.teacher, checkpoint=args.checkpoint, steps=args.steps,
                         overrides=_split_overrides(extra))
    run_dir = Path(args.out)
    resume = (run_dir / "checkpoints" / "last").is_dir()
    if resume:
        saved = load_run_config(run_dir)
        if saved.policy.get("consistency", {}).get("teacher") != cfg.policy["consistency"]["teacher"]:
            raise InputError(f"--out: {run_dir} holds another run; choose another --out")
        cfg = saved if args.steps is None else dataclasses.replace(
            saved, train=dataclasses.replace(saved.train, steps=args.steps))
    elif (run_dir / "config.json").exists():
        raise InputError(f"--out: {run_dir} holds a run without checkpoints; remove it or choose another --out")
    print(f"distilling {cfg.policy['consistency']['teacher']} -> {run_dir}" + (" (resumed)" if resume else ""),
          flush=True)
    result = train(cfg, run_dir, resume=resume, device=device, eval_hook=selection_hook(cfg),
                   progress=not args.no_progress, initialise=None if resume else initialise_from_teacher)
    print(f"distilled {result['step']} steps -> {run_dir}; best = step {result['best']['step']}")
    return 0


def _cmd_serve(args: argparse.Namespace, extra: list[str]) -> int:
    import logging
    import signal

    from mpdiff.agent import load
    from mpdiff.runtime import resolve_device
    from mpdiff.serve import Server

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    agent = load(args.run, checkpoint=args.checkpoint, device=resolve_device(args.device), compile=args.compile)
    if args.compile:
        print("compiling the network (20-100 s) ...", flush=True)
        agent.warm_up()
    server = Server(agent, f"tcp://{args.host}:{args.port}", rate_hz=args.rate_hz, ensemble_m=args.ensemble_m)
    print(f"serving {args.run} ({agent.policy.config.__class__.__name__}) on {server.address}; Ctrl-C stops",
          flush=True)
    for sig in (signal.SIGINT, signal.SIGTERM):  # stop between requests, not inside one
        signal.signal(sig, lambda *_: server.close())
    server.serve_forever()
    print(f"stopped; {server.errors} malformed requests answered with an error")
    return 0


def _cmd_quickstart(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.quickstart import quickstart

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    return quickstart(Path(args.out), task=args.task, policy=args.policy, demos=args.demos, steps=args.steps,
                      preset=args.preset, episodes=args.episodes, workers=args.workers, seed=args.seed,
                      device=args.device, control_hz=args.control_hz, videos=args.video, data=args.data,
                      progress=not args.no_progress)


COMMANDS = {"latency": _cmd_latency, "train": _cmd_train, "info": _cmd_info, "convert": _cmd_convert,
            "demos": _cmd_demos, "eval": _cmd_eval, "eval-demos": _cmd_eval_demos, "report": _cmd_report,
            "quickstart": _cmd_quickstart, "sweep": _cmd_sweep, "bench": _cmd_bench, "serve": _cmd_serve,
            "distill": _cmd_distill}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `mpdiff` script: 0 success, 2 bad input or usage (one line on stderr), 1 a bug,
    130 interrupted (Ctrl-C or SIGTERM; one line on stderr)."""
    parser = _build_parser()
    args = None
    try:
        args, extra = parser.parse_known_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        if getattr(args, "threads", None) is not None:  # before torch loads: its OpenMP reads these once
            from mpdiff.runtime import set_threads

            set_threads(args.threads, spin=args.command in SPINNING_COMMANDS)
        return COMMANDS[args.command](args, extra)
    except SystemExit as e:  # --help and --version
        return e.code if isinstance(e.code, int) else 0
    except InputError as e:
        print(f"mpdiff: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C, or `kill` of a sweep (its SIGTERM handler raises this)
        print(f"mpdiff: interrupted{_how_to_go_on(args)}", file=sys.stderr)
        return 130


def _how_to_go_on(args: argparse.Namespace | None) -> str:
    """What carries an interrupted command on, for its one-line message."""
    command = getattr(args, "command", None)
    if command == "train" and (args.resume or args.out or args.data):
        return f"; `mpdiff train --resume {_train_run_dir(args)}` goes on from its last checkpoint"
    if command in ("sweep", "bench", "distill"):
        return "; the same command goes on from the last checkpoints"
    return ""


if __name__ == "__main__":
    sys.exit(main())
