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
    """Per-step reward float32 by the table of doc section 7, shaped as ``zone``.

    ``zone`` (B,) or (B, R) int: 0 OUTSIDE, 1 MAIN, 2 BACKUP (the fault point's region for the relay;
    ignored when ``fault_present`` is False); ``fault_present``, ``primary_failed`` and ``trip`` bool,
    broadcast against it (an episode's (B, 1) for every relay of (B, R)). ``primary_failed`` only
    matters for BACKUP. A backup fault whose primary has not failed is rewarded like an outside fault
    (-150 trip, +5 hold).
    """
    zone = np.asarray(zone)
    if zone.ndim not in (1, 2):
        raise ValueError(f"zone must be (B,) or (B, R), got shape {zone.shape}")
    if np.any((zone < OUTSIDE) | (zone > BACKUP)):
        raise ValueError("zone must be 0 (OUTSIDE), 1 (MAIN) or 2 (BACKUP)")
    fp = np.asarray(fault_present, dtype=bool)
    main = fp & (zone == MAIN)
    backup = fp & (zone == BACKUP) & np.asarray(primary_failed, dtype=bool)
    trip_r = np.where(main, cfg.main_trip, np.where(backup, cfg.backup_trip, cfg.outside_trip))
    hold_r = np.where(main, cfg.main_hold, np.where(backup, cfg.backup_hold, cfg.outside_hold))
    trip_r, hold_r = np.where(fp, trip_r, cfg.normal_trip), np.where(fp, hold_r, cfg.normal_hold)
    return np.broadcast_to(np.where(np.asarray(trip, dtype=bool), trip_r, hold_r), zone.shape).astype(np.float32)
