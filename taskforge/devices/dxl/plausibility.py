"""Plausibility checks of a 74-byte control-table block, beyond Protocol 1.0's checksum.

The Protocol 1.0 checksum is one byte: two bit flips of the same weight in opposite directions
cancel in the sum, so a line corrupting 1 % of its bytes delivers a corrupt block that passes
the checksum every few thousand packets. Reading the whole block every cycle gives redundancy to
check against (pure functions, no I/O):

* the EEPROM area (addresses 0..23) must equal the block read after set-up: nothing writes it;
* Torque Control Mode Enable (70) must still be 1;
* every register must be within its encoding's range (Present Speed and Load use 11 bits,
  Present Position 12, Moving and Registered are 0 or 1);
* position may not jump faster than the servo can move, nor the temperature by more than a few
  degrees between two packets.
"""

from __future__ import annotations

from taskforge.devices.dxl import control_table as ct

EEPROM_END = 24  #: addresses 0..23
#: Ticks of position change allowed per second (about 15 rad/s, twice the no-load speed).
MAX_TICKS_PER_S = 15.0 * 4096 / (2 * 3.141592653589793)
MAX_TICK_SLACK = 8
MAX_TEMPERATURE_STEP_C = 3


class BlockChecker:
    """Checks successive blocks of one servo (stateful only for the rate limits)."""

    def __init__(self, reference: bytes):
        if len(reference) < ct.BLOCK_LENGTH:
            raise ValueError(f"reference block has {len(reference)} bytes, need {ct.BLOCK_LENGTH}")
        self._eeprom = bytes(reference[:EEPROM_END])
        self._last: tuple[float, int, int] | None = None  # (t, position, temperature)

    def check(self, block: bytes, t: float) -> str | None:
        """None when ``block`` (received at time ``t``, seconds) is plausible, else why not."""
        if block[:EEPROM_END] != self._eeprom:
            return "EEPROM echo differs from the set-up block"
        if block[70] != 1:
            return "torque control mode is no longer enabled"
        reason = _ranges(block)
        if reason:
            return reason
        pos = ct.read_field(block, "present_position")
        temp = ct.read_field(block, "present_temperature")
        if self._last is not None:
            t0, pos0, temp0 = self._last
            step = abs(pos - pos0)
            step = min(step, 4096 - step)  # the position wraps in wheel mode
            if step > MAX_TICKS_PER_S * max(0.0, t - t0) + MAX_TICK_SLACK:
                return f"position jumped {step} ticks in {1e3 * (t - t0):.1f} ms"
            if abs(temp - temp0) > MAX_TEMPERATURE_STEP_C:
                return f"temperature jumped from {temp0} to {temp} C"
        self._last = (t, pos, temp)
        return None


def _ranges(block: bytes) -> str | None:
    for name, limit in (("present_position", 4095), ("present_speed", 2047),
                        ("present_load", 2047), ("current", 4095), ("goal_torque", 2047),
                        ("moving", 1), ("registered", 1), ("present_temperature", 150)):
        value = ct.read_field(block, name)
        if value > limit:
            return f"{name} = {value} is out of its range (at most {limit})"
    return None
