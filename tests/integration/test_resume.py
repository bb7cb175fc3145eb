"""Interrupted training runs, as a user meets them: ``taskforge run`` killed with SIGKILL or
stopped with SIGINT / SIGTERM, then ``taskforge run resume=<dir>``."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys

import pytest
from proctools import wait_for

from taskforge.config import load_config
from taskforge.run import execute, prepare

RUN = ["task=dxl_reacher", "agent=ppo", "agent.batch_size=256", "agent.n_epochs=2",
       "steps=3000", "checkpoint_every=300", "seed=4", "progress=false", "tensorboard=false"]


def start(run_dir):
    return subprocess.Popen([sys.executable, "-m", "taskforge.cli", "run", *RUN,
                             f"hydra.run.dir={run_dir}"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def resume(run_dir):
    return subprocess.run([sys.executable, "-m", "taskforge.cli", "run", f"resume={run_dir}"],
                          capture_output=True, text=True, timeout=300)


def checkpointed(run_dir, step):
    latest = run_dir / "checkpoints" / "latest"
    try:
        return int(latest.read_text().strip().split("-")[1]) >= step
    except (FileNotFoundError, IndexError, ValueError):
        return False


def rows(run_dir, name="episodes.csv"):
    with (run_dir / name).open(newline="") as fh:
        return list(csv.DictReader(fh))


def assert_contiguous(data):
    assert [int(r["episode"]) for r in data] == list(range(1, len(data) + 1))
    total = 0
    for r in data:
        total += int(r["length"])
        assert int(r["total_steps"]) == total


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("whole")
    execute(prepare(load_config(RUN)), run_dir)
    return run_dir


def test_sigkill_then_resume_gives_the_uninterrupted_runs_episodes(tmp_path, uninterrupted):
    run_dir = tmp_path / "run"
    proc = start(run_dir)
    try:
        assert wait_for(lambda: checkpointed(run_dir, 900), timeout=120, step=0.002)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(30)
    assert proc.returncode == -signal.SIGKILL
    before = rows(run_dir)
    done = resume(run_dir)
    assert done.returncode == 0, done.stderr
    after = rows(run_dir)
    assert_contiguous(after)
    assert after[-1]["total_steps"] == "3000"
    assert after[:len(before)][:18] == before[:18]  # the checkpoint's episodes kept as they were
    # Learning continued from the checkpoint: the rest of the run is the uninterrupted one's.
    assert (run_dir / "episodes.csv").read_bytes() == \
        (uninterrupted / "episodes.csv").read_bytes()
    log = (run_dir / "run.log").read_text()
    assert "resume from step " in log
    discarded = run_dir / "episodes.discarded.csv"
    if len(before) > 18:  # rows the killed process wrote after its checkpoint are kept aside
        assert discarded.exists()
    meta = json.loads((run_dir / "run.json").read_text())
    assert (meta["status"], meta["episodes"], meta["total_steps"]) == ("completed", 60, 3000)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_signal_ends_the_episode_checkpoints_and_resumes(tmp_path, sig):
    run_dir = tmp_path / "run"
    proc = start(run_dir)
    try:
        assert wait_for(lambda: checkpointed(run_dir, 300), timeout=120, step=0.002)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert f"Resume with: taskforge run resume={run_dir}" in err
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["status"] == "interrupted"
    stopped = rows(run_dir)
    assert_contiguous(stopped)
    assert meta["episodes"] == len(stopped) and meta["total_steps"] == \
        int(stopped[-1]["total_steps"])
    if int(stopped[-1]["length"]) < 50:
        assert stopped[-1]["reason"] == "interrupted"
    done = resume(run_dir)
    assert done.returncode == 0, done.stderr
    data = rows(run_dir)
    assert_contiguous(data)
    assert data[:len(stopped)] == stopped
    assert int(data[-1]["total_steps"]) >= 3000
    assert not (run_dir / "episodes.discarded.csv").exists()
