"""Watchdogs on the wall clock, per robot: from a process death (or a hung agent) to the safe
command at the device, as the protocol-speaking simulator server records it.

Robots: ``dxl`` (MX-64 pty server, ``--log``: one ``t,goal_ma`` line per Goal Torque write; safe:
0 mA), ``ur5`` (in-process ``UR5Server`` on loopback TCP, ``received``: every program line with its
arrival time; safe: ``stopj``), ``create2`` (Create 2 pty server, ``--log``: ``t,command,args``
per command; safe: Drive Direct (0, 0)). Every time is ``time.monotonic()``, the same clock in
every process; a read-write cycle is the device's ``rw_cycle`` (10, 8, 15 ms).

Cases (each printed with worst and median, in ms and in read-write cycles):

1. ``env killed``: the env process (a child that owns the TimedEnv and steps a non-safe action:
   DXL 50 mA, UR5 speedj, Create 2 Drive Direct (75, -75)) is SIGKILLed. Measured from the
   instant just before ``kill()`` in this process to the arrival of the first safe command at
   the server after it (the orphaned device loop's ``send_safe``). Also counted: non-safe
   commands that still arrived after the kill.
2. ``loop killed``: the device-loop process is SIGKILLed while the env (this process) steps the
   same action. Measured: kill -> the env's DeviceError (its next step), kill -> the first safe
   command at the device (the env process's rescue: it opens the device itself), and what the
   device did in between (the last command it got and for how long it was held; for the UR5 the
   simulated arm's speed, stop time and protective stops, sampled in this process).
3. ``agent hung``: the env process alive but not stepping. Measured from the send time of the
   last command (its timestamp in the shared channel, what the loop compares with
   ``command_timeout``) to the first safe command at the device; reported minus the configured
   ``command_timeout`` (the task file's) as the watchdog's overshoot. Each trial starts a fresh
   episode, and the DXL holds 10 mA (at 50 mA its horn reaches the position limit within the
   timeout, where the safety filter's own 0 mA would pass for the watchdog's).
4. ``agent killed``: the agent runs in the env process (``taskforge run`` steps the agent and the
   env in one process; only the device loops are processes of their own), so an agent death is
   an env death; but a learning agent's process is a heavy one (torch, stable-baselines3), whose
   kernel teardown takes 8-25 ms before its pipes close and its children are re-parented. This
   case is case 1 with the study's PPO agent (``agent=ppo``, its default hyper-parameters)
   built in the env process and choosing every action (``--agent-trials`` trials).

Cases 1 and 4 also print, from the orphaned loop's line on the env's stderr, how the loop saw
the death (``lifeline``: the robust mutex of :class:`~taskforge.runtime.device_loop.LifeLine`;
``sentinel``; ``getppid``) and kill -> seen; and the non-safe commands that reached the device
after its first safe command (the gate's guarantee: always 0). "Non-safe after the kill" counts
by the server's arrival time, so it includes a command the loop wrote before it could know (the
kernel's notice takes ~0.2-0.4 ms) or one already on its way at the kill. The load (``uptime``)
is printed at the start and the end: on a shared machine, a disturbed run should be repeated.

Usage: python bench/watchdogs.py [--trials 20] [--other-trials 5] [--agent-trials 20]
       [--robots dxl,ur5,create2] [--cases 1,2,3,4] [--without-lifeline]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

import taskforge.devices.create2.device  # noqa: F401 - registers the create2 device type
from taskforge.compose import compose_task
from taskforge.config import load_task
from taskforge.devices.create2.server import serve_subprocess as serve_create2
from taskforge.devices.dxl.server import serve_subprocess as serve_dxl
from taskforge.devices.ur.device import Q_REF
from taskforge.devices.ur.server import UR5Server
from taskforge.env import TimedEnv
from taskforge.errors import DeviceError

ROBOTS = ("dxl", "ur5", "create2")
DEVICE = {"dxl": "dxl", "ur5": "ur5", "create2": "create2"}
RW = {"dxl": 0.010, "ur5": 0.008, "create2": 0.015}
ACTION = {"dxl": [0.5], "ur5": [0.3, 0.0], "create2": [0.5, -0.5]}
#: Case 3's held action: at 50 mA the DXL horn reaches its position limit before the timeout,
#: and the safety filter's 0 mA there would pass for the watchdog's safe command.
HUNG_ACTION = {**ACTION, "dxl": [0.1]}
WHAT = {"dxl": "50 mA -> 0 mA", "ur5": "speedj -> stopj", "create2": "drive (75,-75) -> (0,0)"}
CREATE_TASK = """
name: Create-Watchdog-Bench
description: Drive Direct, spinning in place (watchdog benchmark).
timing: {action_cycle: 0.060, episode: 600.0}
devices:
  create2:
    type: create2
    transport: sim
    boot_wait_s: 0.0
    command_timeout: 0.5
    limits: {speed_mm_s: 150}
actions:
  - {device: create2, command: right_mm_s, range: [-150, 150]}
  - {device: create2, command: left_mm_s, range: [-150, 150]}
observations:
  - {type: device_field, device: create2, field: light_bump_left}
  - {type: previous_action}
terminations:
  - {type: time_limit}
"""


# -- tasks and device records -----------------------------------------------------------------
def make_task(robot: str, addr: str):
    if robot == "dxl":
        return load_task("dxl_reacher", [f"task.devices.dxl.transport=serial://{addr}",
                                         "task.timing.episode=600.0"])
    if robot == "ur5":
        port, dash = addr.split(",")
        return load_task("ur_reacher_2", [
            "task.devices.ur5.host=127.0.0.1", f"task.devices.ur5.port={port}",
            f"task.devices.ur5.dashboard_port={dash}", "task.timing.episode=600.0",
            "task.reset.1.duration_s=0.1", "task.reset.2.duration_s=0.3"])
    data = yaml.safe_load(CREATE_TASK)
    data["devices"]["create2"]["transport"] = f"serial://{addr}"
    return compose_task(data)


class Device:
    """A running simulator server of one robot and its command record: ``events()`` gives
    ``(t, kind, connection)`` with kind "safe", "drive" (the non-safe command) or "other"."""

    def __init__(self, robot: str, tmp: Path):
        self.robot, self.log = robot, tmp / f"{robot}.log"
        self._stack = contextlib.ExitStack()
        self.server: UR5Server | None = None
        if robot == "ur5":
            self.server = UR5Server(q0=Q_REF)
            self.server.start()
            self._stack.callback(self.server.stop)
            self.addr = f"{self.server.ports[0]},{self.server.ports[1]}"
        elif robot == "dxl":
            self.addr, _ = self._stack.enter_context(
                serve_dxl(["--log", str(self.log), "--position-deg", "-75"]))
        else:
            self.addr, _ = self._stack.enter_context(serve_create2(
                ["--log", str(self.log), "--x", "0.45", "--heading-deg", "90"]))

    def close(self) -> None:
        self._stack.close()

    def events(self) -> list[tuple[float, str, int]]:
        out: list[tuple[float, str, int]] = []
        if self.robot == "ur5":
            for t, s, conn in list(self.server.received):
                kind = ("safe" if s.kind == "stopj" else
                        "drive" if s.kind == "speedj" and any(s.q) else "other")
                out.append((t, kind, conn))
            return out
        if not self.log.exists():
            return out
        for line in self.log.read_text().splitlines():
            parts = line.split(",")
            with contextlib.suppress(ValueError, IndexError):
                if self.robot == "dxl":
                    t, ma = float(parts[0]), float(parts[1])
                    out.append((t, "safe" if ma == 0.0 else "drive", 0))
                elif parts[1] == "drive_direct":
                    args = tuple(int(v) for v in parts[2:])
                    out.append((float(parts[0]), "safe" if args == (0, 0) else "drive", 0))
        return out


def first_safe_after(events, t: float) -> tuple[float | None, int]:
    """(time of the first safe command after ``t``, non-safe commands that arrived before it)."""
    drives = 0
    for te, kind, _ in events:
        if te <= t:
            continue
        if kind == "safe":
            return te, drives
        drives += kind == "drive"
    return None, drives


def drives_after(events, t: float | None) -> int:
    """Non-safe commands that arrived after ``t`` (the first safe command after a death)."""
    return 0 if t is None else sum(kind == "drive" for te, kind, _ in events if te > t)


def last_before(events, t: float) -> str | None:
    kinds = [k for te, k, _ in events if te <= t]
    return kinds[-1] if kinds else None


# -- processes --------------------------------------------------------------------------------
def read_line(stream, timeout: float) -> str:
    fd, data, end = stream.fileno(), b"", time.monotonic() + timeout
    while b"\n" not in data:
        left = end - time.monotonic()
        if left <= 0 or not select.select([fd], [], [], left)[0]:
            break
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        data += chunk
    return data.split(b"\n", 1)[0].decode(errors="replace")


def pid_gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (FileNotFoundError, ProcessLookupError):
        return True


def wait_for(pred: Callable[[], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


def _kill(pid: int) -> None:
    if not pid_gone(pid):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(pid, signal.SIGKILL)


def ppo_agent(env: TimedEnv):
    """The study's PPO agent (stable-baselines3, torch), as ``taskforge run agent=ppo`` builds
    it in the env process."""
    from taskforge.params import build_params
    from taskforge.registry import REGISTRY
    from taskforge.run import agent_spec

    cls = REGISTRY.get("agent", "ppo", "agent.type")
    return cls(build_params(cls.Params, {}, "agent", reserved=("type",)), agent_spec(env), seed=0)


def env_child(robot: str, addr: str, agent_kind: str = "fixed", lifeline: str = "1") -> None:
    """The env process of cases 1 and 4: step the non-safe action (or the PPO agent's) until
    killed (bounded). ``lifeline`` "0": without the robust-mutex life line (the ablation of
    ``--without-lifeline``: the loops see the death by the sentinel or getppid only)."""
    if lifeline == "0":
        import taskforge.runtime.wall as wall

        wall.LifeLine.create = staticmethod(lambda n: None)
    env = TimedEnv(make_task(robot, addr), clock="wall")
    try:
        agent = ppo_agent(env) if agent_kind == "ppo" else None
        obs, info = env.reset(seed=0)
        if agent is not None:
            agent.reset(obs, info)

        def step():
            nonlocal obs, info
            action = ACTION[robot] if agent is None else agent.act(obs, info)
            obs, _, _, _, info = env.step(action)

        for _ in range(5):
            step()
        print("stepping", json.dumps({"pids": env.runtime.pids}), flush=True)
        end = time.monotonic() + 60.0
        while time.monotonic() < end:
            step()
    finally:
        env.close()


def loop_report(text: str) -> tuple[str | None, float | None]:
    """(how, monotonic time) from the orphaned loop's stderr line, or (None, None)."""
    for line in text.splitlines():
        if "died, seen by " in line:
            with contextlib.suppress(ValueError, IndexError):
                how = line.split("seen by ", 1)[1].split()[0]
                return how, float(line.split("at monotonic ", 1)[1].split(";")[0])
    return None, None


# -- 1. the env process killed ------------------------------------------------------------------
def env_killed(dev: Device, trials: int, rng: np.random.Generator,
               agent_kind: str = "fixed", lifeline: bool = True) -> list[dict]:
    out = []
    for k in range(trials):
        err_path = dev.log.with_name(f"{dev.robot}_env_{agent_kind}_{k}.err")
        with open(err_path, "wb") as err:
            child = subprocess.Popen(
                [sys.executable, __file__, "--env-child", dev.robot, dev.addr, agent_kind,
                 str(int(lifeline))],
                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err,
                start_new_session=True)  # fmt: skip
        loops: list[int] = []
        try:
            line = read_line(child.stdout, 120.0)
            if not line.startswith("stepping"):
                raise RuntimeError(f"{dev.robot} env child did not start: {line!r}")
            loops = json.loads(line.split(" ", 1)[1])["pids"]
            time.sleep(rng.uniform(0.1, 0.4))  # mid-episode, at a random phase of the cycle
            t_kill = time.monotonic()
            child.send_signal(signal.SIGKILL)
            child.wait(5.0)
            exited = wait_for(lambda pids=loops: all(pid_gone(p) for p in pids), 5.0)
            time.sleep(0.1)
            ev = dev.events()
            t_safe, drives = first_safe_after(ev, t_kill)
            tail = ""
            if t_safe is None:  # a miss: look again later, and keep what the device got
                time.sleep(1.0)
                ev = dev.events()
                t_safe, drives = first_safe_after(ev, t_kill)
                tail = " ".join(f"{(te - t_kill) * 1e3:+.1f}:{k}" for te, k, _ in ev[-6:])
            how, seen = loop_report(err_path.read_text(errors="replace"))
            out.append({"delay": None if t_safe is None else t_safe - t_kill,
                        "drives_after": drives, "before": last_before(ev, t_kill),
                        "drives_after_safe": drives_after(ev, t_safe),
                        "late": [te - t_kill for te, kind, _ in ev if kind == "drive"
                                 and te > t_kill and (t_safe is None or te < t_safe)],
                        "seen_by": how, "seen": None if seen is None else seen - t_kill,
                        "loop_exited": exited, "tail": tail})
        finally:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(child.pid, signal.SIGKILL)
            with contextlib.suppress(Exception):
                child.wait(5.0)
            for pid in loops:
                _kill(pid)
            child.stdout.close()
    return out


# -- 2. the device loop killed ------------------------------------------------------------------
class ArmSampler:
    """Samples the simulated UR5's joint speed (max |qd|) and protective stops every ~2 ms."""

    def __init__(self, server: UR5Server):
        self.server, self.rows = server, []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            with self.server.lock:
                m = self.server.model
                row = (time.monotonic(), max(abs(v) for v in m.qd), m.protective_stops)
            self.rows.append(row)
            time.sleep(0.002)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def loop_killed(dev: Device, trials: int) -> list[dict]:
    out = []
    for _ in range(trials):
        env = TimedEnv(make_task(dev.robot, dev.addr), clock="wall")
        sampler = None
        loop = None
        try:
            env.reset(seed=0)
            for _ in range(10):
                env.step(ACTION[dev.robot])
            (loop,) = env.runtime.pids
            if dev.server is not None:
                sampler = ArmSampler(dev.server)
                time.sleep(0.02)
            t_kill = time.monotonic()
            os.kill(loop, signal.SIGKILL)
            message, t_err = "no DeviceError within 5 s", None
            try:
                while time.monotonic() < t_kill + 5.0:
                    env.step(ACTION[dev.robot])
            except DeviceError as exc:
                t_err, message = time.monotonic(), str(exc)
        finally:
            env.close()
            if loop is not None:
                _kill(loop)
        time.sleep(0.3)
        if sampler is not None:
            sampler.stop()
        ev = dev.events()
        t_safe, drives = first_safe_after(ev, t_kill)
        r = {"detect": None if t_err is None else t_err - t_kill,
             "delay": None if t_safe is None else t_safe - t_kill, "drives_after": drives,
             "before": last_before(ev, t_kill), "rescued": "commanded from the env" in message,
             "message": message}
        if dev.robot == "ur5":
            conns = [c for te, k, c in ev if te <= t_kill]
            r["rescue_new_connection"] = bool(
                conns and any(c > conns[-1] for te, k, c in ev if te > t_kill and k == "safe"))
        if sampler is not None:
            rows = [x for x in sampler.rows if x[0] >= t_kill]
            still = next((t for t, v, _ in rows if v < 1e-9), None)
            r["speed_at_kill"] = rows[0][1] if rows else None
            r["still_after"] = None if still is None else still - t_kill
            r["speed_at_safe"] = (next((v for t, v, _ in rows if t >= t_safe), None)
                                  if t_safe is not None else None)
            r["protective_stops"] = rows[-1][2] - rows[0][2] if rows else 0
        out.append(r)
    return out


# -- 3. the agent hung ------------------------------------------------------------------------
def agent_hung(dev: Device, trials: int) -> tuple[float, list[dict]]:
    task = make_task(dev.robot, dev.addr)
    timeout = task.devices[DEVICE[dev.robot]].params.command_timeout
    out = []
    env = TimedEnv(task, clock="wall")
    try:
        for k in range(trials):
            # A fresh episode per trial: driven on for long, the DXL reaches its position limit,
            # where its safety filter zeroes the current, and such a 0 mA would pass for the
            # watchdog's safe command.
            env.reset(seed=k)
            for _ in range(10):
                env.step(HUNG_ACTION[dev.robot])
            t_cmd = env.runtime._channel(0).read_command()[1]  # the loop's reference
            time.sleep(timeout + 0.3)  # hung: alive, not stepping
            ev = dev.events()
            t_safe, drives = first_safe_after(ev, t_cmd)
            out.append({"delay": None if t_safe is None else t_safe - t_cmd,
                        "drives_after": drives})
    finally:
        env.close()
    return timeout, out


# -- printing ---------------------------------------------------------------------------------
def summary(values: list[float | None], rw: float) -> str:
    seen = [v for v in values if v is not None]
    missed = len(values) - len(seen)
    if not seen:
        return f"NOT SEEN in {len(values)} trials"
    worst, med = max(seen), float(np.median(seen))
    return (f"worst {worst * 1e3:7.1f} ms = {worst / rw:5.2f} cycles; median {med * 1e3:7.1f} ms"
            f" = {med / rw:5.2f} cycles" + (f"; MISSED {missed}" if missed else ""))


def print_killed(title: str, res: list[dict], rw: float) -> None:
    """The lines of cases 1 and 4."""
    print(f"{title} ({len(res)} trials): kill -> first safe command at the device")
    print(f"   {summary([r['delay'] for r in res], rw)}")
    within = sum(r["delay"] is not None and r["delay"] <= 2 * rw for r in res)
    print(f"   within 2 cycles: {within}/{len(res)}; non-safe commands after the kill: max "
          f"{max(r['drives_after'] for r in res)} (in {sum(r['drives_after'] > 0 for r in res)} "
          f"trials), after the first safe one: max {max(r['drives_after_safe'] for r in res)}; "
          f"driving at the kill: {sum(r['before'] == 'drive' for r in res)}/{len(res)}; "
          f"loop exited: {sum(r['loop_exited'] for r in res)}/{len(res)}")
    means = sorted({str(r["seen_by"]) for r in res})
    counts = ", ".join(f"{m} {sum(str(r['seen_by']) == m for r in res)}" for m in means)
    print(f"   kill -> seen by the loop: {summary([r['seen'] for r in res], rw)} ({counts})")
    print("   [ms] " + " ".join("miss" if r["delay"] is None else f"{r['delay'] * 1e3:.1f}"
                              for r in res))
    for k, r in enumerate(res):
        if r["late"]:
            seen = "?" if r["seen"] is None else f"{r['seen'] * 1e3:+.2f}"
            print(f"   trial {k}: non-safe command(s) arrived at "
                  + ", ".join(f"{x * 1e3:+.2f}" for x in r["late"])
                  + f" ms from the kill; the loop saw the death at {seen} ms")
        if r["tail"]:
            print(f"   trial {k}: no safe command within 0.1 s of the loop's exit; last "
                  f"commands at the device [ms from the kill]: {r['tail']}")


def load() -> str:
    """The 1, 5 and 15 minute load averages (``uptime``)."""
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=20, help="trials of case 1 per robot")
    ap.add_argument("--other-trials", type=int, default=5, help="trials of cases 2 and 3")
    ap.add_argument("--robots", default=",".join(ROBOTS))
    ap.add_argument("--agent-trials", type=int, default=20, help="trials of case 4 per robot")
    ap.add_argument("--cases", default="1,2,3,4")
    ap.add_argument("--without-lifeline", action="store_true",
                    help="cases 1 and 4 without the robust-mutex life line (ablation)")
    ap.add_argument("--env-child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.env_child:
        env_child(*args.env_child)
        return
    robots = [r for r in args.robots.split(",") if r]
    cases = set(args.cases.split(","))
    rng = np.random.default_rng(0)
    lifeline = not args.without_lifeline
    ablated = "" if lifeline else " [WITHOUT the life line]"
    t_start = time.monotonic()
    print(f"load average at the start: {load()} ({os.cpu_count()} cores)", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for robot in robots:
            rw = RW[robot]
            print(f"== {robot} (read-write cycle {rw * 1e3:g} ms; {WHAT[robot]})", flush=True)
            dev = Device(robot, Path(tmp))
            try:
                if "1" in cases:
                    res = env_killed(dev, args.trials, rng, lifeline=lifeline)
                    print_killed(f"1. env process SIGKILLed{ablated}", res, rw)
                if "4" in cases and args.agent_trials > 0:
                    res = env_killed(dev, args.agent_trials, rng, "ppo", lifeline)
                    print_killed(f"4. agent killed (the env process, running the PPO agent) "
                                 f"SIGKILLed{ablated}", res, rw)
                if "2" in cases:
                    res = loop_killed(dev, args.other_trials)
                    print(f"2. device loop SIGKILLed ({len(res)} trials)")
                    print(f"   kill -> env DeviceError:  {summary([r['detect'] for r in res], rw)}")
                    print(f"   kill -> safe at device:   {summary([r['delay'] for r in res], rw)}")
                    print(f"   driving at the kill: {sum(r['before'] == 'drive' for r in res)}/"
                          f"{len(res)}; non-safe commands after the kill: max "
                          f"{max(r['drives_after'] for r in res)}; rescued by the env: "
                          f"{sum(r['rescued'] for r in res)}/{len(res)}")
                    if robot == "ur5":
                        for r in res:
                            still = r["still_after"]
                            print(f"   arm {r['speed_at_kill'] or 0:.3f} rad/s at the kill, "
                                  f"{r['speed_at_safe'] or 0:.3f} when stopj arrived, still "
                                  f"after {'never' if still is None else f'{still * 1e3:.0f} ms'}"
                                  f"; protective stops {r['protective_stops']}; stopj on a new "
                                  f"connection: {r['rescue_new_connection']}")
                    print(f"   message: {res[0]['message']}")
                if "3" in cases:
                    timeout, res = agent_hung(dev, args.other_trials)
                    over = [None if r["delay"] is None else r["delay"] - timeout for r in res]
                    print(f"3. agent hung ({len(res)} trials, command_timeout {timeout:g} s): "
                          f"last command sent -> safe at device, minus the timeout")
                    print(f"   overshoot {summary(over, rw)}")
                    print("   [ms] " + " ".join("miss" if r["delay"] is None
                                                else f"{r['delay'] * 1e3:.1f}" for r in res))
            finally:
                dev.close()
    print(f"load average at the end: {load()}")
    print(f"total {time.monotonic() - t_start:.0f} s")


if __name__ == "__main__":
    main()
