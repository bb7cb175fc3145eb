"""The ``dxl_x`` device: a Dynamixel Protocol 2.0 servo (MX-64(2.0), X-series) in current control.

Packet fields (device units, quantized as the wire quantizes them): position_rad, velocity_rad_s,
current_ma, voltage_v, temperature_c, error (the status packet's ERR byte: alert bit 7, error
number in bits 0..6), hardware_error (Hardware Error Status, addr 70). Command field:
goal_current_ma. The names and units are those of taskforge's built-in ``dxl_mx64``, so its
observation, reward, target and reset parts and the ``pid`` agent work unchanged; ``load`` has no
Protocol 2.0 register and is not a field.

Safety filter (every read-write cycle, on both clocks, before the command reaches the servo), as
the built-in device's: NaN becomes 0; the current is clamped to ``limits.current_ma``; above
``limits.temperature_c``, or while the servo reports a hardware error, the current is 0; inside
``limits.angle_deg`` a horn moving toward a limit faster than it can stop before it (stopping
distance ``v^2 / (2 brake_decel)`` plus one cycle of travel) is braked with the full current;
outside, the command pushes back inside (at least ``push_back_ma``, the full current while the
horn still moves away), toward the nearer limit around the circle.

Watchdogs: taskforge's device loop replaces a command older than ``command_timeout`` by zero
current; on a real bus the servo's own Bus Watchdog (``bus_watchdog_ms``) also stops the motor
if the device process stops talking to it (crash, SIGKILL, unplugged adapter).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from taskforge.devices.base import Command, Device, DeviceParams, FieldSpec, Packet, SimDevice
from taskforge.devices.dxl.params import DxlSimParams
from taskforge.errors import ConfigError
from taskforge.params import param

from taskforge_dynamixel2 import control_table as ct
from taskforge_dynamixel2 import units

SERIAL_PREFIX = "serial://"
#: the largest |current| any known model can be commanded (MX-106(2.0): 2047 x 3.36 mA)
MAX_MA = max(m.current_limit * m.ma_per_unit for m in ct.MODELS.values())
#: Velocity Limit (44) can be set up to 1023 units of 0.229 rpm
MAX_RAD_S = 1023 * units.RAD_S_PER_VELOCITY_UNIT


@dataclass(frozen=True)
class DxlXLimits:
    """The task file's limits (same keys and meaning as ``dxl_mx64``'s)."""

    current_ma: float = param(100.0, gt=0.0, le=MAX_MA, unit="mA")
    """Largest |goal current| that reaches the servo (at most the model's Current Limit)."""
    angle_deg: tuple[float, float] = param((-180.0, 180.0), ge=-180.0, le=180.0, unit="deg")
    """Allowed position range; outside it the filter pushes back."""
    temperature_c: float = param(60.0, gt=0.0, le=100.0, unit="C")
    """Above this temperature the current is zero."""
    push_back_ma: float = param(50.0, ge=0.0, le=MAX_MA, unit="mA")
    """Current used to push back inside the angle range."""
    brake_decel_rad_s2: float | None = param(None, gt=0.0, unit="rad/s^2")
    """Deceleration the horn reaches when braking with ``current_ma``; default a conservative
    0.1 rad/s^2 per mA (the MX-64 model without load reaches ~0.15). Set it for your load."""


@dataclass(frozen=True)
class DxlXParams(DeviceParams):
    id: int = param(1, ge=0, le=252)
    """Servo ID on the bus (Protocol 2.0: 0..252)."""
    model: int = param(ct.MX64_2.number)
    """Model Number the servo must report: 311 MX-64(2.0), 321 MX-106(2.0), 1020 XM430-W350,
    1030 XM430-W210, 1120 XM540-W270, 1130 XM540-W150 (sets the current unit). The simulator
    is an MX-64(2.0)."""
    baud: int = param(1_000_000, gt=0)
    """Serial baud rate (the servo's Baud Rate, addr 8, must match: 3 = 1 Mbps)."""
    status_timeout: float = param(0.005, gt=0.0, le=1.0, unit="s")
    """How long to wait for a status packet."""
    max_failures: int = param(25, ge=1, le=10_000)
    """Consecutive failed cycles before a DeviceError."""
    return_delay_zero: bool = param(True)
    """Set Return Delay Time (EEPROM, addr 9) to 0 at start-up, as the study did (default 250 =
    0.5 ms of every cycle)."""
    bus_watchdog_ms: int = param(100, ge=0, le=2540, unit="ms")
    """The servo's own Bus Watchdog (addr 98, multiples of 20 ms; 0 = off): it zeroes the goal
    when the bus is silent this long."""
    limits: DxlXLimits = param(default_factory=DxlXLimits)
    sim: DxlSimParams = param(default_factory=DxlSimParams)


class CurrentSafetyFilter:
    """The limits of the task file applied to one current command (see the module docstring).

    ``pos``, ``vel``, ``temp``, ``fault`` and ``alert`` are the packet indices of the position,
    velocity, temperature, hardware-error and status-error fields (zero current while either
    reports a fault: the alert bit alone counts, in case the hardware-error read failed).
    """

    def __init__(self, limits: DxlXLimits, rw_cycle: float, *, pos: int, vel: int, temp: int,
                 fault: int, alert: int):
        self.imax = limits.current_ma
        self.lo, self.hi = (math.radians(a) for a in limits.angle_deg)
        self.tmax = limits.temperature_c
        self.push = min(limits.push_back_ma, limits.current_ma)
        self.full_circle = self.hi - self.lo >= 2 * math.pi - 1e-9
        self.two_a = 2.0 * (limits.brake_decel_rad_s2 or 0.1 * limits.current_ma)
        self.rw = rw_cycle
        self.idx = (pos, vel, temp, fault, alert)

    def __call__(self, command: Command, packet: Packet | None) -> Command:
        i = command[0]
        if i != i:  # NaN never reaches the servo
            return (0.0,)
        imax = self.imax
        i = imax if i > imax else (-imax if i < -imax else i)
        if packet is not None:
            pos, vel, temp, fault, alert = self.idx
            if packet[temp] > self.tmax or packet[fault] or int(packet[alert]) & 0x80:
                return (0.0,)
            if not self.full_circle:
                i = self._guard_angle(i, packet[pos], packet[vel])
        return (i,)

    def _guard_angle(self, i: float, pos: float, vel: float) -> float:
        lo, hi, imax = self.lo, self.hi, self.imax
        if lo <= pos <= hi:
            reach = vel * vel / self.two_a + abs(vel) * self.rw  # to stop, with one cycle
            if vel < 0.0 and pos - reach <= lo:
                return imax
            if vel > 0.0 and pos + reach >= hi:
                return -imax
            return i
        # outside: back toward the nearer limit around the circle
        if (lo - pos) % (2 * math.pi) <= (pos - hi) % (2 * math.pi):
            return imax if vel < 0.0 else max(i, self.push)
        return -imax if vel > 0.0 else min(i, -self.push)


class DxlX(Device):
    """Dynamixel Protocol 2.0 servo (MX-64(2.0), X-series) in current control."""

    Params = DxlXParams
    schedule = "polled"
    stat_keys = ("watchdog_trips",)  # the driver's counter beyond taskforge's standard ones
    packet_fields = (
        FieldSpec("position_rad", "rad", -math.pi, math.pi, "Present Position (132), one turn"),
        FieldSpec("velocity_rad_s", "rad/s", -MAX_RAD_S, MAX_RAD_S, "Present Velocity (128)"),
        FieldSpec("current_ma", "mA", -MAX_MA, MAX_MA, "Present Current (126)"),
        FieldSpec("voltage_v", "V", 0.0, 30.0, "Present Input Voltage (144)"),
        FieldSpec("temperature_c", "C", 0.0, 255.0, "Present Temperature (146)"),
        FieldSpec("error", "bits", 0.0, 255.0, "status ERR byte: bit 7 alert, 0..6 error number"),
        FieldSpec("hardware_error", "bits", 0.0, 255.0, "Hardware Error Status (70)"),
    )
    command_fields = (FieldSpec("goal_current_ma", "mA", -MAX_MA, MAX_MA, "Goal Current (102)"),)

    def __init__(self, params: DxlXParams, *, name: str):
        super().__init__(params, name=name)
        self._filter = CurrentSafetyFilter(
            params.limits, params.rw_cycle, pos=self.field_index("position_rad"),
            vel=self.field_index("velocity_rad_s"), temp=self.field_index("temperature_c"),
            fault=self.field_index("hardware_error"), alert=self.field_index("error"))

    @property
    def model_info(self) -> ct.Model:
        return ct.MODELS[self.params.model]

    def validate(self, path: str) -> None:
        p = self.params
        t = p.transport
        if t != "sim" and not (t.startswith(SERIAL_PREFIX) and len(t) > len(SERIAL_PREFIX)):
            raise ConfigError(f"{path}.transport", "'sim' or 'serial://<port>'", t)
        if p.sim.faults:  # taskforge's shared sim params carry them; this server has none yet
            raise ConfigError(f"{path}.sim.faults", "none (the dxl_x protocol server does not "
                              "inject faults)", list(p.sim.faults))
        if p.model not in ct.MODELS:
            known = ", ".join(f"{m.number} ({m.name})" for m in ct.MODELS.values())
            raise ConfigError(f"{path}.model", f"a known model number: {known}", p.model)
        if t == "sim" and p.model != ct.MX64_2.number:
            raise ConfigError(f"{path}.model", f"{ct.MX64_2.number} with transport 'sim' (the "
                              f"simulator is an {ct.MX64_2.name})", p.model)
        info = self.model_info
        top = info.current_limit * info.ma_per_unit
        if p.limits.current_ma > top + 1e-9:
            raise ConfigError(f"{path}.limits.current_ma",
                              f"at most {top:g} mA (the {info.name}'s Current Limit)",
                              p.limits.current_ma)
        lo, hi = p.limits.angle_deg
        if not lo < hi:
            raise ConfigError(f"{path}.limits.angle_deg", "[low, high] with low < high", [lo, hi])
        if p.status_timeout >= p.rw_cycle:
            raise ConfigError(f"{path}.status_timeout",
                              f"a timeout shorter than the read-write cycle ({p.rw_cycle} s)",
                              p.status_timeout)
        ms = p.bus_watchdog_ms
        if ms % 20 or (ms and ms < 2000 * p.rw_cycle):
            raise ConfigError(f"{path}.bus_watchdog_ms",
                              "0 (off) or a multiple of 20 ms of at least two read-write cycles",
                              ms)

    def field_limit(self, name: str) -> tuple[float, float]:
        if name == "position_rad":
            return self._filter.lo, self._filter.hi
        return super().field_limit(name)

    def safe_command(self) -> Command:
        return (0.0,)

    def command_limit(self, name: str) -> tuple[float, float] | None:
        return (-self._filter.imax, self._filter.imax)

    def filter(self, command: Command, packet: Packet | None) -> Command:
        return self._filter(command, packet)

    def make_sim(self, rng: np.random.Generator) -> SimDevice:
        return DxlXSim(self.params)

    def make_driver(self):
        from taskforge_dynamixel2.driver import DxlXDriver

        p = self.params
        return DxlXDriver(p.transport[len(SERIAL_PREFIX):], dxl_id=p.id, model=p.model,
                          baud=p.baud, timeout_s=p.status_timeout, max_failures=p.max_failures,
                          return_delay_zero=p.return_delay_zero,
                          bus_watchdog_ms=p.bus_watchdog_ms)

    @contextlib.contextmanager
    def serve(self) -> Iterator[DxlX]:
        """Start the Protocol 2.0 server on a pty; yield this device reached through it."""
        from taskforge_dynamixel2.server import serve_subprocess

        s = self.params.sim
        args = ["--id", str(self.params.id), "--position-deg", repr(s.position_deg),
                "--ambient-c", repr(s.ambient_c), "--corrupt-rate", repr(s.corrupt_rate),
                "--drop-rate", repr(s.drop_rate)]
        with serve_subprocess(args) as (path, _proc):
            params = dataclasses.replace(self.params, transport=SERIAL_PREFIX + path)
            yield type(self)(params, name=self.name)

    def describe(self) -> str:
        p, lim, info = self.params, self.params.limits, self.model_info
        brake = lim.brake_decel_rad_s2 or 0.1 * lim.current_ma
        watchdog = f"{p.bus_watchdog_ms} ms" if p.bus_watchdog_ms else "off"
        return (f"{self.name}: dxl_x {info.name} (Protocol 2.0) id {p.id} on {self.transport} at "
                f"{p.baud} baud, rw cycle {self.rw_cycle * 1000:g} ms (READ 126..146 + WRITE Goal "
                f"Current, {info.ma_per_unit:g} mA/unit), status timeout "
                f"{p.status_timeout * 1000:g} ms, DeviceError after {p.max_failures} failed "
                f"cycles, bus watchdog {watchdog}, buffer {p.buffer} packets; limits: |current| "
                f"<= {lim.current_ma:g} mA, angle {list(lim.angle_deg)} deg (push back "
                f"{lim.push_back_ma:g} mA, braking at {brake:g} rad/s^2), temperature <= "
                f"{lim.temperature_c:g} C")


class DxlXSim(SimDevice):
    """In-process MX-64(2.0): the firmware emulator's control table, stepped by the simulated
    clock and read back through the same decoding as the driver (no framing, no CRC)."""

    def __init__(self, params: DxlXParams):
        from taskforge_dynamixel2.firmware import Firmware, mx64_2_model

        s = params.sim
        fw = Firmware(mx64_2_model(math.radians(s.position_deg), s.ambient_c), dxl_id=params.id)
        fw.advance(0.0)
        # the state the driver's open() leaves: no return delay, current control, torque on
        for name, value in (("return_delay_time", 0), ("operating_mode", ct.MODE_CURRENT),
                            ("goal_current", 0), ("torque_enable", 1)):
            error = fw.write(ct.TABLE[name].address, ct.encode_field(name, value), 0.0)
            if error:
                raise RuntimeError(f"simulated firmware refused {name} = {value} ({error})")
        self.firmware = fw
        self._t = 0.0
        self._ma = fw.info.ma_per_unit
        self._limit = fw.field("current_limit")
        self._goal = ct.TABLE["goal_current"].address

    def step(self, command: Command, dt: float) -> tuple[float, ...]:
        fw = self.firmware
        value = units.ma_to_current(float(command[0]), self._ma, self._limit)
        fw.write(self._goal, ct.encode_field("goal_current", value), self._t)
        self._t += dt
        fw.advance(self._t)
        return self.sense()

    def sense(self) -> tuple[float, ...]:
        fw = self.firmware
        data, _ = fw.read(ct.CYCLE_START, ct.CYCLE_LENGTH)
        error = fw.status_error()
        hardware = fw.field("hardware_error_status") if error else 0
        return ct.cycle_fields(data, error, hardware, self._ma)
