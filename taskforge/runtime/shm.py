"""Shared-memory channel between the environment process and one device-loop process.

One POSIX shared-memory segment (:class:`multiprocessing.shared_memory.SharedMemory`) per device,
viewed through numpy arrays and memoryviews. Everything is 8-byte aligned int64 / float64:

* **ring** of ``capacity`` packet rows ``(t, f1 .. fn)`` (float64), a write counter and one sequence
  number per row (seqlock): the writer sets the row's sequence to ``2w + 1`` (odd: writing), writes
  the row, sets it to ``2w + 2`` (even: packet ``w`` complete) and only then bumps the counter to
  ``w + 1``. A reader copies the row between two reads of its sequence number and accepts it only if
  both equal ``2w + 2``, so it never returns a torn row.
* **command slot**: values, the time they were sent, and a sequence number (same seqlock; the
  number of commands sent is ``seq // 2``).
* **schedule**: ``t0`` and ``period`` of the device loop's phase lock, with a seqlock whose
  ``seq // 2`` is the epoch counter.
* **status**: loop state (:class:`LoopState`), a stop flag, the loop's pid, a bounded UTF-8 error
  message and the port it names, integer counters (:data:`COUNTER_KEYS`) and float gauges
  (:data:`GAUGE_KEYS`).

There is exactly one writer per area (loop: ring, status, counters; environment: command, schedule,
stop flag). The seqlocks rely on stores and loads not being reordered between Python statements,
which holds on x86-64 (TSO); weakly ordered CPUs (ARM) would need fences Python does not expose.

The owner (:meth:`SharedChannel.create`) unlinks the segment on :meth:`~SharedChannel.close`; the
attach side only closes it. Attach from processes started by :mod:`multiprocessing` (``spawn``) of
the owner: they share its resource tracker, so attaching does not make the segment disappear when
the attaching process exits.
"""

from __future__ import annotations

import contextlib
import enum
import os
import secrets
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from multiprocessing import shared_memory

import numpy as np

from taskforge.runtime.base import PacketBuffer

__all__ = [
    "COUNTER_KEYS",
    "DRIVER_STAT_KEYS",
    "GAUGE_KEYS",
    "LOOP_COUNTER_KEYS",
    "NAME_PREFIX",
    "ChannelLayout",
    "LoopState",
    "SharedBuffer",
    "SharedChannel",
]

#: Prefix of every segment name (``/dev/shm/tf_<owner pid>_<random>``), so leaks are recognizable.
NAME_PREFIX = "tf_"

#: Keys of :attr:`Driver.stats` mirrored into the status area of every channel: the union of what
#: the built-in drivers count; a driver uses the names that apply. A device whose driver counts
#: more (a plugin's) declares them in ``Device.stat_keys``; they become the channel's
#: :attr:`ChannelLayout.extra_stats` (at most :data:`MAX_EXTRA_STATS`). Other keys are not
#: mirrored.
DRIVER_STAT_KEYS: tuple[str, ...] = (
    "ok",
    "packets",
    "timeouts",
    "checksum_errors",
    "bad_replies",
    "implausible",
    "protocol_errors",
    "discarded_bytes",
    "resyncs",
    "retries",
    "reconnects",
    "consecutive_failures",
    "skipped",
    "disconnects",
    "commands",
    "protective_stops",
    "unlock_requests",
    "unlock_failures",
    "bad_frames",
    "mode_changes",
    "passive_transitions",
    "wake_unsupported",
    "implausible_odometry",
)
#: Counters maintained by the device loop itself.
LOOP_COUNTER_KEYS: tuple[str, ...] = ("cycles", "safe_commands", "stale_commands", "late_cycles")
COUNTER_KEYS: tuple[str, ...] = DRIVER_STAT_KEYS + LOOP_COUNTER_KEYS
#: Float gauges written by the device loop: the phase lead in use and the last cycle's time (s).
GAUGE_KEYS: tuple[str, ...] = ("lead", "last_cycle")
#: Driver counters a channel can carry beyond :data:`DRIVER_STAT_KEYS`, and the bytes of a name.
MAX_EXTRA_STATS = 16
STAT_NAME_BYTES = 32

MESSAGE_BYTES = 480
PORT_BYTES = 120

_MAGIC = 0x7446_6368_616E_0002  # "tFchan" v2 (v2: extra driver counters)


class LoopState(enum.IntEnum):
    STARTING = 0
    RUNNING = 1
    STOPPED = 2
    FAILED = 3


@dataclass(frozen=True)
class ChannelLayout:
    """Sizes of one channel (picklable; passed to the device-loop process)."""

    n_fields: int  #: packet fields after the timestamp
    n_command: int  #: command values
    capacity: int  #: ring rows
    #: driver counters mirrored beyond :data:`DRIVER_STAT_KEYS` (``Device.stat_keys``)
    extra_stats: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.n_fields < 0 or self.n_command < 0 or self.capacity < 1:
            raise ValueError(f"invalid channel layout {self}")
        object.__setattr__(self, "extra_stats", tuple(self.extra_stats))
        _check_extra_stats(self.extra_stats)


def _check_extra_stats(names: tuple[str, ...]) -> None:
    if len(names) > MAX_EXTRA_STATS:
        raise ValueError(f"at most {MAX_EXTRA_STATS} extra driver counters, got {len(names)}")
    for name in names:
        if not (isinstance(name, str) and name.isidentifier() and name.isascii()
                and len(name) <= STAT_NAME_BYTES):
            raise ValueError(f"a driver counter name must be an ASCII identifier of at most "
                             f"{STAT_NAME_BYTES} characters, got {name!r}")
        if name in COUNTER_KEYS:
            raise ValueError(f"driver counter {name!r} is already a standard counter")
    if len(set(names)) != len(names):
        raise ValueError(f"driver counter names repeat: {list(names)}")


# -- int64 header words -----------------------------------------------------------------------
_H_MAGIC, _H_NFIELDS, _H_NCMD, _H_CAP = 0, 1, 2, 3
_H_COUNT, _H_CMD_SEQ, _H_SCHED_SEQ, _H_STOP = 4, 5, 6, 7
_H_STATE, _H_MSG_LEN, _H_PORT_LEN, _H_PID = 8, 9, 10, 11
_H_NEXTRA = 12
_H_COUNTERS = 13
_N_HEADER = _H_COUNTERS + len(COUNTER_KEYS) + MAX_EXTRA_STATS
# -- float64 words ----------------------------------------------------------------------------
_F_T0, _F_PERIOD, _F_CMD_T = 0, 1, 2
_F_GAUGES = 3
_F_CMD = _F_GAUGES + len(GAUGE_KEYS)
_GAUGE_INDEX = {k: _F_GAUGES + i for i, k in enumerate(GAUGE_KEYS)}

_RETRIES = 1000
_SMALL_WINDOW = 64  # windows up to this size are read row by row (faster than numpy fancy indexing)


def _offsets(layout: ChannelLayout) -> dict[str, tuple[int, int]]:
    """Byte (start, stop) of each area."""
    sizes = [
        ("header", 8 * _N_HEADER),
        ("floats", 8 * (_F_CMD + layout.n_command)),
        ("seq", 8 * layout.capacity),
        ("rows", 8 * layout.capacity * (1 + layout.n_fields)),
        ("msg", MESSAGE_BYTES),
        ("port", PORT_BYTES),
        ("names", MAX_EXTRA_STATS * STAT_NAME_BYTES),
    ]
    out, pos = {}, 0
    for key, size in sizes:
        out[key] = (pos, pos + size)
        pos += size
    return out


def _read_names(shm: shared_memory.SharedMemory, start: int, n: int) -> tuple[str, ...]:
    out = []
    for i in range(n):
        raw = bytes(shm.buf[start + i * STAT_NAME_BYTES:start + (i + 1) * STAT_NAME_BYTES])
        out.append(raw.rstrip(b"\0").decode("ascii", "replace"))
    return tuple(out)


def _encode_bounded(text: str, limit: int) -> bytes:
    """UTF-8 of ``text`` cut to at most ``limit`` bytes at a character boundary."""
    data = text.encode("utf-8", "replace")
    if len(data) <= limit:
        return data
    return data[:limit].decode("utf-8", "ignore").encode("utf-8")


class SharedChannel:
    """The shared-memory channel of one device (see the module docstring)."""

    def __init__(self, shm: shared_memory.SharedMemory, layout: ChannelLayout, owner: bool):
        self._shm = shm
        self.layout = layout
        self.owner = owner
        self.name: str = shm.name
        self.n_fields = layout.n_fields
        self.n_command = layout.n_command
        self.capacity = layout.capacity
        self._width = 1 + layout.n_fields
        off = _offsets(layout)
        buf = shm.buf

        def view(key: str) -> memoryview:
            a, b = off[key]
            return buf[a:b]

        self._mv_header = view("header")
        self._mv_floats = view("floats")
        self._mv_seq = view("seq")
        self._mv_rows = view("rows")
        self._mv_msg = view("msg")
        self._mv_port = view("port")
        self._mv_names = view("names")
        #: header index of every counter: the standard ones, then the layout's extra ones
        self._counter_index = {k: _H_COUNTERS + i
                               for i, k in enumerate(COUNTER_KEYS + layout.extra_stats)}
        self._stat_keys = DRIVER_STAT_KEYS + layout.extra_stats
        # memoryview casts: fastest scalar access from Python (plain int / float objects)
        self._h = self._mv_header.cast("q")
        self._f = self._mv_floats.cast("d")
        self._seq = self._mv_seq.cast("q")
        self._flat = self._mv_rows.cast("d")  # the ring rows, flat
        # numpy views for row and vector copies
        self._rows = np.ndarray((layout.capacity, self._width), np.float64, self._mv_rows)
        self._cmd = np.ndarray((layout.n_command,), np.float64, self._mv_floats, offset=8 * _F_CMD)
        self._seq_np = np.ndarray((layout.capacity,), np.int64, self._mv_seq)
        self._closed = False

    # -- lifecycle --------------------------------------------------------------------------
    @classmethod
    def create(cls, n_fields: int, n_command: int, capacity: int,
               extra_stats: Sequence[str] = ()) -> SharedChannel:
        """A new zeroed channel owned by the calling process (it unlinks it on close)."""
        layout = ChannelLayout(int(n_fields), int(n_command), int(capacity), tuple(extra_stats))
        size = _offsets(layout)["names"][1]
        while True:
            name = f"{NAME_PREFIX}{os.getpid()}_{secrets.token_hex(6)}"
            try:
                shm = shared_memory.SharedMemory(name=name, create=True, size=size)
                break
            except FileExistsError:  # pragma: no cover - 48 random bits
                continue
        ch = cls(shm, layout, owner=True)
        ch._h[_H_NFIELDS] = layout.n_fields
        ch._h[_H_NCMD] = layout.n_command
        ch._h[_H_CAP] = layout.capacity
        for i, key in enumerate(layout.extra_stats):
            start = i * STAT_NAME_BYTES
            ch._mv_names[start:start + len(key)] = key.encode("ascii")
        ch._h[_H_NEXTRA] = len(layout.extra_stats)
        ch._h[_H_STATE] = int(LoopState.STARTING)
        ch._h[_H_MAGIC] = _MAGIC
        return ch

    @classmethod
    def attach(cls, name: str, layout: ChannelLayout | None = None) -> SharedChannel:
        """Attach to the channel ``name``; its sizes are read from the segment (and checked
        against ``layout`` when given)."""
        kwargs = {"track": False} if sys.version_info >= (3, 13) else {}
        shm = shared_memory.SharedMemory(name=name, **kwargs)
        try:
            h = shm.buf[: 8 * _N_HEADER].cast("q")
            try:
                if h[_H_MAGIC] != _MAGIC:
                    raise ValueError(f"shared memory {name!r} is not a taskforge channel")
                sizes = (h[_H_NFIELDS], h[_H_NCMD], h[_H_CAP])
                n_extra = h[_H_NEXTRA]
            finally:
                h.release()
            bare = ChannelLayout(*sizes)
            if not 0 <= n_extra <= MAX_EXTRA_STATS or shm.size < _offsets(bare)["names"][1]:
                raise ValueError(f"channel {name!r} is truncated or corrupt")
            found = ChannelLayout(*sizes, _read_names(shm, _offsets(bare)["names"][0], n_extra))
            if layout is not None and found != layout:
                raise ValueError(f"channel {name!r} has layout {found}, expected {layout}")
        except BaseException:
            shm.close()
            raise
        return cls(shm, found, owner=False)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Release the views and the mapping; the owner also unlinks the segment. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._rows = self._cmd = self._seq_np = None
        for mv in (self._h, self._f, self._seq, self._flat):
            mv.release()
        for mv in (
            self._mv_header,
            self._mv_floats,
            self._mv_seq,
            self._mv_rows,
            self._mv_msg,
            self._mv_port,
            self._mv_names,
        ):
            mv.release()
        try:
            self._shm.close()
        finally:
            if self.owner:
                self.unlink()

    def unlink(self) -> None:
        """Remove the segment name (the owner does it on close; an orphaned loop may do it)."""
        with contextlib.suppress(FileNotFoundError):
            self._shm.unlink()

    def __repr__(self) -> str:
        role = "owner" if self.owner else "attached"
        return f"SharedChannel({self.name!r}, {self.layout}, {role})"

    # -- ring (writer: device loop) ---------------------------------------------------------
    def push(self, row: Sequence[float]) -> None:
        """Append one packet row ``(t, f1 .. fn)`` (single writer)."""
        if len(row) != self._width:
            raise ValueError(f"packet has {len(row)} values, the channel expects {self._width}")
        h, seq = self._h, self._seq
        w = h[_H_COUNT]
        s = w % self.capacity
        seq[s] = 2 * w + 1
        self._rows[s] = row
        seq[s] = 2 * w + 2
        h[_H_COUNT] = w + 1

    @property
    def count(self) -> int:
        """Packets pushed since creation."""
        return self._h[_H_COUNT]

    def latest(self) -> tuple | None:
        """The newest complete row as a tuple of floats, or None when empty."""
        h, seq, rows, cap = self._h, self._seq, self._rows, self.capacity
        for _ in range(_RETRIES):
            c = h[_H_COUNT]
            if c == 0:
                return None
            s = (c - 1) % cap
            expect = 2 * c
            if seq[s] != expect:
                continue  # overwritten by a newer packet meanwhile: take the newest again
            row = rows[s].tolist()
            if seq[s] == expect:
                return tuple(row)
        return None  # pragma: no cover - the writer would have to lap the ring 1000 times

    def window(self, n: int) -> list[tuple]:
        """Up to ``n`` newest complete rows, newest first, consecutive packets."""
        cap = self.capacity
        attempts = 4
        best: list[tuple] = []
        for _ in range(attempts):
            c = self._h[_H_COUNT]
            m = min(int(n), c, cap)
            if m <= 0:
                return []
            if m <= _SMALL_WINDOW:
                out = self._window_rows(c, m)
                if len(out) == m:
                    return out
                if len(out) > len(best):
                    best = out
                continue
            w = np.arange(c - 1, c - 1 - m, -1, dtype=np.int64)
            slots = w % cap
            expect = 2 * w + 2
            before = self._seq_np[slots]  # fancy indexing copies
            data = self._rows[slots]
            after = self._seq_np[slots]
            ok = (before == expect) & (after == expect)
            if ok.all():
                return [tuple(r) for r in data.tolist()]
            bad = int(np.argmin(ok))
            if bad > len(best):
                best = [tuple(r) for r in data[:bad].tolist()]
        # The writer kept overwriting the oldest rows while we copied (a window of the whole
        # ring): the newest consecutive rows that were read intact.
        return best

    def _window_rows(self, c: int, m: int) -> list[tuple]:
        """Rows c-1 .. c-m checked one by one; stops at the first row overwritten meanwhile (only
        the oldest rows can be: the result stays consecutive). [] when even the newest was."""
        seq, flat, cap, width = self._seq, self._flat, self.capacity, self._width
        out = []
        for w in range(c - 1, c - 1 - m, -1):
            s = w % cap
            expect = 2 * w + 2
            if seq[s] != expect:
                break
            a = s * width
            r = tuple(flat[a : a + width])
            if seq[s] != expect:
                break
            out.append(r)
        return out

    # -- command slot (writer: environment) -------------------------------------------------
    def write_command(self, values: Iterable[float], t: float) -> None:
        """Publish a command sent at clock time ``t`` (single writer)."""
        vals = np.asarray(tuple(values), dtype=np.float64)
        if vals.shape != (self.n_command,):
            raise ValueError(f"command has {vals.size} values, the device expects {self.n_command}")
        h = self._h
        s = h[_H_CMD_SEQ]
        h[_H_CMD_SEQ] = s + 1
        self._cmd[:] = vals
        self._f[_F_CMD_T] = t
        h[_H_CMD_SEQ] = s + 2

    def read_command(self) -> tuple[tuple, float] | None:
        """``(values, sent_time)`` of the newest command, or None before the first one (or while
        a writer that died mid-write left the slot inconsistent)."""
        h = self._h
        for _ in range(_RETRIES):
            s = h[_H_CMD_SEQ]
            if s == 0:
                return None
            if s & 1:
                continue
            values = tuple(self._cmd.tolist())
            t = self._f[_F_CMD_T]
            if h[_H_CMD_SEQ] == s:
                return values, t
        return None

    @property
    def commands_sent(self) -> int:
        return self._h[_H_CMD_SEQ] // 2

    # -- schedule (writer: environment) -----------------------------------------------------
    def set_schedule(self, t0: float, period: float) -> None:
        """Publish a new phase (``epoch`` + 1)."""
        h, f = self._h, self._f
        s = h[_H_SCHED_SEQ]
        h[_H_SCHED_SEQ] = s + 1
        f[_F_T0] = t0
        f[_F_PERIOD] = period
        h[_H_SCHED_SEQ] = s + 2

    @property
    def epoch(self) -> int:
        """Schedules published so far (cheap to poll; re-read :meth:`schedule` on a change)."""
        return self._h[_H_SCHED_SEQ] // 2

    def schedule(self) -> tuple[float, float, int]:
        """``(t0, period, epoch)``."""
        h, f = self._h, self._f
        for _ in range(_RETRIES):
            s = h[_H_SCHED_SEQ]
            if s & 1:
                continue
            t0, period = f[_F_T0], f[_F_PERIOD]
            if h[_H_SCHED_SEQ] == s:
                return t0, period, s // 2
        # a writer that died mid-update: the values may be inconsistent (the loop checks period)
        return f[_F_T0], f[_F_PERIOD], h[_H_SCHED_SEQ] // 2  # pragma: no cover

    # -- status -----------------------------------------------------------------------------
    def request_stop(self) -> None:
        self._h[_H_STOP] = 1

    @property
    def stop_requested(self) -> bool:
        return self._h[_H_STOP] != 0

    @property
    def state(self) -> LoopState:
        return LoopState(self._h[_H_STATE])

    @state.setter
    def state(self, value: LoopState) -> None:
        self._h[_H_STATE] = int(value)

    @property
    def pid(self) -> int:
        """Pid of the device-loop process (0 before it attached)."""
        return self._h[_H_PID]

    @pid.setter
    def pid(self, value: int) -> None:
        self._h[_H_PID] = int(value)

    def set_failed(self, port: str, message: str) -> None:
        """Record the failure (message first, state last, so a reader sees both)."""
        for text, mv, idx, limit in (
            (port, self._mv_port, _H_PORT_LEN, PORT_BYTES),
            (message, self._mv_msg, _H_MSG_LEN, MESSAGE_BYTES),
        ):
            data = _encode_bounded(text, limit)
            mv[: len(data)] = data
            self._h[idx] = len(data)
        self.state = LoopState.FAILED

    def error(self) -> tuple[str, str]:
        """``(port, message)`` recorded by :meth:`set_failed` (empty strings when none)."""
        port = bytes(self._mv_port[: self._h[_H_PORT_LEN]]).decode("utf-8", "replace")
        msg = bytes(self._mv_msg[: self._h[_H_MSG_LEN]]).decode("utf-8", "replace")
        return port, msg

    def set_counter(self, key: str, value: int) -> None:
        """Set one of :data:`COUNTER_KEYS` (single writer: the device loop)."""
        self._h[self._counter_index[key]] = value

    def mirror_stats(self, stats: Mapping[str, int]) -> None:
        """Copy the known keys of a Driver's ``stats`` (the standard ones and the layout's
        extra ones) into the counters."""
        h, index = self._h, self._counter_index
        for key in self._stat_keys:
            v = stats.get(key)
            if v is not None:
                h[index[key]] = int(v)

    def counters(self) -> dict[str, int]:
        h = self._h
        return {k: h[i] for k, i in self._counter_index.items()}

    def set_gauge(self, key: str, value: float) -> None:
        self._f[_GAUGE_INDEX[key]] = value

    def gauges(self) -> dict[str, float]:
        f = self._f
        return {k: f[i] for k, i in _GAUGE_INDEX.items()}


class SharedBuffer(PacketBuffer):
    """The environment's read-only :class:`PacketBuffer` view of a channel's ring."""

    __slots__ = ("_ch",)

    def __init__(self, channel: SharedChannel):
        self._ch = channel

    def latest(self) -> tuple | None:
        return self._ch.latest()

    def window(self, n: int) -> list[tuple]:
        return self._ch.window(n)

    @property
    def count(self) -> int:
        return self._ch.count

    @property
    def capacity(self) -> int:
        return self._ch.capacity
