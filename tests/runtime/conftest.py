"""Fixtures of the runtime tests: the fakes' folder on sys.path (so ``spawn`` children, which get
the parent's sys.path, can unpickle fake devices) and a leak check after every test."""

from __future__ import annotations

import multiprocessing
import os
import sys
from pathlib import Path

import pytest

HERE = str(Path(__file__).resolve().parent)
if HERE not in sys.path:
    sys.path.insert(0, HERE)

SHM_DIR = Path("/dev/shm")


def own_segments() -> set[str]:
    """Channel segments created by this process (other test runs may be active meanwhile)."""
    from taskforge.runtime.shm import NAME_PREFIX

    if not SHM_DIR.is_dir():
        return set()
    prefix = f"{NAME_PREFIX}{os.getpid()}_"
    return {p.name for p in SHM_DIR.iterdir() if p.name.startswith(prefix)}


@pytest.fixture(autouse=True)
def no_leaks():
    before = own_segments()
    yield
    leaked = own_segments() - before
    children = multiprocessing.active_children()
    for name in leaked:
        (SHM_DIR / name).unlink(missing_ok=True)
    for p in children:
        p.kill()
        p.join(2.0)
    assert not leaked, f"shared memory left behind: {sorted(leaked)}"
    assert not children, f"processes left behind: {children}"
