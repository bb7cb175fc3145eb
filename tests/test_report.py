"""``taskforge report``: tables and figures from synthetic run directories with known numbers."""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from taskforge import report
from taskforge.errors import ConfigError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
ROOT = Path(__file__).resolve().parents[1]

TASKS = ("DXL-Reacher", "UR-Reacher-2")
CONFIGS = ("paper-01", "paper-02", "paper-03", "paper-04")
SEEDS = (0, 1)
#: per-episode deviation from a run's performance (mean 0): 10 episodes of 10 steps each
PATTERN = tuple(np.arange(10) - 4.5)
LENGTH = 10
#: (task, algorithm) -> base performance of each configuration. PPO's order is the same on both
#: tasks (a monotone, non-linear map: Spearman 1, Pearson < 1); TRPO's is shuffled.
BASE = {
    ("DXL-Reacher", "PPO"): (-10.0, -20.0, -30.0, -40.0),
    ("UR-Reacher-2", "PPO"): (-1.0, -4.0, -9.0, -16.0),
    ("DXL-Reacher", "TRPO"): (-5.0, -15.0, -25.0, -35.0),
    ("UR-Reacher-2", "TRPO"): (-7.0, -3.0, -20.0, -11.0),
}
SCRIPTED = {"DXL-Reacher": ("pid", -50.0), "UR-Reacher-2": ("movej_script", -2.0)}


def offset(seed: int, c: int) -> float:
    """Seed 0 scores the base, seed 1 the base + (c + 1) / 2: mean base + (c + 1) / 4 and
    standard error (c + 1) / 4 over the two seeds."""
    return seed * (c + 1) * 0.5


def hyperparameters(algorithm: str, c: int) -> dict:
    if algorithm == "PPO":
        return {"batch_size": 256 * 2**c, "step_size": 1e-4 * (c + 1)}
    return {"batch_size": 512 * 2**c, "delta_kl": 0.01 * (c + 1)}


def write_run(run_dir: Path, meta: dict, returns, *, length: int = LENGTH,
              blank_wall_time: bool = False) -> Path:
    """A run directory as ``taskforge run`` writes it: run.json and episodes.csv."""
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run.json").write_text(json.dumps(meta))
    with (run_dir / "episodes.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["episode", "return", "length", "reason", "outcome", "seed", "wall_time_s",
                    "sim_time_s", "total_steps", "mean_cycle_ms", "max_lateness_ms",
                    "missed_cycles", "max_packet_age_ms"])
        for i, ret in enumerate(returns):
            wall = "" if blank_wall_time else 0.1 * (i + 1)
            w.writerow([i + 1, ret, length, "time limit", "", meta.get("seed"), wall,
                        0.04 * length * (i + 1), length * (i + 1), 40.0, 0.01, 0, 5.0])
    return run_dir


def learning_meta(task: str, algorithm: str, c: int, seed: int, **extra) -> dict:
    meta = {"task": task, "task_config": task.lower(), "agent": algorithm.lower(),
            "algorithm": algorithm, "learns": True, "configuration": CONFIGS[c],
            "hyperparameters": hyperparameters(algorithm, c), "seed": seed, "clock": "sim",
            "steps": 100, "status": "completed", "episodes": 10, "total_steps": 100,
            "mean_return": 0.0, "final_mean_return": 0.0}
    meta.update(extra)
    return meta


def scripted_meta(task: str, agent: str, seed: int = 0) -> dict:
    return {"task": task, "agent": agent, "algorithm": None, "learns": False,
            "configuration": None, "seed": seed, "status": "completed"}


def performance(task: str, algorithm: str, c: int, seed: int) -> float:
    return BASE[(task, algorithm)][c] + offset(seed, c)


def build_sweep(root: Path) -> Path:
    """A sweep-like tree: one job directory per run (some nested deeper, each with a
    ``.hydra`` directory), 2 tasks x 2 algorithms x 4 configurations x 2 seeds, one scripted
    run per task, and a failed run whose returns must be left out."""
    sweep = root / "multirun" / "2026-01-01_00-00-00"
    job = 0
    for task in TASKS:
        for algorithm in ("PPO", "TRPO"):
            for c in range(len(CONFIGS)):
                for seed in SEEDS:
                    perf = performance(task, algorithm, c, seed)
                    parent = sweep if job % 3 else sweep / "nested" / f"group{job}"
                    d = parent / f"{job}_{task}_{algorithm}_{c}_{seed}"
                    write_run(d, learning_meta(task, algorithm, c, seed),
                              [perf + p for p in PATTERN], blank_wall_time=seed == 1)
                    (d / ".hydra").mkdir()
                    (d / ".hydra" / "config.yaml").write_text("seed: 0\n")
                    job += 1
        agent, level = SCRIPTED[task]
        write_run(sweep / f"{job}_{task}_{agent}", scripted_meta(task, agent), [level] * 10)
        job += 1
    write_run(sweep / f"{job}_failed", learning_meta("DXL-Reacher", "PPO", 0, 2,
                                                     status="failed"), [1000.0] * 3)
    return sweep


def read_csv(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def is_png(path: Path) -> bool:
    import matplotlib.image

    if path.read_bytes()[:8] != PNG_MAGIC:
        return False
    image = matplotlib.image.imread(path)
    return image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The sweep and the report written from it (once for the module), with the warnings."""
    root = tmp_path_factory.mktemp("report")
    sweep = build_sweep(root)
    warnings: list[str] = []
    written = report.write_report([sweep], root / "out", warn=warnings.append)
    return sweep, root / "out", written, warnings


EXPECTED_FILES = {
    "runs.csv", "configurations.csv", "references.csv", "consistency.csv",
    "box_DXL-Reacher.png", "box_UR-Reacher-2.png",
    "sorted_DXL-Reacher.png", "sorted_UR-Reacher-2.png",
    "curves_DXL-Reacher.png", "curves_UR-Reacher-2.png",
    "curves_DXL-Reacher.csv", "curves_UR-Reacher-2.csv",
    "consistency_PPO_DXL-Reacher_vs_UR-Reacher-2.png",
    "consistency_TRPO_DXL-Reacher_vs_UR-Reacher-2.png",
}


# -- outputs --------------------------------------------------------------------------------
def test_every_table_and_figure_is_written(built):
    _, out, written, _ = built
    assert {p.name for p in written} == EXPECTED_FILES
    assert {p.name for p in out.iterdir()} == EXPECTED_FILES
    assert all(p.parent == out for p in written)
    for p in written:
        if p.suffix == ".png":
            assert is_png(p), p


def test_runs_table_lists_every_run_including_failed(built):
    sweep, out, _, warnings = built
    rows = read_csv(out / "runs.csv")
    assert len(rows) == 2 * 2 * 4 * 2 + 2 + 1
    assert {Path(r["path"]).parent.name for r in rows} >= {"group0", sweep.name}
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(failed) == 1
    assert failed[0]["excluded"] == "status failed"
    assert float(failed[0]["performance"]) == 1000.0
    assert any("failed" in w and "left out" in w for w in warnings)
    row = next(r for r in rows if r["configuration"] == "paper-03" and r["seed"] == "1"
               and r["task"] == "UR-Reacher-2" and r["algorithm"] == "TRPO")
    perf = performance("UR-Reacher-2", "TRPO", 2, 1)
    assert float(row["performance"]) == pytest.approx(perf)
    assert float(row["final_10_mean"]) == pytest.approx(perf)
    assert (row["agent"], row["status"], row["episodes"], row["total_steps"], row["excluded"]) \
        == ("trpo", "completed", "10", "100", "")
    scripted = next(r for r in rows if r["agent"] == "pid")
    assert scripted["algorithm"] == "" and scripted["configuration"] == ""


def test_configurations_table_matches_hand_computation(built):
    _, out, _, _ = built
    rows = read_csv(out / "configurations.csv")
    assert len(rows) == 2 * 2 * 4
    header = list(rows[0])
    assert header == ["task", "algorithm", "configuration", "batch_size", "delta_kl",
                      "step_size", "runs", "performance", "stderr", "seeds"]
    # DXL-Reacher PPO paper-03: seeds score -30 and -28.5: mean -29.25, standard error
    # std([-30, -28.5], ddof=1) / sqrt(2) = 1.06066 / 1.41421 = 0.75
    row = next(r for r in rows if (r["task"], r["algorithm"], r["configuration"])
               == ("DXL-Reacher", "PPO", "paper-03"))
    assert float(row["performance"]) == pytest.approx(-29.25)
    assert float(row["stderr"]) == pytest.approx(0.75)
    assert (row["runs"], row["seeds"]) == ("2", "0;1")  # the failed seed-2 run is left out
    assert (row["batch_size"], row["delta_kl"], float(row["step_size"])) == ("1024", "", 3e-4)
    for r in rows:
        c = CONFIGS.index(r["configuration"])
        base = BASE[(r["task"], r["algorithm"])][c]
        assert float(r["performance"]) == pytest.approx(base + (c + 1) / 4)
        assert float(r["stderr"]) == pytest.approx((c + 1) / 4)


def test_configurations_sorted_by_task_algorithm_then_performance(built):
    _, out, _, _ = built
    rows = read_csv(out / "configurations.csv")
    keys = [(r["task"], r["algorithm"], -float(r["performance"])) for r in rows]
    assert keys == sorted(keys)
    ur_trpo = [r["configuration"] for r in rows if r["task"] == "UR-Reacher-2"
               and r["algorithm"] == "TRPO"]
    assert ur_trpo == ["paper-02", "paper-01", "paper-04", "paper-03"]


def test_references_table_holds_the_scripted_levels(built):
    _, out, _, _ = built
    rows = read_csv(out / "references.csv")
    assert [(r["task"], r["agent"], r["runs"], float(r["performance"])) for r in rows] == [
        ("DXL-Reacher", "pid", "1", -50.0), ("UR-Reacher-2", "movej_script", "1", -2.0)]
    assert rows[0]["stderr"] == ""  # one run: no standard error


def config_means(task: str, algorithm: str) -> list[float]:
    return [BASE[(task, algorithm)][c] + (c + 1) / 4 for c in range(len(CONFIGS))]


def test_consistency_matches_scipy(built):
    from scipy import stats

    _, out, _, _ = built
    rows = {r["algorithm"]: r for r in read_csv(out / "consistency.csv")}
    assert set(rows) == {"PPO", "TRPO"}
    for algorithm, row in rows.items():
        a, b = config_means("DXL-Reacher", algorithm), config_means("UR-Reacher-2", algorithm)
        assert (row["task_a"], row["task_b"], row["n"]) == ("DXL-Reacher", "UR-Reacher-2", "4")
        assert row["configurations"] == ";".join(CONFIGS)
        p, s = stats.pearsonr(a, b), stats.spearmanr(a, b)
        assert float(row["pearson_r"]) == pytest.approx(p.statistic)
        assert float(row["pearson_p"]) == pytest.approx(p.pvalue)
        assert float(row["spearman_rho"]) == pytest.approx(s.statistic)
        assert float(row["spearman_p"]) == pytest.approx(s.pvalue, abs=1e-12)
    assert float(rows["PPO"]["spearman_rho"]) == pytest.approx(1.0)  # monotone construction
    assert float(rows["PPO"]["pearson_r"]) < 0.999  # ... but not linear
    # TRPO ranks (ascending) on DXL (4, 3, 2, 1), on UR (3, 4, 1, 2): 1 - 6 * 4 / (4 * 15)
    assert float(rows["TRPO"]["spearman_rho"]) == pytest.approx(0.6)


def test_learning_curve_csv_bins(built):
    _, out, _, _ = built
    rows = read_csv(out / "curves_DXL-Reacher.csv")
    # 10 episodes of 10 steps per run: bins of max(ceil(100 / 50), 10) = 10 steps, one
    # episode ending in each of the 10 bins (0, 10], (10, 20], ...
    assert len(rows) == 2 * 4 * 10
    group = [r for r in rows if (r["algorithm"], r["configuration"]) == ("PPO", "paper-03")]
    assert [(float(r["step_start"]), float(r["step_end"])) for r in group] == [
        (10.0 * i, 10.0 * (i + 1)) for i in range(10)]
    for i, r in enumerate(group):
        assert r["runs"] == "2"
        assert float(r["mean_return"]) == pytest.approx(-29.25 + PATTERN[i])
        assert float(r["stderr"]) == pytest.approx(0.75)
    # 8 configurations > 6 curves: each algorithm's best one is shown
    shown = {(r["algorithm"], r["configuration"]) for r in rows if r["shown"] == "true"}
    assert shown == {("PPO", "paper-01"), ("TRPO", "paper-01")}
    ur = read_csv(out / "curves_UR-Reacher-2.csv")
    assert {(r["algorithm"], r["configuration"]) for r in ur if r["shown"] == "true"} == {
        ("PPO", "paper-01"), ("TRPO", "paper-02")}


def test_few_configurations_all_get_a_curve(tmp_path):
    for c in range(3):
        for seed in SEEDS:
            write_run(tmp_path / "runs" / f"{c}_{seed}",
                      learning_meta("DXL-Reacher", "PPO", c, seed), [float(c)] * 10)
    report.write_report([tmp_path / "runs"], tmp_path / "out", warn=lambda m: None)
    rows = read_csv(tmp_path / "out" / "curves_DXL-Reacher.csv")
    assert {r["shown"] for r in rows} == {"true"}
    assert is_png(tmp_path / "out" / "curves_DXL-Reacher.png")


def test_bin_returns_averages_episodes_ending_in_each_bin():
    steps = np.array([3.0, 7.0, 12.0, 30.0])
    returns = np.array([1.0, 3.0, 5.0, 7.0])
    got = report.bin_returns(steps, returns, np.array([0.0, 10.0, 20.0, 30.0, 40.0]))
    np.testing.assert_allclose(got, [2.0, 5.0, 7.0, np.nan])  # right-closed bins


def test_step_edges_cover_the_runs_with_bins_no_shorter_than_an_episode(tmp_path):
    long_run = report.Run(tmp_path, "t", "a", "A", True, "c", {}, 0, "completed", {},
                          np.zeros(1000), np.arange(1, 1001) * 50.0)
    edges = report.step_edges([long_run])
    assert edges[0] == 0 and edges[-1] == 50_000 and len(edges) == report.MAX_BINS + 1
    short = report.Run(tmp_path, "t", "a", "A", True, "c", {}, 0, "completed", {},
                       np.zeros(3), np.array([40.0, 60.0, 150.0]))
    np.testing.assert_allclose(report.step_edges([short]), [0, 90, 180])


def test_no_pair_of_tasks_skips_consistency_without_error(tmp_path):
    for task, labels in (("A", ("x", "y", "custom-1")), ("B", ("x", "y", "custom-2"))):
        for i, label in enumerate(labels):
            write_run(tmp_path / "runs" / f"{task}_{label}",
                      {"task": task, "agent": "ppo", "algorithm": "PPO", "learns": True,
                       "configuration": label, "seed": 0}, [float(i)] * 4)
    written = report.write_report([tmp_path / "runs"], tmp_path / "out", warn=lambda m: None)
    names = {p.name for p in written}
    assert "consistency.csv" not in names
    assert not any(n.startswith("consistency_") for n in names)
    assert "references.csv" not in names  # no scripted run
    assert {"box_A.png", "box_B.png", "curves_A.csv"} <= names


def test_scripted_runs_only_give_tables_without_figures(tmp_path):
    write_run(tmp_path / "r", scripted_meta("DXL-Reacher", "pid"), [-1.0, -2.0])
    written = report.write_report([tmp_path], tmp_path / "out", warn=lambda m: None)
    assert {p.name for p in written} == {"runs.csv", "references.csv"}


def test_reference_agent_selects_the_levels(tmp_path):
    write_run(tmp_path / "runs" / "pid", scripted_meta("T", "pid"), [-1.0])
    write_run(tmp_path / "runs" / "random", scripted_meta("T", "random"), [-9.0])
    for c in range(2):
        write_run(tmp_path / "runs" / f"ppo{c}", learning_meta("T", "PPO", c, 0), [float(c)])
    warnings: list[str] = []
    report.write_report([tmp_path / "runs"], tmp_path / "out", reference_agents=["pid", "zero"],
                        warn=warnings.append)
    assert [r["agent"] for r in read_csv(tmp_path / "out" / "references.csv")] == ["pid"]
    assert any("'zero'" in w for w in warnings)


def test_safe_name():
    assert report.safe_name("DXL-Reacher") == "DXL-Reacher"
    assert report.safe_name("UR Reacher/2") == "UR_Reacher_2"
    assert report.safe_name("Soft-Q") == "Soft-Q"
    assert report.safe_name("/") == "unnamed"


def test_task_names_are_made_file_safe(tmp_path):
    for c in range(2):
        write_run(tmp_path / "runs" / str(c), learning_meta("Create Mover/v1", "PPO", c, 0),
                  [1.0, 2.0])
    written = report.write_report([tmp_path / "runs"], tmp_path / "out", warn=lambda m: None)
    assert "box_Create_Mover_v1.png" in {p.name for p in written}


def test_missing_optional_keys_and_running_run(tmp_path):
    d = tmp_path / "runs"
    write_run(d / "bare", {"task": "T", "agent": "ppo", "algorithm": "PPO"}, [1.0, 3.0])
    write_run(d / "live", {"task": "T", "agent": "ppo", "algorithm": "PPO", "status": "running"},
              [5.0])
    write_run(d / "empty", {"task": "T", "agent": "ppo", "algorithm": "PPO"}, [])
    warnings: list[str] = []
    report.write_report([d], tmp_path / "out", warn=warnings.append)
    (row,) = read_csv(tmp_path / "out" / "configurations.csv")
    assert (row["configuration"], row["runs"], float(row["performance"])) == ("default", "1", 2.0)
    runs = {Path(r["path"]).name: r for r in read_csv(tmp_path / "out" / "runs.csv")}
    assert runs["live"]["excluded"] == "status running"
    assert runs["empty"]["excluded"] == "no finished episode"
    assert runs["bare"]["total_steps"] == "20"  # from episodes.csv without run.json's
    assert len(warnings) == 2


def test_a_truncated_last_row_is_dropped(tmp_path):
    d = write_run(tmp_path / "r", learning_meta("T", "PPO", 0, 0), [1.0, 2.0])
    with (d / "episodes.csv").open("a") as fh:
        fh.write("3,-")
    run = report.load_run(d)
    assert list(run.returns) == [1.0, 2.0]


# -- errors ---------------------------------------------------------------------------------
def test_a_path_that_does_not_exist(tmp_path):
    with pytest.raises(ConfigError) as info:
        report.write_report([tmp_path / "nope"], tmp_path / "out")
    assert info.value.path == str(tmp_path / "nope")
    assert not (tmp_path / "out").exists()


def test_no_run_directory(tmp_path):
    (tmp_path / "sweep" / "0_job").mkdir(parents=True)
    (tmp_path / "sweep" / "0_job" / "episodes.csv").write_text("episode,return\n")
    with pytest.raises(ConfigError, match="run directories"):
        report.write_report([tmp_path / "sweep"], tmp_path / "out")


def test_a_file_instead_of_a_directory(tmp_path):
    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(ConfigError, match="a directory"):
        report.find_run_dirs([tmp_path / "f.txt"])


@pytest.mark.parametrize("text, expected", [
    ("{not json", "valid JSON"),
    ("[1, 2]", "a JSON object"),
    ('{"agent": "ppo"}', "'task'"),
    ('{"task": "T", "agent": 3}', "'agent'"),
    ('{"task": "T", "agent": "ppo", "hyperparameters": [1]}', "hyperparameters"),
])
def test_malformed_run_json_names_the_file(tmp_path, text, expected):
    d = write_run(tmp_path / "sweep" / "0", learning_meta("T", "PPO", 0, 0), [1.0])
    (d / "run.json").write_text(text)
    with pytest.raises(ConfigError) as info:
        report.write_report([tmp_path / "sweep"], tmp_path / "out")
    assert info.value.path == str(d / "run.json")
    assert expected in info.value.expected
    assert str(d / "run.json") in str(info.value)


@pytest.mark.parametrize("text, expected", [
    ("episode,length\n1,10\n", "'return' column"),
    ("episode,return\n1,abc\n2,1.0\n", "a number in column 'return'"),
])
def test_malformed_episodes_csv_names_the_file(tmp_path, text, expected):
    d = write_run(tmp_path / "0", learning_meta("T", "PPO", 0, 0), [1.0])
    (d / "episodes.csv").write_text(text)
    with pytest.raises(ConfigError) as info:
        report.load_run(d)
    assert info.value.path == str(d / "episodes.csv")
    assert expected in info.value.expected


# -- main -----------------------------------------------------------------------------------
def test_main_writes_into_out_and_prints_one_line_per_file(built, tmp_path, capsys):
    sweep = built[0]
    out = tmp_path / "elsewhere"
    assert report.main([str(sweep), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert sorted(Path(line).name for line in lines) == sorted(EXPECTED_FILES)
    assert all(Path(line).parent == out and Path(line).exists() for line in lines)
    assert "taskforge: warning:" in captured.err and "failed" in captured.err


def test_main_defaults_to_report_under_the_one_dir(tmp_path, capsys):
    for c in range(2):
        write_run(tmp_path / "sweep" / str(c), learning_meta("T", "PPO", c, 0), [1.0])
    assert report.main([str(tmp_path / "sweep")]) == 0
    assert (tmp_path / "sweep" / "report" / "runs.csv").exists()
    capsys.readouterr()


def test_main_reference_agents_repeatable_and_comma_separated(tmp_path, capsys):
    for agent in ("pid", "random", "zero"):
        write_run(tmp_path / "runs" / agent, scripted_meta("T", agent), [-1.0])
    out = tmp_path / "out"
    assert report.main([str(tmp_path / "runs"), "--out", str(out), "--reference-agent",
                        "pid,random", "--reference-agent", "zero"]) == 0
    assert len(read_csv(out / "references.csv")) == 3
    assert report.main([str(tmp_path / "runs"), "--out", str(out), "--reference-agent",
                        "pid"]) == 0
    assert [r["agent"] for r in read_csv(out / "references.csv")] == ["pid"]
    capsys.readouterr()


def test_main_bad_arguments_raise_config_error(tmp_path, capsys):
    with pytest.raises(ConfigError):
        report.main([])
    with pytest.raises(ConfigError):
        report.main([str(tmp_path), "--bogus"])
    with pytest.raises(ConfigError):
        report.main([str(tmp_path / "missing")])
    assert report.main(["--help"]) == 0
    assert "--reference-agent" in capsys.readouterr().out


# -- the Hydra callback ---------------------------------------------------------------------
def test_callback_writes_the_report_into_the_sweep_dir(tmp_path):
    for c in range(2):
        write_run(tmp_path / "sweep" / f"{c}_job", learning_meta("T", "PPO", c, 0), [1.0])
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(tmp_path / "sweep")}}})
    report.ReportCallback().on_multirun_end(config=config, config_name="config")
    assert (tmp_path / "sweep" / "report" / "configurations.csv").exists()


def test_callback_never_raises(tmp_path, caplog):
    (tmp_path / "sweep").mkdir()
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(tmp_path / "sweep")}}})
    with caplog.at_level(logging.WARNING, logger="taskforge.report"):
        report.ReportCallback().on_multirun_end(config=config)
        report.ReportCallback().on_multirun_end(config=OmegaConf.create({}))
    messages = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(messages) == 2 and all("report of the sweep not written" in m for m in messages)
    assert any("ConfigError" in m for m in messages)


def test_callback_options(tmp_path):
    write_run(tmp_path / "sweep" / "0", scripted_meta("T", "pid"), [1.0])
    write_run(tmp_path / "sweep" / "1", scripted_meta("T", "zero"), [2.0])
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(tmp_path / "sweep")}}})
    report.ReportCallback(out="figs", reference_agents=["zero"]).on_multirun_end(config)
    assert [r["agent"] for r in read_csv(tmp_path / "sweep" / "figs" / "references.csv")] == [
        "zero"]


APP = """
    import csv, json
    from pathlib import Path

    import hydra
    from hydra.core.hydra_config import HydraConfig


    @hydra.main(config_path=None, config_name=None, version_base=None)
    def app(cfg):
        d = Path(HydraConfig.get().runtime.output_dir)
        meta = {"task": "T", "agent": "ppo", "algorithm": "PPO", "learns": True,
                "configuration": f"paper-{cfg.c:02d}", "seed": 0, "status": "completed"}
        (d / "run.json").write_text(json.dumps(meta))
        with (d / "episodes.csv").open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["episode", "return", "length", "total_steps"])
            w.writerows([[i + 1, cfg.c + i, 5, 5 * (i + 1)] for i in range(4)])


    if __name__ == "__main__":
        app()
"""


def test_callback_in_a_real_hydra_multirun(tmp_path):
    """Hydra passes the composed config: ``hydra.sweep.dir`` (with a ``now`` interpolation,
    resolved once for the whole sweep) is where the jobs wrote their runs."""
    (tmp_path / "app.py").write_text(textwrap.dedent(APP))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, "app.py", "-m", "+c=1,2,3",
           "hydra.sweep.dir=multirun/${now:%H-%M-%S-%f}",
           "+hydra.callbacks.report._target_=taskforge.report.ReportCallback"]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    (sweep,) = (tmp_path / "multirun").iterdir()
    rows = read_csv(sweep / "report" / "configurations.csv")
    assert [(r["configuration"], float(r["performance"])) for r in rows] == [
        ("paper-03", 4.5), ("paper-02", 3.5), ("paper-01", 2.5)]
    assert "not written" not in proc.stderr + proc.stdout


# -- import ---------------------------------------------------------------------------------
def test_import_loads_neither_matplotlib_nor_scipy():
    code = ("import sys, taskforge.report; "
            "print(sorted(m for m in ('matplotlib', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, check=True).stdout
    assert out.strip() == "[]"


def test_nan_is_an_empty_cell():
    assert report._fmt(math.nan) == "" and report._fmt(None) == ""
    assert report._fmt(0.1 + 0.2) == "0.3" and report._fmt({"b": 1}) == '{"b": 1}'
