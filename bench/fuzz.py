"""A long, seeded mutation campaign over every codec and frame parser (issue 7 item 4).

For each parser, ``--streams`` streams are built from freshly encoded packets, mutated (bit
flips, replaced, inserted, deleted and duplicated bytes, truncation, noise spliced in,
duplicated packets; 1 to 4 mutations per stream; one stream in eight is pure random bytes) and
fed in random chunks. Every packet the parser yields is compared with the packets that were
encoded for that stream. Columns:

* ``streams``, ``bytes`` fed, ``encoded`` packets, ``yielded`` packets;
* ``corrupt``: packets yielded from mutated streams that are not one of the encoded ones (must
  be 0 where the format has an integrity check that can guarantee it);
* ``rejects``: frames the parser refused, from its own counters;
* ``other exc``: exceptions other than the declared ones (must be 0); ``declared exc``: streams
  ended by a declared error (UR: an unknown size field, the driver reconnects);
* ``cksum-pass``: damaged packets whose own bytes still pass the checksum / CRC alone (what the
  parser's further checks - packet ids, ranges, copies - have to catch); ``-``: no checksum;
* ``in shape``: corrupt packets with an id and parameter count of a packet of the stream (what
  the DXL driver's reply check would not catch);
* ``off-boundary``: packets yielded that do not start where an encoded packet starts (found
  inside noise or damaged packets; for the UR stream this is misframing and must be 0);
* ``intact``, ``intact lost``: undamaged packets, and those not recovered (lost to a
  neighbour's corruption);
* ``from noise``: packets found in the pure random streams (well-formed by chance).

Rows ``ur-rt-content``, ``ur-script`` and ``create2-commands`` are formats without any integrity
check (TCP's own checksum protects the UR lines; Open Interface commands have none): their
``corrupt`` column is what no parser could tell from real data, shown for completeness. Row
``ur-rt-2-conns`` is what the UR5 driver does about it: two connections, each copy of a moving
arm's stream damaged on its own, and a message yielded only if both copies agree (``intact``:
messages intact on both; the row must have 0 corrupt).

Exit status 1 if a parser raised anything but its declared errors, if a CRC-16 or Create 2
stream reader let a corrupt packet through, or if the UR framer yielded a misframed message.
The Protocol 1.0 rows (8-bit checksum, nothing else in the frame to check) are reported, not
judged: their figure is the format's limit, for the driver's reply checks to narrow.

Usage: python bench/fuzz.py [--streams 2000] [--seed 1] [--only NAME ...]
"""

from __future__ import annotations

import argparse
import itertools
import random
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from taskforge.devices.create2 import protocol as oi
from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl.firmware import InstructionFramer, checksum_ok
from taskforge.devices.ur import protocol as ur
from taskforge.errors import ProtocolError

try:  # the example plugin is optional
    from taskforge_dynamixel2 import protocol as p2
except ImportError:  # pragma: no cover - depends on the install
    p2 = None

MUTATIONS = ("flip", "xor", "replace", "insert", "delete", "dup_byte", "truncate", "noise",
             "dup_packet")


@dataclass
class Parser:
    """One parser under test, seen through a few small functions."""

    name: str
    packets: Callable[[random.Random], list[tuple[bytes, object]]]  # (frame, expected)
    new: Callable[[], object]
    feed: Callable[[object, bytes], list]  # yielded objects, comparable with ``expected``
    rejects: Callable[[object], int]
    declared: tuple[type[BaseException], ...] = ()
    header: bytes = b""  # bytes the noise is rich in
    checksum_pass: Callable[[bytes], bool] | None = None
    frame_of: Callable[[object], bytes] | None = None  # to locate a yielded packet in the stream
    mutations: tuple[str, ...] = MUTATIONS
    flush: bytes = b""
    protect: int = 0  # leading bytes of a packet that in-place mutations leave alone
    finish: Callable[[object], list] | None = None  # the line goes quiet: what it still yields
    #: whether a corrupt packet has the shape the consumer expects at that place (DXL1: the
    #: driver takes only its servo's id with the requested parameter count)
    shape: Callable[[object, list], bool] | None = None
    #: the format's checks are meant to let no corrupt packet through (exit status 1 if one does)
    strict: bool = False
    #: runs one stream in its own way (instead of :func:`run_stream`)
    run: Callable[[Parser, random.Random, Tally], None] | None = None


@dataclass
class Tally:
    streams: int = 0
    bytes: int = 0
    encoded: int = 0
    yielded: int = 0
    corrupt: int = 0
    rejects: int = 0
    other: int = 0
    declared: int = 0
    cksum_pass: int = 0
    from_noise: int = 0
    in_shape: int = 0
    off_boundary: int = 0
    intact: int = 0
    lost: int = 0
    examples: list[str] = field(default_factory=list)

    def undeclared(self, exc: Exception) -> None:
        """A parser raised something it does not declare (the first few are shown)."""
        self.other += 1
        if len(self.examples) < 3:
            self.examples.append(f"{type(exc).__name__}: {exc}")


# -- stream building ----------------------------------------------------------------------------
def _noise(rng: random.Random, header: bytes, n: int) -> bytes:
    pool = list(header) * 3 + [0, 1, 2, 0xFF]
    return bytes(rng.choice(pool) if rng.random() < 0.5 else rng.randrange(256)
                 for _ in range(n))


def _mutate(rng: random.Random, pieces: list[list], parser: Parser) -> None:
    """One mutation of ``pieces``: ``[bytes, expected]`` while intact, ``[bytes, None,
    original bytes, original expected]`` once damaged (``[bytes, None]`` for noise)."""
    how = rng.choice(parser.mutations)
    i = rng.randrange(len(pieces))
    if how == "noise":
        pieces.insert(i, [_noise(rng, parser.header, rng.randint(1, 40)), None])
        return
    if how == "dup_packet":
        pieces.insert(i, list(pieces[i]))
        return
    data = bytearray(pieces[i][0])
    if len(data) <= parser.protect:
        return
    at = rng.randrange(parser.protect if how in ("flip", "xor", "replace") else 0, len(data))
    if how == "flip":
        data[at] ^= 1 << rng.randrange(8)
    elif how == "xor":
        data[at] ^= rng.randrange(1, 256)
    elif how == "replace":
        data[at] = rng.randrange(256)
    elif how == "insert":
        data.insert(at, rng.randrange(256))
    elif how == "delete":
        del data[at]
    elif how == "dup_byte":
        data.insert(at, data[at])
    elif how == "truncate":
        del data[at:]
    elif how == "size_flip":
        data[rng.randrange(min(4, len(data)))] ^= 1 << rng.randrange(8)
    piece = pieces[i]
    original = piece[2:] or ([piece[0], piece[1]] if piece[1] is not None else [None, None])
    if original[0] is not None and bytes(data) == original[0]:  # mutations that cancel out
        pieces[i] = [bytes(data), original[1]]
    else:
        pieces[i] = [bytes(data), None, *original]


def _chunks(rng: random.Random, data: bytes) -> list[bytes]:
    cuts = sorted(rng.randrange(len(data) + 1) for _ in range(rng.randint(0, 8)))
    edges = [0, *cuts, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(edges)]


# -- one stream ---------------------------------------------------------------------------------
def run_stream(parser: Parser, rng: random.Random, tally: Tally) -> None:
    built = parser.packets(rng)
    random_only = rng.random() < 0.125
    if random_only:
        pieces: list[list] = [[_noise(rng, parser.header, rng.randint(1, 600)), None]]
    else:
        pieces = [[frame, expected] for frame, expected in built]
        for _ in range(rng.randint(1, 4)):
            _mutate(rng, pieces, parser)
    data = b"".join(p[0] for p in pieces) + parser.flush
    tally.streams += 1
    tally.bytes += len(data)
    tally.encoded += 0 if random_only else len(built)
    expected = [e for _, e in built]
    if parser.checksum_pass is not None:
        # damaged packets (not noise) whose own bytes the checksum alone would let through
        tally.cksum_pass += sum(1 for p in pieces if p[1] is None and p[2:3] != [None]
                                and len(p) > 2 and parser.checksum_pass(p[0]))
    reader = parser.new()
    got = []
    try:
        for chunk in _chunks(rng, data):
            got += parser.feed(reader, chunk)
        if parser.finish is not None:
            got += parser.finish(reader)
    except parser.declared:
        tally.declared += 1
    except Exception as exc:  # exactly what is being counted
        tally.undeclared(exc)
    tally.yielded += len(got)
    tally.rejects += parser.rejects(reader)
    if random_only:  # well-formed by chance is all a parser can promise for noise
        tally.from_noise += len(got)
        bad = [g for g in got if parser.frame_of is not None and parser.frame_of(g) not in data]
    else:
        bad = [g for g in got if g not in expected]
        if parser.shape is not None:
            tally.in_shape += sum(parser.shape(g, expected) for g in bad)
    tally.corrupt += len(bad)
    if bad and len(tally.examples) < 3:
        tally.examples.append(f"accepted {bad[0]!r:.120}")
    _count_lost(parser, pieces, data, got, tally)


def _count_lost(parser: Parser, pieces: list[list], data: bytes, got: list, tally: Tally) -> None:
    intact, pos = {}, 0
    for piece in pieces:
        if piece[1] is not None:
            intact[pos] = piece[1]
        pos += len(piece[0])
    tally.intact += len(intact)
    if parser.frame_of is None:  # no way to place a packet: compare as multisets
        missing = Counter(intact.values()) - Counter(got)
        tally.lost += sum(missing.values())
        return
    found, last = set(), 0
    boundaries, pos = set(), 0  # where an encoded packet (intact or damaged) starts
    for piece in pieces:
        if piece[1] is not None or len(piece) > 2:
            boundaries.add(pos)
        pos += len(piece[0])
    for g in got:
        frame = parser.frame_of(g)
        start = data.find(frame, last)
        if start < 0:  # re-encodes differently (UR: -0.0 in an integer field reads as 0)
            continue
        found.add(start)
        last = start + len(frame)
        tally.off_boundary += start not in boundaries
    tally.lost += sum(1 for start in intact if start not in found)


# -- the parsers ------------------------------------------------------------------------------
def _dxl1_packets(kind: str) -> Callable[[random.Random], list[tuple[bytes, object]]]:
    def build(rng: random.Random) -> list[tuple[bytes, object]]:
        out = []
        for _ in range(rng.randint(1, 6)):
            params = bytes(rng.randrange(256) for _ in range(rng.choice([0, 1, 2, 4, 8, 30])))
            if kind == "status":
                packet = p1.StatusPacket(rng.randint(0, p1.MAX_ID), rng.choice([0, 0, 0x24,
                                                                               0x10]), params)
                out.append((p1.encode_status(packet.id, packet.error, packet.params), packet))
            else:
                packet = p1.InstructionPacket(rng.choice([1, 1, 2, p1.BROADCAST_ID]),
                                              rng.choice([p1.READ, p1.WRITE, p1.PING,
                                                          p1.SYNC_WRITE]), params)
                out.append((p1.encode_instruction(packet.id, packet.instruction,
                                                  packet.params), packet))
        return out
    return build


def _dxl1_cksum(frame: bytes) -> bool:
    return len(frame) >= 6 and frame[:2] == p1.HEADER and frame[3] + 4 == len(frame) \
        and checksum_ok(frame)


def _dxl1(kind: str) -> Parser:
    encode = (lambda p: p1.encode_status(p.id, p.error, p.params)) if kind == "status" else (
        lambda p: p1.encode_instruction(p.id, p.instruction, p.params))
    return Parser(
        name=f"dxl1-{kind}", packets=_dxl1_packets(kind),
        new=lambda: p1.PacketReader(kind), feed=lambda r, b: r.feed(b),
        rejects=lambda r: r.checksum_errors + r.length_errors, header=p1.HEADER,
        checksum_pass=_dxl1_cksum, frame_of=encode, flush=bytes(260), shape=_same_shape)


def _same_shape(packet, expected: list) -> bool:
    return any(packet.id == e.id and len(packet.params) == len(e.params) for e in expected)


def _servo_feed(framer: InstructionFramer, data: bytes) -> list:
    """What the simulated servo executes: frames the framer cuts whose checksum holds
    (``ControlTable.handle_frame``); the others are answered with ERR_CHECKSUM."""
    out = []
    for frame in framer.feed(data):
        framer.seen = getattr(framer, "seen", 0) + 1
        if checksum_ok(frame):
            out.append(p1.decode_instruction(frame))
        else:
            framer.bad = getattr(framer, "bad", 0) + 1
    return out


def _dxl1_servo() -> Parser:
    return Parser(
        name="dxl1-servo-framer", packets=_dxl1_packets("instruction"), new=InstructionFramer,
        feed=_servo_feed, rejects=lambda f: getattr(f, "bad", 0), declared=(ProtocolError,),
        header=p1.HEADER, checksum_pass=_dxl1_cksum,
        frame_of=lambda p: p1.encode_instruction(p.id, p.instruction, p.params),
        finish=_servo_quiet, shape=_same_shape)


def _servo_quiet(framer: InstructionFramer) -> list:
    """The bus goes quiet (``INTERBYTE_TIMEOUT_S``): the server calls ``expire``."""
    out = []
    for frame in framer.expire():
        if checksum_ok(frame):
            out.append(p1.decode_instruction(frame))
        else:
            framer.bad = getattr(framer, "bad", 0) + 1
    return out


def _dxl2(kind: str) -> Parser:
    def build(rng: random.Random) -> list[tuple[bytes, object]]:
        out = []
        for _ in range(rng.randint(1, 5)):
            params = bytes(rng.choice([0xFF, 0xFD, 0x00, rng.randrange(256)])
                           for _ in range(rng.choice([0, 2, 4, 9, 30])))
            if kind == "status":
                packet = p2.StatusPacket(rng.randint(0, p2.MAX_ID), rng.choice([0, 0x80, 7]),
                                         params)
            else:
                packet = p2.InstructionPacket(rng.choice([1, 2, p2.BROADCAST_ID]),
                                              rng.choice([p2.READ, p2.WRITE, p2.SYNC_READ]),
                                              params)
            out.append((encode(packet), packet))
        return out

    def encode(p) -> bytes:
        if kind == "status":
            return p2.encode_status(p.id, p.error, p.params)
        return p2.encode_instruction(p.id, p.instruction, p.params)

    def cksum(frame: bytes) -> bool:
        return len(frame) >= p2.PREFIX + 2 and frame[:4] == p2.HEADER and \
            p2.frame_length(frame) == len(frame) and p2.crc_ok(frame)

    return Parser(name=f"dxl2-{kind}", packets=build, new=lambda: p2.PacketReader(kind),
                  feed=lambda r, b: r.feed(b), rejects=lambda r: r.errors, header=p2.HEADER,
                  checksum_pass=cksum, frame_of=encode, flush=bytes(p2.PREFIX + 1024),
                  strict=True)


# -- UR -----------------------------------------------------------------------------------------
def _ur_state(rng: random.Random, size: int) -> ur.RTState:
    def vec(scale: float) -> tuple[float, ...]:
        return tuple(rng.uniform(-scale, scale) for _ in range(6))

    return ur.make_state(size, time=rng.uniform(0, 1e4), q_target=vec(6.3), q_actual=vec(6.3),
                         qd_actual=vec(3.0), i_actual=vec(5.0), tcp_force=vec(50.0),
                         tool_vector=vec(1.0), robot_mode=rng.choice([5, 7, 7]),
                         safety_mode=rng.choice([1, 1, 3]), digital_inputs=rng.randrange(256),
                         motor_temperatures=tuple(rng.uniform(20, 60) for _ in range(6)))


def _ur_packets(rng: random.Random) -> list[tuple[bytes, object]]:
    size = rng.choice(sorted(ur.LAYOUTS))
    states = [_ur_state(rng, size) for _ in range(rng.randint(2, 4))]
    return [(ur.encode_message(s), s) for s in states]


def _ur(content: bool) -> Parser:
    mutations = ("flip", "xor", "replace") if content else (
        "insert", "delete", "dup_byte", "truncate", "noise", "dup_packet", "size_flip")
    return Parser(
        name="ur-rt-content" if content else "ur-rt-framing", packets=_ur_packets,
        new=ur.MessageFramer, feed=lambda r, b: r.feed(b),
        rejects=lambda r: r.stats["implausible"] + r.stats["bad_size"],
        declared=(ProtocolError,), header=b"\x00\x00\x04", mutations=mutations,
        frame_of=ur.encode_message, protect=4 if content else 0)


def _ur_two_connections() -> Parser:
    """The UR5 driver's receiver with its default two connections (``ur.stream``): each
    connection carries its own copy of a stretch of a moving arm's stream, damaged on its own
    (the first always, the second one time in two); a message may be yielded only if both
    copies agree, so none may be corrupt."""
    return Parser(name="ur-rt-2-conns", packets=lambda rng: [], new=lambda: None,
                  feed=lambda r, b: [], rejects=lambda r: 0, declared=(ProtocolError,),
                  header=b"\x00\x00\x04", mutations=(*MUTATIONS, "size_flip"), strict=True,
                  run=_run_two_connections)


_ARM: list[bytes] = []


def _run_two_connections(parser: Parser, rng: random.Random, tally: Tally) -> None:
    from taskforge.devices.ur.server import moving_arm_stream
    from taskforge.devices.ur.stream import StreamReceiver, confirmed_fields

    if not _ARM:
        _ARM.extend(moving_arm_stream(600))
    start = rng.randrange(len(_ARM) - 40)
    stretch = [(m, ur.decode_message(m)) for m in _ARM[start:start + rng.randint(2, 40)]]
    truth = {s.time: confirmed_fields(s) for _, s in stretch}
    copies, intact = [], []
    for k in range(2):
        pieces = [[m, s] for m, s in stretch]
        if k == 0 or rng.random() < 0.5:
            for _ in range(rng.randint(1, 4)):
                _mutate(rng, pieces, parser)
        copies.append(_chunks(rng, b"".join(p[0] for p in pieces)))
        intact.append({p[1].time for p in pieces if p[1] is not None})
        tally.bytes += sum(map(len, copies[-1]))
    tally.streams += 1
    tally.encoded += len(stretch)
    rx, got = StreamReceiver(2), []
    try:
        for i in range(max(map(len, copies))):
            for k in (0, 1):
                if i < len(copies[k]):
                    got += rx.feed(k, copies[k][i])
    except ProtocolError:  # declared: the stream cannot be framed, the driver reconnects
        tally.declared += 1
    except Exception as exc:  # exactly what is being counted
        tally.undeclared(exc)
    tally.yielded += len(got)
    tally.rejects += rx.stats["implausible"]
    tally.corrupt += sum(truth.get(s.time) != confirmed_fields(s) for s in got)
    both = intact[0] & intact[1]
    tally.intact += len(both)
    tally.lost += len(both - {s.time for s in got})


_SCRIPTS = [
    lambda rng: ur.Script("speedj", [rng.uniform(-1, 1) for _ in range(6)], 1.4, t=0.008),
    lambda rng: ur.Script("servoj", [rng.uniform(-3, 3) for _ in range(6)], 0.0, t=0.008,
                          lookahead_time=0.1, gain=300.0),
    lambda rng: ur.Script("movej", [rng.uniform(-3, 3) for _ in range(6)], 1.4, 1.05, 2.0),
    lambda rng: ur.Script("stopj", None, rng.uniform(0.5, 3.0)),
]


class _LineReader:
    """Lines of the real-time port's input, parsed as the simulated controller does."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.rejected = 0

    def feed(self, data: bytes) -> list:
        self.buf += data
        out = []
        while b"\n" in self.buf:
            line, _, rest = bytes(self.buf).partition(b"\n")
            self.buf[:] = rest
            try:
                out.append(ur.parse_script(line))
            except ProtocolError:
                self.rejected += 1
        return out


def _ur_script() -> Parser:
    def build(rng: random.Random) -> list[tuple[bytes, object]]:
        scripts = [rng.choice(_SCRIPTS)(rng) for _ in range(rng.randint(1, 4))]
        return [(ur.format_script(s).encode(), s) for s in scripts]

    return Parser(name="ur-script", packets=build, new=_LineReader,
                  feed=lambda r, b: r.feed(b), rejects=lambda r: r.rejected, header=b"(),[=\n")


# -- Create 2 -------------------------------------------------------------------------------
DOCKER_IDS = [21, 46, 47, 48, 49, 50, 51, 7, 17, 52, 53, 19, 35, 34]


def _create2(redundant: bool) -> Parser:
    ids = DOCKER_IDS
    streamed, repeat = oi.redundant(ids) if redundant else (ids, ())

    def build(rng: random.Random) -> list[tuple[bytes, object]]:
        out = []
        for _ in range(rng.randint(1, 5)):
            values = {oi.PACKETS[m].name: rng.randint(oi.PACKETS[m].low, oi.PACKETS[m].high)
                      if rng.random() < 0.5 else oi.PACKETS[m].low
                      for pid in ids for m in oi.members(pid)}
            frame = oi.encode_frame(streamed, values)
            out.append((frame, frame))
        return out

    size = oi.frame_size(streamed)

    def cksum(frame: bytes) -> bool:
        return len(frame) == size and frame[0] == oi.STREAM_HEADER and sum(frame) % 256 == 0

    def rejects(r: oi.StreamReader) -> int:
        return r.stats.checksum_errors + r.stats.bad_frames + r.stats.implausible

    return Parser(name="create2-stream" + ("-redundant" if redundant else ""), packets=build,
                  new=lambda: oi.StreamReader(ids, repeat),
                  feed=lambda r, b: [f.raw for f in r.feed(b)], rejects=rejects,
                  header=bytes([19, size - 3]), checksum_pass=cksum, frame_of=lambda raw: raw,
                  flush=bytes(300), strict=True)


def _create2_commands() -> Parser:
    def build(rng: random.Random) -> list[tuple[bytes, object]]:
        out = []
        for _ in range(rng.randint(2, 6)):
            raw = rng.choice([
                lambda: oi.drive_direct(rng.randint(-500, 500), rng.randint(-500, 500)),
                lambda: oi.drive(rng.randint(-500, 500), rng.choice([oi.STRAIGHT, 500, -1])),
                lambda: oi.stream(DOCKER_IDS), lambda: oi.pause_stream(), lambda: oi.safe(),
                lambda: oi.sensors(100), lambda: oi.seek_dock(),
            ])()
            out.append((raw, oi.CommandReader().feed(raw)[0]))
        return out

    return Parser(name="create2-commands", packets=build, new=oi.CommandReader,
                  feed=lambda r, b: r.feed(b), rejects=lambda r: r.stats.unknown_bytes,
                  header=bytes([oi.DRIVE_DIRECT, oi.STREAM, oi.SONG]))


def parsers() -> list[Parser]:
    out = [_dxl1("status"), _dxl1("instruction"), _dxl1_servo()]
    if p2 is not None:
        out += [_dxl2("status"), _dxl2("instruction")]
    out += [_ur(content=False), _ur(content=True), _ur_two_connections(), _ur_script(),
            _create2(False), _create2(True), _create2_commands()]
    return out


# -- report -------------------------------------------------------------------------------------
COLUMNS = ("parser", "streams", "bytes", "encoded", "yielded", "corrupt", "rejects",
           "other exc", "declared exc", "cksum-pass", "in shape", "off-boundary", "intact",
           "intact lost", "from noise")


def _row(p: Parser, t: Tally) -> list[str]:
    ck = str(t.cksum_pass) if p.checksum_pass is not None else "-"
    shape = str(t.in_shape) if p.shape is not None else "-"
    off = str(t.off_boundary) if p.frame_of is not None else "-"
    return [p.name, str(t.streams), str(t.bytes), str(t.encoded), str(t.yielded),
            str(t.corrupt), str(t.rejects), str(t.other), str(t.declared), ck, shape, off,
            str(t.intact), str(t.lost), str(t.from_noise)]


def _print_table(rows: list[list[str]]) -> None:
    widths = [max(len(r[i]) for r in [list(COLUMNS), *rows]) for i in range(len(COLUMNS))]
    for r in [list(COLUMNS), *rows]:
        print("  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                        for i, (c, w) in enumerate(zip(r, widths))))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--streams", type=int, default=2000, help="streams per parser")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", nargs="*", default=None, help="parser names to run")
    args = ap.parse_args(argv)
    rows, failed, t0 = [], False, time.monotonic()
    for k, parser in enumerate(parsers()):
        if args.only and parser.name not in args.only:
            continue
        rng = random.Random(args.seed * 1000 + k)
        tally = Tally()
        for _ in range(args.streams):
            (parser.run or run_stream)(parser, rng, tally)
        rows.append(_row(parser, tally))
        failed |= tally.other > 0 or (parser.strict and tally.corrupt > 0)
        failed |= parser.name == "ur-rt-framing" and tally.off_boundary > 0
        for example in tally.examples:
            print(f"# {parser.name}: {example}", file=sys.stderr)
    print(f"fuzz campaign: seed {args.seed}, {args.streams} streams per parser, "
          f"{time.monotonic() - t0:.1f} s")
    _print_table(rows)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
