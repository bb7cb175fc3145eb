"""Typed parameter dataclasses and their validation against YAML mappings.

Every part (device, observation, reward, ...) declares its parameters as a small frozen dataclass.
Fields are declared with :func:`param`, which records the unit, the allowed range and a one-line
doc. :func:`build_params` turns a plain mapping (from OmegaConf) into an instance, and raises a
:class:`~taskforge.errors.ConfigError` naming the key path, the expected type or range and what was
found. OmegaConf's own structured configs check types but not ranges, units or "did you mean", and
they would let a task file name ``_target_`` callables; this validator is small and does only what
a task file may do.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, Literal, Union, get_args, get_origin

from taskforge.errors import ConfigError, PluginError, UnknownNameError

_MISSING = dataclasses.MISSING


def param(
    default: Any = _MISSING,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    unit: str = "",
    doc: str = "",
    default_factory: Any = _MISSING,
) -> Any:
    """A dataclass field with a range, a unit and a doc, checked by :func:`build_params`."""
    meta = {"ge": ge, "gt": gt, "le": le, "lt": lt, "unit": unit, "doc": doc}
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    if isinstance(default, (list, dict, set)):
        value = default
        return dataclasses.field(default_factory=lambda: type(value)(value), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def check_params_class(cls: Any, owner: str) -> None:
    """Raise PluginError unless ``cls`` is a dataclass whose field types this module validates."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise PluginError(f"{owner}: Params must be a dataclass, found {cls!r}")
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        _check_supported(hints[f.name], f"{owner}.Params.{f.name}")


def build_params(cls: type, data: Any, path: str, reserved: tuple[str, ...] = ()) -> Any:
    """Validate ``data`` (a mapping) against dataclass ``cls``; return an instance.

    Unknown keys, missing required keys, wrong types and out-of-range values raise ConfigError
    with the full key path. ``reserved`` are keys the caller took out of ``data`` (``type``,
    ``weight``...): listed among the known keys when one is misspelt.
    """
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(path, f"a mapping of {cls.__name__} parameters", _show(data))
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            raise UnknownNameError(join(path, key), "parameter", str(key), [*fields, *reserved])
    hints = _hints(cls)
    values = {}
    for name, f in fields.items():
        sub = join(path, name)
        if name in data:
            value = convert(hints[name], data[name], sub)
            _check_range(f, value, sub)
            values[name] = value
        elif f.default is _MISSING and f.default_factory is _MISSING:
            raise ConfigError(sub, f"a value ({describe(hints[name])})", hint="missing")
    return cls(**values)


def join(path: str, key: object) -> str:
    """``path.key``, or ``key`` at the root."""
    return f"{path}.{key}" if path else str(key)


def describe(tp: Any) -> str:
    """A short human name for a type annotation."""
    origin = get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if _is_optional(tp):
        return describe(_strip_optional(tp)) + " or null"
    if origin in (tuple, list):
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"a list of {len(args)} ({', '.join(describe(a) for a in args)})"
        inner = args[0] if args else Any
        return f"a list (each {describe(inner)})"
    if origin is dict:
        return f"a mapping of {describe(get_args(tp)[1])}"
    if dataclasses.is_dataclass(tp):
        return f"a mapping ({tp.__name__})"
    if tp is Any:
        return "a value"
    return getattr(tp, "__name__", str(tp))


def convert(tp: Any, value: Any, path: str) -> Any:
    """Convert one YAML value to annotation ``tp`` or raise ConfigError at ``path``."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if _is_optional(tp):
        return None if value is None else convert(_strip_optional(tp), value, path)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(path, describe(tp), _show(value))
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(path, describe(tp), _show(value))
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            try:
                number = float(value)
            except OverflowError:
                number = math.inf
            if not math.isfinite(number):
                raise ConfigError(path, "a finite number", _show(value))
            return number
        raise ConfigError(path, describe(tp), _show(value))
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(path, describe(tp), _show(value))
    if origin is Literal:
        choices = get_args(tp)
        if any(value == c and type(value) is type(c) for c in choices):
            return value
        raise UnknownNameError(path, "choice", str(value), [str(c) for c in choices])
    if origin in (tuple, list):
        return _convert_sequence(tp, value, path)
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(path, describe(tp), _show(value))
        inner = get_args(tp)[1]
        return {str(k): convert(inner, v, f"{path}.{k}") for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return build_params(tp, value, path)
    raise ConfigError(path, describe(tp), _show(value))


def _convert_sequence(tp: Any, value: Any, path: str) -> Any:
    origin = get_origin(tp)
    args = get_args(tp)
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ConfigError(path, describe(tp), _show(value))
    if origin is tuple and args and args[-1] is not Ellipsis:
        if len(value) != len(args):
            raise ConfigError(path, describe(tp), _show(value))
        return tuple(convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    inner = args[0] if args else Any
    items = [convert(inner, v, f"{path}[{i}]") for i, v in enumerate(value)]
    return tuple(items) if origin is tuple else items


def _check_range(f: dataclasses.Field, value: Any, path: str) -> None:
    meta = f.metadata
    if not meta:
        return
    seq = isinstance(value, (tuple, list))
    for i, v in enumerate(value if seq else (value,)):
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        where = f"{path}[{i}]" if seq else path
        unit = f" {meta['unit']}" if meta.get("unit") else ""
        for key, ok, word in (
            ("ge", lambda v, b: v >= b, ">="),
            ("gt", lambda v, b: v > b, ">"),
            ("le", lambda v, b: v <= b, "<="),
            ("lt", lambda v, b: v < b, "<"),
        ):
            bound = meta.get(key)
            if bound is not None and not ok(v, bound):
                raise ConfigError(where, f"a value {word} {bound}{unit}", v)


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_optional(tp: Any) -> bool:
    origin = get_origin(tp)
    if origin is Union or origin is types.UnionType:
        args = get_args(tp)
        return len(args) == 2 and type(None) in args
    return False


def _strip_optional(tp: Any) -> Any:
    return next(a for a in get_args(tp) if a is not type(None))


def _check_supported(tp: Any, where: str) -> None:
    origin = get_origin(tp)
    if tp in (int, float, bool, str, Any):
        return
    if _is_optional(tp):
        return _check_supported(_strip_optional(tp), where)
    if origin is Literal:
        return
    if origin in (tuple, list, dict):
        for a in get_args(tp):
            if a is not Ellipsis:
                _check_supported(a, where)
        return
    if dataclasses.is_dataclass(tp):
        check_params_class(tp, where)
        return
    raise PluginError(f"{where}: unsupported parameter type {tp!r}")


def _show(value: Any) -> Any:
    """Make OmegaConf containers print like plain YAML values."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(value, (DictConfig, ListConfig)):
            return OmegaConf.to_container(value)
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    return value


def as_dict(obj: Any) -> dict[str, Any]:
    """A params dataclass as a plain dict (for printing and saving)."""
    return dataclasses.asdict(obj)
