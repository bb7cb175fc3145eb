"""The ``dxl_x`` device: registration through the entry point, params validation (one line naming
the key path), the safety filter, and the in-process simulator."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from taskforge.config import load_task
from taskforge.devices.dxl.device import DxlMX64
from taskforge.errors import ConfigError
from taskforge.params import build_params
from taskforge.registry import REGISTRY

from taskforge_dynamixel2 import control_table as ct
from taskforge_dynamixel2.device import DxlX, DxlXParams, DxlXSim

MA = ct.MX64_2.ma_per_unit


def device(**params) -> DxlX:
    """A dxl_x device from a YAML-like mapping, validated as a task file's would be."""
    dev = DxlX(build_params(DxlXParams, params, "dxl"), name="dxl")
    dev.validate("dxl")
    return dev


def packet(pos_deg=-75.0, vel=0.0, temp=30.0, hw=0.0) -> tuple:
    return (0.0, math.radians(pos_deg), vel, 0.0, 12.0, temp, 0.0, hw)


# -- registration -------------------------------------------------------------------------------
def test_registered_by_the_entry_point_with_the_distribution_as_origin():
    assert REGISTRY.get("device", "dxl_x") is DxlX
    entry = REGISTRY.entry("device", "dxl_x")
    assert entry.origin == "taskforge-dynamixel2 0.1.0"


def test_fields_and_units_match_the_builtin_dxl_device():
    shared = ("position_rad", "velocity_rad_s", "current_ma", "voltage_v", "temperature_c",
              "error")
    assert set(shared) <= set(DxlX.field_names()) and set(shared) <= set(DxlMX64.field_names())
    builtin = {f.name: f.unit for f in DxlMX64.packet_fields}
    assert all(f.unit == builtin[f.name] for f in DxlX.packet_fields if f.name in builtin)
    assert DxlX.command_names() == DxlMX64.command_names() == ("goal_current_ma",)


# -- validation ---------------------------------------------------------------------------------
@pytest.mark.parametrize(("override", "path", "match"), [
    ("model=1020", "task.devices.dxl.model", "311 with transport 'sim'"),
    ("model=7", "task.devices.dxl.model", r"a known model number: 311 \(MX-64\(2.0\)\)"),
    ("limits.current_ma=6600", "task.devices.dxl.limits.current_ma", "at most 6521.76 mA"),
    ("bus_watchdog_ms=30", "task.devices.dxl.bus_watchdog_ms", "multiple of 20 ms"),
    ("bus_watchdog_ms=0", None, None),
    ("id=253", "task.devices.dxl.id", "<= 252"),
    ("transport=tcp://x", "task.devices.dxl.transport", "'sim' or 'serial://<port>'"),
    ("status_timeout=0.02", "task.devices.dxl.status_timeout", "shorter than the read-write"),
    ("limits.angle_deg=[0,-10]", "task.devices.dxl.limits.angle_deg", "low < high"),
    ("modle=3", "task.devices.dxl.modle", "did you mean 'model'"),
], ids=lambda v: v if isinstance(v, str) and "=" in v else None)
def test_params_are_validated_naming_the_key_path(override, path, match):
    overrides = [f"task.devices.dxl.{override}"]
    if path is None:
        load_task("dxl_reacher_p2", overrides)
        return
    with pytest.raises(ConfigError, match=match) as info:
        load_task("dxl_reacher_p2", overrides)
    assert info.value.path == path


def test_a_real_port_may_name_an_x_series_servo():
    task = load_task("dxl_reacher_p2", ["task.devices.dxl.transport=serial:///dev/ttyUSB0",
                                        "task.devices.dxl.model=1020"])
    dev = task.devices["dxl"]
    assert dev.model_info.ma_per_unit == 2.69
    driver = dev.make_driver()
    assert driver.port == "/dev/ttyUSB0" and driver.model.name == "XM430-W350"
    pickle.loads(pickle.dumps(dev))
    pickle.loads(pickle.dumps(driver))


# -- safety filter ------------------------------------------------------------------------------
LIMITED = {"limits": {"current_ma": 100.0, "angle_deg": (-150.0, 0.0), "temperature_c": 60.0,
                      "push_back_ma": 50.0}}


@pytest.fixture
def limited() -> DxlX:
    return device(**LIMITED)


@pytest.mark.parametrize(("command", "pkt", "expected"), [
    (250.0, packet(), 100.0),  # clamped
    (-250.0, packet(), -100.0),
    (float("nan"), packet(), 0.0),
    (40.0, None, 40.0),  # no packet yet: clamp only
    (80.0, packet(temp=61.0), 0.0),  # too hot
    (80.0, packet(hw=4.0), 0.0),  # the servo reports a hardware error
    (-80.0, packet(pos_deg=-160.0), 50.0),  # below the range: pushed back up
    (80.0, packet(pos_deg=10.0), -50.0),  # above: pushed back down
    (20.0, packet(pos_deg=-160.0, vel=-1.0), 100.0),  # still moving away: full current
    (-30.0, packet(pos_deg=-149.0, vel=-2.0), 100.0),  # cannot stop before the limit: brake
    (-30.0, packet(pos_deg=-75.0, vel=-2.0), -30.0),  # far from it: as commanded
    (30.0, packet(pos_deg=179.0), 50.0),  # wrapped past +180: the short way is up to -150
], ids=["clamp+", "clamp-", "nan", "no-packet", "hot", "hw-error", "below", "above",
        "moving-away", "brake", "free", "wrapped"])
def test_safety_filter(limited, command, pkt, expected):
    assert limited.filter((command,), pkt) == (pytest.approx(expected),)


def test_limits_seen_by_reset_steps_and_the_action_map(limited):
    assert limited.field_limit("position_rad") == pytest.approx(
        (math.radians(-150), 0.0))
    assert limited.command_limit("goal_current_ma") == (-100.0, 100.0)
    assert limited.safe_command() == limited.hold_command() == (0.0,)


# -- in-process simulator -----------------------------------------------------------------------
def run_sim(sim: DxlXSim, ma: float, steps: int) -> list[tuple]:
    return [sim.step((ma,), 0.010) for _ in range(steps)]


def test_sim_is_deterministic_and_quantized_as_the_wire():
    dev = device(sim={"position_deg": -75.0})
    a = run_sim(dev.make_sim(np.random.default_rng(0)), 40.0, 100)
    b = run_sim(dev.make_sim(np.random.default_rng(1)), 40.0, 100)
    assert a == b
    position, velocity, current = a[-1][:3]
    assert position > math.radians(-75)
    assert (position / (2 * math.pi / 4096)) == pytest.approx(
        round(position / (2 * math.pi / 4096)))
    assert velocity / (0.229 * 2 * math.pi / 60) == pytest.approx(
        round(velocity / (0.229 * 2 * math.pi / 60)))
    assert current / MA == pytest.approx(round(current / MA))


def test_sim_starts_where_the_task_says_at_rest_in_current_mode():
    sim = device(sim={"position_deg": -75.0, "ambient_c": 31.0}).make_sim(
        np.random.default_rng(0))
    fields = sim.sense()
    assert fields[0] == pytest.approx(math.radians(-75), abs=2 * math.pi / 4096)
    assert fields[1:] == (0.0, 0.0, 12.0, 31.0, 0.0, 0.0)
    fw = sim.firmware
    assert fw.field("operating_mode") == 0 and fw.field("torque_enable") == 1


def test_sim_goal_current_is_quantized_and_held_by_the_firmware():
    sim = device().make_sim(np.random.default_rng(0))
    sim.step((50.0,), 0.010)
    assert sim.firmware.field("goal_current") == 14  # 50 / 3.36 toward zero
    sim.step((-1e6,), 0.010)  # far beyond: saturated at Current Limit (1941), not refused
    assert sim.firmware.field("goal_current") == -1941


def test_sim_overheats_reports_the_alert_and_the_filter_stops():
    dev = device(sim={"ambient_c": 60.0})
    sim = dev.make_sim(np.random.default_rng(0))
    assert sim.step((100.0,), 0.010)[5:] == (0.0, 0.0)
    sim.firmware.model.temperature_c = 81.0  # past the servo's Temperature Limit (80 C)
    fields = sim.step((100.0,), 0.010)
    assert fields[6] == float(ct.HW_OVERHEATING) and fields[5] == 128.0  # alert bit
    assert sim.firmware.shutdown_latched and not sim.firmware.model.torque_enabled
    assert dev.filter((90.0,), (0.0, *fields)) == (0.0,)


def test_faults_in_the_shared_sim_params_are_refused_not_ignored():
    with pytest.raises(ConfigError) as err:
        device(sim={"faults": ["silent@1"]})
    assert err.value.path == "dxl.sim.faults"
