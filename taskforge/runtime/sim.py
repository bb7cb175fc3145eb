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
    """Simulated clock over the devices' in-process simulators."""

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
        self._t = 0.0
        self._started = False
        # Substeps per action cycle, per device (composition checked the multiple).
        self._subs = [max(1, round(self.action_cycle / d.rw_cycle)) for d in self.devices]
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
        """Rebuild every simulator from its initial state with ``seed`` (time back to 0)."""
        self.seed = seed
        self._sims, self._buffers, self._commands = [], [], []
        self._t = 0.0
        self._started = False
        self.start()

    def close(self) -> None:
        self._commands = [d.safe_command() for d in self.devices]

    def now(self) -> float:
        return self._t

    def send(self, device: int, command: Command) -> None:
        self._commands[device] = command

    def advance(self, duration: float) -> None:
        """Advance by ``duration`` rounded to whole read-write cycles of each device."""
        for i, dev in enumerate(self.devices):
            self._run(i, round(duration / dev.rw_cycle), dev.rw_cycle)
        self._t += duration

    def _run(self, i: int, n: int, rw: float) -> None:
        sim, buf, dev = self._sims[i], self._buffers[i], self.devices[i]
        cmd = self._commands[i]
        t = self._t
        filt = dev.filter
        for k in range(1, n + 1):
            fields = sim.step(filt(cmd, buf.latest()), rw)
            buf.append((t + k * rw, *fields))

    def rephase(self) -> None:
        """Nothing to do: simulated time has no phase error."""

    def wait_cycle(self) -> CycleTiming:
        t = self._t
        for i, dev in enumerate(self.devices):
            self._run(i, self._subs[i], dev.rw_cycle)
        self._t = t + self.action_cycle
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
