"""Fault injection in the UR5 protocol server (``--fault``, ``UR5Server(faults=...)``,
``inject()``) and what the real driver does with each fault.

Every fault is observed at the wire with the real :class:`UR5Driver` against a
:class:`UR5Server` in a thread: the onset in ``server.faults.events``, the injector's counters,
the driver's reaction (its counters, its DeviceError and the text of it) and the arm afterwards.
Faults are sub-second and the driver's time-outs short; every wait is bounded.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import socket
import struct
import subprocess
import sys
import time

import pytest

from taskforge.config import load_task
from taskforge.devices.faults import Fault, FaultInjector, parse_fault
from taskforge.devices.ur import commands as uc
from taskforge.devices.ur import protocol as urp
from taskforge.devices.ur.device import (
    PACKET_FIELDS,
    Q_REF,
    UR5,
    UR5Params,
    packet_from_state,
)
from taskforge.devices.ur.driver import STAT_KEYS, UR5Driver
from taskforge.devices.ur.server import (
    DEVICE_FAULTS,
    PROG,
    UR5Server,
    main,
    moving_arm_stream,
    serve_subprocess,
)
from taskforge.devices.ur.stream import StreamCheck, StreamReceiver
from taskforge.env import TimedEnv
from taskforge.errors import DeviceError, ProtocolError, ResetFailed
from taskforge.resets import steps

IDX = {f.name: i for i, f in enumerate(PACKET_FIELDS)}
SETTINGS = UR5(UR5Params(), name="ur5").script_settings()
HOLD = uc.HOLD
Q0 = (1.5, -2.0, 1.4, -0.7, 1.6, 1.0)
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
PERIOD = 0.008


def fault(spec: str) -> Fault:
    return parse_fault(spec, DEVICE_FAULTS)


def value(fields, name: str) -> float:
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


STREAMS = 2  # the driver's default: connections per attempt, the first carries the lines


def primary(attempt: int, streams: int = STREAMS) -> int:
    """The server's number of the line-carrying connection of connection attempt ``attempt``."""
    return (attempt - 1) * streams + 1


def kinds(server: UR5Server, connection: int | None = None) -> list[str]:
    return [s.kind for _, s, n in list(server.received) if connection in (None, n)]


@pytest.fixture
def serve():
    servers: list[UR5Server] = []

    def start(*specs: str, **kwargs) -> UR5Server:
        kwargs.setdefault("q0", Q0)
        server = UR5Server(faults=[fault(s) for s in specs], **kwargs)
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

    def make(server: UR5Server, **kwargs) -> UR5Driver:
        kwargs.setdefault("silence_s", 0.5)
        kwargs.setdefault("retries", 3)
        kwargs.setdefault("retry_delay_s", 0.05)
        kwargs.setdefault("connect_timeout_s", 1.0)
        policy = kwargs.pop("policy", uc.ProtectiveStopPolicy())
        driver = UR5Driver("127.0.0.1", server.ports[0], server.ports[1], settings=SETTINGS,
                           policy=policy, **kwargs)
        drivers.append(driver)
        return driver

    try:
        yield make
    finally:
        for driver in drivers:
            driver.close()


def run_until_error(driver: UR5Driver, command=HOLD, timeout: float = 3.0) -> DeviceError:
    """Exchange until the driver raises (bounded); the DeviceError."""
    end = time.monotonic() + timeout
    with pytest.raises(DeviceError) as info:
        while time.monotonic() < end:
            driver.exchange(command)
    return info.value


# -- the grammar: constructor, inject(), CLI --------------------------------------------------
def test_device_faults_are_the_three_safety_modes():
    assert set(DEVICE_FAULTS) == {"protective_stop", "fault", "emergency_stop"}
    assert all(isinstance(v, str) and v for v in DEVICE_FAULTS.values())
    assert "PROTECTIVE_STOP" in DEVICE_FAULTS["protective_stop"]
    assert "FAULT" in DEVICE_FAULTS["fault"]
    assert "ROBOT_EMERGENCY_STOP" in DEVICE_FAULTS["emergency_stop"]


def test_the_constructor_takes_faults_and_always_has_an_injector():
    plain = UR5Server()
    assert isinstance(plain.faults, FaultInjector) and plain.faults.faults == ()
    specs = ["corrupt=0.01@2", "drop=0.05", "delay=0.2/1@2", "disconnect@3", "silent@4",
             "protective_stop@1", "fault@5", "emergency_stop@6"]
    server = UR5Server(faults=[fault(s) for s in specs], seed=7)
    assert [str(f) for f in server.faults.faults] == specs
    assert server.faults.seed == 7 and not server.faults.armed
    with pytest.raises(ValueError, match="unknown fault 'overheat'"):
        UR5Server(faults=[Fault("overheat")])
    with pytest.raises(ValueError, match="unknown fault 'overheat'"):
        parse_fault("overheat@1", DEVICE_FAULTS)


@pytest.mark.parametrize(
    ("spec", "message"),
    [("bogus@1", "unknown fault 'bogus'"), ("corrupt", "expected corrupt=RATE"),
     ("drop=2", "probability"), ("fault=1", "takes no value"), ("silent@x", "a number")],
)
def test_cli_bad_fault_spec_exits_2_with_one_line(spec, message, capsys):
    assert main(["--fault", spec]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"{PROG}: error: argument --fault: ")
    assert message in err


def test_cli_bad_fault_spec_in_a_subprocess_has_no_traceback():
    bad = subprocess.run([sys.executable, "-m", "taskforge.devices.ur.server", "--fault",
                          "overheat@1"], capture_output=True, text=True, timeout=60, env=ENV)
    assert bad.returncode == 2 and bad.stdout == ""
    (line,) = bad.stderr.strip().splitlines()
    assert line.startswith(f"{PROG}: error: argument --fault: unknown fault 'overheat'")
    assert "protective_stop" in line  # the known kinds are listed
    helped = subprocess.run([sys.executable, "-m", "taskforge.devices.ur.server", "--help"],
                            capture_output=True, text=True, timeout=60, env=ENV)
    assert "--fault SPEC" in helped.stdout and "emergency_stop" in helped.stdout


def test_cli_faults_act_and_the_stats_file_has_them(tmp_path):
    stats = tmp_path / "stats.json"
    args = ["--fault", "drop=0.2", "--fault", "emergency_stop@0.2", "--seed", "3",
            "--stats", str(stats)]
    with serve_subprocess(args) as ((port, dash), _proc):
        driver = UR5Driver("127.0.0.1", port, dash, settings=SETTINGS,
                           policy=uc.ProtectiveStopPolicy(), silence_s=0.5)
        try:
            driver.open()
            error = run_until_error(driver)
        finally:
            driver.close()
    assert "safety mode 7 (robot_emergency_stop)" in str(error)
    data = json.loads(stats.read_text())
    f = data["faults"]
    assert f["faults"] == ["drop=0.2", "emergency_stop@0.2"]
    assert f["emergency_stop"] == 1 and f["dropped_messages"] > 0
    onsets = dict((k, t) for k, t in f["onsets"])
    assert onsets["emergency_stop"] == pytest.approx(0.2, abs=1e-6)
    assert onsets["drop"] == 0.0
    assert data["safety_mode"] == 7


def test_faults_wait_for_the_first_realtime_connection(serve, make_driver):
    server = serve("emergency_stop")
    time.sleep(0.05)
    dash = socket.create_connection(("127.0.0.1", server.ports[1]), timeout=2.0)
    try:
        time.sleep(0.05)
        assert not server.faults.armed  # a dashboard client does not start the fault clock
        assert server.model.safety_mode == 1
    finally:
        dash.close()
    driver = make_driver(server)
    before = time.monotonic()
    driver.open()
    assert server.faults.armed
    assert wait_for(lambda: server.model.safety_mode == 7)
    assert before <= server.faults.onset("emergency_stop") <= time.monotonic()


def test_stats_have_the_fault_counters(serve):
    server = serve("drop=0.5")
    s = server.stats()
    assert s["faults"]["faults"] == ["drop=0.5"] and s["faults"]["dropped_messages"] == 0
    assert s["faults"]["onsets"] == []


# -- link faults at the wire, with the real driver ----------------------------------------------
def test_corrupt_bytes_are_rejected_counted_and_never_passed_on(serve, make_driver):
    """Two connections (the default): a message is passed on only when both copies agree, so
    every packet passed on is exactly the controller's."""
    server = serve("corrupt=0.002", seed=5)
    driver = make_driver(server, retries=20, retry_delay_s=0.01)
    driver.open()
    results = [driver.exchange(HOLD) for _ in range(150)]  # the arm at rest: every value known
    counts = server.faults.counts
    assert counts["corrupted_messages"] > 50 and server.faults.onset("corrupt") is not None
    assert driver.stats["implausible"] > 10, driver.stats
    assert driver.stats["mismatched"] > 0  # found by the copies
    good = [r for r in results if r is not None]
    assert len(good) > 50
    truth = packet_from_state(urp.decode_message(urp.encode_message(server._state())), "study")
    for r in good:  # exactly the truth (but the controller time), with the arm at rest
        assert r[:-1] == truth[:-1]
    assert driver.stats["lost"] == 0  # refused messages are not lost ones
    assert driver.stats["reconnects"] == driver.stats["disconnects"]
    for n in range(2, server.connections["realtime"] // STREAMS + 1):
        assert kinds(server, primary(n))[:1] == ["stopj"]


def test_with_one_connection_corrupt_bytes_pass_only_within_the_bounds(serve, make_driver):
    server = serve("corrupt=0.002", seed=5)
    driver = make_driver(server, retries=20, retry_delay_s=0.01, streams=1)
    driver.open()
    results = [driver.exchange(HOLD) for _ in range(150)]  # the arm at rest: every value known
    counts = server.faults.counts
    assert counts["corrupted_messages"] > 50 and server.faults.onset("corrupt") is not None
    rejected = driver.stats["implausible"]
    assert rejected > 10, driver.stats
    assert driver.stats["inconsistent"] > 0  # found by the stream's consistency, not only NaNs
    good = [r for r in results if r is not None]
    assert len(good) > 100
    for r in good:  # within ConsistencyBounds of the truth, never a wrong mode
        assert max(abs(a - b) for a, b in zip(joints(r, "q"), Q0)) <= 2e-3
        assert max(abs(a - b) for a, b in zip(joints(r, "qt"), Q0)) <= 5e-4
        assert max(map(abs, joints(r, "qd") + joints(r, "qdt"))) <= 1e-6
        assert (value(r, "safety_mode"), value(r, "robot_mode")) == (1.0, 7.0)
        assert (value(r, "speed_scaling"), value(r, "digital_inputs")) == (1.0, 0.0)
    assert driver.stats["lost"] == 0  # refused messages are not lost ones
    assert driver.stats["reconnects"] == driver.stats["disconnects"]
    for n in range(2, server.connections["realtime"] + 1):
        assert kinds(server, n)[:1] == ["stopj"]


def test_dropped_messages_are_counted_as_lost_and_the_cycle_goes_on(serve, make_driver):
    server = serve("drop=0.3", seed=2)
    driver = make_driver(server)
    driver.open()
    results = [driver.exchange(HOLD) for _ in range(80)]
    assert None not in results
    dropped = server.faults.counts["dropped_messages"]
    assert dropped > 10 and server.faults.onset("drop") is not None
    assert 0.5 * dropped <= driver.stats["lost"] <= dropped, (driver.stats, dropped)
    assert driver.stats["reconnects"] == driver.stats["disconnects"] == 0
    assert driver.stats["implausible"] == 0
    times = [value(r, "controller_time") for r in results]
    assert all(b > a for a, b in itertools.pairwise(times))


def test_a_delay_burst_is_late_not_lost(serve, make_driver):
    server = serve("delay=0.15@0.1")
    driver = make_driver(server, silence_s=0.5)
    driver.open()
    longest, end = 0.0, time.monotonic() + 0.5
    while time.monotonic() < end:
        t = time.monotonic()
        assert driver.exchange(HOLD) is not None
        longest = max(longest, time.monotonic() - t)
    onset = server.faults.onset("delay")
    assert onset is not None
    held = server.faults.counts["delayed_messages"]
    assert 0.1 / PERIOD <= held <= 0.2 / PERIOD + 2
    assert longest >= 0.1  # the cycle waited for the stalled link ...
    assert driver.stats["late"] >= 1 and driver.stats["skipped"] >= held - 3  # ... then caught up
    assert driver.stats["lost"] == 0 and driver.stats["reconnects"] == 0


def test_a_delay_beyond_the_silence_bound_reconnects(serve, make_driver):
    server = serve("delay=0.4@0.1")
    driver = make_driver(server, silence_s=0.1, retries=10, retry_delay_s=0.05)
    driver.open()
    end = time.monotonic() + 1.2
    results = []
    while time.monotonic() < end:
        results.append(driver.exchange(HOLD))
    assert None in results and results[-1] is not None
    assert driver.stats["timeouts"] == 1
    assert driver.stats["disconnects"] == driver.stats["reconnects"] == 1
    last = server.connections["realtime"] // STREAMS
    assert kinds(server, primary(last))[0] == "stopj"


def test_a_disconnect_reconnects_with_stopj_first(serve, make_driver):
    server = serve("disconnect@0.1")
    driver = make_driver(server)
    driver.open()
    move = uc.speedj_command((0.02, 0, 0, 0, 0, 0))
    end = time.monotonic() + 0.4
    while time.monotonic() < end:
        driver.exchange(move)
    assert server.faults.counts["disconnect"] == 1
    assert driver.stats["disconnects"] == driver.stats["reconnects"] == 1
    assert server.connections["realtime"] == 2 * STREAMS
    assert kinds(server, primary(2))[:2] == ["stopj", "speedj"]


def test_a_disconnect_without_retries_raises_naming_the_port(serve, make_driver):
    server = serve("disconnect@0.1")
    driver = make_driver(server, retries=0)
    driver.open()
    error = run_until_error(driver, uc.speedj_command((0.02, 0, 0, 0, 0, 0)))
    onset = server.faults.onset("disconnect")
    assert time.monotonic() - onset < 0.5
    assert error.port == driver.port == f"tcp://127.0.0.1:{server.ports[0]}"
    assert re.search(r"stream lost \(.*closed the stream.*\); 0 reconnection attempts failed",
                     str(error)), str(error)


def test_silence_raises_naming_the_port_and_commands_are_still_seen(serve, make_driver):
    server = serve("silent@0.15")
    driver = make_driver(server, silence_s=0.1, retries=2, retry_delay_s=0.05)
    driver.open()
    error = run_until_error(driver, uc.speedj_command((0.05, 0, 0, 0, 0, 0)))
    detected = time.monotonic()
    onset = server.faults.onset("silent")
    assert onset is not None and server.faults.silent
    assert detected - onset < 0.1 + 2 * (0.05 + 0.1) + 0.5  # silence, then two attempts
    text = str(error)
    assert text.startswith(f"device on tcp://127.0.0.1:{server.ports[0]}: stream lost")
    assert "no message for 0.1 s" in text and "no real-time message within 0.1 s" in text
    with pytest.raises(DeviceError, match="no real-time message within"):
        driver.rescue()  # the runtime's rescue: open (stopj first), send_safe, close
    # nothing more was written, but every line was received, executed and time-stamped
    def stops() -> int:
        return [s.kind for t, s, _ in list(server.received) if t > onset].count("stopj")

    assert wait_for(lambda: stops() >= 3)  # one per reconnection attempt (2), the rescue
    assert wait_for(lambda: server.model.still())  # the arm is safe


# -- device faults ------------------------------------------------------------------------------
@pytest.mark.parametrize(("spec", "mode", "name"),
                         [("fault@0.1", 9, "fault"),
                          ("emergency_stop@0.1", 7, "robot_emergency_stop")])
def test_a_fatal_safety_mode_is_a_device_error_naming_it(serve, make_driver, spec, mode, name):
    server = serve(spec)
    driver = make_driver(server)
    driver.open()
    error = run_until_error(driver, uc.speedj_command((0.1, 0, 0, 0, 0, 0)))
    detected = time.monotonic()
    onset = server.faults.onset(spec.split("@")[0])
    assert detected - onset < 0.1  # one stream period, plus one to confirm the change
    assert error.port == driver.port
    assert f"safety mode {mode} ({name}): the arm stopped and the run ends" in str(error)
    commands = server.commands
    driver.close()
    assert wait_for(lambda: server.commands == commands + 1)
    assert kinds(server)[-1] == "stopj"
    assert server.model.safety_mode == mode  # fatal: it stays until a restart
    assert wait_for(lambda: server.model.still())  # braked at once
    assert server.stats()["faults"][spec.split("@")[0]] == 1


def test_a_protective_stop_is_counted_and_the_arm_stops(serve, make_driver):
    server = serve("protective_stop@0.1")
    driver = make_driver(server)  # policy: 3 stops end the run, no automatic unlock
    driver.open()
    move = uc.speedj_command((0.1, 0, 0, 0, 0, 0))
    end = time.monotonic() + 0.6
    seen = []
    while time.monotonic() < end:
        r = driver.exchange(move)
        seen.append(value(r, "safety_mode"))
    assert seen[0] == 1.0 and seen[-1] == 3.0 and 2.0 not in seen
    assert driver.stats["protective_stops"] == 1
    assert server.model.protective_stops == 1
    assert server.model.ignored_commands > 0  # the speedj lines are refused ...
    assert wait_for(lambda: server.model.still())  # ... and the arm came to rest
    # a task that ends its episode on safety_mode above 2 (ur_reacher_*.yaml) sees it here


def test_a_protective_stop_beyond_the_policy_ends_the_run(serve, make_driver):
    server = serve("protective_stop@0.1")
    driver = make_driver(server, policy=uc.ProtectiveStopPolicy(max_stops=1))
    driver.open()
    error = run_until_error(driver)
    assert "1 protective stops within 600 s (policy max_stops=1)" in str(error)
    assert error.port == driver.port


def test_inject_at_run_time_counts_from_the_call(serve, make_driver):
    server = serve()
    driver = make_driver(server)
    driver.open()
    for _ in range(5):
        driver.exchange(HOLD)
    called = time.monotonic()
    server.inject(fault("emergency_stop@0.1"))
    error = run_until_error(driver)
    assert server.faults.onset("emergency_stop") == pytest.approx(called + 0.1, abs=0.01)
    assert "robot_emergency_stop" in str(error)
    server.inject(fault("drop=0.5"))
    assert [str(f) for f in server.faults.faults][1].startswith("drop=0.5@")


def test_the_old_hooks_still_work_beside_the_new_faults(serve, make_driver):
    server = serve("drop=0.1", seed=1)
    driver = make_driver(server)
    driver.open()
    server.inject_fault("nan", count=2)
    results = [driver.exchange(HOLD) for _ in range(20)]
    assert all(r is not None for r in results)
    assert driver.stats["implausible"] == 2
    assert server.disconnect_clients() == STREAMS


# -- detection, measured offline on a recorded stream -------------------------------------------
def _clean_stream(n: int) -> list[bytes]:
    """``n`` messages of a moving arm: speedj, movej, servoj and stopj phases."""
    return moving_arm_stream(n, Q0, period=PERIOD)


def _through_the_driver_checks(stream: list[bytes], rate: float, seed: int) -> dict:
    """Garble ``stream`` and pass it through the driver's receiver on one connection
    (``StreamReceiver(1)``, as ``UR5Driver`` with ``streams=1``: a framing error is a new
    connection, whose first message is the reference, not data); how far each accepted message
    is from the truth."""
    injector = FaultInjector([Fault("corrupt", rate=rate)], seed=seed) if rate else None
    if injector:
        injector.arm(0.0)
    rx = StreamReceiver(1)
    out = {"corrupted": 0, "framing": 0, "dropped": 0, "accepted": 0, "accepted_corrupt": 0}
    worst: dict[str, float] = {}
    first = True
    for raw in stream:
        data = injector.garble(raw, 1.0) if injector else raw
        out["corrupted"] += data != raw
        try:
            states = rx.feed(0, data)
        except ProtocolError:
            out["framing"] += 1
            rx.reset()
            first = True
            continue
        for s in states:
            if first:
                first = False
                continue
            out["accepted"] += 1
            truth = packet_from_state(urp.decode_message(raw), "study")
            got = packet_from_state(s, "study")
            if got != truth:
                out["accepted_corrupt"] += 1
            for f, a, b in zip(PACKET_FIELDS, got, truth):
                split = f.name[-1].isdigit() or f.name.startswith(("flange_", "tool_"))
                group = f.name.rsplit("_", 1)[0] if split else f.name
                worst[group] = max(worst.get(group, 0.0), abs(a - b))
    out["dropped"] = rx.stats["implausible"]
    out["worst"] = worst
    return out


def test_a_clean_stream_passes_the_checks_untouched():
    r = _through_the_driver_checks(_clean_stream(1200), 0.0, 0)
    assert r["dropped"] == r["framing"] == r["accepted_corrupt"] == 0
    assert r["accepted"] == 1199


@pytest.mark.parametrize("rate", [1e-4, 1e-3])
def test_detection_bounds_what_a_corrupt_message_can_pass_on(rate):
    """No checksum on the real-time stream: what passes is bounded by ConsistencyBounds, and
    no mode, input or scaling value is ever wrong. Figures printed with ``-s``."""
    r = _through_the_driver_checks(_clean_stream(1500), rate, seed=11)
    w = r["worst"]
    print(f"\ncorrupt={rate:g}: {r['corrupted']} of 1500 messages corrupted, "
          f"{r['framing']} framing errors (reconnect), {r['dropped']} dropped, "
          f"{r['accepted']} accepted of which {r['accepted_corrupt']} differ from the truth; "
          f"worst |error|: " + ", ".join(f"{k} {v:.2g}" for k, v in w.items()))
    assert r["corrupted"] > 100 and r["dropped"] > 0
    assert w["q"] <= 3e-3 and w["qt"] <= 1e-3 and w["flange"] <= 5e-3 and w["tool"] <= 5e-3
    # speed jumps of servoj, and steps of several periods (accel_rad_s2), loosen the speed bound
    assert w["qd"] <= 0.25 and w["qdt"] <= 0.1
    for name in ("safety_mode", "robot_mode", "speed_scaling", "digital_inputs"):
        assert w[name] == 0.0, name
    assert w["controller_time"] <= 0.02 * PERIOD


def test_a_single_flip_between_two_valid_modes_needs_confirmation():
    """3.0 and 2.0 (protective stop, reduced) differ in one bit: a lone message with another
    mode is held and, unconfirmed, dropped; a real change passes one period later."""
    stream = [urp.decode_message(m) for m in _clean_stream(6)]
    check = StreamCheck()
    assert check.accept(stream[0]) is None and check.accept(stream[1]) is None
    flipped = urp.decode_message(_flip_safety_mode(urp.encode_message(stream[2]), 3))
    assert "waiting for the next message" in check.accept(flipped)
    assert check.accept(stream[3]) is None and check.inconsistent == 1
    changed = [urp.decode_message(_flip_safety_mode(urp.encode_message(s), 3))
               for s in stream[4:6]]
    assert check.accept(changed[0]) is not None
    assert check.accept(changed[1]) is None and check.inconsistent == 1


def _flip_safety_mode(msg: bytes, mode: int) -> bytes:
    buf = bytearray(msg)
    struct.pack_into(">d", buf, 812, float(mode))
    return bytes(buf)


def test_the_driver_stat_keys_include_the_fault_counters():
    assert {"inconsistent", "lost", "late"} <= set(STAT_KEYS)


# -- the env on the wall clock ------------------------------------------------------------------
FAST = ["task.timing.episode=0.4", "task.reset.1.duration_s=0.1", "task.reset.2.duration_s=0.5"]


def test_the_wall_clock_env_stops_on_a_fatal_fault_and_the_arm_gets_stopj():
    """UR-Reacher-2 with its device loop in its own process: the fatal mode ends the run with
    the DeviceError naming it, and the loop's stopj reaches the controller at once."""
    server = UR5Server(q0=Q_REF, faults=[fault("fault@0.8")])
    server.start()
    env = None
    try:
        task = load_task("ur_reacher_2", [
            "task.devices.ur5.host=127.0.0.1", f"task.devices.ur5.port={server.ports[0]}",
            f"task.devices.ur5.dashboard_port={server.ports[1]}", *FAST])
        env = TimedEnv(task, clock="wall")
        with pytest.raises(DeviceError) as info:
            env.reset(seed=0)
            for _ in range(100):  # 4 s at most; the fault comes after about 0.8 s
                if any(env.step([0.3, -0.3])[2:4]):
                    env.reset()
        telemetry = env.runtime.telemetry()["ur5"]
    finally:
        if env is not None:
            env.close()
        server.stop()
    assert f"tcp://127.0.0.1:{server.ports[0]}" in str(info.value)
    assert "safety mode 9 (fault): the arm stopped and the run ends" in str(info.value)
    onset = server.faults.onset("fault")
    stops = [t for t, s, _ in list(server.received) if s.kind == "stopj" and t > onset]
    assert stops and stops[0] - onset < 0.1, stops[:3]
    assert telemetry["inconsistent"] == 0 and telemetry["lost"] == 0  # mirrored counters
    assert server.model.still()


def test_a_protective_stop_during_the_reset_move_is_named(monkeypatch):
    env = TimedEnv(load_task("ur_reacher_2", []), clock="sim")
    try:
        env.reset(seed=0)
        for _ in range(20):
            env.step([1.0, -1.0])  # away from the reset pose
        move = steps.MoveJoints.run

        def stopped_then_move(self, ctx):
            ctx.runtime._sims[0].model.inject_safety_mode(3, "collision")
            return move(self, ctx)

        monkeypatch.setattr(steps.MoveJoints, "run", stopped_then_move)
        with pytest.raises(ResetFailed) as info:
            env.reset()
    finally:
        env.close()
    assert re.search(r"protective.stop|safety.mode", str(info.value)), str(info.value)
