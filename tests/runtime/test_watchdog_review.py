"""Review of the env-death path (LifeLine, ParentWatch, CommandGate): demonstrated bugs as strict
xfails, and edge cases checked that hold as plain tests.

Every test is bounded (timeouts; child processes killed and lifeline files removed in
``finally``). The end-to-end tests reuse the gate-aware fake of ``test_watchdog_parent``.
"""

from __future__ import annotations

import json
import os
import platform
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from taskforge.runtime import device_loop
from taskforge.runtime.clock import monotonic
from taskforge.runtime.device_loop import CommandGate, LifeLine

HERE = str(Path(__file__).resolve().parent)
HAVE_ROBUST = device_loop._pthread() is not None
needs_robust = pytest.mark.skipif(not HAVE_ROBUST, reason="no robust mutexes on this platform")
LIFELINE_DIR = Path("/dev/shm")
PREFIX = device_loop._LIFELINE_PREFIX


def own_lifeline_files(pid: int | None = None) -> set[str]:
    pid = os.getpid() if pid is None else pid
    if not LIFELINE_DIR.is_dir():
        return set()
    return {p.name for p in LIFELINE_DIR.iterdir() if p.name.startswith(f"{PREFIX}{pid}_")}


def wait_in_thread(mutex: int, stop: threading.Event) -> tuple[threading.Thread, list]:
    out: list = []
    t = threading.Thread(target=lambda: out.append(LifeLine.wait_death(mutex, stop)), daemon=True)
    t.start()
    return t, out


def wait_for(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


# -- found by a review: one file for n loops was unlinked by the first loop that mapped it ------
@needs_robust
def test_every_slot_of_a_life_line_can_be_attached():
    line = LifeLine.create(2)
    assert line is not None
    try:
        assert LifeLine.attach(line.path, 0) is not None  # loop 0 maps it
        assert LifeLine.attach(line.path, 1) is not None  # and so does loop 1
    finally:
        line.close()


TWO_DEVICE_ENV = """
import json, os, sys
import test_watchdog_parent as t
from taskforge.runtime import wall

if __name__ == "__main__":
    logs, info, mode = sys.argv[1].split(","), sys.argv[2], sys.argv[3]
    devs = [t.GatedDevice(t.GatedParams(log=log, rw_cycle=0.02, transport=f"fake://{k}"),
                          name=f"g{k}") for k, log in enumerate(logs)]
    rt = wall.WallRuntime(devs, 0.04, command_timeout=60.0)
    rt.start()
    with open(info + ".tmp", "w") as f:
        json.dump({"pids": rt.pids, "shm": rt.channel_names, "env": os.getpid()}, f)
    os.replace(info + ".tmp", info)
    for _ in range(10 if mode == "close" else 10**6):
        for i in range(len(devs)):
            rt.send(i, (t.AGENT,))
        rt.wait_cycle()
    rt.close()
    print("closed", flush=True)
"""


def _run_env(tmp_path: Path, n: int, mode: str) -> tuple[dict, list[Path], str]:
    """The env process with ``n`` gated fakes; ``mode`` "kill": SIGKILL it mid-run; "close":
    let it close the runtime. (meta, device logs, env's stdout+stderr)."""
    import test_watchdog_parent as t

    logs = [tmp_path / f"dev{k}.log" for k in range(n)]
    info, err = tmp_path / "info.json", tmp_path / "env.err"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([HERE] + [p or os.getcwd()
                                                                for p in sys.path]))
    with open(err, "w") as out:
        parent = subprocess.Popen(
            [sys.executable, "-c", TWO_DEVICE_ENV, ",".join(map(str, logs)), str(info), mode],
            env=env, stdout=out, stderr=subprocess.STDOUT)
    meta: dict = {"pids": [], "shm": [], "env": parent.pid}
    try:
        assert wait_for(info.exists, 30.0), err.read_text()
        meta = json.loads(info.read_text())
        if mode == "kill":
            agent = lambda log: [w for _, w, _ in t.read_log(log) if w == "x 0.5"]  # noqa: E731
            assert wait_for(lambda: all(len(agent(log)) >= 3 for log in logs), 10.0)
            parent.send_signal(signal.SIGKILL)
        parent.wait(15.0)
        assert wait_for(lambda: all(t.pid_gone(p) for p in meta["pids"]), 5.0)
        return meta, logs, err.read_text()
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        for p in meta["pids"]:
            if not t.pid_gone(p):
                os.kill(p, signal.SIGKILL)
        for name in meta["shm"]:
            Path(f"/dev/shm/{name}").unlink(missing_ok=True)
        for name in own_lifeline_files(meta["env"]):
            (LIFELINE_DIR / name).unlink(missing_ok=True)


def _seen_by(text: str) -> list[str]:
    return [ln.split("seen by ", 1)[1].split()[0] for ln in text.splitlines()
            if "died, seen by " in ln]


@needs_robust
def test_sigkill_of_a_two_device_env_reaches_both_loops_by_the_life_line(tmp_path):
    _, _, text = _run_env(tmp_path, 2, "kill")
    assert sorted(_seen_by(text)) == ["lifeline", "lifeline"], text


# -- found by a review: the UR's dashboard unlock bypassed the gate ----------------------------
def test_no_dashboard_unlock_once_the_gate_is_closed():
    from taskforge.devices.ur import commands as uc
    from taskforge.devices.ur.driver import UR5Driver

    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(2.0)
    got: list[bytes] = []

    def dashboard() -> None:
        try:
            conn, _ = server.accept()
        except OSError:
            return
        with conn:
            conn.settimeout(2.0)
            conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
            data = b""
            while not data.endswith(b"\n"):
                chunk = conn.recv(256)
                if not chunk:
                    break
                data += chunk
            got.append(data)
            conn.sendall(b"Protective stop releasing\n")

    thread = threading.Thread(target=dashboard, daemon=True)
    thread.start()
    try:
        driver = UR5Driver("127.0.0.1", 1, server.getsockname()[1],
                           settings=uc.ScriptSettings(),
                           policy=uc.ProtectiveStopPolicy(unlock=True, unlock_after_s=0.0))
        gate = CommandGate()
        driver.gate = gate
        gate.exchanging = True  # the loop's thread inside exchange ...
        gate.closed = True  # ... when the watcher learnt of the death
        driver.rx_time = time.monotonic()
        driver._apply_policy(SimpleNamespace(safety_mode=uc.PROTECTIVE_STOP))
    finally:
        server.close()
        thread.join(3.0)
    assert got == [], f"sent to the dashboard after the death: {got}"


# -- edge cases that hold ----------------------------------------------------------------------
@needs_robust
def test_a_normal_close_of_a_two_device_runtime_is_not_taken_for_a_death(tmp_path):
    """close(): the loops stop (safe, close) before the holder unlocks; no loop reports a death,
    no write is replaced, no life-line file is left."""
    import test_watchdog_parent as t

    meta, logs, text = _run_env(tmp_path, 2, "close")
    assert "closed" in text, text
    assert _seen_by(text) == [], text
    for log in logs:
        events = t.read_log(log)
        assert [w for _, w, _ in events][-2:] == ["safe", "close"]
        assert all(w in ("safe", "close") for _, w, c in events if c)
    assert own_lifeline_files(meta["env"]) == set()


@needs_robust
def test_the_holder_outlives_the_thread_that_started_the_runtime():
    """A runtime started from a worker thread (joblib threading backend, a GUI): the thread ends,
    the holder lives on: no EOWNERDEAD."""
    box: list = []
    starter = threading.Thread(target=lambda: box.append(LifeLine.create(1)))
    starter.start()
    starter.join(5.0)
    line = box[0]
    assert line is not None
    stop = threading.Event()
    try:
        mutex = LifeLine.attach(line.path, 0)
        waiter, out = wait_in_thread(mutex, stop)
        time.sleep(0.3)
        stop.set()
        waiter.join(2.0)
        assert out == [False]
    finally:
        stop.set()
        line.close()


@needs_robust
def test_a_forked_child_of_the_env_exiting_is_not_a_death():
    """A child forked by the env process owns none of the holder's mutexes: its exit (even after
    running LifeLine.close, as an inherited finalizer would) neither kills nor releases them."""
    line = LifeLine.create(1)
    assert line is not None
    stop = threading.Event()
    pid = None
    try:
        mutex = LifeLine.attach(line.path, 0)
        waiter, out = wait_in_thread(mutex, stop)
        pid = os.fork()
        if pid == 0:  # the child: as short as possible
            try:
                line.close()
            finally:
                os._exit(0)
        assert wait_for(lambda: os.waitpid(pid, os.WNOHANG) != (0, 0), 5.0)
        pid = None
        time.sleep(0.3)
        assert out == []  # still waiting: neither a death nor a release
        stop.set()
        waiter.join(2.0)
        assert out == [False]
    finally:
        stop.set()
        if pid:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        line.close()


@needs_robust
def test_two_life_lines_in_one_process_are_independent_and_a_new_one_works_after_close():
    a, b = LifeLine.create(1), LifeLine.create(1)
    assert a is not None and b is not None
    stop = threading.Event()
    try:
        wa, out_a = wait_in_thread(LifeLine.attach(a.path, 0), stop)
        wb, out_b = wait_in_thread(LifeLine.attach(b.path, 0), stop)
        a.close()  # a runtime closed: its waiter sees a release, not a death
        wa.join(2.0)
        assert out_a == [None]
        time.sleep(0.2)
        assert out_b == []
        c = LifeLine.create(1)  # reopened in the same process
        assert c is not None
        c.close()
        stop.set()
        wb.join(2.0)
        assert out_b == [False]
    finally:
        stop.set()
        a.close()
        b.close()


def test_without_robust_mutexes_create_gives_none_and_leaves_no_file(monkeypatch):
    before = own_lifeline_files()
    monkeypatch.setattr(device_loop, "_pthread", lambda: None)
    assert LifeLine.create(2) is None
    monkeypatch.undo()
    if HAVE_ROBUST:
        monkeypatch.setattr(LifeLine, "_init_mutexes", lambda self: False)
        assert LifeLine.create(2) is None
    assert own_lifeline_files() == before


@needs_robust
@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mutex layout")
def test_each_slot_holds_its_own_robust_mutex_owned_by_the_holder():
    """64-byte slots hold a glibc pthread_mutex_t (40 bytes on x86-64, 48 on aarch64): every
    slot's futex word (offset 0) carries the holder thread's TID, i.e. the slots do not overlap
    and the kernel can find the owner on its robust list."""
    assert device_loop._MUTEX_BYTES >= 48 and device_loop._MUTEX_BYTES % 8 == 0
    n = 40
    line = LifeLine.create(n)
    assert line is not None
    try:
        tid = line._thread.native_id
        raw = bytes(line._buf)
        for slot in range(n):
            word = int.from_bytes(raw[slot * 64: slot * 64 + 4], sys.byteorder)
            assert word & 0x3FFFFFFF == tid, slot
    finally:
        line.close()


@needs_robust
def test_a_killed_holder_is_seen_even_by_a_waiter_that_comes_late():
    """The env died while a loop was still opening its driver (before its watcher started): the
    first timedlock returns EOWNERDEAD at once."""
    code = ("import sys, time\nfrom taskforge.runtime.device_loop import LifeLine\n"
            "line = LifeLine.create(1)\nprint(line.path, flush=True)\ntime.sleep(30)\n")
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    stop = threading.Event()
    try:
        path = child.stdout.readline().strip()
        mutex = LifeLine.attach(path, 0)
        assert mutex is not None
        child.kill()
        child.wait(5.0)
        t0 = monotonic()
        waiter, out = wait_in_thread(mutex, stop)
        waiter.join(2.0)
        assert out == [True] and monotonic() - t0 < 0.05
    finally:
        stop.set()
        if child.poll() is None:
            child.kill()
            child.wait(5.0)
        child.stdout.close()
