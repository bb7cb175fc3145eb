"""Fault injection for the protocol-speaking simulators: one grammar, one injector, every server.

A :class:`Fault` says what goes wrong and when; a server holds a :class:`FaultInjector` built
from a list of them and asks it, on every message it is about to send, whether to corrupt,
drop or hold the message, and, on every tick, whether a one-shot fault (a disconnect, silence,
a device-side fault) is due. The faults a server supports are the shared :data:`LINK_FAULTS`
plus its own device faults (a name -> description mapping the server passes in).

Times are seconds after the injector is *armed*: a server arms it on the first request or
connection of a client, so that ``@2`` means "two seconds into the run", whatever the start-up
took. Every fault that begins is recorded in :attr:`FaultInjector.events` as
``(monotonic time, kind)``: benchmarks measure detection and the safe command from it.

The command-line grammar (``--fault``, repeatable), also accepted by :func:`parse_fault`::

    corrupt=0.01        flip one bit in a sent byte with probability 0.01, from the start
    corrupt=0.01@2      ... from 2 s on
    drop=0.05@2         lose a whole message with probability 0.05, from 2 s on
    delay=0.2/1@2       bursts of delay: from 2 s on, every 1 s, hold every message for 0.2 s
                        (held messages are then sent late, together, as a stalled link does)
    delay=0.3@2         one burst of 0.3 s at 2 s
    disconnect@3        at 3 s, drop the connection (pty hang-up, TCP close)
    silent@3            at 3 s, stop answering for good (commands are still received and run)
    overheat@3          a device fault (names are the server's), at 3 s

Written here rather than taken from a library: the faults act on the servers' own messages at
protocol level (a bit in a status packet, a whole real-time message), which generic network
fault tools (tc netem, toxiproxy) cannot reach on a pty and do not know the framing of.
"""

from __future__ import annotations

import argparse
import math
import random
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from taskforge.runtime.clock import monotonic

__all__ = [
    "LINK_FAULTS",
    "Fault",
    "FaultInjector",
    "add_fault_argument",
    "parse_fault",
]

#: Faults every protocol server supports (device faults come on top, per server).
LINK_FAULTS: dict[str, str] = {
    "corrupt": "flip one bit of a sent byte with probability RATE (corrupt=RATE[@T])",
    "drop": "lose a whole sent message with probability RATE (drop=RATE[@T])",
    "delay": "hold every message for LEN s, every EVERY s (delay=LEN[/EVERY][@T])",
    "disconnect": "drop the connection once (disconnect@T)",
    "silent": "stop answering for good; commands are still run (silent@T)",
}
_RATED = ("corrupt", "drop")


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` (a key of :data:`LINK_FAULTS` or a device fault), starting ``at_s``
    seconds after arming. ``rate`` is the probability of ``corrupt`` (per byte) and ``drop``
    (per message); ``length_s`` and ``every_s`` shape ``delay`` (``every_s`` 0: one burst)."""

    kind: str
    at_s: float = 0.0
    rate: float = 0.0
    length_s: float = 0.0
    every_s: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.at_s) and self.at_s >= 0):
            raise ValueError(f"{self.kind}: the start time must be seconds >= 0, got {self.at_s}")
        if self.kind in _RATED and not 0.0 < self.rate <= 1.0:
            raise ValueError(f"{self.kind}: the rate must be a probability in (0, 1], got "
                             f"{self.rate}")
        if self.kind == "delay":
            if not (math.isfinite(self.length_s) and self.length_s > 0):
                raise ValueError(f"delay: the burst length must be seconds > 0, got "
                                 f"{self.length_s}")
            if not (math.isfinite(self.every_s) and self.every_s >= 0):
                raise ValueError(f"delay: the burst period must be seconds >= 0, got "
                                 f"{self.every_s}")
            if 0 < self.every_s <= self.length_s:
                raise ValueError(f"delay: the burst period ({self.every_s} s) must be longer "
                                 f"than the burst ({self.length_s} s)")

    def __str__(self) -> str:
        at = f"@{self.at_s:g}" if self.at_s else ""
        if self.kind in _RATED:
            return f"{self.kind}={self.rate:g}{at}"
        if self.kind == "delay":
            every = f"/{self.every_s:g}" if self.every_s else ""
            return f"delay={self.length_s:g}{every}{at}"
        return f"{self.kind}{at}"


def parse_fault(text: str, device_faults: Mapping[str, str] | None = None) -> Fault:
    """Parse one ``--fault`` value (see the module docstring); ValueError with a readable
    message (the known kinds, the expected form) for anything else."""
    known = {**LINK_FAULTS, **(device_faults or {})}
    body, _, at = text.strip().partition("@")
    kind, has_value, value = body.partition("=")
    kind = kind.strip()
    if kind not in known:
        raise ValueError(f"unknown fault {kind!r} in {text!r} (known: {', '.join(known)})")
    at_s = _number(at, f"{text!r}: the time after '@'") if at else 0.0
    if kind in _RATED:
        if not has_value:
            raise ValueError(f"{text!r}: expected {kind}=RATE[@T]")
        return Fault(kind, at_s, rate=_number(value, f"{text!r}: the rate"))
    if kind == "delay":
        if not has_value:
            raise ValueError(f"{text!r}: expected delay=LEN[/EVERY][@T]")
        length, _, every = value.partition("/")
        return Fault(kind, at_s, length_s=_number(length, f"{text!r}: the burst length"),
                     every_s=_number(every, f"{text!r}: the burst period") if every else 0.0)
    if has_value:
        raise ValueError(f"{text!r}: {kind} takes no value (expected {kind}[@T])")
    return Fault(kind, at_s)


def _number(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(f"{what}: expected a number, found {text!r}") from None


def add_fault_argument(parser: argparse.ArgumentParser, device_faults: Mapping[str, str]) -> None:
    """Add the repeatable ``--fault SPEC`` option (parsed with :func:`parse_fault`)."""
    kinds = "; ".join(f"{k}: {v}" for k, v in {**LINK_FAULTS, **device_faults}.items())

    def spec(text: str) -> Fault:
        try:
            return parse_fault(text, device_faults)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parser.add_argument("--fault", type=spec, action="append", default=[], metavar="SPEC",
                        help=f"inject a fault, T s after the first client request "
                             f"(repeatable). {kinds}")


@dataclass
class FaultInjector:
    """The faults of one server, asked by its thread (thread-safe; see the module docstring).

    Counters (``counts``): ``corrupted_bytes``, ``corrupted_messages``, ``dropped_messages``,
    ``delayed_messages``, plus one per one-shot fault that fired (its kind).
    """

    faults: Sequence[Fault] = ()
    device_faults: Mapping[str, str] = field(default_factory=dict)
    seed: int = 0
    events: list[tuple[float, str]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        known = {**LINK_FAULTS, **self.device_faults}
        for f in self.faults:
            if f.kind not in known:
                raise ValueError(f"unknown fault {f.kind!r} (known: {', '.join(known)})")
        self.faults = tuple(self.faults)
        self._rng = random.Random(self.seed)
        self._t0: float | None = None
        self._lock = threading.Lock()
        self._fired: set[int] = set()  # indices of faults whose start was recorded
        self._pending: list[tuple[Fault, float]] = []  # added before arming: (fault, onset)
        self._silent = False
        for key in ("corrupted_bytes", "corrupted_messages", "dropped_messages",
                    "delayed_messages"):
            self.counts.setdefault(key, 0)

    # -- state --------------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self._t0 is not None

    def arm(self, now: float | None = None) -> None:
        """Start the fault clock (idempotent: the first call counts)."""
        with self._lock:
            if self._t0 is None:
                self._t0 = monotonic() if now is None else now
                # faults added before any client spoke keep their own onset
                self.faults = (*self.faults, *(
                    Fault(f.kind, max(0.0, at - self._t0), f.rate, f.length_s, f.every_s)
                    for f, at in self._pending))
                self._pending = []

    def add(self, fault: Fault, *, now: float | None = None) -> None:
        """Add a fault while serving; its ``at_s`` counts from now (before the first client's
        contact too: it then begins at that absolute time, or at the contact if later)."""
        known = {**LINK_FAULTS, **self.device_faults}
        if fault.kind not in known:
            raise ValueError(f"unknown fault {fault.kind!r} (known: {', '.join(known)})")
        now = monotonic() if now is None else now
        with self._lock:
            if self._t0 is None:  # not armed yet: the constructor's faults keep their clock
                self._pending.append((fault, now + fault.at_s))
                return
            shifted = Fault(fault.kind, now - self._t0 + fault.at_s, fault.rate, fault.length_s,
                            fault.every_s)
            self.faults = (*self.faults, shifted)

    def _active(self, kind: str, now: float) -> Iterable[tuple[int, Fault]]:
        if self._t0 is None:
            return ()
        elapsed = now - self._t0
        return [(i, f) for i, f in enumerate(self.faults)
                if f.kind == kind and elapsed >= f.at_s]

    def _record(self, index: int, kind: str, when: float) -> None:
        if index not in self._fired:
            self._fired.add(index)
            self.events.append((when, kind))

    def onset(self, kind: str) -> float | None:
        """Monotonic time the first fault of ``kind`` began, or None."""
        return next((t for t, k in self.events if k == kind), None)

    # -- per message --------------------------------------------------------------------------
    def garble(self, data: bytes, now: float | None = None) -> bytes:
        """``data`` with the active ``corrupt`` faults applied (one bit per hit byte)."""
        now = monotonic() if now is None else now
        with self._lock:
            active = self._active("corrupt", now)
            if not active:
                return data
            out, hits = bytearray(data), 0
            for i, f in active:
                self._record(i, "corrupt", self._t0 + f.at_s)
                for k in range(len(out)):
                    if self._rng.random() < f.rate:
                        out[k] ^= 1 << self._rng.randrange(8)
                        hits += 1
            if hits:
                self.counts["corrupted_bytes"] += hits
                self.counts["corrupted_messages"] += 1
            return bytes(out)

    def drops(self, now: float | None = None) -> bool:
        """Whether the message about to be sent is lost (counted)."""
        now = monotonic() if now is None else now
        with self._lock:
            for i, f in self._active("drop", now):
                self._record(i, "drop", self._t0 + f.at_s)
                if self._rng.random() < f.rate:
                    self.counts["dropped_messages"] += 1
                    return True
            return False

    def hold_until(self, now: float | None = None) -> float | None:
        """If a delay burst is on at ``now``, the monotonic time it ends (messages are held
        until then); else None. Count each held message with :meth:`count_delayed`."""
        now = monotonic() if now is None else now
        with self._lock:
            ends = None
            for i, f in self._active("delay", now):
                into = now - self._t0 - f.at_s
                if f.every_s:
                    start = math.floor(into / f.every_s) * f.every_s
                elif into >= f.length_s:
                    continue
                else:
                    start = 0.0
                if into - start < f.length_s:
                    self._record(i, "delay", self._t0 + f.at_s)
                    end = self._t0 + f.at_s + start + f.length_s
                    ends = end if ends is None else max(ends, end)
            return ends

    def count_delayed(self, n: int = 1) -> None:
        with self._lock:
            self.counts["delayed_messages"] += n

    # -- one-shot faults ----------------------------------------------------------------------
    def due(self, now: float | None = None) -> list[str]:
        """One-shot faults (``disconnect``, ``silent``, device faults) that became due since
        the last call, in start order; each is returned once and counted."""
        now = monotonic() if now is None else now
        out: list[tuple[float, str]] = []
        with self._lock:
            if self._t0 is None:
                return []
            elapsed = now - self._t0
            for i, f in enumerate(self.faults):
                if f.kind in _RATED or f.kind == "delay" or i in self._fired:
                    continue
                if elapsed >= f.at_s:
                    self._record(i, f.kind, self._t0 + f.at_s)
                    self.counts[f.kind] = self.counts.get(f.kind, 0) + 1
                    if f.kind == "silent":
                        self._silent = True
                    out.append((f.at_s, f.kind))
        return [k for _, k in sorted(out)]

    @property
    def silent(self) -> bool:
        """Whether a ``silent`` fault has fired (returned by :meth:`due`)."""
        return self._silent

    def stats(self) -> dict:
        """Counters and the fault onsets (seconds after arming), for a server's ``--stats``."""
        with self._lock:
            t0 = self._t0
            onsets = [(k, round(t - t0, 6)) for t, k in self.events] if t0 is not None else []
            return {"faults": [str(f) for f in self.faults], **self.counts, "onsets": onsets}
