"""The relay agent's rules in numpy, batched over ``B`` episodes (one relay per object).

This module mirrors ``docs/relay_agent.md`` (the contract; the C firmware is written from the same
document and parity-tested bit for bit against these functions). Summary:

- **Front end** (doc section 2): per channel a ring of the last ``N`` ADC codes indexed by the absolute
  sample number ``n mod N`` (floor modulo, so the pre-fill samples ``n = -N .. -1`` land in ring slots
  ``0 .. N-1``). Q14 integer coefficients ``C[k] = rne(16384 cos(2 pi k/N))``,
  ``S[k] = rne(16384 sin(2 pi k/N))``. ``re``/``im`` are exact int64 sums of ``ring[k] * C[k]``/``S[k]``;
  ``mag = sqrt(double(re)*double(re) + double(im)*double(im))`` (float64: mul, mul, add, sqrt);
  ``pu = float32(mag * k_ch)`` (one float64 multiply, then round to float32). ``FrontEnd`` keeps
  ``re``/``im`` with an exact integer sliding update, which equals the full sum bit for bit.
- **Observation** (section 3): ``[pu(n-3), pu(n-2), pu(n-1), pu(n), closed, counter]``, 26 float32,
  oldest first; the history is pre-filled with the magnitude of the pre-filled ring.
- **Network input** (section 3a): ``trainer.networks.ObsNormalizer``: ``(obs - mean) * inv_std`` then a
  clip to ``[-obs_clip, obs_clip]``, fitted on normal operation with the magnitudes' spread floored at
  ``norm_std_floor_i_pu`` (currents) and ``norm_std_floor_v_pu`` (voltages) (all ``AgentConfig``).
- **Counter machine** (section 4): actions 0 countdown, 1..9 set, 10 reset; a trip is issued when an
  active counter counts down to 0; the trip latches and later actions are ignored.
- **Overcurrent supervision** (section 4a, beyond the paper): while the largest phase-current magnitude
  ``pu(n)`` is below the relay's ``sup_pu`` (float32 compare; 0: off) the action becomes reset; the
  reset interlock: at or above the relay's ``il_pu`` (0: off) a reset becomes countdown (0) unless
  that current has fallen below ``il_rel`` times its value ``m - 1`` samples back, and (with
  ``il_rise > 0``) only once it has risen to ``il_rise`` times a slow reference of the pre-disturbance
  current (a step seen, not a load's drift); see ``supervise`` and ``ResetInterlock``.
- **Breaker** (section 5): a trip at step ``n`` to a closed, non-stuck breaker opens it at step
  ``n + op_steps`` (the plant sees it open from sample ``n + op_steps + 1``; so does the observation).
  A stuck breaker never opens and its failure is known at step ``n + op_steps``. No reclosing.
- **Reward** (section 7): the Table III reward per relay and step; see ``reward``.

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

N_CHANNELS = 6  # i_a, i_b, i_c, v_a, v_b, v_c
N_ACTIONS = 11  # 0 countdown, 1..9 set, 10 reset
Q14 = 16384
ADC_MAX = 32767

OUTSIDE, MAIN, BACKUP = 0, 1, 2  # same values as emulator.plant.section.Zone


# --------------------------------------------------------------------------------------------------
# Front end (section 2)
# --------------------------------------------------------------------------------------------------

def dft_coefficients(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Q14 DFT coefficients ``(C, S)`` as int64 arrays of length ``n`` (round half to even)."""
    if int(n) != n or n < 1:
        raise ValueError(f"samples_per_cycle must be a positive integer, got {n!r}")
    k = np.arange(int(n), dtype=np.float64)
    ang = 2.0 * math.pi * k / n
    c = np.round(Q14 * np.cos(ang)).astype(np.int64)
    s = np.round(Q14 * np.sin(ang)).astype(np.int64)
    return c, s


def k_channel(fs, nom, samples_per_cycle: int) -> np.ndarray:
    """Per-unit scale ``k_ch = 2 fs / (N * 16384 * 32767 * sqrt(2) * nom)`` (float64, left to right).

    ``fs`` is the channel's peak full scale, ``nom`` its RMS nominal. Channels with ``fs <= 0`` or
    ``nom <= 0`` are absent and get 0. The calibration stores the result in the tables; the firmware
    reads it rather than recomputing it.
    """
    fs = np.asarray(fs, dtype=np.float64)
    nom = np.asarray(nom, dtype=np.float64)
    present = (fs > 0) & (nom > 0)
    safe_nom = np.where(present, nom, 1.0)
    den = float(samples_per_cycle) * float(Q14) * float(ADC_MAX) * math.sqrt(2.0) * safe_nom
    return np.where(present, 2.0 * fs / den, 0.0)


def _check_k(k_ch) -> np.ndarray:
    k = np.asarray(k_ch, dtype=np.float64)
    if k.shape[-1:] != (N_CHANNELS,):
        raise ValueError(f"k_ch must have a last axis of {N_CHANNELS}, got shape {k.shape}")
    if not np.all(np.isfinite(k)) or np.any(k < 0):
        raise ValueError("k_ch must be finite and non-negative")
    return k


def _pu(re: np.ndarray, im: np.ndarray, k_ch: np.ndarray) -> np.ndarray:
    """float64 mul, mul, add, sqrt; float64 multiply by k_ch; round to float32."""
    rf = re.astype(np.float64)
    jf = im.astype(np.float64)
    mag = np.sqrt(rf * rf + jf * jf)
    return (mag * k_ch).astype(np.float32)


def magnitude_pu(ring, k_ch) -> np.ndarray:
    """Per-unit magnitudes of a ring of codes (pure function; the reference for ``FrontEnd``).

    ``ring``: (..., N, 6) integer codes, ``ring[..., n % N, ch] = code(n)``; ``k_ch``: (6,) or
    broadcastable (..., 6) float64. Returns (..., 6) float32.
    """
    r = np.asarray(ring)
    if r.ndim < 2 or r.shape[-1] != N_CHANNELS:
        raise ValueError(f"ring must have shape (..., N, {N_CHANNELS}), got {r.shape}")
    c, s = dft_coefficients(r.shape[-2])
    r64 = np.swapaxes(r.astype(np.int64), -1, -2)  # (..., 6, N)
    re = r64 @ c
    im = r64 @ s
    return _pu(re, im, _check_k(k_ch))


class FrontEnd:
    """One-cycle integer DFT for ``B`` episodes of one relay.

    ``FrontEnd(k_ch, samples_per_cycle)`` with ``k_ch`` (6,) or (B, 6) float64. ``prefill`` loads the
    pre-fault cycle; ``step(n, codes)`` stores ``code(n)`` at ``ring[n % N]`` and returns ``pu(n)``.
    ``re``/``im`` (B, 6) int64 are kept up to date by an exact sliding update.
    """

    def __init__(self, k_ch, samples_per_cycle: int = 16):
        self.k_ch = _check_k(k_ch)
        if self.k_ch.ndim not in (1, 2):
            raise ValueError(f"k_ch must be (6,) or (B, 6), got shape {self.k_ch.shape}")
        self.n = int(samples_per_cycle)
        self.c, self.s = dft_coefficients(self.n)
        self.ring: np.ndarray | None = None  # (B, N, 6) int64
        self.re: np.ndarray | None = None
        self.im: np.ndarray | None = None

    def prefill(self, codes, n0: int = 0) -> np.ndarray:
        """Fill the ring with ``codes`` (B, N, 6) int16, the samples ``n0-N .. n0-1`` in time order.

        Returns the pre-fault magnitudes (B, 6) float32 (to pre-fill the ``History``).
        """
        codes = np.asarray(codes)
        if codes.ndim != 3 or codes.shape[1:] != (self.n, N_CHANNELS):
            raise ValueError(f"prefill codes must be (B, {self.n}, {N_CHANNELS}), got {codes.shape}")
        if self.k_ch.ndim == 2 and self.k_ch.shape[0] != codes.shape[0]:
            raise ValueError(f"k_ch has {self.k_ch.shape[0]} rows but codes have B={codes.shape[0]}")
        slots = np.arange(n0 - self.n, n0) % self.n
        ring = np.empty(codes.shape, dtype=np.int64)
        ring[:, slots, :] = codes
        self.ring = ring
        r64 = np.swapaxes(ring, 1, 2)  # (B, 6, N) view
        self.re = r64 @ self.c
        self.im = r64 @ self.s
        return _pu(self.re, self.im, self.k_ch)

    def step(self, n: int, codes) -> np.ndarray:
        """Store ``codes`` (B, 6) as sample ``n`` and return the per-unit magnitudes (B, 6) float32."""
        if self.ring is None:
            raise RuntimeError("FrontEnd.step before prefill")
        codes = np.asarray(codes)
        if codes.shape != (self.ring.shape[0], N_CHANNELS):
            raise ValueError(f"codes must be ({self.ring.shape[0]}, {N_CHANNELS}), got {codes.shape}")
        k = n % self.n
        new = codes.astype(np.int64)
        delta = new - self.ring[:, k, :]
        self.ring[:, k, :] = new
        self.re += delta * self.c[k]
        self.im += delta * self.s[k]
        return _pu(self.re, self.im, self.k_ch)

    def magnitude(self) -> np.ndarray:
        """Current magnitudes recomputed from the ring with the full sums (for checks)."""
        return magnitude_pu(self.ring, self.k_ch)


# --------------------------------------------------------------------------------------------------
# Observation (section 3)
# --------------------------------------------------------------------------------------------------

class History:
    """The last ``m`` magnitude vectors per episode, ``values`` (B, m, 6) float32, oldest first."""

    def __init__(self, batch: int, m: int = 4):
        if m < 1:
            raise ValueError(f"history must be >= 1, got {m}")
        self.m = int(m)
        self.values = np.zeros((int(batch), self.m, N_CHANNELS), dtype=np.float32)

    def prefill(self, mag, mask=None) -> None:
        """Set every slot to ``mag`` (B, 6) (the pre-fault magnitudes), for the rows in ``mask``."""
        mag = np.asarray(mag, dtype=np.float32)
        if mask is None:
            self.values[:] = mag[:, None, :]
        else:
            mask = np.asarray(mask, dtype=bool)
            self.values[mask] = mag[mask][:, None, :]

    def push(self, mag) -> None:
        """Append ``pu(n)`` (B, 6), dropping the oldest."""
        self.values[:, :-1] = self.values[:, 1:]
        self.values[:, -1] = mag


def observation_size(m: int = 4) -> int:
    return N_CHANNELS * m + 2


def build_observation(history: History, breaker_closed, counter) -> np.ndarray:
    """The observation (B, 6m+2) float32 (26 for m = 4): magnitudes oldest first, closed, counter
    (``CounterMachine.remaining()``: the counter in units still to run, ``counter - phase / tick``)."""
    b, m, _ = history.values.shape
    obs = np.empty((b, N_CHANNELS * m + 2), dtype=np.float32)
    obs[:, : N_CHANNELS * m] = history.values.reshape(b, N_CHANNELS * m)
    obs[:, N_CHANNELS * m] = np.asarray(breaker_closed, dtype=bool)
    obs[:, N_CHANNELS * m + 1] = np.asarray(counter)
    return obs


def phase_rotations(history: int) -> list[np.ndarray]:
    """The two cyclic phase rotations of the observation as feature permutations: ``obs[perm]`` is
    the observation with phase b's channels in a's place, c's in b's and a's in c's (and the other
    rotation), in every history step; breaker state and counter stay. Used for symmetry augmentation
    in training (trainer/dqn.py ``symmetries``)."""
    n = observation_size(history)
    perms = []
    for k in (1, 2):
        step = np.r_[(np.arange(3) + k) % 3, 3 + (np.arange(3) + k) % 3]
        perm = np.arange(n)
        perm[: N_CHANNELS * history] = (np.arange(history)[:, None] * N_CHANNELS + step[None, :]).reshape(-1)
        perms.append(perm)
    return perms


# --------------------------------------------------------------------------------------------------
# Counter machine (section 4)
# --------------------------------------------------------------------------------------------------

class CounterMachine:
    """The 11-action counter machine for ``B`` episodes.

    Arrays (B,): ``counter`` int64 (0..9), ``active`` bool, ``phase`` int64 (0..tick-1), ``tripped``
    bool (latched). ``step(actions)`` returns the trip command of the step.
    """

    def __init__(self, batch: int, tick: int = 1, counter_max: int = 9):
        if int(tick) != tick or tick < 1:
            raise ValueError(f"tick must be a positive integer, got {tick!r}")
        if int(counter_max) != counter_max or counter_max < 1:
            raise ValueError(f"counter_max must be a positive integer, got {counter_max!r}")
        self.batch = int(batch)
        self.tick = int(tick)
        self.counter_max = int(counter_max)
        self.reset_action = self.counter_max + 1
        self.counter = np.zeros(self.batch, dtype=np.int64)
        self.active = np.zeros(self.batch, dtype=bool)
        self.phase = np.zeros(self.batch, dtype=np.int64)
        self.tripped = np.zeros(self.batch, dtype=bool)

    def reset(self, mask=None) -> None:
        """Idle state (counter 0, inactive, not tripped) for the rows in ``mask`` (all if None)."""
        m = slice(None) if mask is None else np.asarray(mask, dtype=bool)
        self.counter[m] = 0
        self.active[m] = False
        self.phase[m] = 0
        self.tripped[m] = False

    def remaining(self) -> np.ndarray:
        """(B,) float32 ``counter - phase / tick``: the counter units still to run, as the observation
        shows it (section 3). At ``tick = 1`` the counter itself; at ``tick > 1`` the phase within the
        unit is visible too, so "countdown" and "set k" are not the same observation later."""
        return self.counter.astype(np.float32) - self.phase.astype(np.float32) / np.float32(self.tick)

    def step(self, actions) -> np.ndarray:
        """Apply ``actions`` (B,) int; return ``trip`` (B,) bool. ValueError on an invalid action."""
        a = np.asarray(actions)
        if a.shape != (self.batch,):
            raise ValueError(f"actions must have shape ({self.batch},), got {a.shape}")
        if a.dtype.kind not in "iu":
            if a.dtype.kind == "b" or not np.all(a == np.floor(a)):
                raise ValueError(f"actions must be integers, got dtype {a.dtype}")
        a = a.astype(np.int64)
        bad = (a < 0) | (a > self.reset_action)
        if bad.any():
            raise ValueError(f"invalid action {int(a[bad][0])} (expected 0..{self.reset_action})")
        live = ~self.tripped
        count = live & (a == 0) & self.active
        setm = live & (a >= 1) & (a <= self.counter_max)
        rst = live & (a == self.reset_action)

        self.phase[count] += 1
        wrap = count & (self.phase == self.tick)
        self.phase[wrap] = 0
        self.counter[wrap] -= 1
        trip = wrap & (self.counter == 0)
        self.active[trip] = False
        self.tripped[trip] = True

        self.counter[setm] = a[setm]
        self.active[setm] = True
        self.phase[setm] = 0

        self.counter[rst] = 0
        self.active[rst] = False
        self.phase[rst] = 0
        return trip


def i_max_pu(mag_pu) -> np.ndarray:
    """The largest phase-current magnitude (...) float32 of ``mag_pu`` (..., 6) float32 (an absent
    phase is 0)."""
    return np.asarray(mag_pu, dtype=np.float32)[..., :3].max(axis=-1)


def voltage_released(v_pu, v_old_pu, v_hold_pu, v_rise_pu) -> np.ndarray:
    """(B,) bool: where a fall of the current may be a clearing by the voltage (section 4a's voltage
    hold, the graded teacher's ``v_hold_pu``): the hold off (``v_hold_pu`` 0), the lowest present phase
    voltage of ``v_pu`` (B, 3) at or above ``v_hold_pu`` (absent phases are 0 and left out; none
    present: released), or a phase voltage risen from ``v_old_pu`` (B, 3) by more than ``v_rise_pu``.
    Computed in the inputs' dtype (the interlock's float32)."""
    v_low = np.where(v_pu > 0, v_pu, np.float32(np.inf)).min(axis=1)
    v_up = (v_pu - v_old_pu).max(axis=1)
    return (v_hold_pu == 0) | (v_low >= v_hold_pu) | (v_up > v_rise_pu)


def supervise(actions, mag_pu, sup_pu, reset_action: int = N_ACTIONS - 1, held=None) -> np.ndarray:
    """Section 4a: ``actions`` (...) int with ``reset_action`` (10; ``CounterMachine.reset_action``)
    wherever the largest phase-current magnitude of ``mag_pu`` (..., 6) float32 (the step's ``pu(n)``)
    is below ``sup_pu`` (broadcast against ``actions``, float32; 0: off, as magnitudes are >= 0);
    elsewhere ``reset_action`` becomes 0 (countdown) where ``held`` (broadcast likewise, bool; None:
    nowhere), the reset interlock's pick-up (``ResetInterlock.step``). A new array; ``actions`` is not
    changed."""
    a = np.asarray(actions)
    if held is not None:
        a = np.where(np.asarray(held, dtype=bool) & (a == reset_action), 0, a)
    return np.where(i_max_pu(mag_pu) < np.asarray(sup_pu, dtype=np.float32), reset_action, a)


def decline_reset(actions, mag_pu, mag_old_pu, armed, dr_rel, reset_action: int = N_ACTIONS - 1) -> np.ndarray:
    """Section 4a's decline reset (beyond the paper): ``actions`` (...) int
    with ``reset_action`` wherever the counter is ``armed`` (...) bool and the largest phase current of
    ``mag_pu`` (..., 6) float32 (``pu(n)``) is below ``dr_rel`` (broadcast, float32; 0: off) times that
    of ``mag_old_pu`` (``pu(n - m + 1)``, the history's oldest): a clearing seen while the relay still
    counts. Applied before ``supervise``. A new array; ``actions`` is not changed."""
    fall = np.asarray(armed, dtype=bool) & (i_max_pu(mag_pu) < np.asarray(dr_rel, dtype=np.float32)
                                            * i_max_pu(mag_old_pu))
    return np.where(fall, reset_action, np.asarray(actions))


def monotone_countdown(actions, counter, phase, active, tick: int, on, counter_max: int = 9) -> np.ndarray:
    """Section 4a's monotone countdown (beyond the paper): ``actions`` (...) int with 0 (countdown)
    wherever the relay is ``on`` (broadcast, bool), its counter is ``active`` and the action sets the
    counter to k at or above the units still to run, ``k * tick >= counter * tick - phase`` (integers;
    the observation's ``counter - phase / tick``; a set to the count itself would restart its unit and
    so hold it): an armed count may be shortened or reset, never held or extended. Applied first, on
    the policy's action. A new array; ``actions`` is not changed."""
    a = np.asarray(actions)
    left = np.asarray(counter, np.int64) * int(tick) - np.asarray(phase, np.int64)
    extend = (np.asarray(on, dtype=bool) & np.asarray(active, dtype=bool) & (a >= 1) & (a <= counter_max)
              & (a.astype(np.int64) * int(tick) >= left))
    return np.where(extend, 0, a)


def _per_relay(x, dtype, shape: tuple) -> np.ndarray:
    """``x`` (a scalar or one value per row) as a read-only ``shape`` array of ``dtype``."""
    return np.broadcast_to(np.asarray(x, dtype=dtype), shape)


class ResetInterlock:
    """Section 4a's reset interlock for ``B`` relays: its pick-up ``held`` (B,) bool, under which the
    policy's resets are countdowns (``supervise``).

    Per relay: level ``il_pu`` (float32; 0: off, never held), ratio ``il_rel`` (float32, in (0, 1]),
    rise ``il_rise`` (float32 >= 0; 0: no rise needed), the reference's step ``il_k`` (float32 in
    [0, 1]) and the voltage hold ``il_v_hold`` (float32 pu >= 0; 0: off) with its recovery
    ``il_v_rise`` (float32 pu >= 0). With ``i = i_max(n)``, ``i_old = i_max(n - m + 1)`` (the
    history's oldest), ``v_low`` the lowest present phase voltage of step ``n`` (absent phases are 0
    and left out; none present: no hold), ``v_up`` the largest rise of a phase voltage from ``n - m + 1``
    to ``n`` and the reference ``ref`` (from the previous step)::

        falling = i < il_rel * i_old and (il_v_hold == 0 or v_low >= il_v_hold or v_up > il_v_rise)
        held    = il_pu > 0 and i >= il_pu and not falling and (held_prev or i >= il_rise * ref)
        ref     = ref + il_k * (i - ref)   where not held (frozen while held)

    float32 throughout (each product and sum rounded, no fused multiply-add). ``prefill`` sets
    ``ref`` to the pre-fault cycle's ``i_max`` and ``held`` to False. With ``il_rise = 0`` the pick-up
    is the level and the decline test alone: the reference plays no part. With ``il_v_hold`` a fall
    under a voltage still held down and not recovering is the one-cycle DFT's swing on the fault's
    decaying DC offset, not a clearing (which restores the voltage): the interlock keeps holding."""

    def __init__(self, batch: int, il_pu, il_rel, il_rise=0.0, il_k=0.0, il_v_hold=0.0, il_v_rise=0.0):
        b = (int(batch),)
        self.il_pu, self.il_rel, self.il_rise, self.il_k, self.il_v_hold, self.il_v_rise = (
            _per_relay(x, np.float32, b) for x in (il_pu, il_rel, il_rise, il_k, il_v_hold, il_v_rise))
        self.ref = np.zeros(b, dtype=np.float32)
        self.held = np.zeros(b, dtype=bool)

    def prefill(self, mag_pu) -> None:
        """``ref`` the largest phase current of ``mag_pu`` (B, 6) (the pre-fault cycle's), not held."""
        self.ref = i_max_pu(mag_pu)
        self.held = np.zeros_like(self.held)

    def step(self, mag_pu, mag_old_pu) -> np.ndarray:
        """The pick-up after step ``n`` (a new (B,) bool array) from ``pu(n)`` and ``pu(n - m + 1)``
        (B, 6) float32."""
        i, i_old = i_max_pu(mag_pu), i_max_pu(mag_old_pu)
        falling = i < self.il_rel * i_old                          # float32 product, then the compare
        if self.il_v_hold.any():                                   # the hold off (the preset): no voltage test
            falling &= voltage_released(np.asarray(mag_pu, dtype=np.float32)[:, 3:],
                                        np.asarray(mag_old_pu, dtype=np.float32)[:, 3:], self.il_v_hold, self.il_v_rise)
        rise = i >= self.il_rise * self.ref
        self.held = (self.il_pu > 0) & (i >= self.il_pu) & ~falling & (self.held | rise)
        self.ref = np.where(self.held, self.ref, self.ref + self.il_k * (i - self.ref))   # float32
        return self.held.copy()


class StepBackstop:
    """Section 4a's step backstop for ``B`` relays: a definite-time element on a rise of the current
    over a slow reference, tripping where the learned relay is held by the supervision (a
    high-impedance fault at light load, whose current stays under the supervision's level).

    Per relay: level ``bs_pu`` (float32; 0: off, never picks up), pick-up rise ``bs_rise`` and
    drop-out rise ``bs_drop`` (float32, ``0 < bs_drop <= bs_rise``), the reference's step ``bs_k``
    (float32 in [0, 1]) and the delay ``bs_delay`` (int samples >= 1). With ``i = i_max(n)`` and the
    reference ``ref`` (from the previous step)::

        picked = bs_pu > 0 and i >= bs_pu and i >= (bs_drop if picked_prev else bs_rise) * ref
        timer  = min(timer + 1, bs_delay) where picked, else 0
        ref    = ref + bs_k * (i - ref)   where not picked (frozen while picked)
        fire   = picked and timer >= bs_delay

    float32 throughout (each product and sum rounded). ``prefill`` sets ``ref`` to the pre-fault
    cycle's ``i_max``, ``picked`` to False and ``timer`` to 0. Load growth is there from the episode's
    start and a load's drift is slow, so only a step lifts the current over the reference; a downstream
    clearing drops the current back under ``bs_drop`` times it, so the delay (graded by the relay's
    height, ``Calibration.bs_delay_steps``) lets the relays below clear first."""

    def __init__(self, batch: int, bs_pu, bs_rise, bs_drop, bs_k, bs_delay):
        b = (int(batch),)
        self.bs_pu, self.bs_rise, self.bs_drop, self.bs_k = (_per_relay(x, np.float32, b)
                                                             for x in (bs_pu, bs_rise, bs_drop, bs_k))
        self.bs_delay = _per_relay(bs_delay, np.int64, b)
        self.ref = np.zeros(b, dtype=np.float32)
        self.picked = np.zeros(b, dtype=bool)
        self.timer = np.zeros(b, dtype=np.int64)

    def prefill(self, mag_pu) -> None:
        """``ref`` the largest phase current of ``mag_pu`` (B, 6) (the pre-fault cycle's), not picked."""
        self.ref = i_max_pu(mag_pu)
        self.picked = np.zeros_like(self.picked)
        self.timer = np.zeros_like(self.timer)

    def step(self, mag_pu) -> np.ndarray:
        """Whether the element fires at step ``n`` (a new (B,) bool array) from ``pu(n)`` (B, 6) float32."""
        i = i_max_pu(mag_pu)
        rise = np.where(self.picked, self.bs_drop, self.bs_rise)
        self.picked = (self.bs_pu > 0) & (i >= self.bs_pu) & (i >= rise * self.ref)   # float32 product
        self.timer = np.where(self.picked, np.minimum(self.timer + 1, self.bs_delay), 0)
        self.ref = np.where(self.picked, self.ref, self.ref + self.bs_k * (i - self.ref))   # float32
        return self.picked & (self.timer >= self.bs_delay)


# --------------------------------------------------------------------------------------------------
# Breaker (section 5)
# --------------------------------------------------------------------------------------------------

_NEVER = np.iinfo(np.int64).max


class Breaker:
    """The relay's breaker for ``B`` episodes.

    Call ``command(trip, n, stuck)`` once per step ``n`` (after the counter machine). Then:

    - ``closed`` (B,) bool: the status the observation of step ``n + 1`` reports (open once the
      breaker opened at a step ``<= n``);
    - ``opens_now(n)`` (B,) bool: breakers opening at step ``n`` (the plant sees them open from sample
      ``n + 1``);
    - ``failed`` (B,) bool: breaker failure known at or before step ``n`` (a trip at step ``t`` to a
      stuck breaker is known failed from step ``t + op_steps``).

    ``open_step`` / ``fail_step`` (B,) int64 hold the step of opening / of known failure (a large
    sentinel when none). Only the first trip command of an episode matters.
    """

    def __init__(self, batch: int, op_steps: int = 0):
        if int(op_steps) != op_steps or op_steps < 0:
            raise ValueError(f"op_steps must be a non-negative integer, got {op_steps!r}")
        self.batch = int(batch)
        self.op_steps = int(op_steps)
        self.open_step = np.full(self.batch, _NEVER, dtype=np.int64)
        self.fail_step = np.full(self.batch, _NEVER, dtype=np.int64)
        self.commanded = np.zeros(self.batch, dtype=bool)
        self._n = np.full(self.batch, np.iinfo(np.int64).min, dtype=np.int64)  # last step seen

    def reset(self, mask=None) -> None:
        """A closed, never-commanded breaker for the rows in ``mask`` (all if None)."""
        m = slice(None) if mask is None else np.asarray(mask, dtype=bool)
        self.open_step[m] = _NEVER
        self.fail_step[m] = _NEVER
        self.commanded[m] = False
        self._n[m] = np.iinfo(np.int64).min

    def command(self, trip, n: int, stuck) -> None:
        """Record the trip commands of step ``n``; ``stuck`` (B,) bool marks breakers failing this episode."""
        trip = np.asarray(trip, dtype=bool)
        stuck = np.broadcast_to(np.asarray(stuck, dtype=bool), (self.batch,))
        new = trip & ~self.commanded
        self.commanded |= new
        self.open_step[new & ~stuck] = n + self.op_steps
        self.fail_step[new & stuck] = n + self.op_steps
        self._n[:] = n

    @property
    def closed(self) -> np.ndarray:
        return self.open_step > self._n

    @property
    def failed(self) -> np.ndarray:
        return self.fail_step <= self._n

    def opens_now(self, n: int) -> np.ndarray:
        return self.open_step == n


# --------------------------------------------------------------------------------------------------
# Configuration and reward (section 7)
# --------------------------------------------------------------------------------------------------

def _from_mapping(cls, data: Mapping, section: str):
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        expected = ", ".join(sorted(names))
        raise ValueError(f"[{section}] unknown key {unknown[0]!r} (expected one of {expected})")
    return cls(**dict(data))


@dataclass(frozen=True)
class RewardConfig:
    """The paper's Table III (``configs/paper.toml`` [reward]); per relay, per step."""

    normal_trip: float = -150.0
    normal_hold: float = 3.0
    main_trip: float = 120.0
    main_hold: float = -3.0
    backup_trip: float = 100.0
    backup_hold: float = -2.0
    outside_trip: float = -150.0
    outside_hold: float = 5.0
    # beyond the paper (0 = Table III exactly): a cost for arming a counter (actions 1..9) while no
    # fault is present, which breaks the near-ties between the non-tripping actions in normal operation
    arm_cost: float = 0.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"[reward] {f.name} must be a finite number, got {v!r}")

    @classmethod
    def from_mapping(cls, data: Mapping) -> RewardConfig:
        return _from_mapping(cls, data, "reward")


def reward(cfg: RewardConfig, zone, fault_present, primary_failed, trip) -> np.ndarray:
    """Per-step reward (B,) float32 by the table of doc section 7.

    ``zone`` (B,) int: 0 OUTSIDE, 1 MAIN, 2 BACKUP (the fault point's region for this relay; ignored
    when ``fault_present`` is False). ``primary_failed`` (B,) bool only matters for BACKUP. A backup
    fault whose primary has not failed is rewarded like an outside fault (-150 trip, +5 hold).
    """
    zone = np.asarray(zone)
    if zone.ndim != 1:
        raise ValueError(f"zone must be (B,), got shape {zone.shape}")
    if np.any((zone < OUTSIDE) | (zone > BACKUP)):
        raise ValueError("zone must be 0 (OUTSIDE), 1 (MAIN) or 2 (BACKUP)")
    shape = zone.shape
    fp = np.broadcast_to(np.asarray(fault_present, dtype=bool), shape)
    pf = np.broadcast_to(np.asarray(primary_failed, dtype=bool), shape)
    tr = np.broadcast_to(np.asarray(trip, dtype=bool), shape)
    trip_r = np.full(shape, cfg.outside_trip, dtype=np.float64)
    hold_r = np.full(shape, cfg.outside_hold, dtype=np.float64)
    main = fp & (zone == MAIN)
    backup = fp & (zone == BACKUP) & pf
    normal = ~fp
    trip_r[main], hold_r[main] = cfg.main_trip, cfg.main_hold
    trip_r[backup], hold_r[backup] = cfg.backup_trip, cfg.backup_hold
    trip_r[normal], hold_r[normal] = cfg.normal_trip, cfg.normal_hold
    return np.where(tr, trip_r, hold_r).astype(np.float32)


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
    (the graded teacher's ``v_hold_pu``); and the step backstop (beyond the paper; ``StepBackstop``) at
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
        return _from_mapping(cls, data, "agent")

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
