"""Wall-clock timing of DXL-Reacher through the MX-64 protocol server on a virtual serial port.

Runs the task with a trivial agent (zero action) for ``--steps`` steps on the wall clock: the real
pyserial driver in its own device process talks Protocol 1.0 to the simulator's pty server, and
the env keeps the fixed-phase 40 ms schedule. Prints:

* cycle time error |actual - action cycle|: p50 / p99 / max, and the mean cycle (drift);
* missed cycles;
* newest-packet age at each observation: p50 / p99 / max;
* CPU seconds per wall second of the env process and the device loop(s) together, and of the
  simulator server separately (read from /proc, Linux only).

Episode resets are excluded from the cycle statistics (the reset procedure runs between
episodes; its first cycle starts a fresh schedule), unless ``--episode`` makes episodes long.

The device loops take SCHED_FIFO priority when permitted; the env process keeps its own: run
``chrt -f 5 python bench/timing.py`` to measure a real-time env (the figure a robot should see).

Usage: python bench/timing.py [--steps 1500] [--task dxl_reacher]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from taskforge.config import load_task
from taskforge.env import TimedEnv


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def children_of(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
            if ppid == pid:
                out.append(int(entry))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--task", default="dxl_reacher")
    ap.add_argument("--episode", type=float, default=None,
                    help="episode length in s (default: the task's; resets are excluded)")
    args = ap.parse_args()

    overrides = [] if args.episode is None else [f"task.timing.episode={args.episode}"]
    task = load_task(args.task, overrides)
    env = TimedEnv(task, clock="wall")
    dt = task.timing.action_cycle
    cycles, ages, missed = [], [], 0
    try:
        env.reset(seed=0)
        loops = list(env.runtime.pids)
        others = [p for p in children_of(os.getpid()) if p not in loops]
        action = np.zeros(env.action_space.shape, dtype=np.float32)
        env_cpu0, loop_cpu0 = cpu_seconds(os.getpid()), sum(map(cpu_seconds, loops))
        sim_cpu0, wall0 = sum(map(cpu_seconds, others)), time.monotonic()
        first = True
        for _ in range(args.steps):
            _, _, term, trunc, info = env.step(action)
            if not first:
                cycles.append(info["cycle"])
            first = False
            ages.append(max(info["packet_age"].values()))
            missed += info["missed"]
            if term or trunc:
                env.reset()
                first = True
        wall = time.monotonic() - wall0
        env_cpu = cpu_seconds(os.getpid()) - env_cpu0
        loop_cpu = sum(map(cpu_seconds, loops)) - loop_cpu0
        sim_cpu = sum(map(cpu_seconds, others)) - sim_cpu0
        telemetry = env.runtime.telemetry()
    finally:
        env.close()

    err = np.abs(np.asarray(cycles) - dt) * 1e3
    ages_ms = np.asarray(ages) * 1e3
    print(f"{task.name} on the wall clock through the pty protocol server, zero agent, "
          f"{args.steps} steps ({len(cycles)} cycles measured, resets excluded)")
    print(f"  cycle |actual - {dt * 1e3:g} ms|: p50 {np.percentile(err, 50):.4f} ms, "
          f"p99 {np.percentile(err, 99):.4f} ms, max {err.max():.4f} ms")
    print(f"  mean cycle {np.mean(cycles) * 1e3:.6f} ms "
          f"(drift {abs(np.mean(cycles) - dt) * 1e6:.3f} us per cycle)")
    print(f"  missed cycles: {missed}")
    print(f"  newest-packet age at observation: p50 {np.percentile(ages_ms, 50):.3f} ms, "
          f"p99 {np.percentile(ages_ms, 99):.3f} ms, max {ages_ms.max():.3f} ms")
    print(f"  CPU per wall second: env + device loop {(env_cpu + loop_cpu) / wall:.3f} "
          f"(env {env_cpu / wall:.3f}, loop {loop_cpu / wall:.3f}); "
          f"simulator server {sim_cpu / wall:.3f}")
    print(f"  device counters: {telemetry}")


if __name__ == "__main__":
    main()
