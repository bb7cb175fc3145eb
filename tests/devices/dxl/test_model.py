"""Tests of the MX-64AT current-control physics model."""

from __future__ import annotations

import dataclasses
import itertools
import math
import random

import pytest

from taskforge.devices.dxl.model import MX64Model, MX64Params

P = MX64Params()
W_NL = P.no_load_speed_rad_s
KT = P.torque_constant_nm_per_a
# Currents (mA) that just fit inside / just exceed the static (breakaway) friction.
BREAKAWAY_MA = P.static_friction_nm / KT * 1000.0
KP_MA_PER_RAD = 161.1444  # the study's reset gain


def run(model: MX64Model, current_ma: float, seconds: float, dt: float = 0.01) -> None:
    for _ in range(round(seconds / dt)):
        model.step(current_ma, dt)


def state(model: MX64Model) -> tuple[float, ...]:
    return (
        model.position_rad,
        model.velocity_rad_s,
        model.current_ma,
        model.temperature_c,
        model.load,
    )


# --------------------------------------------------------------------------------------------
# Independent brute-force reference: explicit Euler with a tiny step, same equations.


def brute_force(goal_ma: float, w: float, seconds: float, h: float = 1e-5) -> tuple[float, float]:
    kt, ke = P.torque_constant_nm_per_a, P.back_emf_v_s_per_rad
    r, v = P.winding_resistance_ohm, P.supply_voltage_v
    b, tc, ts = P.viscous_friction_nm_s_per_rad, P.coulomb_friction_nm, P.static_friction_nm
    ig = max(-P.current_limit_ma, min(P.current_limit_ma, goal_ma)) * 1e-3
    x = 0.0
    for _ in range(round(seconds / h)):
        if ig > 0:
            i = min(ig, (v - ke * w) / r)
        elif ig < 0:
            i = max(ig, (-v - ke * w) / r)
        else:
            i = 0.0
        tm = kt * i
        if w == 0.0:
            if abs(tm) <= ts:
                continue
            s = math.copysign(1.0, tm)
        else:
            s = math.copysign(1.0, w)
        w_new = w + h * (tm - b * w - s * tc) / P.inertia_kg_m2
        if w != 0.0 and w_new * w < 0.0:
            x += 0.5 * w * h
            w = 0.0
            continue
        x += 0.5 * (w + w_new) * h
        w = w_new
    return x, w


@pytest.mark.parametrize(
    ("goal_ma", "w0", "seconds"),
    [
        pytest.param(4603.5, 0.0, 0.3, id="limit-from-rest-voltage-bound"),
        pytest.param(-4603.5, 6.0, 0.3, id="full-reverse-brake"),
        pytest.param(1000.0, 3.0, 0.2, id="current-to-voltage-regime"),
        pytest.param(0.0, 5.0, 1.0, id="coast-to-stop"),
        pytest.param(20.0, -2.0, 0.8, id="stop-then-stick"),
        pytest.param(35.0, -2.0, 0.8, id="stop-then-reverse"),
        pytest.param(100.0, 0.0, 1.0, id="breakaway-100mA"),
        pytest.param(-60.0, 1.5, 0.7, id="reverse-60mA"),
        # 4100 mA = V / R: the regime switch speed is exactly 0
        pytest.param(4100.0, 0.0, 0.1, id="stall-current-from-rest"),
        pytest.param(4100.0, -2.3, 0.04, id="stall-current-through-zero"),
    ],
)
def test_matches_brute_force_integration(goal_ma: float, w0: float, seconds: float) -> None:
    model = MX64Model(velocity_rad_s=w0)
    model.step(goal_ma, seconds)  # one exact step over the whole span
    x_ref, w_ref = brute_force(goal_ma, w0, seconds)
    assert model.position_rad == pytest.approx(x_ref, abs=5e-4)
    assert model.velocity_rad_s == pytest.approx(w_ref, abs=5e-4)
    if w_ref == 0.0:
        assert model.velocity_rad_s == 0.0


# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "goal_ma",
    [
        pytest.param(50.0, id="ccw-50mA"),
        pytest.param(-50.0, id="cw-50mA"),
        pytest.param(100.0, id="ccw-100mA"),
        pytest.param(-100.0, id="cw-100mA"),
        pytest.param(1000.0, id="ccw-1A"),
        pytest.param(-4603.5, id="cw-limit"),
    ],
)
def test_constant_current_accelerates_and_saturates(goal_ma: float) -> None:
    sign = math.copysign(1.0, goal_ma)
    model = MX64Model()
    speeds = []
    for _ in range(500):  # 5 s
        model.step(goal_ma, 0.01)
        speeds.append(model.velocity_rad_s * sign)
    assert speeds[0] > 0.0
    assert all(b >= a - 1e-12 for a, b in itertools.pairwise(speeds))  # monotone
    assert model.position_rad * sign > 0.0
    assert max(speeds) <= W_NL * (1.0 + 1e-9)
    assert speeds[-1] == pytest.approx(speeds[-50], rel=1e-3)  # settled
    if abs(goal_ma) >= 100.0:
        assert speeds[-1] > 0.98 * W_NL  # saturates at (just below) the no-load speed
        assert model.current_ma * sign <= abs(goal_ma) + 1e-9
    else:
        assert 0.5 < speeds[-1] < W_NL  # 50 mA still moves, clearly slower


def test_100ma_covers_the_reacher_range_in_about_a_second() -> None:
    # DXL-Reacher: the horn starts at the centre of [-150, 0] deg; the farthest target is 75 deg.
    model = MX64Model(position_rad=math.radians(-75.0))
    t = 0.0
    while model.position_rad < 0.0:
        model.step(100.0, 0.01)
        t += 0.01
    assert t < 1.5


@pytest.mark.parametrize(
    ("w0", "disable"),
    [
        pytest.param(5.0, False, id="ccw-spin-zero-current"),
        pytest.param(-6.5, False, id="cw-spin-zero-current"),
        pytest.param(0.3, False, id="slow-spin-zero-current"),
        pytest.param(5.0, True, id="ccw-spin-torque-off"),
    ],
)
def test_zero_current_stops_exactly_and_stays(w0: float, disable: bool) -> None:
    model = MX64Model(velocity_rad_s=w0)
    model.torque_enabled = not disable
    goal = 80.0 if disable else 0.0  # a goal is ignored with torque off
    t = 0.0
    while model.velocity_rad_s != 0.0:
        model.step(goal, 0.01)
        # decelerates monotonically, never reverses
        assert model.velocity_rad_s * w0 >= 0.0
        t += 0.01
        assert t < 2.0
    stopped_at = model.position_rad
    assert stopped_at * w0 > 0.0
    for _ in range(300):
        model.step(goal, 0.01)
        assert model.velocity_rad_s == 0.0
        assert model.position_rad == stopped_at


@pytest.mark.parametrize(
    "goal_ma",
    [
        pytest.param(5.0, id="5mA"),
        pytest.param(-15.0, id="minus-15mA"),
        pytest.param(0.9 * BREAKAWAY_MA, id="90pct-breakaway"),
        pytest.param(-0.99 * BREAKAWAY_MA, id="minus-99pct-breakaway"),
    ],
)
def test_current_below_friction_does_not_move_from_rest(goal_ma: float) -> None:
    model = MX64Model(position_rad=-0.5)
    for _ in range(300):
        model.step(goal_ma, 0.01)
        assert model.velocity_rad_s == 0.0
        assert model.position_rad == -0.5
    assert model.current_ma == pytest.approx(goal_ma)  # the current flows; friction holds


def test_current_above_breakaway_moves_from_rest() -> None:
    model = MX64Model()
    run(model, 1.05 * BREAKAWAY_MA, 0.5)
    assert model.velocity_rad_s > 0.0
    assert model.position_rad > 0.0


def test_torque_disabled_gives_zero_current_and_coasts() -> None:
    off = MX64Model(velocity_rad_s=3.0)
    off.torque_enabled = False
    zero = MX64Model(velocity_rad_s=3.0)
    for _ in range(50):
        off.step(100.0, 0.01)
        zero.step(0.0, 0.01)
        assert off.current_ma == 0.0
        assert off.load == 0.0
    assert state(off) == state(zero)
    # from rest it does not move however large the goal
    rest = MX64Model()
    rest.torque_enabled = False
    run(rest, 4000.0, 1.0)
    assert (rest.position_rad, rest.velocity_rad_s, rest.current_ma) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    "goal_ma",
    [pytest.param(1e4, id="ccw-10A"), pytest.param(-1e5, id="cw-100A")],
)
def test_current_clamped_at_the_limit(goal_ma: float) -> None:
    sign = math.copysign(1.0, goal_ma)
    limit = P.current_limit_ma
    # A goal beyond the limit behaves exactly like the limit.
    beyond, at = MX64Model(), MX64Model()
    for _ in range(100):
        beyond.step(goal_ma, 0.01)
        at.step(sign * limit, 0.01)
        assert abs(beyond.current_ma) <= limit
    assert state(beyond) == state(at)
    # At a higher supply voltage the hardware limit, not the supply, binds at stall.
    high_v = MX64Model()
    high_v.voltage_v = 14.8
    high_v.step(goal_ma, 1e-6)
    assert high_v.current_ma == sign * limit
    # At 12 V the supply binds first: the stall current is V / R = 4.1 A (e-Manual) ...
    at_12v = MX64Model()
    at_12v.step(goal_ma, 1e-6)
    assert at_12v.current_ma == pytest.approx(sign * 4100.0, rel=1e-3)
    assert at_12v.load == pytest.approx(sign * 1.0, rel=1e-3)  # the stall torque
    # ... and, once moving, the back-EMF: i = (V - Ke w) / R.
    at_12v.step(goal_ma, 0.02)
    w = at_12v.velocity_rad_s
    expected = (sign * P.supply_voltage_v - P.back_emf_v_s_per_rad * w) / P.winding_resistance_ohm
    assert at_12v.current_ma == pytest.approx(1000.0 * expected)
    assert abs(at_12v.current_ma) < 4100.0


def test_temperature_rises_under_large_current_and_cools_toward_ambient() -> None:
    model = MX64Model()
    assert model.temperature_c == P.ambient_c
    # Reversing the full current every cycle keeps the current large (the shaft never
    # reaches the speed where back-EMF would cut it).
    temps = []
    for k in range(3000):  # 30 s
        model.step(4603.5 if k % 2 else -4603.5, 0.01)
        temps.append(model.temperature_c)
        assert abs(model.current_ma) > 1000.0
    assert all(b > a for a, b in itertools.pairwise(temps))
    # Tens of watts of copper loss: tens of degrees in 30 s (reaches the 60 C safety limit).
    assert 20.0 < model.temperature_c - P.ambient_c < 80.0
    hot = model.temperature_c
    # Cooling at rest with zero current: first order toward ambient.
    model.velocity_rad_s = 0.0
    tau = P.thermal_time_constant_s
    run(model, 0.0, tau, dt=0.05)
    assert model.temperature_c == pytest.approx(
        P.ambient_c + (hot - P.ambient_c) * math.exp(-1.0), abs=1e-6
    )
    run(model, 0.0, 10 * tau, dt=0.05)
    assert P.ambient_c < model.temperature_c < P.ambient_c + 0.01


@pytest.mark.parametrize(
    ("goal_ma", "seconds"),
    [
        pytest.param(2000.0, 1.0, id="2A-to-voltage-limit"),
        pytest.param(-300.0, 2.0, id="300mA-cw"),
        pytest.param(1.5 * BREAKAWAY_MA, 3.0, id="just-above-breakaway"),
    ],
)
def test_heat_equals_electrical_energy_minus_kinetic_energy(goal_ma: float, seconds: float) -> None:
    """Energy balance while motoring from rest: what the supply delivers, V_motor i =
    (R i + Ke w) i, ends up as heat or kinetic energy. The reference is a fine quadrature of
    the model's own current and speed; the heat is read back from the temperature."""
    model = MX64Model()
    run(model, goal_ma, seconds, dt=0.01)
    fine = MX64Model()
    h = 1e-4
    supplied = 0.0
    for _ in range(round(seconds / h)):
        i0, w0 = fine.current_ma * 1e-3, fine.velocity_rad_s
        fine.step(goal_ma, h)
        i1, w1 = fine.current_ma * 1e-3, fine.velocity_rad_s
        p0 = (P.winding_resistance_ohm * i0 + P.back_emf_v_s_per_rad * w0) * i0
        p1 = (P.winding_resistance_ohm * i1 + P.back_emf_v_s_per_rad * w1) * i1
        supplied += 0.5 * (p0 + p1) * h
    heat = supplied - 0.5 * P.inertia_kg_m2 * model.velocity_rad_s**2
    # Short run (t << tau): the rise is heat / heat capacity, heat capacity = tau / Rth.
    rise = model.temperature_c - P.ambient_c
    capacity = P.thermal_time_constant_s / P.thermal_resistance_c_per_w
    assert heat > 0.0
    assert rise * capacity == pytest.approx(heat, rel=1e-2)


def test_small_currents_barely_heat() -> None:
    model = MX64Model()
    for k in range(6000):  # 60 s of +-100 mA bang-bang
        model.step(100.0 if (k // 25) % 2 else -100.0, 0.01)
    assert P.ambient_c < model.temperature_c < P.ambient_c + 2.0


def test_start_temperature_override() -> None:
    assert MX64Model(temperature_c=55.0).temperature_c == 55.0


EDGE_GOALS_MA = [100.0, -100.0, BREAKAWAY_MA, -BREAKAWAY_MA, 4100.0, -4100.0, 4603.5, 0.0, 1e5]


def _random_goals(seed: int, n: int, amplitude: float | None) -> list[float]:
    """Uniform in +-amplitude; None: a mix of edge values (thresholds, limits) and 1 mA..5 A."""
    rng = random.Random(seed)
    if amplitude is None:
        return [
            rng.choice(EDGE_GOALS_MA) if rng.random() < 0.5 else rng.uniform(-5000.0, 5000.0)
            for _ in range(n)
        ]
    return [rng.uniform(-amplitude, amplitude) for _ in range(n)]


@pytest.mark.parametrize(
    ("amplitude", "coarse_dt", "splits"),
    [
        pytest.param(100.0, 0.01, 10, id="100mA-10x1ms-vs-10ms"),
        pytest.param(50.0, 0.01, 10, id="50mA-10x1ms-vs-10ms"),
        pytest.param(4603.5, 0.01, 10, id="limit-10x1ms-vs-10ms"),
        pytest.param(100.0, 0.05, 50, id="100mA-50x1ms-vs-50ms"),
        pytest.param(4603.5, 0.05, 50, id="limit-50x1ms-vs-50ms"),
        pytest.param(30.0, 0.04, 4, id="stiction-4x10ms-vs-40ms"),
        pytest.param(None, 0.01, 10, id="edge-currents-10x1ms-vs-10ms"),
        pytest.param(None, 0.05, 7, id="edge-currents-7-vs-1x50ms"),
    ],
)
def test_results_independent_of_dt_split(
    amplitude: float | None, coarse_dt: float, splits: int
) -> None:
    coarse = MX64Model(position_rad=-1.0)
    fine = MX64Model(position_rad=-1.0)
    for goal in _random_goals(7, 200, amplitude):
        coarse.step(goal, coarse_dt)
        for _ in range(splits):
            fine.step(goal, coarse_dt / splits)
        assert math.isfinite(coarse.position_rad)
        assert abs(coarse.velocity_rad_s) <= W_NL * (1.0 + 1e-9)
        assert coarse.position_rad == pytest.approx(fine.position_rad, abs=1e-6)
        assert coarse.velocity_rad_s == pytest.approx(fine.velocity_rad_s, abs=1e-6)
        assert coarse.current_ma == pytest.approx(fine.current_ma, abs=1e-3)
    assert coarse.temperature_c == pytest.approx(fine.temperature_c, abs=1e-3)


@pytest.mark.parametrize(
    ("start", "target", "substeps"),
    [
        pytest.param(0.0, -1.3, 1, id="0-to-minus1.3-1x10ms"),
        pytest.param(0.0, -1.3, 10, id="0-to-minus1.3-10x1ms"),
        pytest.param(0.0, -1.3, 4, id="0-to-minus1.3-4x2.5ms"),
        pytest.param(-2.618, -1.309, 1, id="range-end-to-centre"),
    ],
)
def test_p_controller_reaches_target(start: float, target: float, substeps: int) -> None:
    """The study's reset: P control at 161 mA/rad, clipped to +-100 mA, 10 ms cycles, done
    at the first cycle with |error| < 0.017 rad, at most 5 s."""
    model = MX64Model(position_rad=start)
    elapsed = 0.0
    while abs(target - model.position_rad) >= 0.017:
        assert elapsed < 5.0, f"not within tolerance after 5 s: {model.position_rad}"
        goal = max(-100.0, min(100.0, KP_MA_PER_RAD * (target - model.position_rad)))
        for _ in range(substeps):
            model.step(goal, 0.01 / substeps)
        elapsed += 0.01
    assert elapsed < 2.0  # in practice well under a second
    # Left running, P control comes to rest inside the stiction band of the gain.
    for _ in range(500):
        goal = max(-100.0, min(100.0, KP_MA_PER_RAD * (target - model.position_rad)))
        model.step(goal, 0.01)
    assert model.velocity_rad_s == 0.0
    band = P.static_friction_nm / (KT * KP_MA_PER_RAD * 1e-3)
    assert abs(target - model.position_rad) <= band


@pytest.mark.parametrize(
    "amplitude",
    [pytest.param(100.0, id="100mA"), pytest.param(4603.5, id="limit")],
)
def test_deterministic_and_copy_is_independent(amplitude: float) -> None:
    goals = _random_goals(3, 400, amplitude)
    a, b = MX64Model(), MX64Model()
    for g in goals[:200]:
        a.step(g, 0.01)
        b.step(g, 0.01)
    assert state(a) == state(b)
    c = a.copy()
    assert state(c) == state(a) and c.params is a.params
    for g in goals[200:]:
        a.step(g, 0.01)
        c.step(g, 0.01)
    assert state(c) == state(a)
    c.step(100.0, 0.01)
    assert state(c) != state(a)  # independent objects


def test_load_and_current_signs() -> None:
    model = MX64Model()
    model.step(-100.0, 0.01)
    assert model.current_ma == pytest.approx(-100.0)
    assert model.load == pytest.approx(-0.1 * KT / P.stall_torque_nm)
    assert model.velocity_rad_s < 0.0 and model.position_rad < 0.0


@pytest.mark.parametrize(
    "changes",
    [
        pytest.param({"inertia_kg_m2": 0.0}, id="zero-inertia"),
        pytest.param({"viscous_friction_nm_s_per_rad": -1.0}, id="negative-viscous"),
        pytest.param({"static_friction_nm": 0.01}, id="static-below-coulomb"),
    ],
)
def test_params_validated(changes: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        dataclasses.replace(P, **changes)


def test_zero_dt_is_a_no_op_and_negative_dt_rejected() -> None:
    model = MX64Model(velocity_rad_s=1.0)
    before = state(model)
    model.step(100.0, 0.0)
    assert state(model) == before
    with pytest.raises(ValueError):
        model.step(100.0, -0.01)


def test_the_sim_params_import_registers_nothing():
    """A plugin builds on DxlSimParams without registering dxl_mx64 (a fresh interpreter)."""
    import subprocess
    import sys

    code = ("import taskforge.devices.dxl.params, sys; "
            "sys.exit('taskforge.devices.dxl.device' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0
