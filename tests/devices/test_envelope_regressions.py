"""Envelope violations ``bench/envelope.py`` found, pinned down at the safety filters.

Each test drives one device of a shipped task on the simulated clock (the filter applied on
every read-write cycle, as in a run) and checks the limit the task file declares. The two
strict xfails are open bugs: they fail today and will pass (and so fail as XPASS) once the
filter is fixed, when the marker must go.
"""

from __future__ import annotations

import math

import pytest

from taskforge.config import load_task
from taskforge.devices.dxl.device import DxlMX64
from taskforge.runtime.sim import SimRuntime

DXL_TICK_DEG = 360.0 / 4095  # one Present Position tick


def runtime(task_name: str, overrides: list[str] | None = None):
    task = load_task(task_name, overrides or [])
    (dev,) = task.devices.values()
    rt = SimRuntime([dev], task.timing.action_cycle, seed=0)
    rt.start()
    return dev, rt


def packets_while(rt: SimRuntime, command: tuple, seconds: float) -> list[tuple]:
    """Every packet of ``seconds`` of ``command`` (re-sent each read-write cycle)."""
    buf, out = rt.buffer(0), []
    rw = rt.devices[0].rw_cycle
    for _ in range(round(seconds / rw)):
        rt.send(0, command)
        rt.advance(rw)
        out.append(buf.latest())
    return out


# -- Dynamixel: a push toward a limit from just inside it -----------------------------------
DXL_OVERSHOOT = (
    "DxlMX64._guard_angle brakes on v^2/(2a) + one cycle of travel at the present speed, but "
    "passes a command pushing toward a limit whatever it does over the coming cycle (a horn at "
    "rest on the edge is accelerated past it), and ignores the half-tick reading error: the "
    "horn ends up to 0.13 deg past angle_deg under saturating actions (bench/envelope.py)")


@pytest.mark.parametrize("start_deg", [-149.9, -149.95, -150.0 + DXL_TICK_DEG / 2],
                         ids=["0.1-deg", "0.05-deg", "half-tick"])
def test_dxl_full_current_toward_the_low_limit_from_just_inside_stays_inside(start_deg):
    dev, rt = runtime("dxl_reacher", [f"task.devices.dxl.sim.position_deg={start_deg}"])
    lo = math.radians(dev.params.limits.angle_deg[0])
    pos = [p[dev.field_index("position_rad")] for p in packets_while(rt, (-100.0,), 0.5)]
    assert min(pos) >= lo, f"{math.degrees(lo - min(pos)):.4f} deg past the limit"


def test_dxl_filter_refuses_an_outward_push_at_rest_on_the_edge():
    (dev,) = load_task("dxl_reacher", []).devices.values()
    names = DxlMX64.field_names()
    on_edge = {"position_rad": math.radians(dev.params.limits.angle_deg[0]),
               "temperature_c": 25.0, "voltage_v": 12.0}
    pkt = (0.0, *(float(on_edge.get(n, 0.0)) for n in names))
    assert dev.filter((-80.0,), pkt)[0] >= 0.0  # one more cycle of -80 mA leaves the range


DXL_NAN_COASTS = (
    "DxlMX64.filter returns zero current for a NaN command before the angle guard runs, so a "
    "horn moving toward a limit coasts into it unbraked: 0.75 deg past angle_deg under raw "
    "commands (bench/envelope.py overdrive), 3 deg from 1 rad/s")


def test_dxl_a_nan_command_near_a_limit_still_brakes():
    dev, rt = runtime("dxl_reacher", ["task.devices.dxl.sim.position_deg=-140"])
    lo = math.radians(dev.params.limits.angle_deg[0])
    i = dev.field_index("position_rad")
    moving = packets_while(rt, (-100.0,), 0.12)  # toward -150 deg at full current...
    assert moving[-1][i] > math.radians(-145.0) and moving[-1][i + 1] < -1.0
    pos = [p[i] for p in packets_while(rt, (math.nan,), 1.0)]  # ...then NaN commands
    assert min(pos) >= lo, f"{math.degrees(lo - min(pos)):.4f} deg past the limit"


def test_dxl_a_push_away_from_the_edge_passes():
    """The guard near a limit never blocks the way back in."""
    dev, rt = runtime("dxl_reacher", ["task.devices.dxl.sim.position_deg=-149.95"])
    pos = [p[dev.field_index("position_rad")] for p in packets_while(rt, (60.0,), 0.2)]
    assert pos[-1] > math.radians(-149.0)


# -- Create 2: Seek Dock drives the wheels past the task's speed limit ----------------------
SEEK_DOCK_SPEED = (
    "Create2.filter passes SEEK_DOCK whatever limits.speed_mm_s says; the robot's own "
    "routine then spins its wheels at 168 mm/s (the arena's seek_spin_mm_s), past "
    "Create-Mover's 150 mm/s (any agent that sends env.command(mode=1) can do it)")


def test_create_mover_seek_dock_keeps_the_wheels_within_the_speed_limit():
    dev, rt = runtime("create_mover")
    vmax = dev.params.limits.speed_mm_s
    i = dev.field_index("requested_right_mm_s")
    pkts = packets_while(rt, dev.seek_dock_command(), 3.0)
    fastest = max(max(abs(p[i]), abs(p[i + 1])) for p in pkts)
    assert fastest <= vmax, f"the wheels ran at {fastest:g} mm/s, limit {vmax:g}"


def test_create_docker_seek_dock_is_within_its_speed_limit():
    """Create-Docker's limit (250 mm/s) covers the routine: the reset may use it."""
    dev, rt = runtime("create_docker")
    i = dev.field_index("requested_right_mm_s")
    pkts = packets_while(rt, dev.seek_dock_command(), 3.0)
    fastest = max(max(abs(p[i]), abs(p[i + 1])) for p in pkts)
    assert 0.0 < fastest <= dev.params.limits.speed_mm_s


# -- UR5: a reversal next to a wall dips the flange through it between checked points -------
UR_REVERSAL = (
    "UR5._speedj_stops_inside checks the box at the stopping point only (the joint limits at "
    "each joint's turning point too), not the flange's path: when the command reverses the "
    "arm next to a wall, the flange goes on toward it for part of the cycle and dips 0.56 um "
    "through the box's floor (1 packet in 817,568 of UR-Reacher-6 saturating, "
    "bench/envelope.py)")
# the state bench/envelope.py found: 10 um above the floor (z = 0.5 m), moving slowly down
UR_Q = (1.8137033098908697, -2.0410653545984987, 1.858287511273718, -0.3590653545985039,
        1.3940908318265237, 0.980139813096536)
UR_V = (0.0030572238016137836, 0.003755371907606197, 0.0030572238016137836,
        0.003755371907606197, 0.0017327879369404128, -0.0033649834574040385)


def test_ur_speedj_reversal_next_to_the_floor_stays_in_the_box():
    from taskforge.devices.ur import commands as uc
    from taskforge.devices.ur.device import UR5Sim

    q0 = ",".join(map(repr, UR_Q))
    (dev,) = load_task("ur_reacher_6", [f"task.devices.ur5.sim.q0_rad=[{q0}]"]).devices.values()
    sim = UR5Sim(dev)
    sim.model.execute(uc.Motion("speedj", UR_V, 1e6))  # at UR_V at once (t = 0: held)
    sim.model.step(1e-6)
    pkt = (0.0, *sim.sense())
    i = dev.field_index("flange_x")
    assert dev.box_inside(pkt[i:i + 3])
    cmd = dev.filter(uc.speedj_command((-0.3, 0.3, -0.3, -0.3, 0.3, -0.3)), pkt)
    after = (0.0, *sim.step(cmd, dev.rw_cycle))
    low_z = dev.params.limits.box_low_m[2]
    assert after[i + 2] >= low_z, f"{(low_z - after[i + 2]) * 1e6:.2f} um below the floor"
