"""The wall clock: monotonic seconds and precise deadline sleeping.

``monotonic`` reads ``CLOCK_MONOTONIC`` (through :func:`time.monotonic_ns`). On Linux that clock is
system wide, so timestamps taken in the device-loop processes and in the environment process are
directly comparable.

``sleep_until`` is hand-written on purpose: the standard library only offers relative sleeps whose
wake-up is late by the kernel's timer slack and scheduling latency (typically 50-100 us, more under
load), and no maintained library offers "sleep until an absolute deadline, precisely". It sleeps
until shortly before the deadline, then busy-waits the last ``spin`` seconds, which trades a little
CPU for a wake-up within a few microseconds of the deadline.
"""

from __future__ import annotations

import time

__all__ = ["monotonic", "sleep_until"]

_monotonic_ns = time.monotonic_ns
_sleep = time.sleep


def monotonic() -> float:
    """``CLOCK_MONOTONIC`` in seconds (comparable across processes on Linux)."""
    return _monotonic_ns() * 1e-9


def sleep_until(deadline: float, spin: float = 0.0005) -> float:
    """Block until ``monotonic() >= deadline``; return the time actually reached.

    Sleeps (``time.sleep``) until ``deadline - spin``, then spins to the deadline. ``spin = 0``
    never spins (the wake-up is then as late as the OS makes it). A deadline in the past returns
    at once.
    """
    now = _monotonic_ns() * 1e-9
    remaining = deadline - spin - now
    if remaining > 0.0:
        _sleep(remaining)
        now = _monotonic_ns() * 1e-9
    while now < deadline:
        now = _monotonic_ns() * 1e-9
    return now
