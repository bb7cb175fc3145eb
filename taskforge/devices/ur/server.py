"""A simulated UR5 controller behind the real protocol, on loopback TCP.

:class:`UR5Server` streams real-time messages (port 30003's format, in a chosen controller
layout) every ``period`` seconds to every connected client, executes the URScript lines it
receives (speedj, servoj, movej, stopj; any other script is logged and ignored, as the real
controller reports it and carries on) and serves the dashboard port's text commands, so the
real driver runs against it end to end. It listens on loopback only (127.0.0.1, or ::1).
:func:`main` is the ``taskforge sim ur5`` CLI; :func:`serve_subprocess` runs it as a child
process.

Scheduling: one thread. Tick ``k`` at ``t0 + k * period`` applies the lines received since the
previous tick (the controller's next control cycle), steps the model by ``period`` and sends the
message. Between ticks it waits on the sockets. ``slots`` records, for every tick while a
real-time client was connected (also when a link fault drops, holds or silences its message),
``(monotonic send time, program lines received in the slot before it)``: the benchmark's "one
command per 8 ms slot" is counted from it. ``received`` keeps the newest accepted program lines
with their arrival times and connections.

Lines: a line (real-time or dashboard) longer than :data:`MAX_LINE` bytes is discarded whole,
up to its newline, and counted in ``discarded_lines``; it is never executed, not even its tail.

Fault injection (issue 7), the shared grammar of :mod:`taskforge.devices.faults`:
``UR5Server(faults=[...], seed=...)``, :meth:`UR5Server.inject` while serving, ``--fault SPEC``
(repeatable) on the command line. ``self.faults`` (a :class:`FaultInjector`) is armed when the
first real-time connection is accepted; one-shot faults are polled every tick and every socket
wake-up. Link faults act on the real-time messages only (not on the dashboard's replies); every
program line received is still parsed, executed and recorded in ``received`` with its monotonic
time, whatever the fault. What each fault does, and what the real driver
(:class:`~taskforge.devices.ur.driver.UR5Driver`) does with it (tested in
``tests/devices/ur/test_ur_server_faults.py``; ``device on tcp://127.0.0.1:<port>: `` starts
every DeviceError text):

* ``corrupt=RATE`` -- bits flipped in the sent messages, in each connection's copy on its own
  (``corrupted_messages`` counts copies). The stream has no checksum: the driver (2 connections
  by default) acts on a message only when all copies agree on every field it reads, and drops
  the others (``stats["mismatched"]``, ``["unconfirmed"]``), so nothing corrupt is passed on; a
  confirmed message must still be plausible and consistent with the stream (its
  ``StreamCheck``), all counted in ``stats["implausible"]``. With ``streams=1`` the consistency
  check alone bounds what passes (a joint off by about a milliradian). A flipped size field
  drops that message (``misframed``; the driver frames each connection at its fixed size); an
  unknown size in a connection's first message: ``protocol_errors`` and a reconnection (stopj
  first). The cycle goes on.
* ``drop=RATE`` -- whole messages lost. The driver counts them in ``stats["lost"]`` (from the
  controller-time steps) and acts on the next message; the cycle goes on.
* ``delay=LEN[/EVERY]`` -- messages held for the burst, then written together, in order
  (``delayed_messages``). Within the driver's ``silence_s`` the cycle waits (after three stream
  periods it sends stopj once: ``stall_stops``), counts ``stats["late"]``, acts on the newest
  message and skips the stale ones (``skipped``); beyond
  it: ``timeouts``, a reconnection, and if that fails ``stream lost (no message for S s); N
  reconnection attempts failed (last: connected, but no real-time message within S s ...)``.
* ``disconnect`` -- every real-time connection closed, the ports keep listening. The driver
  reconnects (``disconnects``, ``reconnects``; stopj first on the new connection); with no
  retries left: ``stream lost (ConnectionResetError: the controller closed the stream); N
  reconnection attempts failed``.
* ``silent`` -- nothing written on the real-time port any more, for good (also to new
  connections). The driver: ``stream lost (no message for S s); N reconnection attempts failed
  (last: connected, but no real-time message within S s ...)`` after about ``silence_s +
  retries * (retry_delay_s + silence_s)``; every attempt, and a rescue, sends stopj first, and
  the server still executes it.
* ``protective_stop`` -- safety mode 3: the arm brakes, commands are ignored until "unlock
  protective stop". The driver counts ``protective_stops`` and passes ``safety_mode`` 3 on (the
  UR tasks end the episode on ``safety_mode`` above 2 and wait for it to come back); the
  ``max_stops``-th within ``window_s`` is a DeviceError ``N protective stops within W s (policy
  max_stops=N): the run ends``.
* ``fault`` / ``emergency_stop`` -- safety mode 9 FAULT / 7 ROBOT_EMERGENCY_STOP: the arm brakes
  and stays stopped. The driver raises ``safety mode 9 (fault): the arm stopped and the run
  ends; clear the cause at the teach pendant`` (``7 (robot_emergency_stop)``) within two stream
  periods (the change is confirmed by the next message); closing it sends stopj.

Test hooks (fault injection), callable from any thread:

* :attr:`UR5Server.lock`: hold it to read or change :attr:`UR5Server.model` from another thread
  (the server thread holds it while it ticks and while it handles received bytes), e.g.
  ``with server.lock: server.model.inject_safety_mode(7, "test")``;
* :meth:`UR5Server.inject_fault`: the next real-time messages carry a fault of :data:`FAULTS`
  (implausible content, an unknown size field);
* :meth:`UR5Server.pause_stream`: send no real-time message for a while, keeping the
  connections (a controller that falls silent); the model runs on and lines are still executed;
* :meth:`UR5Server.disconnect_clients`: close the connections, keep listening (a controller that
  drops its clients; the ``disconnect`` fault calls it).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import selectors
import socket
import struct
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Iterator, Sequence
from typing import IO

from taskforge.devices.faults import Fault, FaultInjector, add_fault_argument
from taskforge.devices.serving import (
    OneLineParser,
    UsageError,
    serve_module,
    serve_until_stopped,
)
from taskforge.devices.ur import kinematics as kin
from taskforge.devices.ur import protocol as urp
from taskforge.devices.ur.device import LAYOUT_SIZES, Q_REF
from taskforge.devices.ur.model import UR5Model, UR5ModelParams
from taskforge.errors import DeviceError, ProtocolError
from taskforge.runtime.clock import monotonic, sleep_until

PROG = "taskforge sim ur5"
MODULE = "taskforge.devices.ur.server"
LOOPBACK = ("127.0.0.1", "localhost", "::1")
GREETING = "Connected: Universal Robots Dashboard Server\n"
MAX_LINE = 4096  # bytes; a longer line without a newline is discarded
MAX_BACKLOG = 1 << 20  # bytes queued for a client that does not read before it is dropped
SPIN_S = 0.0003
MAX_SLOTS = 1 << 20  # slot records kept (the newest)
HISTORY = 10_000  # accepted program lines kept in ``received``

#: Faults :meth:`UR5Server.inject_fault` can put into a real-time message.
FAULTS: dict[str, str] = {
    "nan": "q actual[0] is NaN (implausible content: a driver drops the message, framing goes on)",
    "size": "the size field is 1000, not a known layout (the stream cannot be framed any more)",
}
_Q_ACTUAL_OFFSET = 252
_BAD_SIZE = 1000

#: Device faults of the ``--fault`` grammar (:mod:`taskforge.devices.faults`): the controller
#: enters a safety mode through :meth:`UR5Model.inject_safety_mode` (the arm brakes, commands
#: are ignored; the real-time message carries the mode from then on).
DEVICE_FAULTS: dict[str, str] = {
    "protective_stop": "safety mode 3 PROTECTIVE_STOP, as on a detected collision (the arm "
                       "brakes; commands are ignored until 'unlock protective stop')",
    "fault": "the fatal safety mode 9 FAULT (the arm brakes; commands are ignored until a "
             "restart)",
    "emergency_stop": "safety mode 7 ROBOT_EMERGENCY_STOP (the arm brakes; commands are "
                      "ignored until the stop is released)",
}
_SAFETY_MODE_OF = {"protective_stop": 3, "fault": 9, "emergency_stop": 7}

#: Dashboard commands that only get their acknowledgement (they change nothing in the model).
_DASHBOARD_REPLIES = {
    "close safety popup": "closing safety popup",
    "close popup": "closing popup",
    "power on": "Powering on",
    "power off": "Powering off",
    "brake release": "Brake releasing",
}


class _Client:
    __slots__ = ("dashboard", "discarding", "inbuf", "number", "outbuf", "sock")

    def __init__(self, sock: socket.socket, dashboard: bool, number: int):
        self.sock, self.dashboard, self.number = sock, dashboard, number
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.discarding = False  # inside an over-long line: drop bytes up to its newline

    @property
    def closed(self) -> bool:
        return self.sock.fileno() < 0


class UR5Server:
    """Serve one simulated UR5 controller on 127.0.0.1 (see the module docstring)."""

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        dashboard_port: int = 0,
        layout: int = 1060,
        period: float = 0.008,
        q0: Sequence[float] = Q_REF,
        unlock_delay_s: float = 5.0,
        missing_command_s: float = 0.1,
        log_path: str | os.PathLike | None = None,
        history: int = HISTORY,
        faults: Sequence[Fault] = (),
        seed: int = 0,
        record_messages: int = 0,
    ):
        if host not in LOOPBACK:
            raise ValueError(f"the simulator listens on loopback only (127.0.0.1 or ::1), not "
                             f"{host!r}")
        if layout not in LAYOUT_SIZES:
            raise ValueError(f"layout must be one of {list(LAYOUT_SIZES)}, got {layout}")
        if not 0.0005 <= period <= 1.0:
            raise ValueError(f"period must be in [0.0005, 1] s, got {period}")
        self.host, self.layout, self.period = host, layout, period
        self.seed = seed
        #: the ``--fault`` faults (armed at the first real-time connection; module docstring)
        self.faults = FaultInjector(tuple(faults), DEVICE_FAULTS, seed=seed)
        self._ports = (port, dashboard_port)
        params = UR5ModelParams(unlock_delay_s=unlock_delay_s, missing_command_s=missing_command_s)
        self.model = UR5Model(params, tuple(q0))
        self.log_path = log_path
        self.lock = threading.RLock()
        self.messages = 0
        self.commands = 0
        self.unknown_script: list[str] = []
        self.discarded_lines = 0
        self.dashboard_log: list[str] = []
        self.dropped_clients = 0
        self.late_ticks = 0
        self.connections = {"realtime": 0, "dashboard": 0}  # accepted so far
        #: bounded: about 2.3 h at 125 Hz
        self.slots: deque[tuple[float, int]] = deque(maxlen=MAX_SLOTS)
        #: ``(monotonic arrival time, script, connection)`` of the newest ``history`` accepted
        #: lines; ``connection`` numbers the real-time connections from 1 in accepting order
        self.received: deque[tuple[float, urp.Script, int]] = deque(maxlen=history)
        #: the newest ``record_messages`` real-time messages as built, before any link fault
        #: (the fault benchmark pairs what the driver accepted with them by controller time)
        self.sent_messages: deque[bytes] | None = (
            deque(maxlen=record_messages) if record_messages else None)
        #: the exception that ended the server thread, if one did (the stream then stops)
        self.error: BaseException | None = None
        self.ports: tuple[int, int] | None = None
        self._pending: list[urp.Script] = []
        self._faults: deque[str] = deque()
        self._paused_until = -math.inf
        self._held: list[bytes] = []  # real-time messages held by a delay burst
        self._clients: dict[int, _Client] = {}
        self._sel: selectors.BaseSelector | None = None
        self._listeners: list[socket.socket] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._log: IO[str] | None = None

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> tuple[int, int]:
        """Bind both ports, start serving; return (real-time port, dashboard port).

        Raises OSError (a port in use, a log file that cannot be opened) with nothing left open.
        """
        if self._thread is not None:
            raise RuntimeError("UR5Server.start() called twice")
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        ports = []
        try:
            if self.log_path is not None:
                self._log = open(self.log_path, "a", buffering=1)  # noqa: SIM115 - see stop()
            self._sel = selectors.DefaultSelector()
            for port, dashboard in zip(self._ports, (False, True)):
                lst = socket.create_server((self.host, port), family=family)
                self._listeners.append(lst)
                lst.setblocking(False)
                self._sel.register(lst, selectors.EVENT_READ, ("listen", dashboard))
                ports.append(lst.getsockname()[1])
        except BaseException:
            self.stop()
            raise
        self.ports = (ports[0], ports[1])
        self._thread = threading.Thread(target=self._run, name="ur5-server", daemon=True)
        self._thread.start()
        return self.ports

    @property
    def address(self) -> str:
        """``tcp://127.0.0.1:<real-time port>`` (after :meth:`start`)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"tcp://{host}:{self.ports[0] if self.ports else self._ports[0]}"

    def stop(self) -> None:
        """Stop serving and close every socket (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        with self.lock:
            for c in list(self._clients.values()):
                self._drop(c, count=False)
            for lst in self._listeners:
                lst.close()
            self._listeners = []
            if self._sel is not None:
                self._sel.close()
                self._sel = None
            if self._log is not None:
                self._log.close()
                self._log = None

    def __enter__(self) -> UR5Server:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stats(self) -> dict:
        counts: dict[int, int] = {}
        for _, n in list(self.slots):
            counts[n] = counts.get(n, 0) + 1
        m = self.model
        return {"messages": self.messages, "commands": self.commands,
                "unknown_script": len(self.unknown_script),
                "discarded_lines": self.discarded_lines, "late_ticks": self.late_ticks,
                "dropped_clients": self.dropped_clients, "connections": dict(self.connections),
                "slot_counts": counts, "protective_stops": m.protective_stops,
                "safety_mode": m.safety_mode, "faults": self.faults.stats()}

    # -- test hooks (fault injection) -----------------------------------------------------------
    def inject(self, fault: Fault) -> None:
        """Add a fault of the ``--fault`` grammar while serving; its ``at_s`` counts from now."""
        self.faults.add(fault)

    def inject_fault(self, kind: str, count: int = 1) -> None:
        """Put fault ``kind`` (a key of :data:`FAULTS`) into the next ``count`` real-time
        messages sent while a client is connected (queued after faults already pending)."""
        if kind not in FAULTS:
            raise ValueError(f"unknown fault {kind!r} (known: {', '.join(FAULTS)})")
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        with self.lock:
            self._faults.extend([kind] * count)

    def pause_stream(self, seconds: float) -> None:
        """Send no real-time message for ``seconds`` from now (0 resumes at once); connections
        stay open, the model runs on and received lines are executed."""
        with self.lock:
            self._paused_until = monotonic() + seconds

    def disconnect_clients(self, dashboard: bool = False) -> int:
        """Close every real-time connection (and the dashboard ones with ``dashboard``); the
        ports stay open for new connections. Returns the number closed."""
        with self.lock:
            gone = [c for c in self._clients.values() if dashboard or not c.dashboard]
            for c in gone:
                self._drop(c, count=False)
        return len(gone)

    # -- the loop -----------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # recorded for the owner: the stream has stopped
            self.error = exc
            self._note(f"server thread failed: {type(exc).__name__}: {exc}")
            raise

    def _loop(self) -> None:
        t0, k = monotonic(), 0
        while not self._stop.is_set():
            k += 1
            deadline = t0 + k * self.period
            if monotonic() > deadline + self.period:  # fell behind: re-phase, do not burst
                self.late_ticks += 1
                t0, k = monotonic(), 1
                deadline = t0 + self.period
            self._poll_until(deadline - SPIN_S)
            sleep_until(deadline, SPIN_S)
            with self.lock:
                self._tick()

    def _poll_until(self, until: float) -> None:
        sel = self._sel
        while True:
            left = until - monotonic()
            if left <= 0:
                return
            for key, _ in sel.select(left):
                with self.lock:
                    self._on_ready(key)
            with self.lock:
                self._one_shots(monotonic())

    def _tick(self) -> None:
        m = self.model
        self._one_shots(monotonic())  # a device fault due now is in this tick's message
        scripts, self._pending = self._pending, []
        for s in scripts:
            try:
                m.execute(s)
            except ValueError as exc:  # parse_script accepts only what the model runs: a guard
                self._note(f"ignored {s.kind}: {exc}")
        m.step(self.period)
        if monotonic() < self._paused_until:
            return
        rt_clients = [c for c in self._clients.values() if not c.dashboard]
        msg = urp.encode_message(self._state(), self.layout)
        if rt_clients and self._faults:
            msg = _corrupt(msg, self._faults.popleft())
        if rt_clients:
            now = monotonic()
            self.slots.append((now, len(scripts)))
            if self.sent_messages is not None:
                self.sent_messages.append(msg)
            self._stream(rt_clients, msg, now)
        else:
            self._held = []  # held for connections that are gone
        self.messages += 1

    def _stream(self, clients: list[_Client], msg: bytes, now: float) -> None:
        """Write one real-time message to ``clients`` through the link faults (silence, drop,
        corruption, delay bursts: module docstring)."""
        faults = self.faults
        if faults.silent or faults.drops(now):
            return
        if faults.hold_until(now) is not None:
            self._held.append(msg)
            return
        held, self._held = [*self._held, msg], []
        if len(held) > 1:  # the burst is over: the held messages go out late, together, in order
            faults.count_delayed(len(held) - 1)
        for c in clients:  # bytes are corrupted on a link, so each connection's copy on its own
            self._send(c, b"".join(faults.garble(m, now) for m in held))

    def _one_shots(self, now: float) -> None:
        """Apply the one-shot faults that became due (disconnect, silent, device faults)."""
        for kind in self.faults.due(now):
            self._note(f"fault {kind}")
            if kind == "disconnect":
                self._held = []
                self.disconnect_clients()
            elif kind == "silent":  # for good: drop what is queued, write nothing any more
                self._held = []
                for c in self._clients.values():
                    if not c.dashboard:
                        c.outbuf.clear()
            else:
                self.model.inject_safety_mode(_SAFETY_MODE_OF[kind], f"injected fault {kind}")

    def _state(self) -> urp.RTState:
        m = self.model
        return urp.make_state(
            self.layout, time=m.time, q_target=tuple(m.q_target), qd_target=tuple(m.qd_target),
            qdd_target=tuple(m.qdd_target), q_actual=tuple(m.q), qd_actual=tuple(m.qd),
            tool_vector=kin.tool_vector(m.q), tool_vector_target=kin.tool_vector(m.q_target),
            controller_timer=m.time, robot_mode=m.robot_mode, safety_mode=m.safety_mode,
            motor_temperatures=(35.0,) * 6, v_main=48.0, v_robot=48.0, v_actual=(48.0,) * 6,
        )  # fmt: skip

    # -- sockets ------------------------------------------------------------------------------
    def _on_ready(self, key: selectors.SelectorKey) -> None:
        what = key.data
        if what[0] == "listen":
            with contextlib.suppress(BlockingIOError, InterruptedError):
                sock, _ = key.fileobj.accept()
                sock.setblocking(False)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                kind = "dashboard" if what[1] else "realtime"
                if not what[1]:
                    self.faults.arm(monotonic())  # the fault clock starts at the first one
                self.connections[kind] += 1
                c = _Client(sock, dashboard=what[1], number=self.connections[kind])
                self._clients[sock.fileno()] = c
                self._sel.register(sock, selectors.EVENT_READ, ("client", c))
                if c.dashboard:
                    self._send(c, GREETING.encode())
            return
        c = what[1]
        if c.closed:  # dropped while its event was pending
            return
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(c, count=False)
            return
        c.inbuf += data
        self._lines(c)

    def _lines(self, c: _Client) -> None:
        handle = self._dashboard if c.dashboard else self._script
        while not c.closed and (i := c.inbuf.find(b"\n")) >= 0:
            raw = bytes(c.inbuf[:i])
            del c.inbuf[: i + 1]
            if c.discarding:  # the end of an over-long line
                c.discarding = False
                continue
            if len(raw) > MAX_LINE:
                self._discarded(len(raw) + 1)
                continue
            line = raw.decode("ascii", errors="replace").strip()
            if line:
                handle(c, line)
        if len(c.inbuf) > MAX_LINE:
            if not c.discarding:
                self._discarded(len(c.inbuf))
            c.inbuf.clear()
            c.discarding = True

    def _discarded(self, n: int) -> None:
        self.discarded_lines += 1
        self._note(f"discarded a line of more than {MAX_LINE} bytes ({n} seen)")

    def _script(self, c: _Client, line: str) -> None:
        try:
            script = urp.parse_script(line)
        except ProtocolError as exc:
            self.unknown_script.append(line[:200])
            self._note(f"ignored script {line[:200]!r}: {exc}")
            return
        now = monotonic()
        self._pending.append(script)
        self.received.append((now, script, c.number))
        self.commands += 1
        if self._log is not None:
            self._log.write(f"{now:.6f} {line}\n")

    def _dashboard(self, c: _Client, line: str) -> None:
        cmd = " ".join(line.lower().split())
        self.dashboard_log.append(cmd)
        m = self.model
        if cmd == "unlock protective stop":
            if m.unlock():
                reply = "Protective stop releasing"
            else:
                reply = ("Cannot unlock protective stop until 5s after occurrence. Always "
                         "inspect cause of protective stop before unlocking")
        elif cmd in _DASHBOARD_REPLIES:
            reply = _DASHBOARD_REPLIES[cmd]
        elif cmd == "safetymode":
            reply = f"Safetymode: {urp.SAFETY_MODES.get(m.safety_mode, '?').upper()}"
        elif cmd == "robotmode":
            reply = f"Robotmode: {urp.ROBOT_MODES.get(m.robot_mode, '?').upper()}"
        elif cmd == "quit":
            self._send(c, b"Disconnected\n")
            self._drop(c, count=False)
            return
        else:
            reply = f"could not understand: '{line}'"
        self._send(c, (reply + "\n").encode())

    def _send(self, c: _Client, data: bytes) -> None:
        c.outbuf += data
        try:
            sent = c.sock.send(c.outbuf)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._drop(c, count=False)
            return
        del c.outbuf[:sent]
        if len(c.outbuf) > MAX_BACKLOG:  # a client that stopped reading
            self._drop(c)

    def _drop(self, c: _Client, count: bool = True) -> None:
        self.dropped_clients += count
        fd = c.sock.fileno()
        self._clients.pop(fd, None)
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(c.sock)
        with contextlib.suppress(OSError):
            c.sock.close()

    def _note(self, text: str) -> None:
        log = self._log
        if log is not None:
            with contextlib.suppress(ValueError, OSError):  # closed by stop() meanwhile
                log.write(f"{monotonic():.6f} # {text}\n")


def _corrupt(msg: bytes, kind: str) -> bytes:
    """``msg`` with fault ``kind`` of :data:`FAULTS`."""
    buf = bytearray(msg)
    if kind == "nan":
        struct.pack_into(">d", buf, _Q_ACTUAL_OFFSET, math.nan)
    else:
        struct.pack_into(">i", buf, 0, _BAD_SIZE)
    return bytes(buf)


def moving_arm_stream(n: int, q0: Sequence[float] = (1.5, -2.0, 1.4, -0.7, 1.6, 1.0), *,
                      layout: int = 1060, period: float = 0.008) -> list[bytes]:
    """``n`` real-time messages of the controller model driving the arm through speedj, movej,
    servoj and stopj phases (150 messages each), as this server would stream them: a reference
    stream for detection benchmarks and tests (offline, no sockets)."""
    server = UR5Server(q0=q0, layout=layout, period=period)
    m, out = server.model, []
    for k in range(n):
        phase, first = (k // 150) % 4, k % 150 == 0
        if phase == 0:
            m.execute(urp.Script("speedj", (0.3 * math.sin(k / 20), -0.2, 0.25, 0.1, -0.3, 0.4),
                                 a=1.4, t=period))
        elif phase == 1 and first:
            m.execute(urp.Script("movej", tuple(q + 0.2 for q in m.q), a=1.4, v=1.05))
        elif phase == 2:
            m.execute(urp.Script("servoj", tuple(q + 0.002 * math.cos(k / 7) for q in m.q),
                                 a=1.4, v=1.05, t=period))
        elif phase == 3 and first:
            m.execute(urp.Script("stopj", None, a=3.0))
        m.step(period)
        out.append(urp.encode_message(server._state(), layout))
    return out


# -- CLI ------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog=PROG, description=(
        "A simulated UR5 (CB3) controller on 127.0.0.1: streams real-time messages (port "
        "30003's format) and executes speedj/servoj/movej/stopj; serves the dashboard port. "
        "Prints 'tcp://127.0.0.1:<port> dashboard=<port>' once listening."))
    ap.add_argument("--host", default="127.0.0.1", help="loopback address to bind (127.0.0.1, "
                    "localhost or ::1)")
    ap.add_argument("--port", type=int, default=0, help="real-time port (0: any free port)")
    ap.add_argument("--dashboard-port", type=int, default=0, help="dashboard port (0: any)")
    ap.add_argument("--layout", type=int, default=1060,
                    help=f"message size, one of {list(LAYOUT_SIZES)} (default 1060)")
    ap.add_argument("--period", type=float, default=0.008, help="stream period, s")
    ap.add_argument("--q0", default=",".join(repr(v) for v in Q_REF),
                    help="initial joint angles, rad, comma separated")
    ap.add_argument("--unlock-delay", type=float, default=5.0,
                    help="seconds before a protective stop may be unlocked")
    ap.add_argument("--missing-command", type=float, default=0.1,
                    help="a moving arm without a fresh command for this long protective-stops")
    ap.add_argument("--log", default=None, help="append received program lines to this file")
    ap.add_argument("--stats", default=None,
                    help="write counters and the per-slot command counts as JSON at exit")
    ap.add_argument("--duration", type=float, default=None, help="stop after this many s")
    ap.add_argument("--exit-with-parent", action="store_true",
                    help="stop when the process that started this one exits")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random faults")
    add_fault_argument(ap, DEVICE_FAULTS)
    return ap


def _q0(text: str) -> tuple[float, ...]:
    try:
        q = tuple(float(v) for v in text.split(","))
    except ValueError:
        q = ()
    if len(q) != 6 or not all(math.isfinite(v) for v in q):
        raise ValueError(f"--q0: expected six comma-separated angles in rad, found {text!r}")
    return q


def main(argv: list[str] | None = None) -> int:
    """``taskforge sim ur5``: print the ports, serve until SIGINT/SIGTERM or --duration."""
    try:
        args = _parser().parse_args(argv)
        if args.stats and not os.path.isdir(os.path.dirname(os.path.abspath(args.stats))):
            raise UsageError(f"--stats: no directory for {args.stats}")
        server = UR5Server(
            host=args.host, port=args.port, dashboard_port=args.dashboard_port,
            layout=args.layout, period=args.period, q0=_q0(args.q0),
            unlock_delay_s=args.unlock_delay, missing_command_s=args.missing_command,
            log_path=args.log, faults=args.fault, seed=args.seed,
        )  # fmt: skip
        ports = server.start()
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except (UsageError, ValueError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        what = f"--log {args.log}" if args.log and exc.filename == args.log else "cannot listen"
        print(f"{PROG}: error: {what}: {exc.strerror or exc}", file=sys.stderr)
        return 2

    def stop() -> None:
        server.stop()
        if args.stats:
            _write_stats(server, args.stats)

    serve_until_stopped(lambda: f"{server.address} dashboard={ports[1]}", stop,
                        duration=args.duration, exit_with_parent=args.exit_with_parent)
    s = server.stats()
    print(f"{PROG}: stopped after {s['messages']} messages, {s['commands']} commands, "
          f"{s['unknown_script']} ignored script lines", file=sys.stderr)
    return 0


def _write_stats(server: UR5Server, path: str) -> None:
    data = server.stats()
    data["slot_counts"] = {str(k): v for k, v in data["slot_counts"].items()}
    data["slots"] = list(server.slots)
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f)
    os.replace(tmp, path)


@contextlib.contextmanager
def serve_subprocess(
    args: Sequence[str] = (), timeout: float = 10.0
) -> Iterator[tuple[tuple[int, int], subprocess.Popen]]:
    """Run ``python -m taskforge.devices.ur.server *args``; yield ((port, dashboard port),
    process). The child is always terminated on exit (SIGTERM, then SIGKILL after ``timeout``).
    Raises :class:`DeviceError` if no address line comes within ``timeout`` seconds (the child's
    last stderr line, e.g. a bad option, is in the message)."""
    with serve_module(MODULE, PROG, args, timeout, "address line") as (line, proc):
        yield _ports(line), proc


def _ports(line: str) -> tuple[int, int]:
    """The ports of the child's first line ``tcp://127.0.0.1:<port> dashboard=<port>``."""
    try:
        address, dash = line.split()
        return int(address.rsplit(":", 1)[1]), int(dash.split("=", 1)[1])
    except (ValueError, IndexError):
        raise DeviceError(PROG, f"unexpected first line {line!r}") from None


if __name__ == "__main__":
    raise SystemExit(main())
