"""`nestrelay bench [plant|firmware|emulator|training|blas] --json`: run benchmarks, print JSON."""

from __future__ import annotations

import importlib
import json

from nestrelay.errors import UserError

BENCHES = ("plant", "training", "firmware", "emulator", "blas")


def add_arguments(parser):
    parser.add_argument("which", nargs="*", metavar="BENCH",
                        help=f"which benchmarks ({', '.join(BENCHES)}; default all that are built)")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")


def run(args):
    unknown = [w for w in args.which if w not in BENCHES]
    if unknown:
        raise UserError(f"unknown benchmark {unknown[0]!r} (expected one of {', '.join(BENCHES)})")
    chosen = args.which or list(BENCHES)
    result = {}
    for name in chosen:
        try:
            mod = importlib.import_module(f"benchmarks.{name}")
        except ModuleNotFoundError as exc:
            if args.which:
                raise UserError(f"benchmark {name!r} is not built yet") from exc
            result[name] = {"skipped": "not built yet"}
            continue
        result[name] = mod.run(quick=args.quick, config=args.config, seed=args.seed)
    print(json.dumps({"bench": result}, indent=2))
    return 0
