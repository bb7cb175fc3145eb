"""TimedEnv on the simulated clock: spaces, layout, info, determinism, gymnasium's checker."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from taskforge.config import load_task
from taskforge.env import TimedEnv


@pytest.fixture(params=["dxl_reacher", "dxl_tracker"])
def env(request):
    e = TimedEnv(load_task(request.param))
    yield e
    e.close()


def test_check_env_passes(env):
    check_env(env, skip_render_check=True)


def test_spaces_and_layout():
    e = TimedEnv(load_task("dxl_tracker"))
    assert e.observation_space.shape == (5,)
    assert e.action_space.shape == (1,)
    assert list(e.layout) == ["dxl.position_rad", "dxl.velocity_rad_s", "goal", "goal@-0.05s",
                              "previous_action"]
    assert e.layout["previous_action"] == (4, 5)
    obs, _ = e.reset(seed=3)
    assert e.observation_space.contains(obs)


def test_step_info_and_reward_terms():
    e = TimedEnv(load_task("dxl_reacher"))
    obs, info = e.reset(seed=0)
    assert info["packet_age"]["dxl"] == pytest.approx(0.0)
    obs, reward, _term, _trunc, info = e.step(np.array([0.3], dtype=np.float32))
    assert set(info) >= {"cycle", "lateness", "missed", "packet_age", "reward_terms"}
    assert info["cycle"] == pytest.approx(0.04)
    assert info["missed"] == 0
    assert reward == pytest.approx(sum(info["reward_terms"].values()))
    # reward is -|target - position|
    assert reward == pytest.approx(-abs(obs[2] - obs[0]), abs=1e-5)
    assert obs[3] == pytest.approx(0.3)


def test_episode_length_and_reason():
    e = TimedEnv(load_task("dxl_reacher"))
    e.reset(seed=0)
    for k in range(50):
        _, _, term, trunc, info = e.step([0.0])
        if k < 49:
            assert not (term or trunc)
    assert trunc and not term
    assert info["reason"] == "time limit"
    with pytest.raises(RuntimeError, match="reset"):
        e.step([0.0])


def test_same_seed_same_episode():
    def rollout(seed):
        e = TimedEnv(load_task("dxl_reacher"))
        obs, _ = e.reset(seed=seed)
        out = [obs]
        rng = np.random.default_rng(7)
        for _ in range(120):
            obs, _, term, trunc, _ = e.step(rng.uniform(-1, 1, 1))
            out.append(obs)
            if term or trunc:
                out.append(e.reset()[0])
        return np.array(out)

    np.testing.assert_array_equal(rollout(11), rollout(11))
    assert not np.array_equal(rollout(11), rollout(12))


def test_targets_are_drawn_in_range():
    e = TimedEnv(load_task("dxl_reacher"))
    goals = []
    e.reset(seed=1)
    for _ in range(30):
        goals.append(e.reset()[0][2])
    goals = np.array(goals)
    assert goals.min() >= np.radians(-150) - 1e-6 and goals.max() <= 1e-6
    assert goals.std() > 0.3


def test_tracker_target_reaches_end_at_episode_end():
    e = TimedEnv(load_task("dxl_tracker"))
    obs, _ = e.reset(seed=5)
    start = obs[2]
    for _ in range(100):
        obs, _, _, trunc, _ = e.step([0.0])
    assert trunc
    assert obs[2] == pytest.approx(0.0, abs=1e-6)
    # the delayed target lags by 50 ms of the constant speed
    speed = (0.0 - start) / 4.0
    assert obs[3] == pytest.approx(0.0 - speed * 0.05, abs=1e-5)


def test_nan_action_stops_the_device():
    e = TimedEnv(load_task("dxl_reacher"))
    e.reset(seed=0)
    with pytest.raises(ValueError, match="not finite"):
        e.step([float("nan")])
    assert e.runtime._commands[0] == (0.0,)


def test_action_is_clipped_and_filtered():
    e = TimedEnv(load_task("dxl_reacher"))
    e.reset(seed=0)
    e.step([5.0])
    assert e.runtime._commands[0] == (100.0,)
    assert e._state.action == [1.0]


def test_gymnasium_make_registered_ids():
    import taskforge.envs  # noqa: F401

    e = gym.make("taskforge/DXL-Reacher-v0")
    obs, _ = e.reset(seed=0)
    assert obs.shape == (4,)
    e.close()
    e = gym.make("taskforge/DXL-Tracker-v0", overrides=["task.timing.episode=2.0"])
    assert e.unwrapped.task.timing.steps == 50
    e.close()


def test_a_learning_pause_holds_the_device_and_resumes_with_a_fresh_cycle():
    e = TimedEnv(load_task("dxl_reacher"))
    try:
        e.reset(seed=0)
        for _ in range(10):
            e.step(np.array([1.0], dtype=np.float32))
        rt = e.runtime
        e.hold()
        assert rt._commands[0] == tuple(e.task.devices["dxl"].safe_command())
        t_hold = rt.now()
        obs, info = e.resume()
        assert rt.now() == pytest.approx(t_hold + 0.04)  # one cycle passes, still held
        assert e.observation_space.contains(obs)
        assert info["paused_s"] == pytest.approx(0.0)  # no simulated time passes in the update
        assert info["packet_age"]["dxl"] == pytest.approx(0.0)
        # The episode goes on to its full length: the pause took no step.
        steps = 10
        while True:
            *_, term, trunc, info = e.step(np.array([0.0], dtype=np.float32))
            steps += 1
            if term or trunc:
                break
        assert steps == 50 and info["reason"] == "time limit"
    finally:
        e.close()


def test_hold_needs_a_reset_env():
    e = TimedEnv(load_task("dxl_reacher"))
    try:
        with pytest.raises(RuntimeError, match="hold"):
            e.hold()
    finally:
        e.close()


def test_after_a_pause_the_previous_action_is_the_held_one():
    e = TimedEnv(load_task("dxl_reacher"))
    try:
        e.reset(seed=0)
        obs, *_ = e.step(np.array([0.7], dtype=np.float32))
        assert obs[e.layout["previous_action"][0]] == pytest.approx(0.7)
        e.hold()
        obs, _ = e.resume()
        assert obs[e.layout["previous_action"][0]] == 0.0
    finally:
        e.close()
