"""Byte-exact tests of the Protocol 1.0 codec against the worked examples of protocols.md §1."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl import units
from taskforge.errors import ProtocolError


def hx(text: str) -> bytes:
    return bytes.fromhex(text)


# -- worked examples (protocols.md section 1) -----------------------------------------------
INSTRUCTION_VECTORS = [
    pytest.param(
        lambda: p1.encode_write(1, 0x0C, hx("64 AA")),
        "FF FF 01 05 03 0C 64 AA DC",
        p1.InstructionPacket(1, p1.WRITE, hx("0C 64 AA")),
        id="write-manual",
    ),
    pytest.param(
        lambda: p1.encode_sync_write(0x1E, 4, [(0, hx("10 00 50 01")), (1, hx("20 02 60 03"))]),
        "FF FF FE 0E 83 1E 04 00 10 00 50 01 01 20 02 60 03 67",
        p1.InstructionPacket(0xFE, p1.SYNC_WRITE, hx("1E 04 00 10 00 50 01 01 20 02 60 03")),
        id="sync-write-manual",
    ),
    pytest.param(
        lambda: p1.encode_bulk_read([(2, 1, 0x1E), (2, 2, 0x24)]),
        "FF FF FE 09 92 00 02 01 1E 02 02 24 1D",
        p1.InstructionPacket(0xFE, p1.BULK_READ, hx("00 02 01 1E 02 02 24")),
        id="bulk-read-manual",
    ),
    pytest.param(
        lambda: p1.encode_read(9, 0, 74),
        "FF FF 09 04 02 00 4A A6",
        p1.InstructionPacket(9, p1.READ, hx("00 4A")),
        id="study-read-id9",
    ),
    pytest.param(
        lambda: p1.encode_write(9, 71, units.ma_to_goal_torque(-300.0).to_bytes(2, "little")),
        "FF FF 09 05 03 47 43 04 60",
        p1.InstructionPacket(9, p1.WRITE, hx("47 43 04")),
        id="study-goal-torque-minus-300mA",
    ),
    pytest.param(
        lambda: p1.encode_ping(1),
        "FF FF 01 02 01 FB",
        p1.InstructionPacket(1, p1.PING, b""),
        id="ping",
    ),
]


@pytest.mark.parametrize(("encode", "wire", "packet"), INSTRUCTION_VECTORS)
def test_instruction_worked_examples(encode, wire, packet):
    assert encode() == hx(wire)
    assert p1.decode_instruction(hx(wire)) == packet
    assert p1.encode_instruction(packet.id, packet.instruction, packet.params) == hx(wire)


def test_goal_torque_value_for_minus_300_ma():
    assert units.ma_to_goal_torque(-300.0) == 1091 == 0x0443


def test_status_worked_example_overload_and_overheating():
    wire = hx("FF FF 01 02 24 D8")
    assert p1.encode_status(1, p1.ERR_OVERLOAD | p1.ERR_OVERHEATING) == wire
    status = p1.decode_status(wire)
    assert status == p1.StatusPacket(1, 0x24, b"")
    assert status.errors == ["overheating", "overload"]


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        pytest.param("01 05 03 0C 64 AA", 0xDC, id="write-manual"),
        pytest.param("01 02 24", 0xD8, id="status-manual"),
        pytest.param("09 04 02 00 4A", 0xA6, id="study-read"),
        pytest.param("", 0xFF, id="empty"),
    ],
)
def test_checksum(body, expected):
    assert p1.checksum(hx(body)) == expected


@pytest.mark.parametrize(
    ("error", "names"),
    [
        pytest.param(0, [], id="none"),
        pytest.param(0x01, ["input_voltage"], id="voltage"),
        pytest.param(
            0x7F,
            [
                "input_voltage",
                "angle_limit",
                "overheating",
                "range",
                "checksum",
                "overload",
                "instruction",
            ],
            id="all",
        ),
        pytest.param(0x40, ["instruction"], id="instruction"),
    ],
)
def test_error_names(error, names):
    assert p1.error_names(error) == names


def test_instruction_constants():
    assert (p1.PING, p1.READ, p1.WRITE, p1.REG_WRITE, p1.ACTION, p1.RESET) == (1, 2, 3, 4, 5, 6)
    assert (p1.SYNC_WRITE, p1.BULK_READ, p1.BROADCAST_ID) == (0x83, 0x92, 0xFE)


# -- round trips and validation ---------------------------------------------------------------
@pytest.mark.parametrize(
    ("dxl_id", "error", "params"),
    [
        pytest.param(0, 0, b"", id="empty"),
        pytest.param(9, 0, bytes(range(74)), id="study-block"),
        pytest.param(253, 0x7F, b"\xff" * 253, id="max"),
    ],
)
def test_status_round_trip(dxl_id, error, params):
    assert p1.decode_status(p1.encode_status(dxl_id, error, params)) == p1.StatusPacket(
        dxl_id, error, params
    )


@pytest.mark.parametrize(
    ("call", "match"),
    [
        pytest.param(lambda: p1.encode_ping(254 + 1), "id must be", id="id-255"),
        pytest.param(lambda: p1.encode_ping(-1), "id must be", id="id-negative"),
        pytest.param(lambda: p1.encode_read(1, 256, 1), "address", id="address"),
        pytest.param(lambda: p1.encode_read(1, 0, 0), "length", id="read-zero"),
        pytest.param(lambda: p1.encode_read(1, 0, 254), "length", id="read-reply-too-long"),
        pytest.param(lambda: p1.encode_write(1, 0, b""), "at least one", id="write-empty"),
        pytest.param(lambda: p1.encode_write(1, 0, bytes(253)), "do not fit", id="write-long"),
        pytest.param(lambda: p1.encode_instruction(1, 256), "instruction", id="instruction"),
        pytest.param(lambda: p1.encode_status(0xFE, 0), "id must be", id="status-broadcast"),
        pytest.param(lambda: p1.encode_status(1, 256), "error", id="status-error-byte"),
        pytest.param(lambda: p1.encode_sync_write(30, 2, []), "at least one", id="sync-empty"),
        pytest.param(
            lambda: p1.encode_sync_write(30, 2, [(1, b"\x00")]),
            "has 1 bytes",
            id="sync-data-length",
        ),
        pytest.param(
            lambda: p1.encode_sync_write(30, 2, [(0xFE, b"\x00\x00")]),
            "id must be",
            id="sync-broadcast-item",
        ),
        pytest.param(lambda: p1.encode_bulk_read([]), "at least one", id="bulk-empty"),
        pytest.param(lambda: p1.encode_bulk_read([(2, 300, 0)]), "id must be", id="bulk-id"),
    ],
)
def test_encoder_validation(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize(
    ("wire", "match"),
    [
        pytest.param("FF FF 01 02 24 D9", "bad checksum", id="checksum"),
        pytest.param("FF FE 01 02 24 D8", "header", id="header"),
        pytest.param("FF FF 01 02 24", "header", id="short"),
        pytest.param("FF FF 01 03 24 D8", "LEN 3", id="length-mismatch"),
        pytest.param("FF FF 01 01 24 D9", "LEN 1", id="length-below-2"),
        pytest.param("FF FF FF 01 02 24 D8", "invalid id", id="extra-ff"),
        pytest.param("FF FF FE 02 00 FF", "invalid id", id="status-from-broadcast"),
    ],
)
def test_decode_status_rejects(wire, match):
    with pytest.raises(ProtocolError, match=match):
        p1.decode_status(hx(wire))


# -- PacketReader ---------------------------------------------------------------------------
STATUS_A = p1.encode_status(1, 0x24)
STATUS_B = p1.encode_status(9, 0, bytes(range(74)))
STATUS_C = p1.encode_status(3, 0, b"\x10\x20")


def test_reader_several_packets_in_one_feed():
    reader = p1.PacketReader("status")
    packets = reader.feed(STATUS_A + STATUS_B + STATUS_C)
    assert [p.id for p in packets] == [1, 9, 3]
    assert packets[1].params == bytes(range(74))
    assert (reader.packets, reader.discarded_bytes, reader.pending) == (3, 0, 0)


def test_reader_packet_split_byte_by_byte():
    reader = p1.PacketReader("status")
    out = []
    for i in range(len(STATUS_B)):
        out += reader.feed(STATUS_B[i : i + 1])
        assert len(out) == (1 if i == len(STATUS_B) - 1 else 0)
    assert out == [p1.StatusPacket(9, 0, bytes(range(74)))]


def test_reader_garbage_between_packets():
    reader = p1.PacketReader("status")
    packets = reader.feed(b"\x00\x13\xff" + STATUS_A + b"\x42\xff\x01" + STATUS_C + b"\x07")
    assert [p.id for p in packets] == [1, 3]
    assert reader.discarded_bytes == 3 + 3 + 1
    assert reader.checksum_errors == 0


def test_reader_rejects_corrupted_checksum_and_recovers():
    reader = p1.PacketReader("status")
    bad = bytearray(STATUS_B)
    bad[-1] ^= 0x01
    packets = reader.feed(bytes(bad) + STATUS_C)
    assert packets == [p1.StatusPacket(3, 0, b"\x10\x20")]
    assert reader.checksum_errors == 1
    assert reader.discarded_bytes == len(bad)


def test_reader_extra_ff_before_header_still_frames():
    reader = p1.PacketReader("status")
    assert reader.feed(b"\xff" + STATUS_A) == [p1.StatusPacket(1, 0x24, b"")]
    assert reader.discarded_bytes == 1


def test_reader_impossible_length_is_counted_and_skipped():
    reader = p1.PacketReader("status")
    packets = reader.feed(hx("FF FF 01 01") + STATUS_A)
    assert packets == [p1.StatusPacket(1, 0x24, b"")]
    assert reader.length_errors == 1


def test_reader_instruction_kind_accepts_broadcast():
    reader = p1.PacketReader("instruction")
    frame = p1.encode_sync_write(0x1E, 1, [(1, b"\x05")])
    assert reader.feed(frame) == [p1.decode_instruction(frame)]


def test_reader_reset_drops_partial_frame():
    reader = p1.PacketReader("status")
    assert reader.feed(STATUS_B[:10]) == []
    assert reader.pending == 10
    reader.reset()
    assert reader.feed(STATUS_B[10:] + STATUS_A) == [p1.StatusPacket(1, 0x24, b"")]


def test_reader_rejects_unknown_kind():
    with pytest.raises(ValueError, match="kind"):
        p1.PacketReader("both")  # type: ignore[arg-type]


# -- properties -----------------------------------------------------------------------------
status_packets = st.builds(
    p1.StatusPacket,
    id=st.integers(0, 253),
    error=st.integers(0, 0x7F),
    params=st.binary(max_size=80),
)
#: Noise without 0xFF: Protocol 1.0 has no byte stuffing, so noise holding FF FF can frame a
#: false packet that legitimately swallows the next one; FF-free noise must never cost a packet.
noise = st.binary(max_size=40).map(lambda b: b.replace(b"\xff", b"\x00"))


def _feed_in_chunks(reader: p1.PacketReader, stream: bytes, cuts: list[int]) -> list:
    out: list = []
    edges = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    for lo, hi in itertools.pairwise(edges):
        out += reader.feed(stream[lo:hi])
    return out


def _damaged(frame: bytes, index: int, flip: int) -> bytes:
    data = bytearray(frame)
    data[index % len(data)] ^= flip
    return bytes(data)


#: Streams rich in headers and near-valid frames, so the checksum and length paths are hit often.
stream_pieces = st.one_of(
    st.binary(max_size=20),
    st.just(b"\xff\xff"),
    st.builds(lambda p: p1.encode_status(p.id, p.error, p.params), status_packets),
    st.builds(
        _damaged,
        st.builds(lambda p: p1.encode_status(p.id, p.error, p.params), status_packets),
        st.integers(0, 100),
        st.integers(1, 255),
    ),
)


@settings(max_examples=300, deadline=None)
@given(pieces=st.lists(stream_pieces, max_size=12), cuts=st.lists(st.integers(0, 2000), max_size=8))
def test_random_streams_never_yield_a_bad_checksum(pieces, cuts):
    stream = b"".join(pieces)
    reader = p1.PacketReader("status")
    for packet in _feed_in_chunks(reader, stream, cuts):
        # Re-encoding gives a checksum-valid frame; it must be exactly bytes seen on the stream.
        assert p1.encode_status(packet.id, packet.error, packet.params) in stream


@settings(max_examples=200, deadline=None)
@given(
    packets=st.lists(status_packets, min_size=1, max_size=5),
    gaps=st.lists(noise, min_size=6, max_size=6),
    cuts=st.lists(st.integers(0, 1000), max_size=10),
)
def test_packets_embedded_in_noise_are_recovered(packets, gaps, cuts):
    stream = gaps[0]
    for packet, gap in zip(packets, gaps[1:], strict=False):
        stream += p1.encode_status(packet.id, packet.error, packet.params) + gap
    reader = p1.PacketReader("status")
    assert _feed_in_chunks(reader, stream, cuts) == packets
    assert reader.checksum_errors == 0
