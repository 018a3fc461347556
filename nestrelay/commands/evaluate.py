"""`nestrelay evaluate --policies runs/x --episodes 5000 --json`: Table V, response times, robustness.

Writes ``evaluation.json``, the report as Markdown (``evaluation.md``, also printed without ``--json``)
and the plots into ``--out`` (default: ``<policies>/evaluation``)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from nestrelay.config import load_config
from nestrelay.errors import UserError


def add_arguments(parser):
    parser.add_argument("--policies", required=True, help="folder with policy_<relay>.pt checkpoints")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per class (default: config)")
    parser.add_argument("--security-hours", type=float, default=None, help="simulated hours of normal operation")
    parser.add_argument("--no-int8", action="store_true", help="skip the int8 firmware policies")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                        help="CPUs for a local Ray cluster (default: this machine's; 1: no Ray, this process)")
    parser.add_argument("--address", default=None,
                        help="a running Ray cluster for the runs (e.g. auto, ray://host:10001)")
    parser.add_argument("--compare", action="append", default=[], metavar="FILE",
                        help="another run's Table V (diagnose --table --out's table.json, or an evaluation.json): "
                             "its learned relays become a row of the results table (repeatable)")


def run(args):
    from export.common import write_atomic
    from nestrelay.pipeline import (
        compare_rows,
        int8_policies_for,
        policies_folder,
        run_evaluation,
        staged_output,
        write_json,
    )
    from nestrelay.report import markdown
    from trainer.evaluate import CLASSES

    config = load_config(args.config, args.seed)
    policies = policies_folder(args.policies)
    if args.security_hours is not None and not 0 <= args.security_hours < math.inf:
        raise UserError(f"--security-hours must be a finite number >= 0, got {args.security_hours}")
    out = Path(args.out or policies / "evaluation")
    if args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    int8 = None if args.no_int8 else int8_policies_for(policies)   # checked before the plant is built
    compare = compare_rows(config, args.compare, list(CLASSES))
    with staged_output(out) as tmp:
        result = run_evaluation(config, policies, tmp, args.episodes, not args.no_progress, int8,
                                args.security_hours, args.workers, args.address)
        if compare:
            result["compare"] = compare
        md = markdown(result)
        write_json(tmp / "evaluation.json", result)
        write_atomic(tmp / "evaluation.md", md)
    if args.json:
        print(json.dumps({k: result[k] for k in ("failure_rates", "response_time_ms", "robustness", "security")},
                         indent=2))
    else:
        print(md)
    return 0
