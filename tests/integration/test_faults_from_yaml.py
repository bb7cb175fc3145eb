"""Faults declared in the task (``task.devices.<name>.sim.faults``) reach the protocol server a
wall-clock run starts, and the run reacts as a user of the real robot expects: a fatal device
fault ends the run with a DeviceError naming it, the cut episode keeps its row and a checkpoint is
written; a wheel drop ends the episode, and the run goes on."""

from __future__ import annotations

import csv

import pytest

from taskforge.checkpoint import latest_checkpoint
from taskforge.config import load_config
from taskforge.errors import ConfigError, DeviceError
from taskforge.run import execute, prepare

BASE = ["clock=wall", "seed=0", "progress=false", "tensorboard=false"]


def rows(run_dir):
    with (run_dir / "episodes.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize(("task", "agent", "fault", "match", "extra"), [
    ("dxl_reacher", "pid", "dxl.sim.faults=[\"overheat@1.5\"]", "reports overheating", []),
    ("ur_reacher_2", "random", "ur5.sim.faults=[\"fault@1.5\"]", "safety mode 9", [
        "task.reset.1.duration_s=0.1", "task.reset.2.duration_s=0.5"]),
])
def test_a_fatal_device_fault_from_the_task_file_ends_the_run_with_nothing_lost(
        tmp_path, task, agent, fault, match, extra):
    prep = prepare(load_config([*BASE, f"task={task}", f"agent={agent}", "steps=400",
                                f"task.devices.{fault}", *extra]))
    with pytest.raises(DeviceError, match=match):
        execute(prep, tmp_path)
    got = rows(tmp_path)
    assert got and got[-1]["reason"].startswith("device error: ")
    assert match in got[-1]["reason"]
    assert latest_checkpoint(tmp_path)[1].episodes == len(got)


def test_a_wheel_drop_from_the_task_file_ends_the_episode_and_the_run_goes_on(tmp_path):
    prep = prepare(load_config([*BASE, "task=create_mover", "agent=random", "steps=30",
                                "task.devices.create2.boot_wait_s=0.0",
                                "task.reset.0.duration_s=0.1",  # the robot stays lifted
                                "task.devices.create2.sim.faults=[\"wheel_drop@1.5\"]"]))
    summary = execute(prep, tmp_path)
    assert summary["status"] == "completed"
    assert "wheel drop" in [r["reason"] for r in rows(tmp_path)]


def test_faults_on_the_simulated_clock_are_refused_before_anything_opens():
    with pytest.raises(ConfigError) as err:
        prepare(load_config(["task=dxl_reacher", "agent=pid",
                             "task.devices.dxl.sim.faults=[\"silent@1\"]"]))
    assert err.value.path == "task.devices.dxl.sim.faults"
    assert "add clock=wall" in str(err.value)
