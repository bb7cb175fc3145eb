"""The Protocol 2.0 control table of the MX-64(2.0) and the X-series (addresses 0..146).

Pure data and helpers; used by the driver (to decode a READ), by the firmware emulator (to back
the whole table) and by the in-process simulator. Multi-byte values are little-endian; the
``signed`` fields are two's complement. Source: ``protocols.md`` 1.5 and the ROBOTIS e-Manual
(MX-64(2.0) and XM430 pages); the indirect-address area (168..) is not modelled.
"""

from __future__ import annotations

from typing import NamedTuple

from taskforge_dynamixel2 import units


class Entry(NamedTuple):
    address: int
    size: int
    writable: bool
    eeprom: bool
    default: int
    low: int  #: smallest value a WRITE may give it (read-only fields: the encoding's range)
    high: int
    signed: bool = False


_S32 = (-(2**31), 2**31 - 1)

# name: Entry(address, size, writable, eeprom, factory default, low, high, signed)
TABLE: dict[str, Entry] = {
    # -- EEPROM (writable only with Torque Enable = 0) --
    "model_number": Entry(0, 2, False, True, 311, 0, 0xFFFF),
    "model_information": Entry(2, 4, False, True, 0, 0, 2**32 - 1),
    "firmware_version": Entry(6, 1, False, True, 41, 0, 0xFF),
    "id": Entry(7, 1, True, True, 1, 0, 252),
    "baud_rate": Entry(8, 1, True, True, 1, 0, 7),
    "return_delay_time": Entry(9, 1, True, True, 250, 0, 254),
    "drive_mode": Entry(10, 1, True, True, 0, 0, 5),
    "operating_mode": Entry(11, 1, True, True, 3, 0, 16),
    "secondary_id": Entry(12, 1, True, True, 255, 0, 255),
    "protocol_type": Entry(13, 1, True, True, 2, 1, 2),
    "homing_offset": Entry(20, 4, True, True, 0, -1_044_479, 1_044_479, True),
    "moving_threshold": Entry(24, 4, True, True, 10, 0, 1023),
    "temperature_limit": Entry(31, 1, True, True, 80, 0, 100),
    "max_voltage_limit": Entry(32, 2, True, True, 160, 95, 160),
    "min_voltage_limit": Entry(34, 2, True, True, 95, 95, 160),
    "pwm_limit": Entry(36, 2, True, True, 885, 0, 885),
    "current_limit": Entry(38, 2, True, True, 1941, 0, 1941),
    "acceleration_limit": Entry(40, 4, True, True, 32767, 0, 32767),
    "velocity_limit": Entry(44, 4, True, True, 285, 0, 1023),
    "max_position_limit": Entry(48, 4, True, True, 4095, 0, 4095),
    "min_position_limit": Entry(52, 4, True, True, 0, 0, 4095),
    "shutdown": Entry(63, 1, True, True, 52, 0, 0xFF),
    # -- RAM --
    "torque_enable": Entry(64, 1, True, False, 0, 0, 1),
    "led": Entry(65, 1, True, False, 0, 0, 1),
    "status_return_level": Entry(68, 1, True, False, 2, 0, 2),
    "registered_instruction": Entry(69, 1, False, False, 0, 0, 1),
    "hardware_error_status": Entry(70, 1, False, False, 0, 0, 0xFF),
    "velocity_i_gain": Entry(76, 2, True, False, 1920, 0, 16383),
    "velocity_p_gain": Entry(78, 2, True, False, 100, 0, 16383),
    "position_d_gain": Entry(80, 2, True, False, 0, 0, 16383),
    "position_i_gain": Entry(82, 2, True, False, 0, 0, 16383),
    "position_p_gain": Entry(84, 2, True, False, 850, 0, 16383),
    "feedforward_2nd_gain": Entry(88, 2, True, False, 0, 0, 16383),
    "feedforward_1st_gain": Entry(90, 2, True, False, 0, 0, 16383),
    "bus_watchdog": Entry(98, 1, True, False, 0, 0, 127),
    "goal_pwm": Entry(100, 2, True, False, 0, -885, 885, True),
    "goal_current": Entry(102, 2, True, False, 0, -1941, 1941, True),
    "goal_velocity": Entry(104, 4, True, False, 0, -1023, 1023, True),
    "profile_acceleration": Entry(108, 4, True, False, 0, 0, 32767),
    "profile_velocity": Entry(112, 4, True, False, 0, 0, 32767),
    "goal_position": Entry(116, 4, True, False, 0, -1_048_575, 1_048_575, True),
    "realtime_tick": Entry(120, 2, False, False, 0, 0, 32767),
    "moving": Entry(122, 1, False, False, 0, 0, 1),
    "moving_status": Entry(123, 1, False, False, 0, 0, 0xFF),
    "present_pwm": Entry(124, 2, False, False, 0, -885, 885, True),
    "present_current": Entry(126, 2, False, False, 0, -32768, 32767, True),
    "present_velocity": Entry(128, 4, False, False, 0, *_S32, True),
    "present_position": Entry(132, 4, False, False, 0, *_S32, True),
    "velocity_trajectory": Entry(136, 4, False, False, 0, *_S32, True),
    "position_trajectory": Entry(140, 4, False, False, 0, *_S32, True),
    "present_input_voltage": Entry(144, 2, False, False, 120, 0, 0xFFFF),
    "present_temperature": Entry(146, 1, False, False, 25, 0, 0xFF),
}

TABLE_SIZE = 147  #: addresses 0..146 exist (the reserved ones read 0)

#: Operating Mode (11) values
MODE_CURRENT = 0
MODE_VELOCITY = 1
MODE_POSITION = 3
MODE_EXTENDED_POSITION = 4
MODE_CURRENT_BASED_POSITION = 5
MODE_PWM = 16
OPERATING_MODES = frozenset({0, 1, 3, 4, 5, 16})

#: Hardware Error Status (70) bits; Shutdown (63) uses the same bits
HW_INPUT_VOLTAGE = 0x01
HW_OVERHEATING = 0x04
HW_ENCODER = 0x08
HW_ELECTRICAL_SHOCK = 0x10
HW_OVERLOAD = 0x20
HW_ERROR_NAMES = ((HW_INPUT_VOLTAGE, "input voltage"), (HW_OVERHEATING, "overheating"),
                  (HW_ENCODER, "motor encoder"), (HW_ELECTRICAL_SHOCK, "electrical shock"),
                  (HW_OVERLOAD, "overload"))

#: Bus Watchdog (98): 20 ms per unit; the firmware sets it to this (-1) when it expires
WATCHDOG_UNIT_S = 0.020
WATCHDOG_EXPIRED = 0xFF

#: The block every read-write cycle reads: Present Current (126) .. Present Temperature (146),
#: 21 contiguous bytes (current, velocity, position, two trajectory registers, input voltage,
#: temperature). One READ of 21 bytes costs 11 bytes (110 us at 1 Mbaud) more than reading the
#: 10 bytes 126..135 alone, far less than the extra round trip (USB latency, return delay) a
#: second READ for temperature and voltage would add.
CYCLE_START = 126
CYCLE_LENGTH = 21


class Model(NamedTuple):
    number: int
    name: str
    ma_per_unit: float  #: Goal / Present Current, mA per unit
    current_limit: int  #: factory Current Limit (38), units


#: Servos this device knows (the current unit differs between the MX(2.0) and X series).
MODELS: dict[int, Model] = {m.number: m for m in (
    Model(311, "MX-64(2.0)", 3.36, 1941),
    Model(321, "MX-106(2.0)", 3.36, 2047),
    Model(1020, "XM430-W350", 2.69, 1193),
    Model(1030, "XM430-W210", 2.69, 1193),
    Model(1120, "XM540-W270", 2.69, 2047),
    Model(1130, "XM540-W150", 2.69, 2047),
)}
MX64_2 = MODELS[311]


def owner_map() -> list[str | None]:
    """Field name owning each address 0..146 (None: reserved)."""
    owners: list[str | None] = [None] * TABLE_SIZE
    for name, entry in TABLE.items():
        for addr in range(entry.address, entry.address + entry.size):
            owners[addr] = name
    return owners


def read_field(block: bytes, name: str, start: int = 0) -> int:
    """Value of field ``name`` from ``block``, a READ reply that began at address ``start``."""
    entry = TABLE[name]
    offset = entry.address - start
    if offset < 0 or offset + entry.size > len(block):
        raise KeyError(f"{name} (addr {entry.address}) is not in {len(block)} bytes from {start}")
    return int.from_bytes(block[offset : offset + entry.size], "little", signed=entry.signed)


def encode_field(name: str, value: int) -> bytes:
    """Little-endian bytes of ``value`` for field ``name`` (two's complement if signed)."""
    entry = TABLE[name]
    return int(value).to_bytes(entry.size, "little", signed=entry.signed and value < 0)


def hardware_error_names(bits: int) -> list[str]:
    return [name for bit, name in HW_ERROR_NAMES if bits & bit]


def cycle_fields(block: bytes, error: int, hardware_error: int, ma_per_unit: float
                 ) -> tuple[float, ...]:
    """The packet fields of the device from a cycle READ of 126..146 (see ``CYCLE_START``):
    ``(position_rad, velocity_rad_s, current_ma, voltage_v, temperature_c, error,
    hardware_error)``; ``error`` is the status packet's ERR byte, ``hardware_error`` the bits of
    Hardware Error Status (70)."""
    start = CYCLE_START
    return (
        units.ticks_to_rad(read_field(block, "present_position", start)),
        units.velocity_to_rad_s(read_field(block, "present_velocity", start)),
        units.current_to_ma(read_field(block, "present_current", start), ma_per_unit),
        units.voltage_to_v(read_field(block, "present_input_voltage", start)),
        float(read_field(block, "present_temperature", start)),
        float(error),
        float(hardware_error),
    )
