"""The relay's observation (docs/relay_agent.md section 3), batched over ``B`` episodes.

``[pu(n-3), pu(n-2), pu(n-1), pu(n), closed, counter]``, 26 float32, oldest first; the history is
pre-filled with the magnitude of the pre-filled ring. The network input's normalization (section 3a)
is ``trainer.networks.ObsNormalizer``.
"""

from __future__ import annotations

import numpy as np

from trainer.frontend import N_CHANNELS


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
