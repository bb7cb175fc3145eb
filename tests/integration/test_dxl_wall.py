"""End to end on the wall clock: the real pyserial ``DxlDriver`` against the MX-64 protocol server.

Every device here is reached through ``python -m taskforge.devices.dxl.server`` on a pty (started by
``DxlMX64.serve()`` for ``transport: sim``, or by the test with ``serve_subprocess``), and the
driver runs in a spawned device-loop process. Faults: corrupted reply bytes, the server killed,
a servo that stops answering, the env process killed.

Timed assertions use generous bounds (a loaded 2-core machine); the strict figures belong to
``bench/faults.py`` and ``bench/timing.py``. Every test ends by itself (bounded loops, timeouts),
and the fixtures check that no process and no ``/dev/shm/tf_*`` segment is left behind.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf
from proctools import (
    OWNER_PIDS,
    SHM_DIR,
    children,
    descendants,
    kill_group,
    pid_gone,
    read_line,
    wait_for,
)

from taskforge.agents.scripted import Pid, PidParams
from taskforge.config import load_task
from taskforge.devices.dxl.server import serve_subprocess
from taskforge.env import TimedEnv
from taskforge.errors import DeviceError
from taskforge.run import EPISODE_COLUMNS, agent_spec
from taskforge.runtime.clock import monotonic

A = 0.040  # action cycle of both DXL tasks (s)
HOLD = 0.5  # normalized action: 50 mA on DXL-Reacher (range [-100, 100] mA)
HOLD_MA = 49.5  # what 50 mA becomes on the wire (Goal Torque units)



# -- helpers --------------------------------------------------------------------------------------














def read_log(path: Path) -> list[tuple[float, float]]:
    """The server's ``--log``: one ``monotonic_s,goal_ma`` line per accepted Goal Torque write."""
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            with contextlib.suppress(ValueError):  # a line cut short by a kill
                t, ma = line.split(",")
                rows.append((float(t), float(ma)))
    return rows


def wire_task(path: str, *overrides: str):
    """DXL-Reacher on the server at ``path``, one long episode (no reset while stepping)."""
    return load_task("dxl_reacher", [f"task.devices.dxl.transport=serial://{path}",
                                     "task.timing.episode=60.0", *overrides])


def pid_agent(env: TimedEnv) -> Pid:
    return Pid(PidParams(), agent_spec(env), seed=0)










# -- 1. both tasks, two episodes each, through the pty server ----------------------------------
@pytest.mark.parametrize(("name", "steps"), [("dxl_reacher", 50), ("dxl_tracker", 100)])
def test_two_episodes_through_the_protocol_server(name, steps):
    env = TimedEnv(load_task(name), clock="wall")
    agent = pid_agent(env)
    cycles, ages, reset_ages, lengths = [], [], [], []
    pids, shm = [], []
    try:
        for episode in range(2):
            obs, info = env.reset(seed=episode)
            if episode == 0:
                pids, shm = env.runtime.pids, env.runtime.channel_names
                assert pids and all(os.path.exists(SHM_DIR / n) for n in shm)
            assert env.observation_space.contains(obs), obs
            reset_ages.append(info["packet_age"]["dxl"])
            agent.reset(obs, info)
            length = 0
            for _ in range(steps + 1):  # bounded: the time limit ends the episode at `steps`
                action = agent.act(obs, info)
                assert env.action_space.contains(action)
                obs, reward, terminated, truncated, info = env.step(action)
                assert env.observation_space.contains(obs), obs
                assert math.isfinite(reward)
                assert reward == pytest.approx(sum(info["reward_terms"].values()))
                cycles.append(info["cycle"])
                ages.append(info["packet_age"]["dxl"])
                length += 1
                if terminated or truncated:
                    break
            lengths.append(length)
            assert truncated and not terminated and info["reason"] == "time limit"
    finally:
        env.close()
    assert lengths == [steps, steps]
    # The schedule: nearly every cycle is the action cycle (a loaded machine makes a few late).
    on_time = [c for c in cycles if abs(c - A) < 0.005]
    assert len(on_time) >= 0.9 * len(cycles), sorted(cycles)[-10:]
    assert abs(float(np.median(cycles)) - A) < 0.001
    # Phase lock: the newest packet is younger than one action cycle at nearly every observation.
    assert sum(a < A for a in ages) >= 0.95 * len(ages), sorted(ages)[-10:]
    assert all(a < A for a in reset_ages), reset_ages
    tel = env.last_telemetry["dxl"]
    assert tel["ok"] > 0
    assert tel["ok"] >= 2 * steps  # 4 read-write cycles per step; at least half of them ok
    assert tel["cycles"] >= tel["ok"]
    assert all(pid_gone(p) for p in pids)
    assert not any(os.path.exists(SHM_DIR / n) for n in shm)


def test_taskforge_run_on_the_wall_clock(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, "-m", "taskforge.cli", "run", "task=dxl_reacher", "agent=pid",
           "clock=wall", "steps=120", "progress=false", f"hydra.run.dir={run_dir}"]
    with open(tmp_path / "out.txt", "wb") as out:
        proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    OWNER_PIDS.add(proc.pid)
    try:
        code = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            kill_group(proc)  # its server is no orphan-aware loop: take the whole group down
    output = (tmp_path / "out.txt").read_text(errors="replace")
    assert code == 0, output[-3000:]
    cfg = OmegaConf.load(run_dir / "config.yaml")
    assert cfg.clock == "wall" and cfg.steps == 120 and cfg.task.name == "DXL-Reacher"
    with open(run_dir / "episodes.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == list(EPISODE_COLUMNS)
    assert len(rows) == 4, rows  # 120 steps: the third episode is finished, not cut
    episodes = [dict(zip(rows[0], r)) for r in rows[1:]]
    assert [e["length"] for e in episodes] == ["50", "50", "50"]
    assert all(e["reason"] == "time limit" and math.isfinite(float(e["return"]))
               for e in episodes)
    timing = json.loads((run_dir / "timing.json").read_text())
    assert timing["steps"] == 150
    assert all(float(e["wall_time_s"]) > 0 for e in episodes)  # the wall clock keeps wall time
    assert timing["action_cycle_ms"] == pytest.approx(40.0)
    assert timing["devices"]["dxl"]["ok"] > 0
    assert abs(timing["mean_cycle_ms"] - 40.0) < 5.0


# -- 2. corrupted reply bytes -------------------------------------------------------------------
def _corrupted_run(overrides: list[str], steps: int = 150) -> tuple[int, dict]:
    env = TimedEnv(load_task("dxl_reacher", overrides), clock="wall")
    rng = np.random.default_rng(0)
    done = 0
    try:
        env.reset(seed=0)
        while done < steps:
            _, reward, terminated, truncated, _ = env.step(rng.uniform(-1.0, 1.0, 1))
            assert math.isfinite(reward)
            done += 1
            if terminated or truncated:
                env.reset()
    finally:
        env.close()
    return done, env.last_telemetry["dxl"]


def test_corrupt_rate_is_a_plain_override():
    # a key the YAML leaves at its default (DxlSimParams.corrupt_rate) is overridden as written
    task = load_task("dxl_reacher", ["task.devices.dxl.sim.corrupt_rate=0.01"])
    assert task.devices["dxl"].params.sim.corrupt_rate == 0.01


def test_one_percent_corrupted_bytes_do_not_stop_a_run():
    # 1 % of the reply bytes flipped: about half of the 80-byte block replies fail their checksum
    done, tel = _corrupted_run(["task.devices.dxl.sim.corrupt_rate=0.01"])
    assert done == 150
    failed = tel["checksum_errors"] + tel["implausible"] + tel["bad_replies"]
    assert tel["checksum_errors"] > 0
    assert failed > 0.2 * tel["cycles"]
    assert tel["ok"] > 0.2 * tel["cycles"]


# -- 3. the server lost mid-run -----------------------------------------------------------------
def test_server_killed_mid_run_raises_naming_the_port(tmp_path):
    log = tmp_path / "server.csv"
    with serve_subprocess(["--log", str(log)]) as (path, proc):
        env = TimedEnv(wire_task(path), clock="wall")
        pids, shm = [], []
        try:
            env.reset(seed=0)
            pids, shm = env.runtime.pids, env.runtime.channel_names
            for _ in range(50):
                env.step([HOLD])
            # the servo was being driven (at its angle limit the filter then holds it at 0 mA)
            assert any(abs(ma) > 0 for _, ma in read_log(log))
            proc.send_signal(signal.SIGKILL)
            killed = monotonic()
            proc.wait(5.0)
            with pytest.raises(DeviceError) as info:
                while monotonic() < killed + 5.0:  # bounded
                    env.step([HOLD])
            detected = monotonic() - killed
            assert info.value.port == path
            assert path in str(info.value)
            assert detected < 3.0  # typically ~20 ms: the port fails with EIO
            with pytest.raises(DeviceError, match=re.escape(path)):  # and every step after
                env.step([HOLD])
        finally:
            env.close()
    env.close()  # idempotent
    assert pids and all(pid_gone(p) for p in pids)
    assert not any(os.path.exists(SHM_DIR / n) for n in shm)
    assert env.last_telemetry["dxl"]["ok"] > 0


@pytest.fixture(scope="module")
def silent_servo(tmp_path_factory):
    """A run on a servo that stops answering 1 s after its server started (the frames it gets are
    still executed and logged). Starts at -75 deg, so the reset's move is short."""
    log = tmp_path_factory.mktemp("silent") / "server.csv"
    args = ["--log", str(log), "--no-reply-after", "1.0", "--position-deg", "-75"]
    with serve_subprocess(args) as (path, _proc):
        silent = monotonic() + 1.0  # the server set its deadline before printing the path
        task = wire_task(path)
        env = TimedEnv(task, clock="wall")
        steps, error = 0, None
        try:
            env.reset(seed=0)  # may already fail on a very slow machine: still a valid run
            while monotonic() < silent + 5.0:  # bounded
                env.step([HOLD])
                steps += 1
        except DeviceError as exc:
            error = exc
        failed = monotonic()
        try:
            env.close()
        except Exception as exc:  # reported by the test, not by the fixture
            close_error = exc
        else:
            close_error = None
    return {"path": path, "log": log, "silent": silent, "failed": failed, "steps": steps,
            "error": error, "close_error": close_error, "telemetry": env.last_telemetry,
            "max_failures": task.devices["dxl"].params.max_failures}


def test_silent_servo_raises_naming_the_port_and_gets_zero_current(silent_servo):
    s = silent_servo
    assert isinstance(s["error"], DeviceError), f"no DeviceError within 5 s of the silence: {s}"
    assert s["error"].port == s["path"]
    assert s["path"] in str(s["error"])
    assert s["close_error"] is None
    # max_failures failed reads after the silence; not before it (the servo answered until then)
    assert s["silent"] - 0.5 < s["failed"] < s["silent"] + 3.0
    rows = read_log(s["log"])
    times = [t for t, _ in rows]
    assert times == sorted(times)  # monotonic time
    assert any(ma == HOLD_MA for _, ma in rows) or s["steps"] == 0
    # A silent servo gets no command but zero current once reads fail (a failed READ skips the
    # WRITE; the driver may write zero current on failing cycles), and the loop's safe command
    # when it gives up, which the servo still executes: every write after the silence is 0 mA,
    # and the last one comes at the failure, max_failures read-write cycles into the silence.
    after = [(t, ma) for t, ma in rows if t > s["silent"] + 0.05]
    assert after, f"no Goal Torque write after the silence ({s['steps']} steps ran): {rows[-5:]}"
    assert all(ma == 0.0 for _, ma in after), after
    last = after[-1][0]
    assert last > s["silent"] + 0.5 * s["max_failures"] * 0.010, (after, s)
    assert abs(last - s["failed"]) < 1.0, (after, s)


def test_telemetry_at_close_counts_the_failing_cycle(silent_servo):
    assert isinstance(silent_servo["error"], DeviceError)
    n = silent_servo["max_failures"]
    assert f"for {n} consecutive reads" in str(silent_servo["error"])
    assert silent_servo["telemetry"]["dxl"]["consecutive_failures"] == n


# -- 4. the env process killed ------------------------------------------------------------------
ENV_SCRIPT = """
import json
import sys

from taskforge.config import load_task
from taskforge.env import TimedEnv

if __name__ == "__main__":
    path, action = sys.argv[1], float(sys.argv[2])
    task = load_task("dxl_reacher", [f"task.devices.dxl.transport=serial://{path}",
                                     "task.timing.episode=60.0"])
    env = TimedEnv(task, clock="wall")
    env.reset(seed=0)
    for _ in range(5):
        env.step([action])
    rt = env.runtime
    print("stepping", json.dumps({"pids": rt.pids, "shm": rt.channel_names}), flush=True)
    for _ in range(1400):  # bounded: ends by itself within the 60 s episode
        env.step([action])
    env.close()
"""


def test_env_process_killed_the_loop_commands_zero_current_and_exits(tmp_path):
    script, log = tmp_path / "env_child.py", tmp_path / "server.csv"
    script.write_text(ENV_SCRIPT)
    server_args = ["--log", str(log), "--position-deg", "-75"]
    errfile = tmp_path / "child.err"
    with serve_subprocess(server_args) as (path, _server), open(errfile, "wb") as err:
        child = subprocess.Popen([sys.executable, str(script), path, str(HOLD)], cwd=tmp_path,
                                 stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err,
                                 start_new_session=True)
        OWNER_PIDS.add(child.pid)
        loop_pids: list[int] = []
        try:
            line = read_line(child.stdout, timeout=60.0)
            assert line.startswith("stepping"), (line, errfile.read_text())
            meta = json.loads(line.split(" ", 1)[1])
            loop_pids, shm = meta["pids"], meta["shm"]
            assert len(loop_pids) == 1 and loop_pids[0] in children(child.pid)
            family = descendants(child.pid)  # the loop and multiprocessing's resource tracker
            # 50 mA is being written every read-write cycle
            assert wait_for(lambda: sum(ma == HOLD_MA for _, ma in read_log(log)) >= 10, 10.0)
            time.sleep(0.2)  # mid-episode
            killed = monotonic()
            child.send_signal(signal.SIGKILL)
            child.wait(5.0)
            assert wait_for(lambda: pid_gone(loop_pids[0]), timeout=5.0), "the loop kept running"
            assert wait_for(lambda: all(pid_gone(p) for p in family), timeout=5.0), family
            rows = read_log(log)
            before = [ma for t, ma in rows if t <= killed]
            assert before[-1] == HOLD_MA
            zeros = [t for t, ma in rows if t > killed and ma == 0.0]
            assert zeros, f"no zero current after the kill: {rows[-5:]}"
            assert zeros[0] - killed < 0.5  # bench/faults.py measures it (target 100 ms)
            assert all(ma == 0.0 for t, ma in rows if t >= zeros[0])
            # the orphaned loop unlinked its channel
            assert wait_for(lambda: not any(os.path.exists(SHM_DIR / n) for n in shm), 5.0)
        finally:
            kill_group(child)
            child.stdout.close()
            for pid in loop_pids:
                if not pid_gone(pid):
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)


# -- 5. the first observation after a reset -----------------------------------------------------
def test_first_observation_is_newer_than_the_reset():
    env = TimedEnv(load_task("dxl_reacher"), clock="wall")
    rng = np.random.default_rng(1)
    try:
        for seed in range(3):
            called = monotonic()
            _, info = env.reset(seed=seed)
            age = info["packet_age"]["dxl"]
            # the observation instant is one action cycle after the reset's end: a packet younger
            # than one cycle was received after the reset procedure (and the re-phase) ended
            assert -0.005 < age < A, info
            observed_at = env._state.now
            assert observed_at - age > called  # the packet is not one from before the reset
            for _ in range(5):  # move away a little: the next reset's move has work to do
                env.step(rng.uniform(-1.0, 1.0, 1))
    finally:
        env.close()


def test_device_loop_killed_the_env_commands_zero_current(tmp_path):
    """A device loop that dies without its safe command (SIGKILL): the env process opens the
    port itself and writes zero current before reporting the DeviceError."""
    log = tmp_path / "server.csv"
    with serve_subprocess(["--log", str(log), "--position-deg", "-75"]) as (path, _proc):
        env = TimedEnv(wire_task(path), clock="wall")
        try:
            env.reset(seed=0)
            for _ in range(10):
                env.step([HOLD])
            assert read_log(log)[-1][1] != 0.0
            (loop,) = env.runtime.pids
            os.kill(loop, signal.SIGKILL)
            killed = monotonic()
            with pytest.raises(DeviceError, match="safe state commanded from the env process"):
                while monotonic() < killed + 5.0:  # bounded
                    env.step([HOLD])
            assert wait_for(lambda: read_log(log)[-1][1] == 0.0, timeout=2.0)
        finally:
            env.close()
