"""The `mpdiff` command line (design.md §3). Each subcommand parses, calls one library function, returns a status."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from mpdiff.errors import InputError

POLICY_NAMES = ("mpd", "beso", "dp_t", "dp_c")
PRESET_NAMES = ("paper", "cpu", "tiny")


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as InputError (one line, exit status 2) instead of exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise InputError(f"{self.prog}: {message}")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Shows each option's default unless it is None or False (their help says what happens then)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default not in (None, False, argparse.SUPPRESS) and "default" not in text and action.option_strings:
            text += " (default: %(default)s)"
        return text


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mpdiff", description="Movement Primitive Diffusion and its baselines.",
                     formatter_class=_Formatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    lat = sub.add_parser(
        "latency", formatter_class=_Formatter,
        help="batch-1 inference latency of predict (median and p95) and of ProDMP decoding",
        description="Time `predict` at batch 1 for fresh policies (random weights; latency does not depend on them)"
                    " and ProDMP decoding alone, and print a table with the machine named.",
        epilog="example:\n  mpdiff latency --policy mpd --preset paper --obs-dim 16 --action-dim 4")
    lat.add_argument("--policy", default="mpd", choices=(*POLICY_NAMES, "all"), metavar="NAME",
                     help=f"policy to time: one of {', '.join(POLICY_NAMES)} or all")
    lat.add_argument("--preset", default="paper", choices=(*PRESET_NAMES, "all"), metavar="PRESET",
                     help=f"model profile: one of {', '.join(PRESET_NAMES)} or all")
    lat.add_argument("--obs-dim", type=_positive_int, default=16, metavar="O", help="observation features per step")
    lat.add_argument("--action-dim", type=_positive_int, default=4, metavar="D", help="action DoF")
    lat.add_argument("--calls", type=_positive_int, default=200, metavar="N", help="timed calls (after warm-up)")
    lat.add_argument("--warmup", type=int, default=20, metavar="N", help="untimed calls first")
    lat.add_argument("--dt-out", type=float, default=None, metavar="S",
                     help="also decode/interpolate the chunk every S seconds (e.g. 0.001 for 1 kHz)")
    lat.add_argument("--device", default="cpu", metavar="DEV", help="auto, cpu or cuda")
    lat.add_argument("--threads", type=_positive_int, default=None, metavar="N",
                     help="torch intra-op threads (default: torch's choice, recorded in the output)")
    lat.add_argument("--json", default=None, metavar="FILE", help="also write the rows and machine as JSON")
    tr = sub.add_parser(
        "train", formatter_class=_Formatter, help="train a policy on a folder of demonstrations",
        description="Train a policy on demonstrations (one folder per demonstration, one .npz per key) and write a"
                    " run directory: config.json, normalizer.json, metrics.jsonl, loss.png, checkpoints/{last,best}."
                    " Any further --section.key=value overrides a config field: train.* the loop (e.g."
                    " --train.val_every=200), data.* the dataset description, everything else the policy"
                    " (e.g. --optim.lr=3e-4, --net.d_model=128, --diffusion.num_steps=5).",
        epilog="examples:\n  mpdiff train --data ../shared/data/obstacle_avoidance --task oa --policy mpd --preset tiny"
               " --steps 200 --out runs/oa-mpd\n  mpdiff train --resume runs/oa-mpd")
    tr.add_argument("--data", metavar="DIR", help="folder of demonstration folders")
    tr.add_argument("--task", default=None, metavar="TASK",
                    help="dataset description preset (oa), used when DIR has no dataset.yaml")
    tr.add_argument("--policy", default="mpd", choices=POLICY_NAMES, metavar="NAME",
                    help=f"one of {', '.join(POLICY_NAMES)}")
    tr.add_argument("--preset", default="cpu", choices=PRESET_NAMES, metavar="PRESET",
                    help="model and budget profile: paper (the paper's, for a GPU), cpu (2 cores), tiny (tests)")
    tr.add_argument("--steps", type=_positive_int, default=None, metavar="N",
                    help="optimiser steps (default: the profile's)")
    tr.add_argument("--num-demos", type=_positive_int, default=None, metavar="K",
                    help="use only the first K demonstrations in sorted order (all by default)")
    tr.add_argument("--seed", type=int, default=None, metavar="S", help="seed of split, order, noise and weights "
                    "(default: the profile's, 0)")
    tr.add_argument("--out", default=None, metavar="RUN_DIR", help="run directory (default: runs/<task>-<policy>)")
    tr.add_argument("--resume", default=None, metavar="RUN_DIR",
                    help="continue RUN_DIR from its last checkpoint with its saved config")
    tr.add_argument("--checkpoint-every", type=_positive_int, default=None, metavar="N",
                    help="steps between checkpoints (default: the profile's)")
    tr.add_argument("--device", default="auto", metavar="DEV", help="auto (cuda when present), cpu or cuda")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")

    demos = sub.add_parser(
        "demos", formatter_class=_Formatter, help="record scripted demonstrations of a simulated task",
        description="Run the task's scripted demonstrator (human-like: velocity-limited, delayed, several"
                    " strategies) and write one folder per successful demonstration, one .npz per key, plus a"
                    " dataset.yaml that mpdiff train reads. Failed episodes are retried with a new seed.",
        epilog="example:\n  mpdiff demos --task btm --num 150 --out data/btm --workers 2")
    demos.add_argument("--task", required=True, choices=("btm", "rt"), metavar="TASK", help="task: btm or rt")
    demos.add_argument("--num", type=_positive_int, required=True, metavar="N", help="demonstrations to record")
    demos.add_argument("--out", required=True, metavar="DIR", help="new (or empty) folder for the demonstrations")
    demos.add_argument("--seed", type=int, default=0, metavar="S", help="demonstration i starts from reset seed S + i")
    demos.add_argument("--workers", type=_positive_int, default=1, metavar="K", help="parallel processes")
    demos.add_argument("--images", action="store_true", help="also store 256x256 RGB frames (rgb.npz)")
    demos.add_argument("--no-progress", action="store_true", help="no progress bar")

    info = sub.add_parser(
        "info", formatter_class=_Formatter, help="summarise a folder of demonstrations",
        description="Demonstrations, lengths, keys with shapes, dtypes and ranges, and the number of training"
                    " windows for the given t_obs and t_pred.",
        epilog="example:\n  mpdiff info ../shared/data/obstacle_avoidance --task oa")
    info.add_argument("data", metavar="DIR", help="folder of demonstration folders")
    info.add_argument("--task", default=None, metavar="TASK", help="dataset description preset, if no dataset.yaml")
    info.add_argument("--t-obs", type=_positive_int, default=3, metavar="N", help="observation steps per window")
    info.add_argument("--t-pred", type=_positive_int, default=12, metavar="N", help="predicted steps per window")
    return parser


def _split_overrides(extra: list[str]) -> dict:
    from mpdiff.config import parse_override

    overrides = {}
    for text in extra:
        if not text.startswith("--") or "." not in text.split("=", 1)[0]:
            raise InputError(f"unrecognized argument {text!r} (config overrides look like --section.key=value)")
        key, value = parse_override(text)
        overrides[key] = value
    return overrides


def _cmd_train(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.config import from_dict, to_dict
    from mpdiff.runtime import resolve_device
    from mpdiff.train import RunConfig, resolve_config, train

    overrides = _split_overrides(extra)
    device = resolve_device(args.device)
    if args.resume:
        run_dir = Path(args.resume)
        if args.data or overrides:
            raise InputError("--resume: continues with the run's saved config; drop --data and overrides")
        try:
            saved = json.loads((run_dir / "config.json").read_text())
            saved.pop("mpdiff_run", None)
            cfg = from_dict(RunConfig, saved)
        except FileNotFoundError as e:
            raise InputError(f"{run_dir / 'config.json'}: missing; is {run_dir} a training run?") from e
        except json.JSONDecodeError as e:
            raise InputError(f"{run_dir / 'config.json'}: corrupt ({e})") from e
        demos = None
    else:
        if not args.data:
            raise InputError("--data: required (or --resume RUN_DIR)")
        train_over = {"train.checkpoint_every": args.checkpoint_every} if args.checkpoint_every else {}
        cfg, demos = resolve_config(args.data, args.policy, args.preset, args.task, args.num_demos,
                                    overrides | train_over, steps=args.steps, seed=args.seed)
        run_dir = Path(args.out or f"runs/{args.task or Path(args.data).name}-{args.policy}")
        if (run_dir / "config.json").exists():
            raise InputError(f"--out: {run_dir} already holds a run; use --resume {run_dir} or another --out")
    print(json.dumps({"run_dir": str(run_dir), "device": str(device), **to_dict(cfg)}, indent=1), flush=True)
    result = train(cfg, run_dir, demos=demos, resume=bool(args.resume), device=device,
                   progress=not args.no_progress)
    vals = [r for r in result["records"] if r.get("kind") == "val"]
    summary = f"trained {result['step']} steps -> {run_dir}"
    if vals:
        summary += f"; val loss {vals[-1]['loss']:.4g}, start/end deviation {vals[-1].get('start_dev', 0):.3g}" \
                   f"/{vals[-1].get('end_dev', 0):.3g} (normalised)"
    print(summary)
    return 0


def _cmd_demos(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.envs.record import record_demos

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    summary = record_demos(args.task, args.num, Path(args.out), args.seed, args.workers, args.images,
                           progress=not args.no_progress)
    print(f"{summary['demos']} demonstrations -> {args.out} ({summary['failed_attempts']} failed attempts retried,"
          f" expert success rate {summary['success_rate']:.0%}, mean {summary['mean_steps']:.1f} steps, "
          f"strategies {summary['strategies']})")
    return 0 if not summary["missing"] else 1


def _cmd_info(args: argparse.Namespace, extra: list[str]) -> int:
    from mpdiff.data.info import dataset_summary, format_summary

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    print(format_summary(dataset_summary(Path(args.data), args.task, args.t_obs, args.t_pred)))
    return 0


def _cmd_latency(args: argparse.Namespace, extra: list[str]) -> int:
    import torch

    if extra:
        raise InputError(f"unrecognized arguments: {' '.join(extra)}")
    from mpdiff.eval.latency import format_table, policy_latency, prodmp_latency
    from mpdiff.io import write_json_atomic
    from mpdiff.runtime import machine_info, resolve_device

    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    names = POLICY_NAMES if args.policy == "all" else (args.policy,)
    presets = PRESET_NAMES if args.preset == "all" else (args.preset,)
    rows = [prodmp_latency(calls=args.calls, warmup=args.warmup, device=device),
            prodmp_latency(dense_dt=0.001, calls=args.calls, warmup=args.warmup, device=device)]
    for preset in presets:
        for name in names:
            rows.append(policy_latency(name, preset, args.obs_dim, args.action_dim, calls=args.calls,
                                       warmup=args.warmup, device=device))
            if args.dt_out:
                rows.append(policy_latency(name, preset, args.obs_dim, args.action_dim, calls=args.calls,
                                           warmup=args.warmup, dt_out=args.dt_out, device=device))
            print(format_table(rows[-1:], machine_info(device)).splitlines()[-1], file=sys.stderr, flush=True)
    machine = machine_info(device)
    print(format_table(rows, machine))
    if args.json:
        write_json_atomic(args.json, {"machine": machine, "rows": rows})
    return 0


COMMANDS = {"latency": _cmd_latency, "train": _cmd_train, "info": _cmd_info, "demos": _cmd_demos}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `mpdiff` script: 0 success, 2 bad input or usage (one line on stderr), 1 a bug."""
    parser = _build_parser()
    try:
        args, extra = parser.parse_known_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        return COMMANDS[args.command](args, extra)
    except InputError as e:
        print(f"mpdiff: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
