"""A simulated MX-64(2.0) behind the real Protocol 2.0 wire format, on a virtual serial port.

:class:`DxlXServer` serves the firmware emulator (:mod:`taskforge_dynamixel2.firmware`) in real
time on a pty, so that the real driver, ``serial.Serial`` or the ROBOTIS SDK can talk to it;
:func:`main` is ``taskforge sim dxl_x`` (entry point group ``taskforge.simulators``) and
:func:`serve_subprocess` runs it as a child process through taskforge's
:func:`taskforge.devices.serving.serve_module` (so a SIGKILLed client leaves no server behind).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import random
import select
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from typing import IO

from taskforge.devices.serving import OneLineParser as _Parser
from taskforge.devices.serving import PtyServer, serve_module, serve_until_stopped
from taskforge.devices.serving import UsageError as _UsageError

from taskforge_dynamixel2 import protocol as p2
from taskforge_dynamixel2.firmware import (
    INTERBYTE_TIMEOUT_S,
    Firmware,
    InstructionFramer,
    mx64_2_model,
)

SELECT_TIMEOUT_S = 0.05
PROG = "taskforge sim dxl_x"
MODULE = "taskforge_dynamixel2.server"


class DxlXServer(PtyServer):
    """Serve one simulated MX-64(2.0) on a pty in real time, from a background thread.

    Counters: ``requests`` (frames with a valid CRC, answered or not), ``bad_crcs``, ``replies``
    (status packets sent, before garbling), ``corrupted_bytes``, ``dropped_bytes``,
    ``overflow_bytes`` (reply bytes lost because nobody read the pty). ``commands`` lists
    ``(monotonic_t, goal_current_ma)`` of every accepted Goal Current write (and of a zeroing by
    the bus watchdog). After ``no_reply_after`` seconds the servo stops answering (a broken TX
    line: frames are still executed). With ``record_replies`` each reply is kept in
    ``reply_log`` as ``(reply as built, bytes sent)``.
    """

    _thread_name = "dxl-x-server"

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
        _check("dxl_id", isinstance(dxl_id, int) and 0 <= dxl_id <= p2.MAX_ID, "0..252", dxl_id)
        for name, rate in (("corrupt_rate", corrupt_rate), ("drop_rate", drop_rate)):
            _check(name, 0.0 <= rate <= 1.0, "a probability in [0, 1]", rate)
        _check("position_rad", math.isfinite(position_rad), "a finite angle", position_rad)
        if ambient_c is not None:
            _check("ambient_c", math.isfinite(ambient_c), "a finite temperature", ambient_c)
        if no_reply_after is not None:
            _check("no_reply_after", no_reply_after >= 0, "seconds >= 0", no_reply_after)
        self.firmware = Firmware(mx64_2_model(float(position_rad), ambient_c), dxl_id=dxl_id,
                                 force_overheat=overheat, on_goal_current=self._on_goal_current)
        self.corrupt_rate, self.drop_rate = float(corrupt_rate), float(drop_rate)
        self.no_reply_after = no_reply_after
        self.log_path = log_path
        self.path: str | None = None
        self.commands: list[tuple[float, float]] = []
        self.reply_log: list[tuple[bytes, bytes]] | None = [] if record_replies else None
        self.requests = self.bad_crcs = self.replies = 0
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
        self.firmware.advance(now)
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
                except OSError:  # EIO while no slave is open: never spin on it
                    time.sleep(SELECT_TIMEOUT_S)
                    data = b""
                if data:
                    last_rx = now
                    frames = framer.feed(data)
            elif framer.pending and now - last_rx > INTERBYTE_TIMEOUT_S:
                frames = framer.expire()
            with self.lock:
                self.firmware.advance(now)
                for frame in frames:
                    self._on_frame(master, frame, now)

    def _on_frame(self, master: int, frame: bytes, now: float) -> None:
        if p2.crc_ok(frame):
            self.requests += 1
        else:
            self.bad_crcs += 1
        reply = self.firmware.handle_frame(frame, now)
        if reply is None or now >= self._deadline:
            return
        delay = self.firmware.return_delay_s
        if delay > 0.0:
            time.sleep(delay)
        self.replies += 1
        sent = self._garble(reply)
        if self.reply_log is not None:
            self.reply_log.append((reply, sent))
        self._write_reply(master, sent)

    def _on_goal_current(self, now: float, goal_ma: float) -> None:
        self.commands.append((now, goal_ma))
        if self._log is not None:
            self._log.write(f"{now:.6f},{goal_ma:.2f}\n")
            self._log.flush()


class OptionError(ValueError):
    """A server option out of range: ``name``, what was expected and what was found."""

    def __init__(self, name: str, expected: str, found: object):
        self.name, self.expected, self.found = name, expected, found
        super().__init__(f"{name}: expected {expected}, found {found!r}")


def _check(name: str, ok: bool, expected: str, found: object) -> None:
    if not ok:
        raise OptionError(name, expected, found)


# -- CLI ------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog=PROG, description="Serve a simulated MX-64(2.0) (Protocol 2.0) on a pty.")
    p.add_argument("--id", type=int, default=1, help="servo id (0..252, default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the corruption/drop draws")
    p.add_argument("--position-deg", type=float, default=0.0, help="initial angle, degrees")
    p.add_argument("--ambient-c", type=float, default=None, help="ambient temperature, C")
    p.add_argument("--corrupt-rate", type=float, default=0.0, help="P(bit flip) per reply byte")
    p.add_argument("--drop-rate", type=float, default=0.0, help="P(drop) per reply byte")
    p.add_argument("--no-reply-after", type=float, default=None, help="go silent after S seconds")
    p.add_argument("--overheat", action="store_true", help="force the overheating condition")
    p.add_argument("--log", default=None, help="append 't_s,goal_ma' per Goal Current write")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--exit-with-parent", action="store_true",
                   help="stop when the process that started this one exits")
    return p


_FLAGS = {"dxl_id": "--id", "position_rad": "--position-deg"}


def main(argv: list[str] | None = None) -> int:
    """``taskforge sim dxl_x``: print the pty path, serve until SIGINT/SIGTERM or --duration."""
    try:
        args = _parser().parse_args(argv)
        if args.duration is not None and not args.duration >= 0:
            raise _UsageError(f"--duration: expected seconds >= 0, found {args.duration}")
        server = DxlXServer(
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
    except OptionError as exc:
        flag = _FLAGS.get(exc.name, "--" + exc.name.replace("_", "-"))
        print(f"{PROG}: error: {flag}: expected {exc.expected}, found {exc.found}", file=sys.stderr)
        return 2
    except _UsageError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    serve_until_stopped(server.start, server.stop, duration=args.duration,
                        exit_with_parent=args.exit_with_parent)
    print(f"{PROG}: stopped after {server.requests} requests, {server.replies} replies, "
          f"{server.bad_crcs} bad CRCs", file=sys.stderr)
    return 0


@contextlib.contextmanager
def serve_subprocess(args: Sequence[str] = (), timeout: float = 10.0
                     ) -> Iterator[tuple[str, object]]:
    """Run ``python -m taskforge_dynamixel2.server *args``; yield ``(pty_path, process)``.

    The child is always terminated on exit (SIGTERM, then SIGKILL after ``timeout``); a
    :class:`~taskforge.errors.DeviceError` if no path line comes within ``timeout`` seconds.
    """
    with serve_module(MODULE, PROG, args, timeout, "pty path") as (line, proc):
        yield line, proc


if __name__ == "__main__":
    raise SystemExit(main())
