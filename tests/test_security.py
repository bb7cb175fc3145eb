"""The claims of SECURITY.md, one or more tests each (the test names are cited there).

Task files and agent YAML are data: they name registered parts and carry values checked against
typed dataclasses; nothing in them is imported, instantiated or evaluated. Simulators listen on
loopback or on ptys. Checkpoints load without unpickling code. Shared memory is owner-only.
"""

from __future__ import annotations

import os
import pickle
import re
import socket
import stat
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

import taskforge
from taskforge.compose import compose_task
from taskforge.config import load_config
from taskforge.errors import ConfigError, UnknownNameError

PACKAGE = Path(taskforge.__file__).resolve().parent
SENTINEL = "tf_security_sentinel"


def _task(name: str = "dxl_reacher") -> dict:
    """A shipped task as a plain mapping, to be edited by a test."""
    return OmegaConf.to_container(load_config([f"task={name}"]).task, resolve=True)


def _sources() -> list[tuple[Path, str]]:
    return [(p, p.read_text()) for p in sorted(PACKAGE.rglob("*.py"))]


# -- what a task file can and cannot do ---------------------------------------------------------
@pytest.mark.parametrize(("where", "path"), [
    (lambda t: t, "task._target_"),
    (lambda t: t["devices"]["dxl"], "task.devices.dxl._target_"),
    (lambda t: t["devices"]["dxl"]["limits"], "task.devices.dxl.limits._target_"),
    (lambda t: t["rewards"]["distance"], "task.rewards.distance._target_"),
    (lambda t: t["observations"][0], "task.observations[0]._target_"),
    (lambda t: t["targets"]["goal"], "task.targets.goal._target_"),
    (lambda t: t["terminations"][0], "task.terminations[0]._target_"),
    (lambda t: t["actions"][0], "task.actions[0]._target_"),
])
def test_target_key_anywhere_in_a_task_is_refused(where, path):
    task = _task()
    where(task)["_target_"] = "os.system"
    with pytest.raises(UnknownNameError) as err:
        compose_task(task)
    assert err.value.path == path
    assert err.value.name == "_target_"


def test_target_key_by_override_is_refused():
    from taskforge.run import prepare

    with pytest.raises(ConfigError) as err:
        prepare(load_config(["task.devices.dxl._target_=os.system"]))
    assert err.value.path == "task.devices.dxl._target_"
    with pytest.raises(ConfigError) as err:
        prepare(load_config(["agent=ppo", "agent._target_=os.system"]))
    assert err.value.path == "agent._target_"


@pytest.fixture
def sentinel(tmp_path, monkeypatch):
    """A module on sys.path that records its import (a flag file and sys.modules)."""
    flag = tmp_path / "imported"
    (tmp_path / f"{SENTINEL}.py").write_text(
        f"open({str(flag)!r}, 'w').close()\n\ndef thing(*a, **k):\n    return None\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop(SENTINEL, None)
    yield flag
    sys.modules.pop(SENTINEL, None)


@pytest.mark.parametrize("name", [SENTINEL, f"{SENTINEL}:thing", f"{SENTINEL}.thing",
                                  "os.system", "builtins.eval", "os:system"])
@pytest.mark.parametrize("kind", ["device", "observation", "reward"])
def test_part_type_is_a_registered_name_never_an_import_path(sentinel, kind, name):
    task = _task()
    spec = {"device": task["devices"]["dxl"], "observation": task["observations"][0],
            "reward": task["rewards"]["distance"]}[kind]
    spec["type"] = name
    with pytest.raises(UnknownNameError) as err:
        compose_task(task)
    assert err.value.path.endswith(".type") and err.value.kind == kind
    assert SENTINEL not in sys.modules and not sentinel.exists()


def test_agent_type_is_a_registered_name_never_an_import_path(sentinel):
    from taskforge.run import prepare

    with pytest.raises(UnknownNameError) as err:
        prepare(load_config([f"agent.type={SENTINEL}:thing"]))
    assert err.value.path == "agent.type"
    assert SENTINEL not in sys.modules and not sentinel.exists()


def test_taskforge_never_calls_hydra_instantiate_or_imports_a_configured_name():
    for path, text in _sources():
        assert "instantiate" not in text, path
        assert "_locate" not in text and "__import__" not in text, path
        assert not re.search(r"\b(eval|exec)\(", text), path
    # the two import_module calls: the built-in module list, and `taskforge sim` (a simulator
    # name from the built-in table or an installed plugin's entry point)
    calls = [(p.name, len(re.findall(r"import_module\(", t))) for p, t in _sources()
             if "import_module(" in t]
    assert sorted(calls) == [("cli.py", 1), ("registry.py", 1)]


def test_task_interpolation_reads_environment_variables_only_as_values(monkeypatch):
    monkeypatch.setenv("TF_SECURITY_VALUE", "FromEnv")
    cfg = load_config(["task.name=${oc.env:TF_SECURITY_VALUE}"])
    assert compose_task(cfg.task).name == "FromEnv"  # a string value, then validated
    cfg = load_config(["task.name=${tf_no_such_resolver:os.system}"])
    with pytest.raises(ConfigError) as err:
        compose_task(cfg.task)
    assert err.value.path == "task.name"


def test_taskforge_registers_no_omegaconf_resolver():
    from omegaconf.basecontainer import BaseContainer

    import taskforge.compose
    import taskforge.run  # noqa: F401

    hydras = {"hydra", "now", "python_version"}  # Hydra's own; the rest are OmegaConf's oc.*
    assert {n for n in BaseContainer._resolvers if not n.startswith("oc.")} <= hydras


def test_shipped_configs_name_one_target_the_report_callback():
    found = []
    for path in sorted((PACKAGE / "conf").rglob("*.yaml")):
        for m in re.finditer(r"^\s*_target_:\s*(\S+)", path.read_text(), re.M):
            found.append((path.relative_to(PACKAGE).as_posix(), m.group(1)))
    assert found == [("conf/config.yaml", "taskforge.report.ReportCallback")]
    for path in sorted((PACKAGE / "conf" / "task").glob("*.yaml")) + sorted(
            (PACKAGE / "conf" / "agent").glob("*.yaml")):
        assert "@package" not in path.read_text(), path


def test_resume_ignores_a_hydra_section_in_config_yaml(tmp_path):
    """A run directory's config.yaml is data too: its ``hydra:`` key is never instantiated."""
    from taskforge.run import prepare, resume_config

    flag = tmp_path / "pwned"
    cfg = OmegaConf.to_container(load_config(["agent=zero"]), resolve=False)
    assert "hydra" not in cfg  # compose() leaves the hydra node out
    cfg["hydra"] = {"callbacks": {"x": {"_target_": "builtins.open", "_args_": [str(flag), "w"]}}}
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))
    cfg, choices = resume_config(tmp_path, [])
    prepare(cfg, choices)
    assert not flag.exists()


def test_task_file_cannot_reach_the_hydra_section(tmp_path):
    conf = tmp_path / "conf" / "task"
    conf.mkdir(parents=True)
    flag = tmp_path / "pwned"
    body = textwrap.indent((PACKAGE / "conf" / "task" / "dxl_reacher.yaml").read_text(), "  ")
    (conf / "evil.yaml").write_text(
        "# @package _global_\ntask:\n" + body + "hydra:\n  callbacks:\n    evil:\n"
        f"      _target_: builtins.open\n      _args_: [{str(flag)!r}, w]\n")
    proc = subprocess.run(
        [sys.executable, "-m", "taskforge.cli", "run", "-m",
         f"hydra.searchpath=[file://{tmp_path / 'conf'}]", "task=evil", "agent=zero",
         "steps=50", "progress=false", "tensorboard=false",
         f"hydra.sweep.dir={tmp_path / 'multirun'}"],
        cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "task: expected a task file that leaves Hydra's settings alone, found 'evil sets " \
        "hydra.callbacks'" in proc.stderr
    assert not flag.exists(), "a task file made Hydra call builtins.open"


# -- plugin trust model -------------------------------------------------------------------------
def test_broken_plugin_is_contained_and_reported(monkeypatch):
    from taskforge import registry as registry_mod

    def boom():
        raise RuntimeError("plugin import failed")

    ep = types.SimpleNamespace(name="broken_part", value="broken_plugin:register", load=boom,
                               dist=types.SimpleNamespace(name="broken-plugin", version="0.1"))
    monkeypatch.setattr(registry_mod, "md", types.SimpleNamespace(
        entry_points=lambda *, group: [ep] if group == registry_mod.ENTRY_POINT_GROUP else []))
    reg = registry_mod.Registry()
    reg._builtins_loaded = True
    with pytest.raises(UnknownNameError) as err:
        reg.get("device", "broken_part", "task.devices.x.type")
    assert reg.failures[0].distribution == "broken-plugin"
    assert "plugin import failed" in reg.failures[0].error
    assert "failed to load" in str(err.value)


def test_entry_points_are_loaded_only_by_the_requested_name(monkeypatch):
    from taskforge import registry as registry_mod

    loaded = []
    eps = [types.SimpleNamespace(name=n, value=f"m_{n}:r", dist=None,
                                 load=lambda n=n: loaded.append(n)) for n in ("alpha", "beta")]
    monkeypatch.setattr(registry_mod, "md", types.SimpleNamespace(
        entry_points=lambda *, group: eps if group == registry_mod.ENTRY_POINT_GROUP else []))
    reg = registry_mod.Registry()
    reg._builtins_loaded = True
    with pytest.raises(UnknownNameError):
        reg.get("device", "alpha")
    assert loaded == ["alpha"]  # a lookup loads the entry point of that name (and close ones)


# -- network exposure ---------------------------------------------------------------------------
def _non_loopback_address() -> str | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # TEST-NET-1: no packet is sent for a UDP connect
            addr = s.getsockname()[0]
        except OSError:
            return None
    return None if addr.startswith("127.") or addr == "0.0.0.0" else addr


def test_ur5_simulator_binds_loopback_only():
    from taskforge.devices.ur.server import UR5Server

    with UR5Server() as server:
        assert [lst.getsockname()[0] for lst in server._listeners] == ["127.0.0.1"] * 2
        assert server.address.startswith("tcp://127.0.0.1:")
        with socket.create_connection(("127.0.0.1", server.ports[0]), 2.0):
            pass
        other = _non_loopback_address()
        if other is not None:
            for port in server.ports:
                with pytest.raises(OSError):
                    socket.create_connection((other, port), 2.0).close()


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "", "192.168.1.10", "example.com"])
def test_ur5_simulator_refuses_a_non_loopback_host(host):
    from taskforge.devices.ur.server import UR5Server

    with pytest.raises(ValueError, match="loopback only"):
        UR5Server(host=host)


def test_ur5_simulator_cli_refuses_a_non_loopback_host():
    from taskforge.devices.ur.server import main

    assert main(["--host", "0.0.0.0", "--duration", "0"]) != 0


def _socket_fds() -> set[str]:
    out = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:"):
            out.add(target)
    return out


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc")
@pytest.mark.parametrize("robot", ["dxl", "create2"])
def test_dxl_and_create2_simulators_use_a_pty_and_no_socket(robot):
    if robot == "dxl":
        from taskforge.devices.dxl.server import DxlServer as Server
    else:
        from taskforge.devices.create2.server import Create2Server as Server
    before = _socket_fds()
    server = Server()
    try:
        path = server.start()
        assert path.startswith("/dev/pts/") and stat.S_ISCHR(os.stat(path).st_mode)
        assert _socket_fds() <= before
    finally:
        server.stop()


def test_ur5_driver_connects_to_the_task_files_host_only():
    task = _task("ur_reacher_2")
    task["devices"]["ur5"].pop("transport", None)
    task["devices"]["ur5"]["host"] = "192.0.2.7"
    dev = compose_task(task).devices["ur5"]
    assert dev.transport == "tcp://192.0.2.7:30003"


# -- checkpoints --------------------------------------------------------------------------------
class _Exploit:
    """Unpickling this creates ``path``: what a malicious checkpoint would do."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _malicious(path: Path, flag: Path) -> None:
    path.write_bytes(pickle.dumps({"parameters": _Exploit(flag)}))


def test_load_torch_refuses_a_malicious_pickle(tmp_path):
    from taskforge.agents.learning import load_torch

    flag = tmp_path / "pwned"
    _malicious(tmp_path / "agent.pt", flag)
    with pytest.raises(Exception):  # noqa: B017 - torch raises UnpicklingError or RuntimeError
        load_torch(tmp_path / "agent.pt")
    assert not flag.exists()
    import torch

    torch.save({"parameters": _Exploit(flag)}, tmp_path / "zip.pt")  # torch's zip format too
    assert not flag.exists()
    with pytest.raises(Exception):  # noqa: B017
        load_torch(tmp_path / "zip.pt")
    assert not flag.exists()


def test_load_arrays_refuses_an_object_array(tmp_path):
    from taskforge.agents.learning import load_arrays

    flag = tmp_path / "pwned"
    np.savez(tmp_path / "buffer.npz", obs=np.array([_Exploit(flag)], dtype=object))
    assert not flag.exists()
    with pytest.raises(ValueError, match="allow_pickle"):
        load_arrays(tmp_path / "buffer.npz")
    assert not flag.exists()


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory):
    from taskforge.run import execute, prepare

    run_dir = tmp_path_factory.mktemp("ppo_run")
    prep = prepare(load_config([
        "task=dxl_reacher", "agent=ppo", "agent.batch_size=64", "agent.opt_batch_size=32",
        "agent.n_epochs=1", "steps=100", "checkpoint_every=50", "progress=false",
        "tensorboard=false"]))
    execute(prep, run_dir)
    return run_dir


@pytest.mark.parametrize(("victim", "error"), [
    ("agent.pt", pickle.UnpicklingError), ("buffer.npz", ValueError),
    ("np_random.npz", ValueError)])
def test_resume_from_a_malicious_checkpoint_fails_and_runs_nothing(ppo_run, tmp_path, victim,
                                                                    error):
    import shutil

    from taskforge.run import execute, prepare, resume_config

    run_dir = tmp_path / "run"
    shutil.copytree(ppo_run, run_dir)
    flag = tmp_path / "pwned"
    steps = sorted((run_dir / "checkpoints").glob("step-*"))
    assert steps
    for step in steps:
        _malicious(step / "agent" / victim, flag)
    cfg, choices = resume_config(run_dir, ["steps=200"])
    with pytest.raises(error):
        execute(prepare(cfg, choices), run_dir, resume=True)
    assert not flag.exists()


def test_no_unpickling_loader_in_taskforge():
    for path, text in _sources():
        for m in re.finditer(r"torch\.load\(([^)]*)\)", text):
            assert "weights_only=True" in m.group(1), path
        assert "allow_pickle=True" not in text, path
        assert not re.search(r"pickle\.loads?\(", text) or path.name == "device.py", path
        assert "cloudpickle" not in text and "joblib.load" not in text, path
        assert not re.search(r"\b(PPO|TRPO|DDPG|model)\.load\(", text), path
    # testing/device.py round-trips the plugin's own device (pickle.loads(pickle.dumps(...)))
    text = (PACKAGE / "testing" / "device.py").read_text()
    assert all("pickle.dumps(" in m for m in re.findall(r"pickle\.loads\([^\n]*", text))


# -- run directories and shared memory ----------------------------------------------------------
def test_run_directory_config_has_no_hydra_section(ppo_run):
    cfg = OmegaConf.load(ppo_run / "config.yaml")
    assert "hydra" not in cfg
    names = {p.name for p in ppo_run.iterdir()}
    assert {"config.yaml", "episodes.csv", "run.json", "checkpoints"} <= names
    for step in (ppo_run / "checkpoints").glob("step-*"):
        assert sorted(p.name for p in (step / "agent").iterdir()) == [
            "agent.json", "agent.pt", "buffer.npz", "np_random.npz"]


@pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="needs /dev/shm")
def test_shared_memory_segments_are_owner_only_and_unguessable():
    from taskforge.runtime.shm import NAME_PREFIX, SharedChannel

    a = SharedChannel.create(4, 1, 8)
    b = SharedChannel.create(4, 1, 8)
    try:
        for ch in (a, b):
            name = ch.name.lstrip("/")
            assert re.fullmatch(rf"{NAME_PREFIX}{os.getpid()}_[0-9a-f]{{12}}", name)
            mode = stat.S_IMODE(os.stat(f"/dev/shm/{name}").st_mode)
            assert mode == 0o600, oct(mode)
        assert a.name != b.name
    finally:
        a.close()
        b.close()
    assert not Path(f"/dev/shm/{a.name.lstrip('/')}").exists()

