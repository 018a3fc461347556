"""`nestrelay bench [plant|training|firmware|emulator] [--quick] [--json] [--out DIR]`: benchmarks.

Runs the chosen benchmarks (default: every one that is built) and writes their results to
``DIR/bench.json`` (default ``runs/demo``); where ``DIR`` holds a demo's ``report.json``, its ``bench``
key and ``report.md`` too (a later ``nestrelay demo`` into ``DIR`` includes ``bench.json`` itself).
``--json`` prints ``{"bench": ...}`` on stdout, else one line per benchmark.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

from nestrelay.errors import UserError

BENCHES = ("plant", "training", "firmware", "emulator")
DEFAULT_OUT = Path("runs/demo")


def add_arguments(parser):
    parser.add_argument("which", nargs="*", metavar="BENCH",
                        help=f"which benchmarks ({', '.join(BENCHES)}; default all that are built)")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")


def run(args):
    from nestrelay.pipeline import write_atomic, write_json
    from nestrelay.report import markdown

    unknown = [w for w in args.which if w not in BENCHES]
    if unknown:
        raise UserError(f"unknown benchmark {unknown[0]!r} (expected one of {', '.join(BENCHES)})")
    chosen = args.which or list(BENCHES)
    out = Path(args.out) if args.out else DEFAULT_OUT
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
    write_json(out / "bench.json", result)
    if (out / "report.json").exists():
        report = {**json.loads((out / "report.json").read_text()), "bench": result}
        write_json(out / "report.json", report)
        write_atomic(out / "report.md", markdown(report))
    if args.json:
        print(json.dumps({"bench": result}, indent=2))
    else:
        for name, r in result.items():
            print(f"{name}: {json.dumps(r)}")
        print(f"[bench] {out / 'bench.json'}")
    return 0
