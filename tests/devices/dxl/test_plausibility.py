"""Plausibility checks of control-table blocks: corruption the 1-byte checksum cannot see."""

from __future__ import annotations

import pytest

from taskforge.devices.dxl import control_table as ct
from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl.plausibility import BlockChecker


def block(**fields) -> bytearray:
    data = bytearray(ct.BLOCK_LENGTH)
    for name, entry in ct.TABLE.items():
        data[entry.address:entry.address + entry.size] = ct.encode_field(name, entry.default)
    data[70] = 1
    data[5] = 0
    for name, value in fields.items():
        entry = ct.TABLE[name]
        data[entry.address:entry.address + entry.size] = ct.encode_field(name, value)
    return data


def compensating_flip(data: bytearray, a: int, b: int, bit: int) -> bytearray:
    """Flip ``bit`` up in byte ``a`` and down in byte ``b``: the checksum does not change."""
    out = bytearray(data)
    assert not out[a] >> bit & 1 and out[b] >> bit & 1
    out[a] |= 1 << bit
    out[b] &= ~(1 << bit) & 0xFF
    return out


def test_a_compensating_double_flip_passes_the_checksum_but_not_the_constant_check():
    ref = block(present_position=2048, present_temperature=30)
    bad = compensating_flip(ref, 36, 3, 0)  # position +1, id -1
    head = bytes([1, 76, 0])
    assert p1.checksum(head + bytes(bad)) == p1.checksum(head + bytes(ref))
    checker = BlockChecker(ref)
    assert checker.check(bytes(ref), 0.0) is None
    assert "differs from the set-up block" in checker.check(bytes(bad), 0.01)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"present_speed": 4000}, "present_speed"),
        ({"present_load": 2100}, "present_load"),
        ({"moving": 3}, "moving"),
        ({"torque_control_mode_enable": 0}, "torque control mode"),
        ({"present_position": 2048 + 400}, "position jumped"),
        ({"present_temperature": 40}, "temperature jumped"),
    ],
    ids=["speed", "load", "moving", "torque_mode", "position_jump", "temperature_jump"],
)
def test_implausible_blocks_are_rejected(change, match):
    ref = block(present_position=2048, present_temperature=30)
    checker = BlockChecker(ref)
    assert checker.check(bytes(ref), 0.0) is None
    fields = {"present_position": 2048, "present_temperature": 30, **change}
    assert match in checker.check(bytes(block(**fields)), 0.010)


def test_real_motion_and_wrap_are_plausible():
    checker = BlockChecker(block())
    t = 0.0
    for pos in (4080, 4095, 10, 40, 70):  # ~30 ticks per 10 ms, across the wrap
        assert checker.check(bytes(block(present_position=pos)), t) is None
        t += 0.010


def test_a_flipped_speed_direction_bit_is_refused():
    checker = BlockChecker(block(present_position=2000, present_speed=150))
    assert checker.check(bytes(block(present_position=2000, present_speed=150)), 0.0) is None
    moving_up = block(present_position=2012, present_speed=150)  # +12 ticks, +1.8 rad/s
    assert checker.check(bytes(moving_up), 0.010) is None
    flipped = block(present_position=2024, present_speed=150 | 1024)  # direction bit flipped
    assert "against the motion" in checker.check(bytes(flipped), 0.020)
