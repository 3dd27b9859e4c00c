"""The `mpdiff` command line (design.md §3). Each subcommand parses, calls one library function, returns a status."""

from __future__ import annotations

import argparse
import sys

from mpdiff.errors import InputError

POLICY_NAMES = ("mpd", "beso", "dp_t", "dp_c")
PRESET_NAMES = ("paper", "cpu", "tiny")


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as InputError (one line, exit status 2) instead of exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise InputError(f"{self.prog}: {message}")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    pass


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
    return parser


def _cmd_latency(args: argparse.Namespace) -> int:
    import torch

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


COMMANDS = {"latency": _cmd_latency}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `mpdiff` script: 0 success, 2 bad input or usage (one line on stderr), 1 a bug."""
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        return COMMANDS[args.command](args)
    except InputError as e:
        print(f"mpdiff: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
