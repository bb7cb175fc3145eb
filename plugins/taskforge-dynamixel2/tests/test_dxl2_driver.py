"""DxlXDriver end to end against the Protocol 2.0 pty server (real pyserial, real bytes).

Most tests serve the firmware from a thread of this process (:class:`DxlXServer`), so they can
look inside it; the dead-server test runs ``python -m taskforge_dynamixel2.server`` as a child
and kills it. Every wait is bounded (driver timeouts, bounded loops), servers are stopped and
children terminated in ``finally``/fixtures, so each test ends by itself within seconds.
"""

from __future__ import annotations

import pickle
import time

import pytest
from taskforge.errors import DeviceError

from taskforge_dynamixel2 import control_table as ct
from taskforge_dynamixel2 import protocol as p2
from taskforge_dynamixel2.driver import STAT_KEYS, DxlXDriver
from taskforge_dynamixel2.server import DxlXServer, serve_subprocess

MA = ct.MX64_2.ma_per_unit


@pytest.fixture
def server():
    srv = DxlXServer(record_replies=True)
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture
def make_driver():
    drivers = []

    def make(path: str, **kwargs) -> DxlXDriver:
        kwargs.setdefault("dxl_id", 1)
        kwargs.setdefault("timeout_s", 0.02)  # generous: a loaded 2-core machine
        driver = DxlXDriver(path, **kwargs)
        drivers.append(driver)
        return driver

    yield make
    for d in drivers:
        d.close()


def fw_field(srv: DxlXServer, name: str) -> int:
    with srv.lock:
        return srv.firmware.field(name)


def set_field(srv: DxlXServer, name: str, value: int) -> None:
    with srv.lock:
        srv.firmware._set(name, value)


# -- open -----------------------------------------------------------------------------------------
def test_open_puts_a_factory_servo_in_current_control(server, make_driver):
    assert fw_field(server, "operating_mode") == ct.MODE_POSITION  # factory default
    driver = make_driver(server.path)
    driver.open()
    assert {n: fw_field(server, n) for n in ("operating_mode", "torque_enable",
                                             "return_delay_time", "bus_watchdog",
                                             "status_return_level", "goal_current")} == {
        "operating_mode": 0, "torque_enable": 1, "return_delay_time": 0, "bus_watchdog": 5,
        "status_return_level": 2, "goal_current": 0}
    assert driver.firmware_version == 41 and driver.current_limit == 1941
    driver.open()  # idempotent


def test_open_turns_torque_off_before_the_eeprom_writes(server, make_driver):
    # torque on in position mode, as another program may leave it: EEPROM is locked
    set_field(server, "torque_enable", 1)
    set_field(server, "status_return_level", 1)  # and writes unanswered
    driver = make_driver(server.path)
    driver.open()
    assert fw_field(server, "operating_mode") == 0 and fw_field(server, "torque_enable") == 1
    assert fw_field(server, "status_return_level") == 2


def test_open_refuses_another_model(server, make_driver):
    set_field(server, "model_number", 1020)
    with pytest.raises(DeviceError, match=r"is model 1020 \(XM430-W350\), expected 311") as info:
        make_driver(server.path).open()
    assert info.value.port == server.path


def test_open_reports_a_servo_that_cannot_turn_torque_on():
    with DxlXServer(overheat=True) as srv:
        driver = DxlXDriver(srv.path, dxl_id=1, timeout_s=0.02)
        refused = r"refused WRITE torque_enable = 1: result fail, alert \(hardware error: "
        with pytest.raises(DeviceError, match=refused + "overheating"):
            driver.open()
        assert not driver.is_open


def test_missing_port_and_unopened_driver():
    driver = DxlXDriver("/dev/does-not-exist", dxl_id=1)
    clone = pickle.loads(pickle.dumps(driver))
    assert clone.port == "/dev/does-not-exist" and not clone.is_open
    with pytest.raises(DeviceError, match="not open"):
        driver.exchange((0.0,))
    with pytest.raises(DeviceError, match="cannot open serial port") as info:
        driver.open()
    assert info.value.port == "/dev/does-not-exist"
    assert "/dev/does-not-exist" in str(info.value)
    with pytest.raises(ValueError, match="model"):
        DxlXDriver("x", dxl_id=1, model=12)


def test_silent_servo_fails_open_naming_the_port():
    with DxlXServer(dxl_id=2) as srv:  # nobody answers id 1
        driver = DxlXDriver(srv.path, dxl_id=1, timeout_s=0.005)
        with pytest.raises(DeviceError, match="did not answer PING after 10 tries") as info:
            driver.open()
        assert info.value.port == srv.path


# -- the cycle ------------------------------------------------------------------------------------
def test_exchange_reads_the_state_and_writes_goal_current(server, make_driver):
    driver = make_driver(server.path)
    driver.open()
    fields = driver.exchange((50.0,))
    assert len(fields) == 7
    assert server.commands[-1][1] == pytest.approx(14 * MA)  # 50 / 3.36 toward zero: 14 units
    for _ in range(30):
        fields = driver.exchange((50.0,))
        time.sleep(0.005)
    position, velocity, current, volts, temp, error, hardware = fields
    assert velocity > 0 and current == pytest.approx(15 * MA, abs=2 * MA)
    assert (volts, temp, error, hardware) == (12.0, 25.0, 0.0, 0.0)
    with server.lock:
        present = server.firmware.field("present_position")
    assert -3.2 < position < 3.2 and abs(present - (2048 + position / (2 * 3.14159) * 4096)) < 200
    assert driver.stats["ok"] == 31 and set(driver.stats) == set(STAT_KEYS)
    assert driver.rx_time > 0


def test_goal_current_saturates_at_the_servos_current_limit(server, make_driver):
    set_field(server, "current_limit", 100)
    driver = make_driver(server.path)
    driver.open()
    driver.exchange((-1000.0,))
    assert server.commands[-1][1] == pytest.approx(-100 * MA)
    assert driver.stats["bad_replies"] == 0


def test_corrupted_bytes_are_rejected_and_counted_never_passed_on(make_driver):
    with DxlXServer(corrupt_rate=0.01, seed=3, record_replies=True) as srv:
        driver = make_driver(srv.path)
        driver.open()
        got = [driver.exchange((20.0,)) for _ in range(300)]
        log = list(srv.reply_log)
    intact = set()
    for built, sent in log:
        status = p2.decode_status(built)
        if built == sent and len(status.params) == ct.CYCLE_LENGTH:
            intact.add(ct.cycle_fields(status.params, status.error, 0, MA))
    packets = [g for g in got if g is not None]
    assert len(packets) > 150
    assert all(g in intact for g in packets)  # every packet passed on was sent intact
    stats = driver.stats
    assert stats["checksum_errors"] + stats["protocol_errors"] > 0
    garbled = sum(built != sent for built, sent in log)
    assert garbled > 0 and stats["ok"] == len(packets)


def test_hardware_error_is_read_while_the_alert_bit_is_set(server, make_driver):
    driver = make_driver(server.path)
    driver.open()
    assert driver.exchange((0.0,))[5:] == (0.0, 0.0)
    with server.lock:
        server.firmware.model.temperature_c = 90.0
    fields = driver.exchange((0.0,))
    fields = driver.exchange((0.0,))
    assert fields[5] == float(p2.ERR_ALERT) and fields[6] == float(ct.HW_OVERHEATING)
    assert fw_field(server, "torque_enable") == 0  # the firmware's shutdown


def test_a_stalled_host_trips_the_bus_watchdog_and_the_driver_rearms_it(server, make_driver):
    driver = make_driver(server.path, bus_watchdog_ms=40)
    driver.open()
    driver.exchange((30.0,))
    time.sleep(0.2)  # this process stalls: the servo zeroes its goal by itself
    with server.lock:
        server.firmware.advance(time.monotonic())
        assert server.firmware.watchdog_expired
    assert server.commands[-1][1] == 0.0
    driver.exchange((30.0,))  # refused (Data Range Error): the driver re-arms the watchdog
    assert driver.stats["watchdog_trips"] == 1
    driver.exchange((30.0,))
    assert server.commands[-1][1] == pytest.approx(8 * MA)  # 30 / 3.36 toward zero
    assert fw_field(server, "bus_watchdog") == 2


# -- failures and close ----------------------------------------------------------------------------
def test_close_writes_zero_current_and_torque_off(server, make_driver):
    driver = make_driver(server.path)
    driver.open()
    driver.exchange((80.0,))
    assert server.commands[-1][1] > 0
    driver.close()
    assert server.commands[-1][1] == 0.0
    assert fw_field(server, "torque_enable") == 0 and fw_field(server, "bus_watchdog") == 0
    assert not driver.is_open
    driver.close()  # idempotent


def test_a_servo_that_stops_answering_gets_zero_current_then_a_device_error(make_driver):
    with DxlXServer(no_reply_after=0.5) as srv:
        driver = make_driver(srv.path, timeout_s=0.005, max_failures=5)
        driver.open()
        with pytest.raises(DeviceError, match="for 5 consecutive reads") as info:
            for _ in range(500):  # bounded: 0.5 s of good cycles, then 5 failures
                driver.exchange((40.0,))
                time.sleep(0.002)
        assert info.value.port == srv.path
        assert srv.commands[-1][1] == 0.0  # the blind safe writes were heard


def test_dead_server_raises_a_device_error_naming_the_port(tmp_path):
    log = tmp_path / "goal.csv"
    with serve_subprocess(["--log", str(log)]) as (path, proc):
        driver = DxlXDriver(path, dxl_id=1, timeout_s=0.02, max_failures=5)
        try:
            driver.open()
            assert driver.exchange((25.0,)) is not None
            proc.kill()
            proc.wait(5)
            with pytest.raises(DeviceError) as info:
                for _ in range(100):  # bounded; the port fails at once or 5 reads time out
                    driver.exchange((25.0,))
            assert info.value.port == path and path in str(info.value)
        finally:
            driver.close()
    rows = [line.split(",") for line in log.read_text().splitlines()]
    assert float(rows[-1][1]) == pytest.approx(7 * MA)  # what it last heard: 25 mA -> 7 units


def test_zero_current_on_close_through_the_subprocess_server(tmp_path):
    log = tmp_path / "goal.csv"
    with serve_subprocess(["--log", str(log), "--position-deg", "-75"]) as (path, _proc):
        driver = DxlXDriver(path, dxl_id=1, timeout_s=0.02)
        driver.open()
        for _ in range(5):
            driver.exchange((60.0,))
        driver.close()
        time.sleep(0.1)
    goals = [float(line.split(",")[1]) for line in log.read_text().splitlines()]
    assert goals[0] == 0.0 and max(goals) > 50 and goals[-1] == 0.0
