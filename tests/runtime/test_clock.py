"""The wall clock: monotonic seconds and deadline sleeping (generous bounds: loaded CI)."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from taskforge.runtime import clock
from taskforge.runtime.clock import monotonic, sleep_until


def test_monotonic_is_time_monotonic_in_seconds():
    a = time.monotonic()
    b = monotonic()
    c = time.monotonic()
    assert a - 1e-6 <= b <= c + 1e-6


def test_monotonic_compares_across_processes():
    before = monotonic()
    out = subprocess.run(
        [sys.executable, "-c", "import time; print(time.monotonic_ns())"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    after = monotonic()
    assert before <= int(out) * 1e-9 <= after


@pytest.mark.parametrize("spin", [0.0, 0.0005, 0.002], ids=["no-spin", "spin-0.5ms", "spin-2ms"])
def test_sleep_until_reaches_the_deadline(spin):
    deadline = monotonic() + 0.02
    reached = sleep_until(deadline, spin)
    after = monotonic()
    assert deadline <= reached <= after
    assert reached - deadline < 0.02  # generous: the strict figure is a benchmark


def test_sleep_until_a_past_deadline_returns_at_once():
    start = monotonic()
    reached = sleep_until(start - 1.0)
    assert start <= reached < start + 0.01


def test_sleeps_until_deadline_minus_spin_then_spins(monkeypatch):
    requested = []
    monkeypatch.setattr(clock, "_sleep", requested.append)  # returns at once: the rest is spun
    start = monotonic()
    deadline = start + 0.01
    reached = sleep_until(deadline, spin=0.004)
    assert reached >= deadline
    assert len(requested) == 1
    assert 0.003 < requested[0] <= 0.006  # deadline - spin - now
    requested.clear()
    sleep_until(monotonic() + 0.001, spin=0.002)  # closer than the spin: no sleep at all
    assert requested == []
