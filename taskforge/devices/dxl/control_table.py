"""The MX-64 Protocol 1.0 control table layout (addresses and sizes; multi-byte little-endian).

Pure data and two helpers; used by the adapter (to decode a block READ) and by the simulator
(to back a full control table).
"""

from __future__ import annotations

from typing import NamedTuple


class Entry(NamedTuple):
    address: int
    size: int
    writable: bool
    eeprom: bool
    default: int


# name: (address, size, writable, eeprom, factory default)
TABLE: dict[str, Entry] = {
    "model_number": Entry(0, 2, False, True, 310),
    "firmware_version": Entry(2, 1, False, True, 41),
    "id": Entry(3, 1, True, True, 1),
    "baud_rate": Entry(4, 1, True, True, 34),
    "return_delay_time": Entry(5, 1, True, True, 250),
    "cw_angle_limit": Entry(6, 2, True, True, 0),
    "ccw_angle_limit": Entry(8, 2, True, True, 4095),
    "temperature_limit": Entry(11, 1, True, True, 80),
    "min_voltage_limit": Entry(12, 1, True, True, 60),
    "max_voltage_limit": Entry(13, 1, True, True, 160),
    "max_torque": Entry(14, 2, True, True, 1023),
    "status_return_level": Entry(16, 1, True, True, 2),
    "alarm_led": Entry(17, 1, True, True, 36),
    "shutdown": Entry(18, 1, True, True, 36),
    "multi_turn_offset": Entry(20, 2, True, True, 0),
    "resolution_divider": Entry(22, 1, True, True, 1),
    "torque_enable": Entry(24, 1, True, False, 0),
    "led": Entry(25, 1, True, False, 0),
    "d_gain": Entry(26, 1, True, False, 0),
    "i_gain": Entry(27, 1, True, False, 0),
    "p_gain": Entry(28, 1, True, False, 32),
    "goal_position": Entry(30, 2, True, False, 0),
    "moving_speed": Entry(32, 2, True, False, 0),
    "torque_limit": Entry(34, 2, True, False, 1023),
    "present_position": Entry(36, 2, False, False, 0),
    "present_speed": Entry(38, 2, False, False, 0),
    "present_load": Entry(40, 2, False, False, 0),
    "present_voltage": Entry(42, 1, False, False, 120),
    "present_temperature": Entry(43, 1, False, False, 25),
    "registered": Entry(44, 1, False, False, 0),
    "moving": Entry(46, 1, False, False, 0),
    "lock": Entry(47, 1, True, False, 0),
    "punch": Entry(48, 2, True, False, 0),
    "current": Entry(68, 2, True, False, 2048),
    "torque_control_mode_enable": Entry(70, 1, True, False, 0),
    "goal_torque": Entry(71, 2, True, False, 0),
    "goal_acceleration": Entry(73, 1, True, False, 0),
}

#: Bytes the study's cycle reads in one block: addresses 0..73.
BLOCK_START = 0
BLOCK_LENGTH = 74
#: Size of the simulated control table (addresses 0..73 exist; others read as 0).
TABLE_SIZE = 74


def read_field(block: bytes, name: str, start: int = BLOCK_START) -> int:
    """Value of field ``name`` from ``block``, a READ reply that began at address ``start``."""
    entry = TABLE[name]
    offset = entry.address - start
    if offset < 0 or offset + entry.size > len(block):
        raise KeyError(f"{name} (addr {entry.address}) is not in {len(block)} bytes from {start}")
    return int.from_bytes(block[offset : offset + entry.size], "little")


def encode_field(name: str, value: int) -> bytes:
    """Little-endian bytes of ``value`` for field ``name``."""
    entry = TABLE[name]
    return int(value).to_bytes(entry.size, "little")
