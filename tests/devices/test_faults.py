"""The shared fault grammar and injector (taskforge.devices.faults)."""

from __future__ import annotations

import argparse
import re

import pytest

from taskforge.devices.faults import (
    LINK_FAULTS,
    Fault,
    FaultInjector,
    add_fault_argument,
    parse_fault,
)

DEVICE = {"overheat": "the servo is too hot"}


@pytest.mark.parametrize(
    ("text", "fault"),
    [
        ("corrupt=0.01", Fault("corrupt", rate=0.01)),
        ("corrupt=0.01@2", Fault("corrupt", 2.0, rate=0.01)),
        (" drop=0.5@0.25 ", Fault("drop", 0.25, rate=0.5)),
        ("delay=0.2/1@2", Fault("delay", 2.0, length_s=0.2, every_s=1.0)),
        ("delay=0.3", Fault("delay", length_s=0.3)),
        ("disconnect@3", Fault("disconnect", 3.0)),
        ("silent", Fault("silent")),
        ("overheat@1.5", Fault("overheat", 1.5)),
    ],
)
def test_grammar_parses_and_prints_back(text, fault):
    parsed = parse_fault(text, DEVICE)
    assert parsed == fault
    assert parse_fault(str(parsed), DEVICE) == parsed


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("overheat", "unknown fault 'overheat'"),  # not a device fault of this server
        ("corupt=0.1", "known: corrupt, drop, delay, disconnect, silent"),
        ("corrupt", "expected corrupt=RATE[@T]"),
        ("corrupt=0", "probability in (0, 1]"),
        ("drop=1.5", "probability in (0, 1]"),
        ("drop=x", "the rate: expected a number, found 'x'"),
        ("delay", "expected delay=LEN[/EVERY][@T]"),
        ("delay=0", "burst length must be seconds > 0"),
        ("delay=1/0.5", "must be longer than the burst"),
        ("silent=3", "silent takes no value"),
        ("silent@-1", "start time must be seconds >= 0"),
        ("silent@nan", "start time must be seconds >= 0"),
        ("disconnect@soon", "the time after '@': expected a number"),
    ],
)
def test_bad_specs_say_what_was_expected(text, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        parse_fault(text)


def test_cli_option_is_repeatable_and_errors_are_argparse_errors():
    parser = argparse.ArgumentParser(exit_on_error=False)
    add_fault_argument(parser, DEVICE)
    args = parser.parse_args(["--fault", "corrupt=0.1", "--fault", "overheat@2"])
    assert args.fault == [Fault("corrupt", rate=0.1), Fault("overheat", 2.0)]
    assert parser.parse_args([]).fault == []
    with pytest.raises(argparse.ArgumentError, match="unknown fault 'bogus'"):
        parser.parse_args(["--fault", "bogus"])
    assert all(k in parser.format_help() for k in (*LINK_FAULTS, "overheat"))


def test_injector_refuses_faults_the_server_does_not_know():
    with pytest.raises(ValueError, match="unknown fault 'overheat'"):
        FaultInjector([Fault("overheat")])
    inj = FaultInjector([], DEVICE)
    with pytest.raises(ValueError, match="unknown fault 'wheel_drop'"):
        inj.add(Fault("wheel_drop"))


def test_nothing_happens_before_arming():
    inj = FaultInjector([Fault("corrupt", rate=1.0), Fault("drop", rate=1.0), Fault("silent"),
                         Fault("delay", length_s=1.0)])
    assert not inj.armed
    assert inj.garble(b"abc", 5.0) == b"abc"
    assert not inj.drops(5.0)
    assert inj.hold_until(5.0) is None
    assert inj.due(5.0) == [] and not inj.silent and inj.events == []


def test_corruption_flips_one_bit_per_hit_byte_and_counts():
    inj = FaultInjector([Fault("corrupt", 1.0, rate=1.0)], seed=3)
    inj.arm(10.0)
    data = bytes(range(64))
    assert inj.garble(data, 10.5) == data  # not yet
    out = inj.garble(data, 11.0)
    assert len(out) == len(data)
    assert all(bin(a ^ b).count("1") == 1 for a, b in zip(data, out))
    assert inj.counts["corrupted_bytes"] == 64 and inj.counts["corrupted_messages"] == 1
    assert inj.events == [(11.0, "corrupt")] and inj.onset("corrupt") == 11.0


def test_corruption_rate_is_about_right_and_seeded():
    def run(seed):
        inj = FaultInjector([Fault("corrupt", rate=0.01)], seed=seed)
        inj.arm(0.0)
        return [inj.garble(bytes(100), 1.0) for _ in range(200)], inj.counts["corrupted_bytes"]

    (first, hits), (again, _) = run(1), run(1)
    assert first == again
    assert 120 <= hits <= 290  # 20,000 bytes at 1 %: 200 expected


def test_drops_at_a_rate():
    inj = FaultInjector([Fault("drop", 0.0, rate=0.25)], seed=0)
    inj.arm(0.0)
    lost = sum(inj.drops(1.0) for _ in range(4000))
    assert lost == inj.counts["dropped_messages"]
    assert 850 <= lost <= 1150


def test_delay_bursts_repeat_and_a_single_burst_ends():
    inj = FaultInjector([Fault("delay", 2.0, length_s=0.2, every_s=1.0)])
    inj.arm(100.0)
    assert inj.hold_until(101.99) is None
    assert inj.hold_until(102.0) == pytest.approx(102.2)
    assert inj.hold_until(102.25) is None
    assert inj.hold_until(105.1) == pytest.approx(105.2)
    once = FaultInjector([Fault("delay", 1.0, length_s=0.3)])
    once.arm(0.0)
    assert once.hold_until(1.1) == pytest.approx(1.3)
    assert once.hold_until(1.4) is None and once.hold_until(2.1) is None
    once.count_delayed(3)
    assert once.counts["delayed_messages"] == 3


def test_one_shot_faults_fire_once_in_start_order():
    inj = FaultInjector([Fault("silent", 3.0), Fault("overheat", 1.0), Fault("disconnect", 2.0)],
                        DEVICE)
    inj.arm(0.0)
    assert inj.due(0.5) == []
    assert inj.due(2.5) == ["overheat", "disconnect"]
    assert not inj.silent
    assert inj.due(2.6) == []
    assert inj.due(10.0) == ["silent"] and inj.silent
    assert inj.due(11.0) == []
    assert inj.counts["overheat"] == inj.counts["disconnect"] == inj.counts["silent"] == 1
    assert [k for _, k in inj.events] == ["overheat", "disconnect", "silent"]
    stats = inj.stats()
    assert stats["faults"] == ["silent@3", "overheat@1", "disconnect@2"]
    assert stats["onsets"] == [("overheat", 1.0), ("disconnect", 2.0), ("silent", 3.0)]


def test_a_fault_added_while_serving_counts_from_the_call():
    inj = FaultInjector([], DEVICE)
    inj.add(Fault("overheat", 0.5), now=50.0)  # before any client: kept for the arming
    assert not inj.armed and inj.due(51.0) == []
    inj.arm(50.0)
    assert inj.due(50.4) == []
    assert inj.due(50.5) == ["overheat"]
    inj.add(Fault("silent"), now=60.0)
    assert inj.due(60.0) == ["silent"]
    assert inj.events == [(50.5, "overheat"), (60.0, "silent")]


def test_arming_twice_keeps_the_first_time():
    inj = FaultInjector([Fault("silent", 1.0)])
    inj.arm(5.0)
    inj.arm(9.0)
    assert inj.due(6.0) == ["silent"]
