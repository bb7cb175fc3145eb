"""Plugin loading at its edges (found by an independent review): registry lookups, entry points
that name a class, origins in shared namespace packages, a broken plugin simulator.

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


def test_an_entry_point_that_names_a_class_is_registered_or_reported(monkeypatch):
    _fake_eps(monkeypatch, [_EP("dxl_z", "tf_review.device:ReviewDevice", ReviewDevice)])
    reg = Registry()
    reg._builtins_loaded = True
    try:
        reg.get("device", "dxl_z")
    except UnknownNameError:
        assert reg.failures, "the entry point loaded, registered nothing, and no failure says so"


def test_origin_of_a_class_in_a_shared_namespace_package_is_its_own_distribution():
    shared = importlib.metadata.packages_distributions().get("hydra_plugins", [])
    if "taskforge-dynamixel2" not in shared or shared[0] == "taskforge-dynamixel2":
        pytest.skip("needs hydra_plugins shared with another distribution listed first")
    cls = type("InNamespace", (ReviewDevice,), {
        "__module__": "hydra_plugins.taskforge_dynamixel2_searchpath"})
    assert Registry()._origin_of(cls).startswith("taskforge-dynamixel2 ")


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
