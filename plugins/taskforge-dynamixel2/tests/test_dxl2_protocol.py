"""The Protocol 2.0 codec: byte-exact vectors, stuffing, single-frame decoding, the stream reader,
and fuzz / mutation properties (the reader never raises and never accepts a corrupted packet)."""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from taskforge.errors import ProtocolError

from taskforge_dynamixel2 import protocol as p2


def h(text: str) -> bytes:
    return bytes.fromhex(text)


# -- byte-exact vectors -------------------------------------------------------------------------
# protocols.md section 1.5 gives the CRCs of the first three; the full frames are the ROBOTIS
# e-Manual's examples (Protocol 2.0 page), which agree with those CRCs byte for byte.
PROTOCOLS_MD = [
    pytest.param(lambda: p2.encode_ping(1), "ff ff fd 00 01 03 00 01 19 4e", id="ping-id1"),
    pytest.param(lambda: p2.encode_read(1, 132, 4), "ff ff fd 00 01 07 00 02 84 00 04 00 1d 15",
                 id="read-132-4"),
    pytest.param(lambda: p2.encode_write(1, 116, (512).to_bytes(4, "little")),
                 "ff ff fd 00 01 09 00 03 74 00 00 02 00 00 ca 89", id="write-116-512"),
]
E_MANUAL = [
    pytest.param(lambda: p2.encode_status(1, 0, h("06 04 26")),
                 "ff ff fd 00 01 07 00 55 00 06 04 26 65 5d", id="ping-status-model-1030"),
    pytest.param(lambda: p2.encode_status(1, 0, h("a6 00 00 00")),
                 "ff ff fd 00 01 08 00 55 00 a6 00 00 00 8c c0", id="read-status-166"),
    pytest.param(lambda: p2.encode_status(1, 0), "ff ff fd 00 01 04 00 55 00 a1 0c",
                 id="write-status"),
    pytest.param(lambda: p2.encode_sync_read(132, 4, [1, 2]),
                 "ff ff fd 00 fe 09 00 82 84 00 04 00 01 02 ce fa", id="sync-read"),
    pytest.param(lambda: p2.encode_sync_write(116, 4, [(1, (150).to_bytes(4, "little")),
                                                       (2, (170).to_bytes(4, "little"))]),
                 "ff ff fd 00 fe 11 00 83 74 00 04 00 01 96 00 00 00 02 aa 00 00 00 82 87",
                 id="sync-write"),
    pytest.param(lambda: p2.encode_reboot(1), "ff ff fd 00 01 03 00 08 2f 4e", id="reboot"),
    pytest.param(lambda: p2.encode_factory_reset(1, 0x01), "ff ff fd 00 01 04 00 06 01 a1 e6",
                 id="factory-reset"),
]


@pytest.mark.parametrize(("build", "expected"), PROTOCOLS_MD + E_MANUAL)
def test_encoders_are_byte_exact(build, expected):
    assert build().hex(" ") == expected


@pytest.mark.parametrize(("frame", "crc"), [
    ("ff ff fd 00 01 03 00 01", 0x4E19),
    ("ff ff fd 00 01 07 00 02 84 00 04 00", 0x151D),
    ("ff ff fd 00 01 09 00 03 74 00 00 02 00 00", 0x89CA),
], ids=["ping", "read", "write"])
def test_crc16_of_protocols_md_examples(frame, crc):
    assert p2.crc16(h(frame)) == crc


def test_crc16_check_value_and_chaining():
    # CRC-16/BUYPASS (poly 0x8005, init 0, unreflected, no xorout): check value of "123456789"
    assert p2.crc16(b"123456789") == 0xFEE8
    assert p2.crc16(b"56789", p2.crc16(b"1234")) == 0xFEE8
    assert p2.crc16(b"") == 0


@pytest.mark.parametrize("build", [p[0][0] for p in PROTOCOLS_MD + E_MANUAL])
def test_every_vector_decodes_back(build):
    frame = build()
    if frame[7] == p2.STATUS:
        status = p2.decode_status(frame)
        assert p2.encode_status(status.id, status.error, status.params) == frame
    else:
        packet = p2.decode_instruction(frame)
        assert p2.encode_instruction(packet.id, packet.instruction, packet.params) == frame


# -- stuffing -----------------------------------------------------------------------------------
def test_stuffing_adds_fd_and_counts_in_len_and_crc():
    data = h("ff ff fd 01")
    frame = p2.encode_write(1, 0x10, data)
    #      header       id  len   inst addr   stuffed params     crc
    body = h("01 0a 00 03 10 00 ff ff fd fd 01")
    assert frame[:-2] == p2.HEADER + body
    assert frame[5] == 10  # inst + 2 address + 5 stuffed data bytes + 2 CRC
    assert p2.crc16(frame[:-2]) == frame[-2] | frame[-1] << 8
    assert p2.decode_instruction(frame).params == h("10 00 ff ff fd 01")


@pytest.mark.parametrize(("raw", "stuffed"), [
    ("", ""),
    ("ff ff fd", "ff ff fd fd"),
    ("ff ff ff fd", "ff ff ff fd fd"),
    ("ff ff fd fd", "ff ff fd fd fd"),
    ("ff ff fd ff ff fd", "ff ff fd fd ff ff fd fd"),
    ("ff fd ff ff", "ff fd ff ff"),
])
def test_stuffing_cases(raw, stuffed):
    assert p2.stuff(h(raw)) == h(stuffed)
    assert p2.unstuff(h(stuffed)) == h(raw)


@pytest.mark.parametrize("bad", ["ff ff fd", "ff ff fd 00", "01 ff ff fd 02"])
def test_unstuffing_refuses_a_pattern_without_its_fd(bad):
    with pytest.raises(ProtocolError, match="stuffing"):
        p2.unstuff(h(bad))


# bytes rich in FF and FD, so that the pattern occurs often
_STUFFY = st.binary(max_size=64) | st.lists(st.sampled_from([0xFF, 0xFD, 0x00, 0x55]),
                                            max_size=64).map(bytes)


@given(_STUFFY)
def test_stuffing_round_trips_and_never_leaves_a_header(data):
    stuffed = p2.stuff(data)
    assert p2.unstuff(stuffed) == data
    assert p2.HEADER not in stuffed
    assert len(stuffed) == len(data) + data.count(p2.STUFF_PATTERN)


@given(st.integers(0, p2.MAX_ID), st.integers(0, 0xFF), _STUFFY)
def test_status_round_trips_through_the_reader(dxl_id, error, params):
    frame = p2.encode_status(dxl_id, error, params)
    assert p2.HEADER not in frame[4:]
    assert p2.decode_status(frame) == p2.StatusPacket(dxl_id, error, params)
    reader = p2.PacketReader("status")
    assert reader.feed(b"\x00\xff" + frame) == [p2.StatusPacket(dxl_id, error, params)]


# -- encoder validation ------------------------------------------------------------------------
@pytest.mark.parametrize(("call", "match"), [
    (lambda: p2.encode_ping(253), "id must be"),
    (lambda: p2.encode_ping(-1), "id must be"),
    (lambda: p2.encode_read(p2.BROADCAST_ID, 0, 1), "id must be"),
    (lambda: p2.encode_read(1, 0x10000, 1), "address"),
    (lambda: p2.encode_read(1, 0, 0), "length"),
    (lambda: p2.encode_write(1, 0, b""), "at least one data byte"),
    (lambda: p2.encode_instruction(1, p2.STATUS), "status"),
    (lambda: p2.encode_instruction(1, True), "instruction"),
    (lambda: p2.encode_sync_read(0, 4, []), "at least one id"),
    (lambda: p2.encode_sync_write(0, 2, [(1, b"\x00")]), "has 1 bytes, not 2"),
    (lambda: p2.encode_sync_write(0, 2, []), "at least one"),
    (lambda: p2.encode_status(p2.BROADCAST_ID, 0), "id must be"),
    (lambda: p2.encode_factory_reset(1, 3), "mode"),
], ids=lambda v: v if isinstance(v, str) else "")
def test_encoders_refuse_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# -- decoding one frame -------------------------------------------------------------------------
PING = p2.encode_ping(1)
READ = p2.encode_read(1, 132, 4)
STATUS = p2.encode_status(1, 0, h("a6 00 00 00"))


@pytest.mark.parametrize(("frame", "match"), [
    (PING[:-1], "too short"),
    (READ[:-1], "LEN 7 does not match a frame of 13 bytes"),
    (PING[:-2] + h("19 4f"), "bad CRC 0x4f19, expected 0x4e19"),
    (b"\x00" + PING[1:], "bad header"),
    (PING[:5] + h("04 00") + PING[7:], "LEN 4"),
    (p2.encode_ping(1)[:4] + b"\xfd" + PING[5:], "invalid id"),
    (STATUS, "not an instruction"),
], ids=["short", "len-mismatch", "crc", "header", "len", "id-fd", "status-as-instruction"])
def test_decode_instruction_errors(frame, match):
    with pytest.raises(ProtocolError, match=match):
        p2.decode_instruction(frame)


def test_decode_status_errors_and_fields():
    with pytest.raises(ProtocolError, match="not a status"):
        p2.decode_status(READ)
    with pytest.raises(ProtocolError, match="too short"):
        p2.decode_status(PING)  # LEN 3: shorter than any status
    broadcast = bytearray(STATUS)
    broadcast[4] = p2.BROADCAST_ID
    with pytest.raises(ProtocolError, match="invalid id"):
        p2.decode_status(bytes(broadcast))
    status = p2.decode_status(p2.encode_status(3, 0x87, b""))
    assert status.alert and status.error_number == p2.ERR_ACCESS
    assert p2.describe_error(0x87) == "access error, alert"
    assert p2.describe_error(0) == "ok"
    assert p2.describe_error(0x09) == "error 9"


# -- the stream reader --------------------------------------------------------------------------
def test_reader_splits_any_way_and_keeps_partial_frames():
    stream = STATUS + p2.encode_status(2, 0x80, b"") + STATUS
    for cut in range(len(stream) + 1):
        reader = p2.PacketReader("status")
        got = reader.feed(stream[:cut]) + reader.feed(stream[cut:])
        assert [s.id for s in got] == [1, 2, 1], cut
        assert reader.pending == 0 and reader.discarded_bytes == 0


def test_reader_byte_by_byte_and_header_prefix_tail():
    reader = p2.PacketReader("status")
    got = []
    for byte in b"\x00\xff\xff" + STATUS:
        got += reader.feed(bytes((byte,)))
        assert reader.pending <= len(STATUS) + 2
    assert got == [p2.decode_status(STATUS)]
    assert reader.discarded_bytes == 3


def test_reader_resyncs_after_garbage_and_counts():
    reader = p2.PacketReader("status")
    bad_crc = STATUS[:-1] + bytes((STATUS[-1] ^ 1,))
    out = reader.feed(b"\x13\x37" + bad_crc + STATUS + b"\xff\xff\xfd" + STATUS)
    assert out == [p2.decode_status(STATUS)] * 2
    assert reader.crc_errors == 1
    assert reader.discarded_bytes == 2 + len(bad_crc) + 3


def test_reader_refuses_bad_lengths_at_once_and_finds_the_next_packet():
    reader = p2.PacketReader("status", max_length=64)
    huge = p2.HEADER + h("01 ff 7f")  # LEN 32767: refused without waiting for it
    tiny = p2.HEADER + h("01 03 00 55 00 00")  # LEN 3 < 4 for a status
    assert reader.feed(huge + tiny + STATUS) == [p2.decode_status(STATUS)]
    assert reader.length_errors == 2


def test_reader_refuses_wrong_kind_bad_ids_and_bad_stuffing():
    reader = p2.PacketReader("status")
    assert reader.feed(READ) == []
    assert reader.kind_errors == 1
    assert reader.feed(PING) == []  # LEN 3: shorter than any status
    assert reader.length_errors == 1
    broadcast = p2.HEADER + h("fe 04 00 55 00")
    broadcast += p2.crc16(broadcast).to_bytes(2, "little")
    assert reader.feed(broadcast) == []
    assert reader.bad_ids == 1
    # a CRC-valid frame whose parameters hold an unstuffed FF FF FD
    raw = p2.HEADER + h("01 08 00 55 00 ff ff fd 01")
    raw += p2.crc16(raw).to_bytes(2, "little")
    assert reader.feed(raw) == []
    assert reader.stuffing_errors == 1
    instructions = p2.PacketReader("instruction")
    assert instructions.feed(STATUS + PING) == [p2.decode_instruction(PING)]
    assert instructions.kind_errors == 1


def test_a_valid_packet_inside_a_frame_with_corrupted_len_is_found():
    # LEN_L corrupted upwards: the reader waits for the longer frame, whose CRC then fails
    corrupted = bytearray(STATUS)
    corrupted[5] += 20
    reader = p2.PacketReader("status")
    out = reader.feed(bytes(corrupted) + STATUS + STATUS + bytes(12))
    assert out == [p2.decode_status(STATUS)] * 2
    assert reader.crc_errors == 1


def test_reader_rejects_bad_arguments():
    with pytest.raises(ValueError, match="kind"):
        p2.PacketReader("both")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_length"):
        p2.PacketReader("status", max_length=3)


# -- fuzz and mutation --------------------------------------------------------------------------
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: derandomized: a mutation that changes LEN can make the CRC cover other bytes, which a random
#: 16-bit CRC misses with probability 2^-16; a fixed example set makes the run reproducible.
MUTATION = settings(FUZZ, derandomize=True, database=None)

_NOISE = st.lists(st.sampled_from([0xFF, 0xFD, 0x00, 0x55, 0x01, 0x04]) | st.integers(0, 255),
                  max_size=120).map(bytes)


@FUZZ
@given(_NOISE, st.sampled_from(["status", "instruction"]))
def test_reader_never_raises_and_only_returns_crc_valid_frames(data, kind):
    reader = p2.PacketReader(kind)
    for packet in reader.feed(data):
        # whatever it returns re-encodes to a frame that is in the input, byte for byte
        if kind == "status":
            frame = p2.encode_status(packet.id, packet.error, packet.params)
        else:
            frame = p2.encode_instruction(packet.id, packet.instruction, packet.params)
        assert frame in data
    assert reader.pending <= len(data)


@FUZZ
@given(_NOISE)
def test_single_frame_decoders_raise_only_protocol_error(data):
    for decode in (p2.decode_status, p2.decode_instruction):
        with contextlib.suppress(ProtocolError):
            decode(data)


_PACKETS = st.lists(st.builds(p2.encode_status, st.integers(0, p2.MAX_ID),
                              st.sampled_from([0, 0x80, 0x07]), _STUFFY), min_size=1, max_size=4)


@MUTATION
@given(_PACKETS, st.data())
def test_mutated_stream_never_yields_a_corrupted_packet(frames, data):
    stream = bytearray(b"".join(frames))
    n = data.draw(st.integers(1, 3), label="mutations")
    for _ in range(n):
        kind = data.draw(st.sampled_from(["flip", "drop", "insert", "replace"]), label="kind")
        pos = data.draw(st.integers(0, len(stream) - 1), label="pos")
        if kind == "flip":
            stream[pos] ^= 1 << data.draw(st.integers(0, 7))
        elif kind == "drop":
            del stream[pos]
        elif kind == "insert":
            stream.insert(pos, data.draw(st.integers(0, 255)))
        else:
            stream[pos] = data.draw(st.integers(0, 255))
    originals = [p2.decode_status(f) for f in frames]
    reader = p2.PacketReader("status")
    cut = data.draw(st.integers(0, len(stream)), label="cut")
    got = reader.feed(bytes(stream[:cut])) + reader.feed(bytes(stream[cut:]))
    for packet in got:
        assert packet in originals
    if bytes(stream) != b"".join(frames):
        assert len(got) < len(frames) or reader.errors or reader.discarded_bytes


@pytest.mark.parametrize("frame", [PING, STATUS, p2.encode_status(1, 0, h("ff ff fd 10 20"))],
                         ids=["ping", "status", "stuffed"])
def test_every_single_bit_flip_is_rejected(frame):
    kind = "status" if frame[7] == p2.STATUS else "instruction"
    for i in range(len(frame)):
        for bit in range(8):
            bad = bytearray(frame)
            bad[i] ^= 1 << bit
            reader = p2.PacketReader(kind)
            assert reader.feed(bytes(bad) + bytes(16)) == [], (i, bit)
            with pytest.raises(ProtocolError):
                (p2.decode_status if kind == "status" else p2.decode_instruction)(bytes(bad))
