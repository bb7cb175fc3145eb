"""Observation terms, built through ``compose_task`` and computed against hand-made StepStates."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

import taskforge
from taskforge.compose import compose_task
from taskforge.devices.dxl.device import DxlMX64
from taskforge.env import TimedEnv
from taskforge.errors import ConfigError, UnknownNameError
from taskforge.parts import StepState
from taskforge.runtime.base import LocalBuffer

REACHER = Path(taskforge.__file__).parent / "conf" / "task" / "dxl_reacher.yaml"
BASE = OmegaConf.to_container(OmegaConf.load(REACHER), resolve=True)
SPEED_MAX = DxlMX64.packet_fields[1].high
FIELDS = DxlMX64.field_names()


def task_with(observations, **targets):
    """DXL-Reacher with these observations (and extra targets)."""
    cfg = copy.deepcopy(BASE)
    cfg["observations"] = observations
    cfg["targets"].update(targets)
    return compose_task(cfg)


def packet(t=0.0, **values):
    """A dxl_mx64 packet tuple ``(t, position_rad, velocity_rad_s, ...)``; missing fields 0."""
    unknown = set(values) - set(FIELDS)
    assert not unknown, unknown
    return (t, *(float(values.get(name, 0.0)) for name in FIELDS))


def state(task, packets, *, action=(0.0,), t=0.0, step=0):
    buf = LocalBuffer(16)
    for p in packets:
        buf.append(p)
    st = StepState([buf], task.targets, list(action), [0.0] * len(action), step=step, t=t)
    return captured(st)


def captured(st):
    """The env takes each device's newest packet once per step (``StepState.capture``); terms
    read that snapshot."""
    st.capture()
    return st


MOVING = {"type": "moving_angle", "low_deg": -60, "high_deg": 60, "end_deg": 0}


# -- names, labels and bounds ---------------------------------------------------------------
LAYOUT_CASES = [
    pytest.param({"type": "joint_position", "device": "dxl"},
                 "dxl.position_rad", (-math.pi,), (math.pi,), id="joint_position"),
    pytest.param({"type": "joint_position", "device": "dxl", "scale": 2.0},
                 "dxl.position_rad", (-2 * math.pi,), (2 * math.pi,), id="joint_position-scale"),
    pytest.param({"type": "joint_velocity", "device": "dxl"},
                 "dxl.velocity_rad_s", (-SPEED_MAX,), (SPEED_MAX,), id="joint_velocity"),
    pytest.param({"type": "joint_velocity", "device": "dxl", "scale": 0.1},
                 "dxl.velocity_rad_s", (-0.1 * SPEED_MAX,), (0.1 * SPEED_MAX,),
                 id="joint_velocity-scale"),
    pytest.param({"type": "joint_velocity", "device": "dxl", "field": "current_ma"},
                 "dxl.current_ma", (-9216.0,), (9211.5,), id="joint_velocity-field"),
    pytest.param({"type": "device_field", "device": "dxl", "field": "temperature_c",
                  "scale": 0.01}, "dxl.temperature_c", (0.0,), (2.55,), id="device_field-scale"),
    pytest.param({"type": "device_field", "device": "dxl", "field": "voltage_v", "scale": -2.0},
                 "dxl.voltage_v", (-51.0,), (0.0,), id="device_field-negative-scale-swaps"),
    pytest.param({"type": "target", "name": "goal"},
                 "goal", (math.radians(-150),), (0.0,), id="target"),
    pytest.param({"type": "target", "name": "track", "delay_s": 0.05},
                 "track@-0.05s", (math.radians(-60),), (math.radians(60),), id="target-delayed"),
    pytest.param({"type": "previous_action"},
                 "previous_action", (-1.0,), (1.0,), id="previous_action"),
    pytest.param({"type": "previous_action", "scale": 0.5},
                 "previous_action", (-0.5,), (0.5,), id="previous_action-scale"),
]


@pytest.mark.parametrize(("spec", "label", "low", "high"), LAYOUT_CASES)
def test_label_names_and_bounds(spec, label, low, high):
    task = task_with([spec], track=MOVING)
    (term,) = task.observations
    assert term.label == label
    assert term.size == 1
    if spec["type"] == "previous_action":
        assert term.names == ("previous_action.dxl.goal_current_ma",)
    else:
        assert term.names == (label,)
    assert term.low == pytest.approx(low)
    assert term.high == pytest.approx(high)
    (s,) = task.layout
    assert (s.name, s.type, s.start, s.stop) == (label, spec["type"], 0, 1)
    assert s.low == pytest.approx(low) and s.high == pytest.approx(high)


# -- values ---------------------------------------------------------------------------------
VALUE_CASES = [
    pytest.param({"type": "joint_position", "device": "dxl"}, 1.0, -0.5, id="joint_position"),
    pytest.param({"type": "joint_position", "device": "dxl", "scale": -3.0}, 1.0, 1.5,
                 id="joint_position-scale"),
    pytest.param({"type": "joint_velocity", "device": "dxl"}, 1.0, 2.5, id="joint_velocity"),
    pytest.param({"type": "joint_velocity", "device": "dxl", "scale": 0.1}, 1.0, 0.25,
                 id="joint_velocity-scale"),
    pytest.param({"type": "device_field", "device": "dxl", "field": "temperature_c",
                  "scale": 0.01}, 1.0, 0.47, id="device_field-scale"),
    pytest.param({"type": "device_field", "device": "dxl", "field": "current_ma"}, 1.0, -80.0,
                 id="device_field"),
    pytest.param({"type": "device_field", "device": "dxl", "field": "error"}, 1.0, 4.0,
                 id="device_field-error-byte"),
]


@pytest.mark.parametrize(("spec", "scale", "expected"), VALUE_CASES)
def test_field_terms_read_the_newest_packet(spec, scale, expected):
    task = task_with([spec])
    (term,) = task.observations
    old = packet(0.01, position_rad=0.9, velocity_rad_s=-9.0, current_ma=12.0,
                 temperature_c=30.0, error=0.0)
    new = packet(0.02, position_rad=-0.5, velocity_rad_s=2.5, current_ma=-80.0,
                 temperature_c=47.0, error=4.0)
    values = term.compute(state(task, [old, new]))
    assert len(values) == term.size == 1
    assert values[0] == pytest.approx(expected)


def test_field_term_follows_the_buffer():
    task = task_with([{"type": "joint_position", "device": "dxl"}])
    (term,) = task.observations
    st = state(task, [packet(0.01, position_rad=0.1)])
    assert term.compute(st) == pytest.approx((0.1,))
    st.buffers[0].append(packet(0.02, position_rad=-0.2))
    assert term.compute(captured(st)) == pytest.approx((-0.2,))


def test_uniform_target_now_and_delayed_are_the_draw():
    task = task_with([{"type": "target", "name": "goal"},
                      {"type": "target", "name": "goal", "delay_s": 0.5}])
    now, delayed = task.observations
    task.targets["goal"].draw(np.random.default_rng(3))
    (g,) = task.targets["goal"].value(0.0)
    assert math.radians(-150) <= g <= 0.0
    for t in (0.0, 0.3, 1.0, 2.0):
        st = state(task, [packet()], t=t)
        assert now.compute(st) == (g,)
        assert delayed.compute(st) == (g,)


@pytest.mark.parametrize("delay", [0.05, 0.4], ids=["50ms", "400ms"])
def test_moving_target_delayed_lags_by_the_delay(delay):
    task = task_with([{"type": "target", "name": "track"},
                      {"type": "target", "name": "track", "delay_s": delay}], track=MOVING)
    now, delayed = task.observations
    assert delayed.label == f"track@-{delay:g}s"
    track = task.targets["track"]
    track.draw(np.random.default_rng(11))
    (start,) = track.value(0.0)
    duration = task.timing.steps * task.timing.action_cycle
    speed = (0.0 - start) / duration
    for t in (0.4, 1.0, 1.96):
        st = state(task, [packet()], t=t)
        assert now.compute(st)[0] == pytest.approx(start + speed * t)
        assert delayed.compute(st)[0] == pytest.approx(start + speed * (t - delay))
    # before the delay has elapsed the delayed target holds the start value
    st = state(task, [packet()], t=delay / 2)
    assert delayed.compute(st) == (start,)
    # at the episode end the current one is at end_deg; the delayed one is still on its way
    st = state(task, [packet()], t=duration)
    assert now.compute(st) == pytest.approx((0.0,))
    assert delayed.compute(st)[0] == pytest.approx(speed * -delay)


@pytest.mark.parametrize(("scale", "action", "expected"), [
    pytest.param(1.0, 0.4, 0.4, id="unscaled"),
    pytest.param(0.5, 0.4, 0.2, id="half"),
    pytest.param(2.0, -1.0, -2.0, id="double"),
])
def test_previous_action_values(scale, action, expected):
    task = task_with([{"type": "previous_action", "scale": scale}])
    (term,) = task.observations
    assert list(term.compute(state(task, [packet()], action=(action,)))) == \
        pytest.approx([expected])


def test_previous_action_has_one_element_per_action_dimension():
    cfg = copy.deepcopy(BASE)
    cfg["devices"]["dxl2"] = copy.deepcopy(cfg["devices"]["dxl"])
    cfg["devices"]["dxl2"]["id"] = 2
    cfg["actions"].append({"device": "dxl2", "command": "goal_current_ma", "range": [-50, 50]})
    cfg["observations"] = [{"type": "previous_action", "scale": 0.5}]
    task = compose_task(cfg)
    (term,) = task.observations
    assert term.names == ("previous_action.dxl.goal_current_ma",
                          "previous_action.dxl2.goal_current_ma")
    assert term.low == (-0.5, -0.5) and term.high == (0.5, 0.5)
    bufs = [LocalBuffer(4), LocalBuffer(4)]
    st = StepState(bufs, task.targets, [0.2, -0.6], [0.0, 0.0])
    assert list(term.compute(st)) == pytest.approx([0.1, -0.3])
    assert task.layout[0].stop == 2


# -- the env's named layout -----------------------------------------------------------------
ALL_TERMS = [
    {"type": "joint_position", "device": "dxl"},
    {"type": "joint_velocity", "device": "dxl", "scale": 0.1},
    {"type": "device_field", "device": "dxl", "field": "temperature_c", "scale": 0.01},
    {"type": "target", "name": "goal"},
    {"type": "target", "name": "track"},
    {"type": "target", "name": "track", "delay_s": 0.05},
    {"type": "previous_action", "scale": 0.5},
]


def test_env_layout_matches_the_terms():
    task = task_with(ALL_TERMS, track=MOVING)
    env = TimedEnv(task)
    try:
        labels = ["dxl.position_rad", "dxl.velocity_rad_s", "dxl.temperature_c", "goal", "track",
                  "track@-0.05s", "previous_action"]
        assert list(env.layout) == labels
        assert env.layout == {label: (k, k + 1) for k, label in enumerate(labels)}
        assert task.obs_dim == 7
        assert env.observation_space.shape == (7,)
        low = [v for term in task.observations for v in term.low]
        high = [v for term in task.observations for v in term.high]
        np.testing.assert_allclose(env.observation_space.low, low, rtol=1e-6)
        np.testing.assert_allclose(env.observation_space.high, high, rtol=1e-6)
        obs, _ = env.reset(seed=4)
        assert env.observation_space.contains(obs)
        obs, *_ = env.step([0.6])
        # each slice of the observation is what its term computes on the env's state
        st = env._state
        for term, s in zip(task.observations, task.layout):
            np.testing.assert_allclose(obs[s.start:s.stop], term.compute(st), rtol=1e-6,
                                       atol=1e-7)
        newest = env.runtime.buffer(0).latest()
        assert obs[env.layout["dxl.position_rad"][0]] == pytest.approx(newest[1], abs=1e-6)
        assert obs[env.layout["dxl.velocity_rad_s"][0]] == pytest.approx(0.1 * newest[2],
                                                                          abs=1e-6)
        assert obs[env.layout["dxl.temperature_c"][0]] == pytest.approx(0.01 * newest[6])
        assert obs[env.layout["previous_action"][0]] == pytest.approx(0.3)
    finally:
        env.close()


def test_previous_action_is_zero_after_reset():
    task = task_with(ALL_TERMS, track=MOVING)
    env = TimedEnv(task)
    try:
        env.reset(seed=0)
        env.step([1.0])
        obs, _ = env.reset()
        assert obs[env.layout["previous_action"][0]] == 0.0
    finally:
        env.close()


# -- error paths ----------------------------------------------------------------------------
ERROR_CASES = [
    pytest.param({"type": "joint_position", "device": "dxl", "field": "pos"}, UnknownNameError,
                 r"^task\.observations\[0\]\.field: expected a known field of device 'dxl' "
                 r"\(.*\), found 'pos'", id="unknown-field"),
    pytest.param({"type": "joint_velocity", "device": "arm"}, UnknownNameError,
                 r"^task\.observations\[0\]\.device: expected a known device of this task "
                 r"\(dxl\), found 'arm'", id="unknown-device"),
    pytest.param({"type": "device_field", "device": "dxl"}, ConfigError,
                 r"^task\.observations\[0\]\.field: expected a packet field name \(missing\)",
                 id="device_field-without-field"),
    pytest.param({"type": "target", "name": "gaol"}, UnknownNameError,
                 r"^task\.observations\[0\]\.name: expected a known target of this task "
                 r"\(goal\), found 'gaol' \(did you mean 'goal'\?\)", id="unknown-target"),
    pytest.param({"type": "target", "name": "goal", "delay_s": -0.1}, ConfigError,
                 r"^task\.observations\[0\]\.delay_s: expected a value >= 0", id="negative-delay"),
    pytest.param({"type": "previous_action", "scale": 0.0}, ConfigError,
                 r"^task\.observations\[0\]\.scale: expected a value > 0", id="zero-scale"),
    pytest.param({"type": "joint_position", "device": "dxl", "window": 3}, UnknownNameError,
                 r"^task\.observations\[0\]\.window: expected a known parameter", id="bad-key"),
]


@pytest.mark.parametrize(("spec", "error", "match"), ERROR_CASES)
def test_invalid_observation_is_rejected(spec, error, match):
    with pytest.raises(error, match=match):
        task_with([spec])


def test_repeated_label_is_rejected():
    with pytest.raises(ConfigError, match=r"^task\.observations\[1\]: expected an observation "
                       r"not already in the task \(it repeats task\.observations\[0\]\), "
                       r"found 'dxl\.position_rad'"):
        task_with([{"type": "joint_position", "device": "dxl"},
                   {"type": "device_field", "device": "dxl", "field": "position_rad"}])
