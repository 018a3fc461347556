"""The DBC and its Python codec: the frame table's invariants, round trips, and the decoder on
arbitrary frames (it returns a message or raises MalformedFrame, nothing else)."""

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emulator.can.codec import (
    MAX_RELAYS,
    MONITOR_IDS,
    TRIP_RESERVED_IDS,
    BreakerStatus,
    Codec,
    FaultMarker,
    FrameKind,
    Heartbeat,
    Monitor,
    Trip,
    check_relay_count,
    frame_kind,
)
from emulator.can.errors import CanConfigError, MalformedFrame

CODEC = Codec.default()
node = st.integers(0, MAX_RELAYS - 1)
u24, u32 = st.integers(0, (1 << 24) - 1), st.integers(0, (1 << 32) - 1)
messages = st.one_of(
    st.builds(Trip, node=node, backstop=st.booleans(), fv=u24, mac=u32),
    st.builds(BreakerStatus, node=node, open=st.booleans(), failed=st.booleans(), fv=u24, mac=u32),
    st.builds(Heartbeat, node=node, counter=st.integers(0, 9), active=st.booleans(), tripped=st.booleans(),
              supervised=st.booleans(), interlocked=st.booleans(), held=st.booleans(), backstop=st.booleans(),
              declined=st.booleans(), kept=st.booleans(), alive=st.integers(0, 255)),
    st.builds(FaultMarker, fault_type=st.integers(0, 11), t_us=u32, episode=st.integers(0, 65535),
              owner=st.integers(0, 255)),
    st.builds(Monitor, data=st.integers(0, (1 << 64) - 1)),
)


def test_frame_table():
    """Trips alone own 0x000-0x01F and outrank every other frame; 0x020 is the monitoring node's; every
    per-bay kind has its 8 bays; secured frames are DLC 8 with their authentic byte first."""
    ids = {m.frame_id: m.name for m in CODEC.db.messages}
    trips = sorted(i for i, n in ids.items() if n.startswith("TRIP_"))
    assert trips == [0x010 + k for k in range(MAX_RELAYS)]
    assert all(i in TRIP_RESERVED_IDS for i in trips)
    assert min(i for i in ids if i not in trips) == MONITOR_IDS[0] == 0x020 > max(trips)
    assert all(i <= 0x7FF for i in ids)
    for k in range(MAX_RELAYS):
        assert CODEC.frame_id(FrameKind.TRIP, k) == 0x010 + k
        assert frame_kind(CODEC.frame_id(FrameKind.BRK_STATUS, k)) is FrameKind.BRK_STATUS
        assert CODEC.frame_node(CODEC.frame_id(FrameKind.HEARTBEAT, k)) == k
    assert CODEC.length(FrameKind.TRIP) == CODEC.length(FrameKind.BRK_STATUS) == 8
    assert CODEC.authentic_bytes(Trip(2, backstop=True, fv=5, mac=7)) == b"\x03"
    assert CODEC.authentic_bytes(BreakerStatus(2, open=True, failed=True)) == b"\x03"


def test_dbc_that_breaks_the_reservation_is_refused(tmp_path):
    text = open(CODEC.dbc_path).read().replace("BO_ 80 HB_0:", "BO_ 5 HB_0:").replace("VAL_ 80 ", "VAL_ 5 ")
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(CanConfigError, match="HB_0: id 0x005; 0x000-0x01F are reserved to trip frames"):
        Codec(str(bad))


@given(messages)
def test_round_trip(msg):
    frame = CODEC.encode(msg, timestamp_s=1.25)
    assert not frame.is_extended_id and frame.dlc == len(frame.data) and frame.timestamp == 1.25
    assert frame_kind(frame.arbitration_id) is msg.kind
    assert CODEC.decode(frame) == msg


KNOWN_IDS = sorted(m.frame_id for m in CODEC.db.messages)


@settings(max_examples=400)
@given(st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x7FF)), st.binary(max_size=8), st.booleans())
def test_decoder_on_arbitrary_frames(arbitration_id, data, extended):
    """Any frame decodes to a message whose own frame it is, or raises MalformedFrame."""
    frame = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended)
    try:
        msg = CODEC.decode(frame)
    except MalformedFrame as exc:
        assert exc.reason
        return
    again = CODEC.encode(msg)
    assert (again.arbitration_id, bytes(again.data), extended) == (arbitration_id, data, False)


@pytest.mark.parametrize("frame, reason", [
    (can.Message(arbitration_id=0x010, data=bytes(8), is_extended_id=False), "TRIP_0.CMD = 0 outside 1..1"),
    (can.Message(arbitration_id=0x010, data=b"\x05" + bytes(7), is_extended_id=False), "TRIP_0: reserved bits"),
    (can.Message(arbitration_id=0x011, data=b"\x01", is_extended_id=False), "TRIP_1: DLC 1"),
    (can.Message(arbitration_id=0x000, data=b"", is_extended_id=False), "unknown id 0x000 .reserved to trip"),
    (can.Message(arbitration_id=0x021, data=bytes(8), is_extended_id=False), "unknown id 0x021"),
    (can.Message(arbitration_id=0x050, data=b"\x0a\x00\x00", is_extended_id=False), "HB_0.COUNTER = 10"),
    (can.Message(arbitration_id=0x040, data=b"\x0c" + bytes(7), is_extended_id=False), "FAULT_TYPE = 12"),
    (can.Message(arbitration_id=0x010, data=b"\x01" + bytes(7), is_extended_id=True), "extended id"),
    (can.Message(arbitration_id=0x010, is_remote_frame=True, dlc=8, is_extended_id=False), "remote frame"),
    (can.Message(arbitration_id=0x010, data=b"\x01" + bytes(7), is_fd=True, is_extended_id=False), "CAN FD"),
    (can.Message(is_error_frame=True), "error frame"),
])
def test_malformed_frames(frame, reason):
    with pytest.raises(MalformedFrame, match=reason):
        CODEC.decode(frame)


def test_encode_refuses_out_of_range_values():
    with pytest.raises(ValueError, match=r"HB_0.COUNTER = 10 outside 0..9"):
        CODEC.encode(Heartbeat(0, counter=10, active=False, tripped=False))
    with pytest.raises(ValueError, match="no TRIP frame for node 8"):
        CODEC.encode(Trip(8))
    with pytest.raises(ValueError, match=r"TRIP_0.FV = 16777216 outside"):
        CODEC.encode(Trip(0, fv=1 << 24))
    with pytest.raises(ValueError, match=r"HB_0.counter: expected an integer, got 2.5"):
        CODEC.encode(Heartbeat(0, counter=2.5, active=False, tripped=False))
    with pytest.raises(TypeError, match="not a CAN message"):
        CODEC.encode("TRIP")
    hb = Heartbeat(0, counter=np.int32(3), active=np.True_, tripped=False, alive=np.uint8(7))  # numpy values
    assert CODEC.decode(CODEC.encode(hb)) == Heartbeat(0, counter=3, active=True, tripped=False, alive=7)


def test_relay_count_limit():
    check_relay_count(MAX_RELAYS)
    with pytest.raises(CanConfigError, match="has 9 relays; the CAN frame table .* room for 8"):
        check_relay_count(MAX_RELAYS + 1)


@given(messages)
def test_templates_give_cantools_bytes(msg):
    """Frames with volatile signals (alive counter, FV, MAC) are written into a kept template: the
    bytes are cantools' encoding of every signal, the first time and from the template, and decoding
    them gives cantools' decoding."""
    from dataclasses import fields

    m = CODEC.db.get_message_by_frame_id(CODEC.frame_id(msg.kind, getattr(msg, "node", 0)))
    values = {f.name.upper(): int(getattr(msg, f.name)) for f in fields(msg) if f.name != "node"}
    if msg.kind is FrameKind.TRIP:
        values["CMD"] = 1
    want = bytes(m.encode(values, scaling=False, strict=False))
    assert CODEC.payload(msg) == want and CODEC.payload(msg) == want
    frame = CODEC.encode(msg)
    raw = {k: v for k, v in m.decode(want, decode_choices=False, scaling=False).items() if k != "CMD"}
    for _ in range(2):
        got = CODEC.decode(frame)
        assert {k: int(getattr(got, k.lower())) for k in raw} == raw
