"""The plugin at its edges (found by an independent review): the bus watchdog's error number,
open() retried after a corrupted request, the current limit after the unit conversion.

The driver tests run DxlXDriver against the plugin's own Firmware through an in-process fake
serial port (synchronous, no pty, no thread, no process), so each test is deterministic and
ends in well under a second.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("taskforge_dynamixel2")

import taskforge_dynamixel2.driver as drv
from taskforge_dynamixel2 import control_table as ct
from taskforge_dynamixel2 import protocol as p2
from taskforge_dynamixel2.driver import DxlXDriver
from taskforge_dynamixel2.firmware import Firmware, InstructionFramer

_GOALS = {"goal_pwm", "goal_current", "goal_velocity", "goal_position"}
_OWNER = ct.owner_map()


class FakeSerial:
    """pyserial's surface as the driver uses it, wired to a Firmware in this thread.

    ``tx_flip``: index (1-based) of the frame the host sends whose byte -3 gets one bit
    flipped on the way to the servo (a corrupted byte on the host -> servo line)."""

    def __init__(self, fw: Firmware, tx_flip: int | None = None):
        self.fw, self.tx_flip = fw, tx_flip
        self.framer = InstructionFramer()
        self.rx = bytearray()
        self.sent = 0
        self.t = 0.0

    def write(self, data: bytes) -> int:
        self.sent += 1
        if self.sent == self.tx_flip:
            corrupted = bytearray(data)
            corrupted[-3] ^= 0x01
            data = bytes(corrupted)
        for frame in self.framer.feed(bytes(data)):
            self.t += 0.001
            reply = self.fw.handle_frame(frame, self.t)
            if reply:
                self.rx += reply
        return len(data)

    def read(self, n: int) -> bytes:
        out = bytes(self.rx[:n])
        del self.rx[:n]
        if len(out) < n:
            time.sleep(0.0002)  # pyserial's timeout, shortened
        return out

    @property
    def in_waiting(self) -> int:
        return len(self.rx)

    def reset_input_buffer(self) -> None:
        self.rx.clear()

    def close(self) -> None:
        pass


def open_driver(monkeypatch, fw: Firmware, **kwargs) -> tuple[DxlXDriver, FakeSerial]:
    fake = FakeSerial(fw, kwargs.pop("tx_flip", None))
    monkeypatch.setattr(drv.serial, "Serial", lambda *a, **k: fake)
    driver = DxlXDriver("fake://ttyUSB0", dxl_id=1, **kwargs)
    driver.open()
    return driver, fake


class ManualWatchdogFirmware(Firmware):
    """The plugin's Firmware, except that a Goal write refused because the Bus Watchdog
    expired is answered as the ROBOTIS e-Manual says (Bus Watchdog (98): "if a new value is
    written to the Goal Value, the Status Packet will send the Data Range Error")."""

    def write(self, address, data, now, *, apply=True):
        error = super().write(address, data, now, apply=apply)
        names = set(_OWNER[address : address + len(data)])
        if error == p2.ERR_ACCESS and self.watchdog_expired and names & _GOALS:
            return p2.ERR_DATA_RANGE
        return error


# -- 1. bus watchdog: the wrong error number, in the firmware and in the driver -------------------
def test_firmware_refuses_goals_after_a_watchdog_error_with_a_data_range_error():
    fw = Firmware()
    for name, value in (("operating_mode", 0), ("torque_enable", 1), ("bus_watchdog", 5)):
        assert fw.write(ct.TABLE[name].address, ct.encode_field(name, value), 0.0) == 0
    fw.advance(0.0)
    fw.advance(0.2)  # 200 ms without an instruction: the watchdog expires
    assert fw.watchdog_expired
    error = fw.write(ct.TABLE["goal_current"].address, ct.encode_field("goal_current", 10), 0.2)
    assert error == p2.ERR_DATA_RANGE


def test_driver_recovers_from_a_watchdog_trip_on_a_servo_that_answers_data_range(monkeypatch):
    fw = ManualWatchdogFirmware()
    driver, fake = open_driver(monkeypatch, fw, bus_watchdog_ms=100)
    assert driver.exchange((50.0,)) is not None
    fake.t += 0.3  # the device process stalls for 300 ms
    fw.advance(fake.t)
    assert fw.watchdog_expired
    for _ in range(5):
        assert driver.exchange((50.0,)) is not None  # packets keep coming...
    # ... and the commands must reach the servo again
    assert fw.field("goal_current") == int(50.0 / ct.MX64_2.ma_per_unit)  # toward zero


# -- 2. open() and one corrupted byte on the host -> servo line ------------------------------------
@pytest.mark.parametrize("flip", [1, 3, 5], ids=["ping", "write_torque_off", "read_eeprom"])
def test_open_retries_a_request_the_servo_answered_with_a_crc_error(monkeypatch, flip):
    driver, _ = open_driver(monkeypatch, Firmware(), tx_flip=flip)
    assert driver.is_open
    assert driver.exchange((0.0,)) is not None


# -- 3. the task file's current limit and the 3.36 mA unit -----------------------------------------
def test_the_current_reaching_the_servo_never_exceeds_limits_current_ma():
    from taskforge.testing import make_device

    device = make_device("dxl_x", {"limits": {"current_ma": 100}})
    sim = device.make_sim(np.random.default_rng(0))
    sim.step(device.filter((1e6,), None), device.rw_cycle)
    fw = sim.firmware
    assert abs(fw.field("goal_current")) * fw.info.ma_per_unit <= 100.0


def test_the_alert_bit_alone_stops_the_current():
    """The hardware-error read may fail; the status's alert bit still zeroes the command."""
    from taskforge.testing import make_device

    device = make_device("dxl_x", {"limits": {"current_ma": 100}})
    packet = [0.0] * (1 + len(device.packet_fields))
    packet[device.field_index("position_rad")] = -1.3
    packet[device.field_index("temperature_c")] = 30.0
    assert device.filter((50.0,), tuple(packet)) == (50.0,)
    packet[device.field_index("error")] = 0x80
    assert device.filter((50.0,), tuple(packet)) == (0.0,)
