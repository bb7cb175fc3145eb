"""Review of the fault-injection work (issue 7): the shared grammar and injector, its use in the
three protocol servers, the drivers' detection paths and the run loop's handling of a device
error.

Strict xfail tests demonstrate the bugs found (each reason says what goes wrong); the plain
tests pin edge cases that were checked and hold. Everything here is bounded to a few seconds.
"""

from __future__ import annotations

import contextlib
import os
import select
import threading
import time
import tty

import pytest

from taskforge.devices.faults import Fault, FaultInjector, parse_fault

# -- helpers --------------------------------------------------------------------------------------


def _read_for(fd: int, seconds: float) -> bytes:
    out, end = b"", time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        ready, _, _ = select.select([fd], [], [], left)
        if ready:
            try:
                chunk = os.read(fd, 4096)
            except OSError:
                break
            if not chunk:
                break
            out += chunk
    return out


@contextlib.contextmanager
def _raw_pty(path: str):
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    try:
        tty.setraw(fd)
        yield fd
    finally:
        os.close(fd)


# -- the grammar and the injector: edge cases that hold -------------------------------------------


@pytest.mark.parametrize("text", ["corrupt=0.01", "corrupt=0.01@2", "drop=0.5@0.25",
                                  "delay=0.2/1@2", "delay=0.3@2", "disconnect@3", "silent",
                                  "overheat@1.5"])
def test_every_fault_round_trips_through_its_text(text):
    devices = {"overheat": "x"}
    fault = parse_fault(text, devices)
    assert parse_fault(str(fault), devices) == fault


@pytest.mark.parametrize("text", ["corrupt=0", "corrupt=nan", "corrupt=1.5", "drop", "delay@2",
                                  "delay=0.2/0.2", "delay=0.2/0.1", "delay=inf", "silent@-1",
                                  "silent@inf", "silent=1", "silent@1@2", "bogus@1", "=0.1"])
def test_malformed_faults_are_value_errors(text):
    with pytest.raises(ValueError):
        parse_fault(text)


def test_delay_bursts_repeat_end_and_record_one_onset():
    inj = FaultInjector([Fault("delay", 2.0, length_s=0.2, every_s=1.0)])
    inj.arm(100.0)
    assert inj.hold_until(101.99) is None  # before the start
    assert inj.hold_until(102.05) == pytest.approx(102.2)  # first burst
    assert inj.hold_until(102.5) is None  # between bursts
    assert inj.hold_until(103.1) == pytest.approx(103.2)  # second burst
    assert inj.hold_until(105.199) == pytest.approx(105.2)
    assert inj.hold_until(105.2) is None  # a burst ends at its length
    assert [k for _, k in inj.events] == ["delay"]
    assert inj.onset("delay") == pytest.approx(102.0)


def test_a_single_delay_burst_ends():
    inj = FaultInjector([Fault("delay", 1.0, length_s=0.3)])
    inj.arm(0.0)
    assert inj.hold_until(1.1) == pytest.approx(1.3)
    assert all(inj.hold_until(t) is None for t in (1.3, 2.0, 50.0))


def test_one_shot_faults_fire_once_each_under_concurrent_callers():
    inj = FaultInjector(device_faults={"overheat": "x"})
    inj.arm()
    fired: list[str] = []
    lock = threading.Lock()
    stop = threading.Event()

    def poll():
        while not stop.is_set():
            got = inj.due()
            with lock:
                fired.extend(got)

    threads = [threading.Thread(target=poll) for _ in range(3)]
    for t in threads:
        t.start()
    for _ in range(300):
        inj.add(Fault("overheat"))
    time.sleep(0.05)
    stop.set()
    for t in threads:
        t.join(2.0)
    fired.extend(inj.due())
    assert len(fired) == 300 and inj.counts["overheat"] == 300
    assert len(inj.events) == 300


def test_inject_before_first_contact_does_not_start_the_constructor_faults_clock():
    inj = FaultInjector([Fault("silent", 1.0)], device_faults={"overheat": "x"})
    inj.add(Fault("overheat", 10.0), now=100.0)  # e.g. DxlServer.inject() before the driver
    assert inj.due(101.5) == []  # no client yet: nothing may have fired
    inj.arm(200.0)  # the first request: the constructor's clock starts only now
    assert inj.due(200.5) == ["overheat"]  # its time (110) came before any client: now
    assert inj.due(201.5) == ["silent"]


# -- servers --------------------------------------------------------------------------------------


def test_dxl_silent_at_zero_answers_not_even_the_first_request():
    from taskforge.devices.dxl import protocol as p1
    from taskforge.devices.dxl.server import DxlServer

    with DxlServer(faults=[Fault("silent")]) as server, _raw_pty(server.path) as fd:
        os.write(fd, p1.encode_read(1, 0, 74))
        assert _read_for(fd, 0.2) == b""
        assert server.requests == 1


def test_dxl_disconnect_ends_the_thread_and_stop_closes_every_fd():
    from taskforge.devices.dxl import protocol as p1
    from taskforge.devices.dxl.server import DxlServer

    server = DxlServer(faults=[Fault("disconnect")])
    server.start()
    try:
        thread = server._thread
        fds = list(server._fds)
        with _raw_pty(server.path) as fd:
            os.write(fd, p1.encode_read(1, 0, 74))
            thread.join(2.0)
            assert not thread.is_alive() and server.disconnected
    finally:
        server.stop()
    for fd in fds[1:]:
        with pytest.raises(OSError):
            os.fstat(fd)


def test_create2_silent_at_zero_answers_not_even_the_first_request():
    from taskforge.devices.create2 import protocol as oi
    from taskforge.devices.create2.server import Create2Server

    with Create2Server(faults=[Fault("silent")]) as server, _raw_pty(server.path) as fd:
        os.write(fd, oi.start() + oi.sensors(7))
        assert _read_for(fd, 0.2) == b""


def test_create2_cli_exits_after_a_disconnect_fault():
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "taskforge.devices.create2.server", "--fault", "disconnect@0.1",
         "--duration", "5"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        path = proc.stdout.readline().decode().strip()
        with _raw_pty(path) as fd:
            os.write(fd, bytes([128]))  # Start: the first byte arms the faults
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(1.5)
        assert proc.poll() == 0
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(5)
        proc.stdout.close()


# -- drivers --------------------------------------------------------------------------------------


def test_create2_wheels_are_stopped_soon_after_the_stream_goes_bad():
    from taskforge.devices.create2 import protocol as oi
    from taskforge.devices.create2.driver import Create2Driver
    from taskforge.devices.create2.server import Create2Server
    from taskforge.errors import DeviceError

    with Create2Server(faults=[Fault("corrupt", 0.3, rate=1.0)]) as server:
        driver = Create2Driver(server.path, wake=False, boot_wait_s=0.0)
        driver.open()
        try:
            with pytest.raises(DeviceError, match="stream went bad"):
                for _ in range(200):
                    driver.exchange((0.0, 200.0, 200.0))
            failed_at = time.monotonic()
        finally:
            driver._serial.close()  # no close(): its own safe command must not count here
            driver._serial = None
        onset = server.faults.onset("corrupt")
        assert onset is not None
        with server.lock:
            stops = [t for t, c in server.commands
                     if c[0] == oi.DRIVE_DIRECT and c[1] == (0, 0) and t >= onset]
    assert stops and stops[0] - onset < 0.3 < failed_at - onset


def _ur_state(t, scaling=1.0, safety=1):
    from taskforge.devices.ur import kinematics as kin
    from taskforge.devices.ur import protocol as urp
    from taskforge.devices.ur.device import Q_REF

    return urp.make_state(1060, time=t, q_actual=tuple(Q_REF), q_target=tuple(Q_REF),
                          tool_vector=kin.tool_vector(Q_REF), speed_scaling=scaling,
                          safety_mode=safety)


def test_ur_stream_check_confirms_a_mode_change_on_the_next_message_even_after_a_loss():
    from taskforge.devices.ur.stream import StreamCheck

    check = StreamCheck()
    assert all(check.accept(_ur_state(100 + k * 0.008)) is None for k in range(3))
    assert check.accept(_ur_state(100.024, safety=3)) is not None  # held
    # the next one was dropped on the wire: the one after confirms the change
    assert check.accept(_ur_state(100.040, safety=3)) is None
    assert check.inconsistent == 0


def test_ur_stream_check_counts_a_message_lost_after_a_held_change():
    from taskforge.devices.ur.stream import StreamCheck

    check = StreamCheck()
    assert all(check.accept(_ur_state(100 + k * 0.008)) is None for k in range(3))
    assert check.accept(_ur_state(100.024, safety=3)) is not None  # held
    assert check.accept(_ur_state(100.040, safety=3)) is None  # 100.032 was lost
    assert check.lost == 1


def test_ur_stream_check_refuses_a_single_flipped_mode():
    from taskforge.devices.ur.stream import StreamCheck

    check = StreamCheck()
    assert all(check.accept(_ur_state(100 + k * 0.008)) is None for k in range(3))
    assert check.accept(_ur_state(100.024, safety=3)) is not None
    assert check.accept(_ur_state(100.032)) is None  # back to normal: the 3 was a flip
    assert check.inconsistent == 1


def test_ur_stream_check_passes_a_protective_stop_during_a_speed_scaling_ramp():
    from taskforge.devices.ur.stream import StreamCheck

    check = StreamCheck()
    assert all(check.accept(_ur_state(100 + k * 0.008)) is None for k in range(3))
    results = [check.accept(_ur_state(100 + k * 0.008, scaling=1.0 - 0.1 * (k - 2), safety=3))
               for k in range(3, 11)]
    assert any(r is None for r in results[:3])  # within three stream periods


def test_ur_stopj_goes_out_at_once_when_the_stream_cannot_be_framed():
    """A corrupt size field: stopj on the old connection before the reconnection's retry
    delay (it came 0.51 s late, on the new connection, before 771b5e4)."""
    from taskforge.devices.ur import commands as uc
    from taskforge.devices.ur.driver import UR5Driver
    from taskforge.devices.ur.server import UR5Server

    with UR5Server() as server:
        port, dash = server.ports
        driver = UR5Driver("127.0.0.1", port, dash, settings=uc.ScriptSettings(),
                           policy=uc.ProtectiveStopPolicy(), silence_s=0.25, retry_delay_s=0.5)
        driver.open()
        try:
            for _ in range(5):
                driver.exchange(uc.HOLD)
            t0 = time.monotonic()
            server.inject_fault("size", count=3)  # three in a row: the stream cannot be framed
            for _ in range(10):
                driver.exchange(uc.HOLD)
                if driver.stats["protocol_errors"]:
                    break
            assert driver.stats["protocol_errors"] == 1
            with server.lock:
                stops = [t - t0 for t, script, _ in server.received
                         if t >= t0 and script.kind == "stopj"]
        finally:
            driver.close()
    assert stops and stops[0] < 0.1


# -- faults from the task file ---------------------------------------------------------------------


def test_a_bad_fault_in_the_task_file_names_its_key_path():
    from taskforge.devices.base import check_fault_specs
    from taskforge.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        check_fault_specs(["silent@1", "delay=0.2/0.1"], {}, "task.devices.dxl.sim.faults")
    assert err.value.path == "task.devices.dxl.sim.faults[1]"


def test_faults_on_a_real_transport_are_refused():
    from taskforge.config import load_config
    from taskforge.errors import ConfigError
    from taskforge.run import prepare

    with pytest.raises(ConfigError):
        prepare(load_config(["task=dxl_reacher", "agent=pid", "clock=wall",
                             "task.devices.dxl.transport=serial:///dev/ttyUSB0",
                             'task.devices.dxl.sim.faults=["silent@1"]']))


def test_a_bad_fault_on_the_command_line_is_one_line_and_exit_2(capsys):
    from taskforge.devices.dxl.server import main

    assert main(["--fault", "overheat@-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "start time" in err[0]


# -- the run loop ----------------------------------------------------------------------------------


def test_a_device_error_in_the_first_reset_leaves_the_checkpoint_clock_sane(tmp_path):
    from taskforge.checkpoint import latest_checkpoint
    from taskforge.config import load_config
    from taskforge.errors import DeviceError
    from taskforge.run import execute, prepare

    prep = prepare(load_config([
        "task=dxl_reacher", "agent=pid", "seed=1", "steps=100", "clock=wall",
        "progress=false", "tensorboard=false",
        f"task.devices.dxl.transport=serial://{tmp_path}/no-such-tty"]))
    started = time.monotonic()
    with pytest.raises(DeviceError, match="cannot open serial port"):
        execute(prep, tmp_path / "run")
    found = latest_checkpoint(tmp_path / "run")
    assert found is None or found[1].clock_s <= time.monotonic() - started


def test_a_device_error_at_the_end_of_a_learning_pause_logs_the_cut_episode(tmp_path,
                                                                           monkeypatch):
    """env.resume() after a learning update raising (the device failed while the robot was
    held): the episode in progress gets its row, the checkpoint counts exactly its steps, and
    a resume continues with nothing lost or duplicated."""
    import csv

    from taskforge.agents.base import Agent
    from taskforge.checkpoint import latest_checkpoint
    from taskforge.config import load_config
    from taskforge.env import TimedEnv
    from taskforge.errors import DeviceError
    from taskforge.run import execute, prepare, resume_config

    base = ["task=dxl_reacher", "seed=1", "progress=false", "tensorboard=false", "agent=pid"]
    steps = {"n": 0}
    real_observe = Agent.observe

    def observe(self, *args, **kw):
        steps["n"] += 1
        return real_observe(self, *args, **kw)

    monkeypatch.setattr(Agent, "observe", observe)
    monkeypatch.setattr(Agent, "update_due", lambda self: steps["n"] == 70)

    def resume(self):
        raise DeviceError("serial:///dev/ttyUSB0", "no status packet for 0.25 s")

    monkeypatch.setattr(TimedEnv, "resume", resume)
    with pytest.raises(DeviceError, match="no status packet"):
        execute(prepare(load_config([*base, "steps=200"])), tmp_path)
    with (tmp_path / "episodes.csv").open(newline="") as fh:
        got = list(csv.DictReader(fh))
    assert [r["length"] for r in got] == ["50", "20"]
    assert got[-1]["reason"].startswith("device error: ")
    ckpt = latest_checkpoint(tmp_path)[1]
    assert (ckpt.steps, ckpt.episodes, ckpt.pauses) == (70, 2, 1)

    monkeypatch.undo()
    cfg, choices = resume_config(tmp_path, [])
    summary = execute(prepare(cfg, choices=choices), tmp_path, resume=True)
    assert summary["status"] == "completed"
    with (tmp_path / "episodes.csv").open(newline="") as fh:
        after = list(csv.DictReader(fh))
    assert after[:2] == got
    assert [int(r["episode"]) for r in after] == list(range(1, len(after) + 1))
