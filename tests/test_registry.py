"""The plugin registry: registration checks, lookups, and entry-point plugins (simulated)."""

from __future__ import annotations

import types
from collections.abc import Sequence
from dataclasses import dataclass

import pytest

import taskforge.registry as registry_mod
from taskforge.devices.base import Device, DeviceParams, FieldSpec
from taskforge.errors import PluginError, UnknownNameError
from taskforge.params import param
from taskforge.parts import ObservationTerm, RewardTerm, StepState, TerminationTerm
from taskforge.registry import BUILTIN, KINDS, REGISTRY, Registry


# -- test parts (module level, so their annotations resolve) --------------------------------
@dataclass(frozen=True)
class GoodParams:
    gain: float = param(1.0, gt=0.0)


class GoodObs(ObservationTerm):
    """A constant observation (test part)."""

    Params = GoodParams
    label, names, low, high = "good", ("good",), (0.0,), (1.0,)

    def compute(self, state: StepState) -> Sequence[float]:
        return (0.5,)


class OtherObs(GoodObs):
    """Another class, for duplicate registrations."""


class GoodReward(RewardTerm):
    Params = GoodParams

    def compute(self, state: StepState) -> float:
        return 0.0


class NoParamsObs(ObservationTerm):
    def compute(self, state: StepState) -> Sequence[float]:
        return ()


class AbstractObs(ObservationTerm):
    """Forgets compute."""

    Params = GoodParams


class NotAPart:
    Params = GoodParams


@dataclass(frozen=True)
class BadParams:
    tags: set[str] = param(default_factory=set)


class BadParamsObs(GoodObs):
    Params = BadParams


class FakeDevice(Device):
    """A device with nothing behind it (test part)."""

    Params = DeviceParams
    packet_fields = (FieldSpec("x", "1", 0.0, 1.0),)
    command_fields = (FieldSpec("u", "1", -1.0, 1.0),)

    def safe_command(self):
        return (0.0,)

    def make_sim(self, rng):
        raise AssertionError("not in these tests")

    def make_driver(self):
        raise AssertionError("not in these tests")


class ParamsNotDataclass(GoodObs):
    class Params:
        gain = 1.0


# -- registration ---------------------------------------------------------------------------
def test_register_and_get():
    reg = Registry()
    deco = reg.register("observation", "good")
    assert deco(GoodObs) is GoodObs
    assert reg.get("observation", "good") is GoodObs
    entry = reg.entry("observation", "good")
    assert (entry.kind, entry.name, entry.cls, entry.origin) == (
        "observation", "good", GoodObs, BUILTIN)
    assert entry.doc == "A constant observation (test part)."
    assert reg.names("observation") == ["good"]


def test_add_same_class_twice_is_idempotent():
    reg = Registry()
    reg.add("observation", "good", GoodObs)
    reg.add("observation", "good", GoodObs)
    assert reg.names("observation") == ["good"]


def test_register_a_device():
    reg = Registry()
    reg.add("device", "fake", FakeDevice)
    assert reg.get("device", "fake") is FakeDevice


def test_same_name_in_another_kind_is_independent():
    reg = Registry()
    reg.add("observation", "good", GoodObs)
    reg.add("reward", "good", GoodReward)
    assert reg.get("observation", "good") is GoodObs
    assert reg.get("reward", "good") is GoodReward


def test_duplicate_registration_by_another_class():
    reg = Registry()
    reg.add("observation", "good", GoodObs)
    with pytest.raises(PluginError, match=r"observation 'good' is already registered by built-in"):
        reg.add("observation", "good", OtherObs)
    assert reg.get("observation", "good") is GoodObs


@pytest.mark.parametrize(
    ("kind", "cls", "pattern"),
    [
        ("observation", NotAPart, r"observation 'x': must be a subclass of "
                                  r"taskforge\.parts\.ObservationTerm"),
        ("reward", GoodObs, r"reward 'x': must be a subclass of taskforge\.parts\.RewardTerm"),
        ("termination", GoodReward, r"must be a subclass of taskforge\.parts\.TerminationTerm"),
        ("device", GoodObs, r"must be a subclass of taskforge\.devices\.base\.Device"),
        ("agent", GoodObs, r"must be a subclass of taskforge\.agents\.base\.Agent"),
        ("observation", 42, r"must be a subclass"),
        ("observation", NoParamsObs, r"observation 'x': has no Params dataclass"),
        ("observation", AbstractObs, r"observation 'x': does not implement compute"),
        ("observation", ParamsNotDataclass, r"observation 'x': Params must be a dataclass"),
        ("observation", BadParamsObs, r"observation 'x'\.Params\.tags: unsupported parameter "
                                      r"type"),
    ],
    ids=["not_subclass", "wrong_base", "wrong_base_2", "not_device", "not_agent", "not_a_class",
         "no_params", "abstract", "params_not_dataclass", "unsupported_field_type"],
)
def test_registration_rejects_bad_parts(kind, cls, pattern):
    reg = Registry()
    with pytest.raises(PluginError, match=pattern):
        reg.add(kind, "x", cls)
    assert "x" not in reg._parts[kind]


def test_registration_via_decorator_rejects_at_definition_time():
    reg = Registry()
    with pytest.raises(PluginError, match=r"does not implement check"):

        @reg.register("termination", "never")
        class Never(TerminationTerm):
            Params = GoodParams


@pytest.mark.parametrize(
    ("kind", "name", "pattern"),
    [
        ("widget", "good", r"unknown part kind 'widget' \(kinds: device, observation"),
        ("observation", "not-an-identifier", r"observation name 'not-an-identifier' must be an "
                                             r"identifier"),
        ("observation", "", r"must be an identifier"),
        ("observation", 3, r"must be an identifier"),
    ],
    ids=["kind", "dash", "empty", "int"],
)
def test_registration_rejects_bad_kind_or_name(kind, name, pattern):
    with pytest.raises(PluginError, match=pattern):
        Registry().add(kind, name, GoodObs)


# -- lookups --------------------------------------------------------------------------------
def test_unknown_name_lists_names_and_suggests():
    reg = Registry()
    reg.add("observation", "good", GoodObs)
    reg.add("observation", "goodish", OtherObs)
    with pytest.raises(UnknownNameError,
                       match=r"^task\.observations\[0\]\.type: expected a registered observation "
                             r"\(good, goodish\), found 'godo' \(did you mean 'good'\?\)$") as exc:
        reg.get("observation", "godo", "task.observations[0].type")
    err = exc.value
    assert err.path == "task.observations[0].type"
    assert (err.kind, err.name, err.known, err.suggestion) == (
        "observation", "godo", ["good", "goodish"], "good")


def test_unknown_name_without_close_match_and_without_path():
    reg = Registry()
    reg.add("observation", "good", GoodObs)
    with pytest.raises(UnknownNameError, match=r"^observation: expected a registered observation "
                                               r"\(good\), found 'zzz' \(is a plugin that "
                                               r"provides it installed\?\)$") as exc:
        reg.get("observation", "zzz")
    assert exc.value.suggestion is None


def test_a_part_registered_on_import_of_a_plugin_module_names_its_distribution():
    pytest.importorskip("taskforge_dynamixel2")
    import taskforge_dynamixel2.device  # noqa: F401  (imported directly, not by a lookup)

    assert REGISTRY.entry("device", "dxl_x").origin.startswith("taskforge-dynamixel2 ")


def test_unknown_name_in_empty_kind_says_none():
    with pytest.raises(UnknownNameError, match=r"registered reward \(none\), found 'x'"):
        Registry().get("reward", "x")


BUILTINS = {
    "device": ["dxl_mx64"],
    "observation": ["joint_position", "joint_velocity", "target", "previous_action",
                    "device_field"],
    "reward": ["abs_distance", "abs_precision"],
    "termination": ["time_limit", "device_limit"],
    "target": ["uniform_angle", "moving_angle"],
    "reset": ["move_to", "wait_cool", "stop"],
    "agent": ["pid", "random", "zero"],
}


@pytest.mark.parametrize("kind", list(BUILTINS))
def test_builtins_are_registered(kind):
    names = REGISTRY.names(kind)
    assert set(BUILTINS[kind]) <= set(names)
    assert names == sorted(names)
    for name in BUILTINS[kind]:
        entry = REGISTRY.entry(kind, name)
        assert entry.origin == BUILTIN
        assert entry.doc  # every built-in has a one-line doc


def test_kinds():
    assert KINDS == ("device", "observation", "reward", "termination", "target", "reset",
                     "agent")


# -- entry-point plugins (simulated importlib.metadata.entry_points) -------------------------
class FakeDist:
    def __init__(self, name: str, version: str):
        self.name, self.version = name, version


class FakeEntryPoint:
    """What the registry uses of importlib.metadata.EntryPoint."""

    def __init__(self, name, value, dist, loader, log):
        self.name, self.value, self.dist = name, value, dist
        self._loader, self._log = loader, log

    def load(self):
        self._log.append(self.name)
        return self._loader()


@pytest.fixture
def plugins(monkeypatch):
    """Install fake entry points: ``plugins.add(name, loader, dist=..., version=...)``."""

    class Plugins:
        def __init__(self):
            self.eps: list[FakeEntryPoint] = []
            self.loaded: list[str] = []
            self.groups: list[str] = []

        def add(self, name, loader, *, dist="fake-dist", version="1.2.3", value=None):
            d = None if dist is None else FakeDist(dist, version)
            self.eps.append(FakeEntryPoint(name, value or f"fake_mod:{name}", d, loader,
                                           self.loaded))

        def entry_points(self, *, group):
            self.groups.append(group)
            return list(self.eps)

    p = Plugins()
    monkeypatch.setattr(registry_mod, "md", types.SimpleNamespace(entry_points=p.entry_points))
    return p


def _registers(kind, name, cls):
    """An entry point value that is a callable taking the registry."""

    def register(reg):
        reg.add(kind, name, cls)

    return lambda: register


def test_plugin_lookup_is_lazy_by_name(plugins):
    reg = Registry()
    plugins.add("alpha", _registers("observation", "alpha", GoodObs))
    plugins.add("beta", _registers("observation", "beta", OtherObs))
    assert plugins.loaded == []  # nothing is loaded before a lookup
    assert reg.get("observation", "alpha") is GoodObs
    assert plugins.loaded == ["alpha"]  # only the matching entry point
    assert plugins.groups == ["taskforge.plugins"]
    assert reg.names("observation") == ["alpha"]
    reg.get("observation", "alpha")
    assert plugins.loaded == ["alpha"]  # found: no second entry-point scan or load
    assert reg.get("observation", "beta") is OtherObs
    assert plugins.loaded == ["alpha", "beta"]


def test_plugin_entry_point_is_loaded_once(plugins):
    reg = Registry()
    plugins.add("gamma", _registers("observation", "gamma_obs", GoodObs))
    for _ in range(3):
        with pytest.raises(UnknownNameError):
            reg.get("observation", "gamma")
    assert plugins.loaded == ["gamma"]


def test_plugin_origin_is_distribution_and_version(plugins):
    reg = Registry()
    plugins.add("alpha", _registers("observation", "alpha", GoodObs), dist="tf-alpha",
                version="0.4.1")
    reg.get("observation", "alpha")
    assert reg.entry("observation", "alpha").origin == "tf-alpha 0.4.1"
    reg.add("reward", "after", GoodReward)  # known after the plugin: built-in again
    assert reg.entry("reward", "after").origin == BUILTIN


def test_plugin_without_distribution(plugins):
    reg = Registry()
    plugins.add("alpha", _registers("observation", "alpha", GoodObs), dist=None)
    reg.get("observation", "alpha")
    assert reg.entry("observation", "alpha").origin == "unknown distribution"


def test_plugin_module_registering_on_import(plugins, monkeypatch):
    """A module-style entry point registers with ``taskforge.registry.register`` on import."""
    REGISTRY.load_builtins()
    monkeypatch.setattr(REGISTRY, "_parts", {k: dict(v) for k, v in REGISTRY._parts.items()})
    monkeypatch.setattr(REGISTRY, "_loaded_eps", set())
    monkeypatch.setattr(REGISTRY, "failures", [])

    def import_module():
        registry_mod.register("observation", "modobs")(GoodObs)
        return types.ModuleType("fake_plugin_module")

    plugins.add("modobs", import_module, dist="tf-mod", version="2.0")
    assert REGISTRY.get("observation", "modobs") is GoodObs
    assert REGISTRY.entry("observation", "modobs").origin == "tf-mod 2.0"
    assert REGISTRY.entry("observation", "joint_position").origin == BUILTIN


def test_plugin_import_error_is_recorded(plugins):
    reg = Registry()
    reg.add("observation", "good", GoodObs)

    def broken():
        raise ImportError("No module named 'tf_broken_dep'")

    plugins.add("broken", broken, dist="tf-broken", version="0.1")
    with pytest.raises(UnknownNameError, match=r"plugin 'tf-broken' provides it but failed to "
                                               r"load: ImportError: No module named "
                                               r"'tf_broken_dep'") as exc:
        reg.get("observation", "broken", "task.observations[0].type")
    assert exc.value.path == "task.observations[0].type"
    assert "registered observation (good)" in str(exc.value)
    [failure] = reg.failures
    assert failure.entry_point == "broken"
    assert failure.distribution == "tf-broken"
    assert failure.error == "ImportError: No module named 'tf_broken_dep'"
    assert reg.get("observation", "good") is GoodObs  # other lookups still work
    with pytest.raises(UnknownNameError, match=r"failed to load"):
        reg.get("observation", "broken")  # still explained, not reloaded
    assert plugins.loaded == ["broken"]


def test_broken_plugin_does_not_break_builtins(plugins, monkeypatch):
    REGISTRY.load_builtins()
    monkeypatch.setattr(REGISTRY, "_loaded_eps", set())
    monkeypatch.setattr(REGISTRY, "failures", [])

    def broken():
        raise ImportError("cannot import name 'Device'")

    plugins.add("dxl_mx65", broken, dist="tf-dxl-x", version="9")  # not a real plugin's name
    with pytest.raises(UnknownNameError, match=r"did you mean 'dxl_mx64'\?.*plugin 'tf-dxl-x' "
                                               r"provides it but failed to load"):
        REGISTRY.get("device", "dxl_mx65", "task.devices.arm.type")
    assert REGISTRY.get("device", "dxl_mx64").__name__ == "DxlMX64"
    assert REGISTRY.get("reward", "abs_distance").__name__ == "AbsDistance"
    assert [f.distribution for f in REGISTRY.failures] == ["tf-dxl-x"]


def test_plugin_registering_a_taken_name_is_a_failure(plugins):
    reg = Registry()
    reg.add("observation", "good", GoodObs)
    plugins.add("clash", _registers("observation", "good", OtherObs), dist="tf-clash")
    reg._load_entry_points("clash")
    [failure] = reg.failures
    assert failure.distribution == "tf-clash"
    assert "already registered by built-in" in failure.error
    assert reg.get("observation", "good") is GoodObs


def test_plugin_with_bad_interface_is_a_failure(plugins):
    reg = Registry()
    plugins.add("abstract", _registers("observation", "abstract", AbstractObs), dist="tf-abs")
    with pytest.raises(UnknownNameError, match=r"plugin 'tf-abs' provides it but failed to load: "
                                               r"PluginError: .*does not implement compute"):
        reg.get("observation", "abstract")


def test_all_loads_every_plugin(plugins):
    reg = Registry()
    reg.add("reward", "good", GoodReward)
    plugins.add("alpha", _registers("observation", "alpha", GoodObs), dist="tf-a", version="1")
    plugins.add("beta", _registers("observation", "beta", OtherObs), dist="tf-b", version="2")
    entries = list(reg.all())
    assert sorted(plugins.loaded) == ["alpha", "beta"]
    assert [(e.kind, e.name, e.origin) for e in entries] == [
        ("observation", "alpha", "tf-a 1"),
        ("observation", "beta", "tf-b 2"),
        ("reward", "good", BUILTIN),
    ]


def test_unknown_name_suggests_plugin_parts_not_loaded_yet(plugins):
    reg = Registry()
    plugins.add("dxl_x", _registers("device", "dxl_x", FakeDevice), dist="tf-dxl-x")
    with pytest.raises(UnknownNameError, match=r"did you mean 'dxl_x'\?"):
        reg.get("device", "dxl_xx")
