"""The ``taskforge`` command: plugins, check, usage and errors (in process where possible)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import types

import pytest

import taskforge.registry as registry_mod
from taskforge.cli import main
from taskforge.errors import ConfigError
from taskforge.registry import REGISTRY

BUILTINS = {
    "device": ["dxl_mx64"],
    "observation": ["device_field", "joint_position", "joint_velocity", "previous_action",
                    "target"],
    "reward": ["abs_distance", "abs_precision"],
    "termination": ["device_limit", "time_limit"],
    "target": ["moving_angle", "uniform_angle"],
    "reset": ["move_to", "stop", "wait_cool"],
    "agent": ["pid", "random", "zero"],
}


def run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


# -- plugins --------------------------------------------------------------------------------
def test_plugins_lists_every_builtin(capsys):
    code, out, err = run(capsys, "plugins")
    assert code == 0
    assert err == ""
    lines = out.splitlines()
    assert re.fullmatch(r"kind\s+name\s+origin", lines[0])
    rows = {tuple(line.split(None, 2)) for line in lines[1:] if not line.startswith("failed:")}
    for kind, names in BUILTINS.items():
        for name in names:
            assert (kind, name, "built-in") in rows, f"{kind} {name} missing from {out}"


def test_plugins_columns_are_aligned(capsys):
    _, out, _ = run(capsys, "plugins")
    lines = out.splitlines()
    name_col = lines[0].index("name")
    origin_col = lines[0].index("origin")
    for line in lines[1:]:
        assert line[name_col - 2:name_col] == "  " and line[name_col] != " "
        assert line[origin_col:].strip() and line[origin_col - 2:origin_col] == "  "


def test_plugins_order_follows_kinds(capsys):
    _, out, _ = run(capsys, "plugins")
    kinds = [line.split()[0] for line in out.splitlines()[1:]]
    order = [*registry_mod.KINDS, "simulator"]
    assert kinds == sorted(kinds, key=order.index)


def test_plugins_rejects_arguments(capsys):
    code, _, err = run(capsys, "plugins", "--all")
    assert code == 2
    assert err == "taskforge: error: plugins: expected no arguments, found '--all'\n"


def test_plugins_reports_a_broken_plugin(capsys, monkeypatch):
    class EP:
        name, value = "dxl_x", "tf_dxl_x:register"
        dist = types.SimpleNamespace(name="tf-dxl-x", version="0.3")

        def load(self):
            raise ImportError("No module named 'tf_dxl_x'")

    REGISTRY.load_builtins()
    monkeypatch.setattr(registry_mod, "md",
                        types.SimpleNamespace(entry_points=lambda *, group: [EP()]))
    monkeypatch.setattr(REGISTRY, "_loaded_eps", set())
    monkeypatch.setattr(REGISTRY, "failures", [])
    code, out, _ = run(capsys, "plugins")
    assert code == 0
    assert ("failed: entry point 'dxl_x' of tf-dxl-x: ImportError: No module named 'tf_dxl_x'"
            in out.splitlines())
    assert "dxl_mx64" in out


# -- check ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tracker_output():
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["check", "task=dxl_tracker"])
    return code, out.getvalue(), err.getvalue()


def test_check_tracker_succeeds(tracker_output):
    code, out, err = tracker_output
    assert code == 0
    assert err == ""
    assert out.splitlines()[0] == "DXL-Tracker  (gymnasium id taskforge/DXL-Tracker-v0)"


def test_check_tracker_timing_and_devices(tracker_output):
    out = tracker_output[1]
    assert "timing: action cycle 40 ms, episode 4 s (100 steps), reward scale 1" in out
    dev = re.search(r"^  dxl: dxl_mx64 id 1 on sim at 1000000 baud, rw cycle 10 ms, .*$", out,
                    re.M)
    assert dev, out
    assert "|current| <= 50 mA" in dev.group(0)
    assert "angle [-90.0, 90.0] deg" in dev.group(0)
    assert "4 read-write cycles per action cycle" in dev.group(0)
    assert "command timeout 1 s" in dev.group(0)


def test_check_tracker_observation_slices(tracker_output):
    out = tracker_output[1]
    assert "observations (5 values):" in out
    slices = re.findall(r"^  \[(\d+):(\d+)\] (\S+) \((\w+)\) bounds (.*)$", out, re.M)
    assert [(int(a), int(b), name, kind) for a, b, name, kind, _ in slices] == [
        (0, 1, "dxl.position_rad", "joint_position"),
        (1, 2, "dxl.velocity_rad_s", "joint_velocity"),
        (2, 3, "goal", "target"),
        (3, 4, "goal@-0.05s", "target"),
        (4, 5, "previous_action", "previous_action"),
    ]
    bounds = {name: b for _, _, name, _, b in slices}
    assert bounds["dxl.position_rad"] == "[-3.14159, 3.14159]"
    assert bounds["goal"] == "[-1.0472, 1.0472]"
    assert bounds["previous_action"] == "[-1, 1]"


def test_check_tracker_actions_rewards_resets(tracker_output):
    out = tracker_output[1]
    assert "actions (normalized [-1, 1] -> device units):\n  [0] dxl.goal_current_ma: [-50, 50]" \
        in out
    assert re.search(r"^  distance: abs_distance weight -1 \(device=dxl, target=goal, "
                     r"field=position_rad, component=0\)$", out, re.M)
    terms = re.findall(r"^  (\w+) \[(\w[\w ]*)\] \(", out, re.M)
    assert terms == [("time_limit", "truncates"), ("device_limit", "truncates")]
    steps = re.findall(r"^  (\d+)\. (\w+)( when .*?)? \((.*)\)$", out, re.M)
    assert [(n, t) for n, t, _, _ in steps] == [("1", "wait_cool"), ("2", "move_to")]
    assert "device=dxl, below_c=50.0" in steps[0][3]
    assert "device=dxl, position_deg=0.0" in steps[1][3]


def test_check_section_order(tracker_output):
    out = tracker_output[1]
    heads = [line for line in out.splitlines() if not line.startswith(" ")]
    assert [h.split()[0] for h in heads[1:]] == [
        "timing:", "devices:", "actions", "observations", "rewards", "terminations:", "targets:",
        "reset:", "agent:"]


def test_check_default_task_is_reacher(capsys):
    code, out, err = run(capsys, "check")
    assert code == 0, err
    assert out.startswith("DXL-Reacher  (gymnasium id taskforge/DXL-Reacher-v0)\n")
    assert "observations (4 values):" in out


def test_check_applies_overrides(capsys):
    code, out, err = run(capsys, "check", "task=dxl_reacher", "task.rewards.distance.weight=-2.5",
                         "task.timing.episode=4.0")
    assert code == 0, err
    assert "distance: abs_distance weight -2.5" in out
    assert "episode 4 s (100 steps)" in out


def test_check_ignores_hydra_keys(capsys):
    code, out, err = run(capsys, "check", "task=dxl_tracker", "hydra.job.chdir=true")
    assert code == 0, err
    assert out.startswith("DXL-Tracker")


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (["check", "task=dxl_reacher", "task.rewards.distance.weight=high"],
         r"task\.rewards\.distance\.weight: expected a number, found 'high'"),
        (["check", "task=nope"],
         r"task: expected a known task config \([^)]*dxl_reacher, [^)]*dxl_tracker[^)]*\), "
         r"found 'nope'"),
        (["check", "task=dxl_reacher", "task.devices.dxl.rw_cycle=0.003"],
         r"task\.devices\.dxl\.rw_cycle: expected a read-write cycle that divides"),
        (["check", "agent=pdi"], r"agent: expected a known agent config .*found 'pdi' "
                                 r"\(did you mean 'pid'\?\)"),
        (["check", "steps=0"], r"steps: expected a value >= 1, found 0"),
        (["check", "task.rewards.distance.wieght=1"], r"task\.rewards\.distance\.wieght: "),
        (["check", "-v"], r"arguments: expected key=value overrides, found '-v'"),
        (["check", "-m"], r"arguments: expected no -m for check"),
        (["check", "dxl_reacher"], r"arguments: expected key=value overrides \(e\.g\. "
                                   r"task=dxl_reacher\), found 'dxl_reacher'"),
        (["nope"], r"command: expected one of run, check, plugins, sim, report, found 'nope'"),
        (["sim", "nope"], r"sim: expected a known simulator \([^)]*dxl[^)]*\), found 'nope'"),
    ],
    ids=["weight_high", "unknown_task", "rw_cycle", "unknown_agent", "run_param", "unknown_key",
         "flag", "multirun", "bare_word", "unknown_command", "unknown_simulator"],
)
def test_config_errors_exit_2_with_one_line(capsys, args, pattern):
    code, out, err = run(capsys, *args)
    assert code == 2
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("taskforge: error: ")
    assert re.search(pattern, lines[0]), lines[0]


def test_no_arguments_prints_usage_and_exits_2(capsys):
    code, out, _ = run(capsys)
    assert code == 2
    assert out.startswith("usage:\n")
    for command in ("run", "check", "plugins", "sim"):
        assert f"taskforge {command}" in out


@pytest.mark.parametrize("flag", ["-h", "--help", "help"])
def test_help_exits_0(capsys, flag):
    code, out, _ = run(capsys, flag)
    assert code == 0
    assert out.startswith("usage:\n")


# -- the real process: exit code and stderr -------------------------------------------------
def _cli():
    exe = shutil.which("taskforge")
    return [exe] if exe else [sys.executable, "-m", "taskforge.cli"]


def test_unknown_command_process_exits_2():
    proc = subprocess.run([*_cli(), "frobnicate"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr == ("taskforge: error: command: expected one of run, check, plugins, sim, "
                           "report, "
                           "found 'frobnicate'\n")


def test_check_process_exits_0():
    proc = subprocess.run([sys.executable, "-m", "taskforge.cli", "check", "task=dxl_tracker"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert "[4:5] previous_action (previous_action)" in proc.stdout


@pytest.mark.parametrize(("args", "pattern"), [
    (["report", "/nonexistent/runs"], r"^taskforge: error: /nonexistent/runs: expected "),
    (["run", "resume=/nonexistent/run"], r"^taskforge: error: resume: expected a run directory"),
    (["run", "resume=/nonexistent/run", "seed=3"], r"^taskforge: error: "),
], ids=["report-missing-dir", "resume-missing-dir", "resume-with-other-keys"])
def test_report_and_resume_errors_exit_2_with_one_line(args, pattern):
    proc = subprocess.run([*_cli(), *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(pattern, lines[0]), proc.stderr


def test_resume_refuses_to_change_the_seed(tmp_path):
    from taskforge.run import resume_config

    (tmp_path / "config.yaml").write_text("seed: 0\nsteps: 10\n")
    with pytest.raises(ConfigError, match=r"^seed: expected only .* may change on a resume"):
        resume_config(tmp_path, ["resume=x", "seed=3"])
    cfg, _ = resume_config(tmp_path, ["resume=x", "steps=20"])
    assert cfg.steps == 20 and cfg.resume is None


def test_check_prints_a_learners_resolved_hyperparameters(capsys):
    assert main(["check", "agent=trpo", "agent.paper_config=8"]) == 0
    out = capsys.readouterr().out
    assert "agent: trpo (TRPO, configuration paper-08)" in out
    assert "batch_size=512" in out and "delta_kl=0.01882" in out


def test_plugins_lists_the_simulators_too(capsys):
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    for name in ("dxl", "ur5", "create2"):
        assert re.search(rf"^simulator\s+{name}\s+built-in$", out, re.M)
