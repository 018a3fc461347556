"""The reward (docs/relay_agent.md section 7): the paper's Table III per relay and step, and its
config (``[reward]``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np

from trainer.agent import config_from_mapping

OUTSIDE, MAIN, BACKUP = 0, 1, 2  # same values as emulator.plant.section.Zone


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
        return config_from_mapping(cls, data, "reward")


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
