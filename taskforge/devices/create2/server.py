"""A simulated iRobot Create 2 behind the real Open Interface, on a virtual serial port.

:class:`Create2Server` runs the arena simulator (:class:`~taskforge.devices.create2.arena.
Create2Arena`) in real time behind a pty, so that the real driver, ``serial.Serial`` or any other
tool talks to it as to the robot's USB cable; :func:`main` is the ``taskforge sim create2`` CLI
and :func:`serve_subprocess` runs that CLI as a child process (for tests that must survive a
SIGKILL of the client).

Scheduling: one thread. Tick ``k`` at ``t0 + k * period`` (15 ms, the OI cycle) steps the arena
by ``period`` and, while a stream is on, sends one frame of the streamed packet list; a tick
more than one period late re-phases the schedule (counted in ``late_ticks``) instead of
bursting. Between ticks the thread waits on the pty and executes every command as it arrives
(:class:`~taskforge.devices.create2.protocol.CommandReader`); Sensors and Query List are
answered at once with the packets' bytes.

The robot, as the OI specification describes it: it starts Off (after power-on) and then heeds
only Start and Reset (and Stop); Reset reboots it (Off, the stream stops, a short banner is
printed, commands are ignored for ``boot_s``); Stop goes Off and stops the stream; Start,
Safe, Full, Drive Direct, Drive and Seek Dock act on the arena; Stream (re)starts streaming a
packet list, except a list whose frame does not fit in one 15 ms slot at ``baud`` (the real
robot would fall behind and garble it), which is refused and counted; Pause/Resume stops and
restarts the stream. Any other known opcode (LEDs, songs, ...) is logged and has no effect.
Packets the arena does not model (wall, virtual wall, overcurrents, song state, motor
currents, ...) read 0; ``stream_packets`` (38) is the streamed list's length and
``requested_velocity`` (39) the mean of the requested wheel speeds.

Fault injection, the shared grammar (:mod:`taskforge.devices.faults`): ``faults=[Fault...]`` or
``--fault SPEC`` (repeatable), plus :meth:`Create2Server.inject` while serving; the injector
(``server.faults``) is armed by the first command byte received, records every onset in
``server.faults.events`` and its counters go to ``stats()["faults"]`` (and ``--stats``). The
link faults act on what the driver reads, the streamed frames and the replies to Sensors and
Query List, never on the Reset banner: ``corrupt`` (a flipped bit per byte at RATE), ``drop``
(a whole message lost at RATE), ``delay`` (messages held during a burst, then written together,
in order; commands are still executed meanwhile), ``disconnect`` (the pty master is closed, as
a pulled USB cable: reads on the slave fail with EIO; the thread ends, for good), ``silent``
(nothing is written any more; commands are still parsed, executed and recorded). Device faults
(:data:`DEVICE_FAULTS`): ``wheel_drop`` (:meth:`Create2Server.inject_wheel_drop`) and
``stream_stop`` (no frame until a Stream or Resume Stream command; the OI mode and the wheels
are left as they were, the worst case for the host).

What the real driver (:class:`~taskforge.devices.create2.driver.Create2Driver`, default bounds
``silence_s`` 0.1 s, ``bad_stream_s`` 1 s) and the env do with each fault (checked by
``tests/devices/create2/test_create2_server_faults.py``):

==============  ==========================================================================
fault           what the driver / env does, and the error text
==============  ==========================================================================
corrupt         the frame is refused (checksum, n / ids, a value out of range, copies that
                differ, odometry out of bounds), counted in ``stats`` (``checksum_errors``,
                ``bad_frames``, ``implausible``, ``implausible_odometry``, ``resyncs``) and
                its slot in ``missed_frames``; the cycle waits for the next valid frame. No
                valid frame for ``bad_stream_s``: DeviceError "<port>: the stream went bad:
                no valid frame for ... s (bad_stream_s ...); last stream error: ...".
drop            a lost frame is a stream slot without a frame: ``missed_frames`` (estimated
                from arrival times), the cycle goes on with the next frame.
delay           a burst shorter than ``silence_s / 2``: late frames, read together, the
                newest used (``skipped``). Longer: the stall re-requests the stream once
                (Drive Direct (0, 0), then Stream; ``retries``); at ``silence_s`` DeviceError
                "<port>: the stream stopped: no byte for ... s (silence_s ...); the stream was
                re-requested ... s into the stall, in vain (...)". The wheels are stopped.
disconnect      the next read fails: DeviceError "<port>: serial port failed: ... (device
                disconnected ...)" within a read (ms); the port is closed; ``send_safe`` and
                ``close`` do nothing, ``open``/``rescue`` raise "cannot open serial port". A
                real robot in Safe mode keeps its last wheel speeds: nothing on the host can
                reach it (the OI has no command watchdog).
silent          as a long delay: one re-request at ``silence_s / 2`` (its Drive Direct (0, 0)
                still reaches the robot, which hears), then DeviceError "... the stream
                stopped ... in vain (the robot is silent, off or unpowered)" at ``silence_s``;
                ``send_safe`` still lands.
wheel_drop      in Safe mode the OI goes Passive and stops the motors; the frames show both
                wheel drops and the driver counts a ``passive_transitions``; the env's safety
                filter turns every command into the stop command and the tasks' ``wheel_drop``
                termination ends the episode (reason "wheel drop"). No DeviceError.
stream_stop     the stall re-requests the stream once at ``silence_s / 2`` (``retries``, with
                Drive Direct (0, 0)); the robot resumes and the run goes on. A robot that does
                not resume (it went Off): the DeviceError of ``silent``.
==============  ==========================================================================

The older options and hooks stay (callable from any thread; :attr:`Create2Server.lock` guards
the arena, ``with server.lock: server.arena...`` to read or change it):

* ``corrupt_rate``: probability per streamed byte of one flipped bit (``corrupted_bytes``; the
  frames only, replies never: narrower than ``corrupt``); ``drop_rate``: of a lost *byte*
  (``dropped_bytes``; ``drop`` loses whole messages). Both act from the start, armed or not.
* :meth:`Create2Server.pause_stream`: send no frame for a while (the robot streams on, the bytes
  are lost: odometry is still cleared); :meth:`Create2Server.silence`: an alias of the
  ``silent`` fault, at once.
* :meth:`Create2Server.inject_wheel_drop`: the robot is lifted (in Safe mode: -> Passive).

Records: ``commands`` lists ``(monotonic_t, Command)`` of every command received (``--log``
appends ``t,name,args...`` lines, flushed); ``slots`` holds ``(send time, Drive Direct commands
received since the previous frame)`` of the newest frames; with ``record_frames``,
``sent_frames`` keeps ``(frame as built, bytes sent)``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import random
import select
import subprocess
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator, Mapping, Sequence
from typing import IO

import numpy as np

from taskforge.devices.create2 import protocol as oi
from taskforge.devices.create2.arena import ArenaParams, Create2Arena
from taskforge.devices.create2.sim import PROTOCOL_NAMES
from taskforge.devices.faults import Fault, FaultInjector, add_fault_argument
from taskforge.devices.serving import OneLineParser as _Parser
from taskforge.devices.serving import PtyServer, serve_module, serve_until_stopped
from taskforge.devices.serving import UsageError as _UsageError
from taskforge.errors import DeviceError
from taskforge.runtime.clock import monotonic, sleep_until

PROG = "taskforge sim create2"
MODULE = "taskforge.devices.create2.server"
SPIN_S = 0.0003
MAX_SLOTS = 1 << 16  # frame records kept (the newest): about 16 min at 15 ms
MAX_RECORDED = 1 << 16  # frames kept with record_frames
#: What the simulated robot prints after Reset (the real one prints its bootloader and firmware
#: versions, then the battery's zero current; the lines here are of that kind, not a copy).
BANNER = (
    b"bl-start\r\n"
    b"STR730\r\n"
    b"bootloader id: #x47186549 82ECCFFF\r\n"
    b"Roomba by iRobot!\r\n"
    b"taskforge-sim create2\r\n"
    b"battery-current-zero 252\r\n"
)
#: Commands a robot in Off mode heeds (it only listens for Start; Reset always reboots it).
_OFF_COMMANDS = frozenset({oi.START, oi.RESET, oi.STOP})
#: Every packet name the codec knows, at 0: the arena's values are laid over it.
_ZERO_VALUES = {spec.name: 0 for spec in oi.PACKETS.values()}
_ODOMETRY_IDS = frozenset({19, 20})
#: Device faults of the Create 2 (``--fault NAME@T``), on top of the shared link faults.
DEVICE_FAULTS: dict[str, str] = {
    "wheel_drop": "the robot is lifted: both wheel drops set, Safe -> Passive, motors stop "
                  "(wheel_drop@T)",
    "stream_stop": "the robot stops streaming on its own (as when it goes Off) but still reads "
                   "its line; a Stream or Resume Stream restarts it (stream_stop@T)",
}


def _clears_odometry(ids: Sequence[int]) -> bool:
    return any(m in _ODOMETRY_IDS for pid in ids for m in oi.members(pid))


class Create2Server(PtyServer):
    """Serve one simulated Create 2 on a pty in real time (see the module docstring)."""

    _thread_name = "create2-server"

    def __init__(
        self,
        *,
        seed: int = 0,
        x_m: float = 0.3,
        y_m: float = 0.38,
        heading_deg: float = 0.0,
        dead_sensors: Sequence[int] = (),
        corrupt_rate: float = 0.0,
        drop_rate: float = 0.0,
        boot_s: float = 0.0,
        baud: int = oi.DEFAULT_BAUD,
        period: float = oi.STREAM_PERIOD_S,
        log_path: str | os.PathLike | None = None,
        record_frames: bool = False,
        banner: bytes = BANNER,
        faults: Sequence[Fault] = (),
    ):
        for name, rate in (("corrupt_rate", corrupt_rate), ("drop_rate", drop_rate)):
            if not (isinstance(rate, (int, float)) and 0.0 <= rate <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {rate!r}")
        if not (isinstance(boot_s, (int, float)) and 0.0 <= boot_s <= 60.0):
            raise ValueError(f"boot_s must be seconds in [0, 60], got {boot_s!r}")
        if baud not in (oi.DEFAULT_BAUD, 19200):
            raise ValueError(f"baud must be 115200 or 19200, got {baud!r}")
        if not (isinstance(period, (int, float)) and 0.001 <= period <= 1.0):
            raise ValueError(f"period must be in [0.001, 1] s, got {period!r}")
        for name, v in (("x_m", x_m), ("y_m", y_m), ("heading_deg", heading_deg)):
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"{name} must be a finite number, got {v!r}")
        dead = tuple(dead_sensors)
        if len(set(dead)) != len(dead):
            raise ValueError(f"dead_sensors must be distinct indices 0..5, got {list(dead)}")
        params = ArenaParams(dead_sensors=dead)  # ValueError for indices outside 0..5
        rng = np.random.default_rng([int(seed), 0])
        # ValueError if the pose overlaps a wall or the dock.
        self.arena = Create2Arena(params, rng, x=float(x_m), y=float(y_m),
                                  heading=math.radians(heading_deg))
        self.seed = int(seed)
        #: the ``--fault`` faults (armed by the first command byte received)
        self.faults = FaultInjector(faults, DEVICE_FAULTS, seed=self.seed)
        #: whether a ``disconnect`` fault closed the pty master (for good)
        self.disconnected = False
        self.corrupt_rate, self.drop_rate = float(corrupt_rate), float(drop_rate)
        self.boot_s = float(boot_s)
        self.baud = baud
        self.period = float(period)
        self.capacity = oi.stream_capacity(baud, self.period)
        self.banner = bytes(banner)
        self.log_path = log_path
        self.path: str | None = None
        self.lock = threading.RLock()
        #: ``(monotonic arrival time, Command)`` of every command received
        self.commands: list[tuple[float, oi.Command]] = []
        self.slots: deque[tuple[float, int]] = deque(maxlen=MAX_SLOTS)
        self.sent_frames: deque[tuple[bytes, bytes]] | None = (
            deque(maxlen=MAX_RECORDED) if record_frames else None)
        #: the streamed packet list (None: no stream set up) and whether it is paused
        self.stream_ids: tuple[int, ...] | None = None
        self.stream_paused = False
        #: the exception that ended the server thread, if one did
        self.error: BaseException | None = None
        self.ticks = self.frames = self.replies = self.resets = 0
        self.refused_streams = self.ignored_commands = self.late_ticks = 0
        self.corrupted_bytes = self.dropped_bytes = self.overflow_bytes = 0
        self.notes: deque[str] = deque(maxlen=100)
        self._counts: Counter[str] = Counter()
        self._drives_since_frame = 0
        self._boot_until = -math.inf
        self._paused_until = -math.inf
        self._stream_stopped = False  # the stream_stop fault: until Stream / Resume Stream
        self._held: list[bytes] = []  # messages held by a delay burst, in order
        self._held_until = -math.inf
        self._reader = oi.CommandReader()
        self._rng = random.Random(f"create2-wire-{self.seed}")
        self._log: IO[str] | None = None
        self._fds: list[int] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # -- lifecycle ----------------------------------------------------------------------------


    @property
    def streaming(self) -> bool:
        """True while a stream is set up and not paused by a Pause command."""
        return self.stream_ids is not None and not self.stream_paused

    def stats(self) -> dict:
        """Counters (plain JSON types)."""
        with self.lock:
            a = self.arena
            return {
                "ticks": self.ticks, "frames": self.frames, "replies": self.replies,
                "commands": len(self.commands), "command_counts": dict(self._counts),
                "unknown_bytes": self._reader.stats.unknown_bytes,
                "ignored_commands": self.ignored_commands,
                "refused_streams": self.refused_streams, "resets": self.resets,
                "corrupted_bytes": self.corrupted_bytes, "dropped_bytes": self.dropped_bytes,
                "overflow_bytes": self.overflow_bytes, "late_ticks": self.late_ticks,
                "oi_mode": a.oi_mode, "docked": a.docked, "seek_result": a.seek_result,
                "stream_ids": list(self.stream_ids) if self.stream_ids else None,
                "stream_paused": self.stream_paused,
                "pose": [a.x, a.y, a.heading],
                "error": None if self.error is None else repr(self.error),
                "disconnected": self.disconnected, "stream_stopped": self._stream_stopped,
                "faults": self.faults.stats(),
            }  # fmt: skip

    # -- test hooks ---------------------------------------------------------------------------
    def pause_stream(self, seconds: float) -> None:
        """Send no frame for ``seconds`` from now (0 resumes at once): the frames are lost on
        the wire, the arena runs on and commands are still executed and answered."""
        with self.lock:
            self._paused_until = monotonic() + seconds

    def silence(self) -> None:
        """Send nothing any more, ever (frames, replies, banner): a broken TX line. Commands
        are still received, executed and logged. An alias of ``inject(Fault("silent"))``,
        in effect at once."""
        with self.lock:
            now = monotonic()
            self.faults.arm(now)  # at once, client or not
            self.faults.add(Fault("silent"), now=now)
            self._apply_due(now)

    def inject(self, fault: Fault) -> None:
        """Add ``fault`` while serving; its ``at_s`` counts from this call (see
        :meth:`FaultInjector.add`). A one-shot fault takes effect at the next tick."""
        self.faults.add(fault)

    def inject_wheel_drop(self, left: bool = True, right: bool = True) -> None:
        """Lift the robot (``False, False`` puts it down again); in Safe mode the next tick
        switches to Passive and stops the motors."""
        with self.lock:
            self.arena.set_wheel_drop(left, right)

    # -- the loop -----------------------------------------------------------------------------
    def _serve(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # recorded for the owner: the robot has stopped
            self.error = exc
            self._note(f"server thread failed: {type(exc).__name__}: {exc}")
            raise

    def _loop(self) -> None:
        period = self.period
        t0, k = monotonic(), 0
        while not self._stop.is_set():
            k += 1
            deadline = t0 + k * period
            if monotonic() > deadline + period:  # fell behind: re-phase, do not burst
                self.late_ticks += 1
                t0, k = monotonic(), 1
                deadline = t0 + period
            if not self._poll_until(deadline - SPIN_S):
                return
            sleep_until(deadline, SPIN_S)
            with self.lock:
                self._tick(monotonic())
            if self.disconnected:
                return

    def _poll_until(self, until: float) -> bool:
        """Execute commands as they arrive until ``until``; False once stopped."""
        master, wake_r = self._fds[0], self._fds[2]
        while True:
            left = until - monotonic()
            if left <= 0:
                return True
            try:
                ready, _, _ = select.select([master, wake_r], [], [], left)
            except (OSError, ValueError):
                return False
            if self._stop.is_set():
                return False
            if master not in ready:
                continue
            try:
                data = os.read(master, 4096)
            except BlockingIOError:
                continue
            except OSError:  # EIO without a slave: never spin on it
                time.sleep(min(left, 0.005))
                continue
            now = monotonic()
            with self.lock:
                if data:
                    self.faults.arm(now)  # the first contact of a client
                    self._apply_due(now)  # a fault due now acts on these commands' replies
                    if self.disconnected:
                        return False
                    for command in self._reader.feed(data):
                        self._on_command(command, now)
                self._apply_due(now)
            if self.disconnected:
                return False

    def _tick(self, now: float) -> None:
        self.ticks += 1
        self._apply_due(now)
        if self.disconnected:
            return
        self._flush_held(now)
        self.arena.step(self.period)
        ids = self.stream_ids
        if ids is None or self.stream_paused or self._stream_stopped:
            return
        frame = oi.encode_frame(ids, self._values(clear=True))
        self.frames += 1
        self.slots.append((now, self._drives_since_frame))
        self._drives_since_frame = 0
        if now < self._paused_until:
            return
        sent = self._emit(self._garble(frame), now)
        if sent is not None and self.sent_frames is not None:
            self.sent_frames.append((frame, sent))

    # -- commands -----------------------------------------------------------------------------
    def _on_command(self, cmd: oi.Command, now: float) -> None:
        op, args = cmd
        name = oi.OPCODE_NAMES[op]
        self.commands.append((now, cmd))
        self._counts[name] += 1
        if op == oi.DRIVE_DIRECT:
            self._drives_since_frame += 1
        if self._log is not None:
            with contextlib.suppress(ValueError, OSError):  # closed by stop() meanwhile
                self._log.write(",".join((f"{now:.6f}", name, *map(str, args))) + "\n")
        arena = self.arena
        if now < self._boot_until or (arena.oi_mode == oi.OFF and op not in _OFF_COMMANDS):
            self.ignored_commands += 1
            return
        if op == oi.START:
            arena.start()
        elif op == oi.RESET:
            arena.reset()
            self._end_stream()
            self.resets += 1
            self._boot_until = now + self.boot_s
            self._send(self.banner)
        elif op == oi.STOP:
            arena.stop()
            self._end_stream()
        elif op == oi.SAFE:
            arena.safe()
        elif op == oi.FULL:
            arena.full()
        elif op == oi.DRIVE_DIRECT:
            arena.drive_direct(args[0], args[1])
        elif op == oi.DRIVE:
            arena.drive(args[0], args[1])
        elif op == oi.SEEK_DOCK:
            arena.seek_dock()
        elif op in (oi.SENSORS, oi.QUERY_LIST):
            self._reply(args)
        elif op == oi.STREAM:
            self._stream(args)
        elif op == oi.PAUSE_RESUME:
            if args[0] == 0:
                self.stream_paused = True
            elif args[0] == 1 and self.stream_ids is not None:
                self.stream_paused = self._stream_stopped = False

    def _end_stream(self) -> None:
        self.stream_ids = None
        self.stream_paused = self._stream_stopped = False

    def _known(self, ids: Sequence[int], what: str) -> bool:
        unknown = [pid for pid in ids if pid not in oi.KNOWN_IDS]
        if unknown:
            self.ignored_commands += 1
            self._note(f"ignored {what} of unknown packet ids {unknown}")
        return not unknown

    def _reply(self, ids: Sequence[int]) -> None:
        if not ids or not self._known(ids, "a request"):
            return
        reply = oi.encode_query(ids, self._values(clear=_clears_odometry(ids)))
        self.replies += 1
        self._emit(reply, monotonic())

    def _stream(self, ids: tuple[int, ...]) -> None:
        if not ids:  # n = 0: nothing to stream
            self._end_stream()
            return
        if not self._known(ids, "a stream"):
            return
        size = oi.frame_size(ids)
        if size > self.capacity or size - 3 > 0xFF:
            self.refused_streams += 1
            self._note(f"refused a stream of {size} bytes per frame: at most {self.capacity} "
                       f"fit in one {self.period * 1000:g} ms slot at {self.baud} baud")
            return
        self.stream_ids = tuple(ids)
        self.stream_paused = self._stream_stopped = False

    def _values(self, *, clear: bool) -> dict[str, int]:
        """Every packet's value under the codec's names (arena values over zeros)."""
        arena = self.arena
        values = dict(_ZERO_VALUES)
        sensed = arena.sensors() if clear else arena.peek()
        for key, value in sensed.items():
            values[PROTOCOL_NAMES[key]] = value
        right, left = arena.requested_mm_s
        values["requested_velocity"] = int((right + left) / 2)
        values["stream_packets"] = min(108, len(self.stream_ids or ()))
        return values

    # -- faults -------------------------------------------------------------------------------
    def _apply_due(self, now: float) -> None:
        """Start the one-shot faults that are due (called with the lock, every tick and every
        wake-up of the command wait)."""
        for kind in self.faults.due(now):
            if kind == "disconnect":
                self._disconnect()
            elif kind == "wheel_drop":
                self.inject_wheel_drop()
            elif kind == "stream_stop":
                self._stream_stopped = True
            self._note(f"fault {kind} started")  # "silent": FaultInjector.silent, in _send

    def _disconnect(self) -> None:
        """Close the pty master, as a pulled USB cable: reads on the slave fail with EIO. The
        slave end stays open here until :meth:`stop`, so its number is not reused meanwhile."""
        if self.disconnected or not self._fds:
            return
        self.disconnected = True
        master, self._fds[0] = self._fds[0], -1  # stop() must not close a reused number
        self._held.clear()
        with contextlib.suppress(OSError):
            os.close(master)

    def _emit(self, data: bytes, now: float) -> bytes | None:
        """Send one message the driver reads (a frame, a reply) through the link faults:
        drop, corrupt, then hold during a delay burst. Returns the bytes sent or held, None if
        the message was lost (or the robot is silent)."""
        if self.faults.silent or self.disconnected:
            return None
        if self.faults.drops(now):
            return None
        data = self.faults.garble(data, now)
        until = self.faults.hold_until(now)
        if until is not None or self._held:
            self._held.append(data)
            self._held_until = max(self._held_until, until if until is not None else now)
            self._flush_held(now)
        else:
            self._send(data)
        return data

    def _flush_held(self, now: float) -> None:
        """Write the messages a delay burst held, together and in order, once it is over."""
        if self.faults.silent:  # silent for good: what was held is never sent
            self._held.clear()
            return
        if not self._held or now < self._held_until or self.faults.hold_until(now) is not None:
            return
        held, self._held = self._held, []
        self.faults.count_delayed(len(held))
        self._send(b"".join(held))

    # -- the wire -----------------------------------------------------------------------------
    def _send(self, data: bytes) -> None:
        """Write without waiting: bytes nobody reads are lost once the pty is full (as on a
        wire, the robot does not wait for its host)."""
        if self.faults.silent or self.disconnected or not data or not self._fds:
            return
        try:
            sent = os.write(self._fds[0], data)
        except (BlockingIOError, OSError):
            sent = 0
        self.overflow_bytes += len(data) - sent

    def _note(self, text: str) -> None:
        self.notes.append(text)
        log = self._log
        if log is not None:
            with contextlib.suppress(ValueError, OSError):
                log.write(f"{monotonic():.6f},#,{text}\n")


# -- CLI ------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description=(
        "Serve a simulated iRobot Create 2 (Open Interface, in its walled arena with a Home "
        "Base) on a pty. Prints the pty path on the first line."))
    p.add_argument("--seed", type=int, default=0, help="seed of the arena noise and the faults")
    p.add_argument("--x", type=float, default=0.3, help="start position x, m (default 0.3)")
    p.add_argument("--y", type=float, default=0.38, help="start position y, m (default 0.38)")
    p.add_argument("--heading-deg", type=float, default=0.0, help="start heading, degrees CCW")
    p.add_argument("--dead-sensors", default="",
                   help="light-bump sensors that read 0, comma separated (0 L .. 5 R)")
    p.add_argument("--corrupt-rate", type=float, default=0.0,
                   help="P(one flipped bit) per streamed byte")
    p.add_argument("--drop-rate", type=float, default=0.0, help="P(lost) per streamed byte")
    p.add_argument("--boot-s", type=float, default=0.0,
                   help="seconds after Reset during which commands are ignored")
    p.add_argument("--baud", type=int, default=oi.DEFAULT_BAUD,
                   help="baud rate the stream budget is computed for (115200 or 19200)")
    p.add_argument("--log", default=None, help="append 't_s,command,args...' per command")
    p.add_argument("--stats", default=None, help="write the counters as JSON at exit")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop when the process that started this one exits")
    add_fault_argument(p, DEVICE_FAULTS)
    return p


def _dead_sensors(text: str) -> tuple[int, ...]:
    if not text.strip():
        return ()
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise _UsageError(f"--dead-sensors: expected indices 0..5, comma separated, found "
                          f"{text!r}") from None


#: Constructor argument -> its flag, for error messages.
_FLAGS = {"corrupt_rate": "--corrupt-rate", "drop_rate": "--drop-rate", "boot_s": "--boot-s",
          "baud": "--baud", "x_m": "--x", "y_m": "--y", "heading_deg": "--heading-deg",
          "dead_sensors": "--dead-sensors", "ArenaParams.dead_sensors": "--dead-sensors"}


def _flagged(message: str) -> str:
    for name, flag in _FLAGS.items():
        if message.startswith(name + " ") or message.startswith(name + ":"):
            return f"{flag}: {message[len(name):].lstrip(' :')}"
    if message.startswith("start pose"):
        return f"--x/--y: {message}"
    return message


def main(argv: list[str] | None = None) -> int:
    """``taskforge sim create2``: print the pty path, serve until SIGINT/SIGTERM or
    --duration."""
    try:
        args = _parser().parse_args(argv)
        if args.duration is not None and not args.duration >= 0:
            raise _UsageError(f"--duration: expected seconds >= 0, found {args.duration}")
        if args.stats and not os.path.isdir(os.path.dirname(os.path.abspath(args.stats))):
            raise _UsageError(f"--stats: no directory for {args.stats}")
        if args.log is not None:
            try:
                open(args.log, "a").close()
            except OSError as exc:
                raise _UsageError(f"--log: cannot append to {args.log}: {exc.strerror}") from exc
        try:
            server = Create2Server(
                seed=args.seed, x_m=args.x, y_m=args.y, heading_deg=args.heading_deg,
                dead_sensors=_dead_sensors(args.dead_sensors), corrupt_rate=args.corrupt_rate,
                drop_rate=args.drop_rate, boot_s=args.boot_s, baud=args.baud,
                log_path=args.log, faults=args.fault,
            )  # fmt: skip
        except ValueError as exc:
            raise _UsageError(_flagged(str(exc))) from None
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except _UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2

    def stop() -> None:
        server.stop()
        if args.stats:
            _write_stats(server.stats(), args.stats)

    serve_until_stopped(server.start, stop, duration=args.duration,
                        exit_with_parent=args.exit_with_parent,
                        failed=lambda: server.error is not None or server.disconnected)
    s = server.stats()
    print(f"{PROG}: stopped after {s['frames']} frames, {s['commands']} commands, "
          f"{s['replies']} replies", file=sys.stderr)
    if server.error is not None:
        print(f"{PROG}: error: server thread failed: {server.error!r}", file=sys.stderr)
        return 1
    return 0


def _write_stats(data: Mapping, path: str) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f)
    os.replace(tmp, path)


@contextlib.contextmanager
def serve_subprocess(
    args: Sequence[str] = (), timeout: float = 10.0
) -> Iterator[tuple[str, subprocess.Popen]]:
    """Run ``python -m taskforge.devices.create2.server --exit-with-parent *args``; yield
    ``(pty_path, process)``. The child is always terminated on exit (SIGTERM, then SIGKILL after
    ``timeout``). Raises :class:`DeviceError` if no pty path comes within ``timeout`` seconds
    (the child's last stderr line, e.g. a bad option, is in the message)."""
    with serve_module(MODULE, PROG, args, timeout, "pty path") as (line, proc):
        if not line.startswith("/"):
            raise DeviceError(PROG, f"unexpected first line {line!r} (expected a pty path)")
        yield line, proc


if __name__ == "__main__":
    raise SystemExit(main())
