"""Fuzzing of the Create 2 Open Interface codec: ``StreamReader`` (plain and redundant packet
lists), the single-frame and packet decoders, and the simulated robot's ``CommandReader``
(issue 7 item 4).

``test_create2_protocol.py`` already feeds random bytes and single altered bytes to plain
readers of five fixed lists; added here: random packet lists and redundant readers, mutated
streams (bit flips, inserted, deleted and duplicated bytes, truncation, noise, duplicated
frames) checked frame by frame against what was encoded, resync after long header-rich garbage,
the command parser's accounting and resync bound, and round trips over the whole value domain.

The stream checksum is an 8-bit sum; besides it a frame must carry the expected ``n`` and packet
ids at fixed places and every value in range, and a redundant reader also compares each
repeated packet with its copy. Exact properties, asserted for every mutated stream: a frame
yielded where an intact frame was is that frame; every intact frame is recovered unless a frame
that passed every check by chance overlaps it (that frame may even be right: a truncated
frame completed by the next frame's header byte). How often a wrong frame passes is measured by
``bench/fuzz.py``; redundant readers are asserted to let none through here.

Commands (host -> robot) have no checksum and no sync mark: a corrupted opcode or count byte
can swallow up to :data:`MAX_COMMAND` - 1 following bytes. Guaranteed and tested: the parser
never raises, accounts for every byte, and is back at a command boundary once
:data:`MAX_COMMAND` bytes that are not opcodes have passed.
"""

from __future__ import annotations

import contextlib
import itertools

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taskforge.devices.create2 import protocol as oi
from taskforge.errors import ProtocolError
from taskforge.testing.fuzz import mutate_pieces

FUZZ = settings(max_examples=120, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
DOCKER_IDS = [21, 46, 47, 48, 49, 50, 51, 7, 17, 52, 53, 19, 35, 34]
LISTS = [[29, 13], DOCKER_IDS, [7, 19, 20], [106, 7], [35]]
#: Song: opcode, song number, N = 255 and 255 (note, duration) pairs.
MAX_COMMAND = 3 + 2 * 255
FLUSH = bytes(300)  # zeros complete any candidate frame (at most 3 + 255 bytes)
#: Bytes rich in the header (19), small n values and packet ids.
RICH = st.lists(st.sampled_from([19, 19, 5, 29, 13, 0, 1, 255]) | st.integers(0, 255),
                max_size=300).map(bytes)


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    edges = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    return [data[lo:hi] for lo, hi in itertools.pairwise(edges)]


@st.composite
def id_lists(draw):
    """A random packet list a stream can carry: singles and groups, no value named twice."""
    ids, names = [], set()
    for pid in draw(st.lists(st.sampled_from(sorted(oi.KNOWN_IDS)), min_size=1, max_size=12)):
        new = {oi.PACKETS[m].name for m in oi.members(pid)}
        if new & names or oi.frame_size([*ids, pid]) > 3 + 0xFF:
            continue
        ids.append(pid)
        names |= new
    return ids


@st.composite
def values_for(draw, ids):
    return {oi.PACKETS[m].name: draw(st.integers(oi.PACKETS[m].low, oi.PACKETS[m].high))
            for pid in ids for m in oi.members(pid)}


def _reader(ids, redundant: bool) -> tuple[oi.StreamReader, list[int]]:
    """The reader and the list the robot streams (the list twice over for a redundant one)."""
    if not redundant:
        return oi.StreamReader(ids), list(ids)
    stream, repeat = oi.redundant(ids)
    return oi.StreamReader(ids, repeat), list(stream)


def _spans(reader: oi.StreamReader, data: bytes, cuts: list[int]) -> list[tuple[int, oi.Frame]]:
    """``(start, frame)`` of each frame yielded. Frames come in stream order and the reader
    tries every header after the last frame, so the first copy after it is the one framed."""
    out, last = [], 0
    for chunk in _chunks(data, cuts):
        for frame in reader.feed(chunk):
            start = data.find(frame.raw, last)
            assert start >= 0
            last = start + len(frame.raw)
            out.append((start, frame))
    return out


# -- 1. random bytes ----------------------------------------------------------------------------
@FUZZ
@given(ids=id_lists(), redundant=st.booleans(), data=RICH,
       cuts=st.lists(st.integers(0, 400), max_size=8))
def test_reader_random_bytes_random_lists(ids, redundant, data, cuts):
    reader, streamed = _reader(ids, redundant)
    got = [f for c in _chunks(data, cuts) for f in reader.feed(c)]
    for frame in got:
        assert oi.encode_frame(streamed, frame.values) == frame.raw and frame.raw in data
    s = reader.stats
    assert s.discarded_bytes + s.frames * reader.frame_size + reader.pending == len(data)
    assert reader.pending < reader.frame_size


@FUZZ
@given(ids=id_lists(), data=RICH)
def test_decoders_raise_only_protocol_error(ids, data):
    size = oi.frame_size(ids)
    for raw in (data, data[:size], bytes([19, size - 3]) + data[: size - 2]):
        with contextlib.suppress(ProtocolError):
            values = oi.decode_frame(ids, raw)
            assert oi.encode_frame(ids, values) == raw
    for pid in ids:
        with contextlib.suppress(ProtocolError):
            assert oi.encode_packet(pid, oi.decode_packet(pid, data[: oi.packet_size(pid)]))
    with contextlib.suppress(ProtocolError):
        assert oi.encode_query(ids, oi.decode_query(ids, data[: oi.query_size(ids)]))


@FUZZ
@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(0, 600), max_size=8))
def test_command_reader_accounts_for_every_byte(data, cuts):
    reader = oi.CommandReader()
    got = [c for chunk in _chunks(data, cuts) for c in reader.feed(chunk)]
    used = 0
    for cmd in got:
        fixed = oi.COMMAND_DATA_BYTES[cmd.opcode]
        if cmd.opcode in (oi.DRIVE, oi.DRIVE_DIRECT, oi.DRIVE_PWM):
            assert len(cmd.args) == 2 and all(-0x8000 <= a <= 0x7FFF for a in cmd.args)
            used += 5
        elif fixed is not None:
            assert len(cmd.args) == fixed and all(0 <= a <= 0xFF for a in cmd.args)
            used += 1 + fixed
        elif cmd.opcode == oi.SONG:
            assert len(cmd.args) == 2 + 2 * cmd.args[1]
            used += 1 + len(cmd.args)
        else:  # Stream, Query List: the count byte is dropped
            used += 2 + len(cmd.args)
    assert used + reader.stats.unknown_bytes + reader.pending == len(data)
    assert reader.pending < MAX_COMMAND and reader.stats.commands == len(got)


# -- 2. mutated streams -------------------------------------------------------------------------
@st.composite
def mutated_streams(draw):
    """``(ids, redundant, pieces)``: pieces are ``[bytes, intact frame bytes or None]``."""
    ids = draw(st.sampled_from(LISTS) | id_lists())
    redundant = draw(st.booleans())
    _, streamed = _reader(ids, redundant)
    frames = [oi.encode_frame(streamed, draw(values_for(ids)))
              for _ in range(draw(st.integers(1, 5)))]
    pieces = [[f, f] for f in frames]
    mutate_pieces(draw, pieces, RICH)
    return ids, redundant, pieces, frames


def _check(ids, redundant, pieces, frames, cuts) -> tuple[int, oi.StreamReader]:
    """Exact properties of one mutated stream; returns (frames not encoded, reader)."""
    data = b"".join(p for p, _ in pieces) + FLUSH
    intact, pos = {}, 0
    for piece, frame in pieces:
        if frame is not None:
            intact[pos] = frame
        pos += len(piece)
    reader, _ = _reader(ids, redundant)
    spans = _spans(reader, data, cuts)
    size = reader.frame_size
    false = [s for s, f in spans if intact.get(s) != f.raw]
    found = {s for s, _ in spans}
    for start in intact:
        swallowed = any(f < start + size and start < f + size for f in false)
        assert start in found or swallowed, f"intact frame at byte {start} lost"
    for start, frame in spans:
        assert intact.get(start, frame.raw) == frame.raw
    stats = reader.stats
    assert stats.discarded_bytes + stats.frames * size + reader.pending == len(data)
    return sum(f.raw not in frames for _, f in spans), reader


@FUZZ
@given(stream=mutated_streams(), cuts=st.lists(st.integers(0, 2000), max_size=6))
def test_mutated_streams(stream, cuts):
    ids, redundant, pieces, frames = stream
    corrupt, _ = _check(ids, redundant, pieces, frames, cuts)
    if redundant:  # copies that must agree byte for byte: no mutation here gets through
        assert corrupt == 0


# -- 3. resync ----------------------------------------------------------------------------------
@FUZZ
@given(ids=st.sampled_from(LISTS) | id_lists(), garbage=RICH, data=st.data(),
       cuts=st.lists(st.integers(0, 2000), max_size=6))
def test_reader_resyncs_after_header_rich_garbage(ids, garbage, data, cuts):
    frames = [oi.encode_frame(ids, data.draw(values_for(ids))) for _ in range(3)]
    _check(ids, False, [[garbage, None]] + [[f, f] for f in frames], frames, cuts)


@FUZZ
@given(garbage=st.binary(max_size=600), tail=st.data())
def test_command_reader_resync_bound(garbage, tail):
    """After any garbage, MAX_COMMAND bytes that are not opcodes put the parser back at a
    command boundary: every command after them is decoded exactly."""
    commands = [oi.drive_direct(tail.draw(st.integers(-500, 500)), tail.draw(st.integers(-500,
                                                                                         500))),
                oi.stream(DOCKER_IDS), oi.drive(100, oi.STRAIGHT), oi.stop()]
    reader = oi.CommandReader()
    reader.feed(garbage + bytes(MAX_COMMAND))
    assert reader.pending == 0
    assert reader.feed(b"".join(commands)) == [oi.CommandReader().feed(c)[0] for c in commands]


# -- 4. round trips over the whole domain ------------------------------------------------------
@FUZZ
@given(ids=id_lists(), data=st.data(), cuts=st.lists(st.integers(0, 300), max_size=6))
def test_frame_round_trip_whole_domain(ids, data, cuts):
    values = data.draw(values_for(ids))
    frame = oi.encode_frame(ids, values)
    assert len(frame) == oi.frame_size(ids) and sum(frame) % 256 == 0
    assert oi.decode_frame(ids, frame) == values
    assert oi.decode_query(ids, oi.encode_query(ids, values)) == values
    reader = oi.StreamReader(ids)
    got = [f for c in _chunks(frame * 2, cuts) for f in reader.feed(c)]
    assert [f.values for f in got] == [values, values]


@FUZZ
@given(pid=st.sampled_from(sorted(oi.KNOWN_IDS)), data=st.data())
def test_packet_round_trip_every_id(pid, data):
    values = data.draw(values_for([pid]))
    raw = oi.encode_packet(pid, values)
    assert len(raw) == oi.packet_size(pid) and oi.decode_packet(pid, raw) == values


@FUZZ
@given(v=st.integers(-500, 500), r=st.integers(-2000, 2000) | st.sampled_from(
    [oi.STRAIGHT, oi.STRAIGHT_ALT, -0x8000]), right=st.integers(-500, 500),
       left=st.integers(-500, 500), ids=id_lists(), cuts=st.lists(st.integers(0, 80), max_size=5))
def test_command_round_trip_whole_domain(v, r, right, left, ids, cuts):
    data = (oi.drive(v, r) + oi.drive_direct(right, left) + oi.query_list(ids) + oi.stream(ids)
            + oi.sensors(ids[0]) + oi.pause_stream() + oi.resume_stream())
    radius = r - 0x10000 if r >= 0x8000 else r
    expected = [(oi.DRIVE, (v, radius)), (oi.DRIVE_DIRECT, (right, left)),
                (oi.QUERY_LIST, tuple(ids)), (oi.STREAM, tuple(ids)), (oi.SENSORS, (ids[0],)),
                (oi.PAUSE_RESUME, (0,)), (oi.PAUSE_RESUME, (1,))]
    reader = oi.CommandReader()
    assert [c for chunk in _chunks(data, cuts) for c in reader.feed(chunk)] == expected
    assert reader.pending == 0 and reader.stats.unknown_bytes == 0
