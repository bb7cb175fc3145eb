"""The shared-memory channel: ring order and wrap-around, torn-read protection, command slot,
schedule, status and cleanup."""

from __future__ import annotations

import multiprocessing as mp
import os
import time

import fakes
import pytest

from taskforge.runtime.base import PacketBuffer
from taskforge.runtime.shm import (
    MESSAGE_BYTES,
    ChannelLayout,
    LoopState,
    SharedBuffer,
    SharedChannel,
)


@pytest.fixture
def channel():
    ch = SharedChannel.create(n_fields=2, n_command=3, capacity=4)
    try:
        yield ch
    finally:
        ch.close()


def row(w: int) -> tuple[float, float, float]:
    return (float(w), 10.0 * w, -1.0 * w)


def test_empty_ring(channel):
    buf = SharedBuffer(channel)
    assert isinstance(buf, PacketBuffer)
    assert buf.latest() is None
    assert buf.window(3) == []
    assert buf.count == 0
    assert buf.capacity == 4


def test_ring_wraps_and_windows_are_newest_first(channel):
    buf = SharedBuffer(channel)
    for w in range(10):
        channel.push(row(w))
    assert buf.count == 10
    assert buf.latest() == row(9)
    assert buf.window(3) == [row(9), row(8), row(7)]
    assert buf.window(100) == [row(9), row(8), row(7), row(6)]  # at most the capacity
    assert buf.window(0) == []
    values = buf.latest()
    assert all(type(v) is float for v in values)


def test_partial_ring_window(channel):
    channel.push(row(0))
    channel.push(row(1))
    assert SharedBuffer(channel).window(4) == [row(1), row(0)]


def test_push_checks_the_row_width(channel):
    with pytest.raises(ValueError, match="expects 3"):
        channel.push((1.0, 2.0))


def test_a_row_being_overwritten_is_never_returned(channel):
    for w in range(6):
        channel.push(row(w))
    # the writer is half-way through packet 6, which reuses the slot of packet 2
    slot = 6 % channel.capacity
    channel._seq[slot] = 2 * 6 + 1
    channel._rows[slot, 0] = 6.0
    buf = SharedBuffer(channel)
    assert buf.latest() == row(5)
    assert buf.window(4) == [row(5), row(4), row(3)]  # torn packet 2 dropped, not returned
    channel._rows[slot] = row(6)
    channel._seq[slot] = 2 * 6 + 2
    channel._h[4] = 7  # the write counter: packet 6 complete
    assert buf.latest() == row(6)
    assert buf.window(4) == [row(6), row(5), row(4), row(3)]


def test_concurrent_writer_never_yields_torn_rows():
    n_fields = 63  # 512-byte rows: a copy is long enough to overlap a concurrent write
    ch = SharedChannel.create(n_fields=n_fields, n_command=0, capacity=8)
    # a packet every 20 us laps the 8-row ring every 160 us: a reader of the whole ring keeps
    # racing the writer on the oldest rows
    args = (ch.name, 1.5, n_fields, 20e-6)
    proc = mp.get_context("spawn").Process(target=fakes.ring_writer, args=args)
    try:
        buf = SharedBuffer(ch)
        proc.start()
        deadline = time.monotonic() + 10.0
        while buf.count < 1000 and time.monotonic() < deadline:
            time.sleep(0.001)
        reads, end = 0, time.monotonic() + 0.5
        while time.monotonic() < end:
            last = buf.latest()
            assert last is not None and len(set(last)) == 1, "torn latest()"
            win = buf.window(8)
            assert win, "an empty window while packets flow"
            for r in win:
                assert len(set(r)) == 1, "torn row in window()"
            ids = [r[0] for r in win]
            assert ids == [ids[0] - i for i in range(len(ids))], "window not consecutive"
            reads += 1
        assert reads > 100
    finally:
        proc.join(5.0)
        if proc.exitcode is None:
            proc.kill()
            proc.join()
        ch.close()
    assert proc.exitcode == 0


def test_latest_is_cheap(channel):
    for w in range(10):
        channel.push(row(w))
    buf = SharedBuffer(channel)
    n = 20000
    t = time.perf_counter()
    for _ in range(n):
        buf.latest()
    per_call = (time.perf_counter() - t) / n
    assert per_call < 50e-6  # typically ~1 us; the bound only catches a pathological regression


def test_command_slot(channel):
    assert channel.read_command() is None
    channel.write_command((1, 2, 3), t=12.5)
    assert channel.read_command() == ((1.0, 2.0, 3.0), 12.5)
    channel.write_command([4.0, 5.0, 6.0], t=13.0)
    assert channel.read_command() == ((4.0, 5.0, 6.0), 13.0)
    assert channel.commands_sent == 2
    with pytest.raises(ValueError, match="expects 3"):
        channel.write_command((1.0,), t=0.0)


def test_a_command_being_written_is_not_read(channel):
    channel.write_command((1.0, 2.0, 3.0), t=1.0)
    channel._h[5] += 1  # the command sequence number: a writer mid-update (e.g. killed there)
    assert channel.read_command() is None


def test_schedule_epochs(channel):
    assert channel.epoch == 0
    channel.set_schedule(100.0, 0.01)
    assert channel.schedule() == (100.0, 0.01, 1)
    channel.set_schedule(200.0, 0.02)
    assert channel.epoch == 2
    assert channel.schedule() == (200.0, 0.02, 2)


def test_status_and_counters(channel):
    assert channel.state is LoopState.STARTING
    assert not channel.stop_requested
    channel.request_stop()
    assert channel.stop_requested
    channel.mirror_stats({"packets": 5, "timeouts": 2, "unknown": 9})
    channel.set_counter("cycles", 7)
    counters = channel.counters()
    assert counters["packets"] == 5 and counters["timeouts"] == 2 and counters["cycles"] == 7
    assert "unknown" not in counters
    channel.set_gauge("lead", 0.0015)
    assert channel.gauges()["lead"] == 0.0015


def test_failure_message_is_bounded_utf8(channel):
    channel.set_failed("/dev/ttyUSB0", "température " + "é" * 1000)
    assert channel.state is LoopState.FAILED
    port, msg = channel.error()
    assert port == "/dev/ttyUSB0"
    assert msg.startswith("température ")
    assert len(msg.encode()) <= MESSAGE_BYTES
    assert "\ufffd" not in msg  # cut at a character boundary


def test_attach_sees_the_owner_and_checks_the_layout(channel):
    other = SharedChannel.attach(channel.name, ChannelLayout(2, 3, 4))
    try:
        channel.push(row(1))
        assert other.latest() == row(1)
        other.write_command((1.0, 1.0, 1.0), 2.0)
        assert channel.read_command() == ((1.0, 1.0, 1.0), 2.0)
        assert not other.owner
    finally:
        other.close()
    assert os.path.exists(f"/dev/shm/{channel.name}")  # the attach side does not unlink
    with pytest.raises(ValueError, match="layout"):
        SharedChannel.attach(channel.name, ChannelLayout(2, 3, 8))


def test_attach_to_a_missing_channel():
    with pytest.raises(FileNotFoundError):
        SharedChannel.attach("tf_no_such_channel")


def test_owner_close_unlinks_and_is_idempotent():
    ch = SharedChannel.create(1, 1, 16)
    path = f"/dev/shm/{ch.name}"
    assert os.path.exists(path)
    ch.close()
    ch.close()
    assert ch.closed
    assert not os.path.exists(path)


# -- extra driver counters (Device.stat_keys) --------------------------------------------------
def test_extra_driver_counters_are_mirrored_and_named_across_attach():
    ch = SharedChannel.create(2, 1, 4, extra_stats=("watchdog_trips", "brownouts"))
    try:
        other = SharedChannel.attach(ch.name)  # the names come from the segment itself
        try:
            assert other.layout.extra_stats == ("watchdog_trips", "brownouts")
            other.mirror_stats({"ok": 5, "watchdog_trips": 2, "brownouts": 1, "unknown": 9})
            got = ch.counters()
            assert got["ok"] == 5 and got["watchdog_trips"] == 2 and got["brownouts"] == 1
            assert "unknown" not in got
        finally:
            other.close()
        with pytest.raises(ValueError, match="has layout"):
            SharedChannel.attach(ch.name, ChannelLayout(2, 1, 4))
    finally:
        ch.close()


def test_a_channel_without_extras_has_only_the_standard_counters(channel):
    from taskforge.runtime.shm import COUNTER_KEYS

    channel.mirror_stats({"watchdog_trips": 3, "ok": 1})
    assert tuple(channel.counters()) == COUNTER_KEYS


@pytest.mark.parametrize(
    ("names", "match"),
    [
        (("ok",), "already a standard counter"),
        (("a", "a"), "repeat"),
        (("not a name",), "ASCII identifier"),
        (("x" * 33,), "ASCII identifier"),
        (tuple(f"c{i}" for i in range(17)), "at most 16"),
    ],
)
def test_bad_extra_counter_names_are_refused(names, match):
    with pytest.raises(ValueError, match=match):
        ChannelLayout(1, 1, 1, names)


@pytest.mark.parametrize(("driver_module", "device_module", "device_class"), [
    ("taskforge.devices.dxl.driver", "taskforge.devices.dxl.device", "DxlMX64"),
    ("taskforge.devices.ur.driver", "taskforge.devices.ur.device", "UR5"),
    ("taskforge.devices.create2.driver", "taskforge.devices.create2.device", "Create2"),
])
def test_every_counter_of_a_built_in_driver_reaches_telemetry(driver_module, device_module,
                                                                device_class):
    import importlib

    from taskforge.runtime.shm import DRIVER_STAT_KEYS

    keys = importlib.import_module(driver_module).STAT_KEYS
    device = getattr(importlib.import_module(device_module), device_class)
    assert set(keys) <= set(DRIVER_STAT_KEYS) | set(device.stat_keys)
    ChannelLayout(1, 1, 1, device.stat_keys)
