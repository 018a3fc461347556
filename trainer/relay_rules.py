"""The relay rules beside the learned policy (docs/relay_agent.md section 4a, beyond the paper).

Five rules, each off by its config value: the overcurrent supervision (while the largest phase-current
magnitude ``pu(n)`` is below the relay's ``sup_pu`` the action becomes reset), the reset interlock (at
or above ``il_pu`` a reset becomes countdown unless the current has fallen below ``il_rel`` times its
value ``m - 1`` samples back and, with ``il_rise > 0``, only once it has stepped up over a slow
reference: ``ResetInterlock``, applied by ``supervise``), the step backstop (``StepBackstop``), the
decline reset (``decline_reset``) and the monotone countdown (``monotone_countdown``). float32
throughout, as the C firmware, which is parity-tested bit for bit against these functions.
"""

from __future__ import annotations

import numpy as np

from trainer.counter import N_ACTIONS


def phase_max(x) -> np.ndarray:
    """The maximum of the first three entries of ``x``'s last axis (the phases a, b, c): ``x[..., :3]
    .max(axis=-1)``, NaN propagating alike, as two elementwise maxima (a reduction over an axis of
    three costs numpy far more)."""
    return np.maximum(np.maximum(x[..., 0], x[..., 1]), x[..., 2])


def phase_min(x) -> np.ndarray:
    """``phase_max``'s minimum: ``x[..., :3].min(axis=-1)`` as two elementwise minima."""
    return np.minimum(np.minimum(x[..., 0], x[..., 1]), x[..., 2])


def i_max_pu(mag_pu) -> np.ndarray:
    """The largest phase-current magnitude (...) float32 of ``mag_pu`` (..., 6) float32 (an absent
    phase is 0)."""
    return phase_max(np.asarray(mag_pu, dtype=np.float32))


def voltage_released(v_pu, v_old_pu, v_hold_pu, v_rise_pu) -> np.ndarray:
    """(B,) bool: where a fall of the current may be a clearing by the voltage (section 4a's voltage
    hold, the teacher's ``v_hold_pu``): the hold off (``v_hold_pu`` 0), the lowest present phase
    voltage of ``v_pu`` (B, 3) at or above ``v_hold_pu`` (absent phases are 0 and left out; none
    present: released), or a phase voltage risen from ``v_old_pu`` (B, 3) by more than ``v_rise_pu``.
    Computed in the inputs' dtype (the interlock's float32)."""
    v_low = phase_min(np.where(v_pu > 0, v_pu, np.float32(np.inf)))
    v_up = phase_max(v_pu - v_old_pu)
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
