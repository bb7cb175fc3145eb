"""Unit conversions of the Protocol 2.0 control table (pure functions).

Conventions, chosen to match taskforge's built-in ``dxl_mx64`` device so that the built-in
observation, reward, target and reset parts see the same quantities:

* position: 4096 ticks per revolution; ``rad = 2 pi (ticks - 2048) / 4096`` wrapped into
  ``[-pi, pi)``, so 2048 ticks (the horn's centre) is 0 rad. In current control mode Present
  Position counts turns (multi-turn); the wrap makes the field one revolution, as on the MX-64AT;
* velocity: Present Velocity is signed, 0.229 rpm per unit;
* current: Present / Goal Current are signed, ``ma_per_unit`` mA per unit (3.36 for the
  MX(2.0) series, 2.69 for the X series: see :data:`~taskforge_dynamixel2.control_table.MODELS`);
* voltage: 0.1 V per unit; temperature: 1 C per unit;
* positive current drives CCW, which is increasing position (Drive Mode 0).
"""

from __future__ import annotations

import math

TICKS_PER_REV = 4096
CENTRE_TICKS = 2048
RPM_PER_VELOCITY_UNIT = 0.229
RAD_S_PER_VELOCITY_UNIT = RPM_PER_VELOCITY_UNIT * 2.0 * math.pi / 60.0
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_REV
_TWO_PI = 2.0 * math.pi


def ticks_to_rad(ticks: int) -> float:
    """Present Position (any number of turns) to an angle in ``[-pi, pi)``."""
    half = TICKS_PER_REV // 2
    return ((ticks - CENTRE_TICKS + half) % TICKS_PER_REV - half) * RAD_PER_TICK


def rad_to_ticks(rad: float) -> int:
    """Nearest tick for an unwrapped angle (0 rad = 2048; not wrapped: multi-turn)."""
    return round(rad / RAD_PER_TICK) + CENTRE_TICKS


def velocity_to_rad_s(value: int) -> float:
    return value * RAD_S_PER_VELOCITY_UNIT


def rad_s_to_velocity(rad_s: float) -> int:
    return round(rad_s / RAD_S_PER_VELOCITY_UNIT)


def current_to_ma(value: int, ma_per_unit: float) -> float:
    return value * ma_per_unit


def ma_to_current(ma: float, ma_per_unit: float, limit: int = 32767) -> int:
    """The current value for ``ma`` rounded toward zero (so the servo never gets more than the
    safety filter allowed: 100 mA is 29 units of 3.36 mA, not 30 = 100.8 mA), saturated at
    ``+-limit`` units (the Current Limit)."""
    value = math.trunc(ma / ma_per_unit)
    return limit if value > limit else (-limit if value < -limit else value)


def voltage_to_v(value: int) -> float:
    return value / 10.0


def wrap_rad(rad: float) -> float:
    """An angle wrapped into ``[-pi, pi)``."""
    return (rad + math.pi) % _TWO_PI - math.pi
