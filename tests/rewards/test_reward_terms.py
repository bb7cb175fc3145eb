"""Reward terms: values, component index, weights and the reward scale, per-term contributions."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

import taskforge
from taskforge.compose import compose_task
from taskforge.devices.dxl.device import DxlMX64
from taskforge.env import TimedEnv
from taskforge.errors import ConfigError, UnknownNameError
from taskforge.params import param
from taskforge.parts import StepState, Target
from taskforge.registry import REGISTRY
from taskforge.runtime.base import LocalBuffer

REACHER = Path(taskforge.__file__).parent / "conf" / "task" / "dxl_reacher.yaml"
BASE = OmegaConf.to_container(OmegaConf.load(REACHER), resolve=True)
FIELDS = DxlMX64.field_names()


def config(rewards=None, **timing):
    cfg = copy.deepcopy(BASE)
    if rewards is not None:
        cfg["rewards"] = rewards
    cfg["timing"].update(timing)
    return cfg


def packet(t=0.0, **values):
    return (t, *(float(values.get(name, 0.0)) for name in FIELDS))


def state(task, *packets, t=0.0):
    buf = LocalBuffer(8)
    for p in packets:
        buf.append(p)
    st = StepState([buf], task.targets, [0.0], [0.0], step=1, t=t)
    st.capture()  # the env's once-per-step packet snapshot, which the terms read
    return st


def drawn(task, seed=0):
    task.targets["goal"].draw(np.random.default_rng(seed))
    return task.targets["goal"].value(0.0)[0]


OFFSETS = [pytest.param(0.0, id="on-target"), pytest.param(0.1, id="0.1-above"),
           pytest.param(-0.3, id="0.3-below"), pytest.param(1.2, id="1.2-above")]


@pytest.mark.parametrize("offset", OFFSETS)
def test_abs_distance_is_the_absolute_error(offset):
    task = compose_task(config())
    (r,) = task.rewards
    assert (r.name, r.type, r.weight) == ("distance", "abs_distance", -1.0)
    goal = drawn(task)
    old, new = packet(0.01, position_rad=goal + 5.0), packet(0.02, position_rad=goal + offset)
    st = state(task, old, new)  # the newest packet counts
    assert r.term.compute(st) == pytest.approx(abs(offset))


@pytest.mark.parametrize("sharpness", [pytest.param(100.0, id="k100-default"),
                                       pytest.param(4.0, id="k4")])
@pytest.mark.parametrize("offset", OFFSETS)
def test_abs_precision_is_exp_minus_k_d2(offset, sharpness):
    spec = {"type": "abs_precision", "device": "dxl", "target": "goal"}
    if sharpness != 100.0:
        spec["sharpness"] = sharpness
    task = compose_task(config({"precision": spec}))
    (r,) = task.rewards
    assert r.weight == 1.0  # the default weight
    goal = drawn(task, seed=5)
    value = r.term.compute(state(task, packet(0.01, position_rad=goal - offset)))
    assert value == pytest.approx(math.exp(-sharpness * offset * offset))
    assert 0.0 < value <= 1.0


def test_reward_of_another_field():
    task = compose_task(config({"speed": {"type": "abs_distance", "device": "dxl",
                                          "target": "goal", "field": "velocity_rad_s"}}))
    goal = drawn(task)
    st = state(task, packet(0.01, position_rad=goal, velocity_rad_s=goal + 0.25))
    assert task.rewards[0].term.compute(st) == pytest.approx(0.25)


def test_moving_target_is_compared_at_the_step_time():
    cfg = config(episode=4.0)
    cfg["targets"]["goal"] = {"type": "moving_angle", "low_deg": -60, "high_deg": 60,
                              "end_deg": 0}
    cfg["devices"]["dxl"]["limits"]["angle_deg"] = [-90, 90]
    cfg["reset"] = []
    task = compose_task(cfg)
    goal = drawn(task, seed=2)
    st = state(task, packet(0.01, position_rad=0.0), t=4.0)  # the target is at 0 at the end
    assert task.rewards[0].term.compute(st) == pytest.approx(0.0, abs=1e-12)
    st = state(task, packet(0.01, position_rad=0.0), t=0.0)
    assert task.rewards[0].term.compute(st) == pytest.approx(abs(goal))


# -- component index ------------------------------------------------------------------------
@dataclass(frozen=True)
class PairParams:
    a: float = param(0.0)
    b: float = param(0.0)


class Pair(Target):
    """A fixed two-component target (test only)."""

    Params = PairParams

    def __init__(self, params, ctx, *, path):
        super().__init__(params, ctx, path=path)
        self.names = ("pair.a", "pair.b")
        self.low, self.high = (-4.0, -4.0), (4.0, 4.0)

    def draw(self, rng):
        pass

    def value(self, t):
        return (self.params.a, self.params.b)


@pytest.fixture
def pair_target(monkeypatch):
    REGISTRY.load_builtins()
    monkeypatch.setattr(REGISTRY, "_parts", {k: dict(v) for k, v in REGISTRY._parts.items()})
    REGISTRY.add("target", "test_pair", Pair)


@pytest.mark.parametrize(("component", "expected"), [pytest.param(0, 0.5, id="component-0"),
                                                     pytest.param(1, 2.5, id="component-1")])
def test_component_selects_the_target_element(pair_target, component, expected):
    cfg = config({"d": {"type": "abs_distance", "device": "dxl", "target": "pair",
                        "component": component}})
    cfg["targets"]["pair"] = {"type": "test_pair", "a": 1.0, "b": -2.0}
    task = compose_task(cfg)
    st = state(task, packet(0.01, position_rad=0.5))
    assert task.rewards[0].term.compute(st) == pytest.approx(expected)


def test_component_beyond_the_target_is_rejected(pair_target):
    cfg = config({"d": {"type": "abs_distance", "device": "dxl", "target": "pair",
                        "component": 2}})
    cfg["targets"]["pair"] = {"type": "test_pair"}
    with pytest.raises(ConfigError, match=r"^task\.rewards\.d\.component: expected a component "
                       r"index below 2, found 2$"):
        compose_task(cfg)


# -- weights, reward scale, per-term contributions ------------------------------------------
@pytest.mark.parametrize(("timing", "scale"), [
    pytest.param({}, 1.0, id="reacher"),
    pytest.param({"action_cycle": 0.08}, 2.0, id="80ms-doubles"),
    pytest.param({"action_cycle": 0.02}, 0.5, id="20ms-halves"),
    pytest.param({"reward_scale": 3.0}, 3.0, id="reward_scale"),
    pytest.param({"reward_scale": 0.5, "reward_reference_cycle": 0.02}, 1.0, id="both"),
    pytest.param({"reward_scale": 0.5, "reward_reference_cycle": None}, 0.5, id="no-reference"),
])
def test_reward_scale(timing, scale):
    assert compose_task(config(**timing)).timing.reward_scale == pytest.approx(scale)


TWO_TERMS = {
    "distance": {"type": "abs_distance", "weight": -1.5, "device": "dxl", "target": "goal"},
    "precision": {"type": "abs_precision", "weight": 0.25, "device": "dxl", "target": "goal",
                  "sharpness": 2.0},
}


def env_for(rewards=None, **timing):
    cfg = config(rewards, **timing)
    cfg["reset"] = []  # the horn rests at its start position -75 deg: same state every time
    return TimedEnv(compose_task(cfg))


@pytest.mark.parametrize("action_cycle", [pytest.param(0.04, id="40ms"),
                                          pytest.param(0.08, id="80ms")])
def test_contributions_are_weighted_scaled_and_sum_to_the_reward(action_cycle):
    env = env_for(TWO_TERMS, action_cycle=action_cycle)
    scale = action_cycle / 0.04
    try:
        env.reset(seed=1)
        for action in (0.0, 0.7, -0.2):
            obs, reward, _, _, info = env.step([action])
            d = abs(float(obs[2]) - float(obs[0]))
            parts = info["reward_terms"]
            assert list(parts) == ["distance", "precision"]
            assert parts["distance"] == pytest.approx(-1.5 * scale * d, abs=1e-5)
            assert parts["precision"] == pytest.approx(0.25 * scale * math.exp(-2.0 * d * d),
                                                       abs=1e-5)
            assert reward == pytest.approx(sum(parts.values()), rel=1e-12)
    finally:
        env.close()


def test_reference_cycle_doubles_the_reward_at_twice_the_cycle():
    rewards = {}
    for cycle in (0.04, 0.08):
        env = env_for(TWO_TERMS, action_cycle=cycle)
        try:
            obs, _ = env.reset(seed=3)
            obs2, reward, _, _, info = env.step([0.0])  # zero current: the horn stays put
            assert obs2[0] == obs[0]
            rewards[cycle] = (reward, info["reward_terms"], float(obs2[2] - obs2[0]))
        finally:
            env.close()
    (r1, parts1, d1), (r2, parts2, d2) = rewards[0.04], rewards[0.08]
    assert d1 == d2 != 0.0  # same target, same position
    assert r2 == pytest.approx(2.0 * r1, rel=1e-12)
    for name in parts1:
        assert parts2[name] == pytest.approx(2.0 * parts1[name], rel=1e-12)


def test_shipped_reward_is_minus_distance():
    env = env_for()
    try:
        env.reset(seed=0)
        obs, reward, _, _, info = env.step([0.2])
        assert info["reward_terms"] == {"distance": pytest.approx(reward)}
        assert reward == pytest.approx(-abs(obs[2] - obs[0]), abs=1e-6)
    finally:
        env.close()


def test_no_reward_terms_give_zero():
    cfg = config()
    del cfg["rewards"]
    cfg["reset"] = []
    env = TimedEnv(compose_task(cfg))
    try:
        env.reset(seed=0)
        _, reward, _, _, info = env.step([0.5])
        assert reward == 0.0 and info["reward_terms"] == {}
    finally:
        env.close()


# -- error paths ----------------------------------------------------------------------------
ERRORS = [
    pytest.param({"type": "abs_distance", "device": "dxl", "target": "gaol"}, UnknownNameError,
                 r"^task\.rewards\.r\.target: expected a known target of this task \(goal\), "
                 r"found 'gaol'", id="unknown-target"),
    pytest.param({"type": "abs_distance", "device": "arm", "target": "goal"}, UnknownNameError,
                 r"^task\.rewards\.r\.device: expected a known device of this task \(dxl\)",
                 id="unknown-device"),
    pytest.param({"type": "abs_distance", "device": "dxl", "target": "goal", "field": "angle"},
                 UnknownNameError, r"^task\.rewards\.r\.field: expected a known field of device "
                 r"'dxl'", id="unknown-field"),
    pytest.param({"type": "abs_distance", "weight": "high", "device": "dxl", "target": "goal"},
                 ConfigError, r"^task\.rewards\.r\.weight: expected a number, found 'high'",
                 id="weight-not-a-number"),
    pytest.param({"type": "abs_precision", "device": "dxl", "target": "goal", "sharpness": 0},
                 ConfigError, r"^task\.rewards\.r\.sharpness: expected a value > 0",
                 id="zero-sharpness"),
    pytest.param({"type": "abs_distance", "device": "dxl", "target": "goal", "component": -1},
                 ConfigError, r"^task\.rewards\.r\.component: expected a value >= 0",
                 id="negative-component"),
    pytest.param({"type": "abs_distance", "device": "dxl", "target": "goal", "component": 1},
                 ConfigError, r"^task\.rewards\.r\.component: expected a component index below "
                 r"1, found 1", id="component-of-a-scalar-target"),
    pytest.param({"type": "abs_distanse", "device": "dxl", "target": "goal"}, UnknownNameError,
                 r"^task\.rewards\.r\.type: expected a registered reward .*did you mean "
                 r"'abs_distance'", id="unknown-type"),
    pytest.param({"type": "abs_distance", "device": "dxl", "target": "goal", "wieght": 1},
                 UnknownNameError, r"^task\.rewards\.r\.wieght: expected a known parameter .*"
                 r"did you mean 'weight'", id="misspelt-weight"),
]


@pytest.mark.parametrize(("spec", "error", "match"), ERRORS)
def test_invalid_reward_is_rejected(spec, error, match):
    with pytest.raises(error, match=match):
        compose_task(config({"r": spec}))
