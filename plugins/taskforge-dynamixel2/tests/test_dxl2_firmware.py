"""The simulated MX-64(2.0) firmware: control table, current mode, the errors a real servo gives
(EEPROM locked while torque is on...), hardware errors and the alert bit, the bus watchdog,
instructions, and the instruction framer (pure: no pty)."""

from __future__ import annotations

import math

import pytest

from taskforge_dynamixel2 import control_table as ct
from taskforge_dynamixel2 import protocol as p2
from taskforge_dynamixel2 import units
from taskforge_dynamixel2.firmware import CLEAR_MULTI_TURN, Firmware, InstructionFramer


def u(name: str, value: int) -> bytes:
    return ct.encode_field(name, value)


def addr(name: str) -> int:
    return ct.TABLE[name].address


def send(fw: Firmware, frame: bytes, now: float = 0.0) -> p2.StatusPacket | None:
    reply = fw.handle_frame(frame, now)
    return None if reply is None else p2.decode_status(reply)


def write(fw: Firmware, name: str, value: int, now: float = 0.0) -> p2.StatusPacket:
    return send(fw, p2.encode_write(1, addr(name), u(name, value)), now)


def read(fw: Firmware, name: str, now: float = 0.0) -> int:
    entry = ct.TABLE[name]
    status = send(fw, p2.encode_read(1, entry.address, entry.size), now)
    assert status.error_number == 0
    return ct.read_field(status.params, name, entry.address)


def current_mode(fw: Firmware, now: float = 0.0) -> None:
    assert write(fw, "operating_mode", ct.MODE_CURRENT, now).error == 0
    assert write(fw, "torque_enable", 1, now).error == 0


@pytest.fixture
def fw() -> Firmware:
    firmware = Firmware()
    firmware.advance(0.0)
    return firmware


# -- the table ----------------------------------------------------------------------------------
def test_ping_answers_model_and_firmware(fw):
    status = send(fw, p2.encode_ping(1))
    assert status == p2.StatusPacket(1, 0, u("model_number", 311) + bytes((41,)))
    assert send(fw, p2.encode_ping(p2.BROADCAST_ID)).id == 1  # broadcast PING is answered
    assert send(fw, p2.encode_ping(2)) is None


def test_factory_table_as_the_e_manual_lists_it(fw):
    status = send(fw, p2.encode_read(1, 0, ct.TABLE_SIZE))
    table = status.params
    assert len(table) == ct.TABLE_SIZE
    expected = {"model_number": 311, "id": 1, "baud_rate": 1, "return_delay_time": 250,
                "operating_mode": 3, "temperature_limit": 80, "current_limit": 1941,
                "shutdown": 52, "torque_enable": 0, "status_return_level": 2,
                "present_temperature": 25, "present_input_voltage": 120}
    assert {k: ct.read_field(table, k) for k in expected} == expected
    assert table[14:20] == bytes(6)  # reserved addresses read 0
    assert 0 <= ct.read_field(table, "present_position") < 4096


def test_eeprom_write_with_torque_on_is_an_access_error_and_changes_nothing(fw):
    current_mode(fw)
    for name, value in (("operating_mode", 1), ("return_delay_time", 0), ("current_limit", 10),
                        ("id", 7)):
        status = write(fw, name, value)
        assert status.error_number == p2.ERR_ACCESS, name
        assert fw.field(name) != value
    assert write(fw, "torque_enable", 0).error == 0
    assert write(fw, "return_delay_time", 0).error == 0  # torque off: EEPROM writable again
    assert fw.field("return_delay_time") == 0


@pytest.mark.parametrize(("address", "data", "error"), [
    (addr("model_number"), u("model_number", 1), p2.ERR_ACCESS),  # read-only
    (14, b"\x00", p2.ERR_ACCESS),  # reserved
    (146, b"\x00\x00", p2.ERR_ACCESS),  # past the end
    (addr("goal_current"), b"\x10", p2.ERR_DATA_LENGTH),  # half of a 2-byte field
    (addr("goal_position") + 1, b"\x00\x00\x00", p2.ERR_DATA_LENGTH),  # starts mid-field
    (addr("torque_enable"), b"\x02", p2.ERR_DATA_RANGE),
    (addr("operating_mode"), b"\x02", p2.ERR_DATA_RANGE),  # 2 is no mode
    (addr("goal_current"), u("goal_current", 1942), p2.ERR_DATA_RANGE),
    (addr("bus_watchdog"), b"\xff", p2.ERR_DATA_RANGE),  # only the firmware writes -1
], ids=["read-only", "reserved", "past-end", "partial", "mid-field", "torque-2", "mode-2",
        "current-range", "watchdog-ff"])
def test_bad_writes_are_refused_with_the_e_manual_error(fw, address, data, error):
    before = bytes(fw.memory)
    status = send(fw, p2.encode_write(1, address, data))
    assert status.error_number == error
    assert bytes(fw.memory)[:120] == before[:120]  # (present values below 120 never change)


def test_goal_current_beyond_current_limit_is_a_data_limit_error(fw):
    assert write(fw, "current_limit", 100).error == 0
    assert write(fw, "goal_current", 101).error_number == p2.ERR_DATA_LIMIT
    assert write(fw, "goal_current", -100).error == 0


def test_read_past_the_end_is_an_access_error(fw):
    assert send(fw, p2.encode_read(1, 140, 10)).error_number == p2.ERR_ACCESS
    status = send(fw, p2.encode_instruction(1, p2.READ, b"\x00"))
    assert status.error_number == p2.ERR_DATA_LENGTH


# -- current mode -------------------------------------------------------------------------------
@pytest.mark.parametrize("sign", [1, -1])
def test_goal_current_drives_the_model_in_current_mode(fw, sign):
    current_mode(fw)
    assert write(fw, "goal_current", sign * 60).error == 0  # 201.6 mA
    assert fw.goal_current_ma() == pytest.approx(sign * 60 * 3.36)
    start = read(fw, "present_position")
    fw.advance(0.02)
    assert read(fw, "present_current", 0.02) == pytest.approx(sign * 60, abs=1)
    fw.advance(0.5)
    assert sign * (read(fw, "present_position", 0.5) - start) > 50
    assert sign * read(fw, "present_velocity", 0.5) > 0
    # fast now: the back-EMF leaves the 12 V supply less than the goal current
    assert 0 < sign * read(fw, "present_current", 0.5) < 60
    assert read(fw, "moving", 0.5) == 1


def test_other_modes_and_torque_off_drive_no_current(fw):
    assert write(fw, "torque_enable", 1).error == 0  # position mode (the factory default)
    assert write(fw, "goal_current", 500).error == 0
    assert fw.goal_current_ma() == 0.0
    assert write(fw, "torque_enable", 0).error == 0
    assert write(fw, "operating_mode", 0).error == 0
    assert fw.goal_current_ma() == 0.0  # torque off
    fw.advance(0.3)
    assert read(fw, "present_velocity") == 0


def test_present_position_is_multi_turn_in_current_mode_and_clear_resets_it(fw):
    current_mode(fw)
    fw.model.position_rad += 2 * math.pi * 2.25  # two and a quarter turns further
    ticks = read(fw, "present_position")
    assert ticks > 8192
    assert units.ticks_to_rad(ticks) == pytest.approx(units.ticks_to_rad(ticks - 8192))
    assert send(fw, p2.encode_instruction(1, p2.CLEAR, CLEAR_MULTI_TURN)).error == 0
    assert 0 <= read(fw, "present_position") < 4096
    assert send(fw, p2.encode_instruction(1, p2.CLEAR, b"\x01")).error_number == (
        p2.ERR_DATA_RANGE)


# -- hardware errors ----------------------------------------------------------------------------
def test_overheating_sets_the_alert_bit_and_latches_torque_off_until_reboot(fw):
    current_mode(fw)
    fw.model.temperature_c = 85.0
    fw.advance(0.01)
    status = send(fw, p2.encode_ping(1), 0.01)
    assert status.alert and status.error_number == 0
    assert read(fw, "hardware_error_status", 0.01) == ct.HW_OVERHEATING
    assert read(fw, "torque_enable", 0.01) == 0 and fw.shutdown_latched
    assert write(fw, "torque_enable", 1, 0.01).error & 0x7F == p2.ERR_RESULT_FAIL
    fw.model.temperature_c = 40.0
    fw.advance(0.02)
    assert send(fw, p2.encode_ping(1), 0.02).alert  # latched: still reported
    assert send(fw, p2.encode_reboot(1), 0.02) == p2.StatusPacket(1, p2.ERR_ALERT, b"")
    assert not send(fw, p2.encode_ping(1), 0.02).alert
    assert write(fw, "torque_enable", 1, 0.02).error == 0


def test_forced_overheat_and_voltage_alerts():
    fw = Firmware(force_overheat=True)
    assert send(fw, p2.encode_ping(1)).alert
    fw = Firmware()
    fw.model.voltage_v = 17.0  # above Max Voltage Limit (16 V); not a shutdown bit
    fw.advance(0.0)
    fw.advance(0.01)
    assert read(fw, "hardware_error_status") == ct.HW_INPUT_VOLTAGE
    assert not fw.shutdown_latched


# -- bus watchdog -------------------------------------------------------------------------------
def test_bus_watchdog_zeroes_the_goal_and_locks_it_until_cleared(fw):
    log = []
    fw.on_goal_current = lambda t, ma: log.append((t, ma))
    current_mode(fw)
    assert write(fw, "goal_current", 30).error == 0
    assert write(fw, "bus_watchdog", 5, 0.0).error == 0  # 100 ms
    send(fw, p2.encode_ping(1), 0.09)  # traffic keeps it fed
    fw.advance(0.18)
    assert not fw.watchdog_expired and fw.goal_current_ma() > 0
    fw.advance(0.20)
    assert fw.watchdog_expired and fw.goal_current_ma() == 0.0
    assert log[-1] == (0.20, 0.0)
    assert read(fw, "bus_watchdog", 0.21) == 0xFF
    assert write(fw, "goal_current", 30, 0.21).error_number == p2.ERR_DATA_RANGE  # e-Manual
    assert write(fw, "bus_watchdog", 0, 0.21).error == 0
    assert write(fw, "goal_current", 30, 0.21).error == 0


# -- instructions -------------------------------------------------------------------------------
def test_bad_crc_is_answered_with_a_crc_error_and_not_executed(fw):
    frame = bytearray(p2.encode_write(1, addr("led"), b"\x01"))
    frame[-1] ^= 0xFF
    status = send(fw, bytes(frame))
    assert status.error_number == p2.ERR_CRC
    assert fw.field("led") == 0
    frame[4] = 2  # another servo's: silence
    assert send(fw, bytes(frame)) is None


def test_status_return_level_broadcast_and_other_ids(fw):
    assert write(fw, "status_return_level", 1) is None  # the new level answers this write
    assert send(fw, p2.encode_write(1, addr("led"), b"\x01")) is None  # executed, unanswered
    assert fw.field("led") == 1
    assert send(fw, p2.encode_read(1, addr("led"), 1)).params == b"\x01"
    assert write(fw, "status_return_level", 0) is None
    assert send(fw, p2.encode_read(1, addr("led"), 1)) is None
    assert send(fw, p2.encode_ping(1)) is not None
    assert send(fw, p2.encode_write(p2.BROADCAST_ID, addr("led"), b"\x00")) is None
    assert fw.field("led") == 0
    assert send(fw, p2.encode_write(2, addr("led"), b"\x01")) is None
    assert fw.field("led") == 0


def test_sync_read_and_sync_write_use_only_this_servos_item(fw):
    current_mode(fw)
    frame = p2.encode_sync_write(addr("goal_current"), 2, [(2, u("goal_current", 9)),
                                                           (1, u("goal_current", -7))])
    assert send(fw, frame) is None
    assert fw.field("goal_current") == -7
    status = send(fw, p2.encode_sync_read(addr("goal_current"), 2, [3, 1]))
    assert status.id == 1 and ct.read_field(status.params, "goal_current", 102) == -7
    assert send(fw, p2.encode_sync_read(addr("goal_current"), 2, [3, 4])) is None


def test_reg_write_action_and_unknown_instruction(fw):
    assert send(fw, p2.encode_reg_write(1, addr("led"), b"\x01")).error == 0
    assert fw.field("led") == 0 and read(fw, "registered_instruction") == 1
    assert send(fw, p2.encode_action(1)).error == 0
    assert fw.field("led") == 1
    assert send(fw, p2.encode_action(1)).error_number == p2.ERR_INSTRUCTION
    assert send(fw, p2.encode_instruction(1, 0x77)).error_number == p2.ERR_INSTRUCTION


def test_factory_reset_is_refused_with_torque_on_and_keeps_the_id(fw):
    assert write(fw, "return_delay_time", 0).error == 0
    assert write(fw, "id", 5).error == 0
    assert fw.dxl_id == 5
    assert send(fw, p2.encode_write(5, addr("torque_enable"), b"\x01")).error == 0
    assert send(fw, p2.encode_factory_reset(5, 0x01)).error_number == p2.ERR_ACCESS
    assert send(fw, p2.encode_write(5, addr("torque_enable"), b"\x00")).error == 0
    assert send(fw, p2.encode_factory_reset(5, 0x01)).error == 0
    assert fw.dxl_id == 5 and fw.field("return_delay_time") == 250  # all but the id


class _CountingModel:
    """Stands in for the MX-64 model: records the step sizes."""

    def __init__(self):
        self.steps = []
        self.position_rad = self.velocity_rad_s = self.current_ma = 0.0
        self.temperature_c, self.voltage_v, self.torque_enabled = 25.0, 12.0, False

    def step(self, goal_ma, h):
        self.steps.append(h)


def test_the_model_is_advanced_in_steps_of_at_most_5_ms():
    model = _CountingModel()
    fw = Firmware(model)  # type: ignore[arg-type]
    fw.advance(1.0)
    fw.advance(1.012)
    assert model.steps == pytest.approx([0.004] * 3)
    fw.advance(1.012)  # no time: no step
    assert len(model.steps) == 3


# -- framer -------------------------------------------------------------------------------------
def test_framer_resyncs_splits_keeps_bad_crcs_and_expires_stale_partials():
    good = p2.encode_read(1, 126, 21)
    bad = good[:-1] + bytes((good[-1] ^ 1,))
    framer = InstructionFramer()
    frames = []
    stream = b"\x00\xff" + good + bad + p2.HEADER + b"\xfd" + good
    for byte in stream:
        frames += framer.feed(bytes((byte,)))
    assert frames == [good, bad, good]
    assert framer.feed(p2.HEADER + b"\x01\xff\xff") == []  # LEN above the maximum: skipped
    assert framer.feed(good[:9]) == []
    assert framer.pending == 9
    assert framer.expire() == []
    assert framer.pending == 0
    framer.feed(b"\xff\xff")
    assert framer.feed(b"\xfd\x00" + good[4:]) == [good]
