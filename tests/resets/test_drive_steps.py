"""The wheeled-robot reset steps ``drive``, ``random_drive`` and ``seek_dock`` on the simulated
clock: what they send, how the robot moves, seeds, docking and timeouts, and their refusals."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

import taskforge
from taskforge.compose import compose_task
from taskforge.devices.create2.device import DRIVE_SAFE, SEEK_DOCK, STOP, Create2
from taskforge.env import TimedEnv
from taskforge.errors import ConfigError, ResetFailed, UnknownNameError
from taskforge.parts import ResetContext
from taskforge.runtime.sim import SimRuntime

FIELDS = Create2.field_names()
CHARGING, MODE = (1 + FIELDS.index(f) for f in ("charging", "oi_mode"))
DOCKED_POSE = {"x_m": 0.4572, "y_m": 0.25, "heading_deg": -90}  # against the dock, square
BASE = {
    "name": "Drive",
    "timing": {"action_cycle": 0.045, "episode": 1.0},
    "devices": {"create2": {"type": "create2", "limits": {"speed_mm_s": 250}}},
    "actions": [{"device": "create2", "command": "right_mm_s", "range": [-150, 150]},
                {"device": "create2", "command": "left_mm_s", "range": [-150, 150]}],
    "observations": [{"type": "previous_action"}],
}


def config(reset, *, speed_limit=250, **pose):
    cfg = copy.deepcopy(BASE)
    cfg["reset"] = reset
    cfg["devices"]["create2"]["limits"]["speed_mm_s"] = speed_limit
    cfg["devices"]["create2"]["sim"] = {"x_m": 0.45, "y_m": 0.38, "heading_deg": 0, **pose}
    return cfg


def runtime_for(reset, *, seed=0, **kw):
    """(task, started SimRuntime, ResetContext, the arena) for these reset steps."""
    task = compose_task(config(reset, **kw))
    rt = SimRuntime(list(task.devices.values()), task.timing.action_cycle, seed=0)
    rt.start()
    ctx = ResetContext(rt, {"create2": 0}, task.devices, task.targets,
                       np.random.default_rng(seed), {"first": True})
    return task, rt, ctx, rt._sims[0].arena


def record_commands(rt, monkeypatch):
    """The commands reaching the simulated robot each read-write cycle (after the filter)."""
    sim, seen = rt._sims[0], []
    inner = sim.step

    def step(command, dt):
        seen.append(tuple(command))
        return inner(command, dt)

    monkeypatch.setattr(sim, "step", step)
    return seen


def drive(speeds, duration, **kw):
    return {"type": "drive", "device": "create2", "speeds_mm_s": speeds, "duration_s": duration,
            **kw}


def random_drive(**kw):
    return {"type": "random_drive", "device": "create2", "low_mm_s": -250, "high_mm_s": -50,
            "duration_s": 2.5, **kw}


def seek(**kw):
    return {"type": "seek_dock", "device": "create2", **kw}


# -- drive ----------------------------------------------------------------------------------
def test_drive_backs_off_for_the_duration_then_stops(monkeypatch):
    task, rt, ctx, arena = runtime_for([drive([-150, -150], 1.5)])
    seen = record_commands(rt, monkeypatch)
    task.reset[0].step.run(ctx)
    assert rt.now() == pytest.approx(1.5)
    assert seen == [(DRIVE_SAFE, -150.0, -150.0)] * 100  # every 15 ms cycle
    assert rt._commands[0] == STOP  # then the safe command
    # the wheels realize -140 mm/s (28 mm/s steps): 0.21 m straight back
    assert arena.x == pytest.approx(0.45 - 0.140 * 1.5, abs=1e-6)
    assert arena.y == pytest.approx(0.38, abs=1e-9)
    rt.advance(0.3)
    assert arena.wheel_speeds_mm_s == (0.0, 0.0)
    assert ctx.log == []


@pytest.mark.parametrize(("speeds", "sign"), [([150, 0], 1.0), ([0, 150], -1.0)])
def test_drive_speeds_are_right_then_left(speeds, sign):
    """Drive Direct's order: [right, left]; the right wheel alone turns the robot CCW."""
    task, _, ctx, arena = runtime_for([drive(speeds, 1.0)])
    task.reset[0].step.run(ctx)
    # 140 mm/s on one wheel for 1 s: 0.14 m / 0.235 m = 34 degrees
    assert sign * arena.heading == pytest.approx(0.140 / 0.235, abs=0.01)


def test_drive_without_from_safe_leaves_a_docked_robot_on_the_dock():
    task, _, ctx, arena = runtime_for([seek(), drive([-150, -150], 0.75, from_safe=False),
                                       drive([-150, -150], 0.75)], **DOCKED_POSE)
    task.reset[0].step.run(ctx)  # already on the dock: Passive, charging
    assert arena.docked and arena.oi_mode == 1
    task.reset[1].step.run(ctx)  # Passive ignores plain drive commands
    assert arena.docked and arena.y == pytest.approx(0.25)
    task.reset[2].step.run(ctx)  # from_safe: Safe first, then back off
    assert not arena.docked and arena.oi_mode == 2
    assert arena.y == pytest.approx(0.25 + 0.140 * 0.75, abs=1e-6)


@pytest.mark.parametrize(("step", "limit", "path", "cls"), [
    (drive([-151, -150], 1.0), 150, "task.reset[0].speeds_mm_s[0]", ConfigError),
    (drive([-150, 151], 1.0), 150, "task.reset[0].speeds_mm_s[1]", ConfigError),
    (drive([-260, -150], 1.0), 250, "task.reset[0].speeds_mm_s[0]", ConfigError),
    (drive([-150], 1.0), 250, "task.reset[0].speeds_mm_s", ConfigError),
    (drive([-150, -150], 0.0), 250, "task.reset[0].duration_s", ConfigError),
    (drive([-150, -150], 1.0, device="robot"), 250, "task.reset[0].device", UnknownNameError),
    (random_drive(), 150, "task.reset[0].low_mm_s", ConfigError),
    (random_drive(low_mm_s=-50, high_mm_s=-250), 250, "task.reset[0].high_mm_s", ConfigError),
    (random_drive(high_mm_s=300), 250, "task.reset[0].high_mm_s", ConfigError),
    (seek(timeout_s=0), 250, "task.reset[0].timeout_s", ConfigError),
    (seek(on_timeout="retry"), 250, "task.reset[0].on_timeout", UnknownNameError),
    (seek(field="charge"), 250, "task.reset[0].field", UnknownNameError),
])
def test_refusals_at_the_key_path(step, limit, path, cls):
    with pytest.raises(cls) as err:
        compose_task(config([step], speed_limit=limit))
    assert err.value.path == path


def test_the_limit_error_names_the_device_limit():
    with pytest.raises(ConfigError, match=r"within the device limit \[-150, 150\] mm/s"):
        compose_task(config([drive([-250, -250], 1.0)], speed_limit=150))


@pytest.mark.parametrize("kind", ["drive", "random_drive", "seek_dock"])
def test_a_device_that_cannot_drive_is_refused(kind):
    reacher = Path(taskforge.__file__).parent / "conf" / "task" / "dxl_reacher.yaml"
    cfg = OmegaConf.to_container(OmegaConf.load(reacher), resolve=True)
    step = {"drive": drive([0, 0], 1.0), "random_drive": random_drive(),
            "seek_dock": seek()}[kind]
    cfg["reset"] = [{**step, "device": "dxl"}]
    with pytest.raises(ConfigError, match="wheeled robot") as err:
        compose_task(cfg)
    assert err.value.path == "task.reset[0].device"


# -- random_drive ---------------------------------------------------------------------------
def test_random_drive_draws_each_wheel_once_within_the_range(monkeypatch):
    task, rt, ctx, arena = runtime_for([random_drive()])
    seen = record_commands(rt, monkeypatch)
    step = task.reset[0].step
    step.run(ctx)
    right, left = step.last_speeds
    assert -250 <= right <= -50 and -250 <= left <= -50
    expected = np.random.default_rng(0).uniform(-250, -50, size=2)
    assert (right, left) == pytest.approx(tuple(expected))  # right drawn first
    assert set(seen) == {(DRIVE_SAFE, float(round(right)), float(round(left)))}
    assert len(seen) == 167  # 2.5 s in 15 ms cycles
    assert rt._commands[0] == STOP
    assert arena.x < 0.45  # backward


def test_random_drive_is_deterministic_per_seed_and_varies_across_seeds():
    def final(seed):
        task, _, ctx, arena = runtime_for([random_drive()], seed=seed)
        task.reset[0].step.run(ctx)
        return task.reset[0].step.last_speeds, (arena.x, arena.y, arena.heading)

    assert final(3) == final(3)
    draws = [final(s) for s in range(8)]
    speeds = np.array([d[0] for d in draws])
    assert len({d[1] for d in draws}) == 8  # different seeds: different poses
    assert np.all((speeds >= -250) & (speeds <= -50))
    assert not np.allclose(speeds[:, 0], speeds[:, 1])  # the wheels are drawn independently


def test_random_drive_repeats_with_the_env_seed():
    def first_obs(seed):
        env = TimedEnv(compose_task(config([random_drive()])), clock="sim")
        try:
            env.reset(seed=seed)
            arena = env.runtime._sims[0].arena
            return env.task.reset[0].step.last_speeds, (arena.x, arena.y, arena.heading)
        finally:
            env.close()

    assert first_obs(5) == first_obs(5)
    assert first_obs(5) != first_obs(6)


def test_random_drive_with_equal_bounds_is_a_plain_drive():
    task, _, ctx, arena = runtime_for([random_drive(low_mm_s=-100, high_mm_s=-100,
                                                    duration_s=1.0)])
    task.reset[0].step.run(ctx)
    assert task.reset[0].step.last_speeds == (-100.0, -100.0)
    assert arena.heading == pytest.approx(0.0, abs=1e-12)


# -- seek_dock ------------------------------------------------------------------------------
def test_seek_dock_docks_from_a_pose_facing_the_dock(monkeypatch):
    task, rt, ctx, arena = runtime_for([seek(timeout_s=20)], x_m=0.457, y_m=0.5,
                                       heading_deg=-90)
    seen = record_commands(rt, monkeypatch)
    task.reset[0].step.run(ctx)
    pkt = rt.buffer(0).latest()
    assert arena.docked and pkt[CHARGING] == 1.0 and pkt[MODE] == 1.0
    assert rt.now() < 20.0
    assert set(seen) == {(SEEK_DOCK, 0.0, 0.0)}  # refreshed every cycle (sent once to the OI)
    assert rt._commands[0] == STOP  # ignored while Passive: stays docked
    rt.advance(1.0)
    assert arena.docked
    assert ctx.log == []


def test_seek_dock_returns_at_once_when_already_docked():
    task, rt, ctx, arena = runtime_for([seek(), seek()], **DOCKED_POSE)
    task.reset[0].step.run(ctx)  # starts docked in Safe: seek dock switches to Passive
    t = rt.now()
    assert t <= 0.03 and arena.docked
    task.reset[1].step.run(ctx)
    assert rt.now() == t


@pytest.mark.parametrize("on_timeout", ["warn", "fail"])
def test_seek_dock_timeout_stops_the_routine(on_timeout):
    # far from the dock, facing away: not docked within 0.5 s
    task, rt, ctx, arena = runtime_for([seek(timeout_s=0.5, on_timeout=on_timeout)],
                                       x_m=0.3, y_m=0.55, heading_deg=90)
    if on_timeout == "fail":
        with pytest.raises(ResetFailed, match=r"not docked after 0\.5 s"):
            task.reset[0].step.run(ctx)
    else:
        task.reset[0].step.run(ctx)
        assert ctx.log == ["seek_dock create2: not docked after 0.5 s"]
    # the first cycle boundary at or after 0.5 s (0.51), then one cycle to enter Safe
    assert rt.now() == pytest.approx(0.51 + 0.015, abs=1e-9)
    assert not arena.docked and not arena.seeking  # the routine was cancelled (Safe mode)
    assert arena.oi_mode == 2
    assert rt._commands[0] == STOP
    pose = (arena.x, arena.y, arena.heading)
    rt.advance(0.5)
    assert (arena.x, arena.y, arena.heading) == pose


def test_create_docker_resets_in_the_env():
    """Create-Docker's two branches: seek dock + back off; then (docked) back off + random."""
    reset = [seek(timeout_s=20, when="not last.docked"),
             drive([-150, -150], 3.25, when="not last.docked"),
             drive([-150, -150], 0.75, when="last.docked"),
             random_drive(when="last.docked")]
    cfg = config(reset, x_m=0.457, y_m=0.45, heading_deg=-90)
    cfg["rewards"] = {"docking": {"type": "charging_weighted", "device": "create2",
                                  "window": 3}}
    cfg["terminations"] = [{"type": "time_limit"}]
    env = TimedEnv(compose_task(cfg), clock="sim")
    try:
        _, info = env.reset(seed=0)
        arena = env.runtime._sims[0].arena
        assert info["reset_log"] == []
        assert arena.oi_mode == 2 and not arena.docked
        # backed off the dock (0.25) until stopped by the back wall (0.762 - 0.17)
        assert arena.y == pytest.approx(0.762 - 0.17, abs=1e-6)
        assert env.task.reset[3].step.last_speeds is None  # the docked branch did not run
    finally:
        env.close()


def test_seek_dock_under_a_limit_below_the_routines_speed_is_a_config_error():
    with pytest.raises(ConfigError) as err:
        compose_task(config([seek()], speed_limit=150))
    assert err.value.path == "task.reset[0].device"
    assert "limits.speed_mm_s >= 168 (the robot's Seek Dock routine" in str(err.value)
