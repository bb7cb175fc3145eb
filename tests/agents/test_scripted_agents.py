"""Scripted agents on the simulated clock: PID, random, zero."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from omegaconf import OmegaConf

import taskforge
from taskforge.agents.base import AgentSpec
from taskforge.compose import compose_task
from taskforge.env import TimedEnv
from taskforge.errors import ConfigError, UnknownNameError
from taskforge.params import build_params
from taskforge.registry import REGISTRY
from taskforge.run import agent_spec

TASKS = Path(taskforge.__file__).parent / "conf" / "task"


def task_config(name="dxl_reacher"):
    return OmegaConf.to_container(OmegaConf.load(TASKS / f"{name}.yaml"), resolve=True)


def make_agent(kind, spec, seed=0, **params):
    cls = REGISTRY.get("agent", kind)
    return cls(build_params(cls.Params, params, "agent"), spec, seed=seed)


def rollouts(task_name, kind, episodes=10, seed=0, **params):
    """Returns and (first, last) |target - position| of each episode."""
    env = TimedEnv(compose_task(task_config(task_name)))
    try:
        obs, info = env.reset(seed=seed)
        agent = make_agent(kind, agent_spec(env), seed=seed, **params)
        pos, tgt = env.layout["dxl.position_rad"][0], env.layout["goal"][0]
        returns, errors = [], []
        for ep in range(episodes):
            if ep:
                obs, info = env.reset()
            agent.reset(obs, info)
            first, total = abs(float(obs[tgt] - obs[pos])), 0.0
            while True:
                action = agent.act(obs, info)
                assert env.action_space.contains(action)
                obs2, reward, term, trunc, info = env.step(action)
                agent.observe(obs2, action, reward, term, trunc, info)
                obs, total = obs2, total + reward
                if term or trunc:
                    break
            returns.append(total)
            errors.append((first, abs(float(obs[tgt] - obs[pos]))))
        return np.array(returns), errors
    finally:
        env.close()


def spec_for(task_name="dxl_reacher"):
    env = TimedEnv(compose_task(task_config(task_name)))
    return agent_spec(env)


# -- PID ------------------------------------------------------------------------------------
@pytest.mark.parametrize("task_name", ["dxl_reacher", "dxl_tracker"])
def test_pid_reduces_the_error(task_name):
    _, errors = rollouts(task_name, "pid")
    for first, last in errors:
        assert last < 0.03  # rad, about 1.7 deg
        if first > 0.05:
            assert last < 0.2 * first


@pytest.mark.parametrize("task_name", ["dxl_reacher", "dxl_tracker"])
def test_pid_beats_random_by_a_wide_margin(task_name):
    # Measured over 10 episodes (seed 0) on the simulated clock:
    #   DXL-Reacher: PID mean return -6.87, random -37.24 (zero action -37.32)
    #   DXL-Tracker: PID mean return -7.64, random -29.33 (zero action -29.52)
    pid, _ = rollouts(task_name, "pid")
    rnd, _ = rollouts(task_name, "random")
    assert len(pid) == len(rnd) == 10
    assert pid.mean() > rnd.mean()
    assert abs(pid.mean()) * 3.0 < abs(rnd.mean())
    assert (pid > -15.0).all()


def test_pid_rollouts_are_deterministic():
    a, _ = rollouts("dxl_reacher", "pid", episodes=3, seed=2)
    b, _ = rollouts("dxl_reacher", "pid", episodes=3, seed=2)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(("obs", "params", "expected"), [
    # obs = [position, velocity, target, previous action]; u = kp e - kd v, normalized by 100 mA
    pytest.param([0.0, 0.0, 0.01, 0.0], {}, 0.30, id="p-only"),
    pytest.param([0.0, 0.1, 0.01, 0.0], {}, 0.15, id="p-and-d"),
    pytest.param([-1.0, 0.0, -1.01, 0.0], {}, -0.30, id="negative-error"),
    pytest.param([0.0, 0.0, 0.5, 0.0], {}, 1.0, id="clipped-high"),
    pytest.param([0.5, 0.0, 0.0, 0.0], {}, -1.0, id="clipped-low"),
    pytest.param([0.0, 0.2, 0.0, 0.0], {"kp": 0.0, "kd": 100.0}, -0.20, id="d-only"),
    pytest.param([0.0, 2.0, 0.0, 0.0], {"kp": 0.0, "kd": 100.0, "velocity_scale": 10.0}, -0.20,
                 id="velocity-scale"),
])
def test_pid_control_law(obs, params, expected):
    agent = make_agent("pid", spec_for(), **params)
    a = agent.act(np.array(obs, dtype=np.float32), {})
    assert a.shape == (1,) and a.dtype == np.float32
    assert a[0] == pytest.approx(expected, abs=1e-5)


def test_pid_integral_is_bounded_and_reset():
    agent = make_agent("pid", spec_for(), kp=0.0, kd=0.0, ki=200.0, integral_limit=0.2)
    obs = np.array([0.0, 0.0, 0.5, 0.0], dtype=np.float32)  # e = 0.5 rad, dt = 0.04 s
    assert agent.act(obs, {})[0] == pytest.approx(200.0 * 0.02 / 100.0)
    assert agent.act(obs, {})[0] == pytest.approx(200.0 * 0.04 / 100.0)
    for _ in range(20):
        a = agent.act(obs, {})
    assert a[0] == pytest.approx(200.0 * 0.2 / 100.0)  # anti-windup
    agent.reset(obs, {})
    assert agent.act(obs, {})[0] == pytest.approx(200.0 * 0.02 / 100.0)


@pytest.mark.parametrize(("key", "label"), [
    pytest.param("position", "dxl.pos", id="position"),
    pytest.param("velocity", "dxl.speed", id="velocity"),
    pytest.param("target", "gaol", id="target"),
])
def test_pid_with_an_unknown_label_is_rejected(key, label):
    spec = spec_for()
    with pytest.raises(UnknownNameError, match=rf"^agent\.{key}: expected a known observation of "
                       rf"this task \(.*\), found '{label}'"):
        make_agent("pid", spec, **{key: label})


def test_pid_unknown_position_names_the_key_and_suggests():
    with pytest.raises(UnknownNameError, match=r"^agent\.position: .*found 'dxl\.position' "
                       r"\(did you mean 'dxl\.position_rad'\?\)$") as info:
        make_agent("pid", spec_for(), position="dxl.position")
    assert info.value.path == "agent.position"


def test_pid_on_an_observation_of_several_elements_is_rejected():
    box = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
    spec = AgentSpec("T", box, gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32),
                     {"pos": (0, 2), "vel": (2, 3), "goal": (2, 3)},
                     {"dxl.goal_current_ma": (-100.0, 100.0)}, 0.04, 50)
    with pytest.raises(ConfigError, match=r"^agent\.position: expected an observation of one "
                       r"element, found 'pos'$"):
        make_agent("pid", spec, position="pos", velocity="vel", target="goal")


def test_pid_param_out_of_range_is_rejected():
    cls = REGISTRY.get("agent", "pid")
    with pytest.raises(ConfigError, match=r"^agent\.kd: expected a value >= 0"):
        build_params(cls.Params, {"kd": -1.0}, "agent")


# -- random and zero ------------------------------------------------------------------------
def actions(agent, n=200):
    obs = np.zeros(4, dtype=np.float32)
    return np.array([agent.act(obs, {}) for _ in range(n)])


def test_random_agent_is_seeded():
    spec = spec_for()
    a = actions(make_agent("random", spec, seed=3))
    np.testing.assert_array_equal(a, actions(make_agent("random", spec, seed=3)))
    assert not np.array_equal(a, actions(make_agent("random", spec, seed=4)))
    assert a.shape == (200, 1) and a.dtype == np.float32
    assert a.min() >= -1.0 and a.max() <= 1.0
    assert a.min() < -0.9 and a.max() > 0.9 and abs(a.mean()) < 0.15


def test_random_rollouts_repeat_for_a_seed():
    a, _ = rollouts("dxl_reacher", "random", episodes=2, seed=5)
    b, _ = rollouts("dxl_reacher", "random", episodes=2, seed=5)
    np.testing.assert_array_equal(a, b)


def test_zero_agent_returns_zeros():
    spec = spec_for()
    agent = make_agent("zero", spec)
    a = actions(agent, n=5)
    assert a.shape == (5, 1) and a.dtype == np.float32
    assert not a.any()


def test_zero_agent_matches_the_action_space():
    box = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
    spec = AgentSpec("T", box, box, {}, {}, 0.04, 50)
    a = make_agent("zero", spec).act(np.ones(3, dtype=np.float32), {})
    np.testing.assert_array_equal(a, np.zeros(3, dtype=np.float32))
    r = make_agent("random", spec, seed=0).act(np.ones(3, dtype=np.float32), {})
    assert r.shape == (3,)


def test_zero_agent_on_the_reacher_keeps_the_horn_still():
    _, errors = rollouts("dxl_reacher", "zero", episodes=2)
    for first, last in errors:
        assert last == pytest.approx(first, abs=1e-6)


@pytest.mark.parametrize("kind", ["random", "zero"])
def test_parameterless_agents_refuse_params(kind):
    cls = REGISTRY.get("agent", kind)
    with pytest.raises(UnknownNameError, match=r"^agent\.kp: expected a known parameter"):
        build_params(cls.Params, {"kp": 1.0}, "agent")


def test_agent_spec_of_the_env():
    spec = spec_for("dxl_tracker")
    assert spec.task == "DXL-Tracker"
    assert spec.layout == {"dxl.position_rad": (0, 1), "dxl.velocity_rad_s": (1, 2),
                           "goal": (2, 3), "goal@-0.05s": (3, 4), "previous_action": (4, 5)}
    assert spec.action_ranges == {"dxl.goal_current_ma": (-50.0, 50.0)}
    assert (spec.action_cycle, spec.episode_steps) == (0.04, 100)
