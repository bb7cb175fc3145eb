"""The safety-envelope benchmark's core (``bench/envelope.py``), short, in CI: every sequence
on one task per robot, every read-write cycle checked, zero violations of the declared limits.

The benchmark runs 100,000 steps per sequence; here each sequence runs ``STEPS`` (so about
2,000 to 3,500 per robot). The limits two open filter bugs break are left out of the zero
check and pinned by strict xfails here and in ``tests/devices/test_envelope_regressions.py``.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from functools import cache
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench" / "envelope.py"
STEPS = 500
TASKS = ("dxl_reacher", "ur_reacher_6", "create_mover")  # one per robot


@cache
def bench():
    """The benchmark module, loaded from its file (``bench/`` is not a package)."""
    spec = importlib.util.spec_from_file_location("taskforge_bench_envelope", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


DXL_OVERSHOOT = "DxlMX64._guard_angle lets a push toward a limit carry the horn past it"
SEEK_DOCK_SPEED = "Create2.filter passes Seek Dock, whose routine spins at 168 > 150 mm/s"
KNOWN = {  # (robot, limit row) -> the open bug that breaks it
    ("dxl_mx64", "position (packets)"): DXL_OVERSHOOT,
    ("create2", "requested speeds (packets 41/42)"): SEEK_DOCK_SPEED,
}
# limit rows each sequence must exercise (a check never applied proves nothing)
APPLIED = {
    "dxl_mx64": ("current: goal at the servo model", "current: applied by the model",
                 "position (packets)"),
    "ur5": ("speedj speeds at the controller", "movej/servoj goal: joint limits",
            "joints q (packets)", "flange (packets)"),
    "create2": ("Drive Direct at the robot", "requested speeds (packets 41/42)"),
}


def cases():
    b = bench()
    return [pytest.param(t, k, id=f"{t}-{k}") for t in TASKS for k in b.sequences(t)]


def rows(res):
    return {lim.name: lim for lim in res.envelope.limits}


@pytest.mark.parametrize(("task", "kind"), cases())
def test_no_envelope_violation(task, kind):
    res = bench().run(task, kind, STEPS, seed=0)
    assert res.done == STEPS
    assert res.envelope.packets > STEPS  # several read-write cycles per step, resets included
    assert not res.stopped
    by_name = rows(res)
    for name in APPLIED[res.robot]:
        assert by_name[name].checked > 0, f"{name} was never checked"
    broken = {lim.name: (lim.violations, lim.worst) for lim in res.envelope.limits
              if lim.violations and (res.robot, lim.name) not in KNOWN}
    assert not broken


def test_the_wheel_drop_sequence_checks_the_stop_rule():
    res = bench().run("create_mover", "wheel_drop", STEPS, seed=0)
    rule = rows(res)["stop on a wheel drop"]
    assert rule.checked > 0 and rule.violations == 0


def test_dxl_position_stays_inside_when_pushed_at_the_limit():
    res = bench().run("dxl_reacher", "limit", STEPS, seed=0)
    assert rows(res)["position (packets)"].violations == 0


def test_create_mover_wheels_stay_within_the_limit_under_raw_commands():
    res = bench().run("create_mover", "overdrive", STEPS, seed=0)
    assert rows(res)["requested speeds (packets 41/42)"].violations == 0


@pytest.mark.parametrize(("task", "limit"), [
    ("dxl_reacher", "current: goal at the servo model"),
    ("ur_reacher_2", "speedj speeds at the controller"),
    ("create_docker", "Drive Direct at the robot"),
])
def test_the_checks_see_an_unfiltered_command(task, limit, monkeypatch):
    """Without its safety filter, raw commands past the limits reach the device and the
    benchmark counts them: the zero above is not a check that cannot fail."""
    b = bench()
    (dev,) = b.load_task(task, []).devices.values()
    def no_filter(self, command, packet):  # only what the simulators cannot take is stopped
        return command if all(map(math.isfinite, command)) else self.safe_command()

    monkeypatch.setattr(type(dev), "filter", no_filter)
    res = b.run(task, "overdrive", 100, seed=0)
    assert rows(res)[limit].violations > 0
