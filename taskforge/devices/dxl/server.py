"""A simulated MX-64 (Protocol 1.0) behind the real wire protocol, on a virtual serial port.

:class:`DxlServer` serves the simulated firmware (:mod:`taskforge.devices.dxl.firmware`) in real
time on a pty so that the real driver, ``serial.Serial`` or any other tool can talk to it;
:func:`main` is the ``taskforge sim dxl`` CLI and :func:`serve_subprocess` runs that CLI as a child
process (for tests that must survive a SIGKILL of the client). Its model advances on every
wake-up of the server thread (at least every ``SELECT_TIMEOUT_S``).

Fault injection (:mod:`taskforge.devices.faults`; ``--fault SPEC``, repeatable, or
``DxlServer(faults=...)`` and :meth:`DxlServer.inject` while serving). The injector is armed by
the first request with a valid checksum; one-shot faults are polled on every wake-up and before
every request is handled. Link faults act on the status packets (what the driver reads); the
requests are always read, executed and their Goal Torque writes logged in ``commands``.

What each fault leads to with the real :class:`~taskforge.devices.dxl.driver.DxlDriver` (and so
on the wall clock, where the device loop turns the driver's DeviceError into the env's, with the
same text, after writing goal torque 0):

``corrupt=RATE``
    Bit flips in the replies. The driver's framer rejects every packet whose checksum fails
    (``checksum_errors``; a flipped LEN is a ``timeout``), the plausibility checks the rare
    corrupted block that still passes it (``implausible``); none is passed on as data. The
    cycle returns None and goes on; "no valid status packet from id 1 for N consecutive reads
    (last: checksum error)" if N = ``max_failures`` fail in a row.
``drop=RATE``
    Whole replies lost: a ``timeout`` per lost READ reply (a lost WRITE acknowledgement is
    counted but does not fail the cycle); after ``safe_after`` (3) failures in a row the driver
    writes goal torque 0 blind on every failing cycle; at ``max_failures``: "no valid status
    packet from id 1 for N consecutive reads (last: timeout)", naming the port.
``delay=LEN[/EVERY]``
    Replies held for the burst, then written together: the driver times out meanwhile (as for
    ``drop``), and the backlog is refused when it comes (``late_replies``: bytes waiting before
    a READ, or queued behind a reply received after a timeout), so no stale block passes for a
    fresh one. A burst longer than ``max_failures`` cycles ends as ``drop=1`` does.
``disconnect``
    The pty master is closed (a pulled USB adapter) and the server stops (the CLI exits 0):
    the next read or write fails, "device on PORT: serial port failed: ..." at once.
``silent``
    Nothing is written any more; requests are still executed, so the driver's blind goal torque
    0 writes (from the 3rd failed cycle) reach the servo. After ``max_failures`` cycles: "no
    valid status packet from id 1 for N consecutive reads (last: timeout)".
``overheat`` / ``overload``
    The Overheating (0x04) / Overload (0x20) bit in every status packet and, as the MX-64's
    default Shutdown (18) = 36 has both, the Alarm Shutdown: torque off (latched; Goal Torque
    writes are accepted but do not move the horn). The driver confirms the bit on two block
    reads in a row (one could be a corrupted packet that passed the checksum), writes goal
    torque 0 and raises "id 1 reports overheating (status error byte 0x04, 2 reads in a row):
    its alarm shutdown turned the torque off; goal torque 0 written. ..." (``overload``
    likewise), two cycles after the onset; at :meth:`DxlDriver.open` when already present. A
    bit the Shutdown register does not have is passed on in the packet's ``error`` field only.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import random
import select
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from typing import IO

from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl.firmware import (
    INTERBYTE_TIMEOUT_S,
    ControlTable,
    InstructionFramer,
    check_option,
    checksum_ok,
)
from taskforge.devices.dxl.model import MX64Model, MX64Params
from taskforge.devices.faults import Fault, FaultInjector, add_fault_argument
from taskforge.devices.serving import OneLineParser as _Parser
from taskforge.devices.serving import PtyServer, serve_module, serve_until_stopped
from taskforge.devices.serving import UsageError as _UsageError
from taskforge.errors import ConfigError

SELECT_TIMEOUT_S = 0.05
PROG = "taskforge sim dxl"
MODULE = "taskforge.devices.dxl.server"

#: Device faults of the MX-64 (``--fault NAME@T``), on top of the shared link faults.
DEVICE_FAULTS: dict[str, str] = {
    "overheat": "the servo is over its temperature limit: Overheating bit (0x04) in every "
                "status, torque off by the Alarm Shutdown (overheat@T)",
    "overload": "the servo reports an overload: Overload bit (0x20) in every status, torque "
                "off by the Alarm Shutdown (overload@T)",
}


class DxlServer(PtyServer):
    """Serve one simulated MX-64 on a pty in real time, from a background thread.

    Counters: ``requests`` (frames with a valid checksum received, answered or not),
    ``bad_checksums``, ``replies`` (status packets built to be sent, before the link faults;
    not those a silent servo withholds), ``corrupted_bytes`` and ``dropped_bytes`` (of the
    legacy per-byte ``corrupt_rate`` / ``drop_rate``), ``overflow_bytes`` (reply bytes lost
    because nobody read the pty); ``commands`` lists ``(monotonic_t, goal_current_ma)`` of every
    accepted Goal Torque write, whatever the faults. ``faults`` is the :class:`FaultInjector`
    of the ``faults`` given (armed by the first request with a valid checksum; see the module
    docstring) and ``disconnected`` tells whether a ``disconnect`` fault closed the pty.

    Older options, kept: ``corrupt_rate`` (P(bit flip) per reply byte, from the start; may be
    changed while serving), ``drop_rate`` (P(loss) per reply *byte*: truncated packets, unlike
    the ``drop`` fault that loses whole ones), ``no_reply_after`` (silent ``S`` seconds after
    :meth:`start`, where ``silent@T`` counts from the first request) and ``overheat`` (an alias
    of the fault ``overheat@0``). With ``record_replies`` every reply is kept in ``reply_log``
    as ``(reply as built, bytes sent)`` for fault benchmarks (``sent`` is empty for a dropped
    reply).
    """

    _thread_name = "dxl-server"

    def __init__(
        self,
        *,
        dxl_id: int = 1,
        seed: int = 0,
        position_rad: float = 0.0,
        ambient_c: float | None = None,
        corrupt_rate: float = 0.0,
        drop_rate: float = 0.0,
        no_reply_after: float | None = None,
        overheat: bool = False,
        log_path: str | os.PathLike | None = None,
        record_replies: bool = False,
        faults: Sequence[Fault] = (),
    ):
        valid_id = isinstance(dxl_id, int) and 0 <= dxl_id <= p1.MAX_ID
        check_option("dxl_id", valid_id, "0..253", dxl_id)
        for name, rate in (("corrupt_rate", corrupt_rate), ("drop_rate", drop_rate)):
            check_option(name, 0.0 <= rate <= 1.0, "a probability in [0, 1]", rate)
        check_option("position_rad", math.isfinite(position_rad), "a finite angle", position_rad)
        if ambient_c is not None:
            check_option("ambient_c", math.isfinite(ambient_c), "a finite temperature", ambient_c)
        if no_reply_after is not None:
            check_option("no_reply_after", no_reply_after >= 0, "seconds >= 0", no_reply_after)
        params = MX64Params()
        if ambient_c is not None:
            params = dataclasses.replace(params, ambient_c=float(ambient_c))
        model = MX64Model(params, position_rad=float(position_rad))
        self.table = ControlTable(model, dxl_id=dxl_id, on_goal_torque=self._on_goal_torque)
        self.seed = int(seed)
        legacy = (Fault("overheat"),) if overheat else ()
        self.faults = FaultInjector((*legacy, *faults), DEVICE_FAULTS, seed=self.seed)
        self.disconnected = False
        self.corrupt_rate, self.drop_rate = float(corrupt_rate), float(drop_rate)
        self.no_reply_after = no_reply_after
        self.log_path = log_path
        self.path: str | None = None
        self.commands: list[tuple[float, float]] = []
        self.reply_log: list[tuple[bytes, bytes]] | None = [] if record_replies else None
        self.requests = self.bad_checksums = self.replies = 0
        self.corrupted_bytes = self.dropped_bytes = self.overflow_bytes = 0
        self.lock = threading.Lock()
        self._rng = random.Random(seed)
        self._held: list[bytes] = []  # replies held by a delay burst, in order
        self._log: IO[str] | None = None
        self._fds: list[int] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._deadline = math.inf

    # -- lifecycle ----------------------------------------------------------------------------
    def _on_start(self, now: float) -> None:
        self.table.advance(now)
        if self.no_reply_after is not None:
            self._deadline = now + self.no_reply_after

    def inject(self, fault: Fault) -> None:
        """Add ``fault`` while serving; its ``at_s`` counts from this call. A one-shot fault
        (disconnect, silent, overheat, overload) takes effect at the next wake-up of the server
        thread (within ``SELECT_TIMEOUT_S``) or the next request, whichever comes first."""
        self.faults.add(fault)

    def stats(self) -> dict:
        """Counters and fault figures (what ``--stats FILE`` writes at exit)."""
        with self.lock:
            return {
                "requests": self.requests, "replies": self.replies,
                "bad_checksums": self.bad_checksums, "corrupted_bytes": self.corrupted_bytes,
                "dropped_bytes": self.dropped_bytes, "overflow_bytes": self.overflow_bytes,
                "commands": len(self.commands), "held_replies": len(self._held),
                "disconnected": self.disconnected,
                "overheated": self.table.overheated, "overloaded": self.table.overloaded,
                "shutdown_latched": self.table.shutdown_latched,
                "faults": self.faults.stats(),
            }  # fmt: skip

    # -- serving ------------------------------------------------------------------------------
    def _serve(self) -> None:
        master, wake_r = self._fds[0], self._fds[2]
        framer = InstructionFramer()
        last_rx = 0.0
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([master, wake_r], [], [], self._wait_s())
            except (OSError, ValueError):
                return
            now = time.monotonic()
            frames: list[bytes] = []
            if master in ready:
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError:  # EIO without a slave: never spin on it
                    time.sleep(SELECT_TIMEOUT_S)
                    data = b""
                if data:
                    last_rx = now
                    frames = framer.feed(data)
            elif framer.pending and now - last_rx > INTERBYTE_TIMEOUT_S:
                frames = framer.expire()
            with self.lock:
                self.table.advance(now)
                self._poll_faults(now)
                for frame in frames:
                    if self.disconnected:
                        break
                    self._on_frame(master, frame, now)
                if not self.disconnected:
                    self._flush_held(master, now)
            if self.disconnected:
                return

    def _wait_s(self) -> float:
        """The select timeout: wake up when a delay burst holding replies ends."""
        if not self._held:
            return SELECT_TIMEOUT_S
        until = self.faults.hold_until()
        left = 0.0 if until is None else until - time.monotonic()
        return min(SELECT_TIMEOUT_S, max(0.0, left))

    def _on_frame(self, master: int, frame: bytes, now: float) -> None:
        if checksum_ok(frame):
            self.requests += 1
            self.faults.arm(now)  # the first contact of a client
            self._poll_faults(now)
            if self.disconnected:
                return
        else:
            self.bad_checksums += 1
        reply = self.table.handle_frame(frame, now)
        if reply is None or now >= self._deadline or self.faults.silent:
            return
        delay = self.table.return_delay_s
        if delay > 0.0:
            time.sleep(delay)
        self.replies += 1
        self._emit(master, reply, now)

    def _emit(self, master: int, reply: bytes, now: float) -> None:
        """Send one status packet through the link faults: drop, corrupt, hold (delay). Only
        the messages that reach the wire are garbled (and counted as corrupted)."""
        if self.faults.drops(now):
            if self.reply_log is not None:
                self.reply_log.append((reply, b""))
            return
        sent = self.faults.garble(self._garble(reply), now)
        if self.reply_log is not None:
            self.reply_log.append((reply, sent))
        if self.faults.hold_until(now) is not None or self._held:
            self._held.append(sent)  # a stalled link: written when the burst ends
            self.faults.count_delayed()
            return
        self._write_reply(master, sent)

    def _flush_held(self, master: int, now: float) -> None:
        """Write the replies a delay burst held, together and in order, once it is over."""
        if self._held and self.faults.hold_until(now) is None:
            held, self._held = self._held, []
            self._write_reply(master, b"".join(held))

    def _poll_faults(self, now: float) -> None:
        """Start the one-shot faults that are due (with the lock; every wake-up and request)."""
        for kind in self.faults.due(now):
            if kind == "overheat":
                self.table.force(overheat=True)
            elif kind == "overload":
                self.table.force(overload=True)
            elif kind == "silent":
                self._held.clear()  # nothing is written any more, held replies neither
            elif kind == "disconnect":
                self._disconnect()

    def _disconnect(self) -> None:
        """Close the pty master, as a USB adapter pulled out: reads and writes on the slave
        then fail with EIO (pyserial raises SerialException). For good: the thread stops. The
        server's own slave fd stays open until :meth:`stop`, so no number is reused meanwhile."""
        if self.disconnected or not self._fds:
            return
        self.disconnected = True
        self._held.clear()
        master, self._fds[0] = self._fds[0], -1  # stop() must not close a reused number
        with contextlib.suppress(OSError):
            os.close(master)

    def _on_goal_torque(self, now: float, goal_ma: float) -> None:
        self.commands.append((now, goal_ma))
        if self._log is not None:
            self._log.write(f"{now:.6f},{goal_ma:.1f}\n")
            self._log.flush()


# -- CLI ------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Serve a simulated MX-64 (Protocol 1.0) on a pty.")
    p.add_argument("--id", type=int, default=1, help="servo id (0..253, default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the corruption/drop draws")
    p.add_argument("--position-deg", type=float, default=0.0, help="initial angle, degrees")
    p.add_argument("--ambient-c", type=float, default=None, help="ambient temperature, C")
    p.add_argument("--corrupt-rate", type=float, default=0.0,
                   help="P(bit flip) per reply byte, from the start (see also --fault corrupt=)")
    p.add_argument("--drop-rate", type=float, default=0.0, help="P(drop) per reply byte")
    p.add_argument("--no-reply-after", type=float, default=None,
                   help="go silent S seconds after start (--fault silent@T counts from the "
                        "first request)")
    p.add_argument("--overheat", action="store_true",
                   help="force the overheating condition (the same as --fault overheat)")
    p.add_argument("--log", default=None, help="append 't_s,goal_ma' per Goal Torque write")
    p.add_argument("--stats", default=None, metavar="FILE",
                   help="write the counters and fault figures as JSON to FILE at exit")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop when the process that started this one exits")
    add_fault_argument(p, DEVICE_FAULTS)
    return p


_FLAGS = {"dxl_id": "--id", "position_rad": "--position-deg"}


def main(argv: list[str] | None = None) -> int:
    """``taskforge sim dxl``: print the pty path, serve until SIGINT/SIGTERM or --duration."""
    try:
        args = _parser().parse_args(argv)
        if args.duration is not None and not args.duration >= 0:
            raise _UsageError(f"--duration: expected seconds >= 0, found {args.duration}")
        server = DxlServer(
            dxl_id=args.id, seed=args.seed, position_rad=math.radians(args.position_deg),
            ambient_c=args.ambient_c, corrupt_rate=args.corrupt_rate, drop_rate=args.drop_rate,
            no_reply_after=args.no_reply_after, overheat=args.overheat, log_path=args.log,
            faults=args.fault,
        )  # fmt: skip
        for flag, path, mode in (("--log", args.log, "a"), ("--stats", args.stats, "w")):
            if path is not None:
                try:
                    open(path, mode).close()
                except OSError as exc:
                    raise _UsageError(f"{flag}: cannot write {path}: {exc.strerror}") from exc
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except ConfigError as exc:
        flag = _FLAGS.get(exc.path, "--" + exc.path.replace("_", "-"))
        print(f"{PROG}: error: {flag}: expected {exc.expected}, found {exc.found}", file=sys.stderr)
        return 2
    except _UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    serve_until_stopped(server.start, server.stop, duration=args.duration,
                        exit_with_parent=args.exit_with_parent,
                        failed=lambda: server.disconnected)
    if args.stats is not None:
        _write_stats(args.stats, server.stats())
    why = " (disconnect fault)" if server.disconnected else ""
    print(
        f"{PROG}: stopped{why} after {server.requests} requests, {server.replies} replies, "
        f"{server.bad_checksums} bad checksums",
        file=sys.stderr,
    )
    return 0


def _write_stats(path: str, stats: dict) -> None:
    """Write ``stats`` as JSON, atomically (a reader never sees half a file)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(stats, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


@contextlib.contextmanager
def serve_subprocess(
    args: Sequence[str] = (), timeout: float = 10.0
) -> Iterator[tuple[str, subprocess.Popen]]:
    """Run ``python -m taskforge.devices.dxl.server *args``; yield ``(pty_path, process)``.

    The child is always terminated on exit (SIGTERM, then SIGKILL after ``timeout``).
    Raises :class:`DeviceError` if no path line comes within ``timeout`` seconds.
    """
    with serve_module(MODULE, PROG, args, timeout, "pty path") as (line, proc):
        yield line, proc


if __name__ == "__main__":
    raise SystemExit(main())
