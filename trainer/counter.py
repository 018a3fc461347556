"""The relay's counter machine (docs/relay_agent.md section 4), batched over ``B`` episodes.

Actions 0 countdown, 1..9 set, 10 reset; a trip is issued when an active counter counts down to 0;
the trip latches and later actions are ignored.
"""

from __future__ import annotations

import numpy as np

N_ACTIONS = 11  # 0 countdown, 1..9 set, 10 reset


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
