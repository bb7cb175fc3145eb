"""The simulated clock: in-process simulators advanced in lockstep, deterministic for a seed.

Time only moves when the env or a reset step asks: :meth:`SimRuntime.wait_cycle` advances every
device by one action cycle in read-write-cycle substeps, applying the device's safety filter on
every substep exactly as the wall-clock device loops do. Each substep applies the command for one
read-write cycle and then stamps the packet at the end of it, which is the phase-locked schedule
of the wall clock (a fresh packet just before each observation) without the latency.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from taskforge.devices.base import Command, Device, SimDevice
from taskforge.runtime.base import CycleTiming, LocalBuffer, Runtime

_ON_TIME = CycleTiming(0.0, 0.0, 0)


class SimRuntime(Runtime):
    """Simulated clock over the devices' in-process simulators.

    Time is kept in integer nanoseconds, and each device's packets are stamped at whole
    multiples of its read-write cycle, so no float error accumulates and a packet is never
    stamped after the clock: ``advance(d)`` runs every read-write cycle that ends by ``now + d``
    (several short advances add up to the cycles they span).
    """

    clock = "sim"

    def __init__(
        self,
        devices: Sequence[Device],
        action_cycle: float,
        *,
        seed: int = 0,
        capacity: int | None = None,
    ):
        self.devices = list(devices)
        self.action_cycle = float(action_cycle)
        self.seed = seed
        self._capacity = capacity
        self._sims: list[SimDevice] = []
        self._buffers: list[LocalBuffer] = []
        self._commands: list[Command] = []
        self._rw_ns = [round(d.rw_cycle * 1e9) for d in self.devices]
        self._cycle_ns = round(self.action_cycle * 1e9)
        self._done = [0] * len(self.devices)  # read-write cycles run, per device
        self._ns = 0
        self._started = False
        self._timing = CycleTiming(self.action_cycle, 0.0, 0)

    def start(self) -> None:
        if self._started:
            return
        seeds = np.random.SeedSequence(self.seed).spawn(len(self.devices))
        for dev, ss in zip(self.devices, seeds):
            sim = dev.make_sim(np.random.default_rng(ss))
            cap = self._capacity or int(getattr(dev.params, "buffer", 1024))
            buf = LocalBuffer(cap)
            buf.append((0.0, *sim.sense()))
            self._sims.append(sim)
            self._buffers.append(buf)
            self._commands.append(dev.safe_command())
        self._started = True

    def restart(self, seed: int) -> None:
        """Rebuild every simulator from its initial state with ``seed`` (time back to 0).

        The buffers are emptied in place, so views held by the env stay valid."""
        self.seed = seed
        old = self._buffers
        self._sims, self._buffers, self._commands = [], [], []
        self._done = [0] * len(self.devices)
        self._ns = 0
        self._started = False
        self.start()
        for keep, fresh in zip(old, self._buffers):
            keep.reset_to(fresh)
        self._buffers = old

    def close(self) -> None:
        self._commands = [d.safe_command() for d in self.devices]

    def now(self) -> float:
        return self._ns * 1e-9

    def send(self, device: int, command: Command) -> None:
        self._commands[device] = command

    def advance(self, duration: float) -> None:
        """Advance the clock by ``duration``; run every read-write cycle that ends by then."""
        self._ns += max(0, round(duration * 1e9))
        self._catch_up()

    def _catch_up(self) -> None:
        ns = self._ns
        for i, rw in enumerate(self._rw_ns):
            n = ns // rw - self._done[i]
            if n > 0:
                self._run(i, n)

    def _run(self, i: int, n: int) -> None:
        sim, buf, dev = self._sims[i], self._buffers[i], self.devices[i]
        cmd, rw_ns, filt = self._commands[i], self._rw_ns[i], dev.filter
        rw, first = dev.rw_cycle, self._done[i] + 1
        for k in range(first, first + n):
            fields = sim.step(filt(cmd, buf.latest()), rw)
            buf.append((k * rw_ns * 1e-9, *fields))
        self._done[i] += n

    def rephase(self) -> None:
        """Nothing to do: simulated time has no phase error."""

    def wait_cycle(self) -> CycleTiming:
        self._ns += self._cycle_ns
        self._catch_up()
        return self._timing

    def buffer(self, device: int) -> LocalBuffer:
        return self._buffers[device]

    @property
    def n_devices(self) -> int:
        return len(self.devices)

    @property
    def min_rw_cycle(self) -> float:
        return min(d.rw_cycle for d in self.devices)

    def port(self, device: int) -> str:
        return "sim"

    def telemetry(self) -> dict:
        return {d.name: {"packets": self._buffers[i].count} for i, d in enumerate(self.devices)}
