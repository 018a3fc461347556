"""Typed protection messages and their CAN frames, encoded and decoded with cantools from the one DBC
(``emulator/can/nestrelay.dbc``, loaded once, on first use).

Every DBC message is one of the kinds below; per-bay kinds are named ``<STEM>_<k>`` for the relay (bay)
index k = 0..7 in the section's order, and each DBC signal is the same-named field of the message's
dataclass (the trip's ``CMD`` is the constant 1). Loading the DBC checks that this holds, that trips
alone use the identifiers reserved to them, and the secured frames' layout (authentic bytes, then the
24-bit freshness value, then the 32-bit MAC, both big-endian), so Python and the DBC cannot drift
apart. ``decode`` accepts only what a DBC frame describes; anything else raises
:class:`~emulator.can.errors.MalformedFrame` (never another exception) for the receiver to count.
"""

from __future__ import annotations

import enum
import functools
import operator
import os
from dataclasses import dataclass, fields
from typing import ClassVar

import can

from emulator.can.errors import CanConfigError, MalformedFrame

DBC_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "nestrelay.dbc")
MAX_RELAYS = 8                      # bays in the frame table (node index 0..7)
TRIP_RESERVED_IDS = range(0x000, 0x020)  # the highest-priority identifiers, reserved to trip frames
MONITOR_IDS = range(0x020, 0x030)   # the monitoring node; 0x020 is the highest a non-trip node may use
FV_TX_BITS = 24                     # freshness-value bits carried in a secured frame
MAC_BITS = 32                       # truncated MAC bits carried in a secured frame
NO_OWNER = 255                      # FaultMarker.owner of a fault outside the section (or none)
STD_ID_MAX = 0x7FF                  # classic CAN 11-bit identifier
# Signals that change from one frame to the next of the same sender (the heartbeat's alive counter, a
# secured frame's freshness value and MAC): byte-aligned in the DBC, so the codec writes and reads them
# directly around a cached cantools encoding of the frame's other signals (its template).
VOLATILE_SIGNALS = ("ALIVE", "FV", "MAC")


class FrameKind(enum.Enum):
    """The frame kinds; the value is the DBC message name (per-bay kinds: ``<value>_<k>``)."""

    TRIP = "TRIP"
    BRK_STATUS = "BRK_STATUS"
    HEARTBEAT = "HB"
    FAULT_MARKER = "FAULT_MARKER"
    MONITOR = "MONITOR"

    @property
    def per_node(self) -> bool:
        return self in (FrameKind.TRIP, FrameKind.BRK_STATUS, FrameKind.HEARTBEAT)

    @property
    def secured(self) -> bool:
        """Carries a freshness value and a MAC (the frames that can open a breaker or report one)."""
        return self in (FrameKind.TRIP, FrameKind.BRK_STATUS)


@dataclass(frozen=True)
class Trip:
    """Relay ``node``'s trip command to its breaker. ``backstop``: the trip is the step backstop's.
    ``fv``: the low 24 bits of the freshness value, ``mac``: the truncated MAC (both set by a Sealer)."""

    kind: ClassVar[FrameKind] = FrameKind.TRIP
    node: int
    backstop: bool = False
    fv: int = 0
    mac: int = 0


@dataclass(frozen=True)
class BreakerStatus:
    """Breaker ``node``'s position; ``failed``: it was commanded to open and did not."""

    kind: ClassVar[FrameKind] = FrameKind.BRK_STATUS
    node: int
    open: bool
    failed: bool = False
    fv: int = 0
    mac: int = 0


@dataclass(frozen=True)
class Heartbeat:
    """Relay ``node``'s heartbeat: counter machine (counter 0..9, active, tripped), the rule flags of
    its last step, and an alive counter (+1 per heartbeat, modulo 256). Not authenticated."""

    kind: ClassVar[FrameKind] = FrameKind.HEARTBEAT
    node: int
    counter: int
    active: bool
    tripped: bool
    supervised: bool = False
    interlocked: bool = False
    held: bool = False
    backstop: bool = False
    declined: bool = False
    kept: bool = False
    alive: int = 0


@dataclass(frozen=True)
class FaultMarker:
    """The plant's fault inception marker (measurement only: relays never read it). ``fault_type``: the
    plant's FaultType code (0 NONE, 1 AG .. 10 ABC, 11 ABCG); ``t_us``: inception in microseconds of simulated
    time; ``episode``: episode index modulo 65536; ``owner``: the relay (node) whose primary zone holds
    the fault, NO_OWNER for none (outside the section). Fault type 0 marks an episode's start."""

    kind: ClassVar[FrameKind] = FrameKind.FAULT_MARKER
    fault_type: int
    t_us: int
    episode: int
    owner: int = NO_OWNER


@dataclass(frozen=True)
class Monitor:
    """A monitoring node's frame: an opaque 64-bit payload, below every trip in priority."""

    kind: ClassVar[FrameKind] = FrameKind.MONITOR
    data: int = 0


class Payload(bytearray):
    """A frame's data bytes. python-can's virtual bus deep-copies every message for each receiver; a
    plain bytearray goes through the copy module's generic reduce path, this copies itself directly."""

    __slots__ = ()

    def __deepcopy__(self, memo) -> Payload:
        return Payload(self)


CanMessage = Trip | BreakerStatus | Heartbeat | FaultMarker | Monitor
_CLASSES: dict[FrameKind, type] = {c.kind: c for c in (Trip, BreakerStatus, Heartbeat, FaultMarker, Monitor)}
_CONSTANTS: dict[FrameKind, dict[str, int]] = {FrameKind.TRIP: {"CMD": 1}}


@dataclass(frozen=True)
class _Frame:
    """One DBC message bound to its dataclass."""

    kind: FrameKind
    node: int
    frame_id: int
    name: str
    length: int
    message: object                      # cantools Message
    fields: tuple[tuple[str, str, bool], ...]  # (signal, field, is_bool)
    ranges: tuple[tuple[str, int, int], ...]   # (signal, minimum, maximum) of the raw value
    used_mask: int                       # bits any signal occupies (little-endian int of the payload)
    auth_len: int                        # secured frames: authentic bytes before the FV; else 0
    # the VOLATILE_SIGNALS of the frame: (field, minimum, maximum, first byte, bytes, byte order)
    volatile: tuple[tuple[str, int, int, int, int, str], ...]
    stable: tuple[str, ...]              # the fields of the other signals (what a template is made of)


def check_relay_count(n_relays: int) -> None:
    """Refuse a feeder section with more relays than the frame table has bays."""
    if n_relays > MAX_RELAYS:
        raise CanConfigError(f"the feeder section has {n_relays} relays; the CAN frame table (nestrelay.dbc) "
                             f"has room for {MAX_RELAYS} (node index 0..{MAX_RELAYS - 1})")


class Codec:
    """Encode typed messages to python-can Messages and decode them back, through cantools."""

    def __init__(self, dbc_path: str = DBC_PATH):
        import cantools

        self.dbc_path = dbc_path
        try:
            self.db = cantools.database.load_file(dbc_path, strict=True)
        except OSError as exc:
            raise CanConfigError(f"{dbc_path}: cannot read the DBC ({exc.strerror})") from None
        except (cantools.database.UnsupportedDatabaseFormatError, ValueError) as exc:
            raise CanConfigError(f"{dbc_path}: not a loadable DBC: {str(exc).splitlines()[0]}") from None
        self._by_id: dict[int, _Frame] = {}
        self._by_key: dict[tuple[FrameKind, int], _Frame] = {}
        # frames with volatile signals: (id, stable values) -> template; (id, template) -> stable fields.
        # Bounded: the stable signals of those frames are flags and small counters.
        self._templates: dict[tuple, bytes] = {}
        self._decoded: dict[tuple, dict] = {}
        for m in self.db.messages:
            f = self._bind(m)
            self._by_id[f.frame_id] = f
            self._by_key[(f.kind, f.node)] = f
        for kind in FrameKind:
            want = set(range(MAX_RELAYS)) if kind.per_node else {0}
            have = {n for (k, n) in self._by_key if k is kind}
            if have != want:
                raise CanConfigError(f"{dbc_path}: {kind.value} frames for nodes {sorted(have)}, "
                                     f"expected {sorted(want)}")

    @classmethod
    @functools.cache
    def default(cls) -> Codec:
        """The codec of the package's DBC, loaded once."""
        return cls()

    def _bind(self, m) -> _Frame:
        where = f"{self.dbc_path}: {m.name}"
        kind, node = _parse_name(m.name, where)
        if m.is_extended_frame or m.frame_id > STD_ID_MAX:
            raise CanConfigError(f"{where}: not an 11-bit identifier")
        if (m.frame_id in TRIP_RESERVED_IDS) != (kind is FrameKind.TRIP):
            raise CanConfigError(f"{where}: id 0x{m.frame_id:03X}; 0x000-0x01F are reserved to trip frames, "
                                 f"and only to them")
        if (m.frame_id in MONITOR_IDS) != (kind is FrameKind.MONITOR):
            raise CanConfigError(f"{where}: id 0x{m.frame_id:03X}; 0x020-0x02F belong to the monitoring node")
        cls = _CLASSES[kind]
        consts = _CONSTANTS.get(kind, {})
        want = {f.name.upper(): f for f in fields(cls) if f.name != "node"}
        sigs = {s.name: s for s in m.signals}
        if set(sigs) != set(want) | set(consts):
            raise CanConfigError(f"{where}: signals {sorted(sigs)}, expected {sorted(set(want) | set(consts))}")
        bound, ranges = [], []
        for s in m.signals:
            if s.is_signed or s.scale != 1 or s.offset != 0 or s.minimum is None or s.maximum is None:
                raise CanConfigError(f"{where}.{s.name}: must be unsigned, scale 1, offset 0, with a range")
            lo, hi = int(s.minimum), int(s.maximum)
            if not 0 <= lo <= hi < (1 << s.length):
                raise CanConfigError(f"{where}.{s.name}: range {lo}..{hi} does not fit {s.length} bits")
            ranges.append((s.name, lo, hi))
            if s.name in want:
                bound.append((s.name, want[s.name].name, want[s.name].type == "bool"))
        masks = {s.name: _signal_mask(m, s.name) for s in m.signals}
        auth_len = _secured_layout(m, masks, where) if kind.secured else 0
        used = 0
        for v in masks.values():
            used |= v
        field_of = {sig: fld for sig, fld, _ in bound}
        volatile = tuple((field_of[s.name], int(s.minimum), int(s.maximum), *_byte_placement(m, s, where))
                         for s in m.signals if s.name in VOLATILE_SIGNALS)
        vol_fields = {v[0] for v in volatile}
        stable = tuple(fld for _, fld, _ in bound if fld not in vol_fields)
        return _Frame(kind, node, m.frame_id, m.name, m.length, m, tuple(bound), tuple(ranges), used, auth_len,
                      volatile, stable)

    # ------------------------------------------------------------------ lookups

    def frame_id(self, kind: FrameKind, node: int = 0) -> int:
        """The identifier of ``kind``'s frame for bay ``node`` (0 for the single frames)."""
        return self._frame(kind, node).frame_id

    def frame_kind(self, arbitration_id: int) -> FrameKind:
        """The kind of the frame with this identifier; MalformedFrame if no frame uses it."""
        return self._lookup(arbitration_id).kind

    def frame_node(self, arbitration_id: int) -> int:
        """The bay index of the frame with this identifier (0 for the single frames)."""
        return self._lookup(arbitration_id).node

    def length(self, kind: FrameKind) -> int:
        """The DLC of ``kind``'s frames."""
        return self._frame(kind, 0).length

    def _lookup(self, arbitration_id: int) -> _Frame:
        f = self._by_id.get(arbitration_id)
        if f is None:
            where = " (reserved to trip frames)" if arbitration_id in TRIP_RESERVED_IDS else ""
            raise MalformedFrame(f"unknown id 0x{arbitration_id:03X}{where}")
        return f

    def _frame(self, kind: FrameKind, node: int) -> _Frame:
        f = self._by_key.get((kind, node))
        if f is None:
            raise ValueError(f"no {kind.value} frame for node {node!r} (nodes 0..{MAX_RELAYS - 1})")
        return f

    # ------------------------------------------------------------------ encode / decode

    def payload(self, msg: CanMessage) -> bytes:
        """The frame's data bytes for ``msg``. ValueError for a value outside its signal's range.
        Frames with volatile signals (VOLATILE_SIGNALS) are the cantools encoding of their other
        signals, kept per value (a template), with the volatile ones written into their bytes."""
        f = self._message_frame(msg)
        if not f.volatile:
            return self._payload(f, msg)
        stable = tuple([getattr(msg, fld) for fld in f.stable])
        key = (f.frame_id, stable) if _PLAIN.issuperset(map(type, stable)) else None
        tmpl = self._templates.get(key)
        if tmpl is None:
            data = self._payload(f, msg)
            if key is not None:
                self._templates[key] = _zero_volatile(f, data)
            return data
        data = bytearray(tmpl)
        for fld, lo, hi, at, n, order in f.volatile:
            v = getattr(msg, fld)
            if type(v) is not int:
                v = _integer(v, f"{f.name}.{fld}")
            if not lo <= v <= hi:
                raise ValueError(f"{f.name}.{fld.upper()} = {v} outside {lo}..{hi}")
            data[at:at + n] = v.to_bytes(n, order)
        return bytes(data)

    def _message_frame(self, msg: CanMessage) -> _Frame:
        kind = getattr(msg, "kind", None)
        if kind not in _CLASSES or type(msg) is not _CLASSES[kind]:
            raise TypeError(f"not a CAN message: {msg!r}")
        return self._frame(kind, getattr(msg, "node", 0))

    def _payload(self, f: _Frame, msg: CanMessage) -> bytes:
        """cantools' encoding of ``msg`` (every signal checked against its range)."""
        values = dict(_CONSTANTS.get(f.kind, {}))
        for sig, field, _ in f.fields:
            values[sig] = _integer(getattr(msg, field), f"{f.name}.{field}")
        for sig, lo, hi in f.ranges:
            if not lo <= values[sig] <= hi:
                raise ValueError(f"{f.name}.{sig} = {values[sig]} outside {lo}..{hi}")
        return bytes(f.message.encode(values, scaling=False, strict=False))

    def encode(self, msg: CanMessage, timestamp_s: float = 0.0) -> can.Message:
        """A python-can Message (11-bit id, classic frame) carrying ``msg``."""
        data = self.payload(msg)
        node = getattr(msg, "node", 0)
        return can.Message(arbitration_id=self._frame(msg.kind, node).frame_id, data=Payload(data),
                           is_extended_id=False, dlc=len(data), timestamp=timestamp_s)

    def decode(self, frame: can.Message) -> CanMessage:
        """The message a received frame carries, or MalformedFrame saying why it is none."""
        if frame.is_error_frame:
            raise MalformedFrame("error frame")
        if frame.is_remote_frame:
            raise MalformedFrame("remote frame")
        if frame.is_fd:
            raise MalformedFrame("CAN FD frame")
        if frame.is_extended_id:
            raise MalformedFrame(f"extended id 0x{frame.arbitration_id:08X}")
        f = self._lookup(frame.arbitration_id)
        data = bytes(frame.data)
        if len(data) != f.length or frame.dlc != f.length:
            raise MalformedFrame(f"{f.name}: DLC {frame.dlc} with {len(data)} data bytes, expected {f.length}")
        if int.from_bytes(data, "little") & ~f.used_mask:
            raise MalformedFrame(f"{f.name}: reserved bits set")
        if not f.volatile:
            return _CLASSES[f.kind](**self._decode(f, data))
        key = (f.frame_id, _zero_volatile(f, data))
        kw = self._decoded.get(key)
        if kw is None:
            kw = self._decode(f, data)
            self._decoded[key] = {k: v for k, v in kw.items() if k in f.stable or k == "node"}
            return _CLASSES[f.kind](**kw)
        kw = dict(kw)
        for fld, lo, hi, at, n, order in f.volatile:
            v = int.from_bytes(data[at:at + n], order)
            if not lo <= v <= hi:
                raise MalformedFrame(f"{f.name}.{fld.upper()} = {v} outside {lo}..{hi}")
            kw[fld] = v
        return _CLASSES[f.kind](**kw)

    def _decode(self, f: _Frame, data: bytes) -> dict:
        """The message's fields from cantools' decoding of ``data`` (every signal checked)."""
        raw = f.message.decode(data, decode_choices=False, scaling=False)
        for sig, lo, hi in f.ranges:
            if not lo <= raw[sig] <= hi:
                raise MalformedFrame(f"{f.name}.{sig} = {raw[sig]} outside {lo}..{hi}")
        kw = {field: (bool(raw[sig]) if is_bool else int(raw[sig])) for sig, field, is_bool in f.fields}
        if f.kind.per_node:
            kw["node"] = f.node
        return kw

    def authentic_length(self, kind: FrameKind) -> int:
        """How many leading bytes of a secured frame are its authentic payload (before the FV)."""
        if not kind.secured:
            raise TypeError(f"{kind.value} frames are not secured")
        return self._frame(kind, 0).auth_len

    def authentic_bytes(self, msg: Trip | BreakerStatus) -> bytes:
        """The secured frame's authentic payload (the bytes before its freshness value): what the MAC
        covers besides the identifier and the full freshness value. Independent of ``msg``'s fv and
        mac (a message being sealed has none yet)."""
        f = self._message_frame(msg)
        if not msg.kind.secured:
            raise TypeError(f"{msg.kind.value} frames are not secured")
        if msg.fv != 0 or msg.mac != 0:
            msg = type(msg)(**{fld: getattr(msg, fld) for fld in ("node", *f.stable)})
        return self.payload(msg)[: f.auth_len]


_PLAIN = frozenset((int, bool))   # the value types a template is kept for (others take cantools' path)


def _zero_volatile(f: _Frame, data: bytes) -> bytes:
    """``data`` with the bytes of ``f``'s volatile signals zeroed."""
    out = bytearray(data)
    for _, _, _, at, n, _ in f.volatile:
        out[at:at + n] = bytes(n)
    return bytes(out)


def _byte_placement(m, s, where: str) -> tuple[int, int, str]:
    """(first byte, bytes, byte order) of a byte-aligned signal; checked against cantools' encoding of
    a value with distinct bytes. CanConfigError for a volatile signal that is not byte-aligned."""
    n = s.length // 8
    if s.byte_order == "little_endian":
        at, order, aligned = s.start // 8, "little", s.start % 8 == 0
    else:
        at, order, aligned = s.start // 8, "big", s.start % 8 == 7
    value = int.from_bytes(bytes(range(1, n + 1)), "big") if n else 0
    want = bytearray(m.length)
    want[at:at + n] = value.to_bytes(n, order) if n else b""
    ok = (aligned and s.length % 8 == 0 and n >= 1 and at + n <= m.length
          and bytes(m.encode({t.name: (value if t is s else 0) for t in m.signals}, scaling=False, strict=False))
          == bytes(want))
    if not ok:
        raise CanConfigError(f"{where}.{s.name}: a volatile signal ({', '.join(VOLATILE_SIGNALS)}) must be "
                             f"byte-aligned")
    return at, n, order


def _integer(v, where: str) -> int:
    """int, bool and numpy integer or bool scalars as an int; anything else is refused."""
    if getattr(getattr(v, "dtype", None), "kind", None) == "b":
        return int(v)
    try:
        return operator.index(v)
    except TypeError:
        raise ValueError(f"{where}: expected an integer, got {v!r}") from None


def _parse_name(name: str, where: str) -> tuple[FrameKind, int]:
    for kind in FrameKind:
        if kind.per_node:
            stem, _, idx = name.rpartition("_")
            if stem == kind.value and idx.isdigit() and str(int(idx)) == idx and int(idx) < MAX_RELAYS:
                return kind, int(idx)
        elif name == kind.value:
            return kind, 0
    raise CanConfigError(f"{where}: not a frame name the emulator knows "
                         f"({', '.join(k.value + ('_<k>' if k.per_node else '') for k in FrameKind)})")


def _signal_mask(m, name: str) -> int:
    """The payload bits (little-endian int of the data bytes) signal ``name`` occupies."""
    vals = {s.name: ((1 << s.length) - 1 if s.name == name else 0) for s in m.signals}
    return int.from_bytes(m.encode(vals, scaling=False, strict=False), "little")


def _secured_layout(m, masks: dict[str, int], where: str) -> int:
    """Authentic bytes 0..a-1 (a >= 1), then FV (24 bits) in bytes a..a+2 and the MAC (32 bits) in
    a+3..a+6, both big-endian, and nothing after them. Returns a."""
    fv = m.get_signal_by_name("FV")
    mac = m.get_signal_by_name("MAC")
    a = fv.start // 8
    auth = 0
    for name, v in masks.items():
        if name not in ("FV", "MAC"):
            auth |= v
    ok = (a >= 1 and fv.byte_order == "big_endian" and fv.length == FV_TX_BITS and fv.start == 8 * a + 7
          and mac.byte_order == "big_endian" and mac.length == MAC_BITS and mac.start == 8 * (a + 3) + 7
          and m.length == a + 7 and auth < (1 << (8 * a)))
    if not ok:
        raise CanConfigError(f"{where}: secured layout must be authentic bytes, FV (24 bits, big-endian), "
                             f"MAC (32 bits, big-endian), byte-aligned, nothing after")
    return a


def frame_kind(arbitration_id: int) -> FrameKind:
    """The kind of the frame with this identifier (the package DBC); MalformedFrame if none."""
    return Codec.default().frame_kind(arbitration_id)
