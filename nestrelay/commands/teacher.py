"""`nestrelay teacher --config configs/product.toml --episodes 300`: the teacher alone on Table V's classes.

Runs the hand-written teacher (trainer/teacher.py) as every relay, with the config's ``[teacher]``
settings (as it labels the learners) unless a flag sets one, through the evaluation's four classes and
prints each class's failure rate and failure kinds as JSON. Its reset rule follows the config's tick
unless ``--reset`` names one. A yardstick for what the relay's observation and counter allow, not a
method of the comparison.
"""

from __future__ import annotations

import json
from pathlib import Path

from nestrelay.config import load_config
from nestrelay.errors import UserError

FIRST_SEED = 777       # the classes' episodes are drawn with seeds 777, 778, 779, 780
BATCH = 500            # episodes simulated in lockstep (only speed changes)


class _Values:
    """The values of an enum of trainer.teacher as argparse choices, looked up on first use: building
    the parser (and so ``nestrelay --help``) must not import numpy."""

    def __init__(self, enum_name: str):
        self.enum_name = enum_name

    def _values(self) -> list[str]:
        from trainer import teacher

        return [m.value for m in getattr(teacher, self.enum_name)]

    def __contains__(self, value) -> bool:
        return value in self._values()

    def __iter__(self):
        return iter(self._values())


def add_arguments(parser):
    parser.add_argument("--episodes", type=int, default=300, help="episodes per class")
    parser.add_argument("--reset", choices=_Values("ResetRule"), default=None, metavar="RULE",
                        help="reset rule: %(choices)s (default: flat at tick 1, decline at tick > 1)")
    parser.add_argument("--delta-mult", type=float, default=None, help="arming rise (default: the config's)")
    parser.add_argument("--counters", default=None, help="counter value by tree height, e.g. 1,5,7,9")
    parser.add_argument("--stop-samples", type=int, default=2, help="flat rule: samples without a rise")
    parser.add_argument("--rel", type=float, default=None, help="decline rule: fraction of the earlier current")
    parser.add_argument("--pickup-mult", type=float, default=None,
                        help="pickup over the normal-operation peak current (0: none; default: the config's "
                             "[teacher] keys, for this and the settings below)")
    parser.add_argument("--v-hold-pu", type=float, default=None,
                        help="decline rule: no clearing below this voltage unless it recovers (0: off)")
    parser.add_argument("--arm", choices=_Values("Arm"), default=None, metavar="ARM", help="arming rule: %(choices)s")
    parser.add_argument("--dropout", type=float, default=None, help="pickup's drop-out ratio (1: at the pickup)")


def run(args):
    from nestrelay.pipeline import build_setup_or_fail, write_json
    from trainer.evaluate import CLASSES, CallableBank, EvalConfig, _batched, class_scenarios, kind_counts
    from trainer.failures import episode_failed
    from trainer.teacher import Arm, ResetRule, teacher_policies, teacher_settings

    if args.episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {args.episodes}")
    try:
        counters = tuple(int(v) for v in args.counters.split(",")) if args.counters else None
    except ValueError:
        raise UserError(f"--counters must be integers separated by commas, got {args.counters!r}") from None
    config = load_config(args.config, args.seed)
    plant = build_setup_or_fail(config)
    cli = {"delta_mult": args.delta_mult, "pickup_mult": args.pickup_mult, "rel": args.rel,
           "v_hold_pu": args.v_hold_pu, "arm": args.arm, "dropout": args.dropout, "counters": counters}
    given = {**plant.teacher.settings(), **{k: v for k, v in cli.items() if v is not None}}
    try:
        rule, settings = teacher_settings(plant, ResetRule(args.reset) if args.reset else None, **given)
        bank = CallableBank(plant, teacher_policies(plant, rule, args.stop_samples, **settings))
    except ValueError as exc:
        raise UserError(str(exc).splitlines()[0]) from None
    out = {"config": config.path, "config_sha256": config.sha256, "episodes_per_class": args.episodes,
           "tick": plant.agent.tick, "reset": rule.value, "stop_samples": args.stop_samples,
           **{k: (v.value if isinstance(v, Arm) else v) for k, v in settings.items()}, "classes": {}}
    names = plant.section.names
    for c, (cname, cls) in enumerate(CLASSES.items()):
        seed = FIRST_SEED + c
        scen, _ = class_scenarios(plant, cls, args.episodes, seed)
        res = _batched(plant, bank, scen, EvalConfig(episodes_per_class=args.episodes, batch=BATCH), seed)
        out["classes"][cname] = {"seed": seed, "failure_rate": round(float(episode_failed(res.kinds).mean()), 4),
                                 "kinds": kind_counts(res.kinds, names)}
    if args.out:
        write_json(Path(args.out) / "teacher.json", out)
    print(json.dumps(out, indent=2))
    return 0
