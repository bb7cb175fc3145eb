"""The ``create2`` device: an iRobot Create 2 through its Open Interface, streaming every 15 ms.

The robot streams a fixed packet list (:data:`STREAM_IDS`) every 15 ms; each frame is one
read-write cycle: the packet goes to the env's ring and one Drive Direct goes back.

Packet fields (device units; the raw OI packets and values derived from them):
``bump_right``, ``bump_left``, ``wheel_drop_right``, ``wheel_drop_left`` (0/1, packet 7),
``cliff_left``, ``cliff_front_left``, ``cliff_front_right``, ``cliff_right``, the IR characters
``ir_omni``, ``ir_left``, ``ir_right`` and their Home Base bits ``ir_<receiver>_green``,
``ir_<receiver>_force_field``, ``ir_<receiver>_red`` (the study's nine IR-dock values),
``distance_mm``, ``angle_deg`` (since the previous frame), ``charging_state`` and ``charging``
(1 while the state is reconditioning, full or trickle charging), ``voltage_mv``,
``battery_charge_mah``, ``battery_capacity_mah``, ``home_base`` (the Home Base is a charging
source), ``oi_mode`` (0 off, 1 passive, 2 safe, 3 full), ``requested_right_mm_s``,
``requested_left_mm_s``, ``light_bumper`` (bits), the six light-bump signals
``light_bump_left`` .. ``light_bump_right`` (0..4095) and ``stasis``.

Command fields: ``mode`` (0 drive in the current OI mode — in Passive, after docking, the robot
ignores it, as the study relied on; 1 seek dock; 2 drive, entering Safe mode first if the robot
is Passive: reset steps use it to leave the dock), ``right_mm_s``, ``left_mm_s``.

Safety filter (every read-write cycle, on both clocks): wheel speeds clamped to
``limits.speed_mm_s`` and rounded to whole mm/s; NaN or inf -> stop; a wheel drop -> stop.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator, Mapping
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
from taskforge.devices.create2 import protocol as oi
from taskforge.errors import ConfigError
from taskforge.params import param
from taskforge.registry import register

#: The fastest the robot's own Seek Dock routine turns a wheel (mm/s): the simulated arena's
#: scan-and-turn speed (``ArenaParams.seek_spin_mm_s``). The OI specification does not give the
#: real robot's; measure it on yours before relying on a limit close to it. The safety filter
#: refuses Seek Dock (stop instead) under a ``limits.speed_mm_s`` below this.
SEEK_DOCK_WHEEL_MM_S = 168.0

SERIAL_PREFIX = "serial://"
DRIVE, SEEK_DOCK, DRIVE_SAFE = 0.0, 1.0, 2.0
#: The packets streamed: what the Create tasks observe and the driver checks (68 bytes a frame;
#: 127 with the repeated copy of ``redundant_stream``).
STREAM_IDS = (7, 9, 10, 11, 12, 17, 19, 20, 21, 22, 25, 26, 34, 35, 41, 42, 45,
              46, 47, 48, 49, 50, 51, 52, 53, 58)
LIGHT_BUMPS = ("left", "front_left", "center_left", "center_right", "front_right", "right")
RECEIVERS = ("omni", "left", "right")
CHARGING_STATES = (1, 2, 3)  # reconditioning, full, trickle charging: the charging signal
STOP = (DRIVE, 0.0, 0.0)


def _f(name: str, unit: str, low: float, high: float, doc: str = "") -> FieldSpec:
    return FieldSpec(name, unit, low, high, doc)


PACKET_FIELDS = (
    _f("bump_right", "bool", 0, 1, "packet 7 bit 0"),
    _f("bump_left", "bool", 0, 1, "packet 7 bit 1"),
    _f("wheel_drop_right", "bool", 0, 1, "packet 7 bit 2"),
    _f("wheel_drop_left", "bool", 0, 1, "packet 7 bit 3"),
    *(_f(f"cliff_{s}", "bool", 0, 1, f"packet {9 + k}")
      for k, s in enumerate(("left", "front_left", "front_right", "right"))),
    *(_f(f"ir_{r}", "char", 0, 255, f"IR character, {r} receiver") for r in RECEIVERS),
    *(_f(f"ir_{r}_{b}", "bool", 0, 1, f"Home Base {b} seen by the {r} receiver")
      for r in RECEIVERS for b in ("green", "force_field", "red")),
    _f("distance_mm", "mm", -32768, 32767, "packet 19, since the previous frame"),
    _f("angle_deg", "deg", -32768, 32767, "packet 20, CCW positive"),
    _f("charging_state", "enum", 0, 5, "packet 21"),
    _f("charging", "bool", 0, 1, "charging state 1, 2 or 3"),
    _f("voltage_mv", "mV", 0, 65535, "packet 22"),
    _f("battery_charge_mah", "mAh", 0, 65535, "packet 25"),
    _f("battery_capacity_mah", "mAh", 0, 65535, "packet 26"),
    _f("home_base", "bool", 0, 1, "packet 34 bit 1"),
    _f("oi_mode", "enum", 0, 3, "packet 35"),
    _f("requested_right_mm_s", "mm/s", -500, 500, "packet 41"),
    _f("requested_left_mm_s", "mm/s", -500, 500, "packet 42"),
    _f("light_bumper", "bits", 0, 63, "packet 45"),
    *(_f(f"light_bump_{s}", "raw", 0, 4095, f"packet {46 + k}") for k, s in enumerate(LIGHT_BUMPS)),
    _f("stasis", "bits", 0, 3, "packet 58"),
)


def fields_from_values(v: Mapping[str, int]) -> tuple[float, ...]:
    """The packet fields of one frame's decoded values (keyed by :mod:`protocol` names)."""
    bumps = v["bumps_wheel_drops"]
    irs = [v["ir_omni"], v["ir_left"], v["ir_right"]]
    bits = [float(b) for c in irs for b in oi.ir_bits(c)]
    state = v["charging_state"]
    return (
        float(bumps & 1), float(bumps >> 1 & 1), float(bumps >> 2 & 1), float(bumps >> 3 & 1),
        float(v["cliff_left"]), float(v["cliff_front_left"]), float(v["cliff_front_right"]),
        float(v["cliff_right"]), *map(float, irs), *bits,
        float(v["distance"]), float(v["angle"]), float(state),
        1.0 if state in CHARGING_STATES else 0.0, float(v["voltage"]),
        float(v["battery_charge"]), float(v["battery_capacity"]),
        float(v["charging_sources"] >> 1 & 1), float(v["oi_mode"]),
        float(v["requested_right_velocity"]), float(v["requested_left_velocity"]),
        float(v["light_bumper"]),
        *(float(v[f"light_bump_{s}_signal"]) for s in LIGHT_BUMPS), float(v["stasis"]),
    )


@dataclass(frozen=True)
class Create2Limits:
    speed_mm_s: float = param(150.0, gt=0.0, le=500.0, unit="mm/s")
    """Largest |wheel speed| that reaches the robot (the study's tasks: 150; resets: up to
    250)."""


@dataclass(frozen=True)
class Create2SimParams:
    x_m: float = param(0.3, ge=0.0, le=1.0, unit="m", doc="initial position in the arena")
    y_m: float = param(0.38, ge=0.0, le=1.0, unit="m")
    heading_deg: float = param(0.0, ge=-360.0, le=360.0, unit="deg")
    dead_sensors: tuple[int, ...] = param((), ge=0, le=5)
    """Light-bump sensors (0 L .. 5 R) that read 0, as on the study's robot with two dead ones."""
    corrupt_rate: float = param(0.0, ge=0.0, le=1.0)
    """Protocol server only: probability per streamed byte of a flipped bit."""
    faults: tuple[str, ...] = param(())
    """Protocol server only (``clock=wall`` with ``transport: sim``): faults to inject, in the
    ``--fault`` grammar of :mod:`taskforge.devices.faults`, e.g. ``[corrupt=0.01@2, silent@5]``."""


@dataclass(frozen=True)
class Create2Params(DeviceParams):
    rw_cycle: float = param(0.015, gt=0.0, le=1.0, unit="s")
    """The OI stream period: 0.015 s."""
    command_timeout: float = param(0.5, gt=0.0, le=60.0, unit="s")
    """A command older than this is replaced by zero wheel speeds."""
    baud: int = param(115200)
    """115200 (the OI default) or 19200."""
    wake: bool = param(True)
    """Pulse the BRC line (RTS) to wake the robot before the start sequence."""
    boot_wait_s: float = param(5.0, ge=0.0, le=30.0, unit="s")
    """After Reset, wait this long for the robot to boot (the study: about 5 s)."""
    silence_s: float = param(0.1, gt=0.0, le=10.0, unit="s")
    """No byte from the robot for this long: the stream stopped (DeviceError naming the port)."""
    bad_stream_s: float = param(1.0, gt=0.0, le=60.0, unit="s")
    """Bytes, but no valid frame among them for this long: the stream went bad (DeviceError).
    A line with 1 % corrupted bytes, which loses three frames in four, still runs."""
    redundant_stream: bool = param(True)
    """Stream every packet a second time in each frame (but distance and angle, which count
    since the last request) and drop a frame whose copies differ: the OI's 8-bit checksum lets
    about 1 frame in 1,000 through at 1 % corrupted bytes. Needs 115200 baud; turn off for a
    firmware that refuses a repeated packet."""
    limits: Create2Limits = param(default_factory=Create2Limits)
    sim: Create2SimParams = param(default_factory=Create2SimParams)


@register("device", "create2")
class Create2(Device):
    """iRobot Create 2, Open Interface over a serial port, Drive Direct (the study's Create
    tasks)."""

    Params = Create2Params
    schedule = "streamed"
    #: the driver's counter beyond the standard ones (stream slots without a valid frame)
    stat_keys = ("missed_frames",)
    packet_fields = PACKET_FIELDS
    command_fields = (
        _f("mode", "enum", 0, 2, "0 drive, 1 seek dock, 2 drive from Safe mode"),
        _f("right_mm_s", "mm/s", -500, 500, "Drive Direct right wheel"),
        _f("left_mm_s", "mm/s", -500, 500, "Drive Direct left wheel"),
    )

    def __init__(self, params: Create2Params, *, name: str):
        super().__init__(params, name=name)
        self._vmax = float(params.limits.speed_mm_s)
        self._vmax_int = math.floor(self._vmax)
        self._seek_ok = self._vmax >= SEEK_DOCK_WHEEL_MM_S
        self._drop = (self.field_index("wheel_drop_right"), self.field_index("wheel_drop_left"))

    def validate(self, path: str) -> None:
        p = self.params
        t = p.transport
        if t != "sim" and not (t.startswith(SERIAL_PREFIX) and len(t) > len(SERIAL_PREFIX)):
            raise ConfigError(f"{path}.transport", "'sim' or 'serial://<port>'", t)
        if p.baud not in (115200, 19200):
            raise ConfigError(f"{path}.baud", "115200 or 19200", p.baud)
        if abs(p.rw_cycle - oi.STREAM_PERIOD_S) > 1e-9:
            raise ConfigError(f"{path}.rw_cycle", "0.015 (the Open Interface stream period)",
                              p.rw_cycle)
        try:
            oi.check_stream_fits(self._streamed(), p.baud, p.rw_cycle)
        except ValueError as exc:
            raise ConfigError(f"{path}.baud", "a baud rate whose 15 ms slot fits the stream",
                              p.baud, hint=str(exc)) from None
        if len(set(p.sim.dead_sensors)) != len(p.sim.dead_sensors):
            raise ConfigError(f"{path}.sim.dead_sensors", "distinct sensor indices 0..5",
                              list(p.sim.dead_sensors))
        from taskforge.devices.create2.server import DEVICE_FAULTS

        check_fault_specs(p.sim.faults, DEVICE_FAULTS, f"{path}.sim.faults", is_sim=self.is_sim)

    def _streamed(self) -> tuple[int, ...]:
        return oi.redundant(STREAM_IDS)[0] if self.params.redundant_stream else STREAM_IDS

    def command_limit(self, name: str) -> tuple[float, float] | None:
        if name in ("right_mm_s", "left_mm_s"):
            return (-self._vmax, self._vmax)
        return None

    def safe_command(self) -> Command:
        return STOP

    def drive_command(self, right: float, left: float, *, from_safe: bool = False) -> Command:
        return (DRIVE_SAFE if from_safe else DRIVE, float(right), float(left))

    def seek_dock_command(self) -> Command:
        return (SEEK_DOCK, 0.0, 0.0)

    def seek_dock_refusal(self) -> str | None:
        """Why the safety filter refuses Seek Dock with these limits (None: it does not)."""
        if self._seek_ok:
            return None
        return (f"limits.speed_mm_s >= {SEEK_DOCK_WHEEL_MM_S:g} (the robot's Seek Dock routine "
                f"turns its wheels at up to that; the safety filter refuses it under "
                f"{self._vmax:g} mm/s)")

    def filter(self, command: Command, packet: Packet | None) -> Command:
        mode, right, left = command
        if not math.isfinite(mode + right + left) or mode not in (DRIVE, SEEK_DOCK, DRIVE_SAFE):
            return STOP
        if packet is not None and (packet[self._drop[0]] or packet[self._drop[1]]):
            return STOP
        if mode == SEEK_DOCK:  # the robot drives itself; the wheel fields are unused
            # its routine turns the wheels at up to SEEK_DOCK_WHEEL_MM_S: refused under a lower
            # limit (found by bench/envelope.py: Create-Mover's 150 mm/s)
            return (SEEK_DOCK, 0.0, 0.0) if self._seek_ok else STOP
        v = self._vmax_int  # whole mm/s: a fractional limit (150.6) never rounds up past it
        right = float(max(-v, min(v, round(right))))
        left = float(max(-v, min(v, round(left))))
        return (mode, right, left)

    def make_sim(self, rng: np.random.Generator) -> SimDevice:
        from taskforge.devices.create2.sim import Create2Sim

        return Create2Sim(self.params.sim, rng)

    def make_driver(self):
        from taskforge.devices.create2.driver import Create2Driver

        p = self.params
        return Create2Driver(p.transport[len(SERIAL_PREFIX):], baud=p.baud, wake=p.wake,
                             boot_wait_s=p.boot_wait_s, silence_s=p.silence_s,
                             redundant=p.redundant_stream,
                             bad_stream_s=p.bad_stream_s)

    @contextlib.contextmanager
    def serve(self) -> Iterator[Create2]:
        """Start the arena's protocol server on a pty; yield this device reached through it."""
        from taskforge.devices.create2.server import serve_subprocess

        s = self.params.sim
        args = ["--x", repr(s.x_m), "--y", repr(s.y_m), "--heading-deg", repr(s.heading_deg),
                "--corrupt-rate", repr(s.corrupt_rate)]
        if s.dead_sensors:
            args += ["--dead-sensors", ",".join(map(str, s.dead_sensors))]
        for spec in s.faults:
            args += ["--fault", spec]
        with serve_subprocess(args) as (path, _proc):
            params = dataclasses.replace(self.params, transport=SERIAL_PREFIX + path,
                                         boot_wait_s=0.0)
            yield Create2(params, name=self.name)

    def describe(self) -> str:
        p = self.params
        return (f"{self.name}: create2 on {self.transport} at {p.baud} baud, stream "
                f"{self.rw_cycle * 1000:g} ms ({oi.frame_size(self._streamed())} bytes a "
                f"frame{', packets repeated' if p.redundant_stream else ''}), DeviceError "
                f"after {p.silence_s:g} s without a byte or {p.bad_stream_s:g} s without a valid "
                f"frame; limits: "
                f"|wheel speed| <= {p.limits.speed_mm_s:g} mm/s; wheel drop -> stop")
