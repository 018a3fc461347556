"""The emulator's ``[emulator]`` table: the CAN bus and the nodes' message timing."""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields


class EmulatorError(ValueError):
    """A bad emulator setting or input; the message names it (the CLI prints it in one line)."""


class Clock(enum.Enum):
    VIRTUAL = "virtual"      # deterministic, as fast as the machine runs; frames carry simulated times
    REALTIME = "realtime"    # paced to the wall clock at the sample rate

    @classmethod
    def parse(cls, text: str) -> Clock:
        for c in cls:
            if c.value == text:
                return c
        raise EmulatorError(f"unknown clock {text!r} (expected one of {', '.join(c.value for c in cls)})")


# The faults and attacks of the injection campaign nestrelay demo runs (emulator/inject.py)
DEMO_INJECT = ("loss=0.05", "corrupt=0.01", "breaker-fail=0.05", "silent=R4", "noise=0.01", "saturation=0.8",
               "delay=2", "forge", "replay", "stale", "flood", "masquerade")
_TEXT_LISTS = ("demo_inject",)


@dataclass(frozen=True)
class EmulatorConfig:
    bitrate: int = 500_000             # CAN bit rate, bit/s
    heartbeat_ms: float = 250.0        # relay heartbeat period
    status_period_ms: float = 1000.0   # breaker status period (and on every change)
    freshness_window_ms: float = 20.0  # authenticated frames further from the receiver's clock are stale
    trip_burst: int = 3                # trip frames sent at a trip (the first at once) ...
    trip_burst_gap_ms: float = 1.0     # ... this far apart ...
    trip_repeat_ms: float = 100.0      # ... then one every this long while tripped
    heartbeat_timeout: int = 3         # heartbeats missed before a listener counts a relay silent
    episode_gap_ms: float = 10.0       # idle bus time between episodes run back to back
    demo_episodes: int = 50            # nestrelay demo: episodes per Table V class through the emulator
    attack_period_ms: float = 5.0      # an injected attack's frames: one (a flood: a burst) every this long
    demo_inject_episodes: int = 5      # nestrelay demo's injection campaign: episodes per fault class per injection
    demo_inject: tuple[str, ...] = DEMO_INJECT   # ... and its injections (``--inject`` texts), one run each

    @classmethod
    def from_dict(cls, d: Mapping) -> EmulatorConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise EmulatorError(f"emulator: unknown key {unknown[0]!r}")
        cfg = cls(**{k: tuple(v) if k in _TEXT_LISTS and isinstance(v, list) else v for k, v in d.items()})
        for key in _TEXT_LISTS:
            v = getattr(cfg, key)
            if not isinstance(v, tuple) or not all(isinstance(x, str) for x in v):
                raise EmulatorError(f"emulator.{key}: expected a list of strings, got {v!r}")
        for f in fields(cls):
            if f.name in _TEXT_LISTS:
                continue
            v = getattr(cfg, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise EmulatorError(f"emulator.{f.name}: expected a number, got {v!r}")
        if not 10_000 <= cfg.bitrate <= 1_000_000:
            raise EmulatorError(f"emulator.bitrate: a classic CAN rate in 10 kbit/s .. 1 Mbit/s, got {cfg.bitrate}")
        for key in ("heartbeat_ms", "status_period_ms", "freshness_window_ms", "trip_burst_gap_ms",
                    "trip_repeat_ms", "attack_period_ms"):
            if getattr(cfg, key) <= 0:
                raise EmulatorError(f"emulator.{key}: must be > 0, got {getattr(cfg, key)}")
        if cfg.episode_gap_ms < 0:
            raise EmulatorError(f"emulator.episode_gap_ms: must be >= 0, got {cfg.episode_gap_ms}")
        if int(cfg.trip_burst) != cfg.trip_burst or cfg.trip_burst < 1:
            raise EmulatorError(f"emulator.trip_burst: an integer >= 1, got {cfg.trip_burst}")
        for key in ("demo_episodes", "demo_inject_episodes"):
            if int(getattr(cfg, key)) != getattr(cfg, key) or getattr(cfg, key) < 1:
                raise EmulatorError(f"emulator.{key}: an integer >= 1, got {getattr(cfg, key)}")
        if int(cfg.heartbeat_timeout) != cfg.heartbeat_timeout or cfg.heartbeat_timeout < 1:
            raise EmulatorError(f"emulator.heartbeat_timeout: an integer >= 1, got {cfg.heartbeat_timeout}")
        return cfg
