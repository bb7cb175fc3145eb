"""A fake device for the wall-clock runtime tests (importable in ``spawn`` children).

The fake driver "exchanges" by waiting ``delay`` seconds and computing a packet from the command.
Every command it receives is logged with its (CLOCK_MONOTONIC) time to the file ``log``, one line
per event, so the test process can read what the "device" got even after the process that drove it
is gone::

    <t> open
    <t> x <command[0]>
    <t> safe
    <t> close
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from taskforge.devices.base import Command, Device, Driver, FieldSpec, Packet, SimDevice
from taskforge.errors import DeviceError
from taskforge.runtime.clock import monotonic, sleep_until
from taskforge.runtime.shm import SharedChannel


@dataclass(frozen=True)
class FakeParams:
    transport: str = "fake://dev0"
    rw_cycle: float = 0.010
    delay: float = 0.001  #: s an exchange takes
    log: str = ""  #: path of the command log ("" = none)
    fail_after: int = -1  #: raise DeviceError on exchange number fail_after + 1 (-1 = never)
    fail_open: str = ""  #: raise DeviceError with this cause from open()
    drop_every: int = 0  #: every n-th exchange returns None (counted as a timeout)
    limit: float = 1.0  #: the safety filter clips commands to [-limit, limit]


class FakeSim(SimDevice):
    def __init__(self) -> None:
        self.pos = 0.0

    def step(self, command: Command, dt: float) -> tuple[float, ...]:
        self.pos += command[0] * dt
        return (self.pos, float(command[0]), 0.0)


class FakeDriver(Driver):
    def __init__(self, params: FakeParams, streamed: bool):
        self.p = params
        self.port = params.transport
        self.stats = {"packets": 0, "timeouts": 0, "not_a_known_key": 7}
        self.streamed = streamed
        self._log = None
        self._n = 0
        self._pos = 0.0
        self._origin = 0.0
        self.closed = False

    def _write(self, text: str, t: float | None = None) -> None:
        if self._log is not None:
            self._log.write(f"{monotonic() if t is None else t!r} {text}\n")

    def open(self) -> None:
        if self.p.fail_open:
            raise DeviceError(self.port, self.p.fail_open)
        if self.p.log and self._log is None:
            self._log = open(self.p.log, "a", buffering=1)  # noqa: SIM115 - closed in close()
        self._origin = monotonic()
        self._write("open")

    def exchange(self, command: Command) -> tuple[float, ...] | None:
        t = monotonic()
        self._write(f"x {float(command[0])!r}", t)
        self._n += 1
        if 0 <= self.p.fail_after < self._n:
            raise DeviceError(self.port, "cable unplugged")
        if self.streamed:  # the device pushes a packet every rw_cycle
            k = int((t - self._origin) / self.p.rw_cycle) + 1
            sleep_until(self._origin + k * self.p.rw_cycle, spin=0.0)
        elif self.p.delay > 0:
            time.sleep(self.p.delay)
        if self.p.drop_every and self._n % self.p.drop_every == 0:
            self.stats["timeouts"] += 1
            return None
        self._pos += float(command[0]) * self.p.rw_cycle
        self.stats["packets"] += 1
        return (self._pos, float(command[0]), float(self._n))

    def send_safe(self) -> None:
        self._write("safe")

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._write("close")
        if self._log is not None:
            self._log.close()
            self._log = None


class FakeDevice(Device):
    Params = FakeParams
    packet_fields = (
        FieldSpec("position", "rad", -1e9, 1e9),
        FieldSpec("echo", "A", -1.0, 1.0, "the command the packet answered"),
        FieldSpec("n", "", 0.0, 1e12, "exchange number"),
    )
    command_fields = (FieldSpec("current", "A", -1.0, 1.0),)
    schedule = "polled"

    def safe_command(self) -> Command:
        return (0.0,)

    def filter(self, command: Command, packet: Packet | None) -> Command:
        lim = self.params.limit
        return (min(max(float(command[0]), -lim), lim),)

    def make_sim(self, rng: np.random.Generator) -> SimDevice:
        return FakeSim()

    def make_driver(self) -> Driver:
        return FakeDriver(self.params, streamed=self.schedule == "streamed")


class FakeStreamedDevice(FakeDevice):
    schedule = "streamed"


def make_device(tmp_path=None, name: str = "fake", streamed: bool = False, **params) -> FakeDevice:
    if tmp_path is not None and "log" not in params:
        params["log"] = str(tmp_path / f"{name}.log")
    cls = FakeStreamedDevice if streamed else FakeDevice
    return cls(FakeParams(**params), name=name)


def read_log(path) -> list[tuple[float, str, float | None]]:
    """``[(t, event, value)]`` of a fake driver's log."""
    out = []
    with open(path) as f:
        for line in f:
            parts = line.split()
            if len(parts) < 2:
                continue  # a line being written
            value = float(parts[2]) if len(parts) > 2 else None
            out.append((float(parts[0]), parts[1], value))
    return out


def ring_writer(name: str, duration: float, n_fields: int, period: float) -> None:
    """Spawn target: push rows whose every value is the row number, one per ``period`` (busy)."""
    ch = SharedChannel.attach(name)
    try:
        start = monotonic()
        w = ch.count
        while True:
            now = monotonic()
            if now > start + duration:
                break
            ch.push((float(w),) * (1 + n_fields))
            w += 1
            sleep_until(now + period, spin=period)
    finally:
        ch.close()
