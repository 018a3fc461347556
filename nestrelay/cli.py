"""`nestrelay` command line: parses arguments and dispatches to the commands modules.

Every subcommand accepts --config, --seed, --out and --json. Bad input ends in one line on stderr
naming what was wrong and exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from nestrelay.errors import UserError

# subcommand -> module in nestrelay.commands with `add_arguments(parser)` and `run(args) -> int`
COMMANDS = {
    "demo": "Train, export, build firmware, evaluate, and run the firmware on a virtual CAN bus (product preset).",
    "plant": "Solve one network state of the feeder plant, or draw its one-line diagram with the relay zones.",
    "train": "Nested double-DQN training of the relay policies.",
    "evaluate": "Failure rates, robustness and response times against the baselines.",
    "export": "Quantize policies and export ONNX, int8 ONNX and C tables.",
    "emulate": "Run the relays' int8 firmware and their breakers on a CAN bus; response times over the bus.",
    "diagnose": "The learned relays against their teacher on one relay's cases; one episode traced.",
    "teacher": "The hand-written teacher alone as every relay, on the evaluation's classes.",
    "bench": "Run the benchmarks: bench.json, and the bench section of a report.json beside it.",
    "config": "The merged config a run would use, each key with the file it came from.",
}


class OneLineParser(argparse.ArgumentParser):
    """argparse with its usage errors as the CLI's other errors: one line on stderr, exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None,
                   help="TOML config (default: configs/quick.toml; demo: configs/demo.toml)")
    p.add_argument("--seed", type=int, default=None, help="random seed (overrides the config)")
    p.add_argument("--out", default=None, help="output folder")
    p.add_argument("--json", action="store_true", help="print the result object as JSON on stdout")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="nestrelay", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, help_text in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        _common(p)
        _module(name).add_arguments(p)
    return parser


def _module(name: str):
    return importlib.import_module(f"nestrelay.commands.{name}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its one line; usage errors are status 2
        return int(exc.code or 0)
    from emulator.blas import one_blas_thread  # numpy: not needed to parse (--help stays fast)

    try:
        with one_blas_thread():  # every command: its products are small (emulator/blas.py)
            return int(_module(args.command).run(args) or 0)
    except UserError as exc:
        print(f"nestrelay {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("nestrelay: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:   # the reader of stdout left (e.g. `| head`): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
