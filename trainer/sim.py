"""Batched co-simulation of the relay section: B episodes, every relay, stepped sample by sample.

Each step ``n``: the plant's phasors of the current network state give one sample per channel (waveform
synthesis with DC offset, noise and ADC codes), every relay's front end turns them into per-unit
magnitudes and an observation, the relays choose actions (or, for the conventional baselines, trip
decisions), section 4a's rules act on the actions (docs/relay_agent.md: the monotone countdown, the
decline reset, the overcurrent supervision holding the relays whose currents are below their level,
the reset interlock; actions only), the counter machines issue trips (and the step
backstop of section 4a, for the relays deciding by actions: its definite-time trip), breakers open
after their operating time unless stuck, and the network state changes (fault inception, breaker
opening) are solved event-driven for just the episodes that changed. The plant's side of this (the
samples, the network state, the clearing of the fault) is emulator/plant/stepper.py's
``PlantStepper``, which the emulator steps too. Rewards follow
docs/relay_agent.md section 7; the episode record feeds the failure classifier
(trainer/failures.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from emulator.plant.scenarios import Scenarios
from emulator.plant.section import Zone
from emulator.plant.stepper import PlantStepper
from trainer.breaker import Breaker
from trainer.counter import CounterMachine
from trainer.failures import EpisodeRecord
from trainer.frontend import FrontEnd
from trainer.observation import History, build_observation
from trainer.relay_rules import ResetInterlock, StepBackstop, decline_reset, monotone_countdown, supervise
from trainer.rewards import reward

if TYPE_CHECKING:   # the set-up is passed in (an annotation only): trainer.setup runs this simulator
    from trainer.setup import Setup


@dataclass
class StepResult:
    obs: np.ndarray        # (B, R, 26) float32 observation of the next step
    reward: np.ndarray     # (B, R) float32 reward of this step (0 for relays already done)
    trip: np.ndarray       # (B, R) bool trip commands issued this step
    done: np.ndarray       # (B, R) bool relay has tripped (its episode ended) at or before this step
    live: np.ndarray       # (B, R) bool relay was live (not yet tripped) at this step


class FeederSim:
    """B episodes of the relay section in lockstep. ``reset(scen)`` then ``step(...)`` ``n_steps`` times."""

    def __init__(self, plant: Setup, n_steps: int, rng: np.random.Generator):
        self.plant = plant
        self.n_steps = int(n_steps)
        self.rng = rng
        self.R = len(plant.section.names)
        self.N = plant.samples_per_cycle
        cal = plant.calibration
        self.present = cal.present                       # (R, 6) bool
        self.sup_pu = cal.sup_pu                         # (R,) float32 supervision levels (0: off)
        self.il_pu = cal.il_pu                           # (R,) float32 reset interlock levels (0: off)
        self.op_steps = plant.agent.op_steps(self.N)
        self.deadline = plant.agent.deadline_steps(self.N)
        self.src = PlantStepper(plant.solver, plant.section, plant.waveform, cal.full_scale, cal.present)
        self.zone_of = plant.section.zone_table()       # zone_of[owner + 1, r] for owner index -1..R-1
        self.clears = self.src.clears                    # clears[o + 1, r]: breaker r clears a fault in o's zone

    # ------------------------------------------------------------------------------------ state
    # the plant's state (trainer and evaluation read these): emulator/plant/stepper.py
    open = property(lambda self: self.src.open)
    faulted = property(lambda self: self.src.faulted)
    has_fault = property(lambda self: self.src.has_fault)
    fault_step = property(lambda self: self.src.fault_step)
    cleared_step = property(lambda self: self.src.cleared_step)
    cleared_by = property(lambda self: self.src.cleared_by)

    def reset(self, scen: Scenarios, noise=None, noise_mult=None) -> np.ndarray:
        """Start the episodes of ``scen``; returns the first observation (B, R, 26). ``noise``: an
        ``EpisodeNoise`` (one stream per episode, as the evaluation draws) or None for ``self.rng``;
        ``noise_mult`` (B,): each episode's waveform noise times its factor (None: the config's)."""
        self.scen = scen
        B, R, N = len(scen), self.R, self.N
        self.B = B
        # pre-fill every relay's ring with the cycle n = -N .. -1 of the pre-fault state
        ring = self.src.reset(scen, self.rng if noise is None else noise, noise_mult=noise_mult).reshape(B * R, N, 6)
        k = np.broadcast_to(self.plant.calibration.k_ch[None], (B, R, 6)).reshape(B * R, 6)
        self.front = FrontEnd(np.ascontiguousarray(k), N)
        mag0 = self.front.prefill(ring, 0)
        self.hist = History(B * R, self.plant.agent.history)
        self.hist.prefill(mag0)
        agent = self.plant.agent
        self.interlock = ResetInterlock(B * R, np.tile(self.il_pu, B), agent.reset_interlock_rel,
                                        agent.reset_interlock_rise, agent.il_k(N), agent.reset_interlock_v_hold_pu,
                                        agent.reset_interlock_v_rise_pu)
        self.interlock.prefill(mag0)
        cal = self.plant.calibration
        self.backstop = StepBackstop(B * R, np.tile(cal.bs_pu, B), agent.backstop_rise, agent.backstop_drop,
                                     agent.bs_k(N), np.tile(cal.bs_delay_steps, B))
        self.backstop.prefill(mag0)
        self.counter = CounterMachine(B * R, self.plant.agent.tick, self.plant.agent.counter_max)
        self.breaker = Breaker(B * R, self.op_steps)
        self.stuck = scen.breaker_fail.reshape(B * R)
        self.zone = self.zone_of[scen.owner + 1]              # (B, R)
        self.clears_fault = self.src.clears_fault             # (B, R)
        own = np.where(scen.owner >= 0, scen.owner, 0)
        self.owner_col = own
        self.trip_step = np.full((B, R), -1, dtype=np.int64)
        self.open_step = np.full((B, R), -1, dtype=np.int64)
        self.backstop_tripped = np.zeros((B, R), dtype=bool)   # the trip was the step backstop's, not the counter's
        self.end_n = np.full(B, -1, dtype=np.int64)   # steps an episode ran when it was stopped (-1: running)
        self.n = 0
        self._sample_and_observe()
        return self.obs

    def _sample_and_observe(self) -> None:
        n = self.n
        codes = self.src.codes(n, n + 1)[0].reshape(self.B * self.R, 6)
        mag = self.front.step(n, codes)
        self.hist.push(mag)
        self.held = self.interlock.step(mag, self.hist.values[:, 0]).reshape(self.B, self.R)
        self.backstop_fires = self.backstop.step(mag).reshape(self.B, self.R)
        self.mag = mag.reshape(self.B, self.R, 6)
        closed = self.breaker.closed if n > 0 else np.ones(self.B * self.R, bool)
        self.obs = build_observation(self.hist, closed, self.counter.remaining()).reshape(self.B, self.R, -1)

    # ------------------------------------------------------------------------------------- step
    @property
    def fault_present(self) -> np.ndarray:
        """(B,) bool: the fault has started and no breaker between the source and it has opened."""
        return self.src.fault_present

    def primary_failed(self) -> np.ndarray:
        """(B,) bool: the owner of the faulted zone has failed: its breaker failure is known, or it
        has not tripped ``primary_deadline_cycles`` after inception (relay failure)."""
        rows = np.arange(self.B)
        failed = self.breaker.failed.reshape(self.B, self.R)[rows, self.owner_col]
        late = self.faulted & (self.trip_step[rows, self.owner_col] < 0) & (self.n >= self.fault_step + self.deadline)
        return (failed | late) & (self.scen.owner >= 0)

    def learning_window(self, tail_steps: int) -> np.ndarray:
        """(B,) bool: step ``n`` is within ``tail_steps`` of the episode's last event as known now:
        inception (a future one too), a trip command (its breaker opening or failing ``op_steps``
        later), a breaker opening, and the primary deadline while a section fault is present.
        ``tail_steps = 0``: every step (the whole episode)."""
        if tail_steps == 0:
            return np.ones(self.B, dtype=bool)
        ev = np.maximum(self.fault_step, self.trip_step.max(axis=1) + self.op_steps)
        ev = np.maximum(ev, self.open_step.max(axis=1))
        due = self.has_fault & (self.cleared_step < 0) & (self.scen.owner >= 0)
        ev = np.where(due, np.maximum(ev, self.fault_step + self.deadline), ev)
        return self.n <= ev + tail_steps

    def step(self, actions: np.ndarray | None = None, trips: np.ndarray | None = None) -> StepResult:
        """Advance one sample. ``actions`` (B, R) int, chosen on the current observation, feed the counter
        machines through section 4a's rules where the calibration has them on: the monotone countdown,
        the decline reset, the overcurrent supervision and the reset interlock (``trainer.relay_rules``; the
        caller's array is not changed), the step backstop tripping beside them; ``trips`` (B, R) bool,
        where given, are direct trip decisions (conventional relays) and bypass them all."""
        B, R, n = self.B, self.R, self.n
        live = ~self.counter.tripped.reshape(B, R)
        if actions is None:
            actions = np.zeros((B, R), dtype=np.int64)
        else:
            cal = self.plant.calibration
            if cal.mc_on.any():   # section 4a's monotone countdown, first, on the policy's action
                c = self.counter
                actions = monotone_countdown(actions, c.counter.reshape(B, R), c.phase.reshape(B, R),
                                             c.active.reshape(B, R), c.tick, cal.mc_on[None, :], c.counter_max)
            dr_rel = cal.dr_rel
            if dr_rel.any():   # section 4a's decline reset, before the supervision
                actions = decline_reset(actions, self.mag, self.hist.values[:, 0].reshape(B, R, -1),
                                        self.counter.active.reshape(B, R), dr_rel[None, :], self.counter.reset_action)
            actions = supervise(actions, self.mag, self.sup_pu[None, :], self.counter.reset_action, self.held)
        trip = self.counter.step(actions.reshape(B * R)).reshape(B, R)
        if trips is None:   # relays deciding by actions: their own step backstop beside the counter (section 4a)
            trips = self.backstop_fires
            self.backstop_tripped |= trips & live & ~trip
        direct = np.asarray(trips, bool) & live
        self.counter.tripped.reshape(B, R)[direct] = True
        trip = trip | direct
        present = self.fault_present
        rew = reward(self.plant.reward, self.zone, present[:, None], self.primary_failed()[:, None], trip)
        cost = self.plant.reward.arm_cost
        if cost:
            arm = (actions >= 1) & (actions <= self.plant.agent.counter_max)
            rew -= np.float32(cost) * (arm & ~present[:, None])
        rew *= live
        self.trip_step[trip & (self.trip_step < 0)] = n
        self.breaker.command(trip.reshape(B * R), n, self.stuck)
        opening = self.breaker.opens_now(n).reshape(B, R)
        self.open_step[opening] = n
        self.src.end_step(n, opening)
        self.n = n + 1
        self._sample_and_observe()
        done = self.counter.tripped.reshape(B, R).copy()
        return StepResult(self.obs, rew, trip, done, live)

    def stop(self, mask: np.ndarray) -> None:
        """The episodes in ``mask`` (B,) bool end after the step just run: their relays act no more and
        their record closes there (episodes already stopped stay as they are)."""
        mask = np.asarray(mask, dtype=bool) & (self.end_n < 0)
        if mask.any():
            self.counter.tripped.reshape(self.B, self.R)[mask] = True
            self.end_n[mask] = self.n

    def update_loads(self, load_mult: np.ndarray, trend: np.ndarray) -> None:
        """New load multipliers for every episode from the next sample on (load drift); the current
        network state (fault, open breakers) is re-solved with them."""
        self.src.update_loads(load_mult, trend, self.n + 1)

    def record(self) -> EpisodeRecord:
        """The finished episodes' record for the failure classifier."""
        B, R = self.B, self.R
        fail_step = np.where(self.breaker.fail_step < np.iinfo(np.int64).max, self.breaker.fail_step, -1)
        fail_step = fail_step.reshape(B, R)
        pfs = np.full((B, R), -1, dtype=np.int64)
        backup = self.zone == Zone.BACKUP
        rows = np.arange(B)
        deadline = np.where(self.has_fault, self.fault_step + self.deadline, -1)
        owner_trip = self.trip_step[rows, self.owner_col]
        # relay failure: the owner had not tripped by the deadline (within the steps the episode ran)
        n_run = np.where(self.end_n >= 0, self.end_n, self.n)
        late = self.has_fault & ((owner_trip < 0) | (owner_trip >= deadline)) & (deadline < n_run)
        owner_fail = fail_step[rows, self.owner_col]
        owner_fail = np.where(late & ((owner_fail < 0) | (deadline < owner_fail)), deadline, owner_fail)
        pfs[backup] = np.broadcast_to(owner_fail[:, None], (B, R))[backup]
        return EpisodeRecord(has_fault=self.has_fault.copy(), fault_step=self.fault_step.copy(),
                             cleared_step=self.cleared_step.copy(), cleared_by=self.cleared_by.copy(),
                             zone=self.zone.copy(), trip_step=self.trip_step.copy(), primary_fail_step=pfs,
                             deadline_step=deadline)
