"""The real UR5 driver: TCP to the controller's real-time port (30003), as the study ran it.

One read-write cycle is one received real-time message (the controller pushes one every 8 ms on
CB3) followed by one program line (:class:`~taskforge.devices.ur.commands.ScriptWriter`). Bytes
are framed and parsed only by :mod:`taskforge.devices.ur.protocol`; this module moves them,
keeps score and applies the protective-stop policy.

Connections: ``streams`` (default 2) connections to the real-time port, the first of which
carries every program line; the others only read. A message is acted on once the copies of
all ``streams`` connections agree on every field the driver reads, and it is
consistent with the stream (:mod:`taskforge.devices.ur.stream`: the stream has no checksum, and
the copies are the redundancy it lacks). ``streams=1`` relies on the consistency checks alone,
which bound what a corrupt message may be off by (about a milliradian) but cannot exclude it.

Failures: a stream (any of the connections) that falls silent for ``silence_s``, closes, or
cannot be framed (an unknown size; three size fields in a row off the connection's size) is
reconnected, all connections together (``retries`` attempts, ``retry_delay_s`` apart); when that
fails, :class:`DeviceError` names the address. A message whose content is implausible (NaN, an
impossible mode), whose copies disagree or did not all come, or that is inconsistent with the
stream is dropped and counted in ``stats["implausible"]``, never passed on. The first line on
every connection, sent as soon as it is made (before its first message arrives, so that a
controller that accepts program lines but does not stream still gets it), is stopj.

Counters (``stats``): see :data:`STAT_KEYS`; ``implausible`` includes ``inconsistent``,
``mismatched`` (copies that disagree) and ``unconfirmed`` (a copy missing); ``misframed``
counts corrupt size fields (one message dropped each); ``lost`` counts the messages missing from
the controller's time steps that never arrived (a dropped message; not the refused ones),
``late`` the cycles that waited more than three stream periods for an accepted message (a
stalled link), ``skipped`` the messages not acted on because a newer one had arrived.

Stalls: a cycle that has waited three stream periods without an accepted message (the stream
stalled, or every message was refused) while the last line sent was a speedj or servoj sends
stopj once (``stall_stops``) and waits on, up to ``silence_s``: the arm holds rather than run
on its last speedj until a fresh message arrives (the controller would end that speedj after
its ``t`` and, for an arm still moving after ``missing_command_s``, protective-stop it). The
next accepted message's line moves it again. A movej runs on its own (it needs no fresh line)
and is never cut. A stall stopj that fails is a failed write: the driver reconnects.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import math
import select
import socket
import time
from typing import Any

from taskforge.devices.base import Command, Driver
from taskforge.devices.ur import commands as uc
from taskforge.devices.ur import protocol as urp
from taskforge.devices.ur.device import packet_from_state
from taskforge.devices.ur.stream import ConsistencyBounds, StreamReceiver
from taskforge.errors import DeviceError, ProtocolError

STAT_KEYS = (
    "ok",
    "implausible",
    "inconsistent",
    "mismatched",
    "unconfirmed",
    "misframed",
    "lost",
    "late",
    "stall_stops",
    "protocol_errors",
    "skipped",
    "timeouts",
    "disconnects",
    "reconnects",
    "commands",
    "protective_stops",
    "unlock_requests",
    "unlock_failures",
)
_RECV = 65536
_LATE_PERIODS = 3  # a cycle that waited longer than this many stream periods for a message



class UR5Driver(Driver):
    """:class:`~taskforge.devices.base.Driver` of a UR5 on its real-time port.

    ``exchange(command)`` blocks until the next message, returns its packet fields
    (:func:`~taskforge.devices.ur.device.packet_from_state`) and sends this cycle's program
    line; it returns ``None`` for a cycle without a usable message (counted). Nothing is opened
    before :meth:`open`, so an unopened driver pickles.
    """

    def __init__(
        self,
        host: str,
        port: int,
        dashboard_port: int,
        *,
        settings: uc.ScriptSettings,
        policy: uc.ProtectiveStopPolicy,
        frame: str = "study",
        connect_timeout_s: float = 2.0,
        silence_s: float = 0.1,
        retries: int = 3,
        retry_delay_s: float = 0.5,
        bounds: ConsistencyBounds | None = None,
        streams: int = 2,
    ):
        self.host, self.tcp_port, self.dashboard_port = host, port, dashboard_port
        self.port = f"tcp://{host}:{port}"
        self.settings = settings
        self.policy = policy
        self.frame = frame
        self.connect_timeout_s = connect_timeout_s
        self.silence_s = silence_s
        self.retries = retries
        self.retry_delay_s = retry_delay_s
        self.stats: dict[str, int] = dict.fromkeys(STAT_KEYS, 0)
        self.layout: int | None = None
        self._sock: socket.socket | None = None  # the first connection: it carries the lines
        self._mirrors: list[socket.socket] = []  # the others: read only
        self._poller: Any = None
        bounds = bounds or ConsistencyBounds()  # a connection may fall silent for silence_s
        self._rx = StreamReceiver(streams, dataclasses.replace(
            bounds, max_gap_s=max(bounds.max_gap_s, 2.0 * silence_s)))
        self._writer = uc.ScriptWriter(settings)
        self._monitor = uc.SafetyMonitor(policy, self.port)
        self._stop_line = urp.stopj(settings.stopj_accel).encode()
        self._streaming = False  # the last line sent was a speedj or servoj (module doc: stalls)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_sock"] = None
        state["_mirrors"] = []
        state["_poller"] = None
        return state

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> None:
        """Connect, send stopj, and wait for the first message (idempotent)."""
        if self._sock is not None:
            return
        self._connect()

    def _connect(self) -> None:
        self._sock = self._open_one()
        self._poller = select.poll()
        self._poller.register(self._sock, select.POLLIN)
        self._rx.reset()
        self._writer.forget()
        self._streaming = False  # its first line is stopj
        before = self.stats["implausible"]
        try:
            self._send(self._stop_line)
            for k in range(1, self._rx.streams):
                self._mirrors.append(self._open_one(k))
                self._poller.register(self._mirrors[-1], select.POLLIN)
        except OSError as exc:  # the first stopj could not be sent (a reset connection)
            self._close_socket()
            raise DeviceError(self.port, f"connected, but the first stopj failed: "
                              f"{_describe(exc)}") from exc
        except DeviceError:
            self._close_socket()
            raise
        try:
            state = self._receive()
        except (OSError, ProtocolError) as exc:
            self._close_socket()
            raise DeviceError(self.port, f"no real-time message after connecting: "
                              f"{_describe(exc)}") from exc
        if state is None:
            self._close_socket()
            raise DeviceError(self.port, f"connected, but no real-time message within "
                              f"{self.silence_s:g} s{self._implausible_since(before)} (is this "
                              "port 30003 of a UR controller?)")
        self.layout = state.size

    def _open_one(self, k: int = 0) -> socket.socket:
        """Connection ``k`` (0 carries the program lines), TCP_NODELAY, non-blocking."""
        try:
            sock = socket.create_connection((self.host, self.tcp_port), self.connect_timeout_s)
        except OSError as exc:
            which = f"connection {k + 1} of {self._rx.streams}: " if k else ""
            raise DeviceError(self.port, f"cannot connect: {which}{_why(exc)}") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        return sock

    def _implausible_since(self, before: int) -> str:
        """`` (n implausible messages dropped, last: ...)`` if any were dropped since
        ``stats["implausible"]`` was ``before``."""
        n = self.stats["implausible"] - before
        if not n:
            return ""
        return f" ({n} implausible messages dropped, last: {self._rx.last_rejected})"

    #: set by the device loop (:class:`~taskforge.runtime.device_loop.CommandGate`): every
    #: program line goes out through it, and once it is closed, those of ``exchange`` are stopj
    gate: Any = None

    def send_safe_now(self) -> bool:
        """stopj at once from another thread (the device loop's parent watcher, holding the
        gate's lock) while ``exchange`` may be waiting for a message in the loop's thread: TCP
        is full duplex, and the lock keeps the line whole. Never raises; True if sent."""
        if self.gate is not None and self.gate.torn:
            return False  # the line is mid-write: a stopj now would be glued to its fragment
        try:
            self._send(self._stop_line)  # through the gate: a partial write marks it torn
        except (OSError, ValueError):
            return False
        return self._sock is not None

    def send_safe(self) -> None:
        """Send stopj on the open connection, if there is one; never raises."""
        with contextlib.suppress(OSError, ValueError):
            self._send(self._stop_line)

    def close(self) -> None:
        if self._sock is None:
            return
        self.send_safe()
        self._flush_and_close()

    def _flush_and_close(self, wait_s: float = 0.05) -> None:
        """Close so that the stopj just sent reaches the controller: half-close (FIN after the
        data), wait up to ``wait_s`` for the controller to acknowledge every byte, reading and
        discarding its stream meanwhile, then close. A plain close() with unread stream bytes
        in the receive buffer sends a reset, and a reset may discard the unsent or unread
        stopj (seen: 2 of 20 env-process kills left the arm without one)."""
        sock = self._sock
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_WR)
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline:
                with contextlib.suppress(BlockingIOError, InterruptedError):
                    if not sock.recv(65536):
                        break  # the controller closed its side too
                if _unacked(sock) == 0 and not select.select([sock], [], [], 0)[0]:
                    break
                select.select([sock], [], [], 0.002)
        self._close_socket()

    def _close_socket(self) -> None:
        socks, self._sock, self._mirrors = [self._sock, *self._mirrors], None, []
        for sock in socks:
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.close()

    # -- one cycle ----------------------------------------------------------------------------
    def exchange(self, command: Command) -> tuple[float, ...] | None:
        if self._sock is None:
            raise DeviceError(self.port, "exchange() before open()")
        dropped = self.stats["implausible"]
        waiting = time.monotonic()
        period = self._rx.check.period
        try:
            state = self._receive(hold_after=None if period is None else _LATE_PERIODS * period)
        except ProtocolError as exc:  # an unknown message size: the stream cannot be framed
            self.stats["protocol_errors"] += 1
            self._reconnect(_describe(exc))
            return None
        except OSError as exc:
            self._reconnect(_describe(exc))
            return None
        if state is None:
            self.stats["timeouts"] += 1
            self._reconnect(f"no message for {self.silence_s:g} s"
                            f"{self._implausible_since(dropped)}")
            return None
        self.rx_time = time.monotonic()
        period = self._rx.check.period
        if period is not None and self.rx_time - waiting > _LATE_PERIODS * period:
            self.stats["late"] += 1
        self.stats["ok"] += 1
        self._apply_policy(state)
        script = self._writer.script(command)
        if script is not None:
            try:
                self._send(urp.format_script(urp.Script(*script)).encode())
            except OSError as exc:
                self._reconnect(f"send failed: {_why(exc)}")
            else:
                self.stats["commands"] += 1
                self._streaming = script.kind in ("speedj", "servoj")
        return packet_from_state(state, self.frame)

    def _apply_policy(self, state: urp.RTState) -> None:
        before = self._monitor.total_stops
        try:
            unlock = self._monitor.update(state.safety_mode, self.rx_time)
        finally:  # also when the stop that ends the run raises: the telemetry counts it
            self.stats["protective_stops"] = self._monitor.total_stops
        if self._monitor.total_stops != before:
            self._writer.forget()
        if unlock and self.gate is not None and self.gate.closed:
            unlock = False  # the env process is gone: nothing may release a protective stop
        if unlock:
            self.stats["unlock_requests"] += 1
            if not self._unlock():
                self.stats["unlock_failures"] += 1

    def _receive(self, hold_after: float | None = None) -> urp.RTState | None:
        """The newest accepted message (waiting up to ``silence_s`` for the first one; after
        ``hold_after`` seconds without one, stopj once: the module docstring's stalls)."""
        socks = {s.fileno(): (k, s) for k, s in enumerate((self._sock, *self._mirrors))}
        newest = None
        start = time.monotonic()
        deadline = start + self.silence_s
        hold = math.inf if hold_after is None else start + hold_after
        while newest is None:
            now = time.monotonic()
            if now >= hold:
                hold = math.inf
                if self._streaming:
                    self._hold()
            left = min(deadline, hold) - now
            ready = self._poller.poll(max(1, math.ceil(left * 1000))) if left > 0 else ()
            if not ready and time.monotonic() >= deadline:
                return None
            for fd, _ in ready:
                newest = self._drain(*socks[fd], newest)
        return newest

    def _hold(self) -> None:
        """stopj on a stalled stream of speedj/servoj lines. Raises the OSError of a failed
        write: the line may be torn, and ``exchange`` reconnects."""
        self.stats["stall_stops"] += 1
        self._streaming = False
        self._send(self._stop_line)

    def _drain(self, k: int, sock: socket.socket,
               newest: urp.RTState | None) -> urp.RTState | None:
        """Read everything that already arrived on connection ``k`` (non-blocking): acting on
        the newest message only, as the study did, a late cycle skips the stale ones."""
        while True:
            try:
                data = sock.recv(_RECV)
            except (BlockingIOError, InterruptedError):
                return newest
            if not data:
                if newest is None:
                    which = f" (connection {k + 1})" if k else ""
                    raise ConnectionResetError(errno.ECONNRESET, "the controller closed the "
                                               f"stream{which}")
                return newest  # the next cycle finds out
            newest = self._feed(k, data, newest)

    def _feed(self, k: int, data: bytes, newest: urp.RTState | None) -> urp.RTState | None:
        """Frame, confirm and check ``data`` of connection ``k``; the newest accepted message."""
        rx, stats = self._rx, self.stats
        try:
            states = rx.feed(k, data)
        finally:  # a framing error still counts what came before it
            stats.update(rx.stats)
            stats["lost"] = rx.check.lost
        for state in states:
            if newest is not None:
                stats["skipped"] += 1
            newest = state
        return newest

    def _send(self, line: bytes) -> None:
        """Send a whole line on the non-blocking socket (waiting at most ``silence_s``), through
        the gate if there is one."""
        if self.gate is None:
            self._send_line(line)
        else:
            self.gate.write(self._send_line, line, self._stop_line)

    def _send_line(self, line: bytes) -> None:
        sock = self._sock
        if sock is None:
            return
        view, deadline = memoryview(line), time.monotonic() + self.silence_s
        writable = None
        while view:
            try:
                view = view[sock.send(view):]
            except (BlockingIOError, InterruptedError):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(errno.ETIMEDOUT, "the controller does not read") from None
                if writable is None:  # poll, not select: any descriptor number works
                    writable = select.poll()
                    writable.register(sock, select.POLLOUT)
                writable.poll(max(1, math.ceil(left * 1000)))

    # -- recovery -----------------------------------------------------------------------------
    def _reconnect(self, why: str) -> None:
        self.stats["disconnects"] += 1
        # stopj on the old connection first: a controller that stopped sending may still read
        # (measured: the stopj came 0.5 s later, after the retry delay, on the new connection);
        # not after a torn write, whose fragment it would be glued to
        if self.gate is None or not self.gate.torn:
            self.send_safe()
        self._close_socket()
        last = why
        for attempt in range(self.retries):
            if attempt or self.retry_delay_s:
                time.sleep(self.retry_delay_s)
            try:
                self._connect()
            except DeviceError as exc:
                last = exc.cause
                continue
            self.stats["reconnects"] += 1
            return
        raise DeviceError(self.port, f"stream lost ({why}); {self.retries} reconnection "
                          f"attempts failed (last: {last})")

    def _unlock(self) -> bool:
        """Send "unlock protective stop" to the dashboard server; True if it was accepted."""
        try:
            with (socket.create_connection((self.host, self.dashboard_port), 1.0) as dash,
                  dash.makefile("rb") as reader):
                dash.settimeout(1.0)
                reader.readline()  # the server's greeting
                dash.sendall(urp.UNLOCK_PROTECTIVE_STOP.encode())
                reply = reader.readline().decode(errors="replace").strip().lower()
        except OSError:
            return False
        ok = reply.startswith("protective stop releasing")
        if ok:
            self._writer.forget()
        return ok


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc) or type(exc).__name__


def _describe(exc: Exception) -> str:
    if isinstance(exc, OSError):
        return f"{type(exc).__name__}: {_why(exc)}"
    return f"{type(exc).__name__}: {exc}"


_SIOCOUTQ = 0x5411  # Linux: bytes in the send queue not yet acknowledged by the peer


def _unacked(sock: socket.socket) -> int:
    """Bytes sent on ``sock`` the peer has not acknowledged yet (0 where unknown)."""
    import fcntl
    import struct

    try:
        data = fcntl.ioctl(sock.fileno(), _SIOCOUTQ, b"\0\0\0\0")
    except OSError:
        return 0
    return struct.unpack("i", data)[0]
