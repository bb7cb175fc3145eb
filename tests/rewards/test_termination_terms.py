"""Termination terms: the time limit, device limits (reasons, fatal), an overheating servo."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
from omegaconf import OmegaConf

import taskforge
from taskforge.compose import compose_task
from taskforge.devices.dxl.device import DxlMX64
from taskforge.env import TimedEnv
from taskforge.errors import ConfigError, RunStopped, UnknownNameError
from taskforge.parts import StepState
from taskforge.registry import REGISTRY
from taskforge.runtime.base import LocalBuffer

REACHER = Path(taskforge.__file__).parent / "conf" / "task" / "dxl_reacher.yaml"
BASE = OmegaConf.to_container(OmegaConf.load(REACHER), resolve=True)
FIELDS = DxlMX64.field_names()
TEMP = 1 + FIELDS.index("temperature_c")


def config(terminations=None, *, reset=False, **timing):
    cfg = copy.deepcopy(BASE)
    if terminations is not None:
        cfg["terminations"] = terminations
    if not reset:
        cfg["reset"] = []
    cfg["timing"].update(timing)
    return cfg


def packet(t=0.0, **values):
    return (t, *(float(values.get(name, 0.0)) for name in FIELDS))


def state(task, pkt, step=0):
    buf = LocalBuffer(4)
    buf.append(pkt)
    st = StepState([buf], task.targets, [0.0], [0.0], step=step)
    st.capture()  # the env's once-per-step packet snapshot, which the terms read
    return st


def run_episode(env, action=0.0, limit=10_000):
    """Step until the episode ends; (steps, terminated, truncated, info)."""
    for k in range(1, limit + 1):
        _, _, term, trunc, info = env.step([action])
        if term or trunc:
            return k, term, trunc, info
    raise AssertionError(f"the episode did not end in {limit} steps")


# -- time limit -----------------------------------------------------------------------------
@pytest.mark.parametrize(("timing", "steps", "expected"), [
    pytest.param({}, None, 50, id="timing-2s-at-40ms"),
    pytest.param({"episode": 1.0}, None, 25, id="timing-1s"),
    pytest.param({"episode": 0.1}, None, 2, id="timing-rounds-down"),
    pytest.param({"action_cycle": 0.08}, None, 25, id="timing-80ms"),
    pytest.param({}, 7, 7, id="steps-param"),
    pytest.param({}, 80, 80, id="steps-beyond-timing"),
])
def test_time_limit_truncates(timing, steps, expected):
    spec = {"type": "time_limit"}
    if steps is not None:
        spec["steps"] = steps
    task = compose_task(config([spec], **timing))
    (term,) = task.terminations
    assert term.truncates and not term.fatal
    assert term.steps == expected
    assert term.check(state(task, packet(), step=expected - 1)) is None
    assert term.check(state(task, packet(), step=expected)) == "time limit"
    env = TimedEnv(task)
    try:
        env.reset(seed=0)
        n, term_flag, trunc_flag, info = run_episode(env)
        assert (n, term_flag, trunc_flag, info["reason"]) == (expected, False, True, "time limit")
        # the next episode counts again from zero
        env.reset()
        assert run_episode(env)[0] == expected
    finally:
        env.close()


def test_without_terminations_the_episode_goes_on():
    env = TimedEnv(compose_task(config([])))
    try:
        env.reset(seed=0)
        for _ in range(120):
            _, _, term, trunc, info = env.step([0.0])
            assert not (term or trunc) and "reason" not in info
    finally:
        env.close()


# -- device limit ---------------------------------------------------------------------------
LIMIT_CASES = [
    pytest.param("temperature_c", {"above": 60}, 61.0,
                 "dxl.temperature_c = 61 above the limit 60", id="above"),
    pytest.param("temperature_c", {"above": 60}, 60.0, None, id="at-above-limit"),
    pytest.param("temperature_c", {"above": 60}, 25.0, None, id="below-above-limit"),
    pytest.param("voltage_v", {"below": 11.0}, 10.5,
                 "dxl.voltage_v = 10.5 below the limit 11", id="below"),
    pytest.param("voltage_v", {"below": 11.0}, 11.0, None, id="at-below-limit"),
    pytest.param("position_rad", {"below": -2.5, "above": 0.25}, 0.3,
                 "dxl.position_rad = 0.3 above the limit 0.25", id="band-above"),
    pytest.param("position_rad", {"below": -2.5, "above": 0.25}, -2.75,
                 "dxl.position_rad = -2.75 below the limit -2.5", id="band-below"),
    pytest.param("position_rad", {"below": -2.5, "above": 0.25}, -1.0, None, id="band-inside"),
]


@pytest.mark.parametrize(("field", "limits", "value", "reason"), LIMIT_CASES)
def test_device_limit_reason(field, limits, value, reason):
    task = compose_task(config([{"type": "device_limit", "device": "dxl", "field": field,
                                 **limits}]))
    (term,) = task.terminations
    assert term.truncates and not term.fatal  # a safety stop is a truncation by default
    assert term.check(state(task, packet(0.01, **{field: value}))) == reason


@pytest.mark.parametrize("fatal", [pytest.param(False, id="ends"),
                                   pytest.param(True, id="fatal")])
def test_device_limit_ends_the_episode_from_the_env(fatal):
    task = compose_task(config([{"type": "time_limit"},
                                {"type": "device_limit", "device": "dxl",
                                 "field": "temperature_c", "above": 60, "fatal": fatal}]))
    assert task.terminations[1].fatal is fatal
    env = TimedEnv(task)
    try:
        env.reset(seed=0)
        env.step([0.5])
        env.runtime._sims[0].model.temperature_c = 65.4  # reported as 65 (whole degrees)
        reason = "dxl.temperature_c = 65 above the limit 60"
        if fatal:
            with pytest.raises(RunStopped, match=rf"^{reason}$"):
                env.step([1.0])
        else:
            _, _, term, trunc, info = env.step([1.0])
            assert (term, trunc, info["reason"]) == (False, True, reason)
        # the device is left at its safe command, and the episode is over
        assert env.runtime._commands[0] == DxlMX64.safe_command(task.devices["dxl"]) == (0.0,)
        with pytest.raises(RuntimeError, match=r"call reset\(\) first"):
            env.step([1.0])
        assert env._last["truncated"] is True
    finally:
        env.close()


class HoldingDxl(DxlMX64):
    """An MX-64 whose undriven hold command is not its safe command (test only)."""

    def hold_command(self):
        return (5.0,)


def test_fatal_stop_sends_the_safe_command_not_the_hold(monkeypatch):
    REGISTRY.load_builtins()
    monkeypatch.setattr(REGISTRY, "_parts", {k: dict(v) for k, v in REGISTRY._parts.items()})
    REGISTRY.add("device", "test_holding_dxl", HoldingDxl)
    cfg = config([{"type": "device_limit", "device": "dxl", "field": "temperature_c",
                   "above": 60, "fatal": True}])
    cfg["devices"]["dxl"]["type"] = "test_holding_dxl"
    env = TimedEnv(compose_task(cfg))
    try:
        env.reset(seed=0)
        env.runtime._sims[0].model.temperature_c = 65.5
        with pytest.raises(RunStopped, match=r"^dxl\.temperature_c = 65 above the limit 60$"):
            env.step([1.0])
        assert env.runtime._commands[0] == (0.0,)
    finally:
        env.close()


ERRORS = [
    pytest.param({"type": "device_limit", "device": "dxl", "field": "temperature_c"},
                 ConfigError, r"^task\.terminations\[0\]\.above: expected a limit: 'above' or "
                 r"'below' \(or both\) \(neither is set\)$", id="no-limit"),
    pytest.param({"type": "device_limit", "device": "dxl", "field": "temperature_c",
                  "above": 50, "below": 60}, ConfigError,
                 r"^task\.terminations\[0\]\.above: expected a value above 'below' \(60\), "
                 r"found 50", id="above-not-above-below"),
    pytest.param({"type": "device_limit", "device": "dxl", "field": "temperture_c", "above": 60},
                 UnknownNameError, r"^task\.terminations\[0\]\.field: expected a known field of "
                 r"device 'dxl' .*did you mean 'temperature_c'", id="unknown-field"),
    pytest.param({"type": "device_limit", "device": "servo", "field": "temperature_c",
                  "above": 60}, UnknownNameError,
                 r"^task\.terminations\[0\]\.device: expected a known device of this task",
                 id="unknown-device"),
    pytest.param({"type": "device_limit", "field": "temperature_c", "above": 60}, ConfigError,
                 r"^task\.terminations\[0\]\.device: expected a value .*\(missing\)",
                 id="missing-device"),
    pytest.param({"type": "time_limit", "steps": 0}, ConfigError,
                 r"^task\.terminations\[0\]\.steps: expected a value >= 1", id="zero-steps"),
    pytest.param({"type": "time_limit", "seconds": 3}, UnknownNameError,
                 r"^task\.terminations\[0\]\.seconds: expected a known parameter \(steps, type\)",
                 id="unknown-key"),
]


@pytest.mark.parametrize(("spec", "error", "match"), ERRORS)
def test_invalid_termination_is_rejected(spec, error, match):
    with pytest.raises(error, match=match):
        compose_task(config([spec]))


# -- an overheating simulated servo ---------------------------------------------------------
def hot_env():
    """DXL-Reacher in a 59.5 C room, allowed big currents (stall-level heating)."""
    cfg = config(reset=False, episode=20.0)
    dev = cfg["devices"]["dxl"]
    dev["sim"]["ambient_c"] = 59.5
    dev["sim"]["position_deg"] = 0
    dev["limits"]["current_ma"] = 4000
    dev["limits"]["angle_deg"] = [-180, 180]
    cfg["actions"][0]["range"] = [-4000, 4000]
    env = TimedEnv(compose_task(cfg))
    env.reset(seed=0)
    return env


def record_sim_commands(env, monkeypatch):
    """Wrap the simulator's step: list of (command reaching the model, reported temperature of
    the packet the filter saw)."""
    sim = env.runtime._sims[0]
    buf = env.runtime.buffer(0)
    seen = []
    inner = sim.step

    def step(command, dt):
        seen.append((command[0], buf.latest()[TEMP]))
        return inner(command, dt)

    monkeypatch.setattr(sim, "step", step)
    return seen


def test_hot_servo_ends_the_episode_and_the_filter_zeros_the_current(monkeypatch):
    env = hot_env()
    try:
        seen = record_sim_commands(env, monkeypatch)
        env.step([1.0])
        assert seen and all(c == 4000.0 for c, _ in seen)
        env.runtime._sims[0].model.temperature_c = 62.2
        _, _, term, trunc, info = env.step([1.0])
        assert (term, trunc) == (False, True)
        assert info["reason"] == "dxl.temperature_c = 62 above the limit 60"
        # from the first packet that reports the heat on, the model gets no current
        hot = [(c, temp) for c, temp in seen if temp > 60]
        assert len(hot) == 3 and all(c == 0.0 for c, _ in hot)
        assert env.runtime._sims[0].model.current_ma == 0.0
    finally:
        env.close()


def test_driving_the_servo_hot_ends_the_episode_on_temperature(monkeypatch):
    env = hot_env()
    try:
        seen = record_sim_commands(env, monkeypatch)
        info, steps = {}, 0
        for k in range(500):
            # alternate the direction every 0.2 s: stall-like currents, the horn stays near 0
            _, _, term, trunc, info = env.step([1.0 if (k // 5) % 2 else -1.0])
            steps = k + 1
            if term or trunc:
                break
        assert info.get("reason") == "dxl.temperature_c = 61 above the limit 60", \
            f"ended after {steps} steps with {info.get('reason')!r}"
        assert all(c == 0.0 for c, temp in seen if temp > 60)
    finally:
        env.close()
