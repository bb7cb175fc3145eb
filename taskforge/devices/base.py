"""The device interface: what every robot adapter provides to the composer and the runtimes.

A registered device type (kind ``device``) is a subclass of :class:`Device`. One instance is made
per device of a task, from its validated params; it must be picklable (the wall-clock runtime sends
it to the device-loop process, under the ``spawn`` start method).

Packets
    A sensor packet is a tuple of floats ``(t, f1, f2, ...)``: ``t`` is the clock time in seconds at
    which the packet was received (or simulated), then one value per entry of
    :attr:`Device.packet_fields`, in device units named by the field. Observation and reward terms
    resolve field names to tuple indices once, at composition (:meth:`Device.field_index`).

Commands
    A command is a tuple of floats, one per entry of :attr:`Device.command_fields`. The action map
    writes into it; :meth:`Device.filter` enforces the limits of the task file on every read-write
    cycle, before the command reaches a simulator or a driver.

Two ways to reach a device
    :meth:`Device.make_sim` returns an in-process :class:`SimDevice` stepped by the simulated clock;
    :meth:`Device.make_driver` returns a :class:`Driver` for the real transport (serial port, TCP),
    used by the wall-clock runtime in the device's own process.
"""

from __future__ import annotations

import abc
import contextlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from taskforge.errors import ConfigError
from taskforge.params import param

Packet = tuple  # (t, field values...)
Command = tuple  # (command values...)


@dataclass(frozen=True)
class FieldSpec:
    """One named value of a packet or command, with its unit and physical bounds."""

    name: str
    unit: str
    low: float
    high: float
    doc: str = ""


class SimDevice(abc.ABC):
    """An in-process simulator of one device, stepped one read-write cycle at a time."""

    @abc.abstractmethod
    def step(self, command: Command, dt: float) -> tuple[float, ...]:
        """Apply ``command`` for ``dt`` seconds, then return the packet fields (no timestamp)."""

    def sense(self) -> tuple[float, ...]:
        """The packet fields of the current state without advancing time (default: step(0))."""
        raise NotImplementedError


class Driver(abc.ABC):
    """A device's real transport, owned by one device-loop process.

    ``exchange`` performs one read-write cycle and returns the packet fields, or ``None`` when the
    cycle failed in a recoverable way (timeout, checksum error: counted in :attr:`stats`). It raises
    :class:`~taskforge.errors.DeviceError` (with the port) when the device is lost.
    """

    port: str = "?"
    stats: dict[str, int]
    #: clock time (``time.monotonic()``) at which the newest packet arrived; 0 when unknown
    rx_time: float = 0.0

    @abc.abstractmethod
    def open(self) -> None:
        """Open the transport and bring the device into its control mode (idempotent)."""

    @abc.abstractmethod
    def exchange(self, command: Command) -> tuple[float, ...] | None:
        """Send ``command`` and read one packet (order as the device's protocol needs)."""

    @abc.abstractmethod
    def send_safe(self) -> None:
        """Command the safe state (zero current, zero speed); must not raise."""

    @abc.abstractmethod
    def close(self) -> None:
        """Command the safe state, leave the control mode and close the port (idempotent)."""

    def rescue(self) -> None:
        """Command the safe state as fast as possible from a process that did not run the
        device (the env process, after its device loop died): by default open, send_safe,
        close. A driver whose ``open`` is slow (a reset and a boot wait) overrides it to send
        the safe command first."""
        try:
            self.open()
            self.send_safe()
        finally:
            self.close()


def check_fault_specs(specs: Sequence[str], device_faults: Mapping[str, str], path: str,
                      *, is_sim: bool = True) -> None:
    """Each of ``specs`` must parse in the ``--fault`` grammar of :mod:`taskforge.devices.faults`
    with these device faults; ConfigError at ``path[i]`` otherwise. With a real transport
    (``is_sim`` false) there must be none: only the simulator's server injects them, and a run
    on the real robot would look as if it survived them."""
    from taskforge.devices.faults import parse_fault

    if specs and not is_sim:
        raise ConfigError(path, "no faults with a real transport (the simulator's protocol "
                          "server injects them; leave transport at 'sim')", list(specs))

    for i, text in enumerate(specs):
        try:
            parse_fault(str(text), device_faults)
        except ValueError as exc:
            raise ConfigError(f"{path}[{i}]", "a fault such as 'corrupt=0.01@2' or 'silent@5'",
                              text, hint=str(exc)) from None


class Device(abc.ABC):
    """Base class of registered device types.

    Subclasses set ``Params`` (a subclass of :class:`DeviceParams`), ``packet_fields``,
    ``command_fields`` and ``schedule``.
    """

    Params: ClassVar[type]
    packet_fields: ClassVar[tuple[FieldSpec, ...]]
    command_fields: ClassVar[tuple[FieldSpec, ...]]
    #: ``polled``: the loop starts each read-write cycle on its own schedule (Dynamixel);
    #: ``streamed``: the device pushes packets at its own rate (UR5, Create 2).
    schedule: ClassVar[Literal["polled", "streamed"]] = "polled"
    #: counters of the driver's ``stats`` beyond ``runtime.shm.DRIVER_STAT_KEYS`` that the
    #: wall-clock runtime mirrors into telemetry and ``timing.json`` (a plugin's own counters)
    stat_keys: ClassVar[tuple[str, ...]] = ()

    def __init__(self, params: Any, *, name: str):
        self.params = params
        self.name = name

    # -- layout -----------------------------------------------------------------------------
    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in cls.packet_fields)

    @classmethod
    def field_index(cls, name: str) -> int:
        """Index of packet field ``name`` in a packet tuple (0 is the timestamp)."""
        return 1 + cls.field_names().index(name)

    @classmethod
    def command_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in cls.command_fields)

    @property
    def rw_cycle(self) -> float:
        return float(self.params.rw_cycle)

    @property
    def transport(self) -> str:
        return str(self.params.transport)

    @property
    def is_sim(self) -> bool:
        return self.transport == "sim"

    # -- behaviour --------------------------------------------------------------------------
    def validate(self, path: str) -> None:
        """Cross-field checks beyond the params dataclass; raise ConfigError at ``path``."""

    @abc.abstractmethod
    def safe_command(self) -> Command:
        """The command that puts the device in its safe state."""

    def hold_command(self) -> Command:
        """The command for dimensions no action drives (default: the safe command)."""
        return self.safe_command()

    def command_limit(self, name: str) -> tuple[float, float] | None:
        """The task file's limit on command field ``name``, if the device declares one."""
        return None

    def field_limit(self, name: str) -> tuple[float, float]:
        """The range field ``name`` may take under the task file's limits (default: its
        physical bounds). Reset steps check their goals against it."""
        spec = self.packet_fields[self.field_names().index(name)]
        return spec.low, spec.high

    def filter(self, command: Command, packet: Packet | None) -> Command:
        """Enforce the task file's limits on ``command`` given the newest packet."""
        return command

    @abc.abstractmethod
    def make_sim(self, rng: np.random.Generator) -> SimDevice:
        """An in-process simulator for the simulated clock."""

    @abc.abstractmethod
    def make_driver(self) -> Driver:
        """The real transport driver (called in the device-loop process)."""

    def serve(self) -> contextlib.AbstractContextManager[Device]:
        """Start this device's protocol-speaking simulator; the context yields a copy of this
        device whose transport reaches that server (used by the wall clock with ``sim``)."""
        from taskforge.errors import ConfigError

        raise ConfigError(f"task.devices.{self.name}.transport",
                          "a real transport (this device has no protocol server)", "sim")

    def describe(self) -> str:
        """One line for ``taskforge check``."""
        return f"{self.name}: {type(self).__name__} on {self.transport}, rw cycle {self.rw_cycle}s"


def field_bounds(fields: Sequence[FieldSpec], names: Sequence[str]) -> tuple[list, list]:
    """Lows and highs of the named fields, in order."""
    by_name = {f.name: f for f in fields}
    return [by_name[n].low for n in names], [by_name[n].high for n in names]


@dataclass(frozen=True)
class DeviceParams:
    """Parameters every device has; a device's ``Params`` subclasses this."""

    transport: str = param("sim")
    """``sim`` (the in-process simulator, or its protocol server on the wall clock) or a
    device-specific address such as ``serial:///dev/ttyUSB0`` or ``tcp://192.168.1.10:30003``."""
    rw_cycle: float = param(0.010, gt=0.0, le=1.0, unit="s")
    """Read-write cycle in seconds (sensor packet in, command out)."""
    buffer: int = param(1024, ge=2, le=1_000_000)
    """Packets kept in the ring buffer (observation windows must fit)."""
    command_timeout: float = param(1.0, gt=0.0, le=60.0, unit="s")
    """Seconds after which a command not refreshed is replaced by the safe command."""
