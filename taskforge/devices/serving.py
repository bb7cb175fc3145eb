"""Running a protocol-speaking simulator as a child process (shared by every robot's server).

Each simulator CLI (``taskforge sim <robot>``) prints where it listens on its first stdout line
(a pty path, or a TCP address) and serves until it is signalled, or until its parent exits when
started with ``--exit-with-parent``. :func:`serve_module` starts one, waits for that line and
always ends the child (tests and the wall-clock runtime use it so that a SIGKILLed client leaves
no server behind).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO

from taskforge.errors import DeviceError

_ROOT = str(Path(__file__).resolve().parents[2])


@contextlib.contextmanager
def serve_module(module: str, prog: str, args: Sequence[str] = (), timeout: float = 10.0,
                 what: str = "address") -> Iterator[tuple[str, subprocess.Popen]]:
    """Run ``python -m <module> --exit-with-parent *args``; yield ``(first stdout line,
    process)``. The child is terminated on exit (SIGTERM, then SIGKILL after ``timeout``).
    Raises :class:`DeviceError` (naming ``prog`` and the child's last stderr line) if the line
    does not come within ``timeout`` seconds."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (_ROOT, env.get("PYTHONPATH")) if p)
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", module, "--exit-with-parent", *args],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err, env=env,
        )  # fmt: skip
        try:
            yield first_line(proc, err, timeout, prog, what), proc
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            proc.stdout.close()  # type: ignore[union-attr]


def first_line(proc: subprocess.Popen, err: IO[bytes], timeout: float, prog: str,
               what: str) -> str:
    """The child's first stdout line, stripped."""
    fd = proc.stdout.fileno()  # type: ignore[union-attr]
    deadline = time.monotonic() + timeout
    data = b""
    while b"\n" not in data:
        remaining = deadline - time.monotonic()
        ready = select.select([fd], [], [], remaining)[0] if remaining > 0 else []
        chunk = os.read(fd, 4096) if ready else b""
        if not chunk:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(0.5 if ready else 0.0)
            err.seek(0)
            tail = err.read().decode(errors="replace").strip().splitlines()[-1:]
            state = "still running" if proc.poll() is None else f"exit code {proc.returncode}"
            why = (f"exited before printing its {what}" if ready
                   else f"printed no {what} within {timeout:g} s")
            raise DeviceError(prog, f"{why} ({state}; stderr: {' '.join(tail) or 'empty'})")
        data += chunk
    return data.split(b"\n", 1)[0].decode(errors="replace").strip()


def serve_until_stopped(first_line: Callable[[], str], stop: Callable[[], None], *,
                        duration: float | None, exit_with_parent: bool,
                        failed: Callable[[], bool] = lambda: False) -> None:
    """The body of a simulator CLI: print ``first_line()`` (where it listens), then serve until
    SIGINT/SIGTERM, ``duration`` seconds, the parent's exit (with ``exit_with_parent``, e.g. a
    SIGKILLed env) or ``failed()``; ``stop()`` always runs. A signal handler only appends to a
    list: nothing it could deadlock on."""
    stopped: list[int] = []
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda signum, _frame: stopped.append(signum))
    parent = os.getppid()
    try:
        print(first_line(), flush=True)
        end = math.inf if duration is None else time.monotonic() + duration
        while not stopped and (left := end - time.monotonic()) > 0:
            time.sleep(min(0.05, left))
            if (exit_with_parent and os.getppid() != parent) or failed():
                break
    finally:
        stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class PtyServer:
    """What the pty protocol servers share (DXL, Create 2, plugins'): a raw pty pair and a wake
    pipe, one serving thread, an optional line log, ``stop()`` (idempotent) and the context
    manager.

    A subclass's ``__init__`` sets ``log_path`` and the attributes below (``_fds = []``,
    ``_log = None``, ``_thread = None``, ``_stop = threading.Event()``, ``path = None``); it
    implements ``_serve()`` (reads ``_fds[0]``, the master; ``_fds[2]`` becomes readable when
    ``stop()`` wakes it) and may override ``_on_start(now)``.
    """

    _thread_name = "pty-server"
    log_path: str | None
    path: str | None

    def start(self) -> str:
        """Open the pty and start serving; return the slave's path (idempotent while running)."""
        import tty

        if self._thread is not None:
            return self.path  # type: ignore[return-value]
        if self.log_path is not None:
            self._log = open(self.log_path, "a", encoding="utf-8", buffering=1)  # noqa: SIM115
        master, slave = os.openpty()
        wake_r, wake_w = os.pipe()
        self._fds = [master, slave, wake_r, wake_w]
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.path = os.ttyname(slave)
        self._on_start(time.monotonic())
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name=self._thread_name, daemon=True)
        self._thread.start()
        return self.path

    def _on_start(self, now: float) -> None:
        """Called once the pty exists, before the thread starts."""

    def _garble(self, data: bytes) -> bytes:
        """``data`` under the per-byte ``corrupt_rate`` (one flipped bit) and ``drop_rate`` (a
        lost byte) the subclass sets, drawn from its ``_rng``; counted in ``corrupted_bytes``
        and ``dropped_bytes``. (Whole-message faults are :mod:`taskforge.devices.faults`'.)"""
        if not (self.corrupt_rate or self.drop_rate):
            return data
        rng, out = self._rng, bytearray()
        for byte in data:
            if self.drop_rate and rng.random() < self.drop_rate:
                self.dropped_bytes += 1
                continue
            if self.corrupt_rate and rng.random() < self.corrupt_rate:
                byte ^= 1 << rng.randrange(8)
                self.corrupted_bytes += 1
            out.append(byte)
        return bytes(out)

    def _write_reply(self, master: int, data: bytes, timeout: float = 0.05) -> None:
        """Write a reply; if nobody reads the pty for ``timeout`` s, the rest is lost (as on a
        wire), counted in ``overflow_bytes``."""
        view = memoryview(data)
        deadline = time.monotonic() + timeout
        while view:
            try:
                view = view[os.write(master, view):]
            except BlockingIOError:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                select.select([], [master], [], remaining)
            except OSError:
                break
        self.overflow_bytes += len(view)

    def _serve(self) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        """Stop the thread, close the pty and the log (idempotent)."""
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            with contextlib.suppress(OSError):
                os.write(self._fds[3], b"x")
            thread.join(timeout=2.0)
        for fd in self._fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._fds = []
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class UsageError(Exception):
    """A simulator command line that cannot run: printed as one line, exit status 2."""


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors raise :class:`UsageError` (one readable line) instead of
    printing the usage and exiting."""

    def error(self, message: str):
        raise UsageError(message)
