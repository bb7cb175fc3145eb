"""A simulated MX-64 (Protocol 1.0) behind the real wire protocol, on a virtual serial port.

:class:`DxlServer` serves the simulated firmware (:mod:`taskforge.devices.dxl.firmware`) in real
time on a pty so that the real driver, ``serial.Serial`` or any other tool can talk to it;
:func:`main` is the ``taskforge sim dxl`` CLI and :func:`serve_subprocess` runs that CLI as a child
process (for tests that must survive a SIGKILL of the client). Its model advances on every
wake-up of the server thread (at least every ``SELECT_TIMEOUT_S``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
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
from taskforge.devices.serving import OneLineParser as _Parser
from taskforge.devices.serving import PtyServer, serve_module, serve_until_stopped
from taskforge.devices.serving import UsageError as _UsageError
from taskforge.errors import ConfigError

SELECT_TIMEOUT_S = 0.05
PROG = "taskforge sim dxl"
MODULE = "taskforge.devices.dxl.server"


class DxlServer(PtyServer):
    """Serve one simulated MX-64 on a pty in real time, from a background thread.

    Counters: ``requests`` (frames with a valid checksum received, answered or not),
    ``bad_checksums``, ``replies`` (status packets sent, before garbling), ``corrupted_bytes``,
    ``dropped_bytes``, ``overflow_bytes`` (reply bytes lost because nobody read the pty);
    ``commands`` lists ``(monotonic_t, goal_current_ma)`` of every accepted Goal Torque write.
    After ``no_reply_after`` seconds the servo stops answering, as with a broken TX line: frames
    are still read, counted and executed (so a safe command sent afterwards is still logged),
    but no status packet is sent. With ``record_replies`` every reply is kept in
    ``reply_log`` as ``(reply as built, bytes sent)`` for fault benchmarks.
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
        self.table = ControlTable(
            model, dxl_id=dxl_id, force_overheat=overheat, on_goal_torque=self._on_goal_torque
        )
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


    # -- serving ------------------------------------------------------------------------------
    def _serve(self) -> None:
        master, wake_r = self._fds[0], self._fds[2]
        framer = InstructionFramer()
        last_rx = 0.0
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([master, wake_r], [], [], SELECT_TIMEOUT_S)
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
                for frame in frames:
                    self._on_frame(master, frame, now)

    def _on_frame(self, master: int, frame: bytes, now: float) -> None:
        if checksum_ok(frame):
            self.requests += 1
        else:
            self.bad_checksums += 1
        reply = self.table.handle_frame(frame, now)
        if reply is None or now >= self._deadline:
            return
        delay = self.table.return_delay_s
        if delay > 0.0:
            time.sleep(delay)
        self.replies += 1
        sent = self._garble(reply)
        if self.reply_log is not None:
            self.reply_log.append((reply, sent))
        self._send(master, sent)

    def _garble(self, reply: bytes) -> bytes:
        if not (self.corrupt_rate or self.drop_rate):
            return reply
        rng, out = self._rng, bytearray()
        for byte in reply:
            if self.drop_rate and rng.random() < self.drop_rate:
                self.dropped_bytes += 1
                continue
            if self.corrupt_rate and rng.random() < self.corrupt_rate:
                byte ^= 1 << rng.randrange(8)
                self.corrupted_bytes += 1
            out.append(byte)
        return bytes(out)

    def _send(self, master: int, data: bytes) -> None:
        """Write a reply; if nobody reads the pty for 50 ms, the rest is lost (as on a wire)."""
        view = memoryview(data)
        deadline = time.monotonic() + 0.05
        while view:
            try:
                view = view[os.write(master, view) :]
            except BlockingIOError:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                select.select([], [master], [], remaining)
            except OSError:
                break
        self.overflow_bytes += len(view)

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
    p.add_argument("--corrupt-rate", type=float, default=0.0, help="P(bit flip) per reply byte")
    p.add_argument("--drop-rate", type=float, default=0.0, help="P(drop) per reply byte")
    p.add_argument("--no-reply-after", type=float, default=None, help="go silent after S seconds")
    p.add_argument("--overheat", action="store_true", help="force the overheating condition")
    p.add_argument("--log", default=None, help="append 't_s,goal_ma' per Goal Torque write")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop when the process that started this one exits")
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
        )  # fmt: skip
        if args.log is not None:
            try:
                open(args.log, "a").close()
            except OSError as exc:
                raise _UsageError(f"--log: cannot append to {args.log}: {exc.strerror}") from exc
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
                        exit_with_parent=args.exit_with_parent)
    print(
        f"{PROG}: stopped after {server.requests} requests, {server.replies} replies, "
        f"{server.bad_checksums} bad checksums",
        file=sys.stderr,
    )
    return 0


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
