"""Fuzzing of the Protocol 1.0 codec: ``PacketReader`` (both directions), the single-frame
decoders and the simulated servo's ``InstructionFramer`` (issue 7 item 4).

What ``test_protocol.py`` already covers is not repeated here (FF-free noise between status
packets, random near-valid status streams). Added: random bytes in random chunkings for both
kinds and the servo's framer, byte accounting, mutated streams (bit flips, inserted, deleted and
duplicated bytes, truncation, noise spliced in) checked packet by packet against what was
encoded, resync bounds, and round trips over the whole value domain.

The Protocol 1.0 checksum is an 8-bit sum: it detects every error confined to one byte of a
frame whose framing (header, LEN) is intact, and nothing stronger. A mutation that changes
LEN, creates an ``FF FF`` inside a frame, or changes several bytes can make a wrong window pass
with probability about 1/256; such packets are counted by ``bench/fuzz.py``, not asserted
absent here. What is asserted for every mutated stream is exact: every packet yielded at the
place of an intact packet equals it, and every intact packet is recovered unless a packet the
checksum let through by chance overlaps it.
"""

from __future__ import annotations

import contextlib
import itertools

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl.firmware import InstructionFramer, checksum_ok
from taskforge.errors import ProtocolError
from taskforge.testing.fuzz import mutate_pieces

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
#: LEN is one byte: a frame is at most 4 + 255 bytes. Zeros after a stream complete every
#: candidate the reader may still be waiting for, as the rest of a live line would.
MAX_FRAME = 4 + 0xFF
FLUSH = bytes(MAX_FRAME)

#: Bytes rich in FF (headers) and small values (LEN, ids), so that framing paths are hit often.
RICH = st.lists(st.sampled_from([0xFF, 0xFF, 0xFE, 0x00, 0x01, 0x02, 0x03]) | st.integers(0, 255),
                max_size=300).map(bytes)


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    edges = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    return [data[lo:hi] for lo, hi in itertools.pairwise(edges)]


def _encode(kind: str, packet) -> bytes:
    if kind == "status":
        return p1.encode_status(packet.id, packet.error, packet.params)
    return p1.encode_instruction(packet.id, packet.instruction, packet.params)


def _spans(reader: p1.PacketReader, data: bytes) -> list[tuple[int, int, object]]:
    """Feed ``data`` one byte at a time; ``(start, end, packet)`` of every packet yielded.

    A packet may be returned after bytes that follow it (when a longer candidate before it is
    refused), so its place is found in the stream: packets come in stream order, and the reader
    visits every header after the last packet, so the first copy after it is the one framed.
    """
    out, last = [], 0
    for i in range(len(data)):
        for packet in reader.feed(data[i : i + 1]):
            frame = _encode(reader.kind, packet)
            start = data.find(frame, last)
            assert start >= 0 and start + len(frame) <= i + 1
            last = start + len(frame)
            out.append((start, last, packet))
    return out


# -- 1. random bytes ----------------------------------------------------------------------------
@FUZZ
@given(data=RICH, cuts=st.lists(st.integers(0, 400), max_size=10),
       kind=st.sampled_from(["status", "instruction"]))
def test_reader_random_bytes_any_chunking(data, cuts, kind):
    whole = p1.PacketReader(kind)
    expected = whole.feed(data)  # PacketReader never raises on its input
    reader = p1.PacketReader(kind)
    got = [packet for chunk in _chunks(data, cuts) for packet in reader.feed(chunk)]
    assert got == expected
    used = 0
    for packet in got:
        frame = _encode(kind, packet)  # re-encodable: ids and lengths are in range
        assert frame in data and checksum_ok(frame)
        if kind == "status":
            assert packet.id <= p1.MAX_ID
        used += len(frame)
    # every byte fed is in a returned packet, discarded, or held as a possible frame start
    assert used + reader.discarded_bytes + reader.pending == len(data)
    assert reader.pending < MAX_FRAME
    assert reader.packets == len(got)


@FUZZ
@given(data=RICH)
def test_single_frame_decoders_raise_only_protocol_error(data):
    for decode in (p1.decode_status, p1.decode_instruction):
        with contextlib.suppress(ProtocolError):
            packet = decode(data)
            assert _encode("status" if decode is p1.decode_status else "instruction",
                           packet) == data


@FUZZ
@given(data=RICH, cuts=st.lists(st.integers(0, 400), max_size=10))
def test_instruction_framer_random_bytes_any_chunking(data, cuts):
    whole = InstructionFramer()
    expected = whole.feed(data) + whole.expire()
    framer = InstructionFramer()
    got = [f for chunk in _chunks(data, cuts) for f in framer.feed(chunk)]
    assert framer.pending < MAX_FRAME
    got += framer.expire()
    assert got == expected and framer.pending == 0
    for frame in got:
        # what the servo is handed: FF FF, a possible id, LEN >= 2 and exactly LEN + 4 bytes
        assert frame[:2] == p1.HEADER and frame[2] != 0xFF
        assert frame[3] >= p1.MIN_LEN and len(frame) == frame[3] + 4
        assert frame in data
        if checksum_ok(frame):  # the servo executes only what decodes
            assert p1.encode_instruction(*_fields(p1.decode_instruction(frame))) == frame
        else:
            with pytest.raises(ProtocolError, match="checksum"):
                p1.decode_instruction(frame)
    # expire() keeps frames found behind stale bytes, so bytes may be used twice: only bound it
    assert framer.discarded_bytes <= len(data)


def _fields(packet: p1.InstructionPacket) -> tuple[int, int, bytes]:
    return packet.id, packet.instruction, packet.params


# -- 2. mutated streams -------------------------------------------------------------------------
STATUS = st.builds(p1.StatusPacket, st.integers(0, p1.MAX_ID), st.integers(0, 0x7F),
                   st.binary(max_size=40))
INSTRUCTION = st.builds(p1.InstructionPacket, st.integers(0, p1.MAX_ID) | st.just(0xFE),
                        st.integers(0, 0xFF), st.binary(max_size=40))
@st.composite
def mutated_streams(draw, kind: str):
    """``(pieces, originals)``: pieces are ``[bytes, packet or None]``; packet is kept only while
    the piece holds that packet's frame intact."""
    originals = draw(st.lists(STATUS if kind == "status" else INSTRUCTION, min_size=1, max_size=6))
    pieces = [[_encode(kind, p), p] for p in originals]
    mutate_pieces(draw, pieces, RICH, max_noise=30)
    return pieces, originals


def _check_mutated(kind: str, pieces: list, originals: list) -> tuple[int, p1.PacketReader]:
    """Assert the exact properties of a mutated stream; return (corrupt packets, reader)."""
    stream = b"".join(data for data, _ in pieces) + FLUSH
    intact, pos = {}, 0
    for data, packet in pieces:
        if packet is not None:
            intact[(pos, pos + len(data))] = packet
        pos += len(data)
    reader = p1.PacketReader(kind)
    spans = _spans(reader, stream)
    false = [(s, e) for s, e, _ in spans if (s, e) not in intact]
    for s, e, packet in spans:
        if (s, e) in intact:
            assert packet == intact[(s, e)]
        assert checksum_ok(stream[s:e])
    found = {(s, e) for s, e, _ in spans}
    for (s, e), packet in intact.items():
        swallowed = any(fs < e and s < fe for fs, fe in false)
        assert (s, e) in found or swallowed, f"intact {packet} at {s} lost"
    used = sum(e - s for s, e, _ in spans)
    assert used + reader.discarded_bytes + reader.pending == len(stream)
    return sum(packet not in originals for _, _, packet in spans), reader


@FUZZ
@given(stream=mutated_streams("status"))
def test_mutated_status_streams(stream):
    pieces, originals = stream
    _check_mutated("status", pieces, originals)


@FUZZ
@given(stream=mutated_streams("instruction"))
def test_mutated_instruction_streams(stream):
    pieces, originals = stream
    _check_mutated("instruction", pieces, originals)


#: Params without FF and ids below 0xFE: the only FF FF of such a stream is a header.
CLEAN_STATUS = st.builds(p1.StatusPacket, st.integers(0, p1.MAX_ID), st.integers(0, 0x7F),
                         st.binary(max_size=40).map(lambda b: b.replace(b"\xff", b"\x7f")))


@FUZZ
@given(packets=st.lists(CLEAN_STATUS, min_size=2, max_size=6), which=st.integers(0, 5),
       where=st.integers(0, 300), delta=st.integers(1, 254))
def test_one_byte_error_is_always_caught(packets, which, where, delta):
    """The checksum's guarantee: any change to one byte of ID, ERR, params or CHK (not making
    an FF: that could frame a new header) is refused, and every other packet comes through."""
    which %= len(packets)
    frames = [p1.encode_status(p.id, p.error, p.params) for p in packets]
    bad = bytearray(frames[which])
    where = [2, *range(4, len(bad))][where % (len(bad) - 3)]
    allowed = [v for v in range(256) if v not in (bad[where], 0xFF, p1.BROADCAST_ID)]
    bad[where] = allowed[delta % len(allowed)]
    frames[which] = bytes(bad)
    reader = p1.PacketReader("status")
    got = [pk for f in frames for pk in reader.feed(f)] + reader.feed(FLUSH)
    assert got == [p for i, p in enumerate(packets) if i != which]
    assert reader.checksum_errors == 1


# -- 3. resync ----------------------------------------------------------------------------------
@FUZZ
@given(garbage=RICH, packets=st.lists(CLEAN_STATUS, min_size=1, max_size=4))
def test_reader_resyncs_after_any_garbage(garbage, packets):
    """Any garbage, then intact packets: every packet is recovered unless a false packet that
    passed the 8-bit checksum by chance overlaps it (then the rest still come through)."""
    pieces = [[garbage, None]] + [[p1.encode_status(p.id, p.error, p.params), p] for p in packets]
    _check_mutated("status", pieces, packets)


@FUZZ
@given(garbage=RICH, packets=st.lists(CLEAN_STATUS.map(lambda p: p1.InstructionPacket(
    p.id, p.error, p.params)), min_size=1, max_size=6))
def test_instruction_framer_resync_bound(garbage, packets):
    """The servo's framer consumes a frame by its LEN whatever its checksum, so garbage can hide
    the packets that start less than ``MAX_FRAME - 1`` bytes after it; every later one is framed
    exactly. After the line goes quiet (``expire``) nothing is lost at all."""
    frames = [_encode("instruction", p) for p in packets]
    framer = InstructionFramer()
    got = framer.feed(garbage + b"".join(frames))
    starts = list(itertools.accumulate([len(garbage)] + [len(f) for f in frames]))
    safe = [f for f, s in zip(frames, starts) if s >= len(garbage) + MAX_FRAME - 1]
    if safe:
        assert got[-len(safe):] == safe
    # a quiet line resets the framer: what follows is framed exactly
    framer.expire()
    assert framer.pending == 0
    assert framer.feed(b"".join(frames)) == frames


# -- 4. round trips over the whole domain ------------------------------------------------------
@FUZZ
@given(dxl_id=st.integers(0, p1.MAX_ID), error=st.integers(0, 0x7F),
       params=st.binary(max_size=p1.MAX_PARAMS), cuts=st.lists(st.integers(0, 300), max_size=4))
def test_status_round_trip_whole_domain(dxl_id, error, params, cuts):
    frame = p1.encode_status(dxl_id, error, params)
    packet = p1.StatusPacket(dxl_id, error, params)
    assert len(frame) == len(params) + 6 and checksum_ok(frame)
    assert p1.decode_status(frame) == packet
    reader = p1.PacketReader("status")
    assert [pk for c in _chunks(frame, cuts) for pk in reader.feed(c)] == [packet]
    assert reader.pending == 0 and reader.discarded_bytes == 0
    assert packet.errors == [n for b, n in p1._ERROR_BITS if error & b]


@FUZZ
@given(dxl_id=st.integers(0, p1.MAX_ID), error=st.integers(0x80, 0xFF),
       params=st.binary(max_size=40).map(lambda b: b.replace(b"\xff", b"\x7f")))
def test_a_status_with_error_bit_7_is_refused_though_its_checksum_is_right(dxl_id, error, params):
    """Bit 7 of the error byte is always 0 on the servo: a checksum-valid status with it set is
    a corruption the 8-bit sum let through, and is refused by the decoder and the reader."""
    frame = p1.encode_status(dxl_id, error, params)
    assert checksum_ok(frame)
    with pytest.raises(ProtocolError, match="bit 7"):
        p1.decode_status(frame)
    reader = p1.PacketReader("status")
    good = p1.encode_status(1, 0, b"ok")
    assert reader.feed(frame + good) == [p1.StatusPacket(1, 0, b"ok")]
    assert reader.bad_error_bytes == 1 and reader.checksum_errors == 0


@FUZZ
@given(dxl_id=st.integers(0, p1.MAX_ID) | st.just(p1.BROADCAST_ID),
       instruction=st.integers(0, 0xFF), params=st.binary(max_size=p1.MAX_PARAMS))
def test_instruction_round_trip_whole_domain(dxl_id, instruction, params):
    frame = p1.encode_instruction(dxl_id, instruction, params)
    packet = p1.InstructionPacket(dxl_id, instruction, params)
    assert p1.decode_instruction(frame) == packet
    assert p1.PacketReader("instruction").feed(frame) == [packet]
    assert InstructionFramer().feed(frame) == [frame]


def test_encoders_refuse_what_does_not_fit_a_frame():
    p1.encode_status(p1.MAX_ID, 0xFF, bytes(p1.MAX_PARAMS))
    for call in (lambda: p1.encode_status(0, 0, bytes(p1.MAX_PARAMS + 1)),
                 lambda: p1.encode_status(p1.BROADCAST_ID, 0),
                 lambda: p1.encode_status(0xFF, 0),
                 lambda: p1.encode_instruction(1, 0x100),
                 lambda: p1.encode_status(1, -1)):
        with pytest.raises(ValueError):
            call()
