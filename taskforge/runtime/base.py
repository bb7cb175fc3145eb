"""The runtime interface: clocks, packet buffers and device access behind one API.

The env, the reset steps and the agents never talk to a simulator or a port directly; they use a
:class:`Runtime`. Two implementations exist:

* :class:`taskforge.runtime.sim.SimRuntime`: in-process simulators advanced in lockstep by a
  simulated clock; deterministic for a seed; much faster than real time.
* :class:`taskforge.runtime.wall.WallRuntime`: one process per device running its read-write
  cycle against the real transport, shared-memory ring buffers, a wall clock and the fixed-phase
  step schedule.

Contract of the step schedule (both runtimes):

* :meth:`Runtime.rephase` starts a fresh schedule: the current time becomes ``t0`` and cycle ``k``
  ends at ``t0 + k * action_cycle``.
* :meth:`Runtime.wait_cycle` blocks until the end of the current cycle and returns its
  :class:`CycleTiming`. If the caller arrives after the boundary (a late agent), the lateness and
  the number of missed boundaries are reported and the schedule re-phases from *now* instead of
  trying to catch up (no burst of short cycles, no drift).
"""

from __future__ import annotations

import abc
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

from taskforge.devices.base import Command, Packet


@dataclass(frozen=True)
class CycleTiming:
    """What one action cycle measured (seconds)."""

    cycle: float  #: time since the previous observation instant
    lateness: float  #: how far past the boundary the caller arrived (0 when on time)
    missed: int  #: boundaries that passed while the caller was late


class PacketBuffer(abc.ABC):
    """Timestamped packets of one device, newest last."""

    @abc.abstractmethod
    def latest(self) -> Packet | None:
        """The newest packet, or None before the first one."""

    @abc.abstractmethod
    def window(self, n: int) -> list[Packet]:
        """Up to ``n`` newest packets, newest first."""

    @property
    @abc.abstractmethod
    def count(self) -> int:
        """Packets received since the start (monotonic)."""

    @property
    @abc.abstractmethod
    def capacity(self) -> int:
        """How many packets the buffer keeps."""


class LocalBuffer(PacketBuffer):
    """An in-process ring of packet tuples (simulated clock)."""

    __slots__ = ("_count", "_ring")

    def __init__(self, capacity: int):
        self._ring: deque = deque(maxlen=capacity)
        self._count = 0

    def append(self, packet: Packet) -> None:
        self._ring.append(packet)
        self._count += 1

    def reset_to(self, other: LocalBuffer) -> None:
        """Take ``other``'s packets and count in place (keeps views of this buffer valid)."""
        self._ring = deque(other._ring, maxlen=other._ring.maxlen)
        self._count = other._count

    def latest(self) -> Packet | None:
        return self._ring[-1] if self._ring else None

    def window(self, n: int) -> list[Packet]:
        ring = self._ring
        n = min(n, len(ring))
        return [ring[-1 - i] for i in range(n)]

    @property
    def count(self) -> int:
        return self._count

    @property
    def capacity(self) -> int:
        return self._ring.maxlen or 0


class Runtime(abc.ABC):
    """Time and device access for one task (see the module docstring for the contract)."""

    #: "sim" or "wall"
    clock: str

    @abc.abstractmethod
    def start(self) -> None:
        """Open every device (simulators or transports). Called once, after validation."""

    @abc.abstractmethod
    def close(self) -> None:
        """Command every device's safe state and release it (idempotent)."""

    @abc.abstractmethod
    def now(self) -> float:
        """Clock time in seconds."""

    @abc.abstractmethod
    def send(self, device: int, command: Command) -> None:
        """Set the command that device ``device`` applies from its next read-write cycle on."""

    @abc.abstractmethod
    def advance(self, duration: float) -> None:
        """Let ``duration`` seconds pass (devices keep cycling with their current commands)."""

    @abc.abstractmethod
    def rephase(self) -> None:
        """Start a fresh step schedule at the current time."""

    @abc.abstractmethod
    def wait_cycle(self) -> CycleTiming:
        """Block until the end of the current action cycle (see the module docstring)."""

    @abc.abstractmethod
    def buffer(self, device: int) -> PacketBuffer:
        """The packet buffer of device ``device``."""

    def wait_fresh(self, since: float, timeout: float = 1.0) -> None:
        """Block until every device has a packet stamped after ``since`` (clock seconds)."""
        deadline = self.now() + timeout
        for i in range(self.n_devices):
            while True:
                pkt = self.buffer(i).latest()
                if pkt is not None and pkt[0] > since:
                    break
                if self.now() > deadline:
                    self.raise_stale(i, since)
                self.advance(self.min_rw_cycle)

    def raise_stale(self, device: int, since: float) -> None:
        from taskforge.errors import DeviceError

        raise DeviceError(self.port(device), f"no packet newer than t={since:.3f}s")

    def telemetry(self) -> dict:
        """Counters of the devices (packets ok, checksum errors, timeouts...), per device name."""
        return {}

    def check(self) -> None:
        """Raise the DeviceError a device loop reported, if any (wall clock)."""

    @property
    @abc.abstractmethod
    def n_devices(self) -> int: ...

    @property
    @abc.abstractmethod
    def min_rw_cycle(self) -> float: ...

    @abc.abstractmethod
    def port(self, device: int) -> str:
        """Where device ``device`` is reached ("sim" or the transport)."""


def newest_age(buffers: Sequence[PacketBuffer], now: float) -> list[float]:
    """Age in seconds of each buffer's newest packet at time ``now`` (inf when empty)."""
    out = []
    for b in buffers:
        p = b.latest()
        out.append(float("inf") if p is None else now - p[0])
    return out
