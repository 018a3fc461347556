"""Failure classification of finished episodes, as the paper defines failures (docs/relay_agent.md s. 8).

An episode record holds, per episode and relay, the zone of the fault for that relay, the step at
which the relay issued its trip, and the step at which the primary relay's breaker failure became
known (for backup-zone faults); plus the inception step and the step the fault was cleared.

False positives: a trip with no fault present (no fault in the episode, before inception, or after the
fault was cleared by another breaker); a trip for a fault outside the relay's regions; a backup trip
before the primary failed. False negatives: no trip by the horizon for a primary-zone fault that no
other breaker cleared before the primary deadline; no trip by the horizon as backup after the primary
failed (breaker failure, or no trip by the primary deadline) and no other breaker cleared the fault.
An episode fails if any relay fails.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from emulator.plant.section import Zone


class Failure(enum.IntEnum):
    OK = 0
    FP_NO_FAULT = 1        # tripped with no fault present
    FP_OUTSIDE = 2         # tripped for a fault outside its regions
    FP_EARLY_BACKUP = 3    # tripped as backup before the primary failed
    FN_PRIMARY = 4         # did not trip for a fault in its primary zone
    FN_BACKUP = 5          # did not trip as backup after the primary failed

    @property
    def false_positive(self) -> bool:
        return self in (Failure.FP_NO_FAULT, Failure.FP_OUTSIDE, Failure.FP_EARLY_BACKUP)

    @property
    def false_negative(self) -> bool:
        return self in (Failure.FN_PRIMARY, Failure.FN_BACKUP)


@dataclass
class EpisodeRecord:
    """Outcome of B episodes for R relays (all arrays numpy; steps are sample indices, -1 = never).

    has_fault (B,) bool; fault_step (B,) int; cleared_step (B,) int: first step at which an open
    breaker isolated the fault; zone (B, R) int (Zone); trip_step (B, R) int; cleared_by (B,) int:
    index of the relay whose breaker cleared the fault (-1 none); primary_fail_step (B, R) int: for a
    backup-zone fault, the step the owning downstream relay failed: its breaker failure became known,
    or it had not tripped by the primary deadline; deadline_step (B,) int: inception plus the primary
    deadline (-1 without a fault; absent: no deadline).
    """

    has_fault: np.ndarray
    fault_step: np.ndarray
    cleared_step: np.ndarray
    cleared_by: np.ndarray
    zone: np.ndarray
    trip_step: np.ndarray
    primary_fail_step: np.ndarray
    deadline_step: np.ndarray | None = None


def classify(rec: EpisodeRecord) -> np.ndarray:
    """Failure kind (B, R) of every relay in every episode (Failure values; OK = 0)."""
    B, R = rec.trip_step.shape
    out = np.full((B, R), Failure.OK, dtype=np.int8)
    tripped = rec.trip_step >= 0
    t = rec.trip_step
    fault = rec.has_fault[:, None] & np.ones((1, R), bool)
    f_step = rec.fault_step[:, None]
    c_step = rec.cleared_step[:, None]
    cleared_by = rec.cleared_by[:, None]
    me = np.arange(R)[None, :]
    # A fault is present at step t from inception until the step at which a breaker isolated it
    # (the clearing relay's own trip step counts as present: that trip is what cleared it).
    present = fault & (t >= f_step) & ((c_step < 0) | (t < c_step) | ((t == c_step) & (cleared_by == me)))
    cleared_by_other = (c_step >= 0) & (cleared_by != me)

    no_fault_trip = tripped & ~present
    outside_trip = tripped & present & (rec.zone == Zone.OUTSIDE)
    backup_trip = tripped & present & (rec.zone == Zone.BACKUP)
    early_backup = backup_trip & ((rec.primary_fail_step < 0) | (t < rec.primary_fail_step))
    # a primary is excused only when another breaker cleared its fault before the primary deadline
    # (an upstream false trip); a backup clearing after the deadline does not hide the primary's miss
    if rec.deadline_step is not None:
        excused = cleared_by_other & (c_step < rec.deadline_step[:, None])
    else:
        excused = cleared_by_other
    main_missed = fault & (rec.zone == Zone.MAIN) & ~tripped & ~excused
    backup_missed = fault & (rec.zone == Zone.BACKUP) & (rec.primary_fail_step >= 0) & ~tripped \
        & ~cleared_by_other

    out[backup_missed] = Failure.FN_BACKUP
    out[main_missed] = Failure.FN_PRIMARY
    out[early_backup] = Failure.FP_EARLY_BACKUP
    out[outside_trip] = Failure.FP_OUTSIDE
    out[no_fault_trip] = Failure.FP_NO_FAULT
    return out


def episode_failed(kinds: np.ndarray) -> np.ndarray:
    """(B,) bool: an episode fails if any relay fails."""
    return (kinds != Failure.OK).any(axis=1)


def wilson_interval(failures: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default)."""
    if n <= 0:
        return (0.0, 1.0)
    p = failures / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, float(centre - half)), min(1.0, float(centre + half)))
