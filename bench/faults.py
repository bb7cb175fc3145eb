"""Every task through every fault, measured: what was corrupted, what got through, what the run did.

Part 1, corruption at the driver (every packet checked). The robot's protocol server corrupts
what it sends at a rate (``--fault corrupt=RATE``) and records every message as built and as
sent; the real driver runs ``--packets`` read-write cycles against it, and each packet the
driver accepted is compared with what the device really sent. Printed per robot: messages
corrupted, corrupted ones the format's own check would let through, packets accepted, corrupt
packets accepted (the figure that must be 0). The UR5's stream has no checksum: its driver reads
two connections and passes a message on only when both copies agree (the server corrupts each
copy on its own, as a link would); the ``x1 conn`` row, the consistency checks alone, is printed
for comparison and does not count toward the exit status.

Part 2, each task through each fault (a whole ``taskforge run`` on the wall clock, in this
process, with the device loop in its own process and the robot's server in a thread of this one).
The fault begins ``--at`` seconds after the driver first talks to the server; an episode
longer than ``2 * --run-s`` (the Create 2 tasks') is cut to ``--run-s``. Columns:

* ``corrupted``: messages the server corrupted; ``rejected``: packets the driver rejected and
  counted (checksum, framing, plausibility); ``lost``: timeouts, missed frames and the like;
* ``outcome``: ``completed``, or ``stopped:`` and the error the run failed with;
* ``detect``: from the fault's onset to its detection (the first rejected or lost packet
  counted, read from the device loop's shared counters every 2 ms; or the DeviceError);
* ``safe``: from the onset to the first safe command the device received (``-``: the run went on;
  for a fault that stops the run, this must be short);
* ``episodes``: rows in ``episodes.csv`` / episodes begun (equal: nothing lost).

Usage: python bench/faults.py [--tasks dxl_reacher,...] [--faults corrupt,drop,...]
       [--at 2.0] [--run-s 6.0] [--packets 5000]
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import math
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from taskforge.config import load_config
from taskforge.devices.faults import Fault, parse_fault
from taskforge.env import TimedEnv
from taskforge.errors import DeviceError, ResetFailed
from taskforge.run import execute, prepare

TASKS = ("dxl_reacher", "dxl_tracker", "ur_reacher_2", "ur_reacher_6", "create_mover",
         "create_docker")
#: a short burst of delay every second (a run should ride it out) and one long one (it should
#: stop, with the robot made safe)
LINK = ("corrupt=0.01", "drop=0.05", "delay=0.1/1", "delay=0.5", "disconnect", "silent")
#: packets the driver refused (bytes skipped while resyncing are not counted here)
REJECT_KEYS = ("checksum_errors", "bad_replies", "implausible", "protocol_errors", "bad_frames",
               "implausible_odometry", "late_replies")
LOST_KEYS = ("timeouts", "skipped", "missed_frames", "lost", "late", "retries", "disconnects",
             "reconnects")
#: counters of a device fault the driver saw (not losses: the device said so)
FAULT_KEYS = ("alarms", "protective_stops", "passive_transitions")


# -- robots -----------------------------------------------------------------------------------
@dataclass
class Robot:
    """How to serve one robot with faults, point a task at it and read what it received."""

    name: str
    device: str  #: the device key in the task files
    serve: Callable[[list[Fault]], contextlib.AbstractContextManager]  #: yields the server
    overrides: Callable[[object], list[str]]  #: the task overrides pointing at the server
    safe_times: Callable[[object], list[float]]  #: arrival times of safe commands
    device_faults: tuple[str, ...] = ()
    tasks: tuple[str, ...] = ()


@contextlib.contextmanager
def _started(server) -> Iterator:
    server.start()
    try:
        yield server
    finally:
        server.stop()


def _dxl() -> Robot:
    from taskforge.devices.dxl import server as mod

    def serve(faults):
        return _started(mod.DxlServer(faults=faults, seed=1))

    return Robot(
        "dxl", "dxl", serve,
        lambda s: [f"task.devices.dxl.transport=serial://{s.path}"],
        lambda s: [t for t, ma in list(s.commands) if ma == 0.0],
        tuple(mod.DEVICE_FAULTS), ("dxl_reacher", "dxl_tracker"))


def _ur5() -> Robot:
    from taskforge.devices.ur import server as mod

    def serve(faults):
        return _started(mod.UR5Server(faults=faults))

    def overrides(s):
        port, dash = s.ports
        # a run that meets a protective stop (a stalled link stops the simulated arm) gets it
        # unlocked over the dashboard after the controller's 5 s, instead of waiting 120 s for a
        # person at the pendant and failing its reset
        return ["task.devices.ur5.host=127.0.0.1", f"task.devices.ur5.port={port}",
                f"task.devices.ur5.dashboard_port={dash}",
                "task.devices.ur5.protective_stop.unlock=true"]

    def safe(s):
        return [t for t, script, _ in list(s.received)
                if script.kind == "stopj" or (script.kind == "speedj" and not any(script.q))]

    return Robot("ur5", "ur5", serve, overrides, safe, tuple(mod.DEVICE_FAULTS),
                 ("ur_reacher_2", "ur_reacher_6"))


def _create2() -> Robot:
    from taskforge.devices.create2 import protocol as oi
    from taskforge.devices.create2 import server as mod

    def serve(faults):
        return _started(mod.Create2Server(faults=faults, seed=1))

    def safe(s):
        return [t for t, c in list(s.commands)
                if (c.opcode == oi.DRIVE_DIRECT and tuple(c.args) == (0, 0))
                or c.opcode in (oi.STOP, oi.RESET)]

    return Robot("create2", "create2", serve,
                 lambda s: [f"task.devices.create2.transport=serial://{s.path}",
                            "task.devices.create2.boot_wait_s=0.0"],
                 safe, tuple(mod.DEVICE_FAULTS), ("create_mover", "create_docker"))


def robots() -> dict[str, Robot]:
    return {r.name: r for r in (_dxl(), _ur5(), _create2())}


# -- part 1: corruption at the driver, every packet checked ----------------------------------
@dataclass
class AtDriver:
    robot: str
    what: str
    sent: int
    corrupted: int
    pass_check: int | str  #: corrupted messages the format's own check (checksum) lets through
    accepted: int
    corrupt_accepted: int
    note: str = ""


def dxl_at_driver(rate: float, packets: int) -> AtDriver:
    """The real DxlDriver reads the control-table block ``packets`` times while the server
    corrupts its replies; each accepted block is compared with the reply as built."""
    from taskforge.devices.dxl import protocol as p1
    from taskforge.devices.dxl.driver import DxlDriver
    from taskforge.devices.dxl.server import DxlServer

    server = DxlServer(seed=1, record_replies=True, position_rad=-1.0)
    server.start()
    driver = DxlDriver(server.path, dxl_id=1, timeout_s=0.005, max_failures=10**9)
    accepted = []
    try:
        driver.open()  # set up on a clean line; what is measured is the cycle
        server.inject(Fault("corrupt", rate=rate))
        first = len(_block_replies(server))
        for k in range(packets):
            current = 80.0 if (k // 50) % 2 else -80.0  # keep the horn moving
            accepted.append(driver.exchange((current,)) is not None)
        time.sleep(0.05)
        replies = _block_replies(server)[first:first + packets]
    finally:
        driver.close()
        server.stop()
    corrupted = [built != sent for built, sent in replies]

    def passes(frame: bytes) -> bool:
        try:
            return len(p1.decode_status(frame).params) == 74
        except Exception:
            return False

    pass_check = sum(c and passes(sent) for c, (_, sent) in zip(corrupted, replies))
    bad = sum(a and c for a, c in zip(accepted, corrupted))
    stats = driver.stats
    return AtDriver("dxl", "74-byte block reads", len(replies), sum(corrupted), pass_check,
                    sum(accepted), bad, f"driver: checksum {stats['checksum_errors']}, "
                    f"implausible {stats['implausible']}, bad replies {stats['bad_replies']}, "
                    f"timeouts {stats['timeouts']}")


def _block_replies(server) -> list[tuple[bytes, bytes]]:
    with server.lock:
        log = list(server.reply_log or [])
    return [(b, s) for b, s in log if len(b) == 6 + 74 and s]


def create2_at_driver(rate: float, packets: int) -> AtDriver:
    """The real Create2Driver reads ``packets`` stream frames while the server corrupts them;
    each accepted frame is compared with the frames as built."""
    from taskforge.devices.create2.driver import Create2Driver
    from taskforge.devices.create2.server import Create2Server

    server = Create2Server(record_frames=True, seed=7)
    server.start()
    driver = Create2Driver(server.path, boot_wait_s=0.0)
    accepted, stopped = [], ""
    try:
        driver.open()
        server.inject(Fault("corrupt", rate=rate))
        for k in range(packets):
            try:
                driver.exchange((0.0, float(28 * (k % 5)), 28.0))
            except DeviceError as exc:  # the stream is unusable: the driver gives up, as it must
                stopped = f"; stopped after {k} frames: {exc.cause}"
                break
            accepted.append(driver.last_frame.raw)
        with server.lock:
            records = list(server.sent_frames)
    finally:
        driver.close()
        server.stop()
    built = {b for b, _ in records}
    corrupted = [(b, s) for b, s in records if b != s]
    passing = sum(sum(s) & 0xFF == 0 for _, s in corrupted)
    stats = driver.stats
    return AtDriver("create2", "127-byte stream frames", len(records), len(corrupted), passing,
                    len(accepted), sum(r not in built for r in accepted),
                    f"driver: checksum {stats['checksum_errors']}, copies disagreeing "
                    f"{stats['implausible']}, odometry out of bounds "
                    f"{stats['implausible_odometry']}, resyncs {stats['resyncs']}{stopped}")


def ur_at_driver(rate: float, packets: int, streams: int = 2) -> AtDriver:
    """The real UR5Driver (``streams`` connections, 2 by default) runs ``packets`` cycles of a
    moving arm against the UR5Server, which corrupts each connection's copy of every message on
    its own; every packet the driver passes on is compared, field by field, with the message the
    controller built at that controller time. The format has no checksum: with 2 connections a
    message is passed on only when both copies agree; with 1 only the consistency checks
    stand, and what they let through is counted as corrupt when off by more than a sensor's
    resolution (any difference at all in the note)."""
    from taskforge.devices.ur import commands as uc
    from taskforge.devices.ur import protocol as urp
    from taskforge.devices.ur.device import PACKET_FIELDS, UR5, UR5Params, packet_from_state
    from taskforge.devices.ur.driver import UR5Driver
    from taskforge.devices.ur.server import UR5Server

    p = UR5Params()
    server = UR5Server(q0=(1.5, -2.0, 1.4, -0.7, 1.6, 1.0), record_messages=4 * packets + 1000,
                       seed=11)
    server.start()
    port, dash = server.ports
    driver = UR5Driver("127.0.0.1", port, dash, settings=UR5(p, name="ur5").script_settings(),
                       policy=uc.ProtectiveStopPolicy(), silence_s=p.silence_s,
                       retries=p.reconnect.retries, retry_delay_s=p.reconnect.delay_s,
                       streams=streams)
    got, stopped = [], ""
    try:
        driver.open()
        first = len(server.sent_messages)
        server.inject(Fault("corrupt", rate=rate))
        for k in range(packets):
            speed = 0.1 if (k // 50) % 2 else -0.1  # keep the arm moving
            try:
                fields = driver.exchange(uc.speedj_command((speed, -speed, 0, 0, 0, speed)))
            except DeviceError as exc:  # no usable stream: the driver gives up, as it must
                stopped = f"; stopped after {k} cycles: {exc.cause}"
                break
            if fields is not None:
                got.append(fields)
        with server.lock:
            sent = list(server.sent_messages)[first:]
            copies = server.faults.counts["corrupted_messages"]
    finally:
        driver.close()
        server.stop()
    truth = {m.time: packet_from_state(m, "study") for m in map(urp.decode_message, sent)}
    wrong = material = 0
    for fields in got:
        right = truth.get(fields[-1])
        if right is None or fields != right:
            wrong += 1
            material += right is None or any(
                abs(a - b) > _UR_RESOLUTION.get(f.unit, 1e-4)
                for f, a, b in zip(PACKET_FIELDS, fields, right))
    st = driver.stats
    what = f"1060-byte msgs x{streams} conn" + ("s" if streams > 1 else "")
    note = (f"copies: {copies} of {len(sent) * streams} corrupted; driver: mismatched "
            f"{st['mismatched']}, unconfirmed {st['unconfirmed']}, inconsistent "
            f"{st['inconsistent']}, implausible {st['implausible']}, misframed "
            f"{st['misframed']}, reconnects {st['reconnects']}; accepted with any difference "
            f"{wrong}{stopped}")
    return AtDriver("ur5", what, len(sent), copies, "no checksum", len(got), material, note)


def ur_one_connection(rate: float, packets: int) -> AtDriver:
    """:func:`ur_at_driver` with ``streams=1``: the consistency checks alone (for comparison)."""
    return ur_at_driver(rate, packets, streams=1)


#: what a UR5 reading can be off by and still be the same reading (encoder: about 1e-5 rad)
_UR_RESOLUTION = {"rad": 1e-4, "rad/s": 1e-3, "m": 1e-4, "s": 1e-4}


def print_at_driver(r: AtDriver) -> None:
    print(f"  {r.robot:8s} {r.what:24s} {r.sent:7d} {r.corrupted:9d} {r.pass_check!s:>10} "
          f"{r.accepted:8d} {r.corrupt_accepted:16d}   {r.note}", flush=True)


# -- part 2: one run through one fault --------------------------------------------------------
@dataclass
class Probe:
    """Watches the run from outside: the env it uses, episodes begun, the first counted
    reject or loss after the fault (from the device loop's shared counters) and the time a
    step or reset first raised DeviceError."""

    episodes: int = 0
    env: TimedEnv | None = None
    error_at: float | None = None
    counters: list[tuple[float, dict]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)

    @contextlib.contextmanager
    def watching(self) -> Iterator[Probe]:
        real_reset, real_step, probe = TimedEnv.reset, TimedEnv.step, self

        def reset(env, **kw):
            probe.env = env
            try:
                out = real_reset(env, **kw)
            except DeviceError:
                probe.error_at = probe.error_at or time.monotonic()
                raise
            probe.episodes += 1
            return out

        def step(env, action):
            try:
                return real_step(env, action)
            except DeviceError:
                probe.error_at = probe.error_at or time.monotonic()
                raise

        TimedEnv.reset, TimedEnv.step = reset, step
        poller = threading.Thread(target=self._poll, daemon=True)
        poller.start()
        try:
            yield self
        finally:
            TimedEnv.reset, TimedEnv.step = real_reset, real_step
            self._stop.set()
            poller.join(2.0)

    def _poll(self) -> None:
        last = None
        while not self._stop.wait(0.002):
            env = self.env
            runtime = getattr(env, "_runtime", None) if env is not None else None
            if runtime is None:
                continue
            with contextlib.suppress(Exception):  # the runtime may be closing under us
                tele = runtime.telemetry()
                flat = {k: v for dev in tele.values() for k, v in dev.items()
                        if isinstance(v, (int, float))}
                snapshot = {k: flat.get(k, 0) for k in (*REJECT_KEYS, *LOST_KEYS, *FAULT_KEYS)}
                if snapshot != last:
                    self.counters.append((time.monotonic(), snapshot))
                    last = snapshot

    def first_change_after(self, t: float) -> float | None:
        """When a reject/loss counter first rose after ``t``."""
        before = None
        for ts, snap in self.counters:
            if ts <= t:
                before = snap
                continue
            if before is None or any(snap[k] > before.get(k, 0) for k in snap):
                return ts
            before = snap
        return None


@dataclass
class Row:
    task: str
    fault: str
    corrupted: int | str = "-"
    rejected: int | str = "-"
    lost: int | str = "-"
    outcome: str = ""
    detect_ms: float | None = None
    safe_ms: float | None = None
    logged: int = 0
    begun: int = 0


def run_once(robot: Robot, task: str, fault: Fault | None, run_s: float, tmp: Path) -> Row:
    label = str(fault) if fault is not None else "none"
    row = Row(task, label)
    with robot.serve([fault] if fault is not None else []) as server:
        overrides = [f"task={task}", "agent=random", "clock=wall", "seed=0", "progress=false",
                     "tensorboard=false", f"steps={_steps(task, run_s)}",
                     *_episode_cap(task, run_s), *robot.overrides(server)]
        prep = prepare(load_config(overrides))
        run_dir = tmp / f"{task}-{label}".replace("/", "_").replace("@", "_")
        # a fault can make every reset slow (a lifted Create 2 never docks): bound the run's
        # wall time with the Ctrl-C a user would press (the run ends its episode and saves)
        limit = threading.Timer(3 * run_s + 30.0, os.kill, (os.getpid(), signal.SIGINT))
        limit.daemon = True
        with Probe().watching() as probe:
            limit.start()
            try:
                summary = execute(prep, run_dir)
                row.outcome = summary["status"]
                if summary["status"] == "interrupted":
                    row.outcome += f" (the benchmark's limit of {3 * run_s + 30.0:g} s)"
            except DeviceError as exc:
                row.outcome = f"stopped: {exc.cause}"
            except ResetFailed as exc:  # a reset that could not bring the robot back: stopped
                row.outcome = f"stopped: reset failed: {exc}"
            except Exception as exc:  # a bug: show it, do not hide it in a table
                row.outcome = f"FAILED: {type(exc).__name__}: {exc}"
            finally:
                limit.cancel()
        time.sleep(0.2)  # the loop's safe command on its way out reaches the server
        onset = min((t for t, _ in server.faults.events), default=None)
        counts = server.faults.counts
        tele = _final_counters(run_dir)
    row.corrupted = counts.get("corrupted_messages", 0)
    row.rejected = sum(tele.get(k, 0) for k in REJECT_KEYS)
    row.lost = sum(tele.get(k, 0) for k in LOST_KEYS)
    row.logged, row.begun = _rows(run_dir / "episodes.csv"), probe.episodes
    if onset is not None:
        detected = [t for t in (probe.first_change_after(onset), probe.error_at) if t]
        row.detect_ms = (min(detected) - onset) * 1e3 if detected else None
        if row.outcome.startswith("stopped"):
            safe = [t for t in robot.safe_times(server) if t >= onset]
            row.safe_ms = (safe[0] - onset) * 1e3 if safe else math.inf
            if not safe and fault.kind == "disconnect":
                row.safe_ms = None
                row.outcome += " [the link is gone: no command can reach the device]"
    elif fault is not None:
        row.outcome += " (fault never began: the run ended first)"
    return row


def _episode_cap(task: str, run_s: float) -> list[str]:
    """An episode longer than ``2 * run_s`` (Create-Mover's 90 s, Create-Docker's 30 s) is cut
    to ``run_s``: a run ends only at an episode's end, and one such episode would outlast the
    benchmark's wall-time limit."""
    from taskforge.config import load_task

    if load_task(task).timing.episode > 2 * run_s:
        return [f"task.timing.episode={run_s:g}"]
    return []


def _steps(task: str, run_s: float) -> int:
    from taskforge.config import load_task

    return max(1, math.ceil(run_s / load_task(task).timing.action_cycle))


def _final_counters(run_dir: Path) -> dict:
    import json

    with contextlib.suppress(OSError, ValueError):
        devices = json.loads((run_dir / "timing.json").read_text()).get("devices", {})
        return {k: v for d in devices.values() for k, v in d.items() if isinstance(v, int)}
    return {}


def _rows(path: Path) -> int:
    with contextlib.suppress(OSError), path.open(newline="") as fh:
        return sum(1 for _ in csv.DictReader(fh))
    return 0


def _ms(v: float | None) -> str:
    if v is None:
        return "-"
    return "NEVER" if math.isinf(v) else f"{v:.0f} ms"


def print_row(r: Row) -> None:
    print(f"  {r.task:14s} {r.fault:16s} {r.corrupted!s:>9} {r.rejected!s:>8} {r.lost!s:>6}  "
          f"{_ms(r.detect_ms):>8} {_ms(r.safe_ms):>8}  {r.logged:>3}/{r.begun:<3}  {r.outcome}",
          flush=True)


# -- main -------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--faults", default="all",
                    help="comma-separated kinds (corrupt, drop, delay, disconnect, silent, or a "
                         "device fault); default all")
    ap.add_argument("--at", type=float, default=2.0, help="fault onset, s after first contact")
    ap.add_argument("--run-s", type=float, default=6.0, help="steps of each run, in seconds")
    ap.add_argument("--packets", type=int, default=5000, help="part 1: packets per robot")
    ap.add_argument("--rates", default="0.001,0.01", help="part 1: corruption rates per byte")
    ap.add_argument("--parts", default="1,2")
    args = ap.parse_args(argv)
    bad = 0
    if "1" in args.parts.split(","):
        bad += part1(args.packets, [float(r) for r in args.rates.split(",")])
    if "2" in args.parts.split(","):
        bad += part2(args)
    return 1 if bad else 0


def part1(packets: int, rates: list[float]) -> int:
    print(f"Part 1: corruption at the driver ({packets} read-write cycles per robot and rate; "
          "every accepted packet compared with what the device sent)")
    print(f"  {'robot':8s} {'packets':24s} {'sent':>7} {'corrupted':>9} {'pass-check':>10} "
          f"{'accepted':>8} {'corrupt-accepted':>16}")
    bad = 0
    for rate in rates:
        print(f"  at {rate:g} flipped bits per byte:")
        for fn in (dxl_at_driver, create2_at_driver, ur_at_driver, ur_one_connection):
            r = fn(rate, packets)
            print_at_driver(r)
            bad += r.corrupt_accepted > 0 and fn is not ur_one_connection  # (for comparison)
    return bad


def part2(args) -> int:
    table = robots()
    wanted = None if args.faults == "all" else set(args.faults.split(","))
    print(f"Part 2: each task through each fault (onset {args.at:g} s after the first contact, "
          f"{args.run_s:g} s of steps, agent=random, wall clock)")
    print(f"  {'task':14s} {'fault':16s} {'corrupted':>9} {'rejected':>8} {'lost':>6}  "
          f"{'detect':>8} {'safe':>8}  {'episodes':8s} outcome")
    bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        for task in args.tasks.split(","):
            robot = next(r for r in table.values() if task in r.tasks)
            for spec in (None, *LINK, *robot.device_faults):
                kind = spec.split("=")[0] if spec else "none"
                if wanted is not None and kind not in wanted:
                    continue
                fault = None if spec is None else parse_fault(f"{spec}@{args.at:g}",
                                                              dict.fromkeys(robot.device_faults,
                                                                            ""))
                r = run_once(robot, task, fault, args.run_s, Path(tmp))
                print_row(r)
                bad += r.logged != r.begun or r.outcome.startswith("FAILED") or (
                    r.safe_ms is not None and math.isinf(r.safe_ms))
    print(f"runs with a lost episode, a bug or no safe command: {bad}")
    return bad


if __name__ == "__main__":
    sys.exit(main())
