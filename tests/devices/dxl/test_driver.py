"""DxlDriver against a tiny fake MX-64 answering on a pty (no dependency on the simulator server).

Every wait is bounded (select timeouts, driver timeouts, joins with timeouts), so each test ends
by itself well within 2 s.
"""

from __future__ import annotations

import os
import pickle
import re
import select
import threading
import time
import tty

import pytest

from taskforge.devices.dxl import control_table as ct
from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl import units
from taskforge.devices.dxl.driver import STAT_KEYS, DxlDriver
from taskforge.errors import DeviceError

SERVO_ID = 9


class FakeServo:
    """A control table behind a pty master, answering READ and WRITE in a background thread.

    Knobs: ``mute`` (answer nothing), ``corrupt`` (flip the checksum of the next N replies),
    ``reply_id`` (answer as another id), ``error`` (status error byte), ``noise`` (bytes sent
    before each reply).
    """

    def __init__(self, *, dxl_id: int = SERVO_ID, status_return_level: int = 2, model: int = 310):
        self.dxl_id = dxl_id
        self.table = bytearray(ct.TABLE_SIZE)
        for name, entry in ct.TABLE.items():
            self.set(name, entry.default)
        self.set("model_number", model)
        self.set("id", dxl_id)
        self.set("status_return_level", status_return_level)
        self.set("cw_angle_limit", 4095)  # multi-turn, so that open() must switch to wheel mode
        self.set("ccw_angle_limit", 4095)
        self.mute = False
        self.corrupt = 0
        self.reply_id = dxl_id
        self.error = 0
        self.noise = b""
        self.log: list[p1.InstructionPacket] = []
        self._lock = threading.Lock()
        self._reader = p1.PacketReader("instruction")
        self._stop = threading.Event()
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self._thread = threading.Thread(target=self._serve, name="fake-mx64", daemon=True)
        self._thread.start()

    # -- table ----------------------------------------------------------------------------------
    def set(self, name: str, value: int) -> None:
        entry = ct.TABLE[name]
        self.table[entry.address : entry.address + entry.size] = ct.encode_field(name, value)

    def get(self, name: str) -> int:
        return ct.read_field(bytes(self.table), name)

    def received(self) -> list[tuple[int, bytes]]:
        """(instruction, params) of every packet received so far."""
        with self._lock:
            return [(pkt.instruction, pkt.params) for pkt in self.log]

    # -- serving --------------------------------------------------------------------------------
    def _serve(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.01)
            if not ready:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:
                return
            for packet in self._reader.feed(data):
                reply = self._handle(packet)
                if reply is not None and not self.mute:
                    os.write(self.master, self.noise + reply)

    def _handle(self, packet: p1.InstructionPacket) -> bytes | None:
        with self._lock:
            self.log.append(packet)
        if packet.id != self.dxl_id:
            return None
        srl = self.get("status_return_level")
        if packet.instruction == p1.READ:
            address, length = packet.params
            reply = self._status(bytes(self.table[address : address + length]))
            return reply if srl >= 1 else None
        if packet.instruction == p1.WRITE:
            address, data = packet.params[0], packet.params[1:]
            self.table[address : address + len(data)] = data
            return self._status(b"") if srl >= 2 else None
        return None

    def _status(self, params: bytes) -> bytes:
        frame = bytearray(p1.encode_status(self.reply_id, self.error, params))
        if self.corrupt:
            self.corrupt -= 1
            frame[-1] ^= 0x5A
        return bytes(frame)

    # -- teardown -------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)

    def close_master(self) -> None:
        """Hang up the servo's end of the line, as an unplugged adapter would."""
        self.stop()
        if self.master >= 0:
            os.close(self.master)
            self.master = -1

    def close(self) -> None:
        self.close_master()
        if self.slave >= 0:
            os.close(self.slave)
            self.slave = -1


@pytest.fixture
def servo():
    fake = FakeServo()
    yield fake
    fake.close()


@pytest.fixture
def make_driver():
    drivers: list[DxlDriver] = []

    def make(fake: FakeServo, **kwargs) -> DxlDriver:
        kwargs.setdefault("timeout_s", 0.05)
        driver = DxlDriver(fake.path, dxl_id=fake.dxl_id, **kwargs)
        drivers.append(driver)
        return driver

    yield make
    for driver in drivers:
        driver.close()


def write(name: str, value: int) -> tuple[int, bytes]:
    """A WRITE as logged by the fake."""
    return p1.WRITE, bytes((ct.TABLE[name].address,)) + ct.encode_field(name, value)


READ_BLOCK = (p1.READ, bytes((ct.BLOCK_START, ct.BLOCK_LENGTH)))


# -- open -----------------------------------------------------------------------------------
def test_open_runs_the_study_start_up_sequence(servo, make_driver):
    driver = make_driver(servo)
    driver.open()
    assert servo.received() == [
        write("goal_torque", 0),  # first: a stale goal torque never drives the motor
        READ_BLOCK,
        write("return_delay_time", 0),
        write("cw_angle_limit", 0),
        write("ccw_angle_limit", 0),
        write("goal_torque", 0),
        write("torque_control_mode_enable", 1),
        READ_BLOCK,  # the reference block of the plausibility checks
    ]
    assert servo.get("torque_control_mode_enable") == 1
    assert driver.is_open


def test_open_skips_settings_already_made_and_is_idempotent(servo, make_driver):
    servo.set("return_delay_time", 0)
    servo.set("cw_angle_limit", 0)
    servo.set("ccw_angle_limit", 0)
    driver = make_driver(servo)
    driver.open()
    driver.open()
    assert servo.received() == [
        write("goal_torque", 0),
        READ_BLOCK,
        write("goal_torque", 0),
        write("torque_control_mode_enable", 1),
        READ_BLOCK,
    ]


def test_open_rejects_another_model_naming_the_port(make_driver):
    fake = FakeServo(model=29)
    try:
        with pytest.raises(DeviceError, match=rf"{re.escape(fake.path)}.*model 29"):
            make_driver(fake).open()
    finally:
        fake.close()


def test_open_with_no_servo_fails_naming_the_port(servo, make_driver):
    servo.mute = True
    driver = make_driver(servo, timeout_s=0.01)
    with pytest.raises(DeviceError, match=rf"{re.escape(servo.path)}.*did not answer.*timeout"):
        driver.open()
    assert not driver.is_open


def test_open_of_a_missing_port_raises_device_error(make_driver, tmp_path):
    driver = DxlDriver(str(tmp_path / "ttyUSB9"), dxl_id=1)
    with pytest.raises(DeviceError, match=r"ttyUSB9.*cannot open"):
        driver.open()


def test_driver_pickles_before_open(servo):
    driver = DxlDriver(servo.path, dxl_id=SERVO_ID, timeout_s=0.02, max_failures=3)
    copy = pickle.loads(pickle.dumps(driver))
    assert (copy.port, copy.dxl_id, copy.timeout_s, copy.max_failures) == (
        servo.path,
        SERVO_ID,
        0.02,
        3,
    )
    assert not copy.is_open
    assert set(copy.stats) == set(STAT_KEYS)


# -- exchange -------------------------------------------------------------------------------
def test_exchange_returns_converted_fields_and_writes_goal_torque(servo, make_driver):
    driver = make_driver(servo)
    servo.set("present_position", 3000)
    servo.set("present_temperature", 81)  # above the 80 C limit: the overheating bit is real
    driver.open()
    servo.set("present_speed", 1024 | 100)
    servo.set("present_load", 200)
    servo.set("current", 2048 - 60)
    servo.set("present_voltage", 121)
    servo.error = p1.ERR_OVERHEATING
    fields = driver.exchange((-300.0,))
    assert fields == pytest.approx(
        (
            units.ticks_to_rad(3000),
            units.speed_to_rad_s(1024 | 100),
            units.current_to_ma(2048 - 60),
            units.load_to_fraction(200),
            12.1,
            81.0,
            4.0,
        )
    )
    assert fields[1] < 0 and fields[2] == pytest.approx(-270.0)
    assert servo.received()[-2:] == [READ_BLOCK, write("goal_torque", 1091)]
    assert servo.get("goal_torque") == 1091
    assert driver.stats["ok"] == 1


def test_corrupted_reply_is_counted_and_next_cycle_recovers(servo, make_driver):
    driver = make_driver(servo)
    driver.open()
    servo.corrupt = 1
    assert driver.exchange((0.0,)) is None
    assert driver.stats["checksum_errors"] == 1
    assert driver.stats["consecutive_failures"] == 1
    assert driver.stats["discarded_bytes"] > 0
    assert driver.exchange((10.0,)) is not None
    assert driver.stats["consecutive_failures"] == 0
    assert driver.stats["ok"] == 1


def test_noise_before_the_reply_is_skipped(servo, make_driver):
    driver = make_driver(servo)
    driver.open()
    servo.noise = b"\x00\x17\xff\x42"
    assert driver.exchange((0.0,)) is not None
    assert driver.stats["discarded_bytes"] >= 4
    assert driver.stats["checksum_errors"] == 0


def test_reply_from_another_id_is_a_bad_reply(servo, make_driver):
    driver = make_driver(servo)
    driver.open()
    servo.reply_id = 3
    assert driver.exchange((0.0,)) is None
    assert driver.stats["bad_replies"] >= 1
    servo.reply_id = SERVO_ID
    assert driver.exchange((0.0,)) is not None


def test_consecutive_timeouts_raise_device_error_naming_the_port(servo, make_driver):
    driver = make_driver(servo, timeout_s=0.01, max_failures=10)
    driver.open()
    servo.mute = True
    started = time.monotonic()
    for _ in range(9):
        assert driver.exchange((0.0,)) is None
    with pytest.raises(
        DeviceError, match=rf"{re.escape(servo.path)}.*10 consecutive.*last: timeout"
    ) as info:
        driver.exchange((0.0,))
    assert info.value.port == servo.path
    assert driver.stats["timeouts"] >= 10  # the reads, and the safe writes' acknowledgements
    assert time.monotonic() - started < 1.0
    # from the third failed read on, each failing cycle writes zero current (not waiting for
    # an acknowledgement, so give the fake a moment to take the last one in)
    zero = write("goal_torque", 0)
    deadline = time.monotonic() + 1.0
    while servo.received()[-1] != zero and time.monotonic() < deadline:
        time.sleep(0.01)
    assert servo.received()[-1] == zero
    assert servo.received().count(zero) >= 8


def test_hung_up_line_raises_device_error(servo, make_driver):
    driver = make_driver(servo)
    driver.open()
    servo.close_master()
    with pytest.raises(DeviceError, match=re.escape(servo.path)):
        driver.exchange((0.0,))
    driver.send_safe()  # must not raise on a dead line
    driver.close()


def test_status_return_level_1_skips_write_acknowledgements(make_driver):
    fake = FakeServo(status_return_level=1)
    try:
        driver = make_driver(fake)
        driver.open()
        assert driver.status_return_level == 1
        assert driver.exchange((45.0,)) is not None
        assert driver.exchange((45.0,)) is not None
        assert fake.get("goal_torque") == 10
        assert driver.stats["timeouts"] == 1  # only the first WRITE, before the level is known
        driver.close()
    finally:
        fake.close()


# -- safe state and close -------------------------------------------------------------------
def test_close_writes_zero_torque_and_leaves_torque_mode(servo, make_driver):
    driver = make_driver(servo)
    driver.open()
    driver.exchange((200.0,))
    assert servo.get("goal_torque") != 0
    driver.close()
    assert servo.received()[-3:] == [
        write("goal_torque", 0),
        write("torque_control_mode_enable", 0),
        write("torque_enable", 0),
    ]
    assert servo.get("torque_control_mode_enable") == 0
    assert not driver.is_open
    driver.close()
    assert len(servo.received()) == 13


def test_send_safe_never_raises(servo, make_driver):
    driver = make_driver(servo, timeout_s=0.01)
    driver.send_safe()  # not open: nothing to do
    driver.open()
    servo.mute = True
    driver.send_safe()
    assert driver.stats["timeouts"] == 1
    servo.mute = False
    driver.exchange((100.0,))
    driver.send_safe()
    assert servo.get("goal_torque") == 0


def test_exchange_before_open_raises_device_error(servo):
    with pytest.raises(DeviceError, match="not open"):
        DxlDriver(servo.path, dxl_id=SERVO_ID).exchange((0.0,))


def test_the_safe_write_waits_for_a_late_reply_to_end_before_it_writes(monkeypatch):
    """After a lost reply, a late one may still be on the half-duplex bus: send_safe lets the
    line go quiet (dropping the late bytes) before it writes goal torque 0 (found by a review)."""
    from taskforge.devices.dxl.driver import DxlDriver

    class Port:
        def __init__(self):
            self.pending = [6, 0, 0]  # a late reply in the buffer, then a quiet line
            self.writes = []

        @property
        def in_waiting(self):
            return self.pending[0] if self.pending else 0

        def reset_input_buffer(self):
            self.pending.pop(0)

        def write(self, data):
            assert not self.in_waiting, "wrote while a reply was on the line"
            self.writes.append(bytes(data))

    driver = DxlDriver("/dev/null", dxl_id=1)
    driver._serial = port = Port()
    driver.status_return_level = 1  # WRITEs are not acknowledged: no reply to read
    driver._late_possible = True
    driver.send_safe()
    assert len(port.writes) == 1 and driver.stats["discarded_bytes"] == 6
    assert not driver._late_possible
