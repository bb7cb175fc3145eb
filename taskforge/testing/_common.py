"""Helpers shared by the device and task contracts (not public API)."""

from __future__ import annotations

import math
import threading
import typing
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np


def _fail(message: str) -> typing.NoReturn:
    raise AssertionError(message)


def _bounded(what: str, fn: Callable[..., Any], *args: Any, timeout: float) -> Any:
    """``fn(*args)`` in a daemon thread; AssertionError if it does not return in ``timeout``."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn(*args)
        except BaseException as exc:
            box["error"] = exc

    thread = threading.Thread(target=run, name=f"taskforge.testing: {what}", daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        _fail(f"{what} did not return within {timeout:.3g} s (a hang: every driver call must be "
              "bounded by its own timeouts)")
    if "error" in box:
        raise box["error"]
    return box.get("value")


#: Seconds a simulated-clock check (simulator, filter, task) may take before it fails as a hang.
TIME_LIMIT = 120.0


def _limited(limit: float, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """A check on the simulated clock, failed (not hung) if it takes longer than ``limit``."""
    return _bounded(f"{fn.__name__}{args[:1]}", lambda: fn(*args, **kwargs), timeout=limit)


def _tol(low: float, high: float) -> float:
    return 1e-9 * max(1.0, abs(low) if math.isfinite(low) else 1.0,
                      abs(high) if math.isfinite(high) else 1.0)


def _inside(v: float, low: float, high: float) -> bool:
    t = _tol(low, high)
    return low - t <= v <= high + t


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)


def _show(values: Sequence[Any], limit: int = 12) -> str:
    items = [f"{v:.6g}" if _is_number(v) else repr(v) for v in list(values)[:limit]]
    more = ", ..." if len(values) > limit else ""
    return "(" + ", ".join(items) + more + ")"


def _check_fields_tuple(owner: str, fields: Sequence[float], specs: Sequence[Any], what: str,
                        *, bounds: bool = True) -> tuple[float, ...]:
    """``fields`` has one finite number per spec (inside its bounds): return it as floats."""
    if not isinstance(fields, (tuple, list)):
        _fail(f"{owner}: {what} must be a tuple of floats, got {type(fields).__name__}")
    if len(fields) != len(specs):
        _fail(f"{owner}: {what} has {len(fields)} values, the device declares {len(specs)} "
              f"fields ({', '.join(s.name for s in specs)}): {_show(fields)}")
    out = []
    for spec, v in zip(specs, fields):
        if not _is_number(v):
            _fail(f"{owner}: {what}: field {spec.name!r} is {v!r}, not a number")
        x = float(v)
        if not math.isfinite(x):
            _fail(f"{owner}: {what}: field {spec.name!r} is {x!r}, not finite: {_show(fields)}")
        if bounds and not _inside(x, spec.low, spec.high):
            _fail(f"{owner}: {what}: field {spec.name!r} = {x!r} {spec.unit} is outside its "
                  f"declared bounds [{spec.low:g}, {spec.high:g}]")
        out.append(x)
    return tuple(out)


def _skip(reason: str) -> typing.NoReturn:
    import pytest  # only the mixins skip: plain functions return instead

    pytest.skip(reason)


