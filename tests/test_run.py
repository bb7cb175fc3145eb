"""``taskforge.run``: prepare + execute on the simulated clock, and the run directory it writes."""

from __future__ import annotations

import csv
import json

import pytest
from omegaconf import OmegaConf

from taskforge.compose import compose_task
from taskforge.config import load_config
from taskforge.errors import ConfigError, UnknownNameError
from taskforge.run import EPISODE_COLUMNS, execute, prepare

TIMING_KEYS = {"steps", "action_cycle_ms", "cycle_error_ms", "mean_cycle_ms", "missed_cycles",
               "packet_age_ms", "devices"}
PERCENTILES = {"p50", "p99", "max"}


def run(tmp_path, *overrides, steps=200):
    prep = prepare(load_config(["task=dxl_reacher", "agent=pid", f"steps={steps}", "seed=3",
                                "progress=false", *overrides]))
    run_dir = tmp_path / "run"
    summary = execute(prep, run_dir)
    return prep, run_dir, summary


def timing_of(summary):
    """The timing summary ``execute`` returns (alone, or under ``timing`` with the returns)."""
    return summary.get("timing", summary)


def rows(run_dir):
    with (run_dir / "episodes.csv").open(newline="") as fh:
        reader = csv.DictReader(fh)
        return reader.fieldnames, list(reader)


@pytest.fixture(scope="module")
def reacher_run(tmp_path_factory):
    return run(tmp_path_factory.mktemp("reacher"))


def test_run_directory_files(reacher_run):
    _, run_dir, _ = reacher_run
    assert {p.name for p in run_dir.iterdir()} == {"config.yaml", "episodes.csv", "timing.json",
                                                   "run.log", "run.json", "tb", "checkpoints"}


def test_config_yaml_reloads_and_rebuilds_the_run(reacher_run):
    prep, run_dir, _ = reacher_run
    cfg = OmegaConf.load(run_dir / "config.yaml")
    assert "hydra" not in cfg
    assert cfg.task.name == "DXL-Reacher"
    assert cfg.task.devices.dxl.type == "dxl_mx64"
    assert cfg.task.timing.action_cycle == 0.04
    assert cfg.agent.type == "pid" and cfg.agent.kp == 3000.0
    assert (cfg.steps, cfg.seed, cfg.clock, cfg.progress) == (200, 3, "sim", False)
    assert OmegaConf.to_container(cfg) == prep.config
    again = prepare(cfg)
    assert again.params == prep.params
    assert again.agent_params == prep.agent_params
    assert again.task.name == prep.task.name and again.task.timing == prep.task.timing
    assert compose_task(cfg.task).config == prep.task.config


def test_episodes_csv_one_row_per_finished_episode(reacher_run):
    _, run_dir, _ = reacher_run
    header, data = rows(run_dir)
    assert tuple(header) == EPISODE_COLUMNS
    assert len(data) == 4  # 200 steps of 50-step episodes
    assert [int(r["episode"]) for r in data] == [1, 2, 3, 4]
    assert [int(r["total_steps"]) for r in data] == [50, 100, 150, 200]
    for r in data:
        assert int(r["length"]) == 50
        assert r["reason"] == "time limit"
        assert int(r["seed"]) == 3
        assert -50.0 < float(r["return"]) < 0.0
        assert float(r["mean_cycle_ms"]) == pytest.approx(40.0)
        assert float(r["max_lateness_ms"]) == 0.0
        assert int(r["missed_cycles"]) == 0
        assert float(r["max_packet_age_ms"]) == pytest.approx(0.0, abs=1e-6)
        assert r["wall_time_s"] == ""  # simulated clock: the file repeats byte for byte
    sim = [float(r["sim_time_s"]) for r in data]
    assert sim == sorted(sim) and len(set(sim)) == 4
    assert sim[0] >= 2.0 - 1e-3  # at least the episode


def test_timing_json_keys(reacher_run):
    _, run_dir, summary = reacher_run
    data = json.loads((run_dir / "timing.json").read_text())
    assert data == timing_of(summary)
    assert set(data) >= TIMING_KEYS
    assert data["steps"] == 200
    assert data["action_cycle_ms"] == pytest.approx(40.0)
    assert data["mean_cycle_ms"] == pytest.approx(40.0)
    assert data["missed_cycles"] == 0
    assert set(data["cycle_error_ms"]) == PERCENTILES
    assert set(data["packet_age_ms"]) == PERCENTILES
    assert data["cycle_error_ms"]["max"] == pytest.approx(0.0, abs=1e-9)
    assert data["packet_age_ms"]["max"] == pytest.approx(0.0, abs=1e-6)
    assert set(data["devices"]) == {"dxl"}
    assert data["devices"]["dxl"]["packets"] > 4 * 200


def test_timing_json_has_lateness_statistics(reacher_run):
    _, run_dir, _ = reacher_run
    data = json.loads((run_dir / "timing.json").read_text())
    late = [k for k in data if "lateness" in k]
    assert late and set(data[late[0]]) == PERCENTILES


def test_run_log_is_quiet_on_time_limits(reacher_run):
    _, run_dir, _ = reacher_run
    assert (run_dir / "run.log").read_text() == "checkpoint at step 200 (episode 4)\n"


def test_the_last_episode_is_finished_not_cut(tmp_path):
    _, run_dir, summary = run(tmp_path, steps=220)
    _, data = rows(run_dir)
    assert [int(r["total_steps"]) for r in data] == [50, 100, 150, 200, 250]
    assert timing_of(summary)["steps"] == 250


def test_a_task_without_a_time_limit_is_cut_one_episode_after_steps(tmp_path):
    _, run_dir, _ = run(tmp_path, "task.terminations=[]", steps=30)
    _, data = rows(run_dir)
    assert [(int(r["length"]), r["reason"]) for r in data] == [(80, "end of run")]


def test_reset_warnings_and_limit_endings_go_to_run_log(tmp_path):
    _, run_dir, _ = run(tmp_path, "agent=random", "task.reset.1.timeout_s=0.05",
                        "task.terminations.1.above=24", steps=60)
    text = (run_dir / "run.log").read_text()
    assert "reset: move_to dxl -75 deg: still " in text
    assert "episode 1 ended: dxl.temperature_c = 25 above the limit 24" in text
    _, data = rows(run_dir)
    assert data[0]["reason"] == "dxl.temperature_c = 25 above the limit 24"
    assert int(data[0]["length"]) == 1


def test_same_seed_same_returns(tmp_path):
    _, a, _ = run(tmp_path / "a", "agent=random", steps=100)
    _, b, _ = run(tmp_path / "b", "agent=random", steps=100)
    ra = [r["return"] for r in rows(a)[1]]
    rb = [r["return"] for r in rows(b)[1]]
    assert ra == rb and len(ra) == 2


# -- errors ---------------------------------------------------------------------------------
@pytest.mark.parametrize(("override", "error", "match"), [
    pytest.param("agent.kp=-1", ConfigError, r"^agent\.kp: expected a value >= 0(\.0)?, found -1",
                 id="negative-kp"),
    pytest.param("agent.kp=fast", ConfigError, r"^agent\.kp: expected a number, found 'fast'",
                 id="kp-not-a-number"),
    pytest.param("agent.kq=1", UnknownNameError,
                 r"^agent\.kq: expected a known parameter .*did you mean 'kp'\?", id="misspelt-kp"),
    pytest.param("steps=0", ConfigError, r"^steps: expected a value >= 1", id="zero-steps"),
    pytest.param("task.timing.episode=0.01", ConfigError,
                 r"^task\.timing\.episode: expected at least one action cycle", id="short-episode"),
])
def test_invalid_config_is_rejected_before_running(override, error, match):
    with pytest.raises(error, match=match):
        prepare(load_config(["task=dxl_reacher", "agent=pid", override]))


def test_deleting_a_list_item_is_a_config_error_not_a_traceback():
    with pytest.raises(ConfigError, match=r"^overrides: expected overrides Hydra can apply"):
        load_config(["~task.terminations.0"])


def test_unknown_pid_label_fails_at_execute(tmp_path):
    prep = prepare(load_config(["agent=pid", "agent.position=dxl.pos", "steps=10",
                                "progress=false"]))
    with pytest.raises(UnknownNameError, match=r"^agent\.position: expected a known observation "
                       r"of this task .*found 'dxl\.pos'"):
        execute(prep, tmp_path / "run")
    assert (tmp_path / "run" / "config.yaml").exists()
