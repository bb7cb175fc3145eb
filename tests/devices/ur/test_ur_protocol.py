"""Tests of the UR real-time client and URScript codec against protocols.md section 3.

Messages are built here byte by byte from the offset table of protocols.md, independently of the
codec's own layout table, so that a codec and a simulator sharing one misreading cannot agree.
"""

from __future__ import annotations

import math
import random
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from taskforge.devices.ur import protocol as ur
from taskforge.errors import ProtocolError

# -- independent message builder (protocols.md section 3 table, copied by hand) -------------
#: (offset, field name or None for internal, doubles)
DOC_TABLE = [
    (4, "time", 1),
    (12, "q_target", 6),
    (60, "qd_target", 6),
    (108, "qdd_target", 6),
    (156, "i_target", 6),
    (204, "m_target", 6),
    (252, "q_actual", 6),
    (300, "qd_actual", 6),
    (348, "i_actual", 6),
    (396, "i_control", 6),
    (444, "tool_vector", 6),
    (492, "tcp_speed", 6),
    (540, "tcp_force", 6),
    (588, "tool_vector_target", 6),
    (636, "tcp_speed_target", 6),
    (684, "digital_inputs", 1),
    (692, "motor_temperatures", 6),
    (740, "controller_timer", 1),
    (748, "test_value", 1),
    (756, "robot_mode", 1),
    (764, "joint_modes", 6),
    (812, "safety_mode", 1),
    (820, None, 6),
    (868, "tool_accelerometer", 3),
    (892, None, 6),
    (940, "speed_scaling", 1),
    (948, "momentum", 1),
    (956, None, 2),
    (972, "v_main", 1),
    (980, "v_robot", 1),
    (988, "i_robot", 1),
    (996, "v_actual", 6),
    (1044, "digital_outputs", 1),
    (1052, "program_state", 1),
    (1060, "elbow_position", 3),
    (1084, "elbow_velocity", 3),
    (1108, "safety_status", 1),
    (1116, None, 3),
]
SIZES = [1044, 1060, 1108, 1116, 1140, 1220]
VERSION_FIELDS = {
    "digital_outputs": 1044,
    "program_state": 1052,
    "elbow_position": 1060,
    "elbow_velocity": 1084,
    "safety_status": 1108,
}
#: Valid, distinct values for the integer-valued fields.
INT_VALUES = {
    "digital_inputs": [0b1010_0101],
    "robot_mode": [5],
    "joint_modes": [236, 237, 238, 239, 240, 253],
    "safety_mode": [2],
    "digital_outputs": [0x8001_0001],
    "program_state": [2],
    "safety_status": [3],
}


def doc_entries(size: int) -> list[tuple[int, str | None, int]]:
    """The table rows a message of ``size`` holds, plus the internal tail of 5.10."""
    rows = [row for row in DOC_TABLE if row[0] + 8 * row[2] <= size]
    if size > 1140:
        rows.append((1140, None, (size - 1140) // 8))
    return rows


def build(size: int, overrides: dict[int, float] | None = None) -> tuple[bytes, dict, list]:
    """``(message, {field: expected value}, expected extra)`` with a distinct value per double.

    ``overrides`` maps a byte offset to the double written there instead.
    """
    buf = bytearray(size)
    struct.pack_into(">i", buf, 0, size)
    written, expected, extra = set(), {}, []
    for offset, name, count in doc_entries(size):
        values = INT_VALUES.get(name) or [offset + 0.125 + j for j in range(count)]
        for j, value in enumerate(values):
            struct.pack_into(">d", buf, offset + 8 * j, value)
            written.add(offset + 8 * j)
        if name is None:
            extra += values
        else:
            expected[name] = values[0] if count == 1 else tuple(values)
    assert written == set(range(4, size, 8)), "the table must cover every double of the message"
    for offset, value in (overrides or {}).items():
        struct.pack_into(">d", buf, offset, value)
    return bytes(buf), expected, extra


# -- layouts and enumerations ---------------------------------------------------------------
def test_layout_sizes_and_versions():
    assert sorted(ur.LAYOUTS) == SIZES
    assert ur.LAYOUTS[1060] == "3.2-3.4"
    assert "5.10" in ur.LAYOUTS[1220]
    assert "3.14" in ur.LAYOUTS[1140] and "5.9" in ur.LAYOUTS[1140]


def test_enumerations():
    assert sorted(ur.ROBOT_MODES) == list(range(-1, 8))
    assert ur.ROBOT_MODES[7] == "running"
    assert sorted(ur.SAFETY_MODES) == list(range(1, 10))
    assert ur.SAFETY_MODES[ur.SAFETY_PROTECTIVE_STOP] == "protective_stop"
    assert (ur.SAFETY_NORMAL, ur.SAFETY_REDUCED, ur.SAFETY_PROTECTIVE_STOP) == (1, 2, 3)
    assert frozenset({6, 7, 8, 9}) == ur.FATAL_SAFETY_MODES
    assert ur.DASHBOARD_PORT == 29999 and ur.REALTIME_PORT == 30003


# -- decoding -------------------------------------------------------------------------------
@pytest.mark.parametrize("size", SIZES)
def test_decode_every_field_from_the_doc_table(size):
    data, expected, extra = build(size)
    state = ur.decode_message(data)
    assert state.size == size
    for name, value in expected.items():
        assert getattr(state, name) == value, name
    for name, offset in VERSION_FIELDS.items():
        if offset >= size:
            assert getattr(state, name) is None, name
    assert state.extra == tuple(extra)
    assert len(state.extra) == {1140: 17, 1220: 27}.get(size, 14)
    assert type(state.robot_mode) is int and type(state.digital_inputs) is int
    assert all(type(m) is int for m in state.joint_modes)
    assert all(type(v) is float for v in state.q_actual)


def test_decode_accepts_bytearray_and_memoryview():
    data, _, _ = build(1060)
    assert ur.decode_message(bytearray(data)) == ur.decode_message(memoryview(data))


@pytest.mark.parametrize("size", SIZES)
def test_encode_decode_round_trip_byte_for_byte(size):
    data, _, _ = build(size)
    assert ur.encode_message(ur.decode_message(data)) == data
    rng = random.Random(size)
    for _ in range(20):
        overrides = {o: rng.uniform(-1e6, 1e6) for o in range(4, size, 8) if rng.random() < 0.5}
        for offset, name, count in doc_entries(size):
            for j in range(count):  # keep integer fields valid
                if name in INT_VALUES:
                    overrides.pop(offset + 8 * j, None)
        data, _, _ = build(size, overrides)
        assert ur.encode_message(ur.decode_message(data)) == data


@pytest.mark.parametrize("size", SIZES)
def test_make_state_round_trips(size):
    state = ur.make_state(size, q_actual=[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], robot_mode=5)
    data = ur.encode_message(state)
    assert len(data) == size and struct.unpack_from(">i", data)[0] == size
    assert ur.decode_message(data) == state
    assert ur.RTState.zeros(size) == ur.make_state(size)


def test_make_state_defaults():
    state = ur.make_state(1060)
    assert (state.robot_mode, state.safety_mode, state.speed_scaling) == (7, 1, 1.0)
    assert state.joint_modes == (253,) * 6
    assert state.q_actual == (0.0,) * 6 and state.digital_outputs == 0
    assert state.elbow_position is None and state.safety_status is None
    assert ur.make_state(1108).safety_status is None
    assert ur.make_state(1116).safety_status == ur.SAFETY_NORMAL
    assert ur.make_state(1220).extra == (0.0,) * 27


def test_make_state_rejects_bad_input():
    with pytest.raises(TypeError, match="q_actuall"):
        ur.make_state(1060, q_actuall=[0.0] * 6)
    with pytest.raises(ValueError, match="q_actual"):
        ur.make_state(1060, q_actual=[0.0] * 5)
    with pytest.raises(ValueError, match="812"):
        ur.make_state(812)


def test_encode_to_another_layout_drops_or_zero_fills():
    state = ur.make_state(1108, digital_outputs=3, elbow_position=(1.0, 2.0, 3.0), safety_status=2)
    old = ur.decode_message(ur.encode_message(state, 1044))
    assert old.size == 1044 and old.digital_outputs is None and old.elbow_position is None
    assert old.q_actual == state.q_actual and old.extra == state.extra
    new = ur.decode_message(ur.encode_message(old, 1140))
    assert new.digital_outputs == 0 and new.elbow_velocity == (0.0,) * 3
    assert new.safety_status == 0 and new.extra == (0.0,) * 17
    assert ur.encode_message(ur.make_state(1220), 1060) == ur.encode_message(ur.make_state(1060))


def test_encode_rejects_unknown_size_and_bad_vector():
    with pytest.raises(ValueError, match="1000"):
        ur.encode_message(ur.make_state(1060), 1000)
    bad = ur.make_state(1060)
    object.__setattr__(bad, "q_actual", (0.0,) * 5)
    with pytest.raises(ValueError, match="q_actual"):
        ur.encode_message(bad)


@pytest.mark.parametrize("size", [812, 1000, 1052, 0, -1, 2**31 - 1])
def test_unknown_size_names_the_size_and_the_known_ones(size):
    data = struct.pack(">i", size) + bytes(1056)
    with pytest.raises(ProtocolError, match=rf"size {size} .*1044, 1060, 1108, 1116, 1140, 1220"):
        ur.decode_message(data)


def test_size_field_must_equal_the_data_length():
    data, _, _ = build(1060)
    with pytest.raises(ProtocolError, match=r"1060.*1059"):
        ur.decode_message(data[:-1])
    with pytest.raises(ProtocolError, match=r"1060.*1061"):
        ur.decode_message(data + b"\0")
    with pytest.raises(ProtocolError, match=r"1060.*1044"):
        ur.decode_message(data[:1044])
    with pytest.raises(ProtocolError, match="size field"):
        ur.decode_message(data[:3])


BAD_CONTENT = [
    (1060, 4, math.nan, r"\btime\b"),
    (1060, 252 + 16, math.nan, r"q_actual\[2\]"),
    (1060, 444, math.inf, r"tool_vector\[0\]"),
    (1060, 996 + 40, -math.inf, r"v_actual\[5\]"),
    (1060, 820 + 8, math.nan, r"internal@820\[1\]"),
    (1220, 1212, math.nan, r"internal@1140\[9\]"),
    (1060, 756, 12.0, "robot_mode"),
    (1060, 756, -2.0, "robot_mode"),
    (1060, 756, 4.5, "robot_mode"),
    (1060, 756, math.nan, "robot_mode"),
    (1060, 812, 0.0, "safety_mode"),
    (1060, 812, 10.0, "safety_mode"),
    (1060, 812, 1.5, "safety_mode"),
    (1060, 764 + 24, 253.5, r"joint_modes\[3\]"),
    (1060, 684, -1.0, "digital_inputs"),
    (1060, 684, 2.0**32, "digital_inputs"),
    (1060, 684, 3.25, "digital_inputs"),
    (1060, 1044, -1.0, "digital_outputs"),
    (1060, 1044, 0.5, "digital_outputs"),
    (1060, 1052, 1.5, "program_state"),
    (1116, 1108, 2.5, "safety_status"),
]


@pytest.mark.parametrize(("size", "offset", "value", "field"), BAD_CONTENT)
def test_implausible_content_is_rejected_naming_the_field(size, offset, value, field):
    data, _, _ = build(size, {offset: value})
    with pytest.raises(ProtocolError, match=field):
        ur.decode_message(data)


def test_extreme_but_finite_values_are_accepted():
    # Their sum overflows to inf: the fast finiteness check must fall back, not reject.
    data, _, _ = build(1060, {252: 1.7e308, 260: 1.7e308, 300: -1.7e308})
    state = ur.decode_message(data)
    assert state.q_actual[:2] == (1.7e308, 1.7e308)
    data, _, _ = build(1060, {684: 2.0**32 - 1, 756: -1.0, 812: 9.0})
    state = ur.decode_message(data)
    assert (state.digital_inputs, state.robot_mode, state.safety_mode) == (2**32 - 1, -1, 9)


# -- framing --------------------------------------------------------------------------------
def stream(sizes: list[int]) -> tuple[bytes, list[ur.RTState]]:
    messages = [build(size, {4: float(i)})[0] for i, size in enumerate(sizes)]
    return b"".join(messages), [ur.decode_message(m) for m in messages]


def test_framer_several_messages_in_one_feed():
    data, states = stream([1060] * 5)
    framer = ur.MessageFramer()
    assert framer.feed(data + data[:10]) == states
    assert framer.pending == 10
    assert framer.stats == {"messages": 5, "implausible": 0, "bad_size": 0, "misframed": 0,
                            "bytes": 5 * 1060 + 10}


@pytest.mark.parametrize("size", [1044, 1060])
def test_framer_every_split_point_of_one_message(size):
    data, (state,) = stream([size])
    for k in range(size + 1):
        framer = ur.MessageFramer()
        assert framer.feed(data[:k]) == ([state] if k == size else [])
        assert framer.pending == (0 if k == size else k)
        assert framer.feed(data[k:]) == ([] if k == size else [state])
        assert framer.pending == 0


def test_framer_byte_by_byte_and_random_chunks():
    data, states = stream([1108] * 4 + [1060, 1220, 1044])  # one layout per connection, normally
    framer = ur.MessageFramer()
    assert [s for i in range(len(data)) for s in framer.feed(data[i : i + 1])] == states
    rng = random.Random(1)
    for _ in range(50):
        framer, out, pos = ur.MessageFramer(), [], 0
        while pos < len(data):
            step = rng.randint(0, 3000)
            out += framer.feed(data[pos : pos + step])
            pos += step
        assert out == states and framer.pending == 0
        assert framer.stats["messages"] == len(states) and framer.stats["bytes"] == len(data)


def test_framer_drops_an_implausible_message_and_accepts_the_next():
    good, states = stream([1060, 1060])
    bad, _, _ = build(1060, {756: 12.0})
    framer = ur.MessageFramer()
    assert framer.feed(good[:1060] + bad + good[1060:]) == states
    assert framer.stats["implausible"] == 1 and framer.stats["messages"] == 2
    assert "robot_mode" in framer.last_implausible
    assert not framer.failed


def test_framer_unknown_size_fails_until_reset():
    data, states = stream([1060, 1060])
    framer = ur.MessageFramer()
    assert framer.feed(data[:1060]) == states[:1]
    with pytest.raises(ProtocolError, match="1000"):
        framer.feed(struct.pack(">i", 1000) + bytes(996))
    assert framer.failed and framer.stats["bad_size"] == 1
    with pytest.raises(ProtocolError, match="reset"):
        framer.feed(data[1060:])
    framer.reset()
    assert not framer.failed and framer.pending == 0
    assert framer.feed(data[1060:]) == states[1:]
    assert framer.stats["messages"] == 2


def test_framer_unknown_size_detected_from_the_size_field_alone():
    framer = ur.MessageFramer()
    assert framer.feed(b"\x00\x00") == []
    with pytest.raises(ProtocolError, match="size 812"):
        framer.feed(b"\x03\x2c")  # 0x032c = 812: pre-3.0 layout, not supported


def test_framer_large_feed_is_linear():
    data, _ = stream([1060] * 2000)
    framer = ur.MessageFramer()
    assert len(framer.feed(data)) == 2000 and framer.pending == 0


# -- URScript formatting --------------------------------------------------------------------
Q = [0.1, -0.2, 0.0, 0.0, 0.0, 0.0]


def test_script_lines_exact():
    assert ur.speedj(Q, 1.4, 0.008) == "speedj([0.1, -0.2, 0.0, 0.0, 0.0, 0.0], 1.4, 0.008)\n"
    assert ur.stopj(3) == "stopj(3.0)\n"
    assert ur.movej(Q) == "movej([0.1, -0.2, 0.0, 0.0, 0.0, 0.0], a=1.4, v=1.05, t=0.0, r=0.0)\n"
    assert ur.servoj(Q, 0, 0, 0.008, 0.1, 300) == (
        "servoj([0.1, -0.2, 0.0, 0.0, 0.0, 0.0], a=0.0, v=0.0, t=0.008, lookahead_time=0.1, "
        "gain=300.0)\n"
    )
    assert ur.UNLOCK_PROTECTIVE_STOP == "unlock protective stop\n"
    assert ur.CLOSE_SAFETY_POPUP == "close safety popup\n"


def test_script_full_precision():
    line = ur.speedj([0.1 + 0.2, 1e-05, -1 / 3, 1e20, 5e-324, 2.0], 1.4, 0.008)
    assert line == (
        "speedj([0.30000000000000004, 1e-05, -0.3333333333333333, 1e+20, 5e-324, 2.0], 1.4, "
        "0.008)\n"
    )
    assert ur.parse_script(line).q == (0.1 + 0.2, 1e-05, -1 / 3, 1e20, 5e-324, 2.0)


def test_script_accepts_numpy_vectors():
    np = pytest.importorskip("numpy")
    assert ur.speedj(np.array(Q), np.float32(1.5), 0.008) == ur.speedj(Q, 1.5, 0.008)


@pytest.mark.parametrize(
    "make",
    [
        lambda: ur.speedj([0.0, 0.0, 0.0, 0.0, 0.0, math.nan], 1.4, 0.008),
        lambda: ur.speedj(Q, math.inf, 0.008),
        lambda: ur.speedj(Q[:5], 1.4, 0.008),
        lambda: ur.speedj([*Q, 0.0], 1.4, 0.008),
        lambda: ur.speedj(Q, 0.0, 0.008),
        lambda: ur.speedj(Q, 1.4, -0.008),
        lambda: ur.speedj("abcdef", 1.4, 0.008),
        lambda: ur.speedj(Q, "1.4", 0.008),
        lambda: ur.servoj(Q, t=0.008, lookahead_time=0.02),
        lambda: ur.servoj(Q, t=0.008, lookahead_time=0.21),
        lambda: ur.servoj(Q, t=0.008, gain=99.0),
        lambda: ur.servoj(Q, t=0.008, gain=2001.0),
        lambda: ur.servoj(Q, t=0.0),
        lambda: ur.movej(Q, v=0.0),
        lambda: ur.stopj(0.0),
        lambda: ur.stopj(math.nan),
        lambda: ur.Script("speedj", tuple(Q), 1.4, v=1.0),
        lambda: ur.Script("stopj", tuple(Q), 1.4),
        lambda: ur.Script("movel", tuple(Q), 1.4),
    ],
)
def test_script_rejects_bad_values(make):
    with pytest.raises(ValueError):
        make()


# -- URScript parsing -----------------------------------------------------------------------
QT = tuple(Q)
PARSED = [
    ("speedj([0.1, -0.2, 0.0, 0.0, 0.0, 0.0], 1.4, 0.008)\n",
     ur.Script("speedj", QT, 1.4, t=0.008)),
    ("speedj([0.1,-0.2,0,0,0,0],1.4)", ur.Script("speedj", QT, 1.4)),
    ("speedj(qd=[0.1,-0.2,0,0,0,0], a=2, t=0.5)", ur.Script("speedj", QT, 2.0, t=0.5)),
    ("  speedj ( [ +0.1 ,-.2, 0., 0E3, 0.0e-0, -0 ] , 1.4 , 8e-3 )  \r\n",
     ur.Script("speedj", QT, 1.4, t=0.008)),
    ("movej([0.1,-0.2,0,0,0,0])", ur.Script("movej", QT, 1.4, 1.05)),
    ("movej([0.1,-0.2,0,0,0,0], 1.2, 0.5)", ur.Script("movej", QT, 1.2, 0.5)),
    ("movej([0.1,-0.2,0,0,0,0], t=2.0)", ur.Script("movej", QT, 1.4, 1.05, t=2.0)),
    ("movej(q=[0.1,-0.2,0,0,0,0], r=0.01, v=0.2)", ur.Script("movej", QT, 1.4, 0.2, r=0.01)),
    ("servoj([0.1,-0.2,0,0,0,0])", ur.Script("servoj", QT, 0.0, t=0.008)),
    ("servoj([0.1,-0.2,0,0,0,0], 0, 0, 0.008, 0.1, 300)", ur.Script("servoj", QT, 0.0, t=0.008)),
    ("servoj([0.1,-0.2,0,0,0,0], t=0.002, lookahead_time=0.05, gain=500)",
     ur.Script("servoj", QT, 0.0, t=0.002, lookahead_time=0.05, gain=500.0)),
    ("stopj(3.0)\n", ur.Script("stopj", None, 3.0)),
    ("stopj(a=2)", ur.Script("stopj", None, 2.0)),
    (b"stopj(2)\n", ur.Script("stopj", None, 2.0)),
]


@pytest.mark.parametrize(("line", "script"), PARSED)
def test_parse_script_forms(line, script):
    assert ur.parse_script(line) == script


REJECTED = [
    "movel([0,0,0,0,0,0])",
    "speedj([0,0,0,0,0,0, 1.4, 0.008)",
    "speedj(0,0,0,0,0,0], 1.4, 0.008)",
    "speedj([0,0,0,0,0,0], 1.4, 0.008",
    "speedj([0,0,0,0,0,nan], 1.4, 0.008)",
    "speedj([0,0,0,0,0,0], inf, 0.008)",
    "speedj([0,0,0,0,0,1e999], 1.4, 0.008)",
    "speedj([0,0,0,0,0], 1.4, 0.008)",
    "speedj([0,0,0,0,0,0,0], 1.4, 0.008)",
    "speedj([0]*6, 1.4, 0.008)",
    "speedj([0,0,0,0,0,0], a=1.4, 0.008)",
    "speedj([0,0,0,0,0,0], 1.4, a=1.4)",
    "speedj([0,0,0,0,0,0], 1.4, x=1)",
    "speedj([0,0,0,0,0,0], 1.4, 0.008, 1)",
    "speedj([0,0,0,0,0,0])",
    "speedj(1.4, [0,0,0,0,0,0])",
    "speedj([0,0,0,0,0,0], 1.4, 0.008) speedj([0,0,0,0,0,0], 1.4, 0.008)",
    "stopj(1); stopj(2)",
    "stopj()",
    "stopj(-1)",
    "stopj(1_0)",
    "stopj(\u0663)",
    "movej(p[0.1,0.2,0.3,0,3.14,0])",
    "servoj([0,0,0,0,0,0], gain=5000)",
    "def prog():\n  speedj([0,0,0,0,0,0], 1.4, 0.008)\nend\n",
    "def prog(): speedj([0,0,0,0,0,0], 1.4, 0.008) end",
    "__import__('os').system('true')",
    "speedj",
    "",
    "(1)",
    "x" * 5000,
]


@pytest.mark.parametrize("line", REJECTED)
def test_parse_script_rejects(line):
    with pytest.raises(ProtocolError) as err:
        ur.parse_script(line)
    if line and len(line) < 80 and "\n" not in line:
        assert repr(line) in str(err.value)


def test_parse_script_rejects_non_ascii_bytes():
    with pytest.raises(ProtocolError, match="ASCII"):
        ur.parse_script("stopj(1)\u00a0".encode())


def test_parse_dashboard():
    assert ur.parse_dashboard("  Unlock   Protective Stop\r\n") == "unlock protective stop"
    assert ur.parse_dashboard(ur.CLOSE_SAFETY_POPUP.encode()) == "close safety popup"
    assert ur.parse_dashboard(ur.UNLOCK_PROTECTIVE_STOP) in ur.DASHBOARD_COMMANDS
    with pytest.raises(ProtocolError):
        ur.parse_dashboard("  \n")
    with pytest.raises(ProtocolError):
        ur.parse_dashboard("power on\npower off\n")


finite = st.floats(allow_nan=False, allow_infinity=False)
non_negative = st.floats(min_value=0.0, allow_infinity=False)
positive = st.floats(min_value=0.0, exclude_min=True, allow_infinity=False)
vector = st.tuples(*[finite] * 6)
SCRIPTS = st.one_of(
    st.builds(lambda q, a, t: ur.Script("speedj", q, a, t=t), vector, positive, non_negative),
    st.builds(
        lambda q, a, v, t, la, g: ur.Script("servoj", q, a, v, t, lookahead_time=la, gain=g),
        vector, non_negative, non_negative, positive,
        st.floats(0.03, 0.2), st.floats(100.0, 2000.0),
    ),
    st.builds(lambda q, a, v, t, r: ur.Script("movej", q, a, v, t, r),
              vector, positive, positive, non_negative, non_negative),
    st.builds(lambda a: ur.Script("stopj", None, a), positive),
)


@settings(max_examples=300, deadline=None)
@given(SCRIPTS)
def test_script_round_trip(script):
    line = ur.format_script(script)
    assert line.endswith("\n") and line.count("\n") == 1 and line.isascii()
    parsed = ur.parse_script(line)
    assert parsed == script
    assert ur.format_script(parsed) == line  # also -0.0 and other signed zeros, exactly


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(SIZES), st.lists(finite, min_size=6, max_size=6), finite)
def test_rt_round_trip_any_finite_values(size, q, t):
    state = ur.make_state(size, q_actual=q, time=t, tcp_force=q)
    assert ur.decode_message(ur.encode_message(state)) == state


def _with_size(msg: bytes, size: int) -> bytes:
    return struct.pack(">i", size) + msg[4:]


def test_a_pinned_framer_drops_a_corrupt_size_field_and_frames_on():
    msgs = [ur.encode_message(ur.make_state(1060, time=0.008 * k)) for k in range(6)]
    framer = ur.MessageFramer(pin=True)
    data = b"".join([msgs[0], _with_size(msgs[1], 1044), _with_size(msgs[2], 7), *msgs[3:]])
    out = framer.feed(data, refused=True)
    assert [type(m).__name__ for m in out] == ["RTState", "Refused", "Refused", "RTState",
                                              "RTState", "RTState"]
    assert [m.time for m in out] == pytest.approx([0.008 * k for k in range(6)])
    assert "size field 1044" in out[1].why and framer.size == 1060
    assert framer.stats["misframed"] == 2 and framer.stats["implausible"] == 2
    assert framer.stats["messages"] == 4
    assert len(framer.feed(b"")) == 0  # refused marks only when asked for


def test_a_pinned_framer_fails_after_too_many_size_fields_in_a_row():
    msgs = [ur.encode_message(ur.make_state(1060, time=0.008 * k)) for k in range(5)]
    framer = ur.MessageFramer(pin=True)
    bad = [_with_size(m, 1044) for m in msgs[1:1 + ur.MAX_MISFRAMED]]
    with pytest.raises(ProtocolError, match="size fields in a row differ"):
        framer.feed(b"".join([msgs[0], *bad]))
    assert framer.failed
    framer.reset()
    assert framer.size is None and len(framer.feed(msgs[4])) == 1


def test_an_unpinned_framer_still_fails_on_an_unknown_size():
    msgs = [ur.encode_message(ur.make_state(1060, time=0.008 * k)) for k in range(2)]
    with pytest.raises(ProtocolError, match="unknown real-time message size 7"):
        ur.MessageFramer().feed(msgs[0] + _with_size(msgs[1], 7))
