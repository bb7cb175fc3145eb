"""Dynamixel Protocol 2.0 codec (pure: no I/O, no sleeping).

Frames (``/work/shared/reference/protocols.md`` section 1.5; ROBOTIS e-Manual, Protocol 2.0)::

    instruction  FF FF FD 00 ID LEN_L LEN_H INST      P1..PN CRC_L CRC_H
    status       FF FF FD 00 ID LEN_L LEN_H 55   ERR  P1..PN CRC_L CRC_H

* ``LEN`` counts the bytes after it: instruction (and ERR), the (stuffed) parameters and the CRC.
* CRC-16: polynomial 0x8005, initial value 0, not reflected, no final XOR, over every byte from the
  first header byte to the last parameter, sent low byte first.
* Byte stuffing: inside instruction..parameters each ``FF FF FD`` is sent as ``FF FF FD FD``, so
  the header never appears inside a packet; LEN and CRC are those of the stuffed packet.
* ERR: bit 7 is the alert bit (a hardware error is set: read Hardware Error Status, addr 70);
  bits 0..6 an error number (:data:`ERROR_NAMES`).

Encoders validate their inputs and raise :class:`ValueError`; decoders of a single frame raise
:class:`~taskforge.errors.ProtocolError`. :class:`PacketReader` frames a byte stream incrementally
and resynchronises after noise; it never raises on its input and never returns a packet whose CRC,
length or stuffing is wrong.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

from taskforge.errors import ProtocolError

# -- instructions ---------------------------------------------------------------------------
PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
FACTORY_RESET = 0x06
REBOOT = 0x08
CLEAR = 0x10
STATUS = 0x55
SYNC_READ = 0x82
SYNC_WRITE = 0x83
BULK_READ = 0x92
BULK_WRITE = 0x93

HEADER = b"\xff\xff\xfd\x00"
STUFF_PATTERN = b"\xff\xff\xfd"
BROADCAST_ID = 0xFE
MAX_ID = 252  #: 0xFD is reserved (it would look like a header byte), 0xFE is broadcast
#: bytes before the instruction: header (4), ID, LEN_L, LEN_H
PREFIX = 7
#: the smallest LEN of an instruction (INST + CRC) and of a status (0x55 + ERR + CRC)
MIN_INSTRUCTION_LEN = 3
MIN_STATUS_LEN = 4
#: largest LEN a PacketReader accepts by default: a READ of a whole MX-64(2.0)/X control table
#: with its indirect data (< 700 bytes) fits; a corrupted LEN_H is refused at once instead of
#: stalling the stream while the reader waits for kilobytes that never come
DEFAULT_MAX_LEN = 1024

# -- error field of a status packet ---------------------------------------------------------
ERR_ALERT = 0x80
ERR_RESULT_FAIL = 1
ERR_INSTRUCTION = 2
ERR_CRC = 3
ERR_DATA_RANGE = 4
ERR_DATA_LENGTH = 5
ERR_DATA_LIMIT = 6
ERR_ACCESS = 7
ERROR_NAMES: dict[int, str] = {
    ERR_RESULT_FAIL: "result fail",
    ERR_INSTRUCTION: "instruction error",
    ERR_CRC: "CRC error",
    ERR_DATA_RANGE: "data range error",
    ERR_DATA_LENGTH: "data length error",
    ERR_DATA_LIMIT: "data limit error",
    ERR_ACCESS: "access error",
}


def error_number(error: int) -> int:
    """The error number (bits 0..6) of a status packet's ERR byte; 0 = no error."""
    return error & 0x7F


def describe_error(error: int) -> str:
    """``"access error"``, ``"ok, alert"``, ``"error 9, alert"`` ... for an ERR byte."""
    number = error_number(error)
    text = "ok" if number == 0 else ERROR_NAMES.get(number, f"error {number}")
    return text + (", alert" if error & ERR_ALERT else "")


@dataclass(frozen=True, slots=True)
class InstructionPacket:
    """A decoded instruction packet (host -> servo); ``params`` unstuffed."""

    id: int
    instruction: int
    params: bytes


@dataclass(frozen=True, slots=True)
class StatusPacket:
    """A decoded status packet (servo -> host); ``params`` unstuffed."""

    id: int
    error: int
    params: bytes

    @property
    def alert(self) -> bool:
        """Bit 7 of ERR: the servo has a hardware error (see Hardware Error Status, addr 70)."""
        return bool(self.error & ERR_ALERT)

    @property
    def error_number(self) -> int:
        return error_number(self.error)


# -- CRC and stuffing -----------------------------------------------------------------------
def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16 of ``data`` (poly 0x8005, init ``crc`` = 0, not reflected, no final XOR)."""
    table = _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ byte]
    return crc


def stuff(data: bytes) -> bytes:
    """``data`` with an ``FD`` added after every ``FF FF FD`` (occurrences cannot overlap)."""
    return bytes(data).replace(STUFF_PATTERN, STUFF_PATTERN + b"\xfd")


def unstuff(data: bytes) -> bytes:
    """Inverse of :func:`stuff`; :class:`ProtocolError` if an ``FF FF FD`` is not followed by
    its stuffing ``FD`` (a sender that did not stuff, or corruption the CRC missed)."""
    data = bytes(data)
    pos = data.find(STUFF_PATTERN)
    if pos < 0:
        return data
    out = bytearray()
    start = 0
    while pos >= 0:
        end = pos + 3
        if data[end : end + 1] != b"\xfd":
            raise ProtocolError("FF FF FD without its stuffing FD", data)
        out += data[start:end]
        start = end + 1
        pos = data.find(STUFF_PATTERN, start)
    out += data[start:]
    return bytes(out)


# -- encoding -------------------------------------------------------------------------------
def _check_int(name: str, value: int, low: int, high: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
        raise ValueError(f"{name} must be an int in {low}..{high}, got {value!r}")


def _check_id(dxl_id: int, *, broadcast: bool) -> None:
    if broadcast and dxl_id == BROADCAST_ID:
        return
    if not isinstance(dxl_id, int) or isinstance(dxl_id, bool) or not 0 <= dxl_id <= MAX_ID:
        allowed = f"0..{MAX_ID}" + (f" or {BROADCAST_ID:#04x}" if broadcast else "")
        raise ValueError(f"id must be {allowed}, got {dxl_id!r}")


def _frame(dxl_id: int, body: bytes) -> bytes:
    """Header, ID, LEN, stuffed ``body`` (instruction..params), CRC."""
    stuffed = stuff(body)
    length = len(stuffed) + 2
    if length > 0xFFFF:
        raise ValueError(f"a packet of {len(body)} bytes does not fit LEN (max 65535)")
    packet = HEADER + bytes((dxl_id, length & 0xFF, length >> 8)) + stuffed
    crc = crc16(packet)
    return packet + bytes((crc & 0xFF, crc >> 8))


def u16(value: int) -> bytes:
    return int(value).to_bytes(2, "little")


def encode_instruction(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet to ``dxl_id`` (0..252, or 0xFE for broadcast)."""
    _check_id(dxl_id, broadcast=True)
    _check_int("instruction", instruction, 0, 0xFF)
    if instruction == STATUS:
        raise ValueError("0x55 is the status packet's instruction; use encode_status")
    return _frame(dxl_id, bytes((instruction,)) + bytes(params))


def encode_ping(dxl_id: int) -> bytes:
    """PING ``dxl_id`` (answered with model number L/H and firmware version)."""
    return encode_instruction(dxl_id, PING)


def encode_read(dxl_id: int, address: int, length: int) -> bytes:
    """READ ``length`` bytes from ``address`` (both 2 bytes, little-endian)."""
    _check_id(dxl_id, broadcast=False)
    _check_int("address", address, 0, 0xFFFF)
    _check_int("length", length, 1, 0xFFFF)
    return encode_instruction(dxl_id, READ, u16(address) + u16(length))


def encode_write(dxl_id: int, address: int, data: bytes) -> bytes:
    """WRITE ``data`` (at least one byte) at ``address``."""
    _check_int("address", address, 0, 0xFFFF)
    if not data:
        raise ValueError("WRITE needs at least one data byte")
    return encode_instruction(dxl_id, WRITE, u16(address) + bytes(data))


def encode_reg_write(dxl_id: int, address: int, data: bytes) -> bytes:
    """REG_WRITE (executed on ACTION)."""
    _check_int("address", address, 0, 0xFFFF)
    if not data:
        raise ValueError("REG_WRITE needs at least one data byte")
    return encode_instruction(dxl_id, REG_WRITE, u16(address) + bytes(data))


def encode_action(dxl_id: int) -> bytes:
    return encode_instruction(dxl_id, ACTION)


def encode_reboot(dxl_id: int) -> bytes:
    """REBOOT: the servo restarts (RAM to defaults, torque off, hardware errors cleared)."""
    return encode_instruction(dxl_id, REBOOT)


def encode_factory_reset(dxl_id: int, mode: Literal[0xFF, 0x01, 0x02] = 0x02) -> bytes:
    """FACTORY_RESET: 0xFF everything, 0x01 all but the ID, 0x02 all but ID and baud rate."""
    if mode not in (0xFF, 0x01, 0x02):
        raise ValueError(f"factory reset mode must be 0xFF, 0x01 or 0x02, got {mode!r}")
    return encode_instruction(dxl_id, FACTORY_RESET, bytes((mode,)))


def encode_sync_read(address: int, length: int, ids: Sequence[int]) -> bytes:
    """Broadcast SYNC_READ of ``length`` bytes at ``address`` from each of ``ids``; each servo
    answers with its own status packet, in the order of ``ids``."""
    _check_int("address", address, 0, 0xFFFF)
    _check_int("length", length, 1, 0xFFFF)
    if not ids:
        raise ValueError("SYNC_READ needs at least one id")
    for dxl_id in ids:
        _check_id(dxl_id, broadcast=False)
    return encode_instruction(BROADCAST_ID, SYNC_READ, u16(address) + u16(length) + bytes(ids))


def encode_sync_write(address: int, length: int, items: Iterable[tuple[int, bytes]]) -> bytes:
    """Broadcast SYNC_WRITE of ``length`` bytes at ``address``; items are ``(id, data)``."""
    _check_int("address", address, 0, 0xFFFF)
    _check_int("length", length, 1, 0xFFFF)
    params = bytearray(u16(address) + u16(length))
    count = 0
    for dxl_id, data in items:
        _check_id(dxl_id, broadcast=False)
        if len(data) != length:
            raise ValueError(f"SYNC_WRITE data for id {dxl_id} has {len(data)} bytes, not {length}")
        params.append(dxl_id)
        params += data
        count += 1
    if not count:
        raise ValueError("SYNC_WRITE needs at least one (id, data) item")
    return encode_instruction(BROADCAST_ID, SYNC_WRITE, bytes(params))


def encode_status(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet from servo ``dxl_id`` (never broadcast)."""
    _check_id(dxl_id, broadcast=False)
    _check_int("error", error, 0, 0xFF)
    return _frame(dxl_id, bytes((STATUS, error)) + bytes(params))


# -- decoding one frame ---------------------------------------------------------------------
def frame_length(frame: bytes) -> int:
    """Total bytes of the frame whose first 7 bytes are given (header..LEN_H)."""
    return PREFIX + frame[5] + (frame[6] << 8)


def crc_ok(frame: bytes) -> bool:
    """Whether a complete frame's last two bytes are the CRC of the rest."""
    if len(frame) < PREFIX + 2:
        return False
    return crc16(memoryview(frame)[:-2]) == frame[-2] | (frame[-1] << 8)


def _split(frame: bytes, *, status: bool) -> tuple[int, bytes]:
    """Validate one complete frame; return (id, unstuffed instruction..params)."""
    frame = bytes(frame)
    min_len = MIN_STATUS_LEN if status else MIN_INSTRUCTION_LEN
    if len(frame) < PREFIX + min_len or frame[:4] != HEADER:
        raise ProtocolError("not a Protocol 2.0 frame (bad header or too short)", frame)
    dxl_id = frame[4]
    if dxl_id > (MAX_ID if status else BROADCAST_ID) or dxl_id == 0xFD:
        raise ProtocolError(f"invalid id {dxl_id:#04x}", frame)
    length = frame[5] | frame[6] << 8
    if length < min_len or len(frame) != PREFIX + length:
        raise ProtocolError(f"LEN {length} does not match a frame of {len(frame)} bytes", frame)
    if not crc_ok(frame):
        expected = crc16(frame[:-2])
        got = frame[-2] | frame[-1] << 8
        raise ProtocolError(f"bad CRC {got:#06x}, expected {expected:#06x}", frame)
    body = unstuff(frame[PREFIX:-2])
    if (body[0] == STATUS) != status:
        what = "a status" if status else "an instruction"
        raise ProtocolError(f"instruction {body[0]:#04x} is not {what} packet", frame)
    return dxl_id, body


def decode_instruction(frame: bytes) -> InstructionPacket:
    """Decode exactly one instruction frame; :class:`ProtocolError` if it is not valid."""
    dxl_id, body = _split(frame, status=False)
    return InstructionPacket(dxl_id, body[0], body[1:])


def decode_status(frame: bytes) -> StatusPacket:
    """Decode exactly one status frame; :class:`ProtocolError` if it is not valid."""
    dxl_id, body = _split(frame, status=True)
    if len(body) < 2:
        raise ProtocolError("status packet without its ERR byte", frame)
    return StatusPacket(dxl_id, body[1], body[2:])


# -- stream framing -------------------------------------------------------------------------
class PacketReader:
    """Incremental framer with resync for a byte stream of one direction.

    ``feed`` returns the complete, valid packets found so far (in stream order) and keeps a
    trailing partial frame for the next call. A candidate frame starts at ``FF FF FD 00``. It is
    refused, and the search goes on from the byte after its first header byte, when:

    * its ID cannot occur (0xFD, 0xFF; broadcast 0xFE in a status stream): ``bad_ids``;
    * LEN is below the minimum or above ``max_length``: ``length_errors``;
    * the CRC fails: ``crc_errors``;
    * the instruction byte is wrong for the stream (0x55 in an instruction stream, anything else
      in a status stream), or a status has no ERR byte: ``kind_errors``;
    * the CRC holds but the stuffing does not (an ``FF FF FD`` without its extra ``FD``):
      ``stuffing_errors``.

    ``discarded_bytes`` counts every byte not part of a returned packet; ``packets`` the packets
    returned. Refusing a frame costs only the bytes up to the next header, so a valid packet
    behind noise (or inside a frame with a corrupted LEN) is still found.
    """

    def __init__(self, kind: Literal["status", "instruction"], *,
                 max_length: int = DEFAULT_MAX_LEN):
        if kind not in ("status", "instruction"):
            raise ValueError(f"kind must be 'status' or 'instruction', got {kind!r}")
        self.kind = kind
        self._status = kind == "status"
        self._min_len = MIN_STATUS_LEN if self._status else MIN_INSTRUCTION_LEN
        if not isinstance(max_length, int) or not self._min_len <= max_length <= 0xFFFF:
            raise ValueError(f"max_length must be in {self._min_len}..65535, got {max_length!r}")
        self.max_length = max_length
        self._max_id = MAX_ID if self._status else BROADCAST_ID
        self._buf = bytearray()
        self.packets = 0
        self.crc_errors = 0
        self.length_errors = 0
        self.stuffing_errors = 0
        self.kind_errors = 0
        self.bad_ids = 0
        self.discarded_bytes = 0

    @property
    def pending(self) -> int:
        """Bytes held back as the start of a frame not yet complete."""
        return len(self._buf)

    @property
    def errors(self) -> int:
        """Frames refused so far, for any reason."""
        return (self.crc_errors + self.length_errors + self.stuffing_errors + self.kind_errors
                + self.bad_ids)

    def reset(self) -> None:
        """Drop buffered partial data (counters are kept)."""
        self._buf.clear()

    def feed(self, data: bytes) -> list[StatusPacket | InstructionPacket]:
        """Append ``data`` and return the packets completed by it, in stream order."""
        buf = self._buf
        buf += data
        out: list[StatusPacket | InstructionPacket] = []
        pos = self._scan(buf, out)
        del buf[:pos]
        self.packets += len(out)
        return out

    def _scan(self, buf: bytearray, out: list) -> int:
        """Frame the packets of ``buf`` into ``out``; return the first unconsumed index."""
        n = len(buf)
        pos = 0
        while True:
            start = buf.find(HEADER, pos)
            if start < 0:
                # keep a tail that may be the beginning of the next header
                keep = max(pos, n - 3)
                while keep < n and not HEADER.startswith(bytes(buf[keep:])):
                    keep += 1
                self.discarded_bytes += keep - pos
                return keep
            self.discarded_bytes += start - pos
            pos = start
            if n - pos < PREFIX:
                return pos
            dxl_id = buf[pos + 4]
            length = buf[pos + 5] | buf[pos + 6] << 8
            if dxl_id > self._max_id or dxl_id == 0xFD:
                self.bad_ids += 1
            elif not self._min_len <= length <= self.max_length:
                self.length_errors += 1
            else:
                end = pos + PREFIX + length
                if end > n:
                    return pos
                packet = self._packet(buf, pos, end)
                if packet is not None:
                    out.append(packet)
                    pos = end
                    continue
            self.discarded_bytes += 1
            pos += 1

    def _packet(self, buf: bytearray, pos: int, end: int):
        frame = bytes(buf[pos:end])
        if crc16(frame[:-2]) != frame[-2] | frame[-1] << 8:
            self.crc_errors += 1
            return None
        try:
            body = unstuff(frame[PREFIX:-2])
        except ProtocolError:
            self.stuffing_errors += 1
            return None
        if self._status:
            if body[0] != STATUS or len(body) < 2:
                self.kind_errors += 1
                return None
            return StatusPacket(frame[4], body[1], body[2:])
        if body[0] == STATUS:
            self.kind_errors += 1
            return None
        return InstructionPacket(frame[4], body[0], body[1:])
