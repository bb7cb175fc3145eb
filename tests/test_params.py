"""Unit tests of the parameter validator: taskforge.params.build_params / convert / describe."""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from typing import Any, Literal, Optional, Union

import pytest
from omegaconf import OmegaConf

from taskforge.errors import ConfigError, PluginError, UnknownNameError
from taskforge.params import (
    as_dict,
    build_params,
    check_params_class,
    convert,
    describe,
    join,
    param,
)


# -- dataclasses under test (module level, so their string annotations resolve) -------------
@dataclass(frozen=True)
class Inner:
    length: float = param(1.0, ge=0.0, lt=5.0, unit="m", doc="an inner length")
    label: str = param("a")


@dataclass(frozen=True)
class Outer:
    period: float = param(gt=0.0, le=2.0, unit="s", doc="required, in (0, 2] s")
    count: int = param(3, ge=1, le=10)
    ratio: float = param(0.5, gt=0.0, lt=1.0)
    flag: bool = param(False)
    mode: Literal["warn", "fail"] = param("warn")
    steps: Optional[int] = param(None, ge=1)  # noqa: UP045 - typing.Optional on purpose
    maybe: float | None = param(None, gt=0.0, unit="s")
    pair: tuple[float, float] = param((-1.0, 1.0), ge=-10.0, le=10.0, unit="deg")
    many: tuple[int, ...] = param(())
    names: list[str] = param(["x"])
    gains: dict[str, float] = param(default_factory=dict)
    inner: Inner = param(default_factory=Inner)
    anything: Any = param(None)


@dataclass(frozen=True)
class Deep:
    outer: Outer = param(default_factory=lambda: Outer(period=1.0))


# -- convert: scalar strictness -------------------------------------------------------------
OK_CASES = [
    (int, 3, 3),
    (int, -7, -7),
    (float, 3, 3.0),
    (float, 0.25, 0.25),
    (bool, True, True),
    (bool, False, False),
    (str, "abc", "abc"),
    (str, "", ""),
    (Optional[int], None, None),  # noqa: UP045
    (Optional[int], 4, 4),  # noqa: UP045
    (float | None, None, None),
    (float | None, 2, 2.0),
    (Any, {"x": [1]}, {"x": [1]}),
    (Literal["warn", "fail"], "fail", "fail"),
    (tuple[float, float], [1, 2], (1.0, 2.0)),
    (tuple[int, ...], [1, 2, 3], (1, 2, 3)),
    (tuple[int, ...], [], ()),
    (list[int], [4, 5], [4, 5]),
    (list[str], ("a",), ["a"]),
    (dict[str, float], {"a": 1, "b": 2.5}, {"a": 1.0, "b": 2.5}),
    (tuple[float, float] | None, None, None),
]


@pytest.mark.parametrize(
    ("tp", "value", "expected"), OK_CASES,
    ids=[f"{describe(tp)}<-{v!r}" for tp, v, _ in OK_CASES],
)
def test_convert_accepts(tp, value, expected):
    out = convert(tp, value, "p")
    assert out == expected
    assert type(out) is type(expected)


BAD_CASES = [
    ("int_true", int, True, r"^p: expected an integer, found True$"),
    ("int_false", int, False, r"expected an integer, found False"),
    ("int_float", int, 3.0, r"expected an integer, found 3\.0"),
    ("int_string", int, "3", r"expected an integer, found '3'"),
    ("int_none", int, None, r"^p: expected an integer, found null$"),
    ("float_true", float, True, r"expected a number, found True"),
    ("float_string", float, "1.0", r"expected a number, found '1\.0'"),
    ("float_nan", float, math.nan, r"expected a finite number, found nan"),
    ("float_inf", float, -math.inf, r"expected a finite number, found -inf"),
    ("float_list", float, [1.0], r"expected a number, found \[1\.0\]"),
    ("bool_int", bool, 1, r"expected true or false, found 1"),
    ("bool_string", bool, "yes", r"expected true or false, found 'yes'"),
    ("str_int", str, 1, r"expected a string, found 1"),
    ("str_bool", str, True, r"expected a string, found True"),
    ("optional_int_bool", Optional[int], True, r"expected an integer, found True"),  # noqa: UP045
    ("optional_float_string", float | None, "x", r"expected a number, found 'x'"),
    ("tuple_short", tuple[float, float], [1], r"expected a list of 2 \(a number, a number\)"),
    ("tuple_long", tuple[float, float], [1, 2, 3], r"expected a list of 2 .*found \[1, 2, 3\]"),
    ("tuple_string", tuple[float, float], "12", r"expected a list of 2 .*found '12'"),
    ("tuple_scalar", tuple[float, float], 1.0, r"expected a list of 2 .*found 1\.0"),
    ("list_mapping", list[int], {"a": 1}, r"expected a list \(each an integer\)"),
    ("dict_list", dict[str, float], [1], r"expected a mapping of a number, found \[1\]"),
]


@pytest.mark.parametrize(("tp", "value", "pattern"), [c[1:] for c in BAD_CASES],
                         ids=[c[0] for c in BAD_CASES])
def test_convert_rejects(tp, value, pattern):
    with pytest.raises(ConfigError, match=pattern) as exc:
        convert(tp, value, "p")
    assert exc.value.path == "p"


@pytest.mark.parametrize(
    ("tp", "value", "path"),
    [
        (tuple[float, float], [1, "x"], "p[1]"),
        (tuple[int, ...], [1, 2, 2.5], "p[2]"),
        (list[bool], [True, 0], "p[1]"),
        (dict[str, int], {"a": 1, "b": True}, "p.b"),
        (list[tuple[int, int]], [[1, 2], [3, "4"]], "p[1][1]"),
    ],
    ids=["tuple_item", "var_tuple_item", "list_item", "dict_value", "nested_item"],
)
def test_convert_names_the_element(tp, value, path):
    with pytest.raises(ConfigError, match="^" + re.escape(path) + ": ") as exc:
        convert(tp, value, "p")
    assert exc.value.path == path


def test_literal_unknown_choice_suggests():
    with pytest.raises(UnknownNameError, match=r"found 'fial' \(did you mean 'fail'\?\)") as exc:
        convert(Literal["warn", "fail"], "fial", "p.on_timeout")
    err = exc.value
    assert err.path == "p.on_timeout"
    assert err.known == ["fail", "warn"]
    assert err.suggestion == "fail"


def test_literal_without_close_choice_lists_all():
    with pytest.raises(UnknownNameError, match=r"\(fail, warn\), found 'abort'$") as exc:
        convert(Literal["warn", "fail"], "abort", "p")
    assert exc.value.suggestion is None


def test_literal_of_ints_rejects_bool():
    with pytest.raises(ConfigError):
        convert(Literal[1, 2], True, "p")


def test_float_from_huge_int_is_a_config_error():
    with pytest.raises(ConfigError, match=r"^p: expected a finite number"):
        convert(float, 10**400, "p")


def test_convert_accepts_omegaconf_containers():
    assert convert(tuple[float, float], OmegaConf.create([1, 2]), "p") == (1.0, 2.0)
    assert convert(dict[str, int], OmegaConf.create({"a": 1}), "p") == {"a": 1}


# -- describe -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("tp", "text"),
    [
        (float, "a number"),
        (int, "an integer"),
        (bool, "true or false"),
        (str, "a string"),
        (Any, "a value"),
        (Optional[float], "a number or null"),  # noqa: UP045
        (int | None, "an integer or null"),
        (Literal["a", "b"], "one of 'a', 'b'"),
        (tuple[float, float], "a list of 2 (a number, a number)"),
        (tuple[int, str, bool], "a list of 3 (an integer, a string, true or false)"),
        (tuple[int, ...], "a list (each an integer)"),
        (list[str], "a list (each a string)"),
        (dict[str, float], "a mapping of a number"),
        (Inner, "a mapping (Inner)"),
        (tuple[float, float] | None, "a list of 2 (a number, a number) or null"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_describe(tp, text):
    assert describe(tp) == text


# -- build_params ---------------------------------------------------------------------------
def test_defaults_and_required():
    p = build_params(Outer, {"period": 1}, "x")
    assert dataclasses.is_dataclass(p) and isinstance(p, Outer)
    assert p.period == 1.0 and isinstance(p.period, float)
    assert p.count == 3 and p.mode == "warn" and p.steps is None and p.maybe is None
    assert p.pair == (-1.0, 1.0) and p.many == () and p.names == ["x"] and p.gains == {}
    assert p.inner == Inner()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.count = 4  # type: ignore[misc]


def test_missing_required_names_type():
    with pytest.raises(ConfigError, match=r"^x\.period: expected a value \(a number\) \(missing\)$"
                       ) as exc:
        build_params(Outer, {}, "x")
    assert exc.value.path == "x.period"


@pytest.mark.parametrize("data", [None, {}], ids=["null", "empty"])
def test_null_or_empty_mapping_means_defaults(data):
    assert build_params(Inner, data, "x") == Inner()


@pytest.mark.parametrize("data", [[1, 2], "period: 1", 3],
                         ids=["list", "string", "number"])
def test_not_a_mapping(data):
    with pytest.raises(ConfigError, match=r"^x: expected a mapping of Outer parameters, found ") \
            as exc:
        build_params(Outer, data, "x")
    assert exc.value.path == "x"


def test_not_a_mapping_shows_plain_yaml_value():
    with pytest.raises(ConfigError, match=r"found \[1, 2\]$"):
        build_params(Outer, OmegaConf.create([1, 2]), "x")


def test_unknown_key_with_suggestion():
    with pytest.raises(UnknownNameError, match=r"found 'perod' \(did you mean 'period'\?\)") as exc:
        build_params(Outer, {"period": 1, "perod": 2}, "x")
    err = exc.value
    assert err.path == "x.perod"
    assert err.kind == "parameter"
    assert err.known == sorted(f.name for f in dataclasses.fields(Outer))


def test_unknown_key_without_suggestion():
    with pytest.raises(UnknownNameError, match=r"found '_target_'$") as exc:
        build_params(Outer, {"period": 1, "_target_": "os.system"}, "x")
    assert exc.value.path == "x._target_"
    assert exc.value.suggestion is None


def test_unknown_key_is_reported_before_other_errors():
    with pytest.raises(UnknownNameError) as exc:
        build_params(Outer, {"period": "bad", "zzz": 1}, "x")
    assert exc.value.path == "x.zzz"


def test_root_path_is_the_key_alone():
    with pytest.raises(ConfigError) as exc:
        build_params(Outer, {"period": True}, "")
    assert exc.value.path == "period"
    assert join("", "k") == "k" and join("a.b", "k") == "a.b.k"


def test_nested_dataclass_path_names():
    with pytest.raises(ConfigError, match=r"^x\.inner\.length: expected a value < 5\.0 m") as exc:
        build_params(Outer, {"period": 1, "inner": {"length": 7}}, "x")
    assert exc.value.path == "x.inner.length"
    with pytest.raises(UnknownNameError, match=r"did you mean 'label'") as exc:
        build_params(Outer, {"period": 1, "inner": {"lable": "b"}}, "x")
    assert exc.value.path == "x.inner.lable"
    with pytest.raises(ConfigError, match=r"^x\.outer\.inner\.label: expected a string") as exc:
        build_params(Deep, {"outer": {"period": 1, "inner": {"label": 3}}}, "x")
    assert exc.value.path == "x.outer.inner.label"
    with pytest.raises(ConfigError, match=r"^x\.inner: expected a mapping of Inner parameters") \
            as exc:
        build_params(Outer, {"period": 1, "inner": 5}, "x")
    assert exc.value.path == "x.inner"


def test_nested_required_key_missing():
    with pytest.raises(ConfigError, match=r"^x\.outer\.period: .*\(missing\)"):
        build_params(Deep, {"outer": {}}, "x")


def test_nested_partial_mapping_keeps_other_defaults():
    p = build_params(Outer, {"period": 1, "inner": {"label": "z"}}, "x")
    assert p.inner == Inner(length=1.0, label="z")


# -- ranges ---------------------------------------------------------------------------------
RANGE_CASES = [
    ("gt_equal", {"period": 0}, "x.period", r"expected a value > 0\.0 s, found 0\.0"),
    ("gt_below", {"period": -1}, "x.period", r"expected a value > 0\.0 s, found -1\.0"),
    ("le_above", {"period": 2.5}, "x.period", r"expected a value <= 2\.0 s, found 2\.5"),
    ("ge_int", {"period": 1, "count": 0}, "x.count", r"expected a value >= 1, found 0$"),
    ("le_int", {"period": 1, "count": 11}, "x.count", r"expected a value <= 10, found 11$"),
    ("gt_no_unit", {"period": 1, "ratio": 0.0}, "x.ratio", r"expected a value > 0\.0, found 0\.0$"),
    ("lt_equal", {"period": 1, "ratio": 1.0}, "x.ratio", r"expected a value < 1\.0, found 1\.0$"),
    ("optional_ge", {"period": 1, "steps": 0}, "x.steps", r"expected a value >= 1, found 0$"),
    ("optional_gt_unit", {"period": 1, "maybe": -1}, "x.maybe",
     r"expected a value > 0\.0 s, found -1\.0"),
    ("tuple_each_element", {"period": 1, "pair": [-20, 0]}, "x.pair[0]",
     r"expected a value >= -10\.0 deg, found -20\.0"),
    ("tuple_second_element", {"period": 1, "pair": [0, 20]}, "x.pair[1]",
     r"expected a value <= 10\.0 deg"),
    ("nested_ge_unit", {"period": 1, "inner": {"length": -0.1}}, "x.inner.length",
     r"expected a value >= 0\.0 m, found -0\.1"),
]


@pytest.mark.parametrize(("data", "path", "pattern"), [c[1:] for c in RANGE_CASES],
                         ids=[c[0] for c in RANGE_CASES])
def test_range_messages(data, path, pattern):
    with pytest.raises(ConfigError, match=pattern) as exc:
        build_params(Outer, data, "x")
    assert exc.value.path == path


@pytest.mark.parametrize(
    "data",
    [
        {"period": 2.0},  # le: the bound itself is allowed
        {"period": 1e-9},
        {"period": 1, "count": 1},  # ge
        {"period": 1, "count": 10},
        {"period": 1, "steps": None},
        {"period": 1, "pair": [-10, 10]},
        {"period": 1, "inner": {"length": 0}},
    ],
    ids=["le_bound", "gt_tiny", "ge_bound", "le_int_bound", "optional_null", "tuple_bounds",
         "nested_ge_bound"],
)
def test_range_bounds_inclusive_where_declared(data):
    build_params(Outer, data, "x")


def test_range_of_real_timing_params():
    from taskforge.compose import TimingParams

    with pytest.raises(ConfigError, match=r"^t\.action_cycle: expected a value <= 10\.0 s"):
        build_params(TimingParams, {"action_cycle": 11, "episode": 20}, "t")
    with pytest.raises(ConfigError, match=r"^t\.episode: expected a value > 0\.0 s, found -1\.0"):
        build_params(TimingParams, {"action_cycle": 0.04, "episode": -1}, "t")


# -- default_factory ------------------------------------------------------------------------
def test_default_factory_fields_are_fresh_per_instance():
    a = build_params(Outer, {"period": 1}, "x")
    b = build_params(Outer, {"period": 1}, "x")
    assert a.names == ["x"] and a.names is not b.names
    assert a.gains is not b.gains
    assert a.inner == b.inner == Inner()


def test_mutable_default_becomes_a_factory():
    f = {f.name: f for f in dataclasses.fields(Outer)}
    assert f["names"].default is dataclasses.MISSING
    assert f["names"].default_factory() == ["x"]
    assert f["gains"].default_factory() == {}


def test_param_metadata_is_recorded():
    f = {f.name: f for f in dataclasses.fields(Outer)}
    assert f["period"].metadata["unit"] == "s"
    assert f["period"].metadata["gt"] == 0.0 and f["period"].metadata["le"] == 2.0
    assert f["period"].metadata["doc"] == "required, in (0, 2] s"


def test_default_factory_nested_dataclass_from_lambda():
    assert build_params(Deep, {}, "x").outer == Outer(period=1.0)


def test_as_dict():
    d = as_dict(build_params(Inner, {"length": 2}, ""))
    assert d == {"length": 2.0, "label": "a"}


# -- check_params_class ---------------------------------------------------------------------
@dataclass(frozen=True)
class WithSet:
    tags: set[str] = param(default_factory=set)


@dataclass(frozen=True)
class WithUnion:
    value: Union[int, str] = 0  # noqa: UP007


@dataclass(frozen=True)
class WithBytes:
    data: bytes = b""


@dataclass(frozen=True)
class WithBareList:
    items: list = param(default_factory=list)


@dataclass(frozen=True)
class WithBadInner:
    inner: WithBytes = param(default_factory=WithBytes)


@dataclass(frozen=True)
class WithBadListItem:
    items: list[bytes] = param(default_factory=list)


class NotADataclass:
    x: int = 1


@pytest.mark.parametrize(
    ("cls", "pattern"),
    [
        (WithSet, r"owner\.Params\.tags: unsupported parameter type"),
        (WithUnion, r"owner\.Params\.value: unsupported parameter type"),
        (WithBytes, r"owner\.Params\.data: unsupported parameter type"),
        (WithBareList, r"owner\.Params\.items: unsupported parameter type"),
        (WithBadInner, r"owner\.Params\.inner\.Params\.data: unsupported parameter type"),
        (WithBadListItem, r"owner\.Params\.items: unsupported parameter type"),
        (NotADataclass, r"owner: Params must be a dataclass"),
        (None, r"owner: Params must be a dataclass"),
    ],
    ids=["set", "union", "bytes", "bare_list", "nested", "list_of_bytes", "plain_class", "none"],
)
def test_check_params_class_rejects(cls, pattern):
    with pytest.raises(PluginError, match=pattern):
        check_params_class(cls, "owner")


@pytest.mark.parametrize("cls", [Inner, Outer, Deep], ids=["Inner", "Outer", "Deep"])
def test_check_params_class_accepts(cls):
    check_params_class(cls, "owner")
