"""Plausibility checks of a 74-byte control-table block, beyond Protocol 1.0's checksum.

The Protocol 1.0 checksum is one byte: two bit flips of the same weight in opposite directions
cancel in the sum, so a line corrupting 1 % of its bytes delivers a corrupt block that passes
the checksum every few thousand packets. Reading the whole block every cycle gives redundancy to
check against (pure functions, no I/O):

* the EEPROM area (addresses 0..23) and every RAM register the cycle does not change (gains,
  goal position, moving speed, punch, the unused addresses 50..67, goal acceleration...) must
  equal the block read after set-up;
* Torque Control Mode Enable (70) must still be 1, and Goal Torque (71) must be one of the two
  values written last (a READ precedes the cycle's WRITE, whose reply may have been lost);
* every register must be within its encoding's range (Present Speed and Load use 11 bits,
  Present Position 12, Moving and Registered are 0 or 1);
* position may not jump faster than the servo can move, nor the temperature by more than a few
  degrees between two packets; a fast speed must point the way the position moved;
* the status error byte must fit a valid READ (no range, checksum or instruction error, bit 7
  clear) and the state (overheating and input-voltage bits against the temperature and the
  voltage, with a margin so a real servo at its limit is never refused).

What remains possible: two compensating flips that both land in values that may legitimately
change by that much (low bits of position, speed, load, current, voltage). The fault benchmark
(``bench/faults.py``) measures how often that happens.
"""

from __future__ import annotations

from taskforge.devices.dxl import control_table as ct
from taskforge.devices.dxl import units

EEPROM_END = 24  #: addresses 0..23
#: Addresses that may change between two blocks: torque enable and LED (the firmware's alarm
#: shutdown), torque limit (34-35, reloaded by the firmware after a shutdown), the present
#: values (36-43), moving and lock (46-47), current (68-69), torque mode and goal torque
#: (70-72, checked separately). Registered (44) stays 0: the cycle never uses REG_WRITE.
VARYING = frozenset({24, 25, 34, 35, *range(36, 44), 46, 47, 68, 69, 70, 71, 72})
CONSTANT = tuple(a for a in range(ct.BLOCK_LENGTH) if a not in VARYING)
#: Ticks of position change allowed per second (about 15 rad/s, twice the no-load speed).
MAX_TICKS_PER_S = 15.0 * 4096 / (2 * 3.141592653589793)
MAX_TICK_SLACK = 8
MAX_TEMPERATURE_STEP_C = 3
#: A speed above this (rad/s) must have the sign of a position change of at least
#: MIN_SIGNED_TICKS since the previous block: reversing from -1 to +1 rad/s within one 10 ms
#: cycle takes 200 rad/s^2, far beyond the currents of the tasks (a flipped direction bit).
MIN_SIGNED_SPEED = 1.0
MIN_SIGNED_TICKS = 3
#: Present Voltage change allowed between two received blocks (0.1 V units). Compared with the
#: previous block received, accepted or not, so a real step in the supply costs one packet.
MAX_VOLTAGE_STEP = 3
_READ_ERRORS = 0x08 | 0x10 | 0x40 | 0x80  # range, checksum, instruction, bit 7
_ALARMS = 0x04 | 0x20  # overheating, overload
_MARGIN_C = 2
_MARGIN_DV = 5  # 0.5 V in Present Voltage units


class BlockChecker:
    """Checks successive blocks of one servo (stateful only for the rate limits)."""

    def __init__(self, reference: bytes, *, constant: bool = True):
        if len(reference) < ct.BLOCK_LENGTH:
            raise ValueError(f"reference block has {len(reference)} bytes, need {ct.BLOCK_LENGTH}")
        self._constant = bytes(reference[a] for a in CONSTANT) if constant else None
        self._last: tuple[float, int, int] | None = None  # (t, position, temperature)
        self._volts = reference[42]
        self._torque_limit = ct.read_field(reference, "torque_limit")
        goal = ct.read_field(reference, "goal_torque")
        self._goals = (goal, goal)  # the two Goal Torque values written last

    def wrote_goal_torque(self, value: int) -> None:
        """Tell the checker which Goal Torque value was just written."""
        if value != self._goals[1]:
            self._goals = (self._goals[1], value)

    def check(self, block: bytes, t: float, error: int = 0) -> str | None:
        """None when ``block`` (received at time ``t``, seconds, with status error byte
        ``error``) is plausible, else why not."""
        previous, self._volts = self._volts, block[42]
        if abs(block[42] - previous) > MAX_VOLTAGE_STEP:
            return f"voltage jumped from {previous / 10:g} to {block[42] / 10:g} V"
        if self._constant is not None and bytes(block[a] for a in CONSTANT) != self._constant:
            return "a register that nothing writes differs from the set-up block"
        if block[70] != 1:
            return "torque control mode is no longer enabled"
        limit = ct.read_field(block, "torque_limit")
        if error & _ALARMS:  # the firmware may change the torque limit on an alarm shutdown
            self._torque_limit = limit
        elif limit != self._torque_limit:
            return f"torque limit {limit} changed without an alarm (was {self._torque_limit})"
        goal = ct.read_field(block, "goal_torque")
        if goal not in self._goals:
            return f"goal torque {goal} was never written (last {self._goals[1]})"
        reason = _ranges(block) or _error_byte(block, error)
        if reason:
            return reason
        pos = ct.read_field(block, "present_position")
        temp = ct.read_field(block, "present_temperature")
        if self._last is not None:
            t0, pos0, temp0 = self._last
            delta = (pos - pos0 + 2048) % 4096 - 2048  # signed; the position wraps in wheel mode
            step = abs(delta)
            if step > MAX_TICKS_PER_S * max(0.0, t - t0) + MAX_TICK_SLACK:
                return f"position jumped {step} ticks in {1e3 * (t - t0):.1f} ms"
            speed = units.speed_to_rad_s(ct.read_field(block, "present_speed"))
            if abs(speed) > MIN_SIGNED_SPEED and step >= MIN_SIGNED_TICKS and delta * speed < 0:
                return f"speed {speed:+.2f} rad/s against the motion ({delta:+d} ticks)"
            if abs(temp - temp0) > MAX_TEMPERATURE_STEP_C:
                return f"temperature jumped from {temp0} to {temp} C"
        self._last = (t, pos, temp)
        return None


def _ranges(block: bytes) -> str | None:
    for name, limit in (("present_position", 4095), ("present_speed", 2047),
                        ("present_load", 2047), ("current", 4095), ("goal_torque", 2047),
                        ("torque_limit", 1023), ("torque_enable", 1), ("led", 1), ("lock", 1),
                        ("moving", 1), ("present_temperature", 150)):
        value = ct.read_field(block, name)
        if value > limit:
            return f"{name} = {value} is out of its range (at most {limit})"
    return None


def _error_byte(block: bytes, error: int) -> str | None:
    if error & _READ_ERRORS:
        return f"error byte {error:#04x} cannot answer a valid READ"
    temp, limit = block[43], block[11]
    if error & 0x04 and temp < limit - _MARGIN_C:
        return f"overheating bit at {temp} C (limit {limit} C)"
    if not error & 0x04 and temp > limit + _MARGIN_C:
        return f"no overheating bit at {temp} C (limit {limit} C)"
    volts, low, high = block[42], block[12], block[13]
    outside = volts < low - _MARGIN_DV or volts > high + _MARGIN_DV
    inside = low + _MARGIN_DV <= volts <= high - _MARGIN_DV
    if outside and not error & 0x01:
        return f"voltage {volts / 10:g} V outside its limits without the input-voltage bit"
    if inside and error & 0x01:
        return f"input-voltage bit at {volts / 10:g} V"
    return None
