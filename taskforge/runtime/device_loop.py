"""The body of one device-loop process (wall-clock runtime).

A :class:`~taskforge.runtime.wall.WallRuntime` starts one process per device with the ``spawn``
start method and runs :func:`device_process_main` in it: every argument is pickled, nothing relies
on fork inheritance. The loop owns the device's :class:`~taskforge.devices.base.Driver` and talks
to the environment only through its :class:`~taskforge.runtime.shm.SharedChannel`.

Each read-write cycle:

1. take the newest command from the channel; if none was sent yet, or it is older than
   ``command_timeout``, use ``device.safe_command()`` instead (counted in ``safe_commands``, and in
   ``stale_commands`` when a command had been sent but timed out);
2. apply ``device.filter(command, newest_packet)`` (the safety filter, on every cycle);
3. ``fields = driver.exchange(command)``; push ``(monotonic(), *fields)`` into the ring unless None;
4. mirror ``driver.stats`` and the loop counters into the status area.

When cycles start
    ``streamed`` devices: back to back (``exchange`` blocks until the device's next packet).
    ``polled`` devices: phase-locked to the environment's step schedule. The channel's schedule
    gives ``t0`` and ``period`` (a divisor of the action cycle); cycle ``j`` starts at
    ``t0 + j * period - lead`` where ``lead`` is the median measured exchange duration (start of
    the cycle to the packet's timestamp, over the last ``lead_window`` cycles) plus
    ``lead_margin`` plus ``observer_spin``, so a fresh packet lands just before every observation
    instant ``t0 + k * action_cycle``. A new schedule epoch (re-phase) is picked up while waiting.

When it ends
    The stop flag (or SIGTERM) and the death of the environment process (``os.getppid()`` no longer
    the parent's pid, checked at least every half period) both command the safe state, close the
    driver and exit 0; an orphaned loop also unlinks the channel, whose owner is gone. Any exception
    (DeviceError or a bug) is written into the status with the port (state ``failed``), the safe
    state is commanded, the driver closed, and the process exits 1. SIGINT is ignored: on Ctrl-C the
    environment process closes the loops in order.
"""

from __future__ import annotations

import gc
import math
import os
import signal
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass

from taskforge.devices.base import Device, Driver
from taskforge.errors import DeviceError
from taskforge.runtime.clock import monotonic, sleep_until
from taskforge.runtime.shm import ChannelLayout, LoopState, SharedChannel

__all__ = ["LoopOptions", "device_process_main", "run_device_loop"]

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_NO_CHANNEL = 2


@dataclass(frozen=True)
class LoopOptions:
    """Tuning of a device loop (picklable)."""

    command_timeout: float = 1.0  #: s; an older command is replaced by the safe command
    spin: float = 0.0005  #: s of busy-wait before each polled cycle start
    lead_margin: float = 0.0005  #: s; added to the measured exchange duration to form the lead
    lead_window: int = 128  #: recent exchanges the duration is measured over
    #: quantile of those durations: the lead covers all but the slowest 5 % of exchanges (the
    #: median alone let 2-3 % of observations miss the fresh packet on a loaded machine)
    lead_quantile: float = 0.95
    #: s the environment busy-waits before each observation. Also added to the lead, so that the
    #: exchange is over before the environment starts spinning: on a 2-core machine a spinning
    #: environment, the loop and a protocol server otherwise compete for the CPU exactly then
    #: (measured: 20 % of observations got the previous packet through the DXL pty server).
    observer_spin: float = 0.0
    max_lead_fraction: float = 0.9  #: the lead never exceeds this fraction of the period

    def __post_init__(self) -> None:
        if not (self.command_timeout > 0 and self.spin >= 0 and self.lead_margin >= 0):
            raise ValueError(f"invalid loop options {self}")
        if self.lead_window < 1 or not 0 <= self.lead_quantile <= 1 or self.observer_spin < 0:
            raise ValueError(f"invalid loop options {self}")
        if not 0 < self.max_lead_fraction < 1:
            raise ValueError(f"invalid loop options {self}")


def device_process_main(
    device: Device,
    channel_name: str,
    layout: ChannelLayout,
    parent_pid: int,
    options: LoopOptions,
) -> None:
    """Process target: run the loop and exit with its code."""
    sys.exit(run_device_loop(device, channel_name, layout, parent_pid, options))


def run_device_loop(
    device: Device,
    channel_name: str,
    layout: ChannelLayout,
    parent_pid: int,
    options: LoopOptions,
) -> int:
    """Run the read-write loop of ``device`` until stopped; return the process exit code."""
    main_thread = threading.current_thread() is threading.main_thread()
    if main_thread:  # signal handlers can only be set there (the loop process: always)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        channel = SharedChannel.attach(channel_name, layout)
    except Exception as exc:
        print(f"taskforge device loop: cannot attach {channel_name!r}: {exc}", file=sys.stderr)
        return EXIT_NO_CHANNEL
    loop = _Loop(device, channel, parent_pid, options)
    previous = signal.signal(signal.SIGTERM, loop.on_sigterm) if main_thread else None
    try:
        return loop.run()
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
        channel.close()


class _Loop:
    def __init__(self, device: Device, channel: SharedChannel, parent_pid: int, opts: LoopOptions):
        self.device = device
        self.ch = channel
        self.parent_pid = parent_pid
        self.opts = opts
        self.driver: Driver | None = None
        self.port = device.transport
        self.packet: tuple | None = None
        self.terminate = False
        # counters mirrored into the channel
        self.cycles = 0
        self.safe_commands = 0
        self.stale_commands = 0
        self.late_cycles = 0

    def on_sigterm(self, signum, frame) -> None:
        self.terminate = True

    # -- lifecycle --------------------------------------------------------------------------
    def run(self) -> int:
        ch = self.ch
        ch.pid = os.getpid()
        _realtime_priority()
        try:
            self.driver = self.device.make_driver()
            self._learn_port()
            self.driver.open()
            self._learn_port()
            reason = self._exit_reason()
            if reason is None:
                ch.state = LoopState.RUNNING
                gc.freeze()  # start-up objects out of the collector's way
                if self.device.schedule == "streamed":
                    reason = self._run_streamed()
                else:
                    reason = self._run_polled()
        except Exception as exc:
            if isinstance(exc, DeviceError):
                port, message = exc.port, exc.cause
            else:
                port, message = self.port, f"device loop failed: {type(exc).__name__}: {exc}"
                traceback.print_exc(file=sys.stderr)
            if self.driver is not None:
                self._mirror(monotonic())  # the failing cycle's counters too
            ch.set_failed(port, message)
            self._release()
            return EXIT_FAILED
        self._release()
        ch.state = LoopState.STOPPED
        if reason == "orphan":
            ch.unlink()  # the owner is gone and will never unlink it
        return EXIT_OK

    def _learn_port(self) -> None:
        port = getattr(self.driver, "port", None)
        if port and port != "?":
            self.port = str(port)

    def _release(self) -> None:
        """Safe command, then close the driver; never raises."""
        driver = self.driver
        if driver is None:
            return
        for action in (driver.send_safe, driver.close):
            try:
                action()
            except Exception:
                traceback.print_exc(file=sys.stderr)

    def _exit_reason(self) -> str | None:
        if self.terminate or self.ch.stop_requested:
            return "stop"
        if os.getppid() != self.parent_pid:
            return "orphan"
        return None

    # -- one read-write cycle ---------------------------------------------------------------
    def _cycle(self) -> float | None:
        """One command/exchange; the packet's timestamp, or None when the exchange failed."""
        ch, device = self.ch, self.device
        now = monotonic()
        slot = ch.read_command()
        if slot is None:
            command = device.safe_command()
            self.safe_commands += 1
        elif now - slot[1] > self.opts.command_timeout:
            command = device.safe_command()
            self.safe_commands += 1
            self.stale_commands += 1
        else:
            command = slot[0]
        command = device.filter(command, self.packet)
        fields = self.driver.exchange(command)
        t = None
        if fields is not None:
            # When the packet arrived (the driver may know better than "now": a DXL cycle
            # writes its command after the READ reply).
            t = getattr(self.driver, "rx_time", 0.0) or monotonic()
            row = (t, *fields)
            ch.push(row)
            self.packet = row
        self.cycles += 1
        self._mirror(now)
        return t

    def _mirror(self, now: float) -> None:
        ch = self.ch
        stats = getattr(self.driver, "stats", None)
        if stats:
            ch.mirror_stats(stats)
        ch.set_counter("cycles", self.cycles)
        ch.set_counter("safe_commands", self.safe_commands)
        ch.set_counter("stale_commands", self.stale_commands)
        ch.set_counter("late_cycles", self.late_cycles)
        ch.set_gauge("last_cycle", now)

    # -- schedules --------------------------------------------------------------------------
    def _run_streamed(self) -> str:
        while True:
            reason = self._exit_reason()
            if reason is not None:
                return reason
            self._cycle()

    def _run_polled(self) -> str:
        ch, opts = self.ch, self.opts
        durations: deque[float] = deque(maxlen=opts.lead_window)
        lead = opts.lead_margin + opts.observer_spin
        epoch = -1
        t0 = period = 0.0
        last_j: int | None = None
        while True:
            if ch.epoch != epoch:
                t0, period, epoch = ch.schedule()
                if not period > 0:
                    period = self.device.rw_cycle
                last_j = None
            now = monotonic()
            j = math.floor((now + lead - t0) / period) + 1
            if last_j is not None:
                if j <= last_j:
                    j = last_j + 1
                elif j > last_j + 1:
                    self.late_cycles += j - last_j - 1  # slots skipped: the last cycle overran
            deadline = t0 + j * period - lead
            reason = self._wait(deadline, period, epoch)
            if reason == "rephase":
                continue
            if reason is not None:
                return reason
            started = monotonic()
            t = self._cycle()
            last_j = j
            if t is not None:
                durations.append(t - started)
                ranked = sorted(durations)
                q = ranked[min(len(ranked) - 1, int(opts.lead_quantile * len(ranked)))]
                lead = q + opts.lead_margin + opts.observer_spin
                lead = min(lead, opts.max_lead_fraction * period)
                ch.set_gauge("lead", lead)

    def _wait(self, deadline: float, period: float, epoch: int) -> str | None:
        """Sleep until ``deadline``, waking at least every half period to check the stop flag,
        the parent and the schedule epoch. Returns an exit reason, "rephase", or None at the
        deadline."""
        spin = self.opts.spin
        check = max(0.5 * period, 0.001)
        while True:
            reason = self._exit_reason()
            if reason is not None:
                return reason
            remaining = deadline - monotonic()
            if remaining <= 0.0:
                return None
            if remaining > check + spin:
                time.sleep(check)
                if self.ch.epoch != epoch:
                    return "rephase"
                continue
            sleep_until(deadline, spin)
            return None


def _realtime_priority(priority: int = 10) -> bool:
    """Run this loop under SCHED_FIFO when the OS allows it (root or CAP_SYS_NICE, Linux), as
    real-time robot stacks do: a busy machine then cannot delay the read-write cycle. Without
    the permission the loop runs at normal priority; nothing else changes."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, OSError):
        return False
