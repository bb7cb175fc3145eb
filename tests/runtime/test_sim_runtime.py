"""SimRuntime: lockstep substeps, packet stamps, advance(), restart(seed), buffers, close()."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

import taskforge
from taskforge.compose import compose_task
from taskforge.env import TimedEnv
from taskforge.runtime.base import CycleTiming
from taskforge.runtime.sim import SimRuntime

REACHER = Path(taskforge.__file__).parent / "conf" / "task" / "dxl_reacher.yaml"
BASE = OmegaConf.to_container(OmegaConf.load(REACHER), resolve=True)


def task_config(rw_cycle=0.010, action_cycle=0.040, second_rw=None, **dev):
    cfg = copy.deepcopy(BASE)
    cfg["timing"]["action_cycle"] = action_cycle
    d = cfg["devices"]["dxl"]
    d["rw_cycle"] = rw_cycle
    d["status_timeout"] = min(0.005, rw_cycle / 2)
    d.update(dev)
    if second_rw is not None:
        d2 = copy.deepcopy(d)
        d2.update({"id": 2, "rw_cycle": second_rw, "status_timeout": second_rw / 2})
        d2["sim"] = {"position_deg": -30}
        cfg["devices"]["dxl2"] = d2
        cfg["actions"].append({"device": "dxl2", "command": "goal_current_ma",
                               "range": [-100, 100]})
    return cfg


def runtime(seed=0, capacity=None, **kw):
    task = compose_task(task_config(**kw))
    rt = SimRuntime(list(task.devices.values()), task.timing.action_cycle, seed=seed,
                    capacity=capacity)
    rt.start()
    return rt


def record(rt, monkeypatch, i=0):
    """(command, dt) of every step of simulator ``i``."""
    sim, seen = rt._sims[i], []
    inner = sim.step

    def step(command, dt):
        seen.append((command[0], dt))
        return inner(command, dt)

    monkeypatch.setattr(sim, "step", step)
    return seen


def stamps(rt, i=0, n=1000):
    return [p[0] for p in reversed(rt.buffer(i).window(n))]


# -- lockstep -------------------------------------------------------------------------------
@pytest.mark.parametrize(("rw", "action", "subs"), [
    pytest.param(0.010, 0.040, 4, id="reacher-4x10ms"),
    pytest.param(0.020, 0.040, 2, id="2x20ms"),
    pytest.param(0.040, 0.040, 1, id="1x40ms"),
    pytest.param(0.005, 0.040, 8, id="8x5ms"),
    pytest.param(0.010, 0.080, 8, id="8x10ms-at-80ms"),
])
def test_substeps_per_action_cycle(rw, action, subs, monkeypatch):
    rt = runtime(rw_cycle=rw, action_cycle=action)
    seen = record(rt, monkeypatch)
    assert rt.buffer(0).count == 1 and stamps(rt) == [0.0]  # the initial packet at t = 0
    timing = rt.wait_cycle()
    assert timing == CycleTiming(action, 0.0, 0)
    assert len(seen) == subs and all(dt == rw for _, dt in seen)
    assert rt.buffer(0).count == 1 + subs
    assert rt.now() == pytest.approx(action)
    # each packet is stamped at the end of its read-write cycle; the newest at the boundary
    assert stamps(rt) == pytest.approx([k * rw for k in range(subs + 1)])
    for k in range(2, 6):
        rt.wait_cycle()
        assert rt.now() == pytest.approx(k * action)
        assert rt.buffer(0).latest()[0] == pytest.approx(rt.now(), abs=1e-12)
    assert rt.buffer(0).count == 1 + 5 * subs


def test_stamps_are_strictly_increasing_and_evenly_spaced():
    rt = runtime()
    for _ in range(25):
        rt.wait_cycle()
    t = np.array(stamps(rt))
    assert len(t) == 101
    np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-9)


def test_devices_with_different_rw_cycles(monkeypatch):
    rt = runtime(second_rw=0.020)
    a, b = record(rt, monkeypatch, 0), record(rt, monkeypatch, 1)
    assert rt.n_devices == 2 and rt.min_rw_cycle == 0.010
    rt.wait_cycle()
    assert (len(a), len(b)) == (4, 2)
    assert stamps(rt, 1) == pytest.approx([0.0, 0.02, 0.04])
    assert rt.buffer(0).latest()[0] == rt.buffer(1).latest()[0] == pytest.approx(0.04)
    rt.advance(0.08)
    assert (len(a), len(b)) == (12, 6)


def test_send_applies_from_the_next_read_write_cycle(monkeypatch):
    rt = runtime()
    seen = record(rt, monkeypatch)
    rt.wait_cycle()
    rt.send(0, (30.0,))
    rt.wait_cycle()
    rt.send(0, (-20.0,))
    rt.advance(0.02)
    assert [c for c, _ in seen] == [0.0] * 4 + [30.0] * 4 + [-20.0] * 2


# -- advance() ------------------------------------------------------------------------------
@pytest.mark.parametrize(("duration", "n"), [
    pytest.param(0.0, 0, id="zero"),
    pytest.param(0.01, 1, id="one-cycle"),
    pytest.param(0.03, 3, id="three-cycles"),
    pytest.param(1.0, 100, id="one-second"),
])
def test_advance_whole_cycles(duration, n, monkeypatch):
    rt = runtime()
    seen = record(rt, monkeypatch)
    rt.advance(duration)
    assert len(seen) == n and rt.buffer(0).count == 1 + n
    assert rt.now() == pytest.approx(duration)
    assert rt.buffer(0).latest()[0] == pytest.approx(rt.now(), abs=1e-9)


def test_advance_of_part_of_a_cycle_runs_the_whole_cycles_in_it(monkeypatch):
    rt = runtime()
    seen = record(rt, monkeypatch)
    rt.advance(0.014)
    assert len(seen) == 1
    assert stamps(rt)[-1] == pytest.approx(0.01)


@pytest.mark.parametrize("duration", [0.015, 0.026], ids=["1.5-cycles", "2.6-cycles"])
def test_advance_never_stamps_a_packet_after_the_clock(duration):
    rt = runtime()
    rt.advance(duration)
    age = rt.now() - rt.buffer(0).latest()[0]
    assert -1e-12 <= age < 0.01


def test_short_advances_add_up_to_device_cycles(monkeypatch):
    rt = runtime()
    seen = record(rt, monkeypatch)
    for _ in range(10):
        rt.advance(0.004)
    assert rt.now() == pytest.approx(0.04)
    assert len(seen) == 4


# -- restart(seed) --------------------------------------------------------------------------
COMMANDS = [100.0, -60.0, 35.0, 0.0, -100.0, 80.0, 80.0, -10.0]


def trajectory(rt):
    out = []
    for c in COMMANDS:
        rt.send(0, (c,))
        rt.wait_cycle()
        out.append(rt.buffer(0).latest())
    return out


def test_restart_rebuilds_the_initial_state():
    rt = runtime(seed=3)
    initial = rt.buffer(0).latest()
    first = trajectory(rt)
    assert rt.now() > 0 and first[-1] != initial
    rt.restart(5)
    assert rt.seed == 5
    assert rt.now() == 0.0
    assert rt.buffer(0).count == 1 and rt.buffer(0).latest() == initial
    assert rt._commands[0] == (0.0,)  # the safe command until told otherwise
    assert trajectory(rt) == first  # exactly the same packets


def test_same_seed_same_packets():
    assert trajectory(runtime(seed=7)) == trajectory(runtime(seed=7))


def test_env_reset_with_the_same_seed_repeats_the_episode_in_a_new_env():
    def episode(env, seed):
        out = [env.reset(seed=seed)[0]]
        for c in COMMANDS:
            out.append(env.step([c / 100.0])[0])
        return np.array(out)

    a, b = TimedEnv(compose_task(task_config())), TimedEnv(compose_task(task_config()))
    try:
        np.testing.assert_array_equal(episode(a, 4), episode(b, 4))
    finally:
        a.close()
        b.close()


def test_env_reset_with_the_same_seed_repeats_the_episode():
    env = TimedEnv(compose_task(task_config()))

    def episode(seed):
        out = [env.reset(seed=seed)[0]]
        for c in COMMANDS:
            out.append(env.step([c / 100.0])[0])
        return np.array(out)

    try:
        first = episode(4)
        again = episode(4)
        assert len({tuple(o[:2]) for o in again}) > 1, "the observation is frozen"
        np.testing.assert_array_equal(first, again)
    finally:
        env.close()


# -- buffers --------------------------------------------------------------------------------
def test_buffer_capacity_from_the_runtime():
    rt = runtime(capacity=8)
    for _ in range(3):
        rt.wait_cycle()
    buf = rt.buffer(0)
    assert buf.capacity == 8
    assert buf.count == 13  # monotonic: every packet since the start
    window = buf.window(100)
    assert len(window) == 8
    assert [p[0] for p in window] == pytest.approx([0.12 - 0.01 * k for k in range(8)])


def test_buffer_capacity_from_the_device():
    rt = runtime(buffer=16)
    for _ in range(10):
        rt.wait_cycle()
    assert rt.buffer(0).capacity == 16
    assert len(rt.buffer(0).window(1000)) == 16 and rt.buffer(0).count == 41
    assert runtime().buffer(0).capacity == 1024  # the default


def test_telemetry_counts_packets():
    rt = runtime(second_rw=0.020)
    rt.wait_cycle()
    assert rt.telemetry() == {"dxl": {"packets": 5}, "dxl2": {"packets": 3}}


# -- start, close, misc ---------------------------------------------------------------------
def test_start_is_idempotent():
    rt = runtime()
    sims = list(rt._sims)
    rt.start()
    assert rt._sims == sims and rt.n_devices == 1


def test_close_commands_safe_and_is_idempotent(monkeypatch):
    rt = runtime(second_rw=0.020)
    rt.send(0, (90.0,))
    rt.send(1, (-90.0,))
    rt.close()
    assert rt._commands == [(0.0,), (0.0,)]
    rt.close()
    assert rt._commands == [(0.0,), (0.0,)]


def test_env_close_leaves_safe_commands():
    env = TimedEnv(compose_task(task_config()))
    env.reset(seed=0)
    env.step([1.0])
    rt = env.runtime
    assert rt._commands[0] == (100.0,)
    env.close()
    assert rt._commands[0] == (0.0,)
    assert env.last_telemetry == {"dxl": {"packets": rt.buffer(0).count}}


def test_wait_fresh_and_port():
    rt = runtime()
    rt.wait_fresh(-math.inf)
    assert rt.now() == 0.0  # the initial packet is enough
    rt.wait_fresh(0.0)
    assert rt.now() == pytest.approx(0.01) and rt.buffer(0).latest()[0] > 0.0
    assert rt.port(0) == "sim" and rt.clock == "sim"
    rt.rephase()  # nothing to re-phase on the simulated clock
    assert rt.now() == pytest.approx(0.01)
