"""The relay agent's configuration (``[agent]``) and how its parts fit together.

Each part mirrors a section of ``docs/relay_agent.md`` (the contract; the C firmware is written from
the same document and parity-tested bit for bit against these modules), batched over ``B`` episodes
(one relay per object):

- the front end, the one-cycle integer DFT (section 2): ``trainer.frontend``;
- the observation (section 3): ``trainer.observation``; its network input (section 3a):
  ``trainer.networks.ObsNormalizer``, fitted on normal operation with the magnitudes' spread floored
  at ``norm_std_floor_i_pu`` (currents) and ``norm_std_floor_v_pu`` (voltages);
- the counter machine (section 4): ``trainer.counter``;
- the relay rules beside the learned policy (section 4a, beyond the paper): ``trainer.relay_rules``;
- the breaker (section 5): ``trainer.breaker``;
- the reward (section 7): ``trainer.rewards``.

Calling order per step ``n`` (one relay; the caller stacks relays)::

    mag = front.step(n, codes_n)              # (B, 6) float32
    hist.push(mag)
    obs = build_observation(hist, brk.closed, cm.remaining())
    held = lock.step(mag, hist.values[:, 0])  # the reset interlock (a ResetInterlock, prefilled)
    a = supervise(actions, mag, sup_pu, held=held)
    trip = cm.step(a)                         # a: the actions chosen from obs, supervised
    brk.command(trip, n, stuck)               # call every step, with trip all False if none
    opened = brk.opens_now(n)                 # plant: these breakers are open from sample n+1 on
    r = reward(cfg, zone, fault_present, primary_failed, trip)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np

from trainer.frontend import N_CHANNELS
from trainer.observation import observation_size


def config_from_mapping(cls, data: Mapping, section: str):
    """``cls`` (a config dataclass) from its section's table; ValueError naming an unknown key."""
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        expected = ", ".join(sorted(names))
        raise ValueError(f"[{section}] unknown key {unknown[0]!r} (expected one of {expected})")
    return cls(**dict(data))


@dataclass(frozen=True)
class AgentConfig:
    """The config's ``[agent]``: observation history ``m``, counter range, tick, breaker time, and
    the network-input normalization (doc section 3a): the clip ``obs_clip`` and the floors of the
    normal-operation spread of the current and voltage magnitudes, ``norm_std_floor_i_pu`` and
    ``norm_std_floor_v_pu`` (the current floor raised per relay with ``through_fault_clip_frac``, see
    ``std_floors``), and ``input_levels``, the int8 input grid the network is trained on
    (``obs_clip / input_levels`` per code, zero point 0; 0: no grid, the float input); and
    ``primary_deadline_cycles``, the time after inception by which a primary relay that has not
    tripped counts as failed (its backup is then due); and ``supervision_mult`` (beyond the paper; 0:
    off), the overcurrent supervision's level in multiples of the relay's normal-operation peak current
    (section 4a; ``Calibration.sup_pu``), per relay over it ``supervision_mult_relay`` ({relay:
    multiple}; an upstream relay's level graded above its downstream relay's pickup); and the reset
    interlock's (beyond the paper) level ``reset_interlock_mult`` in the same multiples (0: off;
    ``Calibration.il_pu``) and ratio ``reset_interlock_rel``, below which the largest phase current
    must have fallen over the observation's history for a reset at or above that level to be honoured
    (a clearing seen), and
    ``reset_interlock_rise`` (0: off), the rise over a slow reference of the current (an exponential
    average over ``reset_interlock_memory_cycles``, frozen while the interlock holds) without which the
    interlock does not pick up: a fault's step, not a load's drift (``ResetInterlock``); and
    ``reset_interlock_v_hold_pu`` (0: off), under which the relay's lowest phase voltage (pu) makes a
    fall no clearing unless a phase voltage has risen by more than ``reset_interlock_v_rise_pu`` over
    the history: the fault still there, the fall the one-cycle DFT's swing on its decaying DC offset
    (the teacher's ``v_hold_pu``); and the step backstop (beyond the paper; ``StepBackstop``) at
    the ``backstop_relays``, on with ``backstop_rise`` > 0: a definite-time trip where the current has
    risen to ``backstop_rise`` times a slow reference (an exponential average over
    ``backstop_memory_cycles``, frozen while picked up) and stayed above ``backstop_drop`` times it for
    ``backstop_delay_cycles`` plus ``backstop_grade_cycles`` per level of the relay tree, at or above
    ``backstop_level_mult`` times the normal-operation peak (``Calibration.bs_pu``); and the decline
    reset (beyond the paper; ``decline_reset``) at the ``decline_reset_relays``, on with
    ``decline_reset_rel`` > 0: a counting relay's action is reset where its largest phase current has
    fallen below that ratio times its value over the history (``Calibration.dr_rel``); and the
    monotone countdown (beyond the paper; ``monotone_countdown``) at the ``monotone_countdown_relays``:
    a counting relay's "set k" at or above the units still to run becomes countdown, so an armed count
    is never held or extended (``Calibration.mc_on``)."""

    history: int = 4
    counter_max: int = 9
    tick: int = 1
    breaker_op_cycles: float = 0.0
    obs_clip: float = 24.0
    norm_std_floor_i_pu: float = 1.0
    norm_std_floor_v_pu: float = 0.05
    input_levels: int = 0
    through_fault_clip_frac: float = 0.0
    primary_deadline_cycles: float = 2.0
    supervision_mult: float = 0.0
    supervision_mult_relay: dict = field(default_factory=dict)
    reset_interlock_mult: float = 0.0
    reset_interlock_rel: float = 0.9
    reset_interlock_rise: float = 0.0
    reset_interlock_memory_cycles: float = 4.0
    reset_interlock_v_hold_pu: float = 0.0
    reset_interlock_v_rise_pu: float = 0.02
    backstop_relays: tuple = ()
    backstop_rise: float = 0.0
    backstop_drop: float = 1.15
    backstop_level_mult: float = 0.3
    backstop_memory_cycles: float = 4.0
    backstop_delay_cycles: float = 4.0
    backstop_grade_cycles: float = 4.0
    decline_reset_relays: tuple = ()
    decline_reset_rel: float = 0.0
    monotone_countdown_relays: tuple = ()

    def __post_init__(self):
        for key in ("history", "counter_max", "tick"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"[agent] {key} must be a positive integer, got {v!r}")
        v = self.breaker_op_cycles
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            raise ValueError(f"[agent] breaker_op_cycles must be a finite number >= 0, got {v!r}")
        for key in ("obs_clip", "norm_std_floor_i_pu", "norm_std_floor_v_pu", "primary_deadline_cycles"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"[agent] {key} must be a finite number > 0, got {v!r}")
        v = self.input_levels
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 127:
            raise ValueError(f"[agent] input_levels must be an integer in 0..127 (0: no grid), got {v!r}")
        v = self.through_fault_clip_frac
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v <= 1:
            raise ValueError(f"[agent] through_fault_clip_frac must be a number in 0..1 (0: off), got {v!r}")
        for key in ("supervision_mult", "reset_interlock_mult", "reset_interlock_v_hold_pu"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise ValueError(f"[agent] {key} must be a finite number >= 0 (0: off), got {v!r}")
        v = self.supervision_mult_relay
        if not isinstance(v, Mapping) or not all(
                isinstance(r, str) and not isinstance(m, bool) and isinstance(m, int | float)
                and math.isfinite(m) and m >= 0 for r, m in v.items()):
            raise ValueError(f"[agent] supervision_mult_relay must be a table of relay names to finite numbers "
                             f">= 0, got {v!r}")
        object.__setattr__(self, "supervision_mult_relay", dict(v))
        v = self.reset_interlock_rel
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v <= 1:
            raise ValueError(f"[agent] reset_interlock_rel must be a number in (0, 1], got {v!r}")
        v = self.reset_interlock_rise
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            raise ValueError(f"[agent] reset_interlock_rise must be a finite number >= 0 (0: off), got {v!r}")
        v = self.reset_interlock_v_rise_pu
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            raise ValueError(f"[agent] reset_interlock_v_rise_pu must be a finite number >= 0, got {v!r}")
        v = self.reset_interlock_memory_cycles
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"[agent] reset_interlock_memory_cycles must be a finite number > 0, got {v!r}")
        for key in ("backstop_relays", "decline_reset_relays", "monotone_countdown_relays"):
            v = getattr(self, key)
            if isinstance(v, str) or not isinstance(v, list | tuple) or not all(isinstance(r, str) for r in v):
                raise ValueError(f"[agent] {key} must be a list of relay names, got {v!r}")
            object.__setattr__(self, key, tuple(v))
        for key in ("backstop_rise", "backstop_level_mult", "backstop_delay_cycles", "backstop_grade_cycles"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise ValueError(f"[agent] {key} must be a finite number >= 0, got {v!r}")
        for key in ("backstop_drop", "backstop_memory_cycles"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"[agent] {key} must be a finite number > 0, got {v!r}")
        if self.backstop_rise and self.backstop_drop > self.backstop_rise:
            raise ValueError(f"[agent] backstop_drop ({self.backstop_drop!r}) must not exceed backstop_rise "
                             f"({self.backstop_rise!r})")
        v = self.decline_reset_rel
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v < 1:
            raise ValueError(f"[agent] decline_reset_rel must be a number in [0, 1) (0: off), got {v!r}")

    @classmethod
    def from_mapping(cls, data: Mapping) -> AgentConfig:
        return config_from_mapping(cls, data, "agent")

    @property
    def n_obs(self) -> int:
        return observation_size(self.history)

    @property
    def n_magnitudes(self) -> int:
        """The observation's leading magnitude features (``N_CHANNELS`` per history step); breaker and
        counter follow."""
        return N_CHANNELS * self.history

    @property
    def n_actions(self) -> int:
        return self.counter_max + 2

    def current_floor_pu(self, through_fault_pu: float = 0.0) -> float:
        """The current magnitudes' spread floor of a relay whose largest through-fault current (faults
        in its downstream relays' zones) is ``through_fault_pu``: ``norm_std_floor_i_pu``, raised with
        ``through_fault_clip_frac > 0`` to ``through_fault_pu / (through_fault_clip_frac * obs_clip)``,
        so the normalized through-fault current stays below the clip and the relay sees it fall when
        its downstream relay clears (doc section 3a)."""
        if self.through_fault_clip_frac <= 0:
            return self.norm_std_floor_i_pu
        return max(self.norm_std_floor_i_pu, float(through_fault_pu) / (self.through_fault_clip_frac * self.obs_clip))

    def std_floors(self, through_fault_pu: float = 0.0) -> np.ndarray:
        """(6 * history,) float64: the spread floor of each magnitude feature (``i_a, i_b, i_c`` get
        the current floor ``current_floor_pu(through_fault_pu)``, ``v_a, v_b, v_c`` the voltage floor,
        in every history step)."""
        step = [self.current_floor_pu(through_fault_pu)] * 3 + [self.norm_std_floor_v_pu] * 3
        return np.tile(np.asarray(step, dtype=np.float64), self.history)

    def deadline_steps(self, samples_per_cycle: int) -> int:
        """``primary_deadline_cycles * N`` rounded up: a primary relay that has not tripped this many
        samples after inception has failed (doc section 7), as a stuck breaker has."""
        return int(math.ceil(self.primary_deadline_cycles * samples_per_cycle - 1e-9))

    def il_k(self, samples_per_cycle: int) -> np.float32:
        """The reset interlock's reference step per sample (``ResetInterlock``): ``float32(1 /
        (reset_interlock_memory_cycles * N))``, capped at 1."""
        return np.float32(min(1.0, 1.0 / (self.reset_interlock_memory_cycles * samples_per_cycle)))

    def bs_k(self, samples_per_cycle: int) -> np.float32:
        """The step backstop's reference step per sample (``StepBackstop``): ``float32(1 /
        (backstop_memory_cycles * N))``, capped at 1."""
        return np.float32(min(1.0, 1.0 / (self.backstop_memory_cycles * samples_per_cycle)))

    def bs_delay_steps(self, height: int, samples_per_cycle: int) -> int:
        """The step backstop's delay in samples at a relay of ``height`` in the relay tree:
        ``(backstop_delay_cycles + height * backstop_grade_cycles) * N`` rounded up, at least 1."""
        x = (self.backstop_delay_cycles + height * self.backstop_grade_cycles) * samples_per_cycle
        return max(1, int(math.ceil(x - 1e-9)))

    def op_steps(self, samples_per_cycle: int) -> int:
        """Breaker operating time in samples: ``breaker_op_cycles * N`` rounded up (never early)."""
        x = self.breaker_op_cycles * samples_per_cycle
        return int(math.ceil(x - 1e-9))
