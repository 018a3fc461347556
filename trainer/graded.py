"""A hand-written graded counter policy in the RL relay's own observation and action space.

Not a method of the comparison: a yardstick for what the observation (docs/relay_agent.md section 3)
and the 11-action counter (section 4) allow, written as a protection engineer would grade
definite-time relays, with the counter as the timer:

* a relay arms its counter when its largest phase current rises by more than ``delta`` (pu) from one
  sample to the next (relays of height 3 and more wait for three rising samples in a row), or, with
  ``Arm.WINDOW``, by more than ``delta`` over its history (a high-impedance fault's slow rise through
  the pickup), or, with ``Arm.LEVEL``, whenever the current is above the pickup, as an overcurrent
  element's pickup does (an idle relay sees a standing fault current and re-arms); ``Arm.LEVEL_UPSTREAM``
  so only upstream of the leaves, which keep ``Arm.WINDOW`` (a level-armed leaf arms as load growth
  carries its current past the pickup and false-trips under load growth: docs/experiments.md);
* the counter value grows with the relay's height in the relay tree (``counters[h]``), so a
  downstream relay trips first;
* an armed relay resets when the current says its downstream relay has cleared the fault, by one of
  two rules (``ResetRule``):

  - ``FLAT``: the current has stopped rising for ``stop_samples`` samples (1-3). For the one-sample
    tick: the counter is too short to wait for anything slower. Its weakness: the
    one-cycle DFT also pauses for 2-3 samples while a persistent fault's magnitude rises.
  - ``DECLINE``: the largest phase current is falling and has fallen below ``rel`` times its value
    ``m - 1`` samples back, less ``delta``. A clearing shows as that decline once the fault samples
    leave the DFT window, at most one cycle after inception; the counters must outlast it, which
    takes ``tick > 1`` (counters 1 / 5 / 7 / 9 by height at tick 4: 4, 20, 28 and 36 samples).
    With ``v_hold_pu`` (0: off, the default) the decline counts only where the relay's voltage is
    not held down: a falling current under a depressed, flat voltage is the DFT's swing on the fault's
    decaying DC offset (up to ~15% in three samples), not a clearing, which recovers the voltage.
    The ``[nested] guide_*`` keys choose these settings for training (docs/experiments.md has what
    each measured).

``delta`` per relay is ``delta_mult`` times the 99.9th percentile of the per-sample change of the
current magnitudes in normal operation (noise and ADC quantization).

With ``pickup_mult`` (the DECLINE rule's default 1.5; 0: off, the FLAT rule's default) the relay
has a pickup, as an overcurrent element does: ``pickup_mult`` times the largest phase current seen
in normal operation (``normal_peak_pu``). It arms only above the pickup and resets (drops out) when
the current is at or below ``dropout`` times it (the drop-out ratio; 1, the default: at the pickup;
an overcurrent element's 0.95 keeps a fault whose current hovers at the pickup from chattering).
``pickup_mult_relay`` ({relay: multiplier}, default none) sets it per relay over ``pickup_mult``: an
upstream relay's pickup can sit closer to its load than a leaf's, whose robustness to load growth the
evaluation sweeps.
A policy that learns from this one then never needs to tell a noise-level rise from a fault's
start, a distinction finer than its int8 input grid (docs/relay_agent.md section 3a), and a counter
armed in normal operation is reset instead of running out. Run it through the evaluation classes
with ``python -m trainer.graded --config configs/product.toml --episodes 300``; the rule follows the
config's tick unless ``--reset`` names one.
"""

from __future__ import annotations

import argparse
import enum
import json
from collections.abc import Callable

import numpy as np

from emulator.plant.scenarios import EvalClass
from trainer.frontend import N_CHANNELS
from trainer.plant import Plant
from trainer.relay_rules import voltage_released
from trainer.sim import FeederSim


class ResetRule(enum.Enum):
    FLAT = "flat"          # the rise stopped for stop_samples samples (tick 1)
    DECLINE = "decline"    # the current fell below rel times its value m - 1 samples back (tick > 1)


class Arm(enum.Enum):
    STEP = "step"          # the current rose by more than delta in the latest sample(s)
    WINDOW = "window"      # ... or by more than delta over the history (a slow high-impedance rise)
    WINDOW_UPSTREAM = "window_upstream"   # WINDOW for relays with downstream relays, STEP for leaves
    LEVEL = "level"        # above the pickup, whatever the rise (an overcurrent element's pickup; needs one)
    LEVEL_UPSTREAM = "level_upstream"     # LEVEL for relays with downstream relays, WINDOW for leaves


# each rule's settings where the config gives none (the counters and the arming rise: [teacher])
DEFAULTS = {
    ResetRule.FLAT: {"pickup_mult": 0.0, "pickup_mult_relay": {}, "rel": 0.9, "v_hold_pu": 0.0, "v_rise_pu": 0.02,
                     "arm": Arm.STEP, "dropout": 1.0},
    ResetRule.DECLINE: {"pickup_mult": 1.5, "pickup_mult_relay": {}, "rel": 0.9, "v_hold_pu": 0.0, "v_rise_pu": 0.02,
                        "arm": Arm.STEP, "dropout": 1.0},
}


def rule_for_tick(tick: int) -> ResetRule:
    """The reset rule a counter unit of ``tick`` samples allows: FLAT at 1, DECLINE above."""
    return ResetRule.FLAT if tick == 1 else ResetRule.DECLINE


def normal_currents_pu(plant: Plant, episodes: int | None = None) -> np.ndarray:
    """(T, B, R, 3) phase current magnitudes (pu) of the no-fault episodes of ``plant.normal`` (its
    episode count unless ``episodes`` is given)."""
    run = plant.normal
    rng = np.random.default_rng(run.seed)
    sim = FeederSim(plant, run.samples, rng)
    sim.reset(plant.sampler.sample(rng, run.episodes if episodes is None else episodes, cls=EvalClass.NO_FAULT))
    mags = []
    for _ in range(run.samples):
        sim.step()
        mags.append(sim.mag[:, :, :3].copy())             # (B, R, 3)
    return np.stack(mags)


def noise_delta_pu(currents: np.ndarray, mult: float) -> np.ndarray:
    """(R,) ``mult`` times the 99.9th percentile of |i(n) - i(n-1)| (pu) over ``normal_currents_pu``."""
    d = np.abs(np.diff(currents, axis=0))                 # (T - 1, B, R, 3)
    out = np.empty(currents.shape[2])
    for r in range(len(out)):
        v = d[:, :, r][d[:, :, r] > 0]                    # absent phases are exactly 0
        out[r] = np.percentile(v, 99.9) if len(v) else 0.0
    return mult * out


def normal_peak_pu(currents: np.ndarray, skip: int) -> np.ndarray:
    """(R,) the largest phase current magnitude (pu) of each relay over ``normal_currents_pu`` (the
    no-fault episodes span the scenario's load range), past the first ``skip`` samples (the DFT's
    first cycle)."""
    return currents[skip:].max(axis=(0, 1, 3))


def graded_policy(height: int, delta_pu: float, counters: tuple[int, ...], rule: ResetRule, *,
                  stop_samples: int = 2, rel: float = 0.9, history: int = 4,
                  counter_max: int = 9, pickup_pu: float | None = None, v_hold_pu: float = 0.0,
                  v_rise_pu: float = 0.02, arm: Arm = Arm.STEP, dropout: float = 1.0) -> Callable:
    """obs (B, 6 history + 2) float32 -> actions (B,) of one relay (``pickup_pu``: None, no pickup).

    ``v_hold_pu`` (DECLINE rule; 0: off): a falling current is not taken for a clearing while the
    relay's lowest phase voltage is below ``v_hold_pu`` and no phase voltage has risen by more than
    ``v_rise_pu`` over the history: the fault is still there, and the fall is the one-cycle DFT's swing
    on the decaying DC offset (a clearing shows as the voltage's recovery within a sample or two).
    ``arm``: ``Arm.WINDOW`` also arms on a rise of more than ``delta`` over the whole history, which a
    high-impedance fault's slow rise through the pickup gives where no single sample does;
    ``Arm.WINDOW_UPSTREAM`` does so only at ``height >= 1`` (a leaf arms on a step); tried against the
    leaves' false trips at +15% load, which it did not remove (docs/experiments.md)."""
    if history < 2:
        raise ValueError(f"history must be >= 2 for a rise to be seen, got {history}")
    if not 1 <= stop_samples <= history - 1:
        raise ValueError(f"stop_samples must be 1..{history - 1} (the history has {history - 1} steps), "
                         f"got {stop_samples}")
    if not 0.0 < rel <= 1.0:
        raise ValueError(f"rel must be in (0, 1], got {rel}")
    if not 0.0 < dropout <= 1.0:
        raise ValueError(f"dropout must be in (0, 1], got {dropout}")
    if not isinstance(arm, Arm):
        raise ValueError(f"arm must be an Arm, got {arm!r}")
    k = counters[min(height, len(counters) - 1)]
    need = min(3, history - 1) if height >= 3 else 1
    n_mag = N_CHANNELS * history
    window = arm is Arm.WINDOW or (arm is Arm.WINDOW_UPSTREAM and height >= 1) or \
        (arm is Arm.LEVEL_UPSTREAM and height == 0)
    level = arm is Arm.LEVEL or (arm is Arm.LEVEL_UPSTREAM and height >= 1)
    if level and pickup_pu is None:
        raise ValueError(f"arm {arm.value!r} needs a pickup (pickup_mult > 0)")

    def act(obs: np.ndarray) -> np.ndarray:
        x = obs[:, :n_mag].reshape(len(obs), history, N_CHANNELS)                # oldest first
        i, v = x[:, :, :3], x[:, :, 3:]
        m = i.max(axis=2)
        d = i[:, 1:] - i[:, :-1]                                                 # (B, m-1, 3)
        rising = d.max(axis=2)[:, ::-1] > delta_pu                               # [:, 0]: the latest step
        if level:
            start = np.ones(len(obs), dtype=bool)                                # the pickup decides
        else:
            start = rising[:, :need].all(axis=1)
            if window:
                start = start | (m[:, -1] - m[:, 0] > delta_pu)
        if rule is ResetRule.FLAT:
            cleared = ~rising[:, :stop_samples].any(axis=1)
        elif rule is ResetRule.DECLINE:
            cleared = (m[:, -1] < rel * m[:, 0] - delta_pu) & (m[:, -1] < m[:, -2])
            if v_hold_pu > 0:
                cleared &= voltage_released(v[:, -1], v[:, 0], v_hold_pu, v_rise_pu)
        else:
            raise ValueError(f"unknown reset rule {rule!r}")
        if pickup_pu is not None:
            i_now = i[:, -1].max(axis=1)
            start = start & (i_now > pickup_pu)
            cleared = cleared | (i_now <= dropout * pickup_pu)
        idle = obs[:, n_mag + 1] == 0
        a = np.zeros(len(obs), dtype=np.int64)
        a[idle & start] = k
        a[~idle & cleared] = counter_max + 1
        return a

    return act


def graded_settings(plant: Plant, rule: ResetRule | None = None, **given) -> tuple[ResetRule, dict]:
    """The rule (None: by the plant's tick, ``rule_for_tick``) and its settings: ``DEFAULTS[rule]`` and
    the config's counters and arming rise for it (``plant.teacher``), with the ``given`` ones that are
    not None (``pickup_mult`` 0: no pickup; ``v_hold_pu`` 0: off)."""
    rule = rule_for_tick(plant.agent.tick) if rule is None else rule
    base = {**DEFAULTS[rule], **plant.teacher.for_rule(rule.value)}
    unknown = set(given) - set(base)
    if unknown:
        raise ValueError(f"unknown graded setting {sorted(unknown)[0]!r}")
    settings = {**base, **{k: v for k, v in given.items() if v is not None}}
    settings["counters"] = tuple(settings["counters"])
    settings["pickup_mult_relay"] = dict(settings["pickup_mult_relay"])
    settings["arm"] = Arm(settings["arm"])
    return rule, settings


def pickup_mults(settings: dict, names: list[str]) -> list[float]:
    """Each relay's pickup multiplier (0: no pickup): ``pickup_mult_relay``'s, else ``pickup_mult``."""
    unknown = set(settings["pickup_mult_relay"]) - set(names)
    if unknown:
        raise ValueError(f"pickup_mult_relay names {sorted(unknown)[0]!r}, not a relay of the section "
                         f"({', '.join(names)})")
    mult = [settings["pickup_mult_relay"].get(r, settings["pickup_mult"]) for r in names]
    if not all(m >= 0 for m in mult):
        raise ValueError(f"pickup_mult must be >= 0 (0: no pickup), got {settings['pickup_mult']} "
                         f"(per relay: {settings['pickup_mult_relay']})")
    return mult


def graded_policies(plant: Plant, rule: ResetRule | None = None, stop_samples: int = 2,
                    **given) -> dict[str, Callable]:
    """Every relay's graded policy, for ``trainer.evaluate.CallableBank`` (settings: ``graded_settings``)."""
    rule, s = graded_settings(plant, rule, **given)
    agent = plant.agent
    if any(not 1 <= c <= agent.counter_max for c in s["counters"]):
        raise ValueError(f"counters must be 1..{agent.counter_max}, got {s['counters']}")
    names = plant.section.names
    mult = pickup_mults(s, names)
    currents = normal_currents_pu(plant)
    delta = noise_delta_pu(currents, s["delta_mult"])
    peak = plant.calibration.i_peak_pu       # normal_peak_pu of the same currents (trainer.plant)
    return {r: graded_policy(plant.section.relays[r].height, float(delta[i]), s["counters"], rule,
                             stop_samples=stop_samples, rel=s["rel"], history=agent.history,
                             counter_max=agent.counter_max,
                             pickup_pu=float(mult[i] * peak[i]) if mult[i] else None,
                             v_hold_pu=s["v_hold_pu"], v_rise_pu=s["v_rise_pu"], arm=s["arm"],
                             dropout=s["dropout"])
            for i, r in enumerate(names)}


def main(argv: list[str] | None = None) -> int:
    from nestrelay.config import load_config
    from nestrelay.pipeline import build_plant_or_fail
    from trainer.evaluate import CLASSES, CallableBank, EvalConfig, _batched, class_scenarios, kind_counts
    from trainer.failures import episode_failed
    from trainer.nested import NestedConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/product.toml")
    ap.add_argument("--episodes", type=int, default=300, help="episodes per class")
    ap.add_argument("--reset", choices=[r.value for r in ResetRule], default=None,
                    help="reset rule (default: flat at tick 1, decline at tick > 1)")
    ap.add_argument("--delta-mult", type=float, default=None, help="default: the rule's DEFAULTS")
    ap.add_argument("--counters", default=None, help="counter value by tree height, e.g. 1,5,7,9")
    ap.add_argument("--stop-samples", type=int, default=2, help="flat rule: samples without a rise")
    ap.add_argument("--rel", type=float, default=None, help="decline rule: fraction of the earlier current")
    ap.add_argument("--pickup-mult", type=float, default=None,
                    help="pickup over the normal-operation peak current (0: none; unset here: the config's "
                         "[nested] guide_* keys, else the rule's DEFAULTS, for this and the settings below)")
    ap.add_argument("--v-hold-pu", type=float, default=None,
                    help="decline rule: no clearing below this voltage unless it recovers (0: off)")
    ap.add_argument("--arm", choices=[a.value for a in Arm], default=None, help="arming rule")
    ap.add_argument("--dropout", type=float, default=None, help="pickup's drop-out ratio (1: at the pickup)")
    args = ap.parse_args(argv)
    config = load_config(args.config)
    plant = build_plant_or_fail(config)
    names = plant.section.names
    cli = {"delta_mult": args.delta_mult, "pickup_mult": args.pickup_mult, "rel": args.rel,
           "v_hold_pu": args.v_hold_pu, "arm": args.arm, "dropout": args.dropout,
           "counters": tuple(int(v) for v in args.counters.split(",")) if args.counters else None}
    given = {**NestedConfig.from_dict(config.section("nested")).guide_settings(),
             **{k: v for k, v in cli.items() if v is not None}}
    rule, settings = graded_settings(plant, ResetRule(args.reset) if args.reset else None, **given)
    bank = CallableBank(plant, graded_policies(plant, rule, args.stop_samples, **settings))
    out = {"config": args.config, "config_sha256": config.sha256, "episodes_per_class": args.episodes,
           "tick": plant.agent.tick, "reset": rule.value, "stop_samples": args.stop_samples,
           **{k: (v.value if isinstance(v, Arm) else v) for k, v in settings.items()}, "classes": {}}
    for c, (cname, cls) in enumerate(CLASSES.items()):
        seed = 777 + c
        scen, who = class_scenarios(plant, cls, args.episodes, seed)
        res = _batched(plant, bank, scen, EvalConfig(episodes_per_class=args.episodes, batch=500), seed)
        failed = episode_failed(res.kinds)
        out["classes"][cname] = {"seed": seed, "failure_rate": round(float(failed.mean()), 4),
                                 "kinds": kind_counts(res.kinds, names)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
