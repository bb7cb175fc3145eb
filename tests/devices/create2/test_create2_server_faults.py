"""Fault injection in the Create 2 protocol server (the shared ``--fault`` grammar), and what the
real driver does with each fault.

Each fault is observed on both sides of the pty: at the server (its onset in
``server.faults.events``, the injector's counters) and at the real :class:`Create2Driver` (its
counters, its DeviceError and the error text, the commands it left the robot with). Faults are
sub-second and every wait is bounded (driver deadlines, loops with a fixed count or a deadline).
"""

from __future__ import annotations

import json
import re
import time

import pytest
import serial

from taskforge.devices.create2 import protocol as oi
from taskforge.devices.create2.device import DRIVE, PACKET_FIELDS, STOP, Create2
from taskforge.devices.create2.driver import Create2Driver
from taskforge.devices.create2.server import (
    DEVICE_FAULTS,
    Create2Server,
    main,
    serve_subprocess,
)
from taskforge.devices.faults import LINK_FAULTS, Fault, FaultInjector, parse_fault
from taskforge.errors import DeviceError
from taskforge.rewards.docking import WheelDrop

P = oi.STREAM_PERIOD_S
GO = (DRIVE, 84.0, 84.0)
NAMES = [f.name for f in PACKET_FIELDS]


def field(fields: tuple[float, ...], name: str) -> float:
    return fields[NAMES.index(name)]


@pytest.fixture
def serve():
    servers: list[Create2Server] = []

    def _serve(*specs: str, **kwargs) -> Create2Server:
        faults = [parse_fault(s, DEVICE_FAULTS) for s in specs]
        server = Create2Server(faults=faults, **kwargs)
        servers.append(server)
        server.start()
        return server

    yield _serve
    for server in servers:
        server.stop()


@pytest.fixture
def make_driver():
    drivers: list[Create2Driver] = []

    def make(server: Create2Server, **kwargs) -> Create2Driver:
        kwargs.setdefault("boot_wait_s", 0.0)
        kwargs.setdefault("silence_s", 0.1)
        driver = Create2Driver(server.path, **kwargs)
        drivers.append(driver)
        driver.open()
        return driver

    yield make
    for driver in drivers:
        driver.close()


def run_until_error(driver: Create2Driver, seconds: float, command=GO) -> DeviceError | None:
    """Exchange for ``seconds`` (bounded); the DeviceError that ended it, or None."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            driver.exchange(command)
        except DeviceError as exc:
            return exc
    return None


def received_after(server: Create2Server, t: float) -> list[tuple[int, tuple[int, ...]]]:
    with server.lock:
        return [tuple(c) for when, c in server.commands if when >= t]


def wait_for(predicate, timeout: float = 1.0) -> bool:
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        time.sleep(0.002)
    return predicate()


# -- the grammar ------------------------------------------------------------------------------
def test_device_faults_and_the_constructor_grammar():
    assert set(DEVICE_FAULTS) == {"wheel_drop", "stream_stop"}
    assert not set(DEVICE_FAULTS) & set(LINK_FAULTS)
    assert all(isinstance(v, str) and v for v in DEVICE_FAULTS.values())
    plain = Create2Server()
    assert isinstance(plain.faults, FaultInjector) and plain.faults.faults == ()
    specs = ["corrupt=0.01@2", "drop=0.05", "delay=0.2/1@2", "disconnect@3", "silent@3",
             "wheel_drop@1", "stream_stop@0.5"]
    server = Create2Server(faults=[parse_fault(s, DEVICE_FAULTS) for s in specs], seed=4)
    assert [str(f) for f in server.faults.faults] == specs
    assert server.faults.seed == 4 and not server.faults.armed
    with pytest.raises(ValueError, match="unknown fault 'overheat'"):
        Create2Server(faults=[Fault("overheat")])
    with pytest.raises(ValueError, match="unknown fault"):
        parse_fault("protective_stop@1", DEVICE_FAULTS)


def test_the_first_command_byte_arms_the_faults(serve):
    server = serve("silent@0.05")
    time.sleep(0.1)
    assert not server.faults.armed and server.faults.events == []
    with serial.Serial(server.path, timeout=0.2) as port:
        t = time.monotonic()
        port.write(oi.start())
        assert wait_for(lambda: server.faults.onset("silent") is not None)
        assert server.faults.onset("silent") == pytest.approx(t + 0.05, abs=0.03)
        port.write(oi.sensors(35))
        assert port.read(1) == b""  # silent: the reply never comes
    assert server.faults.counts["silent"] == 1


@pytest.mark.parametrize(("spec", "text"), [
    ("bogus@1", "unknown fault 'bogus'"),
    ("drop=2", "the rate must be a probability"),
    ("delay=0.3/0.2", "must be longer"),
    ("wheel_drop=1", "takes no value"),
    ("silent@x", "expected a number"),
])
def test_cli_bad_fault_exits_2_with_one_line(spec, text, capsys):
    assert main(["--fault", spec]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1, err
    assert err.startswith("taskforge sim create2: error: argument --fault: ")
    assert text in err and "Traceback" not in err


def test_cli_faults_and_stats(tmp_path, capsys):
    stats = tmp_path / "stats.json"
    argv = ["--fault", "stream_stop@1", "--fault", "corrupt=0.01", "--duration", "0.05",
            "--stats", str(stats)]
    assert main(argv) == 0
    assert capsys.readouterr().out.startswith("/dev/")
    data = json.loads(stats.read_text())["faults"]
    assert data["faults"] == ["stream_stop@1", "corrupt=0.01"]
    assert data["onsets"] == [] and data["corrupted_bytes"] == 0  # never armed: no client


# -- link faults against the real driver ------------------------------------------------------
def test_corrupt_frames_and_replies_are_garbled_and_never_accepted(serve, make_driver):
    # 0.5 % of the bytes of the 133-byte frames: about one frame in two is hit
    server = serve("corrupt=0.005", record_frames=True, seed=3)
    driver = make_driver(server)
    accepted = []
    for _ in range(60):
        driver.exchange(GO)
        accepted.append(driver.last_frame.raw)
    with server.lock:
        built = {b for b, _ in server.sent_frames}
        garbled = sum(b != sent for b, sent in server.sent_frames)
    assert [raw for raw in accepted if raw not in built] == []  # never passed on as data
    counts = server.faults.counts
    assert counts["corrupted_messages"] == garbled > 20
    assert counts["corrupted_bytes"] >= garbled
    s = driver.stats
    assert s["checksum_errors"] + s["bad_frames"] + s["implausible"] >= 0.8 * garbled
    assert s["timeouts"] == 0 and s["ok"] == 60
    # the slots of the refused frames brought no valid frame
    assert 0.7 * garbled <= driver.missed_frames <= 1.3 * garbled + 3
    assert server.faults.events[0][1] == "corrupt"


def test_corrupt_reaches_the_replies_but_not_the_banner(serve):
    server = serve("corrupt=1")
    with serial.Serial(server.path, timeout=0.2) as port:
        port.write(oi.reset())
        banner = port.read(400)
        assert banner.endswith(server.banner)  # the Reset banner is never garbled
        port.write(oi.start() + oi.sensors(35))
        reply = port.read(1)
    assert reply != bytes([oi.PASSIVE]) and bin(reply[0] ^ oi.PASSIVE).count("1") == 1
    assert server.faults.counts["corrupted_messages"] == 1


def test_dropped_frames_are_counted_and_the_cycle_goes_on(serve, make_driver):
    server = serve("drop=0.3", seed=5)
    driver = make_driver(server)
    for _ in range(60):
        driver.exchange(GO)
    dropped = server.faults.counts["dropped_messages"]
    assert dropped > 10
    assert driver.stats["ok"] == 60 and driver.stats["timeouts"] == 0
    assert driver.stats["checksum_errors"] == 0  # whole frames lost: nothing garbled
    # the driver sees each lost frame as a stream slot without a valid frame
    assert 0.6 * dropped <= driver.missed_frames <= 1.4 * dropped + 3
    assert server.faults.onset("drop") is not None


def test_a_short_delay_burst_is_late_frames_the_cycle_goes_on(serve, make_driver):
    server = serve("delay=0.025/0.25@0.1")
    driver = make_driver(server)
    for _ in range(50):  # 0.75 s: three bursts
        driver.exchange(GO)
    assert server.faults.counts["delayed_messages"] >= 3
    assert driver.stats["skipped"] >= 3  # held frames come together: the newest is used
    assert driver.stats["timeouts"] == 0 and driver.stats["retries"] == 0
    assert driver.missed_frames <= 3  # late, not lost
    assert server.faults.onset("delay") is not None


def test_a_long_delay_burst_raises_naming_the_port_and_stops_the_wheels(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    for _ in range(5):
        driver.exchange(GO)
    server.inject(Fault("delay", length_s=0.5))
    err = run_until_error(driver, 1.0)
    onset = server.faults.onset("delay")
    assert err is not None and onset is not None
    detected = time.monotonic() - onset
    assert detected < 0.1 + 0.06  # silence_s, and a tick of slack
    assert re.search(rf"{re.escape(server.path)}.*the stream stopped.*re-requested", str(err))
    assert driver.stats["retries"] == 1 and driver.stats["timeouts"] == 1
    # while the replies were held, the robot still heard the driver: the wheels are stopped
    assert (oi.DRIVE_DIRECT, (0, 0)) in received_after(server, onset)
    with server.lock:
        assert server.arena.requested_mm_s == (0, 0)


def test_a_disconnect_raises_naming_the_port_and_is_for_good(serve, make_driver):
    server = serve("disconnect@0.3")
    driver = make_driver(server)
    err = run_until_error(driver, 1.5)
    onset = server.faults.onset("disconnect")
    assert err is not None and onset is not None
    assert time.monotonic() - onset < 0.1  # the read fails at once (EIO)
    assert re.search(rf"{re.escape(server.path)}.*serial port failed", str(err))
    assert server.disconnected and server.faults.counts["disconnect"] == 1
    assert not driver.is_open
    driver.send_safe()  # nothing to do, nothing raised
    driver.close()
    with pytest.raises(DeviceError, match=re.escape(server.path)):
        driver.open()  # the cable is out: the port cannot come back
    assert server.stats()["disconnected"] is True and server.error is None


def test_silence_raises_naming_the_port_and_the_safe_command_still_lands(serve, make_driver):
    server = serve("silent@0.3")
    driver = make_driver(server)
    err = run_until_error(driver, 1.5)
    onset = server.faults.onset("silent")
    assert err is not None and onset is not None
    assert time.monotonic() - onset < 0.1 + 0.05  # silence_s and a little
    assert re.search(rf"{re.escape(server.path)}.*the stream stopped.*in vain", str(err))
    assert driver.stats["retries"] == 1 and driver.stats["timeouts"] == 1
    # the robot still hears: the re-request's Drive Direct (0, 0) and the Stream were run
    after = received_after(server, onset)
    k = after.index((oi.STREAM, driver.streamed))
    assert after[k - 1] == (oi.DRIVE_DIRECT, (0, 0)) and after[k + 1:] == []
    t = time.monotonic()
    driver.send_safe()
    assert wait_for(lambda: (oi.DRIVE_DIRECT, (0, 0)) in received_after(server, t))
    with server.lock:
        assert server.arena.requested_mm_s == (0, 0) and server.faults.silent


# -- device faults ----------------------------------------------------------------------------
def test_stream_stop_is_re_requested_once_and_the_run_goes_on(serve, make_driver):
    server = serve("stream_stop@0.2")
    driver = make_driver(server)
    assert run_until_error(driver, 0.6) is None  # recovered within silence_s
    onset = server.faults.onset("stream_stop")
    assert onset is not None and server.faults.counts["stream_stop"] == 1
    assert driver.stats["retries"] == 1 and driver.stats["timeouts"] == 0
    after = received_after(server, onset)
    k = after.index((oi.STREAM, driver.streamed))
    assert after[k - 1] == (oi.DRIVE_DIRECT, (0, 0))
    assert all(c[0] == oi.DRIVE_DIRECT for c in after[:k - 1] + after[k + 1:])
    assert not server.stats()["stream_stopped"]
    assert driver.missed_frames >= 3  # the stall: at least silence_s / 2 of slots


def test_a_stream_stop_that_persists_raises_naming_the_port(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.exchange(GO)
    # the robot stops streaming and does not heed the re-request (it went Off)
    server.inject(Fault("stream_stop"))
    with server.lock:
        server.arena.stop()  # Off: Stream is ignored
    err = run_until_error(driver, 1.0)
    assert err is not None and "the stream stopped" in str(err) and server.path in str(err)
    assert driver.stats["retries"] == 1


def test_wheel_drop_passive_motors_stopped_and_the_task_terminates(serve, make_driver):
    server = serve("wheel_drop@0.2")
    driver = make_driver(server)
    device = Create2(Create2.Params(), name="create2")
    end = time.monotonic() + 1.0
    fields = driver.exchange(GO)
    while not field(fields, "wheel_drop_left") and time.monotonic() < end:
        fields = driver.exchange(GO)
    onset = server.faults.onset("wheel_drop")
    assert onset is not None and time.monotonic() - onset < 0.1  # the next frames show it
    for _ in range(3):
        fields = driver.exchange(GO)
    assert field(fields, "wheel_drop_right") == 1.0
    assert field(fields, "oi_mode") == oi.PASSIVE
    assert driver.stats["passive_transitions"] == 1
    # what the env does with it: the safety filter stops the wheels, the task's wheel_drop
    # termination ends the episode (reason "wheel drop"), and the robot stands still
    assert device.filter(GO, fields) == STOP
    assert WheelDrop.reason == "wheel drop"
    with server.lock:
        assert server.arena.requested_mm_s == (0, 0) and server.arena.oi_mode == oi.PASSIVE


# -- run time and subprocess ------------------------------------------------------------------
def test_inject_counts_from_the_call(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    for _ in range(10):
        driver.exchange(GO)
    t = time.monotonic()
    server.inject(Fault("stream_stop", at_s=0.1))
    assert run_until_error(driver, 0.4) is None
    assert server.faults.onset("stream_stop") == pytest.approx(t + 0.1, abs=0.005)
    assert driver.stats["retries"] == 1
    with pytest.raises(ValueError, match="unknown fault"):
        server.inject(Fault("overheat"))


def test_silence_hook_is_the_silent_fault(serve):
    server = serve()
    server.silence()
    assert server.faults.silent and server.faults.counts["silent"] == 1
    assert [k for _, k in server.faults.events] == ["silent"]


def test_the_cli_serves_faults_to_the_driver_and_reports_them(tmp_path):
    stats = tmp_path / "stats.json"
    with serve_subprocess(["--fault", "silent@0.3", "--stats", str(stats)]) as (path, proc):
        driver = Create2Driver(path, boot_wait_s=0.0, silence_s=0.1)
        try:
            driver.open()
            err = run_until_error(driver, 2.0)
        finally:
            driver.close()
        assert err is not None and path in str(err) and proc.poll() is None
    data = json.loads(stats.read_text())
    faults = data["faults"]
    assert faults["faults"] == ["silent@0.3"] and faults["silent"] == 1
    assert [k for k, _ in faults["onsets"]] == ["silent"]
    assert faults["onsets"][0][1] == pytest.approx(0.3, abs=0.02)
    assert data["command_counts"]["drive_direct"] >= 2  # the re-request's and close's stops
