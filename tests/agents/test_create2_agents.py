"""The Create scripted agents: ``wall_avoider`` (the study's Create-Mover agent: spin while a
front wall sensor reads near, else straight) and ``seek_dock`` (Create-Docker's: the robot's own
seek-dock routine), by hand and in closed loop on the simulated clock."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest

import taskforge.devices.create2.device  # noqa: F401  (registers create2)
from taskforge.agents.base import AgentSpec
from taskforge.compose import compose_task
from taskforge.devices.create2.device import SEEK_DOCK
from taskforge.env import TimedEnv
from taskforge.errors import ConfigError, UnknownNameError
from taskforge.params import build_params
from taskforge.registry import REGISTRY
from taskforge.run import agent_spec

MOVER = {
    "name": "Mini-Mover",
    "timing": {"action_cycle": 0.150, "episode": 30.0, "reward_reference_cycle": 1.0},
    "devices": {"create2": {"type": "create2", "limits": {"speed_mm_s": 150}}},
    "actions": [{"device": "create2", "command": "right_mm_s", "range": [-150, 150]},
                {"device": "create2", "command": "left_mm_s", "range": [-150, 150]}],
    "observations": [{"type": "ir_distance", "device": "create2"}, {"type": "previous_action"}],
    "rewards": {"distance": {"type": "window_sum", "device": "create2", "field": "distance_mm",
                             "window": 10}},
    "terminations": [{"type": "time_limit"}, {"type": "bump", "device": "create2"}],
}
DOCKER = {
    "name": "Mini-Docker",
    "timing": {"action_cycle": 0.045, "episode": 30.0, "reward_reference_cycle": 1.0},
    "devices": {"create2": {"type": "create2", "limits": {"speed_mm_s": 250}}},  # Seek Dock: 168
    "actions": MOVER["actions"],
    "observations": [{"type": "normalized_field", "device": "create2", "field": "charging",
                      "low": 0, "high": 1}, {"type": "previous_action"}],
    "rewards": {"docking": {"type": "charging_weighted", "device": "create2", "window": 3,
                            "weight": 150}},
    "terminations": [{"type": "time_limit"}],
}


def make_agent(kind, spec, **params):
    cls = REGISTRY.get("agent", kind)
    return cls(build_params(cls.Params, params, "agent"), spec, seed=0)


def env_for(base, *, pose=None, speed_limit=None):
    cfg = copy.deepcopy(base)
    dev = cfg["devices"]["create2"]
    if pose is not None:
        dev["sim"] = dict(zip(("x_m", "y_m", "heading_deg"), pose))
    if speed_limit is not None:
        dev["limits"] = {"speed_mm_s": speed_limit}
        for a in cfg["actions"]:
            a["range"] = [-speed_limit, speed_limit]
    return TimedEnv(compose_task(cfg), clock="sim")


def mover_spec(**kw):
    env = env_for(MOVER, **kw)
    try:
        return agent_spec(env)
    finally:
        env.close()


def episode(env, act, commands=lambda: {}):
    """One episode from a fresh reset; returns (steps, return, info, spins started)."""
    obs, info = env.reset(seed=0)
    total, steps, spins, spinning = 0.0, 0, 0, False
    while True:
        a = act(obs, info)
        spin = bool(a[0] < 0 < a[1])
        spins += spin and not spinning
        spinning = spin
        for device, command in commands().items():
            env.command(device, command)
        obs, r, term, trunc, info = env.step(a)
        total, steps = total + r, steps + 1
        if term or trunc:
            return steps, total, info, spins


# -- wall_avoider ---------------------------------------------------------------------------
def test_wall_avoider_spins_while_a_front_sensor_is_near():
    spec = mover_spec()
    agent = make_agent("wall_avoider", spec)
    obs = np.full(8, -1.0, dtype=np.float32)
    np.testing.assert_array_equal(agent.act(obs, {}), [1.0, 1.0])  # straight [150, 150]
    for i in range(6):
        near = obs.copy()
        near[i] = 0.56
        expected = [-1.0, 1.0] if i in (1, 4) else [1.0, 1.0]  # front-left, front-right
        np.testing.assert_array_equal(agent.act(near, {}), expected)
    at = obs.copy()
    at[1] = 0.55  # exceeds: strictly above
    np.testing.assert_array_equal(agent.act(at, {}), [1.0, 1.0])
    prev = obs.copy()
    prev[6:] = 1.0  # the previous action is not a wall sensor
    np.testing.assert_array_equal(agent.act(prev, {}), [1.0, 1.0])


def test_wall_avoider_converts_speeds_through_the_action_ranges():
    spec = mover_spec(speed_limit=250)  # actions in [-250, 250] mm/s
    agent = make_agent("wall_avoider", spec, spin_mm_s=[-150, 150], straight_mm_s=[100, 125],
                       front=[2, 3], threshold=0.0)
    obs = np.full(8, -1.0, dtype=np.float32)
    assert agent.act(obs, {}) == pytest.approx([0.4, 0.5])
    obs[3] = 0.1
    assert agent.act(obs, {}) == pytest.approx([-0.6, 0.6])
    assert agent.act(obs, {}).dtype == np.float32


def test_wall_avoider_finds_its_observation_in_the_layout():
    spec = mover_spec()
    box = gym.spaces.Box(-1.0, 1.0, shape=(10,), dtype=np.float32)
    moved = AgentSpec("T", box, spec.action_space, {"previous_action": (0, 2),
                                                     "create2.ir_distance": (2, 8)},
                      spec.action_ranges, 0.15, 600)
    agent = make_agent("wall_avoider", moved)
    obs = np.full(10, -1.0, dtype=np.float32)
    obs[1] = 1.0  # the previous action, not a sensor
    np.testing.assert_array_equal(agent.act(obs, {}), [1.0, 1.0])
    obs[2 + 4] = 0.9  # front-right
    np.testing.assert_array_equal(agent.act(obs, {}), [-1.0, 1.0])


@pytest.mark.parametrize(("params", "path", "cls"), [
    ({"observation": "create2.ir_distances"}, "agent.observation", UnknownNameError),
    ({"front": [1, 6]}, "agent.front[1]", ConfigError),
    ({"front": []}, "agent.front", ConfigError),
    ({"front": [-1]}, "agent.front[0]", ConfigError),
    ({"spin_mm_s": [-150, 150, 0]}, "agent.spin_mm_s", ConfigError),
    ({"straight_mm_s": [150, 200]}, "agent.straight_mm_s[1]", ConfigError),
    ({"threshold": 1.5}, "agent.threshold", ConfigError),
])
def test_wall_avoider_refusals(params, path, cls):
    with pytest.raises(cls) as err:
        make_agent("wall_avoider", mover_spec(), **params)
    assert err.value.path == path


def test_wall_avoider_turns_away_from_walls_it_approaches():
    """In the simulated arena the study's rule spins away from walls seen by the front sensors:
    from each start it avoids at least one wall, and it drives farther and longer before its
    first bump than driving straight ahead from the same pose."""
    env = env_for(MOVER)
    spec = agent_spec(env)
    env.close()
    agent = make_agent("wall_avoider", spec)
    straight = np.ones(2, dtype=np.float32)
    for heading in (0, 30, 150, 180):
        env = env_for(MOVER, pose=(0.45, 0.38, heading))
        try:
            steps, ret, _, spins = episode(env, agent.act)
            s_steps, s_ret, s_info, _ = episode(env, lambda o, i: straight)
        finally:
            env.close()
        assert s_info["reason"] == "bump"
        assert spins >= 1
        assert steps > s_steps and ret > s_ret, heading


# -- seek_dock ------------------------------------------------------------------------------
def test_seek_dock_agent_sends_the_seek_dock_command():
    env = env_for(DOCKER)
    spec = agent_spec(env)
    env.close()
    agent = make_agent("seek_dock", spec)
    np.testing.assert_array_equal(agent.act(np.zeros(3), {}), [0.0, 0.0])
    assert agent.commands() == {"create2": (SEEK_DOCK, 0.0, 0.0)}
    assert agent.commands()["create2"] == env.task.devices["create2"].seek_dock_command()
    with pytest.raises(UnknownNameError) as err:
        make_agent("seek_dock", spec, device="roomba")
    assert err.value.path == "agent.device"


@pytest.mark.parametrize("pose", [(0.457, 0.5, -90), (0.25, 0.55, 30), (0.7, 0.45, 180)])
def test_seek_dock_agent_docks(pose):
    env = env_for(DOCKER, pose=pose)
    try:
        agent = make_agent("seek_dock", agent_spec(env))
        _, ret, info, _ = episode(env, agent.act, agent.commands)
        arena = env.runtime._sims[0].arena
        assert arena.docked and arena.oi_mode == 1
        assert env._last["docked"] is True
        assert info["reward_terms"]["docking"] == pytest.approx(150 * 0.045)
        # the zero action alone does not dock
        _, zero_ret, _, _ = episode(env, lambda o, i: np.zeros(2, dtype=np.float32))
        assert env._last["docked"] is False and zero_ret == 0.0 < ret
    finally:
        env.close()
