"""Gymnasium ids for the shipped tasks: ``taskforge/<task name>-v0``.

Importing this module registers them (the gymnasium convention; it reads only the ``name`` of each
task file and opens nothing). Either::

    import taskforge.envs
    env = gymnasium.make("taskforge/DXL-Reacher-v0")

or, without the import, ``gymnasium.make("taskforge.envs:taskforge/DXL-Reacher-v0")``.
``gymnasium.make(..., clock="wall", overrides=["task.timing.episode=4.0"])`` passes options on.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym

from taskforge.compose import gym_id


def make(task: str, clock: str = "sim", overrides: Sequence[str] = ()):
    """Entry point of the registered ids: compose ``task`` and wrap it in a TimedEnv."""
    from taskforge.config import load_task
    from taskforge.env import TimedEnv

    return TimedEnv(load_task(task, overrides), clock=clock)


def task_names() -> dict[str, str]:
    """Task config name -> task display name, for every task file on the search path."""
    from hydra import compose

    from taskforge.config import _hydra, group_options

    out = {}
    with _hydra():
        for option in group_options("task"):
            cfg = compose(config_name="config", overrides=[f"task={option}"])
            out[option] = str(cfg.task.name)
    return out


def register_envs() -> list[str]:
    """Register every task's gymnasium id (idempotent); return the ids."""
    ids = []
    for option, name in task_names().items():
        env_id = gym_id(name)
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="taskforge.envs:make", kwargs={"task": option},
                         disable_env_checker=True, order_enforce=False)
        ids.append(env_id)
    return ids


register_envs()
