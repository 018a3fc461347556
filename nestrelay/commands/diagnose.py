"""`nestrelay diagnose --policies runs/x --relay R2 --class backup`: learners against their teacher.

Runs ``--episodes`` episodes of one relay's cases (``--class``) with the learned policies and with
their teacher (trainer/teacher.py, the config's ``[teacher]`` settings) and prints the
failures of each and the episodes only the learners fail. With ``--trace E --watch R3`` it prints
episode E of the same draw sample by sample instead (trainer/diagnose.py). ``--table`` (without
``--relay``) prints Table V of the learned policies and their int8 firmware alone, on the evaluation's
episodes (``nestrelay evaluate`` without the baselines, robustness and security), and lists their failed
episodes; ``--table --class backup --trace E --watch R3`` traces episode E of that class's draw (the
index the table and evaluation.json list). Episodes are drawn and run with seed 100 + the config's
seed. ``--out`` also writes the result as JSON there (diagnose.json, trace_<E>.json, table.json).
"""

from __future__ import annotations

import json
from pathlib import Path

from nestrelay.config import load_config
from nestrelay.errors import UserError


class _Classes:
    """The evaluation classes as argparse choices, looked up on first use: building the parser (and
    so ``nestrelay --help``) must not import numpy and torch."""

    def _names(self) -> list[str]:
        from trainer.evaluate import CLASSES

        return list(CLASSES)

    def __contains__(self, name) -> bool:
        return name in self._names()

    def __iter__(self):
        return iter(self._names())


def add_arguments(parser):
    parser.add_argument("--policies", required=True, help="folder with policy_<relay>.pt checkpoints")
    parser.add_argument("--relay", default=None, help="the relay whose cases are drawn (its zone, its backups)")
    parser.add_argument("--class", dest="cls", choices=_Classes(), default="local_fault", metavar="CLASS",
                        help="episode class: %(choices)s")
    parser.add_argument("--episodes", type=int, default=300, help="episodes drawn")
    parser.add_argument("--trace", type=int, default=None, metavar="E", help="trace episode E of the draw")
    parser.add_argument("--watch", default=None, help="the relay traced (default: --relay; needed with --table)")
    parser.add_argument("--from", dest="lo", type=int, default=0, help="first sample traced")
    parser.add_argument("--to", dest="hi", type=int, default=100, help="sample after the last one traced")
    parser.add_argument("--table", action="store_true",
                        help="instead: Table V of the learned policies alone (and their int8 firmware, if exported), "
                             "on the evaluation's episodes")
    parser.add_argument("--noise-pu", type=float, default=None, metavar="PU",
                        help="--table: the waveform noise replaced by PU (per unit of full scale) after the plant's "
                             "calibration, as emulate --inject noise=PU does")
    parser.add_argument("--baselines", action="store_true",
                        help="--table: the threshold and inverse-time baselines too (set up as evaluate sets them)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (--table)")


def run(args):
    import torch

    from nestrelay.pipeline import (
        build_setup_or_fail,
        eval_config,
        load_policies,
        nested_config,
        policies_folder,
        write_json,
    )
    from trainer import diagnose
    from trainer.evaluate import CLASSES, CallableBank, RLBank, table_draw
    from trainer.teacher import teacher_policies

    torch.set_num_threads(1)
    config = load_config(args.config, args.seed)
    policies = policies_folder(args.policies)
    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    if args.lo < 0 or args.hi <= args.lo:
        raise UserError(f"--from {args.lo} --to {args.hi}: need 0 <= from < to")
    if args.table == (args.relay is not None):
        raise UserError("give --relay (the learners against their teacher) or --table (Table V), not both")
    if (args.noise_pu is not None or args.baselines) and not (args.table and args.trace is None):
        raise UserError("--noise-pu and --baselines go with --table (without --trace)")
    if args.noise_pu is not None and not 0 <= args.noise_pu < 1:
        raise UserError(f"--noise-pu must be in [0, 1), got {args.noise_pu}")
    plant = build_setup_or_fail(config)
    seed = 100 + int(config.data["nested"]["seed"])
    learned = RLBank(plant, {r: (net, norm) for r, (net, norm, _) in load_policies(policies, plant).items()})
    if args.table and args.trace is None:
        return _table(args, config, plant, learned, policies, seed)
    ecfg = eval_config(config)
    nested_config(config, plant)   # the config's relay names and teacher settings against the section
    teachers = teacher_policies(plant, **plant.teacher.settings())
    try:
        if args.table:
            if args.watch is None:
                raise ValueError("--table --trace needs --watch (the relay traced)")
            scen, _, seed = table_draw(plant, args.cls, args.episodes, seed)
        else:
            scen = diagnose.zone_scenarios(plant, args.relay, CLASSES[args.cls], args.episodes, seed)
        if args.trace is None:
            out = diagnose.versus(plant, {"rl": learned, "teacher": CallableBank(plant, teachers)}, scen, ecfg, seed)
        else:
            watch = args.watch or args.relay
            if watch not in teachers:
                raise ValueError(f"--watch: unknown relay {watch!r} (expected one of {', '.join(teachers)})")
            out = diagnose.trace(plant, learned, teachers[watch], scen, ecfg, seed, args.trace, watch,
                                 args.lo, args.hi)
    except ValueError as exc:
        raise UserError(str(exc).splitlines()[0]) from None
    out = {"config": config.path, "config_sha256": config.sha256, "relay": args.relay, "class": args.cls, **out}
    if args.out:
        name = "diagnose.json" if args.trace is None else f"trace_{args.trace}.json"
        write_json(Path(args.out) / name, out)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(_text(out))
    return 0


def _table(args, config, plant, learned, policies: Path, seed: int) -> int:
    """Table V (``trainer.evaluate.failure_rates``) of rl and rl_int8 (and with ``--baselines`` the
    baselines): the evaluation's episodes (seed 100 + the config's seed + 1000 per class), ``--episodes``
    per class, at the plant's noise or ``--noise-pu``."""
    import dataclasses

    from nestrelay.pipeline import baseline_config, eval_config, int8_policies_for, write_json
    from nestrelay.report import episode_line
    from trainer import evaluate as ev

    ecfg = eval_config(config, args.episodes)
    banks = {"rl": learned}
    int8 = int8_policies_for(policies)
    if int8:
        from nestrelay.export_stage import firmware_bank

        banks["rl_int8"] = firmware_bank(plant, int8)
    if args.baselines:   # set up on the plant as calibrated (evaluate's settings and seeds)
        bcfg = baseline_config(config)
        study = ev.current_study(plant, ecfg.pdf_episodes, int(config.data["nested"]["seed"]) + 7)
        banks["threshold"] = ev.ThresholdBank(plant, *ev.threshold_settings(plant, study, bcfg))
        banks["inverse_time"] = ev.InverseTimeRelays(plant, *ev.inverse_time_settings(plant, bcfg), bcfg)
    if args.noise_pu is not None:   # the measurement chain's noise changed after commissioning
        plant = dataclasses.replace(plant, waveform=dataclasses.replace(plant.waveform, noise_pu=args.noise_pu))
    rates = ev.failure_rates(plant, banks, ecfg, seed, progress=not args.no_progress)
    out = {"config": config.path, "config_sha256": config.sha256, "seed": seed,
           "training_seed": int(config.data["nested"]["seed"]), "episodes_per_class": args.episodes,
           "noise_pu": plant.waveform.noise_pu, "failure_rates": rates}
    if args.out:
        write_json(Path(args.out) / "table.json", out)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    for m in banks:
        print(m, " / ".join(f"{100 * rates[c][m]['rate']:.2f}" for c in rates), "% (local / backup / remote / none)")
        for c in rates:
            print(f"    {c} {rates[c][m]['per_relay']} {rates[c][m]['kinds']}")
            for r in rates[c][m]["listed"]:
                print(f"      {episode_line(r)}")
    return 0


def _text(out: dict) -> str:
    from nestrelay.report import episode_line

    if "samples" in out:
        lines = [f"{out['relay'] or 'Table V'} {out['class']} episode {out['episode']} (seed {out['seed']}), "
                 f"{out['watch']}: "
                 f"fault at {out['fault_step']}, cleared at {out['cleared_step']} by {out['cleared_by']}, "
                 f"trips {out['trip_step']}"]
        lines += [f"{s['n']:4d} act {s['action']:2d} teacher {s['teacher']:2d} i {s['i_pu']} v {s['v_pu']}"
                  f" tail {s['tail']} all {s['actions']}" for s in out["samples"]]
        return "\n".join(lines)
    lines = [f"{out['relay']} {out['class']}: {out['episodes']} episodes (seed {out['seed']}), failed {out['failed']}"]
    lines += [f"  {m}: {k}" for m, k in out["kinds"].items()]
    lines.append(f"failed by rl only: {out['only_rl']}")
    lines += [f"  {episode_line(r)}" for r in out["listed"]]
    return "\n".join(lines)
