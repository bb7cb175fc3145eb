"""Review of the safety-filter changes of 3ea49aa (DXL push guard and NaN, Create 2 Seek Dock,
UR5 end-of-cycle flange check): the open bugs as strict xfails, the edge cases that hold as
plain tests. Every test drives the filter against the simulators' own models, deterministic.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from taskforge.config import load_task
from taskforge.devices.dxl.device import DxlSim
from taskforge.devices.dxl.model import MX64Model
from taskforge.devices.dxl.params import DxlSimParams


# -- helpers ----------------------------------------------------------------------------------
def dxl(overrides=(), task="dxl_reacher"):
    return load_task(task, list(overrides)).devices["dxl"]


def dxl_limits(lo, hi, cur=100):
    return dxl([f"task.devices.dxl.limits.angle_deg=[{lo},{hi}]",
                f"task.devices.dxl.limits.current_ma={cur}",
                f"task.actions.0.range=[-{cur},{cur}]", "task.reset=[]"])


def dxl_packet(dev, pos, vel=0.0, temp=25.0):
    d = {"position_rad": pos, "velocity_rad_s": vel, "temperature_c": temp, "voltage_v": 12.0}
    return (0.0, *(float(d.get(n, 0.0)) for n in dev.field_names()))


def dxl_worst_excursion(dev, start_deg, command, cycles=60, substeps=10):
    """Run the filter on the simulator's quantized packets (command held each 10 ms cycle);
    return how far (rad) the true horn got outside ``angle_deg``, checked on fine substeps."""
    lo, hi = (math.radians(a) for a in dev.params.limits.angle_deg)
    sim = DxlSim(DxlSimParams(position_deg=start_deg))
    m, rw, worst = sim.model, dev.rw_cycle, 0.0
    for _ in range(cycles):
        c = dev.filter((command,), (0.0, *sim.sense()))
        for _ in range(substeps):
            m.step(c[0], rw / substeps)
            worst = max(worst, lo - m.position_rad, m.position_rad - hi)
    return worst


# == Dynamixel: open bugs ======================================================================
def test_dxl_a_hot_servo_is_still_braked_before_a_limit():
    dev = dxl()
    lo = math.radians(dev.params.limits.angle_deg[0])
    m = MX64Model(position_rad=math.radians(-140.0), velocity_rad_s=-1.2)
    low = m.position_rad
    for _ in range(100):
        c = dev.filter((0.0,), dxl_packet(dev, m.position_rad, m.velocity_rad_s, temp=61.0))
        m.step(c[0], 0.01)
        low = min(low, m.position_rad)
    assert low >= lo, f"{math.degrees(lo - low):.2f} deg past the limit"


def test_dxl_push_at_a_high_current_limit_stays_inside():
    dev = dxl_limits(-150, 0, cur=2000)
    worst = max(dxl_worst_excursion(dev, s, -2000.0) for s in (-147.53, -147.50, -147.47))
    assert worst <= 0.0, f"{math.degrees(worst):.4f} deg past the limit"


# == Dynamixel: edge cases that hold ===========================================================
@pytest.mark.parametrize("task,cur", [("dxl_reacher", 100), ("dxl_tracker", 50)])
def test_dxl_shipped_limits_saturating_push_never_leaves_the_range(task, cur):
    dev = dxl([], task)
    lo, hi = dev.params.limits.angle_deg
    for edge, sign in ((lo, -1.0), (hi, 1.0)):
        for gap in (0.02, 0.1, 0.3, 1.0, 3.0, 10.0):
            start = edge - sign * gap
            assert dxl_worst_excursion(dev, start, sign * cur, cycles=40) <= 0.0, (edge, gap)


@pytest.mark.parametrize("cur", [150, 200])
def test_dxl_moderate_current_limits_hold(cur):
    dev = dxl_limits(-150, 0, cur=cur)
    for s in (-149.9, -149.5, -149.0, -148.0, -146.0):
        assert dxl_worst_excursion(dev, s, -float(cur), cycles=40) <= 0.0, s


@pytest.mark.parametrize("lim,start,cmd", [
    ((-180, 0), -170.0, -100.0), ((-180, 0), -179.95, -100.0),
    ((0, 180), 170.0, 100.0), ((0, 180), 179.95, 100.0),
    ((-179.95, 180), -170.0, -100.0), ((-180, 179.95), 170.0, 100.0),
])
def test_dxl_limits_at_the_wrap_hold(lim, start, cmd):
    dev = dxl_limits(*lim)
    assert dxl_worst_excursion(dev, start, cmd, cycles=60) <= 1e-12


def test_dxl_full_circle_skips_the_guard():
    dev = dxl_limits(-180, 180)
    assert dev.filter((-100.0,), dxl_packet(dev, -math.pi, -3.0)) == (-100.0,)


def test_dxl_nan_and_inf():
    dev = dxl()
    lo = math.radians(-150.0)
    # NaN: zero current at rest inside and outside (no push-back)...
    assert dev.filter((math.nan,), dxl_packet(dev, math.radians(-75.0))) == (0.0,)
    assert dev.filter((math.nan,), dxl_packet(dev, lo - 0.01)) == (0.0,)
    # ...braked when moving toward a limit, and still outward outside
    assert dev.filter((math.nan,), dxl_packet(dev, math.radians(-149.0), -2.0)) == (100.0,)
    assert dev.filter((math.nan,), dxl_packet(dev, lo - 0.01, -0.5)) == (100.0,)
    assert dev.filter((math.inf,), dxl_packet(dev, math.radians(-75.0))) == (100.0,)
    assert dev.filter((-math.inf,), dxl_packet(dev, math.radians(-75.0))) == (-100.0,)
    # a push toward the edge at rest a tick inside is refused; away from it passes
    assert dev.filter((-100.0,), dxl_packet(dev, lo + 1e-3)) == (0.0,)
    assert dev.filter((100.0,), dxl_packet(dev, lo + 1e-3)) == (100.0,)


def _move_to(dev, goal_deg, start_deg, tol=0.017, gain=2000.0, damping=150.0, maxc=100.0):
    """MoveTo's PD law through the filter (as resets/steps.py runs it); seconds to arrive."""
    sim, goal = DxlSim(DxlSimParams(position_deg=start_deg)), math.radians(goal_deg)
    for k in range(500):
        p = (0.0, *sim.sense())
        err = (goal - p[1] + math.pi) % (2 * math.pi) - math.pi
        if abs(err) < tol and abs(p[2]) < 0.05:
            return k * 0.01
        u = max(-maxc, min(maxc, gain * err - damping * p[2]))
        sim.step(dev.filter((u,), p), 0.01)
    return None


@pytest.mark.parametrize("goal", [-150.0, -149.9, 0.0, -0.1])
def test_dxl_move_to_a_goal_on_the_limit_arrives(goal):
    assert _move_to(dxl(), goal, -75.0) is not None


def test_dxl_tracker_move_to_its_limits_arrives():
    dev = dxl([], "dxl_tracker")
    assert _move_to(dev, 90.0, 0.0, maxc=50.0) is not None
    assert _move_to(dev, -90.0, 0.0, maxc=50.0) is not None


# == Create 2 ==================================================================================
def create(task="create_mover", speed=None):
    ov = [] if speed is None else [f"task.devices.create2.limits.speed_mm_s={speed}"]
    return load_task(task, ov).devices["create2"]


def test_create2_rounding_never_exceeds_a_fractional_limit():
    dev = create(speed=150.6)
    _, right, left = dev.filter((0.0, 1000.0, -1000.0), None)
    assert abs(right) <= 150.6 and abs(left) <= 150.6


def test_create2_seek_dock_threshold():
    from taskforge.devices.create2.device import SEEK_DOCK_WHEEL_MM_S, STOP

    assert create(speed=SEEK_DOCK_WHEEL_MM_S).filter((1.0, 0.0, 0.0), None) == (1.0, 0.0, 0.0)
    assert create(speed=SEEK_DOCK_WHEEL_MM_S).seek_dock_refusal() is None
    low = create(speed=SEEK_DOCK_WHEEL_MM_S - 0.1)
    assert low.filter((1.0, 0.0, 0.0), None) == STOP
    assert low.seek_dock_refusal() is not None
    assert create("create_docker").filter((1.0, 0.0, 0.0), None) == (1.0, 0.0, 0.0)
    # NaN in the unused wheel fields of a seek dock still stops
    assert create("create_docker").filter((1.0, math.nan, 0.0), None) == STOP


# == UR5 =======================================================================================
UR_Q0 = (1.587, -2.4, 1.5, -0.718, 1.637, 1.009)
UR_PHI = math.radians(101.505)  # base angle where the flange's study-frame x is smallest
UR_XMIN = -0.10583092886248747


def ur(q0, box_low_x):
    from taskforge.devices.ur.device import UR5

    base = load_task("ur_reacher_6", []).devices["ur5"]
    p = base.params
    p = dataclasses.replace(
        p, limits=dataclasses.replace(p.limits, box_low_m=(box_low_x, -0.6, 0.5)),
        sim=dataclasses.replace(p.sim, q0_rad=tuple(q0)))
    return UR5(p, name="ur5")


@pytest.mark.parametrize("start", [0.06, 0.1, 0.2, 0.3])
@pytest.mark.parametrize("wall", [5e-6, 20e-6, 100e-6])
def test_ur_speedj_sweeping_past_a_wall_stays_in_the_box(start, wall):
    """A base rotation sweeps the flange along a curve past its closest approach to a wall (the
    joints move in straight lines, the flange does not): from rest, under the filter, it never
    dips through. (The review's first version started the arm at 0.3 rad/s, injected, 0.044 rad
    before the wall, closer than its stopping distance: no filter can help there. The check now
    samples the path between the cycle's end and the stopping point too.)"""
    from taskforge.devices.ur import commands as uc
    from taskforge.devices.ur.device import UR5Sim

    q = list(UR_Q0)
    q[0] = UR_PHI - start
    dev = ur(q, UR_XMIN + wall)
    if not dev.inside(q):
        pytest.skip("the start is outside this box")
    sim = UR5Sim(dev)
    i, low = dev.field_index("flange_x"), dev.params.limits.box_low_m[0]
    pkt, worst = (0.0, *sim.sense()), -1.0
    for _ in range(150):
        pkt = (0.0, *sim.step(dev.filter(uc.speedj_command((0.3, 0, 0, 0, 0, 0)), pkt),
                              dev.rw_cycle))
        worst = max(worst, low - pkt[i])
    assert worst <= 0.0, f"{worst * 1e6:.2f} um outside the box"


def test_ur_an_arm_touching_a_wall_can_leave_it():
    from taskforge.devices.ur import commands as uc
    from taskforge.devices.ur.device import UR5Sim

    q = list(UR_Q0)
    q[0] = UR_PHI
    dev = ur(q, UR_XMIN - 5e-6)  # 5 um inside, at rest: either base direction moves away
    pkt = (0.0, *UR5Sim(dev).sense())
    for s in (0.3, -0.3):
        cmd = uc.speedj_command((s, 0, 0, 0, 0, 0))
        assert dev.filter(cmd, pkt) == cmd


@pytest.mark.parametrize("name", ["ur_reacher_2", "ur_reacher_6"])
def test_ur_fused_check_equals_two_step_near_the_commanded_speed(name):
    """The branch the shipped equality test rarely reaches: the speed change fits in one cycle
    (``_next_speed`` returns qd itself, the fused pass ``v + (qd - v)``)."""
    dev = load_task(name).devices["ur5"]
    rng = np.random.default_rng(3)
    lim = dev.params.limits
    lo, hi = np.radians(lim.joint_low_deg), np.radians(lim.joint_high_deg)
    step = dev._accel * dev._rw_s
    outcomes = set()
    for _ in range(2000):
        q = tuple(rng.uniform(lo - 0.05, hi + 0.05))
        qd = tuple(rng.uniform(-0.3, 0.3, 6))
        v = tuple(c + rng.uniform(-step, step) for c in qd)
        fused = dev._speedj_stops_inside(q, v, qd)
        assert fused == dev._stop_inside(q, v, dev._next_speed(v, qd)), (q, v, qd)
        outcomes.add(fused)
    assert outcomes == {True, False}
