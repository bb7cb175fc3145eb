"""The device loop and the death of its parent (issue 7, item 3): the loop stops commanding within
a bound of the parent's death, and never writes an agent command once the death is known.

A gate-aware fake driver logs every write as it goes out (under the gate's lock, so the log's
order is the wire's order), with whether the gate was closed at that moment::

    <t> <what> <closed 0/1>      what: open, "x <value>", safe, safe-now, close

The agent command is ``x 0.5``; ``x 0.0`` is the loop's own safe command. The env processes of
these tests are real processes (``subprocess``) running a :class:`WallRuntime` (``spawn``
loops) or, for the portable fallback, a loop started without multiprocessing.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from taskforge.devices.base import Command, Device, Driver, FieldSpec, SimDevice
from taskforge.runtime import device_loop
from taskforge.runtime.clock import monotonic, sleep_until
from taskforge.runtime.device_loop import CommandGate, LifeLine, LoopOptions
from taskforge.runtime.shm import SharedChannel

AGENT = 0.5
#: s; the read-write cycle of the kill tests: a safe command "at once" (within BOUND) cannot be
#: the next cycle's
SLOW = 0.060
BOUND = 0.015
EXCHANGE_S = 0.002  #: s a polled exchange takes
HERE = str(Path(__file__).resolve().parent)


# -- the gate-aware fake ------------------------------------------------------------------------
@dataclass(frozen=True)
class GatedParams:
    transport: str = "fake://gated"
    rw_cycle: float = 0.010
    log: str = ""
    full_duplex: bool = True  #: False: send_safe_now refuses (a half-duplex bus)
    command_timeout: float = 60.0
    buffer: int = 64


class GatedDriver(Driver):
    """Streamed: a packet every ``rw_cycle`` (``exchange`` blocks for it); polled: an exchange
    takes ``EXCHANGE_S``, like a request and its reply. Then it writes the command, through
    ``gate`` when the loop installed one."""

    gate = None

    def __init__(self, params: GatedParams, streamed: bool):
        self.p = params
        self.streamed = streamed
        self.port = params.transport
        self.stats = {"packets": 0}
        self._log = None
        self._origin = 0.0

    def _raw(self, data: bytes) -> None:
        closed = int(self.gate is not None and self.gate.closed)
        if self._log is not None:
            self._log.write(f"{monotonic()!r} {data.decode()} {closed}\n")

    def _send(self, data: bytes) -> None:
        if self.gate is None:
            self._raw(data)
        else:
            self.gate.write(self._raw, data, b"safe")

    def open(self) -> None:
        if self._log is None and self.p.log:
            self._log = open(self.p.log, "a", buffering=1)  # noqa: SIM115 - closed in close()
        self._origin = monotonic()
        self._raw(b"open")

    def exchange(self, command: Command) -> tuple[float, ...]:
        rw = self.p.rw_cycle
        if self.streamed:
            k = int((monotonic() - self._origin) / rw) + 1
            sleep_until(self._origin + k * rw, spin=0.0)
        else:
            time.sleep(EXCHANGE_S)
        self._send(f"x {float(command[0])!r}".encode())
        self.stats["packets"] += 1
        return (0.0, float(command[0]), 0.0)

    def send_safe(self) -> None:
        self._send(b"safe")

    def send_safe_now(self) -> bool:
        if not self.p.full_duplex:
            return False
        self._raw(b"safe-now")
        return True

    def close(self) -> None:
        if self._log is not None:
            self._raw(b"close")
            self._log.close()
            self._log = None


class GatedDevice(Device):
    Params = GatedParams
    packet_fields = (
        FieldSpec("position", "rad", -1e9, 1e9),
        FieldSpec("echo", "A", -1.0, 1.0),
        FieldSpec("n", "", 0.0, 1e12),
    )
    command_fields = (FieldSpec("current", "A", -1.0, 1.0),)
    schedule = "streamed"

    def safe_command(self) -> Command:
        return (0.0,)

    def make_sim(self, rng: np.random.Generator) -> SimDevice:
        raise NotImplementedError

    def make_driver(self) -> Driver:
        return GatedDriver(self.params, self.schedule == "streamed")


class PolledGatedDevice(GatedDevice):
    schedule = "polled"


def read_log(path: Path) -> list[tuple[float, str, bool]]:
    """``(t, what, gate closed)`` per write (a torn last line, from a killed writer, skipped)."""
    out = []
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) >= 3:
            out.append((float(parts[0]), " ".join(parts[1:-1]), parts[-1] == "1"))
    return out


def is_safe(what: str) -> bool:
    return what in ("safe", "safe-now", "x 0.0")


def pid_gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (FileNotFoundError, ProcessLookupError):
        return True


def wait_for(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


# -- the gate -----------------------------------------------------------------------------------
def test_a_closed_gate_replaces_the_writes_of_the_exchange_only():
    gate, out = CommandGate(), []
    gate.write(out.append, b"agent", b"safe")
    gate.exchanging = True
    gate.write(out.append, b"agent", b"safe")
    gate.closed = True
    gate.write(out.append, b"agent", b"safe")  # inside exchange, after the death: replaced
    gate.exchanging = False
    gate.write(out.append, b"pause stream", b"safe")  # close()'s own writes pass
    assert out == [b"agent", b"agent", b"safe", b"pause stream"]
    assert gate.substituted == 1


def test_a_write_that_raises_marks_the_gate_torn_until_a_whole_one():
    gate = CommandGate()

    def broken(data: bytes) -> None:
        raise TimeoutError("half of it went out")

    with pytest.raises(TimeoutError):
        gate.write(broken, b"agent", b"safe")
    assert gate.torn
    gate.write(lambda data: None, b"agent", b"safe")
    assert not gate.torn


# -- the life line ------------------------------------------------------------------------------
LIFELINE_CHILD = """
import sys, threading, time
from taskforge.runtime.device_loop import LifeLine
line = LifeLine.create(1)
print(line.path, flush=True)
time.sleep(float(sys.argv[1]))
line.close() if sys.argv[2] == "close" else None
time.sleep(30)
"""


@pytest.mark.skipif(device_loop._pthread() is None, reason="no robust mutexes on this platform")
@pytest.mark.parametrize("end", ["kill", "close"])
def test_the_life_line_tells_a_death_from_a_close(end):
    """Killed holder: EOWNERDEAD within milliseconds (True). Closed by a live holder: None."""
    child = subprocess.Popen([sys.executable, "-c", LIFELINE_CHILD, "0.3", end],
                             stdout=subprocess.PIPE, text=True)
    stop = threading.Event()
    try:
        path = child.stdout.readline().strip()
        result: list = []
        mutex = LifeLine.attach(path, 0)
        assert mutex is not None
        os.unlink(path)  # what the env process does once its loops run: the mapping lives on
        waiter = threading.Thread(
            target=lambda: result.append((LifeLine.wait_death(mutex, stop), monotonic())))
        waiter.start()
        if end == "kill":
            time.sleep(0.1)
            killed = monotonic()
            child.send_signal(signal.SIGKILL)
        waiter.join(5.0)
        assert result, "the waiter is still waiting"
        seen, at = result[0]
        if end == "kill":
            assert seen is True
            assert at - killed < 0.05
        else:
            assert seen is None
    finally:
        stop.set()
        child.kill()
        child.wait(5.0)
        child.stdout.close()


def test_the_life_line_waiter_stops_on_request():
    line = LifeLine.create(1)
    if line is None:
        pytest.skip("no robust mutexes on this platform")
    stop = threading.Event()
    try:
        mutex = LifeLine.attach(line.path, 0)
        assert mutex is not None
        assert LifeLine.attach(line.path, 0) is not None  # every loop of the runtime maps it
        line.unlink()
        assert LifeLine.attach(line.path, 0) is None  # then the name is gone
        stop.set()
        assert LifeLine.wait_death(mutex, stop) is False
    finally:
        line.close()
    assert not os.path.exists(line.path)


# -- in process: the death at random moments ----------------------------------------------------
def _run_until_death(tmp_path: Path, device: GatedDevice, delay: float, monkeypatch) -> list:
    """Run a loop in a thread of this process, with a command of AGENT; declare its parent
    dead after ``delay`` s (as the watcher does); return the log."""
    monkeypatch.setattr(device_loop, "_realtime_priority", lambda: False)
    monkeypatch.setattr(device_loop.gc, "freeze", lambda: None)
    ch = SharedChannel.create(3, 1, 64)
    try:
        ch.set_schedule(monotonic(), device.rw_cycle)
        ch.write_command((AGENT,), monotonic())
        loop = device_loop._Loop(device, ch, os.getppid(), LoopOptions(command_timeout=60.0))
        result: list = []
        runner = threading.Thread(target=lambda: result.append(loop.run()))
        runner.start()
        try:
            assert wait_for(lambda: ch.counters()["cycles"] >= 2, 5.0)
            time.sleep(delay)
            loop._on_parent_death("test")
        finally:
            runner.join(5.0)
        assert result == [device_loop.EXIT_OK]
        assert loop.death is not None and loop.death[0] == "test"
    finally:
        ch.close()
    return read_log(Path(device.params.log))


@pytest.mark.parametrize("kind", [GatedDevice, PolledGatedDevice])
def test_no_agent_command_once_the_death_is_known(tmp_path, monkeypatch, kind):
    """30 deaths at random phases of the cycle: every write made with the gate closed is safe,
    the safe command follows the death within the current exchange, and the loop closes."""
    rng = random.Random(7)
    for trial in range(30):
        log = tmp_path / f"{trial}.log"
        device = kind(GatedParams(log=str(log), full_duplex=kind is GatedDevice), name="g")
        events = _run_until_death(tmp_path, device, rng.uniform(0.0, 0.012), monkeypatch)
        assert any(w == f"x {AGENT!r}" for _, w, _ in events)  # it was driving
        closed = [(t, w) for t, w, c in events if c]
        assert closed, "nothing written after the death"
        assert all(is_safe(w) or w == "close" for _, w in closed), closed
        assert is_safe(closed[0][1])
        assert events[-1][1] == "close"


# -- a real env process SIGKILLed ---------------------------------------------------------------
ENV_SCRIPT = """
import json, os, sys
import test_watchdog_parent as t
from taskforge.runtime import wall

if __name__ == "__main__":
    log, info, kind, lifeline = sys.argv[1:5]
    if lifeline == "0":
        wall.LifeLine.create = staticmethod(lambda n: None)
    cls = t.GatedDevice if kind == "streamed" else t.PolledGatedDevice
    dev = cls(t.GatedParams(log=log, rw_cycle=t.SLOW, full_duplex=kind == "streamed"), name="g")
    rt = wall.WallRuntime([dev], 2 * t.SLOW, command_timeout=60.0)
    rt.start()
    with open(info + ".tmp", "w") as f:
        json.dump({"pids": rt.pids, "shm": rt.channel_names}, f)
    os.replace(info + ".tmp", info)
    while True:
        rt.send(0, (t.AGENT,))
        rt.wait_cycle()
"""

#: The portable fallback: a loop started without multiprocessing (no sentinel) nor life line.
PLAIN_ENV_SCRIPT = """
import json, os, subprocess, sys, time
from taskforge.runtime.shm import ChannelLayout, LoopState, SharedChannel

LOOP = '''
import sys
import test_watchdog_parent as t
from taskforge.runtime.device_loop import LoopOptions, run_device_loop
from taskforge.runtime.shm import ChannelLayout
dev = t.GatedDevice(t.GatedParams(log=sys.argv[2]), name="g")
sys.exit(run_device_loop(dev, sys.argv[1], ChannelLayout(3, 1, 64), int(sys.argv[3]),
                         LoopOptions(command_timeout=60.0)))
'''

if __name__ == "__main__":
    log, info = sys.argv[1:3]
    ch = SharedChannel.create(3, 1, 64)
    ch.set_schedule(time.monotonic(), 0.01)
    loop = subprocess.Popen([sys.executable, "-c", LOOP, ch.name, log, str(os.getpid())])
    while ch.state != LoopState.RUNNING:
        time.sleep(0.005)
    with open(info + ".tmp", "w") as f:
        json.dump({"pids": [loop.pid], "shm": [ch.name]}, f)
    os.replace(info + ".tmp", info)
    while True:
        ch.write_command((0.5,), time.monotonic())
        time.sleep(0.02)
"""


def _kill_env(tmp_path: Path, script: str, *args: str) -> tuple[float, list, str]:
    """Start the env process, SIGKILL it mid-run; (kill time, the device log, env's stderr)."""
    log, info, err = tmp_path / "dev.log", tmp_path / "info.json", tmp_path / "env.err"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([HERE] + [p or os.getcwd()
                                                                for p in sys.path]))
    with open(err, "w") as out:
        parent = subprocess.Popen([sys.executable, "-c", script, str(log), str(info), *args],
                                  env=env, stdout=out, stderr=subprocess.STDOUT)
    pids, shm = [], []
    try:
        assert wait_for(info.exists, 20.0), err.read_text()
        meta = json.loads(info.read_text())
        pids, shm = meta["pids"], meta["shm"]
        agent = lambda: [w for _, w, _ in read_log(log) if w == f"x {AGENT!r}"]  # noqa: E731
        assert wait_for(lambda: len(agent()) >= 5, 10.0), err.read_text()
        time.sleep(random.uniform(0.0, SLOW))
        killed = monotonic()
        parent.send_signal(signal.SIGKILL)
        parent.wait(5.0)
        assert wait_for(lambda: all(pid_gone(p) for p in pids), 5.0), "the loop kept running"
        assert not any(os.path.exists(f"/dev/shm/{n}") for n in shm)  # the orphan unlinked it
        return killed, read_log(log), err.read_text()
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        for p in pids:
            if not pid_gone(p):
                os.kill(p, signal.SIGKILL)
        for n in shm:
            Path(f"/dev/shm/{n}").unlink(missing_ok=True)


def _seen(err: str) -> tuple[str, float]:
    line = next(ln for ln in err.splitlines() if "died, seen by " in ln)
    how = line.split("seen by ", 1)[1].split()[0]
    return how, float(line.split("at monotonic ", 1)[1].split(";")[0])


def _check_after_kill(killed: float, events: list, bound: float) -> float:
    after = [(t, w, c) for t, w, c in events if t > killed]
    first_safe = next(t for t, w, _ in after if is_safe(w))
    assert first_safe - killed < bound, f"safe {1e3 * (first_safe - killed):.1f} ms after"
    assert all(is_safe(w) or w == "close" for _, w, c in events if c)
    assert events[-1][1] == "close"
    return first_safe - killed


@pytest.mark.parametrize(("kind", "lifeline", "means"), [
    ("streamed", "1", "lifeline"),
    ("polled", "1", "lifeline"),
    ("streamed", "0", "sentinel"),
])
def test_sigkill_of_the_env_reaches_the_loop_at_once(tmp_path, kind, lifeline, means):
    """Under spawn: the loop sees the death by the life line (or, without one, the sentinel) and
    the safe command follows at once, not at the next cycle (bound: a quarter of a 60 ms cycle);
    no agent command after the death is known (the loop's own record: its stderr line)."""
    if means == "lifeline" and device_loop._pthread() is None:
        pytest.skip("no robust mutexes on this platform")
    killed, events, err = _kill_env(tmp_path, ENV_SCRIPT, kind, lifeline)
    _check_after_kill(killed, events, bound=BOUND)
    how, seen = _seen(err)
    assert how == means
    assert not [w for t, w, _ in events if t > seen and not is_safe(w) and w != "close"]


def test_a_loop_without_sentinel_or_life_line_falls_back_to_getppid(tmp_path):
    killed, events, err = _kill_env(tmp_path, PLAIN_ENV_SCRIPT)
    _check_after_kill(killed, events, bound=0.1)
    assert _seen(err)[0] == "getppid"
