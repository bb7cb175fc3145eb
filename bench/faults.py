"""Faults on the Dynamixel path, measured: corruption, a lost servo, a dead env process.

Sections (each prints its figures):

1. corruption at the driver: the MX-64 protocol server flips bits in its replies at a rate; the
   real ``DxlDriver`` reads the block N times. Every reply is logged by the server as built and
   as sent, so each packet the driver accepted is checked against what the servo really said:
   corrupted replies, those that still pass the 1-byte checksum, and corrupt packets accepted.
2. a whole run on the wall clock with 1 % corrupted bytes: does it complete, and what was counted.
3. the servo lost mid-run (server killed; servo that stops answering): time from the fault to
   the ``DeviceError`` naming the port, and for the silent servo the time until zero current is
   written to it.
4. the env process killed (SIGKILL) mid-episode while commanding 50 mA: time until the device
   loop writes zero current to the servo, over several trials (the server logs every Goal Torque
   write with its monotonic time).

Usage: python bench/faults.py [--reads 20000] [--trials 5] [--steps 1000]
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from taskforge.config import load_task
from taskforge.devices.dxl import protocol as p1
from taskforge.devices.dxl.driver import DxlDriver
from taskforge.devices.dxl.server import DxlServer, serve_subprocess
from taskforge.env import TimedEnv
from taskforge.errors import DeviceError

HOLD_ACTION = 0.5  # 50 mA on DXL-Reacher


# -- 1. corruption at the driver ------------------------------------------------------------
def corruption_at_driver(rate: float, reads: int, seed: int = 1) -> dict:
    server = DxlServer(seed=seed, record_replies=True, position_rad=-1.0)
    path = server.start()
    driver = DxlDriver(path, dxl_id=1, timeout_s=0.005, max_failures=10**9)
    try:
        driver.open()  # set up on a clean line; what is measured is the cycle
        server.corrupt_rate = rate
        first = len(_block_replies(server))
        accepted = []
        for k in range(reads):
            current = 80.0 if (k // 50) % 2 else -80.0  # keep the horn moving
            accepted.append(driver.exchange((current,)) is not None)
        time.sleep(0.05)
        replies = _block_replies(server)[first:first + reads]
    finally:
        driver.close()
        server.stop()
    corrupted = [built != sent for built, sent in replies]
    passes = [c and _valid_block(sent) for c, (_, sent) in zip(corrupted, replies)]
    bad_accepted = sum(a and c for a, c in zip(accepted, corrupted))
    return {"rate": rate, "reads": reads, "corrupted": sum(corrupted),
            "pass_checksum": sum(passes), "accepted": sum(accepted),
            "corrupt_accepted": bad_accepted, "stats": dict(driver.stats)}


def _block_replies(server: DxlServer) -> list[tuple[bytes, bytes]]:
    with server.lock:
        log = list(server.reply_log or [])
    return [(b, s) for b, s in log if len(b) == 6 + 74]


def _valid_block(frame: bytes) -> bool:
    try:
        return len(p1.decode_status(frame).params) == 74
    except Exception:
        return False


# -- 2. a run with corruption -------------------------------------------------------------
def corrupted_run(steps: int) -> dict:
    task = load_task("dxl_reacher", ["task.devices.dxl.sim.corrupt_rate=0.01"])
    env = TimedEnv(task, clock="wall")
    rng = np.random.default_rng(0)
    episodes, outcome = 0, "completed"
    try:
        env.reset(seed=0)
        for _ in range(steps):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 1))
            if term or trunc:
                episodes += 1
                env.reset()
    except DeviceError as exc:
        outcome = f"stopped: {exc}"
    finally:
        env.close()
    return {"outcome": outcome, "episodes": episodes, "counters": env.last_telemetry["dxl"]}


# -- 3. the servo lost ----------------------------------------------------------------------
def servo_lost(kind: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "commands.csv"
        args = ["--log", str(log)] + (["--no-reply-after", "3.0"] if kind == "silent" else [])
        with serve_subprocess(args) as (path, proc):
            t_started = time.monotonic()  # the silent servo's clock starts with the server
            task = load_task("dxl_reacher", [f"task.devices.dxl.transport=serial://{path}"])
            env = TimedEnv(task, clock="wall")
            try:
                env.reset(seed=0)
                t_fault = t_started + 3.0 if kind == "silent" else None
                t_kill = time.monotonic() + 1.0
                while True:
                    if kind == "killed" and t_fault is None and time.monotonic() > t_kill:
                        t_fault = time.monotonic()
                        proc.send_signal(signal.SIGKILL)
                    _, _, term, trunc, _ = env.step([HOLD_ACTION])
                    if term or trunc:
                        env.reset()
            except DeviceError as exc:  # from a step or from a reset step's wait
                t_error, message = time.monotonic(), str(exc)
            finally:
                env.close()
        zero = _first_zero_after(log, t_fault) if kind == "silent" else None
    return {"fault": kind, "detect_s": t_error - t_fault, "names_port": path in message,
            "message": message, "zero_after_fault_s": zero}


def _first_zero_after(log: Path, t: float) -> float | None:
    for line in log.read_text().splitlines():
        ts, ma = (float(x) for x in line.split(","))
        if ts > t and ma == 0.0:
            return ts - t
    return None


# -- 4. the env process killed --------------------------------------------------------------
def env_killed(trials: int) -> list[float | None]:
    out = []
    for trial in range(trials):
        with tempfile.TemporaryDirectory() as tmp:
            log = Path(tmp) / "commands.csv"
            with serve_subprocess(["--log", str(log)]) as (path, _proc):
                child = subprocess.Popen(
                    [sys.executable, __file__, "--env-child", path],
                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                try:
                    line = child.stdout.readline()
                    if "stepping" not in line:
                        raise RuntimeError(f"env child did not start: {line!r}")
                    time.sleep(0.3 + 0.137 * trial)  # somewhere mid-episode
                    t_kill = time.monotonic()
                    child.send_signal(signal.SIGKILL)
                    child.wait(5)
                    time.sleep(0.5)
                    out.append(_first_zero_after(log, t_kill))
                finally:
                    if child.poll() is None:
                        child.kill()
                    child.stdout.close()
    return out


def _env_child(path: str) -> None:
    task = load_task("dxl_reacher", [f"task.devices.dxl.transport=serial://{path}",
                                     "task.timing.episode=60.0"])
    env = TimedEnv(task, clock="wall")
    env.reset(seed=0)
    print("stepping", flush=True)
    while True:
        env.step([HOLD_ACTION])


# -- main -----------------------------------------------------------------------------------
def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reads", type=int, default=20_000)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--env-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.env_child:
        _env_child(args.env_child)
        return

    print("1. corrupted replies at the driver (server flips bits per reply byte)")
    print("   rate   reads  corrupted  pass-checksum  accepted  corrupt-accepted  implausible")
    for rate in (0.01, 0.05):
        r = corruption_at_driver(rate, args.reads)
        print(f"   {rate:<5.2f} {r['reads']:6d} {r['corrupted']:10d} {r['pass_checksum']:14d}"
              f" {r['accepted']:9d} {r['corrupt_accepted']:17d} {r['stats']['implausible']:12d}")
    print(f"2. DXL-Reacher, wall clock, 1 % corrupted bytes, {args.steps} steps")
    r = corrupted_run(args.steps)
    c = r["counters"]
    print(f"   outcome: {r['outcome']}; episodes {r['episodes']}; packets ok {c.get('ok')}, "
          f"checksum errors {c.get('checksum_errors')}, implausible {c.get('implausible')}, "
          f"bad replies {c.get('bad_replies')}, timeouts {c.get('timeouts')}")
    print("3. servo lost mid-run")
    for kind in ("killed", "silent"):
        r = servo_lost(kind)
        zero = "n/a (port gone)" if r["zero_after_fault_s"] is None and kind == "killed" else (
            f"{r['zero_after_fault_s'] * 1e3:.1f} ms" if r["zero_after_fault_s"] is not None
            else "NOT SEEN")
        print(f"   {kind:6s}: DeviceError after {r['detect_s'] * 1e3:.1f} ms, names the port: "
              f"{r['names_port']}; zero current at the servo after {zero}")
        print(f"           {r['message']}")
    print(f"4. env process SIGKILLed while commanding 50 mA ({args.trials} trials)")
    lat = env_killed(args.trials)
    seen = [x for x in lat if x is not None]
    text = ", ".join("missed" if x is None else f"{x * 1e3:.1f}" for x in lat)
    print(f"   zero current at the servo after [ms]: {text}")
    if seen:
        print(f"   worst {max(seen) * 1e3:.1f} ms, median {np.median(seen) * 1e3:.1f} ms; "
              f"missed {len(lat) - len(seen)}")


if __name__ == "__main__":
    main()
