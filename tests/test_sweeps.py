"""Sweeps are Hydra multiruns: through the joblib launcher (local, parallel) and the submitit
launcher (its local executor stands in for SLURM), each ending with a report; the shipped
experiment configs expand to the study's sweeps."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_module

SWEEP = ["task=dxl_reacher", "agent=ppo", "agent.paper_config=16,24", "seed=0,1", "steps=200",
         "progress=false", "tensorboard=false"]


def multirun(sweep_dir, *launcher):
    proc = subprocess.run([sys.executable, "-m", "taskforge.cli", "run", "-m", *SWEEP,
                           *launcher, f"hydra.sweep.dir={sweep_dir}"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def check_sweep(sweep_dir):
    runs = sorted(p.parent for p in sweep_dir.glob("*/run.json"))
    assert len(runs) == 4
    metas = [json.loads((r / "run.json").read_text()) for r in runs]
    assert {(m["configuration"], m["seed"]) for m in metas} == {
        ("paper-16", 0), ("paper-16", 1), ("paper-24", 0), ("paper-24", 1)}
    assert all(m["status"] == "completed" and m["episodes"] == 4 for m in metas)
    report = sweep_dir / "report"
    with (report / "runs.csv").open(newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 4
    with (report / "configurations.csv").open(newline="") as fh:
        table = list(csv.DictReader(fh))
    assert sorted(r["configuration"] for r in table) == ["paper-16", "paper-24"]
    assert (report / "curves_DXL-Reacher.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_multirun_through_the_joblib_launcher_with_two_workers(tmp_path):
    proc = multirun(tmp_path / "sweep", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")
    assert "Joblib.Parallel(n_jobs=2" in proc.stdout + proc.stderr
    check_sweep(tmp_path / "sweep")


def test_a_multirun_through_the_submitit_local_launcher(tmp_path):
    proc = multirun(tmp_path / "sweep", "hydra/launcher=submitit_local",
                    "hydra.launcher.timeout_min=10")
    assert "Submitit 'local'" in proc.stdout + proc.stderr
    check_sweep(tmp_path / "sweep")


def sweeper_params(*overrides):
    with initialize_config_module(config_module="taskforge.conf", version_base=None):
        cfg = compose(config_name="config", overrides=list(overrides), return_hydra_config=True)
    return dict(cfg.hydra.sweeper.params), cfg


@pytest.mark.parametrize(("experiment", "expected"), [
    ("paper_search", {"agent.paper_config": "range(0,30)"}),
    ("random_search", {"agent.search_draw": "range(0,30)"}),
    ("init_study", {"agent.paper_config": "4,11,16,24", "seed": "range(0,5)"}),
])
def test_the_experiment_configs_are_the_studys_sweeps(experiment, expected):
    params, cfg = sweeper_params(f"+experiment={experiment}", "agent=trpo")
    assert params == expected
    assert cfg.steps == 50000


def test_the_quickstart_trains_ppo_beside_the_scripted_pid():
    params, cfg = sweeper_params("+experiment=quickstart")
    assert params == {"agent": "ppo,pid"}
    assert cfg.task.name == "DXL-Reacher"
    assert cfg.hydra.launcher.n_jobs == 2


def test_a_failing_job_does_not_stop_the_sweep(tmp_path):
    sweep = tmp_path / "sweep"
    proc = subprocess.run([sys.executable, "-m", "taskforge.cli", "run", "-m", "agent=ppo",
                           "agent.batch_size=256", "agent.opt_batch_size=512,64", "steps=100",
                           "progress=false", "tensorboard=false", f"hydra.sweep.dir={sweep}"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "taskforge: error: job 0" in proc.stderr and "agent.opt_batch_size" in proc.stderr
    assert "agent.opt_batch_size" in (sweep / "0_dxl_reacher_ppo" / "error.txt").read_text()
    meta = json.loads((sweep / "1_dxl_reacher_ppo" / "run.json").read_text())
    assert meta["status"] == "completed"
    with (sweep / "report" / "runs.csv").open(newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 1
