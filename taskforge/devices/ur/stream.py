"""What the UR5 driver accepts of the controller's real-time stream, and why (pure: no I/O).

The real-time stream (port 30003) has no checksum. Over TCP a flipped bit is already unlikely
(TCP's checksum, Ethernet's CRC-32), but a bit flipped where those do not look (a NIC, a
switch's memory, a driver) reaches the application as valid-looking doubles. Two defences,
applied in this order by :class:`StreamReceiver`:

1. **Copies** (:class:`CopyVote`): the controller sends every message to every client of port
   30003, so the driver opens ``streams`` connections (default 2) and a message counts only
   when every one of them carried it with identical :data:`CONFIRMED_FIELDS` (everything the
   driver reads: the packet's fields, the modes, the inputs, the time). A corruption on one
   connection cannot turn into the same bytes on another, so it is never confirmed; it is
   dropped and counted (``mismatched``, ``unconfirmed``). Only the same corruption on every
   connection could pass (:class:`CopyVote` gives the odds). This is the
   redundancy the format lacks; no library does it for a UR stream, hence it is written here.
2. **Consistency** (:class:`StreamCheck`): a confirmed message must also be consistent in itself
   and follow the stream (actual against target, positions against speeds, whole stream
   periods, the tool point against the flange; a mode change only once the next message
   confirms it). With ``streams=1`` this is the only defence, and what passes is bounded by
   :class:`ConsistencyBounds` (about a milliradian of joint position), not exact.

Each connection is framed on its own (:class:`~taskforge.devices.ur.protocol.MessageFramer` with
its size pinned: a corrupt size field drops one message instead of the connection).
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections import OrderedDict

from taskforge.devices.ur import kinematics as kin
from taskforge.devices.ur import protocol as urp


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
    accel_rad_s2: float = 15.0
    """Largest joint acceleration (above the protective stop's braking). Over a step of several
    stream periods (messages refused in between) a speed may change course; the speed checks
    then allow what this acceleration can do within the step."""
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
                 b: ConsistencyBounds, refused: int = 0) -> str | None:
    """Why ``state`` cannot follow ``prev`` on one stream (None if it can): the controller time
    advances by whole stream periods; over the step, each joint (actual and target) moved at a
    mean speed between its two reported speeds and its new speed is no farther from that mean
    than its old one (within the slacks; when ``refused`` messages came in between, also within
    what ``accel_rad_s2`` allows over those periods); the tool point moved at most
    ``tool_speed_m_s`` and kept its distance from the flange."""
    dt = state.time - prev.time
    if not 0.0 < dt <= b.max_gap_s:
        return f"controller time went from {prev.time:.6f} s to {state.time:.6f} s"
    if period is not None and not _multiple(dt, period, b.period_tolerance):
        return (f"controller time step {dt * 1000:.4g} ms is not a whole number of stream "
                f"periods ({period * 1000:.4g} ms)")
    # one period: the speed changes little within it; several, with messages refused between:
    # it may change course (an accelerate-then-brake profile strays a t/4 from the speeds at the
    # ends, a t/2 at most). Only over the refused ones: a step of many periods with nothing
    # refused between is a lost stretch, or a flipped bit of the time, and is held as tightly.
    course = 0.0
    if refused and period is not None:
        course = b.accel_rad_s2 * min(dt, (refused + 1) * period)
    for name, q1, v1, q0, v0, slack_q, slack_v in (
        ("q_actual", state.q_actual, state.qd_actual, prev.q_actual, prev.qd_actual,
         b.slack_rad, b.slack_rad_s),
        ("q_target", state.q_target, state.qd_target, prev.q_target, prev.qd_target,
         b.target_slack_rad, b.target_slack_rad_s),
    ):
        why = _joint_step(name, q1, v1, q0, v0, dt, slack_q / dt + slack_v + course / 4,
                          slack_v + course / 2)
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
        if ref is None:  # the first reference: what was refused before it is not between two
            self._ref, self._seen, self._cand_seen = state, 0, 0
            return None
        why, held = self._follows(ref, state, self._seen)
        if why is None:
            self._drop_candidate()
            self._advance(ref, state)
            return None
        cand = self._candidate
        if cand is not None and self._follows(cand, state, self._cand_seen)[0] is None:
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

    def _follows(self, prev: urp.RTState, state: urp.RTState,
                 refused: int = 0) -> tuple[str | None, bool]:
        """(why ``state`` cannot follow ``prev``, whether that is only a discrete change), with
        ``refused`` messages received between them."""
        why = step_problem(prev, state, self.period, self.bounds, refused)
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


#: the :class:`~taskforge.devices.ur.protocol.RTState` fields the driver reads: the packet's
#: (:func:`~taskforge.devices.ur.device.packet_from_state`), the checks' and the safety policy's
CONFIRMED_FIELDS = ("size", "time", "q_actual", "qd_actual", "q_target", "qd_target",
                    "tool_vector", "safety_mode", "robot_mode", "speed_scaling", "digital_inputs")


def confirmed_fields(state: urp.RTState) -> bytes:
    """The bit patterns of :data:`CONFIRMED_FIELDS` (two copies agree when these are equal:
    bits, not values, so that a flipped sign of a 0.0 is a difference)."""
    values: list[float] = []
    for name in CONFIRMED_FIELDS:
        v = getattr(state, name)
        if isinstance(v, tuple):
            values.extend(v)
        else:
            values.append(v)
    return struct.pack(f">{len(values)}d", *values)


_key = struct.Struct(">d").pack  #: a ballot's key: the bits of a controller time


@dataclasses.dataclass
class _Ballot:
    time: float
    copies: dict[int, bytes | None] = dataclasses.field(default_factory=dict)  # None: refused
    why: str = ""  # why a framer refused a copy (the latest)


class CopyVote:
    """Confirm each real-time message by identical copies from ``copies`` connections (all of
    them by default: ``quorum`` lower trades strength for availability, see below).

    :meth:`add` takes one framed message of connection ``source`` (or the
    :class:`~taskforge.devices.ur.protocol.Refused` mark of one its framer dropped) and returns
    it once ``quorum`` connections delivered it with equal :func:`confirmed_fields`, else None.
    Messages are keyed by the bits of their controller time; a copy whose time field is
    corrupt has a key of its own and is never confirmed (one not after the newest confirmed
    time is ignored).

    Messages given up are counted once, however many copies they had: when a confirmation
    gives up the pending messages before it, they count as many as the most copies any one
    connection gave among them (a copy with a corrupt time is not a message more).
    ``implausible`` if a framer dropped a copy, else ``mismatched`` if every connection
    delivered one and they disagree, else ``unconfirmed`` (a copy missing or with a corrupt
    time, from a connection that had already joined the vote; a message sent before a
    connection was made is not counted). ``window`` bounds the pending messages (a stalled
    connection: 512 is 4 s at 125 Hz, 1 s at 500 Hz, beyond any ``silence_s``).
    :meth:`take_refused` returns the number given up since its last call (the stream check
    counts them as received, not lost); ``last_refused`` says why the latest was.

    What it guarantees: a message is passed on only if ``quorum`` connections delivered the same
    bits in every field read. A corruption on fewer than ``quorum`` connections, or different
    corruptions on several, is never passed on. Only the *same* corruption on ``quorum``
    independent links could be, which for a flipped bit takes the same bit of the same byte:
    with ``B`` bytes read (about 300) and ``r`` flipped bits per byte, about ``B r^2 / 8`` per
    message for two copies (``r = 1e-3``, a link that loses half its messages to corruption:
    2e-5; ``r = 1e-6``: 4e-11), and the consistency check that follows refuses the flips of
    large effect.
    """

    def __init__(self, copies: int, quorum: int | None = None, window: int = 512):
        if copies < 1:
            raise ValueError(f"copies must be >= 1, not {copies}")
        quorum = copies if quorum is None else quorum
        if not 1 <= quorum <= copies:
            raise ValueError(f"quorum must be in 1..{copies}, not {quorum}")
        self.copies, self.quorum, self.window = copies, quorum, window
        self.confirmed = self.implausible = self.mismatched = self.unconfirmed = 0
        self.last_refused: str | None = None
        self.reset()

    def reset(self) -> None:
        """New connections: nothing pending."""
        self._pending: OrderedDict[bytes, _Ballot] = OrderedDict()
        self._decided: OrderedDict[bytes, None] = OrderedDict()  # recent keys, for late copies
        self._refused = 0
        self._newest = -math.inf  # the time of the newest message confirmed
        self._joined: dict[int, float] = {}  # source -> the time of its first confirmed copy

    def take_refused(self) -> int:
        n, self._refused = self._refused, 0
        return n

    def add(self, source: int, msg: urp.RTState | urp.Refused) -> urp.RTState | None:
        refused = isinstance(msg, urp.Refused)
        if self.copies == 1:
            if refused:
                self._count({"implausible": 1}, msg.why)
                return None
            self.confirmed += 1
            return msg
        key = _key(msg.time)
        if key in self._decided:
            return None  # a late copy of a decided message: nothing to decide
        ballot = self._pending.get(key)
        if ballot is None:
            if not math.isfinite(msg.time) or msg.time <= self._newest:
                return None  # a corrupt time (it could not be confirmed any more): which
                # message this was is unknown, and its other copies' ballot counts it
            ballot = self._pending[key] = _Ballot(msg.time)
            self._trim()
        if source in ballot.copies:
            return None  # a repeat
        value = None if refused else confirmed_fields(msg)
        ballot.copies[source] = value
        if refused:
            ballot.why = msg.why
        if value is not None and sum(v == value for v in ballot.copies.values()) >= self.quorum:
            self._confirm(key, ballot)
            return msg
        if len(ballot.copies) == self.copies or not self._reachable(ballot):
            self._give_up([(key, ballot)], "mismatched")
        return None

    def _confirm(self, key: bytes, ballot: _Ballot) -> None:
        self.confirmed += 1
        self._newest = ballot.time
        for k in ballot.copies:
            self._joined.setdefault(k, ballot.time)
        self._settle(key)
        self._give_up([(k, b) for k, b in self._pending.items() if b.time < ballot.time],
                      "unconfirmed")

    def _reachable(self, ballot: _Ballot) -> bool:
        """Whether the copies still to come could make a quorum with one already there."""
        left = self.copies - len(ballot.copies)
        values = [v for v in ballot.copies.values() if v is not None]
        best = max((sum(v == w for w in values) for v in values), default=0)
        return best + left >= self.quorum

    def _trim(self) -> None:
        while len(self._pending) > self.window:
            self._give_up([next(iter(self._pending.items()))], "unconfirmed")

    def _give_up(self, ballots: list[tuple[bytes, _Ballot]], counter: str) -> None:
        """Give ``ballots`` up: counted as many messages as the most copies one connection gave
        among those that count (``counter``, or ``implausible`` for one with a refused copy);
        an ``unconfirmed`` one is not counted if it was sent before enough connections had
        joined to confirm it."""
        counted, why = [], ""
        for key, ballot in ballots:
            self._settle(key)
            kind, reason = self._kind(ballot, counter)
            if kind is not None:
                counted.append((kind, ballot))
                why = f"the message of controller time {ballot.time:.6f} s: {reason}"
        if not counted:
            return
        n = max(sum(k in b.copies for _, b in counted) for k in range(self.copies))
        bad = min(n, sum(kind == "implausible" for kind, _ in counted))
        other = counted[-1][0] if counted[-1][0] != "implausible" else counter
        self._count({"implausible": bad, other: n - bad}, why)

    def _kind(self, ballot: _Ballot, counter: str) -> tuple[str | None, str]:
        came = len(ballot.copies)
        if None in ballot.copies.values():
            n = sum(v is None for v in ballot.copies.values())
            copies = "a copy" if n == 1 else f"{n} copies"
            return "implausible", f"{copies} refused ({ballot.why})"
        if counter == "mismatched":
            return counter, f"its {came} copies differ"
        there = sum(self._joined.get(k, math.inf) <= ballot.time for k in range(self.copies)
                    if k not in ballot.copies)
        if came + there < self.quorum:
            return None, ""  # sent before the connections that would confirm it were made
        return counter, f"it came on {came} of {self.copies} connections"

    def _settle(self, key: bytes) -> None:
        self._pending.pop(key, None)
        self._decided[key] = None
        while len(self._decided) > self.window:
            self._decided.popitem(last=False)

    def _count(self, counts: dict[str, int], why: str) -> None:
        for counter, n in counts.items():
            if n:
                setattr(self, counter, getattr(self, counter) + n)
                self._refused += n
                self.last_refused = f"{counter}: {why}" if counter != "implausible" else why


class StreamReceiver:
    """Everything the driver does with the bytes it receives, as a pure function of them:
    frame each connection, confirm by copies (:class:`CopyVote`), check (:class:`StreamCheck`).

    :meth:`feed` takes the bytes of connection ``source`` and returns the messages accepted,
    in stream order; it raises :class:`~taskforge.errors.ProtocolError` when a connection
    cannot be framed (the driver reconnects, and calls :meth:`reset`). ``stats`` holds the
    refusal counters (``implausible`` is every message refused, the others are the reasons;
    ``misframed`` counts copies); ``last_rejected`` the latest reason.
    """

    STAT_KEYS = ("implausible", "inconsistent", "mismatched", "unconfirmed", "misframed")

    def __init__(self, streams: int = 2, bounds: ConsistencyBounds | None = None):
        self.streams = streams
        self.vote = CopyVote(streams)
        self.check = StreamCheck(bounds)
        self.stats: dict[str, int] = dict.fromkeys(self.STAT_KEYS, 0)
        self.last_rejected: str | None = None
        self.reset()

    def reset(self) -> None:
        """New connections."""
        self.framers = [urp.MessageFramer(pin=True) for _ in range(self.streams)]
        self.vote.reset()
        self.check.reset()

    def feed(self, source: int, data: bytes) -> list[urp.RTState]:
        framer = self.framers[source]
        misframed = framer.stats["misframed"]
        try:
            messages = framer.feed(data, refused=True)
        finally:
            self.stats["misframed"] += framer.stats["misframed"] - misframed
        vote, out = self.vote, []
        for msg in messages:
            confirmed = vote.add(source, msg)
            given_up = vote.take_refused()
            if given_up:
                self.stats["implausible"] += given_up
                self.stats["mismatched"], self.stats["unconfirmed"] = (vote.mismatched,
                                                                       vote.unconfirmed)
                self.check.refused(given_up)
                self.last_rejected = vote.last_refused
            if confirmed is not None and self._accept(confirmed):
                out.append(confirmed)
        return out

    def _accept(self, state: urp.RTState) -> bool:
        check = self.check
        inconsistent = check.inconsistent
        why = check.accept(state)
        if check.inconsistent != inconsistent:
            self.stats["implausible"] += check.inconsistent - inconsistent
            self.stats["inconsistent"] = check.inconsistent
            self.last_rejected = f"inconsistent: {why}"
        return why is None
