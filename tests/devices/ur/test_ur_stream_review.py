"""Regressions from the review of the UR5's two-connection receiver (``ur.stream``) and driver:
each test was a strict xfail against the first version, and states the intended behaviour."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import socket
import struct
import threading
import time

import pytest

from taskforge.devices.ur import commands as uc
from taskforge.devices.ur import protocol as urp
from taskforge.devices.ur.device import UR5, UR5Params
from taskforge.devices.ur.driver import UR5Driver
from taskforge.devices.ur.server import moving_arm_stream
from taskforge.devices.ur.stream import CopyVote, StreamReceiver
from taskforge.errors import DeviceError

PERIOD = 0.008
STREAM = moving_arm_stream(400)
TRUTH = [urp.decode_message(m) for m in STREAM]
_OFFSET = {name: offset for name, offset, _ in urp.WIRE_TABLE if name}
SETTINGS = UR5(UR5Params(), name="ur5").script_settings()


def flip(msg: bytes, offset: int, bit: int = 0) -> bytes:
    buf = bytearray(msg)
    buf[offset] ^= 1 << bit
    return bytes(buf)


def with_double(msg: bytes, offset: int, value: float) -> bytes:
    return msg[:offset] + struct.pack(">d", value) + msg[offset + 8:]


def state(k: int, **fields) -> urp.RTState:
    return urp.make_state(1060, time=PERIOD * k, **fields)


def warmed_up(streams: int) -> StreamReceiver:
    """A receiver that has learned the stream period, then reconnected (``reset``)."""
    rx = StreamReceiver(streams)
    for m in STREAM[:100]:
        for k in range(streams):
            rx.feed(k, m)
    assert rx.check.period is not None
    rx.reset()
    return rx


# -- the vote -------------------------------------------------------------------------------
def test_a_flipped_sign_bit_of_a_zero_is_not_passed_on():
    k, j = next((k, s.qd_target.index(0.0)) for k, s in enumerate(TRUTH) if 0.0 in s.qd_target)
    bad = flip(STREAM[k], _OFFSET["qd_target"] + 8 * j, 7)  # the sign bit (big-endian)
    assert math.copysign(1.0, urp.decode_message(bad).qd_target[j]) == -1.0
    rx = StreamReceiver(2)
    got = []
    for i, m in enumerate(STREAM[:k + 5]):
        got += rx.feed(0, m)
        got += rx.feed(1, bad if i == k else m)  # the corrupt copy completes the quorum
    for s in got:
        if s.time == TRUTH[k].time:
            assert math.copysign(1.0, s.qd_target[j]) == 1.0, "corrupt copy passed on"


def test_a_corrupt_time_field_is_one_refused_message_and_hides_no_loss():
    k = 200
    bad = flip(STREAM[k], 4 + 7)  # the time's last bit: 1 ulp off, still after message k-1
    assert TRUTH[k - 1].time < urp.decode_message(bad).time != TRUTH[k].time
    rx = StreamReceiver(2)
    for i, m in enumerate(STREAM):
        if i == k + 1:
            continue  # the controller's message k+1 never came, on either connection
        rx.feed(0, m)
        rx.feed(1, bad if i == k else m)
    assert (rx.stats["unconfirmed"], rx.check.lost) == (1, 1)


def test_a_corrupt_first_time_on_a_connection_does_not_stop_the_counting():
    vote = CopyVote(2)
    vote.add(0, state(1))
    vote.add(1, dataclasses.replace(state(1), time=1e300))  # its first copy's time is corrupt
    vote.add(0, state(2))
    assert vote.add(1, state(2)) is not None
    before = vote.unconfirmed
    vote.add(0, state(3))
    vote.add(1, dataclasses.replace(state(3), time=0.0))  # a corrupt time: ignored (too old)
    vote.add(0, state(4))
    assert vote.add(1, state(4)) is not None
    assert vote.unconfirmed == before + 1  # message 3 came on 1 connection of 2


# -- the stream check -----------------------------------------------------------------------
@pytest.mark.parametrize("streams", [1, 2])
def test_a_refusal_before_the_first_accepted_message_hides_no_loss(streams):
    rx = warmed_up(streams)
    lost = rx.check.lost
    nan = with_double(STREAM[150], _OFFSET["q_actual"], math.nan)
    rx.feed(0, nan)  # the new connection's first message: refused
    for k in range(1, streams):
        rx.feed(k, STREAM[150])
    for i in range(151, 160):
        if i == 152:
            continue  # lost on every connection
        for k in range(streams):
            rx.feed(k, STREAM[i])
    assert rx.stats["implausible"] == 1
    assert rx.check.lost - lost == 1


# -- the driver -----------------------------------------------------------------------------
@contextlib.contextmanager
def resetting_listener():
    """A port whose every connection is reset (RST) as soon as it is accepted."""
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(0.05)
    stop = threading.Event()

    def serve() -> None:
        while not stop.is_set():
            try:
                conn, _ = listener.accept()
            except OSError:
                continue
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield listener.getsockname()[1]
    finally:
        stop.set()
        thread.join(2.0)
        listener.close()


def make_driver(port: int, **kwargs) -> UR5Driver:
    kwargs.setdefault("silence_s", 0.1)
    kwargs.setdefault("retries", 1)
    kwargs.setdefault("retry_delay_s", 0.0)
    kwargs.setdefault("connect_timeout_s", 1.0)
    return UR5Driver("127.0.0.1", port, port, settings=SETTINGS,
                     policy=uc.ProtectiveStopPolicy(), **kwargs)


def test_a_connection_reset_before_the_first_stopj_is_a_device_error():
    with resetting_listener() as port:
        driver = make_driver(port)
        opened = driver._open_one

        def open_one(k: int = 0) -> socket.socket:
            sock = opened(k)
            time.sleep(0.1)  # the controller's reset arrives before the stopj goes out
            return sock

        driver._open_one = open_one
        try:
            with pytest.raises(DeviceError):
                driver.open()
            assert driver._sock is None
        finally:
            driver.close()


def test_a_stalled_connection_counts_each_message_at_most_once():
    stream = moving_arm_stream(300, period=0.002)  # e-Series: 500 Hz
    rx = StreamReceiver(2)
    for m in stream[:100]:
        rx.feed(0, m)
        rx.feed(1, m)
    lag = 60  # connection 1 stalls for 120 ms (a retransmission), then catches up at once
    for i in range(100, 300):
        rx.feed(0, stream[i])
        if i == 100 + lag:
            for m in stream[100:i + 1]:
                rx.feed(1, m)
        elif i > 100 + lag:
            rx.feed(1, stream[i])
    assert rx.stats["unconfirmed"] <= lag + 1
