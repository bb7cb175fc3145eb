"""Review of the late changes: the UR5 stall stopj, the multi-period speed allowance, the USB
latency check. Each test is a bug found in review (a strict xfail against the first version),
and states the intended behaviour.

Every server is on 127.0.0.1 (UR5) or a pty (Dynamixel), every wait is bounded.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import math
import os
import time

import pytest

from taskforge.devices import usb_serial
from taskforge.devices.ur import commands as uc
from taskforge.devices.ur import protocol as urp
from taskforge.devices.ur.device import UR5, UR5Params
from taskforge.devices.ur.driver import UR5Driver
from taskforge.devices.ur.server import UR5Server, moving_arm_stream
from taskforge.devices.ur.stream import ConsistencyBounds, StreamCheck
from taskforge.errors import DeviceError
from taskforge.runtime.device_loop import CommandGate

SETTINGS = UR5(UR5Params(), name="ur5").script_settings()
Q0 = (1.5, -2.0, 1.4, -0.7, 1.6, 1.0)


@pytest.fixture
def ur():
    """A UR5Server and a UR5Driver on it (both stopped at the end)."""
    made: list = []

    def start(**driver_kwargs) -> tuple[UR5Server, UR5Driver]:
        server = UR5Server(q0=Q0)
        server.start()
        made.append(server)
        port, dash = server.ports
        driver_kwargs.setdefault("silence_s", 0.5)
        driver = UR5Driver("127.0.0.1", port, dash, settings=SETTINGS,
                           policy=uc.ProtectiveStopPolicy(), retries=3, retry_delay_s=0.05,
                           connect_timeout_s=1.0, **driver_kwargs)
        made.append(driver)
        return server, driver

    yield start
    for thing in reversed(made):
        if isinstance(thing, UR5Driver):
            thing.close()
        else:
            thing.stop()


# -- 1. the stall stopj ---------------------------------------------------------------------------
def test_a_stall_does_not_cut_a_running_movej(ur):
    server, driver = ur()
    driver.open()
    for _ in range(10):
        driver.exchange(uc.HOLD)
    goal = tuple(q + 0.2 for q in Q0)
    move = uc.movej_command(goal, 0.5)
    sent = time.monotonic()
    paused = False
    reached = None
    while time.monotonic() - sent < 2.0:
        if not paused and time.monotonic() - sent > 0.2:
            server.pause_stream(0.08)  # a short stall of the link, mid-move (10 periods)
            paused = True
        driver.exchange(move)
        with server.lock:
            q = server.model.q
        if max(abs(a - b) for a, b in zip(q, goal)) < 1e-6:
            reached = time.monotonic() - sent
            break
    kinds = [s.kind for t, s, _ in list(server.received) if t >= sent]
    assert kinds.count("stopj") == 0, kinds  # the controller runs a movej on its own
    assert kinds.count("movej") == 1, kinds
    assert reached is not None and reached < 1.5, reached  # 0.5 s: not restarted (bound: load)


def test_a_torn_stall_stopj_is_not_followed_by_a_line_on_the_same_connection(ur, monkeypatch):
    server, driver = ur()
    driver.gate = gate = CommandGate()
    driver.open()
    move = uc.speedj_command((0.05, 0, 0, 0, 0, 0))
    for _ in range(20):
        driver.exchange(move)
    real, torn = driver._send_line, []

    def send_line(line: bytes) -> None:
        if line == driver._stop_line and not torn:  # the controller stopped reading mid-line
            torn.append(line)
            real(line[: len(line) // 2])
            raise TimeoutError(errno.ETIMEDOUT, "the controller does not read")
        real(line)

    monkeypatch.setattr(driver, "_send_line", send_line)
    server.pause_stream(0.1)
    for _ in range(3):
        driver.exchange(move)
    assert torn, "no stall stopj was sent"
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline and server.commands < 1 + 20 + 3:
        time.sleep(0.01)
    time.sleep(0.05)
    # a motion line glued to the fragment: the torn connection was written on again
    assert not any("speedj" in line for line in server.unknown_script), server.unknown_script
    assert not gate.torn


# -- 2. the multi-period allowance ----------------------------------------------------------------
def test_a_flipped_time_bit_of_a_moving_arm_is_still_refused():
    period = 0.002  # e-Series
    msgs = [urp.decode_message(m) for m in moving_arm_stream(140, period=period)]
    moving = [k for k in range(30, 140) if max(abs(v) for v in msgs[k].qd_actual) > 0.2]
    assert moving
    passed = []
    for k in moving:
        check = StreamCheck(ConsistencyBounds())
        for s in msgs[k - 20:k]:
            assert check.accept(s) is None
        assert check.period is not None and math.isclose(check.period, period, rel_tol=1e-6)
        bad = dataclasses.replace(msgs[k], time=msgs[k].time + 0.25)  # bit 2^-2 of the time
        if check.accept(bad) is None:
            passed.append(k)
    assert passed == [], f"{len(passed)} of {len(moving)} passed"


# -- 3. the latency check and the env's rescue ----------------------------------------------------
def test_the_rescue_commands_zero_torque_even_on_a_slow_adapter(tmp_path, monkeypatch):
    from taskforge.devices.dxl.driver import DxlDriver
    from taskforge.devices.dxl.server import DxlServer

    server = DxlServer(seed=1)
    server.start()
    try:
        name = os.path.basename(os.path.realpath(server.path))
        (tmp_path / name).mkdir()
        (tmp_path / name / "latency_timer").write_text("16\n")  # the FTDI default
        monkeypatch.setattr(usb_serial, "SYSFS", tmp_path)
        driver = DxlDriver(server.path, dxl_id=1, timeout_s=0.005)
        with contextlib.suppress(DeviceError):
            driver.rescue()
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline and not server.commands:
            time.sleep(0.01)
        assert any(ma == 0.0 for _, ma in list(server.commands)), server.commands
    finally:
        server.stop()
