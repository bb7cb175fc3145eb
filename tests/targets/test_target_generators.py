"""Target generators: uniform_angle and moving_angle, built through ``compose_task``."""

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
from taskforge.errors import ConfigError, UnknownNameError

REACHER = Path(taskforge.__file__).parent / "conf" / "task" / "dxl_reacher.yaml"
BASE = OmegaConf.to_container(OmegaConf.load(REACHER), resolve=True)


def target(spec, **timing):
    cfg = copy.deepcopy(BASE)
    cfg["targets"] = {"goal": spec}
    cfg["devices"]["dxl"]["limits"]["angle_deg"] = [-180, 180]
    cfg["reset"] = []
    cfg["timing"].update(timing)
    task = compose_task(cfg)
    return task, task.targets["goal"]


def draws(tgt, seed, n=200):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        tgt.draw(rng)
        out.append(tgt.value(0.0)[0])
    return np.array(out)


# -- uniform_angle --------------------------------------------------------------------------
RANGES = [pytest.param(-150, 0, id="reacher"), pytest.param(-60, 60, id="symmetric"),
          pytest.param(10, 11, id="narrow"), pytest.param(-360, 360, id="full-turns")]


@pytest.mark.parametrize(("low", "high"), RANGES)
def test_uniform_angle_draws_within_the_range(low, high):
    _, tgt = target({"type": "uniform_angle", "low_deg": low, "high_deg": high})
    lo, hi = math.radians(low), math.radians(high)
    assert tgt.names == ("goal",) and tgt.size == 1
    assert tgt.low == pytest.approx((lo,)) and tgt.high == pytest.approx((hi,))
    values = draws(tgt, seed=0, n=2000)
    assert values.min() >= lo and values.max() <= hi
    # spread over the whole range (not a constant, not one end)
    assert values.min() < lo + 0.05 * (hi - lo) and values.max() > hi - 0.05 * (hi - lo)
    assert values.mean() == pytest.approx((lo + hi) / 2, abs=0.05 * (hi - lo))


def test_uniform_angle_is_constant_over_the_episode():
    _, tgt = target({"type": "uniform_angle", "low_deg": -150, "high_deg": 0})
    tgt.draw(np.random.default_rng(1))
    v = tgt.value(0.0)
    assert all(tgt.value(t) == v for t in (-1.0, 0.5, 2.0, 100.0))


def test_uniform_angle_before_any_draw_is_the_centre():
    _, tgt = target({"type": "uniform_angle", "low_deg": -150, "high_deg": 0})
    assert tgt.value(0.0) == pytest.approx((math.radians(-75),))


@pytest.mark.parametrize("kind", ["uniform_angle", "moving_angle"])
def test_draws_are_reproducible_for_a_seed(kind):
    _, tgt = target({"type": kind, "low_deg": -60, "high_deg": 60})
    np.testing.assert_array_equal(draws(tgt, 7), draws(tgt, 7))
    assert not np.array_equal(draws(tgt, 7), draws(tgt, 8))


def test_env_seed_repeats_the_targets():
    def goals(seed):
        task, _ = target({"type": "uniform_angle", "low_deg": -150, "high_deg": 0})
        env = TimedEnv(task)
        try:
            out = [env.reset(seed=seed)[0][2]]
            out += [env.reset()[0][2] for _ in range(5)]
            return out
        finally:
            env.close()

    assert goals(3) == goals(3)
    assert goals(3) != goals(4)
    assert len(set(goals(3))) == 6


# -- moving_angle ---------------------------------------------------------------------------
MOVING = {"type": "moving_angle", "low_deg": -60, "high_deg": 60, "end_deg": 0}


@pytest.mark.parametrize(("spec", "low", "high"), [
    pytest.param(MOVING, -60, 60, id="tracker"),
    pytest.param({**MOVING, "low_deg": 10, "high_deg": 60}, 0, 60, id="end-below-range"),
    pytest.param({**MOVING, "end_deg": 90}, -60, 90, id="end-above-range"),
])
def test_moving_angle_bounds_cover_start_range_and_end(spec, low, high):
    _, tgt = target(spec, episode=4.0)
    assert tgt.low == pytest.approx((math.radians(low),))
    assert tgt.high == pytest.approx((math.radians(high),))


@pytest.mark.parametrize(("episode", "action_cycle"), [
    pytest.param(4.0, 0.04, id="tracker-4s"),
    pytest.param(2.0, 0.04, id="2s"),
    pytest.param(1.0, 0.08, id="1s-80ms"),
])
def test_moving_angle_trajectory(episode, action_cycle):
    task, tgt = target(MOVING, episode=episode, action_cycle=action_cycle)
    duration = task.timing.steps * task.timing.action_cycle
    rng = np.random.default_rng(0)
    for _ in range(20):
        tgt.draw(rng)
        (start,) = tgt.value(0.0)
        assert math.radians(-60) <= start <= math.radians(60)
        # holds before the start, reaches end_deg at the episode end, holds after it
        assert tgt.value(-0.5) == (start,)
        assert tgt.value(duration)[0] == pytest.approx(0.0, abs=1e-12)
        assert tgt.value(duration + 1.0) == (0.0,)
        # constant speed in between
        speed = (0.0 - start) / duration
        for frac in (0.1, 0.5, 0.9):
            assert tgt.value(frac * duration)[0] == pytest.approx(start + speed * frac * duration)


def test_moving_angle_end_other_than_zero():
    _, tgt = target({**MOVING, "end_deg": 30}, episode=4.0)
    tgt.draw(np.random.default_rng(2))
    assert tgt.value(4.0)[0] == pytest.approx(math.radians(30))
    assert tgt.value(9.0)[0] == pytest.approx(math.radians(30))


def test_moving_angle_speed_and_direction_differ_per_episode():
    _, tgt = target(MOVING, episode=4.0)
    rng = np.random.default_rng(5)
    speeds = []
    for _ in range(30):
        tgt.draw(rng)
        speeds.append(tgt.value(1.0)[0] - tgt.value(0.0)[0])
    speeds = np.array(speeds)
    assert len(np.unique(np.round(speeds, 9))) == 30
    assert (speeds > 0).any() and (speeds < 0).any()  # both directions
    # at most 60 deg in 4 s
    assert np.abs(speeds).max() <= math.radians(60) / 4.0 + 1e-12


def test_moving_angle_through_the_env_reaches_the_end():
    task, _ = target(MOVING, episode=4.0)
    env = TimedEnv(task)
    try:
        env.reset(seed=9)
        trunc, obs, k = False, None, 0
        while not trunc:
            obs, _, _, trunc, _ = env.step([0.0])
            k += 1
        assert k == 100
        assert obs[2] == pytest.approx(0.0, abs=1e-7)
    finally:
        env.close()


# -- error paths ----------------------------------------------------------------------------
ERRORS = [
    pytest.param({"type": "uniform_angle", "low_deg": 10, "high_deg": 10}, ConfigError,
                 r"^task\.targets\.goal\.high_deg: expected a value above low_deg \(10\), "
                 r"found 10", id="uniform-empty-range"),
    pytest.param({"type": "moving_angle", "low_deg": 60, "high_deg": -60}, ConfigError,
                 r"^task\.targets\.goal\.high_deg: expected a value above low_deg \(60\), "
                 r"found -60", id="moving-reversed-range"),
    pytest.param({"type": "uniform_angle", "low_deg": -400, "high_deg": 0}, ConfigError,
                 r"^task\.targets\.goal\.low_deg: expected a value >= -360", id="out-of-range"),
    pytest.param({"type": "uniform_angle", "low_deg": -10}, ConfigError,
                 r"^task\.targets\.goal\.high_deg: expected a value .*\(missing\)",
                 id="missing-high"),
    pytest.param({"type": "moving_angle", "low_deg": -1, "high_deg": 1, "end": 0},
                 UnknownNameError, r"^task\.targets\.goal\.end: expected a known parameter .*"
                 r"did you mean 'end_deg'", id="misspelt-end"),
    pytest.param({"type": "uniform", "low_deg": -1, "high_deg": 1}, UnknownNameError,
                 r"^task\.targets\.goal\.type: expected a registered target", id="unknown-type"),
]


@pytest.mark.parametrize(("spec", "error", "match"), ERRORS)
def test_invalid_target_is_rejected(spec, error, match):
    with pytest.raises(error, match=match):
        target(spec)
