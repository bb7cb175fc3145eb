"""The ``dxl_mx64`` device: a Dynamixel MX-64AT (Protocol 1.0) in current (torque) control.

Packet fields (converted units, quantized exactly as the wire quantizes them): position_rad,
velocity_rad_s, current_ma, load, voltage_v, temperature_c, error (the status error byte).
Command field: goal_current_ma.

Safety filter (every read-write cycle, on both clocks, before the command reaches the servo):
the current is clamped to ``limits.current_ma``; above ``limits.temperature_c`` the command is
zero current (the horn is still braked before a limit); inside ``limits.angle_deg``, a horn
moving toward a limit faster than it can stop a tick before it (stopping distance ``v^2 / (2
brake_decel)`` plus one cycle of travel) is braked with the full current, and a command pushing
toward a limit is zeroed when the horn, pushed for the coming cycle, could not stop a tick
before it; outside, the command pushes back inside (with at least ``push_back_ma``, and the full
current while the horn still moves away), toward the nearer limit around the circle, so a
position that wrapped past +-180 deg is pushed back the short way.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from taskforge.devices.base import (
    Command,
    Device,
    DeviceParams,
    FieldSpec,
    Packet,
    SimDevice,
    check_fault_specs,
)
from taskforge.devices.dxl import units
from taskforge.devices.dxl.params import DxlSimParams
from taskforge.errors import ConfigError
from taskforge.params import param
from taskforge.registry import register

SERIAL_PREFIX = "serial://"
_MAX_MA = units.MA_PER_TORQUE_UNIT * 1023  # the largest goal torque the protocol can express


@dataclass(frozen=True)
class DxlLimits:
    current_ma: float = param(100.0, gt=0.0, le=_MAX_MA, unit="mA")
    """Largest |goal current| that reaches the servo."""
    angle_deg: tuple[float, float] = param((-180.0, 180.0), ge=-180.0, le=180.0, unit="deg")
    """Allowed position range; outside it the filter pushes back."""
    temperature_c: float = param(60.0, gt=0.0, le=80.0, unit="C")
    """Above this temperature the current is zero."""
    push_back_ma: float = param(50.0, ge=0.0, le=_MAX_MA, unit="mA")
    """Current used to push back inside the angle range."""
    brake_decel_rad_s2: float | None = param(None, gt=0.0, unit="rad/s^2")
    """Deceleration the horn reaches when braking with ``current_ma``; default a conservative
    0.1 rad/s^2 per mA (the MX-64 model without load reaches ~0.15). Set it for your load."""


@dataclass(frozen=True)
class DxlParams(DeviceParams):
    id: int = param(1, ge=0, le=253)
    """Servo ID on the bus."""
    baud: int = param(1_000_000, gt=0)
    """Serial baud rate (the study ran 1,000,000)."""
    status_timeout: float = param(0.005, gt=0.0, le=1.0, unit="s")
    """How long to wait for a status packet."""
    check_constant_registers: bool = param(True)
    """Refuse a status packet whose registers that nothing writes (gains, goal position,
    unused addresses...) differ from the block read at set-up: catches corruption the 1-byte
    checksum misses. Turn off for a firmware that changes them by itself."""
    max_failures: int = param(25, ge=1, le=10_000)
    """Consecutive failed cycles before a DeviceError (25 x 10 ms: a line that loses half its
    packets, as with 1 % corrupted bytes, still runs; a silent servo fails in 0.25 s)."""
    limits: DxlLimits = param(default_factory=DxlLimits)
    sim: DxlSimParams = param(default_factory=DxlSimParams)


_SPEED_MAX = 1023 * units.RAD_S_PER_SPEED_UNIT
_TICK_RAD = 2.0 * math.pi / units.TICK_MAX  # one Present Position tick
_ACCEL_PER_MA = 0.125  # rad/s^2 per mA: the MX-64 model's Kt / J (0.122), rounded up


def _pushed_reach(u: float, two_a: float, rw: float, a: float) -> float:
    """How far toward a limit a horn at speed ``u`` toward it (negative: away) travels when a
    command pushes it that way at acceleration ``a`` for one cycle, then it brakes at
    ``two_a / 2``."""
    u = u if u > 0.0 else 0.0
    u1 = u + a * rw
    return u * rw + 0.5 * a * rw * rw + u1 * u1 / two_a


@register("device", "dxl_mx64")
class DxlMX64(Device):
    """Dynamixel MX-64AT, Protocol 1.0, current control (the study's DXL tasks)."""

    Params = DxlParams
    schedule = "polled"
    #: the driver's counters beyond the standard ones (stale replies refused, alarm statuses)
    stat_keys = ("late_replies", "alarms")
    packet_fields = (
        FieldSpec("position_rad", "rad", -math.pi, math.pi, "Present Position"),
        FieldSpec("velocity_rad_s", "rad/s", -_SPEED_MAX, _SPEED_MAX, "Present Speed"),
        FieldSpec("current_ma", "mA", -9216.0, 9211.5, "Current (addr 68)"),
        FieldSpec("load", "1", -1.0, 1.0, "Present Load, fraction"),
        FieldSpec("voltage_v", "V", 0.0, 25.5, "Present Voltage"),
        FieldSpec("temperature_c", "C", 0.0, 255.0, "Present Temperature"),
        FieldSpec("error", "bits", 0.0, 127.0, "status packet error byte"),
    )
    command_fields = (FieldSpec("goal_current_ma", "mA", -_MAX_MA, _MAX_MA, "Goal Torque"),)

    def __init__(self, params: DxlParams, *, name: str):
        super().__init__(params, name=name)
        lim = params.limits
        self._imax = lim.current_ma
        self._lo = math.radians(lim.angle_deg[0])
        self._hi = math.radians(lim.angle_deg[1])
        self._tmax = lim.temperature_c
        self._push = min(lim.push_back_ma, lim.current_ma)
        self._full_circle = self._hi - self._lo >= 2 * math.pi - 1e-9
        decel = lim.brake_decel_rad_s2 or 0.1 * lim.current_ma
        self._two_a = 2.0 * decel
        # what the full current can accelerate the unloaded horn by (Kt / J of the MX-64 model,
        # 0.122 rad/s^2 per mA): the push a command may give before the next packet
        self._push_accel = max(decel, _ACCEL_PER_MA * lim.current_ma)
        self._rw_s = params.rw_cycle

    def validate(self, path: str) -> None:
        t = self.params.transport
        if t != "sim" and not (t.startswith(SERIAL_PREFIX) and len(t) > len(SERIAL_PREFIX)):
            raise ConfigError(f"{path}.transport", "'sim' or 'serial://<port>'", t)
        lo, hi = self.params.limits.angle_deg
        if not lo < hi:
            raise ConfigError(f"{path}.limits.angle_deg", "[low, high] with low < high", [lo, hi])
        from taskforge.devices.dxl.server import DEVICE_FAULTS

        check_fault_specs(self.params.sim.faults, DEVICE_FAULTS, f"{path}.sim.faults",
                          is_sim=self.is_sim)
        if self.params.status_timeout >= self.params.rw_cycle:
            raise ConfigError(f"{path}.status_timeout",
                              f"a timeout shorter than the read-write cycle ({self.rw_cycle} s)",
                              self.params.status_timeout)

    def field_limit(self, name: str) -> tuple[float, float]:
        if name == "position_rad":
            return self._lo, self._hi
        return super().field_limit(name)

    def safe_command(self) -> Command:
        return (0.0,)

    def command_limit(self, name: str) -> tuple[float, float] | None:
        return (-self._imax, self._imax)

    def filter(self, command: Command, packet: Packet | None) -> Command:
        i = command[0]
        push = self._push
        if i != i:  # NaN never reaches the servo: zero current, still braked before a limit
            i, push = 0.0, 0.0
        imax = self._imax
        i = imax if i > imax else (-imax if i < -imax else i)
        if packet is not None:
            if packet[6] > self._tmax:  # too hot: zero current, but still braked before a limit
                i, push = 0.0, 0.0  # (a hot horn coasting at speed went on through it)
            if not self._full_circle:
                i = self._guard_angle(i, packet[1], packet[2], push)
        return (i,)

    def _guard_angle(self, i: float, pos: float, vel: float, push: float) -> float:
        lo, hi, imax = self._lo, self._hi, self._imax
        if lo <= pos <= hi:
            two_a, rw = self._two_a, self._rw_s
            # the reading may lie half a tick from the horn, and a limit need not fall on a
            # tick: keep a tick clear of it
            lo_in, hi_in = lo + _TICK_RAD, hi - _TICK_RAD
            reach = vel * vel / two_a + abs(vel) * rw  # to stop, with one cycle
            if vel < 0.0 and pos - reach <= lo_in:
                return imax
            if vel > 0.0 and pos + reach >= hi_in:
                return -imax
            # a command toward a limit accelerates the horn for a whole cycle before the next
            # packet can brake it: refuse it when the horn could not stop inside after that
            a_push = self._push_accel
            if i < 0.0 and pos - _pushed_reach(-vel, two_a, rw, a_push) <= lo_in:
                return 0.0
            if i > 0.0 and pos + _pushed_reach(vel, two_a, rw, a_push) >= hi_in:
                return 0.0
            return i
        # outside: back toward the nearer limit around the circle
        if (lo - pos) % (2 * math.pi) <= (pos - hi) % (2 * math.pi):
            return imax if vel < 0.0 else max(i, push)
        return -imax if vel > 0.0 else min(i, -push)

    def make_sim(self, rng: np.random.Generator) -> SimDevice:
        return DxlSim(self.params.sim)

    def make_driver(self):
        from taskforge.devices.dxl.driver import DxlDriver

        p = self.params
        return DxlDriver(p.transport[len(SERIAL_PREFIX):], dxl_id=p.id, baud=p.baud,
                         timeout_s=p.status_timeout, max_failures=p.max_failures,
                         check_constant_registers=p.check_constant_registers)

    @contextlib.contextmanager
    def serve(self) -> Iterator[DxlMX64]:
        """Start the protocol server on a pty; yield this device reached through it."""
        from taskforge.devices.dxl.server import serve_subprocess

        s = self.params.sim
        args = ["--id", str(self.params.id), "--position-deg", repr(s.position_deg),
                "--ambient-c", repr(s.ambient_c), "--corrupt-rate", repr(s.corrupt_rate),
                "--drop-rate", repr(s.drop_rate)]
        for spec in s.faults:
            args += ["--fault", spec]
        with serve_subprocess(args) as (path, _proc):
            params = dataclasses.replace(self.params, transport=SERIAL_PREFIX + path)
            yield DxlMX64(params, name=self.name)

    def describe(self) -> str:
        p, lim = self.params, self.params.limits
        brake = lim.brake_decel_rad_s2 or 0.1 * lim.current_ma
        return (f"{self.name}: dxl_mx64 id {p.id} on {self.transport} at {p.baud} baud, rw cycle "
                f"{self.rw_cycle * 1000:g} ms, status timeout {p.status_timeout * 1000:g} ms, "
                f"DeviceError after {p.max_failures} failed cycles, buffer {p.buffer} packets; "
                f"limits: |current| <= {lim.current_ma:g} mA, angle {list(lim.angle_deg)} deg "
                f"(push back {lim.push_back_ma:g} mA, braking at {brake:g} rad/s^2), "
                f"temperature <= {lim.temperature_c:g} C")


class DxlSim(SimDevice):
    """In-process MX-64AT: the physics model, read back with the wire's quantization."""

    def __init__(self, params: DxlSimParams):
        from taskforge.devices.dxl.model import MX64Model

        self.model = MX64Model(position_rad=math.radians(params.position_deg),
                               temperature_c=params.ambient_c)
        self.temperature_limit_c = 80.0  # the servo's own limit (control table addr 11 default)

    def step(self, command: Command, dt: float) -> tuple[float, ...]:
        self.model.step(command[0], dt)
        return self.sense()

    def sense(self) -> tuple[float, ...]:
        m = self.model
        temp = float(min(255, max(0, round(m.temperature_c))))  # as the firmware model reports
        # the status error byte the firmware would report (its overheating bit only, here)
        error = 4.0 if temp > self.temperature_limit_c else 0.0  # protocol.ERR_OVERHEATING
        if error and m.torque_enabled:
            m.torque_enabled = False  # the firmware's overheating shutdown
        return (
            units.ticks_to_rad(units.rad_to_ticks(m.position_rad)),
            units.speed_to_rad_s(units.rad_s_to_speed(m.velocity_rad_s)),
            units.current_to_ma(units.ma_to_current(m.current_ma)),
            units.load_to_fraction(units.fraction_to_load(m.load)),
            round(m.voltage_v, 1),
            temp,
            error,
        )
