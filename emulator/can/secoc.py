"""Authenticated trip and breaker-status frames in the manner of AUTOSAR SecOC: per-node AES-128 keys,
a freshness value (FV) and an AES-CMAC truncated to 32 bits (``cryptography``'s CMAC; no crypto here).

Freshness value, 32 bits: (sender's clock in ms, 24 bits) << 8 | (sequence within that ms, 8 bits).
A sender's FV rises strictly per frame kind, even for several frames in one ms (the sequence counts
them; past 255 the FV runs into the next ms). The frame carries the FV's low 24 bits (the ms modulo
65 536 and the sequence); the receiver takes the full FV whose ms is nearest its own clock (within
+-32.768 s) and checks

    MAC = AES-CMAC(key of the sender, id (2 bytes, big-endian) || authentic bytes || full FV
    (4 bytes, big-endian)), first 32 bits.

Checks, in order: the MAC (so a forged frame counts as ``mac``); the FV above the last one accepted
from that sender and frame kind (``replay``); the FV's ms within ``window_s`` of the receiver's clock
(``stale``). A frame older than the reconstruction range gets the wrong full FV and fails the MAC.

Key file (TOML), one key per node, 32 hex digits, by relay name::

    [keys]            # each relay's key: its trip frames
    R1 = "000102030405060708090a0b0c0d0e0f"
    [breaker_keys]    # each relay's breaker's key: its status frames
    R1 = "..."
"""

from __future__ import annotations

import enum
import math
import os
import tomllib
from collections.abc import Callable, Mapping, Sequence

import can
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from emulator.can.codec import FV_TX_BITS, MAC_BITS, BreakerStatus, Codec, FrameKind, Trip, check_relay_count
from emulator.can.errors import CanConfigError, MalformedFrame

DEFAULT_WINDOW_S = 0.020   # freshness acceptance window (a config value the emulator passes)
KEY_BYTES = 16             # AES-128
SEQ_BITS = 8               # sequence within one ms
FV_BITS = 32               # the full freshness value
MS_PER_S = 1000
_TX_MS_BITS = FV_TX_BITS - SEQ_BITS           # ms bits the frame carries (16)
_FV_MASK = (1 << FV_BITS) - 1
_TX_MASK = (1 << FV_TX_BITS) - 1
_SEQ_MASK = (1 << SEQ_BITS) - 1
_TABLES = {FrameKind.TRIP: "keys", FrameKind.BRK_STATUS: "breaker_keys"}  # key-file table per sender kind


class Verdict(enum.Enum):
    """A received secured frame's fate; every value but OK is a rejection, counted under its value."""

    OK = "ok"
    MAC = "mac"
    REPLAY = "replay"
    STALE = "stale"
    MALFORMED = "malformed"


def _clock_ms(t_s: float) -> int:
    return math.floor(t_s * MS_PER_S)


class KeyStore:
    """Per-node 16-byte keys for the relays of one section, in the section's order (node index k is
    ``relays[k]``): relay k's key authenticates its trip frames, its breaker's key the status frames."""

    def __init__(self, relays: Sequence[str], keys: Mapping[str, bytes], breaker_keys: Mapping[str, bytes],
                 source: str = "key store"):
        relays = tuple(relays)
        check_relay_count(len(relays))
        if len(set(relays)) != len(relays) or not all(isinstance(r, str) and r for r in relays):
            raise CanConfigError(f"{source}: relay names must be distinct non-empty strings, got {list(relays)}")
        self.relays = relays
        self.source = source
        by_kind: dict[FrameKind, tuple[bytes, ...]] = {}
        seen: dict[bytes, str] = {}
        for kind, table in ((FrameKind.TRIP, keys), (FrameKind.BRK_STATUS, breaker_keys)):
            name = _TABLES[kind]
            extra = sorted(set(table) - set(relays))
            if extra:
                raise CanConfigError(f"{source}: [{name}] {extra[0]} is not a relay of this section "
                                     f"({', '.join(relays)})")
            out = []
            for r in relays:
                if r not in table:
                    raise CanConfigError(f"{source}: [{name}] has no key for relay {r}")
                k = table[r]
                if not isinstance(k, bytes) or len(k) != KEY_BYTES:
                    raise CanConfigError(f"{source}: [{name}] {r} is not a {KEY_BYTES}-byte key")
                if k in seen:
                    raise CanConfigError(f"{source}: [{name}] {r} is the same key as {seen[k]} "
                                         f"(every node needs its own)")
                seen[k] = f"[{name}] {r}"
                out.append(k)
            by_kind[kind] = tuple(out)
        self._keys = by_kind
        # a fresh CMAC context per key, copied for every MAC (cheaper than making one each time)
        self._cmac = {kind: tuple(CMAC(algorithms.AES(k)) for k in ks) for kind, ks in by_kind.items()}

    def key(self, kind: FrameKind, node: int) -> bytes | None:
        """The key of the sender of ``kind`` frames for bay ``node``; None if there is none."""
        ks = self._keys.get(kind)
        if ks is None:
            raise ValueError(f"{kind.value} frames are not secured")
        return ks[node] if isinstance(node, int) and 0 <= node < len(ks) else None

    def mac(self, kind: FrameKind, node: int, frame_id: int, authentic: bytes, fv: int) -> int | None:
        """The truncated MAC (32 bits) of a secured frame with the full freshness value ``fv``; None if
        the bay has no key."""
        if self.key(kind, node) is None:
            return None
        c = self._cmac[kind][node].copy()
        c.update(frame_id.to_bytes(2, "big") + authentic + (fv & _FV_MASK).to_bytes(4, "big"))
        return int.from_bytes(c.finalize()[: MAC_BITS // 8], "big")

    @classmethod
    def load(cls, path: str | os.PathLike, relays: Sequence[str]) -> KeyStore:
        """Read a key file (module docstring) for the section's ``relays``. Every problem is a
        CanConfigError naming the file and what is wrong."""
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except FileNotFoundError:
            raise CanConfigError(f"key file not found: {path}") from None
        except tomllib.TOMLDecodeError as exc:
            raise CanConfigError(f"key file {path} is not valid TOML: {exc}") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise CanConfigError(f"key file {path}: cannot read it ({exc})") from None
        where = f"key file {path}"
        unknown = sorted(set(doc) - set(_TABLES.values()))
        if unknown:
            raise CanConfigError(f"{where}: unknown entry {unknown[0]!r} (expected [keys] and [breaker_keys])")
        tables = []
        for name in _TABLES.values():
            t = doc.get(name)
            if not isinstance(t, dict):
                raise CanConfigError(f"{where}: no [{name}] table")
            out = {}
            for r, v in t.items():
                if not isinstance(v, str) or len(v) != 2 * KEY_BYTES or not _is_hex(v):
                    raise CanConfigError(f"{where}: [{name}] {r} is not {2 * KEY_BYTES} hex digits")
                out[r] = bytes.fromhex(v)
            tables.append(out)
        return cls(relays, tables[0], tables[1], source=where)

    @classmethod
    def generate(cls, relays: Sequence[str], rng_bytes: Callable[[int], bytes] = os.urandom) -> KeyStore:
        """Fresh keys for every relay and breaker of the section. ``rng_bytes(n)`` returns n random
        bytes (os.urandom; a seeded generator's ``randbytes`` for a reproducible run)."""
        keys = {r: bytes(rng_bytes(KEY_BYTES)) for r in relays}
        breaker_keys = {r: bytes(rng_bytes(KEY_BYTES)) for r in relays}
        return cls(relays, keys, breaker_keys, source="generated keys")

    def to_toml(self) -> str:
        """The key file text (module docstring's format)."""
        lines = ["# nestrelay SecOC keys: AES-128, one per node, by relay name.",
                 "# [keys]: each relay's (its trip frames); [breaker_keys]: its breaker's (its status frames)."]
        for kind, name in _TABLES.items():
            lines.append("")
            lines.append(f"[{name}]")
            lines += [f'{_toml_key(r)} = "{k.hex()}"' for r, k in zip(self.relays, self._keys[kind], strict=True)]
        return "\n".join(lines) + "\n"


def _is_hex(s: str) -> bool:
    return all(c in "0123456789abcdefABCDEF" for c in s)


def _toml_key(name: str) -> str:
    bare = all(c.isascii() and (c.isalnum() or c in "-_") for c in name)
    return name if bare else '"' + name.replace("\\", "\\\\").replace('"', '\\"') + '"'


class Sealer:
    """The sending side of one bay ``node``: relay ``node``'s trip frames and its breaker's status
    frames, each kind with its sender's key and its own strictly rising freshness value."""

    def __init__(self, node: int, keys: KeyStore, codec: Codec | None = None):
        if keys.key(FrameKind.TRIP, node) is None:
            raise CanConfigError(f"{keys.source}: no node {node!r} (the section has {len(keys.relays)} relays)")
        self.node = node
        self.keys = keys
        self.codec = codec or Codec.default()
        self._last: dict[FrameKind, int] = {}

    def seal(self, msg: Trip | BreakerStatus, t_s: float) -> Trip | BreakerStatus:
        """``msg`` with its freshness value (low 24 bits) and MAC, sent at ``t_s`` on the sender's clock."""
        if not isinstance(msg, Trip | BreakerStatus):
            raise TypeError(f"only trip and breaker-status frames are sealed, got {msg!r}")
        if msg.node != self.node:
            raise ValueError(f"sealer of node {self.node} cannot seal {msg.kind.value} of node {msg.node}")
        if not t_s >= 0.0:
            raise ValueError(f"seal: the clock must be >= 0 s, got {t_s!r}")
        fv = max(_clock_ms(t_s) << SEQ_BITS, self._last.get(msg.kind, -1) + 1)
        self._last[msg.kind] = fv
        mac = self.keys.mac(msg.kind, msg.node, self.codec.frame_id(msg.kind, msg.node),
                            self.codec.authentic_bytes(msg), fv)
        return type(msg)(**{**msg.__dict__, "fv": fv & _TX_MASK, "mac": mac})


class Verifier:
    """The receiving side: checks secured frames from any bay and counts rejections by kind."""

    def __init__(self, keys: KeyStore, window_s: float = DEFAULT_WINDOW_S, codec: Codec | None = None):
        reach_s = (1 << (_TX_MS_BITS - 1)) / MS_PER_S
        if not 0.0 < window_s < reach_s:
            raise CanConfigError(f"secoc window_s = {window_s!r}: must be > 0 and below the freshness "
                                 f"value's reconstruction range ({reach_s} s)")
        self.keys = keys
        self.window_s = window_s
        self.codec = codec or Codec.default()
        self._last: dict[tuple[FrameKind, int], int] = {}
        self.accepted = 0
        self.rejected: dict[str, int] = {v.value: 0 for v in Verdict if v is not Verdict.OK}

    def _count(self, v: Verdict) -> Verdict:
        if v is Verdict.OK:
            self.accepted += 1
        else:
            self.rejected[v.value] += 1
        return v

    def verify(self, msg: Trip | BreakerStatus, t_rx_s: float) -> Verdict:
        """The verdict on a decoded secured frame received at ``t_rx_s`` (receiver's clock); an OK frame
        becomes the last accepted of its sender and kind."""
        if not isinstance(msg, Trip | BreakerStatus):
            raise TypeError(f"only trip and breaker-status frames are verified, got {msg!r}")
        return self._verify(msg, None, t_rx_s)

    def _verify(self, msg: Trip | BreakerStatus, authentic: bytes | None, t_rx_s: float) -> Verdict:
        """verify, with the frame's authentic bytes when they are at hand (None: encode them)."""
        if not (isinstance(msg.fv, int) and 0 <= msg.fv <= _TX_MASK and isinstance(msg.mac, int)
                and 0 <= msg.mac < (1 << MAC_BITS)):
            return self._count(Verdict.MALFORMED)
        if not (isinstance(msg.node, int) and 0 <= msg.node < len(self.keys.relays)):
            return self._count(Verdict.MAC)  # no such bay: nobody can authenticate it
        if authentic is None:
            authentic = self.codec.authentic_bytes(msg)
        rx_ms = _clock_ms(t_rx_s)
        d_ms = ((msg.fv >> SEQ_BITS) - rx_ms) % (1 << _TX_MS_BITS)
        if d_ms >= 1 << (_TX_MS_BITS - 1):
            d_ms -= 1 << _TX_MS_BITS
        fv_ms = rx_ms + d_ms
        fv = (fv_ms << SEQ_BITS) | (msg.fv & _SEQ_MASK)
        if self.keys.mac(msg.kind, msg.node, self.codec.frame_id(msg.kind, msg.node), authentic, fv) != msg.mac:
            return self._count(Verdict.MAC)
        sender = (msg.kind, msg.node)
        if sender in self._last and fv <= self._last[sender]:
            return self._count(Verdict.REPLAY)
        if abs(t_rx_s - fv_ms / MS_PER_S) > self.window_s:
            return self._count(Verdict.STALE)
        self._last[sender] = fv
        return self._count(Verdict.OK)

    def check_frame(self, frame: can.Message, t_rx_s: float):
        """Decode and, for a secured kind, verify a received frame: (verdict, message or None). A frame
        that does not decode is MALFORMED (counted); unsecured kinds (heartbeat, fault marker,
        monitor) carry no authenticator and come back OK without counting."""
        try:
            msg = self.codec.decode(frame)
        except MalformedFrame:
            return self._count(Verdict.MALFORMED), None
        if not msg.kind.secured:
            return Verdict.OK, msg
        # decode checked the reserved bits, so the received authentic bytes are the encoded ones
        return self._verify(msg, bytes(frame.data)[: self.codec.authentic_length(msg.kind)], t_rx_s), msg
