"""The real UR5 driver: TCP to the controller's real-time port (30003), as the study ran it.

One read-write cycle is one received real-time message (the controller pushes one every 8 ms on
CB3) followed by one program line (:class:`~taskforge.devices.ur.commands.ScriptWriter`). Bytes
are framed and parsed only by :mod:`taskforge.devices.ur.protocol`; this module moves them,
keeps score and applies the protective-stop policy.

Failures: a stream that falls silent for ``silence_s``, closes, or sends a message of unknown
size (or, on one connection, of another size than its first message: a corrupt size field) is
reconnected (``retries`` attempts, ``retry_delay_s`` apart); when that fails,
:class:`DeviceError` names the address. A message whose content is implausible (NaN, an
impossible mode) or inconsistent with the stream (:class:`StreamCheck`) is dropped and counted
in ``stats["implausible"]``, never passed on. The first line on every connection, sent as soon
as it is made (before its first message arrives, so that a controller that accepts program
lines but does not stream still gets it), is stopj.

Corruption: the real-time stream has no checksum, so a flipped bit inside a double is found only
by the consistency of what the controller reports (:class:`StreamCheck`: actual against target,
positions against speeds, time steps against the stream period, the tool point against the
flange). What passes is bounded by :class:`ConsistencyBounds` (e.g. a joint position off by at
most ``slack_rad + slack_rad_s * dt``, about 2.6 mrad at 8 ms); flips in fields nothing reads
(currents, temperatures, internal doubles) are not looked for.

Counters (``stats``): see :data:`STAT_KEYS`; ``implausible`` includes ``inconsistent``; ``lost``
counts the messages missing from the controller's time steps that never arrived (a dropped
message; not the refused ones), ``late`` the cycles that waited more than three stream periods
for an accepted message (a stalled link), ``skipped`` the messages not acted on because a newer
one had arrived.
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
from taskforge.devices.ur import kinematics as kin
from taskforge.devices.ur import protocol as urp
from taskforge.devices.ur.device import packet_from_state
from taskforge.errors import DeviceError, ProtocolError

STAT_KEYS = (
    "ok",
    "implausible",
    "inconsistent",
    "lost",
    "late",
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


@dataclasses.dataclass(frozen=True)
class ConsistencyBounds:
    """How far a real-time message may stray from its stream before it is dropped as corrupt
    (:class:`StreamCheck`). Estimates, loose enough for a real arm (encoder noise, tracking lag,
    the lag of the measured speeds in hard stops) and tight enough to catch a flipped bit that
    matters; to be confirmed on the arm. The controller's targets are its own trajectory, so
    they are held tighter than the measured values."""

    tracking_rad: float = 0.1
    """|q actual - q target| per joint (a UR5 tracks its target within a fraction of a degree)."""
    tracking_rad_s: float = 0.2
    """|qd actual - qd target| per joint."""
    speed_rad_s: float = 1.25 * math.pi
    """|qd| per joint (the joint speed limit is pi rad/s)."""
    joint_rad: float = 2.0 * math.pi + 0.1
    """|q| per joint (+-360 degrees)."""
    slack_rad: float = 1e-3
    """Measured positions: slack of the step check (encoder resolution and noise)."""
    slack_rad_s: float = 0.05
    """Measured speeds: slack of the step check (the speed estimate lags the positions)."""
    target_slack_rad: float = 1e-4
    """Target positions: slack of the step check."""
    target_slack_rad_s: float = 0.02
    """Target speeds: slack of the step check."""
    tool_speed_m_s: float = 4.0
    """Largest speed of the tool point between two messages."""
    slack_m: float = 2e-3
    """The tool point's distance from the flange (a rigid TCP offset) may change this much."""
    period_tolerance: float = 0.02
    """A time step is a whole number of stream periods within this fraction of a period."""
    max_gap_s: float = 1.0
    """Largest controller-time step between two messages of one connection."""


def content_problem(state: urp.RTState, b: ConsistencyBounds) -> str | None:
    """Why one message contradicts itself (None if it does not): actual against target, speeds
    and positions within the arm's range, the speed scaling in 0..1."""
    for j in range(6):
        q, qt = state.q_actual[j], state.q_target[j]
        qd, qdt = state.qd_actual[j], state.qd_target[j]
        if abs(q) > b.joint_rad or abs(qt) > b.joint_rad:
            return f"joint {j} position {q:.6g} / target {qt:.6g} rad is out of range"
        if abs(q - qt) > b.tracking_rad:
            return (f"q_actual[{j}] {q:.6g} rad is {abs(q - qt):.3g} rad from its target "
                    f"(bound {b.tracking_rad:g})")
        if abs(qd) > b.speed_rad_s or abs(qdt) > b.speed_rad_s:
            return f"joint {j} speed {qd:.6g} / target {qdt:.6g} rad/s is out of range"
        if abs(qd - qdt) > b.tracking_rad_s:
            return (f"qd_actual[{j}] {qd:.6g} rad/s is {abs(qd - qdt):.3g} rad/s from its "
                    f"target (bound {b.tracking_rad_s:g})")
    if not 0.0 <= state.speed_scaling <= 1.0:
        return f"speed_scaling {state.speed_scaling:.6g} is not in 0..1"
    return None


def _multiple(dt: float, period: float, tolerance: float) -> bool:
    """``dt`` is a whole number of ``period``, or ``period`` is 2, 3 or 4 of ``dt`` (the
    learned period was a multiple of the real one), within ``tolerance`` of a period."""
    k = dt / period
    n = round(k)
    if n >= 1:
        return abs(k - n) <= tolerance
    m = round(period / dt)
    return 2 <= m <= 4 and abs(dt * m - period) <= tolerance * period


def step_problem(prev: urp.RTState, state: urp.RTState, period: float | None,
                 b: ConsistencyBounds) -> str | None:
    """Why ``state`` cannot follow ``prev`` on one stream (None if it can): the controller time
    advances by whole stream periods; over the step, each joint (actual and target) moved at a
    mean speed between its two reported speeds and its new speed is no farther from that mean
    than its old one (within the slacks); the tool point moved at most ``tool_speed_m_s`` and
    kept its distance from the flange."""
    dt = state.time - prev.time
    if not 0.0 < dt <= b.max_gap_s:
        return f"controller time went from {prev.time:.6f} s to {state.time:.6f} s"
    if period is not None and not _multiple(dt, period, b.period_tolerance):
        return (f"controller time step {dt * 1000:.4g} ms is not a whole number of stream "
                f"periods ({period * 1000:.4g} ms)")
    for name, q1, v1, q0, v0, slack_q, slack_v in (
        ("q_actual", state.q_actual, state.qd_actual, prev.q_actual, prev.qd_actual,
         b.slack_rad, b.slack_rad_s),
        ("q_target", state.q_target, state.qd_target, prev.q_target, prev.qd_target,
         b.target_slack_rad, b.target_slack_rad_s),
    ):
        why = _joint_step(name, q1, v1, q0, v0, dt, slack_q / dt + slack_v, slack_v)
        if why is not None:
            return why
    return _tool_problem(prev, state, dt, b)


def _joint_step(name: str, q1, v1, q0, v0, dt: float, slack_mean: float,
                slack_v: float) -> str | None:
    for j in range(6):
        mean = (q1[j] - q0[j]) / dt
        lo, hi = (v0[j], v1[j]) if v0[j] <= v1[j] else (v1[j], v0[j])
        if not lo - slack_mean <= mean <= hi + slack_mean:
            return (f"{name}[{j}] moved at {mean:.4g} rad/s over {dt * 1000:.4g} ms, outside "
                    f"its reported speeds {v0[j]:.4g}..{v1[j]:.4g} rad/s")
        if abs(v1[j] - mean) > abs(v0[j] - mean) + slack_v:
            return (f"the speed {v1[j]:.4g} rad/s of {name}[{j}] does not fit its motion "
                    f"({mean:.4g} rad/s over {dt * 1000:.4g} ms, from {v0[j]:.4g})")
    return None


def _tool_problem(prev: urp.RTState, state: urp.RTState, dt: float,
                  b: ConsistencyBounds) -> str | None:
    t1, t0 = state.tool_vector[:3], prev.tool_vector[:3]
    moved = math.dist(t1, t0)
    if moved > b.tool_speed_m_s * dt + b.slack_m:
        return f"the tool point moved {moved:.4g} m in {dt * 1000:.4g} ms"
    r1 = math.dist(t1, kin.flange_position(state.q_actual))
    r0 = math.dist(t0, kin.flange_position(prev.q_actual))
    if abs(r1 - r0) > b.slack_m:
        return (f"the tool point's distance from the flange changed from {r0:.4g} m to "
                f"{r1:.4g} m")
    return None


def change(prev: urp.RTState, state: urp.RTState, b: ConsistencyBounds) -> str | None:
    """A discrete change from ``prev`` (safety or robot mode, digital inputs): a single flipped
    bit can turn one valid mode into another (3 and 2, 7 and 5), so a change counts only once the
    next message confirms it. The speed scaling is continuous (a real controller ramps it fast on
    a stop), so it is not held here: its range is checked with the message's plausibility."""
    if state.safety_mode != prev.safety_mode:
        return f"safety mode {prev.safety_mode} -> {state.safety_mode}"
    if state.robot_mode != prev.robot_mode:
        return f"robot mode {prev.robot_mode} -> {state.robot_mode}"
    if state.digital_inputs != prev.digital_inputs:
        return f"digital inputs {prev.digital_inputs:#x} -> {state.digital_inputs:#x}"
    return None


class StreamCheck:
    """Accept or reject the messages of one controller's stream, in stream order.

    A message must be consistent in itself (:func:`content_problem`) and follow the reference,
    the last accepted message (:func:`step_problem`). A rejected message is kept as the
    candidate: when the next one does not follow the reference but follows the candidate, the
    reference was the odd one out (e.g. the first message of a connection was corrupt) and the
    stream goes on from there. A discrete :func:`change` is held the same way, without being
    counted, and accepted with the next message that confirms it (one stream period later);
    one that is not confirmed is counted then.

    ``inconsistent`` counts the messages dropped as inconsistent, ``lost`` the stream periods
    missing between accepted messages that no message was received for (the dropped ones and
    those the framer refused, reported with :meth:`refused`, are not lost). The stream period is
    learned from two equal time steps (kept across :meth:`reset`: it is the same controller).
    """

    def __init__(self, bounds: ConsistencyBounds | None = None):
        self.bounds = bounds or ConsistencyBounds()
        self.inconsistent = 0
        self.lost = 0
        self.period: float | None = None
        self._last_dt: float | None = None
        self.reset()

    def reset(self) -> None:
        """A new connection: no reference yet."""
        self._ref: urp.RTState | None = None
        self._candidate: urp.RTState | None = None
        self._held = False  # the candidate is a change waiting for confirmation
        self._seen = 0  # messages received and not accepted since the reference
        self._cand_seen = 0  # of those, the ones received after the candidate

    def refused(self, n: int = 1) -> None:
        """``n`` messages were received but refused before :meth:`accept` (implausible)."""
        self._seen += n
        self._cand_seen += n

    def accept(self, state: urp.RTState) -> str | None:
        """None if ``state`` is accepted (it becomes the reference), else why it is not."""
        b = self.bounds
        why = content_problem(state, b)
        if why is not None:
            self.inconsistent += 1
            self._seen += 1
            self._cand_seen += 1
            return why
        ref = self._ref
        if ref is None:
            self._ref = state
            return None
        why, held = self._follows(ref, state)
        if why is None:
            self._drop_candidate()
            self._advance(ref, state)
            return None
        cand = self._candidate
        if cand is not None and self._follows(cand, state)[0] is None:
            self._candidate = None  # confirmed (a change), or the reference was the odd one
            self._advance(cand, state, self._cand_seen)
            return None
        self._drop_candidate()
        self._candidate, self._held, self._cand_seen = state, held, 0
        self._seen += 1
        if not held:
            self.inconsistent += 1
            return why
        return f"{why}: waiting for the next message to confirm it"

    def _follows(self, prev: urp.RTState, state: urp.RTState) -> tuple[str | None, bool]:
        """(why ``state`` cannot follow ``prev``, whether that is only a discrete change)."""
        why = step_problem(prev, state, self.period, self.bounds)
        if why is not None:
            return why, False
        why = change(prev, state, self.bounds)
        return why, why is not None

    def _drop_candidate(self) -> None:
        if self._candidate is not None and self._held:
            self.inconsistent += 1  # a change the next message did not confirm
        self._candidate, self._held = None, False

    def _advance(self, prev: urp.RTState, state: urp.RTState, seen: int | None = None) -> None:
        """``state`` accepted after ``prev`` (the reference, or the candidate with the
        ``seen`` messages received after it): count the stream periods lost between them."""
        dt = state.time - prev.time
        self._learn(dt)
        if self.period is not None:
            between = self._seen if seen is None else seen
            self.lost += max(0, round(dt / self.period) - 1 - between)
        self._ref, self._seen, self._cand_seen = state, 0, 0

    def _learn(self, dt: float) -> None:
        if dt > 0.1:  # not a stream period
            return
        period = self.period
        if period is None:
            last, self._last_dt = self._last_dt, dt
            if last is not None and abs(dt - last) <= 0.01 * dt:
                self.period = dt
        elif dt < period * (1.0 - self.bounds.period_tolerance):
            self.period = dt  # a finer period divides the learned one (_multiple)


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
        self._sock: socket.socket | None = None
        self._poller: Any = None
        self._framer = urp.MessageFramer()
        bounds = bounds or ConsistencyBounds()  # a connection may fall silent for silence_s
        self._check = StreamCheck(dataclasses.replace(
            bounds, max_gap_s=max(bounds.max_gap_s, 2.0 * silence_s)))
        self._size: int | None = None  # message size of this connection
        self._last_rejected: str | None = None
        self._writer = uc.ScriptWriter(settings)
        self._monitor = uc.SafetyMonitor(policy, self.port)
        self._stop_line = urp.stopj(settings.stopj_accel).encode()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_sock"] = None
        state["_poller"] = None
        state["_framer"] = urp.MessageFramer()
        return state

    # -- lifecycle ----------------------------------------------------------------------------
    def open(self) -> None:
        """Connect, send stopj, and wait for the first message (idempotent)."""
        if self._sock is not None:
            return
        self._connect()

    def _connect(self) -> None:
        try:
            sock = socket.create_connection((self.host, self.tcp_port), self.connect_timeout_s)
        except OSError as exc:
            raise DeviceError(self.port, f"cannot connect: {_why(exc)}") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self._sock = sock
        self._poller = select.poll()
        self._poller.register(sock, select.POLLIN)
        self._framer = urp.MessageFramer()
        self._check.reset()
        self._size = None
        self._writer.forget()
        before = self.stats["implausible"]
        try:
            self._send(self._stop_line)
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

    def _implausible_since(self, before: int) -> str:
        """`` (n implausible messages dropped, last: ...)`` if any were dropped since
        ``stats["implausible"]`` was ``before``."""
        n = self.stats["implausible"] - before
        if not n:
            return ""
        return f" ({n} implausible messages dropped, last: {self._last_rejected})"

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
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()

    # -- one cycle ----------------------------------------------------------------------------
    def exchange(self, command: Command) -> tuple[float, ...] | None:
        if self._sock is None:
            raise DeviceError(self.port, "exchange() before open()")
        dropped = self.stats["implausible"]
        waiting = time.monotonic()
        try:
            state = self._receive()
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
        period = self._check.period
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

    def _receive(self) -> urp.RTState | None:
        """The newest complete message (waiting up to ``silence_s`` for the first one)."""
        sock, poller = self._sock, self._poller
        newest = None
        deadline = time.monotonic() + self.silence_s
        while newest is None:
            left = deadline - time.monotonic()
            if left <= 0 or not poller.poll(max(1, math.ceil(left * 1000))):
                return None
            newest = self._drain(sock, newest)
        return newest

    def _drain(self, sock: socket.socket, newest: urp.RTState | None) -> urp.RTState | None:
        """Read everything that already arrived (the socket is non-blocking): acting on the
        newest message only, as the study did, a late cycle skips the stale ones."""
        while True:
            try:
                data = sock.recv(_RECV)
            except (BlockingIOError, InterruptedError):
                return newest
            if not data:
                if newest is None:
                    raise ConnectionResetError(errno.ECONNRESET, "the controller closed the "
                                               "stream")
                return newest  # the next cycle finds out
            newest = self._feed(data, newest)

    def _feed(self, data: bytes, newest: urp.RTState | None) -> urp.RTState | None:
        """Frame ``data``; check every message in order; the newest accepted one."""
        framer, stats, check = self._framer, self.stats, self._check
        before = framer.stats["implausible"]
        states = framer.feed(data)
        if framer.stats["implausible"] != before:
            stats["implausible"] += framer.stats["implausible"] - before
            check.refused(framer.stats["implausible"] - before)
            self._last_rejected = framer.last_implausible
        for state in states:
            if self._size is None:
                self._size = state.size
            elif state.size != self._size:
                raise ProtocolError(f"real-time message size changed from {self._size} to "
                                    f"{state.size} bytes on one connection (a corrupt size "
                                    "field: the stream cannot be framed any more)")
            inconsistent = check.inconsistent
            why = check.accept(state)
            if check.inconsistent != inconsistent:
                stats["implausible"] += check.inconsistent - inconsistent
                stats["inconsistent"] = check.inconsistent
                self._last_rejected = f"inconsistent: {why}"
            if why is not None:
                continue
            if newest is not None:
                stats["skipped"] += 1
            newest = state
        stats["lost"] = check.lost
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
        # (measured: the stopj came 0.5 s later, after the retry delay, on the new connection)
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
