"""The task contract: :class:`TaskContract` and :func:`check_task` (see
:mod:`taskforge.testing` for how a plugin adopts it and what each check verifies)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from taskforge.errors import ConfigError
from taskforge.testing._common import TIME_LIMIT, _fail, _is_number, _limited


# =============================================================================================
# tasks
# =============================================================================================
def _load(task: str, overrides: Sequence[str]) -> Any:
    from taskforge.config import load_task

    try:
        return load_task(task, list(overrides))
    except ConfigError as exc:
        _fail(f"task {task!r} does not compose with overrides {list(overrides)}: {exc}")


def _env(task: str, overrides: Sequence[str]) -> Any:
    from taskforge.env import TimedEnv

    return TimedEnv(_load(task, overrides), clock="sim")


def check_task_composes(task: str, overrides: Sequence[str] = ()) -> None:
    """The task composes; its spaces match the observation layout and the actions."""
    import gymnasium as gym

    from taskforge.env import TimedEnv

    t = _load(task, overrides)
    env = TimedEnv(t, clock="sim")
    try:
        start, low, high = 0, [], []
        for s in t.layout:
            if s.start != start or s.stop < s.start:
                _fail(f"{task}: observation {s.name!r} spans [{s.start}, {s.stop}), expected to "
                      f"start at {start} (the layout must be contiguous)")
            size = s.stop - s.start
            if not (len(s.names) == len(s.low) == len(s.high) == size):
                _fail(f"{task}: observation {s.name!r} has {size} elements but {len(s.names)} "
                      f"names, {len(s.low)} lows and {len(s.high)} highs")
            for n, lo, hi in zip(s.names, s.low, s.high):
                if not lo <= hi:
                    _fail(f"{task}: observation element {n!r} has bounds [{lo}, {hi}]")
            start = s.stop
            low += list(s.low)
            high += list(s.high)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Box) or space.dtype != np.float32:
            _fail(f"{task}: observation_space is {space!r}, not a float32 Box")
        if space.shape != (t.obs_dim,) or t.obs_dim != start:
            _fail(f"{task}: observation_space shape {space.shape} != the layout's ({start},)")
        if not (np.array_equal(space.low, np.array(low, np.float32))
                and np.array_equal(space.high, np.array(high, np.float32))):
            _fail(f"{task}: observation_space bounds differ from the layout's")
        act = env.action_space
        n = len(t.actions)
        if not (isinstance(act, gym.spaces.Box) and act.shape == (n,) and n > 0
                and np.all(act.low == -1.0) and np.all(act.high == 1.0)):
            _fail(f"{task}: action_space {act!r} is not the [-1, 1] box of its {n} actions")
        if t.timing.steps < 1:
            _fail(f"{task}: task.timing.steps is {t.timing.steps}")
    finally:
        env.close()


def _element(env: Any, i: int) -> str:
    for s in env.task.layout:
        if s.start <= i < s.stop:
            j = i - s.start
            return (f"{i} ({s.names[j]!r} of observation {s.name!r}, bounds "
                    f"[{s.low[j]:g}, {s.high[j]:g}])")
    return f"element {i}"


def _check_obs(env: Any, obs: Any, task: str, when: str) -> None:
    space = env.observation_space
    if space.contains(obs):
        return
    arr = np.asarray(obs)
    if arr.shape != space.shape or arr.dtype != space.dtype:
        _fail(f"{task}: {when}: observation of shape {arr.shape} {arr.dtype}, the space is "
              f"{space.shape} {space.dtype}")
    bad = [i for i in range(arr.size)
           if not (space.low[i] <= arr[i] <= space.high[i])]  # NaN fails both
    i = bad[0] if bad else 0
    _fail(f"{task}: {when}: observation element {_element(env, i)} is {float(arr[i])!r}, "
          f"outside the observation space ({len(bad)} elements outside)")


def _trajectory(task: str, overrides: Sequence[str], steps: int, seed: int,
                check: bool) -> list[tuple]:
    """``steps`` random-action steps from ``reset(seed=seed)``; the records, checked."""
    env = _env(task, overrides)
    rng = np.random.default_rng(seed)
    records: list[tuple] = []
    limit = env.task.timing.steps
    try:
        obs, info = env.reset(seed=seed)
        if check:
            _check_obs(env, obs, task, "reset")
        records.append(("reset", obs.copy()))
        length, ended = 0, 0
        for k in range(steps):
            action = rng.uniform(-1.0, 1.0, env.action_space.shape).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            length += 1
            done = bool(terminated or truncated)
            records.append(("step", obs.copy(), float(reward), bool(terminated),
                            bool(truncated)))
            if check:
                when = f"step {k} (episode step {length})"
                _check_obs(env, obs, task, when)
                _check_step(env, task, when, reward, terminated, truncated, info)
                if length >= limit and not done:
                    _fail(f"{task}: {when}: the episode did not end at task.timing.steps = "
                          f"{limit} (add a time_limit termination)")
            if done:
                ended += 1
                length = 0
                obs, info = env.reset()
                if check:
                    _check_obs(env, obs, task, f"reset after step {k}")
                records.append(("reset", obs.copy()))
        if check and not ended and steps < limit:
            warnings.warn(f"{task}: {steps} steps reached no episode end (episodes are {limit} "
                          "steps): raise steps to check the time limit", UserWarning,
                          stacklevel=3)
    finally:
        env.close()
    return records


def _check_step(env: Any, task: str, when: str, reward: Any, terminated: Any, truncated: Any,
                info: Mapping) -> None:
    if not isinstance(terminated, (bool, np.bool_)) or not isinstance(truncated, (bool, np.bool_)):
        _fail(f"{task}: {when}: terminated/truncated must be bools, got {terminated!r}, "
              f"{truncated!r}")
    if not (_is_number(reward) and math.isfinite(float(reward))):
        _fail(f"{task}: {when}: reward {reward!r} is not a finite number")
    terms = info.get("reward_terms", {})
    for name, v in terms.items():
        if not math.isfinite(float(v)):
            _fail(f"{task}: {when}: reward term {name!r} is {v!r}")
    if terms and not math.isclose(sum(terms.values()), float(reward), rel_tol=1e-9,
                                  abs_tol=1e-9):
        _fail(f"{task}: {when}: the reward {reward!r} is not the sum of its terms {terms}")
    for device, age in info.get("packet_age", {}).items():
        if not (math.isfinite(age) and age >= 0):
            _fail(f"{task}: {when}: the newest packet of {device!r} has age {age!r} (no packet "
                  "by the observation?)")


def check_task_random_steps(task: str, overrides: Sequence[str] = (), *, steps: int = 200,
                            seed: int = 0) -> None:
    """Random-action steps: observations inside the space, finite rewards, episodes end by
    ``task.timing.steps``."""
    _trajectory(task, overrides, steps, seed, check=True)


def check_task_check_env(task: str, overrides: Sequence[str] = ()) -> None:
    """gymnasium's env checker passes, without warnings."""
    from gymnasium.utils.env_checker import check_env

    env = _env(task, overrides)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                check_env(env, skip_render_check=True)
            except Exception as exc:
                _fail(f"{task}: gymnasium's check_env failed: {type(exc).__name__}: {exc}")
        found = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
        if found:
            _fail(f"{task}: gymnasium's check_env warned: {found}")
    finally:
        env.close()


def check_task_deterministic(task: str, overrides: Sequence[str] = (), *, steps: int = 200,
                             seed: int = 0) -> None:
    """Two envs with the same seed and actions give identical observations and rewards;
    ``reset(seed)`` repeats the first observation."""
    a = _trajectory(task, overrides, steps, seed, check=False)
    b = _trajectory(task, overrides, steps, seed, check=False)
    _compare_runs(task, a, b, seed)
    env = _env(task, overrides)
    try:
        first, _ = env.reset(seed=seed)
        env.step(env.action_space.sample())
        again, _ = env.reset(seed=seed)
        if not np.array_equal(first, again):
            _fail(f"{task}: reset(seed={seed}) twice on one env gave different observations "
                  f"{first} and {again}")
    finally:
        env.close()


def _compare_runs(task: str, a: list[tuple], b: list[tuple], seed: int) -> None:
    for k, (x, y) in enumerate(zip(a, b)):
        if x[0] != y[0] or not np.array_equal(x[1], y[1]) or x[2:] != y[2:]:
            _fail(f"{task}: two runs with seed {seed} and the same actions differ at record {k} "
                  f"({x[0]} {x[2:]} vs {y[0]} {y[2:]}, observations equal: "
                  f"{np.array_equal(x[1], y[1])}); everything random must come from the seed")
    if len(a) != len(b):
        _fail(f"{task}: two runs with seed {seed} have {len(a)} and {len(b)} records")


def check_task(task: str, overrides: Sequence[str] = (), *, steps: int = 200,
               seed: int = 0, time_limit: float = TIME_LIMIT) -> None:
    """Run the whole task contract (see the module docstring); AssertionError on the first
    failure, or when a check takes longer than ``time_limit`` seconds."""
    _limited(time_limit, check_task_composes, task, overrides)
    _limited(time_limit, check_task_random_steps, task, overrides, steps=steps, seed=seed)
    _limited(time_limit, check_task_check_env, task, overrides)
    _limited(time_limit, check_task_deterministic, task, overrides, steps=steps, seed=seed)


class TaskContract:
    """Mixin of the task contract: subclass it as ``Test<Something>`` in a test module.

    Class attributes: ``task`` (a task config name on Hydra's search path, required),
    ``overrides`` (task overrides, e.g. ``("task.timing.episode=1.0",)``), ``steps``
    (random-action steps per run, default 200), ``seed`` (default 0) and ``time_limit``
    (seconds each check may take, default 120). Everything runs on the simulated clock.
    """

    task: ClassVar[str] = ""
    overrides: ClassVar[Sequence[str]] = ()
    steps: ClassVar[int] = 200
    seed: ClassVar[int] = 0
    time_limit: ClassVar[float] = TIME_LIMIT

    def _name(self) -> str:
        if not self.task:
            _fail(f"{type(self).__name__}: set task to a task config name")
        return self.task

    def test_composes(self) -> None:
        _limited(self.time_limit, check_task_composes, self._name(), tuple(self.overrides))

    def test_random_steps(self) -> None:
        _limited(self.time_limit, check_task_random_steps, self._name(), tuple(self.overrides),
                 steps=self.steps, seed=self.seed)

    def test_check_env(self) -> None:
        _limited(self.time_limit, check_task_check_env, self._name(), tuple(self.overrides))

    def test_deterministic(self) -> None:
        _limited(self.time_limit, check_task_deterministic, self._name(),
                 tuple(self.overrides), steps=self.steps, seed=self.seed)
