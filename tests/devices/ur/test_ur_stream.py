"""The UR5 driver's receiving logic without sockets (``taskforge.devices.ur.stream``): copies
confirmed by a vote across connections, then the stream's consistency check."""

from __future__ import annotations

import contextlib
import dataclasses
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from taskforge.devices.faults import Fault, FaultInjector
from taskforge.devices.ur import protocol as urp
from taskforge.devices.ur.server import moving_arm_stream
from taskforge.devices.ur.stream import (
    CONFIRMED_FIELDS,
    CopyVote,
    StreamReceiver,
    confirmed_fields,
)
from taskforge.errors import ProtocolError
from taskforge.testing.fuzz import mutate_pieces

PERIOD = 0.008
STREAM = moving_arm_stream(400)  # a moving arm: speedj, movej, servoj and stopj phases
TRUTH = {urp.decode_message(m).time: urp.decode_message(m) for m in STREAM}


def state(k: int, **fields) -> urp.RTState:
    return urp.make_state(1060, time=PERIOD * k, **fields)


def refused(k: int) -> urp.Refused:
    return urp.Refused(PERIOD * k, "q_actual[0] is not finite")


def flip(msg: bytes, offset: int, bit: int = 0) -> bytes:
    buf = bytearray(msg)
    buf[offset] ^= 1 << bit
    return bytes(buf)


# -- CopyVote ---------------------------------------------------------------------------------
def test_a_message_counts_once_both_copies_agree():
    vote = CopyVote(2)
    assert vote.add(0, state(1)) is None
    assert vote.add(1, state(1)) == state(1)
    assert vote.add(1, state(1)) is None  # a repeat decides nothing
    assert (vote.confirmed, vote.mismatched, vote.unconfirmed, vote.implausible) == (1, 0, 0, 0)


def test_copies_that_differ_in_a_field_read_are_refused_once():
    vote = CopyVote(2)
    vote.add(0, state(1, q_actual=(0.1, 0, 0, 0, 0, 0)))
    assert vote.add(1, state(1, q_actual=(0.1000001, 0, 0, 0, 0, 0))) is None
    assert vote.mismatched == 1 and vote.take_refused() == 1 and vote.take_refused() == 0
    assert "copies differ" in vote.last_refused


def test_copies_that_differ_only_in_a_field_nobody_reads_are_confirmed():
    assert "motor_temperatures" not in CONFIRMED_FIELDS
    vote = CopyVote(2)
    vote.add(0, state(1, motor_temperatures=(30.0,) * 6))
    assert vote.add(1, state(1, motor_temperatures=(31.0,) * 6)) is not None


def test_a_copy_missing_is_given_up_when_a_newer_message_is_confirmed():
    vote = CopyVote(2)
    vote.add(0, state(0))
    vote.add(1, state(0))
    vote.add(0, state(1))  # its copy on connection 1 never comes
    vote.add(0, state(2))
    assert vote.add(1, state(2)) == state(2)
    assert vote.unconfirmed == 1 and vote.take_refused() == 1
    assert vote.add(1, state(1)) is None and vote.confirmed == 2  # too late: decided


def test_a_copy_its_framer_refused_is_counted_as_implausible_with_the_reason():
    vote = CopyVote(2)
    vote.add(0, refused(1))  # no quorum is left: decided at once
    assert vote.implausible == 1 and vote.mismatched == 0
    assert "a copy refused (q_actual[0] is not finite)" in vote.last_refused
    assert vote.add(1, state(1)) is None and vote.implausible == 1


def test_a_message_sent_before_the_second_connection_was_made_is_not_counted():
    vote = CopyVote(2)
    vote.add(0, state(1))  # the controller ticked between the driver's two connects
    vote.add(0, state(2))
    assert vote.add(1, state(2)) == state(2)
    assert vote.unconfirmed == 0 and vote.take_refused() == 0


def test_a_corrupt_time_is_a_message_of_its_own_and_never_confirmed():
    vote = CopyVote(2)
    vote.add(0, state(0))
    vote.add(1, state(0))  # both connections are there
    assert vote.add(0, state(1)) is None
    assert vote.add(1, dataclasses.replace(state(1), time=PERIOD + 1e-12)) is None
    assert vote.confirmed == 1
    assert vote.add(0, state(2)) is None and vote.add(1, state(2)) == state(2)
    assert vote.unconfirmed == 1  # one message, whatever its copies' times
    assert vote.add(0, dataclasses.replace(state(3), time=float("nan"))) is None  # ignored
    assert vote.add(0, state(0)) is None and vote.unconfirmed == 1  # older: ignored


def test_by_default_every_copy_must_agree():
    vote = CopyVote(3)
    vote.add(0, state(1))
    assert vote.add(1, state(1)) is None  # two of three are not enough
    assert vote.add(2, state(1)) == state(1)


def test_two_of_three_confirm_and_the_odd_copy_changes_nothing():
    vote = CopyVote(3, quorum=2)
    odd = state(1, safety_mode=3)
    assert vote.add(2, odd) is None and vote.add(0, state(1)) is None
    assert vote.add(1, state(1)) == state(1)
    assert (vote.confirmed, vote.mismatched) == (1, 0)


def test_three_copies_that_all_differ_are_refused_as_soon_as_no_quorum_is_left():
    vote = CopyVote(3, quorum=2)
    vote.add(0, state(1, safety_mode=1))
    vote.add(1, state(1, safety_mode=3))
    assert vote.mismatched == 0  # a third copy could still agree with one of them
    vote.add(2, state(1, safety_mode=5))
    assert vote.mismatched == 1 and vote.take_refused() == 1


def test_a_refused_copy_among_three_leaves_a_quorum_of_the_others():
    vote = CopyVote(3, quorum=2)
    vote.add(0, refused(1))
    vote.add(1, state(1))
    assert vote.add(2, state(1)) == state(1)


def test_the_pending_window_is_bounded():
    vote = CopyVote(2, window=4)
    vote.add(0, state(0))
    vote.add(1, state(0))
    for k in range(1, 11):
        vote.add(0, state(k))  # connection 1 delivers nothing more
    assert len(vote._pending) == 4 and vote.unconfirmed == 6


def test_one_copy_is_its_own_confirmation():
    vote = CopyVote(1)
    assert vote.add(0, state(1)) == state(1)
    assert vote.add(0, refused(2)) is None and vote.implausible == 1


@pytest.mark.parametrize(("copies", "quorum"), [(0, None), (2, 3), (2, 0)])
def test_a_vote_that_cannot_be_held_is_refused(copies, quorum):
    with pytest.raises(ValueError, match="must be"):
        CopyVote(copies, quorum)


# -- StreamReceiver ---------------------------------------------------------------------------
def feed_all(rx: StreamReceiver, copies: list[list[bytes]]) -> list[urp.RTState]:
    """Feed the connections' byte streams message by message, interleaved."""
    out = []
    for parts in zip(*copies):
        for k, data in enumerate(parts):
            out += rx.feed(k, data)
    return out


@pytest.mark.parametrize("streams", [1, 2, 3])
def test_a_clean_stream_is_accepted_whole(streams):
    rx = StreamReceiver(streams)
    got = feed_all(rx, [STREAM] * streams)
    assert len(got) == len(STREAM)
    assert rx.stats == dict.fromkeys(StreamReceiver.STAT_KEYS, 0) and rx.check.lost == 0


def test_a_flipped_low_bit_on_one_connection_is_not_passed_on():
    """A flip in a double's last bit is consistent with the stream (one connection cannot see
    it); the other connection's copy disagrees."""
    k = 200
    bad = flip(STREAM[k], 4 + 8 * 31 + 7)  # q_actual[0]'s least significant byte
    assert urp.decode_message(bad).q_actual[0] != urp.decode_message(STREAM[k]).q_actual[0]
    one = StreamReceiver(1)
    assert len(feed_all(one, [[*STREAM[:k], bad, *STREAM[k + 1:]]])) == len(STREAM)
    two = StreamReceiver(2)
    got = feed_all(two, [[*STREAM[:k], bad, *STREAM[k + 1:]], STREAM])
    assert len(got) == len(STREAM) - 1 and two.stats["mismatched"] == 1
    assert all(confirmed_fields(s) == confirmed_fields(TRUTH[s.time]) for s in got)
    assert two.check.lost == 0  # refused, not lost


def test_a_corrupt_size_field_costs_one_message():
    k = 100
    bad = struct.pack(">i", 1044) + STREAM[k][4:]
    rx = StreamReceiver(2)
    got = feed_all(rx, [[*STREAM[:k], bad, *STREAM[k + 1:]], STREAM])
    assert len(got) == len(STREAM) - 1
    assert rx.stats["misframed"] == 1 and rx.stats["implausible"] == 1


def test_a_message_missing_on_one_connection_is_unconfirmed_not_lost():
    k = 50
    rx = StreamReceiver(2)
    got = feed_all(rx, [[*STREAM[:k], b"", *STREAM[k + 1:]], STREAM])
    assert len(got) == len(STREAM) - 1
    assert rx.stats["unconfirmed"] == 1 and rx.check.lost == 0


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), rate=st.sampled_from([1e-4, 1e-3, 1e-2]),
       streams=st.sampled_from([2, 3]), clean=st.booleans())
def test_corrupt_copies_are_never_passed_on(seed, rate, streams, clean):
    """Independent bit flips on every connection (or all but a clean first one). With a clean
    copy, every message accepted has exactly the controller's values in every field read;
    without, a message is accepted only if it came identically on every connection (the same
    flip on every link: CopyVote's docstring gives the odds)."""
    injectors = [FaultInjector([Fault("corrupt", rate=rate)], seed=seed + k)
                 for k in range(streams)]
    for inj in injectors:
        inj.arm(0.0)
    copies = [[m if (k == 0 and clean) else injectors[k].garble(m, 1.0) for m in STREAM]
              for k in range(streams)]
    rx = StreamReceiver(streams)
    got = []
    for parts in zip(*copies):
        for k, data in enumerate(parts):
            try:
                got += rx.feed(k, data)
            except ProtocolError:  # only the declared error: the driver reconnects
                rx.reset()
    sent = {}
    for k in range(streams):
        for m in copies[k]:
            with contextlib.suppress(ProtocolError):
                sent.setdefault(urp.decode_message(m).time, []).append(m)
    for s in got:
        if clean:
            assert confirmed_fields(s) == confirmed_fields(TRUTH[s.time])
        elif confirmed_fields(s) != confirmed_fields(TRUTH[s.time]):
            same = {confirmed_fields(urp.decode_message(m)) for m in sent[s.time]}
            assert same == {confirmed_fields(s)}, "a corrupt message that was not on every link"


@st.composite
def two_mutated_connections(draw):
    """Copies of one stretch of the stream on two connections, each damaged on its own by
    :func:`~taskforge.testing.fuzz.mutate_pieces` (bit flips and replaced bytes, and also what
    TCP never does: inserted, deleted or duplicated bytes, truncation, noise)."""
    start = draw(st.integers(0, len(STREAM) - 40))
    stretch = STREAM[start:start + draw(st.integers(2, 40))]
    damaged = draw(st.sampled_from([(0,), (1,), (0, 1)]))
    copies = []
    for k in range(2):
        pieces = [[m, m] for m in stretch]
        if k in damaged:
            mutate_pieces(draw, pieces, st.binary(min_size=1, max_size=60))
        copies.append(b"".join(p for p, _ in pieces))
    cuts = [sorted(draw(st.lists(st.integers(0, len(c)), max_size=6))) for c in copies]
    return copies, cuts, len(damaged) == 1


@settings(max_examples=150, deadline=None)
@given(two_mutated_connections())
def test_mutated_connections_raise_only_the_declared_error_and_pass_nothing_corrupt(case):
    """Only ProtocolError, and with one connection intact nothing corrupt (with both damaged,
    hypothesis can draw the same damage twice: the one thing copies cannot see)."""
    copies, cuts, one_intact = case
    rx = StreamReceiver(2)
    chunks = [[c[a:b] for a, b in zip([0, *cut], [*cut, len(c)])] for c, cut in zip(copies, cuts)]
    got = []
    for k in range(max(map(len, chunks))):
        for source in (0, 1):
            if k < len(chunks[source]):
                try:
                    got += rx.feed(source, chunks[source][k])
                except ProtocolError:  # declared: the driver reconnects both
                    rx.reset()
    for s in got:
        assert not one_intact or confirmed_fields(s) == confirmed_fields(TRUTH[s.time])


def _joint0(t: float, q: float, v: float) -> urp.RTState:
    q6, v6 = (q, 0.0, 0.0, 0.0, 0.0, 0.0), (v, 0.0, 0.0, 0.0, 0.0, 0.0)
    return urp.make_state(1060, time=t, q_actual=q6, q_target=q6, qd_actual=v6, qd_target=v6)


def test_a_speed_may_change_course_over_several_periods_but_not_within_one():
    """Seen with two connections at 0.1 % corruption: a step of 40 ms (messages refused in
    between) over which the arm braked, stopped and started again was refused as corrupt."""
    from taskforge.devices.ur.stream import ConsistencyBounds, step_problem

    b = ConsistencyBounds()
    before = _joint0(1.0, 0.0, -0.0672)
    after = _joint0(1.040, -0.05424 * 0.040, -0.008)
    assert step_problem(before, after, PERIOD, b, refused=4) is None
    assert "does not fit its motion" in step_problem(before, after, PERIOD, b)  # none refused
    one = _joint0(1.008, -0.05424 * 0.008, -0.008)  # the same change within one period
    assert "does not fit its motion" in step_problem(before, one, PERIOD, b)
