"""Smoke test: every task file shipped in conf/task composes and steps on the simulated clock."""

from __future__ import annotations

import numpy as np
import pytest

from taskforge.config import group_options, load_task
from taskforge.env import TimedEnv

TASKS = group_options("task")


def test_the_dxl_tasks_ship():
    assert {"dxl_reacher", "dxl_tracker"} <= set(TASKS)


@pytest.mark.parametrize("name", TASKS)
def test_task_composes_and_steps(name):
    env = TimedEnv(load_task(name))
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    rng = np.random.default_rng(0)
    for _ in range(3 * env.task.timing.steps // 2):
        action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
        obs, reward, term, trunc, _ = env.step(action)
        assert np.isfinite(reward)
        assert obs.shape == env.observation_space.shape
        if term or trunc:
            env.reset()
    env.close()
