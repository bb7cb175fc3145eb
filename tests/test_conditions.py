"""The ``when:`` language of reset steps (taskforge.conditions): grammar, errors, no Python."""

from __future__ import annotations

import builtins
import itertools
from collections.abc import Mapping

import pytest
from omegaconf import OmegaConf

from taskforge import conditions
from taskforge.compose import compose_task
from taskforge.errors import ConfigError, UnknownNameError

FLAGS = ("docked", "hot")
PATH = "task.reset[0].when"


def parse(text, flags=FLAGS):
    return conditions.parse(text, flags, PATH)


def outcomes(*names):
    """Every combination of the given flags as an outcome mapping."""
    for values in itertools.product([False, True], repeat=len(names)):
        yield dict(zip(names, values))


# -- evaluation -----------------------------------------------------------------------------
TRUTH = [
    ("last.docked", lambda o: o["docked"]),
    ("not last.docked", lambda o: not o["docked"]),
    ("not not last.docked", lambda o: o["docked"]),
    ("last.docked and last.hot", lambda o: o["docked"] and o["hot"]),
    ("last.docked or last.hot", lambda o: o["docked"] or o["hot"]),
    ("last.terminated or last.docked and last.hot",
     lambda o: o["terminated"] or (o["docked"] and o["hot"])),  # and binds tighter than or
    ("last.docked and last.hot or last.terminated",
     lambda o: (o["docked"] and o["hot"]) or o["terminated"]),
    ("(last.terminated or last.docked) and last.hot",
     lambda o: (o["terminated"] or o["docked"]) and o["hot"]),
    ("not last.docked and last.hot", lambda o: (not o["docked"]) and o["hot"]),  # not binds first
    ("not (last.docked and last.hot)", lambda o: not (o["docked"] and o["hot"])),
    ("not last.docked or last.hot", lambda o: (not o["docked"]) or o["hot"]),
    ("((last.docked))", lambda o: o["docked"]),
    ("last.truncated or last.terminated or last.docked",
     lambda o: o["truncated"] or o["terminated"] or o["docked"]),
    ("last.docked and last.hot and last.terminated",
     lambda o: o["docked"] and o["hot"] and o["terminated"]),
    ("true", lambda o: True),
    ("false", lambda o: False),
    ("not true", lambda o: False),
    ("true and last.hot", lambda o: o["hot"]),
    ("false or last.hot", lambda o: o["hot"]),
    ("  last.docked   and\tlast.hot  ", lambda o: o["docked"] and o["hot"]),
    ("last.docked and(last.hot)", lambda o: o["docked"] and o["hot"]),
]


@pytest.mark.parametrize(("text", "expected"), TRUTH, ids=[t for t, _ in TRUTH])
def test_truth_table(text, expected):
    cond = parse(text)
    for o in outcomes("docked", "hot", "terminated", "truncated"):
        got = cond(o)
        assert got == expected(o), o
        assert isinstance(got, bool)


def test_first():
    cond = parse("first")
    assert cond({"first": True}) is True
    assert cond({"first": False}) is False
    assert cond({}) is False
    assert parse("not first")({"first": True}) is False
    assert parse("first or last.terminated")({"first": True, "terminated": False}) is True
    assert parse("first or last.terminated")({"terminated": True}) is True


def test_missing_flags_are_false():
    assert parse("last.docked")({}) is False
    assert parse("not last.docked")({}) is True
    assert parse("last.terminated")({"first": True}) is False


def test_base_flags_need_no_declaration():
    for flag in ("terminated", "truncated"):
        assert conditions.parse(f"last.{flag}", (), PATH)({flag: True}) is True


def test_condition_reads_only_the_flags_it_names():
    seen: list[str] = []

    class Spy(Mapping):
        def __init__(self, data):
            self.data = data

        def __getitem__(self, key):
            seen.append(key)
            return self.data[key]

        def get(self, key, default=None):
            seen.append(key)
            return self.data.get(key, default)

        def __iter__(self):
            raise AssertionError("a condition must not iterate the outcome")

        def __len__(self):
            raise AssertionError("a condition must not size the outcome")

    cond = parse("not last.docked or last.hot")
    assert cond(Spy({"docked": True, "hot": True})) is True
    assert set(seen) <= {"docked", "hot"}


def test_or_and_short_circuit_results_are_plain_bools():
    cond = parse("last.docked or last.hot")
    assert cond({"docked": 1, "hot": 0}) is True  # truthy values become bool


# -- errors ---------------------------------------------------------------------------------
def test_unknown_flag_with_suggestion():
    with pytest.raises(UnknownNameError, match=r"found 'dockd' \(did you mean 'docked'\?\)") as exc:
        parse("not last.dockd")
    err = exc.value
    assert err.path == PATH
    assert err.kind == "outcome flag"
    assert err.known == ["docked", "hot", "terminated", "truncated"]
    assert err.suggestion == "docked"


def test_unknown_flag_lists_only_known_flags():
    with pytest.raises(UnknownNameError,
                       match=r"known outcome flag \(terminated, truncated\), found 'dockd'$"):
        conditions.parse("last.dockd", (), PATH)


@pytest.mark.parametrize("text", ["last.first", "not last.first"], ids=["last_first", "not"])
def test_first_is_not_a_last_flag(text):
    with pytest.raises(UnknownNameError, match=r"found 'first'") as exc:
        parse(text)
    assert "first" not in exc.value.known


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("docked", r"expected 'first' or 'last\.<flag>', found 'docked' \(in condition 'docked'\)"),
        ("last", r"expected 'first' or 'last\.<flag>', found 'last'"),
        ("next.docked", r"expected 'first' or 'last\.<flag>', found 'next\.docked'"),
        ("True", r"expected 'first' or 'last\.<flag>', found 'True'"),
        ("NOT last.docked", r"found 'NOT'"),
        ("last.docked && last.hot", r"cannot read '&& last\.hot'"),
        ("last.docked || last.hot", r"cannot read '\|\| last\.hot'"),
        ("!last.docked", r"cannot read '!last\.docked'"),
        ("last.docked == 1", r"cannot read '== 1'"),
        ("1", r"cannot read '1'"),
        ("last.", r"cannot read '\.'"),
        ("last.docked.value", r"cannot read '\.value'"),
        ("last.docked,", r"cannot read ','"),
        ("last.docked last.hot", r"expected a condition like 'not last\.docked'.*"
                                 r"\(unexpected 'last\.hot'\)"),
        ("last.docked)", r"\(unexpected '\)'\)"),
        ("(last.docked", r"expected a complete condition.*\(ends too early\)"),
        ("(last.docked last.hot)", r"expected a closing '\)'"),
        ("()", r"expected 'first' or 'last\.<flag>', found '\)'"),
        ("not", r"ends too early"),
        ("last.docked and", r"ends too early"),
        ("or last.docked", r"found 'or'"),
        ("last.docked and or last.hot", r"found 'or'"),
        ("", r"expected a non-empty condition"),
        ("   ", r"expected a non-empty condition"),
    ],
    ids=lambda v: None,
)
def test_syntax_errors(text, pattern):
    with pytest.raises(ConfigError, match=pattern) as exc:
        parse(text)
    assert exc.value.path == PATH
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("value", [True, 1, None, ["last.docked"], {"not": "x"}],
                         ids=["bool", "int", "none", "list", "dict"])
def test_not_a_string(value):
    with pytest.raises(ConfigError, match=r"expected a condition string like 'not last\.docked'"):
        parse(value)


# -- never Python ---------------------------------------------------------------------------
INJECTIONS = [
    "__import__('os').system('touch /tmp/pwned')",
    "__import__",
    "eval('1')",
    "exec",
    "lambda: True",
    "last.docked if True else False",
    "[c for c in ().__class__.__bases__]",
    "().__class__",
    "last.__class__",
    "last.__dict__",
    "open('/etc/passwd')",
    "last.docked; import os",
    "1 + 1",
    "globals()",
]


@pytest.mark.parametrize("text", INJECTIONS, ids=lambda v: None)
def test_python_is_rejected(text, monkeypatch):
    calls = []
    real_import = builtins.__import__

    def forbidden(name):
        def f(*a, **k):
            calls.append(name)
            raise AssertionError(f"{name} called by the condition parser")

        return f

    def spy_import(*a, **k):
        calls.append(f"import {a[0]}")
        return real_import(*a, **k)

    for name in ("eval", "exec", "compile"):
        monkeypatch.setattr(builtins, name, forbidden(name))
    monkeypatch.setattr(builtins, "__import__", spy_import)
    try:
        conditions.parse(text, FLAGS, PATH)
    except ConfigError as exc:
        err = exc
    else:
        err = None
    finally:
        monkeypatch.undo()
    assert calls == []
    assert err is not None, f"{text!r} was accepted"
    assert err.path == PATH


def test_valid_conditions_use_no_eval(monkeypatch):
    calls = []
    for name in ("eval", "exec", "compile"):
        monkeypatch.setattr(builtins, name, lambda *a, _n=name, **k: calls.append(_n))
    cond = parse("not (last.docked or first) and true")
    result = cond({"docked": False})
    monkeypatch.undo()
    assert result is True
    assert calls == []


def test_dunder_flag_is_an_unknown_flag():
    with pytest.raises(UnknownNameError, match=r"found '__class__'"):
        parse("last.__class__")


# -- in a task file -------------------------------------------------------------------------
def _reacher_with_when(when):
    from pathlib import Path

    base = Path(__file__).resolve().parents[1] / "taskforge" / "conf" / "task" / "dxl_reacher.yaml"
    cfg = OmegaConf.to_container(OmegaConf.load(base))
    cfg["reset"][0]["when"] = when
    return OmegaConf.create(cfg)


def test_task_condition_is_compiled_with_the_task_flags():
    task = compose_task(_reacher_with_when("first or last.terminated"))
    entry = task.reset[0]
    assert entry.when == "first or last.terminated"
    assert entry.condition({"first": True}) is True
    assert entry.condition({"terminated": False, "truncated": True}) is False
    assert task.reset[1].condition is None


def test_task_condition_error_names_the_step():
    with pytest.raises(UnknownNameError, match=r"^task\.reset\[0\]\.when: .*found 'dockd'") as exc:
        compose_task(_reacher_with_when("not last.dockd"))
    assert exc.value.path == "task.reset[0].when"


@pytest.mark.parametrize("value", [True, False], ids=["true", "false"])
def test_task_condition_yaml_bool(value):
    task = compose_task(_reacher_with_when(value))
    assert task.reset[0].condition({}) is value
