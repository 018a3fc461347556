"""Timing model of one classic CAN bus: each frame's real on-wire length (bit stuffing over its
computed CRC-15), arbitration by identifier among the frames pending when the bus goes idle, queueing
delay, and hooks for frame loss and corruption. Deterministic: the same frames queued at the same
simulated instants give the same transmissions.

On-wire length of a classic data frame (ISO 11898-1), in bits:

    SOF 1, identifier 11 (extended: 11, SRR 1, IDE 1, 18), RTR 1, IDE 1 (extended: r1 1), r0 1, DLC 4,
    data 8 n, CRC 15                          -- stuffed: after 5 equal bits one complementary bit
                                                 (which starts the next run), counted over SOF..CRC
    CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7, intermission 3   -- never stuffed

so an 8-byte standard frame is 111 bits plus 0..24 stuff bits. A frame's end time is the end of its
intermission: the instant the next frame may start (receivers accept it at the end of EOF, 3 bit
times, 6 us at 500 kbit/s, earlier).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np

from emulator.can.codec import Payload

DEFAULT_BITRATE = 500_000  # bit/s
CRC15_POLY = 0x4599        # x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1
CRC_BITS = 15
STUFF_RUN = 5              # equal bits after which a stuff bit is inserted
STD_ID_BITS = 11
EXT_ID_BITS = 18           # the extended identifier's low part (29 bits in all)
DLC_BITS = 4
MAX_DATA = 8               # classic CAN
TRAILER_BITS = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, intermission

Hook = Callable[[can.Message, np.random.Generator], bool]


def _msb_bits(value: int, n: int) -> list[int]:
    return [(value >> (n - 1 - i)) & 1 for i in range(n)]


def crc15(bits: list[int]) -> int:
    """CAN's CRC-15 (polynomial 0x4599, initial value 0) of a bit sequence, first bit first: the
    bit-serial shift register of ISO 11898-1."""
    crc = 0
    for b in bits:
        fb = b ^ ((crc >> (CRC_BITS - 1)) & 1)
        crc = (crc << 1) & ((1 << CRC_BITS) - 1)
        if fb:
            crc ^= CRC15_POLY
    return crc


_CRC_TABLE = tuple(crc15(_msb_bits(i, 8)) for i in range(256))  # the register after byte i from 0


def _crc15_int(value: int, n_bits: int) -> int:
    """crc15 of the n_bits-bit big-endian integer ``value``, a byte at a time: with the initial value
    0, leading zero bits leave the register at 0, so the bits are left-padded to whole bytes."""
    crc = 0
    for byte in value.to_bytes((n_bits + 7) // 8, "big"):
        crc = ((crc << 8) & ((1 << CRC_BITS) - 1)) ^ _CRC_TABLE[((crc >> (CRC_BITS - 8)) ^ byte) & 0xFF]
    return crc


def _stuff_walk(state: tuple[int, int], bits) -> tuple[tuple[int, int], int]:
    """The transmitter's stuffing over ``bits`` from ``state`` = (last bit on the wire, length of its
    run; (-1, 0) at the start): after every run of 5 equal bits a complementary bit, which itself starts
    the next run. Returns the state after them and the stuff bits inserted."""
    (prev, run), n = state, 0
    for b in bits:
        if b == prev:
            run += 1
        else:
            prev, run = b, 1
        if run == STUFF_RUN:
            n += 1
            prev, run = 1 - b, 1
    return (prev, run), n


def stuff_bits(bits: list[int]) -> int:
    """How many stuff bits a transmitter inserts into ``bits`` (the bit-serial definition)."""
    return _stuff_walk((-1, 0), bits)[1]


# _stuff_walk a byte at a time: states numbered, (state, byte) -> (next state, stuff bits), MSB first
_STUFF_STATES = [(-1, 0)] + [(b, r) for b in (0, 1) for r in range(1, STUFF_RUN)]
_STUFF_INDEX = {st: i for i, st in enumerate(_STUFF_STATES)}


def _stuff_table(width: int) -> tuple[tuple[int, int], ...]:
    out = []
    for st in _STUFF_STATES:
        for v in range(1 << width):
            nxt, n = _stuff_walk(st, _msb_bits(v, width))
            out.append((_STUFF_INDEX[nxt], n))
    return tuple(out)


_STUFF_BYTE = _stuff_table(8)   # index state * 256 + byte
_STUFF_BIT = _stuff_table(1)    # index state * 2 + bit


def _stuff_count(value: int, n_bits: int) -> int:
    """stuff_bits of the n_bits-bit big-endian integer ``value``: its leading n_bits % 8 bits one by
    one, then a byte at a time."""
    lead = n_bits % 8
    state = n = 0
    for i in range(lead):
        state, k = _STUFF_BIT[2 * state + ((value >> (n_bits - 1 - i)) & 1)]
        n += k
    for byte in (value & ((1 << (n_bits - lead)) - 1)).to_bytes((n_bits - lead) // 8, "big"):
        state, k = _STUFF_BYTE[256 * state + byte]
        n += k
    return n


def header_bits(arbitration_id: int, data: bytes, is_extended: bool = False) -> list[int]:
    """The unstuffed bits SOF .. last data bit of a classic data frame (what the CRC covers)."""
    value, n = _header(arbitration_id, data, is_extended)
    return _msb_bits(value, n)


def _header(arbitration_id: int, data: bytes, is_extended: bool) -> tuple[int, int]:
    """header_bits as (big-endian integer, number of bits)."""
    if not 0 <= len(data) <= MAX_DATA:
        raise ValueError(f"classic CAN carries 0..{MAX_DATA} data bytes, got {len(data)}")
    if is_extended:
        if not 0 <= arbitration_id < 1 << (STD_ID_BITS + EXT_ID_BITS):
            raise ValueError(f"extended id 0x{arbitration_id:X} outside 29 bits")
        # SOF 0, base id, SRR 1, IDE 1, low id, RTR 0, r1 0, r0 0
        low = arbitration_id & ((1 << EXT_ID_BITS) - 1)
        value = (((arbitration_id >> EXT_ID_BITS) << 2 | 0b11) << EXT_ID_BITS | low) << 3
        n = 1 + STD_ID_BITS + 2 + EXT_ID_BITS + 3
    else:
        if not 0 <= arbitration_id < 1 << STD_ID_BITS:
            raise ValueError(f"standard id 0x{arbitration_id:X} outside 11 bits")
        value, n = arbitration_id << 3, 1 + STD_ID_BITS + 3  # SOF 0, id, RTR 0, IDE 0, r0 0
    value = (value << DLC_BITS | len(data)) << (8 * len(data)) | int.from_bytes(data, "big")
    return value, n + DLC_BITS + 8 * len(data)


def frame_bits(arbitration_id: int, data: bytes, is_extended: bool = False) -> int:
    """The on-wire length in bits of a classic data frame, stuff bits and intermission included."""
    return _frame_bits(arbitration_id, bytes(data), bool(is_extended))


def _frame_bits(arbitration_id: int, data: bytes, is_extended: bool) -> int:
    value, n = _header(arbitration_id, data, is_extended)
    return n + CRC_BITS + _stuff_count(value << CRC_BITS | _crc15_int(value, n), n + CRC_BITS) + TRAILER_BITS


def frame_time_s(bits: int, bitrate: float = DEFAULT_BITRATE) -> float:
    """Seconds ``bits`` occupy the bus at ``bitrate`` bit/s."""
    if not bitrate > 0:
        raise ValueError(f"bitrate must be > 0 bit/s, got {bitrate!r}")
    return bits / bitrate


def message_bits(frame: can.Message) -> int:
    """frame_bits of a python-can Message (a classic data frame)."""
    if frame.is_error_frame or frame.is_remote_frame or frame.is_fd:
        raise ValueError("the timing model covers classic data frames only")
    return _frame_bits(frame.arbitration_id, bytes(frame.data), bool(frame.is_extended_id))


@dataclass(frozen=True)
class Transmission:
    """One frame's passage: queued at ``t_queue_s``, on the bus from ``t_start_s`` to ``t_end_s``
    (``frame.timestamp`` is ``t_end_s``). ``lost``: dropped before the bus (no bus time, start = end =
    queue); ``corrupted``: occupied the bus, then discarded by every receiver (CRC error)."""

    frame: can.Message
    sender: str
    t_queue_s: float
    t_start_s: float
    t_end_s: float
    lost: bool = False
    corrupted: bool = False

    @property
    def queue_delay_s(self) -> float:
        return self.t_start_s - self.t_queue_s

    @property
    def delivered(self) -> bool:
        return not (self.lost or self.corrupted)


@dataclass
class _Pending:
    t_queue_s: float
    seq: int
    frame: can.Message
    sender: str
    key: tuple[int, int, int]
    duration_s: float         # on the bus, at the timeline's bit rate


def _arbitration_key(frame: can.Message) -> tuple[int, int, int]:
    """Lower wins: the base identifier, then standard (IDE dominant) before extended, then the
    extended identifier's low part, as the bitwise arbitration decides."""
    if frame.is_extended_id:
        return frame.arbitration_id >> EXT_ID_BITS, 1, frame.arbitration_id & ((1 << EXT_ID_BITS) - 1)
    return frame.arbitration_id, 0, 0


class BusTimeline:
    """Discrete-event model of one bus. Queue frames at non-decreasing simulated instants (never
    before the last ``run_until``); ``run_until(t)`` returns every transmission that has ended by t.

    When the bus goes idle, every frame queued by then contends and the lowest identifier wins (ties:
    the first queued); a frame queued while the bus is idle starts at once. ``loss(frame, rng)`` is
    asked once per frame as it is queued (True: dropped before the bus), ``corrupt(frame, rng)`` once
    per frame as it wins arbitration (True: sent, then discarded by receivers); no retransmission
    follows either (a controller in one-shot mode). ``rng`` is the timeline's own generator, seeded.
    """

    def __init__(self, bitrate: float = DEFAULT_BITRATE, loss: Hook | None = None, corrupt: Hook | None = None,
                 seed: int = 0):
        frame_time_s(1, bitrate)  # validates
        self.bitrate = bitrate
        self.loss = loss
        self.corrupt = corrupt
        self.rng = np.random.default_rng(seed)
        self.now_s = 0.0
        self._free_s = 0.0
        self._seq = 0
        self._pending: list[_Pending] = []
        self._next: tuple | None = None          # _next_start's answer, None: to be found
        self._current: Transmission | None = None
        self._lost: list[Transmission] = []
        self._busy: list[tuple[float, float]] = []
        self.counts = {"queued": 0, "sent": 0, "lost": 0, "corrupted": 0}

    def queue(self, frame: can.Message, t_s: float, sender: str) -> None:
        """Hand ``frame`` to the bus at simulated ``t_s`` from node ``sender``."""
        if not t_s >= self.now_s:
            raise ValueError(f"queue at {t_s!r} s: the timeline has already run to {self.now_s} s")
        duration_s = frame_time_s(message_bits(frame), self.bitrate)  # validates before anything is recorded
        self.counts["queued"] += 1
        if self.loss is not None and self.loss(frame, self.rng):
            self.counts["lost"] += 1
            self._lost.append(Transmission(_stamped(frame, t_s), sender, t_s, t_s, t_s, lost=True))
            return
        self._pending.append(_Pending(t_s, self._seq, frame, sender, _arbitration_key(frame), duration_s))
        self._seq += 1
        self._next = None

    def _next_start(self) -> tuple[float, _Pending] | None:
        """(start, frame) of the next transmission to start as things stand (kept until the pending
        frames or the bus's free time change)."""
        if self._next is None:
            self._next = (self._find_next(),)
        return self._next[0]

    def _find_next(self) -> tuple[float, _Pending] | None:
        pending = self._pending
        if not pending:
            return None
        start = max(self._free_s, min([p.t_queue_s for p in pending]))
        winner = None
        for p in pending:        # lowest id; ties: the earliest queued, then the first (pending is in seq order)
            if p.t_queue_s <= start and (winner is None or (p.key, p.t_queue_s) < (winner.key, winner.t_queue_s)):
                winner = p
        return start, winner

    def next_end(self) -> float | None:
        """The end time of the next transmission to finish if nothing more is queued before it starts
        (None with nothing in flight or pending)."""
        if self._current is not None:
            return self._current.t_end_s
        nxt = self._next_start()
        if nxt is None:
            return None
        start, p = nxt
        return start + p.duration_s

    def run_until(self, t_s: float) -> list[Transmission]:
        """Advance to ``t_s``: every transmission (and lost frame) that ended by then, in end order. A
        frame is committed to the bus only once its start lies before ``t_s``, so frames queued at
        ``t_s`` still contend with it."""
        if not t_s >= self.now_s:
            raise ValueError(f"run_until({t_s!r}): the timeline has already run to {self.now_s} s")
        out = []
        if self._lost:
            out = [tr for tr in self._lost if tr.t_end_s <= t_s]
            self._lost = [tr for tr in self._lost if tr.t_end_s > t_s]
        while True:
            if self._current is not None:
                if self._current.t_end_s > t_s:
                    break
                out.append(self._current)
                self._current = None
            nxt = self._next_start()
            if nxt is None or nxt[0] >= t_s:
                break
            start, p = nxt
            self._pending.remove(p)
            self._next = None
            end = start + p.duration_s
            bad = bool(self.corrupt is not None and self.corrupt(p.frame, self.rng))
            self.counts["sent"] += 1
            self.counts["corrupted"] += bad
            self._current = Transmission(_stamped(p.frame, end), p.sender, p.t_queue_s, start, end, corrupted=bad)
            self._busy.append((start, end))
            self._free_s = end
        self.now_s = t_s
        out.sort(key=lambda tr: tr.t_end_s)
        return out

    def bus_load(self, t0_s: float, t1_s: float) -> float:
        """Fraction of [t0_s, t1_s] the bus was busy (frames committed so far)."""
        if not t1_s > t0_s:
            raise ValueError(f"bus_load: need t1_s > t0_s, got [{t0_s}, {t1_s}]")
        busy = sum(max(0.0, min(e, t1_s) - max(s, t0_s)) for s, e in self._busy)
        return busy / (t1_s - t0_s)


def _stamped(frame: can.Message, t_s: float) -> can.Message:
    return can.Message(timestamp=t_s, arbitration_id=frame.arbitration_id, data=Payload(frame.data),
                       is_extended_id=frame.is_extended_id, dlc=frame.dlc, channel=frame.channel)
