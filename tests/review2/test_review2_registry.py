"""Review 2: plugin loading (taskforge/registry.py) and ``taskforge sim`` (taskforge/cli.py).

Entry points are faked as tests/test_registry.py fakes them; nothing is installed or imported
from outside this file.
"""

from __future__ import annotations

import importlib.metadata
import types

import pytest

import taskforge.cli as cli
import taskforge.registry as registry_mod
from taskforge.devices.base import Device, DeviceParams, FieldSpec
from taskforge.errors import UnknownNameError
from taskforge.registry import Registry


class ReviewDevice(Device):
    """A device with nothing behind it (review test part)."""

    Params = DeviceParams
    packet_fields = (FieldSpec("x", "1", 0.0, 1.0),)
    command_fields = (FieldSpec("u", "1", -1.0, 1.0),)

    def safe_command(self):
        return (0.0,)

    def make_sim(self, rng):
        raise AssertionError("not used")

    def make_driver(self):
        raise AssertionError("not used")


class _Dist:
    def __init__(self, name, version):
        self.name, self.version = name, version


class _EP:
    def __init__(self, name, value, obj, dist=("tf-review", "0.1")):
        self.name, self.value, self._obj = name, value, obj
        self.dist = _Dist(*dist)

    def load(self):
        if isinstance(self._obj, BaseException):
            raise self._obj
        return self._obj


def _fake_eps(monkeypatch, eps):
    monkeypatch.setattr(registry_mod, "md", types.SimpleNamespace(
        entry_points=lambda *, group: list(eps) if group == "taskforge.plugins" else []))


@pytest.mark.xfail(strict=True, reason="registry.py:128-131 loads the entry points of close "
                   "matches but does not look the name up again: the first lookup fails with "
                   "\"expected a registered device (dxl_y), found 'dxl_y' (did you mean "
                   "'dxl_y'?)\" and the second one succeeds")
def test_a_lookup_gives_the_same_answer_the_first_and_the_second_time(monkeypatch):
    def register(reg):  # entry point 'dxl_y_plugin' provides the device 'dxl_y'
        reg.add("device", "dxl_y", ReviewDevice)

    _fake_eps(monkeypatch, [_EP("dxl_y_plugin", "tf_review:register", register)])
    reg = Registry()
    reg._builtins_loaded = True  # only the fake plugin
    try:
        first = reg.get("device", "dxl_y")
    except UnknownNameError as exc:
        first = exc
    assert first is reg.get("device", "dxl_y"), f"first lookup: {first}"


@pytest.mark.xfail(strict=True, reason="registry.py:176 calls the entry point's object only if it "
                   "is a non-class callable; an entry point naming the Device class itself "
                   "(dxl_z = pkg.device:DxlZ) is silently ignored: no part, no failure recorded, "
                   "and the user is told 'is a plugin that provides it installed?'")
def test_an_entry_point_that_names_a_class_is_registered_or_reported(monkeypatch):
    _fake_eps(monkeypatch, [_EP("dxl_z", "tf_review.device:ReviewDevice", ReviewDevice)])
    reg = Registry()
    reg._builtins_loaded = True
    try:
        reg.get("device", "dxl_z")
    except UnknownNameError:
        assert reg.failures, "the entry point loaded, registered nothing, and no failure says so"


@pytest.mark.xfail(strict=True, reason="registry.py:118 takes the first distribution that "
                   "ships the class's top-level package; for a namespace package shared by "
                   "several distributions (hydra_plugins here) that is another distribution")
def test_origin_of_a_class_in_a_shared_namespace_package_is_its_own_distribution():
    shared = importlib.metadata.packages_distributions().get("hydra_plugins", [])
    if "taskforge-dynamixel2" not in shared or shared[0] == "taskforge-dynamixel2":
        pytest.skip("needs hydra_plugins shared with another distribution listed first")
    cls = type("InNamespace", (ReviewDevice,), {
        "__module__": "hydra_plugins.taskforge_dynamixel2_searchpath"})
    assert Registry()._origin_of(cls).startswith("taskforge-dynamixel2 ")


@pytest.mark.xfail(strict=True, reason="cli.py:170 imports a plugin simulator's module "
                   "unguarded: an uninstalled dependency is a ModuleNotFoundError traceback, not "
                   "one line naming the simulator and its distribution with exit status 1")
def test_taskforge_sim_of_a_broken_plugin_simulator_is_one_line(monkeypatch, capsys):
    real = importlib.metadata.entry_points

    def entry_points(**kwargs):
        if kwargs.get("group") == cli.SIM_ENTRY_POINTS:
            return [_EP("broken_sim", "tf_review_not_installed.server:main", None)]
        return real(**kwargs)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    code = cli.main(["sim", "broken_sim"])
    err = capsys.readouterr().err
    assert code == 1 and "broken_sim" in err and len(err.strip().splitlines()) == 1


@pytest.mark.xfail(strict=True, reason="registry.py:192-194 (plugin_hint) drops the hint whenever "
                   "the name is close to a known one: with the plugin not installed, 'type: "
                   "dxl_x' is answered 'did you mean dxl_mx64?' (a Protocol 1.0 device) and "
                   "nothing says a plugin may be missing")
def test_a_missing_plugin_part_close_to_a_builtin_name_still_gets_the_plugin_hint(monkeypatch):
    _fake_eps(monkeypatch, [])  # the plugin is not installed
    reg = Registry()
    reg._builtins_loaded = True
    reg.add("device", "dxl_mx64", ReviewDevice)  # stands for the built-in
    with pytest.raises(UnknownNameError) as info:
        reg.get("device", "dxl_x", "task.devices.dxl.type")
    assert "plugin" in str(info.value), str(info.value)
