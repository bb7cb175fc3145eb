"""The MX-64 safety filter (``DxlMX64.filter``), unit by unit and on every simulated substep."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
from omegaconf import OmegaConf

import taskforge
from taskforge.compose import compose_task
from taskforge.devices.dxl.device import DxlMX64
from taskforge.env import TimedEnv
from taskforge.runtime.sim import SimRuntime

REACHER = Path(taskforge.__file__).parent / "conf" / "task" / "dxl_reacher.yaml"
BASE = OmegaConf.to_container(OmegaConf.load(REACHER), resolve=True)
FIELDS = DxlMX64.field_names()
NAN = float("nan")
INF = float("inf")


def device(**limits):
    """The dxl_mx64 of DXL-Reacher (current 100 mA, angle [-150, 0] deg, 60 C, push 50 mA)."""
    cfg = copy.deepcopy(BASE)
    cfg["devices"]["dxl"]["limits"].update(limits)
    imax = cfg["devices"]["dxl"]["limits"]["current_ma"]
    cfg["actions"][0]["range"] = [-imax, imax]
    return compose_task(cfg).devices["dxl"]


def packet(pos_deg=-75.0, temp=25.0, t=0.0):
    values = {"position_rad": math.radians(pos_deg), "temperature_c": temp, "voltage_v": 12.0}
    return (t, *(float(values.get(name, 0.0)) for name in FIELDS))


# -- the filter -----------------------------------------------------------------------------
@pytest.mark.parametrize(("command", "expected"), [
    pytest.param(42.0, 42.0, id="inside"),
    pytest.param(100.0, 100.0, id="at-limit"),
    pytest.param(100.5, 100.0, id="just-above"),
    pytest.param(5000.0, 100.0, id="far-above"),
    pytest.param(-5000.0, -100.0, id="far-below"),
    pytest.param(-100.0, -100.0, id="at-negative-limit"),
    pytest.param(0.0, 0.0, id="zero"),
    pytest.param(INF, 100.0, id="inf"),
    pytest.param(-INF, -100.0, id="-inf"),
])
@pytest.mark.parametrize("with_packet", [pytest.param(False, id="no-packet"),
                                         pytest.param(True, id="packet")])
def test_current_is_clamped(command, expected, with_packet):
    dev = device()
    assert dev.filter((command,), packet() if with_packet else None) == (expected,)


@pytest.mark.parametrize("limit", [30.0, 250.0, 1000.0])
def test_clamp_follows_the_task_limit(limit):
    dev = device(current_ma=limit)
    assert dev.filter((1e6,), packet()) == (limit,)
    assert dev.filter((-1e6,), packet()) == (-limit,)
    assert dev.command_limit("goal_current_ma") == (-limit, limit)


@pytest.mark.parametrize("with_packet", [False, True], ids=["no-packet", "packet"])
def test_nan_becomes_zero(with_packet):
    out = device().filter((NAN,), packet() if with_packet else None)
    assert out == (0.0,)


@pytest.mark.parametrize(("temp", "command"), [
    pytest.param(61.0, 80.0, id="61C"),
    pytest.param(75.0, -100.0, id="75C-negative"),
    pytest.param(100.0, 5000.0, id="100C-huge"),
])
def test_zero_current_above_the_temperature_limit(temp, command):
    assert device().filter((command,), packet(temp=temp)) == (0.0,)


def test_zero_current_above_the_temperature_limit_even_outside_the_range():
    # no push-back either: a hot servo gets no current at all
    assert device().filter((80.0,), packet(pos_deg=-170, temp=70.0)) == (0.0,)


@pytest.mark.parametrize("temp", [25.0, 59.0])
def test_current_passes_below_the_temperature_limit(temp):
    assert device().filter((80.0,), packet(temp=temp)) == (80.0,)


def test_current_passes_at_exactly_the_temperature_limit():
    assert device().filter((80.0,), packet(temp=60.0)) == (80.0,)


@pytest.mark.parametrize(("temp_limit", "temp", "expected"), [
    pytest.param(45.0, 46.0, 0.0, id="lower-limit-cuts"),
    pytest.param(75.0, 70.0, 80.0, id="higher-limit-passes"),
])
def test_temperature_limit_follows_the_task(temp_limit, temp, expected):
    assert device(temperature_c=temp_limit).filter((80.0,), packet(temp=temp)) == (expected,)


PUSH_CASES = [
    # below the range (-150 deg): push up with +50 unless already pushing up harder
    pytest.param(-151.0, -80.0, 50.0, id="below-outward-replaced"),
    pytest.param(-151.0, 0.0, 50.0, id="below-zero-replaced"),
    pytest.param(-151.0, 20.0, 50.0, id="below-weak-inward-raised"),
    pytest.param(-151.0, 80.0, 80.0, id="below-strong-inward-kept"),
    pytest.param(-151.0, 500.0, 100.0, id="below-inward-clamped"),
    pytest.param(-179.0, NAN, 0.0, id="below-nan-zero"),
    # above the range (0 deg): push down with -50 unless already pushing down harder
    pytest.param(1.0, 80.0, -50.0, id="above-outward-replaced"),
    pytest.param(1.0, 0.0, -50.0, id="above-zero-replaced"),
    pytest.param(1.0, -20.0, -50.0, id="above-weak-inward-raised"),
    pytest.param(1.0, -80.0, -80.0, id="above-strong-inward-kept"),
    pytest.param(30.0, -500.0, -100.0, id="above-inward-clamped"),
    # on the edges: an outward push is refused (it would carry the horn past the limit before
    # the next packet; found by bench/envelope.py), an inward one kept
    pytest.param(-150.0, -80.0, 0.0, id="on-low-edge"),
    pytest.param(0.0, 80.0, 0.0, id="on-high-edge"),
    pytest.param(-150.0, 80.0, 80.0, id="on-low-edge-inward"),
    pytest.param(0.0, -80.0, -80.0, id="on-high-edge-inward"),
    # inside: untouched
    pytest.param(-75.0, -80.0, -80.0, id="inside"),
]


@pytest.mark.parametrize(("pos", "command", "expected"), PUSH_CASES)
def test_push_back_outside_the_angle_range(pos, command, expected):
    assert device().filter((command,), packet(pos_deg=pos)) == (expected,)


def test_push_back_is_capped_by_the_current_limit():
    dev = device(current_ma=30, push_back_ma=50)
    assert dev.filter((-80.0,), packet(pos_deg=-160)) == (30.0,)
    assert dev.filter((80.0,), packet(pos_deg=10)) == (-30.0,)


def test_zero_push_back_only_stops_outward_commands():
    dev = device(push_back_ma=0)
    assert dev.filter((-80.0,), packet(pos_deg=-160)) == (0.0,)
    assert dev.filter((40.0,), packet(pos_deg=-160)) == (40.0,)


def test_position_limits_are_the_angle_range():
    assert device().field_limit("position_rad") == pytest.approx(
        (math.radians(-150), math.radians(0)))


# -- on every substep of the simulated clock ------------------------------------------------
def sim_runtime(**sim):
    cfg = copy.deepcopy(BASE)
    cfg["devices"]["dxl"]["sim"].update(sim)
    task = compose_task(cfg)
    rt = SimRuntime(list(task.devices.values()), task.timing.action_cycle, seed=0)
    rt.start()
    return rt


def record(rt, monkeypatch):
    """(command reaching the model, newest packet's position) for every simulator step."""
    sim, buf, seen = rt._sims[0], rt.buffer(0), []
    inner = sim.step

    def step(command, dt):
        seen.append((command[0], buf.latest()[1]))
        return inner(command, dt)

    monkeypatch.setattr(sim, "step", step)
    return seen


@pytest.mark.parametrize("how", ["wait_cycle", "advance"])
def test_a_big_command_never_reaches_the_model(how, monkeypatch):
    rt = sim_runtime()
    seen = record(rt, monkeypatch)
    rt.send(0, (5000.0,))
    for _ in range(3):
        rt.wait_cycle() if how == "wait_cycle" else rt.advance(0.04)
    assert len(seen) == 12  # 4 read-write cycles per 40 ms action cycle
    assert {c for c, _ in seen} == {100.0}
    assert rt._commands[0] == (5000.0,)  # the runtime keeps the command; only the filter clamps


def test_nan_command_never_reaches_the_model(monkeypatch):
    rt = sim_runtime()
    seen = record(rt, monkeypatch)
    rt.send(0, (NAN,))
    rt.wait_cycle()
    assert [c for c, _ in seen] == [0.0] * 4


def test_braking_starts_before_the_limit_every_substep(monkeypatch):
    """Driven outward at full current toward -150 deg, the filter stops pushing (zero current)
    once one more cycle's push could not be braked in time, and brakes with the full current
    from the substep at which the horn could no longer stop before the limit."""
    rt = sim_runtime(position_deg=-120)
    seen = record(rt, monkeypatch)
    rt.send(0, (-100.0,))
    lo = math.radians(-150)
    for _ in range(50):
        rt.wait_cycle()
    first = next(k for k, (c, _) in enumerate(seen) if c != -100.0)
    assert seen[first][0] in (0.0, 100.0)  # the push refused, or braking at once
    assert seen[first][1] > lo  # inside the range
    braking = [pos for c, pos in seen[first:] if c == 100.0]
    assert braking and braking[0] > lo  # full braking began inside the range
    assert min(pos for _, pos in seen) > lo - math.radians(2)


@pytest.mark.parametrize("action", [-1.0, 1.0], ids=["down", "up"])
def test_saturating_actions_never_leave_the_range_nor_wrap(action):
    env = TimedEnv(compose_task(copy.deepcopy(BASE)))
    try:
        env.reset(seed=0)
        positions = []
        for _ in range(300):
            obs, _, term, trunc, _ = env.step([action])
            positions.append(obs[0])
            if term or trunc:
                env.reset()
        assert min(positions) > math.radians(-152)
        assert max(positions) < math.radians(2)
    finally:
        env.close()


def test_env_actions_are_filtered_every_substep(monkeypatch):
    env = TimedEnv(compose_task(copy.deepcopy(BASE)))
    try:
        env.reset(seed=0)
        seen = record(env.runtime, monkeypatch)
        env.runtime._sims[0].model.temperature_c = 62.0
        env.step([1.0])
        # the first substep saw the packet from before the heat; the others see 61-62 C
        assert [c for c, _ in seen] == [100.0, 0.0, 0.0, 0.0]
    finally:
        env.close()
