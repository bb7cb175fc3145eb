"""Create2Driver (pyserial) against the in-process Create 2 protocol server on a pty.

The server (:class:`~taskforge.devices.create2.server.Create2Server`) runs the arena in real time
in a thread and logs every command it receives, so the tests check the bytes the driver sends
(the connection sequence, one Drive Direct per frame, Seek Dock once, Safe before driving from
Passive, the safe command at close) and its reaction to a corrupted, silent or vanished stream.
Every wait is bounded (driver deadlines, loops with a fixed count), so each test ends by itself.
"""

from __future__ import annotations

import math
import pickle
import random
import re
import statistics
import time

import numpy as np
import pytest

from taskforge.devices.create2 import protocol as oi
from taskforge.devices.create2.device import (
    DRIVE,
    DRIVE_SAFE,
    PACKET_FIELDS,
    SEEK_DOCK,
    STREAM_IDS,
    Create2,
    Create2Params,
    Create2SimParams,
    fields_from_values,
)
from taskforge.devices.create2.driver import (
    MAX_ANGLE_DEG,
    MAX_DISTANCE_MM,
    STAT_KEYS,
    Create2Driver,
)
from taskforge.devices.create2.server import Create2Server
from taskforge.devices.create2.sim import make_arena, protocol_values
from taskforge.errors import DeviceError
from taskforge.runtime.shm import DRIVER_STAT_KEYS

NAMES = [f.name for f in PACKET_FIELDS]
P = oi.STREAM_PERIOD_S


def field(fields: tuple[float, ...], name: str) -> float:
    return fields[NAMES.index(name)]


@pytest.fixture
def serve():
    servers: list[Create2Server] = []

    def _serve(**kwargs) -> Create2Server:
        server = Create2Server(**kwargs)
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
        driver = Create2Driver(server.path, **kwargs)
        drivers.append(driver)
        return driver

    yield make
    for driver in drivers:
        driver.close()


def received(server: Create2Server, since: int = 0) -> list[tuple[int, tuple[int, ...]]]:
    """(opcode, args) of the commands the server got, from index ``since``."""
    with server.lock:
        return [tuple(c) for _, c in server.commands[since:]]


def settle(server: Create2Server, count: int, timeout: float = 1.0) -> None:
    """Wait until the server has received at least ``count`` commands."""
    end = time.monotonic() + timeout
    while len(server.commands) < count and time.monotonic() < end:
        time.sleep(0.002)


def synced(server: Create2Server, driver: Create2Driver, opens: int = 1, closes: int = 0) -> int:
    """The number of commands the server has, once it got all the driver wrote (4 per open,
    ``stats["commands"]``, 2 per close)."""
    settle(server, 4 * opens + driver.stats["commands"] + 2 * closes)
    return len(server.commands)


# -- open -----------------------------------------------------------------------------------
def test_open_runs_the_study_connection_sequence(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    assert received(server) == [
        (oi.RESET, ()),
        (oi.START, ()),
        (oi.SAFE, ()),
        (oi.STREAM, oi.redundant(STREAM_IDS)[0]),  # the packets twice: copies must agree
    ]
    assert driver.is_open and driver.oi_mode == oi.SAFE_MODE
    assert "Roomba" in driver.banner  # the banner printed after Reset was drained, not framed
    assert driver.stats["wake_unsupported"] == 1  # a pty cannot drive RTS: counted, not fatal
    assert driver.stats["discarded_bytes"] == driver.stats["resyncs"] == 0
    assert driver.rx_time > 0
    driver.open()  # idempotent
    assert len(server.commands) == 4


def test_open_waits_for_the_boot(serve, make_driver):
    server = serve(boot_s=0.25)  # commands are ignored while the robot boots after Reset
    driver = make_driver(server, boot_wait_s=0.3)
    t0 = time.monotonic()
    driver.open()
    assert time.monotonic() - t0 >= 0.3
    assert driver.oi_mode == oi.SAFE_MODE and server.ignored_commands == 0


def test_open_without_a_stream_fails_naming_the_port(serve, make_driver):
    server = serve(boot_s=5.0)  # still booting: Start, Safe and Stream go unheard
    driver = make_driver(server, start_timeout_s=0.2)
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=rf"{re.escape(server.path)}.*no valid stream frame"):
        driver.open()
    assert time.monotonic() - t0 < 1.0
    assert not driver.is_open
    assert server.ignored_commands == 3


def test_open_of_a_missing_port_raises_device_error(tmp_path):
    driver = Create2Driver(str(tmp_path / "ttyUSB7"), boot_wait_s=0.0)
    with pytest.raises(DeviceError, match=r"ttyUSB7.*cannot open"):
        driver.open()
    driver.close()  # nothing to close: no error


def test_a_stream_that_does_not_fit_the_baud_rate_is_refused_before_sending(serve):
    server = serve()
    driver = Create2Driver(server.path, baud=19200, boot_wait_s=0.0)
    with pytest.raises(DeviceError, match=rf"{re.escape(server.path)}.*at most 28 fit"):
        driver.open()
    assert server.commands == [] and not driver.is_open


def test_driver_pickles_before_open_and_a_copy_never_shares_the_port(serve, make_driver):
    server = serve()
    driver = Create2Driver(server.path, baud=115200, wake=False, boot_wait_s=0.0,
                           silence_s=0.25)
    copy = pickle.loads(pickle.dumps(driver))
    assert (copy.port, copy.baud, copy.wake, copy.boot_wait_s, copy.silence_s) == (
        server.path, 115200, False, 0.0, 0.25)
    assert not copy.is_open and set(copy.stats) == set(STAT_KEYS)
    opened = make_driver(server)
    opened.open()
    clone = pickle.loads(pickle.dumps(opened))
    assert not clone.is_open and opened.is_open


def test_every_stat_key_is_mirrored_into_shared_memory():
    assert set(STAT_KEYS) <= set(DRIVER_STAT_KEYS) | set(Create2.stat_keys)
    assert "missed_frames" in Create2.stat_keys  # lost frames reach telemetry


def test_the_device_makes_this_driver():
    params = Create2Params(transport="serial:///dev/ttyUSB3", boot_wait_s=1.5, silence_s=0.2,
                           wake=False)
    driver = Create2(params, name="create2").make_driver()
    assert isinstance(driver, Create2Driver)
    assert (driver.port, driver.boot_wait_s, driver.silence_s, driver.wake) == (
        "/dev/ttyUSB3", 1.5, 0.2, False)


# -- exchange -------------------------------------------------------------------------------
def test_exchange_returns_the_packet_fields_and_drives_right_wheel_first(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    n = synced(server, driver)
    for _ in range(10):
        fields = driver.exchange((DRIVE, 120.0, 80.0))
    assert len(fields) == len(PACKET_FIELDS)
    assert fields == fields_from_values(driver.last_frame.values)
    assert field(fields, "oi_mode") == oi.SAFE_MODE
    # requested velocities (packets 41, 42) echo the command: right first on the wire
    assert field(fields, "requested_right_mm_s") == 120.0
    assert field(fields, "requested_left_mm_s") == 80.0
    assert field(fields, "battery_capacity_mah") == 3000.0
    assert 0 < field(fields, "light_bump_left") <= 4095
    settle(server, n + 10)
    assert received(server, n) == [(oi.DRIVE_DIRECT, (120, 80))] * 10
    with server.lock:
        assert server.arena.requested_mm_s == (120, 80)
    assert driver.stats["ok"] == driver.stats["commands"] == 10


def test_one_drive_direct_per_frame_at_the_stream_period(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    times = []
    for k in range(100):
        driver.exchange((DRIVE, float(k % 3), 0.0))
        times.append(driver.rx_time)
    settle(server, 104)
    spacing = np.diff(times)
    assert abs(statistics.median(spacing) - P) < 0.002, statistics.median(spacing)
    assert driver.stats["ok"] == 100
    drives = [c for c in received(server) if c[0] == oi.DRIVE_DIRECT]
    assert len(drives) == 100
    with server.lock:
        slots = [n for _, n in server.slots][-90:]  # frames sent during the run
    assert sum(n == 1 for n in slots) >= 0.9 * len(slots), slots
    assert max(slots) <= 2


def test_a_late_cycle_uses_the_newest_frame_and_counts_the_skipped_ones(serve, make_driver):
    server = serve(record_frames=True)
    driver = make_driver(server)
    driver.open()
    driver.exchange((DRIVE, 0.0, 0.0))
    time.sleep(0.1)  # about 6 frames arrive meanwhile
    driver.exchange((DRIVE, 0.0, 0.0))
    with server.lock:
        newest = [built for built, _ in list(server.sent_frames)[-2:]]
    assert driver.last_frame.raw in newest
    assert 3 <= driver.stats["skipped"] <= 9
    assert driver.stats["ok"] == 2


def test_seek_dock_is_sent_once_and_drive_safe_from_passive_sends_safe_first(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    driver.exchange((DRIVE, 0.0, 0.0))
    n = synced(server, driver)
    for _ in range(10):
        fields = driver.exchange((SEEK_DOCK, 0.0, 0.0))
    assert field(fields, "oi_mode") == oi.PASSIVE  # Seek Dock: -> Passive
    settle(server, n + 1)
    assert received(server, n) == [(oi.SEEK_DOCK, ())]
    assert driver.stats["passive_transitions"] == 1 and driver.stats["mode_changes"] == 1
    n = synced(server, driver)
    for _ in range(5):
        fields = driver.exchange((DRIVE_SAFE, 56.0, 56.0))
    settle(server, n + 6)
    assert received(server, n) == [(oi.SAFE, ()), *[(oi.DRIVE_DIRECT, (56, 56))] * 5]
    assert field(fields, "oi_mode") == oi.SAFE_MODE
    assert field(fields, "requested_right_mm_s") == 56.0
    assert driver.stats["mode_changes"] == 2 and driver.stats["passive_transitions"] == 1
    with server.lock:
        assert not server.arena.seeking  # Safe cancelled the routine
    # Seek Dock asked again after another mode is sent again
    n = synced(server, driver)
    driver.exchange((SEEK_DOCK, 0.0, 0.0))
    settle(server, n + 1)
    assert received(server, n) == [(oi.SEEK_DOCK, ())]


def test_a_non_finite_command_drives_zero(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    n = synced(server, driver)
    driver.exchange((DRIVE, math.nan, 40.0))
    driver.exchange((DRIVE, 900.0, -math.inf))
    driver.exchange((DRIVE, 900.0, -900.0))  # clamped to the OI's +-500 mm/s
    settle(server, n + 3)
    assert received(server, n) == [(oi.DRIVE_DIRECT, (0, 0)), (oi.DRIVE_DIRECT, (0, 0)),
                                   (oi.DRIVE_DIRECT, (500, -500))]


def test_a_wheel_drop_is_seen_as_a_passive_transition(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    for _ in range(3):
        driver.exchange((DRIVE, 56.0, 56.0))
    server.inject_wheel_drop()
    for _ in range(4):
        fields = driver.exchange((DRIVE, 56.0, 56.0))
    assert field(fields, "wheel_drop_left") == field(fields, "wheel_drop_right") == 1.0
    assert field(fields, "oi_mode") == oi.PASSIVE
    assert field(fields, "requested_right_mm_s") == 0.0  # Passive ignores Drive Direct
    assert driver.stats["passive_transitions"] == 1 and driver.stats["mode_changes"] == 1
    server.inject_wheel_drop(False, False)
    fields = driver.exchange((DRIVE, 56.0, 56.0))
    fields = driver.exchange((DRIVE, 56.0, 56.0))
    assert field(fields, "wheel_drop_left") == 0.0 and field(fields, "oi_mode") == oi.PASSIVE


# -- a corrupted, silent or vanished stream -------------------------------------------------
def test_one_percent_flipped_bits_no_corrupt_frame_is_accepted(serve, make_driver):
    # 1 % of the streamed bytes get one flipped bit: about three in four of the 133-byte frames
    # (the packet list twice) are hit. The default bounds: no byte for 0.1 s, or no valid frame
    # for 1 s, would fail the run; neither happens.
    server = serve(corrupt_rate=0.01, record_frames=True, seed=7)
    driver = make_driver(server)
    driver.open()
    accepted = []
    for k in range(200):
        driver.exchange((DRIVE, float(28 * (k % 5)), 28.0))
        accepted.append(driver.last_frame.raw)
    with server.lock:
        records = list(server.sent_frames)
        corrupted = server.corrupted_bytes
    built = {b for b, _ in records}
    wrong = [raw for raw in accepted if raw not in built]
    assert wrong == []
    s = driver.stats
    assert corrupted > 100
    assert s["ok"] == 200 and s["checksum_errors"] > 50 and s["resyncs"] > 50
    assert s["timeouts"] == 0
    assert len(records) > 2.5 * 200  # roughly three frames in four were lost
    # the commands kept flowing: one Drive Direct per accepted frame
    assert sum(c[0] == oi.DRIVE_DIRECT for c in received(server)) >= 199


def test_the_copies_catch_what_the_checksum_misses():
    """On the codec alone (no timing), 1 % flipped bits: a single copy of the packet list lets
    about 0.1 % of the frames through corrupted (their flips cancel in the 8-bit sum and keep
    every value in range); repeated packets that must agree, and the driver's bound on the
    odometry (distance and angle, which cannot be repeated), let none through."""
    arena = make_arena(Create2SimParams(), np.random.default_rng(3))
    arena.drive_direct(84.0, 56.0)
    rng = random.Random(5)
    streamed, repeat = oi.redundant(STREAM_IDS)
    single, double = oi.StreamReader(STREAM_IDS), oi.StreamReader(STREAM_IDS, repeat)
    n, wrong1, wrong2 = 8000, 0, 0
    for k in range(n):
        if k % 200 == 0:
            arena.place(0.45, 0.38, rng.uniform(-math.pi, math.pi))
        arena.step(P)
        values = protocol_values(arena)
        for ids, reader, copies in ((STREAM_IDS, single, 1),
                                    (streamed, double, 2)):
            frame = oi.encode_frame(ids, values)
            out = bytearray(frame)
            for i in range(len(out)):
                if rng.random() < 0.01:
                    out[i] ^= 1 << rng.randrange(8)
            got = reader.feed(bytes(out))
            if copies == 2:  # and the driver's check of the odometry the copies cannot cover
                got = [f for f in got if abs(f.values["distance"]) <= MAX_DISTANCE_MM
                       and abs(f.values["angle"]) <= MAX_ANGLE_DEG]
            bad = sum(f.raw != frame for f in got)
            if copies == 1:
                wrong1 += bad
            else:
                wrong2 += bad
    assert single.stats.frames > 0.45 * n and double.stats.frames > 0.2 * n
    assert 0 < wrong1 < 0.004 * n, wrong1  # measured: 0.1 % of the frames sent
    assert wrong2 == 0
    assert double.stats.implausible > 0  # frames whose copies disagreed: refused


def test_a_silent_robot_raises_naming_the_port_within_silence_s(serve, make_driver):
    server = serve()
    driver = make_driver(server, silence_s=0.1)
    driver.open()
    server.pause_stream(0.05)  # shorter than silence_s: only a late frame
    for _ in range(10):
        driver.exchange((DRIVE, 0.0, 0.0))
    server.silence()
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=rf"{re.escape(server.path)}.*the stream stopped"):
        for _ in range(100):  # bounded
            driver.exchange((DRIVE, 0.0, 0.0))
    assert time.monotonic() - t0 < 0.1 + 0.1
    assert driver.stats["timeouts"] == 1
    driver.send_safe()  # the robot still hears: the safe command goes out
    settle(server, synced(server, driver) + 1)
    assert received(server)[-1] == (oi.DRIVE_DIRECT, (0, 0))


def test_a_stream_gone_bad_raises_naming_the_port(serve, make_driver):
    server = serve()
    driver = make_driver(server, silence_s=0.1, bad_stream_s=0.2)
    driver.open()
    for _ in range(5):
        driver.exchange((DRIVE, 0.0, 0.0))
    with server.lock:
        server.corrupt_rate = 1.0  # every byte flipped: nothing frames any more
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=rf"{re.escape(server.path)}.*went bad") as info:
        for _ in range(100):
            driver.exchange((DRIVE, 0.0, 0.0))
    assert time.monotonic() - t0 < 0.4
    assert "last stream error" in str(info.value)
    assert driver.stats["discarded_bytes"] > 0 and driver.stats["resyncs"] >= 1


def test_a_vanished_server_raises_naming_the_port_and_safe_calls_do_not_raise(
        serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    driver.exchange((DRIVE, 0.0, 0.0))
    server.stop()  # the pty is hung up, as an unplugged adapter
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match=re.escape(server.path)):
        for _ in range(100):
            driver.exchange((DRIVE, 0.0, 0.0))
    assert time.monotonic() - t0 < 0.5
    driver.send_safe()
    driver.close()


def test_send_safe_and_close_on_a_dead_port_do_not_raise(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    server.stop()
    driver.send_safe()
    driver.close()
    assert not driver.is_open
    driver.close()
    driver.send_safe()  # not open: nothing to do


def test_close_drives_zero_pauses_the_stream_and_is_idempotent(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    for _ in range(3):
        driver.exchange((DRIVE, 84.0, 84.0))
    n = synced(server, driver)
    driver.close()
    settle(server, n + 2)
    assert received(server, n) == [(oi.DRIVE_DIRECT, (0, 0)), (oi.PAUSE_RESUME, (0,))]
    with server.lock:
        assert server.stream_paused and server.arena.requested_mm_s == (0, 0)
    driver.close()
    driver.send_safe()
    time.sleep(0.05)
    assert len(server.commands) == n + 2
    with pytest.raises(DeviceError, match="not open"):
        driver.exchange((DRIVE, 0.0, 0.0))


def test_reopen_after_close_runs_the_sequence_again(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    driver.exchange((SEEK_DOCK, 0.0, 0.0))
    driver.close()
    n = synced(server, driver, closes=1)  # close: Drive Direct (0, 0) and Pause
    driver.open()
    assert [op for op, _ in received(server, n)] == [oi.RESET, oi.START, oi.SAFE, oi.STREAM]
    m = synced(server, driver, opens=2, closes=1)
    driver.exchange((SEEK_DOCK, 0.0, 0.0))  # a new connection: Seek Dock is sent again
    settle(server, m + 1)
    assert received(server, m) == [(oi.SEEK_DOCK, ())]


def test_a_port_error_stops_the_wheels_before_the_port_closes(serve, make_driver):
    """A read error (pyserial's "returned no data") leaves the line able to write: the driver
    stops the wheels before it closes the port and raises, since nothing can command the robot
    after that (found by review: the robot kept driving at 150 mm/s)."""
    import serial

    server = serve()
    driver = make_driver(server)
    driver.open()
    for _ in range(3):
        driver.exchange((DRIVE, 150.0, 150.0))
    ser = driver._serial

    def broken(*_a, **_k):
        raise serial.SerialException("device reports readiness to read but returned no data")

    ser.read = broken
    with pytest.raises(DeviceError, match="serial port failed"):
        driver.exchange((DRIVE, 150.0, 150.0))
    end = time.monotonic() + 1.0
    while received(server)[-1] != (oi.DRIVE_DIRECT, (0, 0)) and time.monotonic() < end:
        time.sleep(0.005)
    assert received(server)[-1] == (oi.DRIVE_DIRECT, (0, 0))
    assert server.arena.requested_mm_s == (0, 0)


def test_rescue_stops_the_wheels_first_without_a_reset(monkeypatch):
    """The env process's rescue after its device loop died: Drive Direct (0, 0) is the first
    byte string on the port; no Reset and no boot wait (a real robot would drive on for
    boot_wait_s), then the stream is paused."""
    from taskforge.devices.create2 import driver as drv

    written = []

    class FakeSerial:
        def __init__(self, *args, **kwargs):
            pass

        def write(self, data):
            written.append(bytes(data))

        def flush(self):
            pass

        def close(self):
            written.append(b"<closed>")

    monkeypatch.setattr(drv.serial, "Serial", FakeSerial)
    d = drv.Create2Driver("/dev/null", boot_wait_s=5.0)
    t = time.monotonic()
    d.rescue()
    assert time.monotonic() - t < 0.5
    assert written == [oi.drive_direct(0, 0), oi.pause_stream(), b"<closed>"]
    assert oi.reset() not in written


def test_the_seek_dock_wheel_speed_matches_the_arena():
    from taskforge.devices.create2.arena import ArenaParams
    from taskforge.devices.create2.device import SEEK_DOCK_WHEEL_MM_S

    p = ArenaParams()
    fastest = max(p.seek_forward_mm_s, p.seek_slow_mm_s, p.seek_spin_mm_s, p.seek_steer_mm_s)
    assert fastest == SEEK_DOCK_WHEEL_MM_S
