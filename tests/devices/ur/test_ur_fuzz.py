"""Fuzzing of the UR codecs: real-time message decode and ``MessageFramer``, URScript
``parse_script`` / ``format_script`` and ``parse_dashboard`` (issue 7 item 4).

``test_ur_protocol.py`` already round-trips scripts and a few real-time fields; added here:
random bytes in random chunkings, mutated streams, the framer's resync guarantee, a round trip of
every real-time field over its whole domain, and random / mutated script and dashboard lines.

The real-time stream has no checksum and no sync marks, so what can be guaranteed is weaker
than for the serial formats and is tested exactly:

* content: a message whose size field is intact is framed by it whatever its content, so
  corruption of content bytes costs only that message (dropped if implausible, counted in
  ``stats["implausible"]``) and every other message is recovered unchanged; a corrupted double
  that stays finite and in range is accepted (no format could tell it from a real value);
* framing: a mutation that moves or changes a size field (inserted, deleted, duplicated bytes,
  truncation, noise, a flipped size bit) makes ``feed`` raise :class:`ProtocolError` (the only
  exception it raises) or drop the misframed windows as implausible. A window that does not
  start where a message starts would need a known size in its first 4 bytes *and* integral,
  in-range modes at fixed offsets: not impossible in principle (no checksum), never met here
  nor in ``bench/fuzz.py`` (``off-boundary`` 0), and asserted absent;
* resync is by reconnection: after the error, ``reset()`` and a stream starting at a boundary
  frame every message.
"""

from __future__ import annotations

import contextlib
import itertools
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taskforge.devices.ur import protocol as ur
from taskforge.errors import ProtocolError

FUZZ = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SIZES = sorted(ur.LAYOUTS)
FINITE = st.floats(allow_nan=False, allow_infinity=False)
#: the integer-valued fields and their domains (the codec's own table is private: copied here)
INT_DOMAINS = {
    "digital_inputs": (0, 2**32 - 1), "robot_mode": (-1, 7), "joint_modes": (-2**31, 2**31 - 1),
    "safety_mode": (1, 9), "digital_outputs": (0, 2**32 - 1),
    "program_state": (-2**31, 2**31 - 1), "safety_status": (-2**31, 2**31 - 1),
}


@st.composite
def states(draw, size: int | None = None, plain: bool = False):
    """A valid RTState of ``size`` (any layout if None) over the whole domain of every field;
    ``plain`` keeps doubles small and round, as a controller sends, for cheaper streams."""
    size = draw(st.sampled_from(SIZES)) if size is None else size
    real = st.sampled_from([0.0, 1.0, -0.5, 0.125, 3.0]) if plain else FINITE
    fields: dict[str, object] = {}
    present = {e[0] for e in ur._layout(size).entries}
    for name, _, count in ur.WIRE_TABLE:
        if name is None or name not in present:
            continue
        low, high = INT_DOMAINS.get(name, (None, None))
        value = st.integers(low, high) if name in INT_DOMAINS else real
        fields[name] = draw(value) if count == 1 else tuple(draw(value) for _ in range(count))
    fields["extra"] = tuple(draw(real) for _ in range(ur._layout(size).n_extra))
    return ur.make_state(size, **fields)


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    edges = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    return [data[lo:hi] for lo, hi in itertools.pairwise(edges)]


def _feed_all(framer: ur.MessageFramer, chunks: list[bytes]) -> tuple[list, ProtocolError | None]:
    out: list = []
    for chunk in chunks:
        try:
            out += framer.feed(chunk)
        except ProtocolError as exc:  # the one error the framer declares
            return out, exc
    return out, None


# -- 1. random bytes ----------------------------------------------------------------------------
@FUZZ
@given(data=st.binary(max_size=64), size=st.sampled_from(SIZES),
       body=st.binary(min_size=1300, max_size=1300))
def test_decode_message_raises_only_protocol_error(data, size, body):
    candidates = [data, struct.pack(">i", size) + body[: size - 4], struct.pack(">i", size) + data]
    for raw in candidates:
        with contextlib.suppress(ProtocolError):
            state = ur.decode_message(raw)
            assert state.size == len(raw) and state.robot_mode in ur.ROBOT_MODES
            assert state.safety_mode in ur.SAFETY_MODES
            assert ur.decode_message(ur.encode_message(state)) == state


@FUZZ
@given(data=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 3000), max_size=8))
def test_framer_random_bytes_any_chunking(data, cuts):
    framer = ur.MessageFramer()
    _, error = _feed_all(framer, _chunks(data, cuts))
    if error is not None:
        assert framer.failed and framer.stats["bad_size"] == 1
        with pytest.raises(ProtocolError, match="reset"):
            framer.feed(b"")
        framer.reset()
        assert not framer.failed and framer.pending == 0


@FUZZ
@given(sizes=st.lists(st.sampled_from(SIZES), min_size=1, max_size=4), noise=st.data(),
       cuts=st.lists(st.integers(0, 5000), max_size=8))
def test_framer_valid_sizes_random_content(sizes, noise, cuts):
    """Known size fields, random content: framing holds, every window is yielded or dropped."""
    windows = [struct.pack(">i", s) + noise.draw(st.binary(min_size=s - 4, max_size=s - 4))
               for s in sizes]
    framer = ur.MessageFramer()
    got, error = _feed_all(framer, _chunks(b"".join(windows), cuts))
    assert error is None and framer.pending == 0
    assert len(got) + framer.stats["implausible"] == len(windows)
    expected = []
    for window in windows:
        with contextlib.suppress(ProtocolError):
            expected.append(ur.decode_message(window))
    assert got == expected


# -- 2. mutated streams -------------------------------------------------------------------------
@st.composite
def message_streams(draw):
    size = draw(st.sampled_from(SIZES))
    originals = draw(st.lists(states(size, plain=True), min_size=2, max_size=4))
    return [ur.encode_message(s) for s in originals], originals


@FUZZ
@given(stream=message_streams(), hits=st.lists(st.tuples(st.integers(0, 3), st.integers(4, 1219),
                                                         st.integers(1, 255)), max_size=6),
       cuts=st.lists(st.integers(0, 5000), max_size=6))
def test_content_corruption_costs_only_its_message(stream, hits, cuts):
    frames, originals = stream
    mutated = [bytearray(f) for f in frames]
    for i, at, xor in hits:
        m = mutated[i % len(mutated)]
        m[at % (len(m) - 4) + 4] ^= xor  # never the size field
    framer = ur.MessageFramer()
    got, error = _feed_all(framer, _chunks(b"".join(mutated), cuts))
    assert error is None and framer.pending == 0
    assert len(got) + framer.stats["implausible"] == len(frames)
    expected = []
    for raw, original in zip(mutated, originals):
        try:
            expected.append(ur.decode_message(bytes(raw)))  # what a plausible window decodes to
        except ProtocolError:
            continue
        if bytes(raw) in frames:
            assert expected[-1] == original
    assert got == expected


MUTATIONS = ["insert", "delete", "dup_byte", "truncate", "noise", "size_flip"]


def _windows(data: bytes) -> list[tuple[int, bytes]]:
    """The windows a size-framed reader cuts from ``data``: ``(start, bytes)`` until an unknown
    size or the end (the framing rule of protocols.md, independent of the framer's code)."""
    out, pos = [], 0
    while len(data) - pos >= 4:
        (size,) = struct.unpack_from(">i", data, pos)
        if size not in ur.LAYOUTS or len(data) - pos < size:
            break
        out.append((pos, data[pos : pos + size]))
        pos += size
    return out


def _mutate(piece: bytearray, kind: str, at: int, value: int) -> None:
    at %= len(piece) or 1
    if kind == "insert":
        piece.insert(at, value)
    elif kind == "delete" and piece:
        del piece[at]
    elif kind == "dup_byte" and piece:
        piece.insert(at, piece[at])
    elif kind == "truncate":
        del piece[at:]
    elif kind == "noise":
        piece[at:at] = bytes((value,)) * (1 + value % 16)
    elif len(piece) >= 4:
        piece[at % 4] ^= 1 << (value % 8)  # a bit of the size field


@FUZZ
@given(stream=message_streams(), how=st.lists(st.tuples(st.sampled_from(MUTATIONS),
                                                        st.integers(0, 3), st.integers(0, 2000),
                                                        st.integers(0, 255)),
                                              min_size=1, max_size=3),
       cuts=st.lists(st.integers(0, 5000), max_size=6))
def test_framing_damage_raises_or_drops_never_misframes(stream, how, cuts):
    frames, originals = stream
    pieces = [bytearray(f) for f in frames]
    for kind, i, at, value in how:
        _mutate(pieces[i % len(pieces)], kind, at, value)
    data = b"".join(pieces)
    framer = ur.MessageFramer()
    got, error = _feed_all(framer, _chunks(data, cuts))
    windows = _windows(data)
    plausible = []
    for _, window in windows:
        with contextlib.suppress(ProtocolError):
            plausible.append(ur.decode_message(window))
    if error is None:
        assert got == plausible
    else:  # messages completed in the failing feed call are lost with the connection
        assert got == plausible[: len(got)]
    # no plausible window starts off a message boundary of the (mutated) controller stream
    boundaries = set(itertools.accumulate([0] + [len(p) for p in pieces]))
    for start, window in windows:
        with contextlib.suppress(ProtocolError):
            ur.decode_message(window)
            assert start in boundaries, f"misframed message accepted at byte {start}"
    # undamaged messages before the first damaged one all come through unchanged (unless the
    # feed call that completed them also failed: they are lost with the connection)
    intact = list(itertools.takewhile(lambda pair: bytes(pair[0]) == pair[1],
                                      zip(pieces, frames)))
    if error is None:
        assert got[: len(intact)] == originals[: len(intact)]


def test_layout_flip_to_another_known_size_yields_a_prefix_then_fails():
    """1060 = 0x424 and 1044 = 0x414 differ by one bit. A flipped size field frames a shorter
    message whose fields are the real message's own (layouts share their prefix); the window
    after it starts inside the real message, whose bytes are no known size: ProtocolError."""
    state = ur.make_state(1060, q_actual=(0.1,) * 6, digital_outputs=5)
    data = bytearray(ur.encode_message(state) * 2)
    data[3] ^= 0x30  # 0x24 -> 0x14
    framer = ur.MessageFramer()
    with pytest.raises(ProtocolError, match="unknown real-time message size"):
        framer.feed(bytes(data))
    assert framer.stats["messages"] == 0  # the prefix message was lost with the failing call
    (short,) = ur.MessageFramer().feed(bytes(data[:1044]))
    assert short.size == 1044 and short.q_actual == state.q_actual
    assert short.digital_outputs is None


# -- 3. resync ----------------------------------------------------------------------------------
@FUZZ
@given(garbage=st.binary(max_size=2000), stream=message_streams(),
       cuts=st.lists(st.integers(0, 5000), max_size=6))
def test_resync_is_by_reconnection(garbage, stream, cuts):
    frames, originals = stream
    framer = ur.MessageFramer()
    _feed_all(framer, _chunks(garbage, cuts))
    framer.reset()  # the driver reconnects; the new stream starts at a message boundary
    got, error = _feed_all(framer, _chunks(b"".join(frames), cuts))
    assert error is None and got == originals


# -- 4. round trips over the whole domain ------------------------------------------------------
@FUZZ
@given(state=states(), cuts=st.lists(st.integers(0, 1300), max_size=6))
def test_rt_round_trip_every_field_whole_domain(state, cuts):
    raw = ur.encode_message(state)
    assert len(raw) == state.size
    assert ur.decode_message(raw) == state
    got, error = _feed_all(ur.MessageFramer(), _chunks(raw, cuts))
    assert error is None and got == [state]


# -- URScript and dashboard lines ---------------------------------------------------------------
SCRIPT_CHARS = st.sampled_from(list("speedjservojmovejstopj()[],=.+-eE0123456789 atvrg_\n\r"))
LINES = st.text(SCRIPT_CHARS, max_size=120) | st.text(max_size=80) | st.binary(max_size=120)
VALID = st.sampled_from([
    ur.speedj([0.1, -0.2, 0.0, 1e-3, 2.0, -1.5], 1.4, 0.008),
    ur.servoj([0.0] * 6, t=0.008, lookahead_time=0.05, gain=500.0),
    ur.movej([1.0, -1.0, 0.5, 0.0, 0.0, 3.0], a=1.2, v=0.5, t=2.0),
    ur.stopj(2.0),
])


def _check_parsed(line) -> None:
    try:
        script = ur.parse_script(line)
    except ProtocolError:
        return
    # what is accepted is a valid Script (limits checked on construction) that round-trips
    assert ur.parse_script(ur.format_script(script)) == script
    assert script.kind in ("speedj", "servoj", "movej", "stopj")


@FUZZ
@given(line=LINES)
def test_parse_script_random_lines_raise_only_protocol_error(line):
    _check_parsed(line)


@FUZZ
@given(line=VALID, edits=st.lists(st.tuples(st.integers(0, 200), st.sampled_from(
    ["delete", "insert", "replace", "dup"]), SCRIPT_CHARS), min_size=1, max_size=4))
def test_parse_script_mutated_lines(line, edits):
    text = list(line)
    for at, how, ch in edits:
        at %= len(text) or 1
        if how == "delete" and text:
            del text[at]
        elif how == "insert":
            text.insert(at, ch)
        elif how == "replace" and text:
            text[at] = ch
        elif text:
            text.insert(at, text[at])
    _check_parsed("".join(text))
    _check_parsed("".join(text).encode())


@FUZZ
@given(line=LINES)
def test_parse_dashboard_random_lines(line):
    try:
        command = ur.parse_dashboard(line)
    except ProtocolError:
        return
    assert command and command == " ".join(command.split()) and "\n" not in command
    assert command == command.lower()
