"""Dynamixel Protocol 1.0 codec (pure: no I/O, no sleeping).

Frames (see ``/work/shared/reference/protocols.md`` section 1)::

    instruction  FF FF ID LEN INST P1..PN CHK
    status       FF FF ID LEN ERR  P1..PN CHK      LEN = N + 2
    CHK = ~(ID + LEN + INST|ERR + sum(P)) & 0xFF

Encoders validate their inputs and raise :class:`ValueError`; decoders of a single frame raise
:class:`~taskforge.errors.ProtocolError`. :class:`PacketReader` frames a byte stream incrementally
and resynchronises after noise, never returning a packet whose checksum fails.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from taskforge.errors import ProtocolError

# -- instructions ---------------------------------------------------------------------------
PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
RESET = 0x06
SYNC_WRITE = 0x83
BULK_READ = 0x92

BROADCAST_ID = 0xFE
MAX_ID = 253
HEADER = b"\xff\xff"
#: LEN counts the parameters plus INST/ERR and CHK, and must fit one byte.
MIN_LEN = 2
MAX_PARAMS = 0xFF - MIN_LEN

# -- error bits of a status packet ----------------------------------------------------------
ERR_INPUT_VOLTAGE = 0x01
ERR_ANGLE_LIMIT = 0x02
ERR_OVERHEATING = 0x04
ERR_RANGE = 0x08
ERR_CHECKSUM = 0x10
ERR_OVERLOAD = 0x20
ERR_INSTRUCTION = 0x40
#: Bit 7 of the error byte is always 0 (e-Manual): a status with it set is corrupt.
ERR_NEVER_SET = 0x80

_ERROR_BITS: tuple[tuple[int, str], ...] = (
    (ERR_INPUT_VOLTAGE, "input_voltage"),
    (ERR_ANGLE_LIMIT, "angle_limit"),
    (ERR_OVERHEATING, "overheating"),
    (ERR_RANGE, "range"),
    (ERR_CHECKSUM, "checksum"),
    (ERR_OVERLOAD, "overload"),
    (ERR_INSTRUCTION, "instruction"),
    # The manual says bit 7 is always 0; name it anyway so that no set bit is silently dropped.
    (0x80, "bit7"),
)


def error_names(error: int) -> list[str]:
    """Names of the bits set in a status error byte, lowest bit first.

    ``error_names(0x24) == ["overheating", "overload"]``.
    """
    return [name for bit, name in _ERROR_BITS if error & bit]


@dataclass(frozen=True, slots=True)
class InstructionPacket:
    """A decoded instruction packet (host -> servo)."""

    id: int
    instruction: int
    params: bytes


@dataclass(frozen=True, slots=True)
class StatusPacket:
    """A decoded status packet (servo -> host)."""

    id: int
    error: int
    params: bytes

    @property
    def errors(self) -> list[str]:
        """Names of the error bits set in :attr:`error`."""
        return error_names(self.error)


# -- encoding -------------------------------------------------------------------------------
def checksum(body: bytes) -> int:
    """Protocol 1.0 checksum of ``body`` = ID..last parameter: ``~sum(body) & 0xFF``."""
    return ~sum(body) & 0xFF


def _check_byte(name: str, value: int, low: int = 0, high: int = 0xFF) -> None:
    if not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name} must be an int in {low}..{high}, got {value!r}")


def _check_id(dxl_id: int, *, broadcast: bool) -> None:
    if broadcast and dxl_id == BROADCAST_ID:
        return
    if not isinstance(dxl_id, int) or not 0 <= dxl_id <= MAX_ID:
        allowed = f"0..{MAX_ID}" + (f" or {BROADCAST_ID:#04x}" if broadcast else "")
        raise ValueError(f"id must be {allowed}, got {dxl_id!r}")


def _frame(dxl_id: int, code: int, params: bytes) -> bytes:
    """``FF FF ID LEN code params CHK``; LEN must fit one byte."""
    if len(params) > MAX_PARAMS:
        raise ValueError(f"{len(params)} parameter bytes do not fit a packet (max {MAX_PARAMS})")
    body = bytes((dxl_id, len(params) + MIN_LEN, code)) + params
    return HEADER + body + bytes((checksum(body),))


def encode_instruction(dxl_id: int, instruction: int, params: bytes = b"") -> bytes:
    """An instruction packet to ``dxl_id`` (0..253, or 0xFE for broadcast)."""
    _check_id(dxl_id, broadcast=True)
    _check_byte("instruction", instruction)
    return _frame(dxl_id, instruction, bytes(params))


def encode_ping(dxl_id: int) -> bytes:
    """PING ``dxl_id``."""
    return encode_instruction(dxl_id, PING)


def encode_read(dxl_id: int, address: int, length: int) -> bytes:
    """READ ``length`` bytes from ``address``.

    ``length`` is limited to 1..253 because the reply's LEN (``length + 2``) must fit one byte.
    """
    _check_byte("address", address)
    _check_byte("length", length, 1, MAX_PARAMS)
    return encode_instruction(dxl_id, READ, bytes((address, length)))


def encode_write(dxl_id: int, address: int, data: bytes) -> bytes:
    """WRITE ``data`` (at least one byte) at ``address``."""
    _check_byte("address", address)
    if not data:
        raise ValueError("WRITE needs at least one data byte")
    return encode_instruction(dxl_id, WRITE, bytes((address,)) + bytes(data))


def encode_sync_write(address: int, data_length: int, items: Sequence[tuple[int, bytes]]) -> bytes:
    """Broadcast SYNC_WRITE of ``data_length`` bytes at ``address``; items are ``(id, data)``."""
    _check_byte("address", address)
    _check_byte("data_length", data_length, 1, 0xFF)
    if not items:
        raise ValueError("SYNC_WRITE needs at least one (id, data) item")
    params = bytearray((address, data_length))
    for dxl_id, data in items:
        _check_id(dxl_id, broadcast=False)
        if len(data) != data_length:
            raise ValueError(
                f"SYNC_WRITE data for id {dxl_id} has {len(data)} bytes, not {data_length}"
            )
        params.append(dxl_id)
        params += data
    return encode_instruction(BROADCAST_ID, SYNC_WRITE, bytes(params))


def encode_bulk_read(items: Sequence[tuple[int, int, int]]) -> bytes:
    """Broadcast BULK_READ; items are ``(length, id, address)`` in the manual's order."""
    if not items:
        raise ValueError("BULK_READ needs at least one (length, id, address) item")
    params = bytearray((0x00,))
    for length, dxl_id, address in items:
        _check_byte("length", length, 1, MAX_PARAMS)
        _check_id(dxl_id, broadcast=False)
        _check_byte("address", address)
        params += bytes((length, dxl_id, address))
    return encode_instruction(BROADCAST_ID, BULK_READ, bytes(params))


def encode_status(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    """A status packet from servo ``dxl_id`` (0..253: a status never comes from broadcast)."""
    _check_id(dxl_id, broadcast=False)
    _check_byte("error", error)
    return _frame(dxl_id, error, bytes(params))


# -- decoding one frame ---------------------------------------------------------------------
def _split_frame(frame: bytes, *, broadcast: bool) -> tuple[int, int, bytes]:
    """Validate one complete frame; return (id, INST or ERR, params)."""
    frame = bytes(frame)
    if len(frame) < 4 + MIN_LEN or frame[:2] != HEADER:
        raise ProtocolError("not a Protocol 1.0 frame (bad header or too short)", frame)
    dxl_id, length = frame[2], frame[3]
    if dxl_id == 0xFF or (dxl_id == BROADCAST_ID and not broadcast):
        raise ProtocolError(f"invalid id {dxl_id:#04x}", frame)
    if length < MIN_LEN or len(frame) != length + 4:
        raise ProtocolError(f"LEN {length} does not match a frame of {len(frame)} bytes", frame)
    if (sum(frame[2:]) & 0xFF) != 0xFF:
        expected = checksum(frame[2:-1])
        raise ProtocolError(f"bad checksum {frame[-1]:#04x}, expected {expected:#04x}", frame)
    return dxl_id, frame[4], frame[5:-1]


def decode_instruction(frame: bytes) -> InstructionPacket:
    """Decode exactly one instruction frame; :class:`ProtocolError` if it is not valid."""
    return InstructionPacket(*_split_frame(frame, broadcast=True))


def decode_status(frame: bytes) -> StatusPacket:
    """Decode exactly one status frame; :class:`ProtocolError` if it is not valid (also when the
    error byte has bit 7 set, which a servo never sends: a corruption that passed the checksum)."""
    packet = StatusPacket(*_split_frame(frame, broadcast=False))
    if packet.error & ERR_NEVER_SET:
        raise ProtocolError("status error byte has bit 7 set (always 0 on the servo)", frame)
    return packet


# -- stream framing -------------------------------------------------------------------------
class PacketReader:
    """Incremental framer with resync for a byte stream (one direction).

    ``feed`` returns the complete, checksum-valid packets found so far and keeps a trailing partial
    frame for the next call. After a bad checksum or an impossible LEN (< 2) it discards one byte
    and searches for the next ``FF FF`` header, so noise costs at most the packets it overlaps.
    An ``FF`` where the ID should be (``FF FF FF 01 ...``) is treated as an extra header byte.

    Counters: ``packets`` (returned), ``checksum_errors``, ``length_errors``, ``bad_error_bytes``
    (status frames with a valid checksum but bit 7 of the error byte set, which a servo never
    sends: refused like a bad checksum) and ``discarded_bytes`` (bytes skipped while searching
    for a header or resyncing).
    """

    def __init__(self, kind: Literal["status", "instruction"]):
        if kind not in ("status", "instruction"):
            raise ValueError(f"kind must be 'status' or 'instruction', got {kind!r}")
        self.kind = kind
        self._make = StatusPacket if kind == "status" else InstructionPacket
        # Status packets never carry the broadcast id; 0xFF is never an id.
        self._bad_ids = frozenset((0xFF, BROADCAST_ID) if kind == "status" else (0xFF,))
        self._buf = bytearray()
        self.packets = 0
        self.checksum_errors = 0
        self.length_errors = 0
        self.bad_error_bytes = 0
        self.discarded_bytes = 0
        self._never_set = ERR_NEVER_SET if kind == "status" else 0

    @property
    def pending(self) -> int:
        """Bytes held back as the start of a frame not yet complete."""
        return len(self._buf)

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
        """Frame packets of ``buf`` into ``out``; return the index of the first unconsumed byte."""
        n = len(buf)
        pos = 0
        while True:
            start = buf.find(HEADER, pos)
            if start < 0:
                # Keep a trailing FF: it may be the first byte of the next header.
                keep = n - 1 if n > pos and buf[-1] == 0xFF else n
                self.discarded_bytes += keep - pos
                return keep
            self.discarded_bytes += start - pos
            pos = start
            if n - pos < 4:
                return pos
            length = buf[pos + 3]
            if buf[pos + 2] in self._bad_ids:
                skip = True
            elif length < MIN_LEN:
                self.length_errors += 1
                skip = True
            else:
                end = pos + 4 + length
                if end > n:
                    return pos
                # ID + LEN + code + params + CHK sums to 0xFF (mod 256) exactly when CHK is right.
                skip = (sum(buf[pos + 2 : end]) & 0xFF) != 0xFF
                if skip:
                    self.checksum_errors += 1
                elif buf[pos + 4] & self._never_set:
                    self.bad_error_bytes += 1
                    skip = True
                else:
                    params = bytes(buf[pos + 5 : end - 1])
                    out.append(self._make(buf[pos + 2], buf[pos + 4], params))
                    pos = end
            if skip:
                self.discarded_bytes += 1
                pos += 1
