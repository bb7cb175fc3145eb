"""Fault injection in the MX-64 protocol server (the shared ``--fault`` grammar), observed at the
wire with the real driver: the fault's onset and counters at the server, the driver's counters,
its reaction and error text, and the servo left safe.

Every wait is bounded (driver timeouts of 5 ms, a few hundred cycles at most, joins and process
waits with timeouts) and every server, driver and port is closed in ``finally``/fixtures.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time

import pytest
import serial

from taskforge.devices.dxl import control_table as ct
from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl import units
from taskforge.devices.dxl.driver import ALARM_CONFIRM, DxlDriver, _fields
from taskforge.devices.dxl.firmware import ControlTable
from taskforge.devices.dxl.server import (
    DEVICE_FAULTS,
    MODULE,
    DxlServer,
    main,
    serve_subprocess,
)
from taskforge.devices.faults import LINK_FAULTS, Fault, FaultInjector, parse_fault
from taskforge.errors import DeviceError

MAX_FAILURES = 10
CYCLE_S = 0.005  # the tests' read-write cycle (sleep between exchanges)


@pytest.fixture
def rig():
    """``rig(**server_kwargs) -> (server, driver)``: a started server and an opened driver."""
    made: list[tuple[DxlServer, DxlDriver]] = []

    def _rig(open_driver: bool = True, **kwargs) -> tuple[DxlServer, DxlDriver]:
        server = DxlServer(**kwargs)
        driver = DxlDriver(server.start(), dxl_id=1, timeout_s=0.005, max_failures=MAX_FAILURES)
        made.append((server, driver))
        if open_driver:
            driver.open()
        return server, driver

    yield _rig
    for server, driver in made:
        driver.close()
        server.stop()


def cycles(driver: DxlDriver, n: int, current_ma: float = 0.0) -> list[tuple | None]:
    """``n`` read-write cycles ``CYCLE_S`` apart (a DeviceError propagates)."""
    out = []
    for _ in range(n):
        out.append(driver.exchange((current_ma,)))
        time.sleep(CYCLE_S)
    return out


def until_error(driver: DxlDriver, limit: int = 200, current_ma: float = 0.0) -> DeviceError:
    """Cycle until the driver raises; the error (fails after ``limit`` cycles)."""
    for _ in range(limit):
        try:
            driver.exchange((current_ma,))
        except DeviceError as exc:
            return exc
        time.sleep(CYCLE_S)
    raise AssertionError(f"no DeviceError within {limit} cycles")


def block_replies(server: DxlServer) -> list[tuple[bytes, bytes]]:
    with server.lock:
        return [(b, s) for b, s in server.reply_log or [] if len(b) == 6 + ct.BLOCK_LENGTH]


def commands_after(server: DxlServer, t: float) -> list[float]:
    with server.lock:
        return [ma for when, ma in server.commands if when >= t]


def wait_for(predicate, timeout: float = 1.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


# -- the grammar: constructor, inject(), CLI ---------------------------------------------------
def test_device_faults_and_an_injector_always_present():
    assert set(DEVICE_FAULTS) == {"overheat", "overload"}
    assert all(isinstance(v, str) and v for v in DEVICE_FAULTS.values())
    assert not set(DEVICE_FAULTS) & set(LINK_FAULTS)
    server = DxlServer()
    assert isinstance(server.faults, FaultInjector) and server.faults.faults == ()
    assert server.stats()["faults"]["faults"] == []


def test_constructor_takes_the_grammar_and_refuses_unknown_kinds():
    specs = ["corrupt=0.01@2", "drop=0.05@2", "delay=0.2/1@2", "disconnect@3", "silent@3",
             "overheat@3", "overload@4"]
    faults = [parse_fault(s, DEVICE_FAULTS) for s in specs]
    server = DxlServer(faults=faults, seed=4)
    assert [str(f) for f in server.faults.faults] == specs
    assert server.faults.seed == 4
    with pytest.raises(ValueError, match="unknown fault 'protective_stop'"):
        DxlServer(faults=[Fault("protective_stop")])
    with pytest.raises(ValueError, match="unknown fault"):
        server.inject(Fault("wheel_drop"))


def test_legacy_overheat_is_an_alias_of_the_fault():
    server = DxlServer(overheat=True)
    assert [str(f) for f in server.faults.faults] == ["overheat"]


@pytest.mark.parametrize(
    ("argv", "text"),
    [(["--fault", "bogus@1"], "argument --fault: unknown fault 'bogus'"),
     (["--fault", "corrupt=2"], "argument --fault: corrupt: the rate must be a probability"),
     (["--fault", "overheat=1"], "argument --fault: 'overheat=1': overheat takes no value"),
     (["--fault", "delay=0.5/0.2"], "argument --fault: delay: the burst period"),
     (["--fault"], "argument --fault: expected one argument")],
    ids=["unknown", "rate", "value", "period", "missing"],
)  # fmt: skip
def test_cli_bad_fault_spec_exits_2_with_one_line(argv, text, capsys):
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1
    assert err.startswith(f"taskforge sim dxl: error: {text}")


def test_cli_bad_fault_spec_in_a_real_process_prints_no_traceback():
    proc = subprocess.run([sys.executable, "-m", MODULE, "--fault", "protective_stop@1"],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        "taskforge sim dxl: error: argument --fault: unknown fault 'protective_stop' in "
        "'protective_stop@1' (known: corrupt, drop, delay, disconnect, silent, overheat, "
        "overload)"]


def test_cli_stats_file_must_be_writable(tmp_path, capsys):
    assert main(["--stats", str(tmp_path / "missing" / "stats.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("taskforge sim dxl: error: --stats: cannot write")


def test_armed_by_the_first_request_with_a_valid_checksum(rig):
    server, _ = rig(open_driver=False, faults=[Fault("silent", at_s=5.0)])
    with serial.Serial(server.path, timeout=0.5) as port:
        bad = bytearray(p1.encode_ping(1))
        bad[-1] ^= 0x01
        port.write(bytes(bad))
        assert p1.decode_status(port.read(6)).error == p1.ERR_CHECKSUM
        assert not server.faults.armed
        t0 = time.monotonic()
        port.write(p1.encode_ping(1))
        assert port.read(6) == p1.encode_status(1, 0)
        t1 = time.monotonic()
    assert server.faults.armed
    assert t0 <= server.faults._t0 <= t1


def test_inject_at_run_time_counts_from_the_call(rig):
    server, driver = rig()
    t_call = time.monotonic()
    server.inject(Fault("silent", at_s=0.1))
    cycles(driver, 5)  # 5 cycles are well under 0.1 s: still answered
    assert server.faults.onset("silent") is None
    exc = until_error(driver)
    onset = server.faults.onset("silent")
    assert onset == pytest.approx(t_call + 0.1, abs=0.01)
    assert "no valid status packet" in str(exc)


# -- link faults, seen by the real driver ------------------------------------------------------
def test_corrupt_bytes_are_rejected_and_counted_never_accepted(rig):
    server, driver = rig(record_replies=True, seed=3)
    first = len(block_replies(server))
    server.inject(Fault("corrupt", rate=0.005))
    accepted = [r is not None for r in cycles(driver, 150, current_ma=40.0)]
    replies = block_replies(server)[first:first + len(accepted)]
    assert len(replies) == len(accepted)  # corrupted or not, one block reply per READ
    corrupted = [built != sent for built, sent in replies]
    counts = server.faults.counts
    assert server.faults.onset("corrupt") is not None
    assert counts["corrupted_bytes"] >= sum(corrupted) > 10
    assert driver.stats["checksum_errors"] + driver.stats["implausible"] > 10
    assert not any(a and c for a, c in zip(accepted, corrupted, strict=True))
    assert sum(accepted) > len(accepted) // 2  # the cycle goes on


def test_dropped_replies_are_timeouts_and_the_cycle_goes_on(rig):
    server, driver = rig(seed=1)
    server.inject(Fault("drop", rate=0.3))
    results = cycles(driver, 60)
    lost = server.faults.counts["dropped_messages"]
    assert lost > 5 and server.faults.onset("drop") is not None
    assert driver.stats["timeouts"] >= 5
    assert 0 < results.count(None) < len(results)


def test_all_replies_dropped_is_a_device_error_naming_the_port_and_zero_current(rig):
    server, driver = rig()
    cycles(driver, 3, current_ma=80.0)
    server.inject(Fault("drop", rate=1.0))
    t0 = time.monotonic()
    exc = until_error(driver, current_ma=80.0)
    assert time.monotonic() - t0 < MAX_FAILURES * 0.02 + 0.1
    assert re.search(re.escape(server.path) + r".*10 consecutive reads \(last: timeout\)",
                     str(exc))
    after = commands_after(server, server.faults.onset("drop"))
    assert after and after[-1] == 0.0  # the driver's blind safe writes reached the servo


def test_delay_burst_holds_replies_then_they_come_late_and_are_refused(rig):
    server, driver = rig(record_replies=True)
    cycles(driver, 3, current_ma=80.0)
    # 0.0525 s: the burst ends while the driver waits for a reply (cycles are 5 ms of wait,
    # 5 ms of sleep), so the backlog comes in the middle of an exchange
    server.inject(Fault("delay", length_s=0.0525))
    t_end = time.monotonic() + 0.0525
    stale_accepted = 0
    while time.monotonic() < t_end + 0.1:
        fields = driver.exchange((80.0,))
        if fields is not None:
            newest = block_replies(server)[-1][0]  # the block the servo built last
            stale_accepted += fields != _fields(p1.decode_status(newest))
        time.sleep(CYCLE_S)
    counts = server.faults.counts
    assert server.faults.onset("delay") is not None
    assert counts["delayed_messages"] >= 3  # read replies (and acks) held by the burst
    assert driver.stats["timeouts"] >= 3
    assert driver.stats["late_replies"] >= 1  # the backlog came and was refused
    assert stale_accepted == 0
    assert driver.exchange((0.0,)) is not None  # and the cycle goes on
    assert server.stats()["held_replies"] == 0


def test_delay_beyond_the_drivers_bound_is_a_device_error(rig):
    server, driver = rig()
    server.inject(Fault("delay", length_s=0.5))
    t0 = time.monotonic()
    exc = until_error(driver)
    assert time.monotonic() - t0 < 0.4
    assert server.path in str(exc) and "(last: timeout)" in str(exc)


def test_disconnect_closes_the_pty_and_the_driver_raises_naming_the_port(rig):
    server, driver = rig()
    cycles(driver, 3)
    thread = server._thread
    server.inject(Fault("disconnect"))
    assert wait_for(lambda: server.disconnected, 0.5)  # polled on the select wake-up
    assert wait_for(lambda: not thread.is_alive(), 0.5)  # it stops serving
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=re.escape(server.path) + ".*serial port failed"):
        driver.exchange((0.0,))
    assert time.monotonic() - t0 < 0.1
    assert server.faults.counts["disconnect"] == 1
    assert server.faults.onset("disconnect") is not None
    assert not driver.is_open
    driver.send_safe()  # never raises on a dead line
    server.inject(Fault("disconnect"))  # cannot be undone, nor repeated
    time.sleep(0.06)
    assert server.faults.counts["disconnect"] == 1


def test_silent_servo_still_runs_commands_and_the_driver_raises_and_writes_zero(rig):
    server, driver = rig()
    cycles(driver, 3, current_ma=80.0)
    replies, requests = server.replies, server.requests
    server.inject(Fault("silent"))
    t0 = time.monotonic()
    exc = until_error(driver, current_ma=80.0)
    assert time.monotonic() - t0 < MAX_FAILURES * 0.02 + 0.1
    assert server.path in str(exc) and "consecutive reads (last: timeout)" in str(exc)
    assert server.faults.silent and server.faults.counts["silent"] == 1
    assert server.replies == replies  # nothing more was sent...
    assert server.requests > requests + MAX_FAILURES  # ...though every request was read
    after = commands_after(server, server.faults.onset("silent"))
    assert after and set(after) == {0.0}  # the blind safe writes were executed and logged
    assert server.table.goal_current_ma() == 0.0


# -- device faults ------------------------------------------------------------------------------
@pytest.mark.parametrize(("kind", "bit", "name"),
                         [("overheat", p1.ERR_OVERHEATING, "overheating"),
                          ("overload", p1.ERR_OVERLOAD, "overload")])
def test_device_fault_is_a_device_error_naming_it_and_the_horn_is_left_safe(rig, kind, bit, name):
    server, driver = rig()
    cycles(driver, 3, current_ma=100.0)
    server.inject(Fault(kind))
    results = []
    with pytest.raises(DeviceError) as info:
        for _ in range(ALARM_CONFIRM + 1):
            results.append(driver.exchange((100.0,)))
            time.sleep(CYCLE_S)
    message = str(info.value)
    assert message.startswith(f"device on {server.path}: id 1 reports {name} ")
    assert f"status error byte {bit:#04x}" in message and "torque off" in message
    assert len(results) == ALARM_CONFIRM - 1  # confirmed by the second block read
    if kind == "overload":  # the first block is plausible: passed on with its error byte
        assert results[0] is not None and results[0][6] == float(bit)
    assert driver.stats["alarms"] == ALARM_CONFIRM
    assert server.faults.counts[kind] == 1 and server.faults.onset(kind) is not None
    assert server.table.shutdown_latched and not server.table.model.torque_enabled
    assert commands_after(server, server.faults.onset(kind))[-1] == 0.0
    driver.close()
    _assert_goal_torque_does_not_move_the_horn(server, bit)


def _assert_goal_torque_does_not_move_the_horn(server: DxlServer, bit: int) -> None:
    with serial.Serial(server.path, timeout=0.5) as port:
        goal = units.ma_to_goal_torque(1000.0).to_bytes(2, "little")
        for frame in (p1.encode_write(1, 70, b"\x01"),  # torque mode on again: still latched
                      p1.encode_write(1, 71, goal)):
            port.write(frame)
            assert p1.decode_status(port.read(6)).error & bit
        time.sleep(0.15)
        port.write(p1.encode_read(1, 0, ct.BLOCK_LENGTH))
        status = p1.decode_status(port.read(6 + ct.BLOCK_LENGTH))
    assert status.error & bit
    assert ct.read_field(status.params, "present_speed") == 0
    assert ct.read_field(status.params, "torque_enable") == 0


def test_servo_in_alarm_at_open_is_refused_naming_the_alarm(rig):
    server, driver = rig(open_driver=False, overheat=True)
    with pytest.raises(DeviceError, match=r"id 1 reports overheating .*torque off"):
        driver.open()
    assert not driver.is_open
    assert server.faults.counts["overheat"] == 1


def test_alarm_not_in_the_shutdown_register_is_reported_not_raised(rig):
    server, driver = rig(open_driver=False)
    with serial.Serial(server.path, timeout=0.5) as port:  # Shutdown (18) <- overheating only
        port.write(p1.encode_write(1, 18, bytes((p1.ERR_OVERHEATING,))))
        assert port.read(6) == p1.encode_status(1, 0)
    driver.open()
    server.inject(Fault("overload"))
    results = cycles(driver, 5, current_ma=50.0)
    assert all(r is not None and r[6] == float(p1.ERR_OVERLOAD) for r in results)
    assert driver.stats["alarms"] == 0
    assert not server.table.shutdown_latched and server.table.model.torque_enabled


def test_a_single_alarm_bit_is_not_enough(rig):
    # a corrupted block that passes the checksum may carry an alarm bit: one read is no alarm
    server, driver = rig()
    server.table.force(overload=True)
    assert driver.exchange((0.0,)) is not None
    server.table.force(overload=False)
    assert cycles(driver, 3)[-1] is not None and driver.stats["alarms"] == 1


def test_force_latches_at_once_and_error_bits_carry_both_alarms():
    table = ControlTable()
    table.handle(p1.InstructionPacket(1, p1.WRITE, b"\x46\x01"), 0.0)
    assert table.model.torque_enabled
    table.force(overload=True)
    assert table.shutdown_latched and not table.model.torque_enabled
    table.force(overheat=True)
    assert table.error_bits() == p1.ERR_OVERHEATING | p1.ERR_OVERLOAD


@pytest.mark.xfail(strict=True, reason="e-Manual: the Alarm Shutdown resets Torque Limit (34) to "
                   "0; the emulator latches Torque Enable (24) instead and leaves Torque Limit")
def test_alarm_shutdown_resets_the_torque_limit_as_the_e_manual_says():
    table = ControlTable()
    table.force(overload=True)
    assert table.field("torque_limit") == 0


# -- the CLI with faults and --stats ---------------------------------------------------------------
def test_cli_faults_and_stats_file_in_a_real_process(tmp_path):
    stats = tmp_path / "stats.json"
    args = ["--fault", "overload@0.1", "--fault", "disconnect@0.4", "--stats", str(stats)]
    with serve_subprocess(args) as (path, proc):
        driver = DxlDriver(path, dxl_id=1, timeout_s=0.005, max_failures=MAX_FAILURES)
        try:
            driver.open()
            exc = until_error(driver)
            assert "reports overload" in str(exc)
            driver.close()
            assert proc.wait(5.0) == 0  # the disconnect ends the process by itself
        finally:
            driver.close()
    data = json.loads(stats.read_text())
    faults = data["faults"]
    assert faults["faults"] == ["overload@0.1", "disconnect@0.4"]
    assert faults["overload"] == 1 and faults["disconnect"] == 1
    assert [k for k, _ in faults["onsets"]] == ["overload", "disconnect"]
    assert faults["onsets"][0][1] == pytest.approx(0.1, abs=0.06)
    assert data["disconnected"] and data["shutdown_latched"] and data["requests"] > 5
