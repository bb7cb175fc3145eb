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
    The stop flag (or SIGTERM) and the death of the environment process both command the safe
    state, close the driver and exit 0; an orphaned loop also unlinks the channel, whose owner is
    gone. Any exception (DeviceError or a bug) is written into the status with the port (state
    ``failed``), the safe state is commanded, the driver closed, and the process exits 1. SIGINT
    is ignored: on Ctrl-C the environment process closes the loops in order.

The parent's death (the environment process, which is also the agent's process: ``taskforge run``
runs the agent in it) reaches the loop at once, not at its next check
    Watcher threads (:class:`ParentWatch`) block on the parent's death, by up to three means,
    whichever fires first:

    1. the :class:`LifeLine` (Linux): a process-shared *robust* mutex that a thread of the parent
       holds for the loop's life (``WallRuntime`` passes its path and slot to the loop). The
       kernel hands it to the waiting watcher (``EOWNERDEAD``) as the first step of the parent's
       exit, before its memory is torn down; the next two only fire after that teardown, which
       takes 2-3 ms for a bare env process and 8-25 ms for one that has torch and a learning
       agent loaded (measured), i.e. more than two read-write cycles;
    2. ``multiprocessing.parent_process().sentinel`` (portable; ``spawn`` and ``fork``): readable
       once the parent's end of the pipe is closed by its exit (or held open longer, by a child
       the parent forked: hence 3);
    3. ``os.getppid()`` no longer the parent's pid, checked by the loop's own thread before every
       cycle and at least every half period while waiting (the portable backstop).

    ``PR_SET_PDEATHSIG`` is not used: it fires when the *thread* that started the loop exits
    (a runtime started from a worker thread would stop its robot), and its signal handler would
    run in the loop's thread, possibly in the middle of a write.

    On the death the watcher closes the loop's :class:`CommandGate` and commands the safe state
    itself, without waiting for the loop's thread, which may be blocked in ``exchange``:

    * every write of a driver goes through the gate, under its lock, so a write is never torn by
      another (no half-written packet followed by the safe one), and once the gate is closed,
      every write ``exchange`` still makes is replaced by the device's safe command: the cycle
      never sends an agent command once the death is known;
    * when the loop's thread is not in ``exchange`` (waiting for a polled cycle, or between two
      cycles), the watcher calls ``driver.send_safe()``; when it is, the watcher writes the safe
      command at once on full-duplex links (``driver.send_safe_now()``: UR5 TCP, Create 2
      serial), and leaves it to the exchange's next write on a half-duplex bus (Dynamixel: the
      goal-torque WRITE follows the READ reply; writing during that reply would collide);
    * the loop's thread then finds the gate closed before its next cycle and ends as an orphan
      (safe command again, driver closed, channel unlinked).

    A driver supports the gate by a ``gate`` attribute (the loop sets it before ``open``) that its
    low-level write goes through (``gate.write(raw_write, data, safe_bytes)``), and a
    ``send_safe_now()`` method (the watcher calls it holding the gate's lock; write only, no
    reply read; False when the link cannot take it now). A driver without them (e.g. a plugin's)
    gets the same flag and the watcher's ``send_safe()`` when it is not exchanging; while it is,
    the safe command waits for the exchange to return. The orphaned loop writes one line on
    stderr: how and when (``time.monotonic()``) it saw the death.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import gc
import math
import mmap
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from taskforge.devices.base import Device, Driver
from taskforge.errors import DeviceError
from taskforge.runtime.clock import monotonic, sleep_until
from taskforge.runtime.shm import ChannelLayout, LoopState, SharedChannel

__all__ = ["CommandGate", "LifeLine", "LoopOptions", "ParentWatch", "device_process_main",
           "run_device_loop"]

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


class CommandGate:
    """What a driver's writes go through when it runs in a device loop (``driver.gate``).

    ``lock`` (re-entrant) serialises every write of the driver between the loop's thread and the
    parent watcher, so that no write is ever torn by another. ``exchanging`` is true while the
    loop's thread is inside ``driver.exchange`` (set and cleared under the lock). Once ``closed``
    (the parent died, or the loop is ending), every write made inside ``exchange`` is replaced by
    the device's safe command; writes outside it (``send_safe``, ``close``) pass unchanged.
    ``torn`` is true after a write that raised (how much of it went out is unknown) until the next
    one that did not: an immediate safe write from another thread is then not attempted, since
    the device could read it as the rest of the torn packet.
    """

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.closed = False
        self.exchanging = False
        self.torn = False
        self.substituted = 0  #: writes of ``exchange`` replaced by the safe command

    def write(self, raw: Callable[[bytes], object], data: bytes, safe: bytes) -> None:
        """Write ``data`` with ``raw`` under the lock, or ``safe`` instead once closed inside
        ``exchange``. Exceptions of ``raw`` propagate (and mark the gate torn)."""
        with self.lock:
            if self.closed and self.exchanging and data != safe:
                data = safe
                self.substituted += 1
            try:
                raw(data)
            except BaseException:
                self.torn = True
                raise
            self.torn = False


# -- the parent's death, from the Linux robust mutex ---------------------------------------------
_MUTEX_BYTES = 64  #: per slot; pthread_mutex_t is 40 bytes on x86-64 glibc, 48 on aarch64
_ATTR_BYTES = 64  #: pthread_mutexattr_t: 4 or 8 bytes
_PTHREAD_PROCESS_SHARED = 1
_PTHREAD_MUTEX_ROBUST = 1
_LIFELINE_PREFIX = "taskforge_lifeline_"


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _pthread() -> ctypes.CDLL | None:
    """The C library's process-shared robust mutexes, or None where there are none (macOS,
    Windows)."""
    if not sys.platform.startswith("linux"):
        return None
    for name in (None, "libpthread.so.0"):
        try:
            lib = ctypes.CDLL(name, use_errno=True)
        except OSError:
            continue
        if hasattr(lib, "pthread_mutexattr_setrobust") and hasattr(lib, "pthread_mutex_timedlock"):
            return lib
    return None


class LifeLine:
    """One process-shared robust mutex per device loop, held by a thread of the environment
    process while it lives (Linux only; :meth:`create` returns None elsewhere).

    When the holder dies, the kernel marks each mutex owner-dead and wakes its waiter (the loop's
    watcher gets ``EOWNERDEAD``) while processing the dying thread's robust list, before the
    process's memory is torn down: the earliest notice of a death a process can get. The mutexes
    live in a small file under ``/dev/shm``; the loop unlinks it once it has mapped it (the env
    process unlinks it too at :meth:`close`, in case no loop did).
    """

    def __init__(self, lib: ctypes.CDLL, path: str, mm: mmap.mmap, n: int):
        self._lib, self.path, self._mm, self.n = lib, path, mm, n
        self._buf = (ctypes.c_char * len(mm)).from_buffer(mm)
        self._release = threading.Event()
        self._held = threading.Event()
        self._thread: threading.Thread | None = None
        self._ok = False

    # -- the environment's side -------------------------------------------------------------
    @classmethod
    def create(cls, n: int) -> LifeLine | None:
        """``n`` mutexes, locked by a daemon holder thread of this process; None when robust
        mutexes are not available here (the loops then rely on the other means)."""
        lib = _pthread()
        directory = "/dev/shm" if os.path.isdir("/dev/shm") else tempfile.gettempdir()
        if lib is None or n < 1:
            return None
        try:
            fd, path = tempfile.mkstemp(prefix=f"{_LIFELINE_PREFIX}{os.getpid()}_", dir=directory)
        except OSError:
            return None
        try:
            os.ftruncate(fd, max(mmap.PAGESIZE, n * _MUTEX_BYTES))
            mm = mmap.mmap(fd, max(mmap.PAGESIZE, n * _MUTEX_BYTES))
        except OSError:
            os.unlink(path)
            return None
        finally:
            os.close(fd)
        line = cls(lib, path, mm, n)
        if not line._init_mutexes() or not line._start_holder():
            line.close()
            return None
        return line

    def _mutex(self, slot: int) -> ctypes.c_void_p:
        return ctypes.c_void_p(ctypes.addressof(self._buf) + slot * _MUTEX_BYTES)

    def _init_mutexes(self) -> bool:
        lib, attr = self._lib, ctypes.create_string_buffer(_ATTR_BYTES)
        if lib.pthread_mutexattr_init(attr) != 0:
            return False
        try:
            if (lib.pthread_mutexattr_setpshared(attr, _PTHREAD_PROCESS_SHARED) != 0
                    or lib.pthread_mutexattr_setrobust(attr, _PTHREAD_MUTEX_ROBUST) != 0):
                return False
            return all(lib.pthread_mutex_init(self._mutex(i), attr) == 0 for i in range(self.n))
        finally:
            lib.pthread_mutexattr_destroy(attr)

    def _start_holder(self) -> bool:
        self._thread = threading.Thread(target=self._hold, name="taskforge-lifeline", daemon=True)
        self._thread.start()
        return self._held.wait(2.0) and self._ok

    def _hold(self) -> None:
        """The holder: lock every mutex, wait for :meth:`close`, unlock. A thread of its own, so
        that no other thread of this process ending (the one that started the runtime, say)
        passes for the process's death."""
        lib = self._lib
        locked = [i for i in range(self.n) if lib.pthread_mutex_lock(self._mutex(i)) == 0]
        self._ok = len(locked) == self.n
        self._held.set()
        self._release.wait()
        for i in locked:
            lib.pthread_mutex_unlock(self._mutex(i))

    def unlink(self) -> None:
        """Remove the file's name once every loop has mapped it (the mutexes live on in the
        mappings); the file is gone then even if every process dies. Idempotent."""
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    def close(self) -> None:
        """Unlock (the loops are stopped by now: nobody takes that for a death), unmap, unlink.
        Idempotent."""
        self._release.set()
        if self._thread is not None:
            self._thread.join(2.0)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)
        if self._thread is None or not self._thread.is_alive():
            buf, self._buf = self._buf, None
            del buf
            with contextlib.suppress(BufferError, ValueError):
                self._mm.close()

    # -- the loop's side --------------------------------------------------------------------
    @staticmethod
    def attach(path: str, slot: int) -> int | None:
        """In the loop process, as early as possible: map the file and return the address of
        mutex ``slot``; None if it cannot be used. The file is shared by every loop of the
        runtime: the environment unlinks it once they all run (:meth:`unlink`). The mapping is
        kept for the process's life (a waiter may be inside the mutex while the process exits)."""
        if _pthread() is None:
            return None
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError:
            return None
        try:
            mm = mmap.mmap(fd, 0)
        except OSError:
            return None
        finally:
            os.close(fd)
        buf = (ctypes.c_char * len(mm)).from_buffer(mm)
        _KEEP.extend((mm, buf))
        if not 0 <= slot < len(mm) // _MUTEX_BYTES:
            return None
        return ctypes.addressof(buf) + slot * _MUTEX_BYTES

    @staticmethod
    def wait_death(mutex: int, stop: threading.Event, poll: float = 0.1) -> bool | None:
        """Block until the holder of the mutex at address ``mutex`` (from :meth:`attach`) dies
        (True), ``stop`` is set (False), or the life line ends otherwise (None: released by a
        live holder, or an error)."""
        lib = _pthread()
        if lib is None:
            return None
        address = ctypes.c_void_p(mutex)
        while not stop.is_set():
            deadline = time.time() + poll
            ts = _Timespec(int(deadline), int((deadline % 1.0) * 1e9))
            rc = lib.pthread_mutex_timedlock(address, ctypes.byref(ts))
            if rc == errno.ETIMEDOUT:
                continue
            if rc == errno.EOWNERDEAD:
                return True
            if rc == 0:  # released by a live holder: the env is closing
                lib.pthread_mutex_unlock(address)
            return None
        return False


#: Mappings of life lines in this (loop) process, never unmapped (see LifeLine.attach).
_KEEP: list = []


class ParentWatch:
    """The loop's watcher of its parent: threads that block on the parent's death (the life line,
    the multiprocessing sentinel) and call ``on_death`` once, from the first that fires.
    :meth:`stop` ends them (bounded); ``cause`` is how the death was seen."""

    def __init__(self, parent_pid: int, on_death: Callable[[str], None],
                 lifeline: tuple[str, int] | None = None):
        self.parent_pid = parent_pid
        self._on_death = on_death
        self._lifeline = lifeline
        self._mutex: int | None = None
        self._warned = False
        self._stop = threading.Event()
        self._fired = threading.Lock()
        self.cause: str | None = None
        self.means: list[str] = []
        self._threads: list[threading.Thread] = []

    def prepare(self) -> None:
        """Map the life line now; call at the loop's start (before it reports running: the
        environment then unlinks the file)."""
        if self._lifeline is not None and self._mutex is None:
            self._mutex = LifeLine.attach(*self._lifeline)
            if self._mutex is None and not self._warned:
                self._warned = True
                print(f"taskforge device loop: the life line {self._lifeline[0]} (slot "
                      f"{self._lifeline[1]}) cannot be used: the parent's death is seen later, "
                      "by its sentinel", file=sys.stderr)

    def start(self) -> None:
        """Start the watching threads (after the driver is open: they may command it)."""
        self.prepare()
        if self._mutex is not None:
            self._spawn("lifeline", self._watch_lifeline)
        sentinel = _parent_sentinel(self.parent_pid)
        if sentinel is not None:
            self._spawn("sentinel", lambda: self._watch_sentinel(sentinel))

    def _spawn(self, means: str, target: Callable[[], None]) -> None:
        t = threading.Thread(target=target, name=f"taskforge-parent-{means}", daemon=True)
        self.means.append(means)
        self._threads.append(t)
        t.start()

    def _fire(self, cause: str) -> None:
        if self._stop.is_set() or not self._fired.acquire(blocking=False):
            return
        self.cause = cause
        try:
            self._on_death(cause)
        except Exception:
            traceback.print_exc(file=sys.stderr)

    def _watch_lifeline(self) -> None:
        if LifeLine.wait_death(self._mutex, self._stop):
            self._fire("lifeline")

    def _watch_sentinel(self, sentinel: int) -> None:
        while not self._stop.is_set():
            if multiprocessing.connection.wait([sentinel], timeout=0.1):
                self._fire("sentinel")
                return

    def stop(self, timeout: float = 0.5) -> None:
        """End the watching threads, waiting up to ``timeout`` for them (they are daemons, and
        each notices within 0.1 s)."""
        self._stop.set()
        end = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, end - time.monotonic()))


def _parent_sentinel(parent_pid: int) -> int | None:
    """The multiprocessing sentinel of this process's parent, if ``parent_pid`` started it."""
    parent = multiprocessing.parent_process()
    if parent is None or parent.pid != parent_pid:
        return None
    return getattr(parent, "sentinel", None)


def device_process_main(
    device: Device,
    channel_name: str,
    layout: ChannelLayout,
    parent_pid: int,
    options: LoopOptions,
    lifeline: tuple[str, int] | None = None,
) -> None:
    """Process target: run the loop and exit with its code. ``lifeline``: (path, slot) of the
    parent's :class:`LifeLine`, if it has one."""
    sys.exit(run_device_loop(device, channel_name, layout, parent_pid, options, lifeline))


def run_device_loop(
    device: Device,
    channel_name: str,
    layout: ChannelLayout,
    parent_pid: int,
    options: LoopOptions,
    lifeline: tuple[str, int] | None = None,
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
    loop = _Loop(device, channel, parent_pid, options, lifeline)
    previous = signal.signal(signal.SIGTERM, loop.on_sigterm) if main_thread else None
    try:
        return loop.run()
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
        channel.close()


class _Loop:
    def __init__(self, device: Device, channel: SharedChannel, parent_pid: int, opts: LoopOptions,
                 lifeline: tuple[str, int] | None = None):
        self.device = device
        self.ch = channel
        self.parent_pid = parent_pid
        self.opts = opts
        self.driver: Driver | None = None
        self.port = device.transport
        self.packet: tuple | None = None
        self.terminate = False
        self.gate = CommandGate()
        self.watch = ParentWatch(parent_pid, self._on_parent_death, lifeline)
        self._woken = threading.Event()  # set on the parent's death: ends a polled wait at once
        self.death: tuple[str, float] | None = None  #: (how it was seen, monotonic time)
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
        self.watch.prepare()
        try:
            self.driver = self.device.make_driver()
            if hasattr(self.driver, "send_safe_now"):
                self.driver.gate = self.gate
            self._learn_port()
            self.driver.open()
            self._learn_port()
            self.watch.start()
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
            self._report_orphan()
        return EXIT_OK

    def _report_orphan(self) -> None:
        """One line on stderr (the env's, inherited): how and when the death was seen."""
        how, seen = self.death or ("getppid", monotonic())
        print(f"taskforge device loop {self.port}: env process {self.parent_pid} died, seen by "
              f"{how} at monotonic {seen:.6f}; safe state commanded ({self.gate.substituted} "
              f"writes of the exchange replaced by the safe command)", file=sys.stderr,
              flush=True)

    def _learn_port(self) -> None:
        port = getattr(self.driver, "port", None)
        if port and port != "?":
            self.port = str(port)

    def _release(self) -> None:
        """Close the gate, safe command, then close the driver; never raises."""
        with self.gate.lock:  # from here on the watcher commands nothing
            self.gate.closed = True
        driver = self.driver
        if driver is not None:
            for action in (driver.send_safe, driver.close):
                try:
                    action()
                except Exception:
                    traceback.print_exc(file=sys.stderr)
        self.watch.stop(timeout=0.0)  # its threads end within 0.1 s, or with the process

    def _exit_reason(self) -> str | None:
        if self.gate.closed:
            return "orphan"
        if self.terminate or self.ch.stop_requested:
            return "stop"
        if os.getppid() != self.parent_pid:
            if self.death is None:
                self.death = ("getppid", monotonic())
            return "orphan"
        return None

    def _on_parent_death(self, cause: str) -> None:
        """In the watcher's thread, once: close the gate and command the safe state at once
        (see the module docstring); the loop's thread then ends as an orphan."""
        gate, driver = self.gate, self.driver
        with gate.lock:
            if gate.closed:  # the loop is already ending: its _release commands the safe state
                return
            self.death = (cause, monotonic())  # known from here: no agent write can start
            gate.closed = True
            self._woken.set()
            if driver is None:
                return
            try:
                if not gate.exchanging:
                    driver.send_safe()  # the loop's thread is not in the driver, and cannot enter
                elif hasattr(driver, "send_safe_now") and not gate.torn:
                    driver.send_safe_now()
            except Exception:
                traceback.print_exc(file=sys.stderr)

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
        gate = self.gate
        with gate.lock:
            if gate.closed:  # the parent died since the last check: no agent command
                return None
            gate.exchanging = True
        try:
            fields = self.driver.exchange(command)
        finally:
            with gate.lock:
                gate.exchanging = False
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
                self._woken.wait(check)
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
