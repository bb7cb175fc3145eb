"""More fuzzing of the Protocol 2.0 codec (issue 7 item 4), beside the properties of
``test_dxl2_protocol.py`` (noise never raises, single-frame decoders raise only ProtocolError,
flipped / dropped / inserted / replaced bytes in status streams, every single bit flip).

Added here: random chunkings and byte accounting for both directions, mutated *instruction*
streams, duplicated bytes and frames, truncation and noise spliced in, checked frame by frame
against what was encoded; resync after header-rich garbage (every intact packet is recovered
unless a frame that passed the CRC by chance overlaps it); frames longer than ``max_length``;
round trips of instructions and long stuffed statuses over the whole value domain.

Derandomized: a mutation that changes LEN makes the CRC cover other bytes, which a 16-bit CRC
misses with probability 2^-16 per candidate; a fixed example set keeps the run reproducible.
"""

from __future__ import annotations

import itertools

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from taskforge.testing.fuzz import mutate_pieces

from taskforge_dynamixel2 import protocol as p2

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
#: zeros after a stream complete any candidate the reader waits for (LEN <= max_length)
FLUSH = bytes(p2.PREFIX + p2.DEFAULT_MAX_LEN)
_BYTE = st.sampled_from([0xFF, 0xFF, 0xFD, 0x00, 0x55, 0xFE]) | st.integers(0, 255)
RICH = st.lists(_BYTE, max_size=300).map(bytes) | st.lists(
    st.sampled_from([b"\xff\xff\xfd\x00", b"\x01", b"\x04\x00", b"\x55", b"\xfd"]),
    max_size=40).map(b"".join)
STUFFY = st.lists(st.sampled_from([0xFF, 0xFD, 0x00, 0x55]) | st.integers(0, 255),
                  max_size=48).map(bytes)
STATUS = st.builds(p2.StatusPacket, st.integers(0, p2.MAX_ID), st.integers(0, 0xFF), STUFFY)
INSTRUCTION = st.builds(p2.InstructionPacket, st.integers(0, p2.MAX_ID) | st.just(0xFE),
                        st.integers(0, 0xFF).filter(lambda i: i != p2.STATUS), STUFFY)


def _encode(kind: str, packet) -> bytes:
    if kind == "status":
        return p2.encode_status(packet.id, packet.error, packet.params)
    return p2.encode_instruction(packet.id, packet.instruction, packet.params)


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    edges = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    return [data[lo:hi] for lo, hi in itertools.pairwise(edges)]


def _spans(reader: p2.PacketReader, data: bytes, cuts: list[int]) -> list[tuple[int, int, object]]:
    """``(start, end, packet)`` of each packet yielded. Packets come in stream order and the
    reader tries every header after the last packet, so the first copy after it is the one."""
    out, last = [], 0
    for chunk in _chunks(data, cuts):
        for packet in reader.feed(chunk):
            frame = _encode(reader.kind, packet)
            start = data.find(frame, last)
            assert start >= 0
            last = start + len(frame)
            out.append((start, last, packet))
    return out


# -- 1. random bytes, any chunking, accounting --------------------------------------------------
@FUZZ
@given(data=RICH, cuts=st.lists(st.integers(0, 400), max_size=10),
       kind=st.sampled_from(["status", "instruction"]))
def test_random_bytes_any_chunking_every_byte_accounted(data, cuts, kind):
    expected = p2.PacketReader(kind).feed(data)
    reader = p2.PacketReader(kind)
    spans = _spans(reader, data, cuts)
    assert [p for _, _, p in spans] == expected
    used = sum(end - start for start, end, _ in spans)
    assert used + reader.discarded_bytes + reader.pending == len(data)
    assert reader.pending < p2.PREFIX + reader.max_length
    for start, end, _ in spans:
        assert p2.crc_ok(data[start:end])


# -- 2. mutated streams -------------------------------------------------------------------------
@st.composite
def mutated_streams(draw, kind: str):
    originals = draw(st.lists(STATUS if kind == "status" else INSTRUCTION, min_size=1,
                              max_size=5))
    pieces = [[_encode(kind, p), p] for p in originals]
    mutate_pieces(draw, pieces, RICH)
    return pieces, originals


def _check(kind: str, pieces: list, originals: list, cuts: list[int]) -> p2.PacketReader:
    data = b"".join(d for d, _ in pieces) + FLUSH
    intact, pos = {}, 0
    for piece, packet in pieces:
        if packet is not None:
            intact[(pos, pos + len(piece))] = packet
        pos += len(piece)
    reader = p2.PacketReader(kind)
    spans = _spans(reader, data, cuts)
    false = [(s, e) for s, e, _ in spans if (s, e) not in intact]
    for s, e, packet in spans:
        assert intact.get((s, e), packet) == packet
        assert packet in originals, f"corrupt packet {packet} accepted at byte {s}"
    found = {(s, e) for s, e, _ in spans}
    for (s, e), packet in intact.items():
        swallowed = any(fs < e and s < fe for fs, fe in false)
        assert (s, e) in found or swallowed, f"intact {packet} at byte {s} lost"
    used = sum(e - s for s, e, _ in spans)
    assert used + reader.discarded_bytes + reader.pending == len(data)
    return reader


@FUZZ
@given(stream=mutated_streams("instruction"), cuts=st.lists(st.integers(0, 2000), max_size=6))
def test_mutated_instruction_streams(stream, cuts):
    pieces, originals = stream
    _check("instruction", pieces, originals, cuts)


@FUZZ
@given(stream=mutated_streams("status"), cuts=st.lists(st.integers(0, 2000), max_size=6))
def test_mutated_status_streams_with_duplication_and_noise(stream, cuts):
    pieces, originals = stream
    _check("status", pieces, originals, cuts)


# -- 3. resync ----------------------------------------------------------------------------------
@FUZZ
@given(garbage=RICH, packets=st.lists(STATUS, min_size=1, max_size=4),
       cuts=st.lists(st.integers(0, 2000), max_size=6))
def test_resync_after_header_rich_garbage(garbage, packets, cuts):
    pieces = [[garbage, None]] + [[_encode("status", p), p] for p in packets]
    _check("status", pieces, packets, cuts)


@FUZZ
@given(max_length=st.integers(p2.MIN_STATUS_LEN, 64), packet=STATUS)
def test_frames_longer_than_max_length_are_refused_and_skipped(max_length, packet):
    frame = _encode("status", packet)
    small = p2.encode_status(1, 0)
    reader = p2.PacketReader("status", max_length=max_length)
    got = reader.feed(frame + small)
    if frame[5] | frame[6] << 8 > max_length:
        assert got == [p2.StatusPacket(1, 0, b"")] and reader.length_errors >= 1
    else:
        assert got == [packet, p2.StatusPacket(1, 0, b"")]


# -- 4. round trips over the whole domain ------------------------------------------------------
@FUZZ
@given(packet=INSTRUCTION, cuts=st.lists(st.integers(0, 200), max_size=5))
def test_instruction_round_trip_whole_domain(packet, cuts):
    frame = _encode("instruction", packet)
    assert p2.HEADER not in frame[4:] and p2.crc_ok(frame)
    assert p2.decode_instruction(frame) == packet
    reader = p2.PacketReader("instruction")
    assert [p for c in _chunks(frame, cuts) for p in reader.feed(c)] == [packet]
    assert reader.pending == 0 and reader.discarded_bytes == 0


@FUZZ
@given(dxl_id=st.integers(0, p2.MAX_ID), error=st.integers(0, 0xFF),
       params=st.lists(st.sampled_from([b"\xff\xff\xfd", b"\xfd", b"\x00"]) | st.binary(
           max_size=40), max_size=60).map(b"".join))
def test_long_stuffed_status_round_trip(dxl_id, error, params):
    frame = p2.encode_status(dxl_id, error, params)
    packet = p2.StatusPacket(dxl_id, error, params)
    assert p2.decode_status(frame) == packet
    length = frame[5] | frame[6] << 8
    reader = p2.PacketReader("status", max_length=max(length, p2.MIN_STATUS_LEN))
    assert reader.feed(frame) == [packet]
