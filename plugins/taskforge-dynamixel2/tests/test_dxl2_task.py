"""DXL-Reacher-P2, the task file the plugin ships: found by Hydra, built from taskforge's own
parts, deterministic on the simulated clock, and run end to end on the wall clock through the
pty server and the real driver. Also the ``taskforge`` commands a user of the plugin types.

Subprocesses get timeouts and their own session (killed as a group if they overrun); the env is
closed in ``finally``; ``conftest.py`` checks that no child process or segment is left.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from taskforge.agents.scripted import Pid, PidParams
from taskforge.config import group_options, load_task
from taskforge.env import TimedEnv
from taskforge.run import agent_spec

TASK = "dxl_reacher_p2"


def taskforge(*args: str, cwd: Path, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """``taskforge *args`` in a child process of its own session (killed as a group on
    timeout)."""
    proc = subprocess.Popen([sys.executable, "-m", "taskforge.cli", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            stdin=subprocess.DEVNULL, start_new_session=True, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"taskforge {' '.join(args)} did not finish in {timeout} s:\n{out}\n{err}")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


# -- the task file --------------------------------------------------------------------------------
def test_hydra_discovers_the_search_path_plugin_and_the_task():
    from hydra.core.plugins import Plugins
    from hydra.plugins.search_path_plugin import SearchPathPlugin

    names = [type(p).__name__ if not isinstance(p, type) else p.__name__
             for p in Plugins.instance().discover(SearchPathPlugin)]
    assert "TaskforgeDynamixel2SearchPathPlugin" in names
    assert TASK in group_options("task") and "dxl_reacher" in group_options("task")


def test_the_task_reuses_dxl_reachers_parts_unchanged():
    p2, p1 = load_task(TASK), load_task("dxl_reacher")
    assert p2.name == "DXL-Reacher-P2" and p2.gym_id == "taskforge/DXL-Reacher-P2-v0"
    assert type(p2.devices["dxl"]).__name__ == "DxlX"
    assert [(s.name, s.type) for s in p2.layout] == [(s.name, s.type) for s in p1.layout]
    assert [(a.name, a.low, a.high) for a in p2.actions] == [(a.name, a.low, a.high)
                                                             for a in p1.actions]
    assert [(r.name, r.type, r.weight) for r in p2.rewards] == [
        (r.name, r.type, r.weight) for r in p1.rewards]
    assert [e.type for e in p2.reset] == [e.type for e in p1.reset]
    assert [t.type_name for t in p2.terminations] == [t.type_name for t in p1.terminations]
    assert p2.timing == p1.timing


def run_episodes(task_name: str, seed: int, episodes: int = 2, clock: str = "sim"):
    env = TimedEnv(load_task(task_name), clock=clock)
    agent = Pid(PidParams(), agent_spec(env), seed=0)
    returns, trace = [], []
    try:
        for k in range(episodes):
            obs, info = env.reset(seed=seed + k)
            agent.reset(obs, info)
            total = 0.0
            for _ in range(env.task.timing.steps + 1):
                action = agent.act(obs, info)
                obs, reward, terminated, truncated, info = env.step(action)
                assert env.observation_space.contains(obs), obs
                trace.append((obs.tolist(), reward))
                total += reward
                if terminated or truncated:
                    break
            returns.append(total)
    finally:
        env.close()
    return returns, trace, env.last_telemetry


def test_simulated_clock_is_deterministic_for_a_seed():
    a_returns, a_trace, _ = run_episodes(TASK, seed=7)
    b_returns, b_trace, _ = run_episodes(TASK, seed=7)
    c_returns, _, _ = run_episodes(TASK, seed=8)
    assert a_trace == b_trace and a_returns == b_returns
    assert c_returns != a_returns


def test_the_pid_reaches_as_on_the_builtin_servo():
    p2, _, _ = run_episodes(TASK, seed=0, episodes=4)
    p1, _, _ = run_episodes("dxl_reacher", seed=0, episodes=4)
    assert all(math.isfinite(r) for r in p2)
    assert np.mean(p2) == pytest.approx(np.mean(p1), rel=0.2)


# -- the commands ---------------------------------------------------------------------------------
def test_taskforge_plugins_lists_dxl_x_with_its_distribution(tmp_path):
    res = taskforge("plugins", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert re.search(r"^device\s+dxl_x\s+taskforge-dynamixel2 0\.1\.0$", res.stdout, re.M)
    assert "failed:" not in res.stdout


def test_taskforge_check_prints_the_p2_device(tmp_path):
    res = taskforge("check", f"task={TASK}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith("DXL-Reacher-P2  (gymnasium id taskforge/DXL-Reacher-P2-v0)")
    assert "dxl: dxl_x MX-64(2.0) (Protocol 2.0) id 1 on sim" in res.stdout


def test_taskforge_check_a_bad_override_exits_2_with_one_line(tmp_path):
    res = taskforge("check", f"task={TASK}", "task.devices.dxl.model=1020", cwd=tmp_path)
    assert res.returncode == 2
    assert res.stderr.splitlines() == [
        "taskforge: error: task.devices.dxl.model: expected 311 with transport 'sim' (the "
        "simulator is an MX-64(2.0)), found 1020"]


def test_taskforge_sim_dxl_x_prints_its_pty_and_stops(tmp_path):
    res = taskforge("sim", "dxl_x", "--duration", "0.3", cwd=tmp_path, timeout=20)
    assert res.returncode == 0, res.stderr
    assert re.fullmatch(r"/dev/pts/\d+", res.stdout.strip())
    assert "stopped after 0 requests" in res.stderr
    bad = taskforge("sim", "dxl_x", "--id", "300", cwd=tmp_path, timeout=20)
    assert bad.returncode == 2
    assert bad.stderr == "taskforge sim dxl_x: error: --id: expected 0..252, found 300\n"


def test_taskforge_run_on_the_simulated_clock(tmp_path):
    res = taskforge("run", f"task={TASK}", "agent=pid", "steps=100", "progress=false",
                    "tensorboard=false", f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert "2 episodes" in res.stdout
    with open(tmp_path / "run" / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["length"] for r in rows] == ["50", "50"]


# -- the wall clock -------------------------------------------------------------------------------
def test_wall_clock_through_the_pty_server_and_the_real_driver():
    returns, trace, telemetry = run_episodes(TASK, seed=0, episodes=1, clock="wall")
    assert len(trace) == 50 and math.isfinite(returns[0])
    tel = telemetry["dxl"]
    assert tel["ok"] >= 100  # 4 read-write cycles per step; at least half of them ok
    assert tel["cycles"] >= tel["ok"]
    assert tel["watchdog_trips"] == 0  # the plugin's own counter (DxlX.stat_keys) is mirrored
    # the agent moved the horn toward the target: the last distance is well below the first
    first, last = trace[0][0], trace[-1][0]
    assert abs(last[2] - last[0]) < max(0.1, 0.5 * abs(first[2] - first[0]))


def test_taskforge_run_on_the_wall_clock_writes_its_timing(tmp_path):
    res = taskforge("run", f"task={TASK}", "agent=pid", "clock=wall", "steps=50",
                    "progress=false", "tensorboard=false", f"hydra.run.dir={tmp_path / 'run'}",
                    cwd=tmp_path, timeout=90)
    assert res.returncode == 0, res.stdout + res.stderr
    timing = json.loads((tmp_path / "run" / "timing.json").read_text())
    assert timing["steps"] == 50 and timing["action_cycle_ms"] == pytest.approx(40.0)
    assert abs(timing["mean_cycle_ms"] - 40.0) < 5.0
    dxl = timing["devices"]["dxl"]
    assert dxl["ok"] > 100 and dxl["cycles"] >= dxl["ok"]
    assert dxl["watchdog_trips"] == 0
