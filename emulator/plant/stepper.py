"""The plant as a stepping source: B episodes of the relay section, sample by sample or in blocks.

For every sample it hands each relay the six int16 ADC codes of its channels (i_a i_b i_c v_a v_b
v_c, absent phases 0), and it takes the breakers back: ``end_step(n, opening)`` says which breakers
open at step ``n`` (the network is re-solved for those episodes and the plant sees them open from
sample ``n + 1``). The fault starts at each episode's ``fault_step`` (the DC offset of its transient
from that sample on); a fault is cleared when a breaker between the source and it opens, and the DC
offset ends where a breaker interrupts it.

This is the one piece of episode logic behind both the batched simulator (trainer/sim.py, one sample
per step) and the emulator (emulator/cosim.py, blocks of samples between bus events).
"""

from __future__ import annotations

import numpy as np

from .scenarios import Scenarios
from .section import RelaySection
from .solver import PlantSolver
from .types import PlantError
from .waveforms import EpisodeNoise, StepSynth, WaveformConfig, adc_codes

__all__ = ["PlantStepper", "clearing_tables"]


def clearing_tables(section: RelaySection) -> tuple[np.ndarray, np.ndarray]:
    """``clears[o + 1, r]``: breaker ``r`` clears a fault in relay ``o``'s zone (``r`` is ``o`` or above
    it; row 0, owner -1, clears nothing); ``below[j, s]``: relay ``s`` is at or below relay ``j`` (an
    open breaker ``j`` de-energises ``s``)."""
    names = section.names
    R = len(names)
    clears = np.zeros((R + 1, R), dtype=bool)
    for o, name in enumerate(names):
        cur = name
        while cur is not None:
            clears[o + 1, names.index(cur)] = True
            cur = section.relays[cur].parent
    return clears, clears[1:].T.copy()


class PlantStepper:
    """B episodes of the plant. ``reset(scen, noise)`` (the pre-fault cycle's codes), then
    ``codes(n0, n1)`` for samples without a breaker opening inside, and ``end_step(n, opening)`` where
    breakers open at step ``n``.

    ``full_scale`` and ``present`` (R, 6): the relays' ADC full scales (peak; 0 = absent channel) and
    present phases. ``noise``: a numpy generator (one stream for the batch) or an
    ``EpisodeNoise`` (one stream per episode).

    State (B episodes, R relays): ``open`` (B, R), ``faulted`` (B,) the fault has started,
    ``has_fault``, ``fault_step`` (-1: none), ``cleared_step`` / ``cleared_by`` (-1: not cleared),
    ``fault_present`` (started and not cleared)."""

    def __init__(self, solver: PlantSolver, section: RelaySection, waveform: WaveformConfig,
                 full_scale: np.ndarray, present: np.ndarray):
        self.solver = solver
        self.waveform = waveform
        self.R = len(section.names)
        self.N = waveform.samples_per_cycle
        self.present = np.asarray(present, dtype=bool)
        fs = np.asarray(full_scale, dtype=np.float64)
        if fs.shape != (self.R, 6) or self.present.shape != (self.R, 6):
            raise PlantError(f"full_scale and present must be ({self.R}, 6), got {fs.shape}, {self.present.shape}")
        self.fs = fs.reshape(-1)
        self.clears, self.below = clearing_tables(section)
        m = np.zeros((self.R, 6), dtype=bool)
        m[:, :3] = True
        self.current_mask = m.reshape(-1)          # (R*6,) current channels (DC offset at inception)
        self._ahead = None                         # presolve's states: (id, faulted, open bits) -> phasors

    # --------------------------------------------------------------------------------- network
    def _channels(self, ph) -> np.ndarray:
        """RelayPhasors -> (b, R*6) complex channel phasors with absent channels zeroed."""
        ch = np.concatenate([ph.i_a, ph.v_v], axis=2) * self.present[None]
        return ch.reshape(ch.shape[0], self.R * 6)

    def _solve(self, idx: np.ndarray, faulted: np.ndarray) -> np.ndarray:
        """Solve the current network state (fault if ``faulted``, open breakers) of episodes ``idx``;
        states solved ahead (``presolve``) are taken from there."""
        s = self.scen
        out = np.empty((len(idx), self.R * 6), dtype=complex)
        todo = np.ones(len(idx), dtype=bool)
        if self._ahead is not None:
            bits = self.open[idx] @ (1 << np.arange(self.R))
            for k, (i, f, b) in enumerate(zip(self.ids[idx], faulted, bits, strict=True)):
                hit = self._ahead.get((int(i), bool(f), int(b)))
                if hit is not None:
                    out[k], todo[k] = hit, False
        for want in (False, True):
            sel = (faulted == want) & todo
            if not sel.any():
                continue
            j = idx[sel]
            faults = s.faults.subset(j) if want else None
            ph = self.solver.solve(s.load_mult[j], s.trend[j], faults, self.open[j])
            out[sel] = self._channels(ph)
        return out

    def presolve(self, scen: Scenarios, ids) -> None:
        """Solve ahead, in batches, the network states the episodes ``ids`` of ``scen`` (one id each)
        will most likely pass through: before the fault, during it, and with each breaker from the
        fault's zone up to the source open. ``reset(..., ids=)`` then takes them from here instead of
        solving one episode at a time (the solver is batched: one call per state is slow)."""
        ids = np.asarray(ids, dtype=np.int64)
        B, R = len(scen), self.R
        ahead = {}
        zeros = np.zeros((B, R), dtype=bool)
        pre = self._channels(self.solver.solve(scen.load_mult, scen.trend, None, zeros))
        ahead.update({(int(i), False, 0): pre[k] for k, i in enumerate(ids)})
        fi = np.flatnonzero(scen.faults.kind > 0)
        owner = scen.owner[fi]
        clears = self.clears[owner + 1]                       # (b, R) breakers able to clear each fault
        for r in [None, *range(R)]:
            sel = np.ones(len(fi), bool) if r is None else clears[:, r]
            if not sel.any():
                continue
            j = fi[sel]
            om = np.zeros((len(j), R), dtype=bool)
            if r is not None:
                om[:, r] = True
            ph = self._channels(self.solver.solve(scen.load_mult[j], scen.trend[j], scen.faults.subset(j), om))
            bit = 0 if r is None else 1 << r
            ahead.update({(int(ids[e]), True, bit): ph[k] for k, e in enumerate(j)})
        self._ahead = ahead

    # ----------------------------------------------------------------------------------- reset
    def reset(self, scen: Scenarios, noise, ids=None, noise_mult=None) -> np.ndarray:
        """Start the episodes of ``scen``: every breaker closed, no fault yet. Returns the codes of the
        pre-fault cycle, samples -N .. -1: int16 (B, R, N, 6). ``ids``: the episodes' ids for the
        states ``presolve`` solved (None: solve them here); ``noise_mult``: ``StepSynth``'s."""
        self.scen = scen
        B, R, N = len(scen), self.R, self.N
        self.B = B
        self.ids = np.full(B, -1, dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64)
        self.open = np.zeros((B, R), dtype=bool)
        self.faulted = np.zeros(B, dtype=bool)
        self.has_fault = scen.faults.kind > 0
        self.fault_step = np.where(self.has_fault, scen.fault_step, -1).astype(np.int64)
        pre = self._solve(np.arange(B), self.faulted)
        self.fault_ph = np.zeros_like(pre)
        if self.has_fault.any():
            fi = np.flatnonzero(self.has_fault)
            self.fault_ph[fi] = self._solve(fi, np.ones(len(fi), bool))
        self.synth = StepSynth(self.waveform, pre, self.current_mask, self.fs, noise, noise_mult)
        self.clears_fault = self.clears[scen.owner + 1]       # (B, R)
        self.cleared_step = np.full(B, -1, dtype=np.int64)
        self.cleared_by = np.full(B, -1, dtype=np.int64)
        self.next_sample = -N
        self._state_from = -N        # the current network states hold from this sample on
        return self.codes(-N, 0).transpose(1, 2, 0, 3)

    @property
    def fault_present(self) -> np.ndarray:
        """(B,) bool: the fault has started and no breaker between the source and it has opened."""
        return self.faulted & (self.cleared_step < 0)

    # ---------------------------------------------------------------------------------- samples
    def codes(self, n0: int, n1: int) -> np.ndarray:
        """ADC codes of samples ``n0 .. n1 - 1``: int16 (K, B, R, 6). Samples are taken in order
        (``n0`` is the next sample); no breaker may open inside the block (call ``end_step`` at the
        step of an opening, then continue); a fault starting inside is applied at its sample."""
        n0, n1 = int(n0), int(n1)
        if n0 != self.next_sample or n1 < n0:
            raise PlantError(f"samples {n0}..{n1 - 1} requested, the next sample is {self.next_sample}")
        due = self.has_fault & ~self.faulted & (self.fault_step >= n0) & (self.fault_step < n1)
        cuts = sorted({int(f) for f in self.fault_step[due]} | {n1})
        parts, a = [], n0
        for b in cuts:
            if b > a:
                parts.append(self.synth.block(a, b))
            if b < n1:
                self.end_step(b - 1)     # inception at sample b
            a = b
        self.next_sample = n1
        x = np.concatenate(parts) if parts else np.empty((0, self.B, self.R * 6))
        return adc_codes(x, self.fs).reshape(n1 - n0, self.B, self.R, 6)

    # ----------------------------------------------------------------------------------- events
    def end_step(self, n: int, opening: np.ndarray | None = None) -> np.ndarray:
        """The events at the end of step ``n``: the breakers in ``opening`` (B, R) bool open at step
        ``n`` (the plant sees them open from sample ``n + 1``) and the faults starting at ``n + 1``.
        Returns the (B,) episodes whose network state changed."""
        n = int(n)
        changed = np.zeros(self.B, dtype=bool)
        if opening is not None and opening.any():
            opening = np.asarray(opening, dtype=bool) & ~self.open
            self.open |= opening
            changed |= opening.any(axis=1)
            clear = (opening & self.clears_fault).any(axis=1) & self.faulted & (self.cleared_step < 0)
            self.cleared_by[clear] = np.argmax(opening & self.clears_fault, axis=1)[clear]
            self.cleared_step[clear] = n
        else:
            opening = np.zeros((self.B, self.R), dtype=bool)
        state_changed = changed.copy()
        incept = self.has_fault & ~self.faulted & (self.fault_step == n + 1)
        if incept.any():
            self.faulted |= incept
            state_changed |= incept
            # a fault starting behind a breaker that already opened (a false trip) is isolated at once
            dead_zone = incept & (self.open & self.clears_fault).any(axis=1)
            self.cleared_by[dead_zone] = np.argmax(self.open & self.clears_fault, axis=1)[dead_zone]
            self.cleared_step[dead_zone] = n + 1
            # a breaker that opened before inception (a false trip) changes the fault state too
            clean = incept & ~self.open.any(axis=1) & ~changed
            if clean.any():
                self.synth.set_state(clean, self.fault_ph[clean], n + 1, inception=True)
            dirty = incept & ~clean
            if dirty.any():
                idx = np.flatnonzero(dirty)
                self.synth.set_state(dirty, self._solve(idx, np.ones(len(idx), bool)), n + 1, inception=True)
            changed &= ~incept
        if changed.any():
            idx = np.flatnonzero(changed)
            # the DC offset of a fault transient ends where a breaker interrupts it: everywhere once
            # the fault is cleared, else in the relays at and below an opened breaker
            dead = (opening.astype(np.int64) @ self.below.astype(np.int64)) > 0          # (B, R)
            dead |= (self.cleared_step == n)[:, None]
            dc = np.repeat(dead, 6, axis=1) & self.current_mask[None, :]
            self.synth.set_state(changed, self._solve(idx, self.faulted[idx]), n + 1, clear_dc=dc)
        if state_changed.any():
            self._state_from = n + 1
        return state_changed

    def rewind(self, n: int) -> None:
        """Take samples again from ``n`` on (the emulator stops a block where a relay trips, before
        the samples it had synthesised past the trip). Only back to where the current network states
        began, and only with an ``EpisodeNoise`` (its numbers are kept; a generator's are gone)."""
        n = int(n)
        if not isinstance(self.synth.rng, EpisodeNoise) and self.synth._scale is not None:
            raise PlantError("rewind needs per-episode noise (EpisodeNoise)")
        if not self._state_from <= n <= self.next_sample:
            raise PlantError(f"cannot rewind to sample {n}: states hold from {self._state_from}, "
                             f"next sample {self.next_sample}")
        self.next_sample = n

    def update_loads(self, load_mult: np.ndarray, trend: np.ndarray, n: int) -> None:
        """New load multipliers for every episode from sample ``n`` on (load drift); the current
        network state (fault, open breakers) is re-solved with them."""
        self.scen.load_mult = np.asarray(load_mult, dtype=float)
        self.scen.trend = np.asarray(trend, dtype=float)
        idx = np.arange(self.B)
        self.synth.set_state(np.ones(self.B, bool), self._solve(idx, self.faulted), n)
        self._state_from = n
