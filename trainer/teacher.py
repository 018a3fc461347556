"""The teacher: a hand-written graded counter policy in the RL relay's own observation and action space.

It labels the learners' transitions and acts for the relays not trained yet (trainer/nested.py). Not
a method of the comparison: a yardstick for what the observation (docs/relay_agent.md section 3)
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
    The ``[teacher]`` keys choose these settings for training (docs/experiments.md has what
    each measured).

``delta`` per relay is ``delta_mult`` times the 99.9th percentile of the per-sample change of the
current magnitudes in normal operation (noise and ADC quantization; ``Calibration.i_step_pu``).

With ``pickup_mult`` (the DECLINE rule's default 1.5; 0: off, the FLAT rule's default) the relay
has a pickup, as an overcurrent element does: ``pickup_mult`` times the largest phase current seen
in normal operation (``Calibration.i_peak_pu``, trainer/setup.py). It arms only above the pickup
and resets (drops out) when the current is at or below ``dropout`` times it (the drop-out ratio; 1,
the default: at the pickup; an overcurrent element's 0.95 keeps a fault whose current hovers at the
pickup from chattering).
``pickup_mult_relay`` ({relay: multiplier}, default none) sets it per relay over ``pickup_mult``: an
upstream relay's pickup can sit closer to its load than a leaf's, whose robustness to load growth the
evaluation sweeps.
A policy that learns from this one then never needs to tell a noise-level rise from a fault's
start, a distinction finer than its int8 input grid (docs/relay_agent.md section 3a), and a counter
armed in normal operation is reset instead of running out. Run it through the evaluation classes
with ``nestrelay teacher --config configs/product.toml --episodes 300``; the rule follows the
config's tick unless ``--reset`` names one.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from trainer.frontend import N_CHANNELS
from trainer.relay_rules import phase_max, voltage_released

if TYPE_CHECKING:   # the set-up is only passed through (an annotation): no import circle with it
    from trainer.setup import Setup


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


@dataclass(frozen=True)
class TeacherConfig:
    """The config's ``[teacher]``: per reset rule (``flat``, ``decline``) the counter value by the
    relay's height in the tree (leaves first) and the arming rise in multiples of the normal-operation
    change per sample; and the settings the trainer's teacher uses (over the rule's ``DEFAULTS``, see
    ``teacher_settings``): the pickup ``pickup_mult`` (x the normal-operation peak; 0: none), per relay
    ``pickup_mult_relay``, and ``learner_pickup_mult_relay`` per relay where the teacher labels that
    relay's own learner (not where it acts for the relay not trained yet), the decline's ``rel``, the
    voltage hold ``v_hold_pu`` (0: off), the arming rule ``arm`` and the drop-out ratio ``dropout``."""

    flat_counters: tuple[int, ...] = (1, 5, 9, 9)
    flat_delta_mult: float = 5.0
    decline_counters: tuple[int, ...] = (1, 5, 7, 9)
    decline_delta_mult: float = 3.0
    pickup_mult: float = 1.5
    pickup_mult_relay: dict = field(default_factory=dict)
    learner_pickup_mult_relay: dict = field(default_factory=dict)
    rel: float = 0.9
    v_hold_pu: float = 0.0
    arm: str = "step"
    dropout: float = 1.0

    @classmethod
    def from_dict(cls, d: dict) -> TeacherConfig:
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"teacher: unknown key {unknown[0]!r}")
        d = dict(d)
        for key in ("flat_counters", "decline_counters"):
            if key in d:
                d[key] = tuple(d[key])
        cfg = cls(**d)
        for rule in ("flat", "decline"):
            counters, mult = getattr(cfg, f"{rule}_counters"), getattr(cfg, f"{rule}_delta_mult")
            if not counters or not all(isinstance(c, int) and c >= 1 for c in counters):
                raise ValueError(f"teacher: {rule}_counters must be a non-empty list of counter values >= 1, "
                                 f"got {list(counters)}")
            if not (math.isfinite(mult) and mult >= 0):
                raise ValueError(f"teacher: {rule}_delta_mult must be a finite number >= 0, got {mult}")
        p = cfg.pickup_mult
        if isinstance(p, bool) or not isinstance(p, int | float) or not 0 <= p < float("inf"):
            raise ValueError(f"teacher: pickup_mult must be a number >= 0 (0: no pickup), got {p!r}")
        for key in ("pickup_mult_relay", "learner_pickup_mult_relay"):
            per = getattr(cfg, key)
            if not isinstance(per, dict) or not all(
                    isinstance(r, str) and not isinstance(m, bool) and isinstance(m, int | float)
                    and 0 <= m < float("inf") for r, m in per.items()):
                raise ValueError(f"teacher: {key} must be a table of relay names to numbers >= 0 "
                                 f"(0: no pickup), got {per!r}")
        if not 0 < cfg.rel <= 1:
            raise ValueError(f"teacher: rel must be in (0, 1], got {cfg.rel!r}")
        if not 0 <= cfg.v_hold_pu < float("inf"):
            raise ValueError(f"teacher: v_hold_pu must be >= 0 (0: off), got {cfg.v_hold_pu!r}")
        if not 0 < cfg.dropout <= 1:
            raise ValueError(f"teacher: dropout must be in (0, 1], got {cfg.dropout!r}")
        if cfg.arm not in {a.value for a in Arm}:
            raise ValueError(f"teacher: arm must be one of {', '.join(a.value for a in Arm)}, got {cfg.arm!r}")
        return cfg

    def for_rule(self, rule: str) -> dict:
        """``{"counters", "delta_mult"}`` of the reset rule named ``rule``."""
        return {"counters": getattr(self, f"{rule}_counters"), "delta_mult": getattr(self, f"{rule}_delta_mult")}

    def settings(self, learner: bool = True) -> dict:
        """The settings this config chooses (for ``teacher_policies``): as the teacher of each relay's
        own learner (``learner``: its labels, with ``learner_pickup_mult_relay``), else acting for a
        relay not trained yet."""
        per = {**self.pickup_mult_relay, **(self.learner_pickup_mult_relay if learner else {})}
        return {"pickup_mult": self.pickup_mult, "pickup_mult_relay": per, "rel": self.rel,
                "v_hold_pu": self.v_hold_pu, "arm": self.arm, "dropout": self.dropout}


def rule_for_tick(tick: int) -> ResetRule:
    """The reset rule a counter unit of ``tick`` samples allows: FLAT at 1, DECLINE above."""
    return ResetRule.FLAT if tick == 1 else ResetRule.DECLINE


def teacher_policy(height: int, delta_pu: float, counters: tuple[int, ...], rule: ResetRule, *,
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
        m = phase_max(i)                                                         # (B, m)
        d = i[:, 1:] - i[:, :-1]                                                 # (B, m-1, 3)
        rising = phase_max(d)[:, ::-1] > delta_pu                                # [:, 0]: the latest step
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
            i_now = m[:, -1]
            start = start & (i_now > pickup_pu)
            cleared = cleared | (i_now <= dropout * pickup_pu)
        idle = obs[:, n_mag + 1] == 0
        a = np.zeros(len(obs), dtype=np.int64)
        a[idle & start] = k
        a[~idle & cleared] = counter_max + 1
        return a

    return act


def teacher_settings(plant: Setup, rule: ResetRule | None = None, **given) -> tuple[ResetRule, dict]:
    """The rule (None: by the plant's tick, ``rule_for_tick``) and its settings: ``DEFAULTS[rule]`` and
    the config's counters and arming rise for it (``plant.teacher``), with the ``given`` ones that are
    not None (``pickup_mult`` 0: no pickup; ``v_hold_pu`` 0: off)."""
    rule = rule_for_tick(plant.agent.tick) if rule is None else rule
    base = {**DEFAULTS[rule], **plant.teacher.for_rule(rule.value)}
    unknown = set(given) - set(base)
    if unknown:
        raise ValueError(f"unknown teacher setting {sorted(unknown)[0]!r}")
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


def teacher_policies(plant: Setup, rule: ResetRule | None = None, stop_samples: int = 2,
                    **given) -> dict[str, Callable]:
    """Every relay's teacher, for ``trainer.evaluate.CallableBank`` (settings: ``teacher_settings``)."""
    rule, s = teacher_settings(plant, rule, **given)
    agent = plant.agent
    if any(not 1 <= c <= agent.counter_max for c in s["counters"]):
        raise ValueError(f"counters must be 1..{agent.counter_max}, got {s['counters']}")
    names = plant.section.names
    mult = pickup_mults(s, names)
    delta = s["delta_mult"] * plant.calibration.i_step_pu    # the normal run's change per sample
    peak = plant.calibration.i_peak_pu                       # and its peak (trainer.setup)
    return {r: teacher_policy(plant.section.relays[r].height, float(delta[i]), s["counters"], rule,
                             stop_samples=stop_samples, rel=s["rel"], history=agent.history,
                             counter_max=agent.counter_max,
                             pickup_pu=float(mult[i] * peak[i]) if mult[i] else None,
                             v_hold_pu=s["v_hold_pu"], v_rise_pu=s["v_rise_pu"], arm=s["arm"],
                             dropout=s["dropout"])
            for i, r in enumerate(names)}
