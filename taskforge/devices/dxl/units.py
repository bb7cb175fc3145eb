"""Unit conversions of the MX-64 Protocol 1.0 control table (pure functions).

Conventions (shared by the adapter, the simulators and the tasks):

* position: ``rad = -pi + 2 pi ticks / 4095`` as in the study's code, so 2048 ticks is ~0 rad;
* speed: Present Speed is 0..2047 with bit 10 the direction (set = CW = negative); one unit is
  0.114 rpm (the manual's figure);
* current: the Current register (addr 68) reads ``mA = 4.5 (value - 2048)``;
* goal torque (addr 71): ``round(|mA| / 4.5)``, plus 1024 for a negative (CW) current;
* positive current drives CCW, which is increasing position.
"""

from __future__ import annotations

import math

TICKS_PER_REV = 4096
TICK_MAX = 4095
RPM_PER_SPEED_UNIT = 0.114
RAD_S_PER_SPEED_UNIT = RPM_PER_SPEED_UNIT * 2.0 * math.pi / 60.0
MA_PER_TORQUE_UNIT = 4.5
MA_PER_CURRENT_UNIT = 4.5
CURRENT_ZERO = 2048
DIRECTION_BIT = 1024


def ticks_to_rad(ticks: int) -> float:
    return -math.pi + 2.0 * math.pi * ticks / TICK_MAX


def rad_to_ticks(rad: float) -> int:
    """Nearest tick for an angle, wrapped into one revolution (0..4095)."""
    wrapped = (rad + math.pi) % (2.0 * math.pi)
    return min(TICK_MAX, max(0, round(wrapped * TICK_MAX / (2.0 * math.pi))))


def speed_to_rad_s(value: int) -> float:
    """Present Speed register value (bit 10 = CW) to rad/s (CCW positive)."""
    magnitude = (value & 0x3FF) * RAD_S_PER_SPEED_UNIT
    return -magnitude if value & DIRECTION_BIT else magnitude


def rad_s_to_speed(rad_s: float) -> int:
    magnitude = min(1023, round(abs(rad_s) / RAD_S_PER_SPEED_UNIT))
    return magnitude | DIRECTION_BIT if rad_s < 0 and magnitude else magnitude


def load_to_fraction(value: int) -> float:
    """Present Load (bit 10 = CW) to a signed fraction of full load."""
    magnitude = (value & 0x3FF) / 1023.0
    return -magnitude if value & DIRECTION_BIT else magnitude


def fraction_to_load(fraction: float) -> int:
    magnitude = min(1023, round(abs(fraction) * 1023))
    return magnitude | DIRECTION_BIT if fraction < 0 and magnitude else magnitude


def current_to_ma(value: int) -> float:
    return MA_PER_CURRENT_UNIT * (value - CURRENT_ZERO)


def ma_to_current(ma: float) -> int:
    return min(4095, max(0, round(ma / MA_PER_CURRENT_UNIT) + CURRENT_ZERO))


def ma_to_goal_torque(ma: float) -> int:
    """Goal Torque value for a signed current (CCW positive), saturated at 1023 units."""
    magnitude = min(1023, round(abs(ma) / MA_PER_TORQUE_UNIT))
    return magnitude + DIRECTION_BIT if ma < 0 and magnitude else magnitude


def goal_torque_to_ma(value: int) -> float:
    magnitude = (value & 0x3FF) * MA_PER_TORQUE_UNIT
    return -magnitude if value & DIRECTION_BIT else magnitude
