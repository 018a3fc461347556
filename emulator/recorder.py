"""Response times over the bus: inception -> trip frame on the bus -> breaker reported open, by role.

For every episode with a fault inside the protected section: the relay whose breaker cleared it is
found by walking up from the zone's owner (the owner itself: primary; an upstream relay: backup); its
response is the end of its first valid trip frame after inception, and of its breaker's first status
frame reporting 'open'. The same rule reads either the emulator's own records (``EpisodeTimes`` from
``EpisodeOutcome``) or a candump log alone (``times_from_log``: the plant's episode and fault
markers, the trip and status frames, with the trip frames' MACs checked), so the two can be compared.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from emulator.can.codec import NO_OWNER, BreakerStatus, Codec, FaultMarker, Trip
from emulator.can.errors import CanConfigError
from emulator.can.secoc import KeyStore, Verdict, Verifier

ROLES = ("primary", "backup")


@dataclass
class EpisodeTimes:
    episode: int
    owner: int                      # -1: no fault in the section
    t_inception_s: float
    trip_frame_s: np.ndarray        # (R,) end of the first valid trip frame (NaN: none)
    status_open_s: np.ndarray       # (R,) end of the first 'open' status frame (NaN: none)


def clearing(times: EpisodeTimes, parents: Sequence[int]) -> tuple[str, int] | None:
    """(role, relay) of the breaker that cleared the episode's fault, or None (no fault, not cleared)."""
    r = times.owner
    while r >= 0:
        if not math.isnan(times.status_open_s[r]):
            return ("primary" if r == times.owner else "backup"), r
        r = parents[r]
    return None


def response_ms(episodes: Iterable[EpisodeTimes], parents: Sequence[int]) -> dict:
    """``{role: {"trip_frame": [ms...], "breaker_open": [ms...], "episodes": [e...]}}``."""
    out = {role: {"trip_frame": [], "breaker_open": [], "episodes": []} for role in ROLES}
    for ep in episodes:
        c = clearing(ep, parents)
        if c is None or math.isnan(ep.t_inception_s):
            continue
        role, r = c
        out[role]["trip_frame"].append((ep.trip_frame_s[r] - ep.t_inception_s) * 1e3)
        out[role]["breaker_open"].append((ep.status_open_s[r] - ep.t_inception_s) * 1e3)
        out[role]["episodes"].append(ep.episode)
    return out


def times_from_log(frames: Iterable, n_relays: int, keys: KeyStore, window_s: float,
                   codec: Codec | None = None) -> list[EpisodeTimes]:
    """Per episode, from the frames of a log in time order (``can.LogReader``): an episode starts at
    the plant's episode marker (fault type 0), its fault at the fault marker; trip frames count only
    when their MAC and freshness check out."""
    codec = codec or Codec.default()
    verifier = Verifier(keys, window_s, codec)
    out: list[EpisodeTimes] = []
    cur = None
    for frame in frames:
        t = float(frame.timestamp)
        verdict, msg = verifier.check_frame(frame, t)
        if verdict is not Verdict.OK:
            continue
        if isinstance(msg, FaultMarker):
            if msg.fault_type == 0:
                cur = EpisodeTimes(msg.episode, -1, math.nan, np.full(n_relays, math.nan), np.full(n_relays, math.nan))
                out.append(cur)
            elif cur is not None:
                cur.owner = -1 if msg.owner == NO_OWNER else msg.owner
                cur.t_inception_s = msg.t_us * 1e-6
        elif cur is None:
            continue
        elif isinstance(msg, Trip) and math.isnan(cur.trip_frame_s[msg.node]):
            cur.trip_frame_s[msg.node] = t
        elif isinstance(msg, BreakerStatus) and msg.open and math.isnan(cur.status_open_s[msg.node]):
            cur.status_open_s[msg.node] = t
    return out


def stats_ms(x) -> dict:
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return {"median": None, "p95": None, "max": None, "n": 0}
    return {"median": round(float(np.median(x)), 3), "p95": round(float(np.percentile(x, 95)), 3),
            "max": round(float(x.max()), 3), "n": int(x.size)}


def read_candump(path) -> list:
    """Every frame (``can.Message``) of a candump ``.log`` file (python-can's CanutilsLogReader, the
    format the emulator and capture_replay.py write), read whole before any is used, so a bad line is
    found before a frame is sent. CanConfigError naming the file (and the line) if it is not one."""
    from can.io.canutils import CanutilsLogReader

    path = Path(path)
    if path.suffix != ".log":
        raise CanConfigError(f"candump log {path}: expected a .log file (candump -L format)")
    try:
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise CanConfigError(f"candump log {path}: no such file") from None
    except UnicodeDecodeError:
        raise CanConfigError(f"candump log {path}: not text (a candump .log is ASCII)") from None
    except OSError as exc:
        raise CanConfigError(f"candump log {path}: cannot read it ({exc.strerror})") from None
    frames = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            frames += list(CanutilsLogReader(io.StringIO(line)))
        except (ValueError, IndexError):
            shown = line.strip()
            shown = shown if len(shown) <= 40 else shown[:40] + "..."
            raise CanConfigError(f"candump log {path}, line {n}: not a frame '(TIME) CHANNEL ID#DATA' "
                                 f"({shown!r})") from None
    return frames
