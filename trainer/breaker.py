"""The relay's breaker (docs/relay_agent.md section 5), batched over ``B`` episodes.

A trip at step ``n`` to a closed, non-stuck breaker opens it at step ``n + op_steps`` (the plant sees
it open from sample ``n + op_steps + 1``; so does the observation). A stuck breaker never opens and its
failure is known at step ``n + op_steps``. No reclosing.
"""

from __future__ import annotations

import numpy as np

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
