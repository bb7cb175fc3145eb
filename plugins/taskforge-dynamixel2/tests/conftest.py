"""Leak checks for every test of the plugin: no child process a test started and no shared-memory
segment this process owns (``/dev/shm/tf_<pid>_*``, taskforge's wall-clock channels) outlives it."""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path

import pytest

SHM_DIR = Path("/dev/shm")


def live_children() -> set[int]:
    """Live children of this process, except multiprocessing's resource tracker (it lives as
    long as the interpreter once shared memory has been used)."""
    from multiprocessing import resource_tracker

    tracker = getattr(getattr(resource_tracker, "_resource_tracker", None), "_pid", None)
    out: set[int] = set()
    for task in os.listdir("/proc/self/task"):
        with contextlib.suppress(OSError), open(f"/proc/self/task/{task}/children") as f:
            out |= {int(x) for x in f.read().split()}
    return {p for p in out if p != tracker and _alive(p)}


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except OSError:
        return False


def owned_segments() -> set[str]:
    if not SHM_DIR.is_dir():
        return set()
    return {p.name for p in SHM_DIR.iterdir() if p.name.startswith(f"tf_{os.getpid()}_")}


@pytest.fixture(autouse=True)
def no_leftovers():
    before, segments = live_children(), owned_segments()
    yield
    end = time.monotonic() + 5.0
    while (live_children() - before or owned_segments() - segments) and time.monotonic() < end:
        time.sleep(0.05)
    left, leaked = live_children() - before, owned_segments() - segments
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    for name in leaked:
        (SHM_DIR / name).unlink(missing_ok=True)
    assert not left, f"processes left behind: {sorted(left)}"
    assert not leaked, f"shared memory left behind: {sorted(leaked)}"
