"""Universal Robots real-time client and URScript codec (pure: no I/O, no sleeping).

See ``/work/shared/reference/protocols.md`` section 3. The real-time client interface (port 30003)
streams one message per controller cycle (125 Hz on CB3, 500 Hz on e-Series)::

    int32 message size (big-endian, total bytes including itself), then big-endian doubles

The size depends on the controller software (:data:`LAYOUTS`); a stream is framed by that field,
never by a fixed read size. :func:`decode_message` validates the content (every double finite,
modes and bitmasks integer-valued and in range) so that corrupt bytes raise
:class:`~taskforge.errors.ProtocolError` instead of reaching a policy; :class:`MessageFramer` splits
a TCP byte stream, drops (and counts) implausible messages and fails on an unknown size.

Commands go the other way as URScript lines (:func:`speedj`, :func:`servoj`, :func:`movej`,
:func:`stopj`), with numbers printed at full precision; :func:`parse_script` is the controller side
used by the simulator, a hand-written parser of the tiny ``name(args)`` grammar (never ``eval``).
Encoders raise :class:`ValueError` on bad input; decoders of network data raise ``ProtocolError``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from operator import itemgetter
from typing import Literal, NamedTuple

from taskforge.errors import ProtocolError

# -- ports and dashboard commands -----------------------------------------------------------
DASHBOARD_PORT = 29999
PRIMARY_PORT = 30001
SECONDARY_PORT = 30002
REALTIME_PORT = 30003
RTDE_PORT = 30004

#: Dashboard server (port 29999) commands, one line each.
UNLOCK_PROTECTIVE_STOP = "unlock protective stop\n"
CLOSE_SAFETY_POPUP = "close safety popup\n"
CLOSE_POPUP = "close popup\n"
POWER_ON = "power on\n"
POWER_OFF = "power off\n"
BRAKE_RELEASE = "brake release\n"
ROBOTMODE = "robotmode\n"
SAFETYMODE = "safetymode\n"
DASHBOARD_COMMANDS: frozenset[str] = frozenset(
    c.strip()
    for c in (UNLOCK_PROTECTIVE_STOP, CLOSE_SAFETY_POPUP, CLOSE_POPUP, POWER_ON, POWER_OFF,
              BRAKE_RELEASE, ROBOTMODE, SAFETYMODE)
)

# -- enumerations ---------------------------------------------------------------------------
ROBOT_MODES: dict[int, str] = {
    -1: "no_controller",
    0: "disconnected",
    1: "confirm_safety",
    2: "booting",
    3: "power_off",
    4: "power_on",
    5: "idle",
    6: "backdrive",
    7: "running",
}
ROBOT_MODE_RUNNING = 7

SAFETY_MODES: dict[int, str] = {
    1: "normal",
    2: "reduced",
    3: "protective_stop",
    4: "recovery",
    5: "safeguard_stop",
    6: "system_emergency_stop",
    7: "robot_emergency_stop",
    8: "violation",
    9: "fault",
}
SAFETY_NORMAL = 1
SAFETY_REDUCED = 2
SAFETY_PROTECTIVE_STOP = 3
SAFETY_RECOVERY = 4
SAFETY_SAFEGUARD_STOP = 5
#: Safety modes that end a run: both emergency stops, a safety violation and a fault need a
#: person at the robot. A protective stop (3) is unlocked over the dashboard; recovery (4) and a
#: safeguard stop (5) are waits (the robot resumes once the condition clears), so they are not here.
FATAL_SAFETY_MODES: frozenset[int] = frozenset({6, 7, 8, 9})

# -- real-time message layout ---------------------------------------------------------------
#: Total message size -> controller software versions that send it (protocols.md section 3).
LAYOUTS: dict[int, str] = {
    1044: "3.0-3.1",
    1060: "3.2-3.4",
    1108: "3.5-3.9, 5.0-5.3",
    1116: "3.10-3.13, 5.4-5.8",
    1140: "3.14-3.15, 5.9",
    1220: "5.10",
}

#: ``(RTState field or None for internal doubles, byte offset, number of doubles)`` in wire order.
#: A layout holds every entry that fits in its size; bytes after the table (5.10 only) are
#: internal doubles too. Internal doubles are kept, in wire order, in :attr:`RTState.extra`.
WIRE_TABLE: tuple[tuple[str | None, int, int], ...] = (
    ("time", 4, 1),
    ("q_target", 12, 6),
    ("qd_target", 60, 6),
    ("qdd_target", 108, 6),
    ("i_target", 156, 6),
    ("m_target", 204, 6),
    ("q_actual", 252, 6),
    ("qd_actual", 300, 6),
    ("i_actual", 348, 6),
    ("i_control", 396, 6),
    ("tool_vector", 444, 6),
    ("tcp_speed", 492, 6),
    ("tcp_force", 540, 6),
    ("tool_vector_target", 588, 6),
    ("tcp_speed_target", 636, 6),
    ("digital_inputs", 684, 1),
    ("motor_temperatures", 692, 6),
    ("controller_timer", 740, 1),
    ("test_value", 748, 1),
    ("robot_mode", 756, 1),
    ("joint_modes", 764, 6),
    ("safety_mode", 812, 1),
    (None, 820, 6),
    ("tool_accelerometer", 868, 3),
    (None, 892, 6),
    ("speed_scaling", 940, 1),
    ("momentum", 948, 1),
    (None, 956, 2),
    ("v_main", 972, 1),
    ("v_robot", 980, 1),
    ("i_robot", 988, 1),
    ("v_actual", 996, 6),
    ("digital_outputs", 1044, 1),
    ("program_state", 1052, 1),
    ("elbow_position", 1060, 3),
    ("elbow_velocity", 1084, 3),
    ("safety_status", 1108, 1),
    (None, 1116, 3),
)
_TABLE_END = 1140

_BITMASK_LIMIT = 2**32
_INT_LIMIT = 2**31
#: Integer-valued fields: ``name -> (low, high)`` inclusive.
_INT_FIELDS: dict[str, tuple[int, int]] = {
    "digital_inputs": (0, _BITMASK_LIMIT - 1),
    "robot_mode": (-1, 7),
    "joint_modes": (-_INT_LIMIT, _INT_LIMIT - 1),
    "safety_mode": (1, 9),
    "digital_outputs": (0, _BITMASK_LIMIT - 1),
    "program_state": (-_INT_LIMIT, _INT_LIMIT - 1),
    "safety_status": (-_INT_LIMIT, _INT_LIMIT - 1),
}
_VERSION_FIELDS = (
    "digital_outputs", "program_state", "elbow_position", "elbow_velocity", "safety_status",
)
_SIZE = struct.Struct(">i")
_TIME = struct.Struct(">d")  # the first double, at offset 4


@dataclass(frozen=True, slots=True)
class RTState:
    """One decoded real-time client message (SI units: rad, rad/s, A, N m, m, V, deg C).

    Fields a layout lacks (older controller software) are ``None``. ``extra`` holds the
    internal doubles (offsets 820, 892, 956, 1116.., 1140..) so that a message re-encodes byte
    for byte. Build one for a simulator with :func:`make_state` or :meth:`zeros`.
    """

    size: int
    time: float
    q_target: tuple[float, ...]
    qd_target: tuple[float, ...]
    qdd_target: tuple[float, ...]
    i_target: tuple[float, ...]
    m_target: tuple[float, ...]
    q_actual: tuple[float, ...]
    qd_actual: tuple[float, ...]
    i_actual: tuple[float, ...]
    i_control: tuple[float, ...]
    tool_vector: tuple[float, ...]
    tcp_speed: tuple[float, ...]
    tcp_force: tuple[float, ...]
    tool_vector_target: tuple[float, ...]
    tcp_speed_target: tuple[float, ...]
    digital_inputs: int
    motor_temperatures: tuple[float, ...]
    controller_timer: float
    test_value: float
    robot_mode: int
    joint_modes: tuple[int, ...]
    safety_mode: int
    tool_accelerometer: tuple[float, ...]
    speed_scaling: float
    momentum: float
    v_main: float
    v_robot: float
    i_robot: float
    v_actual: tuple[float, ...]
    digital_outputs: int | None = None
    program_state: int | None = None
    elbow_position: tuple[float, ...] | None = None
    elbow_velocity: tuple[float, ...] | None = None
    safety_status: int | None = None
    extra: tuple[float, ...] = ()

    @classmethod
    def zeros(cls, size: int = 1060) -> RTState:
        """A plausible idle state of layout ``size``; same as ``make_state(size)``."""
        return make_state(size)


@dataclass(frozen=True, slots=True)
class _Layout:
    """Everything decode/encode need for one message size, computed once per size."""

    size: int
    struct: struct.Struct
    entries: tuple[tuple[str | None, int, int], ...]  # wire entries incl. the internal tail
    pick: itemgetter  # vals -> the RTState fields after ``size``, in field order
    pick_extra: itemgetter  # vals -> the internal doubles, one flat tuple
    int_pos: tuple[int, ...]  # positions in pick's result holding an int scalar
    joint_modes_pos: int
    checks: tuple[tuple[str, int, int, int], ...]  # (field, vals index, low, high)
    n_extra: int
    absent: tuple[None, ...]  # one None per version field the layout lacks
    setters: tuple[Callable[[RTState, object], None], ...]  # slot setters in RTState field order


_LAYOUT_CACHE: dict[int, _Layout] = {}


def _layout(size: int) -> _Layout | None:
    """The compiled layout of ``size``, or None for an unknown size (compiled on first use)."""
    layout = _LAYOUT_CACHE.get(size)
    if layout is None and size in LAYOUTS:
        layout = _LAYOUT_CACHE[size] = _compile(size)
    return layout


def _entries(size: int) -> tuple[tuple[str | None, int, int], ...]:
    entries = [e for e in WIRE_TABLE if e[1] + 8 * e[2] <= size]
    if size > _TABLE_END:
        entries.append((None, _TABLE_END, (size - _TABLE_END) // 8))
    return tuple(entries)


def _compile(size: int) -> _Layout:
    entries = _entries(size)
    fields, extra, checks = [], [], []
    for name, offset, count in entries:
        index = 1 + (offset - 4) // 8  # vals[0] is the size field
        key = index if count == 1 else slice(index, index + count)
        if name is None:
            extra += range(index, index + count)
            continue
        fields.append((name, key))
        if name in _INT_FIELDS:
            checks += [(name, i, *_INT_FIELDS[name]) for i in range(index, index + count)]
    names = [name for name, _ in fields]
    return _Layout(
        size=size,
        struct=struct.Struct(f">i{(size - 4) // 8}d"),
        entries=entries,
        pick=itemgetter(*(key for _, key in fields)),
        pick_extra=itemgetter(*extra),
        int_pos=tuple(i for i, n in enumerate(names) if n in _INT_FIELDS and n != "joint_modes"),
        joint_modes_pos=names.index("joint_modes"),
        checks=tuple(checks),
        n_extra=sum(count for name, _, count in entries if name is None),
        absent=(None,) * sum(name not in names for name in _VERSION_FIELDS),
        setters=tuple(RTState.__dict__[f.name].__set__ for f in dataclasses.fields(RTState)),
    )


def _known_sizes() -> str:
    return ", ".join(str(s) for s in LAYOUTS)


def _unknown_size(size: int, data: bytes) -> ProtocolError:
    return ProtocolError(
        f"unknown real-time message size {size} (known sizes: {_known_sizes()})", data[:4]
    )


# -- decoding -------------------------------------------------------------------------------
def decode_message(data: bytes) -> RTState:
    """Decode exactly one real-time client message.

    Raises :class:`ProtocolError` if ``data`` is shorter than the size field, the size field is
    not a known layout or differs from ``len(data)``, or the content is implausible (a non-finite
    double, a robot mode outside -1..7, a safety mode outside 1..9, a fractional joint mode, a
    digital input/output bitmask that is not an integer in 0..2**32-1); the message names the
    field.
    """
    if len(data) < 4:
        raise ProtocolError(f"real-time message of {len(data)} bytes has no size field", data)
    (size,) = _SIZE.unpack_from(data)
    layout = _LAYOUT_CACHE.get(size) or _layout(size)
    if layout is None:
        raise _unknown_size(size, data)
    if size != len(data):
        raise ProtocolError(
            f"real-time message size field says {size} bytes but {len(data)} were given", data[:4]
        )
    return _decode(data, 0, layout)


def _decode(buf: bytes | bytearray, offset: int, layout: _Layout) -> RTState:
    """Decode and validate the message of ``layout`` at ``buf[offset:]`` (size already checked)."""
    vals = layout.struct.unpack_from(buf, offset)
    # A finite sum proves every term finite; an infinite one may be an overflow: look closer.
    if not math.isfinite(sum(vals)):
        _check_finite(vals, layout)
    for name, index, low, high in layout.checks:
        value = vals[index]
        if not (low <= value <= high and value.is_integer()):
            raise ProtocolError(_int_problem(name, index, value, low, high, layout))
    parts = list(layout.pick(vals))
    for pos in layout.int_pos:
        parts[pos] = int(parts[pos])
    parts[layout.joint_modes_pos] = tuple(map(int, parts[layout.joint_modes_pos]))
    # Same as RTState(size, *parts, extra=...) (RTState has no __post_init__), but setting the slots
    # directly skips the frozen __init__'s object.__setattr__ per field: ~1.5 us of ~10.
    state = object.__new__(RTState)
    values = (layout.size, *parts, *layout.absent, layout.pick_extra(vals))
    for setter, value in zip(layout.setters, values):
        setter(state, value)
    return state


def _field_name(index: int, layout: _Layout) -> str:
    """``q_actual[2]`` or ``internal@820[1]`` for the double at ``vals[index]``."""
    offset = 4 + 8 * (index - 1)
    for name, start, count in layout.entries:
        if start <= offset < start + 8 * count:
            label = name or f"internal@{start}"
            return label if count == 1 else f"{label}[{(offset - start) // 8}]"
    return f"offset {offset}"  # pragma: no cover - every double belongs to an entry


def _check_finite(vals: tuple, layout: _Layout) -> None:
    for index in range(1, len(vals)):
        if not math.isfinite(vals[index]):
            field = _field_name(index, layout)
            raise ProtocolError(f"real-time message field {field} is not finite ({vals[index]})")


def _int_problem(name: str, index: int, value: float, low: int, high: int, layout: _Layout) -> str:
    field = _field_name(index, layout)
    if name == "robot_mode":
        expected = "a robot mode (-1..7)"
    elif name == "safety_mode":
        expected = "a safety mode (1..9)"
    elif name in ("digital_inputs", "digital_outputs"):
        expected = "a bitmask (an integer in 0..2**32-1)"
    else:
        expected = f"an integer in {low}..{high}"
    return f"real-time message field {field} is {value!r}, not {expected}"


# -- encoding -------------------------------------------------------------------------------
def encode_message(state: RTState, size: int | None = None) -> bytes:
    """Encode ``state`` as a message of layout ``size`` (default ``state.size``).

    Fields the layout lacks are dropped; version fields the state lacks (``None``) and internal
    doubles missing from ``state.extra`` encode as 0.0. Values are written as they are (a
    simulator may inject a NaN on purpose); :func:`decode_message` is where content is checked.
    Raises :class:`ValueError` for an unknown size or a vector of the wrong length.
    """
    size = state.size if size is None else size
    layout = _layout(size)
    if layout is None:
        raise ValueError(f"unknown real-time message size {size} (known sizes: {_known_sizes()})")
    doubles: list[float] = []
    extra = iter(state.extra)
    for name, _, count in layout.entries:
        if name is None:
            doubles += [next(extra, 0.0) for _ in range(count)]
        else:
            doubles += _field_doubles(name, getattr(state, name), count)
    return layout.struct.pack(size, *doubles)


def _field_doubles(name: str, value: object, count: int) -> list[float]:
    if value is None:
        return [0.0] * count
    if count == 1:
        return [float(value)]  # type: ignore[arg-type]
    values = [float(v) for v in value]  # type: ignore[attr-defined]
    if len(values) != count:
        raise ValueError(f"RTState.{name} needs {count} values, got {len(values)}")
    return values


def _field_counts() -> dict[str, int]:
    return {name: count for name, _, count in WIRE_TABLE if name is not None}


def make_state(size: int = 1060, **fields: object) -> RTState:
    """A state of layout ``size`` with plausible defaults, overridden by ``fields``.

    Defaults: every double 0.0, ``robot_mode`` 7 (running), ``safety_mode`` 1 (normal), joint
    modes 253 (running), ``speed_scaling`` 1.0; version fields the layout has are 0
    (``safety_status`` 1), the others ``None``; ``extra`` holds the layout's internal doubles as
    zeros. Vectors become tuples of float and integer fields int, so
    ``decode_message(encode_message(s)) == s``. Version fields given for a layout that lacks them
    are kept but dropped on encoding. Unknown field names raise :class:`TypeError`, an unknown
    size or a vector of the wrong length :class:`ValueError`.
    """
    layout = _layout(size)
    if layout is None:
        raise ValueError(f"unknown real-time message size {size} (known sizes: {_known_sizes()})")
    counts = _field_counts()
    present = {name for name, _, _ in layout.entries}
    values: dict[str, object] = {
        name: _default(name, count) for name, count in counts.items() if name in present
    }
    values.update(robot_mode=ROBOT_MODE_RUNNING, safety_mode=SAFETY_NORMAL, speed_scaling=1.0)
    values["joint_modes"] = (253,) * 6
    if "safety_status" in present:
        values["safety_status"] = SAFETY_NORMAL
    unknown = set(fields) - set(counts) - {"extra"}
    if unknown:
        raise TypeError(f"make_state() got unknown RTState fields {sorted(unknown)}")
    for name, value in fields.items():
        values[name] = _normalise(name, value, counts.get(name, 0))
    values.setdefault("extra", (0.0,) * layout.n_extra)
    return RTState(size=size, **values)  # type: ignore[arg-type]


def _default(name: str, count: int) -> object:
    if name in _INT_FIELDS:
        return 0 if count == 1 else (0,) * count
    return 0.0 if count == 1 else (0.0,) * count


def _normalise(name: str, value: object, count: int) -> object:
    if value is None:
        if name not in _VERSION_FIELDS:
            raise ValueError(f"RTState.{name} cannot be None")
        return None
    if name == "extra":
        return tuple(float(v) for v in value)  # type: ignore[attr-defined]
    convert = int if name in _INT_FIELDS else float
    if count == 1:
        return convert(value)  # type: ignore[call-overload]
    values = tuple(convert(v) for v in value)  # type: ignore[attr-defined]
    if len(values) != count:
        raise ValueError(f"RTState.{name} needs {count} values, got {len(values)}")
    return values


# -- stream framing -------------------------------------------------------------------------
#: size fields in a row that differ from a pinned size before :class:`MessageFramer` gives up
MAX_MISFRAMED = 3


class Refused(NamedTuple):
    """A message :class:`MessageFramer` dropped: its time field as read (may be corrupt too)."""

    time: float
    why: str


class MessageFramer:
    """Split a real-time client TCP stream into messages, by each message's own size field.

    ``feed`` returns every message completed by the data, in stream order, and keeps a trailing
    partial message (even a partial size field). A message whose content is implausible is
    dropped and counted in ``stats["implausible"]``; framing goes on, since its size was valid.
    An unknown size cannot be recovered from (the stream has no sync marks): ``feed`` raises
    :class:`ProtocolError`, messages completed earlier in that same call are lost with the
    connection, and every later ``feed`` raises until :meth:`reset` (the adapter reconnects).

    ``pin=True`` (one TCP connection: every message has the size of the first, and TCP neither
    loses nor inserts bytes, so message ``k`` starts at ``k * size``): once the first message
    is framed its size is pinned, and a message whose size field differs is a corrupt size
    field, not a boundary. It is dropped and counted in ``stats["implausible"]`` (and
    ``misframed``) and framing goes on at the pinned size, instead of failing the connection.
    :data:`MAX_MISFRAMED` such fields in a row mean the pinned size itself was wrong (the first
    message's size field was corrupt into another known size): :class:`ProtocolError`, as for
    an unknown size.

    ``stats``: ``messages`` (returned), ``implausible`` (dropped), ``bad_size`` (unknown size
    fields met), ``misframed`` (size fields off the pinned size), ``bytes`` (fed).
    ``last_implausible`` is the reason the latest drop was made. ``feed(data, refused=True)``
    also returns each dropped message, in its place, as a :class:`Refused` (its time field as
    read, and why), for a receiver that must know which message it was.
    """

    def __init__(self, pin: bool = False) -> None:
        self._buf = bytearray()
        self._error: str | None = None
        self._pin = pin
        self.size: int | None = None  #: the pinned size (``pin=True``, after the first message)
        self._misframed_run = 0
        self.last_implausible: str | None = None
        self.stats: dict[str, int] = {"messages": 0, "implausible": 0, "bad_size": 0,
                                      "misframed": 0, "bytes": 0}

    @property
    def pending(self) -> int:
        """Bytes buffered: the start of a message not yet complete."""
        return len(self._buf)

    @property
    def failed(self) -> bool:
        """True after an unknown size, until :meth:`reset`."""
        return self._error is not None

    def reset(self) -> None:
        """Drop buffered data and clear the failed state (``stats`` are kept), e.g. on reconnect."""
        self._buf.clear()
        self._error = None
        self.size = None
        self._misframed_run = 0

    def feed(self, data: bytes, refused: bool = False) -> list:
        """Append ``data`` and return the messages it completes, in stream order (with the
        dropped ones as :class:`Refused` if ``refused``)."""
        if self._error is not None:
            raise ProtocolError(f"framer failed earlier ({self._error}); reset() it on reconnect")
        buf = self._buf
        buf += data
        self.stats["bytes"] += len(data)
        out: list = []
        pos = self._scan(buf, out)
        del buf[:pos]
        decoded = [m for m in out if not isinstance(m, Refused)]
        self.stats["messages"] += len(decoded)  # returned only: a failing call loses them
        if not refused:
            out = decoded
        return out

    def _scan(self, buf: bytearray, out: list[RTState]) -> int:
        """Decode whole messages of ``buf`` into ``out``; return the first unconsumed index."""
        n, pos = len(buf), 0
        while n - pos >= 4:
            (size,) = _SIZE.unpack_from(buf, pos)
            if self.size is not None and size != self.size:
                if n - pos < self.size:
                    break
                out.append(self._misframed(size, buf, pos))
                pos += self.size
                continue
            layout = _layout(size)
            if layout is None:
                self.stats["bad_size"] += 1
                error = _unknown_size(size, bytes(buf[pos : pos + 4]))
                self._error = str(error)
                raise error
            if n - pos < size:
                break
            if self._pin:
                self.size, self._misframed_run = size, 0
            try:
                out.append(_decode(buf, pos, layout))
            except ProtocolError as exc:
                self.stats["implausible"] += 1
                self.last_implausible = str(exc)
                out.append(_refused(buf, pos, str(exc)))
            pos += size
        return pos

    def _misframed(self, size: int, buf: bytearray, pos: int) -> Refused:
        """A size field off the pinned size: drop that message, or fail after too many."""
        self.stats["misframed"] += 1
        self._misframed_run += 1
        if self._misframed_run >= MAX_MISFRAMED:
            self._error = (f"{self._misframed_run} size fields in a row differ from the "
                           f"connection's {self.size} bytes (last: {size})")
            raise ProtocolError(self._error, bytes(buf[pos : pos + 4]))
        self.stats["implausible"] += 1
        self.last_implausible = (f"size field {size} on a connection of {self.size}-byte "
                                 "messages (a corrupt size field)")
        return _refused(buf, pos, self.last_implausible)


def _refused(buf: bytearray, pos: int, why: str) -> Refused:
    """The :class:`Refused` mark of the message at ``buf[pos:]`` (its time field as read)."""
    return Refused(_TIME.unpack_from(buf, pos + 4)[0], why)


# -- URScript -------------------------------------------------------------------------------
ScriptKind = Literal["speedj", "servoj", "movej", "stopj"]
SERVOJ_LOOKAHEAD_RANGE = (0.03, 0.2)
SERVOJ_GAIN_RANGE = (100.0, 2000.0)
N_JOINTS = 6
MAX_SCRIPT_LINE = 4096

#: Script fields each kind uses (besides ``q``); the others must keep their defaults.
_USES: dict[str, tuple[str, ...]] = {
    "speedj": ("a", "t"),
    "servoj": ("a", "v", "t", "lookahead_time", "gain"),
    "movej": ("a", "v", "t", "r"),
    "stopj": ("a",),
}
#: Fields that must be > 0 (the others used must be >= 0).
_POSITIVE: dict[str, tuple[str, ...]] = {
    "speedj": ("a",),
    "servoj": ("t",),
    "movej": ("a", "v"),
    "stopj": ("a",),
}
_SCALARS = ("a", "v", "t", "r", "lookahead_time", "gain")


@dataclass(frozen=True, slots=True)
class Script:
    """One URScript motion command; validated and normalised (floats, tuples) on construction.

    ``q`` is the joint speeds for ``speedj``, the joint positions for ``servoj``/``movej`` and
    ``None`` for ``stopj``. Fields a kind does not use must keep their defaults, so that
    ``parse_script(format_script(s)) == s``. Invalid values raise :class:`ValueError`.
    """

    kind: ScriptKind
    q: tuple[float, ...] | None
    a: float
    v: float = 0.0
    t: float = 0.0
    r: float = 0.0
    lookahead_time: float = 0.1
    gain: float = 300.0

    def __post_init__(self) -> None:
        if self.kind not in _USES:
            raise ValueError(f"unknown script kind {self.kind!r} (known: {', '.join(_USES)})")
        object.__setattr__(self, "q", _script_vector(self.kind, self.q))
        for name in _SCALARS:
            object.__setattr__(self, name, _number(name, getattr(self, name)))
        _check_script_values(self)


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    result = float(value)
    if not math.isfinite(result):
        raise ValueError(f"{name} must be finite, got {result!r}")
    return result


def _script_vector(kind: str, q: object) -> tuple[float, ...] | None:
    if kind == "stopj":
        if q is not None:
            raise ValueError("stopj takes no joint vector (q must be None)")
        return None
    if isinstance(q, (str, bytes)) or not hasattr(q, "__iter__"):
        raise ValueError(f"{kind} needs a vector of {N_JOINTS} numbers, got {q!r}")
    values = tuple(_number(f"{kind} q[{i}]", v) for i, v in enumerate(q))  # type: ignore[arg-type]
    if len(values) != N_JOINTS:
        raise ValueError(f"{kind} needs a vector of {N_JOINTS} numbers, got {len(values)}")
    return values


def _check_script_values(s: Script) -> None:
    used = _USES[s.kind]
    for field in dataclasses.fields(Script)[2:]:
        value = getattr(s, field.name)
        if field.name not in used and value != field.default:
            raise ValueError(f"{s.kind} does not take {field.name} (got {value!r})")
        if field.name in _POSITIVE[s.kind] and not value > 0:
            raise ValueError(f"{s.kind} {field.name} must be > 0, got {value!r}")
        if field.name in used and value < 0:
            raise ValueError(f"{s.kind} {field.name} must be >= 0, got {value!r}")
    if s.kind == "servoj":
        _check_range("servoj lookahead_time", s.lookahead_time, SERVOJ_LOOKAHEAD_RANGE)
        _check_range("servoj gain", s.gain, SERVOJ_GAIN_RANGE)


def _check_range(name: str, value: float, bounds: tuple[float, float]) -> None:
    low, high = bounds
    if not low <= value <= high:
        raise ValueError(f"{name} must be in {low}..{high}, got {value!r}")


def _num(x: float) -> str:
    """Full precision: ``repr`` of a float reads back to the same float."""
    return repr(float(x))


def _vec(q: tuple[float, ...]) -> str:
    return "[" + ", ".join(_num(x) for x in q) + "]"


def format_script(s: Script) -> str:
    """The URScript line of ``s`` (ASCII, ending in newline), numbers at full precision."""
    if s.kind == "stopj":
        return f"stopj({_num(s.a)})\n"
    assert s.q is not None
    if s.kind == "speedj":
        return f"speedj({_vec(s.q)}, {_num(s.a)}, {_num(s.t)})\n"
    if s.kind == "servoj":
        return (
            f"servoj({_vec(s.q)}, a={_num(s.a)}, v={_num(s.v)}, t={_num(s.t)}, "
            f"lookahead_time={_num(s.lookahead_time)}, gain={_num(s.gain)})\n"
        )
    return f"movej({_vec(s.q)}, a={_num(s.a)}, v={_num(s.v)}, t={_num(s.t)}, r={_num(s.r)})\n"


def speedj(qd: Sequence[float], a: float, t: float) -> str:
    """``speedj(qd, a, t)``: accelerate to joint speeds ``qd`` (rad/s) at ``a`` (rad/s^2)."""
    return format_script(Script("speedj", qd, a, t=t))  # type: ignore[arg-type]


def servoj(
    q: Sequence[float],
    a: float = 0.0,
    v: float = 0.0,
    t: float = 0.008,
    lookahead_time: float = 0.1,
    gain: float = 300.0,
) -> str:
    """``servoj``: servo to ``q`` (rad) within ``t``; lookahead 0.03..0.2 s, gain 100..2000."""
    script = Script("servoj", q, a, v, t, lookahead_time=lookahead_time, gain=gain)  # type: ignore[arg-type]
    return format_script(script)


def movej(
    q: Sequence[float], a: float = 1.4, v: float = 1.05, t: float = 0.0, r: float = 0.0
) -> str:
    """``movej``: joint-space move to ``q``; ``t > 0`` sets the duration, ``r`` the blend radius."""
    return format_script(Script("movej", q, a, v, t, r))  # type: ignore[arg-type]


def stopj(a: float) -> str:
    """``stopj(a)``: decelerate to zero joint speed at ``a`` (rad/s^2)."""
    return format_script(Script("stopj", None, a))


# -- URScript parsing (controller side, for the simulator) ----------------------------------
_REQUIRED = object()
#: URScript signatures: ``(parameter, default)``; ``q``/``qd`` take a vector, the others a number.
_SIGNATURES: dict[str, tuple[tuple[str, object], ...]] = {
    "speedj": (("qd", _REQUIRED), ("a", _REQUIRED), ("t", 0.0)),
    "servoj": (
        ("q", _REQUIRED), ("a", 0.0), ("v", 0.0), ("t", 0.008), ("lookahead_time", 0.1),
        ("gain", 300.0),
    ),
    "movej": (("q", _REQUIRED), ("a", 1.4), ("v", 1.05), ("t", 0.0), ("r", 0.0)),
    "stopj": (("a", _REQUIRED),),
}
_VECTOR_PARAMS = ("q", "qd")
_TOKEN = re.compile(
    r"\s*(?:(?P<num>[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)"
    r"|(?P<name>[A-Za-z_]\w*)|(?P<punct>[\[\](),=]))",
    re.ASCII,
)
_Token = tuple[str, str]  # (kind, text); kind "num", "name", "punct" or "end"


def _show(line: str) -> str:
    return repr(line if len(line) <= 80 else line[:77] + "...")


def _tokenize(text: str, line: str) -> list[_Token]:
    tokens: list[_Token] = []
    pos = 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None:
            where = text[pos:].lstrip()[:1]
            raise ProtocolError(f"unsupported URScript {_show(line)}: unexpected {where!r}")
        kind = m.lastgroup or ""
        tokens.append((kind, m.group(kind)))
        pos = m.end()
    tokens.append(("end", ""))
    return tokens


class _Parser:
    """Recursive descent over ``name ( [arg {, arg}] )`` with ``arg = [name =] (num | [nums])``."""

    def __init__(self, tokens: list[_Token], line: str):
        self.tokens, self.i, self.line = tokens, 0, line

    def fail(self, why: str) -> ProtocolError:
        return ProtocolError(f"unsupported URScript {_show(self.line)}: {why}")

    def next(self) -> _Token:
        token = self.tokens[self.i]
        self.i = min(self.i + 1, len(self.tokens) - 1)
        return token

    def expect(self, text: str) -> None:
        kind, found = self.next()
        if found != text or kind != "punct":
            raise self.fail(f"expected {text!r}, found {found or 'end of line'!r}")

    def call(self) -> tuple[str, list[tuple[str | None, object]]]:
        kind, name = self.next()
        if kind != "name":
            raise self.fail("expected a function name")
        self.expect("(")
        args: list[tuple[str | None, object]] = []
        if self.tokens[self.i] != ("punct", ")"):
            args.append(self.arg())
            while self.tokens[self.i] == ("punct", ","):
                self.next()
                args.append(self.arg())
        self.expect(")")
        if self.tokens[self.i][0] != "end":
            raise self.fail(f"unexpected {self.tokens[self.i][1]!r} after the call")
        return name, args

    def arg(self) -> tuple[str | None, object]:
        key = None
        if self.tokens[self.i][0] == "name" and self.tokens[self.i + 1] == ("punct", "="):
            key = self.next()[1]
            self.next()
        return key, self.value()

    def value(self) -> object:
        kind, text = self.next()
        if kind == "num":
            return float(text)
        if (kind, text) != ("punct", "["):
            raise self.fail(f"expected a number or a [list], found {text or 'end of line'!r}")
        values: list[float] = []
        if self.tokens[self.i] != ("punct", "]"):
            values.append(self.number())
            while self.tokens[self.i] == ("punct", ","):
                self.next()
                values.append(self.number())
        self.expect("]")
        return tuple(values)

    def number(self) -> float:
        kind, text = self.next()
        if kind != "num":
            raise self.fail(f"expected a number, found {text or 'end of line'!r}")
        return float(text)


def _bind(
    name: str, args: list[tuple[str | None, object]], fail: Callable[[str], ProtocolError]
) -> dict[str, object]:
    """Bind URScript arguments like Python does: positional, then keyword, then defaults."""
    params = _SIGNATURES[name]
    bound: dict[str, object] = {}
    keywords = False
    for i, (key, value) in enumerate(args):
        keywords = keywords or key is not None
        if key is None:
            if keywords:
                raise fail("positional argument after a keyword argument")
            if i >= len(params):
                raise fail(f"{name} takes at most {len(params)} arguments")
            key = params[i][0]
        elif key not in dict(params):
            raise fail(f"{name} has no parameter {key!r}")
        if key in bound:
            raise fail(f"{name} got {key!r} twice")
        vector = key in _VECTOR_PARAMS
        if vector != isinstance(value, tuple):
            raise fail(f"{name} {key} must be {'a [list]' if vector else 'a number'}")
        bound[key] = value
    for key, default in params:
        if key not in bound:
            if default is _REQUIRED:
                raise fail(f"{name} needs argument {key!r}")
            bound[key] = default
    return bound


def _single_line(line: str | bytes) -> str:
    if isinstance(line, (bytes, bytearray)):
        try:
            line = bytes(line).decode("ascii")
        except UnicodeDecodeError:
            raise ProtocolError("URScript line is not ASCII", bytes(line)[:80]) from None
    if len(line) > MAX_SCRIPT_LINE:
        raise ProtocolError(f"URScript line of {len(line)} characters (max {MAX_SCRIPT_LINE})")
    text = line[:-1] if line.endswith("\n") else line
    text = text[:-1] if text.endswith("\r") else text
    if "\n" in text or "\r" in text:
        raise ProtocolError(f"unsupported URScript {_show(line)}: more than one line (programs "
                            "such as 'def ... end' are not supported)")
    return text.strip()


def parse_script(line: str | bytes) -> Script:
    """Parse one URScript line (``speedj``, ``servoj``, ``movej`` or ``stopj``) into a Script.

    Positional and keyword arguments with URScript's defaults (``movej`` a=1.4 v=1.05 t=0 r=0;
    ``servoj`` a=v=0 (unused by the controller) t=0.008 lookahead_time=0.1 gain=300; ``speedj``
    t=0). Anything else (other functions, ``def ... end`` programs, pose literals, expressions,
    non-finite or out-of-range numbers) raises :class:`ProtocolError` naming the line.
    """
    text = _single_line(line)
    parser = _Parser(_tokenize(text, text), text)
    name, args = parser.call()
    if name not in _SIGNATURES:
        raise parser.fail(f"unknown function {name!r} (supported: {', '.join(_SIGNATURES)})")
    bound = _bind(name, args, parser.fail)
    if "qd" in bound:
        bound["q"] = bound.pop("qd")
    try:
        return Script(name, bound.pop("q", None), **bound)  # type: ignore[arg-type]
    except ValueError as exc:
        raise parser.fail(str(exc)) from None


def parse_dashboard(line: str | bytes) -> str:
    """A dashboard command normalised: stripped, lower case, single spaces (``"power on"``)."""
    text = _single_line(line)
    command = " ".join(text.split()).lower()
    if not command:
        raise ProtocolError("empty dashboard command")
    return command
