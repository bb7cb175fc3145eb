"""Reset steps on the simulated clock: move_to, wait_cool, stop, and ``when:`` conditions."""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

import taskforge
from taskforge.compose import compose_task
from taskforge.devices.dxl.device import DxlMX64
from taskforge.env import TimedEnv
from taskforge.errors import ConfigError, ResetFailed, UnknownNameError
from taskforge.parts import ResetContext
from taskforge.runtime.sim import SimRuntime

REACHER = Path(taskforge.__file__).parent / "conf" / "task" / "dxl_reacher.yaml"
BASE = OmegaConf.to_container(OmegaConf.load(REACHER), resolve=True)
FIELDS = DxlMX64.field_names()
POS, VEL, TEMP = (1 + FIELDS.index(f) for f in ("position_rad", "velocity_rad_s",
                                                 "temperature_c"))


def config(reset, *, start_deg=-75.0, ambient_c=25.0):
    cfg = copy.deepcopy(BASE)
    cfg["reset"] = reset
    cfg["devices"]["dxl"]["sim"] = {"position_deg": start_deg, "ambient_c": ambient_c}
    return cfg


def runtime_for(reset, **kw):
    """(task, started SimRuntime, ResetContext) for a task with these reset steps."""
    task = compose_task(config(reset, **kw))
    rt = SimRuntime(list(task.devices.values()), task.timing.action_cycle, seed=0)
    rt.start()
    ctx = ResetContext(rt, {"dxl": 0}, task.devices, task.targets, np.random.default_rng(0),
                       {"first": True})
    return task, rt, ctx


def record_commands(rt, monkeypatch):
    """Commands reaching the simulated servo (after the safety filter)."""
    sim, seen = rt._sims[0], []
    inner = sim.step

    def step(command, dt):
        seen.append(command[0])
        return inner(command, dt)

    monkeypatch.setattr(sim, "step", step)
    return seen


def move(goal_deg, **params):
    return {"type": "move_to", "device": "dxl", "position_deg": goal_deg, **params}


# -- move_to --------------------------------------------------------------------------------
@pytest.mark.parametrize(("start", "goal"), [
    pytest.param(-150, -75, id="from-low-end"),
    pytest.param(-140, -75, id="from-140"),
    pytest.param(-100, -75, id="from-100"),
    pytest.param(-20, -75, id="from-20"),
    pytest.param(0, -75, id="from-high-end"),
    pytest.param(-170, -75, id="from-outside-the-range"),
    pytest.param(-120, -30, id="to-30"),
    pytest.param(-10, -145, id="to-145"),
])
def test_move_to_converges_and_rests(start, goal):
    task, rt, ctx = runtime_for([move(goal)], start_deg=start)
    (entry,) = task.reset
    step, p = entry.step, entry.step.params
    assert step.goal == pytest.approx(math.radians(goal))
    entry.step.run(ctx)
    pkt = rt.buffer(0).latest()
    assert abs(pkt[POS] - math.radians(goal)) < p.tolerance_rad
    assert abs(pkt[VEL]) < p.velocity_tolerance
    assert 0.0 < rt.now() < p.timeout_s
    assert ctx.log == []
    assert rt._commands[0] == (0.0,)  # holds (zero current) when done
    # at rest: it stays where it was brought
    rt.advance(0.5)
    assert abs(rt.buffer(0).latest()[POS] - math.radians(goal)) < p.tolerance_rad


def test_move_to_already_there_takes_no_time():
    task, rt, ctx = runtime_for([move(-75)], start_deg=-75)
    count = rt.buffer(0).count
    task.reset[0].step.run(ctx)
    assert rt.now() == 0.0 and rt.buffer(0).count == count and ctx.log == []


def test_move_to_drives_through_the_filter_within_max_command(monkeypatch):
    task, rt, ctx = runtime_for([move(-75, max_command=60)], start_deg=-140)
    seen = record_commands(rt, monkeypatch)
    task.reset[0].step.run(ctx)
    assert seen and max(abs(c) for c in seen) == 60.0
    assert len(seen) == round(rt.now() / 0.01)  # one command per read-write cycle


@pytest.mark.parametrize("params", [
    pytest.param({"timeout_s": 0.05}, id="too-short"),
    pytest.param({"max_command": 20, "timeout_s": 1.0}, id="below-stiction"),
])
def test_move_to_timeout_warns(params):
    task, rt, ctx = runtime_for([move(-75, **params)], start_deg=-140)
    task.reset[0].step.run(ctx)
    (msg,) = ctx.log
    assert msg.startswith("move_to dxl -75 deg: still ")
    assert msg.endswith(f" deg away after {params['timeout_s']:g} s")
    away = float(msg.split("still ")[1].split(" deg")[0])
    assert 1.0 < away <= 65.0
    assert rt.now() == pytest.approx(params["timeout_s"], abs=0.011)
    assert rt._commands[0] == (0.0,)


def test_move_to_timeout_fails_when_asked():
    task, rt, ctx = runtime_for([move(-75, timeout_s=0.05, on_timeout="fail")], start_deg=-140)
    with pytest.raises(ResetFailed, match=r"^move_to dxl -75 deg: still \d+\.\d deg away after "
                       r"0\.05 s$"):
        task.reset[0].step.run(ctx)
    assert ctx.log == []
    assert rt._commands[0] == (0.0,)


def test_move_to_timeout_warning_reaches_the_env_info():
    cfg = config([move(-75, timeout_s=0.05)], start_deg=-140)
    env = TimedEnv(compose_task(cfg))
    try:
        _, info = env.reset(seed=0)
        assert len(info["reset_log"]) == 1 and "still" in info["reset_log"][0]
    finally:
        env.close()


# -- wait_cool ------------------------------------------------------------------------------
def cool(**params):
    return {"type": "wait_cool", "device": "dxl", "below_c": 50, **params}


def test_wait_cool_returns_at_once_when_cool():
    task, rt, ctx = runtime_for([cool()])
    task.reset[0].step.run(ctx)
    assert rt.now() == 0.0 and ctx.log == []


def test_wait_cool_waits_while_hot_holding_safe(monkeypatch):
    task, rt, ctx = runtime_for([cool()])
    rt._sims[0].model.temperature_c = 55.3
    rt.advance(0.01)  # a packet that reports it
    rt.send(0, (80.0,))
    seen = record_commands(rt, monkeypatch)
    task.reset[0].step.run(ctx)
    assert ctx.log == ["dxl at 55 C: waiting to cool below 50 C"]
    assert rt.buffer(0).latest()[TEMP] < 50
    # T = 25 + 30.3 exp(-t / 600 s) falls below 50 C after about 117 s
    elapsed = rt.now() - 0.01
    assert 100.0 < elapsed < 130.0
    assert seen and set(seen) == {0.0}
    assert rt._commands[0] == (0.0,)


@pytest.mark.parametrize(("ambient", "timeout"), [
    pytest.param(25.0, 5.0, id="short-timeout"),
    pytest.param(59.5, 30.0, id="hot-room-never-cools"),
])
def test_wait_cool_fails_after_the_timeout(ambient, timeout):
    task, rt, ctx = runtime_for([cool(timeout_s=timeout)], ambient_c=ambient)
    rt._sims[0].model.temperature_c = 58.0
    rt.advance(0.01)
    with pytest.raises(ResetFailed, match=rf"^dxl still at 5\d C after {timeout:g} s$"):
        task.reset[0].step.run(ctx)
    # polls of 1 s until the timeout (float sums of the clock may add one more poll)
    assert 0.01 + timeout - 1e-6 <= rt.now() <= 0.01 + timeout + 1.0 + 1e-6
    assert rt._commands[0] == (0.0,)


# -- stop -----------------------------------------------------------------------------------
@pytest.mark.parametrize("duration", [pytest.param(0.0, id="at-once"),
                                      pytest.param(0.5, id="then-hold")])
def test_stop_sends_the_safe_command(duration, monkeypatch):
    task, rt, ctx = runtime_for([{"type": "stop", "device": "dxl", "duration_s": duration}])
    rt.send(0, (90.0,))
    rt.advance(0.2)  # moving
    seen = record_commands(rt, monkeypatch)
    task.reset[0].step.run(ctx)
    assert rt._commands[0] == task.devices["dxl"].safe_command() == (0.0,)
    assert rt.now() == pytest.approx(0.2 + duration)
    assert seen == [0.0] * round(duration / 0.01)


# -- when: conditions on the previous episode -----------------------------------------------
WHEN_TASK = {
    "reset": [
        move(-30, when="first"),
        move(-120, when="last.truncated"),
        move(-90, when="last.terminated"),
        {"type": "stop", "device": "dxl", "when": "not first"},
    ],
    "terminations": [
        {"type": "time_limit", "steps": 10},
        {"type": "device_limit", "device": "dxl", "field": "position_rad",
         "below": math.radians(-135), "truncate": False},
    ],
}


def test_when_conditions_select_steps_by_the_previous_outcome(monkeypatch):
    cfg = config(WHEN_TASK["reset"])
    cfg["terminations"] = WHEN_TASK["terminations"]
    task = compose_task(cfg)
    assert [e.when for e in task.reset] == ["first", "last.truncated", "last.terminated",
                                            "not first"]
    ran = []
    for k, entry in enumerate(task.reset):
        inner = entry.step.run

        def run(ctx, k=k, inner=inner):
            ran.append(k)
            return inner(ctx)

        monkeypatch.setattr(entry.step, "run", run)
    env = TimedEnv(task)

    def episode(action):
        while True:
            _, _, term, trunc, info = env.step([action])
            if term or trunc:
                return term, trunc, info["reason"]

    try:
        obs, _ = env.reset(seed=0)  # first
        assert ran == [0]
        assert math.degrees(obs[0]) == pytest.approx(-30, abs=1.0)
        assert episode(0.0) == (False, True, "time limit")

        ran.clear()
        obs, _ = env.reset()  # last.truncated
        assert ran == [1, 3]
        assert math.degrees(obs[0]) == pytest.approx(-120, abs=1.0)
        term, trunc, reason = episode(-1.0)  # drive below -135 deg
        assert (term, trunc) == (True, False)
        assert re.fullmatch(r"dxl\.position_rad = -2\.\d+ below the limit -2\.35619", reason)

        ran.clear()
        obs, _ = env.reset()  # last.terminated
        assert ran == [2, 3]
        assert math.degrees(obs[0]) == pytest.approx(-90, abs=1.0)

        ran.clear()
        env.reset(seed=0)  # a new seed starts over: first again
        assert ran == [0]
        assert math.degrees(env.runtime.buffer(0).latest()[POS]) == pytest.approx(-30, abs=1.0)
    finally:
        env.close()


def test_when_with_an_unknown_flag_is_rejected():
    with pytest.raises(UnknownNameError, match=r"^task\.reset\[0\]\.when: expected a known "
                       r"outcome flag \(terminated, truncated\), found 'docked'"):
        compose_task(config([move(-75, when="last.docked")]))


# -- error paths ----------------------------------------------------------------------------
ERRORS = [
    pytest.param(move(10), ConfigError, r"^task\.reset\[0\]\.position_deg: expected a position "
                 r"inside the device's limits \[-150, 0\] deg, found 10", id="goal-outside"),
    pytest.param(move(-75, command="goal_position"), UnknownNameError,
                 r"^task\.reset\[0\]\.command: expected a known command of 'dxl' "
                 r"\(goal_current_ma\)", id="unknown-command"),
    pytest.param(move(-75, on_timeout="retry"), ConfigError,
                 r"^task\.reset\[0\]\.on_timeout: expected a known choice \(fail, warn\), "
                 r"found 'retry'", id="bad-on_timeout"),
    pytest.param(move(-75, device="arm"), UnknownNameError,
                 r"^task\.reset\[0\]\.device: expected a known device of this task",
                 id="unknown-device"),
    pytest.param(cool(field="temp_c"), UnknownNameError,
                 r"^task\.reset\[0\]\.field: expected a known field of device 'dxl'",
                 id="wait_cool-unknown-field"),
    pytest.param({"type": "stop", "device": "dxl", "duration_s": 0.005}, ConfigError,
                 r"^task\.reset\[0\]\.duration_s: expected 0 or at least one rw cycle \(0\.01\), "
                 r"found 0\.005", id="stop-shorter-than-a-cycle"),
    pytest.param(move(-75, when="first and"), ConfigError,
                 r"^task\.reset\[0\]\.when: expected a complete condition", id="bad-when"),
]


@pytest.mark.parametrize(("spec", "error", "match"), ERRORS)
def test_invalid_reset_step_is_rejected(spec, error, match):
    with pytest.raises(error, match=match):
        compose_task(config([spec]))
