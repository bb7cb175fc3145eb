"""``describe_task``: the resolved task as ``taskforge check`` prints it."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
from omegaconf import OmegaConf

import taskforge
from taskforge.compose import compose_task
from taskforge.config import load_task
from taskforge.describe import describe_task

TASKS = Path(taskforge.__file__).parent / "conf" / "task"


def task_config(name):
    return OmegaConf.to_container(OmegaConf.load(TASKS / f"{name}.yaml"), resolve=True)


def two_device_config():
    """DXL-Reacher with a second servo (20 ms cycle), 80 ms steps, conditional resets."""
    cfg = task_config("dxl_reacher")
    cfg["timing"]["action_cycle"] = 0.08
    dev2 = copy.deepcopy(cfg["devices"]["dxl"])
    dev2.update({"id": 7, "rw_cycle": 0.02, "command_timeout": 2.5})
    dev2["limits"] = {"current_ma": 50, "angle_deg": [-90, 90], "temperature_c": 55}
    dev2["sim"] = {"position_deg": 0}
    cfg["devices"]["wrist"] = dev2
    cfg["actions"].append({"device": "wrist", "command": "goal_current_ma", "range": [-40, 25]})
    cfg["observations"].insert(2, {"type": "joint_position", "device": "wrist"})
    cfg["rewards"]["precision"] = {"type": "abs_precision", "weight": 0.25, "device": "dxl",
                                   "target": "goal", "sharpness": 50}
    cfg["terminations"].append({"type": "device_limit", "device": "wrist",
                                "field": "temperature_c", "above": 55, "fatal": True})
    cfg["reset"] = [
        {"type": "move_to", "device": "dxl", "position_deg": -75, "when": "first"},
        {"type": "stop", "device": "wrist", "duration_s": 0.5, "when": "last.truncated"},
        {"type": "move_to", "device": "wrist", "position_deg": 10,
         "when": "not first and (last.terminated or last.truncated)"},
        {"type": "wait_cool", "device": "dxl", "below_c": 45},
    ]
    return cfg


CASES = [
    pytest.param(lambda: task_config("dxl_reacher"), id="dxl_reacher"),
    pytest.param(lambda: task_config("dxl_tracker"), id="dxl_tracker"),
    pytest.param(two_device_config, id="two-devices-when"),
]


def _num(x):
    return f"{x:.6g}"


@pytest.mark.parametrize("make", CASES)
def test_describe_mentions_every_part(make):
    task = compose_task(make())
    text = describe_task(task)
    lines = text.splitlines()
    assert lines[0] == f"{task.name}  (gymnasium id taskforge/{task.name}-v0)"
    t = task.timing
    assert (f"timing: action cycle {t.action_cycle * 1e3:g} ms, episode {t.episode:g} s "
            f"({t.steps} steps), reward scale {_num(t.reward_scale)}") in lines
    for name, dev in task.devices.items():
        cycles = round(t.action_cycle / dev.rw_cycle)
        (line,) = [ln for ln in lines if ln.startswith(f"  {name}: dxl_mx64 ")]
        assert f"id {dev.params.id} on sim at 1000000 baud, rw cycle {dev.rw_cycle * 1e3:g} ms" \
            in line
        assert f"|current| <= {dev.params.limits.current_ma:g} mA" in line
        assert f"{cycles} read-write cycles per action cycle" in line
        assert f"command timeout {dev.params.command_timeout:g} s" in line
    for k, a in enumerate(task.actions):
        assert f"  [{k}] {a.device_name}.goal_current_ma: [{_num(a.low)}, {_num(a.high)}]" in lines
    assert f"observations ({task.obs_dim} values):" in lines
    for s in task.layout:
        assert any(ln.startswith(f"  [{s.start}:{s.stop}] {s.name} ({s.type}) bounds [")
                   for ln in lines), s
    for r in task.rewards:
        assert any(ln.startswith(f"  {r.name}: {r.type} weight {_num(r.weight)} (")
                   for ln in lines), r.name
    for name, target in task.targets.items():
        assert any(ln.startswith(f"  {name}: {target.type_name} (") for ln in lines)
    for k, e in enumerate(task.reset, 1):
        when = f" when {e.when!r}" if e.when else ""
        (line,) = [ln for ln in lines if ln.startswith(f"  {k}. {e.type}")]
        assert line.startswith(f"  {k}. {e.type}{when} (device=")
        if not e.when:
            assert "when" not in line.split("(")[0]


def test_describe_reacher_text():
    text = describe_task(compose_task(task_config("dxl_reacher")))
    for fragment in [
        "DXL-Reacher  (gymnasium id taskforge/DXL-Reacher-v0)",
        "timing: action cycle 40 ms, episode 2 s (50 steps), reward scale 1",
        "  dxl: dxl_mx64 id 1 on sim at 1000000 baud, rw cycle 10 ms, status timeout 5 ms, "
        "DeviceError after 25 failed cycles, buffer 1024 packets; limits: |current| <= 100 mA, "
        "angle [-150.0, 0.0] deg (push back 50 mA, braking at 10 rad/s^2), temperature <= 60 C; "
        "4 read-write cycles per action cycle, command timeout 1 s",
        "  [0] dxl.goal_current_ma: [-100, 100]",
        "observations (4 values):",
        "  [0:1] dxl.position_rad (joint_position) bounds [-3.14159, 3.14159]",
        "  [2:3] goal (target) bounds [-2.61799, 0]",
        "  [3:4] previous_action (previous_action) bounds [-1, 1]",
        "  distance: abs_distance weight -1 (device=dxl, target=goal, field=position_rad, "
        "component=0)",
        "  time_limit [truncates] (steps=None)",
        "  device_limit [truncates] (device=dxl, field=temperature_c, above=60.0",
        "  goal: uniform_angle (low_deg=-150.0, high_deg=0.0)",
        "  1. wait_cool (device=dxl, below_c=50.0",
        "  2. move_to (device=dxl, position_deg=-75.0",
    ]:
        assert fragment in text


def test_describe_two_devices_and_conditions():
    text = describe_task(compose_task(two_device_config()))
    for fragment in [
        "timing: action cycle 80 ms, episode 2 s (25 steps), reward scale 2",
        "  dxl: dxl_mx64 id 1 on sim at 1000000 baud, rw cycle 10 ms",
        "; 8 read-write cycles per action cycle, command timeout 1 s",
        "  wrist: dxl_mx64 id 7 on sim at 1000000 baud, rw cycle 20 ms",
        "limits: |current| <= 50 mA, angle [-90.0, 90.0] deg",
        "temperature <= 55 C; 4 read-write cycles per action cycle, command timeout 2.5 s",
        "  [1] wrist.goal_current_ma: [-40, 25]",
        "observations (6 values):",
        "  [2:3] wrist.position_rad (joint_position)",
        "  [4:6] previous_action (previous_action) bounds [-1, 1], [-1, 1]",
        "  precision: abs_precision weight 0.25 (",
        "sharpness=50.0",
        "  device_limit [stops the run] (device=wrist",
        "  1. move_to when 'first' (device=dxl, position_deg=-75.0",
        "  2. stop when 'last.truncated' (device=wrist, duration_s=0.5)",
        "  3. move_to when 'not first and (last.terminated or last.truncated)' (device=wrist",
        "  4. wait_cool (device=dxl, below_c=45.0",
    ]:
        assert fragment in text, fragment


def test_describe_opens_nothing_and_matches_load_task():
    """``taskforge check`` path: the Hydra-composed task describes the same as the YAML."""
    assert describe_task(load_task("dxl_tracker")) == \
        describe_task(compose_task(task_config("dxl_tracker")))
