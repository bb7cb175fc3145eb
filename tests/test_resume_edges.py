"""The run loop, checkpoints and resume at their edges (found by an independent review).

A SIGKILL right after checkpoint ``step-X`` is simulated by copying a finished run directory
(kept with ``keep_checkpoints=10``) and pointing ``checkpoints/latest`` back at ``step-X``:
that is exactly the state the killed process leaves (the rows after the checkpoint are then
moved aside by the resume, as after a real kill).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import signal

import numpy as np
import pytest

from taskforge.agents.base import Agent
from taskforge.checkpoint import latest_checkpoint
from taskforge.config import load_config
from taskforge.errors import TaskforgeError
from taskforge.run import execute, prepare, resume_config

BASE = ["task=dxl_reacher", "seed=1", "progress=false", "tensorboard=false"]


def run(run_dir, *overrides, agent="pid", steps=200):
    prep = prepare(load_config([*BASE, f"agent={agent}", f"steps={steps}", *overrides]))
    return execute(prep, run_dir)


def resume(run_dir, *overrides):
    cfg, choices = resume_config(run_dir, list(overrides))
    return execute(prepare(cfg, choices=choices), run_dir, resume=True)


def rows(run_dir):
    with (run_dir / "episodes.csv").open(newline="") as fh:
        return list(csv.DictReader(fh))


def killed_after(src, dst, step):
    """``dst``: ``src`` as a process killed just after its checkpoint at ``step`` left it."""
    shutil.copytree(src, dst)
    (dst / "checkpoints" / "latest").write_text(f"step-{step:010d}\n")
    meta = json.loads((dst / "run.json").read_text())
    meta["status"] = "running"
    (dst / "run.json").write_text(json.dumps(meta))
    return dst


def tb_steps(run_dir, tag="episode/return"):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir / "tb"))
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]


# -- resume of a run that already reached `steps` ----------------------------------------------
def test_resuming_a_run_killed_after_its_final_checkpoint_adds_no_episode(tmp_path):
    run(tmp_path / "a", "checkpoint_every=100", "keep_checkpoints=10")
    b = killed_after(tmp_path / "a", tmp_path / "b", 200)  # killed before run.json said so
    resume(b)
    assert (b / "episodes.csv").read_bytes() == (tmp_path / "a" / "episodes.csv").read_bytes()
    assert json.loads((b / "run.json").read_text())["total_steps"] == 200


def test_resume_with_fewer_steps_than_done_adds_no_one_step_episode(tmp_path):
    run(tmp_path, steps=200)
    before = rows(tmp_path)
    resume(tmp_path, "steps=100")
    assert rows(tmp_path) == before


def test_a_steps_override_on_resume_survives_the_next_resume(tmp_path):
    a = tmp_path / "a"
    run(a, "checkpoint_every=100", "keep_checkpoints=10", steps=200)
    resume(a, "steps=400")  # train longer: completes at 400
    b = killed_after(a, tmp_path / "b", 300)  # that longer run killed after step 300
    resume(b)  # `taskforge run resume=b`, as the README says
    assert rows(b)[-1]["total_steps"] == "400"
    assert (b / "episodes.csv").read_bytes() == (a / "episodes.csv").read_bytes()


# -- RNG restoration ------------------------------------------------------------------------------
def test_a_resumed_random_agent_run_gives_the_uninterrupted_episodes(tmp_path):
    run(tmp_path / "a", "checkpoint_every=100", "keep_checkpoints=10", agent="random", steps=300)
    b = killed_after(tmp_path / "a", tmp_path / "b", 100)
    resume(b)
    assert (b / "episodes.csv").read_bytes() == (tmp_path / "a" / "episodes.csv").read_bytes()


# -- TensorBoard on resume --------------------------------------------------------------------
def test_tensorboard_keeps_the_checkpoints_last_episode_after_a_resume(tmp_path):
    run(tmp_path, "tensorboard=true", steps=200)
    resume(tmp_path, "steps=300")
    assert tb_steps(tmp_path) == [50, 100, 150, 200, 250, 300]


def test_tensorboard_drops_the_events_of_a_run_killed_before_its_first_checkpoint(tmp_path):
    run(tmp_path, "tensorboard=true", steps=200)
    shutil.rmtree(tmp_path / "checkpoints")  # what a kill before the first checkpoint leaves
    resume(tmp_path)
    assert len(rows(tmp_path)) == 4
    assert tb_steps(tmp_path) == [50, 100, 150, 200]


# -- stop signals and the learning pause --------------------------------------------------------
class _SignalInUpdate(Agent):
    """A learner whose 20th-step update receives SIGINT (as Ctrl-C during a long update)."""

    learns = True
    algorithm = "test"

    def __init__(self, params, spec, *, seed, path="agent"):
        super().__init__(params, spec, seed=seed, path=path)
        self.n = 0

    def act(self, obs, info):
        return np.zeros(self.spec.action_space.shape, np.float32)

    def observe(self, *args):
        self.n += 1

    def update_due(self):
        return self.n == 20

    def update(self):
        os.kill(os.getpid(), signal.SIGINT)


def test_a_stop_signal_during_a_learning_update_ends_the_episode_at_that_step(tmp_path):
    prep = prepare(load_config([*BASE, "agent=zero", "steps=200"]))
    summary = execute(dataclasses.replace(prep, agent_cls=_SignalInUpdate), tmp_path)
    assert summary["status"] == "interrupted"
    (row,) = rows(tmp_path)
    assert row["reason"] == "interrupted"
    assert int(row["length"]) == 20


# -- on-policy collection ---------------------------------------------------------------------
def test_an_episode_cut_by_the_run_is_bootstrapped_like_a_time_limit(tmp_path):
    run(tmp_path, "task.terminations=[]", "agent.batch_size=256", agent="ppo", steps=30)
    (row,) = rows(tmp_path)
    assert (row["length"], row["reason"]) == ("80", "end of run")
    path, _ = latest_checkpoint(tmp_path)
    with np.load(path / "agent" / "buffer.npz") as buf:
        stored = float(buf["rewards"][:80].sum())
    # stored rewards = raw rewards + gamma * V(last obs) on the cut transition
    assert stored != pytest.approx(float(row["return"]), abs=1e-4)


# -- rows lost after the checkpoint (power cut: episodes.csv is never fsynced) ------------------
def test_a_resume_with_rows_missing_before_the_checkpoint_does_not_leave_a_gap(tmp_path):
    run(tmp_path, "checkpoint_every=100", steps=200)
    text = (tmp_path / "episodes.csv").read_text()
    lines = text.splitlines(keepends=True)
    (tmp_path / "episodes.csv").write_text("".join(lines[:-1]))  # the last row did not survive
    try:
        resume(tmp_path, "steps=300")
    except TaskforgeError:
        return  # refusing with a clear error is fine
    numbers = [int(r["episode"]) for r in rows(tmp_path)]
    assert numbers == list(range(1, len(numbers) + 1))


# -- smaller edges ------------------------------------------------------------------------------
def test_a_latest_pointer_to_a_missing_checkpoint_falls_back_to_the_newest_kept(tmp_path):
    run(tmp_path, "checkpoint_every=100", "keep_checkpoints=3", steps=200)
    shutil.rmtree(tmp_path / "checkpoints" / "step-0000000200")
    path, counters = latest_checkpoint(tmp_path)
    assert path.name == "step-0000000100" and counters.steps == 100


def test_clock_time_counts_every_reset_across_checkpoints(tmp_path):
    run(tmp_path, "checkpoint_every=50", steps=250)
    times = [float(r["sim_time_s"]) for r in rows(tmp_path)]
    deltas = np.diff([0.0, *times])
    assert (deltas > 2.0).all(), deltas  # each episode (2 s) plus the reset before it


def test_failed_runs_say_why_in_run_json(tmp_path):
    with pytest.raises(TaskforgeError):
        run(tmp_path, "agent.position=dxl.pos", steps=10)
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["status"] == "failed" and "dxl.pos" in meta["error"]


# -- a device error mid-run -----------------------------------------------------------------------
def _failing_step(monkeypatch, at_call):
    from taskforge.env import TimedEnv
    from taskforge.errors import DeviceError

    real, calls = TimedEnv.step, []

    def step(self, action):
        calls.append(1)
        if len(calls) == at_call:
            raise DeviceError("serial:///dev/ttyUSB0", "no status packet for 0.25 s")
        return real(self, action)

    monkeypatch.setattr(TimedEnv, "step", step)


def test_a_device_error_logs_the_episode_it_ends_and_checkpoints(tmp_path, monkeypatch):
    from taskforge.errors import DeviceError

    _failing_step(monkeypatch, at_call=131)  # 30 steps into the third 50-step episode
    with pytest.raises(DeviceError, match="no status packet"):
        run(tmp_path, "checkpoint_every=1000", steps=400)
    got = rows(tmp_path)
    assert [r["length"] for r in got] == ["50", "50", "30"]
    assert got[-1]["reason"].startswith("device error: device on serial:///dev/ttyUSB0")
    assert got[-1]["total_steps"] == "130"
    meta = json.loads((tmp_path / "run.json").read_text())
    assert meta["status"] == "failed" and "no status packet" in meta["error"]
    assert meta["episodes"] == 3 and meta["total_steps"] == 130
    found = latest_checkpoint(tmp_path)
    assert found is not None and found[1].steps == 130 and found[1].episodes == 3
    assert "resume with: taskforge run resume=" in (tmp_path / "run.log").read_text()

    monkeypatch.undo()  # the cable is back
    summary = resume(tmp_path)
    assert summary["status"] == "completed"
    after = rows(tmp_path)
    assert after[:3] == got  # nothing lost, nothing moved aside
    assert [int(r["episode"]) for r in after] == list(range(1, len(after) + 1))
    assert int(after[-1]["total_steps"]) >= 400
    assert not (tmp_path / "episodes.discarded.csv").exists()


def test_a_device_error_between_episodes_adds_no_row(tmp_path, monkeypatch):
    from taskforge.env import TimedEnv
    from taskforge.errors import DeviceError

    real, calls = TimedEnv.reset, []

    def reset(self, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise DeviceError("serial:///dev/ttyUSB0", "port vanished")
        return real(self, **kw)

    monkeypatch.setattr(TimedEnv, "reset", reset)
    with pytest.raises(DeviceError, match="port vanished"):
        run(tmp_path, steps=400)
    assert [r["length"] for r in rows(tmp_path)] == ["50", "50"]
    assert latest_checkpoint(tmp_path)[1].episodes == 2
