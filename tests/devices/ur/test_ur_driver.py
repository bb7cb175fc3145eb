"""UR5Driver, the real TCP driver, against the protocol server (``UR5Server`` in a thread).

The server side counts what the controller received (``server.received``: every accepted program
line with its connection; ``server.slots``: lines per message), and its test hooks inject the
faults (``inject_fault``, ``pause_stream``, ``disconnect_clients``, the model's safety modes under
``server.lock``). Every wait is bounded; the driver's own time-outs are short (0.5 s of silence,
0.1 s in the tests of silence; 0.05 s between reconnection attempts), so each test ends within a
few seconds.
"""

from __future__ import annotations

import math
import multiprocessing
import pickle
import re
import socket
import time

import pytest

from taskforge.devices.ur import commands as uc
from taskforge.devices.ur import kinematics as kin
from taskforge.devices.ur import protocol as urp
from taskforge.devices.ur.device import (
    LAYOUT_SIZES,
    PACKET_FIELDS,
    Q_REF,
    UR5,
    UR5Params,
    flange,
    packet_from_state,
)
from taskforge.devices.ur.driver import STAT_KEYS, UR5Driver
from taskforge.devices.ur.server import UR5Server
from taskforge.errors import DeviceError

NAMES = [f.name for f in PACKET_FIELDS]
IDX = {n: i for i, n in enumerate(NAMES)}  # index into exchange()'s fields (no timestamp)
SETTINGS = UR5(UR5Params(), name="ur5").script_settings()
HOLD = uc.HOLD
Q0 = (1.5, -2.0, 1.4, -0.7, 1.6, 1.0)


def field(fields, name: str) -> float:
    return fields[IDX[name]]


def joints(fields, prefix: str) -> tuple[float, ...]:
    return tuple(fields[IDX[f"{prefix}_{j}"]] for j in range(6))


def wait_for(predicate, timeout: float = 3.0, step: float = 0.005) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step)
    return bool(predicate())


def lines(server: UR5Server, connection: int | None = None) -> list[urp.Script]:
    return [s for _, s, n in list(server.received) if connection in (None, n)]


STREAMS = 2  # the driver's default: connections per attempt, the first carries the lines


def primary(attempt: int) -> int:
    """The server's number of the line-carrying connection of connection attempt ``attempt``
    (from 1; the driver opens its connections in order, the server numbers them so)."""
    return (attempt - 1) * STREAMS + 1


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def serve():
    servers: list[UR5Server] = []

    def start(**kwargs) -> UR5Server:
        kwargs.setdefault("q0", Q0)
        server = UR5Server(**kwargs)
        server.start()
        servers.append(server)
        return server

    try:
        yield start
    finally:
        for server in servers:
            server.stop()
        for server in servers:
            assert server.error is None, server.error


@pytest.fixture
def make_driver():
    drivers: list[UR5Driver] = []

    def make(server: UR5Server | None, policy: uc.ProtectiveStopPolicy | None = None,
             port: int | None = None, **kwargs) -> UR5Driver:
        kwargs.setdefault("silence_s", 0.5)  # the tests of silence set 0.1
        kwargs.setdefault("retries", 3)
        kwargs.setdefault("retry_delay_s", 0.05)
        kwargs.setdefault("connect_timeout_s", 1.0)
        ports = server.ports if server is not None else (port, port)
        driver = UR5Driver("127.0.0.1", ports[0], ports[1], settings=SETTINGS,
                           policy=policy or uc.ProtectiveStopPolicy(), **kwargs)
        drivers.append(driver)
        return driver

    yield make
    for driver in drivers:
        driver.close()


def run(driver: UR5Driver, command=HOLD, cycles: int = 1) -> list:
    return [driver.exchange(command) for _ in range(cycles)]


def until(driver: UR5Driver, predicate, command=HOLD, timeout: float = 3.0):
    """Exchange until ``predicate(fields)`` (fields not None); the fields."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        fields = driver.exchange(command)
        if fields is not None and predicate(fields):
            return fields
    raise AssertionError(f"no packet satisfying the condition within {timeout} s")


# -- open -----------------------------------------------------------------------------------
def test_open_connects_with_nodelay_and_sends_stopj_first(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    assert driver._sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
    assert driver.layout == 1060
    assert wait_for(lambda: server.commands == 1)
    (first,) = lines(server)
    assert (first.kind, first.a) == ("stopj", SETTINGS.stopj_accel)
    driver.open()  # idempotent: no more connections
    time.sleep(0.02)
    assert server.connections["realtime"] == STREAMS and server.commands == 1
    assert sorted(n for _, _, n in server.received) == [1]  # the lines go on the first only
    assert driver.stats == dict.fromkeys(STAT_KEYS, 0)


def test_open_of_a_closed_port_names_the_address(make_driver):
    port = free_port()
    driver = make_driver(None, port=port)
    with pytest.raises(DeviceError, match=rf"tcp://127\.0\.0\.1:{port}.*cannot connect") as info:
        driver.open()
    assert info.value.port == f"tcp://127.0.0.1:{port}"
    assert driver._sock is None
    driver.send_safe()
    driver.close()


def test_open_of_a_port_that_does_not_stream_still_sends_stopj(make_driver):
    with socket.create_server(("127.0.0.1", 0)) as listener:
        port = listener.getsockname()[1]
        listener.settimeout(2.0)
        driver = make_driver(None, port=port, silence_s=0.1)
        with pytest.raises(DeviceError, match=r"no real-time message within 0\.1 s"):
            driver.open()
        conn, _ = listener.accept()
        with conn:
            conn.settimeout(2.0)
            assert conn.recv(100) == urp.stopj(SETTINGS.stopj_accel).encode()
    assert driver._sock is None


def test_exchange_before_open_raises(make_driver):
    driver = make_driver(None, port=free_port())
    with pytest.raises(DeviceError, match="before open"):
        driver.exchange(HOLD)


# -- packets ----------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", LAYOUT_SIZES)
def test_every_layout_gives_the_packet_fields(serve, make_driver, layout):
    server = serve(layout=layout)
    driver = make_driver(server)
    driver.open()
    assert driver.layout == layout
    (fields,) = run(driver)
    assert len(fields) == len(PACKET_FIELDS) == len(UR5.packet_fields)
    assert all(math.isfinite(v) for v in fields)
    for spec, v in zip(PACKET_FIELDS, fields):
        assert spec.low <= v <= spec.high, spec.name
    assert joints(fields, "q") == pytest.approx(Q0)


@pytest.mark.parametrize("frame", ["study", "base"])
def test_fields_are_the_packet_of_the_message(serve, make_driver, frame):
    server = serve(q0=Q_REF, period=0.02)  # an arm at rest: every message the same but time
    driver = make_driver(server, frame=frame)
    driver.open()
    fields = run(driver, cycles=3)[-1]
    with socket.create_connection(("127.0.0.1", server.ports[0]), timeout=2.0) as raw:
        framer, states = urp.MessageFramer(), []
        while not states:
            states = framer.feed(raw.recv(65536))
    expected = packet_from_state(states[0], frame)
    t = IDX["controller_time"]
    assert fields[:t] == pytest.approx(expected[:t], abs=1e-12)
    assert fields[t] > 0 and abs(fields[t] - expected[t]) < 1.0
    # the named values
    assert joints(fields, "q") == joints(fields, "qt") == pytest.approx(Q_REF)
    assert joints(fields, "qd") == joints(fields, "qdt") == (0.0,) * 6
    xyz = tuple(field(fields, f"flange_{a}") for a in "xyz")
    base = kin.flange_position(Q_REF)
    assert xyz == pytest.approx(flange(Q_REF, frame))
    if frame == "study":  # x and y negated; near (-0.104, 0.019, 0.770) at q_ref (protocols.md)
        assert xyz == pytest.approx((-base[0], -base[1], base[2]))
        assert xyz == pytest.approx((-0.104, 0.019, 0.770), abs=0.005)
    else:
        assert xyz == pytest.approx(base)
    tool = tuple(field(fields, f"tool_{a}") for a in "xyz")
    assert tool == pytest.approx(kin.tool_vector(Q_REF)[:3])  # always the controller's frame
    assert (field(fields, "safety_mode"), field(fields, "robot_mode")) == (1.0, 7.0)
    assert (field(fields, "speed_scaling"), field(fields, "digital_inputs")) == (1.0, 0.0)


# -- the cycle --------------------------------------------------------------------------------
def test_one_program_line_per_received_message(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    n = 60
    qd = (0.0, 0.05, -0.05, 0.0, 0.0, 0.0)
    results = run(driver, uc.speedj_command(qd), n)
    assert all(r is not None for r in results)
    assert driver.stats["ok"] == driver.stats["commands"] == n
    assert wait_for(lambda: server.commands == n + 1)
    speedj = lines(server)[1:]
    assert all((s.kind, s.q, s.a, s.t) == ("speedj", qd, 1.4, 0.008) for s in speedj)
    time.sleep(0.03)
    slots = [k for _, k in list(server.slots)[1:]]  # after the first message (stopj came before it)
    assert sum(slots) == n + 1 - server.slots[0][1]
    # back to back, each message is answered before the next: one line per 8 ms slot (a
    # loaded machine shifts a few lines into the next slot)
    assert slots.count(1) >= 0.6 * n, slots
    skipped = driver.stats["skipped"]
    assert slots.count(0) <= skipped + 0.2 * n + 3, (slots, skipped)


def test_movej_is_sent_once_not_per_cycle(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    goal = tuple(q + 0.03 for q in Q0)
    move = uc.movej_command(goal, t=0.2)
    fields = until(driver, lambda f: joints(f, "q") == pytest.approx(goal, abs=1e-9), move)
    assert joints(fields, "qd") == (0.0,) * 6
    assert driver.stats["ok"] >= 0.2 / 0.008 - 2
    assert [s.kind for s in lines(server)] == ["stopj", "movej"]
    (sent,) = [s for s in lines(server) if s.kind == "movej"]
    assert (sent.q, sent.a, sent.v, sent.t) == (pytest.approx(goal), 1.4, 1.05, 0.2)
    assert driver.stats["commands"] == 1
    run(driver, move, 5)
    assert driver.stats["commands"] == 1
    # another program in between: the same movej is a new move again
    run(driver, HOLD, 2)
    run(driver, move, 5)
    assert wait_for(lambda: [s.kind for s in lines(server)][-3:] == ["speedj", "speedj", "movej"])
    assert driver.stats["commands"] == 4
    # a different goal is sent at once
    run(driver, uc.movej_command(Q0, t=0.2), 2)
    assert driver.stats["commands"] == 5


def test_a_late_cycle_acts_on_the_newest_message(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    run(driver, HOLD, 3)
    commands = 1 + 3  # stopj, three speedj
    assert wait_for(lambda: server.commands == commands)
    time.sleep(0.06)  # about 7 messages arrive meanwhile
    fields = driver.exchange(uc.speedj_command((0.01, 0, 0, 0, 0, 0)))
    with server.lock:
        model_time = server.model.time
    assert model_time - field(fields, "controller_time") < 0.02  # the newest, not the oldest
    assert driver.stats["skipped"] >= 3
    assert wait_for(lambda: server.commands == commands + 1)  # one line for the late cycle
    time.sleep(0.03)
    assert server.commands == commands + 1


def test_a_stalled_stream_gets_one_stopj_and_the_arm_holds(serve, make_driver):
    """The stream stalls while the arm moves: after three stream periods without a message the
    driver sends stopj (the arm stops at stopj's deceleration instead of running on and
    protective-stopping for a missing command), then moves on once messages come again."""
    server = serve()
    driver = make_driver(server)
    driver.open()
    move = uc.speedj_command((0.3, 0, 0, 0, 0, 0))
    run(driver, move, 60)  # the arm at 0.3 rad/s (above the missing-command threshold)
    server.pause_stream(0.2)
    paused = time.monotonic()
    end = paused + 2.0  # a message sent before the pause may still be read first
    while driver.stats["stall_stops"] == 0 and time.monotonic() < end:
        fields = driver.exchange(move)  # waits out the stall
    assert fields is not None and driver.stats["stall_stops"] == 1
    assert driver.stats["late"] >= 1 and driver.stats["reconnects"] == 0
    stops = [t - paused for t, s, _ in list(server.received) if s.kind == "stopj" and t > paused]
    assert stops and stops[0] < 0.2, stops  # during the stall, not after it
    with server.lock:
        assert server.model.safety_mode == 1  # no protective stop
    run(driver, move, 5)
    assert lines(server)[-1].kind == "speedj"  # moving again


def test_no_stopj_while_the_stream_flows(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    run(driver, uc.speedj_command((0.05, 0, 0, 0, 0, 0)), 100)
    assert driver.stats["stall_stops"] == 0
    assert [s.kind for s in lines(server)].count("stopj") == 1  # the one at open


def test_an_implausible_message_is_dropped_and_counted(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    run(driver, HOLD, 2)
    server.inject_fault("nan", count=3)
    results = run(driver, HOLD, 10)
    assert all(r is not None and all(math.isfinite(v) for v in r) for r in results)
    assert driver.stats["implausible"] == 3  # messages (each of their copies was refused)
    assert driver.stats["reconnects"] == driver.stats["disconnects"] == 0
    assert server.connections["realtime"] == STREAMS


def test_a_corrupt_size_field_drops_one_message_not_the_connection(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    run(driver, HOLD, 2)
    server.inject_fault("size")  # an unknown size, mid-stream: framed at the pinned size
    results = run(driver, HOLD, 10)
    assert None not in results
    assert driver.stats["misframed"] == STREAMS and driver.stats["implausible"] == 1
    assert driver.stats["disconnects"] == driver.stats["protocol_errors"] == 0
    assert driver.stats["lost"] == 0


def test_size_fields_off_in_a_row_reconnect_and_stopj_comes_first(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    run(driver, HOLD, 2)
    server.inject_fault("size", count=urp.MAX_MISFRAMED)  # the pinned size must be wrong
    results = run(driver, uc.speedj_command((0.02, 0, 0, 0, 0, 0)), 10)
    assert results.count(None) == 1
    assert results[-1] is not None
    assert driver.stats["disconnects"] == driver.stats["reconnects"] == 1
    assert driver.stats["protocol_errors"] == 1
    assert server.connections["realtime"] == 2 * STREAMS
    second = lines(server, connection=primary(2))
    assert second[0].kind == "stopj" and second[1].kind == "speedj"


def test_the_server_closing_the_stream_reconnects(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    move = uc.movej_command(tuple(q + 0.02 for q in Q0), t=0.5)
    run(driver, move, 5)
    assert server.disconnect_clients() == STREAMS
    results = run(driver, move, 10)
    assert None in results and results[-1] is not None
    assert driver.stats["disconnects"] == driver.stats["reconnects"] == 1
    assert server.connections["realtime"] == 2 * STREAMS
    # on the new connection: stopj first, then the move again (the controller lost it)
    assert [s.kind for s in lines(server, connection=primary(2))] == ["stopj", "movej"]


def test_one_connection_closing_reconnects_them_all(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    run(driver, HOLD, 3)
    with server.lock:  # the second connection only: the stream must still be confirmed
        mirror = next(c for c in server._clients.values() if c.number == 2)
        server._drop(mirror)
    results = run(driver, HOLD, 10)
    assert None in results and results[-1] is not None
    assert driver.stats["disconnects"] == driver.stats["reconnects"] == 1
    assert server.connections["realtime"] == 2 * STREAMS
    assert lines(server, connection=primary(2))[0].kind == "stopj"


def test_the_server_gone_for_good_raises_naming_the_address(serve, make_driver):
    server = serve()
    driver = make_driver(server, retries=2, retry_delay_s=0.05)
    driver.open()
    run(driver, HOLD, 2)
    server.stop()
    gone = time.monotonic()
    address = f"tcp://127.0.0.1:{server.ports[0]}"
    with pytest.raises(DeviceError) as info:
        while time.monotonic() < gone + 5.0:  # bounded
            driver.exchange(HOLD)
    assert time.monotonic() - gone < 2.0
    assert info.value.port == driver.port == address
    assert re.search(rf"{re.escape(address)}: stream lost .*2 reconnection attempts failed "
                     r"\(last: cannot connect", str(info.value)), str(info.value)
    assert driver.stats["disconnects"] == 1 and driver.stats["reconnects"] == 0
    driver.send_safe()  # no socket: nothing to do, no exception
    driver.close()
    driver.close()


def test_no_retries_fails_at_once(serve, make_driver):
    server = serve()
    driver = make_driver(server, retries=0)
    driver.open()
    server.disconnect_clients()
    with pytest.raises(DeviceError, match="0 reconnection attempts failed"):
        for _ in range(50):
            driver.exchange(HOLD)


def test_a_silent_stream_reconnects_once_it_resumes(serve, make_driver):
    server = serve()
    driver = make_driver(server, silence_s=0.1, retries=8, retry_delay_s=0.05)
    driver.open()
    run(driver, HOLD, 2)
    server.pause_stream(0.35)
    silent = time.monotonic()
    results = [driver.exchange(HOLD) for _ in range(3)]
    assert results[0] is None and results[1:] != [None, None]
    assert time.monotonic() - silent < 3.0
    assert driver.stats["timeouts"] == 1
    assert driver.stats["disconnects"] == driver.stats["reconnects"] == 1
    attempts = server.connections["realtime"] // STREAMS - 1
    assert attempts >= 1  # (typically 2: the first attempt meets the silence too)
    # every connection, even one that met only silence, got stopj first
    for n in range(2, attempts + 2):
        assert lines(server, connection=primary(n))[0].kind == "stopj"


def test_a_stream_silent_for_good_raises_within_a_bounded_time(serve, make_driver):
    server = serve()
    driver = make_driver(server, silence_s=0.1, retries=2, retry_delay_s=0.05)
    driver.open()
    run(driver, HOLD, 2)
    server.pause_stream(60.0)
    silent = time.monotonic()
    with pytest.raises(DeviceError) as info:
        while time.monotonic() < silent + 5.0:
            driver.exchange(HOLD)
    took = time.monotonic() - silent
    assert took < 0.1 + 2 * (0.05 + 0.1) + 1.0
    message = str(info.value)
    assert f"tcp://127.0.0.1:{server.ports[0]}" in message
    assert "no message for 0.1 s" in message and "no real-time message within 0.1 s" in message
    assert server.connections["realtime"] == 3 * STREAMS
    assert [lines(server, connection=primary(n))[0].kind for n in (2, 3)] == ["stopj", "stopj"]
    server.pause_stream(0.0)


def test_only_implausible_messages_reconnect_and_say_so(serve, make_driver):
    server = serve()
    driver = make_driver(server, silence_s=0.1, retries=1, retry_delay_s=0.0)
    driver.open()
    server.inject_fault("nan", count=10_000)
    with pytest.raises(DeviceError, match=r"implausible.*q_actual\[0\] is not finite"):
        for _ in range(100):
            driver.exchange(HOLD)
    assert driver.stats["implausible"] > 5
    assert driver.stats["ok"] == 0


# -- safety modes and the protective-stop policy ---------------------------------------------
@pytest.mark.parametrize(("mode", "name"), [(7, "robot_emergency_stop"), (9, "fault")])
def test_a_fatal_safety_mode_raises_naming_the_mode(serve, make_driver, mode, name):
    server = serve()
    driver = make_driver(server)
    driver.open()
    run(driver, HOLD, 2)
    with server.lock:
        server.model.inject_safety_mode(mode, "test")
    with pytest.raises(DeviceError, match=rf"safety mode {mode} \({name}\)") as info:
        for _ in range(100):
            driver.exchange(HOLD)
    assert info.value.port == driver.port
    commands = 1 + driver.stats["commands"]  # stopj at open, the speedj lines
    driver.close()  # the loop's release: stopj
    assert wait_for(lambda: server.commands == commands + 1)
    assert lines(server)[-1].kind == "stopj"


def test_protective_stops_within_the_window_end_the_run(serve, make_driver):
    server = serve()
    policy = uc.ProtectiveStopPolicy(max_stops=2, window_s=600.0)
    driver = make_driver(server, policy)
    driver.open()
    with server.lock:
        server.model.inject_safety_mode(3, "test")
    until(driver, lambda f: field(f, "safety_mode") == 3)
    assert driver.stats["protective_stops"] == 1
    with server.lock:
        server.model.clear_fault()
    until(driver, lambda f: field(f, "safety_mode") == 1)
    with server.lock:
        server.model.inject_safety_mode(3, "again")
    with pytest.raises(DeviceError, match=r"2 protective stops within 600 s \(policy "
                                          r"max_stops=2\)"):
        for _ in range(100):
            driver.exchange(HOLD)
    assert driver.stats["protective_stops"] == 2


def test_protective_stops_outside_the_window_do_not_add_up(serve, make_driver):
    server = serve()
    driver = make_driver(server, uc.ProtectiveStopPolicy(max_stops=2, window_s=0.1))
    driver.open()
    for _ in range(2):
        with server.lock:
            server.model.inject_safety_mode(3, "test")
        until(driver, lambda f: field(f, "safety_mode") == 3)
        time.sleep(0.15)
        with server.lock:
            server.model.clear_fault()
        until(driver, lambda f: field(f, "safety_mode") == 1)
    assert driver.stats["protective_stops"] == 2


def test_unlock_through_the_dashboard_after_unlock_after_s(serve, make_driver):
    server = serve(unlock_delay_s=0.1)
    policy = uc.ProtectiveStopPolicy(unlock=True, unlock_after_s=0.25)
    driver = make_driver(server, policy)
    driver.open()
    run(driver, uc.speedj_command((0.05, 0, 0, 0, 0, 0)), 5)
    with server.lock:
        server.model.inject_safety_mode(3, "test")
    until(driver, lambda f: field(f, "safety_mode") == 3)
    seen = time.monotonic()
    until(driver, lambda f: field(f, "safety_mode") == 1)
    assert time.monotonic() - seen > 0.2
    assert driver.stats["unlock_requests"] == 1 and driver.stats["unlock_failures"] == 0
    assert server.dashboard_log == ["unlock protective stop"]
    assert server.connections["dashboard"] == 1
    assert server.model.protective_stops == 1
    # the arm takes commands again
    fields = until(driver, lambda f: field(f, "qd_0") > 0.0, uc.speedj_command((0.05,) + (0,) * 5))
    assert field(fields, "safety_mode") == 1


def test_an_unlock_the_controller_refuses_is_counted_and_retried(serve, make_driver):
    server = serve(unlock_delay_s=5.0)
    policy = uc.ProtectiveStopPolicy(unlock=True, unlock_after_s=0.05, retry_s=0.2)
    driver = make_driver(server, policy)
    driver.open()
    with server.lock:
        server.model.inject_safety_mode(3, "test")
    until(driver, lambda f: field(f, "safety_mode") == 3)
    stopped = driver.rx_time  # the policy's clock: when the stop's first message arrived
    until(driver, lambda f: driver.stats["unlock_requests"] == 2)
    # the second attempt came retry_s after the first, itself unlock_after_s after the stop
    assert driver.rx_time - stopped >= 0.05 + 0.2
    assert field(until(driver, lambda f: True), "safety_mode") == 3
    assert driver.stats["unlock_failures"] == driver.stats["unlock_requests"] == 2
    assert server.dashboard_log == ["unlock protective stop"] * driver.stats["unlock_requests"]
    assert server.model.safety_mode == 3


def test_without_unlock_the_dashboard_is_never_used(serve, make_driver):
    server = serve(unlock_delay_s=0.0)
    driver = make_driver(server, uc.ProtectiveStopPolicy(unlock=False, unlock_after_s=0.0))
    driver.open()
    with server.lock:
        server.model.inject_safety_mode(3, "test")
    until(driver, lambda f: field(f, "safety_mode") == 3)
    results = run(driver, HOLD, 30)
    assert all(field(r, "safety_mode") == 3 for r in results)
    assert driver.stats["unlock_requests"] == 0
    assert server.connections["dashboard"] == 0 and server.dashboard_log == []


def test_an_unreachable_dashboard_is_an_unlock_failure(serve, make_driver):
    server = serve(unlock_delay_s=0.0)
    policy = uc.ProtectiveStopPolicy(unlock=True, unlock_after_s=0.0)
    driver = UR5Driver("127.0.0.1", server.ports[0], free_port(), settings=SETTINGS,
                       policy=policy, silence_s=0.5)
    try:
        driver.open()
        with server.lock:
            server.model.inject_safety_mode(3, "test")
        until(driver, lambda f: field(f, "safety_mode") == 3)
        run(driver, HOLD, 3)
        assert driver.stats["unlock_requests"] == driver.stats["unlock_failures"] == 1
    finally:
        driver.close()


# -- closing ----------------------------------------------------------------------------------
def test_close_sends_stopj_and_is_idempotent(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    run(driver, uc.speedj_command((0.05, 0, 0, 0, 0, 0)), 10)
    time.sleep(0.03)  # messages pile up unread: closing must not lose the stopj
    commands = 1 + 10  # stopj at open, the speedj lines
    driver.close()
    assert wait_for(lambda: server.commands == commands + 1)
    assert lines(server)[-1].kind == "stopj"
    assert wait_for(lambda: not server._clients)
    driver.close()
    time.sleep(0.02)
    assert server.commands == commands + 1
    with pytest.raises(DeviceError, match="before open"):
        driver.exchange(HOLD)
    driver.open()  # a closed driver opens again
    assert wait_for(lambda: server.connections["realtime"] == 2 * STREAMS)


def test_send_safe_sends_stopj_and_never_raises(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.send_safe()  # before open: nothing to send to
    driver.open()
    driver.send_safe()
    assert wait_for(lambda: [s.kind for s in lines(server)] == ["stopj", "stopj"])
    server.stop()  # the socket dies under the driver
    time.sleep(0.02)
    for _ in range(5):
        driver.send_safe()
    driver.close()
    driver.send_safe()


def test_send_safe_gives_up_on_a_controller_that_does_not_read(make_driver):
    """A peer that never reads: the send buffer fills; send_safe waits at most silence_s."""
    with socket.create_server(("127.0.0.1", 0)) as listener:
        port = listener.getsockname()[1]
        driver = make_driver(None, port=port, silence_s=0.05)
        raw = socket.create_connection(("127.0.0.1", port))  # stands in for the stream
        listener.settimeout(2.0)
        peer, _ = listener.accept()
        with raw, peer:
            driver._sock = raw  # an open driver whose controller stopped reading
            raw.setblocking(False)
            start = time.monotonic()
            for _ in range(2000):  # fill both socket buffers
                driver.send_safe()
                if time.monotonic() - start > 0.5:
                    break
            assert time.monotonic() - start < 2.0
            driver._sock = None


# -- pickling ---------------------------------------------------------------------------------
def test_driver_pickles_before_open_and_after(serve, make_driver):
    server = serve()
    policy = uc.ProtectiveStopPolicy(max_stops=5, unlock=True)
    driver = make_driver(server, policy, frame="base", retries=7)
    copy = pickle.loads(pickle.dumps(driver))
    assert (copy.port, copy.dashboard_port, copy.frame, copy.retries, copy.policy) == (
        driver.port, server.ports[1], "base", 7, policy)
    assert copy._sock is None and set(copy.stats) == set(STAT_KEYS)
    driver.open()
    again = pickle.loads(pickle.dumps(driver))  # an open driver pickles as an unopened one
    assert again._sock is None
    again.open()
    assert again.exchange(HOLD) is not None
    again.close()


def test_device_make_driver_reaches_the_server(serve):
    server = serve()
    params = UR5Params(host="127.0.0.1", port=server.ports[0], dashboard_port=server.ports[1])
    device = UR5(params, name="ur5")
    device = pickle.loads(pickle.dumps(device))
    driver = device.make_driver()
    assert driver.port == device.transport == f"tcp://127.0.0.1:{server.ports[0]}"
    assert driver.dashboard_port == server.ports[1]
    try:
        driver.open()
        assert len(driver.exchange(device.filter(HOLD, None))) == len(device.packet_fields)
    finally:
        driver.close()


@pytest.mark.parametrize("streams", [1, 3])
def test_the_task_files_streams_sets_the_connections(serve, streams):
    server = serve()
    params = UR5Params(host="127.0.0.1", port=server.ports[0], dashboard_port=server.ports[1],
                       streams=streams)
    driver = UR5(params, name="ur5").make_driver()
    try:
        driver.open()
        assert sum(driver.exchange(HOLD) is not None for _ in range(5)) == 5
        assert server.connections["realtime"] == streams
        assert {n for _, _, n in server.received} == {1}
    finally:
        driver.close()


def _exchange_in_child(driver: UR5Driver, out) -> None:
    driver.open()
    try:
        fields = [driver.exchange(HOLD) for _ in range(5)]
        out.put((sum(f is not None for f in fields), driver.stats["ok"]))
    finally:
        driver.close()


def test_driver_runs_in_a_spawned_process(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    proc = ctx.Process(target=_exchange_in_child, args=(driver, out), daemon=True)
    proc.start()
    try:
        assert out.get(timeout=30.0) == (5, 5)
        proc.join(10.0)
        assert proc.exitcode == 0
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join(2.0)
        out.close()
    kinds = [s.kind for s in lines(server)]
    assert kinds == ["stopj"] + ["speedj"] * 5 + ["stopj"]


# -- filter and driver agree ------------------------------------------------------------------
def test_the_filter_never_passes_a_command_the_driver_cannot_send(serve, make_driver):
    server = serve(q0=Q_REF)
    device = UR5(UR5Params(), name="ur5")
    driver = make_driver(server)
    driver.open()
    packet = (0.0, *driver.exchange(HOLD))
    command = device.filter(uc.movej_command(Q_REF, t=-1.0), packet)
    assert command == uc.STOP  # a duration the controller would refuse never reaches it
    assert driver.exchange(command) is not None
