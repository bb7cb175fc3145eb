"""taskforge's own devices and shipped tasks adopt the conformance kit (:mod:`taskforge.testing`),
exactly as a plugin's tests would.

Each device class gives the kit its codec round trips and an observed protocol server: the
robot's in-process server (a thread on a pty, or loopback TCP), whose record of what it received
is translated back to the device's command tuples. The wall-clock checks through ``serve()`` use
the protocol servers as subprocesses, as the wall runtime does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math

import numpy as np
import pytest

from taskforge.testing import DeviceContract, RoundTrip, TaskContract

# -- Dynamixel MX-64 --------------------------------------------------------------------------


class TestDxlMX64(DeviceContract):
    device_type = "dxl_mx64"
    config = {  # noqa: RUF012 - the contract's documented class attribute
        "id": 1, "rw_cycle": 0.01,
        "limits": {"current_ma": 100, "angle_deg": [-150, 0], "temperature_c": 60},
        "sim": {"position_deg": -75},
    }

    def codec_round_trips(self):
        from taskforge.devices.dxl import control_table as ct
        from taskforge.devices.dxl import protocol as p1
        from taskforge.devices.dxl import units

        def status_again(s):
            return p1.encode_status(s.id, s.error, s.params)

        def instruction_again(i):
            return p1.encode_instruction(i.id, i.instruction, i.params)

        block = bytes((k * 37) & 0xFF for k in range(ct.BLOCK_LENGTH))
        yield RoundTrip(p1.encode_status(1, 0, block), p1.decode_status, status_again,
                        "the 74-byte status block")
        yield RoundTrip(p1.encode_status(7, 0x24, b""), p1.decode_status, status_again,
                        "an acknowledgement with error bits")
        yield RoundTrip(p1.encode_read(1, ct.BLOCK_START, ct.BLOCK_LENGTH), p1.decode_instruction,
                        instruction_again, "the block READ")
        yield RoundTrip(p1.encode_write(1, 71, bytes((100, 4))), p1.decode_instruction,
                        instruction_again, "a Goal Torque WRITE")
        # not 4095: it reads +pi, the same angle as tick 0 (-pi), which is where pi goes back to
        for ticks in (0, 1, 2047, 2048, 4094):
            yield RoundTrip(ticks, units.ticks_to_rad, units.rad_to_ticks, f"{ticks} ticks")
        for value in (0, 1, 1023, 1025, 2047):
            yield RoundTrip(value, units.speed_to_rad_s, units.rad_s_to_speed,
                            f"Present Speed {value}")
        for value in (0, 10, 1023, 1034, 2047):
            yield RoundTrip(value, units.goal_torque_to_ma, units.ma_to_goal_torque,
                            f"Goal Torque {value}")

    @contextlib.contextmanager
    def serve_observed(self, device):
        from taskforge.devices.dxl.server import DxlServer

        s = device.params.sim
        server = DxlServer(dxl_id=device.params.id, position_rad=math.radians(s.position_deg),
                           ambient_c=s.ambient_c)
        with server:
            params = dataclasses.replace(device.params, transport=f"serial://{server.path}")

            def received():  # every accepted Goal Torque write, in mA
                with server.lock:
                    return [(ma,) for _, ma in server.commands]

            yield type(device)(params, name=device.name), received


# -- UR5 --------------------------------------------------------------------------------------
def _ur_command(script):
    from taskforge.devices.ur import commands as uc

    if script.kind == "speedj":
        return uc.speedj_command(script.q)
    if script.kind == "movej":
        return uc.movej_command(script.q, script.t)
    if script.kind == "servoj":
        return uc.servoj_command(script.q)
    return uc.STOP


class TestUR5(DeviceContract):
    device_type = "ur5"
    config = {  # noqa: RUF012
        "rw_cycle": 0.008,
        "limits": {"box_low_m": [-0.3, -0.6, 0.5], "box_high_m": [0.2, 0.4, 1.0],
                   "joint_low_deg": [30, -180, -120, -120, 30, 0],
                   "joint_high_deg": [150, 0, 130, 30, 150, 180], "speed_rad_s": 0.3},
    }


    def codec_round_trips(self):
        from taskforge.devices.ur import protocol as urp
        from taskforge.devices.ur.device import LAYOUT_SIZES, Q_REF

        for size in LAYOUT_SIZES:
            state = urp.make_state(size, time=12.5, q_actual=Q_REF, q_target=Q_REF,
                                   qd_actual=(0.1, -0.2, 0.3, -0.05, 0.0, 0.01),
                                   tool_vector=(0.1, -0.2, 0.7, 0.0, 3.1, 0.0),
                                   digital_inputs=5, safety_mode=3, robot_mode=7,
                                   speed_scaling=0.5)
            # the real-time message has a size field but no checksum: a flipped bit can decode
            yield RoundTrip(state, urp.encode_message, urp.decode_message, f"layout {size}",
                            checked=False)
        scripts = (urp.Script("speedj", (0.1, -0.2, 0.0, 0.0, 0.05, -0.3), 1.4, t=0.008),
                   urp.Script("movej", Q_REF, 1.4, 1.05, 2.0, 0.0),
                   urp.Script("servoj", Q_REF, 0.0, 0.0, 0.008, lookahead_time=0.1, gain=300.0),
                   urp.Script("stopj", None, 3.0))
        for s in scripts:
            yield RoundTrip(s, urp.format_script, urp.parse_script, s.kind, checked=False)

    @contextlib.contextmanager
    def serve_observed(self, device):
        from taskforge.devices.ur.server import UR5Server

        s = device.params.sim
        server = UR5Server(layout=s.layout, period=device.rw_cycle, q0=s.q0_rad,
                           unlock_delay_s=s.unlock_delay_s, missing_command_s=s.missing_command_s)
        with server:
            port, dashboard = server.ports
            params = dataclasses.replace(device.params, host="127.0.0.1", port=port,
                                         dashboard_port=dashboard)

            def received():  # every accepted program line, as a command tuple
                with server.lock:
                    return [_ur_command(script) for _, script, _ in server.received]

            yield type(device)(params, name=device.name), received


# -- Create 2 ---------------------------------------------------------------------------------
def _one_command(data: bytes):
    """The one OI command ``data`` holds (the robot side's parser)."""
    from taskforge.devices.create2 import protocol as oi
    from taskforge.errors import ProtocolError

    commands = oi.CommandReader().feed(data)
    if len(commands) != 1:
        raise ProtocolError(f"{len(commands)} complete commands, expected one", data)
    return commands[0]


class TestCreate2(DeviceContract):
    device_type = "create2"
    config = {"rw_cycle": 0.015, "limits": {"speed_mm_s": 150},  # noqa: RUF012
              "sim": {"x_m": 0.45, "y_m": 0.38}}


    def codec_round_trips(self):
        from taskforge.devices.create2 import protocol as oi
        from taskforge.devices.create2.device import STREAM_IDS

        values = {spec.name: min(max(0, spec.low), spec.high) for spec in oi.PACKETS.values()}
        values.update(bumps_wheel_drops=3, ir_omni=172, distance=-7, angle=3, voltage=15600,
                      charging_state=2, oi_mode=2, requested_right_velocity=-150,
                      light_bump_left_signal=4095)
        ids = tuple(STREAM_IDS)
        frame = oi.encode_frame(ids, values)
        yield RoundTrip(frame, lambda b: oi.decode_frame(ids, b),
                        lambda v: oi.encode_frame(ids, v), "the stream frame")
        for right, left in ((0, 0), (-150, 150), (500, -500)):
            yield RoundTrip(oi.drive_direct(right, left), _one_command,  # no checksum on commands
                            lambda c: oi.drive_direct(*c.args), f"Drive Direct {right} {left}",
                            checked=False)
        for char in (0, 161, 168, 172, 244, 255):
            yield RoundTrip(char, oi.ir_bits, lambda bits: oi.ir_char(*bits), f"IR char {char}",
                            equal=lambda back, c: back == c or not any(oi.ir_bits(c)))

    @contextlib.contextmanager
    def serve_observed(self, device):
        from taskforge.devices.create2 import protocol as oi
        from taskforge.devices.create2.server import Create2Server

        s = device.params.sim
        server = Create2Server(x_m=s.x_m, y_m=s.y_m, heading_deg=s.heading_deg,
                               dead_sensors=s.dead_sensors)
        with server:
            params = dataclasses.replace(device.params, transport=f"serial://{server.path}",
                                         boot_wait_s=0.0)

            def received():  # Drive Direct and Seek Dock, as command tuples
                out = []
                with server.lock:
                    for _, cmd in server.commands:
                        if cmd.opcode == oi.DRIVE_DIRECT:
                            out.append((0.0, float(cmd.args[0]), float(cmd.args[1])))
                        elif cmd.opcode == oi.SEEK_DOCK:
                            out.append((1.0, 0.0, 0.0))
                return out

            yield type(device)(params, name=device.name), received


# -- the shipped tasks ------------------------------------------------------------------------
class TestDxlReacher(TaskContract):
    task = "dxl_reacher"  # 50-step episodes


class TestDxlTracker(TaskContract):
    task = "dxl_tracker"  # 100-step episodes


class TestURReacher2(TaskContract):
    task = "ur_reacher_2"  # 100-step episodes


class TestURReacher6(TaskContract):
    task = "ur_reacher_6"


class TestCreateMover(TaskContract):
    task = "create_mover"
    steps = 650  # 600-step episodes (fewer when it bumps)


class TestCreateDocker(TaskContract):
    task = "create_docker"
    steps = 700  # 666-step episodes


# -- what the kit found in the devices (fixed) ------------------------------------------
def test_ur5_filter_normalizes_unused_fields():
    from taskforge.devices.ur import commands as uc
    from taskforge.devices.ur.device import Q_REF
    from taskforge.testing import make_device

    device = make_device("ur5", TestUR5.config)
    sim = device.make_sim(np.random.default_rng(0))
    packet = (0.0, *sim.sense())
    assert device.filter(uc.HOLD, packet) == uc.HOLD
    junk = list(uc.HOLD)
    junk[7 + 4] = 1e300  # q_4 of a speedj
    assert device.filter(tuple(junk), packet) == uc.HOLD
    move = list(uc.movej_command(Q_REF, 2.0))
    move[1] = 1e300  # qd_0 of a movej
    out = device.filter(tuple(move), packet)
    assert out[1] == 0.0


def test_create2_filter_clamps_seek_dock_speeds():
    from taskforge.devices.create2.device import SEEK_DOCK_WHEEL_MM_S
    from taskforge.testing import make_device

    config = {**TestCreate2.config, "limits": {"speed_mm_s": 250}}
    out = make_device("create2", config).filter((1.0, -821.0, 38.0), None)
    assert out == (1.0, 0.0, 0.0)  # Seek Dock, its unused wheel fields zeroed
    # under a limit below the routine's own wheel speed, Seek Dock is refused: stop instead
    device = make_device("create2", TestCreate2.config)
    assert device.params.limits.speed_mm_s < SEEK_DOCK_WHEEL_MM_S
    assert device.filter((1.0, -821.0, 38.0), None) == device.safe_command()


# -- the kit catches what it should --------------------------------------------------------------
# Broken variants of the real devices (monkeypatched, restored after each test): each contract
# clause must fail on them, with a message naming the problem.
def test_kit_catches_a_filter_that_passes_nan(monkeypatch):
    from taskforge.devices.dxl.device import DxlMX64
    from taskforge.testing import check_device_filter

    real = DxlMX64.filter
    monkeypatch.setattr(DxlMX64, "filter",
                        lambda self, c, p: c if c[0] != c[0] else real(self, c, p))
    with pytest.raises(AssertionError, match="non-finite"):
        check_device_filter("dxl_mx64", TestDxlMX64.config)


def test_kit_catches_a_filter_that_does_not_clamp(monkeypatch):
    from taskforge.devices.create2.device import Create2
    from taskforge.testing import check_device_filter

    monkeypatch.setattr(Create2, "filter", lambda self, c, p: c if all(
        math.isfinite(v) for v in c) else (0.0, 0.0, 0.0))
    with pytest.raises(AssertionError, match="outside its limit"):
        check_device_filter("create2", TestCreate2.config)


def test_kit_catches_a_simulator_that_ignores_its_seed(monkeypatch):
    import random

    from taskforge.devices.dxl.device import DxlMX64, DxlSim
    from taskforge.testing import check_device_sim

    class Noisy(DxlSim):
        def sense(self):
            fields = list(super().sense())
            fields[4] = round(12.0 + random.random(), 1)  # voltage_v from the global RNG
            return tuple(fields)

    monkeypatch.setattr(DxlMX64, "make_sim", lambda self, rng: Noisy(self.params.sim))
    with pytest.raises(AssertionError, match="differ at cycle"):
        check_device_sim("dxl_mx64", TestDxlMX64.config)


def test_kit_catches_a_close_without_the_safe_command(monkeypatch):
    from taskforge.devices.dxl.driver import DxlDriver
    from taskforge.testing import check_wall_safe_command_on_close

    def close(self):
        if self._serial is not None:
            self._close_port()  # no goal torque 0 first

    monkeypatch.setattr(DxlDriver, "close", close)
    monkeypatch.setattr(DxlDriver, "send_safe", lambda self: None)
    with pytest.raises(AssertionError, match="not the safe command"):
        check_wall_safe_command_on_close("dxl_mx64", TestDxlMX64.config,
                                         TestDxlMX64().serve_observed)


def test_kit_bounds_a_driver_that_hangs_on_a_dead_transport(monkeypatch):
    import threading
    import time

    from taskforge.devices.dxl.driver import DxlDriver
    from taskforge.testing import check_wall_dead_transport

    real = DxlDriver.exchange
    release = threading.Event()

    def exchange(self, command):
        try:
            return real(self, command)
        except Exception:
            release.wait(30.0)  # a driver that blocks forever on a lost port

    monkeypatch.setattr(DxlDriver, "exchange", exchange)
    start = time.monotonic()
    try:
        with pytest.raises(AssertionError, match="did not return within"):
            check_wall_dead_transport("dxl_mx64", TestDxlMX64.config, timeout=1.0)
    finally:
        release.set()
    assert time.monotonic() - start < 10.0


def test_kit_catches_an_observation_outside_its_space(monkeypatch):
    from taskforge.sensors.terms import JointVelocity
    from taskforge.testing import check_task_random_steps

    real = JointVelocity.compute
    monkeypatch.setattr(JointVelocity, "compute",
                        lambda self, st: tuple(1e3 * v for v in real(self, st)))
    with pytest.raises(AssertionError, match="outside the observation space"):
        check_task_random_steps("dxl_reacher", steps=60)


def test_kit_catches_a_codec_that_does_not_round_trip():
    from taskforge.testing import check_codec_round_trips

    with pytest.raises(AssertionError, match="changes the value"):
        check_codec_round_trips([(b"\x01\x02", lambda b: b[0], lambda v: bytes((v, 3)))])
    with pytest.raises(AssertionError, match="raised IndexError"):
        check_codec_round_trips([(b"\x01\x02", lambda b: (b[0], b[1]), bytes)])
