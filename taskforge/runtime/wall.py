"""The wall-clock runtime: one process per device, shared-memory channels, a fixed-phase schedule.

:class:`WallRuntime` implements the step-schedule contract of :mod:`taskforge.runtime.base` on the
monotonic wall clock:

* cycle ``k`` ends at ``t0 + k * action_cycle`` (deadlines are computed from ``t0`` and ``k``, never
  by adding a cycle to a measured time, so the schedule does not drift);
* :meth:`WallRuntime.wait_cycle` sleeps, then spins the last ``spin`` seconds, to the boundary; the
  time reached is the observation instant, and ``cycle`` is the time since the previous one;
* a caller that arrives after the boundary gets ``lateness`` (time past the boundary) and
  ``missed`` (boundaries that passed, >= 1); the observation is taken at once and the schedule
  re-phases from that instant (``t0 = now``), in this process and in every device loop: no burst of
  short cycles to catch up.

Device loops (:mod:`taskforge.runtime.device_loop`) of polled devices phase-lock to the same
schedule, with a period that divides the action cycle, so that a packet lands just before each
observation instant. Processes are started with the ``spawn`` method: devices must be picklable,
and a script using this runtime needs the usual ``if __name__ == "__main__":`` guard.

While the runtime runs, a daemon thread of this process holds one robust mutex per loop (the
:class:`~taskforge.runtime.device_loop.LifeLine`, Linux): if this process dies, each loop learns it
from the kernel at once and commands its safe state (see the device loop's module docstring).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
import warnings
import weakref
from collections.abc import Sequence

from taskforge.devices.base import Command, Device
from taskforge.errors import DeviceError
from taskforge.runtime.base import CycleTiming, Runtime
from taskforge.runtime.clock import monotonic, sleep_until
from taskforge.runtime.device_loop import LifeLine, LoopOptions, device_process_main
from taskforge.runtime.shm import ChannelLayout, LoopState, SharedBuffer, SharedChannel

__all__ = ["WallRuntime", "loop_period"]

#: Health checks while sleeping in advance() and long wait_cycle() waits (s).
_CHECK_INTERVAL = 0.02
#: How long close() waits for the loops to stop by themselves before terminating them (s).
_JOIN_TIMEOUT = 3.0


def loop_period(action_cycle: float, rw_cycle: float) -> float:
    """The polled loop's period: ``action_cycle / n`` for the integer ``n`` nearest to
    ``action_cycle / rw_cycle`` (at least 1), so that every observation instant is a cycle end.
    Equal to ``rw_cycle`` when the action cycle is an integer multiple of it."""
    n = max(1, round(action_cycle / rw_cycle))
    return action_cycle / n


class _Resources:
    """What must be released even if the runtime is never closed (weakref finalizer, atexit)."""

    def __init__(self) -> None:
        self.channels: list[SharedChannel] = []
        self.procs: list = []
        self.lifeline: LifeLine | None = None

    def release(self) -> None:
        for ch in self.channels:
            if not ch.closed:
                ch.request_stop()
        deadline = monotonic() + _JOIN_TIMEOUT
        for p in self.procs:
            p.join(max(0.0, deadline - monotonic()))
        for p in self.procs:
            if p.exitcode is None:
                p.terminate()  # SIGTERM: the loop still commands the safe state
        for p in self.procs:
            p.join(1.0)
            if p.exitcode is None:
                p.kill()
                p.join(1.0)
        errors = []
        for ch in self.channels:
            try:
                ch.close()  # the owner unlinks even if unmapping fails
            except Exception as exc:  # e.g. BufferError: a view of the segment is still alive
                errors.append(exc)
        self.channels.clear()
        self.procs.clear()
        if self.lifeline is not None:  # after the joins: a live loop would take it for a death
            self.lifeline.close()
            self.lifeline = None
        if errors:
            raise errors[0]


class WallRuntime(Runtime):
    """Real devices (or protocol servers) on the wall clock; see the module docstring."""

    clock = "wall"

    def __init__(
        self,
        devices: Sequence[Device],
        action_cycle: float,
        *,
        capacity: int | None = None,
        command_timeout: float | None = None,
        start_timeout: float = 10.0,
        spin: float = 0.001,
        lead_margin: float = 0.0005,
    ):
        if not devices:
            raise ValueError("WallRuntime needs at least one device")
        if not action_cycle > 0:
            raise ValueError(f"action_cycle must be > 0, got {action_cycle!r}")
        if (capacity is not None and capacity < 1) or not start_timeout > 0:
            raise ValueError("capacity must be >= 1 and start_timeout > 0")
        self._devices = tuple(devices)
        self.action_cycle = float(action_cycle)
        # Per device: its own buffer size and command timeout unless overridden for all.
        self._capacities = [int(capacity or getattr(d.params, "buffer", 1024)) for d in devices]
        self._start_timeout = float(start_timeout)
        self._spin = float(spin)
        self._options = [
            LoopOptions(
                command_timeout=float(command_timeout or getattr(d.params, "command_timeout", 1.0)),
                spin=float(spin),
                lead_margin=float(lead_margin),
                observer_spin=float(spin),  # this process spins before each observation
            )
            for d in devices
        ]
        self._rescued: set[int] = set()
        self._periods = []
        for d in self._devices:
            period = loop_period(self.action_cycle, d.rw_cycle)
            if d.schedule == "polled" and abs(period - d.rw_cycle) > 1e-6 * d.rw_cycle:
                warnings.warn(
                    f"{d.name}: action cycle {self.action_cycle}s is not an integer multiple of "
                    f"rw_cycle {d.rw_cycle}s; the loop runs at {period:.6f}s to stay in phase",
                    RuntimeWarning,
                    stacklevel=2,
                )
            self._periods.append(period)
        self._res = _Resources()
        self._finalizer = weakref.finalize(self, self._res.release)
        self._buffers: list[SharedBuffer] = []
        self._started = False
        self._closed = False
        self._final_telemetry: dict = {}
        # step schedule
        self._t0 = 0.0
        self._k = 1
        self._last_obs = 0.0

    # -- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        if self._started:
            raise RuntimeError("WallRuntime.start() called twice")
        self._started = True
        ctx = mp.get_context("spawn")
        try:
            now = monotonic()
            layouts = []
            for d, period, cap in zip(self._devices, self._periods, self._capacities, strict=True):
                layout = ChannelLayout(len(d.packet_fields), len(d.command_fields), cap,
                                       tuple(d.stat_keys))
                ch = SharedChannel.create(layout.n_fields, layout.n_command, layout.capacity,
                                          layout.extra_stats)
                self._res.channels.append(ch)
                ch.set_schedule(now, period)
                layouts.append(layout)
            self._res.lifeline = LifeLine.create(len(self._devices))
            for i, (d, ch, layout, opts) in enumerate(zip(self._devices, self._res.channels,
                                                          layouts, self._options, strict=True)):
                line = self._res.lifeline
                p = ctx.Process(
                    target=device_process_main,
                    args=(d, ch.name, layout, os.getpid(), opts,
                          None if line is None else (line.path, i)),
                    name=f"taskforge-loop-{d.name}",
                    daemon=True,  # also stopped (SIGTERM -> safe state) if the interpreter exits
                )
                p.start()
                self._res.procs.append(p)
            self._buffers = [SharedBuffer(ch) for ch in self._res.channels]
            self._wait_running()
            if self._res.lifeline is not None:  # every loop has mapped it by now
                self._res.lifeline.unlink()
        except BaseException:
            self.close()
            raise
        self.rephase()

    def _wait_running(self) -> None:
        deadline = monotonic() + self._start_timeout
        pending = list(range(self.n_devices))
        while pending:
            for i in list(pending):
                err = self._loop_error(i, starting=True)
                if err is not None:
                    raise err
                if self._res.channels[i].state == LoopState.RUNNING:
                    pending.remove(i)
            if not pending:
                break
            if monotonic() > deadline:
                raise DeviceError(
                    self.port(pending[0]),
                    f"device loop did not start within {self._start_timeout:g}s",
                )
            time.sleep(0.005)

    def close(self) -> None:
        """Stop every loop (each commands its safe state), join them, unlink the channels.
        Idempotent; also runs from a finalizer at exit if the runtime was never closed."""
        if self._closed:
            return
        self._closed = True
        if self._started and self._res.channels and not self._res.channels[0].closed:
            self._final_telemetry = self._read_telemetry()
        self._finalizer()

    # -- time -------------------------------------------------------------------------------
    def now(self) -> float:
        return monotonic()

    def advance(self, duration: float) -> None:
        end = monotonic() + duration
        self.check()
        while end - monotonic() > _CHECK_INTERVAL + self._spin:
            time.sleep(_CHECK_INTERVAL)
            self.check()
        sleep_until(end, self._spin)
        self.check()

    def rephase(self) -> None:
        self._rephase_at(monotonic())

    def _rephase_at(self, t0: float) -> None:
        self._t0 = t0
        self._k = 1
        self._last_obs = t0
        for ch, period in zip(self._res.channels, self._periods, strict=True):
            ch.set_schedule(t0, period)

    def wait_cycle(self) -> CycleTiming:
        self.check()
        a = self.action_cycle
        boundary = self._t0 + self._k * a
        now = monotonic()
        if now <= boundary:
            while boundary - now > _CHECK_INTERVAL + self._spin:  # long cycles: stay responsive
                time.sleep(_CHECK_INTERVAL)
                self.check()
                now = monotonic()
            obs = sleep_until(boundary, self._spin)
            # Preempted while sleeping: the observation itself is late (reported, not hidden).
            lateness, missed = obs - boundary, 0
            prev = self._last_obs
            if lateness >= a:  # a whole cycle lost: start a fresh schedule, as for a late caller
                missed = int(lateness // a)
                self._rephase_at(obs)
            else:
                self._k += 1
                self._last_obs = obs
        else:
            lateness = now - boundary
            missed = int(lateness // a) + 1
            obs = now
            prev = self._last_obs
            self._rephase_at(obs)
        self.check()
        return CycleTiming(cycle=obs - prev, lateness=lateness, missed=missed)

    # -- devices ----------------------------------------------------------------------------
    def send(self, device: int, command: Command) -> None:
        self._channel(device).write_command(command, monotonic())

    def buffer(self, device: int) -> SharedBuffer:
        self._channel(device)
        return self._buffers[device]

    def _channel(self, i: int) -> SharedChannel:
        if not self._started or self._closed:
            raise RuntimeError("WallRuntime is not running (call start(); not after close())")
        return self._res.channels[i]

    def check(self) -> None:
        if not self._started or self._closed:
            return
        for i in range(self.n_devices):
            err = self._loop_error(i)
            if err is not None:
                raise err

    def _loop_error(self, i: int, starting: bool = False) -> DeviceError | None:
        ch = self._res.channels[i]
        if ch.state == LoopState.FAILED:
            return self._failure(i)
        code = self._res.procs[i].exitcode
        if code is None:
            return None
        if ch.state == LoopState.FAILED:  # failed just before exiting
            return self._failure(i)
        when = " during start" if starting else ""
        rescue = self._rescue(i)
        return DeviceError(self.port(i),
                           f"device loop process exited{when} (exit code {code}); {rescue}")

    def _rescue(self, i: int) -> str:
        """A loop that died without commanding the safe state (SIGKILL, crash): open the device
        from this process, command its safe state and release it. Once per device."""
        if i in self._rescued:
            return "safe state already commanded from the env process"
        self._rescued.add(i)
        try:
            self._devices[i].make_driver().rescue()
            return "safe state commanded from the env process"
        except Exception as exc:  # the device may be gone with its loop
            return f"could not command the safe state from the env process ({exc})"

    def _failure(self, i: int) -> DeviceError:
        port, message = self._res.channels[i].error()
        return DeviceError(port or self.port(i), message or "device loop failed")

    def telemetry(self) -> dict:
        """``{device name: counters}``: the driver's stats (:data:`~taskforge.runtime.shm.
        DRIVER_STAT_KEYS` and the device's ``stat_keys``), the loop's ``cycles``, ``safe_commands``,
        ``stale_commands``,
        ``late_cycles``, and ``lead`` (s). After close: the values at close."""
        if self._closed or not self._started:
            return dict(self._final_telemetry)
        return self._read_telemetry()

    def _read_telemetry(self) -> dict:
        out = {}
        for d, ch in zip(self._devices, self._res.channels, strict=True):
            counters: dict = ch.counters()
            counters["lead"] = ch.gauges()["lead"]
            out[d.name] = counters
        return out

    @property
    def n_devices(self) -> int:
        return len(self._devices)

    @property
    def min_rw_cycle(self) -> float:
        return min(d.rw_cycle for d in self._devices)

    def port(self, device: int) -> str:
        return self._devices[device].transport

    # -- diagnostics ------------------------------------------------------------------------
    @property
    def pids(self) -> list[int]:
        """Pids of the device-loop processes (empty before start and after close)."""
        return [p.pid for p in self._res.procs]

    @property
    def channel_names(self) -> list[str]:
        """Shared-memory segment names (``/dev/shm/<name>`` on Linux)."""
        return [ch.name for ch in self._res.channels]
